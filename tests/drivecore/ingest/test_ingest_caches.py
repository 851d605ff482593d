"""Shortcuts of the MCAP ingest that must not change what is read: the process-wide decoder
caches (keyed by schema content), the direct field reads of points, the one-call packing of
agent observations and the fast type / size of a track whose rows agree."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.schema import build_file_descriptor_set

import drivecore.ingest.mcap_source as mcap_source
from drivecore.ingest import IngestOptions, create_source, pb_image
from drivecore.ingest import ros_common as rc
from drivecore.ingest.pb_image import WireFormatError, compressed_image_reader
from drivecore.ingest.profiles import load_profile
from drivecore.recording import write_log
from drivecore.schema import AgentType
from drivecore.store import SceneStore

from .mcap_ros_fixtures import demo_log, jpeg


def _store_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _schema(sid: int, cls: type, encoding: str = "protobuf") -> SimpleNamespace:
    data = build_file_descriptor_set(cls).SerializeToString()
    return SimpleNamespace(id=sid, name=cls.DESCRIPTOR.full_name, encoding=encoding, data=data)


def test_proto_decoders_shared_by_schema_content() -> None:
    a, b = _schema(1, CompressedImage), _schema(7, CompressedImage)  # two files, other ids
    da, db = mcap_source._proto_decoder(a), mcap_source._proto_decoder(b)
    assert da is db is not None
    other = mcap_source._proto_decoder(_schema(1, RawImage))  # same id, other schema
    assert other is not None and other is not da
    msg = CompressedImage(frame_id="cam", data=b"\xff\xd8xy", format="jpeg")
    raw = msg.SerializeToString()
    got = da(memoryview(raw))  # a class of its own pool: compared by content
    assert (got.frame_id, got.data, got.format) == ("cam", b"\xff\xd8xy", "jpeg")
    assert mcap_source._proto_decoder(_schema(1, CompressedImage, encoding="jsonschema")) is None


def test_image_reader_cached_by_schema_bytes() -> None:
    fds = build_file_descriptor_set(CompressedImage).SerializeToString()
    r1 = compressed_image_reader("foxglove.CompressedImage", fds)
    r2 = compressed_image_reader("foxglove.CompressedImage", bytes(bytearray(fds)))
    assert r1 is not None and r1 is r2
    assert compressed_image_reader("foxglove.RawImage", fds) is None


@pytest.mark.parametrize(
    "raw",
    [
        bytes([(1 << 3) | 2, 2]) + b"\x08\x80",  # timestamp: truncated varint inside
        bytes([(1 << 3) | 2, 2]) + b"\x0b\x00",  # timestamp: a group start (not proto3)
    ],
)
def test_malformed_timestamp_raises(raw: bytes) -> None:
    read = compressed_image_reader(
        "foxglove.CompressedImage", build_file_descriptor_set(CompressedImage).SerializeToString()
    )
    assert read is not None
    with pytest.raises(WireFormatError):
        read(memoryview(raw))
    with pytest.raises(Exception):  # noqa: B017 - the runtime refuses them too
        CompressedImage.FromString(raw)


def test_ingest_identical_with_cold_and_warm_caches(tmp_path: Path) -> None:
    log = demo_log(n_steps=30, image_every=1)
    path = write_log(log, jpeg, "mcap", tmp_path / "rec", lanelet2=False)[0]
    mcap_source.clear_decoder_caches()
    assert not mcap_source._PROTO_DECODERS and pb_image._reader_for.cache_info().currsize == 0
    create_source("mcap").ingest(path, SceneStore(tmp_path / "cold"), IngestOptions())
    assert mcap_source._PROTO_DECODERS  # filled by the first ingest
    create_source("mcap").ingest(path, SceneStore(tmp_path / "warm"), IngestOptions())
    cold, warm = _store_files(tmp_path / "cold"), _store_files(tmp_path / "warm")
    assert cold == warm and any(k.endswith("images.bin") for k in cold)


def test_points_direct_reads_match_the_field_fallbacks() -> None:
    objs = [SimpleNamespace(x=1.0, y=2.0, z=3.0), SimpleNamespace(x=-4, y=5.5, z=0)]
    np.testing.assert_array_equal(rc._points(objs), [[1.0, 2.0, 3.0], [-4.0, 5.5, 0.0]])
    # a point without z, and dict points (JSON): the fget path, a missing field reading 0
    mixed = [SimpleNamespace(x=1.0, y=2.0, z=3.0), SimpleNamespace(x=7.0, y=8.0)]
    np.testing.assert_array_equal(rc._points(mixed), [[1.0, 2.0, 3.0], [7.0, 8.0, 0.0]])
    np.testing.assert_array_equal(rc._points([{"x": 1, "y": 2}]), [[1.0, 2.0, 0.0]])
    assert rc._points([]).shape == (0, 3)


def _assembler(tmp_path: Path) -> rc.LogAssembler:
    return rc.LogAssembler(tmp_path / "x.mcap", "mcap", SceneStore(tmp_path / "s"), load_profile("foxglove"))


def test_track_type_and_size_fast_path_matches_counter_and_median(tmp_path: Path) -> None:
    """A track whose rows agree takes the first row; one whose type or size changes gets the
    most common type and the median size, as before."""
    asm = _assembler(tmp_path)
    asm.on_tf(0, "map", "base_link", (0.0, 0.0, 0.0), np.array([1.0, 0.0, 0.0, 0.0]), False)
    asm.on_tf(10**9, "map", "base_link", (1.0, 0.0, 0.0), np.array([1.0, 0.0, 0.0, 0.0]), False)
    sizes = [(4.0, 2.0, 1.5), (4.4, 2.1, 1.5), (3.9, 1.9, 1.6), (4.2, 2.0, 1.4)]
    types = [AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.PEDESTRIAN, AgentType.VEHICLE]
    for k in range(4):
        t = k * 250_000_000
        base = {"y": 0.0, "z": 0.0, "yaw": 0.0, "vx": 1.0, "vy": 0.0}
        steady = {"id": "s", "type": AgentType.VEHICLE, "x": float(k), **base}
        steady |= {"length": 4.5, "width": 1.9, "height": 1.6}
        ln, w, h = sizes[k]
        varying = {"id": "v", "type": types[k], "x": 5.0 + k, **base, "length": ln, "width": w, "height": h}
        zeros = {"id": "z", "type": AgentType.BICYCLE, "x": -1.0, **base}
        zeros |= {"length": 1.8, "width": 0.0 if k % 2 else -0.0, "height": 1.2}  # +0 / -0 rows
        asm.on_objects(t, "map", [steady, varying, zeros])
    ag = asm._agents(asm._ego())
    i = {a: ag.ids.index(a) for a in ("s", "v", "z")}
    assert ag.types[i["s"]] == int(AgentType.VEHICLE)
    assert (ag.length_m[i["s"]], ag.width_m[i["s"]], ag.height_m[i["s"]]) == (4.5, 1.9, 1.6)
    # ties between types: the one seen first (Counter.most_common)
    assert ag.types[i["v"]] == int(AgentType.VEHICLE)
    want = np.median(np.array(sizes), axis=0)
    assert (ag.length_m[i["v"]], ag.width_m[i["v"]], ag.height_m[i["v"]]) == tuple(want)
    # rows equal but not bit for bit (+0 / -0): the median decides, its sign included
    zero = np.median(np.array([0.0, -0.0, 0.0, -0.0]))
    assert np.signbit(ag.width_m[i["z"]]) == np.signbit(zero)
    asm.abort()


def test_observations_packed_as_array_extend_would(tmp_path: Path) -> None:
    asm = _assembler(tmp_path)
    row = ("a", 1.0, 1.5, -2.0, 0.25, 0.5, 4.0, 2.0, 1.5, float("nan"), 3.0)
    asm.on_object_tuples(5, "base_link", [row])
    times, vals = asm.agent_obs["a"]
    assert list(times) == [5]
    got = np.frombuffer(vals, np.float64)
    want = np.array([1.5, -2.0, 0.25, 0.5, float("nan"), 3.0, 4.0, 2.0, 1.5, 1.0, 1.0])
    np.testing.assert_array_equal(got, want)
    asm.abort()


@pytest.mark.parametrize(
    "raw",
    [
        b'{"a": 1, "b": [1.5, null]}',
        b"[1,2]",
        '{"é": "\\ud800"}'.encode("utf-8", "surrogatepass"),  # a lone surrogate, as json.loads allows
        '{"a":1}'.encode("utf-16-le"),  # a NUL second byte: the guessed encoding
        '{"a":1}'.encode("utf-32"),
        b'\xef\xbb\xbf{"a":1}',  # UTF-8 BOM
        b' {"a":1}',
        b"{",
        b"[",
        b"{\xff}",
    ],
)
def test_json_payload_as_json_loads_of_bytes(raw: bytes) -> None:
    import json

    def outcome(fn):  # type: ignore[no-untyped-def]
        try:
            return ("ok", fn())
        except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
            return (type(e).__name__, str(e))

    assert outcome(lambda: mcap_source._json_payload(memoryview(raw))) == outcome(lambda: json.loads(raw))
