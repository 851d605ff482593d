"""The description of one sample: every fact a DriveVQA answer may state, from the log only.

All numbers come from :mod:`drivecore.behavior` (the functions ReasoningVQA's verification and
the CAI-Gate also use), so a DriveVQA answer and a ReasoningVQA check never disagree about what
the ego did.

A description is lazy: a field is computed the first time a template reads it (and kept), so a
sample that asks three of the eight tasks does not pay for the other five (the lane, lead
vehicle and route queries are the expensive ones). What a field contains does not depend on
what was asked before it, nor on whether the log's :class:`~drivecore.behavior.SampleBatch`
(the facts of all its sample times computed together) was passed: the batch gives the values
of the per-sample functions.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from functools import cached_property
from typing import Any

import numpy as np

from drivecore.behavior import (
    control_signals,
    ego_state_now,
    format_waypoints,
    future_waypoints,
    gt_instructions,
    history_waypoints,
    meta_actions,
    route_instructions,
    window_view,
)
from drivecore.behavior.batch import SampleBatch
from drivecore.behavior.common import centre_of
from drivecore.mapquery import map_index
from drivecore.samples import LogLike
from drivecore.schema import TurnIndicator

_INDICATOR = {
    TurnIndicator.NONE: "off",
    TurnIndicator.LEFT: "left",
    TurnIndicator.RIGHT: "right",
    TurnIndicator.HAZARD: "hazard",
}
TEXT_FIELDS = (
    "ego_state",
    "history",
    "future",
    "instruction",
    "controls",
    "meta_speed",
    "meta_direction",
    "meta_lane_change",
    "speed",
    "lane_position",
    "ahead",
)
STRUCTURED_PARTS = (
    "future_waypoints",
    "history_waypoints",
    "meta_actions",
    "controls",
    "instruction",
    "ego_state",
)


def _controls_text(c: Any) -> str:
    parts = [
        f"steering angle {c.steering_rad:+.3f} rad ({c.steering_source})",
        f"acceleration {c.accel_mps2:+.2f} m/s^2 ({c.accel_source})",
    ]
    if c.throttle is not None and c.brake is not None:
        parts.append(f"throttle {c.throttle:.2f}, brake {c.brake:.2f} ({c.pedal_source})")
    parts.append(f"speed {c.speed_mps:.2f} m/s")
    parts.append(f"turn indicator {_INDICATOR.get(c.turn_indicator, 'off')} ({c.turn_indicator_source})")
    return ", ".join(parts)


def _fmt_dist(v: float | None) -> str:
    return "none within 120 m" if v is None else f"{v:.1f} m"


class _Lazy(Mapping[str, Any]):
    """A read-only mapping whose values are computed on first access by ``getter(key)``."""

    def __init__(self, keys: tuple[str, ...], getter: Any, present: Any) -> None:
        self._keys, self._get, self._present = keys, getter, present
        self._vals: dict[str, Any] = {}

    def __getitem__(self, key: str) -> Any:
        if key not in self._vals:
            if key not in self._keys or not self._present(key):
                raise KeyError(key)
            self._vals[key] = self._get(key)
        return self._vals[key]

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self._keys and bool(self._present(key))

    def __iter__(self) -> Iterator[str]:
        return (k for k in self._keys if self._present(k))

    def __len__(self) -> int:
        return sum(1 for _ in self)


class Description:
    """Text fields (``text``: template placeholders) and their structured forms (``structured``)
    of the ego at ``t_ns``; ``instruction_source`` picks which instruction the QA text uses
    (``gt`` from the logged future for training samples, ``route`` from the route path); both
    are always in the structured instruction."""

    def __init__(
        self, source: LogLike, t_ns: int, instruction_source: str = "gt", batch: SampleBatch | None = None
    ) -> None:
        if instruction_source not in ("gt", "route"):
            raise ValueError("instruction_source must be 'gt' or 'route'")
        self.source, self.t_ns, self.instruction_source = source, int(t_ns), instruction_source
        self.has_map = not source.map.is_empty
        # the log's batch answers as the per-sample functions do (for every time: one it does
        # not hold it hands to them), a time it holds without their per-sample numpy calls
        self.batch = batch if batch is not None and batch.row(t_ns) is not None else None
        if self.batch is not None:
            self.fut, self.fut_valid = self.batch.future_waypoints(t_ns)
            self.hist, self.hist_valid = self.batch.history_waypoints(t_ns)
        else:
            # the sample's 2 s / 8 s ego window first: every window read below is then a slice of it
            window_view(source, t_ns, 2.0, 8.0)
            self.fut, self.fut_valid = future_waypoints(source, t_ns)
            self.hist, self.hist_valid = history_waypoints(source, t_ns)
        self.future_complete = bool(self.fut_valid.all())
        self.history_complete = bool(self.hist_valid.all())
        # fields whose window runs past the log's ends (only with padding): templates needing
        # them are skipped, so no answer is stated from a truncated window
        self.incomplete: set[str] = set()
        if not self.history_complete:
            self.incomplete.add("history")
        if not self.future_complete:
            # meta-actions, the gt instruction and a derived turn indicator read the future
            self.incomplete.update(("future", "meta_speed", "meta_direction", "meta_lane_change"))
            if self.instruction_source_used == "gt":
                self.incomplete.add("instruction")
            if self.ctrl.turn_indicator_source != "measured":
                self.incomplete.add("controls")
        m = self.meta
        self.meta_key = f"{m.speed}|{m.direction}" if self.future_complete else "unknown|unknown"
        self.text: Mapping[str, str] = _Lazy(TEXT_FIELDS, self._text, self._has_text)
        self.structured: Mapping[str, Any] = _Lazy(STRUCTURED_PARTS, self._structured, lambda k: True)

    # ---- the behaviour facts, each computed once ------------------------------------------
    @cached_property
    def meta(self) -> Any:
        if self.batch is not None:
            return self.batch.meta_actions(self.t_ns)
        return meta_actions(self.source, self.t_ns)

    @cached_property
    def ctrl(self) -> Any:
        if self.batch is not None:
            return self.batch.control_signals(self.t_ns)
        return control_signals(self.source, self.t_ns)

    @cached_property
    def state(self) -> Any:
        # the ego state's fields the texts and the structured form read: its lane position and
        # crosswalk distance are left out (the ``lane`` property is the lane position query)
        if self.batch is not None:
            return self.batch.ego_state_now(self.t_ns, lane=False, crosswalk=False)
        return ego_state_now(self.source, self.t_ns, lane=False, crosswalk=False)

    @cached_property
    def motion(self) -> tuple[float, float, float]:
        """(speed m/s, longitudinal acceleration m/s^2, yaw rate rad/s) now: the same values as
        ``ego_state_now`` reports, without its map and agent queries."""
        got = None if self.batch is None else self.batch.motion(self.t_ns)
        if got is not None:
            return got
        w = self._now
        st, c = w.states, w.cur
        return float(np.hypot(st.vx_mps[c], st.vy_mps[c])), float(st.ax_mps2[c]), float(st.yaw_rate_radps[c])

    @cached_property
    def _now(self) -> Any:
        """The one-step ego window at ``t_ns`` (what ``ego_state_now`` reads), shared by
        :attr:`motion` and :attr:`lane` (a read-only view: the same values)."""
        return window_view(self.source, self.t_ns, 0.0, 0.0)

    @property
    def speed_mps(self) -> float:
        """The ego speed now (m/s, 4 decimals): the structured ego state's ``speed_mps``, from
        :attr:`motion` (the same computation as ``ego_state_now``'s), so a speed answer does not
        pay for the lane, path and lead-vehicle queries of the full ego state."""
        return round(float(self.motion[0]), 4)

    @cached_property
    def _lane_id(self) -> str | None:
        """The current lane's id (what :attr:`lane` is None without), without the rest of the
        lane position: whether a sample has a lane position is asked for every sample."""
        if not self.has_map:
            return None
        x, y, yaw = self._pose
        cx, cy = centre_of(self.source, x, y, yaw)
        return map_index(self.source.map).current_lane(cx, cy, yaw)

    @cached_property
    def _pose(self) -> tuple[float, float, float]:
        """The ego pose (x m, y m, yaw rad; world frame) now: the current step of the window."""
        got = None if self.batch is None else self.batch.pose(self.t_ns)
        if got is not None:
            return got
        p = self._now.pose
        return p.x, p.y, p.yaw

    @cached_property
    def lane(self) -> Any:
        """The ego's lane position (``ego_state_now``'s query alone); None off the map."""
        if not self.has_map:
            return None
        x, y, yaw = self._pose
        cx, cy = centre_of(self.source, x, y, yaw)
        return map_index(self.source.map).lane_position(cx, cy, yaw)

    @cached_property
    def ins_gt(self) -> Any:
        if self.batch is not None:
            return self.batch.gt_instructions(self.t_ns)
        return gt_instructions(self.source, self.t_ns)

    @cached_property
    def ins_route(self) -> Any:
        if not self.has_map:
            return None
        if self.batch is not None:
            return self.batch.route_instructions(self.t_ns)
        return route_instructions(self.source, self.t_ns)

    @property
    def ins(self) -> Any:
        if self.instruction_source == "gt" or not self.has_map:
            return self.ins_gt
        return self.ins_route

    # ---- text fields -------------------------------------------------------------------------
    def _has_text(self, key: str) -> bool:
        if key == "future":
            return self.future_complete
        if key == "lane_position":
            return self._lane_id is not None  # lane_position is None exactly when current_lane is
        if key == "ahead":
            return self.has_map
        return True

    def available(self, key: str) -> bool:
        """Whether a template may use field ``key`` (present and computed from a full window)."""
        return key in TEXT_FIELDS and self._has_text(key) and key not in self.incomplete

    def _text(self, key: str) -> str:
        if key == "ego_state":
            v, a, yr = self.motion
            return f"speed {v:.2f} m/s, acceleration {a:+.2f} m/s^2, yaw rate {yr:+.3f} rad/s"
        if key == "speed":
            return f"{self.motion[0]:.2f}"
        if key == "history":
            text = format_waypoints(self.hist[self.hist_valid])
            if not self.history_complete:
                text += f" (only {int(self.hist_valid.sum())} of {len(self.hist_valid)} past steps recorded)"
            return text
        if key == "future":
            return format_waypoints(self.fut)
        if key == "instruction":
            return str(self.ins.text)
        if key == "controls":
            return _controls_text(self.ctrl)
        if key in ("meta_speed", "meta_direction", "meta_lane_change"):
            return str(getattr(self.meta, key[5:]))
        if key == "lane_position":
            lp = self.lane
            return (
                f"lane {lp.index_in_group + 1} of {lp.lane_count} from the left (lane id {lp.lane_id}), "
                f"{lp.lateral_offset_m:+.2f} m from its centre"
            )
        if key == "ahead":
            st = self.state
            lead = (
                "none within 120 m"
                if st.lead is None
                else f"{st.lead.type.name.lower()} {st.lead.agent_id} {st.lead.gap_m:.1f} m ahead at "
                f"{st.lead.speed_mps:.1f} m/s"
            )
            return (
                f"intersection {_fmt_dist(st.dist_to_intersection_m)}, stop line "
                f"{_fmt_dist(st.dist_to_stop_line_m)}, lead vehicle {lead}"
            )
        raise KeyError(key)

    # ---- structured forms --------------------------------------------------------------------
    def _structured(self, key: str) -> Any:
        if key == "future_waypoints":
            return np.round(self.fut, 2).tolist() if self.future_complete else None
        if key == "history_waypoints":
            return np.round(self.hist[self.hist_valid], 2).tolist()
        if key == "meta_actions":
            m = self.meta
            return {
                "speed": m.speed,
                "direction": m.direction,
                "lane_change": m.lane_change,
                "stop_and_go": bool(m.stop_and_go),
                "heading_change_rad": round(float(m.heading_change_rad), 4),
            }
        if key == "controls":
            c = self.ctrl
            return {
                "steering_rad": round(float(c.steering_rad), 5),
                "steering_source": c.steering_source,
                "accel_mps2": round(float(c.accel_mps2), 4),
                "accel_source": c.accel_source,
                "throttle": None if c.throttle is None else round(float(c.throttle), 4),
                "brake": None if c.brake is None else round(float(c.brake), 4),
                "speed_mps": round(float(c.speed_mps), 4),
                "yaw_rate_radps": round(float(c.yaw_rate_radps), 5),
                "turn_indicator": _INDICATOR.get(c.turn_indicator, "off"),
                "turn_indicator_source": c.turn_indicator_source,
            }
        if key == "instruction":
            ins = self.ins
            return {
                "source": ins.source,
                "text": ins.text,
                "segments": [[s.command, round(float(s.distance_m), 2)] for s in ins.segments],
                "gt_text": self.ins_gt.text,
                "route_text": None if self.ins_route is None else self.ins_route.text,
            }
        if key == "ego_state":
            st = self.state
            return {
                "speed_mps": round(float(st.speed_mps), 4),
                "accel_mps2": round(float(st.accel_mps2), 4),
                "yaw_rate_radps": round(float(st.yaw_rate_radps), 5),
                "dist_to_intersection_m": st.dist_to_intersection_m,
                "dist_to_stop_line_m": st.dist_to_stop_line_m,
                "lead_gap_m": None if st.lead is None else round(float(st.lead.gap_m), 3),
            }
        raise KeyError(key)

    @property
    def exact_future(self) -> list[list[float]] | None:
        """The future waypoints unrounded (m, ego frame), for checks against the log."""
        return self.fut.tolist() if self.future_complete else None

    @property
    def instruction_source_used(self) -> str:
        """``self.ins.source`` without computing the instructions: ``gt_instructions`` always
        says ``gt`` and ``route_instructions`` always ``route``."""
        return "gt" if self.instruction_source == "gt" or not self.has_map else "route"


def describe(
    source: LogLike, t_ns: int, instruction_source: str = "gt", batch: SampleBatch | None = None
) -> Description:
    """Describe the ego at ``t_ns`` (lazily; see the module docstring). ``batch``: the log's
    :class:`~drivecore.behavior.batch.SampleBatch` of its sample times, when the caller has one
    (the same description, computed with the log's other sample times)."""
    return Description(source, t_ns, instruction_source, batch)
