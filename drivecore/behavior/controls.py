"""Control signals at a sample time: measured where the log records them, otherwise derived
from the trajectory with a kinematic bicycle model, each labelled ``measured`` or ``derived``.

Derivations (10 Hz grid, central differences over +-``half_window_s``):

* yaw rate = d(yaw)/dt, speed = |d(xy)/dt|;
* front-wheel steering angle ``atan(wheelbase * yaw_rate / v)`` (exact for the rear-axle
  reference of a kinematic bicycle; 0 below ``min_speed_mps``);
* acceleration = dv/dt when the log's ``ax`` is absent (all zero);
* turn indicator from the upcoming manoeuvre (lane change, or a turn of more than
  ``indicator_turn_rad`` within ``indicator_horizon_s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivecore.behavior.common import RATE_HZ, heading_change, window_view
from drivecore.behavior.meta_actions import MetaActionConfig, MetaActions, meta_actions
from drivecore.samples import LogLike
from drivecore.schema import TurnIndicator

MEASURED, DERIVED = "measured", "derived"
# the defaults of :func:`control_signals` (see the module docstring)
HALF_WINDOW_S = 0.2
MIN_SPEED_MPS = 0.5
INDICATOR_HORIZON_S = 4.0
INDICATOR_TURN_RAD = 0.5


@dataclass(frozen=True)
class ControlSignals:
    """Steering (front-wheel angle, rad, left positive), acceleration (m/s^2, longitudinal),
    throttle / brake in [0, 1] (``None`` when not measured), speed (m/s) and turn indicator;
    ``*_source`` says ``measured`` or ``derived``."""

    steering_rad: float
    steering_source: str
    accel_mps2: float
    accel_source: str
    throttle: float | None
    brake: float | None
    pedal_source: str | None
    speed_mps: float
    turn_indicator: TurnIndicator
    turn_indicator_source: str
    yaw_rate_radps: float


def half_window_steps(half_window_s: float) -> int:
    """The central differences' half-width in 10 Hz steps (at least one)."""
    return max(1, int(round(half_window_s * RATE_HZ)))


def indicator_config(
    horizon_s: float = INDICATOR_HORIZON_S, turn_rad: float = INDICATOR_TURN_RAD
) -> MetaActionConfig:
    """The meta-action bands a derived turn indicator is read from: every horizon ``horizon_s``
    (at most 8 s) and the turn threshold ``turn_rad``."""
    h = min(horizon_s, 8.0)
    return MetaActionConfig(
        speed_horizon_s=h, direction_horizon_s=h, lane_change_horizon_s=h, turn_rad=turn_rad
    )


def derived_steering(
    xy: np.ndarray,
    yaw: np.ndarray,
    cur: int,
    wheelbase_m: float,
    half: int = half_window_steps(HALF_WINDOW_S),
    min_speed_mps: float = MIN_SPEED_MPS,
) -> tuple[float, float, float]:
    """(steering_rad, yaw_rate_radps, speed_mps) at index ``cur`` of a 10 Hz (x, y, yaw) track."""
    lo, hi = max(0, cur - half), min(len(xy) - 1, cur + half)
    if hi == lo:
        return 0.0, 0.0, 0.0
    dt = (hi - lo) / RATE_HZ
    dyaw = float(heading_change(yaw[lo : hi + 1]))
    yaw_rate = dyaw / dt
    speed = float(np.hypot(*np.diff(xy[lo : hi + 1], axis=0).T).sum()) / dt
    if speed < min_speed_mps:
        return 0.0, yaw_rate, speed
    return float(np.arctan(wheelbase_m * yaw_rate / speed)), yaw_rate, speed


def indicator_of(ma: MetaActions) -> TurnIndicator:
    """The turn indicator a driver would set for these meta-actions (derived, where the log
    has none): left for a lane change or turn to the left (or a U-turn turning left), right
    likewise, else none."""
    u_left = ma.direction == "u_turn" and ma.heading_change_rad > 0
    u_right = ma.direction == "u_turn" and ma.heading_change_rad < 0
    if ma.lane_change == "left" or ma.direction == "left_turn" or u_left:
        return TurnIndicator.LEFT
    if ma.lane_change == "right" or ma.direction == "right_turn" or u_right:
        return TurnIndicator.RIGHT
    return TurnIndicator.NONE


def control_signals(
    source: LogLike,
    t_ns: int,
    half_window_s: float = HALF_WINDOW_S,
    min_speed_mps: float = MIN_SPEED_MPS,
    indicator_horizon_s: float = INDICATOR_HORIZON_S,
    indicator_turn_rad: float = INDICATOR_TURN_RAD,
) -> ControlSignals:
    """Control signals of the ego at ``t_ns`` (see the module docstring for the derivations)."""
    w = window_view(source, t_ns, 1.0, 8.0)
    st, c = w.states, w.cur
    ego = source.ego
    half = half_window_steps(half_window_s)
    valid = np.flatnonzero(st.valid)
    lo, hi = int(valid[0]), int(valid[-1])
    sl = slice(lo, hi + 1)
    steer_d, yaw_rate, speed_d = derived_steering(
        st.xy[sl], st.yaw_rad[sl], c - lo, source.meta.ego_wheelbase_m, half, min_speed_mps
    )
    if ego.steering_rad is not None and st.steering_rad is not None:
        steering, steering_src = float(st.steering_rad[c]), MEASURED
    else:
        steering, steering_src = steer_d, DERIVED
    speed = float(np.hypot(st.vx_mps[c], st.vy_mps[c]))
    if np.any(ego.ax_mps2 != 0):
        accel, accel_src = float(st.ax_mps2[c]), MEASURED
    else:
        v = st.speed_mps() if np.any(ego.vx_mps != 0) else None
        a0, a1 = max(lo, c - half), min(hi, c + half)
        if v is None:
            xy = st.xy
            seg = np.hypot(*np.diff(xy, axis=0).T) * RATE_HZ
            v = np.concatenate([seg[:1], seg])
            speed = speed_d
        accel = float((v[a1] - v[a0]) / ((a1 - a0) / RATE_HZ)) if a1 > a0 else 0.0
        accel_src = DERIVED
    throttle = brake = None
    pedal_src = None
    i_now = None  # the native step nearest to t_ns, found once for the pedals and the indicator
    if ego.throttle is not None and ego.brake is not None:
        i = i_now = int(np.argmin(np.abs(ego.t_ns - int(t_ns))))
        throttle, brake, pedal_src = float(ego.throttle[i]), float(ego.brake[i]), MEASURED
    if ego.turn_indicator is not None:
        i = int(np.argmin(np.abs(ego.t_ns - int(t_ns)))) if i_now is None else i_now
        ind, ind_src = TurnIndicator(int(ego.turn_indicator[i])), MEASURED
    else:
        ma = meta_actions(source, t_ns, indicator_config(indicator_horizon_s, indicator_turn_rad))
        ind, ind_src = indicator_of(ma), DERIVED
    return ControlSignals(
        steering_rad=steering,
        steering_source=steering_src,
        accel_mps2=accel,
        accel_source=accel_src,
        throttle=throttle,
        brake=brake,
        pedal_source=pedal_src,
        speed_mps=speed,
        turn_indicator=ind,
        turn_indicator_source=ind_src,
        yaw_rate_radps=yaw_rate,
    )
