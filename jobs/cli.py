"""The ``umvs`` command: parse arguments, call the job, print what came out.

Every subcommand is a thin shell over a function in ``umvs`` or ``jobs``; errors of
the project's own family (:class:`umvs.errors.UMVSError`) are printed as one line and
exit with status 2, so a bad input never shows a traceback.
"""

from __future__ import annotations

import argparse
import errno
import json
import signal
import sys
import threading
from pathlib import Path

from jobs.common import add_set_argument, add_verbosity_arguments, add_verbosity_to_subcommands, interrupt, setup_logging
from umvs.errors import ConfigError, UMVSError
from umvs.train.config import FLOW_DEPTH_STAGES, STAGES

#: Where the embedded demo writes everything, relative to the current folder.
DEFAULT_DEMO_DIR = "outputs/demo"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    if not hasattr(args, "handler"):
        parser.print_help()
        return 1
    main_thread = threading.current_thread() is threading.main_thread()
    # SIGTERM unwinds like Ctrl-C: MLflow runs end KILLED, temp files are removed.
    previous = signal.signal(signal.SIGTERM, interrupt) if main_thread else None
    try:
        return int(args.handler(args) or 0)
    except UMVSError as exc:
        print(f"umvs {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"umvs {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # an output the atomic writers don't cover (a run folder, a log)
        if exc.errno not in _USER_ERRNOS:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"umvs {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


#: OS errors a user causes (and fixes) by the paths they give.
_USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENOENT}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="umvs", description="U-MVS: self-supervised multi-view stereo with uncertainty.")
    add_verbosity_arguments(parser)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    synth = commands.add_parser("synth", help="generate synthetic scenes with exact ground truth")
    synth.add_argument("--out", required=True, help="output folder (dtu_train/, test/, eval/ are written inside)")
    synth.add_argument("--preset", default="default", help="micro, default or dtu_like (default: %(default)s)")
    synth.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    synth.add_argument("--scenes", type=int, default=None, help="override the number of scenes")
    synth.add_argument("--json", action="store_true", help="print the summary as JSON")
    synth.set_defaults(handler=_synth)

    importer = commands.add_parser("import", help="import another data set's cameras into the test layout")
    kinds = importer.add_subparsers(dest="kind", metavar="KIND", required=True)
    middlebury = kinds.add_parser("middlebury", help="Middlebury *_par.txt (bounding box from README.txt)")
    middlebury.add_argument("source", help="the *_par.txt file or its folder")
    middlebury.add_argument("out", help="output folder (the scene is written inside)")
    middlebury.add_argument("--world-scale", type=float, default=1000.0, help="world unit multiplier (default 1000: metres to millimetres)")
    colmap = kinds.add_parser("colmap", help="COLMAP text sparse model (cameras.txt, images.txt, points3D.txt)")
    colmap.add_argument("source", help="the sparse model folder")
    colmap.add_argument("images", help="the folder of (undistorted) images")
    colmap.add_argument("out", help="output folder")
    colmap.add_argument("--world-scale", type=float, default=1.0, help="world unit multiplier (default: %(default)s)")
    neus = kinds.add_parser("neus", help="IDR/NeuS case folder with cameras_sphere.npz and image/")
    neus.add_argument("source", help="the case folder")
    neus.add_argument("out", help="output folder")
    neus.add_argument("--frame", choices=["world", "normalized"], default="world", help="cameras in DTU's world frame or the unit sphere's")
    neus.add_argument("--world-scale", type=float, default=1.0, help="world unit multiplier (default: %(default)s)")
    for sub in (middlebury, colmap, neus):
        sub.add_argument("--scene", default=None, help="scene name (default: from the source folder)")
        sub.add_argument(
            "--bbox",
            type=float,
            nargs=6,
            default=None,
            metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
            help="the object's bounding box in world units (default: from the source, else the sparse points)",
        )
        sub.add_argument("--sources", type=int, default=10, help="source views per reference in pair.txt")
        sub.add_argument("--depths", type=int, default=192, help="depth_num written to the cam files")
        sub.add_argument("--overwrite", action="store_true", help="replace the scene if it was imported before")
    importer.set_defaults(handler=_import)

    demo = commands.add_parser("demo", help="run the whole U-MVS chain on the embedded synthetic dataset (or --data)")
    demo.add_argument("--out", default=DEFAULT_DEMO_DIR, help="output folder (default: %(default)s)")
    demo.add_argument("--preset", default="default", choices=["default", "micro"], help="default: the tiny_cpu chain; micro: a smoke run")
    demo.add_argument("--data", default=None, help="run on your own data (test layout, e.g. from `umvs import`)")
    demo.add_argument("--workers", type=int, default=None, help="Ray Train workers per stage (default: the config's)")
    demo.add_argument("--address", default=None, help="an existing Ray cluster (default: a local one)")
    add_set_argument(demo)
    demo.set_defaults(handler=_demo)

    trainer = commands.add_parser("train", help="train one stage on Ray Train (DDP), tracked in MLflow")
    trainer.add_argument("--stage", required=True, choices=STAGES, help="the stage to train")
    trainer.add_argument("--config", default="tiny_cpu", help="pipeline YAML or a name in jobs/configs/ (default: %(default)s)")
    trainer.add_argument("--data", default=None, help="override the data folder")
    trainer.add_argument("--out", default=None, help="override the output folder (runs/, MLflow store)")
    trainer.add_argument("--workers", type=int, default=None, help="Ray Train workers (0: one process, no Ray)")
    trainer.add_argument("--gpus-per-worker", type=float, default=None, help="GPUs per Ray Train worker (default: the config's)")
    trainer.add_argument("--lambda-fc", type=float, default=None, help="λ of L_fc (0: L_pc only, no flows needed)")
    for split in ("train", "val"):
        trainer.add_argument(
            f"--{split}-list", default=None, metavar="FILE", help=f"scan list of the {split} set ('all': every scan on disk)"
        )
    trainer.add_argument("--resume", default=None, metavar="NAME", help="continue the run NAME from its last checkpoint")
    trainer.add_argument("--init", default=None, help="start from this checkpoint (posttrain: the stage-1 model)")
    trainer.add_argument("--flow-cache", default=None, help="pretrain: the flow cache folder")
    trainer.add_argument("--flow-checkpoint", default=None, help="pretrain: the RGB2Flow checkpoint (flows on the fly)")
    trainer.add_argument("--labels", default=None, help="posttrain: the pseudo-label set folder")
    trainer.add_argument("--epochs", type=int, default=None, help="override the stage's epochs")
    trainer.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    add_set_argument(trainer)
    trainer.set_defaults(handler=_train)

    from labeling.config import CASCADE_MODES, LabelJobConfig
    from umvs.losses.config import UNCERTAINTY_UNITS

    labeler = commands.add_parser("label", help="MC-Dropout pseudo-labels on Ray Data into a Parquet label set")
    labeler.add_argument("--checkpoint", required=True, help="stage-1 checkpoint: a path, runs:/RUN_ID, a run id or models:/NAME/VERSION")
    labeler.add_argument("--data", required=True, help="dataset folder (DTU training or test layout)")
    labeler.add_argument(
        "--out", required=True, help="label set folder or object-store URI, e.g. s3://bucket/labels (new, or this label set to resume)"
    )
    labeler.add_argument(
        "--workers", type=int, default=LabelJobConfig.workers, help="actors, each loading the model once (0: in this process, no Ray)"
    )
    labeler.add_argument(
        "--gpus-per-worker", type=float, default=LabelJobConfig.gpus_per_worker, help="GPUs per actor (default: %(default)s)"
    )
    labeler.add_argument("--T", type=int, default=LabelJobConfig.T, help="MC-Dropout samples per view (default: %(default)s)")
    labeler.add_argument("--seed", type=int, default=LabelJobConfig.seed, help="seed of the dropout masks (default: %(default)s)")
    labeler.add_argument(
        "--cascade",
        choices=CASCADE_MODES,
        default=LabelJobConfig.cascade,
        help="CasMVSNet: exact sampling of every stage (full) or stage-1 samples refined once (stage1, approximate, faster)",
    )
    labeler.add_argument(
        "--xi", type=float, default=LabelJobConfig.xi, help="ξ of the certain mask exp(-U) > ξ (Eq. 11; default: %(default)s)"
    )
    labeler.add_argument(
        "--uncertainty-unit",
        choices=UNCERTAINTY_UNITS,
        default=LabelJobConfig.uncertainty_unit,
        help="U in the certain mask in squared depth units (the paper's) or squared depth-plane intervals; as the post-training"
        " that reads the set has it (stages.posttrain.loss.self_training.uncertainty_unit; default: %(default)s)",
    )
    labeler.add_argument(
        "--mlflow-uri",
        default=None,
        help="tracking URI (default: MLFLOW_TRACKING_URI, else the SQLite store mlflow.db in the label set's parent folder;"
        " an --out URI needs one)",
    )
    labeler.add_argument("--no-tracking", action="store_true", help="record no MLflow run")
    labeler.add_argument("--address", default=None, help="Ray cluster address (default: a private local Ray)")
    labeler.set_defaults(handler=_label)

    fuse = commands.add_parser("fuse", help="fuse predicted depth maps of one scan into a PLY point cloud")
    fuse.add_argument("--data", required=True, help="the scan's dataset (test layout)")
    fuse.add_argument("--predictions", required=True, help="folder of {scan}/depth_est|confidence/*.pfm")
    fuse.add_argument("--scan", required=True, help="the scan (scene folder name) to fuse")
    fuse.add_argument("--ply", default=None, help="output PLY (default: in the predictions folder)")
    fuse.add_argument("--min-views", type=int, default=3, help="consistent views a pixel needs")
    fuse.add_argument("--confidence", type=float, default=0.8, help="photometric confidence threshold (0: off)")
    fuse.add_argument(
        "--max-drop", type=float, default=1.0, help="the confidence test drops at most this share of a view's pixels (1: no cap)"
    )
    fuse.add_argument(
        "--min-texture", type=float, default=0.0, help="keep pixels whose image contrast (luminance std, 0-1) exceeds this (0: off)"
    )
    fuse.set_defaults(handler=_fuse)

    evaluator = commands.add_parser("eval", help="evaluate models (--model) or score one PLY against DTU files (--ply)")
    evaluator.add_argument("--config", default="tiny_cpu", help="pipeline YAML for --model evaluation")
    evaluator.add_argument("--data", default=None, help="override the test data folder")
    evaluator.add_argument("--out", default=None, help="override the output folder")
    evaluator.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="NAME=CHECKPOINT",
        help="a model to evaluate and its checkpoint (repeatable)",
    )
    evaluator.add_argument(
        "--workers", type=int, default=None, help="0: evaluate in this process; else as Ray tasks (default: the config's workers)"
    )
    evaluator.add_argument("--address", default=None, help="Ray cluster address (default: local Ray, or RAY_ADDRESS)")
    evaluator.add_argument("--ply", default=None, help="a point cloud to score")
    evaluator.add_argument("--scan", default=None, help="with --ply: the scan (number or name)")
    evaluator.add_argument("--eval-root", default=None, help="with --ply: DTU's evaluation folder (ObsMask/, Points/)")
    add_set_argument(evaluator)
    evaluator.set_defaults(handler=_eval)

    viewer = commands.add_parser("view", help="show a PLY point cloud: a window where a display exists, else a PNG")
    viewer.add_argument("ply", nargs="+", help="the cloud; more PLYs are drawn below it by the same cameras (e.g. its error clouds)")
    viewer.add_argument("--out", default=None, help="write the PNG here (default without a display: the first PLY's name with .png)")
    viewer.add_argument("--views", type=int, default=3, help="viewpoints per cloud in the PNG (default: %(default)s)")
    viewer.add_argument("--size", type=_size, default=(320, 240), metavar="WxH", help="pixels of each view (default: 320x240)")
    viewer.add_argument(
        "--renderer",
        choices=["auto", "open3d", "points"],
        default="auto",
        help="open3d's offscreen renderer, projected points (numpy), or auto: open3d where GL works (default: %(default)s)",
    )
    viewer.set_defaults(handler=_view)

    config = commands.add_parser("config", help="show the config a run will use")
    config_commands = config.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = config_commands.add_parser("show", help="print a pipeline config, every stage resolved, as YAML")
    show.add_argument("name", nargs="?", default="tiny_cpu", help="pipeline YAML or a name in jobs/configs/ (default: %(default)s)")
    add_set_argument(show)
    show.set_defaults(handler=_config_show)

    from cluster import local_cli as cluster_local
    from cluster import submit as cluster_submit

    submit = commands.add_parser("submit", help="submit a job to a Ray cluster (Jobs API) and follow its logs")
    cluster_submit.add_arguments(submit)
    submit.set_defaults(handler=cluster_submit.run_from_args)

    cluster = commands.add_parser("cluster", help="a local multi-node Ray cluster (head + worker on this machine)")
    cluster_local.add_arguments(cluster)
    cluster.set_defaults(handler=cluster_local.run_from_args)
    add_verbosity_to_subcommands(parser)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("umvs")
    except PackageNotFoundError:  # run from a checkout that was not installed
        return "0.1.0+checkout"


def _config_show(args: argparse.Namespace) -> int:
    import yaml

    from jobs.common import pipeline_from_args
    from umvs.config import to_dict

    args.config, args.data, args.out, args.workers, args.gpus_per_worker = args.name, None, None, None, None
    pipeline = pipeline_from_args(args)
    resolved = {"pipeline": to_dict(pipeline), "stages": {name: to_dict(stage) for name, stage in pipeline.stage_configs().items()}}
    print(yaml.safe_dump(resolved, sort_keys=False, default_flow_style=False), end="")
    return 0


def _synth(args: argparse.Namespace) -> int:
    from umvs.data import synthetic

    config = synthetic.preset(args.preset, seed=args.seed, num_scenes=args.scenes)
    summary = synthetic.generate(config, args.out, progress=True)
    print(json.dumps(summary, default=str) if args.json else synthetic.summarize(summary))
    return 0


def _import(args: argparse.Namespace) -> int:
    from umvs.io import importers

    common = dict(
        bbox=args.bbox,
        scene=args.scene,
        num_sources=args.sources,
        num_depths=args.depths,
        world_scale=args.world_scale,
        overwrite=args.overwrite,
        progress=True,
    )
    if args.kind == "middlebury":
        summary = importers.import_middlebury(args.source, args.out, **common)
    elif args.kind == "colmap":
        summary = importers.import_colmap(args.source, args.images, args.out, **common)
    else:
        summary = importers.import_neus(args.source, args.out, frame=args.frame, **common)
    print(
        f"imported {summary['num_views']} views into {summary['scene_dir']} "
        f"(depth {summary['depth_min']:.4g} .. {summary['depth_max']:.4g}, "
        f"depth range from {summary['depth_range_method']}, sources by {summary['view_selection']})"
    )
    return 0


def _demo(args: argparse.Namespace) -> int:
    from jobs import demo
    from umvs.io import storage

    if storage.is_uri(args.out):
        raise ConfigError(
            "--out", "a folder: the demo writes its scenes there (python -m jobs.pipeline --data DIR --out URI writes to a store)", args.out
        )
    demo.run(out_dir=Path(args.out), preset=args.preset, data=args.data, workers=args.workers, address=args.address, settings=args.set)
    return 0


def _train(args: argparse.Namespace) -> int:
    import time

    from jobs.common import pipeline_from_args, stage_config
    from jobs.config import uses_flow_depth
    from umvs.train.trainer import train

    pipeline = pipeline_from_args(args)
    changes: dict = {"runtime": {"name": args.resume or f"{pipeline.name}-{args.stage}-{time.strftime('%Y%m%d-%H%M%S')}"}}
    data = {k: v for k, v in {"flow_cache": args.flow_cache, "label_set": args.labels}.items() if v}
    if data:
        changes["data"] = data
    if args.init:
        changes["init_checkpoint"] = args.init
    if args.flow_checkpoint:
        changes["flow_checkpoint"] = args.flow_checkpoint
    if args.epochs:
        changes["schedule"] = {"epochs": args.epochs}
    if args.stage in FLOW_DEPTH_STAGES and not (args.flow_cache or args.flow_checkpoint):
        if uses_flow_depth(pipeline.stage_configs()[args.stage]):
            raise ConfigError(
                "--flow-cache",
                f"a flow cache or --flow-checkpoint for the L_fc of {args.stage} (or --lambda-fc 0 to train without it)",
                None,
            )
    config = stage_config(pipeline, args.stage, **changes)
    print(f"training {args.stage} as run {config.runtime.name} ({config.runtime.workers} workers); storage {config.runtime.storage}")
    result = train(config, address=args.address)
    print(json.dumps({"checkpoint": str(result.checkpoint), "run_id": result.run_id, "metrics": result.metrics}, default=str, indent=2))
    return 0


def _label(args: argparse.Namespace) -> int:
    from jobs.label import label_tracking_uri, tag_label_run
    from labeling.config import LabelJobConfig, LabelTracking
    from labeling.job import run_label_job

    config = LabelJobConfig(
        T=args.T,
        seed=args.seed,
        xi=args.xi,
        uncertainty_unit=args.uncertainty_unit,
        cascade=args.cascade,
        workers=args.workers,
        gpus_per_worker=args.gpus_per_worker,
    )
    uri = None if args.no_tracking else label_tracking_uri(args.out, args.mlflow_uri)
    result = run_label_job(args.checkpoint, args.data, args.out, config, tracking=LabelTracking(uri=uri), address=args.address)
    tag_label_run(uri, result)
    print(json.dumps(result.summary(), default=str, indent=2))
    return 0


def _fuse(args: argparse.Namespace) -> int:
    from umvs.eval.config import FusionConfig
    from umvs.eval.fusion import fuse_scene

    config = FusionConfig(
        min_consistent_views=args.min_views,
        confidence_threshold=args.confidence,
        max_confidence_drop=args.max_drop,
        min_texture=args.min_texture,
        progress=True,
    )
    result = fuse_scene(args.data, args.scan, args.predictions, config, args.ply)
    print(f"{result['num_points']} points written to {result['ply_path']}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    if args.ply:
        from umvs.eval.pointcloud import evaluate_ply

        if not (args.scan and args.eval_root):
            raise UMVSError("umvs eval --ply needs --scan and --eval-root")
        print(json.dumps(evaluate_ply(args.ply, args.scan, args.eval_root), indent=2, default=float))
        return 0
    if not args.model:
        raise UMVSError("umvs eval needs --model NAME=CHECKPOINT (repeatable) or --ply")
    from jobs import evaluate
    from jobs.common import pipeline_from_args

    args.gpus_per_worker = None
    models = {}
    for item in args.model:
        name, sep, checkpoint = item.partition("=")
        if not (sep and name and checkpoint):
            raise ConfigError("--model", "NAME=CHECKPOINT", repr(item))
        models[name] = checkpoint
    print(json.dumps(evaluate.run(pipeline_from_args(args), models, address=args.address), indent=2, default=str))
    return 0


def _size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not (sep and width.isdigit() and height.isdigit() and int(width) > 0 and int(height) > 0):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels (e.g. 320x240), found {text!r}")
    return int(width), int(height)


def _view(args: argparse.Namespace) -> int:
    from umvs.eval.preview import view_clouds

    written = view_clouds(args.ply, args.out, num_views=args.views, size=args.size, renderer=args.renderer)
    if written is not None:
        print(f"preview written to {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
