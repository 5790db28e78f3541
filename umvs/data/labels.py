"""The post-training dataset (stage 3): an :class:`~umvs.data.datasets.MVSDataset`
whose samples also carry their pseudo label from a label set (:mod:`umvs.io.labelset`).

Labels are looked up by ``(scene, ref_view)``, so the wrapped dataset may use other
source views, lights or augmentations than the labelling job did; only the depth
resolution must be the one the labels were made at. Label files are checked against
the manifest (SHA-256 of their bytes) when the dataset is built and again when each
is read, so a damaged set fails before training, not in a worker.

Example:
    >>> expected_label_shape((512, 640), 0.25)
    (128, 160)
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import torch
from torch.utils.data import Dataset

from umvs.data.datasets import MVSDataset
from umvs.errors import DatasetFormatError, MissingFileError, ShapeError
from umvs.io.labelset import DEFAULT_CACHED_SCENES, LabelSet

__all__ = ["WithPseudoLabels", "expected_label_shape"]

log = logging.getLogger(__name__)

#: Tolerance when rounding ``H * scale`` up to a whole pixel count.
_EPS = 1e-6


class WithPseudoLabels(Dataset):
    """``dataset``'s samples plus their pseudo labels.

    Each sample gains:

    * ``"pseudo_depth"`` ``(h, w)`` float32 -- the mean of the MC-Dropout samples;
    * ``"uncertainty"`` ``(h, w)`` float32 -- ``U`` of Eq. 10;
    * ``"certain_mask"`` ``(h, w)`` bool -- ``exp(-U) > ξ`` (Eq. 11) at the label set's ξ
      and unit of U;
    * ``"index"`` int64 scalar tensor -- the sample's index in the dataset.

    ``(h, w)`` is the sample's depth resolution (image size times the finest stage
    scale). Scenes are decoded on first use and kept in an LRU of ``max_cached_scenes``
    per DataLoader worker.

    Raises :class:`MissingFileError` at construction when some ``(scene, ref_view)``
    has no label, :class:`DatasetFormatError` (naming the file and the manifest) at
    construction or first read when a label file is not the one the manifest records,
    :class:`ShapeError` per sample when a label's size is not the sample's depth
    resolution. Label sets written before files had a SHA-256 are checked by content
    checksum as each scene is first read.
    """

    def __init__(self, dataset: MVSDataset, label_set_root: str | os.PathLike, max_cached_scenes: int = DEFAULT_CACHED_SCENES):
        self.dataset = dataset
        self.labels = LabelSet(label_set_root, max_cached_scenes=max_cached_scenes)
        self.depth_scale = float(dataset.config.stage_scale_values()[-1])
        self._check_scale()
        missing = sorted({(item.scene, item.ref_view) for item in dataset.items if not self.labels.has(item.scene, item.ref_view)})
        if missing:
            shown = ", ".join(f"{scene} view {view}" for scene, view in missing[:5]) + (
                f" (+{len(missing) - 5} more)" if len(missing) > 5 else ""
            )
            raise MissingFileError(
                self.labels.manifest_path,
                f"a pseudo label for every (scene, reference view) of the dataset at {dataset.config.root}",
                found=f"{len(missing)} without: {shown}",
            )
        unhashed = self.labels.verify_files({item.scene for item in dataset.items})
        if unhashed:
            log.warning(
                "label set %s records no SHA-256 for %d scene files (written before they were recorded): each is checked by content "
                "as it is read; run the label job on it again to record them",
                self.labels.root,
                len(unhashed),
            )

    def _check_scale(self) -> None:
        """The manifest's label resolution is the one the consumer's model predicts."""
        for scene in sorted({item.scene for item in self.dataset.items}):
            recorded = self.labels.manifest["scenes"].get(scene, {}).get("depth_scale")
            if recorded is not None and abs(float(recorded) - self.depth_scale) > 1e-6:
                raise DatasetFormatError(
                    self.labels.manifest_path,
                    f"labels at scale {self.depth_scale:g} of the images (the final depth of the model trained on them)",
                    found=f"scene {scene} labelled at scale {float(recorded):g}",
                )

    # ----------------------------------------------------------------- passthrough

    @property
    def config(self):
        return self.dataset.config

    @property
    def scans(self) -> tuple[str, ...]:
        return self.dataset.scans

    @property
    def items(self):
        return self.dataset.items

    @property
    def provides_gt(self) -> bool:
        return self.dataset.provides_gt

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    # ----------------------------------------------------------------- samples

    def __getitem__(self, index: int) -> dict:
        sample = self.dataset[index]
        scene, ref_view = sample["scene"], int(sample["ref_view"])
        label = self.labels.get(scene, ref_view)
        image_shape = tuple(sample["images"].shape[-2:])
        expected = expected_label_shape(image_shape, self.depth_scale)
        if tuple(label["depth"].shape) != expected:
            raise ShapeError(
                f"pseudo label of scene {scene}, view {ref_view} ({self.labels.root})",
                f"{expected} (scale {self.depth_scale:g} of the {image_shape[1]}x{image_shape[0]} images)",
                tuple(label["depth"].shape),
            )
        sample["pseudo_depth"] = torch.from_numpy(np.array(label["depth"], dtype=np.float32))
        sample["uncertainty"] = torch.from_numpy(np.array(label["uncertainty"], dtype=np.float32))
        sample["certain_mask"] = torch.from_numpy(np.array(label["certain_mask"], dtype=bool))
        sample["index"] = torch.tensor(index, dtype=torch.int64)
        return sample


def expected_label_shape(image_shape: tuple[int, ...], scale: float) -> tuple[int, ...]:
    """``(h, w)`` of depth maps at ``scale`` of ``(H, W)`` images (rounded up, as the
    datasets size their depth maps)."""
    return tuple(int(math.ceil(side * scale - _EPS)) for side in image_shape)
