"""The pipeline config of ``jobs/``: one YAML file drives every stage of U-MVS.

Per-stage overrides of the preset's :class:`~umvs.train.config.TrainConfig` are checked
strictly, naming the key.

Data folder: one with ``dtu_train/``, ``test/`` and optionally ``eval/`` (DTU evaluation
files); or a single test-layout folder, which is then trained on (self-supervised) and
evaluated.

Example:
    >>> cfg = from_dict(PipelineConfig, {"preset": "tiny_cpu", "stages": {"flow": {"schedule": {"epochs": 1}}}})
    >>> cfg.stages.flow["schedule"]["epochs"]
    1
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from dataclasses import replace as dataclass_replace
from pathlib import Path
from typing import Any

import yaml

from labeling.config import LabelJobConfig
from umvs.config import deep_merge, from_dict, load_yaml, to_dict
from umvs.errors import ConfigError
from umvs.eval.config import DTUMetricConfig, FusionConfig
from umvs.models.config import stage_scales
from umvs.train.config import FLOW_DEPTH_STAGES, STAGES, TrainConfig, preset

#: The steps of the whole chain, in order.
STEPS = ("flow", "pretrain", "label", "posttrain", "supervised", "evaluate")

#: Folder of the shipped YAML configs.
CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass(frozen=True)
class StageOverrides:
    """Per-stage changes to the preset's TrainConfig (nested dicts of its fields)."""

    flow: dict = field(default_factory=dict)
    pretrain: dict = field(default_factory=dict)
    posttrain: dict = field(default_factory=dict)
    supervised: dict = field(default_factory=dict)
    semisupervised: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Resources:
    """What one worker of a step asks the cluster for; ``None``: the pipeline's
    default (``workers``, ``gpus_per_worker``, ``cpus_per_worker``).

    Attributes:
        workers: Ray Train workers (training stages), actors (label), or scenes
            computed at once (flow cache, evaluation); 0: the step runs in one process,
            without Ray.
        gpus, cpus: per worker, actor or task.
    """

    workers: int | None = None
    gpus: float | None = None
    cpus: float | None = None

    def __post_init__(self):
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 0):
            raise ConfigError("workers", "an integer >= 0 (or leave it out: the pipeline's workers)", self.workers)
        if self.gpus is not None and not (_is_number(self.gpus) and self.gpus >= 0):
            raise ConfigError("gpus", "a number >= 0", self.gpus)
        if self.cpus is not None and not (_is_number(self.cpus) and self.cpus > 0):
            raise ConfigError("cpus", "a number > 0", self.cpus)


@dataclass(frozen=True)
class ResourcesSection:
    """Per-step changes to the pipeline's default resources: the training stages
    (Ray Train workers), ``flow_cache`` (the flows of stage 0's model, one task per
    scene), ``label`` (the MC-Dropout actors) and ``evaluate`` (prediction with MC
    sampling, then fusion and scoring, one task per scan; fusion uses the CPUs only).

    Example:
        >>> pipeline = from_dict(PipelineConfig, {"gpus_per_worker": 1.0, "resources": {"label": {"workers": 8}}})
        >>> pipeline.resources_for("label"), pipeline.resources_for("evaluate").gpus
        (Resources(workers=8, gpus=1.0, cpus=1.0), 1.0)
    """

    flow: Resources = field(default_factory=Resources)
    pretrain: Resources = field(default_factory=Resources)
    posttrain: Resources = field(default_factory=Resources)
    supervised: Resources = field(default_factory=Resources)
    semisupervised: Resources = field(default_factory=Resources)
    flow_cache: Resources = field(default_factory=Resources)
    label: Resources = field(default_factory=Resources)
    evaluate: Resources = field(default_factory=Resources)


#: The fields of ``label:`` and ``stages.<stage>.runtime`` that are resources, and
#: their names in ``resources.<step>`` (where they are set).
RESOURCE_FIELDS = {"workers": "workers", "gpus_per_worker": "gpus", "cpus_per_worker": "cpus"}


#: The fields of ``label:`` that a pipeline takes from ``stages.posttrain.loss.self_training``.
CERTAINTY_FIELDS = ("xi", "uncertainty_unit")

#: ``train_list: all``: every scan on disk, whatever the preset's list.
ALL_SCANS = "all"

#: What each step needs from an earlier step of the same run.
STEP_NEEDS = {"label": ("pretrain",), "posttrain": ("pretrain", "label")}

#: Steps whose model ``evaluate`` scores (one of them must run with it).
EVALUATED_STEPS = ("pretrain", "posttrain", "supervised")


#: The fields of a stage's ``data.train`` that set the size its images are read at.
SIZE_FIELDS = ("resize_to", "max_size", "divisible_by")


@dataclass(frozen=True)
class EvaluateSection:
    """Evaluation of every trained depth model on the test layout.

    Attributes:
        mc_samples: MC-Dropout samples for the uncertainty U scored by AUSE (0: skip).
        dtu: the DTU point-cloud metric (run where ``eval/`` files exist).
        scans: test scans to evaluate; ``None``: all.
        tradeoff_drops: each model's clouds fused again with a confidence test that
            drops this share of each view's pixels with depth, for each share
            (:func:`umvs.eval.fusion.sweep_config`; 0: no confidence test), and scored
            as the main cloud: its accuracy / completeness trade-off, logged as
            ``tradeoff/<score>`` metrics at step ``round(100 × share)`` and drawn for
            every model in one plot. Empty: none.
    """

    num_views: int = 5
    mc_samples: int = 20
    fusion: FusionConfig = field(default_factory=FusionConfig)
    dtu: DTUMetricConfig = field(default_factory=DTUMetricConfig)
    scans: tuple[str, ...] | None = None
    tradeoff_drops: tuple[float, ...] = ()

    def __post_init__(self):
        bad = [drop for drop in self.tradeoff_drops if not 0.0 <= drop < 1.0]
        if bad:
            raise ConfigError("evaluate.tradeoff_drops", "shares of a view's pixels in [0, 1)", list(self.tradeoff_drops))
        if len(set(self.tradeoff_drops)) != len(self.tradeoff_drops):
            raise ConfigError("evaluate.tradeoff_drops", "each share once", list(self.tradeoff_drops))


@dataclass(frozen=True)
class PipelineConfig:
    """Everything ``jobs/`` needs.

    Attributes:
        out: shared output folder (runs/, flow_cache/, labels/, predictions/, figures/,
            the local MLflow store): on a cluster, a path every node sees (NFS); or a
            URI (``s3://bucket/run``) where every output but the MLflow store goes.
        mlflow_uri: tracking URI; ``None``: ``$MLFLOW_TRACKING_URI`` (a cluster's tracking server), else ``sqlite:///<out>/mlflow.db``
            (a local ``out`` only).
        name: prefix of run names (``<name>-flow``, ``<name>-pretrain``, ...).
        workers, gpus_per_worker, cpus_per_worker: the resources of every step's
            workers, actors and tasks (``workers: 0``: one process, no Ray);
            ``resources`` changes them per step.
        train_list, val_list, test_list: scan lists (one scan a line) of the training,
            validation and evaluation sets; ``None``: the preset's (MVSNet's DTU split
            for the DTU presets, every scan for ``tiny_cpu``); ``all``: every scan on disk.
        lambda_fc: λ of L_fc in L'_ssp (Eq. 9) for every stage that uses it;
            ``None``: the preset's. ``0`` trains without L_fc and so without RGB2Flow.
        steps: which steps the chain runs; a step needs the steps it reads from
            (:data:`STEP_NEEDS`), and L_fc needs ``flow``.
    """

    preset: str = "tiny_cpu"
    data: str = "outputs/demo/data"
    out: str = "outputs/pipeline"
    mlflow_uri: str | None = None
    experiment: str = "umvs"
    name: str = "umvs"
    workers: int = 2
    gpus_per_worker: float = 0.0
    cpus_per_worker: float = 1.0
    train_list: str | None = None
    val_list: str | None = None
    test_list: str | None = None
    lambda_fc: float | None = None
    steps: tuple[str, ...] = STEPS
    stages: StageOverrides = field(default_factory=StageOverrides)
    resources: ResourcesSection = field(default_factory=ResourcesSection)
    label: LabelJobConfig = field(default_factory=LabelJobConfig)
    evaluate: EvaluateSection = field(default_factory=EvaluateSection)

    def __post_init__(self):
        unknown = [s for s in self.steps if s not in STEPS]
        if unknown:
            raise ConfigError("steps", "steps among " + ", ".join(STEPS), unknown)
        if self.workers < 0:
            raise ConfigError("workers", "a non-negative integer", self.workers)
        if not (_is_number(self.gpus_per_worker) and self.gpus_per_worker >= 0):
            raise ConfigError("gpus_per_worker", "a number >= 0", self.gpus_per_worker)
        if not (_is_number(self.cpus_per_worker) and self.cpus_per_worker > 0):
            raise ConfigError("cpus_per_worker", "a number > 0", self.cpus_per_worker)
        self._check_one_home()
        if self.lambda_fc is not None and self.lambda_fc < 0:
            raise ConfigError("lambda_fc", "a number >= 0 (0: no L_fc)", self.lambda_fc)
        configs = self.stage_configs()
        self._check_backbones(configs)
        self._check_steps(configs)
        self._check_posttrain_size(configs)

    def resources_for(self, step: str) -> Resources:
        """The resources of one worker of ``step`` (a training stage, ``flow_cache``,
        ``label`` or ``evaluate``): ``resources.<step>`` over the pipeline's defaults."""
        own = getattr(self.resources, step)
        return Resources(
            workers=own.workers if own.workers is not None else self.workers,
            gpus=float(own.gpus if own.gpus is not None else self.gpus_per_worker),
            cpus=float(own.cpus if own.cpus is not None else self.cpus_per_worker),
        )

    def label_job_config(self) -> LabelJobConfig:
        """The ``label:`` section with the label step's resources, and post-training's
        certainty test (``stages.posttrain.loss.self_training``: ξ and the unit of U),
        so that the label set's certain mask marks the pixels post-training trains on."""
        resources = self.resources_for("label")
        certainty = self.stage_preset("posttrain").loss.self_training
        return dataclass_replace(
            self.label,
            workers=resources.workers,
            gpus_per_worker=resources.gpus,
            cpus_per_worker=resources.cpus,
            xi=certainty.xi,
            uncertainty_unit=certainty.uncertainty_unit,
        )

    def _check_one_home(self) -> None:
        """Resources live under ``resources:`` only, and the certainty test of the
        labels under ``stages.posttrain.loss.self_training``: the same setting under
        ``label:`` or ``stages.<stage>.runtime`` is refused, naming where it goes."""
        defaults = LabelJobConfig()
        for name, target in RESOURCE_FIELDS.items():
            if getattr(self.label, name) != getattr(defaults, name):
                raise ConfigError(
                    f"label.{name}", f"resources.label.{target} (every step's resources are under resources:)", getattr(self.label, name)
                )
        for name in CERTAINTY_FIELDS:
            if getattr(self.label, name) != getattr(defaults, name):
                raise ConfigError(
                    f"label.{name}",
                    f"stages.posttrain.loss.self_training.{name} (the labels' certain mask is post-training's)",
                    getattr(self.label, name),
                )
        for stage in STAGES:
            runtime = getattr(self.stages, stage).get("runtime") or {}
            for name, target in RESOURCE_FIELDS.items():
                if name in runtime:
                    raise ConfigError(
                        f"stages.{stage}.runtime.{name}",
                        f"resources.{stage}.{target} (every step's resources are under resources:)",
                        runtime[name],
                    )

    def stage_configs(self) -> dict:
        """The preset's TrainConfig of every stage with this file's overrides: checked
        here, when the file is read, so that a bad key fails before any worker starts."""
        return {stage: self.stage_preset(stage) for stage in STAGES}

    def stage_preset(self, stage: str) -> TrainConfig:
        """The preset's TrainConfig of ``stage`` with this file's overrides; a bad key's
        error names it under ``stages.<stage>``."""
        try:
            return preset(self.preset, stage, **self.stage_overrides(stage))
        except ConfigError as exc:
            if exc.field == "preset":
                raise
            raise ConfigError(f"stages.{stage}.{exc.field}", exc.expected_text, exc.got) from None

    def stage_overrides(self, stage: str) -> dict:
        """This file's changes to the preset's TrainConfig of ``stage`` (``lambda_fc`` included)."""
        changes = dict(getattr(self.stages, stage))
        if self.lambda_fc is not None:
            changes = deep_merge(changes, {"loss": {"use_flow_depth": self.lambda_fc > 0, "flow_depth": {"weight": self.lambda_fc}}})
        return changes

    def _check_backbones(self, configs: dict) -> None:
        backbone = configs["pretrain"].model.name
        for stage in ("posttrain",):
            if configs[stage].model.name != backbone:
                raise ConfigError(
                    f"stages.{stage}.model.name",
                    f"the pre-trained backbone {backbone!r} (it starts from that model)",
                    repr(configs[stage].model.name),
                )
        if self.label.cascade != "full" and len(stage_scales(backbone)) == 1:
            raise ConfigError("label.cascade", f"'full' for {backbone} (the 'stage1' sampler needs a cascade)", repr(self.label.cascade))

    def _check_posttrain_size(self, configs: dict) -> None:
        """Post-training reads its images at pre-training's size: the pseudo labels are
        made at the pre-trained checkpoint's training size, and the flow cache that
        both stages' L_fc reads at pre-training's."""
        if "posttrain" not in self.steps:
            return
        before, after = (to_dict(configs[stage].data.train) for stage in ("pretrain", "posttrain"))  # sizes as YAML writes them
        for key in SIZE_FIELDS:
            if after[key] != before[key]:
                sizes = ", ".join(f"{name} {before[name]}" for name in SIZE_FIELDS)
                raise ConfigError(
                    f"stages.posttrain.data.train.{key}",
                    f"pre-training's training image size ({sizes}): the pseudo labels and the flow cache are made at it",
                    after[key],
                )

    def _check_steps(self, configs: dict) -> None:
        for step in self.steps:
            for needed in STEP_NEEDS.get(step, ()):
                if needed not in self.steps:
                    raise ConfigError("steps", f"{needed!r} in the steps too ({step!r} reads its result)", list(self.steps))
        if "evaluate" in self.steps and not any(step in self.steps for step in EVALUATED_STEPS):
            raise ConfigError("steps", "a step whose model 'evaluate' scores (" + ", ".join(EVALUATED_STEPS) + ")", list(self.steps))
        if "flow" not in self.steps:
            for stage in FLOW_DEPTH_STAGES:
                if stage in self.steps and uses_flow_depth(configs[stage]):
                    raise ConfigError("steps", f"'flow' for the L_fc of {stage} (or lambda_fc: 0 to train without it)", list(self.steps))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def uses_flow_depth(config) -> bool:
    """Does this TrainConfig's loss include λ·L_fc (λ > 0)?"""
    return bool(config.loss.use_flow_depth and config.loss.flow_depth.weight > 0)


def load_pipeline_config(path: str | os.PathLike | None) -> PipelineConfig:
    """Read a pipeline YAML; a bare name (``tiny_cpu``) means ``jobs/configs/<name>.yaml``."""
    if path is None:
        return PipelineConfig()
    candidate = Path(path)
    if not candidate.suffix and not candidate.is_file() and (CONFIG_DIR / f"{path}.yaml").is_file():
        candidate = CONFIG_DIR / f"{path}.yaml"
    return load_yaml(PipelineConfig, candidate)


def parse_settings(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``--set`` items (``stages.pretrain.optim.lr=5e-4``) as one nested dict of
    changes; each value is read as YAML (``5e-4`` and ``1e3`` as numbers too). The
    config then checks every key and type, naming the dotted key.

    Example:
        >>> parse_settings(["stages.pretrain.optim.lr=5e-4", "label.T=8", "workers=2"])
        {'stages': {'pretrain': {'optim': {'lr': 0.0005}}}, 'label': {'T': 8}, 'workers': 2}
    """
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(part.strip() for part in parts):
            raise ConfigError("--set", "KEY=VALUE with a dotted KEY (e.g. stages.pretrain.optim.lr=5e-4)", repr(item))
        try:
            value = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(
                f"--set {key}",
                "a YAML value (a number, true/false, a string, [a, b])",
                f"{text!r} ({getattr(exc, 'problem', None) or 'not YAML'})",
            ) from None
        if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 5e-4 (no dot) as a string
        node = changes
        for part in parts[:-1]:
            node = node.setdefault(part.strip(), {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}", "keys that do not also set a value above them", repr(item))
        node[parts[-1].strip()] = value
    return changes


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


__all__ = [
    "PipelineConfig",
    "StageOverrides",
    "Resources",
    "ResourcesSection",
    "LabelJobConfig",
    "EvaluateSection",
    "STEPS",
    "load_pipeline_config",
    "parse_settings",
    "from_dict",
]
