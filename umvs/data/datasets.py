"""Torch datasets over the DTU training layout and the test layout.

One item is a reference view plus the first ``num_views - 1`` source views of
``pair.txt`` in one scan (and one lighting condition). Layouts: ``"dtu_train"``
(MVSNet's DTU training set, cam intrinsics for 4x smaller images, seven lights,
optional ``Depths/`` and ``Depths_raw/``) and ``"test"`` (DTU / Tanks&Temples: per
scene ``images/``, ``cams/``, ``pair.txt``, optional ``depth_gt/``). Ground truth is
optional everywhere.

Its config, :class:`~umvs.data.config.DatasetConfig`, lives in :mod:`umvs.data.config`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from umvs.data.config import CASCADE_STAGE_SCALES, DEPTH_SCALE, DTU_LISTS, DatasetConfig, dtu_scan_list
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.geometry import scale_intrinsics
from umvs.io import layouts
from umvs.io.cams import Camera, read_cam
from umvs.io.images import header_size, read_image, read_mask
from umvs.io.layouts import DTU_STANDARD_LIGHT
from umvs.io.masks import read_object_mask
from umvs.io.pairs import ViewPairs, read_pairs
from umvs.io.pfm import read_pfm

__all__ = [
    "CASCADE_STAGE_SCALES",
    "DEPTH_SCALE",
    "DTU_LISTS",
    "DTU_STANDARD_LIGHT",
    "DTU_TRAIN_CAM_SCALE",
    "NO_LIGHT",
    "DatasetConfig",
    "DatasetItem",
    "MVSDataset",
    "build_dataset",
    "dataset_summary",
    "depth_hypotheses",
    "dtu_scan_list",
    "resample_image",
    "target_size",
]

#: DTU training cam files hold K for images 4x smaller than ``Rectified/`` (160x128 for 640x512).
DTU_TRAIN_CAM_SCALE = 4.0
#: ``light`` of a sample from a layout without lighting conditions (the test layout).
NO_LIGHT = -1
#: ``Depths_raw`` maps of MVSNet's DTU set are 1600x1200; the 640x512 training images are
#: those images halved to 800x600 and centre-cropped by (44, 80) rows/columns.
DTU_RAW_SHAPE = (1200, 1600)
DTU_TRAIN_IMAGE_SHAPE = (512, 640)
DTU_RAW_FACTOR = 2
DTU_RAW_CROP = (44, 80)
#: Tolerance when rounding sizes and sample positions that should be integers.
_EPS = 1e-6


# --------------------------------------------------------------------------- dataset


@dataclasses.dataclass(frozen=True)
class DatasetItem:
    """One item: a scan, its reference and source views, and the lights it may use
    (one light unless the config says ``"random"``)."""

    scene: str
    ref_view: int
    src_views: tuple[int, ...]
    lights: tuple[int, ...]

    @property
    def views(self) -> tuple[int, ...]:
        return (self.ref_view, *self.src_views)


class MVSDataset(Dataset):
    """Reference + source views of one layout, as dicts of tensors.

    Construction checks the root, layout, ``pair.txt``, cam files and images (errors
    name the file); images and ground truth are read per item. ``V = num_views``,
    ``S = num_stages``, ``D = num_depths``,
    are read per item. ``V = num_views``, ``S = num_stages``, ``D = num_depths``,
    ``(H, W)`` the image size after resizing, ``(h, w) = ceil(H/4), ceil(W/4)``,
    ``(h_s, w_s)`` the size at stage scale ``s``.

    A sample holds:

    * ``"images"`` ``(V, 3, H, W)`` float32 in [0, 1], view 0 the reference.
    * ``"K"`` ``(V, 3, 3)`` float32 intrinsics at image resolution ``(H, W)``.
    * ``"K_stages"`` ``(S, V, 3, 3)``: ``K`` at each stage's scale.
    * ``"world_to_cam"`` ``(V, 4, 4)`` float32.
    * ``"depth_values"`` ``(D,)`` float32 increasing hypotheses from the reference cam
      file (:func:`depth_hypotheses`); ``"depth_min"``, ``"depth_max"``,
      ``"depth_interval"`` scalars (first, last, spacing).
    * ``"has_gt"`` bool scalar: this sample's ground truth was on disk.
    * Only when ``load_gt`` and some item of the dataset has ground truth (so that a
      batch mixing scenes has uniform keys; zeros and ``has_gt`` false where missing):
      ``"depth_gt"`` ``(h, w)`` float32 and ``"mask_gt"`` ``(h, w)`` bool at 1/4 scale;
      ``"depth_gt_stages"`` / ``"mask_gt_stages"``: lists of ``S`` maps ``(h_s, w_s)``.
    * Only when ``load_masks`` and some view of the dataset has an object mask (test
      layout ``masks/``): ``"masks"`` ``(V, H, W)`` bool (all true where a view has
      none) and ``"has_mask"`` ``(V,)`` bool, resampled by nearest neighbour at the
      positions the K convention gives.
    * ``"scene"`` str, ``"ref_view"`` int, ``"src_views"`` ``(V-1,)`` int64,
      ``"light"`` int (:data:`NO_LIGHT` in the test layout).

    Batches with the default ``DataLoader`` collate if image sizes are equal.

    Ground truth: DTU training layout ``depth_gt`` from ``Depths/``, else
    ``Depths_raw/`` (stages the other way round); test layout ``depth_gt/``. A missing
    mask means ``depth > 0``. Maps are resampled by nearest neighbour at the positions
    the K convention gives (exact ``[::4, ::4]`` for integer ratios).

    With ``light="random"`` item ``i``'s light is drawn with seed ``(seed, epoch, i)``;
    call :meth:`set_epoch` each epoch.
    """

    def __init__(self, config: DatasetConfig):
        self.config = config
        self.epoch = 0
        self._source = _make_source(config)
        self.scans: tuple[str, ...] = tuple(_select_scans(config, self._source))
        self._cams: dict[tuple, Camera] = {}
        self._lights: dict[tuple[str, int], tuple[int, ...]] = {}
        self.items: tuple[DatasetItem, ...] = tuple(self._build_items())
        if not self.items:
            raise DatasetFormatError(self._source.root, "at least one reference view in the selected scans", found="none")
        self.provides_gt = config.load_gt and any(self._source.has_gt(item.scene, item.ref_view) for item in self.items)
        self.provides_masks = config.load_masks and any(self.mask_path(item.scene, view) for item in self.items for view in item.views)

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose light draws ``__getitem__`` returns."""
        if epoch < 0:
            raise ConfigError("epoch", "a non-negative integer", epoch)
        self.epoch = int(epoch)

    def light_of(self, index: int) -> int:
        """The light item ``index`` uses in the current epoch."""
        lights = self.items[index].lights
        if len(lights) == 1:
            return lights[0]
        rng = np.random.default_rng([self.config.seed, self.epoch, index])
        return int(lights[rng.integers(len(lights))])

    def mask_path(self, scene: str, view: int) -> Path | None:
        """The view's object mask file, or None where it has none."""
        path = self._source.mask_path(scene, view)
        return path if path is not None and path.is_file() else None

    def image_size(self, index: int = 0) -> tuple[int, int]:
        """``(H, W)`` of item ``index``'s images after resizing."""
        item = self.items[index]
        native = read_image(self._source.image(item.scene, item.ref_view, item.lights[0])).shape[:2]
        return target_size(native, self.config)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.items):
            raise IndexError(f"item {index} of a dataset of {len(self.items)}")
        item = self.items[index]
        light = self.light_of(index)
        native_images = self._read_images(item, light)
        native_shape = native_images[0].shape[:2]
        height, width = target_size(native_shape, self.config)
        scale_x, scale_y = width / native_shape[1], height / native_shape[0]
        images = np.stack([resample_image(image, height, width) for image in native_images])
        cams = [self._cams[self._source.cam_key(item.scene, view)] for view in item.views]
        K = self._intrinsics(cams, scale_x, scale_y)
        depth_values = depth_hypotheses(cams[0], self.config.num_depths, self.config.interval_scale)
        sample = {
            "images": torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))),
            "K": K.float(),
            "K_stages": torch.stack([scale_intrinsics(K, s) for s in self.config.stage_scale_values()]).float(),
            "world_to_cam": torch.from_numpy(np.stack([cam.world_to_cam for cam in cams])).float(),
            "depth_values": torch.from_numpy(depth_values).float(),
            "depth_min": torch.tensor(depth_values[0], dtype=torch.float32),
            "depth_max": torch.tensor(depth_values[-1], dtype=torch.float32),
            "depth_interval": torch.tensor(depth_values[1] - depth_values[0], dtype=torch.float32),
            "has_gt": torch.tensor(False),
            "scene": item.scene,
            "ref_view": item.ref_view,
            "src_views": torch.tensor(item.src_views, dtype=torch.int64),
            "light": light,
        }
        if self.provides_gt:
            sample.update(self._ground_truth(item, native_shape, (height, width)))
        if self.provides_masks:
            sample.update(self._object_masks(item, native_shape, (height, width)))
        return sample

    # ----------------------------------------------------------------- construction

    def _build_items(self):
        config = self.config
        for scan in self.scans:
            pairs, pair_path = self._source.pairs(scan)
            for ref in sorted(pairs):
                sources = _source_views(pairs[ref], ref, config.num_views - 1, pair_path, config.repeat_sources)
                views = (ref, *sources)
                for view in views:
                    self._camera(scan, view)
                lights = self._item_lights(scan, views)
                if config.light == "all" and self._source.has_lights:
                    for light in lights:
                        yield DatasetItem(scan, ref, sources, (light,))
                else:
                    yield DatasetItem(scan, ref, sources, lights)

    def _camera(self, scan: str, view: int) -> Camera:
        key = self._source.cam_key(scan, view)
        if key not in self._cams:
            self._cams[key] = read_cam(self._source.cam_path(scan, view))
        return self._cams[key]

    def _view_lights(self, scan: str, view: int) -> tuple[int, ...]:
        if (scan, view) not in self._lights:
            self._lights[(scan, view)] = self._source.lights(scan, view)
        return self._lights[(scan, view)]

    def _item_lights(self, scan: str, views: tuple[int, ...]) -> tuple[int, ...]:
        """Lights every view has on disk (those the config allows); raises naming the
        first missing image."""
        source, light = self._source, self.config.light
        wanted = (light,) if isinstance(light, int) and source.has_lights else None
        common = set(self._view_lights(scan, views[0])) if wanted is None else set(wanted)
        for view in views:
            common &= set(self._view_lights(scan, view))
        if common:
            return tuple(sorted(common))
        # no common light: some view lacks the wanted light (or the reference's first one)
        probe = wanted[0] if wanted else (self._view_lights(scan, views[0]) or (0,))[0]
        view = next(v for v in views if probe not in self._view_lights(scan, v))
        what = f"the image of view {view}" + (f" under light {probe}" if source.has_lights else "")
        raise MissingFileError(source.image(scan, view, probe), f"{what} (item with reference view {views[0]})")

    def check_images(self) -> int:
        """Read the header of every image an item may load, so that an empty,
        unidentifiable or differently sized view fails here, in the driver, rather than
        in a Ray worker; returns how many images were checked."""
        sizes: dict[Path, tuple[int, int]] = {}

        def size(path: Path) -> tuple[int, int]:
            if path not in sizes:
                sizes[path] = header_size(path)
            return sizes[path]

        for item in self.items:
            for light in item.lights:
                ref_path = self._source.image(item.scene, item.ref_view, light)
                for view in item.views:
                    path = self._source.image(item.scene, view, light)
                    if size(path) != size(ref_path):
                        (ref_h, ref_w), (h, w) = sizes[ref_path], sizes[path]
                        raise DatasetFormatError(
                            path, f"an image of {ref_w}x{ref_h} (W x H) like the reference view's {ref_path.name}", found=f"{w}x{h}"
                        )
        return len(sizes)

    # ----------------------------------------------------------------- loading

    def _read_images(self, item: DatasetItem, light: int) -> list[np.ndarray]:
        images: list[np.ndarray] = []
        ref_path = self._source.image(item.scene, item.ref_view, light)
        for view in item.views:
            path = self._source.image(item.scene, view, light)
            image = read_image(path)
            if images and image.shape != images[0].shape:
                ref_h, ref_w = images[0].shape[:2]
                raise DatasetFormatError(
                    path,
                    f"an image of {ref_w}x{ref_h} (W x H) like the reference view's {ref_path.name}",
                    found=f"{image.shape[1]}x{image.shape[0]}",
                )
            images.append(image)
        return images

    def _intrinsics(self, cams: list[Camera], scale_x: float, scale_y: float) -> torch.Tensor:
        """``(V, 3, 3)`` float64 K at the output image resolution."""
        K_file = torch.from_numpy(np.stack([cam.K for cam in cams]))
        file_scale = self._source.cam_scale
        return scale_intrinsics(K_file, file_scale * scale_x, file_scale * scale_y)

    def _object_masks(self, item: DatasetItem, native_shape: tuple[int, int], size: tuple[int, int]) -> dict:
        """``masks (V, H, W)`` bool at the output size and ``has_mask (V,)``; a mask of
        another size than its image raises naming the file."""
        height, width = size
        rows = _nearest(np.arange(height) * native_shape[0] / height, native_shape[0])
        cols = _nearest(np.arange(width) * native_shape[1] / width, native_shape[1])
        masks, present = [], []
        for view in item.views:
            path = self.mask_path(item.scene, view)
            present.append(path is not None)
            full = read_object_mask(path, native_shape) if path is not None else None
            masks.append(np.ones(size, dtype=bool) if full is None else full[np.ix_(rows, cols)])
        return {"masks": torch.from_numpy(np.stack(masks)), "has_mask": torch.tensor(present)}

    def _ground_truth(self, item: DatasetItem, native_shape: tuple[int, int], size: tuple[int, int]) -> dict:
        scales = self.config.stage_scale_values()
        quarter = self._source.gt_map(item.scene, item.ref_view, "depth", native_shape)
        finest = self._source.gt_map(item.scene, item.ref_view, "stages", native_shape)
        out: dict[str, Any] = {"has_gt": torch.tensor(quarter is not None)}
        depth, mask = _gt_at_scale(quarter, native_shape, size, DEPTH_SCALE)
        out["depth_gt"], out["mask_gt"] = depth, mask
        stages = [_gt_at_scale(finest, native_shape, size, s) for s in scales]
        out["depth_gt_stages"] = [d for d, _ in stages]
        out["mask_gt_stages"] = [m for _, m in stages]
        return out


def build_dataset(config: DatasetConfig) -> MVSDataset:
    """The dataset ``config`` describes (both layouts share :class:`MVSDataset`)."""
    if not config.root:
        raise ConfigError("root", "the dataset folder", repr(config.root))
    return MVSDataset(config)


def dataset_summary(dataset: MVSDataset) -> dict:
    """Plain figures of a dataset (for logs and MLflow params).

    Returns:
        ``layout, root, num_items, num_scans, scans, num_views, num_depths,
        num_stages, image_height, image_width, has_gt, lights``.
    """
    height, width = dataset.image_size(0)
    lights = sorted({light for item in dataset.items for light in item.lights})
    return {
        "layout": dataset.config.layout,
        "root": str(dataset.config.root),
        "num_items": len(dataset),
        "num_scans": len(dataset.scans),
        "scans": list(dataset.scans),
        "num_views": dataset.config.num_views,
        "num_depths": dataset.config.num_depths,
        "num_stages": dataset.config.num_stages,
        "image_height": height,
        "image_width": width,
        "has_gt": bool(dataset.provides_gt),
        "lights": lights,
    }


# --------------------------------------------------------------------------- public helpers


def depth_hypotheses(camera: Camera, num_depths: int, interval_scale: float = 1.0) -> np.ndarray:
    """``(D,)`` float64 depth hypotheses from a reference cam file.

    With only ``depth_min depth_interval`` in the file, MVSNet's
    ``depth_min + i * depth_interval * interval_scale``. When the file also gives
    ``depth_num`` (and maybe ``depth_max``), ``[depth_min, depth_max]`` is divided into
    ``num_depths`` planes and ``interval_scale`` stretches that spacing.

    Example:
        >>> import numpy as np
        >>> cam = Camera(np.eye(4), np.eye(3), 425.0, 2.5)
        >>> values = depth_hypotheses(cam, 192, 1.06)
        >>> round(float(values[1] - values[0]), 3), round(float(values[-1]), 2)
        (2.65, 931.15)
        >>> cam = Camera(np.eye(4), np.eye(3), 425.0, 2.5, depth_num=192, depth_max_given=935.0)
        >>> float(depth_hypotheses(cam, 52)[-1])
        935.0
    """
    if camera.depth_num is None:
        interval = camera.depth_interval
    else:
        interval = (camera.depth_max - camera.depth_min) / (num_depths - 1)
    return camera.depth_min + np.arange(num_depths, dtype=np.float64) * interval * interval_scale


def target_size(native_shape: tuple[int, int], config: DatasetConfig) -> tuple[int, int]:
    """``(H, W)`` images of ``native_shape`` are resized to under ``config``.

    Example:
        >>> target_size((1200, 1600), DatasetConfig(max_size=(1600, 1200)))
        (1184, 1600)
        >>> target_size((512, 640), DatasetConfig(resize_to=(320, 256)))
        (256, 320)
    """
    if config.resize_to is not None:
        width, height = config.resize_to
        return height, width
    height, width = native_shape
    scale = 1.0
    if config.max_size is not None:
        max_width, max_height = config.max_size
        scale = min(1.0, max_width / width, max_height / height)
    step = config.divisible_by
    return _multiple(height * scale, step), _multiple(width * scale, step)


def resample_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize ``(H0, W0, C)`` to ``(height, width, C)`` consistently with scaling K's
    rows 0, 1: output pixel ``(u, v)`` samples the input at ``(u / sx, v / sy)``
    (bilinear), after a Gaussian low-pass where it shrinks (``cv2.resize``'s half-pixel
    centres would shift the image against K).

    Example:
        >>> ramp = np.tile(np.arange(4, dtype=np.float32), (2, 1))
        >>> resample_image(ramp, 4, 8)[0].tolist()
        [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.0]
    """
    in_height, in_width = image.shape[:2]
    if (in_height, in_width) == (height, width):
        return image
    scale_x, scale_y = width / in_width, height / in_height
    smooth = cv2.sepFilter2D(image, -1, _antialias_kernel(scale_x), _antialias_kernel(scale_y), borderType=cv2.BORDER_REFLECT)
    smooth = smooth.reshape(image.shape)
    map_x = np.broadcast_to(np.arange(width, dtype=np.float32) / np.float32(scale_x), (height, width))
    map_y = np.broadcast_to((np.arange(height, dtype=np.float32) / np.float32(scale_y))[:, None], (height, width))
    out = cv2.remap(smooth, np.ascontiguousarray(map_x), np.ascontiguousarray(map_y), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(height, width, *image.shape[2:])


# --------------------------------------------------------------------------- layouts


@dataclasses.dataclass
class _GtMap:
    """A ground truth map and where native image pixel ``(u, v)`` falls in it:
    column ``ax * u + bx``, row ``ay * v + by``."""

    depth: np.ndarray
    mask: np.ndarray
    ax: float
    bx: float
    ay: float
    by: float


class _DTUTrainSource:
    """File access for MVSNet's DTU training layout."""

    has_lights = True
    cam_scale = DTU_TRAIN_CAM_SCALE

    def __init__(self, root: Path):
        self.root = root
        self.layout = layouts.DTUTrainLayout(root)
        if not root.is_dir():
            raise MissingFileError(root, "a dataset folder in the DTU training layout")
        self._pair_path = self.layout.pair_file()
        if not self._pair_path.is_file():
            raise MissingFileError(self._pair_path, "the DTU training layout's Cameras/pair.txt")
        self._pairs = read_pairs(self._pair_path)

    def all_scans(self) -> list[str]:
        return self.layout.scans()

    def check_scan(self, scan: str) -> None:
        folder = self.root / "Rectified" / f"{scan}_train"
        if not folder.is_dir():
            raise MissingFileError(folder, f"the images of scan {scan} (DTU training layout)")

    def pairs(self, scan: str) -> tuple[ViewPairs, Path]:
        return self._pairs, self._pair_path

    def cam_key(self, scan: str, view: int) -> tuple:
        return (None, view)  # one camera set shared by every scan

    def cam_path(self, scan: str, view: int) -> Path:
        return self.layout.cam(view)

    def lights(self, scan: str, view: int) -> tuple[int, ...]:
        return tuple(self.layout.lights(scan, view))

    def image(self, scan: str, view: int, light: int) -> Path:
        return self.layout.image(scan, view, light)

    def has_gt(self, scan: str, view: int) -> bool:
        return self.layout.depth(scan, view).is_file() or self.layout.depth_raw(scan, view).is_file()

    def mask_path(self, scan: str, view: int) -> Path | None:
        return None  # MVSNet's training layout has no object masks (depth_visual is ground truth's)

    def gt_map(self, scan: str, view: int, purpose: str, native_shape: tuple[int, int]) -> _GtMap | None:
        quarter = (self.layout.depth(scan, view), self.layout.mask(scan, view), DEPTH_SCALE)
        raw = (self.layout.depth_raw(scan, view), self.layout.mask_raw(scan, view), 1.0)
        order = (quarter, raw) if purpose == "depth" else (raw, quarter)
        for depth_path, mask_path, scale in order:
            if depth_path.is_file():
                return _read_gt(depth_path, mask_path, scale, native_shape, dtu_raw=scale == 1.0)
        return None


class _TestSource:
    """File access for the DTU / Tanks&Temples test layout."""

    has_lights = False
    cam_scale = 1.0

    def __init__(self, root: Path):
        self.root = root
        self.layout = layouts.TestLayout(root)
        self._images: dict[tuple[str, int], Path] = {}  # the file found at construction
        if not root.is_dir():
            raise MissingFileError(root, "a dataset folder in the test layout")

    def all_scans(self) -> list[str]:
        return self.layout.scenes()

    def check_scan(self, scan: str) -> None:
        folder = self.layout.scene_dir(scan)
        if not folder.is_dir():
            raise MissingFileError(folder, f"the folder of scene {scan} (test layout)")
        self.layout.views(scan)  # raises naming the folder when it has no cams/

    def pairs(self, scan: str) -> tuple[ViewPairs, Path]:
        path = self.layout.pair_file(scan)
        return read_pairs(path), path

    def cam_key(self, scan: str, view: int) -> tuple:
        return (scan, view)

    def cam_path(self, scan: str, view: int) -> Path:
        return self.layout.cam(scan, view)

    def lights(self, scan: str, view: int) -> tuple[int, ...]:
        path = self.layout.image(scan, view)
        if not path.is_file():
            return ()
        self._images[(scan, view)] = path
        return (NO_LIGHT,)

    def image(self, scan: str, view: int, light: int) -> Path:
        return self._images.get((scan, view)) or self.layout.image(scan, view)

    def has_gt(self, scan: str, view: int) -> bool:
        return self.layout.gt_depth(scan, view).is_file()

    def mask_path(self, scan: str, view: int) -> Path | None:
        return self.layout.object_mask(scan, view)

    def gt_map(self, scan: str, view: int, purpose: str, native_shape: tuple[int, int]) -> _GtMap | None:
        depth_path = self.layout.gt_depth(scan, view)
        if not depth_path.is_file():
            return None
        return _read_gt(depth_path, self.layout.gt_mask(scan, view), 1.0, native_shape, dtu_raw=False)


def _make_source(config: DatasetConfig):
    if not config.root:
        raise ConfigError("root", "the dataset folder", repr(config.root))
    root = Path(config.root)
    return _DTUTrainSource(root) if config.layout == "dtu_train" else _TestSource(root)


def _select_scans(config: DatasetConfig, source) -> list[str]:
    if config.scans is not None:
        scans = list(config.scans)
    elif config.scan_list is not None:
        scans = _read_scan_list(Path(config.scan_list))
        missing = [scan for scan in scans if not _scan_on_disk(source, scan)]
        if missing:
            shown = ", ".join(missing[:5]) + (f" (+{len(missing) - 5} more)" if len(missing) > 5 else "")
            raise DatasetFormatError(
                config.scan_list,
                f"scans that are in {source.root} (set data.scan_list, or --train-list / --test-list, to the scans you have)",
                found=f"{len(missing)} of {len(scans)} not on disk: {shown}",
            )
    else:
        scans = source.all_scans()
    if not scans:
        raise DatasetFormatError(config.scan_list or source.root, "at least one scan", found="none")
    if config.scan_list is None:  # a list's scans were checked above, every missing one named
        for scan in scans:
            source.check_scan(scan)
    return scans


def _scan_on_disk(source, scan: str) -> bool:
    try:
        source.check_scan(scan)
    except MissingFileError:
        return False
    return True


def _read_scan_list(path: Path) -> list[str]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise MissingFileError(path, "a scan list file (one scan name a line)") from None
    return [line.split("#", 1)[0].strip() for line in lines if line.split("#", 1)[0].strip()]


def _source_views(entries: list[tuple[int, float]], ref: int, count: int, pair_path: Path, repeat: bool) -> tuple[int, ...]:
    """The first ``count`` source views of ``ref``; fewer raise unless ``repeat``."""
    ids = [src for src, _score in entries]
    if len(ids) >= count:
        return tuple(ids[:count])
    if repeat and ids:
        return tuple(ids[i % len(ids)] for i in range(count))
    raise DatasetFormatError(
        pair_path,
        f"at least {count} source views for reference view {ref} (num_views={count + 1}; "
        "lower num_views or set repeat_sources to reuse them)",
        found=f"{len(ids)}",
    )


def _read_gt(depth_path: Path, mask_path: Path, scale: float, native_shape: tuple[int, int], dtu_raw: bool) -> _GtMap:
    """Read a depth map (and its mask, else ``depth > 0``) stored at ``scale`` of the
    native images; DTU's 1600x1200 raw maps of 640x512 images are recognised."""
    depth = read_pfm(depth_path)
    height, width = native_shape
    expected = (_ceil(height * scale), _ceil(width * scale))
    if depth.ndim == 2 and depth.shape == expected:
        mapping = (scale, 0.0, scale, 0.0)
    elif dtu_raw and depth.shape == DTU_RAW_SHAPE and tuple(native_shape) == DTU_TRAIN_IMAGE_SHAPE:
        crop_rows, crop_cols = DTU_RAW_CROP
        mapping = (DTU_RAW_FACTOR, DTU_RAW_FACTOR * crop_cols, DTU_RAW_FACTOR, DTU_RAW_FACTOR * crop_rows)
    else:
        what = f"a {expected[1]}x{expected[0]} (W x H) depth map, {scale:g} of the {width}x{height} images"
        if dtu_raw and tuple(native_shape) == DTU_TRAIN_IMAGE_SHAPE:
            what += f", or DTU's {DTU_RAW_SHAPE[1]}x{DTU_RAW_SHAPE[0]} raw map"
        found = f"{depth.shape[1]}x{depth.shape[0]}" if depth.ndim == 2 else f"shape {depth.shape}"
        raise DatasetFormatError(depth_path, what, found=found)
    valid = depth > 0
    if mask_path.is_file():
        mask = read_mask(mask_path)
        if mask.shape != depth.shape:
            raise DatasetFormatError(
                mask_path,
                f"a {depth.shape[1]}x{depth.shape[0]} (W x H) mask like {depth_path.name}",
                found=f"{mask.shape[1]}x{mask.shape[0]}",
            )
        valid &= mask
    return _GtMap(depth, valid, *mapping)


def _gt_at_scale(gt: _GtMap | None, native_shape: tuple[int, int], size: tuple[int, int], scale: float):
    """``(depth (h_s, w_s) float32, mask (h_s, w_s) bool)`` at ``scale`` of the output
    image ``size``; zeros when ``gt`` is None."""
    out_h, out_w = _ceil(size[0] * scale), _ceil(size[1] * scale)
    if gt is None:
        return torch.zeros(out_h, out_w), torch.zeros(out_h, out_w, dtype=torch.bool)
    # output pixel u sits at native pixel u / (scale * size / native) (the K convention)
    to_native_x = native_shape[1] / (size[1] * scale)
    to_native_y = native_shape[0] / (size[0] * scale)
    cols = _nearest(np.arange(out_w) * to_native_x * gt.ax + gt.bx, gt.depth.shape[1])
    rows = _nearest(np.arange(out_h) * to_native_y * gt.ay + gt.by, gt.depth.shape[0])
    depth = gt.depth[np.ix_(rows, cols)]
    mask = gt.mask[np.ix_(rows, cols)]
    return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)), torch.from_numpy(np.ascontiguousarray(mask))


# --------------------------------------------------------------------------- small helpers


def _ceil(value: float) -> int:
    return int(math.ceil(value - _EPS))


def _multiple(value: float, step: int) -> int:
    """``value`` rounded down to a multiple of ``step`` (at least ``step``)."""
    return max(step, int(math.floor(value / step + _EPS)) * step)


def _nearest(positions: np.ndarray, size: int) -> np.ndarray:
    return np.clip(np.floor(positions + 0.5 + _EPS), 0, size - 1).astype(np.int64)


def _antialias_kernel(scale: float) -> np.ndarray:
    """1-D Gaussian low-pass for shrinking by ``scale`` (sigma ``(1/scale - 1) / 2``;
    identity when not shrinking)."""
    if scale >= 1.0:
        return np.ones((1, 1), dtype=np.float32)
    sigma = (1.0 / scale - 1.0) / 2.0
    size = 2 * int(math.ceil(3 * sigma)) + 1
    return cv2.getGaussianKernel(size, sigma).astype(np.float32)
