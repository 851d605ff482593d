"""The ego's state at a sample time: motion, lane position, distances ahead, lead vehicle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivecore.behavior.common import centre_of, project_points, window_view
from drivecore.mapquery import LanePosition, PathAhead, map_index
from drivecore.samples import LogLike, agent_states_at
from drivecore.schema import AgentType

LEAD_TYPES = (AgentType.VEHICLE, AgentType.TRUCK_BUS, AgentType.MOTORCYCLE, AgentType.BICYCLE)


@dataclass(frozen=True)
class LeadVehicle:
    """The nearest road user ahead in the ego's lane/path: centre distance along the path from
    the ego centre, bumper-to-bumper gap (m), its speed along the path (m/s) and type."""

    agent_id: str
    distance_m: float
    gap_m: float
    speed_mps: float
    type: AgentType
    length_m: float


@dataclass(frozen=True)
class EgoStateNow:
    """Ego motion (ego-local: ``accel`` longitudinal, ``lateral_accel`` left positive), lane
    position, and distances (m) along the path ahead; ``None`` where there is none within
    ``horizon_m`` or no map."""

    t_ns: int
    speed_mps: float
    accel_mps2: float
    lateral_accel_mps2: float
    yaw_rate_radps: float
    lane: LanePosition | None
    dist_to_intersection_m: float | None
    dist_to_stop_line_m: float | None
    dist_to_crosswalk_m: float | None
    lead: LeadVehicle | None


def ego_path(source: LogLike, t_ns: int, max_length_m: float = 120.0) -> tuple[PathAhead | None, np.ndarray]:
    """The path ahead from the ego centre along the route (or the straightest successors), and
    the straight-ahead fallback polyline (world frame) used when the map does not cover the ego."""
    w = window_view(source, t_ns, 0.0, 0.0)
    cx, cy = centre_of(source, w.pose.x, w.pose.y, w.pose.yaw)
    path = map_index(source.map).path_ahead(cx, cy, w.pose.yaw, source.route, max_length_m)
    s = np.linspace(0.0, max_length_m, int(max_length_m) + 1)
    straight = np.stack([cx + s * np.cos(w.pose.yaw), cy + s * np.sin(w.pose.yaw)], -1)
    return path, straight


def lead_vehicle(
    source: LogLike, t_ns: int, path_xy: np.ndarray, max_lateral_m: float = 1.75
) -> LeadVehicle | None:
    """Nearest vehicle (or cyclist) whose centre is ahead on ``path_xy`` (world polyline starting
    at the ego centre) within ``max_lateral_m`` of it."""
    ag = source.agents
    if len(ag) == 0 or len(path_xy) < 2:
        return None
    idx = _lead_rows(ag.types)
    if len(idx) == 0:
        return None
    st = agent_states_at(ag, np.array([int(t_ns)]), idx)
    ok = st.valid[:, 0]
    if not ok.any():
        return None
    pts = np.stack([st.x_m[ok, 0], st.y_m[ok, 0]], -1)
    s, lat = project_points(path_xy, pts)
    path_len = float(np.hypot(*np.diff(path_xy, axis=0).T).sum())
    inside = (s > 0) & (s <= path_len) & (np.abs(lat) <= max_lateral_m)
    if not inside.any():
        return None
    rows = idx[ok]
    cand = sorted((float(s[k]), ag.ids[int(rows[k])], k) for k in np.flatnonzero(inside))
    d, aid, k = cand[0]
    a = int(rows[k])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_xy, axis=0).T))])
    seg = int(np.clip(int(np.searchsorted(cum, d)) - 1, 0, len(path_xy) - 2))
    tangent = path_xy[seg + 1] - path_xy[seg]
    tangent = tangent / max(float(np.hypot(*tangent)), 1e-9)
    kk = np.flatnonzero(ok)[k]
    v_along = float(st.vx_mps[kk, 0] * tangent[0] + st.vy_mps[kk, 0] * tangent[1])
    gap = d - float(ag.length_m[a]) / 2.0 - float(source.meta.ego_length_m) / 2.0
    return LeadVehicle(aid, d, gap, v_along, AgentType(int(ag.types[a])), float(ag.length_m[a]))


def _lead_rows(types: np.ndarray) -> np.ndarray:
    """Rows whose agent type is one of ``LEAD_TYPES``: ``np.flatnonzero(np.isin(types, LEAD_TYPES))``
    by four comparisons (``np.isin`` costs far more on a few dozen agents)."""
    t = np.asarray(types).astype(int)
    lead = t == int(LEAD_TYPES[0])
    for k in LEAD_TYPES[1:]:
        lead |= t == int(k)
    return np.flatnonzero(lead)


def ego_state_now(source: LogLike, t_ns: int, horizon_m: float = 120.0) -> EgoStateNow:
    """Describe the ego at ``t_ns``: speed, acceleration, yaw rate, lane position, distances to
    the next intersection / stop line / crosswalk along the path, and the lead vehicle."""
    w = window_view(source, t_ns, 0.0, 0.0)
    st, c = w.states, w.cur
    cx, cy = centre_of(source, w.pose.x, w.pose.y, w.pose.yaw)
    index = map_index(source.map)
    lane = index.lane_position(cx, cy, w.pose.yaw)
    path, straight = ego_path(source, t_ns, horizon_m)
    dists: dict[str, float | None] = {"intersection": None, "stop_line": None, "crosswalk": None}
    lead_path = straight
    if path is not None and len(path.xy) >= 2:
        dists = index.distances_along(path)
        lead_path = path.xy
    return EgoStateNow(
        t_ns=int(t_ns),
        speed_mps=float(np.hypot(st.vx_mps[c], st.vy_mps[c])),
        accel_mps2=float(st.ax_mps2[c]),
        lateral_accel_mps2=float(st.ay_mps2[c]),
        yaw_rate_radps=float(st.yaw_rate_radps[c]),
        lane=lane,
        dist_to_intersection_m=dists["intersection"],
        dist_to_stop_line_m=dists["stop_line"],
        dist_to_crosswalk_m=dists["crosswalk"],
        lead=lead_vehicle(source, t_ns, lead_path),
    )
