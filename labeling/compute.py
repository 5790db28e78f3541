"""The work of one labelling worker: MC-Dropout over reference views, rows out.

:class:`MCLabeler` is the callable class Ray Data's ``map_batches`` runs in each actor.
Nothing here imports Ray, so the benchmark's single-process loop runs the same code.

Determinism: an item's dropout masks come from :func:`view_seed`, not from batch
composition or actor, and each item is sampled on its own (``B = 1``) with a fixed
number of torch threads, so a resumed job writes the same bytes.

Example:
    >>> view_seed(0, "scan1", 3) == view_seed(0, "scan1", 3), view_seed(0, "scan1", 3) == view_seed(0, "scan1", 4)
    (True, False)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from labeling.staging import stage_view
from umvs.config import from_dict
from umvs.data.datasets import DatasetConfig, MVSDataset
from umvs.devices import worker_device
from umvs.errors import ConfigError, DatasetFormatError
from umvs.io.labelset import TENSOR_COLUMNS
from umvs.losses.config import check_uncertainty_unit
from umvs.losses.self_training import SelfTrainingConfig, certain_pixels
from umvs.models import build_model, mc_sample
from umvs.models.mc_dropout import CASCADE_MODES, DEFAULT_MEMORY_BUDGET, DEFAULT_SAMPLES
from umvs.train.ray_instance import placement

__all__ = ["LabelConfig", "MCLabeler", "label_sample", "split_rows", "view_seed"]

#: The 2-D maps travel from the actors as raw bytes of these dtypes (shape in
#: ``height`` / ``width``): scenes of different sizes may share a Ray batch.
MAP_COLUMNS = tuple(TENSOR_COLUMNS)


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """What the labels are (everything that changes their content).

    Attributes:
        T: MC-Dropout samples per view (the paper's 20).
        seed: the label set's seed; view seeds derive from it (:func:`view_seed`).
        xi: ``ξ`` of the certain mask ``exp(-U) > ξ`` (Eq. 11).
        uncertainty_unit: what ``U`` is measured in there, as post-training's
            :class:`~umvs.losses.config.SelfTrainingConfig` has it: ``"depth"`` (squared
            depth units) or ``"interval"`` (squared depth-plane intervals of the view).
        memory_budget_bytes: one chunk of stacked MC samples (does not change results).
        cascade: CasMVSNet's sampling, ``"full"`` (exact, every stage per sample) or
            ``"stage1"`` (approximate and several times cheaper: stage-1 samples,
            stages 2-3 once; :func:`umvs.models.mc_sample`).
    """

    T: int = DEFAULT_SAMPLES
    seed: int = 0
    xi: float = SelfTrainingConfig.xi
    uncertainty_unit: str = SelfTrainingConfig.uncertainty_unit
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET
    cascade: str = "full"

    def __post_init__(self):
        if isinstance(self.T, bool) or not isinstance(self.T, int) or self.T < 1:
            raise ConfigError("T", "an integer >= 1 (MC-Dropout samples)", self.T)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", "a non-negative integer", self.seed)
        if not 0 <= self.xi < 1:
            raise ConfigError("xi", "a number in [0, 1)", self.xi)
        check_uncertainty_unit(self.uncertainty_unit)
        if self.memory_budget_bytes < 1:
            raise ConfigError("memory_budget_bytes", "a positive integer", self.memory_budget_bytes)
        if self.cascade not in CASCADE_MODES:
            raise ConfigError("cascade", " or ".join(repr(m) for m in CASCADE_MODES), repr(self.cascade))


def view_seed(label_seed: int, scene: str, ref_view: int) -> int:
    """The 63-bit dropout seed of one ``(scene, ref_view)``: SHA-256 of the three,
    stable across processes and machines (unlike ``hash``)."""
    digest = hashlib.sha256(f"umvs.label/{int(label_seed)}/{scene}/{int(ref_view)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def label_sample(
    model, sample: Mapping[str, Any], config: LabelConfig, seed: int, device: torch.device | str = "cpu"
) -> dict[str, np.ndarray]:
    """Label one dataset sample: ``T`` MC-Dropout passes, then Eq. 10 and Eq. 11.

    Args:
        model: an :class:`~umvs.models.UncertaintyMVS` in eval mode on ``device``.
        sample: an :class:`~umvs.data.datasets.MVSDataset` sample (unbatched).

    Returns:
        ``depth``, ``uncertainty``, ``aleatoric_var`` ``(h, w)`` float32 and
        ``certain_mask`` ``(h, w)`` bool.
    """
    images = sample["images"][None].to(device)
    result = mc_sample(
        model,
        images,
        sample["K"][None].to(device),
        sample["world_to_cam"][None].to(device),
        sample["depth_values"][None].to(device),
        T=config.T,
        seed=[int(seed)],
        memory_budget_bytes=config.memory_budget_bytes,
        cascade=config.cascade,
    )
    certainty = SelfTrainingConfig(xi=config.xi, uncertainty_unit=config.uncertainty_unit)  # Eq. 11 as post-training applies it
    mask = certain_pixels(result.uncertainty, certainty, sample["depth_interval"].reshape(1).to(device))
    return {
        "depth": result.mean[0].float().cpu().numpy(),
        "uncertainty": result.uncertainty[0].float().cpu().numpy(),
        "aleatoric_var": result.aleatoric_var[0].float().cpu().numpy(),
        "certain_mask": mask[0].cpu().numpy(),
    }


class MCLabeler:
    """One labelling worker (a Ray Data actor, or a plain object in one process).

    Configs come as plain dicts; ``state_dict`` is the whole
    :class:`~umvs.models.UncertaintyMVS` state (loads strictly); ``threads`` is fixed
    for reproducible CPU arithmetic.

    ``__call__(batch)`` takes columns ``index``, ``scene``, ``ref_view``, ``view_seed``
    and returns one row per item: those, plus ``src_views (N, S)``, ``height``,
    ``width``, ``depth_min``, ``depth_max``, the maps as bytes, ``seconds``, ``worker``
    (host:pid), ``ready_at`` (when the worker finished loading) and ``placement``
    (JSON: node, assigned resources, device). With ``staging_root`` each view's maps
    are written to that label set's staging area instead
    (:func:`labeling.staging.stage_view`) and the rows carry no maps.

    ``gpus``: the GPUs the scheduler gave this worker; it then computes on CUDA, and
    fails with :class:`~umvs.devices.DeviceUnavailableError` where there is none.
    """

    def __init__(
        self,
        model_name: str,
        backbone_config: Mapping,
        state_dict: Mapping[str, torch.Tensor],
        dataset_config: Mapping,
        label_config: Mapping,
        gpus: float = 0.0,
        threads: int = 1,
        staging_root: str | None = None,
    ):
        torch.set_num_threads(max(1, int(threads)))
        self.device = worker_device(gpus, "a labelling actor")
        self.staging_root = staging_root
        model = build_model(model_name, dict(backbone_config))
        model.load_state_dict(state_dict, strict=True)
        self.model = model.eval().to(self.device)
        self.dataset = MVSDataset(from_dict(DatasetConfig, dict(dataset_config), prefix="dataset."))
        self.config = from_dict(LabelConfig, dict(label_config), prefix="label.")
        self.worker = f"{os.uname().nodename}:{os.getpid()}"
        self.placement = json.dumps(placement(self.device), sort_keys=True)
        self.ready_at = time.time()  # wall clock: when this worker could start labelling

    def __call__(self, batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = [
            self.label_item(int(i), str(s), int(r), int(v))
            for i, s, r, v in zip(batch["index"], batch["scene"], batch["ref_view"], batch["view_seed"])
        ]
        return _columns(rows)

    def label_item(self, index: int, scene: str, ref_view: int, seed: int) -> dict[str, Any]:
        """One row for dataset item ``index`` (which must be ``(scene, ref_view)``)."""
        item = self.dataset.items[index] if 0 <= index < len(self.dataset.items) else None
        if item is None or item.scene != scene or item.ref_view != ref_view:
            raise DatasetFormatError(
                self.dataset.config.root,
                f"item {index} to be scene {scene}, reference view {ref_view} (the data changed while labelling)",
                found=None if item is None else f"{item.scene}, view {item.ref_view}",
            )
        started = time.perf_counter()
        sample = self.dataset[index]
        maps = label_sample(self.model, sample, self.config, seed, self.device)
        height, width = maps["depth"].shape
        row = {
            "index": index,
            "scene": scene,
            "ref_view": ref_view,
            "view_seed": seed,
            "src_views": np.asarray(item.src_views, dtype=np.int64),
            "height": height,
            "width": width,
            "image_height": int(sample["images"].shape[-2]),
            "image_width": int(sample["images"].shape[-1]),
            "depth_min": float(sample["depth_values"][0]),
            "depth_max": float(sample["depth_values"][-1]),
        }
        arrays = {name: np.ascontiguousarray(maps[name], dtype=TENSOR_COLUMNS[name]) for name in MAP_COLUMNS}
        if self.staging_root is not None:
            stage_view(self.staging_root, scene, {**row, **arrays})
        else:
            row.update({name: array.tobytes() for name, array in arrays.items()})
        row.update(seconds=time.perf_counter() - started, worker=self.worker, ready_at=self.ready_at, placement=self.placement)
        return row


def _columns(rows: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Rows → numpy columns (bytes and strings as object arrays)."""
    out = {}
    for key in rows[0]:
        values = [row[key] for row in rows]
        if isinstance(values[0], (bytes, str)):
            out[key] = np.array(values, dtype=object)
        else:
            out[key] = np.stack([np.asarray(v) for v in values])
    return out


def split_rows(batch: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """Numpy columns (one Ray batch) → rows."""
    keys = list(batch)
    count = len(batch[keys[0]])
    return [{key: batch[key][i] for key in keys} for i in range(count)]
