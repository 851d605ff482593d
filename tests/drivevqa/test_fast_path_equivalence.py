"""The build's cheaper code paths against the plain forms they replace: nearest images per
camera for all sample times at once, the ego window's positions, the map index's geometries
made in bulk, the speed answer without the full ego state, and the pool workers' allocators."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from drivecore.behavior import ego_state_now
from drivecore.mapquery import MapIndex
from drivecore.samples import EgoStates
from drivecore.schema import Lane, VectorMap
from drivevqa.describe import describe
from drivevqa.generate import _nearest_many
from tests.drivecore.test_features_logs import lane_change_log, turn_log

REPO = Path(__file__).resolve().parents[2]


def _nearest_plain(times: np.ndarray, t: int) -> int | None:
    if not len(times):
        return None
    i = int(np.searchsorted(times, t))
    cand = [int(times[j]) for j in (i - 1, i) if 0 <= j < len(times)]
    return min(cand, key=lambda v: (abs(v - t), v))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-1000, 1000), max_size=8, unique=True),
    st.lists(st.integers(-1100, 1100), min_size=1, max_size=10),
)
def test_nearest_many_is_the_per_sample_nearest_earlier_on_ties(times: list[int], query: list[int]) -> None:
    t = np.asarray(sorted(times), np.int64)
    q = np.asarray(query, np.int64)
    assert _nearest_many(t, q) == [_nearest_plain(t, int(x)) for x in q]


def test_ego_states_xy_is_the_stacked_positions() -> None:
    for n in (0, 1, 101):
        x, y = np.linspace(0, 1, n), np.linspace(5, -3, n)
        z = np.zeros(n)
        xy = EgoStates(np.arange(n), x, y, z, z, z, z, z, z, np.ones(n, bool)).xy
        ref = np.stack([x, y], axis=-1)
        assert xy.dtype == ref.dtype and xy.shape == ref.shape and np.array_equal(xy, ref)
        xy[...] = 0  # a new array: the states are not changed through it
        assert np.array_equal(x, np.linspace(0, 1, n))


def _plain_lane_polygon(ln: Lane, line: shapely.Geometry, width: float) -> shapely.Geometry:
    if ln.left_boundary is not None and ln.right_boundary is not None:
        poly = shapely.Polygon(np.concatenate([ln.left_boundary, ln.right_boundary[::-1]]))
        if not poly.is_valid:
            poly = poly.buffer(0)
        if not poly.is_empty and poly.area > 0:
            return poly
    return line.buffer(width / 2.0, cap_style="flat")


def test_map_index_bulk_geometries_equal_the_per_object_ones() -> None:
    c = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 1.0]])
    lanes = [
        Lane("a", c, c + [0, 1.75], c - [0, 1.75]),
        Lane("b", c + [0, 3.5]),  # no boundaries: buffered centreline
        # a self-crossing ring (bow tie): made valid with buffer(0)
        Lane("c", c + [0, 7], np.array([[0, 8], [20, 6.0]]), np.array([[0, 6.0], [20, 8]])),
        Lane(
            "d", np.array([[0.0, 20.0], [5.0, 20.0]]), np.array([[0, 20.0], [5, 20]]), np.array([[0, 20.0]])
        ),
    ]
    ix = MapIndex(VectorMap(lanes, [], [], [], []))
    for ln, line, poly in zip(lanes, ix._lines, ix._polys):
        assert shapely.to_wkb(line) == shapely.to_wkb(shapely.LineString(ln.centerline))
        want = _plain_lane_polygon(ln, shapely.LineString(ln.centerline), ix.default_width)
        assert shapely.to_wkb(poly) == shapely.to_wkb(want), ln.id
    log = lane_change_log("left", n_steps=120)
    ix = MapIndex(log.map)
    for ln, line, poly in zip(log.map.lanes, ix._lines, ix._polys):
        assert shapely.to_wkb(line) == shapely.to_wkb(shapely.LineString(ln.centerline))
        assert shapely.to_wkb(poly) == shapely.to_wkb(_plain_lane_polygon(ln, line, ix.default_width))


def test_route_lanes_follow_a_changed_route() -> None:
    log = turn_log("left", n_steps=100)
    ix = MapIndex(log.map)
    ids = [ln.id for ln in log.map.lanes]
    route = type(log.route)([ids[0]], [])
    assert ix.route_lane_ids(route) == {ids[0]}
    route.lane_ids.append(ids[1])  # a Route is mutable: the cache must not keep the old answer
    assert ix.route_lane_ids(route) == {ids[0], ids[1]}
    got = ix.route_lane_ids(route)
    got.add("x")  # the caller's copy
    assert "x" not in ix.route_lane_ids(route)


@pytest.mark.parametrize("kind", ["left", "straight"])
def test_speed_answer_is_the_ego_states_speed(kind: str) -> None:
    log = turn_log(kind, n_steps=140)
    for t in log.ego.t_ns[30:60:7]:
        d = describe(log, int(t))
        assert d.speed_mps == round(float(ego_state_now(log, int(t)).speed_mps), 4)
        assert d.speed_mps == round(float(d.structured["ego_state"]["speed_mps"]), 4)


def test_pool_workers_use_the_short_lived_allocators(tmp_path: Path) -> None:
    # in a fresh process (this one may hold a forkserver started with another preload); the
    # task is a function of the script, which the worker imports as its __main__
    script = tmp_path / "probe.py"
    script.write_text(
        "import os, sys\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "def probe(_):\n"
        "    import pyarrow\n"
        "    return pyarrow.default_memory_pool().backend_name, os.environ.get('NUMPY_MADVISE_HUGEPAGE')\n"
        "if __name__ == '__main__':\n"
        "    import drivevqa.build as b\n"
        "    with b._pool(1) as p:\n"
        "        print(*p.submit(probe, 0).result())\n"
        "    print(os.environ.get('NUMPY_MADVISE_HUGEPAGE'))  # the parent is left as it was\n"
    )
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("NUMPY_MADVISE_HUGEPAGE", "ARROW_DEFAULT_MEMORY_POOL")
    }
    out = subprocess.run(
        [sys.executable, str(script), str(REPO)], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["system", "0", "None"]
