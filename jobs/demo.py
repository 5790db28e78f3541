"""The main job: the whole U-MVS chain on the embedded default.

It generates the synthetic scenes (exact ground truth, nothing to download) unless
they are already there, then runs :mod:`jobs.pipeline` — RGB2Flow, self-supervised
pre-training, MC-Dropout pseudo-labels, post-training, the supervised reference,
fusion and evaluation — on a local Ray cluster with a local MLflow store, and prints
the comparison table and how to open MLflow.

    umvs demo                       # what `make demo` runs (tiny_cpu)
    umvs demo --preset micro        # a one-minute smoke run
    umvs demo --data PATH           # the same chain on your own data (test layout)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from jobs import pipeline as pipeline_job
from jobs.config import PipelineConfig, load_pipeline_config, parse_settings
from umvs.config import replace, to_dict
from umvs.data import synthetic
from umvs.data.config import AugmentConfig
from umvs.train.config import STAGES
from umvs.train.tracking import viewing_hint

#: The file ``synthetic.generate`` writes beside the layouts, with its config inside.
SUMMARY_FILE = "synthetic.json"

#: Largest (width, height) of a user's images in ``umvs demo --data`` (DTU's training size).
USER_DATA_MAX_SIZE = (640, 512)
#: Largest (width, height) at which pre- and post-training read a user's images (the
#: pseudo labels and the flow cache follow): half :data:`USER_DATA_MAX_SIZE`'s sides, a
#: quarter of a step's time, so the demo's budget buys three times the pre-training
#: steps. Evaluation still reads them at :data:`USER_DATA_MAX_SIZE` (MVSNet, fully
#: convolutional, is trained at 640x512 and tested at 1600x1200). 90 half-size steps
#: covered 95 % of the real DTU scan's masks where 30 full-size ones covered 87 %, in
#: about the same time, and the MC-Dropout uncertainty then ranks the depths
#: (bench/RESULTS.md, #14).
USER_DATA_TRAIN_SIZE = (320, 256)
#: Pre-training's epochs on a user's images: three times the preset's 3, at
#: :data:`USER_DATA_TRAIN_SIZE`.
USER_DATA_PRETRAIN_EPOCHS = 9
#: Post-training's learning rate on a user's images: where pre-training's schedule
#: ended (1e-3 halved every 2 epochs: 6e-5 after 9), not the 1e-3 it starts from, which
#: undid the longer pre-training's gains (bench/RESULTS.md, #14).
USER_DATA_POSTTRAIN_LR = 1e-4
#: RGB2Flow's ``image_scale`` on a user's images: stage 0 and the flow cache at half
#: their size take about a quarter of the time (a 640x480 step was 16 s here), which
#: buys the flow stage more steps in the demo's budget.
USER_DATA_FLOW_SCALE = 0.5
#: RGB2Flow's start on a user's images: from scratch, not the synthetic prior the
#: preset's flow stage fine-tunes (``shipped:rgb2flow_synthetic``): with it the dino's
#: cloud lost most of its points, while DTU's gained coverage (bench/RESULTS.md, #14).
USER_DATA_FLOW_INIT = None
#: Post-training's input augmentation on a user's images: the paper's (colour, gamma,
#: noise and masked rectangles, :class:`umvs.data.config.AugmentConfig`'s defaults),
#: where the synthetic preset has none. On the three real sets it made the post-trained
#: cloud more accurate and DTU's more complete too; on the synthetic scenes it cost
#: completeness (bench/RESULTS.md, #14).
USER_DATA_POSTTRAIN_AUGMENT = to_dict(AugmentConfig())

#: Demo presets, the ``--preset`` of ``umvs demo``: each names a synthetic-data preset
#: (:data:`umvs.data.synthetic.PRESETS`, the scenes generated) and a pipeline config in
#: ``jobs/configs/`` (which names its training preset, :func:`umvs.train.config.preset`).
#: demo preset -> (synthetic preset, pipeline config).
DEMO_PRESETS = {"default": ("default", "tiny_cpu"), "micro": ("micro", "micro")}


def run(
    out_dir: Path,
    preset: str = "default",
    data: str | None = None,
    workers: int | None = None,
    address: str | None = None,
    settings: Sequence[str] = (),
) -> dict:
    """Run the demo; returns the pipeline's outcome plus ``table`` (the printed table).
    ``settings``: ``--set KEY=VALUE`` changes to the preset's pipeline config."""
    out_dir = Path(out_dir)
    if data is None:
        data_dir = out_dir / "data"
        summary = ensure_synthetic(synthetic.preset(DEMO_PRESETS[preset][0]), data_dir)
        print(synthetic.summarize(summary), flush=True)
    else:
        data_dir = Path(data)
        print(f"running the U-MVS chain on {data_dir}", flush=True)
    pipeline = demo_pipeline(out_dir, data_dir, preset, user_data=data is not None, workers=workers, settings=settings)
    if data is not None:
        print(describe_data(pipeline), flush=True)
    outcome = pipeline_job.run(pipeline, address=address)
    table = pipeline_job.final_table(outcome)
    print()
    print(table)
    print()
    print(f"demo finished in {outcome['seconds']:.0f}s. Compare the runs in MLflow:")
    print(f"  {viewing_hint(outcome['tracking_uri'])}")
    return {**outcome, "table": table}


def demo_pipeline(
    out_dir: Path, data_dir: Path, preset: str = "default", *, user_data: bool, workers: int | None = None, settings: Sequence[str] = ()
) -> PipelineConfig:
    """The pipeline config the demo runs: the preset's on ``data_dir`` with its outputs
    under ``out_dir/pipeline``, then ``settings``. A user's images (``user_data``) keep
    their size up to :data:`USER_DATA_MAX_SIZE` in validation and evaluation (the
    synthetic preset's 160x128 would squash a 4:3 photo into a few dozen depth pixels)
    and in RGB2Flow's training, which runs on them at :data:`USER_DATA_FLOW_SCALE`, from
    :data:`USER_DATA_FLOW_INIT`; pre- and post-training read them at up to
    :data:`USER_DATA_TRAIN_SIZE`, pre-training for :data:`USER_DATA_PRETRAIN_EPOCHS`
    epochs, and post-training augments them (:data:`USER_DATA_POSTTRAIN_AUGMENT`) at
    :data:`USER_DATA_POSTTRAIN_LR`."""
    pipeline = load_pipeline_config(DEMO_PRESETS[preset][1])
    if user_data:
        size = {"max_size": list(USER_DATA_MAX_SIZE)}
        stages: dict = {stage: {"data": {split: dict(size) for split in ("train", "val", "test")}} for stage in STAGES}
        stages["flow"].update(model={"flow": {"image_scale": USER_DATA_FLOW_SCALE}}, init_checkpoint=USER_DATA_FLOW_INIT)
        for stage in ("pretrain", "posttrain"):
            stages[stage]["data"]["train"] = {"max_size": list(USER_DATA_TRAIN_SIZE)}
        stages["pretrain"]["schedule"] = {"epochs": USER_DATA_PRETRAIN_EPOCHS}
        stages["posttrain"].update(loss={"augment": dict(USER_DATA_POSTTRAIN_AUGMENT)}, optim={"lr": USER_DATA_POSTTRAIN_LR})
        pipeline = replace(pipeline, stages=stages)
    if settings:  # after the demo's own changes, so that a user's --set wins
        pipeline = replace(pipeline, **parse_settings(list(settings)))
        pipeline.stage_configs()  # every stage override checked now, naming its key
    changes: dict = {"data": str(data_dir.resolve()), "out": str((out_dir / "pipeline").resolve())}
    if workers is not None:
        changes["workers"] = workers
    return replace(pipeline, **changes)


def describe_data(pipeline: PipelineConfig) -> str:
    """What the chain does with a user's test-layout images, one line per scan: its
    views, their size on disk and the sizes the stages read them at, the depth range of
    its cameras (their units), and whether object masks score the clouds."""
    from jobs.common import data_paths, stage_config
    from umvs.data.datasets import target_size
    from umvs.io.cams import read_cam
    from umvs.io.images import header_size
    from umvs.io.layouts import TestLayout

    layout = TestLayout(data_paths(pipeline).test_root)
    data = stage_config(pipeline, "pretrain").data
    test, train = data.test, data.train
    lines = []
    for scan in layout.scenes():
        views = layout.views(scan)
        if not views:
            continue
        native = header_size(layout.image(scan, views[0]))
        used, trained = target_size(native, test), target_size(native, train)
        training = "" if trained == used else f" ({trained[1]}x{trained[0]} in training)"
        cameras = [read_cam(layout.cam(scan, view)) for view in views]
        near, far = min(c.depth_min for c in cameras), max(c.depth_max for c in cameras)
        masks = all(layout.object_mask(scan, view).is_file() for view in views)
        lines.append(
            f"  {scan}: {len(views)} views, {native[1]}x{native[0]} images read at {used[1]}x{used[0]}{training},"
            f" depth {near:.4g}..{far:.4g}, {'object masks (scoring only)' if masks else 'no object masks'}"
        )
    augment = stage_config(pipeline, "posttrain").loss.augment
    return "\n".join([f"data: {layout.root} ({len(lines)} scan(s))", *lines, f"post-training {describe_augment(augment)}"])


def describe_augment(augment: AugmentConfig) -> str:
    """What post-training does to its input images, in words."""
    ops = [
        f"{name} x{1 - value:g}..{1 + value:g}"
        for name in ("brightness", "contrast", "saturation")
        if (value := getattr(augment, name)) > 0
    ]
    if augment.gamma_range != (1.0, 1.0):
        ops.append(f"gamma {augment.gamma_range[0]:g}..{augment.gamma_range[1]:g}")
    if augment.noise_std > 0:
        ops.append(f"noise std {augment.noise_std:g}")
    if augment.mask_probability > 0:
        ops.append(f"a masked rectangle in {augment.mask_probability:.0%} of the views")
    return "augments the images: " + ", ".join(ops) if ops else "reads the images as they are (no augmentation)"


def ensure_synthetic(config, data_dir: Path) -> dict:
    """Generate the dataset unless ``data_dir`` already holds one with this config."""
    summary_path = data_dir / SUMMARY_FILE
    if summary_path.is_file():
        existing = json.loads(summary_path.read_text())
        if existing.get("config") == to_dict(config):
            return {**existing, "root": str(data_dir)}
    return synthetic.generate(config, data_dir, progress=True)


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/demo")
    parser.add_argument("--preset", default="default", choices=sorted(DEMO_PRESETS))
    parser.add_argument("--data", default=None)
    args = parser.parse_args()
    run(Path(args.out), args.preset, args.data)


if __name__ == "__main__":
    _main()
