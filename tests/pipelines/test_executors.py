"""The local executor's warm pool: reused across maps, replaced when a worker died."""

from __future__ import annotations

import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipelines.executors import LocalExecutor


def _pid(_x: int) -> int:
    return os.getpid()


def _die(x: int) -> int:
    if x == 1:
        os._exit(3)  # the worker process itself dies (what a segfault or an OOM kill looks like)
    return x


def test_one_pool_serves_every_map_until_shutdown() -> None:
    ex = LocalExecutor(2, retries=0)
    try:
        first = {o.result for o in ex.map(_pid, list(range(6)))}
        second = {o.result for o in ex.map(_pid, list(range(6)))}
        # the second map ran in the workers the first one started: no new interpreters
        assert second <= first and os.getpid() not in first
        ex.shutdown()
        third = {o.result for o in ex.map(_pid, list(range(6)))}
        assert not third & first  # a new pool after shutdown
    finally:
        ex.shutdown()


def test_a_dead_worker_is_reported_and_the_next_map_gets_a_new_pool() -> None:
    ex = LocalExecutor(2, retries=0)
    try:
        out = ex.map(_die, [0, 1, 2])
        assert not out[1].ok and "worker died" in out[1].error
        again = ex.map(_pid, [0, 1, 2])
        assert all(o.ok for o in again)
    finally:
        ex.shutdown()


def _preloaded() -> list[str]:
    return [m for m in ("torch", "transformers", "peft", "planner.vlm.model") if m in sys.modules]


def _in_a_training_process() -> list[str]:
    import concurrent.futures as cf

    from pipelines.train_stage import start_training_processes, training_context

    start_training_processes()
    with cf.ProcessPoolExecutor(1, mp_context=training_context()) as pool:
        return pool.submit(_preloaded).result()


def test_training_processes_fork_with_torch_and_the_planner_imported() -> None:
    """The training forkserver's preload imports (an ImportError there would be silent: every
    training process would import torch again). In a fresh interpreter, so no forkserver that
    another test started decides the preload."""
    if "forkserver" not in mp.get_all_start_methods():
        pytest.skip("no forkserver on this platform: training processes are spawned")
    repo = Path(__file__).resolve().parents[2]
    code = (
        f"import sys; sys.path.insert(0, {str(repo)!r}); "
        "from tests.pipelines.test_executors import _in_a_training_process as f; print(f())"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=repo)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == str(["torch", "transformers", "peft", "planner.vlm.model"])
