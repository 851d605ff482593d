"""The wire reader of foxglove.CompressedImage (drivecore.ingest.pb_image) gives what the
protobuf runtime gives, for any message, and an MCAP ingests to the same store either way."""

from __future__ import annotations

from pathlib import Path

import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_protobuf.schema import build_file_descriptor_set

import drivecore.ingest.mcap_source as mcap_source
from drivecore.ingest import IngestOptions, create_source
from drivecore.ingest.pb_image import WireFormatError, compressed_image_reader
from drivecore.recording import write_log
from drivecore.store import SceneStore

from .mcap_ros_fixtures import demo_log, jpeg

FDS = build_file_descriptor_set(CompressedImage).SerializeToString()
READ = compressed_image_reader("foxglove.CompressedImage", FDS)


def _runtime(msg: CompressedImage) -> tuple[int, str, bytes, str]:
    return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos, msg.frame_id, msg.data, msg.format


@settings(max_examples=200, deadline=None)
@given(
    seconds=st.integers(-(2**40), 2**40),
    nanos=st.integers(-999_999_999, 999_999_999),
    frame=st.text(max_size=20),
    data=st.binary(max_size=300),
    fmt=st.sampled_from(["jpeg", "png", "", "h264 ünïcode"]),
    set_ts=st.booleans(),
)
def test_wire_reader_matches_the_protobuf_runtime(seconds, nanos, frame, data, fmt, set_ts) -> None:
    assert READ is not None
    msg = CompressedImage(frame_id=frame, data=data, format=fmt)
    if set_ts:
        msg.timestamp.seconds, msg.timestamp.nanos = seconds, nanos
    raw = msg.SerializeToString()
    t, fr, view, fm = READ(memoryview(raw))
    assert isinstance(view, memoryview) and view.obj is raw  # a slice of the payload, no copy
    assert (t, fr, bytes(view), fm) == _runtime(CompressedImage.FromString(raw))


def test_unknown_repeated_and_merged_fields_follow_protobuf_rules() -> None:
    """Unknown fields of every wire type are skipped, the last ``data`` wins and two timestamp
    occurrences merge field by field, exactly as ParseFromString does."""
    assert READ is not None
    a = CompressedImage(frame_id="cam", data=b"first", format="jpeg")
    a.timestamp.seconds, a.timestamp.nanos = 5, 7
    b = CompressedImage(data=b"second")
    b.timestamp.nanos = 9  # seconds unset in the second occurrence: the first's stays
    unknown = (
        bytes([(10 << 3) | 0])
        + b"\x96\x01"  # varint
        + bytes([(11 << 3) | 1])
        + b"\x00" * 8  # fixed64
        + bytes([(12 << 3) | 2, 3])
        + b"xyz"  # length-delimited
        + bytes([(13 << 3) | 5])
        + b"\x00" * 4  # fixed32
    )
    raw = a.SerializeToString() + unknown + b.SerializeToString()
    got = READ(memoryview(raw))
    assert (got[0], got[1], bytes(got[2]), got[3]) == _runtime(CompressedImage.FromString(raw))
    assert got[0] == 5 * 1_000_000_000 + 9 and bytes(got[2]) == b"second"


@pytest.mark.parametrize(
    "raw",
    [
        bytes([(2 << 3) | 2, 10]) + b"short",  # data runs past the message
        bytes([(4 << 3) | 2, 2]) + b"\xff\xfe",  # frame_id not UTF-8
        b"\x80\x80",  # truncated varint tag
        bytes([(9 << 3) | 3]),  # group wire type
    ],
)
def test_malformed_payloads_raise(raw: bytes) -> None:
    assert READ is not None
    with pytest.raises(WireFormatError):
        READ(memoryview(raw))
    with pytest.raises(Exception):  # noqa: B017 - the runtime refuses them too
        CompressedImage.FromString(raw)


def test_other_schemas_fall_back_to_the_runtime() -> None:
    assert (
        compressed_image_reader("foxglove.RawImage", build_file_descriptor_set(RawImage).SerializeToString())
        is None
    )
    # the name without a matching message in the descriptor set, and an unreadable set
    assert (
        compressed_image_reader(
            "foxglove.CompressedImage", build_file_descriptor_set(RawImage).SerializeToString()
        )
        is None
    )
    assert compressed_image_reader("foxglove.CompressedImage", b"\xff garbage") is None


def _store_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_ingest_is_identical_with_and_without_the_wire_reader(tmp_path: Path, monkeypatch) -> None:
    log = demo_log(n_steps=30, image_every=1)
    path = write_log(log, jpeg, "mcap", tmp_path / "rec", lanelet2=False)[0]
    used = []

    def counted(name: str, data: bytes):  # type: ignore[no-untyped-def]
        reader = compressed_image_reader(name, data)
        used.append(reader is not None)
        return reader

    monkeypatch.setattr(mcap_source, "compressed_image_reader", counted)
    create_source("mcap").ingest(path, SceneStore(tmp_path / "wire"), IngestOptions())
    assert any(used)  # the camera channels took the wire path
    monkeypatch.setattr(mcap_source, "compressed_image_reader", lambda name, data: None)
    create_source("mcap").ingest(path, SceneStore(tmp_path / "runtime"), IngestOptions())
    wire, runtime = _store_files(tmp_path / "wire"), _store_files(tmp_path / "runtime")
    assert wire == runtime
    assert sum(1 for k in wire if k.endswith("images.bin")) == 1
    assert len(SceneStore(tmp_path / "wire").open(log.log_id).images) == len(log.images) > 0
