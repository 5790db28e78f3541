"""Training configs: one frozen dataclass per concern, and the paper's presets.

A :class:`TrainConfig` is the whole description of one training stage. It travels as a
plain dict (YAML, MLflow params, Ray's ``train_loop_config``) and is rebuilt with
:func:`umvs.config.from_dict`, which rejects unknown keys and wrong types naming the
key — in the driver, before any worker starts.

Presets (:func:`preset`; a pipeline YAML names one): ``mvsnet_dtu`` and
``casmvsnet_dtu`` follow the paper and the authors' code, ``tiny_cpu`` is the same
recipe shrunk for a laptop CPU. Nothing here imports torch.

Example:
    >>> cfg = preset("tiny_cpu", "pretrain")
    >>> cfg.stage, cfg.model.name, cfg.optim.lr
    ('pretrain', 'mvsnet', 0.001)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, get_args

from umvs.config import replace
from umvs.data.config import AugmentConfig, DatasetConfig, dtu_scan_list
from umvs.errors import ConfigError
from umvs.losses.config import (
    FlowDepthConfig,
    FlowLossConfig,
    PhotometricConfig,
    SelfTrainingConfig,
    SemiSupervisedConfig,
    SupervisedConfig,
)
from umvs.models.config import CasMVSNetConfig, MVSNetConfig, PWCLiteConfig, stage_scales

#: A training stage: ``flow`` (stage 0, RGB2Flow), ``pretrain`` (stage 1), ``posttrain``
#: (stage 3), and the references ``supervised`` and ``semisupervised``.
Stage = Literal["flow", "pretrain", "posttrain", "supervised", "semisupervised"]
#: The training stages of U-MVS and its references, in the order of the chain.
STAGES: tuple[Stage, ...] = get_args(Stage)
#: The stages that train a depth network (every stage but RGB2Flow's).
DEPTH_STAGES: tuple[Stage, ...] = tuple(stage for stage in STAGES if stage != "flow")
#: The stages whose loss holds λ·L_fc (Eq. 6) where ``loss.use_flow_depth`` is set, and
#: so need flows: a flow cache or an RGB2Flow checkpoint.
FLOW_DEPTH_STAGES: tuple[Stage, ...] = ("pretrain", "posttrain", "semisupervised")


@dataclass(frozen=True)
class DataSection:
    """What a stage reads.

    Attributes:
        val: held-out scenes for validation (GT depth error where GT exists);
            ``None`` skips validation.
        test: the evaluation set (test layout) that ``jobs.evaluate`` scores.
        flow_cache: a flow cache folder (stage 1); ``None`` computes flows on the fly
            with the RGB2Flow model of ``TrainConfig.flow_checkpoint``.
        label_set: the pseudo-label set folder (stage 3).
        loader_workers: DataLoader worker processes per training worker.
    """

    train: DatasetConfig = field(default_factory=DatasetConfig)
    val: DatasetConfig | None = None
    test: DatasetConfig | None = None
    flow_cache: str | None = None
    label_set: str | None = None
    loader_workers: int = 0


#: Adam's learning rate for stage 0 (ARFlow: 2e-4 on KITTI, 4e-4 on Sintel).
FLOW_LR = 3e-4

#: RGB2Flow's outputs during stage 0: each decoded flow scored at its own resolution
#: (PWC-Net's multi-scale loss) rather than ARFlow's ×4-upsampled flows, which gives the
#: coarse flows the wide basin of coarse images (bench/RESULTS.md, "Flow training").
TRAIN_FLOW_UPSAMPLED = False


@dataclass(frozen=True)
class ModelSection:
    """The depth network (stages 1 and 3, references) and the flow network (stage 0)."""

    name: Literal["mvsnet", "casmvsnet"] = "mvsnet"
    mvsnet: MVSNetConfig = field(default_factory=MVSNetConfig)
    casmvsnet: CasMVSNetConfig = field(default_factory=CasMVSNetConfig)
    flow: PWCLiteConfig = field(default_factory=lambda: PWCLiteConfig(upsample=TRAIN_FLOW_UPSAMPLED))

    def backbone_config(self):
        return self.mvsnet if self.name == "mvsnet" else self.casmvsnet


@dataclass(frozen=True)
class LossSection:
    """Every loss's config; each stage uses the ones it needs.

    Attributes:
        use_flow_depth: add λ·L_fc (Eq. 6) to stage 1 (``False``: L_pc only, the
            ablation's row (a)).
        stage_weights: a cascade's per-stage loss weights, coarse to fine
            (cascade-stereo's ``dlossw``); a one-stage backbone ignores them.
    """

    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    flow_depth: FlowDepthConfig = field(default_factory=FlowDepthConfig)
    use_flow_depth: bool = True
    stage_weights: tuple[float, ...] = (0.5, 1.0, 2.0)
    self_training: SelfTrainingConfig = field(default_factory=SelfTrainingConfig)
    supervised: SupervisedConfig = field(default_factory=SupervisedConfig)
    semi: SemiSupervisedConfig = field(default_factory=SemiSupervisedConfig)
    flow: FlowLossConfig = field(default_factory=FlowLossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass(frozen=True)
class OptimSection:
    """Adam with a step schedule (the paper: lr 1e-3, ×0.5 every 2 epochs)."""

    lr: float = 1e-3
    lr_decay: float = 0.5
    lr_decay_every: int = 2
    weight_decay: float = 0.0
    grad_clip: float | None = None

    def __post_init__(self):
        if self.lr <= 0:
            raise ConfigError("lr", "a positive number", self.lr)
        if not 0 < self.lr_decay <= 1:
            raise ConfigError("lr_decay", "a factor in (0, 1]", self.lr_decay)
        if self.lr_decay_every < 1:
            raise ConfigError("lr_decay_every", "a positive number of epochs", self.lr_decay_every)


@dataclass(frozen=True)
class ScheduleSection:
    """How long and how often.

    Attributes:
        epochs: total epochs (resume continues up to this).
        batch_size: samples per worker per step.
        max_steps_per_epoch: cut epochs short (tiny runs, benchmarks); ``None``: all.
        log_every: steps between metric logs.
        val_max_batches: validation batches per epoch; ``None``: all.
        image_every: epochs between depth/uncertainty/error PNGs.
        bn_recalibration_batches: after the last epoch's steps, BatchNorm's running
            statistics are recomputed for the final weights over this many training
            batches per worker, un-augmented (:mod:`umvs.train.batchnorm`), before
            validation and the checkpoint; 0 (the paper's): the training's running
            average is kept.
    """

    epochs: int = 10
    batch_size: int = 1
    max_steps_per_epoch: int | None = None
    log_every: int = 10
    val_max_batches: int | None = None
    image_every: int = 1
    bn_recalibration_batches: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size", "log_every", "image_every"):
            if getattr(self, name) < 1:
                raise ConfigError(name, "a positive integer", getattr(self, name))
        if self.bn_recalibration_batches < 0:
            raise ConfigError("bn_recalibration_batches", "an integer >= 0", self.bn_recalibration_batches)


@dataclass(frozen=True)
class RuntimeSection:
    """Where and on what the stage runs.

    Attributes:
        name: the run's stable name: resume continues the run of the same name.
        storage: the folder (or object-store URI on a cluster) that holds checkpoints
            of every run; shared by all nodes.
        workers: Ray Train workers (0: one process, no Ray).
        gpus_per_worker, cpus_per_worker: resources of each worker.
        max_failures: worker-group restarts from the last checkpoint before giving up
            (Ray Train; the presets: 1 on one machine, 3 on a cluster).
        num_to_keep: checkpoints kept per run.
        seed: base seed; each worker adds its rank.
        amp: mixed precision on GPU (ignored on CPU).
        threads_per_worker: torch intra-op threads per worker (0: torch's default).
        mlflow_uri: tracking URI (``sqlite:////abs/mlflow.db`` or a server);
            ``None``: no tracking.
        experiment: MLflow experiment name.
        parent_run_id: MLflow run to nest under (the pipeline's parent run).
        tags: extra MLflow tags (e.g. the lineage: flow run → stage-1 run → label set).
        crash_at_step: fault injection for tests: worker rank 1 (rank 0 with one
            worker) exits at this global step, once per ``storage``/``name``.
        resume_from: a checkpoint folder to resume from when the runtime has none of
            its own (Ray Train's run state lost, but the run folder intact).
    """

    name: str = "umvs"
    storage: str = "outputs/runs"
    workers: int = 1
    gpus_per_worker: float = 0.0
    cpus_per_worker: float = 1.0
    max_failures: int = 0
    num_to_keep: int = 2
    seed: int = 0
    amp: bool = True
    threads_per_worker: int = 0
    mlflow_uri: str | None = None
    experiment: str = "umvs"
    parent_run_id: str | None = None
    tags: dict = field(default_factory=dict)
    crash_at_step: int | None = None
    resume_from: str | None = None

    def __post_init__(self):
        if self.workers < 0:
            raise ConfigError("workers", "a non-negative integer", self.workers)
        if self.num_to_keep < 1:
            raise ConfigError("num_to_keep", "a positive integer", self.num_to_keep)
        if not self.name or "/" in self.name:
            raise ConfigError("name", "a non-empty run name without '/'", repr(self.name))


@dataclass(frozen=True)
class TrainConfig:
    """One training stage, whole.

    Attributes:
        stage: ``flow`` (stage 0, RGB2Flow), ``pretrain`` (stage 1, L'_ssp),
            ``posttrain`` (stage 3, L_uc), ``supervised`` or ``semisupervised``.
        init_checkpoint: weights to start from (stage 3 starts from stage 1's model; the
            demo's stage 0 from shipped:rgb2flow_synthetic), any spec of load_model.
        flow_checkpoint: the RGB2Flow model for on-the-fly flows in stage 1.
    """

    stage: Stage = "pretrain"
    data: DataSection = field(default_factory=DataSection)
    model: ModelSection = field(default_factory=ModelSection)
    loss: LossSection = field(default_factory=LossSection)
    optim: OptimSection = field(default_factory=OptimSection)
    schedule: ScheduleSection = field(default_factory=ScheduleSection)
    runtime: RuntimeSection = field(default_factory=RuntimeSection)
    init_checkpoint: str | None = None
    flow_checkpoint: str | None = None

    def __post_init__(self):
        stages = len(stage_scales(self.model.name))
        if stages > 1 and len(self.loss.stage_weights) != stages:
            raise ConfigError("loss.stage_weights", f"{stages} weights, one per stage of {self.model.name}", list(self.loss.stage_weights))


def preset(name: str, stage: str = "pretrain", **changes) -> TrainConfig:
    """A named preset for one stage, with ``changes`` merged in (checked strictly).

    Args:
        name: ``mvsnet_dtu``, ``casmvsnet_dtu`` or ``tiny_cpu``.
        stage: one of :data:`STAGES`.
    """
    if name not in _PRESETS:
        raise ConfigError("preset", "one of " + ", ".join(sorted(_PRESETS)), repr(name))
    if stage not in STAGES:
        raise ConfigError("stage", "one of " + ", ".join(STAGES), repr(stage))
    config = dataclasses.replace(_PRESETS[name](stage), stage=stage)
    if stage == "flow":
        # ARFlow trains PWC-Lite at a constant learning rate (the halving is the depth
        # networks' schedule).
        config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, lr=FLOW_LR, lr_decay=1.0))
    return replace(config, **changes) if changes else config


#: Worker-group restarts of a stage: a cluster loses nodes and networks more often
#: than one machine loses a process.
CLUSTER_MAX_FAILURES, LOCAL_MAX_FAILURES = 3, 1


def _dtu_data(num_stages: int) -> DataSection:
    """MVSNet's DTU split (``lists/dtu/``), so that no evaluation scan is trained on: 7
    views and 1.06× the cam files' depth interval for training, 5 views for validation
    and for the evaluation of the test layout (images up to 1600×1200)."""
    return DataSection(
        train=DatasetConfig(
            layout="dtu_train",
            scan_list=dtu_scan_list("train"),
            num_views=7,
            num_depths=192,
            interval_scale=1.06,
            light="random",
            num_stages=num_stages,
        ),
        val=DatasetConfig(
            layout="dtu_train", scan_list=dtu_scan_list("val"), num_views=5, num_depths=192, interval_scale=1.06, num_stages=num_stages
        ),
        test=DatasetConfig(
            layout="test",
            scan_list=dtu_scan_list("test"),
            num_views=5,
            num_depths=192,
            interval_scale=1.0,
            num_stages=num_stages,
            max_size=(1600, 1200),
        ),
    )


def _mvsnet_dtu(stage: str) -> TrainConfig:
    epochs = 10  # the paper: 10 epochs of pre-training, 10 of post-training
    return TrainConfig(
        data=_dtu_data(num_stages=1),
        model=ModelSection(name="mvsnet"),
        schedule=ScheduleSection(epochs=epochs, batch_size=4 if stage != "flow" else 8, log_every=50),
        runtime=RuntimeSection(workers=4, gpus_per_worker=1.0, cpus_per_worker=4.0, max_failures=CLUSTER_MAX_FAILURES),
    )


def _casmvsnet_dtu(stage: str) -> TrainConfig:
    epochs = 16  # the paper: 16 + 16 for CasMVSNet
    return TrainConfig(
        data=_dtu_data(num_stages=3),
        model=ModelSection(name="casmvsnet"),
        schedule=ScheduleSection(epochs=epochs, batch_size=2 if stage != "flow" else 8, log_every=50),
        runtime=RuntimeSection(workers=4, gpus_per_worker=1.0, cpus_per_worker=4.0, max_failures=CLUSTER_MAX_FAILURES),
    )


#: ``tiny_cpu``'s images: at most 160×128 (the default synthetic set's size).
_TINY_MAX_SIZE = (160, 128)


def _tiny_cpu(stage: str) -> TrainConfig:
    tiny_train = DatasetConfig(layout="dtu_train", light="random", num_views=3, num_depths=32, interval_scale=1.0, max_size=_TINY_MAX_SIZE)
    tiny_val = DatasetConfig(layout="test", num_views=3, num_depths=32, interval_scale=1.0, max_size=_TINY_MAX_SIZE)
    return TrainConfig(
        data=DataSection(train=tiny_train, val=tiny_val, test=tiny_val),
        model=ModelSection(
            name="mvsnet",
            mvsnet=MVSNetConfig(num_depths=32),
            flow=PWCLiteConfig(pyramid_channels=(8, 16, 24, 32, 48, 64), upsample=TRAIN_FLOW_UPSAMPLED),
        ),
        # ARFlow's late-training switches, never reached by a run of a few hundred
        # steps (and an early occlusion mask marks every pixel occluded).
        loss=LossSection(flow=FlowLossConfig(census_from_step=None, occlusion=False)),
        schedule=ScheduleSection(epochs=2, batch_size=1, log_every=5, val_max_batches=4),
        runtime=RuntimeSection(workers=1, amp=False, threads_per_worker=1, max_failures=LOCAL_MAX_FAILURES),
    )


_PRESETS = {"mvsnet_dtu": _mvsnet_dtu, "casmvsnet_dtu": _casmvsnet_dtu, "tiny_cpu": _tiny_cpu}
