"""Depth metrics (DESIGN.md section 5) on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freeomnimvs_ros.core.metrics import (
    METRIC_NAMES,
    PUBLISHED_METRIC_NAMES,
    MetricAccumulator,
    depth_metrics,
    erp_window_extremes,
    erp_window_range,
    format_table,
    invdepth_to_index,
)

MIN_DEPTH = 0.5
STEP = (1 / MIN_DEPTH) / 191  # inverse depth per bin of the 192-bin discretisation


def test_index_mapping_endpoints():
    np.testing.assert_allclose(invdepth_to_index(np.array([0.0, 1 / MIN_DEPTH]), MIN_DEPTH), [0.0, 191.0])
    np.testing.assert_allclose(invdepth_to_index(np.array([10 * STEP]), MIN_DEPTH), [10.0])


def test_matches_geometry_hypotheses():
    erp = pytest.importorskip("freeomnimvs_ros.core.geometry.erp")
    hyp = erp.InvDepthHypotheses(192, MIN_DEPTH)
    inv = np.array([0.0, 0.3, 1.0, 2.0])
    np.testing.assert_allclose(invdepth_to_index(inv, MIN_DEPTH), hyp.invdepth_to_index(inv), rtol=1e-6, atol=1e-6)


def test_two_by_three_hand_computed():
    gt_idx = np.array([[10.0, 20.0, 30.0], [40.0, 50.0, 0.0]])
    err = np.array([[0.5, -2.0, 4.0], [-10.0, 0.0, 7.0]])  # last pixel: sky, invalid
    gt = gt_idx * STEP
    pred = (gt_idx + err) * STEP
    valid = np.array([[True, True, True], [True, False, False]])  # pixel (1,1) excluded explicitly
    sky = gt == 0
    m = depth_metrics(pred, gt, valid, sky, MIN_DEPTH)
    abs_err = np.array([0.5, 2.0, 4.0, 10.0])
    assert m["n_valid"] == 4 and m["n_sky"] == 1
    assert m["bad1"] == pytest.approx(75.0)  # 2, 4, 10 > 1
    assert m["bad3"] == pytest.approx(50.0)  # 4, 10
    assert m["bad5"] == pytest.approx(25.0)  # 10
    assert m["mae"] == pytest.approx(abs_err.mean())
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(abs_err**2)))
    # depth domain: d = 1 / (idx * STEP); AbsRel = |gt_idx / pred_idx - 1|
    gi = np.array([10.0, 20.0, 30.0, 40.0])
    pi = gi + np.array([0.5, -2.0, 4.0, -10.0])
    rel = np.abs(gi / pi - 1)
    assert m["absrel"] == pytest.approx(rel.mean())
    ratio = np.maximum(gi / pi, pi / gi)
    assert m["delta125"] == pytest.approx(100 * np.mean(ratio < 1.25))  # 1.05, 1.11, 1.13 in; 40/30 = 1.33 out
    assert m["delta125"] == pytest.approx(75.0)
    # sky pixel predicted at index 7 -> depth 1/(7*STEP) = 13.6 m < 20 m: phantom obstacle
    assert 1 / (7 * STEP) < 20
    assert m["sky_phantom"] == pytest.approx(100.0)


def test_sky_phantom_threshold():
    gt = np.zeros((1, 4))
    pred = np.array([[0.0, 1 / 25, 1 / 15, 1 / 2]])
    sky = np.ones((1, 4), bool)
    m = depth_metrics(pred, gt, np.zeros((1, 4), bool), sky, MIN_DEPTH)
    assert m["sky_phantom"] == pytest.approx(50.0)
    assert m["n_valid"] == 0 and math.isnan(m["mae"]) and math.isnan(m["rmse"])


def test_sky_and_zero_gt_never_count_as_valid():
    gt = np.array([[0.0, STEP * 10]])
    pred = np.array([[STEP * 100, STEP * 10]])
    m = depth_metrics(pred, gt, np.ones((1, 2), bool), None, MIN_DEPTH)
    assert m["n_valid"] == 1 and m["mae"] == pytest.approx(0.0)
    assert math.isnan(m["sky_phantom"])


def test_zero_prediction_gives_finite_absrel():
    gt = np.array([[STEP * 10]])
    m = depth_metrics(np.zeros((1, 1)), gt, np.ones((1, 1), bool), None, MIN_DEPTH)
    assert math.isfinite(m["absrel"]) and m["absrel"] > 1
    assert m["delta125"] == 0.0
    # ground truth farther than the 1 km cap (finite, so valid) is matched by a prediction of infinity
    far = depth_metrics(np.zeros((1, 1)), np.array([[1e-4]]), np.ones((1, 1), bool), None, MIN_DEPTH)
    assert far["absrel"] == 0.0 and far["delta125"] == 100.0


def test_accumulator_is_pixel_weighted_and_equals_batch():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.05, 1.5, size=(3, 4, 5))
    pred = gt + rng.normal(0, 3 * STEP, size=gt.shape)
    valid = rng.random(gt.shape) < 0.7
    valid[0, :, :] = False
    valid[0, 0, 0] = True  # frame 0: a single pixel
    sky = rng.random(gt.shape) < 0.2
    acc = MetricAccumulator(MIN_DEPTH)
    for b in range(3):
        acc.update(pred[b], gt[b], valid[b], sky[b])
    pooled = acc.result()
    batch = depth_metrics(pred, gt, valid, sky, MIN_DEPTH)
    for key in (*METRIC_NAMES, "n_valid", "n_sky"):
        assert pooled[key] == pytest.approx(batch[key]), key
    assert pooled["n_frames"] == 3
    per_frame_mae = np.mean([depth_metrics(pred[b], gt[b], valid[b], None, MIN_DEPTH)["mae"] for b in range(3)])
    all_err = np.abs(pred - gt)[valid] / STEP
    assert pooled["mae"] == pytest.approx(all_err.mean())
    assert pooled["mae"] != pytest.approx(per_frame_mae)  # not a mean of means


def test_published_protocol_is_percent_of_range_and_a_mean_over_frames():
    """The units of the published tables: error / 192 * 100, thresholds on that, GT index <= 192,
    each frame's metric first and then their mean (the released OmniMVS / RomniStereo evaluation)."""
    # frame 0: index errors 1.5, 4, 8, 12 bins = 0.78, 2.08, 4.17, 6.25 % of the range
    gt0 = np.array([[10.0, 20.0, 30.0, 40.0]])
    err0 = np.array([[1.5, -4.0, 8.0, 12.0]])
    # frame 1: one pixel, 0.96 bins off, and a GT nearer than the sweep (index 200 > 192): left out
    gt1 = np.array([[50.0, 200.0, 60.0, 70.0]])
    err1 = np.array([[0.96, 30.0, 0.0, 0.0]])
    valid1 = np.array([[True, True, False, False]])
    acc = MetricAccumulator(MIN_DEPTH)
    acc.update((gt0 + err0) * STEP, gt0 * STEP, np.ones((1, 4), bool))
    acc.update((gt1 + err1) * STEP, gt1 * STEP, valid1)
    m = acc.result()
    pct0 = np.abs(err0[0]) / 192 * 100
    pct1 = np.array([0.96 / 192 * 100])
    assert m["pub_mae"] == pytest.approx((pct0.mean() + pct1.mean()) / 2)
    assert m["pub_rmse"] == pytest.approx((math.sqrt(np.mean(pct0**2)) + pct1[0]) / 2)
    assert m["pub_bad1"] == pytest.approx((75.0 + 0.0) / 2)  # 2.08, 4.17, 6.25 > 1 %; 0.5 % is not
    assert m["pub_bad3"] == pytest.approx((50.0 + 0.0) / 2)  # 4.17, 6.25; 4 bins (2.08 %) is not > 3
    assert m["pub_bad5"] == pytest.approx((25.0 + 0.0) / 2)
    # the bin-domain metrics pool the pixels and keep the too-near one (30 bins off)
    assert m["bad3"] == pytest.approx(100 * 4 / 6) and m["mae"] == pytest.approx((25.5 + 30.96) / 6)
    # a batch is the same as its frames one by one; a frame without valid pixels is not averaged in
    batch = depth_metrics(np.stack([(gt0 + err0) * STEP, (gt1 + err1) * STEP, gt0 * STEP]),
                          np.stack([gt0 * STEP, gt1 * STEP, gt0 * STEP]),
                          np.stack([np.ones((1, 4), bool), valid1, np.zeros((1, 4), bool)]), None, MIN_DEPTH)
    for key in PUBLISHED_METRIC_NAMES:
        assert batch[key] == pytest.approx(m[key]), key
    assert "% of range" in format_table({"x": m}, columns=PUBLISHED_METRIC_NAMES)


def test_accepts_torch_tensors():
    torch = pytest.importorskip("torch")
    gt = torch.full((2, 3), 10 * STEP, dtype=torch.float32)
    pred = gt + 2 * STEP
    m = depth_metrics(pred, gt, torch.ones(2, 3, dtype=torch.bool), None, MIN_DEPTH)
    assert m["mae"] == pytest.approx(2.0, rel=1e-4)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(np.zeros((2, 3)), np.zeros((2, 4)), np.ones((2, 3), bool))
    with pytest.raises(ValueError, match="non-finite"):
        depth_metrics(np.full((1, 1), np.nan), np.ones((1, 1)), np.ones((1, 1), bool))
    with pytest.raises(ValueError, match="min_depth"):
        depth_metrics(np.ones((1, 1)), np.ones((1, 1)), np.ones((1, 1), bool), min_depth=0)


def test_format_table():
    rows = {
        "omnithings": {"mae": 1.3214, "rmse": 4.1, "bad1": 20.0},
        "sunny": {"mae": float("nan"), "rmse": 2.675},
    }
    table = format_table(rows, columns=("mae", "rmse", "bad1"))
    lines = table.splitlines()
    assert lines[0] == "| dataset | MAE | RMSE | >1 (%) |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2] == "| omnithings | 1.32 | 4.10 | 20.00 |"
    assert lines[3] == "| sunny | - | 2.67 | - |" or lines[3] == "| sunny | - | 2.68 | - |"


@pytest.mark.parametrize("shape", [(7, 11), (5, 2), (1, 1), (6, 3)])
@pytest.mark.parametrize("size", [1, 3, 5])
def test_erp_window_extremes_match_a_pixel_by_pixel_window(shape, size):
    rng = np.random.default_rng(size)
    index = rng.normal(size=shape)
    known = rng.random(shape) > 0.3
    lo, hi = erp_window_extremes(index, known, size)
    h, w = shape
    r = size // 2
    for y in range(h):
        for x in range(w):
            rows = [yy for yy in range(y - r, y + r + 1) if 0 <= yy < h]  # cut at the poles
            values = [index[yy, xx % w] for yy in rows for xx in range(x - r, x + r + 1) if known[yy, xx % w]]
            assert lo[y, x] == (min(values) if values else np.inf)
            assert hi[y, x] == (max(values) if values else -np.inf)


def test_erp_window_range_wraps_in_longitude_and_skips_unknown_pixels():
    index = np.zeros((4, 8))
    index[1, 0] = 10.0  # a step at column 0: its window reaches column 7 across the seam
    known = np.ones((4, 8), bool)
    rng = erp_window_range(index, known)
    assert rng[1, 7] == 10.0 and rng[0, 1] == 10.0 and rng[2, 7] == 10.0
    assert rng[1, 2] == 0.0 and rng[3, 0] == 0.0  # two columns / rows away: flat
    unknown = known.copy()
    unknown[1, 0] = False  # the step is not ground truth (a hole): no edge around it
    assert erp_window_range(index, unknown).max() == 0.0
    assert erp_window_range(index, np.zeros_like(known)).max() == 0.0
    with pytest.raises(ValueError, match="odd"):
        erp_window_range(index, known, size=2)
