"""The store's column-wise table reads (the map's polylines as slices of one array, numeric
columns through numpy) give the very values of the row-wise ``to_pylist`` reads they replace:
bit for bit, with the same types and writability, on maps with boundaries and without, 2-point
stop lines, nulls and empty tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivecore.parquet_io import column_pylist, polyline_column
from drivecore.schema import (
    Area,
    AreaKind,
    Crosswalk,
    Lane,
    LaneKind,
    Log,
    ScenarioTag,
    StopLine,
    StopLineKind,
    VectorMap,
)
from drivecore.store import LogReader, SceneStore
from tests.drivecore.test_behavior_shared import _bits
from tests.drivecore.test_features_logs import lane_change_log, straight_log, turn_log


def _unflat(vals: list[float] | None) -> np.ndarray | None:
    return None if vals is None else np.asarray(vals, np.float64).reshape(-1, 2)


def _unflat_req(vals: list[float] | None) -> np.ndarray:
    return np.zeros((0, 2)) if vals is None else np.asarray(vals, np.float64).reshape(-1, 2)


def _map_plain(folder: Path) -> VectorMap:
    """The map read row by row (``to_pylist``), as the reader did before."""

    def rows(name: str) -> list[dict[str, Any]]:
        return pq.read_table(folder / name).to_pylist()  # type: ignore[no-any-return]

    lanes = [
        Lane(
            id=r["id"],
            centerline=_unflat_req(r["centerline"]),
            left_boundary=_unflat(r["left_boundary"]),
            right_boundary=_unflat(r["right_boundary"]),
            kind=r["kind"],
            speed_limit_mps=r["speed_limit_mps"],
            lane_group_id=r["lane_group_id"],
            index_in_group=r["index_in_group"],
            successors=list(r["successors"]),
            predecessors=list(r["predecessors"]),
            left_neighbor=r["left_neighbor"],
            right_neighbor=r["right_neighbor"],
            is_intersection=r["is_intersection"],
            traffic_light_controlled=r["traffic_light_controlled"],
            stop_line_ids=list(r["stop_line_ids"]),
        )
        for r in rows("lanes.parquet")
    ]
    cws = [Crosswalk(r["id"], _unflat_req(r["polygon"])) for r in rows("crosswalks.parquet")]
    sls = [
        StopLine(r["id"], _unflat_req(r["polygon"]), r["kind"], list(r["lane_ids"]))
        for r in rows("stop_lines.parquet")
    ]
    areas = [Area(r["id"], _unflat_req(r["polygon"]), r["kind"]) for r in rows("areas.parquet")]
    drivable = [_unflat(r["polygon"]) for r in rows("drivable.parquet")]
    return VectorMap(lanes, cws, sls, areas, [p for p in drivable if p is not None])


def _odd_map_log() -> Log:
    """A map with a lane without boundaries, one with, a 2-point stop line, a drivable area,
    a pickup area and a lane without a speed limit (a null)."""
    log = straight_log(n_steps=60, log_id="odd")
    xs = np.linspace(0.0, 50.0, 11)
    c = np.stack([xs, np.zeros_like(xs)], -1)
    lanes = [
        Lane("a", c, c + [0, 1.7], c - [0, 1.8], LaneKind.LANE, None, "G", 0, successors=["b"]),
        Lane("b", c + [50, 0], kind=LaneKind.CONNECTOR, speed_limit_mps=8.0, predecessors=["a"]),
    ]
    sls = [
        StopLine("s2", np.array([[10.0, -2.0], [10.0, 2.0]]), StopLineKind.STOP_SIGN, ["a"]),
        StopLine("s4", np.array([[20, -2], [21, -2], [21, 2], [20, 2]], float), StopLineKind.YIELD, []),
    ]
    areas = [
        Area("i", np.array([[40, -5], [60, -5], [60, 5], [40, 5]], float), AreaKind.INTERSECTION),
        Area("p", np.array([[0, 3], [5, 3], [5, 6]], float), AreaKind.PICKUP_DROPOFF),
    ]
    drivable = [np.array([[-5, -5], [100, -5], [100, 5], [-5, 5]], float)]
    log.map = VectorMap(lanes, [], sls, areas, drivable)
    log.tags = [
        ScenarioTag(int(log.ego.t_ns[3]), "stationary", None),
        ScenarioTag(int(log.ego.t_ns[9]), "x", "a1"),
    ]
    return log


def _store(tmp_path: Path) -> list[LogReader]:
    nomap = straight_log(n_steps=40, log_id="nomap")
    nomap.map = VectorMap()
    agents = [{"x0": 25.0, "y0": 0.0, "vx": 9.0, "id": "lead"}]
    logs = [
        turn_log("left", n_steps=80),
        lane_change_log("right", n_steps=80),
        straight_log(n_steps=50, agents=agents, log_id="agents"),
        _odd_map_log(),
        nomap,
    ]
    s = SceneStore(tmp_path / "store")
    for lg in logs:
        s.write(lg)
    return list(s)


def _typed(v: Any) -> Any:
    """``_bits`` plus the writability of arrays and the type of every scalar."""
    if isinstance(v, np.ndarray):
        return (_bits(v), v.flags.writeable, v.flags.c_contiguous)
    if isinstance(v, list | tuple):
        return (type(v).__name__, tuple(_typed(x) for x in v))
    if hasattr(v, "__dataclass_fields__"):
        return (type(v).__name__, tuple(_typed(getattr(v, f)) for f in v.__dataclass_fields__))
    return (type(v).__name__, _bits(v))


def test_map_tags_and_image_index_equal_the_row_wise_reads(tmp_path: Path) -> None:
    readers = _store(tmp_path)
    assert len(readers) == 5
    for r in readers:
        plain = _map_plain(r.folder)
        assert _typed(r.map) == _typed(plain)
        assert _typed(r.map.lanes) == _typed(plain.lanes) and len(plain.lanes) == len(r.map.lanes)
        tags = [
            ScenarioTag(x["t_ns"], x["type"], x["agent_id"])
            for x in pq.read_table(r.folder / "tags.parquet").to_pylist()
        ]
        assert _typed(r.tags) == _typed(tags)
        t = pq.read_table(r.folder / "images.parquet")
        names = ("camera", "t_ns", "offset", "length", "digest", "format", "width", "height")
        cols = [t.column(c).to_pylist() for c in names]
        rows = {(c, int(x)): (o, n, s, f, w, h) for c, x, o, n, s, f, w, h in zip(*cols)}
        assert r.image_rows == rows
        assert [tuple(map(type, k + v)) for k, v in r.image_rows.items()] == [
            tuple(map(type, k + v)) for k, v in rows.items()
        ]
    odd = next(r for r in readers if r.log_id == "odd")
    assert odd.map.lanes[1].left_boundary is None and odd.map.lanes[0].speed_limit_mps is None
    assert len(odd.map.stop_lines[0].polygon) == 2 and odd.map.drivable_area
    # each lane's arrays are its own: writing one leaves the other lanes as read
    lanes = odd.map.lanes
    before = _bits(lanes[1].centerline)
    lanes[0].centerline[:] = -1.0
    assert _bits(lanes[1].centerline) == before
    assert next(r for r in readers if r.log_id == "nomap").map.is_empty


def _chunked(arrays: list[pa.Array], name: str = "c") -> pa.Table:
    return pa.Table.from_batches([pa.record_batch([a], names=[name]) for a in arrays])


def test_polyline_column_equals_the_row_lists() -> None:
    typ = pa.list_(pa.float64())
    cases = [
        _chunked([pa.array([[0.0, 1.0, 2.0, 3.0], None, [], [-0.0, float("nan")]], typ)]),
        _chunked([pa.array([[1.0, 2.0]], typ), pa.array([None, [5.0, 6.0, 7.0, 8.0]], typ)]),
        _chunked([pa.array([[1.5, 2.5]], typ).slice(0, 1), pa.array([[3.0, 4.0], [5.0, 6.0]], typ).slice(1)]),
        _chunked([pa.array([[1.0, 2.0], [3.0, 4.0, 5.0, 6.0], None, [7.0, 8.0]], typ).slice(1, 3)]),
        pa.table({"c": pa.array([], typ)}),
        pa.table({"c": pa.array([[1.0, 2.0]], pa.list_(pa.float32()))}),
    ]
    for t in cases:
        got = polyline_column(t, "c")
        ref = [_unflat(v) for v in t.column("c").to_pylist()]
        assert len(got) == len(ref)
        for g, r in zip(got, ref):
            assert (g is None) == (r is None)
            if g is not None:
                assert _bits(g) == _bits(r) and g.flags.writeable
    with pytest.raises(ValueError):
        polyline_column(pa.table({"c": pa.array([[1.0, 2.0, 3.0]], typ)}), "c")  # odd: not (N, 2)


def test_column_pylist_equals_to_pylist() -> None:
    cols = {
        "i8": pa.array([1, -2, 3], pa.int8()),
        "u64": pa.array([2**64 - 1, 0, 5], pa.uint64()),
        "i64": pa.array([2**63 - 1, -(2**63), 0]),
        "f64": pa.array([0.1, -0.0, float("nan")]),
        "f32": pa.array([0.1, 1e-40, 3.5], pa.float32()),
        "bool": pa.array([True, False, True]),
        "str": pa.array(["a", "b", None]),
        "nulls": pa.array([1, None, 2]),
        "lists": pa.array([["x"], [], None]),
    }
    t = pa.table(cols)
    for name in cols:
        ref, got = t.column(name).to_pylist(), column_pylist(t, name)
        assert repr(got) == repr(ref) and [type(x) for x in got] == [type(x) for x in ref], name
    t = _chunked([pa.array([1, 2], pa.int32()), pa.array([3], pa.int32())])
    assert column_pylist(t, "c") == [1, 2, 3]
    assert column_pylist(pa.table({"c": pa.array([], pa.int64())}), "c") == []
