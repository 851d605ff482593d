"""A log's seal (image part fsynced and renamed, marker last) done later: on a background thread
(``deferred_commits``) or by another writer (``handed_over_commits`` + ``seal_log``); the merge's
cache files (plan hash, per-shard done records) written without fsync and redone when torn; the
rows parts read once by the merge. Every path gives the bytes of a plain run."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

import drivecore.atomic_io as aio
import drivecore.shards.writer as wmod
from drivecore.shards import open_dataset, verify_dataset
from tests.drivecore.test_shards_fixtures import files_of, log_content, make_writer, write_toy


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    ref = tmp_path_factory.mktemp("ref") / "ds"
    write_toy(ref)
    return files_of(ref)


def _add(w: Any, i: int) -> None:
    images, rows = log_content(i)
    w.add_log(f"log-{i:03d}", rows, images)


def _eight_logs(tmp_path: Path) -> tuple[Path, Any]:
    """A dataset folder with the eight toy logs committed (and sealed), and its writer."""
    out = tmp_path / "ds"
    w = make_writer(out)
    for i in range(8):
        _add(w, i)
    return out, w


def _crash_on_third_shard(monkeypatch: pytest.MonkeyPatch, message: str) -> Any:
    """Make the merge's third shard write raise ``message``; returns the real shard writer."""
    real_shard = wmod._write_shard
    n = {"shards": 0}

    def failing(*a: Any, **k: Any) -> Any:
        n["shards"] += 1
        if n["shards"] == 3:
            raise RuntimeError(message)
        return real_shard(*a, **k)

    monkeypatch.setattr(wmod, "_write_shard", failing)
    return real_shard


def test_deferred_commits_give_the_same_bytes(tmp_path: Path, reference: dict[str, bytes]) -> None:
    w = make_writer(tmp_path / "ds")
    with w.deferred_commits():
        for i in range(8):
            _add(w, i)
    assert all(w.has_log(f"log-{i:03d}") for i in range(8))  # every seal done at the exit
    w.finalize()
    assert files_of(tmp_path / "ds") == reference


def test_finalize_inside_the_block_waits_for_the_queued_seals(
    tmp_path: Path, reference: dict[str, bytes]
) -> None:
    w = make_writer(tmp_path / "ds")
    with w.deferred_commits():
        for i in range(8):
            _add(w, i)
        w.finalize()
    assert files_of(tmp_path / "ds") == reference


def test_handed_over_logs_exist_only_once_sealed(tmp_path: Path, reference: dict[str, bytes]) -> None:
    out = tmp_path / "ds"
    worker = make_writer(out)
    with worker.handed_over_commits() as pending:
        for i in range(8):
            _add(worker, i)
    assert len(pending) == 8
    assert not any(worker.has_log(f"log-{i:03d}") for i in range(8))
    logs = out / ".parts" / "logs"
    assert not list(logs.glob("*.images.parquet"))  # image parts still under temp names
    pending = json.loads(json.dumps(pending))  # plain data: what a pool worker sends back
    parent = make_writer(out)
    with parent.deferred_commits():
        for p in pending:
            parent.seal_later(p)
    assert all(parent.has_log(f"log-{i:03d}") for i in range(8))
    parent.finalize()
    assert files_of(out) == reference


def test_an_unsealed_log_is_redone_by_the_rerun(tmp_path: Path, reference: dict[str, bytes]) -> None:
    """A producer that died before its seals: the parts are left, invisible; the rerun writes
    those logs again and the result is the plain run's."""
    out = tmp_path / "ds"
    w = make_writer(out)
    with w.handed_over_commits():
        for i in range(3):
            _add(w, i)  # never sealed
    for i in range(3, 8):
        _add(w, i)
    w2 = make_writer(out)
    for i in range(8):
        if not w2.has_log(f"log-{i:03d}"):
            _add(w2, i)
    w2.finalize()
    assert files_of(out) == reference


def test_a_failing_seal_is_raised_and_leaves_the_log_unwritten(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    w = make_writer(tmp_path / "ds")
    real = wmod._fsync_path
    calls = {"n": 0}

    def fsync(path: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(5, "Input/output error")
        real(path)

    monkeypatch.setattr(wmod, "_fsync_path", fsync)
    with pytest.raises(OSError, match="Input/output"), w.deferred_commits():
        for i in range(3):
            _add(w, i)
    # the third log is sealed or, when the error was seen at its commit, left unwritten
    assert w.has_log("log-000") and not w.has_log("log-001")
    assert not (tmp_path / "ds" / ".parts" / "logs" / f"{w._key('log-001')}.json").exists()


def test_deferred_commits_encode_image_parts_on_the_seal_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes]
) -> None:
    """Inside deferred_commits a commit leaves its image part to the seal thread (it overlaps
    the caller's next log); a plain commit and a handed-over one write it themselves."""
    import threading

    real = wmod._write_image_part
    where: list[str] = []

    def spy(tmp: Path, table: Any) -> Any:
        where.append(threading.current_thread().name)
        return real(tmp, table)

    monkeypatch.setattr(wmod, "_write_image_part", spy)
    w = make_writer(tmp_path / "ds")
    with w.deferred_commits():
        for i in range(8):
            _add(w, i)
    assert len(where) == 8 and all(n.startswith("seal-logs") for n in where)
    w.finalize()
    assert files_of(tmp_path / "ds") == reference
    where.clear()
    plain = make_writer(tmp_path / "plain")
    _add(plain, 0)
    with plain.handed_over_commits():
        _add(plain, 1)
    assert where == [threading.current_thread().name] * 2


def test_deferred_image_parts_wait_for_a_slow_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes]
) -> None:
    """A queued image part holds its log's image bytes: while the seal thread is still on one
    log's part, the next commit with a part waits for it (one held besides the caller's)."""
    import threading

    real = wmod._write_image_part
    disk = threading.Event()  # the first part's write blocks until set: a stalled disk
    first = threading.Event()

    def stalled(tmp: Path, table: Any) -> Any:
        if not first.is_set():
            first.set()
            assert disk.wait(10)
        return real(tmp, table)

    monkeypatch.setattr(wmod, "_write_image_part", stalled)
    w = make_writer(tmp_path / "ds")
    with w.deferred_commits():
        _add(w, 0)
        assert first.wait(10)  # the seal thread is on log 0's part
        second = threading.Thread(target=_add, args=(w, 1))
        second.start()
        second.join(0.3)
        assert second.is_alive()  # log 1's commit waits for log 0's part
        disk.set()
        second.join(10)
        assert not second.is_alive()
        for i in range(2, 8):
            _add(w, i)
    w.finalize()
    assert files_of(tmp_path / "ds") == reference


def test_a_failing_deferred_image_part_is_raised_and_leaves_the_log_unwritten(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes]
) -> None:
    real = wmod._write_image_part
    calls = {"n": 0}

    def encode(tmp: Path, table: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        return real(tmp, table)

    monkeypatch.setattr(wmod, "_write_image_part", encode)
    w = make_writer(tmp_path / "ds")
    with pytest.raises(OSError, match="No space"), w.deferred_commits():
        for i in range(3):
            _add(w, i)
    assert w.has_log("log-000") and not w.has_log("log-001")
    assert not (tmp_path / "ds" / ".parts" / "logs" / f"{w._key('log-001')}.json").exists()
    # the rerun redoes the missing logs
    w2 = make_writer(tmp_path / "ds")
    for i in range(8):
        if not w2.has_log(f"log-{i:03d}"):
            _add(w2, i)
    w2.finalize()
    assert files_of(tmp_path / "ds") == reference


def test_a_seal_under_a_foreign_key_is_refused(tmp_path: Path) -> None:
    w = make_writer(tmp_path / "ds")
    with w.handed_over_commits() as pending:
        _add(w, 0)
    bad = {**pending[0], "key": "0" * 24}
    with pytest.raises(wmod.ShardError, match="another key"):
        w.seal_log(bad)


def test_merge_cache_files_are_not_fsynced_and_torn_ones_are_redone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes]
) -> None:
    out, w = _eight_logs(tmp_path)
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}") if os.path.isdir("/proc/self/fd") else "?")
        real_fsync(fd)

    monkeypatch.setattr(aio.os, "fsync", fsync)
    real_shard = _crash_on_third_shard(monkeypatch, "crash in the merge")
    with pytest.raises(RuntimeError, match="crash in the merge"):
        w.finalize()
    done = sorted((out / ".parts" / "done").glob("*.json"))
    assert len(done) == 2 and (out / ".parts" / "plan.json").is_file()
    if synced and synced[0] != "?":
        assert not [p for p in synced if "/done/" in p or "plan.json" in p]
    # a machine crash tore the first done record and the plan file: both are redone
    done[0].write_bytes(done[0].read_bytes()[:10])
    (out / ".parts" / "plan.json").write_bytes(b"")
    monkeypatch.setattr(wmod, "_write_shard", real_shard)
    make_writer(out).finalize()
    assert files_of(out) == reference
    verify_dataset(out, full=True)


def test_torn_done_record_of_the_same_plan_rewrites_only_that_shard(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes]
) -> None:
    out, w = _eight_logs(tmp_path)
    real_shard = _crash_on_third_shard(monkeypatch, "crash")
    with pytest.raises(RuntimeError):
        w.finalize()
    done = sorted((out / ".parts" / "done").glob("*.json"))
    done[0].write_text("{not json")
    written: list[str] = []

    def spy(w: Any, entry: Any, markers: Any, images: bool) -> Any:
        written.append(entry["path"])
        return real_shard(w, entry, markers, images)

    monkeypatch.setattr(wmod, "_write_shard", spy)
    make_writer(out).finalize()
    kept = done[1].name[: -len(".json")].replace("__", "/")
    assert done[0].name[: -len(".json")].replace("__", "/") in written and kept not in written
    assert files_of(out) == reference


@pytest.mark.parametrize("cache_bytes", [0, 64 << 20])
def test_merge_reads_each_rows_part_once_when_they_fit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, bytes], cache_bytes: int
) -> None:
    out, w = _eight_logs(tmp_path)
    reads: list[str] = []
    real = wmod.read_small_parquet

    def spy(path: Any, columns: Any = None) -> Any:
        if str(path).endswith(".rows.parquet"):
            reads.append(Path(path).name)
        return real(path, columns)

    monkeypatch.setattr(wmod, "read_small_parquet", spy)
    monkeypatch.setattr(wmod, "_PART_CACHE_BYTES", cache_bytes)
    w = make_writer(out)  # a writer that committed none of the parts (e.g. after pool workers)
    w.finalize()
    assert files_of(out) == reference
    if cache_bytes:
        assert sorted(reads) == sorted(set(reads)) and len(reads) == 8
    else:  # too large to keep: the id column for the check, the whole part for the shard
        assert len(reads) > 8
    assert w._part_cache == {}
    assert len(open_dataset(out)) == 48


def test_atomic_write_not_durable_skips_only_the_fsync(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[int] = []
    monkeypatch.setattr(aio.os, "fsync", lambda fd: calls.append(fd))
    aio.atomic_write_json(tmp_path / "a.json", {"b": 1, "a": [1, 2]}, durable=False)
    assert calls == []
    aio.atomic_write_json(tmp_path / "b.json", {"b": 1, "a": [1, 2]})
    assert len(calls) == 1
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert not list(tmp_path.glob(".tmp-*"))
