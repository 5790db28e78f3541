"""Import a Middlebury multi-view data set (``*_par.txt`` + images) into the test layout.

``*_par.txt``: the number of images on the first line, then one line per image::

    imgname.png k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3

with ``x ~ K [R | t] X``, ``R, t`` world -> camera, in OpenCV's pixel convention (the
project's: no shift). Units are metres; ``world_scale=1000`` writes millimetres.

Without sparse points, depth ranges come from the bounding box in ``README.txt``
(:func:`read_middlebury_bbox`) and source views from the poses alone.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.cams import is_rotation
from umvs.io.importers.common import (
    BBOX_MARGIN,
    DEFAULT_NUM_DEPTHS,
    DEFAULT_NUM_SOURCES,
    SourceView,
    as_bbox,
    depth_range_from_bbox,
    pairs_from_poses,
    write_test_scene,
)
from umvs.io.layouts import check_name, read_text_lines

#: Tokens on a camera line of ``*_par.txt``: the image name, 9 of K, 9 of R, 3 of t.
PAR_TOKENS = 22
#: How far ``RᵀR`` may be from the identity before a camera line is rejected (the
#: Middlebury files are orthonormal to about 2e-6).
ROTATION_TOLERANCE = 1e-3

_COUNT = re.compile(r"[0-9]{1,9}")
_TRIPLE = re.compile(r"\(\s*([-+0-9.eE]+)[\s,]+([-+0-9.eE]+)[\s,]+([-+0-9.eE]+)\s*\)")


def import_middlebury(
    par_file_or_folder: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    bbox=None,
    scene: str | None = None,
    num_sources: int = DEFAULT_NUM_SOURCES,
    num_depths: int = DEFAULT_NUM_DEPTHS,
    margin: float = BBOX_MARGIN,
    world_scale: float = 1.0,
    image_format: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write one test-layout scene ``out_dir/scene`` from a Middlebury data set.

    Args:
        par_file_or_folder: the ``*_par.txt`` file, or the folder holding exactly one.
        bbox: ``(2, 3)`` or six numbers ``xmin ymin zmin xmax ymax zmax`` in the data
            set's units; by default read from ``README.txt`` beside the par file.
        scene: by default the par file's folder name.
        margin: the box's depth range is widened by this fraction of its span per side.
        image_format, overwrite, progress: see :func:`~umvs.io.importers.common.write_test_scene`.

    Returns:
        The summary dict of :func:`~umvs.io.importers.common.write_test_scene`. View
        ids follow the par file's line order; import.json maps image names to ids.
    """
    par_file = find_par_file(par_file_or_folder)
    views = read_middlebury_par(par_file)
    readme = par_file.parent / "README.txt"
    if bbox is not None:
        box, box_source = as_bbox(bbox), "given"
    elif readme.is_file():
        box, box_source = read_middlebury_bbox(readme), str(readme)
    else:
        raise DatasetFormatError(
            par_file.parent,
            "a bounding box for the depth ranges: pass bbox=..., or keep the data set's README.txt beside the par file",
            found="no README.txt",
        )
    ranges = [depth_range_from_bbox(v.world_to_cam, box, margin, where=f"{par_file} ({v.name})") for v in views]
    pairs = pairs_from_poses(views, num_sources, look_at=box.mean(axis=0))
    metadata = {
        "importer": "middlebury",
        "source": str(par_file.resolve()),
        "depth_range": {"method": "bbox", "bbox": box, "bbox_source": box_source, "margin": margin},
        "view_selection": {"method": "poses", "look_at": box.mean(axis=0), "num_sources": num_sources},
        "notes": [],
    }
    return write_test_scene(
        out_dir,
        scene or par_file.parent.name,
        views,
        ranges,
        pairs,
        num_depths=num_depths,
        world_scale=world_scale,
        image_format=image_format,
        metadata=metadata,
        overwrite=overwrite,
        progress=progress,
    )


def find_par_file(par_file_or_folder: str | os.PathLike) -> Path:
    """The ``*_par.txt`` itself, or the only one in a folder."""
    path = Path(par_file_or_folder)
    if path.is_dir():
        candidates = sorted(path.glob("*_par.txt"))
        if len(candidates) != 1:
            raise DatasetFormatError(path, "exactly one *_par.txt camera file in the folder", found=f"{len(candidates)}")
        return candidates[0]
    if not path.is_file():
        raise MissingFileError(path, "a Middlebury *_par.txt camera file or the folder holding it")
    return path


def read_middlebury_par(path: str | os.PathLike) -> list[SourceView]:
    """The views of a ``*_par.txt``, images resolved beside it; errors name the line.

    Example:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "toy_par.txt"
        >>> _ = path.write_text("1\\nimg.png 100 0 32 0 100 24 0 0 1 1 0 0 0 1 0 0 0 1 0 0 5\\n")
        >>> view = read_middlebury_par(path)[0]
        >>> view.name, float(view.K[0, 2]), float(view.world_to_cam[2, 3])
        ('img.png', 32.0, 5.0)
    """
    path = Path(path)
    lines = read_text_lines(path, "a Middlebury *_par.txt camera file")
    numbered = [(i + 1, line.split()) for i, line in enumerate(lines) if line.strip()]
    if not numbered:
        raise DatasetFormatError(path, "the number of images on the first line", line=1, found="an empty file")
    count_line, count_tokens = numbered[0]
    if len(count_tokens) != 1 or not _COUNT.fullmatch(count_tokens[0]):
        raise DatasetFormatError(path, "the number of images alone on the first line", line=count_line, found=repr(" ".join(count_tokens)))
    count = int(count_tokens[0])
    body = numbered[1:]
    if len(body) != count:
        where = body[count][0] if len(body) > count else (body[-1][0] + 1 if body else count_line + 1)
        raise DatasetFormatError(path, f"{count} camera lines, as line {count_line} says", line=where, found=f"{len(body)} camera lines")
    views = [_par_view(path, line_no, tokens) for line_no, tokens in body]
    seen: dict[str, int] = {}
    for (line_no, _), view in zip(body, views):
        if view.name in seen:
            raise DatasetFormatError(path, "each image name once", line=line_no, found=f"{view.name!r} again (line {seen[view.name]})")
        seen[view.name] = line_no
    return views


def read_middlebury_bbox(readme: str | os.PathLike) -> np.ndarray:
    """The object's bounding box ``(2, 3)`` [min, max] from a Middlebury README: the
    first two ``(x y z)`` triples after the words "bounding box".

    Example:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "README.txt"
        >>> _ = path.write_text("The (tight) bounding box for the model is\\n(-1 -2 -3)\\n(1 2 3)\\n")
        >>> read_middlebury_bbox(path).tolist()
        [[-1.0, -2.0, -3.0], [1.0, 2.0, 3.0]]
    """
    readme = Path(readme)
    try:
        text = readme.read_text(errors="replace")
    except FileNotFoundError:
        raise MissingFileError(readme, "a Middlebury README.txt with the object's bounding box") from None
    start = text.lower().find("bounding box")
    expected = "the words 'bounding box' followed by two '(x y z)' corners"
    if start < 0:
        raise DatasetFormatError(readme, expected, found="no 'bounding box'")
    line = text.count("\n", 0, start) + 1
    triples = _TRIPLE.findall(text, start)[:2]
    if len(triples) < 2:
        raise DatasetFormatError(readme, expected, line=line, found=f"{len(triples)} corners")
    try:
        corners = np.array([[float(x) for x in triple] for triple in triples])
    except ValueError:
        raise DatasetFormatError(readme, "two corners '(x y z)' of numbers", line=line, found=str(triples)) from None
    if not np.all(np.isfinite(corners)):
        raise DatasetFormatError(readme, "two corners '(x y z)' of finite numbers", line=line, found=str(corners.tolist()))
    box = np.stack([corners.min(axis=0), corners.max(axis=0)])
    if np.any(box[1] <= box[0]):
        raise DatasetFormatError(readme, "two corners of a box with some volume", line=line, found=str(corners.tolist()))
    return box


def _par_view(path: Path, line_no: int, tokens: list[str]) -> SourceView:
    if len(tokens) != PAR_TOKENS:
        raise DatasetFormatError(
            path, f"{PAR_TOKENS} fields: imgname k11..k33 r11..r33 t1 t2 t3", line=line_no, found=f"{len(tokens)} fields"
        )
    try:
        numbers = np.array([float(t) for t in tokens[1:]])
    except ValueError:
        raise DatasetFormatError(path, "21 numbers after the image name", line=line_no, found=repr(" ".join(tokens[1:]))) from None
    if not np.all(np.isfinite(numbers)):
        raise DatasetFormatError(path, "finite numbers", line=line_no, found="nan or inf")
    K, rotation, translation = numbers[:9].reshape(3, 3), numbers[9:18].reshape(3, 3), numbers[18:]
    if not (K[2, 2] > 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetFormatError(
            path, "K with positive focal lengths and a last row 0 0 k33 (k33 > 0)", line=line_no, found=str(K.tolist())
        )
    if not is_rotation(rotation, ROTATION_TOLERANCE):
        raise DatasetFormatError(path, "R orthonormal with determinant +1", line=line_no, found=str(rotation.tolist()))
    name = check_name(tokens[0], "an image name inside the par file's folder", path, line=line_no, nested=True)
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3], world_to_cam[:3, 3] = rotation, translation
    return SourceView(name, path.parent / name, K / K[2, 2], world_to_cam)
