"""What every job shares: where the data and outputs are, how a stage's TrainConfig is
built from the pipeline config, whether a step's output already exists, and the
command-line skeleton of ``python -m jobs.X --config ...``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from jobs.config import ALL_SCANS, PipelineConfig, load_pipeline_config, parse_settings
from umvs.config import replace, to_dict
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError, UMVSError
from umvs.io import storage
from umvs.io.layouts import DTU_STANDARD_LIGHT, DTUTrainLayout, detect_layout
from umvs.train.config import TrainConfig, preset
from umvs.train.tracking import local_tracking_uri

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DataPaths:
    """The data folder resolved: training set, test set, DTU evaluation files."""

    train_root: Path
    train_layout: str
    test_root: Path
    eval_root: Path | None


@dataclasses.dataclass(frozen=True)
class OutPaths:
    """The output folder's rooms: paths, or URIs where ``out`` is one."""

    root: Path | str

    @property
    def runs(self) -> Path | str:
        return storage.join(self.root, "runs")

    @property
    def flow_cache(self) -> Path | str:
        return storage.join(self.root, "flow_cache")

    @property
    def labels(self) -> Path | str:
        return storage.join(self.root, "labels")

    def predictions(self, model: str) -> Path | str:
        return storage.join(self.root, "predictions", model)

    def figures(self, model: str | None = None) -> Path | str:
        return storage.join(self.root, "figures", *([model] if model else []))

    @property
    def results(self) -> Path | str:
        return storage.join(self.root, "results.json")

    def file(self, name: str) -> Path | str:
        return storage.join(self.root, name)


def data_paths(pipeline: PipelineConfig) -> DataPaths:
    """Find the layouts in ``pipeline.data`` (see :mod:`jobs.config`)."""
    data = Path(pipeline.data).resolve()
    if not data.is_dir():
        raise MissingFileError(data, "the data folder given as data")
    nested = data / "dtu_train"
    if nested.is_dir():
        if detect_layout(nested) != "dtu_train":
            raise DatasetFormatError(nested, "the DTU training layout (a Cameras/ folder)", found="no Cameras/ folder")
        train_root, layout = nested, "dtu_train"
    elif detect_layout(data) == "dtu_train":
        train_root, layout = data, "dtu_train"
    else:
        train_root, layout = (data / "test" if (data / "test").is_dir() else data), "test"
    test_root = data / "test" if (data / "test").is_dir() else (data if layout == "test" else None)
    if test_root is None:
        raise DatasetFormatError(data, "a test/ folder (test layout) to evaluate on, or a folder in the test layout")
    eval_root = data / "eval" if (data / "eval" / "ObsMask").is_dir() else None
    return DataPaths(train_root, layout, test_root, eval_root)


def has_ground_truth(pipeline: PipelineConfig) -> bool:
    """Does the training set have GT depth (the supervised reference and the flow
    stage's EPE need it)?"""
    paths = data_paths(pipeline)
    if paths.train_layout == "dtu_train":
        return (paths.train_root / "Depths").is_dir()
    return any(paths.train_root.glob("*/depth_gt"))


def fixed_light(paths: DataPaths) -> dict:
    """Dataset overrides for one fixed lighting of the training set: DTU's standard
    light where it exists, else the lowest on disk; none for the test layout."""
    if paths.train_layout != "dtu_train":
        return {}
    return {"light": DTUTrainLayout(paths.train_root).standard_light()}


def out_paths(pipeline: PipelineConfig) -> OutPaths:
    """The output folder's rooms. ``out`` is a folder (shared storage on a cluster) or
    a URI of any filesystem pyarrow knows (``s3://bucket/run``): checkpoints, flow
    cache, label set, predictions, clouds, figures and records all go there."""
    return OutPaths(storage.absolute(pipeline.out))


def tracking_uri(pipeline: PipelineConfig) -> str:
    """The config's ``mlflow_uri``, else the environment's ``MLFLOW_TRACKING_URI`` (on a
    cluster, its tracking server: ``umvs cluster up`` and the cluster manifests set it on
    every node), else the SQLite store under a local ``out``.

    Raises:
        ConfigError: ``out`` is a URI and no tracking store is named (SQLite needs a
            local file).
    """
    import os

    given = pipeline.mlflow_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if given:
        return given
    root = out_paths(pipeline).root
    if storage.is_uri(root):
        raise ConfigError(
            "mlflow_uri",
            f"a tracking URI (a server's http://…, or sqlite:///<local file>) where out is a URI ({root}): the default"
            " SQLite store needs a local folder; or set MLFLOW_TRACKING_URI",
        )
    return local_tracking_uri(root)


def run_name(pipeline: PipelineConfig, step: str) -> str:
    return f"{pipeline.name}-{step}"


def stage_config(pipeline: PipelineConfig, stage: str, *, parent_run_id: str | None = None, **changes: Any) -> TrainConfig:
    """The preset's TrainConfig for ``stage`` with the pipeline's data, outputs,
    resources and overrides, plus ``changes``."""
    paths = data_paths(pipeline)
    base = preset(pipeline.preset, stage)
    train, val, test = stage_datasets(pipeline, base.data, paths)
    resources = pipeline.resources_for(stage)
    config = dataclasses.replace(
        base,
        data=dataclasses.replace(base.data, train=train, val=val, test=test),
        runtime=dataclasses.replace(
            base.runtime,
            name=run_name(pipeline, stage),
            storage=str(out_paths(pipeline).runs),
            workers=resources.workers,
            gpus_per_worker=resources.gpus,
            cpus_per_worker=resources.cpus,
            mlflow_uri=tracking_uri(pipeline),
            experiment=pipeline.experiment,
            parent_run_id=parent_run_id,
        ),
    )
    overrides = pipeline.stage_overrides(stage)
    if overrides:
        config = replace(config, **overrides)
    return replace(config, **changes) if changes else config


def stage_datasets(pipeline: PipelineConfig, data, paths: DataPaths) -> tuple:
    """The preset's training, validation and evaluation sets on the pipeline's data
    folder, with its scan lists.

    Validation in the training layout (the DTU presets' ``val.txt``) reads the
    training folder; without one, the test folder with every scan it holds.
    """
    train = replace(data.train, root=str(paths.train_root), layout=paths.train_layout)
    if paths.train_layout == "test":
        train = replace(train, light=DTU_STANDARD_LIGHT)  # the test layout has one image per view
    val = data.val
    if val is not None and val.layout == "dtu_train" and paths.train_layout == "dtu_train":
        val = replace(val, root=str(paths.train_root), **fixed_light(paths))
    elif val is not None:
        val = replace(val, root=str(paths.test_root), layout="test", scan_list=val.scan_list if val.layout == "test" else None)
    test = replace(data.test or data.val or data.train, root=str(paths.test_root), layout="test")
    lists = {"train": pipeline.train_list, "val": pipeline.val_list, "test": pipeline.test_list}
    train, val, test = (_with_list(config, lists[split]) for config, split in ((train, "train"), (val, "val"), (test, "test")))
    return train, val, test


def _with_list(config, scan_list: str | None):
    if config is None or scan_list is None:
        return config
    if scan_list == ALL_SCANS:
        return replace(config, scans=None, scan_list=None)
    return replace(config, scans=None, scan_list=str(Path(scan_list).resolve()))


def flow_cache_changes(pipeline: PipelineConfig, stage: str) -> dict:
    """The TrainConfig changes that give ``stage`` the pipeline's flow cache for L_fc.

    Raises:
        MissingFileError: the stage's loss has L_fc (λ > 0) and no flow cache exists
            (run the ``flow`` step first, or set ``lambda_fc: 0``).
    """
    from jobs.config import uses_flow_depth
    from umvs.io.flowcache import FlowCache

    cache = out_paths(pipeline).flow_cache
    manifest = FlowCache(cache).manifest_path
    if storage.is_file(manifest):
        return {"data": {"flow_cache": str(cache)}}
    if uses_flow_depth(pipeline.stage_configs()[stage]):
        raise MissingFileError(
            manifest,
            f"the flow cache of the flow step for the L_fc of {stage} (or lambda_fc: 0 in the config to train without it)",
        )
    return {}


def write_json(path: Path | str, content: dict) -> Path | str:
    """``content`` as indented JSON at ``path`` (a file or a URI), atomically."""
    return storage.write_bytes(path, json.dumps(content, indent=2, sort_keys=True, default=str).encode("utf-8"))


def read_json(path: Path | str) -> dict:
    """The JSON object at ``path`` (a file or a URI); ``{}`` where there is none."""
    try:
        raw = storage.read_bytes(path)
    except FileNotFoundError:
        return {}
    try:
        content = json.loads(raw)
    except ValueError as exc:
        raise DatasetFormatError(path, "a JSON object (a step record the pipeline wrote)", found=str(exc)) from None
    if not isinstance(content, dict):
        raise DatasetFormatError(path, "a JSON object (a step record the pipeline wrote)", found=type(content).__name__)
    return content


def job_parser(description: str) -> argparse.ArgumentParser:
    """``--config``, ``--data``, ``--out``, ``--workers``, ``--address`` for every job."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", default="tiny_cpu", help="pipeline YAML, or a name in jobs/configs/ (default: %(default)s)")
    parser.add_argument("--data", default=None, help="override the data folder")
    parser.add_argument("--out", default=None, help="override the output folder")
    parser.add_argument("--workers", type=int, default=None, help="override Ray Train workers per stage")
    parser.add_argument("--gpus-per-worker", type=float, default=None, help="override GPUs per Ray Train worker")
    parser.add_argument("--lambda-fc", type=float, default=None, help="λ of L_fc (0: train without RGB2Flow flows)")
    for split in ("train", "val", "test"):
        parser.add_argument(
            f"--{split}-list", default=None, metavar="FILE", help=f"scan list of the {split} set ('all': every scan on disk)"
        )
    parser.add_argument("--address", default=None, help="Ray cluster address (default: local Ray, or RAY_ADDRESS)")
    add_set_argument(parser)
    add_verbosity_arguments(parser)
    return parser


def add_verbosity_arguments(parser: argparse.ArgumentParser, *, inherited: bool = False) -> None:
    """``-v`` / ``-q`` into ``args.verbose`` (:data:`umvs.progress.VERBOSE`, ``QUIET``;
    ``NORMAL`` by default). ``inherited``: a subcommand's copy, which leaves the value of
    the command's own flag where it is not given (``umvs -q train`` and ``umvs train
    -q`` both work)."""
    from umvs.progress import NORMAL, QUIET, VERBOSE

    default = argparse.SUPPRESS if inherited else NORMAL
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "-v",
        "--verbose",
        action="store_const",
        const=VERBOSE,
        default=default,
        help="log every step's details (INFO lines of every module)",
    )
    group.add_argument(
        "-q", "--quiet", action="store_const", dest="verbose", const=QUIET, default=default, help="warnings and errors only: no progress"
    )


def add_verbosity_to_subcommands(parser: argparse.ArgumentParser) -> None:
    """:func:`add_verbosity_arguments` (inherited) on every subcommand of ``parser``,
    at every depth, that has no ``-v`` / ``-q`` of its own."""
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        for sub in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
            if not any(option in ("-v", "-q") for sub_action in sub._actions for option in sub_action.option_strings):
                add_verbosity_arguments(sub, inherited=True)
            add_verbosity_to_subcommands(sub)


def add_set_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change one config key, dotted as in the YAML (repeatable), e.g. --set stages.pretrain.optim.lr=5e-4",
    )


def run_main(description: str, run, argv=None, *, checkpoint: tuple[str, str] | None = None) -> int:
    """The whole ``main()`` of a job: parse the common options, then
    ``run(pipeline, address=...)``; with ``checkpoint = (flag, help)`` the job also
    takes a required checkpoint and runs ``run(pipeline, that, address=...)``."""
    parser = job_parser(description)
    if checkpoint is not None:
        parser.add_argument(checkpoint[0], required=True, dest="checkpoint", help=checkpoint[1])
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    given = (args.checkpoint,) if checkpoint is not None else ()
    previous = signal.signal(signal.SIGTERM, interrupt)  # `ray job stop` sends SIGTERM: runs end KILLED
    try:
        run(pipeline_from_args(args), *given, address=args.address)
    except UMVSError as exc:  # bad input: one line and status 2, as from `umvs`
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def interrupt(signum: int, frame: Any) -> None:
    """A SIGTERM handler that unwinds like Ctrl-C, so that ``finally`` blocks close
    MLflow runs (KILLED) and remove temp files."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def pipeline_from_args(args: argparse.Namespace) -> PipelineConfig:
    pipeline = load_pipeline_config(args.config)
    if getattr(args, "set", None):
        pipeline = replace(pipeline, **parse_settings(args.set))
        pipeline.stage_configs()  # every stage override checked now, naming its key
    given = {
        "data": args.data,
        "out": args.out,
        "workers": args.workers,
        "gpus_per_worker": args.gpus_per_worker,
        "lambda_fc": getattr(args, "lambda_fc", None),
    }
    given.update({f"{split}_list": getattr(args, f"{split}_list", None) for split in ("train", "val", "test")})
    changes = {k: v for k, v in given.items() if v is not None}
    return replace(pipeline, **changes) if changes else pipeline


def setup_logging(verbose: int | bool) -> None:
    """The driver's logging at ``verbose`` (``args.verbose`` of
    :func:`add_verbosity_arguments`: -1 quiet, 0 normal, 1 verbose; see
    :func:`umvs.progress.configure_logging`)."""
    from umvs.progress import configure_logging

    configure_logging(int(verbose))


def config_params(pipeline: PipelineConfig) -> dict:
    return to_dict(pipeline)
