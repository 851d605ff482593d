"""The ego's state at a sample time: motion, lane position, distances ahead, lead vehicle."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivecore.behavior.common import AHEAD_M, centre_of, project_points, window_view
from drivecore.geometry import SE2, segment_lengths
from drivecore.mapquery import LanePosition, PathAhead, map_index
from drivecore.samples import LogLike, agent_states_at
from drivecore.schema import AgentTracks, AgentType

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


def ego_path(
    source: LogLike, t_ns: int, max_length_m: float = AHEAD_M
) -> tuple[PathAhead | None, np.ndarray]:
    """The path ahead from the ego centre along the route (or the straightest successors), and
    the straight-ahead fallback polyline (world frame) used when the map does not cover the ego."""
    w = window_view(source, t_ns, 0.0, 0.0)
    cx, cy = centre_of(source, w.pose.x, w.pose.y, w.pose.yaw)
    path = map_index(source.map).path_ahead(cx, cy, w.pose.yaw, source.route, max_length_m)
    return path, _straight(cx, cy, w.pose.yaw, max_length_m)


def _straight(cx: float, cy: float, yaw: float, max_length_m: float) -> np.ndarray:
    """The straight-ahead polyline (world frame, 1 m steps) from the ego centre (cx, cy)."""
    s = np.linspace(0.0, max_length_m, int(max_length_m) + 1)
    return np.stack([cx + s * np.cos(yaw), cy + s * np.sin(yaw)], -1)


def lead_vehicle(
    source: LogLike,
    t_ns: int,
    path_xy: np.ndarray,
    max_lateral_m: float = 1.75,
    *,
    candidates: LeadCandidates | None = None,
) -> LeadVehicle | None:
    """Nearest vehicle (or cyclist) whose centre is ahead on ``path_xy`` (world polyline starting
    at the ego centre) within ``max_lateral_m`` of it. ``candidates``: the source's
    :func:`lead_candidates` at ``t_ns`` when the caller has them (e.g. from a
    :class:`LeadStates` of the log's sample times)."""
    ag = source.agents
    if len(ag) == 0 or len(path_xy) < 2:
        return None
    got = candidates if candidates is not None else lead_candidates(ag, int(t_ns))
    if got is None:
        return None
    idx, x, y, vx, vy, ok = got
    okk = np.flatnonzero(ok)
    if not len(okk):
        return None
    xo, yo = x[okk], y[okk]
    # only the agents near the path's bounding box can be on it: an agent farther than
    # max_lateral_m from the box is farther than that from every point of the path (so off
    # it), or projects past an end (s <= 0 or beyond the path: off it too); the margin covers
    # a foot a rounding step past the last point. A point's projection is computed row by row,
    # so the agents kept get the very numbers they got among all of them.
    m = max_lateral_m + 1.0
    lo, hi = path_xy.min(axis=0), path_xy.max(axis=0)
    near = np.flatnonzero((xo >= lo[0] - m) & (xo <= hi[0] + m) & (yo >= lo[1] - m) & (yo <= hi[1] + m))
    if not len(near):
        return None
    s, lat = project_points(path_xy, np.stack([xo[near], yo[near]], -1))
    # the path's steps once, for its length and its cumulative length
    steps = segment_lengths(path_xy)
    path_len = float(steps.sum())
    inside = (s > 0) & (s <= path_len) & (np.abs(lat) <= max_lateral_m)
    if not inside.any():
        return None
    rows = idx[okk]
    # k: the agent's position among the valid ones (as without the box filter)
    cand = sorted((float(s[j]), ag.ids[int(rows[near[j]])], int(near[j])) for j in np.flatnonzero(inside))
    d, aid, k = cand[0]
    a = int(rows[k])
    cum = np.concatenate([[0.0], np.cumsum(steps)])
    seg = min(max(int(np.searchsorted(cum, d)) - 1, 0), len(path_xy) - 2)  # np.clip of ints
    tangent = path_xy[seg + 1] - path_xy[seg]
    tangent = tangent / max(float(np.hypot(*tangent)), 1e-9)
    kk = okk[k]
    v_along = float(vx[kk] * tangent[0] + vy[kk] * tangent[1])
    gap = d - float(ag.length_m[a]) / 2.0 - float(source.meta.ego_length_m) / 2.0
    return LeadVehicle(aid, d, gap, v_along, AgentType(int(ag.types[a])), float(ag.length_m[a]))


# (rows, x, y, vx, vy, valid) of a log's lead-type agents at one time: the agent rows, their
# world-frame positions (m) and velocities (m/s) and validity, one value per row
LeadCandidates = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def lead_candidates(ag: AgentTracks, t_ns: int) -> LeadCandidates | None:
    """The lead-type agents of ``ag`` at ``t_ns`` (what :func:`lead_vehicle` chooses from);
    None without such agents."""
    rows = _lead_rows(ag.types)
    if len(rows) == 0:
        return None
    return _candidates_at(ag, rows, t_ns)


def _candidates_at(ag: AgentTracks, rows: np.ndarray, t_ns: int) -> LeadCandidates:
    """:func:`lead_candidates` of the (non-empty) lead rows ``rows`` of ``ag``."""
    st = agent_states_at(ag, np.array([int(t_ns)]), rows)
    return rows, st.x_m[:, 0], st.y_m[:, 0], st.vx_mps[:, 0], st.vy_mps[:, 0], st.valid[:, 0]


class LeadStates:
    """:func:`lead_candidates` at many times of one log in one interpolation (a column per
    time). The interpolation is elementwise in time, so a column holds bit for bit what the
    single-time call gives; a time not among them is interpolated alone."""

    def __init__(self, ag: AgentTracks, times_ns: Sequence[int]) -> None:
        self.agents = ag
        q = np.unique(np.asarray(times_ns, np.int64))
        self.rows = _lead_rows(ag.types)
        self.col = {t: k for k, t in enumerate(q.tolist())}
        self.states = agent_states_at(ag, q, self.rows) if len(self.rows) and len(q) else None

    def at(self, t_ns: int) -> LeadCandidates | None:
        if not len(self.rows):
            return None  # no lead-type agent (or none at all): as lead_candidates
        k = self.col.get(int(t_ns))
        if self.states is None or k is None:
            return _candidates_at(self.agents, self.rows, t_ns)  # the rows found once
        st = self.states
        return self.rows, st.x_m[:, k], st.y_m[:, k], st.vx_mps[:, k], st.vy_mps[:, k], st.valid[:, k]


def _lead_rows(types: np.ndarray) -> np.ndarray:
    """Rows whose agent type is one of ``LEAD_TYPES``: ``np.flatnonzero(np.isin(types, LEAD_TYPES))``
    by four comparisons (``np.isin`` costs far more on a few dozen agents)."""
    t = np.asarray(types).astype(int)
    lead = t == int(LEAD_TYPES[0])
    for k in LEAD_TYPES[1:]:
        lead |= t == int(k)
    return np.flatnonzero(lead)


def ego_state_now(
    source: LogLike,
    t_ns: int,
    horizon_m: float = AHEAD_M,
    *,
    lane: bool = True,
    crosswalk: bool = True,
    lead_states: LeadStates | None = None,
) -> EgoStateNow:
    """Describe the ego at ``t_ns``: speed, acceleration, yaw rate, lane position, distances to
    the next intersection / stop line / crosswalk along the path, and the lead vehicle.

    ``lane=False`` / ``crosswalk=False`` skip the lane position / crosswalk query (that field is
    then None; every other field is the same) for callers that do not read it. ``lead_states``:
    the log's lead-vehicle candidates at its sample times, read instead of an interpolation of
    the agents at ``t_ns`` alone (the same values)."""
    w = window_view(source, t_ns, 0.0, 0.0)
    st, c = w.states, w.cur
    motion = (
        float(np.hypot(st.vx_mps[c], st.vy_mps[c])),
        float(st.ax_mps2[c]),
        float(st.ay_mps2[c]),
        float(st.yaw_rate_radps[c]),
    )
    return _ego_state_at(source, t_ns, w.pose, motion, horizon_m, lane, crosswalk, lead_states)


def _ego_state_at(
    source: LogLike,
    t_ns: int,
    pose: SE2,
    motion: tuple[float, float, float, float],
    horizon_m: float,
    lane: bool,
    crosswalk: bool,
    lead_states: LeadStates | None,
) -> EgoStateNow:
    """:func:`ego_state_now` from the ego pose (reference point, world frame) and motion (speed
    m/s, longitudinal and lateral acceleration m/s^2, yaw rate rad/s) at ``t_ns``."""
    cx, cy = centre_of(source, pose.x, pose.y, pose.yaw)
    index = map_index(source.map)
    lane_pos = index.lane_position(cx, cy, pose.yaw) if lane else None
    # ego_path's path; its straight fallback made only where the path does not do
    path = index.path_ahead(cx, cy, pose.yaw, source.route, horizon_m)
    dists: dict[str, float | None] = {"intersection": None, "stop_line": None, "crosswalk": None}
    if path is not None and len(path.xy) >= 2:
        dists = index.distances_along(path, crosswalk=crosswalk)
        lead_path = path.xy
    else:
        lead_path = _straight(cx, cy, pose.yaw, horizon_m)
    return EgoStateNow(
        t_ns=int(t_ns),
        speed_mps=motion[0],
        accel_mps2=motion[1],
        lateral_accel_mps2=motion[2],
        yaw_rate_radps=motion[3],
        lane=lane_pos,
        dist_to_intersection_m=dists["intersection"],
        dist_to_stop_line_m=dists["stop_line"],
        dist_to_crosswalk_m=dists["crosswalk"],
        lead=lead_vehicle(
            source, t_ns, lead_path, candidates=None if lead_states is None else lead_states.at(int(t_ns))
        ),
    )
