"""Map queries over a :class:`drivecore.schema.VectorMap`, built once per map.

:func:`map_index` returns a cached :class:`MapIndex` (shapely STRtrees over lane centrelines,
lane polygons and crosswalks) answering what the feature builder, the behaviour descriptions and
the scenario-tag detectors ask: lanes near a point, the current lane of a pose, adjacent lanes,
next connectors, the path ahead along the route and the distance along it to the next
intersection / stop line / crosswalk, lane counts and traffic-light states.

All coordinates are world-frame metres; headings are radians CCW from +x. Left is positive.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from itertools import accumulate

import numpy as np
import shapely
from shapely import STRtree

from drivecore.geometry import arc_length, clip01, project_to_polyline, resample_polyline, wrap_angle
from drivecore.schema import (
    AreaKind,
    Lane,
    LaneKind,
    Route,
    TrafficLightState,
    TrafficLightStates,
    VectorMap,
)

DEFAULT_LANE_WIDTH_M = 3.5
# AsyncDriver / nuPlan "current lane" search radii: 0.01 m, x10 up to 1 m, then +0.1 m up to 3 m.
_CURRENT_LANE_MEMO = 20_000  # poses remembered per map (about 4 MB at most)
_CURRENT_LANE_RADII = (0.01, 0.1, 1.0, *[round(1.0 + 0.1 * k, 2) for k in range(1, 21)])


@dataclass(frozen=True)
class LaneDense:
    """A lane resampled at <= ``spacing`` metres: centre, left and right polylines with the same
    number of points (boundaries matched by arc-length fraction), and the centre's arc length."""

    center: np.ndarray
    left: np.ndarray
    right: np.ndarray
    s: np.ndarray
    stack: np.ndarray  # (3, N, 2): center, left, right


@dataclass(frozen=True)
class PathAhead:
    """A path (world polyline at ~1 m spacing, starting at the pose's projection) through
    ``lane_ids``; ``lane_s`` holds each lane's (start, end) arc length along the path."""

    xy: np.ndarray
    s: np.ndarray
    lane_ids: list[str]
    lane_s: list[tuple[float, float]]

    @property
    def length_m(self) -> float:
        return float(self.s[-1]) if len(self.s) else 0.0


@dataclass(frozen=True)
class LanePosition:
    """Where a pose is in its lane: ids, index from the left (0 = left-most), lane count of the
    group, signed lateral offset from the centreline (left positive) and heading error."""

    lane_id: str
    kind: LaneKind
    lane_group_id: str
    index_in_group: int
    lane_count: int
    lateral_offset_m: float
    heading_error_rad: float
    s_m: float
    width_m: float


def _linestrings(coords: list[np.ndarray]) -> list[shapely.Geometry]:
    """``[shapely.LineString(c) for c in coords]`` in one bulk call."""
    if not coords:
        return []
    if any(len(c) == 0 for c in coords):  # an empty one has no index in the bulk call
        return [shapely.LineString(c) for c in coords]
    flat = np.concatenate([np.asarray(c, np.float64).reshape(-1, 2) for c in coords])
    idx = np.repeat(np.arange(len(coords)), [len(c) for c in coords])
    return list(shapely.linestrings(flat, indices=idx))


def _polygons(rings: list[np.ndarray]) -> list[shapely.Geometry]:
    """``[shapely.Polygon(r) for r in rings]`` (rings closed where open) in one bulk call."""
    if not rings:
        return []
    if any(len(r) == 0 for r in rings):
        return [shapely.Polygon(r) for r in rings]
    flat = np.concatenate([np.asarray(r, np.float64).reshape(-1, 2) for r in rings])
    idx = np.repeat(np.arange(len(rings)), [len(r) for r in rings])
    return list(shapely.polygons(shapely.linearrings(flat, indices=idx)))


def _stop_geometries(polys: list[np.ndarray]) -> list[shapely.Geometry]:
    """``[Polygon(p) if len(p) >= 3 else LineString(p) for p in polys]``, the polygons made in
    one bulk call (the same coordinates, so the same geometries)."""
    out: list[shapely.Geometry | None] = [None] * len(polys)
    ring = [k for k, p in enumerate(polys) if len(p) >= 3]
    for k, g in zip(ring, _polygons([polys[k] for k in ring])):
        out[k] = g
    for k, p in enumerate(polys):
        if out[k] is None:
            out[k] = shapely.LineString(p)
    return out  # type: ignore[return-value]


def _offset(center: np.ndarray, dist: float) -> np.ndarray:
    d = np.gradient(center, axis=0) if len(center) > 1 else np.array([[1.0, 0.0]])
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return center + dist * n


class MapIndex:
    """Spatial index and topology of one map. Build with :func:`map_index` (cached per map)."""

    def __init__(self, vmap: VectorMap, default_lane_width_m: float = DEFAULT_LANE_WIDTH_M) -> None:
        self.map = vmap
        self.default_width = float(default_lane_width_m)
        self.lanes: list[Lane] = list(vmap.lanes)
        self.ids: list[str] = [ln.id for ln in self.lanes]
        self.index_of: dict[str, int] = {lid: i for i, lid in enumerate(self.ids)}
        # geometries are created in bulk (one shapely call per kind, not one per object: the
        # same coordinates, so the same geometries and trees)
        self._lines = _linestrings([ln.centerline for ln in self.lanes])
        self._line_tree = STRtree(self._lines)
        self._polys = self._lane_polygons()
        self._poly_tree = STRtree(self._polys)
        self._cw_polys = _polygons([c.polygon for c in vmap.crosswalks if len(c.polygon) >= 3])
        self._cw_ids = [c.id for c in vmap.crosswalks if len(c.polygon) >= 3]
        self._cw_tree = STRtree(self._cw_polys)
        self._stop_polys = _stop_geometries([s.polygon for s in vmap.stop_lines])
        self._inter_polys = _polygons(
            [a.polygon for a in vmap.areas if a.kind == AreaKind.INTERSECTION and len(a.polygon) >= 3]
        )
        self._pudo_polys = _polygons(
            [a.polygon for a in vmap.areas if a.kind == AreaKind.PICKUP_DROPOFF and len(a.polygon) >= 3]
        )
        self._stop_tree = STRtree(self._stop_polys)
        self._lines_arr = np.array(self._lines, dtype=object)
        self._polys_arr = np.array(self._polys, dtype=object)
        self._cw_arr = np.array(self._cw_polys, dtype=object)
        self._inter_tree = STRtree(self._inter_polys)
        self._inter_arr = np.array(self._inter_polys, dtype=object)
        self._stop_arr = np.array(self._stop_polys, dtype=object)
        self._groups: dict[str, list[Lane]] = {}
        for ln in self.lanes:
            if ln.lane_group_id:
                self._groups.setdefault(ln.lane_group_id, []).append(ln)
        self._dense: dict[int, LaneDense] = {}
        # per resampled lane, of its segments: the starts' x and y, the vectors' x and y, the
        # squared lengths and the lengths
        self._segs: dict[int, tuple[np.ndarray, ...]] = {}
        # the same columns of each lane's own centreline (the current lane's heading error)
        self._centre_segs: dict[int, tuple[np.ndarray, ...]] = {}
        self._widths: dict[int, float] = {}
        # current_lane answers per exact pose: samples of a log query the same 10 Hz poses
        # again and again (lane changes over each 8 s future, lane position, route path)
        self._current: dict[tuple[float, float, float, float], str | None] = {}
        self._positions: dict[tuple[float, float, float], LanePosition | None] = {}  # frozen values
        self._successor: dict[tuple[int, tuple[str, ...]], str] = {}
        # the route lanes of the last route asked for (path_ahead asks once per query)
        self._route_lanes: tuple[tuple[tuple[str, ...], tuple[str, ...]], frozenset[str]] | None = None

    def _sharing(self, vmap: VectorMap) -> MapIndex:
        """An index of ``vmap`` (a map with this index's content) that shares this index's
        geometry and its geometry caches, with empty per-pose memos of its own."""
        twin = object.__new__(type(self))
        twin.__dict__.update(self.__dict__)
        twin.map = vmap
        twin._current = {}
        twin._positions = {}
        twin._route_lanes = None
        return twin

    # ---------------------------------------------------------------- geometry per lane

    def _lane_polygons(self) -> list[shapely.Geometry]:
        """Every lane's polygon: the ring of its left and (reversed) right boundary, made valid
        (``buffer(0)``) where it is not; where that is empty, or the lane has no boundaries, its
        centreline buffered by half the default width. The rings are made in one bulk call."""
        with_bounds = [
            k
            for k, ln in enumerate(self.lanes)
            if ln.left_boundary is not None and ln.right_boundary is not None
        ]
        rings = [
            np.concatenate([self.lanes[k].left_boundary, self.lanes[k].right_boundary[::-1]])  # type: ignore[index]
            for k in with_bounds
        ]
        polys: list[shapely.Geometry | None] = [None] * len(self.lanes)
        made = _polygons(rings)
        if made:
            ok = shapely.is_valid(np.array(made, dtype=object))
            for k, poly, valid in zip(with_bounds, made, ok.tolist()):
                if not valid:
                    poly = poly.buffer(0)
                if not poly.is_empty and poly.area > 0:
                    polys[k] = poly
        for k in range(len(self.lanes)):
            if polys[k] is None:
                polys[k] = self._lines[k].buffer(self.default_width / 2.0, cap_style="flat")
        return polys  # type: ignore[return-value]

    def lane(self, lane_id: str) -> Lane:
        return self.lanes[self.index_of[lane_id]]

    def dense(self, i: int, spacing_m: float = 1.0) -> LaneDense:
        """Lane ``i`` resampled at <= 1 m (cached); boundaries offset by half the default width
        where the map has none."""
        got = self._dense.get(i)
        if got is not None:
            return got
        ln = self.lanes[i]
        length = float(arc_length(ln.centerline)[-1])
        n = max(2, int(np.ceil(length / spacing_m)) + 1)
        c = resample_polyline(ln.centerline, n)
        half = self.width(i) / 2.0
        left = resample_polyline(ln.left_boundary, n) if ln.left_boundary is not None else _offset(c, half)
        right = (
            resample_polyline(ln.right_boundary, n) if ln.right_boundary is not None else _offset(c, -half)
        )
        got = LaneDense(c, left, right, arc_length(c), np.stack([c, left, right]))
        self._dense[i] = got
        return got

    def _dense_s_of(self, i: int, x: float, y: float) -> float:
        """``project_to_polyline(dense(i).center, (x, y), dense(i).s)[0]``: the arc length (m) of
        the point's projection on lane ``i``'s resampled centre, with the centre's segments,
        their squared lengths and lengths computed once per lane (the same arrays that call
        computes each time, so the same number)."""
        got = self._segs.get(i)
        if got is None:
            cols = _segment_columns(self.dense(i).center)
            got = self._segs[i] = (*cols, np.sqrt(cols[-1]))
        ax, ay, bx, by, l2, seg_len = got
        u = clip01(((x - ax) * bx + (y - ay) * by) / l2)
        k = int(np.argmin(np.hypot(x - (ax + u * bx), y - (ay + u * by))))
        return float(self.dense(i).s[k] + u[k] * seg_len[k])

    def width(self, i: int) -> float:
        """Lane width (m) at the middle of the lane, from its boundaries or the default."""
        w = self._widths.get(i)
        if w is None:
            ln = self.lanes[i]
            w = self.default_width
            if ln.left_boundary is not None and ln.right_boundary is not None:
                mid = ln.centerline[len(ln.centerline) // 2]
                d = float(
                    shapely.distance(shapely.LineString(ln.left_boundary), shapely.Point(mid))
                    + shapely.distance(shapely.LineString(ln.right_boundary), shapely.Point(mid))
                )
                if 1.0 < d < 10.0:
                    w = d
            self._widths[i] = w
        return w

    # ---------------------------------------------------------------- proximity

    def lanes_within(self, x: float, y: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices of lanes and connectors whose centreline comes within ``radius_m`` of (x, y),
        sorted by that distance (ties by id), and the distances."""
        p = shapely.Point(x, y)
        idx = self._line_tree.query(p, predicate="dwithin", distance=radius_m)
        if len(idx) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        d = shapely.distance(self._lines_arr[idx], p)
        order = sorted(range(len(idx)), key=lambda k: (float(d[k]), self.ids[int(idx[k])]))
        return np.asarray(idx, np.int64)[order], np.asarray(d, np.float64)[order]

    def crosswalks_within(self, x: float, y: float, radius_m: float) -> tuple[list[int], np.ndarray]:
        """Indices (into ``map.crosswalks`` with >= 3 points) within ``radius_m``, nearest first."""
        p = shapely.Point(x, y)
        idx = self._cw_tree.query(p, predicate="dwithin", distance=radius_m)
        if len(idx) == 0:
            return [], np.zeros(0)
        d = shapely.distance(self._cw_arr[idx], p)
        order = sorted(range(len(idx)), key=lambda k: (float(d[k]), self._cw_ids[int(idx[k])]))
        return [int(idx[k]) for k in order], np.asarray(d, np.float64)[order]

    def crosswalk_polygon(self, k: int) -> shapely.Polygon:
        return self._cw_polys[k]

    def crosswalk_id(self, k: int) -> str:
        return self._cw_ids[k]

    # ---------------------------------------------------------------- current lane

    def current_lane(self, x: float, y: float, yaw: float, max_radius_m: float = 3.0) -> str | None:
        """The lane or connector a pose is on (AsyncDriver's rule): lane polygons within a growing
        radius (0.01 m, x10 to 1 m, then +0.1 m up to ``max_radius_m``); among the first
        non-empty candidate set, the smallest heading error wins (ties: nearest, then id)."""
        key = (float(x), float(y), float(yaw), float(max_radius_m))
        if key in self._current:
            return self._current[key]
        got = self._current_lane(x, y, yaw, max_radius_m)
        if len(self._current) < _CURRENT_LANE_MEMO:
            self._current[key] = got
        return got

    def remember_current_lanes(
        self, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, max_radius_m: float = 3.0
    ) -> None:
        """Answer :meth:`current_lane` for many poses in one tree query and remember the answers
        (each the very one a single query gives: the same candidates and distances, chosen by
        the same rule), so that later single queries of these poses are lookups. Callers that
        know the poses they will ask about (a log's sample grid) use it; it changes no result."""
        if len(self.ids) != len(set(self.ids)):
            return  # duplicate ids would make the tie-break depend on the candidates' order
        todo = list(
            dict.fromkeys(
                k
                for k in zip(
                    np.asarray(xs, np.float64).tolist(),
                    np.asarray(ys, np.float64).tolist(),
                    np.asarray(yaws, np.float64).tolist(),
                    [float(max_radius_m)] * len(xs),
                )
                if k not in self._current
            )
        )[: max(0, _CURRENT_LANE_MEMO - len(self._current))]
        if not todo:
            return
        pts = shapely.points(np.array([k[:2] for k in todo], np.float64))
        q_in, q_tree = self._poly_tree.query(pts, predicate="dwithin", distance=max_radius_m)
        d = shapely.distance(self._polys_arr[q_tree], pts[q_in])
        order = np.argsort(q_in, kind="stable")
        q_in, q_tree, d = q_in[order], q_tree[order], d[order]
        bounds = np.searchsorted(q_in, np.arange(len(todo) + 1))
        for n, (x, y, yaw, r) in enumerate(todo):
            a, b = int(bounds[n]), int(bounds[n + 1])
            self._current[(x, y, yaw, r)] = (
                self._pick_lane(q_tree[a:b], d[a:b], x, y, yaw, r) if b > a else None
            )

    def _current_lane(self, x: float, y: float, yaw: float, max_radius_m: float) -> str | None:
        p = shapely.Point(x, y)
        idx = self._poly_tree.query(p, predicate="dwithin", distance=max_radius_m)
        if len(idx) == 0:
            return None
        d = shapely.distance(self._polys_arr[idx], p)
        return self._pick_lane(idx, d, x, y, yaw, max_radius_m)

    def _pick_lane(
        self, idx: np.ndarray, d: np.ndarray, x: float, y: float, yaw: float, max_radius_m: float
    ) -> str | None:
        """The current lane among the lane polygons ``idx`` within ``max_radius_m`` of (x, y),
        at distances ``d`` (AsyncDriver's growing radius, then the heading error)."""
        # the first radius with a candidate is the first one reaching the nearest polygon (fmin
        # skips NaN distances, which are never within any radius; all NaN: no candidate)
        nearest = float(np.fmin.reduce(d))
        for r in _CURRENT_LANE_RADII:
            if r > max_radius_m + 1e-9:
                break
            if not nearest <= r:
                continue
            cand = idx[d <= r].tolist()  # in the tree's order, as before
            if len(cand) == 1:
                return self.ids[cand[0]]
            best = min(cand, key=lambda i: (*self._heading_error_dist(i, x, y, yaw), self.ids[i]))
            return self.ids[best]
        return None

    def _heading_error_dist(self, i: int, x: float, y: float, yaw: float) -> tuple[float, float]:
        """The heading error (rad) of ``yaw`` to the nearest segment of lane ``i``'s centreline
        and the distance (m) of (x, y) to that segment."""
        got = self._centre_segs.get(i)
        if got is None:
            got = self._centre_segs[i] = _segment_columns(self.lanes[i].centerline)
        ax, ay, bx, by, l2 = got
        u = clip01(((x - ax) * bx + (y - ay) * by) / l2)
        d = np.hypot(ax + u * bx - x, ay + u * by - y)
        seg = int(np.argmin(d))
        h = np.arctan2(by[seg], bx[seg])
        return abs(float(wrap_angle(h - yaw))), float(d[seg])

    def _heading_error(self, i: int, x: float, y: float, yaw: float) -> float:
        return self._heading_error_dist(i, x, y, yaw)[0]

    def lane_position(self, x: float, y: float, yaw: float) -> LanePosition | None:
        """Current lane plus index, count, lateral offset (left positive), heading error
        (remembered per exact pose, like :meth:`current_lane`: a sample's description and its
        ego state ask for the same pose)."""
        key = (float(x), float(y), float(yaw))
        if key in self._positions:
            return self._positions[key]
        got = self._lane_position(x, y, yaw)
        if len(self._positions) < _CURRENT_LANE_MEMO:
            self._positions[key] = got
        return got

    def _lane_position(self, x: float, y: float, yaw: float) -> LanePosition | None:
        lid = self.current_lane(x, y, yaw)
        if lid is None:
            return None
        i = self.index_of[lid]
        ln = self.lanes[i]
        s, lat, _, _ = project_to_polyline(ln.centerline, np.array([x, y]))
        return LanePosition(
            lane_id=lid,
            kind=ln.kind,
            lane_group_id=ln.lane_group_id,
            index_in_group=self.index_in_group(lid),
            lane_count=self.lane_count(lid),
            lateral_offset_m=lat,
            heading_error_rad=self._heading_error(i, x, y, yaw),
            s_m=s,
            width_m=self.width(i),
        )

    # ---------------------------------------------------------------- topology

    def adjacent_lanes(self, lane_id: str) -> tuple[str | None, str | None]:
        """(left, right) same-direction neighbours: the lane's neighbour fields, else the lanes of
        the same lane group with index -1 (left) / +1 (right). Connectors without neighbour
        fields have none (as in nuPlan)."""
        ln = self.lane(lane_id)
        left, right = ln.left_neighbor, ln.right_neighbor
        left = left if left and left in self.index_of else None
        right = right if right and right in self.index_of else None
        if ln.kind == LaneKind.LANE and ln.lane_group_id and (left is None or right is None):
            for other in self._groups.get(ln.lane_group_id, []):
                if other.id == ln.id or other.kind != LaneKind.LANE:
                    continue
                if left is None and other.index_in_group == ln.index_in_group - 1:
                    left = other.id
                if right is None and other.index_in_group == ln.index_in_group + 1:
                    right = other.id
        return left, right

    def next_connectors(self, lane_id: str) -> list[str]:
        """Successor connectors of a lane (a connector returns itself, as AsyncDriver's
        traffic-light label does)."""
        ln = self.lane(lane_id)
        if ln.kind == LaneKind.CONNECTOR:
            return [ln.id]
        return [s for s in ln.successors if s in self.index_of and self.lane(s).kind == LaneKind.CONNECTOR]

    def _group_lanes(self, lane_id: str) -> list[Lane]:
        ln = self.lane(lane_id)
        if ln.lane_group_id:
            return [o for o in self._groups.get(ln.lane_group_id, []) if o.kind == ln.kind]
        # no group: walk the neighbour chain
        out = [ln]
        seen = {ln.id}
        for attr in ("left_neighbor", "right_neighbor"):
            cur = ln
            while True:
                nxt = getattr(cur, attr)
                if not nxt or nxt in seen or nxt not in self.index_of:
                    break
                seen.add(nxt)
                cur = self.lane(nxt)
                out.append(cur)
        return out

    def lane_count(self, lane_id: str) -> int:
        """Number of same-direction lanes side by side (lanes of the group, or neighbour chain)."""
        return max(1, len(self._group_lanes(lane_id)))

    def index_in_group(self, lane_id: str) -> int:
        """0 for the left-most lane; from ``index_in_group`` when grouped, else by counting left
        neighbours."""
        ln = self.lane(lane_id)
        if ln.lane_group_id:
            idxs = sorted(o.index_in_group for o in self._group_lanes(lane_id))
            return idxs.index(ln.index_in_group) if ln.index_in_group in idxs else ln.index_in_group
        k, cur, seen = 0, ln, {ln.id}
        while cur.left_neighbor and cur.left_neighbor in self.index_of and cur.left_neighbor not in seen:
            seen.add(cur.left_neighbor)
            cur = self.lane(cur.left_neighbor)
            k += 1
        return k

    def lane_count_at(self, x: float, y: float, yaw: float) -> int:
        """Lane count at a pose (0 when off the map)."""
        lid = self.current_lane(x, y, yaw)
        return 0 if lid is None else self.lane_count(lid)

    def route_lane_ids(self, route: Route) -> set[str]:
        """Lanes on the route: its lane ids plus every lane of its roadblocks (lane groups)."""
        # keyed by the route's content (a Route is mutable): the ids are few, the lanes many
        key = (tuple(route.lane_ids), tuple(route.roadblock_ids))
        got = self._route_lanes
        if got is not None and got[0] == key:
            return set(got[1])
        out = {lid for lid in route.lane_ids if lid in self.index_of}
        blocks = set(route.roadblock_ids)
        if blocks:
            out.update(ln.id for ln in self.lanes if ln.lane_group_id in blocks)
        self._route_lanes = (key, frozenset(out))
        return out

    def traffic_light_state(self, lane_id: str, lights: TrafficLightStates, t_ns: int) -> TrafficLightState:
        """The observed light state of a lane at ``t_ns`` (UNKNOWN when not observed)."""
        return lights.at(t_ns).get(lane_id, TrafficLightState.UNKNOWN)

    def in_pickup_dropoff(self, x: float, y: float) -> bool:
        return any(p.contains(shapely.Point(x, y)) for p in self._pudo_polys)

    # ---------------------------------------------------------------- path ahead

    def path_ahead(
        self,
        x: float,
        y: float,
        yaw: float,
        route: Route | None = None,
        max_length_m: float = 120.0,
        start_lane: str | None = None,
    ) -> PathAhead | None:
        """Centrelines from the pose's projection on its lane onward (~1 m spacing), following
        successors on the route (if any), else the successor that turns least."""
        lid = start_lane or self.current_lane(x, y, yaw)
        if lid is None:
            return None
        on_route = self.route_lane_ids(route) if route is not None else set()
        chunks: list[np.ndarray] = []
        ids: list[str] = []
        seen: set[str] = set()
        i = self.index_of[lid]
        d = self.dense(i)
        s0 = self._dense_s_of(i, x, y)
        p0 = np.array([np.interp(s0, d.s, d.center[:, 0]), np.interp(s0, d.s, d.center[:, 1])])
        chunks.append(np.concatenate([p0[None], d.center[d.s > s0 + 1e-6]]))
        ids.append(self.ids[i])
        total = float(d.s[-1] - s0)
        while total < max_length_m:
            seen.add(self.ids[i])
            succ = [s for s in self.lanes[i].successors if s in self.index_of and s not in seen]
            if not succ:
                break
            i = self.index_of[self._pick_successor(i, succ, on_route)]
            d = self.dense(i)
            chunks.append(d.center[1:])
            ids.append(self.ids[i])
            total += float(d.s[-1])
        xy = np.concatenate(chunks)
        s = arc_length(xy)
        bounds = list(accumulate(len(c) for c in chunks))  # the chunks' ends (as a cumsum)
        spans: list[tuple[float, float]] = []
        for k in range(len(chunks)):
            a = 0.0 if k == 0 else float(s[bounds[k - 1] - 1])
            b = float(s[bounds[k] - 1]) if len(chunks[k]) else a
            spans.append((a, b))
        if s[-1] > max_length_m:
            n = int(np.searchsorted(s, max_length_m, side="right"))
            end = np.array([np.interp(max_length_m, s, xy[:, 0]), np.interp(max_length_m, s, xy[:, 1])])
            xy = np.concatenate([xy[:n], end[None]])
            # = arc_length(xy): the cumulative sum is sequential, so its first n values are the
            # ones already at hand and the last adds the one new step
            step = xy[n] - xy[n - 1]
            s = np.concatenate([s[:n], [s[n - 1] + np.hypot(step[0], step[1])]])
            keep = [k for k, (a, _) in enumerate(spans) if a < max_length_m or k == 0]
            spans = [(spans[k][0], min(spans[k][1], max_length_m)) for k in keep]
            ids = [ids[k] for k in keep]
        return PathAhead(xy, s, ids, spans)

    def _pick_successor(self, i: int, succ: list[str], on_route: set[str]) -> str:
        routed = [s for s in succ if s in on_route]
        pool = routed or succ
        key = (i, tuple(pool))  # the choice depends on the lanes' geometry only: remembered
        got = self._successor.get(key)
        if got is None:
            got = self._least_turn(i, pool)
            self._successor[key] = got
        return got

    def _least_turn(self, i: int, pool: list[str]) -> str:
        c = self.lanes[i].centerline
        h0 = float(np.arctan2(c[-1, 1] - c[-2, 1], c[-1, 0] - c[-2, 0]))

        def turn(sid: str) -> float:
            sc = self.lane(sid).centerline
            return abs(float(wrap_angle(np.arctan2(sc[-1, 1] - sc[-2, 1], sc[-1, 0] - sc[-2, 0]) - h0)))

        return min(pool, key=lambda sid: (turn(sid), sid))

    def distances_along(self, path: PathAhead, crosswalk: bool = True) -> dict[str, float | None]:
        """Distance (m) along ``path`` to the first intersection, stop line and crosswalk (None
        when there is none on the path; 0 when the path starts inside one). ``crosswalk=False``
        skips the crosswalk query (its entry is then None) for callers that do not read it."""
        out: dict[str, float | None] = {"intersection": None, "stop_line": None, "crosswalk": None}
        if len(path.xy) == 0:
            return out
        for lid, (a, _) in zip(path.lane_ids, path.lane_s):
            if self.lane(lid).is_intersection:
                out["intersection"] = a
                break
        line = shapely.LineString(path.xy) if len(path.xy) > 1 else shapely.Point(path.xy[0])

        def first_inside(polys: np.ndarray) -> float | None:
            # entry = the smallest arc length of the path's intersection with any polygon; the
            # polygons' intersections and their points' positions in one call each (elementwise
            # the calls a polygon at a time made), the minimum folded polygon by polygon as then
            if not len(polys):
                return None
            inters = shapely.intersection(line, polys)
            inters = inters[~shapely.is_empty(inters)]
            if not len(inters):
                return None
            coords, owner = shapely.get_coordinates(inters, return_index=True)
            pos = shapely.line_locate_point(line, shapely.points(coords))
            starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
            best: float | None = None
            for v in np.minimum.reduceat(pos, starts).tolist():
                best = v if best is None else min(best, v)
            return best

        v = first_inside(self._inter_arr[self._inter_tree.query(line, predicate="intersects")])
        if v is not None and (out["intersection"] is None or v < out["intersection"]):
            out["intersection"] = v
        out["stop_line"] = first_inside(self._stop_arr[self._stop_tree.query(line, predicate="intersects")])
        if crosswalk:
            out["crosswalk"] = first_inside(self._cw_arr[self._cw_tree.query(line, predicate="intersects")])
        return out


def _segment_columns(c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The segments of polyline ``c`` (N, 2) as contiguous columns: start x, start y, vector x,
    vector y, and the squared length (at least 1e-12), as ``project_to_polyline`` computes them.
    A point's projection on them is arithmetic on 1-D arrays; its two-term sum may differ from
    the (N, 2) form's row sum in the sign of a zero only, which no result depends on (a distance
    through hypot; s + u * len with s >= 0)."""
    a, ab = c[:-1], c[1:] - c[:-1]
    l2 = np.maximum((ab**2).sum(-1), 1e-12)
    return (*(np.ascontiguousarray(v) for v in (a[:, 0], a[:, 1], ab[:, 0], ab[:, 1])), l2)


_CACHE: weakref.WeakKeyDictionary[VectorMap, MapIndex] = weakref.WeakKeyDictionary()
# content key -> the index first built for a map with that content (the last few kept)
_BY_CONTENT: dict[str, MapIndex] = {}
_MAX_BY_CONTENT = 4


def map_index(vmap: VectorMap, content_key: str | None = None) -> MapIndex:
    """The :class:`MapIndex` of a map, built on first use and cached for the map's lifetime.

    ``content_key`` names the map's content when the caller knows it (e.g. the digests of the
    store files the map was read from, :meth:`drivecore.store.LogReader.map_content_key`): a
    map with the key of one
    indexed before shares that index's geometry (trees, polygons, resampled lanes, widths and
    successor choices, all functions of the content) and gets memos of its own (current lanes,
    lane positions, route lanes), so the logs of one town build its index once per process.
    Every answer is the one a fresh index gives."""
    got = _CACHE.get(vmap)
    if got is None:
        twin = None if content_key is None else _BY_CONTENT.get(content_key)
        got = MapIndex(vmap) if twin is None else twin._sharing(vmap)
        if content_key is not None and twin is None:
            if len(_BY_CONTENT) >= _MAX_BY_CONTENT:
                _BY_CONTENT.pop(next(iter(_BY_CONTENT)))
            _BY_CONTENT[content_key] = got
        _CACHE[vmap] = got
    return got


def clear_map_indexes() -> None:
    """Forget every map index built in this process (:func:`map_index`'s caches): the next map
    of each content builds its index again (a benchmark's cold start; answers never change)."""
    _CACHE.clear()
    _BY_CONTENT.clear()


# lane-change side codes, shared with the auxiliary label (0 none, 1 left, 2 right)
NO_LANE_CHANGE, LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT = 0, 1, 2


def _reachable(index: MapIndex, a: str, b: str, hops: int = 2) -> bool:
    """Whether ``b`` follows ``a`` (or ``a`` follows ``b``) within ``hops`` successor steps."""
    for src, dst in ((a, b), (b, a)):
        frontier = {src}
        for _ in range(hops):
            nxt: set[str] = set()
            for lid in frontier:
                if lid in index.index_of:
                    nxt.update(index.lane(lid).successors)
            if dst in nxt:
                return True
            frontier = nxt
    return False


def lane_change_side(index: MapIndex, a: str, b: str, x: float, y: float) -> int:
    """Classify the move from lane ``a`` to lane ``b`` at ego point (x, y): a lane change to the
    left / right, or none (same lane, or a successor / predecessor within two hops)."""
    if a == b:
        return NO_LANE_CHANGE
    left, right = index.adjacent_lanes(a)
    if b == left:
        return LANE_CHANGE_LEFT
    if b == right:
        return LANE_CHANGE_RIGHT
    if _reachable(index, a, b):
        return NO_LANE_CHANGE
    la, lb = index.lane(a), index.lane(b)
    if la.lane_group_id and la.lane_group_id == lb.lane_group_id and la.kind == lb.kind:
        return LANE_CHANGE_LEFT if lb.index_in_group < la.index_in_group else LANE_CHANGE_RIGHT
    # e.g. into the neighbour of a successor: decide by which side of lane a the ego has left on
    _, lat, _, _ = project_to_polyline(la.centerline, np.array([x, y]))
    if abs(lat) >= 0.3 * index.width(index.index_of[a]):
        return LANE_CHANGE_LEFT if lat > 0 else LANE_CHANGE_RIGHT
    return NO_LANE_CHANGE


def detect_lane_changes(
    index: MapIndex,
    xs: np.ndarray,
    ys: np.ndarray,
    yaws: np.ndarray,
    valid: np.ndarray | None = None,
    lanes: list[str | None] | None = None,
) -> list[tuple[int, int, str, str]]:
    """Lane changes along a sequence of ego poses (world frame, box centre): a list of
    ``(step, side, from_lane, to_lane)`` with side LANE_CHANGE_LEFT / LANE_CHANGE_RIGHT.
    ``lanes`` may hold the current lane of every pose when already known."""
    out: list[tuple[int, int, str, str]] = []
    prev: str | None = None
    for k in range(len(xs)):
        if valid is not None and not valid[k]:
            continue
        cur = (
            lanes[k] if lanes is not None else index.current_lane(float(xs[k]), float(ys[k]), float(yaws[k]))
        )
        if cur is None:
            continue
        if prev is not None and cur != prev:
            side = lane_change_side(index, prev, cur, float(xs[k]), float(ys[k]))
            if side != NO_LANE_CHANGE:
                out.append((k, side, prev, cur))
        prev = cur
    return out
