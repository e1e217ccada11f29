"""Depth and segmentation metrics on hand-computed cases, and the metric figures as PNGs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inference.evaluate.metrics import DepthAccumulator, SegAccumulator, iou_from_confusion
from inference.evaluate.plots import plot_confusion, plot_depth_examples, plot_loss_curves


# -- depth --------------------------------------------------------------------------------------
def test_depth_metrics_of_known_ratios():
    gt = np.full((4, 4), 100.0)
    pred = np.where(np.arange(16).reshape(4, 4) % 2 == 0, 110.0, 80.0)  # ratios 1.1 and 0.8
    acc = DepthAccumulator()
    acc.update(pred, gt)
    r = acc.result()
    assert r["abs_rel"] == pytest.approx((0.1 + 0.2) / 2, abs=1e-12)
    assert r["sq_rel"] == pytest.approx((10**2 / 100 + 20**2 / 100) / 2, abs=1e-12)  # mm
    assert r["rmse_mm"] == pytest.approx(math.sqrt((10**2 + 20**2) / 2), abs=1e-12)
    assert r["rmse_log"] == pytest.approx(
        math.sqrt((math.log(1.1) ** 2 + math.log(0.8) ** 2) / 2), abs=1e-12
    )
    # 100/80 is exactly 1.25, and δ < 1.25 is strict: only the 110 mm half passes a1.
    assert (r["a1"], r["a2"], r["a3"]) == (0.5, 1.0, 1.0)
    assert r["pixels"] == 16 and r["frames"] == 1
    assert r["invalid_pred"] == 0 and r["invalid_pred_fraction"] == 0.0
    # median(g) = 100, median(p) = (80 + 110) / 2 (even count: the two middle values)
    assert r["median_scale"] == pytest.approx(100 / 95, rel=1e-4)


def test_invalid_ground_truth_mask_and_predictions_are_excluded_and_counted():
    gt = np.array([[100.0, 0.0, np.nan, 100.0], [100.0, 100.0, 100.0, 100.0]])
    pred = np.array([[50.0, 7.0, 7.0, 0.0], [-3.0, np.nan, 100.0, 100.0]])
    valid = np.ones(gt.shape, bool)
    valid[1, 3] = False  # masked out: neither counted nor an invalid prediction
    acc = DepthAccumulator()
    acc.update(pred, gt, valid)
    r = acc.result()
    # Counted: (0,0) error 0.5 and (1,2) error 0; invalid predictions at (0,3), (1,0), (1,1).
    assert r["pixels"] == 2
    assert r["abs_rel"] == pytest.approx(0.25)
    assert r["invalid_pred"] == 3
    assert r["invalid_pred_fraction"] == pytest.approx(3 / 5)


def test_metrics_are_pixel_weighted_over_frames_and_batches_match_single_frames():
    gt = np.full((2, 2), 100.0)
    one_bad = np.array([[150.0, 0.0], [0.0, 0.0]])  # one pixel, abs_rel 0.5
    three_good = np.array([[0.0, 100.0], [100.0, 100.0]])  # three pixels, abs_rel 0
    acc = DepthAccumulator()
    acc.update(one_bad, gt)
    acc.update(three_good, gt)
    assert acc.result()["abs_rel"] == pytest.approx(0.5 / 4)  # not (0.5 + 0) / 2
    batched = DepthAccumulator()
    batched.update(np.stack([one_bad, three_good]), np.stack([gt, gt]))
    single, both = acc.result(), batched.result()
    assert single.keys() == both.keys()
    for key in single:
        assert both[key] == pytest.approx(single[key], abs=1e-15), key


def test_median_scale_shows_a_scale_error_and_its_spread_over_frames():
    rng = np.random.default_rng(0)
    gt = rng.uniform(5.0, 60.0, size=(3, 32, 32))
    acc = DepthAccumulator()
    acc.update(gt / 2.0, gt)
    r = acc.result()
    assert r["median_scale"] == pytest.approx(2.0, rel=1e-4)
    assert r["median_scale_std"] == pytest.approx(0.0, abs=1e-12)
    assert r["abs_rel"] == pytest.approx(0.5)  # metric: no median scaling applied
    spread = DepthAccumulator()
    spread.update(gt[0] / 2.0, gt[0])
    spread.update(gt[1] / 4.0, gt[1])
    assert spread.result()["median_scale_std"] == pytest.approx(1.0)  # std of {2, 4}


def test_depth_accumulator_rejects_bad_input_and_empty_results():
    acc = DepthAccumulator()
    with pytest.raises(ValueError, match="differs"):
        acc.update(np.ones((2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        acc.update(np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="bool mask"):
        acc.update(np.ones((2, 2)), np.ones((2, 2)), valid=np.ones((2, 2)))
    acc.update(np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="4 excluded"):
        acc.result()


# -- segmentation -------------------------------------------------------------------------------
def test_three_class_confusion_gives_exact_ious():
    gt = np.array([[0, 0, 0, 1], [1, 2, 2, 2]], np.uint8)
    pred = np.array([[0, 0, 1, 1], [2, 2, 2, 0]], np.uint8)
    acc = SegAccumulator(n_classes=3)
    acc.update(pred, gt)
    r = acc.result()
    assert r["confusion"] == [[2, 1, 0], [0, 1, 1], [1, 0, 2]]
    assert r["iou"] == pytest.approx([2 / 4, 1 / 3, 2 / 4])
    assert r["miou"] == pytest.approx(4 / 9)
    assert r["miou_classes"] == [0, 1, 2]
    assert r["pixel_accuracy"] == pytest.approx(5 / 8)
    assert r["pixels"] == 8
    fg = SegAccumulator(n_classes=3, exclude=(0,))
    fg.update(pred, gt)
    assert fg.result()["miou"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    assert fg.result()["pixel_accuracy"] == pytest.approx(5 / 8)


def test_absent_classes_are_nan_and_only_true_classes_are_averaged():
    gt = np.array([[0, 0, 1, 1, 255]], np.uint8)
    pred = np.array([[0, 3, 1, 1, 4]], np.uint8)  # 3 predicted but never true; 4 under ignore
    acc = SegAccumulator(n_classes=5, ignore=255)
    acc.update(pred, gt)
    r = acc.result()
    assert r["iou"][:4] == pytest.approx([0.5, 1.0, math.nan, 0.0], nan_ok=True)
    assert math.isnan(r["iou"][4])
    assert r["miou_classes"] == [0, 1]
    assert r["miou"] == pytest.approx(0.75)
    assert r["ignored"] == 1 and r["pixels"] == 4


def test_seg_accumulator_rejects_labels_out_of_range():
    acc = SegAccumulator(n_classes=5)
    with pytest.raises(ValueError, match=r"gt: labels \[7\]"):
        acc.update(np.zeros((2, 2), np.uint8), np.full((2, 2), 7, np.uint8))
    with pytest.raises(ValueError, match=r"pred: labels \[5\]"):
        acc.update(np.full((2, 2), 5, np.uint8), np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="integer labels"):
        acc.update(np.zeros((2, 2)), np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="no pixels"):
        acc.result()


def test_iou_from_confusion_matches_the_accumulator():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 4, size=(3, 16, 16), dtype=np.uint8)
    pred = np.where(rng.random(gt.shape) < 0.7, gt, rng.integers(0, 4, gt.shape)).astype(np.uint8)
    acc = SegAccumulator(n_classes=4)
    acc.update(pred, gt)
    cm = np.array(acc.result()["confusion"])
    for c in range(4):
        inter = np.count_nonzero((gt == c) & (pred == c))
        union = np.count_nonzero((gt == c) | (pred == c))
        assert iou_from_confusion(cm)[c] == pytest.approx(inter / union)


# -- figures ------------------------------------------------------------------------------------
def _read_png(path):
    import matplotlib.image

    assert path.stat().st_size > 0
    image = matplotlib.image.imread(path)
    assert image[..., :3].std() > 0.01, "blank image"
    return image


def test_plot_confusion_writes_a_png_of_the_stated_size(tmp_path):
    cm = np.array([[50, 3, 0], [4, 30, 6], [0, 2, 40]])
    out = plot_confusion(cm, ["background", "cartilage", "meniscus"], tmp_path / "cm.png", dpi=50)
    assert out == tmp_path / "cm.png"
    assert _read_png(out).shape[:2] == (7 * 50, 8 * 50)
    with pytest.raises(ValueError, match="2 classes"):
        plot_confusion(cm, ["a", "b"], tmp_path / "x.png")


def test_plot_loss_curves_overlays_runs_with_missing_keys(tmp_path):
    def run(scale, keys):
        return [
            {
                "epoch": e,
                "train": {k: scale / e for k in keys},
                "val": {k: 1.2 * scale / e for k in keys},
            }
            for e in range(1, 6)
        ]

    history = {
        "mono": run(1.0, ("photometric", "translation", "angle", "total")),
        "stereo": run(0.8, ("photometric", "translation", "angle", "total")),
        "self-supervised": run(1.5, ("photometric", "total")),
    }
    history["self-supervised"][2]["val"] = {}  # an epoch without validation
    out = plot_loss_curves(history, tmp_path / "loss.png", units={"translation": "mm"}, dpi=50)
    # four keys → 3 columns, 2 rows
    assert _read_png(out).shape[:2] == (2 * 4 * 50, 3 * 5 * 50)
    single = plot_loss_curves(history["mono"], tmp_path / "one.png", splits=("val",), dpi=50)
    assert _read_png(single).shape[:2] == (2 * 4 * 50, 3 * 5 * 50)
    with pytest.raises(ValueError, match="no values"):
        plot_loss_curves([{"epoch": 1}], tmp_path / "none.png")


def test_plot_depth_examples_writes_a_grid(tmp_path):
    rng = np.random.default_rng(2)
    rgb = [rng.integers(0, 255, (32, 40, 3), dtype=np.uint8), rng.random((32, 40, 3))]
    gt = [rng.uniform(5, 50, (32, 40)) for _ in range(2)]
    gt[0][:5] = 0.0
    pred = [g * 1.1 for g in gt]
    out = plot_depth_examples(rgb, pred, gt, tmp_path / "depth.png", dpi=50)
    assert _read_png(out).shape[:2] == (int((3 * 2 + 0.6) * 50), 12 * 50)
    with pytest.raises(ValueError, match="shapes"):
        plot_depth_examples(rgb, pred, [g[:-1] for g in gt], tmp_path / "bad.png")
