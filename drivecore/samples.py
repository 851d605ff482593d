"""Sample times and resampling of tracks onto the fixed 10 Hz sample grid.

A *sample* is one current time ``t_ns`` of a log with ``history_s`` of past and ``future_s`` of
future around it. Logs are recorded at many native rates (nuPlan 20 Hz lidar, MCAP odometry at
50 Hz, nuScenes 2 Hz keyframes ...); everything downstream works on the 10 Hz grid
``t_ns + k * 100 ms``, so tracks are interpolated onto it here: positions, velocities and
accelerations linearly, yaw along the shortest angular difference (equivalent to unwrapping).

Functions accept a :class:`drivecore.store.LogReader` or a :class:`drivecore.schema.Log`; both
expose ``meta``, ``ego``, ``agents``, ``map``, ``route`` and ``traffic_lights``.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drivecore.schema import (
    AgentTracks,
    EgoReference,
    EgoTrack,
    LogMeta,
    Route,
    TrafficLightStates,
    VectorMap,
)

NS_PER_S = 1_000_000_000


class LogLike(Protocol):
    """What the feature and behaviour functions read: a ``Log`` or a ``LogReader``."""

    @property
    def meta(self) -> LogMeta: ...
    @property
    def ego(self) -> EgoTrack: ...
    @property
    def agents(self) -> AgentTracks: ...
    @property
    def map(self) -> VectorMap: ...
    @property
    def route(self) -> Route: ...
    @property
    def traffic_lights(self) -> TrafficLightStates: ...


@dataclass(frozen=True)
class SampleConfig:
    """Where samples are taken in a log.

    ``stride_s`` is the spacing of sample times; ``history_s``/``future_s`` the windows that must
    be covered by the ego track (unless ``allow_padding``, in which case any time of the log is
    a sample and missing steps are masked); ``rate_hz`` the grid rate. ``max_gap_s`` is the
    largest hole in the native ego track that interpolation bridges.
    """

    stride_s: float = 1.0
    history_s: float = 2.0
    future_s: float = 8.0
    rate_hz: int = 10
    allow_padding: bool = False
    max_gap_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.stride_s > 0:
            raise ValueError("SampleConfig.stride_s must be > 0")
        if self.history_s < 0 or self.future_s < 0:
            raise ValueError("SampleConfig.history_s and future_s must be >= 0")
        if self.rate_hz <= 0:
            raise ValueError("SampleConfig.rate_hz must be > 0")
        if not self.max_gap_s > 0:
            raise ValueError("SampleConfig.max_gap_s must be > 0")

    @property
    def dt_ns(self) -> int:
        return NS_PER_S // self.rate_hz

    @property
    def n_history(self) -> int:
        """Past steps, excluding the current one (20 for 2 s at 10 Hz)."""
        return int(round(self.history_s * self.rate_hz))

    @property
    def n_future(self) -> int:
        """Future steps (80 for 8 s at 10 Hz)."""
        return int(round(self.future_s * self.rate_hz))


def grid_times(t_ns: int, n_history: int, n_future: int, dt_ns: int = NS_PER_S // 10) -> np.ndarray:
    """The grid ``t_ns + k * dt_ns`` for k = -n_history .. n_future (int64)."""
    return int(t_ns) + np.arange(-n_history, n_future + 1, dtype=np.int64) * int(dt_ns)


def _covered(times: np.ndarray, query: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """Whether each query time lies within the native timeline without a hole > max_gap."""
    if len(times) == 0:
        return np.zeros(len(query), bool)
    inside = (query >= times[0]) & (query <= times[-1])
    i1 = np.clip(np.searchsorted(times, query, side="left"), 0, len(times) - 1)
    i0 = np.clip(i1 - 1, 0, len(times) - 1)
    exact = times[i1] == query
    gap = times[i1] - times[i0]
    return inside & (exact | (gap <= max_gap_ns))


def sample_times(source: LogLike, cfg: SampleConfig | None = None) -> list[int]:
    """The t_ns of the valid samples of a log, ``stride_s`` apart.

    Without padding, a sample needs the ego track to cover [t - history, t + future] with no
    hole larger than ``max_gap_s``; with padding, only the current time must be covered.
    Sample times are anchored at the first ego time plus the history (so two runs agree).
    """
    cfg = cfg or SampleConfig()
    t = source.ego.t_ns
    if len(t) < 2:
        return []
    hist_ns = int(round(cfg.history_s * NS_PER_S))
    fut_ns = int(round(cfg.future_s * NS_PER_S))
    stride_ns = int(round(cfg.stride_s * NS_PER_S))
    start = int(t[0]) if cfg.allow_padding else int(t[0]) + hist_ns
    stop = int(t[-1]) if cfg.allow_padding else int(t[-1]) - fut_ns
    if stop < start:
        return []
    cand = np.arange(start, stop + 1, stride_ns, dtype=np.int64)
    max_gap = int(round(cfg.max_gap_s * NS_PER_S))
    if cfg.allow_padding:
        ok = _covered(t, cand, max_gap)
    else:
        offs = grid_times(0, cfg.n_history, cfg.n_future, cfg.dt_ns)
        q = cand[:, None] + offs[None, :]
        ok = np.asarray(_covered(t, q.reshape(-1), max_gap).reshape(q.shape).all(axis=1))
    return [int(x) for x in cand[ok]]


# --------------------------------------------------------------------------------------------
# Resampling
# --------------------------------------------------------------------------------------------


@dataclass
class EgoStates:
    """Ego states on a time grid, world frame poses, ego-local v/a (each step's own frame)."""

    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    ax_mps2: np.ndarray
    ay_mps2: np.ndarray
    yaw_rate_radps: np.ndarray
    valid: np.ndarray
    steering_rad: np.ndarray | None = None

    @property
    def xy(self) -> np.ndarray:
        """(T, 2) positions (a new array: ``np.stack([x_m, y_m], -1)``, filled directly, which
        costs a fraction of ``np.stack``'s dispatch on these short windows)."""
        x = np.asarray(self.x_m)
        out = np.empty((*x.shape, 2), np.result_type(x, self.y_m))
        out[..., 0] = x
        out[..., 1] = self.y_m
        return out

    def speed_mps(self) -> np.ndarray:
        return np.hypot(self.vx_mps, self.vy_mps)


def _bracket(
    times: np.ndarray, query: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Indices i0, i1 and weight w (value = (1-w) v[i0] + w v[i1]) plus coverage per query."""
    n = len(times)
    i1 = np.clip(np.searchsorted(times, query, side="left"), 0, max(n - 1, 0))
    i0 = np.clip(i1 - 1, 0, max(n - 1, 0))
    exact = times[i1] == query
    i0 = np.where(exact, i1, i0)
    span = (times[i1] - times[i0]).astype(np.float64)
    w = np.where(span > 0, (query - times[i0]) / np.where(span > 0, span, 1.0), 0.0)
    ok = _covered(times, query, max_gap_ns)
    return i0, i1, w, ok


def _lerp(a: np.ndarray, i0: np.ndarray, i1: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a[..., i0] * (1.0 - w) + a[..., i1] * w


def _lerp_angle(a: np.ndarray, i0: np.ndarray, i1: np.ndarray, w: np.ndarray) -> np.ndarray:
    a0 = a[..., i0]
    d = np.mod(a[..., i1] - a0 + np.pi, 2.0 * np.pi) - np.pi
    return _wrap(a0 + w * d)


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


_COMPLETED: weakref.WeakKeyDictionary[EgoTrack, EgoTrack] = weakref.WeakKeyDictionary()


def complete_ego(ego: EgoTrack) -> EgoTrack:
    """The ego track with derivatives the source did not record filled in from the trajectory
    (cached per track): ego-local velocities when all are zero but the ego moves, accelerations
    when all are zero but the velocity changes, yaw rate when all zero but the yaw changes."""
    got = _COMPLETED.get(ego)
    if got is not None:
        return got
    got = ego
    n = len(ego)
    if n >= 3:
        t = (ego.t_ns - ego.t_ns[0]) * 1e-9
        yaw_u = np.unwrap(ego.yaw_rad)
        vx, vy, ax, ay, yr = ego.vx_mps, ego.vy_mps, ego.ax_mps2, ego.ay_mps2, ego.yaw_rate_radps
        moved = float(np.hypot(ego.x_m[-1] - ego.x_m[0], ego.y_m[-1] - ego.y_m[0])) > 0.5
        if not np.any(vx) and not np.any(vy) and moved:
            gx, gy = np.gradient(ego.x_m, t), np.gradient(ego.y_m, t)
            c, s = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
            vx, vy = c * gx + s * gy, -s * gx + c * gy
        if not np.any(yr) and np.ptp(yaw_u) > 1e-3:
            yr = np.gradient(yaw_u, t)
        if not np.any(ax) and not np.any(ay) and (np.ptp(vx) > 1e-3 or np.ptp(vy) > 1e-3):
            ax = np.gradient(vx, t) - yr * vy  # d/dt of the ego-local velocity in a rotating frame
            ay = np.gradient(vy, t) + yr * vx
        if vx is not ego.vx_mps or ax is not ego.ax_mps2 or yr is not ego.yaw_rate_radps:
            got = EgoTrack(
                ego.t_ns, ego.x_m, ego.y_m, ego.z_m, ego.yaw_rad, vx, vy, ax, ay, yr,
                ego.steering_rad, ego.throttle, ego.brake, ego.turn_indicator, ego.gear,
            )  # fmt: skip
    _COMPLETED[ego] = got
    return got


def ego_states_at(ego: EgoTrack, times_ns: np.ndarray, max_gap_s: float = 0.5) -> EgoStates:
    """Interpolate the ego track at ``times_ns``; steps outside the track are zero and invalid.
    Derivatives the source did not record are derived first (:func:`complete_ego`)."""
    ego = complete_ego(ego)
    q = np.asarray(times_ns, np.int64)
    i0, i1, w, ok = _bracket(ego.t_ns, q, int(round(max_gap_s * NS_PER_S)))
    if len(ego) == 0:
        z = np.zeros(len(q))
        return EgoStates(q, z, z, z, z, z, z, z, z, np.zeros(len(q), bool))
    out: dict[str, Any] = {}
    for f in ("x_m", "y_m", "vx_mps", "vy_mps", "ax_mps2", "ay_mps2", "yaw_rate_radps"):
        out[f] = np.where(ok, _lerp(getattr(ego, f), i0, i1, w), 0.0)
    out["yaw_rad"] = np.where(ok, _lerp_angle(ego.yaw_rad, i0, i1, w), 0.0)
    steer = None
    if ego.steering_rad is not None:
        steer = np.where(ok, _lerp(ego.steering_rad, i0, i1, w), 0.0)
    return EgoStates(t_ns=q, valid=ok, steering_rad=steer, **out)


@dataclass
class AgentStates:
    """Agents (rows of the source ``AgentTracks``, selected by ``index``) on a time grid.

    Poses and velocities in the world frame, shape (A, T); ``valid`` (A, T)."""

    t_ns: np.ndarray
    index: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    valid: np.ndarray


def agent_states_at(
    agents: AgentTracks, times_ns: np.ndarray, index: np.ndarray | None = None, max_gap_s: float = 0.5
) -> AgentStates:
    """Interpolate agents (all, or the rows ``index``) on their own timeline at ``times_ns``.

    A step is valid when the agent is observed at both bracketing native steps (or exactly at
    the query time) and the native gap is at most ``max_gap_s``."""
    q = np.asarray(times_ns, np.int64)
    idx = np.arange(len(agents)) if index is None else np.asarray(index, np.int64)
    a, t = len(idx), len(q)
    if a == 0 or len(agents.t_ns) == 0:
        z = np.zeros((a, t))
        return AgentStates(q, idx, z, z, z, z, z, np.zeros((a, t), bool))
    i0, i1, w, ok = _bracket(agents.t_ns, q, int(round(max_gap_s * NS_PER_S)))
    # gather only the needed (agent, step) entries: the tracks can be long
    g0, g1 = np.ix_(idx, i0), np.ix_(idx, i1)
    valid = agents.valid[g0] & agents.valid[g1] & ok[None, :]

    def lin(f: str) -> np.ndarray:
        a = getattr(agents, f)
        return np.where(valid, a[g0] * (1.0 - w) + a[g1] * w, 0.0)

    y0 = agents.yaw_rad[g0]
    dyaw = np.mod(agents.yaw_rad[g1] - y0 + np.pi, 2.0 * np.pi) - np.pi
    yaw = np.where(valid, _wrap(y0 + w * dyaw), 0.0)
    return AgentStates(q, idx, lin("x_m"), lin("y_m"), yaw, lin("vx_mps"), lin("vy_mps"), valid)


def nearest_native_index(times: np.ndarray, t_ns: int) -> int:
    """Index of the native time step closest to ``t_ns``."""
    i = int(np.searchsorted(times, t_ns))
    if i <= 0:
        return 0
    if i >= len(times):
        return len(times) - 1
    return i if abs(int(times[i]) - t_ns) < abs(int(times[i - 1]) - t_ns) else i - 1


def nearest_native_indices(times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """For each of ``query`` (int64 ns), the index of the time of ``times`` (strictly increasing
    int64 ns, as the schema holds a track's times) nearest to it; the earlier of two at the same
    distance, as ``np.abs(times - q).argmin()`` gives and as :func:`nearest_native_index` does.
    Queries before the first / after the last time get 0 / ``len(times) - 1``. Raises
    ``ValueError`` for empty ``times`` (no time is nearest)."""
    t = np.asarray(times, np.int64)
    q = np.asarray(query, np.int64)
    if not len(t):
        raise ValueError("nearest_native_indices: no times to choose from")
    # the neighbours t[i - 1] < q <= t[i] (one of them where q is outside the range): the right
    # one only when strictly nearer, so a tie goes to the earlier
    i = np.searchsorted(t, q)
    left = np.maximum(i - 1, 0)
    right = np.minimum(i, len(t) - 1)
    return np.where(np.abs(t[right] - q) < np.abs(t[left] - q), right, left)


def ego_center_xy(meta: LogMeta, x: float, y: float, yaw: float) -> tuple[float, float]:
    """The ego box centre (world m) from the logged reference point (rear axle or centre)."""
    if meta.ego_reference == EgoReference.CENTER:
        return float(x), float(y)
    off = float(meta.ego_rear_axle_to_center_m)
    return float(x + off * np.cos(yaw)), float(y + off * np.sin(yaw))


def ego_centers_xy(
    meta: LogMeta, x: np.ndarray, y: np.ndarray, yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ego_center_xy` of many poses at once (world m; float64 arrays): elementwise the
    same arithmetic (``x + off * cos(yaw)``), so each value equals the single call's."""
    xa, ya = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if meta.ego_reference == EgoReference.CENTER:
        return xa.copy(), ya.copy()
    off = float(meta.ego_rear_axle_to_center_m)
    yw = np.asarray(yaw, np.float64)
    return xa + off * np.cos(yw), ya + off * np.sin(yw)
