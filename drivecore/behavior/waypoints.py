"""Past and future ego waypoints in the current ego frame, and their fixed text format.

The text format is ``[PT, (+12.31, -0.42), (+24.50, -0.80)]``: x forward, y left, metres, always
signed, two decimals. :func:`parse_waypoints` reads it back (to 0.005 m).
"""

from __future__ import annotations

import re

import numpy as np

from drivecore.behavior.common import RATE_HZ, window_view
from drivecore.samples import LogLike

_BLOCK = re.compile(r"\[\s*PT\s*((?:,\s*\([^()]*\)\s*)*)\]")
_PAIR = re.compile(r"\(\s*([+-]?\d+(?:\.\d+)?)\s*,\s*([+-]?\d+(?:\.\d+)?)\s*\)")


def future_waypoints(
    source: LogLike, t_ns: int, step_s: float = 0.5, horizon_s: float = 8.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions at t + step, ..., t + horizon in the ego frame at t: ((N, 2), valid (N,)).
    16 points for the defaults; invalid points (past the log's end) are zero."""
    return _waypoints(source, t_ns, step_s, horizon_s, future=True)


def history_waypoints(
    source: LogLike, t_ns: int, step_s: float = 1.0, horizon_s: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions at t - horizon, ..., t - step (oldest first) in the ego frame at t."""
    return _waypoints(source, t_ns, step_s, horizon_s, future=False)


def _waypoints(
    source: LogLike, t_ns: int, step_s: float, horizon_s: float, future: bool
) -> tuple[np.ndarray, np.ndarray]:
    if not step_s > 0 or horizon_s < step_s:
        raise ValueError("waypoints need step_s > 0 and horizon_s >= step_s")
    step = int(round(step_s * RATE_HZ))
    n = int(round(horizon_s / step_s))
    if future:
        w = window_view(source, t_ns, 0.0, horizon_s)
        ks = w.cur + step * np.arange(1, n + 1)
    else:
        w = window_view(source, t_ns, horizon_s, 0.0)
        ks = w.cur - step * np.arange(n, 0, -1)
    valid = w.states.valid[ks]
    return w.local_xy[ks] * valid[:, None], valid


def _signed(v: float) -> str:
    r = round(float(v), 2) + 0.0  # +0.0 turns -0.0 into 0.0 so zero prints as +0.00
    return f"{r:+.2f}"


def format_waypoints(points: np.ndarray) -> str:
    """``[PT, (+x, +y), ...]`` with signed two-decimal metres; ``[PT]`` when empty."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if not len(pts):
        return "[PT]"
    # Python floats (``tolist``): formatting numpy scalars one by one costs several times more.
    # ``_signed`` of each value without its ``round``: ``round(v, 2)`` and the ``.2f`` format
    # both round the exact binary value to two decimals (half to even), so they give the same
    # digits; what the ``+ 0.0`` did (a value that rounds to zero prints as +0.00, never
    # -0.00) is one replace over the whole text: "-0.00" only ever stands for such a value
    # (two decimals: a comma or a parenthesis follows it)
    text = "[PT, " + ", ".join([f"({x:+.2f}, {y:+.2f})" for x, y in pts.tolist()]) + "]"
    return text.replace("-0.00", "+0.00")


def parse_waypoints(text: str) -> np.ndarray:
    """The (N, 2) points of the first ``[PT, ...]`` block in ``text``. Raises ``ValueError``
    when there is none."""
    m = _BLOCK.search(text)
    if m is None:
        raise ValueError(f"no [PT, ...] waypoint list in {text[:80]!r}")
    pairs = _PAIR.findall(m.group(1))
    return np.array([[float(x), float(y)] for x, y in pairs], np.float64).reshape(-1, 2)
