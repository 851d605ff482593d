"""Crash safety: ``kill -9`` mid-write (in a subprocess), then a rerun, equals an uninterrupted run."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from drivecore.shards import IncompleteDatasetError, open_dataset
from tests.drivecore.test_shards_fixtures import files_of, write_toy

REPO = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {repo!r})
    import drivecore.shards.writer as wmod
    from tests.drivecore.test_shards_fixtures import log_content, make_writer

    out, mode = sys.argv[1], sys.argv[2]
    calls = {{"n": 0}}

    def die():
        os.kill(os.getpid(), signal.SIGKILL)

    if mode == "log":
        # die while committing the 4th log: its parts are written, its marker is not
        orig_json = wmod.atomic_write_json
        def marker(path, obj):
            if "logs" in str(path):
                calls["n"] += 1
                if calls["n"] == 4:
                    die()
            orig_json(path, obj)
        wmod.atomic_write_json = marker
    elif mode == "merge":
        # die in the merge, when the third sample shard starts (two are written at once, so one
        # or both of the first two are complete)
        orig_shard = wmod._write_shard
        def shard(*a, **k):
            calls["n"] += 1
            if calls["n"] == 3:
                die()
            return orig_shard(*a, **k)
        wmod._write_shard = shard

    w = make_writer(out)
    for i in range(8):
        if not w.has_log(f"log-{{i:03d}}"):
            images, rows = log_content(i)
            w.add_log(f"log-{{i:03d}}", rows, images)
    w.finalize()
    """
)


def _run(script: Path, out: Path, mode: str, expect: int) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, str(script), str(out), mode], env=env, timeout=300, capture_output=True, text=True
    )
    assert proc.returncode == expect, f"producer ({mode}) exited {proc.returncode}:\n{proc.stderr[-3000:]}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    ref = tmp_path_factory.mktemp("ref") / "ds"
    write_toy(ref)
    return files_of(ref)


@pytest.fixture()
def script(tmp_path: Path) -> Path:
    p = tmp_path / "producer.py"
    p.write_text(SCRIPT.format(repo=str(REPO)))
    return p


def test_kill9_mid_log_then_resume(tmp_path: Path, script: Path, reference: dict[str, bytes]) -> None:
    out = tmp_path / "ds"
    _run(script, out, "log", expect=-9)
    assert not (out / "manifest.json").exists()
    markers = sorted((out / ".parts" / "logs").glob("*.json"))
    assert len(markers) == 3  # three logs complete, the fourth only has parts
    with pytest.raises(IncompleteDatasetError, match="incomplete"):
        open_dataset(out)
    (out / ".parts" / "logs" / ".tmp-junk.rows.parquet.x").write_bytes(b"half")  # a torn temp file
    _run(script, out, "none", expect=0)
    got = files_of(out)
    assert got == reference


def test_kill9_mid_merge_keeps_complete_shards(
    tmp_path: Path, script: Path, reference: dict[str, bytes]
) -> None:
    out = tmp_path / "ds"
    _run(script, out, "merge", expect=-9)
    assert not (out / "manifest.json").exists()
    # complete: the shards whose done record was written (a shard renamed into place just
    # before the kill, without its record, is written again, with the same bytes)
    done = [
        p for p in sorted(out.glob("*.parquet")) if (out / ".parts" / "done" / f"{p.name}.json").is_file()
    ]
    assert 1 <= len(done) <= 2
    inodes = {p.name: p.stat().st_ino for p in done}
    _run(script, out, "none", expect=0)
    assert {p.name: (out / p.name).stat().st_ino for p in done} == inodes  # kept, not rewritten
    assert files_of(out) == reference
    assert len(open_dataset(out)) == 48


WORKER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {repo!r})
    from tests.drivecore.test_shards_fixtures import log_content, make_writer

    out, parity = sys.argv[1], int(sys.argv[2])
    w = make_writer(out)
    for i in range(8):
        if i % 2 == parity:
            images, rows = log_content(i)
            w.add_log(f"log-{{i:03d}}", rows, images)
    """
)


def test_two_worker_processes_then_finalize(tmp_path: Path, reference: dict[str, bytes]) -> None:
    """Two concurrent producer processes on one folder, one finalize: the same bytes."""
    from tests.drivecore.test_shards_fixtures import make_writer

    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(repo=str(REPO)))
    out = tmp_path / "ds"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen([sys.executable, str(script), str(out), str(p)], env=env, stderr=subprocess.PIPE)
        for p in (0, 1)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()[-3000:]
    make_writer(out).finalize()
    assert files_of(out) == reference
