"""The linear MCAP scanner used by ingest: same messages as the ``mcap`` library, in file order,
for every chunk compression and for unchunked files; torn files and damaged chunks reported with
byte offsets; payload views that stay valid after later chunks are read."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import pytest

from drivecore.ingest import mcap_scan as ms
from drivecore.recording import write_log

from .mcap_ros_fixtures import demo_log, jpeg


def _library_messages(path: Path) -> list[tuple[int, int, bytes]]:
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        return [
            (r.channel_id, r.log_time, bytes(r.data))
            for r in StreamReader(f).records
            if isinstance(r, Message)
        ]


def _scanned(path: Path) -> tuple[list[tuple[int, int, memoryview]], list[tuple], Exception | None]:
    msgs, other, err = [], [], None
    with open(path, "rb") as f:
        try:
            for item in ms.scan(f, path.stat().st_size):
                if item[0] == ms.OP_MESSAGE:
                    msgs.append((item[1], item[2], item[3]))
                else:
                    other.append(item)
        except ms.TruncatedRecord as e:
            err = e
    return msgs, other, err


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_same_messages_as_the_library(tmp_path: Path, compression: str) -> None:
    path = write_log(
        demo_log(n_steps=20),
        jpeg,
        "mcap",
        tmp_path / "rec",
        lanelet2=False,
        compression=compression,
        chunk_size=4096,
    )[0]
    msgs, other, err = _scanned(path)
    assert err is None
    # payloads are views kept past later chunk reads (the compressed read buffer is reused):
    # compare only after the whole file was scanned
    assert [(c, t, bytes(d)) for c, t, d in msgs] == _library_messages(path)
    assert all(isinstance(d, memoryview) for _, _, d in msgs)
    ops = [o[0] for o in other]
    assert ms.OP_HEADER in ops and ms.OP_SCHEMA in ops and ms.OP_CHANNEL in ops
    assert ops[-1] == ms.OP_FOOTER and ms.OP_DATA_END in ops
    assert not any(o[0] == ms.OP_CHUNK for o in other)  # no damaged chunk


def test_unchunked_file(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start(profile="", library="test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/a", "json", sid)
        for k in range(5):
            w.add_message(cid, 10 + k, f'{{"k": {k}}}'.encode(), 10 + k)
        w.finish()
    msgs, _, err = _scanned(path)
    assert err is None
    assert [(c, t, bytes(d)) for c, t, d in msgs] == _library_messages(path)


def test_truncated_file_gives_a_prefix_and_the_offset(tmp_path: Path) -> None:
    path = write_log(demo_log(n_steps=30), jpeg, "mcap", tmp_path / "rec", lanelet2=False, chunk_size=2048)[0]
    data = path.read_bytes()
    full = [(c, t, bytes(d)) for c, t, d in _scanned(path)[0]]
    for frac in (0.05, 0.3, 0.61, 0.9):
        cut = int(len(data) * frac)
        torn = tmp_path / f"cut{frac}.mcap"
        torn.write_bytes(data[:cut])
        msgs, _, err = _scanned(torn)
        assert isinstance(err, ms.TruncatedRecord)
        assert 8 <= err.offset <= cut
        got = [(c, t, bytes(d)) for c, t, d in msgs]
        assert got == full[: len(got)]
        # the offset is a record boundary: re-reading a file cut there ends cleanly at that point
        again = tmp_path / f"again{frac}.mcap"
        again.write_bytes(data[: err.offset])
        msgs2, _, err2 = _scanned(again)
        assert isinstance(err2, ms.TruncatedRecord) and err2.offset == err.offset
        assert len(msgs2) == len(msgs)


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(f).get_summary().chunk_indexes]


def test_bad_crc_in_a_compressed_chunk(tmp_path: Path) -> None:
    """The stored CRC of a zstd chunk altered: the chunk is reported (crc=True), the rest read."""
    path = write_log(demo_log(n_steps=30), jpeg, "mcap", tmp_path / "rec", lanelet2=False, chunk_size=2048)[0]
    chunks = _chunk_offsets(path)
    start, length = chunks[1]
    data = bytearray(path.read_bytes())
    crc_at = start + 9 + 8 + 8 + 8  # record header, start/end time, uncompressed size
    (crc,) = struct.unpack_from("<I", data, crc_at)
    struct.pack_into("<I", data, crc_at, crc ^ 0x1)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    msgs, other, err = _scanned(bad)
    assert err is None
    damaged = [o for o in other if o[0] == ms.OP_CHUNK]
    assert len(damaged) == 1 and damaged[0][1].crc and damaged[0][2] == start + length
    assert 0 < len(msgs) < len(_scanned(path)[0])


def test_undecompressible_chunk_reported_not_crc(tmp_path: Path) -> None:
    path = write_log(demo_log(n_steps=30), jpeg, "mcap", tmp_path / "rec", lanelet2=False, chunk_size=2048)[0]
    start, length = _chunk_offsets(path)[2]
    data = bytearray(path.read_bytes())
    for p in range(start + 60, start + length):  # wreck the zstd frame after the chunk header
        data[p] = 0
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    _, other, err = _scanned(bad)
    assert err is None
    damaged = [o for o in other if o[0] == ms.OP_CHUNK]
    assert len(damaged) == 1 and not damaged[0][1].crc and damaged[0][2] == start + length


def test_crc32_matches_zlib() -> None:
    for n in (0, 1, 5000, 1 << 20):
        b = os.urandom(n)
        assert ms._crc32(b) == zlib.crc32(b)
        assert ms._crc32(memoryview(b)) == zlib.crc32(b)


def test_empty_after_magic_is_truncated(tmp_path: Path) -> None:
    p = tmp_path / "m.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    msgs, other, err = _scanned(p)
    assert not msgs and not other and isinstance(err, ms.TruncatedRecord) and err.offset == 8


def test_malformed_record_in_an_unchecked_chunk(tmp_path: Path) -> None:
    """A chunk without a CRC (0: not computed) whose channel record is garbled is reported as
    damaged, and reading goes on with the next chunk."""
    path = write_log(
        demo_log(n_steps=30),
        jpeg,
        "mcap",
        tmp_path / "rec",
        lanelet2=False,
        compression="none",
        chunk_size=2048,
    )[0]
    start, length = _chunk_offsets(path)[0]
    data = bytearray(path.read_bytes())
    crc_at = start + 9 + 24
    struct.pack_into("<I", data, crc_at, 0)
    records_at = crc_at + 4 + 4 + 8  # crc, empty compression string, records length
    i, end = records_at, start + length
    while data[i] != ms.OP_CHANNEL:
        i += 9 + struct.unpack_from("<Q", data, i + 1)[0]
        assert i < end, "first chunk has no channel record"
    # topic length (after opcode, record length, channel id, schema id) far past the record
    struct.pack_into("<I", data, i + 9 + 2 + 2, 1 << 30)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    msgs, other, err = _scanned(bad)
    assert err is None
    damaged = [o for o in other if o[0] == ms.OP_CHUNK]
    assert len(damaged) == 1 and not damaged[0][1].crc and damaged[0][2] == start + length
    assert msgs  # later chunks still read


def test_zstd_chunk_buffers_are_reused_only_when_no_view_is_left() -> None:
    import zstandard

    a, b = os.urandom(300_000), os.urandom(300_000)
    za, zb = zstandard.ZstdCompressor().compress(a), zstandard.ZstdCompressor().compress(b)
    va = ms.decompress("zstd", memoryview(za), len(a))
    payload = va[1000:2000]  # a message payload: a slice of the chunk's view
    del va
    vb = ms.decompress("zstd", memoryview(zb), len(b))
    # the first buffer is still referred to by the payload: the second chunk went elsewhere
    assert bytes(payload) == a[1000:2000] and bytes(vb) == b
    assert vb.obj is not payload.obj
    first = payload.obj
    del payload
    vc = ms.decompress("zstd", memoryview(za), len(a))
    assert vc.obj is first and bytes(vc) == a  # no view of it left: reused


def test_zstd_chunk_of_the_wrong_size_is_a_bad_chunk() -> None:
    import zstandard

    data = os.urandom(5000)
    z = zstandard.ZstdCompressor().compress(data)
    for size in (len(data) - 1, len(data) + 1):
        with pytest.raises(ms.BadChunk, match="than its header says") as e:
            ms.decompress("zstd", memoryview(z), size)
        assert not e.value.crc
    with pytest.raises(ms.BadChunk, match="fewer bytes"):  # a torn frame
        ms.decompress("zstd", memoryview(z[: len(z) // 2]), len(data))
