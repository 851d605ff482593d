"""The shared helpers of the behaviour code against the forms they replace: the vector nearest
native step (against argmin), the polyline steps and resampling from a known arc length (against
np.diff and resample_polyline's own measuring), the wrapped heading change and the instruction
step codes (against their written-out expressions), bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from drivecore.behavior.common import heading_change
from drivecore.behavior.controls import indicator_config
from drivecore.behavior.instructions import step_codes
from drivecore.behavior.meta_actions import MetaActionConfig
from drivecore.geometry.polyline import arc_length, headings, resample_polyline, segment_lengths
from drivecore.samples import nearest_native_index, nearest_native_indices
from tests.drivecore.test_behavior_shared import _bits


def test_nearest_native_indices_equal_argmin_ties_to_the_earlier() -> None:
    rng = np.random.default_rng(11)
    n_ties = n_outside = 0
    for case in range(200):
        n = int(rng.integers(1, 40))
        # strictly increasing, with even gaps so that midpoints are exact ties
        times = np.cumsum(rng.integers(1, 6, n) * 2).astype(np.int64) + int(rng.integers(-(10**12), 10**12))
        mids = (times[1:] + times[:-1]) // 2
        span = int(times[-1] - times[0]) + 20
        q = np.concatenate(
            [
                times,
                mids,
                mids + 1,
                mids - 1,
                times[0] - rng.integers(1, 50, 3),
                times[-1] + rng.integers(1, 50, 3),
                times[0] + rng.integers(-10, span, 30),
            ]
        ).astype(np.int64)
        rng.shuffle(q)
        want = np.abs(times[None, :] - q[:, None]).argmin(axis=1)
        got = nearest_native_indices(times, q)
        assert got.tolist() == want.tolist(), case
        assert [nearest_native_index(times, int(x)) for x in q] == want.tolist()
        d = np.abs(times[None, :] - q[:, None])
        n_ties += int(((d == d.min(axis=1, keepdims=True)).sum(axis=1) > 1).sum())
        n_outside += int(((q < times[0]) | (q > times[-1])).sum())
    assert n_ties > 1000 and n_outside > 1000  # both cases were exercised
    # a tie picks the earlier one; one time answers everything; no time is an error
    assert nearest_native_indices(np.array([0, 10, 20]), np.array([5, 15, 16, -3, 99])).tolist() == [
        0,
        1,
        2,
        0,
        2,
    ]
    assert nearest_native_indices(np.array([7]), np.array([-5, 7, 100])).tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="no times"):
        nearest_native_indices(np.zeros(0, np.int64), np.array([1]))


def _polylines() -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    out = []
    for k in range(200):
        n = int(rng.integers(1, 30))
        xy = np.cumsum(rng.normal(0, 3, (n, 2)) * 10.0 ** rng.integers(-3, 3), 0)
        if k % 3 == 0 and n > 2:
            xy[n // 2] = xy[n // 2 - 1]  # a repeated point (a zero-length step)
        if k % 11 == 0:
            xy[:] = xy[0]  # no length at all
        out.append(xy)
    return out


def test_polyline_steps_and_resampling_from_a_known_arc_length() -> None:
    for xy in _polylines():
        assert _bits(segment_lengths(xy)) == _bits(np.hypot(*np.diff(xy, axis=0).T))
        assert _bits(arc_length(xy)) == _bits(
            np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        )
        if len(xy) > 1:
            d = np.diff(xy, axis=0)
            h = np.arctan2(d[:, 1], d[:, 0])
            assert _bits(headings(xy)) == _bits(np.concatenate([h, h[-1:]]))
        s = arc_length(xy)
        for n in (1, 2, 7, 50):
            assert _bits(resample_polyline(xy, n, s)) == _bits(resample_polyline(xy, n))
    with pytest.raises(ValueError):
        resample_polyline(np.zeros((2, 2)), 0, np.array([0.0, 1.0]))


def test_heading_change_and_step_codes_equal_their_written_out_forms() -> None:
    rng = np.random.default_rng(9)
    stack = rng.normal(0, 2.5, (40, 33))
    for k in (1, 2, 5, 33):
        part = stack[:, 3 : 3 + k]
        want = (np.mod(np.diff(part, axis=1) + np.pi, 2 * np.pi) - np.pi).sum(axis=1)
        assert _bits(heading_change(part)) == _bits(want)
        for row in part:
            one = float(np.sum(np.mod(np.diff(row) + np.pi, 2 * np.pi) - np.pi))
            assert _bits(float(heading_change(row))) == _bits(one)
    h = rng.normal(0, 0.6, (30, 80))
    ds = np.abs(rng.normal(0, 0.2, (30, 80)))
    h[0, :4], ds[0, :4] = [0.5, -0.5, 0.0, 0.0], [0.0, 0.0, 0.1, 0.1000001]  # the bands' edges
    want = np.where(h > 0.5, 1, np.where(h < -0.5, 2, np.where(ds > 0.1, 0, 3)))
    assert _bits(step_codes(h, ds)) == _bits(want)
    assert step_codes(h, ds)[0, :4].tolist() == [3, 3, 3, 0]
    assert set(np.unique(want).tolist()) == {0, 1, 2, 3}


def test_indicator_config_is_control_signals_indicator_bands() -> None:
    assert indicator_config() == MetaActionConfig(
        speed_horizon_s=4.0, direction_horizon_s=4.0, lane_change_horizon_s=4.0, turn_rad=0.5
    )
    assert indicator_config(12.0, 0.3) == MetaActionConfig(
        speed_horizon_s=8.0, direction_horizon_s=8.0, lane_change_horizon_s=8.0, turn_rad=0.3
    )
