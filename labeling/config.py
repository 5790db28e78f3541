"""The options of a pseudo-labelling job, importable without torch or Ray: the YAML
``label:`` section of a pipeline config is a :class:`LabelJobConfig`, checked when
the file is read, before any worker starts.

:class:`LabelJobConfig` holds what the labels are (T, seed, ξ and its unit, cascade) and
how the job runs them; :class:`LabelTracking` the job's MLflow run.

Example:
    >>> config = LabelJobConfig(T=8, workers=2)
    >>> config.T, config.batch_size
    (8, 4)
    >>> LabelJobConfig(workers=-1)
    Traceback (most recent call last):
    ...
    umvs.errors.ConfigError: config field workers: expected an integer >= 0 (0: in this process, no Ray), got -1
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from umvs.errors import ConfigError
from umvs.losses.config import check_uncertainty_unit

if TYPE_CHECKING:
    from labeling.compute import LabelConfig

__all__ = ["CASCADE_MODES", "DEFAULT_EXPERIMENT", "LabelJobConfig", "LabelTracking"]

#: A cascade's MC-Dropout samplers (:func:`umvs.models.mc_sample`).
CASCADE_MODES = ("full", "stage1")
#: MLflow experiment of label runs when the caller names none.
DEFAULT_EXPERIMENT = "umvs"


@dataclass(frozen=True)
class LabelJobConfig:
    """A label job's options.

    Attributes:
        T: MC-Dropout samples per view (Eq. 10; the paper's 20).
        seed: the label set's seed; view seeds derive from it
            (:func:`labeling.compute.view_seed`).
        xi: ``ξ`` of the certain mask ``exp(-U) > ξ`` (Eq. 11).
        uncertainty_unit: what ``U`` is measured in there: ``"depth"`` (squared depth
            units, the paper's) or ``"interval"`` (squared depth-plane intervals), as
            :class:`umvs.losses.config.SelfTrainingConfig` has it. A pipeline takes
            both from its post-training stage (``stages.posttrain.loss.self_training``).
        cascade: a cascade's sampler: ``"full"`` (exact, every stage per sample) or
            ``"stage1"`` (stage 1 sampled, stages 2-3 once around the mean;
            approximate, several times cheaper). Only CasMVSNet has later stages.
        workers: actors in the pool (each loads the model once); 0: one labeller in
            this process, no Ray (the same files).
        gpus_per_worker: GPUs per actor (0: CPU).
        cpus_per_worker: Ray CPUs per actor; ``None``: ``threads_per_worker`` (1 with
            GPUs) capped at the cluster's CPUs / ``workers`` (fractional, so the pool
            always fits).
        threads_per_worker: torch CPU threads per actor (part of reproducibility:
            keep it when resuming on CPU).
        batch_size: items per actor call (amortises Ray's per-call cost; each item is
            still sampled on its own, B = 1, so labels do not depend on it).
        sample_images: scenes (of one run) whose first view is logged as PNGs.

    T, seed, xi, uncertainty_unit and cascade make the labels (:meth:`label_config`); the others only
    change how they are computed.
    """

    T: int = 20
    seed: int = 0
    xi: float = 0.3
    uncertainty_unit: str = "depth"
    cascade: str = "full"
    workers: int = 1
    gpus_per_worker: float = 0.0
    cpus_per_worker: float | None = None
    threads_per_worker: int = 1
    batch_size: int = 4
    sample_images: int = 3

    def __post_init__(self):
        _need(_is_int(self.T) and self.T >= 1, "T", "an integer >= 1 (MC-Dropout samples)", self.T)
        _need(_is_int(self.seed) and self.seed >= 0, "seed", "a non-negative integer", self.seed)
        _need(_is_number(self.xi) and 0 <= self.xi < 1, "xi", "a number in [0, 1)", self.xi)
        check_uncertainty_unit(self.uncertainty_unit)
        _need(self.cascade in CASCADE_MODES, "cascade", " or ".join(repr(m) for m in CASCADE_MODES), repr(self.cascade))
        _need(_is_int(self.workers) and self.workers >= 0, "workers", "an integer >= 0 (0: in this process, no Ray)", self.workers)
        _need(_is_number(self.gpus_per_worker) and self.gpus_per_worker >= 0, "gpus_per_worker", "a number >= 0", self.gpus_per_worker)
        cpus = self.cpus_per_worker
        _need(cpus is None or (_is_number(cpus) and cpus > 0), "cpus_per_worker", "None or a positive number", cpus)
        _need(
            _is_int(self.threads_per_worker) and self.threads_per_worker >= 1,
            "threads_per_worker",
            "an integer >= 1",
            self.threads_per_worker,
        )
        _need(_is_int(self.batch_size) and self.batch_size >= 1, "batch_size", "an integer >= 1", self.batch_size)
        _need(_is_int(self.sample_images) and self.sample_images >= 0, "sample_images", "an integer >= 0", self.sample_images)

    def label_config(self) -> LabelConfig:
        """The :class:`~labeling.compute.LabelConfig` these options label with (imports
        torch).

        Example:
            >>> from labeling.compute import LabelConfig
            >>> LabelJobConfig().label_config() == LabelConfig()  # the same defaults
            True
        """
        from labeling.compute import LabelConfig

        return LabelConfig(T=self.T, seed=self.seed, xi=float(self.xi), uncertainty_unit=self.uncertainty_unit, cascade=self.cascade)

    def execution(self) -> dict[str, Any]:
        """How the job runs (the ``execution`` params of its MLflow run)."""
        return {
            "workers": self.workers,
            "gpus_per_worker": self.gpus_per_worker,
            "cpus_per_worker": self.cpus_per_worker,
            "threads_per_worker": self.threads_per_worker,
            "batch_size": self.batch_size,
        }


@dataclass(frozen=True)
class LabelTracking:
    """Where a label job records its run.

    Attributes:
        uri: the MLflow store; ``None``: no tracking (a checkpoint given as an MLflow
            run needs it too).
        experiment: the MLflow experiment.
        run_name: the run's name; ``None``: ``label-<label_set_id>``, so a resumed job
            continues its run.
        model_run_id: the model's MLflow run, when the checkpoint is a plain path.
        parent_run_id: the run to nest under (a pipeline's parent run); ``None``: the
            model's run.
    """

    uri: str | None = None
    experiment: str = DEFAULT_EXPERIMENT
    run_name: str | None = None
    model_run_id: str | None = None
    parent_run_id: str | None = None

    def __post_init__(self):
        _need(isinstance(self.experiment, str) and bool(self.experiment), "experiment", "a non-empty string", repr(self.experiment))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _need(ok: bool, field: str, expected: str, got: Any) -> None:
    if not ok:
        raise ConfigError(field, expected, got)
