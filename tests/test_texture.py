"""Local image contrast (umvs.texture) and post-training's min_texture."""

import numpy as np
import pytest
import torch

from umvs.config import replace
from umvs.data.augment import LUMA_WEIGHTS
from umvs.errors import ShapeError
from umvs.texture import local_contrast, textured
from umvs.train.config import preset
from umvs.train.stages import PosttrainTask


def _windows_std(luma: np.ndarray, window: int) -> np.ndarray:
    """The std over each pixel's window, clipped at the borders, by brute force."""
    h, w = luma.shape
    r = window // 2
    return np.array([[luma[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1].std() for x in range(w)] for y in range(h)])


def test_local_contrast_is_the_windowed_luminance_std():
    images = torch.rand(2, 3, 12, 20, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = local_contrast(images, (12, 20), window=5)
    for b in range(2):
        luma = np.tensordot(np.array(LUMA_WEIGHTS), images[b].numpy(), axes=1)
        np.testing.assert_allclose(got[b].numpy(), _windows_std(luma, 5), atol=1e-7)


def test_local_contrast_area_resizes_first():
    images = torch.rand(1, 3, 16, 24, generator=torch.Generator().manual_seed(1))
    luma = (images * torch.tensor(LUMA_WEIGHTS).view(1, 3, 1, 1)).sum(1)
    small = luma.reshape(1, 4, 4, 6, 4).mean((2, 4))[0].numpy()  # 4x4 blocks averaged
    np.testing.assert_allclose(local_contrast(images, (4, 6), window=3)[0].numpy(), _windows_std(small, 3), atol=1e-5)


def test_textured_marks_the_flat_part_of_an_image():
    image = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    image[..., :, :16] = 0.02  # a flat, dark left half (a black backdrop)
    mask = textured(image, (32, 32), 0.01)
    assert not mask[0, :, :14].any()  # beyond the window's reach of the texture
    assert mask[0, :, 16:].all()
    assert textured(image, (8, 8), 0.0).all() and textured(image, (8, 8), 0.0).shape == (1, 8, 8)


def test_bad_input():
    with pytest.raises(ShapeError, match="images"):
        local_contrast(torch.zeros(1, 1, 8, 8), (4, 4))
    with pytest.raises(ValueError, match="odd"):
        local_contrast(torch.zeros(1, 3, 8, 8), (4, 4), window=4)


@pytest.mark.parametrize("backbone", ["mvsnet", "casmvsnet"])
def test_posttraining_supervises_only_textured_pixels(backbone):
    """L_uc's mask on every stage of either backbone leaves a flat half of the
    reference image out where min_texture asks (the labels all certain)."""
    config = preset("tiny_cpu", "posttrain", model={"name": backbone})
    height, width = 64, 96
    images = torch.rand(1, 3, 3, height, width, generator=torch.Generator().manual_seed(3))
    images[:, 0, :, :, : width // 2] = 0.0
    task = PosttrainTask(config)
    scales = task.stage_scales
    size = (1, int(height * scales[-1]), int(width * scales[-1]))  # the labels', the final depth's
    batch = {
        "images": images,
        "depth_interval": torch.tensor([4.0]),
        "pseudo_depth": torch.full(size, 500.0),
        "uncertainty": torch.zeros(size),
    }
    stage = [{"depth": torch.full((1, int(height * s), int(width * s)), 510.0)} for s in scales]
    outputs = stage[0] if len(scales) == 1 else {f"stage{i + 1}": s for i, s in enumerate(stage)}
    everywhere = task.label_loss(outputs, batch, torch.tensor(0.0))
    gated = PosttrainTask(replace(config, loss={"self_training": {"min_texture": 0.01}})).label_loss(outputs, batch, torch.tensor(0.0))
    keys = ["mask_ratio"] if len(scales) == 1 else [f"stage{i + 1}/mask_ratio" for i in range(len(scales))]
    for key in keys:
        assert everywhere[key] == pytest.approx(1.0), key
        assert 0.5 < gated[key] < 0.7, key  # the textured half and the window's reach into the flat one
