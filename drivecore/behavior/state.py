"""The ego's state at a sample time: motion, lane position, distances ahead, lead vehicle."""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivecore.behavior.common import centre_of, project_points, window_view
from drivecore.mapquery import LanePosition, PathAhead, map_index
from drivecore.samples import AgentStates, LogLike, agent_states_at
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
    got = _lead_states(source, ag, int(t_ns))
    if got is None:
        return None
    idx, x, y, vx, vy, ok = got
    if not ok.any():
        return None
    pts = np.stack([x[ok], y[ok]], -1)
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
    v_along = float(vx[kk] * tangent[0] + vy[kk] * tangent[1])
    gap = d - float(ag.length_m[a]) / 2.0 - float(source.meta.ego_length_m) / 2.0
    return LeadVehicle(aid, d, gap, v_along, AgentType(int(ag.types[a])), float(ag.length_m[a]))


@dataclass
class _LeadStates:
    """The lead-type rows of one agent track set and their states at some sample times (one
    column per time, in ``col``)."""

    rows: np.ndarray
    col: dict[int, int]
    states: AgentStates


# per agent tracks (treated as immutable once read, like the ego grids); the times a source's
# agents will be asked at, until its agents are first read (so a log is not read for them early)
_LEAD: weakref.WeakKeyDictionary[AgentTracks, _LeadStates] = weakref.WeakKeyDictionary()
_PENDING: weakref.WeakKeyDictionary[Any, np.ndarray] = weakref.WeakKeyDictionary()


def prefetch_lead_states(source: LogLike, times_ns: Sequence[int]) -> None:
    """Have the lead-type agents interpolated at all of ``times_ns`` in one call (when
    :func:`lead_vehicle` first needs the source's agents, so the agents are not read for a log
    that never asks), remembered for the log's agents, so that :func:`lead_vehicle` at those
    times reads a column instead of interpolating alone. The interpolation is elementwise in
    time, so a column holds bit for bit what the single-time call gives; no result changes
    (another time is interpolated alone)."""
    q = np.unique(np.asarray(times_ns, np.int64))
    if not len(q):
        return
    try:
        _PENDING[source] = q
    except TypeError:  # a source that takes no weak reference: interpolated now
        _batch_lead_states(source.agents, q)


def _batch_lead_states(ag: AgentTracks, q: np.ndarray) -> None:
    if len(ag) == 0:
        return
    rows = _lead_rows(ag.types)
    if len(rows):
        _LEAD[ag] = _LeadStates(rows, {t: k for k, t in enumerate(q.tolist())}, agent_states_at(ag, q, rows))


def _lead_states(
    source: LogLike, ag: AgentTracks, t_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(rows, x, y, vx, vy, valid) of the lead-type agents ``ag`` (the source's) at ``t_ns``
    (world frame; one value per row), from :func:`prefetch_lead_states` where it holds the
    time; None without such rows."""
    pre = _LEAD.get(ag)
    if pre is None and _PENDING:
        try:
            q = _PENDING.pop(source, None)
        except TypeError:
            q = None
        if q is not None:
            _batch_lead_states(ag, q)
            pre = _LEAD.get(ag)
    k = None if pre is None else pre.col.get(t_ns)
    if pre is None or k is None:
        rows = _lead_rows(ag.types)
        if len(rows) == 0:
            return None
        st, k = agent_states_at(ag, np.array([t_ns]), rows), 0
    else:
        rows, st = pre.rows, pre.states
    return rows, st.x_m[:, k], st.y_m[:, k], st.vx_mps[:, k], st.vy_mps[:, k], st.valid[:, k]


def _lead_rows(types: np.ndarray) -> np.ndarray:
    """Rows whose agent type is one of ``LEAD_TYPES``: ``np.flatnonzero(np.isin(types, LEAD_TYPES))``
    by four comparisons (``np.isin`` costs far more on a few dozen agents)."""
    t = np.asarray(types).astype(int)
    lead = t == int(LEAD_TYPES[0])
    for k in LEAD_TYPES[1:]:
        lead |= t == int(k)
    return np.flatnonzero(lead)


def ego_state_now(
    source: LogLike, t_ns: int, horizon_m: float = 120.0, *, lane: bool = True, crosswalk: bool = True
) -> EgoStateNow:
    """Describe the ego at ``t_ns``: speed, acceleration, yaw rate, lane position, distances to
    the next intersection / stop line / crosswalk along the path, and the lead vehicle.

    ``lane=False`` / ``crosswalk=False`` skip the lane position / crosswalk query (that field is
    then None; every other field is the same) for callers that do not read it."""
    w = window_view(source, t_ns, 0.0, 0.0)
    st, c = w.states, w.cur
    cx, cy = centre_of(source, w.pose.x, w.pose.y, w.pose.yaw)
    index = map_index(source.map)
    lane_pos = index.lane_position(cx, cy, w.pose.yaw) if lane else None
    path, straight = ego_path(source, t_ns, horizon_m)
    dists: dict[str, float | None] = {"intersection": None, "stop_line": None, "crosswalk": None}
    lead_path = straight
    if path is not None and len(path.xy) >= 2:
        dists = index.distances_along(path, crosswalk=crosswalk)
        lead_path = path.xy
    return EgoStateNow(
        t_ns=int(t_ns),
        speed_mps=float(np.hypot(st.vx_mps[c], st.vy_mps[c])),
        accel_mps2=float(st.ax_mps2[c]),
        lateral_accel_mps2=float(st.ay_mps2[c]),
        yaw_rate_radps=float(st.yaw_rate_radps[c]),
        lane=lane_pos,
        dist_to_intersection_m=dists["intersection"],
        dist_to_stop_line_m=dists["stop_line"],
        dist_to_crosswalk_m=dists["crosswalk"],
        lead=lead_vehicle(source, t_ns, lead_path),
    )
