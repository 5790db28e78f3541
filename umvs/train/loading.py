"""One loader for every trained network: :func:`load_model`.

A checkpoint of ours describes its network (``checkpoint["network"]``), so every
consumer builds exactly the network that was trained, never one from its own config. A
public MVSNet_pytorch / cascade-stereo checkpoint has no config: the caller names the
backbone (``expect``) and gives its config.

Specs: a ``checkpoint.pt`` file, a folder holding one (either also as a URI such as
``s3://bucket/runs/pre/checkpoint_000001``), ``runs:/<run_id>[/<artifact
path>]``, a bare MLflow run id, or a registered model's version
``models:/<name>/<version>`` (also ``models:/<name>@<alias>`` and
``models:/<name>/latest``): the checkpoint file the MLflow model carries
(:func:`umvs.train.tracking.register_model`), or ``shipped:<name>``: weights that ship
with umvs in ``umvs/weights/<name>.pt`` (:func:`shipped_weights`).

Example:
    >>> parse_run_spec("runs:/0123456789abcdef0123456789abcdef")
    ('0123456789abcdef0123456789abcdef', 'checkpoint/checkpoint.pt')
    >>> parse_run_spec("/data/ckpt.pt") is None
    True
    >>> parse_model_spec("models:/micro/3"), parse_model_spec("models:/micro@champion")
    (('micro', '3'), ('micro', '@champion'))
"""

from __future__ import annotations

import dataclasses
import logging
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping

import torch

from umvs.config import from_dict, to_dict
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.io import storage
from umvs.models import BACKBONES, build_model, check_state_dict, load_backbone_checkpoint
from umvs.models.pwcnet import PWCLite, PWCLiteConfig
from umvs.train.checkpoint import CHECKPOINT_FILE, checkpoint_hash, fetch, load_checkpoint
from umvs.train.tracking import MODEL_CHECKPOINT_FILE, TAG_CHECKPOINT, registry_client

__all__ = [
    "CHECKPOINT_ARTIFACT",
    "FLOW_NETWORK",
    "LoadedModel",
    "ResolvedCheckpoint",
    "load_model",
    "network_spec",
    "checkpoint_lineage",
    "is_mlflow_spec",
    "is_shipped_spec",
    "parse_model_spec",
    "parse_run_spec",
    "resolve_checkpoint",
    "shipped_weights",
]

log = logging.getLogger(__name__)

#: Where the training stages log the checkpoint in their MLflow run.
CHECKPOINT_ARTIFACT = f"checkpoint/{CHECKPOINT_FILE}"
#: The name of RGB2Flow's network in a checkpoint's ``network`` entry.
FLOW_NETWORK = "pwclite"
#: The prefix of a registered model's version (MLflow's model URI scheme).
MODELS_PREFIX = "models:/"
#: The prefix of the weights that ship with umvs, and their folder: ``shipped:<name>``
#: is ``SHIPPED_WEIGHTS / "<name>.pt"`` (``bench/flow_prior.py`` writes RGB2Flow's).
SHIPPED_PREFIX = "shipped:"
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
#: An MLflow run id: 32 lowercase hex digits.
_RUN_ID = re.compile(r"^[0-9a-f]{32}$")
#: Key prefixes of the two parts of an UncertaintyMVS state_dict, and DDP's.
BACKBONE_PREFIX, ALEATORIC_PREFIX, DDP_PREFIX = "backbone.", "aleatoric.", "module."


@dataclasses.dataclass
class ResolvedCheckpoint:
    """A checkpoint file on this machine; ``temporary``: downloaded into a temp folder
    that :meth:`cleanup` removes."""

    path: Path
    spec: str
    run_id: str | None = None
    temporary: bool = False

    def cleanup(self) -> None:
        if self.temporary:
            shutil.rmtree(self.path.parent, ignore_errors=True)


@dataclasses.dataclass
class LoadedModel:
    """A network rebuilt from a checkpoint, in eval mode on the CPU.

    Attributes:
        train_config: the checkpoint's training config (``{}`` for a public one).
        aleatoric_trained: a depth checkpoint held the aleatoric head (a public one
            does not: σ² is then the untrained head's 1 everywhere).
    """

    model: torch.nn.Module
    name: str
    config: Any
    path: Path
    run_id: str | None
    checkpoint_hash: str
    train_config: dict
    aleatoric_trained: bool = True


def network_spec(name: str, config: Any) -> dict:
    """The ``network`` entry a checkpoint stores: ``{"name", "config"}`` (plain values)."""
    return {"name": name, "config": to_dict(config)}


def load_model(
    spec: str | Path,
    *,
    kind: str = "depth",
    expect: str | None = None,
    tracking_uri: str | None = None,
    backbone_config: Any = None,
    backbone_overrides: Mapping[str, Any] | None = None,
) -> LoadedModel:
    """The network a checkpoint describes, with its weights loaded strictly.

    Args:
        kind: ``"depth"`` (MVSNet / CasMVSNet with the aleatoric head) or ``"flow"``.
        expect: the backbone the caller needs; required for a public checkpoint.
        backbone_config: for a public checkpoint only (default: the backbone's defaults).
        backbone_overrides: fields that do not change weight shapes (``num_depths``).

    Raises:
        MissingFileError: no such file, folder content or artifact.
        ConfigError: another backbone than ``expect``, or none known.
        DatasetFormatError: unreadable, or the weights do not load strictly (the
            message lists missing, unexpected and mis-shaped keys).
    """
    resolved = resolve_checkpoint(str(spec), tracking_uri)
    path = resolved.path
    content = load_checkpoint(path)
    train_config = dict(content["config"]) if isinstance(content.get("config"), Mapping) else {}
    name, config = _described_network(path, content, kind)
    if kind == "flow":
        if name != FLOW_NETWORK:
            raise ConfigError("checkpoint", f"an RGB2Flow ({FLOW_NETWORK}) checkpoint, not {path} (a {name})", name)
        network = PWCLite(from_dict(PWCLiteConfig, config or {}, prefix="network.config."))
        _load_strict(path, network, _strip_prefix(dict(content["model"]), DDP_PREFIX))
        return LoadedModel(network.eval(), name, network.config, path, resolved.run_id, checkpoint_hash(path), train_config)
    if name == FLOW_NETWORK:
        raise ConfigError("checkpoint", f"a depth-network checkpoint ({' or '.join(BACKBONES)}), not the RGB2Flow checkpoint {path}", name)
    if expect is not None and expect not in BACKBONES:
        raise ConfigError("model.name", "one of " + ", ".join(BACKBONES), repr(expect))
    if expect is not None and name is not None and expect != name:
        raise ConfigError("model.name", f"the backbone of the checkpoint {path} ({name!r})", repr(expect))
    name = name or expect
    if name is None:
        raise ConfigError("model", f"the backbone name ({' or '.join(BACKBONES)}): {path} describes no network", None)
    if config is None:  # a public checkpoint: the caller's config
        config = to_dict(backbone_config) if dataclasses.is_dataclass(backbone_config) else dict(backbone_config or {})
    network = build_model(name, {**config, **dict(backbone_overrides or {})})
    aleatoric_trained = _load_depth_weights(path, network, _strip_prefix(dict(content["model"]), DDP_PREFIX))
    if not aleatoric_trained:
        log.warning("%s holds a bare %s backbone: the aleatoric head is untrained (sigma^2 = 1 everywhere)", path, name)
    return LoadedModel(
        network.eval(), name, network.backbone.config, path, resolved.run_id, checkpoint_hash(path), train_config, aleatoric_trained
    )


def parse_run_spec(spec: str) -> tuple[str, str] | None:
    """``(run_id, artifact_path)`` for ``runs:/<id>[/<path>]`` or a bare run id (that
    is not an existing path), else ``None``."""
    if spec.startswith("runs:/"):
        parts = spec[len("runs:/") :].strip("/").split("/", 1)
        return parts[0], parts[1] if len(parts) > 1 and parts[1] else CHECKPOINT_ARTIFACT
    if _RUN_ID.match(spec) and not Path(spec).exists():
        return spec, CHECKPOINT_ARTIFACT
    return None


def is_mlflow_spec(spec: str) -> bool:
    """Whether ``spec`` names a checkpoint in MLflow (``runs:/…``, a bare run id that is
    no path here, ``models:/…``) rather than a path."""
    return spec.startswith(MODELS_PREFIX) or parse_run_spec(spec) is not None


def is_shipped_spec(spec: str) -> bool:
    """Whether ``spec`` names weights that ship with umvs (``shipped:<name>``)."""
    return spec.startswith(SHIPPED_PREFIX)


def shipped_weights() -> list[str]:
    """The specs of the weights that ship with umvs, e.g. ``["shipped:rgb2flow_synthetic"]``."""
    return sorted(SHIPPED_PREFIX + path.stem for path in SHIPPED_WEIGHTS.glob("*.pt"))


def parse_model_spec(spec: str) -> tuple[str, str] | None:
    """``(name, version)`` for ``models:/<name>/<version>`` (``version``: digits or
    ``latest``) or ``models:/<name>@<alias>`` (``version``: ``@<alias>``), else ``None``."""
    if not spec.startswith(MODELS_PREFIX):
        return None
    rest = spec[len(MODELS_PREFIX) :].strip("/")
    if "@" in rest:
        name, alias = rest.rsplit("@", 1)
        return (name, "@" + alias) if name and alias else None
    name, _, version = rest.rpartition("/")
    return (name, version) if name and (version.isdigit() or version == "latest") else None


def resolve_checkpoint(spec: str, tracking_uri: str | None = None) -> ResolvedCheckpoint:
    """A checkpoint on this machine (see the module docstring for ``spec``).

    Raises:
        MissingFileError: no such file, folder content, artifact or model version.
        ConfigError: a run id or a registered model without ``tracking_uri``, or a
            ``models:/`` spec of another form.
    """
    spec = str(spec)
    if spec.startswith(MODELS_PREFIX):
        return _resolve_model_version(spec, tracking_uri)
    if is_shipped_spec(spec):
        name = spec[len(SHIPPED_PREFIX) :]
        path = SHIPPED_WEIGHTS / f"{name}.pt"
        if not name.isidentifier() or not path.is_file():
            raise MissingFileError(path, f"weights that ship with umvs: {', '.join(shipped_weights()) or 'none in this install'}")
        return ResolvedCheckpoint(path, spec)
    if storage.is_uri(spec):  # a checkpoint on an object store (Ray Train storage given as a URI)
        return ResolvedCheckpoint(fetch(spec) / CHECKPOINT_FILE, spec, temporary=True)
    run = parse_run_spec(spec)
    if run is None:
        path = Path(spec)
        if path.is_dir():
            path = path / CHECKPOINT_FILE
        if not path.is_file():
            expected = f"a checkpoint file (or a folder with {CHECKPOINT_FILE}, runs:/<run_id> or models:/<name>/<version>)"
            raise MissingFileError(path, expected)
        return ResolvedCheckpoint(path.resolve(), spec)
    run_id, artifact = run
    if not tracking_uri:
        raise ConfigError("tracking_uri", f"the MLflow tracking URI that holds run {run_id}", None)
    return _download(spec, f"runs:/{run_id}/{artifact}", tracking_uri, run_id, run_id=run_id, artifact_path=artifact)


def checkpoint_lineage(spec: str, tracking_uri: str | None = None, tag: str = TAG_CHECKPOINT, run_id: str | None = None) -> dict[str, str]:
    """The lineage tags of a run that starts from (or uses) the checkpoint ``spec``:
    ``{tag: spec, tag_run: the run that trained it, tag_hash: its weights' SHA-256}``
    (``tag_run`` where ``run_id`` is given or the spec names a run or a model version).

    Raises:
        the errors of :func:`resolve_checkpoint`.
    """
    resolved = resolve_checkpoint(spec, tracking_uri)
    try:
        weights = checkpoint_hash(resolved.path)
    finally:
        resolved.cleanup()
    tags = {tag: str(spec), f"{tag}_hash": weights}
    if run_id or resolved.run_id:
        tags[f"{tag}_run"] = str(run_id or resolved.run_id)
    return tags


def _resolve_model_version(spec: str, tracking_uri: str | None) -> ResolvedCheckpoint:
    """The checkpoint inside the MLflow model of a registered model's version."""
    parsed = parse_model_spec(spec)
    if parsed is None:
        raise ConfigError("checkpoint", "models:/<name>/<version>, models:/<name>/latest or models:/<name>@<alias>", repr(spec))
    if not tracking_uri:
        raise ConfigError("tracking_uri", f"the MLflow tracking URI whose registry holds {spec}", None)
    name, version = parsed
    client = registry_client(tracking_uri)
    try:
        if version.startswith("@"):
            found = client.get_model_version_by_alias(name, version[1:])
        elif version == "latest":
            versions = client.search_model_versions(f"name = '{name}'")
            if not versions:
                raise MissingFileError(spec, f"a version of the registered model {name!r} in {tracking_uri}")
            found = max(versions, key=lambda v: int(v.version))
        else:
            found = client.get_model_version(name, version)
        source = client.get_model_version_download_uri(name, found.version)
    except MissingFileError:
        raise
    except Exception as exc:  # MLflow raises its own exception types for a missing model or version
        raise MissingFileError(spec, f"a registered model version in {tracking_uri}", found=_first_line(exc)) from None
    return _download(spec, spec, tracking_uri, found.run_id or None, artifact_uri=f"{source.rstrip('/')}/{MODEL_CHECKPOINT_FILE}")


def _download(spec: str, where: str, tracking_uri: str, source_run: str | None, **artifact: str) -> ResolvedCheckpoint:
    """Download one checkpoint artifact (``artifact``: ``run_id`` + ``artifact_path``, or
    ``artifact_uri``) into a temp folder; ``where`` names it in errors, ``source_run``
    is the run that trained it."""
    import mlflow.artifacts

    folder = Path(tempfile.mkdtemp(prefix="umvs-checkpoint-"))
    try:
        local = mlflow.artifacts.download_artifacts(**artifact, tracking_uri=tracking_uri, dst_path=str(folder))
    except Exception as exc:  # MLflow raises its own exception types for missing runs/artifacts
        shutil.rmtree(folder, ignore_errors=True)
        raise MissingFileError(where, f"a checkpoint artifact in {tracking_uri}", found=_first_line(exc)) from None
    path = Path(local)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        shutil.rmtree(folder, ignore_errors=True)
        raise MissingFileError(where, "a checkpoint file")
    final = folder / CHECKPOINT_FILE
    if path != final:
        shutil.move(str(path), final)
    return ResolvedCheckpoint(final, spec, run_id=source_run, temporary=True)


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


# --------------------------------------------------------------------------- helpers


def _described_network(path: Path, content: Mapping[str, Any], kind: str) -> tuple[str | None, dict | None]:
    """``(name, config dict)`` from ``network``, else from the training config's
    ``model`` section (older checkpoints of ours), else ``(None, None)``."""
    network = content.get("network")
    if isinstance(network, Mapping):
        name, config = network.get("name"), network.get("config")
        if name not in (*BACKBONES, FLOW_NETWORK) or not isinstance(config, Mapping):
            raise DatasetFormatError(
                path, "network = {name: " + " | ".join((*BACKBONES, FLOW_NETWORK)) + ", config: {...}}", found=repr(dict(network))[:120]
            )
        return name, dict(config)
    train = content.get("config")
    model = train.get("model") if isinstance(train, Mapping) else None
    if not isinstance(model, Mapping):
        return (FLOW_NETWORK, None) if kind == "flow" else (None, None)
    if kind == "flow" or (isinstance(train, Mapping) and train.get("stage") == "flow"):
        return FLOW_NETWORK, dict(model.get("flow") or {})
    name = model.get("name")
    if name not in BACKBONES:
        raise DatasetFormatError(path, "config.model.name " + " or ".join(map(repr, BACKBONES)), found=repr(name))
    return name, dict(model.get(name) or {})


def _load_depth_weights(path: Path, network, state: dict) -> bool:
    """Load ``state`` strictly into an UncertaintyMVS; True when it held the aleatoric head."""
    whole = any(key.startswith(BACKBONE_PREFIX) for key in state)
    if whole:
        others = sorted(k for k in state if not k.startswith((BACKBONE_PREFIX, ALEATORIC_PREFIX)))
        if others:
            raise DatasetFormatError(path, "only backbone.* and aleatoric.* parameters", found="unexpected: " + ", ".join(others[:5]))
    backbone_state = {k[len(BACKBONE_PREFIX) :]: v for k, v in state.items() if k.startswith(BACKBONE_PREFIX)} if whole else state
    try:
        load_backbone_checkpoint(backbone_state, network)
    except DatasetFormatError as exc:
        raise DatasetFormatError(path, exc.expected, found=exc.found) from None
    if whole:
        aleatoric = {k[len(ALEATORIC_PREFIX) :]: v for k, v in state.items() if k.startswith(ALEATORIC_PREFIX)}
        _load_strict(path, network.aleatoric, aleatoric)
    return whole


def _load_strict(path: Path, module: torch.nn.Module, state: dict) -> None:
    """``module.load_state_dict(state, strict=True)`` with an error naming the file and keys."""
    check_state_dict(str(path), state, module)
    module.load_state_dict(state, strict=True)


def _strip_prefix(state: dict, prefix: str) -> dict:
    if state and all(key.startswith(prefix) for key in state):
        return {key[len(prefix) :]: value for key, value in state.items()}
    return state
