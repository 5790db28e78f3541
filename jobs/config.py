"""The pipeline config of ``jobs/``: one YAML file drives every stage of U-MVS.

A :class:`PipelineConfig` names a training preset (``tiny_cpu``, ``mvsnet_dtu``,
``casmvsnet_dtu``), the data folder, the output folder shared by all nodes, the MLflow
store, the cluster resources, and per-stage overrides of the preset's
:class:`~umvs.train.config.TrainConfig` (checked strictly, naming the key).

Data folder: a synthetic or DTU-like folder with ``dtu_train/`` (training layout),
``test/`` (test layout, evaluated) and optionally ``eval/`` (DTU evaluation files); or a
single test-layout folder (e.g. an import of your own images), which is then trained
on (self-supervised: no ground truth needed) and evaluated.

Example:
    >>> cfg = from_dict(PipelineConfig, {"preset": "tiny_cpu", "stages": {"flow": {"schedule": {"epochs": 1}}}})
    >>> cfg.stages.flow["schedule"]["epochs"]
    1
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from umvs.config import from_dict, load_yaml
from umvs.errors import ConfigError
from umvs.eval.fusion import FusionConfig
from umvs.eval.pointcloud import DTUMetricConfig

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
class LabelSection:
    """The MC-Dropout pseudo-labelling job (stage 2)."""

    T: int = 20
    seed: int = 0
    xi: float = 0.3
    cascade: str = "full"
    workers: int = 1
    threads_per_worker: int = 1
    batch_size: int = 1


@dataclass(frozen=True)
class EvaluateSection:
    """Evaluation of every trained depth model on the test layout.

    Attributes:
        num_views: views per reference for prediction (5 as on DTU).
        mc_samples: MC-Dropout samples for the uncertainty U scored by AUSE (0: skip).
        fusion: filtering and fusion.
        dtu: the DTU point-cloud metric (run where ``eval/`` files exist).
        scans: test scans to evaluate; ``None``: all.
    """

    num_views: int = 5
    mc_samples: int = 20
    fusion: FusionConfig = field(default_factory=FusionConfig)
    dtu: DTUMetricConfig = field(default_factory=DTUMetricConfig)
    scans: tuple[str, ...] | None = None


@dataclass(frozen=True)
class PipelineConfig:
    """Everything ``jobs/`` needs.

    Attributes:
        preset: the training preset.
        data: the data folder (see the module docstring).
        out: shared output folder: runs/ (checkpoints), flow_cache/, labels/,
            predictions/, and the local MLflow store. On a cluster, a path every node
            sees (NFS) or an object-store URI for ``runs/``.
        mlflow_uri: tracking URI; ``None``: ``sqlite:///<out>/mlflow.db``.
        experiment: MLflow experiment.
        name: prefix of run names (``<name>-flow``, ``<name>-pretrain``, ...).
        workers, gpus_per_worker, cpus_per_worker: Ray Train workers of every stage.
        steps: which steps the chain runs.
        stages, label, evaluate: the steps' own settings.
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
    steps: tuple[str, ...] = STEPS
    stages: StageOverrides = field(default_factory=StageOverrides)
    label: LabelSection = field(default_factory=LabelSection)
    evaluate: EvaluateSection = field(default_factory=EvaluateSection)

    def __post_init__(self):
        unknown = [s for s in self.steps if s not in STEPS]
        if unknown:
            raise ConfigError("steps", "steps among " + ", ".join(STEPS), unknown)
        if self.workers < 0:
            raise ConfigError("workers", "a non-negative integer", self.workers)


def load_pipeline_config(path: str | os.PathLike | None) -> PipelineConfig:
    """Read a pipeline YAML; a bare name (``tiny_cpu``) means ``jobs/configs/<name>.yaml``."""
    if path is None:
        return PipelineConfig()
    candidate = Path(path)
    if not candidate.suffix and not candidate.is_file() and (CONFIG_DIR / f"{path}.yaml").is_file():
        candidate = CONFIG_DIR / f"{path}.yaml"
    return load_yaml(PipelineConfig, candidate)


__all__ = ["PipelineConfig", "StageOverrides", "LabelSection", "EvaluateSection", "STEPS", "load_pipeline_config", "from_dict"]
