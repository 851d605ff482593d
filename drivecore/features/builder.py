"""The sample feature builder shared by training and evaluation.

:func:`build_features` returns, for one sample time of a log, exactly the tensors of the feature
contract (``notes/features_contract.md``): GameFormer-style (``gf_*``), PlanTF-style (``ptf_*``),
the auxiliary labels (``aux_*``) and metadata. Everything is in the ego frame at the current time:
the log's ego reference point at the origin, yaw 0, x forward, y left. Padded entries are zero and
masked False. :func:`feature_spec` lists every key with its shape and dtype.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivecore.errors import DriveCoreError
from drivecore.features.config import FeatureConfig
from drivecore.geometry import SE2, headings, resample_polyline
from drivecore.mapquery import NO_LANE_CHANGE, MapIndex, detect_lane_changes, map_index
from drivecore.samples import (
    AgentStates,
    EgoStates,
    LogLike,
    agent_states_at,
    ego_center_xy,
    ego_states_at,
    grid_times,
)
from drivecore.schema import AgentType, LaneKind, TrafficLightState

F32 = np.float32

# category codes: GameFormer one-hot column (vehicle, pedestrian, bicycle) and PlanTF category
_GF_TYPE = {
    AgentType.VEHICLE: 0,
    AgentType.TRUCK_BUS: 0,
    AgentType.MOTORCYCLE: 0,
    AgentType.PEDESTRIAN: 1,
    AgentType.BICYCLE: 2,
}
# GameFormer's lane light one-hot order is GREEN, YELLOW, RED, UNKNOWN
_GF_TL_COL = {
    TrafficLightState.GREEN: 0,
    TrafficLightState.YELLOW: 1,
    TrafficLightState.RED: 2,
    TrafficLightState.UNKNOWN: 3,
}
VELOCITY_ACCELERATE, VELOCITY_DECELERATE, VELOCITY_KEEP = 0, 1, 2
PTF_LANE, PTF_CONNECTOR, PTF_CROSSWALK = 0, 1, 2


class FeatureError(DriveCoreError, ValueError):
    """A sample time for which features cannot be built (outside the log, window missing)."""


def feature_spec(cfg: FeatureConfig | None = None) -> dict[str, tuple[tuple[int, ...], Any]]:
    """Every output key with its (shape, dtype); ``gf_neighbor_ids`` is a list of ``str``."""
    c = cfg or FeatureConfig()
    f, b, i = np.dtype(np.float32), np.dtype(np.bool_), np.dtype(np.int64)
    tp, tf = c.n_past, c.n_future
    t_all = tp + tf
    a = 1 + c.ptf_max_agents
    m, p = c.ptf_max_polygons, c.ptf_polygon_points
    return {
        "gf_ego_past": ((tp, 7), f),
        "gf_ego_past_mask": ((tp,), b),
        "gf_neighbors_past": ((c.gf_max_neighbors, tp, 11), f),
        "gf_neighbors_past_mask": ((c.gf_max_neighbors, tp), b),
        "gf_neighbor_ids": ((c.gf_max_neighbors,), str),
        "gf_lanes": ((c.gf_max_lanes, c.gf_lane_points, 7), f),
        "gf_lanes_mask": ((c.gf_max_lanes, c.gf_lane_points), b),
        "gf_crosswalks": ((c.gf_max_crosswalks, c.gf_crosswalk_points, 3), f),
        "gf_crosswalks_mask": ((c.gf_max_crosswalks, c.gf_crosswalk_points), b),
        "gf_route_lanes": ((c.gf_max_route_lanes, c.gf_route_points, 3), f),
        "gf_route_lanes_mask": ((c.gf_max_route_lanes, c.gf_route_points), b),
        "gf_ego_future": ((tf, 3), f),
        "gf_ego_future_mask": ((tf,), b),
        "gf_neighbors_future": ((c.gf_max_future_neighbors, tf, 3), f),
        "gf_neighbors_future_mask": ((c.gf_max_future_neighbors, tf), b),
        "ptf_agent_position": ((a, t_all, 2), f),
        "ptf_agent_heading": ((a, t_all), f),
        "ptf_agent_velocity": ((a, t_all, 2), f),
        "ptf_agent_shape": ((a, 2), f),
        "ptf_agent_category": ((a,), i),
        "ptf_agent_valid": ((a, t_all), b),
        "ptf_map_point_position": ((m, 3, p, 2), f),
        "ptf_map_point_vector": ((m, 3, p, 2), f),
        "ptf_map_point_orientation": ((m, 3, p), f),
        "ptf_map_polygon_center": ((m, 3), f),
        "ptf_map_polygon_type": ((m,), i),
        "ptf_map_polygon_on_route": ((m,), b),
        "ptf_map_polygon_tl_status": ((m,), i),
        "ptf_map_polygon_speed_limit": ((m,), f),
        "ptf_map_polygon_has_speed_limit": ((m,), b),
        "ptf_map_valid_mask": ((m, p), b),
        "ptf_ego_current_state": ((7,), f),
        "aux_ego_va": ((4,), f),
        "aux_ego_va_valid": ((), b),
        "aux_velocity_decision": ((), i),
        "aux_velocity_decision_valid": ((), b),
        "aux_traffic_light": ((), i),
        "aux_traffic_light_valid": ((), b),
        "aux_adjacent_lanes": ((2,), f),
        "aux_adjacent_lanes_valid": ((), b),
        "aux_lane_change": ((), i),
        "aux_lane_change_valid": ((), b),
        "sample_t_ns": ((), i),
        "ego_world_pose": ((3,), np.dtype(np.float64)),
    }


def validate_features(feats: dict[str, Any], cfg: FeatureConfig | None = None) -> None:
    """Raise ``ValueError`` naming every key that is missing, extra, or of the wrong shape/dtype."""
    spec = feature_spec(cfg)
    problems = [f"missing {k}" for k in spec if k not in feats]
    problems += [f"unexpected {k}" for k in feats if k not in spec]
    for k, (shape, dtype) in spec.items():
        if k not in feats:
            continue
        v = feats[k]
        if dtype is str:
            if not isinstance(v, list) or len(v) != shape[0] or not all(isinstance(s, str) for s in v):
                problems.append(f"{k}: expected list[str] of length {shape[0]}")
            continue
        if not isinstance(v, np.ndarray) or v.shape != shape or v.dtype != dtype:
            got = (getattr(v, "shape", None), getattr(v, "dtype", type(v)))
            problems.append(f"{k}: expected {shape} {dtype}, got {got}")
    if problems:
        raise ValueError("feature contract violated: " + "; ".join(problems))


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _closed_ring(poly: np.ndarray) -> np.ndarray:
    return poly if np.allclose(poly[0], poly[-1]) else np.concatenate([poly, poly[:1]])


def _rotate(vx: np.ndarray, vy: np.ndarray, ang: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(ang), np.sin(ang)
    return c * vx - s * vy, s * vx + c * vy


def _nearest_agents(
    source: LogLike, t0: int, pose: SE2, radius: float, limit: int, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into ``source.agents``) of road users valid at t0 within ``radius`` of the ego,
    nearest first (ties by id), at most ``limit``; and their distances."""
    ag = source.agents
    if len(ag) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    types = ag.types.astype(np.int64)
    keep = np.isin(types, [int(t) for t in _GF_TYPE])
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    now = agent_states_at(ag, np.array([t0]), idx, cfg.max_gap_s)
    d = np.hypot(now.x_m[:, 0] - pose.x, now.y_m[:, 0] - pose.y)
    ok = now.valid[:, 0] & (d <= radius)
    cand = [(float(d[k]), ag.ids[int(idx[k])], int(idx[k])) for k in np.flatnonzero(ok)]
    cand.sort()
    cand = cand[:limit]
    return np.array([c[2] for c in cand], np.int64), np.array([c[0] for c in cand])


def _agent_yaw_rate(st: AgentStates, dt_s: float) -> np.ndarray:
    yaw = st.yaw_rad
    d = np.mod(np.diff(yaw, axis=1) + np.pi, 2 * np.pi) - np.pi
    both = st.valid[:, 1:] & st.valid[:, :-1]
    r = np.where(both, d / dt_s, 0.0)
    out = np.zeros_like(yaw)
    out[:, 1:] = r
    if yaw.shape[1] > 1:
        out[:, 0] = r[:, 0]
    return np.where(st.valid, out, 0.0)


# --------------------------------------------------------------------------------------------
# the builder
# --------------------------------------------------------------------------------------------


def build_features(
    source: LogLike, t_ns: int | None = None, cfg: FeatureConfig | None = None, *, t_index: int | None = None
) -> dict[str, Any]:
    """Features of one sample at time ``t_ns`` (or at native ego step ``t_index``).

    ``source`` is a :class:`drivecore.schema.Log` or :class:`drivecore.store.LogReader`. The
    10 Hz grid is ``t_ns + k * 100 ms``; tracks at other native rates are interpolated. Raises
    :class:`FeatureError` when the ego track does not cover the current time, or (unless
    ``cfg.allow_padding``) the history and future windows.
    """
    cfg = cfg or FeatureConfig()
    ego_track = source.ego
    if t_ns is None:
        if t_index is None:
            raise FeatureError("build_features needs t_ns or t_index")
        if not 0 <= t_index < len(ego_track):
            raise FeatureError(f"log {source.meta.log_id}: t_index {t_index} outside 0..{len(ego_track) - 1}")
        t_ns = int(ego_track.t_ns[t_index])
    t0 = int(t_ns)
    tp, tf = cfg.n_past, cfg.n_future
    grid = grid_times(t0, tp - 1, tf, cfg.dt_ns)
    ego = ego_states_at(ego_track, grid, cfg.max_gap_s)
    cur = tp - 1
    if not ego.valid[cur]:
        raise FeatureError(f"log {source.meta.log_id}: no ego state at t_ns={t0}")
    if not cfg.allow_padding and not ego.valid.all():
        raise FeatureError(
            f"log {source.meta.log_id}: t_ns={t0} lacks {cfg.history_s:g} s of history or "
            f"{cfg.future_s:g} s of future (set allow_padding to mask instead)"
        )
    pose = SE2(float(ego.x_m[cur]), float(ego.y_m[cur]), float(ego.yaw_rad[cur]))
    index = map_index(source.map)
    out: dict[str, Any] = {}
    ptf_ego = _ego_features(out, ego, pose, cfg, cur, source)
    _agent_features(out, source, t0, grid, pose, cfg, ptf_ego)
    light_states = source.traffic_lights.at(t0)
    route_ids = index.route_lane_ids(source.route)
    _gf_map(out, index, source, pose, cfg, light_states, route_ids)
    _ptf_map(out, index, source, pose, cfg, light_states, route_ids)
    _aux_labels(out, index, source, ego, pose, cfg, cur, light_states)
    out["sample_t_ns"] = np.array(t0, np.int64)
    out["ego_world_pose"] = np.array([pose.x, pose.y, pose.yaw], np.float64)
    return out


def _ego_features(
    out: dict[str, Any], ego: EgoStates, pose: SE2, cfg: FeatureConfig, cur: int, source: LogLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """GameFormer ego tensors and PlanTF's current state into ``out``; returns the ego row of
    the PlanTF agent tensors (positions, headings, velocities, valid, (width, length))."""
    tp = cfg.n_past
    xy = pose.apply_inverse(ego.xy)
    yaw = pose.yaw_inverse(ego.yaw_rad)
    rel = ego.yaw_rad - pose.yaw
    # each step's ego-local v/a rotated into the current ego frame
    vx, vy = _rotate(ego.vx_mps, ego.vy_mps, rel)
    ax, ay = _rotate(ego.ax_mps2, ego.ay_mps2, rel)
    m = ego.valid
    state = np.stack([xy[:, 0], xy[:, 1], yaw, vx, vy, ax, ay], -1) * m[:, None]
    out["gf_ego_past"] = state[:tp].astype(F32)
    out["gf_ego_past_mask"] = m[:tp].copy()
    out["gf_ego_future"] = state[tp:, :3].astype(F32)
    out["gf_ego_future_mask"] = m[tp:].copy()
    meta = source.meta
    v = float(ego.vx_mps[cur])
    yaw_rate = float(ego.yaw_rate_radps[cur])
    if ego.steering_rad is not None:
        steer = float(ego.steering_rad[cur])
    elif abs(v) > cfg.ptf_min_steer_speed_mps:
        steer = float(np.arctan(meta.ego_wheelbase_m * yaw_rate / abs(v)))
    else:
        steer = 0.0
    clip = cfg.ptf_yaw_rate_clip_radps
    out["ptf_ego_current_state"] = np.array(
        [0.0, 0.0, 0.0, v, float(ego.ax_mps2[cur]), steer, float(np.clip(yaw_rate, -clip, clip))], F32
    )
    return xy, yaw, np.stack([vx, vy], -1), m, (meta.ego_width_m, meta.ego_length_m)


def _agent_features(
    out: dict[str, Any],
    source: LogLike,
    t0: int,
    grid: np.ndarray,
    pose: SE2,
    cfg: FeatureConfig,
    ptf_ego: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[float, float]],
) -> None:
    tp, tf = cfg.n_past, cfg.n_future
    ag = source.agents
    gf_idx, _ = _nearest_agents(source, t0, pose, cfg.gf_radius_m, cfg.gf_max_neighbors, cfg)
    ptf_idx, _ = _nearest_agents(source, t0, pose, cfg.ptf_radius_m, cfg.ptf_max_agents, cfg)
    union = np.unique(np.concatenate([gf_idx, ptf_idx]))
    st = agent_states_at(ag, grid, union, cfg.max_gap_s)
    row = {int(a): k for k, a in enumerate(union)}
    xy = pose.apply_inverse(np.stack([st.x_m, st.y_m], -1))
    yaw = pose.yaw_inverse(st.yaw_rad)
    vel = pose.rotate_inverse(np.stack([st.vx_mps, st.vy_mps], -1))
    yaw_rate = _agent_yaw_rate(st, 1.0 / cfg.rate_hz)
    valid = st.valid

    n = cfg.gf_max_neighbors
    past = np.zeros((n, tp, 11), F32)
    past_mask = np.zeros((n, tp), bool)
    ids = [""] * n
    nf = cfg.gf_max_future_neighbors
    fut = np.zeros((nf, tf, 3), F32)
    fut_mask = np.zeros((nf, tf), bool)
    for j, a in enumerate(gf_idx):
        k = row[int(a)]
        v = valid[k, :tp]
        feat = np.zeros((tp, 11))
        feat[:, 0:2] = xy[k, :tp]
        feat[:, 2] = yaw[k, :tp]
        feat[:, 3:5] = vel[k, :tp]
        feat[:, 5] = yaw_rate[k, :tp]
        feat[:, 6] = ag.length_m[a]
        feat[:, 7] = ag.width_m[a]
        feat[:, 8 + _GF_TYPE[AgentType(int(ag.types[a]))]] = 1.0
        past[j] = feat * v[:, None]
        past_mask[j] = v
        ids[j] = ag.ids[int(a)]
        if j < nf:
            vf = valid[k, tp:]
            fut[j, :, 0:2] = xy[k, tp:] * vf[:, None]
            fut[j, :, 2] = yaw[k, tp:] * vf
            fut_mask[j] = vf
    out["gf_neighbors_past"] = past
    out["gf_neighbors_past_mask"] = past_mask
    out["gf_neighbor_ids"] = ids
    out["gf_neighbors_future"] = fut
    out["gf_neighbors_future_mask"] = fut_mask

    a_n = 1 + cfg.ptf_max_agents
    t_all = tp + tf
    pos = np.zeros((a_n, t_all, 2), F32)
    head = np.zeros((a_n, t_all), F32)
    velo = np.zeros((a_n, t_all, 2), F32)
    shape = np.zeros((a_n, 2), F32)
    cat = np.zeros(a_n, np.int64)
    val = np.zeros((a_n, t_all), bool)
    exy, eyaw, evel, em, eshape = ptf_ego
    pos[0] = exy * em[:, None]
    head[0] = eyaw * em
    velo[0] = evel * em[:, None]
    shape[0] = eshape
    val[0] = em
    for j, a in enumerate(ptf_idx, start=1):
        k = row[int(a)]
        v = valid[k]
        pos[j] = xy[k] * v[:, None]
        head[j] = yaw[k] * v
        velo[j] = vel[k] * v[:, None]
        shape[j] = (ag.width_m[a], ag.length_m[a])
        cat[j] = 1 + _GF_TYPE[AgentType(int(ag.types[a]))]
        val[j] = v
    out["ptf_agent_position"] = pos
    out["ptf_agent_heading"] = head
    out["ptf_agent_velocity"] = velo
    out["ptf_agent_shape"] = shape
    out["ptf_agent_category"] = cat
    out["ptf_agent_valid"] = val


def _clip_resample_lanes(
    index: MapIndex, lane_idx: np.ndarray, origin: np.ndarray, radius: float, n: int, stack: bool
) -> np.ndarray:
    """For each lane: the run of its dense centreline within ``radius`` of ``origin`` that holds
    the point nearest to it (the nearest point alone, widened to 2, when none is inside),
    resampled to ``n`` points evenly in arc length; (L, n, 2), or (L, 3, n, 2) for centre, left
    and right when ``stack``. Vectorised over lanes (one concatenated point array)."""
    dens = [index.dense(int(i)) for i in lane_idx]
    counts = np.array([len(d.center) for d in dens], np.int64)
    ends = np.cumsum(counts)
    starts = ends - counts
    pts = np.concatenate([d.center for d in dens])
    total = len(pts)
    dist = np.hypot(pts[:, 0] - origin[0], pts[:, 1] - origin[1])
    lane_of = np.repeat(np.arange(len(dens)), counts)
    mins = np.minimum.reduceat(dist, starts)
    hits = np.flatnonzero(dist == mins[lane_of])
    _, first = np.unique(lane_of[hits], return_index=True)
    near = hits[first]
    outside = dist > radius
    g = np.arange(total)
    last_out = np.maximum.accumulate(np.where(outside, g, -1))
    next_out = np.minimum.accumulate(np.where(outside, g, total)[::-1])[::-1]
    inside = ~outside[near]
    lo = np.where(inside, np.maximum(last_out[near], starts - 1) + 1, near)
    hi = np.where(inside, np.minimum(next_out[near], ends), near + 1)
    short = hi - lo < 2
    lo = np.where(short, np.maximum(starts, lo - 1), lo)
    hi = np.where(short, np.minimum(ends, hi + 1), hi)
    pos = lo[:, None] + (hi - 1 - lo)[:, None] * np.linspace(0.0, 1.0, n)[None, :]
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, (hi - 1)[:, None])
    w = (pos - i0)[..., None]
    if not stack:
        return pts[i0] * (1.0 - w) + pts[i1] * w
    allp = np.concatenate([d.stack.transpose(1, 0, 2) for d in dens])  # (N, 3, 2)
    res = allp[i0] * (1.0 - w[..., None]) + allp[i1] * w[..., None]  # (L, n, 3, 2)
    return res.transpose(0, 2, 1, 3)


def _headings_rows(xy: np.ndarray) -> np.ndarray:
    """GameFormer headings along the point axis (-2) of (..., n, 2); the last value repeats."""
    d = np.diff(xy, axis=-2)
    h = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([h, h[..., -1:]], axis=-1)


def _gf_map(
    out: dict[str, Any],
    index: MapIndex,
    source: LogLike,
    pose: SE2,
    cfg: FeatureConfig,
    lights: dict[str, TrafficLightState],
    route_ids: set[str],
) -> None:
    origin = np.array([pose.x, pose.y])
    r = cfg.gf_radius_m
    lane_idx, _ = index.lanes_within(pose.x, pose.y, r)
    nl, pl = cfg.gf_max_lanes, cfg.gf_lane_points
    lanes = np.zeros((nl, pl, 7), F32)
    lanes_mask = np.zeros((nl, pl), bool)
    nr, pr = cfg.gf_max_route_lanes, cfg.gf_route_points
    route = np.zeros((nr, pr, 3), F32)
    route_mask = np.zeros((nr, pr), bool)

    def fill(rows: np.ndarray, mask: np.ndarray, idx: np.ndarray) -> None:
        """Ego-frame x, y, heading of the chosen lanes, clipped to the radius and resampled."""
        if not len(idx):
            return
        pts = pose.apply_inverse(_clip_resample_lanes(index, idx, origin, r, rows.shape[1], stack=False))
        rows[: len(idx), :, 0:2] = pts
        rows[: len(idx), :, 2] = _headings_rows(pts)
        mask[: len(idx)] = True

    first = lane_idx[:nl]
    fill(lanes, lanes_mask, first)
    if len(first):
        cols = [3 + _GF_TL_COL[lights.get(index.ids[int(i)], TrafficLightState.UNKNOWN)] for i in first]
        lanes[np.arange(len(first)), :, cols] = 1.0
    on_route = np.array([i for i in lane_idx if index.ids[int(i)] in route_ids][:nr], np.int64)
    fill(route, route_mask, on_route)
    out["gf_lanes"] = lanes
    out["gf_lanes_mask"] = lanes_mask
    out["gf_route_lanes"] = route
    out["gf_route_lanes_mask"] = route_mask

    nc, pc = cfg.gf_max_crosswalks, cfg.gf_crosswalk_points
    cws = np.zeros((nc, pc, 3), F32)
    cws_mask = np.zeros((nc, pc), bool)
    cw_idx, _ = index.crosswalks_within(pose.x, pose.y, r)
    for j, k in enumerate(cw_idx[:nc]):
        ring = np.asarray(index.crosswalk_polygon(k).exterior.coords)[:, :2]
        pts = pose.apply_inverse(resample_polyline(_closed_ring(ring), pc))
        cws[j, :, 0:2] = pts
        cws[j, :, 2] = headings(pts)
        cws_mask[j] = True
    out["gf_crosswalks"] = cws
    out["gf_crosswalks_mask"] = cws_mask


def _crosswalk_edges(poly: Any) -> tuple[np.ndarray, np.ndarray]:
    """The two long edges of a crosswalk's minimum rotated rectangle, pointing the same way."""
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4, :2]
    e01 = np.hypot(*(rect[1] - rect[0]))
    e12 = np.hypot(*(rect[2] - rect[1]))
    if e01 >= e12:
        return rect[[0, 1]], rect[[3, 2]]
    return rect[[1, 2]], rect[[0, 3]]


def _ptf_map(
    out: dict[str, Any],
    index: MapIndex,
    source: LogLike,
    pose: SE2,
    cfg: FeatureConfig,
    lights: dict[str, TrafficLightState],
    route_ids: set[str],
) -> None:
    origin = np.array([pose.x, pose.y])
    r = cfg.ptf_radius_m
    m, p = cfg.ptf_max_polygons, cfg.ptf_polygon_points
    lane_idx, lane_d = index.lanes_within(pose.x, pose.y, r)
    cw_idx, cw_d = index.crosswalks_within(pose.x, pose.y, r)
    items = [(float(d), 0, index.ids[int(i)], int(i)) for i, d in zip(lane_idx, lane_d)]
    items += [(float(d), 1, index.crosswalk_id(k), k) for k, d in zip(cw_idx, cw_d)]
    items.sort()
    items = items[:m]
    position = np.zeros((m, 3, p, 2), F32)
    vector = np.zeros((m, 3, p, 2), F32)
    orient = np.zeros((m, 3, p), F32)
    center = np.zeros((m, 3), F32)
    ptype = np.zeros(m, np.int64)
    on_route = np.zeros(m, bool)
    tl = np.full(m, int(TrafficLightState.UNKNOWN), np.int64)
    speed = np.zeros(m, F32)
    has_speed = np.zeros(m, bool)
    valid = np.zeros((m, p), bool)
    edges = np.zeros((m, 3, p + 1, 2))
    lane_rows = [j for j, it in enumerate(items) if it[1] == 0]
    if lane_rows:
        idx = np.array([items[j][3] for j in lane_rows], np.int64)
        edges[lane_rows] = _clip_resample_lanes(index, idx, origin, r, p + 1, stack=True)
    for j, (_, kind, oid, i) in enumerate(items):
        if kind == 0:
            lane = index.lanes[i]
            ptype[j] = PTF_CONNECTOR if lane.kind == LaneKind.CONNECTOR else PTF_LANE
            on_route[j] = oid in route_ids
            tl[j] = int(lights.get(oid, TrafficLightState.UNKNOWN))
            if lane.speed_limit_mps is not None and lane.speed_limit_mps > 0:
                speed[j] = lane.speed_limit_mps
                has_speed[j] = True
        else:
            left, right = _crosswalk_edges(index.crosswalk_polygon(i))
            mid = (left + right) / 2.0
            edges[j] = np.stack([resample_polyline(e, p + 1) for e in (mid, left, right)])
            ptype[j] = PTF_CROSSWALK
    k = len(items)
    if k:
        local = pose.apply_inverse(edges[:k])
        vec = local[:, :, 1:] - local[:, :, :-1]
        position[:k] = local[:, :, :-1]
        vector[:k] = vec
        orient[:k] = np.arctan2(vec[..., 1], vec[..., 0])
        center[:k, 0:2] = local[:, 0, p // 2]
        center[:k, 2] = orient[:k, 0, p // 2]
        valid[:k] = np.hypot(local[:, 0, :-1, 0], local[:, 0, :-1, 1]) <= r + 1.0
    out["ptf_map_point_position"] = position
    out["ptf_map_point_vector"] = vector
    out["ptf_map_point_orientation"] = orient
    out["ptf_map_polygon_center"] = center
    out["ptf_map_polygon_type"] = ptype
    out["ptf_map_polygon_on_route"] = on_route
    out["ptf_map_polygon_tl_status"] = tl
    out["ptf_map_polygon_speed_limit"] = speed
    out["ptf_map_polygon_has_speed_limit"] = has_speed
    out["ptf_map_valid_mask"] = valid


def _aux_labels(
    out: dict[str, Any],
    index: MapIndex,
    source: LogLike,
    ego: EgoStates,
    pose: SE2,
    cfg: FeatureConfig,
    cur: int,
    lights: dict[str, TrafficLightState],
) -> None:
    out["aux_ego_va"] = np.array([ego.vx_mps[cur], ego.vy_mps[cur], ego.ax_mps2[cur], ego.ay_mps2[cur]], F32)
    out["aux_ego_va_valid"] = np.array(True)
    # velocity decision: d = v_now . a(t + 0.5 s), the future acceleration in the current frame
    k = cur + int(round(cfg.velocity_decision_horizon_s * cfg.rate_hz))
    if ego.valid[k]:
        ax, ay = _rotate(ego.ax_mps2[k], ego.ay_mps2[k], ego.yaw_rad[k] - pose.yaw)
        dot = float(ego.vx_mps[cur] * ax + ego.vy_mps[cur] * ay)
        thr = cfg.velocity_decision_threshold
        dec = VELOCITY_ACCELERATE if dot > thr else VELOCITY_DECELERATE if dot < -thr else VELOCITY_KEEP
        out["aux_velocity_decision"] = np.array(dec, np.int64)
        out["aux_velocity_decision_valid"] = np.array(True)
    else:
        out["aux_velocity_decision"] = np.array(VELOCITY_KEEP, np.int64)
        out["aux_velocity_decision_valid"] = np.array(False)

    cx, cy = ego_center_xy(source.meta, pose.x, pose.y, pose.yaw)
    lane_id = index.current_lane(cx, cy, pose.yaw)
    found = lane_id is not None
    tl_state = TrafficLightState.UNKNOWN
    adj = np.zeros(2, F32)
    if lane_id is not None:
        states = []
        for c in index.next_connectors(lane_id):
            if index.lane(c).traffic_light_controlled:
                states.append(lights.get(c, TrafficLightState.UNKNOWN))
            else:
                states.append(TrafficLightState.GREEN)
        if len(set(states)) == 1:
            tl_state = states[0]
        left, right = index.adjacent_lanes(lane_id)
        adj[:] = (left is not None, right is not None)
    out["aux_traffic_light"] = np.array(int(tl_state), np.int64)
    out["aux_traffic_light_valid"] = np.array(found)
    out["aux_adjacent_lanes"] = adj
    out["aux_adjacent_lanes_valid"] = np.array(found)

    step = max(1, int(round(cfg.lane_change_step_s * cfg.rate_hz)))
    end = cur + int(round(cfg.lane_change_horizon_s * cfg.rate_hz))
    ks = np.arange(cur, end + 1, step)
    lc_valid = found and bool(ego.valid[ks].all())
    side = NO_LANE_CHANGE
    if lc_valid:
        off = source.meta.ego_rear_axle_to_center_m if source.meta.ego_reference.value == "rear_axle" else 0.0
        xs = ego.x_m[ks] + off * np.cos(ego.yaw_rad[ks])
        ys = ego.y_m[ks] + off * np.sin(ego.yaw_rad[ks])
        events = detect_lane_changes(index, xs, ys, ego.yaw_rad[ks])
        if events:
            side = events[0][1]
    out["aux_lane_change"] = np.array(side, np.int64)
    out["aux_lane_change_valid"] = np.array(lc_valid)
