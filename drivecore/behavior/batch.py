"""The behaviour descriptions of many sample times of one log at once: one per-log object.

A build describes a log at dozens to hundreds of sample times, and every description reads the
same few quantities of the ego's 2 s / 8 s window (waypoints, motion, meta-actions, controls,
the logged-future instruction) and the lead-vehicle candidates. :class:`SampleBatch` computes
them for all of a log's sample times together, as whole-array operations over one stack of
windows, instead of hundreds of small numpy calls per sample.

Every value is the one the per-sample function gives (:func:`future_waypoints`,
:func:`meta_actions`, :func:`control_signals`, :func:`gt_instructions`, ...), bit for bit:

* the windows are rows of the same whole-track 10 Hz grid the per-sample windows are sliced
  from (:func:`drivecore.behavior.common.phase_grid`), and the ego-frame transform is the same
  elementwise arithmetic (``c * dx + s * dy`` with each row's own pose);
* a sum over a window (heading change, path length, the bicycle model's yaw and distance) is a
  row sum of a C-contiguous stack, which numpy reduces row by row with the same pairwise
  summation as the 1-D sum of that row; transcendental functions (``hypot``, ``cos``,
  ``arctan``) are elementwise, as in the per-sample forms;
* what stays per sample (lane changes from the map, the instruction's runs) runs the
  per-sample code itself on the row.

A time whose window is not complete (padding near the log's ends, times off the grid) or a
configuration the batch does not cover is answered by the per-sample function, so a method
always returns what the function returns. ``tests/drivecore/test_behavior_sample_batch.py``
checks every method against its function.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property

import numpy as np

from drivecore.behavior.common import (
    _SHARED_FUT,
    _SHARED_PAST,
    AHEAD_M,
    DT_NS,
    RATE_HZ,
    heading_change,
    phase_grid,
)
from drivecore.behavior.controls import (
    DERIVED,
    HALF_WINDOW_S,
    MEASURED,
    MIN_SPEED_MPS,
    ControlSignals,
    control_signals,
    half_window_steps,
    indicator_config,
    indicator_of,
)
from drivecore.behavior.instructions import (
    MIN_PATH_M,
    ROUTE_SPACING_M,
    Instructions,
    InstructionSegment,
    _route_instructions_of,
    _route_poses_at,
    _runs,
    format_instructions,
    gt_instructions,
    route_instructions,
    step_codes,
)
from drivecore.behavior.meta_actions import (
    LANE_STEP,
    MetaActionConfig,
    MetaActions,
    _lane_change_of,
    direction_class,
    meta_actions,
    speed_class,
)
from drivecore.behavior.state import EgoStateNow, LeadStates, _ego_state_at, ego_state_now
from drivecore.behavior.waypoints import future_waypoints, history_waypoints
from drivecore.geometry import SE2, wrap_angle
from drivecore.mapquery import map_index
from drivecore.samples import LogLike, ego_centers_xy, nearest_native_indices
from drivecore.schema import TurnIndicator

_C = _SHARED_PAST  # the current step's column in a 2 s / 8 s window
_W = _SHARED_PAST + _SHARED_FUT + 1  # the window's width (101 steps)
_DEFAULT_META = MetaActionConfig()


class SampleBatch:
    """The behaviour facts of ``source`` at ``times_ns`` (the log's sample times), computed for
    all of them at once; each method equals the per-sample function of the same name at any
    time (a time not in the batch is answered by that function).

    The lead-vehicle candidates (:attr:`lead_states`) are interpolated the first time a lead
    vehicle is asked for, so a log whose descriptions never ask does not read its agents."""

    def __init__(self, source: LogLike, times_ns: Sequence[int]) -> None:
        self.source = source
        self.times = sorted({int(t) for t in times_ns})
        self._row: dict[int, int] = {}
        self._meta: dict[MetaActionConfig, list[MetaActions]] = {}
        ego = source.ego
        by_phase: dict[int, list[int]] = {}
        for t in self.times:
            by_phase.setdefault(t % DT_NS, []).append(t)
        parts: list[tuple[list[int], dict[str, np.ndarray]]] = []
        for phase, ts in sorted(by_phase.items()):
            if len(ts) < 2:
                continue  # a lone time of its phase: answered per sample (no grid of its own)
            got = phase_grid(ego, phase)
            if got is None:
                continue
            start, full = got
            i0 = (np.asarray(ts, np.int64) - start) // DT_NS - _C
            inside = (i0 >= 0) & (i0 + _W <= len(full.t_ns))
            idx = i0[inside][:, None] + np.arange(_W)[None, :]
            # only complete windows (every step valid): the per-sample functions' edge cases
            # (a truncated horizon, an invalid first step) stay theirs
            ok = full.valid[idx].all(axis=1)
            idx = idx[ok]
            on_grid = [t for t, i in zip(ts, inside.tolist()) if i]
            kept = [t for t, keep in zip(on_grid, ok.tolist()) if keep]
            if not kept:
                continue
            cols = {
                f: getattr(full, f)[idx]
                for f in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "ax_mps2", "ay_mps2", "yaw_rate_radps")
            }
            if full.steering_rad is not None:
                cols["steering_rad"] = full.steering_rad[idx]
            parts.append((kept, cols))
        self.n = sum(len(p[0]) for p in parts)
        if not self.n:
            return
        order = [t for p in parts for t in p[0]]
        self._row = {t: r for r, t in enumerate(order)}
        self._t = np.asarray(order, np.int64)
        a: dict[str, np.ndarray] = {f: np.concatenate([p[1][f] for p in parts]) for f in parts[0][1]}
        self._x, self._y, self._yaw = a["x_m"], a["y_m"], a["yaw_rad"]
        self._vx, self._vy, self._ax, self._yr = a["vx_mps"], a["vy_mps"], a["ax_mps2"], a["yaw_rate_radps"]
        self._ay = a["ay_mps2"]
        self._steer = a.get("steering_rad")
        # each window in its own current ego frame (SE2.apply_inverse / yaw_inverse of the pose
        # at the current step, elementwise)
        px, py, pyaw = self._x[:, _C], self._y[:, _C], self._yaw[:, _C]
        c, s = np.cos(pyaw)[:, None], np.sin(pyaw)[:, None]
        dx, dy = self._x - px[:, None], self._y - py[:, None]
        self._lx = c * dx + s * dy
        self._ly = -s * dx + c * dy
        self._lyaw = np.asarray(wrap_angle(self._yaw - pyaw[:, None]))
        self._pose = (px, py, pyaw)

    def row(self, t_ns: int) -> int | None:
        """The batch row of a time, None when it is answered per sample."""
        return self._row.get(int(t_ns))

    def pose(self, t_ns: int) -> tuple[float, float, float] | None:
        """The ego pose (x m, y m, yaw rad; world frame) at ``t_ns``: the pose of
        :func:`window_view`'s windows there; None for a time not in the batch."""
        r = self.row(t_ns)
        if r is None:
            return None
        return float(self._pose[0][r]), float(self._pose[1][r]), float(self._pose[2][r])

    # ---- waypoints and motion ------------------------------------------------------------------
    def future_waypoints(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """:func:`future_waypoints` with its defaults (16 points, 0.5 s apart)."""
        r = self.row(t_ns)
        if r is None:
            return future_waypoints(self.source, t_ns)
        return self._future[r].copy(), np.ones(16, bool)

    @cached_property
    def _future(self) -> np.ndarray:
        """(rows, 16, 2) future waypoints (m, each row's ego frame)."""
        cols = _C + 5 * np.arange(1, 17)
        return np.stack([self._lx[:, cols], self._ly[:, cols]], -1)

    def history_waypoints(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """:func:`history_waypoints` with its defaults (2 points, 1 s apart, oldest first)."""
        r = self.row(t_ns)
        if r is None:
            return history_waypoints(self.source, t_ns)
        return self._history[r].copy(), np.ones(2, bool)

    @cached_property
    def _history(self) -> np.ndarray:
        """(rows, 2, 2) history waypoints (m, each row's ego frame; oldest first)."""
        cols = np.array([0, 10])
        return np.stack([self._lx[:, cols], self._ly[:, cols]], -1)

    @cached_property
    def _speed(self) -> np.ndarray:
        """|v| (m/s) at every step of every window (``EgoStates.speed_mps``)."""
        return np.hypot(self._vx, self._vy)

    def motion(self, t_ns: int) -> tuple[float, float, float] | None:
        """(speed m/s, longitudinal acceleration m/s^2, yaw rate rad/s) at ``t_ns`` as
        :func:`ego_state_now` reports them; None for a time not in the batch."""
        r = self.row(t_ns)
        if r is None:
            return None
        return float(self._speed[r, _C]), float(self._ax[r, _C]), float(self._yr[r, _C])

    # ---- meta-actions --------------------------------------------------------------------------
    def meta_actions(self, t_ns: int, cfg: MetaActionConfig | None = None) -> MetaActions:
        """:func:`meta_actions` (the batch's windows are complete, so no horizon is truncated)."""
        cfg = cfg or _DEFAULT_META
        r = self.row(t_ns)
        if r is None:
            return meta_actions(self.source, t_ns, cfg)
        got = self._meta.get(cfg)
        if got is None:
            got = self._meta[cfg] = self._meta_all(cfg)
        return got[r]

    def _meta_all(self, cfg: MetaActionConfig) -> list[MetaActions]:
        def steps(h: float) -> int:
            return int(round(h * RATE_HZ))

        last = steps(max(cfg.speed_horizon_s, cfg.direction_horizon_s, cfg.lane_change_horizon_s))
        v = self._speed[:, _C : _C + last + 1]
        # each horizon's steps are within the longest's (round is monotone): no min needed
        v_now, v_end = v[:, 0], v[:, steps(cfg.speed_horizon_s)]
        kd = steps(cfg.direction_horizon_s)
        dpsi = heading_change(self._yaw[:, _C : _C + kd + 1])
        if kd > 0:
            lx, ly = self._lx[:, _C : _C + kd + 1], self._ly[:, _C : _C + kd + 1]
            path_len = np.hypot(np.diff(lx, axis=1), np.diff(ly, axis=1)).sum(axis=1)
        else:
            path_len = np.zeros(self.n)
        kl = steps(cfg.lane_change_horizon_s)
        ks = np.arange(0, kl + 1, LANE_STEP)
        if ks[-1] != kl:
            ks = np.append(ks, kl)
        cols = _C + ks
        src = self.source
        on_lane = [False] * self.n
        centres: tuple[np.ndarray, np.ndarray] | None = None
        if not src.map.is_empty:
            index = map_index(src.map)
            px, py, pyaw = self._pose
            cx, cy = ego_centers_xy(src.meta, px, py, pyaw)
            on_lane = [
                index.current_lane(x, y, w) is not None
                for x, y, w in zip(cx.tolist(), cy.tolist(), pyaw.tolist())
            ]
            if any(on_lane):
                centres = ego_centers_xy(src.meta, self._x[:, cols], self._y[:, cols], self._yaw[:, cols])
        # without a map, current_lane finds no lane: the lateral rule, as per sample
        yaws = self._yaw[:, cols]
        valid = np.ones(len(cols), bool)
        y_end, dyaw_end = self._ly[:, _C + kl].tolist(), self._lyaw[:, _C + kl].tolist()
        stopped = v < cfg.stop_speed_mps
        first = np.where(stopped.any(axis=1), stopped.argmax(axis=1), v.shape[1])
        going = (v > cfg.go_speed_mps) & (np.arange(v.shape[1])[None, :] >= first[:, None])
        stop_and_go = going.any(axis=1).tolist()
        out = []
        for r, (vn, ve, dp, pl) in enumerate(
            zip(v_now.tolist(), v_end.tolist(), dpsi.tolist(), path_len.tolist())
        ):
            speed, direction = speed_class(vn, ve, cfg), direction_class(pl, dp, cfg)
            cen = None if centres is None or not on_lane[r] else (centres[0][r], centres[1][r])
            lc, lc_src = _lane_change_of(src, on_lane[r], cen, yaws[r], valid, y_end[r], dyaw_end[r], cfg)
            out.append(MetaActions(speed, direction, lc, bool(stop_and_go[r]), dp, vn, ve, lc_src))
        return out

    # ---- controls ------------------------------------------------------------------------------
    def control_signals(self, t_ns: int) -> ControlSignals:
        """:func:`control_signals` with its defaults."""
        r = self.row(t_ns)
        if r is None:
            return control_signals(self.source, t_ns)
        return self._controls[r]

    @cached_property
    def _controls(self) -> list[ControlSignals]:
        src, ego = self.source, self.source.ego
        h = half_window_steps(HALF_WINDOW_S)
        a, b = _C - h, _C + h  # the +-0.2 s span (the (1 s, 8 s) window is complete)
        dt = (b - a) / RATE_HZ
        yaw_rate = heading_change(self._yaw[:, a : b + 1]) / dt
        seg = np.hypot(np.diff(self._x[:, a : b + 1], axis=1), np.diff(self._y[:, a : b + 1], axis=1))
        speed_d = seg.sum(axis=1) / dt
        moving = ~(speed_d < MIN_SPEED_MPS)  # derived_steering's test (a NaN speed counts as moving)
        with np.errstate(divide="ignore", invalid="ignore"):
            steer_d = np.where(
                moving, np.arctan(src.meta.ego_wheelbase_m * yaw_rate / np.where(moving, speed_d, 1.0)), 0.0
            )
        measured_steer = ego.steering_rad is not None and self._steer is not None
        steering = (self._steer[:, _C] if measured_steer else steer_d).tolist()  # type: ignore[index]
        speed = self._speed[:, _C].tolist()
        if np.any(ego.ax_mps2 != 0):
            accel, accel_src = self._ax[:, _C].tolist(), MEASURED
        else:
            if np.any(ego.vx_mps != 0):
                v1, v0 = self._speed[:, b], self._speed[:, a]
            else:
                # the speed of each step from the step before it (v[k] = seg[k - 1])
                def step(k: int) -> np.ndarray:
                    dx, dy = self._x[:, k] - self._x[:, k - 1], self._y[:, k] - self._y[:, k - 1]
                    return np.hypot(dx, dy) * RATE_HZ

                v1, v0 = step(b), step(a)
                speed = speed_d.tolist()
            accel, accel_src = ((v1 - v0) / ((b - a) / RATE_HZ)).tolist(), DERIVED
        near: list[int] | None = None
        if (ego.throttle is not None and ego.brake is not None) or ego.turn_indicator is not None:
            # the native step nearest each time (the earlier of two as near, as argmin)
            near = nearest_native_indices(ego.t_ns, self._t).tolist()
        indicator_cfg = indicator_config()
        out = []
        for r in range(self.n):
            throttle = brake = None
            pedal_src = None
            if ego.throttle is not None and ego.brake is not None:
                assert near is not None
                throttle, brake, pedal_src = float(ego.throttle[near[r]]), float(ego.brake[near[r]]), MEASURED
            if ego.turn_indicator is not None:
                assert near is not None
                ind, ind_src = TurnIndicator(int(ego.turn_indicator[near[r]])), MEASURED
            else:
                ind, ind_src = indicator_of(self.meta_actions(int(self._t[r]), indicator_cfg)), DERIVED
            out.append(
                ControlSignals(
                    steering_rad=float(steering[r]),
                    steering_source=MEASURED if measured_steer else DERIVED,
                    accel_mps2=float(accel[r]),
                    accel_source=accel_src,
                    throttle=throttle,
                    brake=brake,
                    pedal_source=pedal_src,
                    speed_mps=float(speed[r]),
                    turn_indicator=ind,
                    turn_indicator_source=ind_src,
                    yaw_rate_radps=float(yaw_rate[r]),
                )
            )
        return out

    # ---- the instruction from the logged future ---------------------------------------------------
    def gt_instructions(self, t_ns: int) -> Instructions:
        """:func:`gt_instructions` with its defaults (the 8 s future)."""
        r = self.row(t_ns)
        if r is None:
            return gt_instructions(self.source, t_ns)
        return self._gt[r]

    @cached_property
    def _gt(self) -> list[Instructions]:
        a = _C + 1  # the future steps: the window's columns after the current one
        zero = np.zeros((self.n, 1))
        lx, ly = self._lx[:, a:], self._ly[:, a:]
        # the first step measured from the origin (the ego), as _segments prepends it
        ds = np.hypot(
            np.diff(np.concatenate([zero, lx], 1), axis=1), np.diff(np.concatenate([zero, ly], 1), axis=1)
        )
        length = ds.sum(axis=1).tolist()
        h = self._lyaw[:, a:]
        code = step_codes(h, ds)
        out = []
        for r, n in enumerate(length):
            segs = [InstructionSegment("stop", 0.0)] if n < MIN_PATH_M else _runs(code[r], ds[r], True)
            out.append(Instructions("gt", tuple(segs), format_instructions(segs), n))
        return out

    # ---- the map queries at the current pose -----------------------------------------------------
    def route_instructions(self, t_ns: int) -> Instructions:
        """:func:`route_instructions` with its defaults (``AHEAD_M`` of route path)."""
        pose = self.pose(t_ns)
        if pose is None:
            return route_instructions(self.source, t_ns)
        return _route_instructions_of(_route_poses_at(self.source, SE2(*pose), AHEAD_M, ROUTE_SPACING_M), {})

    def ego_state_now(self, t_ns: int, *, lane: bool = True, crosswalk: bool = True) -> EgoStateNow:
        """:func:`ego_state_now` with its ``AHEAD_M`` horizon (the lead vehicle from :attr:`lead_states`)."""
        r = self.row(t_ns)
        if r is None:
            return ego_state_now(
                self.source, t_ns, lane=lane, crosswalk=crosswalk, lead_states=self.lead_states
            )
        pose = self.pose(t_ns)
        assert pose is not None
        motion = (
            float(self._speed[r, _C]),
            float(self._ax[r, _C]),
            float(self._ay[r, _C]),
            float(self._yr[r, _C]),
        )
        return _ego_state_at(
            self.source, t_ns, SE2(*pose), motion, AHEAD_M, lane, crosswalk, self.lead_states
        )

    # ---- lead vehicle ----------------------------------------------------------------------------
    @cached_property
    def lead_states(self) -> LeadStates:
        """The lead-vehicle candidates at every time of the batch (interpolated on first use)."""
        return LeadStates(self.source.agents, self.times)


__all__ = ["SampleBatch"]
