"""The published depth's filters (core.output_filter): which pixels go NaN, and which stay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freeomnimvs_ros.core.output_filter import window_depth_ratio, filter_depth

MIN_DEPTH = 1.65  # the Sunny rig's: far_depth = 191 x 1.65 = 315 m


def _columns(depths_m: list[float], height: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """An ERP map whose columns hold ``depths_m`` (inf = sky): (depth, invdepth), float32."""
    depth = np.repeat(np.asarray(depths_m, dtype=np.float32)[None], height, axis=0)
    with np.errstate(divide="ignore"):
        return depth, (1.0 / depth).astype(np.float32)


def test_a_step_edge_loses_the_pixels_whose_window_spans_it_including_across_the_seam():
    # 2 m on the left, a flying pixel at 4 m, 10 m on the right; column 0 wraps to the last one
    depth, inv = _columns([2.0] * 5 + [4.0] + [10.0] * 6)
    out = filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, max_depth_ratio=2.0)
    dropped = np.isnan(out).all(axis=0)
    assert np.isnan(out).any(axis=0).tolist() == dropped.tolist()  # whole columns, poles included
    # 2 -> 4 m is a ratio of 1.99 with the far floor: kept; 4 -> 10 m (2.45) and 2 -> 10 m are not
    assert np.flatnonzero(dropped).tolist() == [0, 5, 6, 11]
    np.testing.assert_array_equal(out[:, ~dropped], depth[:, ~dropped])  # the rest untouched
    assert filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH) is depth  # both off: the same array


def test_sky_next_to_an_object_is_an_edge_but_far_background_next_to_sky_is_not():
    depth, inv = _columns([math.inf] * 4 + [10.0] * 4 + [500.0] * 4)
    ratio = window_depth_ratio(inv, MIN_DEPTH)[0]
    assert ratio[3] == pytest.approx(1 + 315.15 / 10, rel=1e-3)  # (1/10 + 1/315) / (1/315)
    assert ratio[8] == pytest.approx((1 / 10 + 1 / 315.15) / (1 / 500 + 1 / 315.15), rel=1e-3)
    assert ratio[11] == pytest.approx(1 + 315.15 / 500, rel=1e-3)  # 500 m against sky: 1.63, under 2
    assert ratio[1] == 1.0 and ratio[5] == 1.0  # inside the sky and inside the object
    out = filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, max_depth_ratio=2.0)
    assert np.flatnonzero(np.isnan(out[0])).tolist() == [3, 4, 7, 8]
    assert np.isinf(out[0, :3]).all()  # the sky stays +inf (REP 118), not NaN


def test_a_steep_but_continuous_surface_stays():
    # a floor seen from 1 m up, one ERP row (0.94 degrees) apart: depth 1 / sin(elevation)
    elevation = np.radians(np.arange(40, 4, -0.94))
    depth = np.repeat((1.0 / np.sin(elevation)).astype(np.float32)[:, None], 8, axis=1)  # 1.56 to 13.4 m
    inv = (1.0 / depth).astype(np.float32)
    out = filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, max_depth_ratio=2.0)
    assert not np.isnan(out).any()
    # ... until the rows are so far apart in depth that two steps exceed the ratio
    assert np.isnan(filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, max_depth_ratio=1.2)).any()


def test_an_object_thinner_than_the_window_goes_as_documented():
    depth, inv = _columns([10.0] * 5 + [2.0] * 2 + [10.0] * 5)  # a 2-pixel pole at 2 m
    out = filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, max_depth_ratio=2.0)
    assert np.isnan(out[:, 5:7]).all()


def test_both_filters_drop_what_either_drops_and_missing_estimates_stay_missing():
    # 2 m | 10 m, and the pixel on the 10 m side of the edge below min_confidence: the edge is still
    # seen by its neighbours (the ratio is measured on the whole map), so the union is dropped
    depth, inv = _columns([2.0] * 5 + [10.0] * 7)
    confidence = np.ones_like(depth)
    confidence[:, 5] = 0.2
    ones = np.ones_like(depth)
    by_confidence = np.isnan(filter_depth(depth, inv, confidence, MIN_DEPTH, min_confidence=0.5))
    by_ratio = np.isnan(filter_depth(depth, inv, ones, MIN_DEPTH, max_depth_ratio=2.0))
    both = np.isnan(filter_depth(depth, inv, confidence, MIN_DEPTH, min_confidence=0.5, max_depth_ratio=2.0))
    assert np.flatnonzero(by_confidence[0]).tolist() == [5]
    assert np.flatnonzero(by_ratio[0]).tolist() == [0, 4, 5, 11]
    np.testing.assert_array_equal(both, by_confidence | by_ratio)
    inv_nan = inv.copy()
    inv_nan[:, 8] = np.nan  # no estimate in: none out, and no edge around it
    out = filter_depth(depth, inv_nan, ones, MIN_DEPTH, max_depth_ratio=2.0)
    assert np.flatnonzero(np.isnan(out[0])).tolist() == [0, 4, 5, 8, 11]


@pytest.mark.parametrize("kwargs, message", [
    ({"min_confidence": 1.5}, "min_confidence"),
    ({"max_depth_ratio": 0.5}, "max_depth_ratio"),
    ({"max_depth_ratio": 1.0}, "max_depth_ratio"),  # every pixel whose window is not exactly flat
    ({"max_depth_ratio": math.inf}, "max_depth_ratio"),
    ({"max_depth_ratio": math.nan}, "max_depth_ratio"),
])
def test_out_of_range_thresholds_are_named(kwargs, message):
    depth, inv = _columns([5.0] * 4)
    with pytest.raises(ValueError, match=message):
        filter_depth(depth, inv, np.ones_like(depth), MIN_DEPTH, **kwargs)
    with pytest.raises(ValueError, match="min_depth"):
        window_depth_ratio(inv, 0.0)
    with pytest.raises(ValueError, match="one shape"):
        filter_depth(depth, inv[:, :3], np.ones_like(depth), MIN_DEPTH, max_depth_ratio=2.0)
