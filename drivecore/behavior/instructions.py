"""Navigation instructions in AsyncDriver's style, with the correct left/right convention.

From a path in the current ego frame (poses x, y, relative heading), each point gets a command
by its heading relative to the current ego heading: > ``heading_rad`` (0.5) -> left, <
-``heading_rad`` -> right, else ``straight`` if it moved more than ``stop_step_m`` (0.1 m) since
the previous point, else ``stop``. Consecutive identical commands merge; stop segments are dropped
and the neighbours re-merged (AsyncDriver's ``ins_wo_stop``); a path shorter than ``min_path_m``
(0.5 m) is just "Stop.". Text: ``Go straight for 29.8m. Turn left for 12.3m.``

Two sources, both available and labelled: ``gt`` from the logged 8 s future (training-time,
privileged) and ``route`` from the route lanes' centrelines from the ego's projection onward,
up to ``max_length_m`` (inference-time). "Keep going." when there is no path.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from drivecore.behavior.common import AHEAD_M, centre_of, window_view
from drivecore.geometry import SE2, headings, resample_polyline, segment_lengths
from drivecore.mapquery import map_index
from drivecore.samples import LogLike

COMMANDS = ("straight", "left", "right", "stop")
_CODES = COMMANDS  # a step's command by its code in ``_segments``
_TEXT = {"straight": "Go straight", "left": "Turn left", "right": "Turn right"}
_PARSE = re.compile(r"(Go straight|Turn left|Turn right) for (\d+(?:\.\d+)?)\s*m", re.IGNORECASE)
KEEP_GOING = "Keep going."
STOP = "Stop."
# the defaults of :func:`instruction_segments` (see the module docstring)
HEADING_RAD = 0.5
STOP_STEP_M = 0.1
MIN_PATH_M = 0.5
ROUTE_SPACING_M = 1.0  # the route path's pose spacing (m)


@dataclass(frozen=True)
class InstructionSegment:
    command: str
    distance_m: float


@dataclass(frozen=True)
class Instructions:
    """``source`` is ``gt`` or ``route``; ``segments`` empty means no path ("Keep going.")."""

    source: str
    segments: tuple[InstructionSegment, ...]
    text: str
    path_length_m: float


def instruction_segments(
    poses: np.ndarray,
    heading_rad: float = HEADING_RAD,
    stop_step_m: float = STOP_STEP_M,
    drop_stop: bool = True,
    min_path_m: float = MIN_PATH_M,
) -> list[InstructionSegment]:
    """Segments from (N, 3) poses (x, y, heading relative to the current ego; ego frame). The
    first step is measured from the origin (the ego)."""
    return _segments(poses, heading_rad, stop_step_m, drop_stop, min_path_m)[0]


def _segments(
    poses: np.ndarray, heading_rad: float, stop_step_m: float, drop_stop: bool, min_path_m: float
) -> tuple[list[InstructionSegment], float]:
    """:func:`instruction_segments` and the path length (m) from the origin through the poses."""
    p = np.asarray(poses, np.float64).reshape(-1, 3)
    if not len(p):
        return [], 0.0
    ds = segment_lengths(np.concatenate([[[0.0, 0.0]], p[:, :2]]))
    length = float(ds.sum())
    if drop_stop and length < min_path_m:
        return [InstructionSegment("stop", 0.0)], length
    # each step's command, then the runs of one command; stop steps are dropped first so their
    # neighbours merge
    return _runs(step_codes(p[:, 2], ds, heading_rad, stop_step_m), ds, drop_stop), length


def step_codes(
    h: np.ndarray, ds: np.ndarray, heading_rad: float = HEADING_RAD, stop_step_m: float = STOP_STEP_M
) -> np.ndarray:
    """Each step's command code (an index into ``COMMANDS``) from its relative heading ``h``
    (rad) and its length ``ds`` (m), elementwise (any shape): left above ``heading_rad``, right
    below -``heading_rad``, else straight if it moved more than ``stop_step_m``, else stop."""
    return np.where(h > heading_rad, 1, np.where(h < -heading_rad, 2, np.where(ds > stop_step_m, 0, 3)))


def _runs(code: np.ndarray, ds: np.ndarray, drop_stop: bool) -> list[InstructionSegment]:
    """The segments of per-step command codes ``code`` (indices into ``_CODES``) with step
    lengths ``ds`` (m): stop steps dropped first (``drop_stop``, so their neighbours merge),
    then one segment per run of one command."""
    if drop_stop:
        keep = code != 3
        code, ds = code[keep], ds[keep]
    if not len(code):
        return []
    cuts = [0, *(np.flatnonzero(code[1:] != code[:-1]) + 1).tolist(), len(code)]
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        # a run's distance summed step by step, left to right (accumulate is sequential)
        d = float(np.add.accumulate(ds[a:b])[-1]) if b - a > 1 else float(ds[a])
        out.append(InstructionSegment(_CODES[int(code[a])], round(d, 2)))
    return out


def _from_poses(source_name: str, poses: np.ndarray, kw: dict[str, float]) -> Instructions:
    """The instructions of (N, 3) ego-frame poses; the path length is the segments' own sum of
    steps (the same number :func:`instruction_segments` compares with ``min_path_m``)."""
    opts = {
        "heading_rad": HEADING_RAD,
        "stop_step_m": STOP_STEP_M,
        "drop_stop": True,
        "min_path_m": MIN_PATH_M,
        **kw,
    }
    segs, length = _segments(poses, **opts)  # type: ignore[arg-type]
    return Instructions(source_name, tuple(segs), format_instructions(segs), length)


def format_instructions(segments: list[InstructionSegment] | tuple[InstructionSegment, ...]) -> str:
    """``Go straight for 29.8m. Turn left for 12.3m.``; "Stop." / "Keep going." as described."""
    if not segments:
        return KEEP_GOING
    if len(segments) == 1 and segments[0].command == "stop":
        return STOP
    parts = [f"{_TEXT[s.command]} for {s.distance_m:.1f}m." for s in segments if s.command in _TEXT]
    return " ".join(parts) if parts else STOP


def parse_instructions(text: str) -> list[tuple[str, float]]:
    """(command, distance_m) pairs of an instruction text (``stop`` for "Stop.")."""
    found = [(m.group(1).split()[-1].lower(), float(m.group(2))) for m in _PARSE.finditer(text)]
    if not found and text.strip().lower().startswith("stop"):
        return [("stop", 0.0)]
    return found


def gt_instructions(source: LogLike, t_ns: int, future_s: float = 8.0, **kw: float) -> Instructions:
    """Instructions from the logged future (10 Hz poses up to ``future_s``; privileged)."""
    w = window_view(source, t_ns, 0.0, future_s)
    sl = w.future()
    ok = w.states.valid[sl]
    poses = np.concatenate([w.local_xy[sl], w.local_yaw[sl, None]], -1)[ok]
    return _from_poses("gt", poses, kw)


def route_poses(
    source: LogLike, t_ns: int, max_length_m: float = AHEAD_M, spacing_m: float = ROUTE_SPACING_M
) -> np.ndarray:
    """The route path ahead as (N, 3) ego-frame poses (x, y, relative heading) every
    ``spacing_m``, from the ego centre's projection on its lane; (0, 3) when off the map."""
    return _route_poses_at(source, window_view(source, t_ns, 0.0, 0.0).pose, max_length_m, spacing_m)


def _route_poses_at(source: LogLike, pose: SE2, max_length_m: float, spacing_m: float) -> np.ndarray:
    """:func:`route_poses` from the ego pose (reference point, world frame)."""
    cx, cy = centre_of(source, pose.x, pose.y, pose.yaw)
    index = map_index(source.map)
    lane = index.current_lane(cx, cy, pose.yaw)
    if lane is None:
        return np.zeros((0, 3))
    # the lane is found from the box centre; the path starts at the reference point's projection
    path = index.path_ahead(pose.x, pose.y, pose.yaw, source.route, max_length_m, start_lane=lane)
    if path is None or path.length_m < spacing_m:
        return np.zeros((0, 3))
    n = int(path.length_m // spacing_m) + 1
    # the path's arc length is known (its s): not measured again
    local = pose.apply_inverse(resample_polyline(path.xy, n, path.s))
    return np.concatenate([local, headings(local)[:, None]], -1)[1:]


def route_instructions(
    source: LogLike, t_ns: int, max_length_m: float = AHEAD_M, **kw: float
) -> Instructions:
    """Instructions from the route/reference path (lane centrelines along the route)."""
    return _route_instructions_of(route_poses(source, t_ns, max_length_m), kw)


def _route_instructions_of(poses: np.ndarray, kw: dict[str, float]) -> Instructions:
    """The route instructions of :func:`route_poses`' poses ``poses``."""
    if not len(poses):
        return Instructions("route", (), KEEP_GOING, 0.0)
    return _from_poses("route", poses, kw)
