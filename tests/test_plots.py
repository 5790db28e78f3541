"""PNG renderings (umvs.eval.plots): colour maps, panels, the sparsification plot."""

from __future__ import annotations

import cv2
import matplotlib
import numpy as np
import pytest

from umvs.errors import ShapeError, UMVSError
from umvs.eval.plots import (
    DEPTH_CMAP,
    ERROR_CMAP,
    INVALID_RGB,
    LOSS_AXES_IN,
    PANEL_GAP_PX,
    PLOT_DPI,
    PLOT_SIZE_IN,
    colorize,
    depth_panel,
    error_map,
    plot_loss_curves,
    plot_sparsification,
    plot_tradeoff,
    save_png,
)
from umvs.eval.tradeoff import Measure
from umvs.eval.uncertainty import sparsification
from umvs.io.images import read_image


def _cmap_rgb(name, value):
    return (np.asarray(matplotlib.colormaps[name](value)[:3]) * 255 + 0.5).astype(np.uint8)


def test_colorize_maps_the_range_to_the_colour_map_ends():
    values = np.array([[500.0, 600.0], [700.0, np.nan]])
    mask = np.array([[True, True], [True, True]])
    rgb = colorize(values, 500.0, 700.0, DEPTH_CMAP, mask)
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], _cmap_rgb(DEPTH_CMAP, 0.0))
    np.testing.assert_array_equal(rgb[1, 0], _cmap_rgb(DEPTH_CMAP, 1.0))
    np.testing.assert_array_equal(rgb[1, 1], INVALID_RGB)
    # values outside the range clip; masked-out pixels are invalid
    clipped = colorize(values, 550.0, 650.0, DEPTH_CMAP, mask=np.array([[False, True], [True, True]]))
    np.testing.assert_array_equal(clipped[1, 0], _cmap_rgb(DEPTH_CMAP, 1.0))
    np.testing.assert_array_equal(clipped[0, 0], INVALID_RGB)
    # automatic range: a constant map is one colour, no division by zero
    constant = colorize(np.full((3, 3), 5.0))
    assert len(np.unique(constant.reshape(-1, 3), axis=0)) == 1
    with pytest.raises(ShapeError):
        colorize(np.zeros((2, 2, 2)))


def test_error_map_zero_error_is_the_low_end():
    gt = np.full((4, 5), 600.0)
    gt[0, 0] = 0.0
    rgb = error_map(gt, gt, vmax=1.0)
    np.testing.assert_array_equal(rgb[1, 1], _cmap_rgb(ERROR_CMAP, 0.0))
    np.testing.assert_array_equal(rgb[0, 0], INVALID_RGB)
    worse = error_map(gt + 2.0, gt, vmax=1.0)
    np.testing.assert_array_equal(worse[1, 1], _cmap_rgb(ERROR_CMAP, 1.0))


def test_depth_panel_tiles():
    rng = np.random.default_rng(0)
    image = rng.random((48, 64, 3)).astype(np.float32)  # 4x the depth resolution
    gt = np.full((12, 16), 600.0)
    pred = gt + rng.normal(0, 2, gt.shape)
    panel = depth_panel(image, pred, gt, np.abs(pred - gt), mask=np.ones_like(gt, bool))
    assert panel.shape == (12, 5 * 16 + 4 * PANEL_GAP_PX, 3) and panel.dtype == np.uint8
    assert np.all(panel[:, 16 : 16 + PANEL_GAP_PX] == 255)
    # the image tile is the image shrunk to the depth resolution
    expected = cv2.resize((image * 255 + 0.5).astype(np.uint8), (16, 12), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(panel[:, :16], expected)
    only_pred = depth_panel((image * 255).astype(np.uint8)[:12, :16], pred)
    assert only_pred.shape == (12, 2 * 16 + PANEL_GAP_PX, 3)
    with pytest.raises(ShapeError, match="depth_gt"):
        depth_panel(image, pred, gt[:, :4])


def test_plot_sparsification_writes_a_png(tmp_path):
    errors = np.random.default_rng(1).gamma(2.0, 1.0, 5000)
    results = {
        "oracle-like": sparsification(errors, errors * np.exp(np.random.default_rng(2).normal(0, 0.3, errors.size))),
        "random": sparsification(errors, np.random.default_rng(3).random(errors.size)),
    }
    path = plot_sparsification(results, tmp_path / "plots" / "sparsification.png", title="scan1")
    image = read_image(path)
    assert image.shape == (int(PLOT_SIZE_IN[1] * PLOT_DPI), int(PLOT_SIZE_IN[0] * PLOT_DPI), 3)
    assert image.std() > 0.05  # something was drawn
    single = plot_sparsification(results["random"], tmp_path / "single.png")
    assert single.is_file()
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]
    with pytest.raises(UMVSError, match="png"):
        plot_sparsification(results, tmp_path / "plot.jpg")
    with pytest.raises(UMVSError):
        plot_sparsification({}, tmp_path / "empty.png")


def test_plot_loss_curves_draws_one_axes_per_stage(tmp_path):
    curves = {"flow": ([0, 10, 20], [5.0, 3.0, 2.5]), "pretrain": ([1], [0.7]), "posttrain": ([], [])}
    image = read_image(plot_loss_curves(curves, tmp_path / "loss.png", xlabel={"flow": "epoch"}))
    assert image.shape == (int(LOSS_AXES_IN[1] * PLOT_DPI), int(3 * LOSS_AXES_IN[0] * PLOT_DPI), 3)
    assert image.std() > 0.05
    with pytest.raises(ShapeError):
        plot_loss_curves({"flow": ([0, 1], [1.0])}, tmp_path / "bad.png")
    with pytest.raises(UMVSError, match="png"):
        plot_loss_curves(curves, tmp_path / "loss.jpg")
    with pytest.raises(UMVSError):
        plot_loss_curves({}, tmp_path / "empty.png")


def test_plot_tradeoff_draws_each_models_curve_and_falls_back_to_points_per_drop(tmp_path):
    curves = {
        "pretrain": [{"drop": 0.0, "num_points": 900, "accuracy": 1.6, "completeness": 5.7}, {"drop": 0.5, "num_points": 400}],
        "posttrain": [{"drop": 0.0, "num_points": 950, "accuracy": 1.7, "completeness": 5.4}],
    }
    dtu = Measure("accuracy", higher_is_better=False), Measure("completeness", higher_is_better=False)
    image = read_image(plot_tradeoff(curves, tmp_path / "tradeoff.png", *dtu, title="demo"))
    assert image.shape == (int(PLOT_SIZE_IN[1] * PLOT_DPI), int(PLOT_SIZE_IN[0] * PLOT_DPI), 3) and image.std() > 0.05
    counts = read_image(plot_tradeoff(curves, tmp_path / "points.png", None, None))
    assert counts.shape == image.shape and not np.array_equal(counts, image)
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]
    with pytest.raises(UMVSError, match="png"):
        plot_tradeoff(curves, tmp_path / "tradeoff.jpg", *dtu)
    with pytest.raises(UMVSError, match="at least one"):
        plot_tradeoff({}, tmp_path / "empty.png", *dtu)


def test_save_png_round_trip(tmp_path):
    rgb = np.random.default_rng(4).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    path = save_png(tmp_path / "x.png", rgb)
    np.testing.assert_array_equal((read_image(path) * 255).round().astype(np.uint8), rgb)
    with pytest.raises(UMVSError):
        save_png(tmp_path / "x.jpg", rgb)
