"""Logs of one map share one map index's geometry (keyed by the map's content), each with its
own per-pose memos: the same answers as a fresh index per log, and a build's candidates are
unchanged by the sharing."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import drivecore.mapquery as mapquery
from drivecore.behavior import control_signals, ego_state_now, meta_actions, route_instructions
from drivecore.geometry import project_to_polyline
from drivecore.mapquery import MapIndex, map_index
from drivecore.store import LogReader, SceneStore
from drivevqa.generate import DriveVQAConfig, log_candidates
from tests.drivecore.test_behavior_shared import _bits
from tests.drivecore.test_features_logs import lane_change_log, straight_log
from tests.drivevqa.helpers import store_of, with_cameras


def _answers(index: MapIndex, poses: list[tuple[float, float, float]]) -> list[object]:
    out: list[object] = []
    for x, y, yaw in poses:
        path = index.path_ahead(x, y, yaw, max_length_m=80.0)
        out += [index.current_lane(x, y, yaw), index.lane_position(x, y, yaw), path]
        out.append(None if path is None else index.distances_along(path))
    return out


def test_a_shared_index_answers_as_a_fresh_one() -> None:
    log = lane_change_log("left", n_steps=140)
    twin = copy.deepcopy(log.map)
    key = "one map's content"
    first = map_index(log.map, key)
    shared = map_index(twin, key)
    assert shared is not first and shared.map is twin
    assert shared._line_tree is first._line_tree and shared._dense is first._dense  # the geometry
    assert shared._current is not first._current  # the memos: each its own
    rng = np.random.default_rng(5)
    poses = [
        (float(x), float(y), float(w))
        for x, y, w in zip(rng.uniform(0, 300, 60), rng.uniform(-2, 6, 60), rng.normal(0, 0.2, 60))
    ]
    ref = _answers(MapIndex(twin), poses)
    assert _bits(_answers(shared, poses)) == _bits(ref)
    assert _bits(_answers(first, poses)) == _bits(ref)
    assert any(a is not None for a in ref[::4])


def test_content_keys_are_the_map_files_bytes(tmp_path: Path) -> None:
    """Logs share a map index only when their map files have the same bytes: a lane boundary
    changed behind the manifest (the centrelines and every count as before) is another key,
    and its log gets an index of its own."""
    store = store_of(tmp_path, [straight_log(n_steps=60, log_id="a"), straight_log(n_steps=60, log_id="b")])
    a, b = (SceneStore(store).open(k) for k in ("a", "b"))
    key = a.map_content_key()
    assert key is not None and key == b.map_content_key()
    lanes = pq.read_table(b.folder / "lanes.parquet")
    left = lanes.column("left_boundary").to_pylist()
    left[0] = [v + 2.0 if k % 2 else v for k, v in enumerate(left[0])]  # a wider first lane (x, y, ...)
    i = lanes.schema.get_field_index("left_boundary")
    pq.write_table(
        lanes.set_column(i, lanes.schema.field(i), pa.array(left, lanes.schema.field(i).type)),
        b.folder / "lanes.parquet",
    )
    altered = LogReader(b.folder)
    assert altered.map_content_key() not in (None, key)
    mapquery._BY_CONTENT.clear()
    ia = map_index(a.map, a.map_content_key())
    ib = map_index(altered.map, altered.map_content_key())
    assert ib._poly_tree is not ia._poly_tree
    assert _bits(ib.width(0)) == _bits(MapIndex(altered.map).width(0)) != _bits(ia.width(0))


def test_candidates_of_logs_sharing_a_map_are_unchanged(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    agents = [{"x0": 25.0, "y0": 0.0, "vx": 9.0, "id": "lead"}]
    logs = [
        with_cameras(straight_log(n_steps=150, log_id="a", agents=agents), every=5),
        with_cameras(straight_log(speed=6.0, n_steps=160, y=3.5, log_id="b", agents=agents), every=5),
        with_cameras(straight_log(speed=12.0, n_steps=150, x0=40.0, log_id="c"), every=5),
    ]
    store = store_of(tmp_path, logs)
    cfgs = [
        DriveVQAConfig(stride_s=0.7),
        DriveVQAConfig(stride_s=0.9, instruction_source="route", tasks_per_sample=8),
    ]
    mapquery._BY_CONTENT.clear()
    readers = sorted(SceneStore(store), key=lambda r: r.log_id)
    got = [log_candidates(r, c) for c in cfgs for r in readers]
    indexes = [mapquery._CACHE[r.map] for r in readers]
    assert indexes[1]._poly_tree is indexes[0]._poly_tree  # shared
    facts = [
        (meta_actions(r, t), control_signals(r, t), ego_state_now(r, t), route_instructions(r, t))
        for r in readers
        for t in r.ego.t_ns[25:-85:7].tolist()
    ]
    # without the sharing: every log its own index
    monkeypatch.setattr(LogReader, "map_content_key", lambda self: None)
    mapquery._BY_CONTENT.clear()
    fresh = sorted(SceneStore(store), key=lambda r: r.log_id)
    ref = [log_candidates(r, c) for c in cfgs for r in fresh]
    assert mapquery._CACHE[fresh[1].map]._poly_tree is not mapquery._CACHE[fresh[0].map]._poly_tree
    assert [(g.rows, g.counts) for g in got] == [(r.rows, r.counts) for r in ref]
    ref_facts = [
        (meta_actions(r, t), control_signals(r, t), ego_state_now(r, t), route_instructions(r, t))
        for r in fresh
        for t in r.ego.t_ns[25:-85:7].tolist()
    ]
    assert _bits(facts) == _bits(ref_facts)
    assert sum(len(g.rows) for g in got) > 30


def test_projection_on_a_resampled_lane_equals_project_to_polyline() -> None:
    index = MapIndex(lane_change_log("right", n_steps=60).map)
    rng = np.random.default_rng(9)
    for i in range(len(index.lanes)):
        d = index.dense(i)
        lo, hi = d.center.min(axis=0) - 5.0, d.center.max(axis=0) + 5.0
        pts = rng.uniform(lo, hi, (40, 2)).tolist() + [d.center[0].tolist(), d.center[-1].tolist()]
        for x, y in pts:
            want = project_to_polyline(d.center, np.array([x, y]), d.s)[0]
            assert _bits(index._dense_s_of(i, x, y)) == _bits(want)
