"""Parquet parts and shards encoded into one aligned buffer and written from it: the same bytes
and digest as the Python-sink path, a too-small buffer detected and redone, and the whole-file
direct write (``drivecore.direct_io.write_whole_file``) exact for every size."""

from __future__ import annotations

import hashlib
import mmap
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import drivecore.shards.writer as wmod
from drivecore.direct_io import DirectFile, write_whole_file
from drivecore.shards.images import IMAGE_SCHEMA
from tests.drivecore.test_shards_fixtures import jpeg


def _image_table(n: int = 40) -> pa.Table:
    blobs = [jpeg(i, 64 + i % 7, 48) for i in range(n)]
    return pa.Table.from_pydict(
        {
            "image_id": [f"{i:032x}" for i in range(n)],
            "camera": [["CAM_F0", "CAM_L0"][i % 2] for i in range(n)],
            "log_id": ["log-000"] * n,
            "t_ns": [1_000 * i for i in range(n)],
            "width": [64] * n,
            "height": [48] * n,
            "format": ["jpeg"] * n,
            "data": blobs,
        },
        schema=IMAGE_SCHEMA,
    )


def _rows_table(n: int = 300) -> pa.Table:
    return pa.table(
        {
            "sample_id": [f"s{i:05d}" for i in range(n)],
            "question": [f"question {i} " * (1 + i % 5) for i in range(n)],
            "ids": [[f"{i}", f"{i + 1}"] for i in range(n)],
            "v": [float(i) / 3 for i in range(n)],
        }
    )


def _via_python_sink(path: Path, table: pa.Table, **kw: object) -> tuple[int, str]:
    with DirectFile(path) as df:
        sink = wmod._HashingSink(df)
        pq.write_table(table, sink, **kw)
    return sink.size, sink.sha256.hexdigest()


CASES = [
    (_image_table, wmod._image_parquet_kw()),
    (_rows_table, {"compression": "snappy", "row_group_size": 64, "write_statistics": True}),
    (_rows_table, dict(wmod._PART_KW)),
]


@pytest.mark.parametrize("make, kw", CASES)
@pytest.mark.parametrize("sync", [False, True])
def test_buffer_encoding_gives_the_python_sink_bytes(tmp_path: Path, make, kw, sync: bool) -> None:
    table = make()
    ref = _via_python_sink(tmp_path / "ref.parquet", table, **kw)
    got = wmod._write_parquet_unsynced(tmp_path / "got.parquet", table, sync=sync, **kw)
    assert got == ref
    data = (tmp_path / "got.parquet").read_bytes()
    assert data == (tmp_path / "ref.parquet").read_bytes()
    assert (len(data), hashlib.sha256(data).hexdigest()) == got
    assert pq.read_table(tmp_path / "got.parquet").equals(table)


@pytest.mark.parametrize("bound, tries", [(4096, 1), (4096, 2), (64 << 10, 2)])
def test_an_encoding_past_the_buffer_is_detected_and_redone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, bound: int, tries: int
) -> None:
    """A buffer too small (Arrow's sink refuses the write past its end) never gives a wrong
    file: a bigger buffer, or the Python sink, writes the right bytes."""
    table = _image_table(60)  # ~60 kB of JPEG
    kw = wmod._image_parquet_kw()
    ref = _via_python_sink(tmp_path / "ref.parquet", table, **kw)
    monkeypatch.setattr(wmod, "_parquet_size_bound", lambda t, k: bound)
    monkeypatch.setattr(wmod, "_ENCODE_TRIES", tries)
    monkeypatch.setattr(wmod, "_ENCODE_POOL", [])
    monkeypatch.setattr(wmod, "_take_encode_buffer", lambda size: mmap.mmap(-1, size))
    got = wmod._write_parquet_unsynced(tmp_path / "got.parquet", table, **kw)
    assert got == ref
    assert (tmp_path / "got.parquet").read_bytes() == (tmp_path / "ref.parquet").read_bytes()


def test_parquet_complete_rejects_cut_or_damaged_files(tmp_path: Path) -> None:
    table = _image_table(20)
    wmod._write_parquet_unsynced(tmp_path / "a.parquet", table, **wmod._image_parquet_kw())
    data = (tmp_path / "a.parquet").read_bytes()
    buf = mmap.mmap(-1, len(data) + 4096)
    buf[: len(data)] = data
    assert wmod._parquet_complete(buf, len(data))
    for n in (0, 8, 11, len(data) - 1, len(data) + 1):
        assert not wmod._parquet_complete(buf, n)
    # a column chunk cut short (as by a refused page write): the footer no longer fits
    cut = data[:100] + data[200:]
    buf2 = mmap.mmap(-1, len(cut))
    buf2[:] = cut
    assert not wmod._parquet_complete(buf2, len(cut))
    buf[0:4] = b"XXXX"
    assert not wmod._parquet_complete(buf, len(data))


def test_the_size_bound_covers_real_files(tmp_path: Path) -> None:
    for make, kw in CASES:
        table = make()
        size, _ = _via_python_sink(tmp_path / "x.parquet", table, **kw)
        assert size < wmod._parquet_size_bound(table, kw)


def test_encode_buffers_are_kept_and_reused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wmod, "_ENCODE_POOL", [])
    a = wmod._take_encode_buffer(3 << 20)
    assert len(a) >= 3 << 20 and len(a) % mmap.PAGESIZE == 0
    wmod._give_encode_buffer(a)
    assert wmod._take_encode_buffer(1 << 20) is a  # a kept one that fits
    for size in (1 << 20, 2 << 20, 5 << 20):
        wmod._give_encode_buffer(mmap.mmap(-1, size))
    assert sorted(len(b) for b in wmod._ENCODE_POOL) == [2 << 20, 5 << 20]  # the two largest
    wmod._give_encode_buffer(mmap.mmap(-1, wmod._ENCODE_KEEP_BYTES + mmap.PAGESIZE))
    assert max(len(b) for b in wmod._ENCODE_POOL) <= wmod._ENCODE_KEEP_BYTES


@pytest.mark.parametrize("direct", ["1", "0"])
@pytest.mark.parametrize("n", [0, 1, 4095, 4096, 3 * 4096 + 17, (1 << 20) + 5])
def test_write_whole_file_is_exact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, direct: str, n: int
) -> None:
    monkeypatch.setenv("DRIVECORE_DIRECT_IO", direct)
    buf = mmap.mmap(-1, max(n, 1) + 8192)
    payload = bytes((i * 131 + 7) % 251 for i in range(n))
    buf[:n] = payload
    p = tmp_path / "f.bin"
    p.write_bytes(b"old content that is longer" * 1000)  # replaced, not kept past n
    write_whole_file(p, buf, n, sync=bool(n % 2))
    assert p.read_bytes() == payload


def test_write_whole_file_refuses_a_size_past_the_buffer(tmp_path: Path) -> None:
    buf = mmap.mmap(-1, 4096)
    with pytest.raises(ValueError, match="outside"):
        write_whole_file(tmp_path / "f", buf, 5000)


@pytest.mark.parametrize("make, kw", CASES[:2])
def test_hash_beside_the_write_gives_the_same_file_and_digest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, make, kw
) -> None:
    table = make()
    ref = _via_python_sink(tmp_path / "ref.parquet", table, **kw)
    monkeypatch.setattr(wmod, "_OVERLAP_MIN_BYTES", 0)  # every file through the writer thread
    assert wmod._write_parquet_unsynced(tmp_path / "got.parquet", table, sync=True, **kw) == ref
    assert (tmp_path / "got.parquet").read_bytes() == (tmp_path / "ref.parquet").read_bytes()


def test_a_failing_write_beside_the_hash_is_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*a: object, **k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(wmod, "_OVERLAP_MIN_BYTES", 0)
    monkeypatch.setattr(wmod, "write_whole_file", full)
    with pytest.raises(OSError, match="No space"):
        wmod._write_parquet_unsynced(tmp_path / "x.parquet", _image_table(), **wmod._image_parquet_kw())
