"""The merge (``finalize``) takes the rows parts this writer committed from memory and writes the
split shards on two threads: the dataset's bytes are those of a merge that reads every part
from disk, one shard at a time."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

import drivecore.shards.writer as writer_mod
from tests.drivecore.test_shards_fixtures import files_of, log_content, make_writer


def _write_logs(out: Path, logs: range, writer_per_log: bool) -> writer_mod.DatasetWriter:
    """The toy logs committed by one writer (its parts held in memory), or each by a writer of
    its own (as pool workers do: the finalizing writer holds none of them)."""
    w = make_writer(out, splits={"train": 0.5, "val": 0.25, "test": 0.25})
    for i in logs:
        images, rows = log_content(i)
        (make_writer(out, splits={"train": 0.5, "val": 0.25, "test": 0.25}) if writer_per_log else w).add_log(
            f"log-{i:03d}", rows, images
        )
    return w


def test_merge_from_held_parts_gives_the_bytes_of_a_merge_from_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reads: list[str] = []
    real_read = writer_mod.read_small_parquet

    def counting_read(path: Path, *a: object, **k: object) -> object:
        reads.append(Path(path).name)
        return real_read(path, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(writer_mod, "read_small_parquet", counting_read)
    held = _write_logs(tmp_path / "held", range(8), writer_per_log=False)
    assert len(held._committed_rows) == 8
    # the held tables are in the schema the parts read back in (a list's child is "element")
    for key, (size, table) in held._committed_rows.items():
        on_disk = pq.read_table(held._logs_dir / f"{key}.rows.parquet")
        assert size == (held._logs_dir / f"{key}.rows.parquet").stat().st_size
        assert table.schema.equals(on_disk.schema, check_metadata=True) and table.equals(on_disk)
    held.finalize()
    assert not [r for r in reads if r.endswith(".rows.parquet")]  # no rows part read back
    assert held._committed_rows == {}

    reads.clear()
    monkeypatch.setattr(writer_mod, "_map_threads", lambda fn, items, threads=2: [fn(x) for x in items])
    disk = _write_logs(tmp_path / "disk", range(8), writer_per_log=True)
    assert disk._committed_rows == {}
    disk.finalize()
    assert len([r for r in reads if r.endswith(".rows.parquet")]) == 8
    a, b = files_of(tmp_path / "held"), files_of(tmp_path / "disk")
    assert a == b and sum(1 for k in a if k.endswith(".parquet") and "/" not in k) >= 3  # several shards


def test_handed_over_commits_hold_no_rows(tmp_path: Path) -> None:
    w = make_writer(tmp_path / "ds")
    with w.handed_over_commits() as pending:
        images, rows = log_content(0)
        w.add_log("log-000", rows, images)
    assert len(pending) == 1 and w._committed_rows == {}  # its parent merges this log
    images, rows = log_content(1)
    w.add_log("log-001", rows, images)
    assert list(w._committed_rows) == [w._key("log-001")]


def test_a_held_part_rewritten_elsewhere_or_discarded_is_not_used(tmp_path: Path) -> None:
    w = _write_logs(tmp_path / "ds", range(4), writer_per_log=False)
    key = w._key("log-002")
    # another writer of the folder writes log-002 again, with other rows: its part replaces ours
    images, rows = log_content(2, n_frames=2)
    make_writer(tmp_path / "ds", splits={"train": 0.5, "val": 0.25, "test": 0.25}).add_log(
        "log-002", rows, images
    )
    assert w._committed_rows[key][0] != (w._logs_dir / f"{key}.rows.parquet").stat().st_size
    w.discard_log("log-001")
    assert w._key("log-001") not in w._committed_rows
    manifest = w.finalize()
    assert manifest["logs"]["log-002"]["rows"] == len(rows) and "log-001" not in manifest["logs"]
    got = [
        sid
        for s in manifest["shards"]
        for sid, lid in zip(
            *pq.read_table(tmp_path / "ds" / s["path"], columns=["sample_id", "log_id"]).columns
        )
        if lid.as_py() == "log-002"
    ]
    assert sorted(x.as_py() for x in got) == sorted(r["sample_id"] for r in rows)  # the new part's rows


def test_map_threads_keeps_order_and_raises_once_nothing_runs() -> None:
    import threading
    import time

    started: list[int] = []
    done: list[int] = []
    lock = threading.Lock()

    def fn(x: int) -> int:
        with lock:
            started.append(x)
        time.sleep(0.002 * (5 - x))
        with lock:
            done.append(x)
        if x == 1:
            raise ValueError("shard 1")
        return x * 2

    assert writer_mod._map_threads(lambda x: x * 2, [3, 1, 2]) == [6, 2, 4]
    with pytest.raises(ValueError, match="shard 1"):
        writer_mod._map_threads(fn, [0, 1, 2, 3, 4])
    assert sorted(done) == sorted(started) and 1 in done  # every shard started was finished
