"""Shared helpers of the behaviour descriptions: the ego window around a sample time."""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from drivecore.geometry import SE2, clip01
from drivecore.samples import NS_PER_S, EgoStates, LogLike, ego_center_xy, ego_states_at
from drivecore.schema import EgoTrack

RATE_HZ = 10
DT_NS = NS_PER_S // RATE_HZ
# the cached grid reaches this far past either end of the track (longest window: 2 s past, 8 s
# future); steps outside the track are invalid there as in a direct interpolation
_GRID_MARGIN_STEPS = 10 * RATE_HZ
# how far ahead (m) the route path and the ego state's path, distances and lead vehicle reach
AHEAD_M = 120.0


@dataclass
class EgoWindow:
    """Ego states on the 10 Hz grid ``t_ns + k * 100 ms`` for k = -n_past .. n_future, the pose
    at the current step ``cur`` and the same states in the current ego frame."""

    t_ns: int
    states: EgoStates
    cur: int
    pose: SE2
    local_xy: np.ndarray
    local_yaw: np.ndarray

    def future(self) -> slice:
        return slice(self.cur + 1, len(self.states.t_ns))


@dataclass
class _EgoGrids:
    """Per ego track: the whole-track grids by phase, and the first time seen at each phase."""

    grids: dict[int, tuple[int, EgoStates]]
    first_t: dict[int, int]


_GRIDS: weakref.WeakKeyDictionary[EgoTrack, _EgoGrids] = weakref.WeakKeyDictionary()
_MAX_GRIDS = 8  # phases kept per track
_STATE_FIELDS = tuple(f.name for f in fields(EgoStates))
_MAX_PHASES_SEEN = 256


def _cache_of(ego: EgoTrack) -> _EgoGrids:
    """The grid cache of ``ego``, made empty on first use."""
    cache = _GRIDS.get(ego)
    if cache is None:
        cache = _EgoGrids({}, {})
        _GRIDS[ego] = cache
    return cache


def _direct(ego: EgoTrack, t: int, n_past: int, n_fut: int) -> EgoStates:
    return ego_states_at(ego, t + np.arange(-n_past, n_fut + 1, dtype=np.int64) * DT_NS)


def _grid_states(ego: EgoTrack, t_ns: int, n_past: int, n_fut: int) -> EgoStates:
    """``ego_states_at(ego, t_ns + k * 100 ms)`` for k = -n_past .. n_future, sliced from the
    whole track interpolated once on the 10 Hz grid of the same phase (``t_ns mod 100 ms``).

    The sample times of a build lie on one such grid, so all their windows share one
    interpolation instead of one each. The interpolation is elementwise, so a slice of the long
    grid holds bit-for-bit the values of the short one. A phase gets its grid only once a
    second, different time on it is asked for: callers at scattered native timestamps (every one
    its own phase) keep the direct, window-sized interpolation. Like
    :func:`drivecore.samples.complete_ego`, this treats a track as immutable once read."""
    t = int(t_ns)
    phase = t % DT_NS
    if len(ego) == 0:
        return _direct(ego, t, n_past, n_fut)
    cache = _cache_of(ego)
    got = cache.grids.get(phase)
    if got is None:
        first = cache.first_t.setdefault(phase, t)
        if first == t:
            if len(cache.first_t) > _MAX_PHASES_SEEN:
                cache.first_t.clear()
            return _direct(ego, t, n_past, n_fut)
        got = _make_grid(ego, cache, phase)
    start, full = got
    i0 = (t - start) // DT_NS - n_past
    i1 = i0 + n_past + n_fut + 1
    if i0 < 0 or i1 > len(full.t_ns):
        # a window far past the track's ends: all invalid there, computed directly
        return _direct(ego, t, n_past, n_fut)
    # copies: a window is the caller's to keep (and modify) without touching the cache
    kw: dict[str, Any] = {}
    for f in _STATE_FIELDS:
        v = getattr(full, f)
        kw[f] = None if v is None else v[i0:i1].copy()
    return EgoStates(**kw)


def _make_grid(ego: EgoTrack, cache: _EgoGrids, phase: int) -> tuple[int, EgoStates]:
    """The whole-track grid of ``phase`` (10 s margins), made and kept in ``cache``."""
    k0 = (int(ego.t_ns[0]) - phase) // DT_NS - _GRID_MARGIN_STEPS
    k1 = -((phase - int(ego.t_ns[-1])) // DT_NS) + _GRID_MARGIN_STEPS
    start = phase + k0 * DT_NS
    got = (start, ego_states_at(ego, start + np.arange(k1 - k0 + 1, dtype=np.int64) * DT_NS))
    if len(cache.grids) >= _MAX_GRIDS:
        cache.grids.pop(next(iter(cache.grids)))
    cache.grids[phase] = got
    return got


def phase_grid(ego: EgoTrack, phase: int) -> tuple[int, EgoStates] | None:
    """(start t_ns, states) of the whole-track 10 Hz grid at ``phase`` (``t mod 100 ms``): what
    :func:`window_view`'s windows at times of that phase are slices of, made now if it is not
    there yet (for a caller that asks many windows of the phase at once); None for an empty
    track."""
    if len(ego) == 0:
        return None
    cache = _cache_of(ego)
    got = cache.grids.get(int(phase))
    return got if got is not None else _make_grid(ego, cache, int(phase))


def ego_window(source: LogLike, t_ns: int, past_s: float = 2.0, future_s: float = 8.0) -> EgoWindow:
    """The ego window around ``t_ns`` (steps outside the log are invalid). Raises ``ValueError``
    when the log has no ego state at ``t_ns``."""
    n_past = int(round(past_s * RATE_HZ))
    n_fut = int(round(future_s * RATE_HZ))
    st = _grid_states(source.ego, int(t_ns), n_past, n_fut)
    if not st.valid[n_past]:
        raise ValueError(f"log {source.meta.log_id}: no ego state at t_ns={t_ns}")
    pose = SE2(float(st.x_m[n_past]), float(st.y_m[n_past]), float(st.yaw_rad[n_past]))
    return EgoWindow(int(t_ns), st, n_past, pose, pose.apply_inverse(st.xy), pose.yaw_inverse(st.yaw_rad))


# the longest window any behaviour function reads (2 s past, 8 s future)
_SHARED_PAST, _SHARED_FUT = 2 * RATE_HZ, 8 * RATE_HZ
# per track: t_ns -> {(n_past, n_future): window}, for the last few sample times; like the
# grids, this treats a track as immutable once read
_SHARED: weakref.WeakKeyDictionary[EgoTrack, dict[int, dict[tuple[int, int], EgoWindow]]] = (
    weakref.WeakKeyDictionary()
)
_MAX_SHARED = 4  # sample times kept per track


def _freeze(w: EgoWindow) -> None:
    """Make a window's arrays read-only (in place: its own arrays), once it is shared."""
    if w.local_xy.flags.writeable:
        for f in _STATE_FIELDS:
            v = getattr(w.states, f)
            if v is not None:
                v.flags.writeable = False
        w.local_xy.flags.writeable = False
        w.local_yaw.flags.writeable = False


def window_view(source: LogLike, t_ns: int, past_s: float = 2.0, future_s: float = 8.0) -> EgoWindow:
    """:func:`ego_window`'s window with the same values, shared: read it, never modify it.

    The behaviour functions of one sample time ask for up to seven windows (the waypoints, the
    meta-actions, the controls, the instructions and the ego state each read their own). The
    first window of a time is computed as asked; a later one it contains is a read-only slice of
    it, and one it does not contain a slice of the 2 s / 8 s window (the longest any of them
    reads), computed once. Every value of a window is elementwise in its step (the interpolation
    at that time, its pose in the frame of the current step), so a slice holds bit for bit what
    a window of the slice's own size holds. A caller asking one window per time pays what it did.
    Windows reaching further than 2 s / 8 s are computed directly."""
    n_past = int(round(past_s * RATE_HZ))
    n_fut = int(round(future_s * RATE_HZ))
    if not (0 <= n_past <= _SHARED_PAST and 0 <= n_fut <= _SHARED_FUT):
        return ego_window(source, t_ns, past_s, future_s)
    t = int(t_ns)
    ego = source.ego
    memo = _SHARED.get(ego)
    if memo is None:
        memo = {}
        _SHARED[ego] = memo
    per_t = memo.get(t)
    if per_t is None:
        w = ego_window(source, t, past_s, future_s)
        if len(memo) >= _MAX_SHARED:
            memo.clear()  # the windows of older sample times
        memo[t] = {(n_past, n_fut): w}
        # read-only from the start: a caller that wrote into it would change what later
        # windows of this time (its slices) hold; now it gets an error instead
        _freeze(w)
        return w
    got = per_t.get((n_past, n_fut))
    if got is not None:
        _freeze(got)
        return got
    src = None
    for (pst, fut), w in per_t.items():
        if pst >= n_past and fut >= n_fut:
            src = w
            break
    if src is None:
        src = ego_window(source, t, _SHARED_PAST / RATE_HZ, _SHARED_FUT / RATE_HZ)
        per_t[(_SHARED_PAST, _SHARED_FUT)] = src
    _freeze(src)
    a, b = src.cur - n_past, src.cur + n_fut + 1
    fs = src.states
    kw: dict[str, Any] = {}
    for f in _STATE_FIELDS:
        v = getattr(fs, f)
        kw[f] = None if v is None else v[a:b]
    got = EgoWindow(t, EgoStates(**kw), n_past, src.pose, src.local_xy[a:b], src.local_yaw[a:b])
    per_t[(n_past, n_fut)] = got
    return got


def heading_change(yaw: np.ndarray) -> np.ndarray:
    """The sum of the wrapped step-to-step changes of ``yaw`` (rad) along its last axis: the
    heading change (left positive) of a window, or of each row of a stack of windows (a row sum
    of a C-contiguous stack is reduced with the 1-D sum's pairwise summation, so each row gets
    the single window's value bit for bit). A 1-D ``yaw`` gives a 0-d value."""
    steps = yaw[..., 1:] - yaw[..., :-1]  # np.diff's subtraction
    return (np.mod(steps + np.pi, 2 * np.pi) - np.pi).sum(axis=-1)  # type: ignore[no-any-return]


def centre_of(source: LogLike, x: float, y: float, yaw: float) -> tuple[float, float]:
    return ego_center_xy(source.meta, x, y, yaw)


def project_points(poly: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length ``s`` and signed lateral offset (left positive) of (P, 2) points projected on
    an (N, 2) polyline; points beyond the ends project onto the extended end segments."""
    poly = np.asarray(poly, np.float64)
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    if len(poly) < 2 or len(pts) == 0:
        return np.zeros(len(pts)), np.zeros(len(pts))
    a, b = poly[:-1], poly[1:]
    ab = b - a
    seg_len = np.maximum(np.hypot(ab[:, 0], ab[:, 1]), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    ap = pts[:, None, :] - a[None, :, :]
    u = (ap * ab[None]).sum(-1) / seg_len[None] ** 2
    uc = clip01(u)
    # let the first/last segment extend so points before/after the path get s < 0 / s > L
    uc[:, 0] = np.minimum(u[:, 0], 1.0)
    uc[:, -1] = np.maximum(u[:, -1], 0.0) if len(seg_len) > 1 else u[:, -1]
    foot = a[None] + uc[..., None] * ab[None]
    d = np.hypot(*(pts[:, None, :] - foot).transpose(2, 0, 1))
    k = np.argmin(d, axis=1)
    r = np.arange(len(pts))
    s = cum[k] + uc[r, k] * seg_len[k]
    cross = ab[k, 0] * ap[r, k, 1] - ab[k, 1] * ap[r, k, 0]
    lat = np.sign(cross) * d[r, k]
    return s, lat
