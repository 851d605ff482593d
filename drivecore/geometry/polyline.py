"""Polyline helpers: arc length, resampling, headings, projection."""

from __future__ import annotations

import numpy as np


def arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length (N,) in metres of an (N, 2) polyline, starting at 0."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) == 0:
        return np.zeros(0)
    seg = np.hypot(*np.diff(xy[:, :2], axis=0).T) if len(xy) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(xy: np.ndarray, n: int) -> np.ndarray:
    """Resample an (N, 2) polyline to ``n`` points evenly spaced in arc length."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    if n <= 0:
        raise ValueError("n must be positive")
    if len(xy) == 1:
        return np.repeat(xy, n, axis=0)
    s = arc_length(xy)
    if s[-1] <= 0:
        return np.repeat(xy[:1], n, axis=0)
    keep = np.concatenate([[True], np.diff(s) > 0])
    s, xy = s[keep], xy[keep]
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=-1)


def headings(xy: np.ndarray) -> np.ndarray:
    """Heading of each point from the difference to the next point; the last value repeats
    (GameFormer's convention)."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy[:, :2], axis=0)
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
