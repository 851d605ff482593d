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


def test_shared_map_uses_this_process_and_the_pool_and_keeps_item_order() -> None:
    import concurrent.futures as cf
    import threading
    import time

    main = threading.get_ident()
    where: dict[int, str] = {}

    def remote(x: int) -> int:
        time.sleep(0.002)
        return x * 10

    def local(i: int) -> int:
        assert threading.get_ident() == main  # the caller's own thread
        where[i] = "local"
        time.sleep(0.002)
        return items[i] * 10

    items = list(range(40))
    seen: list[int] = []
    ticks: list[int] = []
    with cf.ThreadPoolExecutor(2) as pool:
        out = build_mod._map_shared(remote, local, items, pool, 2, lambda: ticks.append(1), seen.append)
    assert out == [x * 10 for x in items] and len(ticks) == len(items)
    # every item done once, by one side: on_remote saw exactly the remote ones
    assert sorted(seen + [out[i] for i in where]) == out
    assert where and seen  # both sides took items


def test_shared_map_raises_the_first_error_and_stops_handing_out() -> None:
    import concurrent.futures as cf
    import time

    items = list(range(50))
    ran: list[int] = []
    remote_calls: list[int] = []

    def remote(x: int) -> int:
        ran.append(x)
        remote_calls.append(x)
        if len(remote_calls) == 3:  # the pool's third item, whichever it is (not timing-bound)
            raise ZeroDivisionError("remote")
        return x

    def slow_local(i: int) -> int:
        ran.append(items[i])
        time.sleep(0.01)
        return items[i]

    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(ZeroDivisionError, match="remote"):
        build_mod._map_shared(remote, slow_local, items, pool, 1, None)
    assert len(ran) < len(items)  # the rest was not handed out

    def local(i: int) -> int:
        raise KeyError("local")

    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(KeyError, match="local"):
        build_mod._map_shared(lambda x: x, local, items, pool, 1, None)


def test_shared_map_keeps_items_queued_at_the_workers_and_hands_out_in_the_given_order() -> None:
    import concurrent.futures as cf
    import threading
    import time

    items = list(range(30))
    order = build_mod._costliest_first([float(x % 7) for x in items])
    assert order[:5] == [6, 13, 20, 27, 5]  # costliest first, ties in item order
    lock = threading.Lock()
    submitted: list[int] = []
    outstanding = [0, 0]  # now, most at once

    class CountingPool:
        """Counts the items handed to the pool and not yet finished."""

        def __init__(self, pool: cf.Executor) -> None:
            self.pool = pool

        def submit(self, fn: Any, x: int) -> cf.Future[int]:
            with lock:
                submitted.append(x)
                outstanding[0] += 1
                outstanding[1] = max(outstanding[1], outstanding[0])
            fut = self.pool.submit(fn, x)

            def finished(_: Any) -> None:
                with lock:
                    outstanding[0] -= 1

            fut.add_done_callback(finished)
            return fut

    def remote(x: int) -> int:
        time.sleep(0.003)
        return x + 100

    taken_here: list[int] = []

    def local(i: int) -> int:
        taken_here.append(i)
        time.sleep(0.005)
        return items[i] + 100

    with cf.ThreadPoolExecutor(1) as pool:
        out = build_mod._map_shared(remote, local, items, CountingPool(pool), 1, None, order=order, ahead=2)
    assert out == [x + 100 for x in items]
    assert outstanding[1] == 2  # the next item was always waiting at the worker, never more
    # both sides took items in the hand-out order
    rank = {i: k for k, i in enumerate(order)}
    for taken in (submitted, taken_here):
        assert [rank[i] for i in taken] == sorted(rank[i] for i in taken)
    with cf.ThreadPoolExecutor(1) as pool, pytest.raises(ValueError, match="permutation"):
        build_mod._map_shared(remote, local, items, pool, 1, None, order=[0, 0, 1])


def test_switch_interval_is_restored_after_overlapping_builds() -> None:
    import sys

    before = sys.getswitchinterval()
    a = build_mod._prompt_hand_overs()
    b = build_mod._prompt_hand_overs()
    a.__enter__()
    assert sys.getswitchinterval() == min(before, 0.0005)
    b.__enter__()
    a.__exit__(None, None, None)  # the first one ends while the second still runs
    assert sys.getswitchinterval() == min(before, 0.0005)
    b.__exit__(None, None, None)
    assert sys.getswitchinterval() == before
    with pytest.raises(RuntimeError), build_mod._prompt_hand_overs():
        raise RuntimeError("build failed")
    assert sys.getswitchinterval() == before


def test_shared_map_error_waits_for_the_items_queued_at_the_worker() -> None:
    import concurrent.futures as cf
    import threading
    import time

    running = [0]
    calls = [0]
    lock = threading.Lock()

    def remote(x: int) -> int:
        with lock:
            running[0] += 1
            calls[0] += 1
            fail = calls[0] == 2  # the pool's second item, whichever it is
        try:
            time.sleep(0.01)
            if fail:
                raise OSError("remote failed")
            return x
        finally:
            with lock:
                running[0] -= 1

    def local(i: int) -> int:
        time.sleep(0.03)
        return i

    with cf.ThreadPoolExecutor(2) as pool, pytest.raises(OSError, match="remote failed"):
        build_mod._map_shared(remote, local, list(range(20)), pool, 1, None, ahead=3)
    assert running[0] == 0  # nothing handed to the pool is still running once it has raised


def test_handed_over_phase3_gives_the_bytes_of_a_plain_build(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = DriveVQAConfig(stride_s=1.0)
    build([store], tmp_path / "ref", cfg, progress=False)

    # the pool path run with threads for processes: the pool's logs through
    # _phase3_handed_over, sealed by the parent's writer; this process writes the others itself
    import concurrent.futures as cf

    handed: list[list[dict[str, Any]]] = []
    sealed: list[str] = []
    real_handed = build_mod._phase3_handed_over
    real_seal = DatasetWriter.seal_log

    def spy_handed(args: Any) -> list[dict[str, Any]]:
        res = real_handed(args)
        handed.append(res)
        w = build_mod._writer(Path(args[0]), args[2], args[3], args[4])
        for p in res:  # nothing of the log exists until the parent seals it
            assert not w.has_log(p["marker"]["log_id"])
        return res

    def spy_seal(self: DatasetWriter, pending: Any) -> None:
        sealed.append(pending["marker"]["log_id"])
        real_seal(self, pending)

    monkeypatch.setattr(build_mod, "_phase3_handed_over", spy_handed)
    monkeypatch.setattr(DatasetWriter, "seal_log", spy_seal)
    monkeypatch.setattr(build_mod, "_pool", lambda n: cf.ThreadPoolExecutor(n))
    build([store], tmp_path / "handed", cfg, progress=False, workers=3)
    ids = sorted(r.log_id for r in open_logs(store))
    assert sorted(sealed) == ids  # every log sealed once, whoever wrote it
    # one seal per log the pool wrote (its threads start taking logs before this process does)
    assert handed and all(len(h) == 1 for h in handed) and len(handed) <= len(ids)
    a, b = _files(tmp_path / "ref"), _files(tmp_path / "handed")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k
