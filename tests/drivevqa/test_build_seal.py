"""The build's write phase with the logs' seals off the writing path: a pool worker hands its
log's seal to the parent (``_phase3_handed_over``), the parent seals on a thread; the bytes are
those of a plain one-process build."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import drivevqa.build as build_mod
from drivecore.shards import DatasetWriter
from drivecore.store import open_logs
from drivevqa.build import build
from drivevqa.generate import DriveVQAConfig
from tests.drivecore.test_features_logs import turn_log
from tests.drivevqa.helpers import store_of, with_cameras


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    logs = [with_cameras(turn_log(t, n_steps=120), every=2) for t in ("left", "right", "straight")]
    return store_of(tmp_path_factory.mktemp("seal"), logs)


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_map_reports_each_result_as_it_arrives() -> None:
    seen: list[Any] = []
    ticks: list[int] = []
    out = build_mod._map(lambda x: x * 2, [1, 2, 3], 1, lambda: ticks.append(1), on_result=seen.append)
    assert out == [2, 4, 6] and seen == [2, 4, 6] and len(ticks) == 3


def test_handed_over_phase3_gives_the_bytes_of_a_plain_build(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = DriveVQAConfig(stride_s=1.0)
    build([store], tmp_path / "ref", cfg, progress=False)

    # the pool path run in this process: every log's phase 3 through _phase3_handed_over, its
    # seal by the parent's writer, as build does with workers > 1
    handed: list[list[dict[str, Any]]] = []
    sealed: list[str] = []
    real_map = build_mod._map
    real_seal = DatasetWriter.seal_log

    def fake_map(
        fn: Any, items: list[Any], workers: int, progress: Any, pool: Any = None, on_result: Any = None
    ):
        if fn is build_mod._phase3_handed_over:
            assert on_result is not None
            out = []
            for it in items:
                res = fn(it)
                handed.append(res)
                # nothing of the log exists until the parent seals it
                w = build_mod._writer(Path(it[0]), it[2], it[3], it[4])
                for p in res:
                    assert not w.has_log(p["marker"]["log_id"])
                on_result(res)
                out.append(res)
            return out
        return real_map(fn, items, 1, progress, None, on_result)

    def spy_seal(self: DatasetWriter, pending: Any) -> None:
        sealed.append(pending["marker"]["log_id"])
        real_seal(self, pending)

    monkeypatch.setattr(build_mod, "_map", fake_map)
    monkeypatch.setattr(DatasetWriter, "seal_log", spy_seal)
    # two workers asked for, the pool itself replaced by fake_map (no processes started)
    monkeypatch.setattr(build_mod, "_pool", lambda n: _NoPool())
    build([store], tmp_path / "handed", cfg, progress=False, workers=2)
    n_logs = len(open_logs(store))
    assert len(handed) == n_logs and sorted(sealed) == sorted(r.log_id for r in open_logs(store))
    a, b = _files(tmp_path / "ref"), _files(tmp_path / "handed")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k


class _NoPool:
    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


def test_pool_results_are_collected_with_the_gc_paused_and_it_is_restored() -> None:
    import concurrent.futures as cf
    import gc

    seen: list[bool] = []

    def fn(x: int) -> int:
        seen.append(gc.isenabled())  # a thread of the same process: sees the process's state
        return x + 1

    assert gc.isenabled()
    with cf.ThreadPoolExecutor(2) as pool:
        out = build_mod._map(fn, [1, 2, 3], 2, None, pool)
    assert out == [2, 3, 4] and seen == [False] * 3 and gc.isenabled()
    gc.disable()
    try:
        with cf.ThreadPoolExecutor(2) as pool, pytest.raises(ZeroDivisionError):
            build_mod._map(lambda x: 1 // 0, [1, 2], 2, None, pool)
        assert not gc.isenabled()  # a caller's disabled collector stays disabled
    finally:
        gc.enable()
    with cf.ThreadPoolExecutor(2) as pool, pytest.raises(ZeroDivisionError):
        build_mod._map(lambda x: 1 // 0, [1, 2], 2, None, pool)
    assert gc.isenabled()  # restored after an error too
