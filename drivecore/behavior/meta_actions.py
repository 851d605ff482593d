"""Meta-actions read from the ego's logged future: speed, direction, lane change, stop-and-go.

Bands (all configurable in :class:`MetaActionConfig`):

* speed over ``speed_horizon_s`` (3 s): ``stop`` if the speed at the horizon is below
  ``stop_speed_mps`` (0.5 m/s); else ``accelerate`` / ``slow`` if it rose / fell by more than
  ``speed_band_mps`` (1.0 m/s); else ``keep``;
* direction from the heading change over ``direction_horizon_s`` (8 s; left positive):
  ``u_turn`` if |change| >= ``uturn_rad`` (2.6 rad, ~150 deg), ``left_turn`` / ``right_turn`` if
  >= ``turn_rad`` (0.5 rad, AsyncDriver's threshold) / <= -``turn_rad``, else ``straight``
  (also when the ego moves less than ``min_path_m``);
* lane change from the lane ids along the future (map), or, without a lane, from the lateral
  displacement: more than ``lateral_fraction`` of a lane width with a small heading change;
* stop-and-go: stopped (< ``stop_speed_mps``) at some time and moving (> ``go_speed_mps``) later.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivecore.behavior.common import DT_NS, RATE_HZ, EgoWindow, centre_of, heading_change, window_view
from drivecore.mapquery import DEFAULT_LANE_WIDTH_M, LANE_CHANGE_LEFT, detect_lane_changes, map_index
from drivecore.samples import LogLike, ego_centers_xy, ego_states_at

SPEED_ACTIONS = ("stop", "slow", "keep", "accelerate")
DIRECTIONS = ("straight", "left_turn", "right_turn", "u_turn")
LANE_CHANGES = ("none", "left", "right")
# the lane-change test reads the ego's lane every 0.5 s of its horizon (10 Hz steps)
LANE_STEP = int(0.5 * RATE_HZ)


@dataclass(frozen=True)
class MetaActionConfig:
    speed_horizon_s: float = 3.0
    direction_horizon_s: float = 8.0
    lane_change_horizon_s: float = 8.0
    stop_speed_mps: float = 0.5
    go_speed_mps: float = 2.0
    speed_band_mps: float = 1.0
    turn_rad: float = 0.5
    uturn_rad: float = 2.6
    min_path_m: float = 2.0
    lateral_fraction: float = 0.6
    lane_change_max_heading_rad: float = 0.3

    def __post_init__(self) -> None:
        for name in ("speed_horizon_s", "direction_horizon_s", "lane_change_horizon_s"):
            if not 0 < getattr(self, name) <= 8.0:
                raise ValueError(f"MetaActionConfig.{name} must be in (0, 8]")
        if not 0 < self.turn_rad < self.uturn_rad:
            raise ValueError("MetaActionConfig needs 0 < turn_rad < uturn_rad")
        if not 0 <= self.stop_speed_mps < self.go_speed_mps:
            raise ValueError("MetaActionConfig needs 0 <= stop_speed_mps < go_speed_mps")


@dataclass(frozen=True)
class MetaActions:
    """The ego's meta-actions over its future; ``lane_change_source`` is ``map`` or ``lateral``;
    ``heading_change_rad`` is the (unwrapped) heading change over the direction horizon."""

    speed: str
    direction: str
    lane_change: str
    stop_and_go: bool
    heading_change_rad: float
    speed_now_mps: float
    speed_end_mps: float
    lane_change_source: str


def _speeds(xy: np.ndarray) -> np.ndarray:
    d = np.hypot(*np.diff(xy, axis=0).T) * RATE_HZ
    return np.concatenate([d[:1], d]) if len(d) else np.zeros(len(xy))


def speed_class(v_now_mps: float, v_end_mps: float, cfg: MetaActionConfig) -> str:
    """The speed meta-action from the speed now and at the end of the speed horizon (m/s)."""
    if v_end_mps < cfg.stop_speed_mps:
        return "stop"
    if v_end_mps - v_now_mps > cfg.speed_band_mps:
        return "accelerate"
    if v_end_mps - v_now_mps < -cfg.speed_band_mps:
        return "slow"
    return "keep"


def direction_class(path_len_m: float, dpsi_rad: float, cfg: MetaActionConfig) -> str:
    """The direction meta-action from the path length (m) and the heading change (rad, left
    positive) over the direction horizon."""
    if path_len_m < cfg.min_path_m:
        return "straight"
    if abs(dpsi_rad) >= cfg.uturn_rad:
        return "u_turn"
    if dpsi_rad >= cfg.turn_rad:
        return "left_turn"
    if dpsi_rad <= -cfg.turn_rad:
        return "right_turn"
    return "straight"


def meta_actions(source: LogLike, t_ns: int, cfg: MetaActionConfig | None = None) -> MetaActions:
    """Meta-actions of the ego from ``t_ns`` on (horizons are truncated at the end of the log)."""
    cfg = cfg or MetaActionConfig()
    horizon = max(cfg.speed_horizon_s, cfg.direction_horizon_s, cfg.lane_change_horizon_s)
    w = window_view(source, t_ns, 0.0, horizon)
    st, c = w.states, w.cur
    valid = st.valid
    last = int(np.flatnonzero(valid)[-1])

    def end(h: float) -> int:
        return min(c + int(round(h * RATE_HZ)), last)

    v = st.speed_mps()
    v_now = float(v[c])
    k = end(cfg.speed_horizon_s)
    v_end = float(v[k])
    speed = speed_class(v_now, v_end, cfg)

    k = end(cfg.direction_horizon_s)
    dpsi = float(heading_change(st.yaw_rad[c : k + 1]))
    path_len = float(np.hypot(*np.diff(w.local_xy[c : k + 1], axis=0).T).sum()) if k > c else 0.0
    direction = direction_class(path_len, dpsi, cfg)

    k = end(cfg.lane_change_horizon_s)
    lane_change, lc_source = _lane_change(source, w, c, k, cfg)

    vv = v[c : last + 1]
    stopped = np.flatnonzero(vv < cfg.stop_speed_mps)
    stop_and_go = bool(len(stopped) and np.any(vv[stopped[0] :] > cfg.go_speed_mps))
    return MetaActions(speed, direction, lane_change, stop_and_go, dpsi, v_now, v_end, lc_source)


def prefetch_lanes(source: LogLike, times_ns: Sequence[int], cfg: MetaActionConfig | None = None) -> None:
    """Look up, in one batch, the current lanes that :func:`meta_actions` at ``times_ns`` (and the
    lane position, route and ego state queries at those times) will ask the map index for: the
    ego box centre every 0.5 s over the lane-change horizon. The answers are remembered by the
    map index per exact pose, so the per-sample queries find them; no result changes (a pose
    asked for that is not among these is answered by its own query, as before)."""
    if source.map.is_empty or not len(times_ns):
        return
    cfg = cfg or MetaActionConfig()
    step = LANE_STEP * DT_NS
    n = int(round(cfg.lane_change_horizon_s * RATE_HZ)) // LANE_STEP
    offs = np.arange(n + 1, dtype=np.int64) * step
    q = np.unique(np.asarray(times_ns, np.int64)[:, None] + offs[None, :])
    # the grid windows hold these very values (the interpolation is elementwise in time)
    st = ego_states_at(source.ego, q)
    ok = np.flatnonzero(st.valid)
    if len(ok):
        yaws = st.yaw_rad[ok]
        # the box centres of all poses at once (elementwise the per-pose arithmetic)
        cx, cy = ego_centers_xy(source.meta, st.x_m[ok], st.y_m[ok], yaws)
        map_index(source.map).remember_current_lanes(cx, cy, yaws)


def _lane_change(source: LogLike, w: EgoWindow, c: int, k: int, cfg: MetaActionConfig) -> tuple[str, str]:
    st = w.states
    ks = np.arange(c, k + 1, LANE_STEP)
    if ks[-1] != k:
        ks = np.append(ks, k)
    cx, cy = centre_of(source, w.pose.x, w.pose.y, w.pose.yaw)
    on_lane = map_index(source.map).current_lane(cx, cy, w.pose.yaw) is not None
    centres = ego_centers_xy(source.meta, st.x_m[ks], st.y_m[ks], st.yaw_rad[ks]) if on_lane else None
    return _lane_change_of(
        source,
        on_lane,
        centres,
        st.yaw_rad[ks],
        st.valid[ks],
        float(w.local_xy[k, 1]),
        float(w.local_yaw[k]),
        cfg,
    )


def _lane_change_of(
    source: LogLike,
    on_lane: bool,
    centres: tuple[np.ndarray, np.ndarray] | None,
    yaws: np.ndarray,
    valid: np.ndarray,
    y_end: float,
    dyaw: float,
    cfg: MetaActionConfig,
) -> tuple[str, str]:
    """The lane change and its source: from the lanes of the box centres ``centres`` (world m,
    every 0.5 s to the horizon, with their headings and validity) when the ego is on a lane now
    (``on_lane``), else from the lateral offset ``y_end`` (m) and heading change ``dyaw`` (rad)
    at the horizon, in the current ego frame."""
    if on_lane:
        assert centres is not None
        events = detect_lane_changes(map_index(source.map), centres[0], centres[1], yaws, valid)
        if not events:
            return "none", "map"
        return ("left" if events[0][1] == LANE_CHANGE_LEFT else "right"), "map"
    if (
        abs(dyaw) <= cfg.lane_change_max_heading_rad
        and abs(y_end) >= cfg.lateral_fraction * DEFAULT_LANE_WIDTH_M
    ):
        return ("left" if y_end > 0 else "right"), "lateral"
    return "none", "lateral"
