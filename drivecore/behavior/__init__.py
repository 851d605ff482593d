"""Behaviour descriptions of the ego at a sample time (pure functions over a log + t_ns).

Used by DriveVQA (answers), ReasoningVQA (verification) and CAI-Gate (complexity reasons); they
live in drivecore because the products may not import each other. :class:`SampleBatch` answers
the same questions for all of a log's sample times at once (the same values).
"""

from drivecore.behavior.batch import SampleBatch
from drivecore.behavior.common import EgoWindow, ego_window, project_points, window_view
from drivecore.behavior.controls import ControlSignals, control_signals, derived_steering
from drivecore.behavior.instructions import (
    Instructions,
    InstructionSegment,
    format_instructions,
    gt_instructions,
    instruction_segments,
    parse_instructions,
    route_instructions,
    route_poses,
)
from drivecore.behavior.meta_actions import (
    DIRECTIONS,
    LANE_CHANGES,
    SPEED_ACTIONS,
    MetaActionConfig,
    MetaActions,
    meta_actions,
    prefetch_lanes,
)
from drivecore.behavior.state import (
    EgoStateNow,
    LeadStates,
    LeadVehicle,
    ego_path,
    ego_state_now,
    lead_candidates,
    lead_vehicle,
)
from drivecore.behavior.waypoints import (
    format_waypoints,
    future_waypoints,
    history_waypoints,
    parse_waypoints,
)

__all__ = [
    "DIRECTIONS",
    "LANE_CHANGES",
    "SPEED_ACTIONS",
    "ControlSignals",
    "EgoStateNow",
    "EgoWindow",
    "InstructionSegment",
    "Instructions",
    "LeadStates",
    "LeadVehicle",
    "MetaActionConfig",
    "MetaActions",
    "SampleBatch",
    "control_signals",
    "derived_steering",
    "ego_path",
    "ego_window",
    "ego_state_now",
    "format_instructions",
    "format_waypoints",
    "future_waypoints",
    "gt_instructions",
    "history_waypoints",
    "instruction_segments",
    "lead_candidates",
    "lead_vehicle",
    "meta_actions",
    "parse_instructions",
    "parse_waypoints",
    "prefetch_lanes",
    "project_points",
    "route_instructions",
    "route_poses",
    "window_view",
]
