"""drivecore.direct_io: bulk writes past the page cache give the bytes of a plain write."""

from __future__ import annotations

import errno
import os
import threading

import numpy as np
import pytest

from drivecore import direct_io
from drivecore.direct_io import ALIGN, DirectFile, direct_io_enabled

BLOCK = 2 * ALIGN  # small blocks, so a few kilobytes cross many block ends


def _chunks(seed: int, n: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    sizes = rng.choice([0, 1, 7, ALIGN - 1, ALIGN, ALIGN + 1, BLOCK, BLOCK + 3, 3 * BLOCK + 5], n)
    return [rng.integers(0, 256, int(s), dtype=np.uint8).tobytes() for s in sizes]


def _write(path, chunks, **kw):  # type: ignore[no-untyped-def]
    with DirectFile(path, block=BLOCK, **kw) as f:
        for i, c in enumerate(chunks):
            # bytes, memoryviews and arrays, as the store and Parquet pass them
            data = c if i % 3 == 0 else memoryview(c) if i % 3 == 1 else np.frombuffer(c, np.uint8)
            assert f.write(data) == len(c)
        assert f.tell() == sum(map(len, chunks))
        f.sync()
        return f.direct


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("enabled", ["1", "0"])
def test_bytes_and_length_are_those_written(tmp_path, monkeypatch, seed, enabled):
    monkeypatch.setenv(direct_io.ENV, enabled)
    chunks = _chunks(seed, 40)
    p = tmp_path / "out.bin"
    direct = _write(p, chunks)
    assert p.read_bytes() == b"".join(chunks)
    if enabled == "0":
        assert not direct
    assert direct_io_enabled() == (enabled == "1" and bool(direct_io._O_DIRECT))


def test_empty_and_tail_only_files(tmp_path):
    for data in (b"", b"x", bytes(ALIGN), bytes(BLOCK - 1)):
        p = tmp_path / f"f{len(data)}.bin"
        _write(p, [data])
        assert p.read_bytes() == data


def test_refused_at_open_falls_back_to_a_buffered_file(tmp_path, monkeypatch):
    if not direct_io._O_DIRECT:
        pytest.skip("no O_DIRECT on this system")
    real_open = os.open

    def no_direct(path, flags, *a):  # type: ignore[no-untyped-def]
        if flags & direct_io._O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_open(path, flags, *a)

    monkeypatch.setattr(direct_io.os, "open", no_direct)
    chunks = _chunks(3, 30)
    p = tmp_path / "out.bin"
    assert _write(p, chunks) is False
    assert p.read_bytes() == b"".join(chunks)


def test_refused_at_the_first_write_goes_on_buffered(tmp_path, monkeypatch):
    if not direct_io._O_DIRECT:
        pytest.skip("no O_DIRECT on this system")
    import fcntl

    real_write = os.write

    def picky(fd, data):  # type: ignore[no-untyped-def]
        if fcntl.fcntl(fd, fcntl.F_GETFL) & direct_io._O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_write(fd, data)

    monkeypatch.setattr(direct_io.os, "write", picky)
    chunks = _chunks(4, 30)
    p = tmp_path / "out.bin"
    assert _write(p, chunks) is False
    assert p.read_bytes() == b"".join(chunks)


def test_a_write_error_of_the_background_thread_reaches_the_caller(tmp_path, monkeypatch):
    def full(fd, data):  # type: ignore[no-untyped-def]
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(direct_io.os, "write", full)
    f = DirectFile(tmp_path / "out.bin", block=BLOCK)
    with pytest.raises(OSError, match="No space left"):
        for _ in range(64):  # whole blocks: written by the thread, the error comes back
            f.write(bytes(BLOCK))
        f.finish()
    f.abort()
    assert f.closed
    assert not [t for t in threading.enumerate() if t.name.startswith("direct-write-")]


def test_no_write_after_finish_and_bad_block_sizes(tmp_path):
    with pytest.raises(ValueError, match="multiple"):
        DirectFile(tmp_path / "a.bin", block=ALIGN + 1)
    f = DirectFile(tmp_path / "b.bin", block=BLOCK)
    f.write(b"abc")
    f.finish()
    with pytest.raises(ValueError, match="after finish"):
        f.write(b"more")
    f.close()
    assert (tmp_path / "b.bin").read_bytes() == b"abc"


def test_store_files_are_the_same_with_and_without_direct_writes(tmp_path, monkeypatch):
    import drivecore.store as store_mod
    from drivecore.store import SceneStore
    from drivecore.testing import straight_road_log
    from tests.drivevqa.helpers import with_cameras

    log = with_cameras(straight_road_log(40), cams=("CAM_F0", "CAM_B0"))
    # blocks smaller than the test's images.bin, so the direct path writes several whole blocks
    monkeypatch.setattr(store_mod, "IMAGES_BLOCK", 2 * direct_io.ALIGN)
    out = {}
    for flag in ("1", "0"):
        monkeypatch.setenv(direct_io.ENV, flag)
        folder = SceneStore(tmp_path / f"store-{flag}").write(log)
        out[flag] = {p.name: p.read_bytes() for p in sorted(folder.iterdir())}
        SceneStore(tmp_path / f"store-{flag}").open(log.meta.log_id).verify()
    assert out["1"] == out["0"]
    assert len(out["1"]["images.bin"]) > 3 * store_mod.IMAGES_BLOCK
