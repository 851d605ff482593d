"""Polyline helpers: arc length, resampling, headings, projection."""

from __future__ import annotations

import numpy as np

# The helpers below difference neighbours as ``a[1:] - a[:-1]``: np.diff's very subtraction
# (the same values), without its Python-level wrapper, which costs more than the arithmetic on
# the short paths of a sample's description.


def clip01(u: np.ndarray) -> np.ndarray:
    """``np.clip(u, 0, 1)`` as maximum then minimum with the bounds first, without clip's
    Python-level dispatch (a projection's segment parameter, once per query on hot paths): the
    same values, checked bit for bit, NaN and signed zeros included, with numpy 2 on x86-64;
    another SIMD path could differ in a zero's sign."""
    return np.minimum(1.0, np.maximum(0.0, u))


def segment_lengths(xy: np.ndarray) -> np.ndarray:
    """Length (m) of each of the N - 1 steps of an (N, 2) polyline; (0,) for N < 2."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    d = xy[1:] - xy[:-1]
    return np.hypot(d[:, 0], d[:, 1])


def arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length (N,) in metres of an (N, 2) polyline, starting at 0."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(segment_lengths(xy))])


def resample_polyline(xy: np.ndarray, n: int, s: np.ndarray | None = None) -> np.ndarray:
    """Resample an (N, 2) polyline to ``n`` points evenly spaced in arc length. ``s`` may hold
    ``arc_length(xy)`` when the caller has it already (e.g. a
    :class:`~drivecore.mapquery.PathAhead`'s ``s``): the same points without measuring again."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    if n <= 0:
        raise ValueError("n must be positive")
    if len(xy) == 1:
        return np.repeat(xy, n, axis=0)
    if s is None:
        s = arc_length(xy)
    if s[-1] <= 0:
        return np.repeat(xy[:1], n, axis=0)
    keep = np.concatenate([[True], (s[1:] - s[:-1]) > 0])
    s, xy = s[keep], xy[keep]
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=-1)


def headings(xy: np.ndarray) -> np.ndarray:
    """Heading of each point from the difference to the next point; the last value repeats
    (GameFormer's convention)."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = xy[1:, :2] - xy[:-1, :2]
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def project_to_polyline(
    xy: np.ndarray, point: np.ndarray, s_xy: np.ndarray | None = None
) -> tuple[float, float, float, int]:
    """Project a point onto a polyline.

    Returns ``(s, lateral, distance, segment)``: arc length of the foot point, signed lateral
    offset (left of the direction of travel positive), unsigned distance, and segment index.
    ``s_xy`` may hold ``arc_length(xy)`` when the caller has it already (the same numbers).
    """
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    p = np.asarray(point, dtype=np.float64)[:2]
    a, b = xy[:-1], xy[1:]
    ab = b - a
    L2 = np.maximum((ab**2).sum(-1), 1e-12)
    u = np.clip(((p - a) * ab).sum(-1) / L2, 0.0, 1.0)
    foot = a + u[:, None] * ab
    d = np.hypot(*(p - foot).T)
    i = int(np.argmin(d))
    s = (arc_length(xy) if s_xy is None else s_xy)[i] + u[i] * np.sqrt(L2[i])
    cross = ab[i, 0] * (p[1] - a[i, 1]) - ab[i, 1] * (p[0] - a[i, 0])
    lat = float(np.sign(cross) * d[i]) if d[i] > 0 else 0.0
    return float(s), lat, float(d[i]), i
