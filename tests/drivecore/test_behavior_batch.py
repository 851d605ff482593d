"""The batched paths of the behaviour descriptions change no value: box centres of many poses
at once, stop-line geometries made in bulk, the distances along a path with one shapely call
per kind, the ego state without the queries a caller does not read, and the lead-vehicle
candidates interpolated at all sample times in one call. Each is compared with the code it
replaces, bit for bit, on logs with turns, lane changes, agents, no agents, no map, an off-grid
timeline and times off the prefetched set."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import shapely

import drivecore.mapquery as mapquery
from drivecore.behavior import LeadStates, ego_path, ego_state_now, lead_vehicle, prefetch_lanes
from drivecore.behavior.batch import SampleBatch
from drivecore.behavior.common import centre_of, window_view
from drivecore.geometry import arc_length
from drivecore.mapquery import MapIndex, PathAhead, map_index
from drivecore.samples import ego_center_xy, ego_centers_xy, ego_states_at
from drivecore.schema import AgentTracks, EgoReference, Log, StopLine, StopLineKind, VectorMap
from drivecore.store import SceneStore
from tests.drivecore.test_behavior_cache import _shifted, _times
from tests.drivecore.test_behavior_shared import _bits, _logs, _valid_now
from tests.drivecore.test_features_logs import straight_log, turn_log


def _distances_plain(index: MapIndex, path: PathAhead) -> dict[str, float | None]:
    """``MapIndex.distances_along`` as it was: one polygon at a time."""
    out: dict[str, float | None] = {"intersection": None, "stop_line": None, "crosswalk": None}
    if len(path.xy) == 0:
        return out
    for lid, (a, _) in zip(path.lane_ids, path.lane_s):
        if index.lane(lid).is_intersection:
            out["intersection"] = a
            break
    line = shapely.LineString(path.xy) if len(path.xy) > 1 else shapely.Point(path.xy[0])

    def first_inside(polys: list[shapely.Geometry]) -> float | None:
        best: float | None = None
        for poly in polys:
            inter = line.intersection(poly)
            if inter.is_empty:
                continue
            pts = shapely.points(shapely.get_coordinates(inter))
            v = float(np.min(shapely.line_locate_point(line, pts)))
            best = v if best is None else min(best, v)
        return best

    near = [index._inter_polys[int(k)] for k in index._inter_tree.query(line, predicate="intersects")]
    v = first_inside(near)
    if v is not None and (out["intersection"] is None or v < out["intersection"]):
        out["intersection"] = v
    stops = index._stop_tree.query(line, predicate="intersects")
    out["stop_line"] = first_inside([index._stop_polys[int(k)] for k in stops])
    cw = index._cw_tree.query(line, predicate="intersects")
    out["crosswalk"] = first_inside([index._cw_polys[int(k)] for k in cw])
    return out


def _center_log(log: Log) -> Log:
    meta = dataclasses.replace(log.meta, ego_reference=EgoReference.CENTER, log_id=log.meta.log_id + "-c")
    return dataclasses.replace(log, meta=meta)


def test_box_centres_of_many_poses_equal_the_single_calls() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-1e4, 1e4, 500), rng.uniform(-1e4, 1e4, 500)
    yaw = np.concatenate([rng.uniform(-np.pi, np.pi, 496), [np.pi, -np.pi, 0.0, -0.0]])
    for log in (straight_log(n_steps=20), _center_log(straight_log(n_steps=20))):
        cx, cy = ego_centers_xy(log.meta, x, y, yaw)
        ref = np.array([ego_center_xy(log.meta, a, b, c) for a, b, c in zip(x, y, yaw)])
        ref_np = np.array([ego_center_xy(log.meta, x[k], y[k], yaw[k]) for k in range(len(x))])
        assert _bits(cx) == _bits(ref[:, 0]) == _bits(ref_np[:, 0])
        assert _bits(cy) == _bits(ref[:, 1]) == _bits(ref_np[:, 1])
        e0, e1 = ego_centers_xy(log.meta, x[:0], y[:0], yaw[:0])
        assert e0.shape == e1.shape == (0,)
    cx, _ = ego_centers_xy(_center_log(straight_log(n_steps=20)).meta, x, y, yaw)
    assert cx is not x and _bits(cx) == _bits(x)


def _prefetched_lanes_plain(
    log: Log, times: list[int]
) -> dict[tuple[float, float, float, float], str | None]:
    """The poses (and answers) ``prefetch_lanes`` remembered before: centres one pose at a time."""
    index = MapIndex(log.map)
    step = 5 * 100_000_000
    offs = np.arange(17, dtype=np.int64) * step
    q = np.unique(np.asarray(times, np.int64)[:, None] + offs[None, :])
    st = ego_states_at(log.ego, q)
    ok = np.flatnonzero(st.valid)
    xs, ys, yaws = st.x_m[ok], st.y_m[ok], st.yaw_rad[ok]
    c = [centre_of(log, xs[j], ys[j], yaws[j]) for j in range(len(ok))]
    if c:
        cxy = np.array(c, np.float64)
        index.remember_current_lanes(cxy[:, 0], cxy[:, 1], yaws)
    return index._current


def test_prefetched_lanes_remember_the_same_poses(monkeypatch: pytest.MonkeyPatch) -> None:
    logs = [lg for lg in _logs() if not lg.map.is_empty]
    logs.append(_center_log(turn_log("left", n_steps=120)))
    for log in logs:
        times = [t for t in _times(log) if _valid_now(log, t)]
        mapquery._CACHE.clear()
        prefetch_lanes(log, times)
        got = map_index(log.map)._current
        ref = _prefetched_lanes_plain(log, times)
        assert len(got) > 10 and list(got.items()) == list(ref.items())


def test_stop_geometries_in_bulk_equal_one_at_a_time() -> None:
    polys = [
        np.array([[0.0, 0.0], [0.0, 3.0]]),
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]]),
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0], [0.0, 0.0]]),
        np.array([[5.0, 5.0], [6.0, 5.0]]),
        np.array([[2.0, 0.0], [3.0, 0.1], [3.0, 2.0], [2.1, 2.2]]),
    ]
    for sel in (polys, polys[:1], polys[1:3], []):
        got = mapquery._stop_geometries(sel)
        ref = [shapely.Polygon(p) if len(p) >= 3 else shapely.LineString(p) for p in sel]
        assert [g.wkb for g in got] == [r.wkb for r in ref]
    m = turn_log("right", n_steps=40).map
    vm = VectorMap(
        m.lanes, m.crosswalks, [*m.stop_lines, StopLine("s2", polys[0], StopLineKind.STOP_SIGN, [])]
    )
    idx = MapIndex(vm)
    assert [g.wkb for g in idx._stop_polys] == [
        (shapely.Polygon(s.polygon) if len(s.polygon) >= 3 else shapely.LineString(s.polygon)).wkb
        for s in vm.stop_lines
    ]


def _paths(log: Log) -> list[PathAhead]:
    out = []
    for t in _times(log):
        if _valid_now(log, t):
            path, _ = ego_path(log, t)
            if path is not None:
                out.append(path)
    return out


def test_distances_along_equal_one_polygon_at_a_time() -> None:
    logs = [lg for lg in _logs() if not lg.map.is_empty]
    n_found = {"intersection": 0, "stop_line": 0, "crosswalk": 0}
    for log in logs:
        index = map_index(log.map)
        paths = _paths(log)
        assert paths
        # a one-point path and one outside every polygon too
        paths += [PathAhead(paths[0].xy[:1], paths[0].s[:1], paths[0].lane_ids[:1], paths[0].lane_s[:1])]
        paths += [PathAhead(paths[0].xy + 1e5, paths[0].s, paths[0].lane_ids, paths[0].lane_s)]
        for p in paths:
            ref = _distances_plain(index, p)
            assert _bits(index.distances_along(p)) == _bits(ref)
            no_cw = index.distances_along(p, crosswalk=False)
            assert no_cw["crosswalk"] is None
            assert _bits({k: v for k, v in no_cw.items() if k != "crosswalk"}) == _bits(
                {k: v for k, v in ref.items() if k != "crosswalk"}
            )
            for k, v in ref.items():
                n_found[k] += v is not None
    assert min(n_found.values()) > 0  # every kind was found on some path


def _leads(log: object, times: list[int], states: LeadStates | None = None) -> list[object]:
    out = []
    for t in times:
        path, straight = ego_path(log, t)  # type: ignore[arg-type]
        cand = None if states is None else states.at(t)
        out.append(
            lead_vehicle(
                log, t, path.xy if path is not None and len(path.xy) >= 2 else straight, candidates=cand
            )  # type: ignore[arg-type]
        )
        out.append(lead_vehicle(log, t, straight, max_lateral_m=4.0, candidates=cand))  # type: ignore[arg-type]
    return out


def test_lead_states_give_the_same_lead_vehicles(tmp_path: Path) -> None:
    logs = [*_logs(), _shifted(straight_log(n_steps=80, log_id="none"), 0)]
    logs[-1].agents = AgentTracks.empty(logs[-1].ego.t_ns)  # no agents at all
    n_leads = 0
    for log in logs:
        times = [t for t in _times(log) if _valid_now(log, t)]
        ref = _leads(log, times)
        n_leads += sum(v is not None for v in ref)
        # every other time in the batch: the rest are interpolated alone
        assert _bits(_leads(log, times, LeadStates(log.agents, times[::2]))) == _bits(ref)
        assert _bits(_leads(log, times, LeadStates(log.agents, [*times, times[0] + 1]))) == _bits(ref)
        assert _bits(_leads(log, times, LeadStates(log.agents, []))) == _bits(ref)
    assert n_leads > 20
    # a store's agents are not read by a log's batch, only when a lead vehicle is asked for
    s = SceneStore(tmp_path / "s")
    s.write(next(lg for lg in logs if lg.meta.log_id == "stopgo"))
    times = _times(s.open("stopgo").load())
    reader = s.open("stopgo")
    batch = SampleBatch(reader, times)  # type: ignore[arg-type]
    assert "agents" not in reader.__dict__
    got = [ego_state_now(reader, t, lead_states=batch.lead_states) for t in times if _valid_now(reader, t)]  # type: ignore[arg-type]
    assert "agents" in reader.__dict__
    assert _bits(got) == _bits([ego_state_now(reader, t) for t in times if _valid_now(reader, t)])  # type: ignore[arg-type]
    assert any(st.lead is not None for st in got)


def test_ego_state_without_lane_and_crosswalk_keeps_every_other_field() -> None:
    seen_cw = 0
    for log in _logs():
        for t in _times(log):
            if not _valid_now(log, t):
                continue
            full = ego_state_now(log, t)
            part = ego_state_now(log, t, lane=False, crosswalk=False)
            assert part.lane is None and part.dist_to_crosswalk_m is None
            assert _bits(dataclasses.replace(full, lane=None, dist_to_crosswalk_m=None)) == _bits(part)
            assert _bits(ego_state_now(log, t, crosswalk=False).lane) == _bits(full.lane)
            seen_cw += full.dist_to_crosswalk_m is not None
    assert seen_cw > 0


def paths_ahead(lengths: tuple[float, ...]) -> Iterator[tuple[float, PathAhead]]:
    """(max length m, path) of every ``path_ahead`` from the ego at the test logs' sample times
    with a valid pose, for each of ``lengths``."""
    for log in [lg for lg in _logs() if not lg.map.is_empty]:
        index = map_index(log.map)
        for t in _times(log):
            if not _valid_now(log, t):
                continue
            w = window_view(log, t, 0.0, 0.0)
            for length in lengths:
                p = index.path_ahead(w.pose.x, w.pose.y, w.pose.yaw, log.route, length)
                if p is not None:
                    yield length, p


def test_trimmed_path_arc_length_is_the_arc_length_of_its_points() -> None:
    """``path_ahead`` extends the arc length it has by the one new step where it trims the
    path at ``max_length_m`` (instead of summing the path again): the same numbers."""
    n_trimmed = 0
    for length, p in paths_ahead((120.0, 33.3, 7.0, 0.5)):
        assert _bits(p.s) == _bits(arc_length(p.xy))
        n_trimmed += bool(abs(p.length_m - length) < 1e-9)
    assert n_trimmed > 50
