"""The shared per-sample paths of the behaviour descriptions change no value.

The behaviour functions of one sample time read their ego windows as read-only slices of one
shared 2 s / 8 s window (``drivecore.behavior.common.window_view``), the map index remembers lane
positions per pose and picks the current lane's search radius from the nearest polygon, and the
instructions compare headings in Python floats. Each test compares against the plain form it
replaces (the code before), bit for bit, on logs with turns, lane changes, a stop-and-go,
agents, no map, a timeline off the 100 ms grid, and windows running past the log's ends.
"""

from __future__ import annotations

import dataclasses
import importlib
import struct
from typing import Any

import numpy as np
import pytest

import drivecore.behavior.common as common
import drivecore.mapquery as mapquery
from drivecore.behavior import (
    control_signals,
    ego_path,
    ego_state_now,
    ego_window,
    future_waypoints,
    gt_instructions,
    history_waypoints,
    instruction_segments,
    meta_actions,
    route_instructions,
    route_poses,
    window_view,
)
from drivecore.behavior.instructions import InstructionSegment
from drivecore.behavior.meta_actions import MetaActionConfig
from drivecore.geometry import arc_length, project_to_polyline, wrap_angle
from drivecore.mapquery import _CURRENT_LANE_RADII, MapIndex, map_index
from drivecore.schema import AgentType, Log, VectorMap
from tests.drivecore.test_behavior_cache import _shifted, _times
from tests.drivecore.test_features_logs import lane_change_log, straight_log, turn_log

# the modules (the package's names are the functions, so by import_module)
_PATCHED = tuple(
    importlib.import_module(f"drivecore.behavior.{m}")
    for m in ("controls", "instructions", "meta_actions", "state", "waypoints")
)
state_mod = importlib.import_module("drivecore.behavior.state")
meta_mod = importlib.import_module("drivecore.behavior.meta_actions")


def _logs() -> list[Log]:
    agents = [
        {"x0": 25.0, "y0": 0.0, "vx": 9.0, "id": "lead"},
        {"x0": 10.0, "y0": 3.5, "vx": 11.0, "id": "beside"},
        {"x0": 60.0, "y0": 0.2, "vx": 4.0, "id": "slow"},
    ]
    nomap = straight_log(n_steps=120, log_id="nomap")
    nomap.map = VectorMap()
    return [
        turn_log("left", n_steps=160),
        turn_log("right", n_steps=160, steering=True),
        lane_change_log("left", n_steps=140),
        lane_change_log("right", n_steps=140),
        straight_log(
            speed=lambda t: np.clip(np.abs(t - 5.0) * 2.0 - 1.0, 0.0, 12.0),
            n_steps=150,
            agents=agents,
            log_id="stopgo",
        ),
        straight_log(speed=lambda t: 2.0 + 0.9 * t, n_steps=140, agents=agents, log_id="accel"),
        nomap,
        _shifted(straight_log(n_steps=120, log_id="shifted"), 37_000_000),
        _shifted(lane_change_log("right", n_steps=130), 3_000_000, jitter=True),
    ]


def _bits(v: Any) -> Any:
    """A comparable form in which floats compare by their bits (NaN and -0.0 included)."""
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, float | np.floating):
        return ("f", struct.pack("<d", float(v)))
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return (type(v).__name__, tuple(_bits(getattr(v, f.name)) for f in dataclasses.fields(v)))
    if isinstance(v, dict):
        return tuple((k, _bits(x)) for k, x in v.items())
    if isinstance(v, list | tuple):
        return tuple(_bits(x) for x in v)
    return v


def _valid_now(log: Log, t: int) -> bool:
    return bool(common._direct(log.ego, t, 0, 0).valid[0])


@pytest.mark.parametrize(
    "window", [(2.0, 8.0), (0.0, 0.0), (1.0, 8.0), (0.0, 8.0), (0.0, 4.0), (2.0, 0.0), (0.5, 3.0), (3.0, 9.0)]
)
def test_window_view_is_bitwise_ego_window_and_read_only(window: tuple[float, float]) -> None:
    past, fut = window
    for log in _logs():
        for t in _times(log):
            if not _valid_now(log, t):
                with pytest.raises(ValueError, match="no ego state"):
                    window_view(log, t, past, fut)
                continue
            ref = ego_window(log, t, past, fut)
            for _ in range(2):  # fresh, then from the memo
                got = window_view(log, t, past, fut)
                assert _bits(got) == _bits(ref)
            if window != (3.0, 9.0):  # beyond the shared window: a plain (writable) window
                assert not got.local_xy.flags.writeable and not got.states.x_m.flags.writeable
                with pytest.raises(ValueError):
                    got.states.x_m[0] = 1.0
    # the public window stays the caller's copy
    log = straight_log(n_steps=60)
    t = int(log.ego.t_ns[0]) + 2_000_000_000
    w = ego_window(log, t)
    w.states.x_m[:] = 1e9
    assert _bits(window_view(log, t)) == _bits(ego_window(log, t))


def _all_facts(log: Log) -> list[Any]:
    out: list[Any] = []
    has_map = not log.map.is_empty
    ind_cfg = MetaActionConfig(speed_horizon_s=4.0, direction_horizon_s=4.0, lane_change_horizon_s=4.0)
    for t in _times(log):
        if not _valid_now(log, t):
            continue
        row: list[Any] = [
            future_waypoints(log, t),
            history_waypoints(log, t),
            future_waypoints(log, t, 1.0, 6.0),
            meta_actions(log, t),
            meta_actions(log, t, ind_cfg),
            control_signals(log, t),
            gt_instructions(log, t),
            gt_instructions(log, t, 5.0, heading_rad=0.3),
            ego_state_now(log, t),
        ]
        if has_map:
            row += [route_instructions(log, t), route_poses(log, t), ego_path(log, t)]
        out.append(_bits(row))
    return out


def test_behaviour_functions_equal_their_own_window_per_call(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every function on the shared window against the same function reading a fresh window of
    its own (``ego_window``, the code before), on every log and sample time."""
    logs = _logs()
    got = [_all_facts(lg) for lg in logs]
    for m in _PATCHED:
        monkeypatch.setattr(m, "window_view", common.ego_window)
    common._SHARED.clear()
    ref = [_all_facts(lg) for lg in logs]
    assert got == ref
    assert sum(len(r) for r in ref) > 200


def _current_lane_plain(index: MapIndex, x: float, y: float, yaw: float, max_radius_m: float) -> str | None:
    """The radius loop as it was: every radius's candidates by a Python scan."""
    import shapely

    p = shapely.Point(x, y)
    idx = index._poly_tree.query(p, predicate="dwithin", distance=max_radius_m)
    if len(idx) == 0:
        return None
    d = shapely.distance(index._polys_arr[idx], p)
    for r in _CURRENT_LANE_RADII:
        if r > max_radius_m + 1e-9:
            break
        cand = [int(idx[k]) for k in range(len(idx)) if d[k] <= r]
        if len(cand) == 1:
            return index.ids[cand[0]]
        if cand:
            best = min(cand, key=lambda i: (*index._heading_error_dist(i, x, y, yaw), index.ids[i]))
            return index.ids[best]
    return None


def test_current_lane_and_lane_position_equal_the_plain_queries() -> None:
    rng = np.random.default_rng(11)
    n_multi = 0
    for log in _logs():
        if log.map.is_empty:
            continue
        index = map_index(log.map)
        fresh = MapIndex(log.map)
        poses = []
        for ln in log.map.lanes:
            for p in ln.centerline[:: max(1, len(ln.centerline) // 8)]:
                for scale in (0.0, 0.3, 1.5, 4.0):
                    d = rng.normal(0.0, scale, 2)
                    poses.append((float(p[0] + d[0]), float(p[1] + d[1]), float(rng.uniform(-np.pi, np.pi))))
        for x, y, yaw in poses + poses[::-1]:
            for r in (3.0, 1.0, 0.05, 1.55):
                want = _current_lane_plain(fresh, x, y, yaw, r)
                assert fresh._current_lane(x, y, yaw, r) == want
                if r == 3.0:
                    assert index.current_lane(x, y, yaw) == want
            pos = index.lane_position(x, y, yaw)
            assert _bits(pos) == _bits(fresh._lane_position(x, y, yaw))
            assert _bits(index.lane_position(x, y, yaw)) == _bits(pos)
            import shapely

            near = fresh._poly_tree.query(shapely.Point(x, y), predicate="dwithin", distance=3.0)
            n_multi += len(near) > 1
    assert n_multi > 50  # the heading-error tie-break between several lanes is exercised


def test_batch_remembered_lanes_equal_single_queries() -> None:
    rng = np.random.default_rng(12)
    for log in _logs():
        if log.map.is_empty:
            continue
        fresh = MapIndex(log.map)
        pts = np.concatenate([ln.centerline[:: max(1, len(ln.centerline) // 10)] for ln in log.map.lanes])
        pts = pts + rng.normal(0.0, 1.2, pts.shape)
        far = pts[:5] + 50.0  # off the map: no lane
        xy = np.concatenate([pts, far, pts[:7]])  # repeated poses too
        yaws = rng.uniform(-np.pi, np.pi, len(xy))
        yaws[-7:] = yaws[:7]
        for r in (3.0, 1.0):
            batch = MapIndex(log.map)
            batch.remember_current_lanes(xy[:, 0], xy[:, 1], yaws, r)
            for (x, y), yaw in zip(xy.tolist(), yaws.tolist()):
                assert batch._current[(x, y, yaw, r)] == _current_lane_plain(fresh, x, y, yaw, r)
                assert batch.current_lane(x, y, yaw, r) == fresh._current_lane(x, y, yaw, r)


def test_prefetched_lanes_serve_every_meta_action_query(monkeypatch: pytest.MonkeyPatch) -> None:
    """After ``prefetch_lanes`` the lane-change queries of ``meta_actions`` at those sample times
    are all lookups, with the answers of a fresh index."""
    calls: list[tuple[float, ...]] = []
    real = MapIndex._current_lane

    def counting(self: MapIndex, *a: float) -> str | None:
        calls.append(a)
        return real(self, *a)

    for log in _logs():
        if log.map.is_empty:
            continue
        t = log.ego.t_ns
        times = list(range(int(t[0]) + 2_000_000_000, int(t[-1]) - 8_000_000_000, 1_000_000_000))
        ref = [_bits(meta_actions(log, x)) for x in times]
        index = MapIndex(log.map)
        with monkeypatch.context() as m:
            m.setitem(mapquery._CACHE, log.map, index)
            meta_mod.prefetch_lanes(log, times)
            m.setattr(MapIndex, "_current_lane", counting)
            calls.clear()
            assert [_bits(meta_actions(log, x)) for x in times] == ref
            assert calls == [] and len(index._current) > len(times)


def _segments_plain(
    poses: np.ndarray,
    heading_rad: float = 0.5,
    stop_step_m: float = 0.1,
    drop_stop: bool = True,
    min_path_m: float = 0.5,
) -> list[InstructionSegment]:
    p = np.asarray(poses, np.float64).reshape(-1, 3)
    if not len(p):
        return []
    xy = np.concatenate([[[0.0, 0.0]], p[:, :2]])
    ds = np.hypot(*np.diff(xy, axis=0).T)
    if drop_stop and float(ds.sum()) < min_path_m:
        return [InstructionSegment("stop", 0.0)]
    cmds = np.where(
        p[:, 2] > heading_rad,
        "left",
        np.where(p[:, 2] < -heading_rad, "right", np.where(ds > stop_step_m, "straight", "stop")),
    )
    segs: list[list[Any]] = []
    for c, d in zip(cmds.tolist(), ds.tolist()):
        if drop_stop and c == "stop":
            continue
        if segs and segs[-1][0] == c:
            segs[-1][1] = float(segs[-1][1]) + d
        else:
            segs.append([c, d])
    return [InstructionSegment(str(c), round(float(d), 2)) for c, d in segs]


def test_instruction_segments_equal_the_elementwise_form() -> None:
    rng = np.random.default_rng(3)
    for k in range(400):
        n = int(rng.integers(0, 40))
        steps = rng.choice([0.0, 0.05, 0.5, 1.2], size=n)
        xy = np.cumsum(np.stack([steps, rng.normal(0, 0.2, n)], -1), axis=0)
        h = rng.choice([0.0, 0.5, -0.5, 0.7, -0.9, 0.2, np.nan], size=n)
        poses = np.concatenate([xy, h[:, None]], -1)
        kw: dict[str, Any] = {}
        if k % 3 == 1:
            kw = {"heading_rad": 0.2, "stop_step_m": 0.3}
        if k % 5 == 2:
            kw["drop_stop"] = False
        if k % 7 == 3:
            kw["min_path_m"] = 5.0
        assert instruction_segments(poses, **kw) == _segments_plain(poses, **kw)


def test_instruction_path_length_is_the_sum_of_steps() -> None:
    for log in _logs():
        for t in _times(log)[::3]:
            if not _valid_now(log, t):
                continue
            for ins, poses in (
                (gt_instructions(log, t), None),
                (route_instructions(log, t), route_poses(log, t)),
            ):
                if poses is None:
                    w = ego_window(log, t, 0.0, 8.0)
                    sl = w.future()
                    poses = np.concatenate([w.local_xy[sl], w.local_yaw[sl, None]], -1)[w.states.valid[sl]]
                if ins.source == "route" and not len(poses):
                    assert ins.path_length_m == 0.0
                    continue
                want = float(np.hypot(*np.diff(np.concatenate([[[0.0, 0.0]], poses[:, :2]]), axis=0).T).sum())
                assert struct.pack("<d", ins.path_length_m) == struct.pack("<d", want)


def test_lead_rows_equal_isin() -> None:
    rng = np.random.default_rng(5)
    lead = [int(t) for t in state_mod.LEAD_TYPES]
    for n in (0, 1, 7, 71, 300):
        types = rng.integers(0, max(int(t) for t in AgentType) + 1, n).astype(np.int8)
        want = np.flatnonzero(np.isin(types.astype(int), lead))
        got = state_mod._lead_rows(types)
        assert got.dtype == want.dtype and np.array_equal(got, want)


def test_projection_with_a_known_arc_length_is_the_same() -> None:
    rng = np.random.default_rng(9)
    for _ in range(200):
        poly = np.cumsum(rng.normal(0, 2.0, (int(rng.integers(2, 30)), 2)), axis=0)
        p = rng.normal(0, 10.0, 2)
        a = project_to_polyline(poly, p)
        b = project_to_polyline(poly, p, arc_length(poly))
        assert _bits(a) == _bits(b)


def test_wrap_angle_of_a_slice_is_the_slice_of_wrap_angle() -> None:
    """Why a view's local headings equal a smaller window's: the wrap is elementwise."""
    a = np.random.default_rng(1).uniform(-20, 20, 101)
    full = np.asarray(wrap_angle(a - 0.3))
    for lo, hi in ((20, 21), (20, 101), (0, 21), (10, 101)):
        assert full[lo:hi].tobytes() == np.asarray(wrap_angle(a[lo:hi] - 0.3)).tobytes()


def test_remembered_successor_choice_equals_a_fresh_pick() -> None:
    for log in _logs():
        if log.map.is_empty:
            continue
        index = map_index(log.map)
        ids = [ln.id for ln in log.map.lanes]
        for i, ln in enumerate(log.map.lanes):
            succ = [s for s in ln.successors if s in index.index_of] or ids[:3]
            for on_route in (set(), {succ[-1]}, set(ids)):
                for _ in range(2):  # fresh, then remembered
                    got = index._pick_successor(i, succ, on_route)
                    routed = [s for s in succ if s in on_route]
                    assert got == MapIndex(log.map)._least_turn(i, routed or succ)
        # and whole paths from a warm index equal those of a fresh one
        fresh = MapIndex(log.map)
        for ln in log.map.lanes:
            for p in ln.centerline[:: max(1, len(ln.centerline) // 4)]:
                yaw = float(
                    np.arctan2(
                        ln.centerline[-1, 1] - ln.centerline[0, 1], ln.centerline[-1, 0] - ln.centerline[0, 0]
                    )
                )
                a = index.path_ahead(float(p[0]), float(p[1]), yaw, log.route)
                b = fresh.path_ahead(float(p[0]), float(p[1]), yaw, log.route)
                assert _bits(a) == _bits(b)


def test_format_waypoints_equals_the_per_value_form() -> None:
    from drivecore.behavior import format_waypoints
    from drivecore.behavior.waypoints import _signed

    rng = np.random.default_rng(4)
    special = np.array([0.0, -0.0, -0.004, 0.005, -0.005, 0.015, 2.675, -1e-12, 1e6, np.nan, np.inf, -np.inf])
    for n in (0, 1, 2, 16, 40):
        pts = rng.normal(0, 30, (n, 2))
        if n:
            pts.ravel()[: min(2 * n, len(special))] = special[: min(2 * n, len(special))]
        v = [_signed(x) for x in pts.ravel().tolist()]
        want = (
            "[PT]"
            if not n
            else "[PT, " + ", ".join(f"({v[i]}, {v[i + 1]})" for i in range(0, len(v), 2)) + "]"
        )
        assert format_waypoints(pts) == want
