"""Where files live in the dataset layouts the MVS community uses.

* :class:`DTUTrainLayout` -- MVSNet's preprocessed DTU training set::

      Cameras/pair.txt
      Cameras/train/{vid:08d}_cam.txt                 # intrinsics at 1/4 of the images
      Rectified/{scan}_train/rect_{vid+1:03d}_{light}_r5000.png
      Depths/{scan}_train/depth_map_{vid:04d}.pfm     # 1/4 resolution
      Depths/{scan}_train/depth_visual_{vid:04d}.png  # mask
      Depths_raw/{scan}/depth_map_{vid:04d}.pfm       # full resolution (CasMVSNet)
      Depths_raw/{scan}/depth_visual_{vid:04d}.png

* :class:`TestLayout` -- the DTU / Tanks&Temples test layout::

      {scan}/images/{vid:08d}.jpg
      {scan}/cams/{vid:08d}_cam.txt
      {scan}/pair.txt

  plus, where ground truth exists (our synthetic scenes), the project's extension
  ``{scan}/depth_gt/{vid:08d}.pfm`` and ``{scan}/depth_gt/{vid:08d}_mask.png``, and
  where the source has object masks (``umvs import neus`` of an IDR/NeuS case with
  ``mask/``), the extension ``{scan}/masks/{vid:08d}.png``: 8-bit grey, 255 on the
  object and 0 on the background, at the resolution of the view's image
  (:mod:`umvs.io.masks`). Masks are for scoring unless a config switch uses them
  (``loss.photometric.use_object_masks``, ``evaluate.fusion.use_object_masks``).

:func:`detect_layout` tells the two apart; the readers are in their format modules,
which read text through :func:`read_text_lines` and pass every name a dataset file
gives (scan, image) through :func:`check_name`.

Example:
    >>> TestLayout("/data").cam("scan1", 3).as_posix()
    '/data/scan1/cams/00000003_cam.txt'
    >>> TestLayout("/data").object_mask("scan1", 3).as_posix()
    '/data/scan1/masks/00000003.png'
    >>> DTUTrainLayout("/dtu").image("scan1", 0, 3).as_posix()
    '/dtu/Rectified/scan1_train/rect_001_3_r5000.png'
    >>> TestLayout("/data").cam("../etc", 3)
    Traceback (most recent call last):
    ...
    umvs.errors.DatasetFormatError: ../etc: expected a scan name without '..', found '../etc'
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Literal

from umvs.errors import DatasetFormatError, MissingFileError

#: DTU's seven lighting conditions per robot position.
DTU_NUM_LIGHTS = 7
#: DTU's standard light, the one MVSNet evaluates with (and labels and flows use).
DTU_STANDARD_LIGHT = 3

#: Image extensions accepted in the test layout, in the order they are looked for.
IMAGE_EXTENSIONS = (".jpg", ".png", ".jpeg", ".JPG", ".PNG")

_WINDOWS_DRIVE = re.compile(r"^[A-Za-z]:")


@dataclasses.dataclass(frozen=True)
class DTUTrainLayout:
    """Paths of MVSNet's DTU training layout rooted at ``root``."""

    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    def pair_file(self) -> Path:
        return self.root / "Cameras" / "pair.txt"

    def cam(self, view: int) -> Path:
        return self.root / "Cameras" / "train" / f"{view:08d}_cam.txt"

    def image(self, scan: str, view: int, light: int) -> Path:
        return self.root / "Rectified" / f"{check_name(scan, 'a scan name')}_train" / f"rect_{view + 1:03d}_{light}_r5000.png"

    def depth(self, scan: str, view: int) -> Path:
        return self.root / "Depths" / f"{check_name(scan, 'a scan name')}_train" / f"depth_map_{view:04d}.pfm"

    def mask(self, scan: str, view: int) -> Path:
        return self.root / "Depths" / f"{check_name(scan, 'a scan name')}_train" / f"depth_visual_{view:04d}.png"

    def depth_raw(self, scan: str, view: int) -> Path:
        return self.root / "Depths_raw" / check_name(scan, "a scan name") / f"depth_map_{view:04d}.pfm"

    def mask_raw(self, scan: str, view: int) -> Path:
        return self.root / "Depths_raw" / check_name(scan, "a scan name") / f"depth_visual_{view:04d}.png"

    def scans(self) -> list[str]:
        """Scan names that have a ``Rectified/{scan}_train`` folder, in natural order."""
        rectified = self.root / "Rectified"
        if not rectified.is_dir():
            raise MissingFileError(rectified, "the DTU training layout's Rectified/ folder")
        names = [p.name[: -len("_train")] for p in rectified.iterdir() if p.is_dir() and p.name.endswith("_train")]
        return sorted(names, key=natural_key)

    def lights(self, scan: str, view: int) -> list[int]:
        """Lighting indices present on disk."""
        return [light for light in range(DTU_NUM_LIGHTS) if self.image(scan, view, light).is_file()]

    def standard_light(self) -> int:
        """The one light of a fixed-lighting pass (flows, labels, validation): DTU's
        standard light where the first scan's lowest view has it, else its lowest light."""
        from umvs.io.pairs import read_pairs

        scans = self.scans()
        pairs = read_pairs(self.pair_file()) if self.pair_file().is_file() else {}
        lights = self.lights(scans[0], min(pairs) if pairs else 0) if scans else []
        return DTU_STANDARD_LIGHT if DTU_STANDARD_LIGHT in lights or not lights else min(lights)


@dataclasses.dataclass(frozen=True)
class TestLayout:
    """Paths of the DTU / Tanks&Temples test layout rooted at ``root``."""

    __test__ = False  # not a pytest test class, despite its name
    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    def scene_dir(self, scan: str) -> Path:
        return self.root / check_name(scan, "a scan name")

    def pair_file(self, scan: str) -> Path:
        return self.scene_dir(scan) / "pair.txt"

    def cam(self, scan: str, view: int) -> Path:
        return self.scene_dir(scan) / "cams" / f"{view:08d}_cam.txt"

    def image(self, scan: str, view: int, extension: str | None = None) -> Path:
        """The view's image; with no ``extension``, the first one found on disk
        (``.jpg`` when none is)."""
        folder = self.scene_dir(scan) / "images"
        if extension is not None:
            return folder / f"{view:08d}{extension}"
        for ext in IMAGE_EXTENSIONS:
            candidate = folder / f"{view:08d}{ext}"
            if candidate.is_file():
                return candidate
        return folder / f"{view:08d}.jpg"

    def gt_depth(self, scan: str, view: int) -> Path:
        return self.scene_dir(scan) / "depth_gt" / f"{view:08d}.pfm"

    def gt_mask(self, scan: str, view: int) -> Path:
        return self.scene_dir(scan) / "depth_gt" / f"{view:08d}_mask.png"

    def object_mask(self, scan: str, view: int) -> Path:
        """The view's object mask (0/255 PNG at the image's resolution), where the scene has masks."""
        return self.scene_dir(scan) / "masks" / f"{view:08d}.png"

    def scenes(self) -> list[str]:
        """Scene folders that hold ``cams/`` (natural order). A folder with images but
        no ``cams/`` is an error naming it."""
        if not self.root.is_dir():
            raise MissingFileError(self.root, "a dataset folder in the test layout")
        scenes = []
        for child in sorted(self.root.iterdir(), key=lambda p: natural_key(p.name)):
            if not child.is_dir() or child.name.startswith("."):
                continue
            has_cams = (child / "cams").is_dir()
            has_images = (child / "images").is_dir()
            if has_cams:
                scenes.append(child.name)
            elif has_images:
                raise DatasetFormatError(child, "a cams/ folder beside images/ (test layout)", found="no cams/ folder")
        if not scenes:
            raise DatasetFormatError(self.root, "at least one scene folder with cams/ and images/", found="none")
        return scenes

    def views(self, scan: str) -> list[int]:
        """Sorted view ids that have a cam file."""
        cams = self.scene_dir(scan) / "cams"
        if not cams.is_dir():
            raise DatasetFormatError(self.scene_dir(scan), "a cams/ folder (test layout)", found="no cams/ folder")
        ids = []
        for path in cams.glob("*_cam.txt"):
            stem = path.name[: -len("_cam.txt")]
            if stem.isdigit():
                ids.append(int(stem))
        return sorted(ids)


def detect_layout(root: str | os.PathLike) -> Literal["dtu_train", "test"]:
    """The layout of one dataset folder: ``"dtu_train"`` where it holds ``Cameras/``
    (MVSNet's DTU training layout), else ``"test"``.

    Raises:
        MissingFileError: ``root`` is not a folder.
        DatasetFormatError: ``root`` holds both ``dtu_train/`` and ``test/`` (a
            pipeline's data folder, not one dataset).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     before = detect_layout(root)
        ...     (Path(root) / "Cameras").mkdir()
        ...     print(before, detect_layout(root))
        test dtu_train
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(root, "a dataset folder (DTU training layout or test layout)")
    if (root / "Cameras").is_dir():
        return "dtu_train"
    if (root / "dtu_train").is_dir() and (root / "test").is_dir():
        raise DatasetFormatError(root, "one dataset layout (this folder holds dtu_train/ and test/: pass one of them)")
    return "test"


def check_name(name: str, what: str, source: str | os.PathLike | None = None, *, line: int | None = None, nested: bool = False) -> str:
    """``name`` unchanged if it stays inside the folder it is joined to, else a
    :class:`DatasetFormatError` naming ``source`` (the file that gave the name; the
    name itself where there is none) and ``line``.

    Refused: an empty name, a NUL byte, an absolute path or drive (``/x``, ``C:x``), a
    ``..`` component, a backslash, and with ``nested=False`` any ``/`` (a plain name
    such as a scan; ``nested=True`` lets an image name such as ``cam0/001.png`` pass).

    Example:
        >>> check_name("cam0/001.png", "an image name", "images.txt", line=5, nested=True)
        'cam0/001.png'
        >>> check_name("../../etc/passwd", "an image name", "images.txt", line=5, nested=True)
        Traceback (most recent call last):
        ...
        umvs.errors.DatasetFormatError: images.txt, line 5: expected an image name without '..', found '../../etc/passwd'
    """
    problem = _name_problem(name, nested)
    if problem is not None:
        raise DatasetFormatError(name if source is None else source, f"{what} {problem}", line=line, found=repr(name))
    return name


def _name_problem(name: str, nested: bool) -> str | None:
    if not isinstance(name, str) or not name:
        return "that is a non-empty string"
    if "\0" in name:
        return "without NUL bytes"
    if "\\" in name:
        return "without backslashes"
    if name.startswith("/") or _WINDOWS_DRIVE.match(name):
        return "relative to its folder (not an absolute path)"
    parts = name.split("/")
    if ".." in parts:
        return "without '..'"
    if not nested and len(parts) > 1:
        return "without '/' (a plain name)"
    if any(part in ("", ".") for part in parts):
        return "without empty or '.' path components"
    return None


def read_text_lines(path: str | os.PathLike, what: str) -> list[str]:
    """The lines of the UTF-8 text file ``path`` (``str.splitlines``), for readers
    whose errors name 1-based lines: bytes that are not UTF-8 raise
    :class:`DatasetFormatError` naming their line, a missing file
    :class:`MissingFileError` expecting ``what``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise MissingFileError(path, what) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise DatasetFormatError(path, f"UTF-8 text ({what})", line=line, found=f"byte {data[exc.start]:#04x}") from None
    return text.splitlines()


def natural_key(name: str) -> list:
    """Sort key that puts ``scan2`` before ``scan10``.

    Example:
        >>> sorted(["scan10", "scan2", "scan1"], key=natural_key)
        ['scan1', 'scan2', 'scan10']
    """
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def scan_number(scan: str) -> int:
    """The integer of a DTU scan name (``scan24`` → 24), as DTU's evaluation files use.

    Example:
        >>> scan_number("scan24")
        24
    """
    digits = re.findall(r"\d+", scan)
    if not digits:
        raise DatasetFormatError(scan, "a scan name with a number, like scan24")
    return int(digits[-1])
