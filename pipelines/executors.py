"""Executors that run the same per-log tasks locally (process pool) or on Ray.

A task is a picklable top-level function ``fn(item) -> result``. Failures are retried
(``retries`` times) and then reported per item instead of sinking the run: ``map`` returns one
:class:`TaskOutcome` per item, in the order of ``items``, so outputs never depend on scheduling.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from drivecore.errors import ConfigError, MissingExtraError


@dataclass
class TaskOutcome:
    item: Any
    ok: bool
    result: Any = None
    error: str = ""
    attempts: int = 1
    seconds: float = 0.0


def _run_with_retries(fn: Callable[[Any], Any], item: Any, retries: int) -> TaskOutcome:
    t0 = time.perf_counter()
    err = ""
    for attempt in range(1, retries + 2):
        try:
            return TaskOutcome(item, True, fn(item), "", attempt, time.perf_counter() - t0)
        except Exception as e:  # a bad log must not sink the run: record and go on
            err = f"{type(e).__name__}: {e}"
            last_tb = traceback.format_exc(limit=3)
    return TaskOutcome(item, False, None, err + "\n" + last_tb, retries + 1, time.perf_counter() - t0)


class LocalExecutor:
    """A process pool with ``workers`` processes (``workers=1`` runs in-process).

    The pool is started on the first parallel ``map`` and kept warm for the next ones (one run's
    stages share it), so the per-stage cost of starting interpreters and importing the products
    in every worker is paid once per run; :meth:`shutdown` ends it. Tasks are pure functions of
    their item, so a reused worker gives the same results as a fresh one. A pool broken by a
    worker that died is replaced on the next ``map``."""

    name = "local"

    def __init__(self, workers: int = 1, retries: int = 1) -> None:
        if workers < 1:
            raise ConfigError("--workers must be >= 1")
        self.workers = workers
        self.retries = retries
        self._pool: cf.ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _get_pool(self, fresh: bool = False) -> cf.ProcessPoolExecutor:
        with self._lock:
            if fresh and self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            if self._pool is None:
                ctx = mp.get_context("spawn")  # spawn: no inherited locks/threads (torch, rich) in workers
                self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)
            return self._pool

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        on_done: Callable[[TaskOutcome], None] | None = None,
    ) -> list[TaskOutcome]:
        if self.workers == 1 or len(items) <= 1:
            out = []
            for it in items:
                o = _run_with_retries(fn, it, self.retries)
                if on_done:
                    on_done(o)
                out.append(o)
            return out
        results: list[TaskOutcome | None] = [None] * len(items)
        pool = self._get_pool()
        try:
            futs = {pool.submit(_run_with_retries, fn, it, self.retries): i for i, it in enumerate(items)}
        except BrokenProcessPool:  # a worker of an earlier map died: start a new pool
            pool = self._get_pool(fresh=True)
            futs = {pool.submit(_run_with_retries, fn, it, self.retries): i for i, it in enumerate(items)}
        for fut in cf.as_completed(futs):
            i = futs[fut]
            try:
                o = fut.result()
            except Exception as e:  # the worker process itself died
                o = TaskOutcome(items[i], False, None, f"worker died: {type(e).__name__}: {e}", 1)
            results[i] = o
            if on_done:
                on_done(o)
        return [r for r in results if r is not None]

    def shutdown(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None


class RayExecutor:
    """The same tasks as Ray remote functions (``pip install 'vlmplanner-toolkit[ray]'``)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, retries: int = 1) -> None:
        try:
            import ray
        except ImportError as e:
            raise MissingExtraError("ray", "ray") from e
        self.ray = ray
        self.retries = retries
        self._started_here = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {
                "include_dashboard": False,
                "log_to_driver": False,
                "ignore_reinit_error": True,
            }
            if address:
                kw["address"] = address
            elif num_cpus:
                kw["num_cpus"] = num_cpus
            ray.init(**kw)
            self._started_here = True

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        on_done: Callable[[TaskOutcome], None] | None = None,
    ) -> list[TaskOutcome]:
        ray = self.ray
        remote = ray.remote(max_retries=0)(_run_with_retries)
        refs = [remote.remote(fn, it, self.retries) for it in items]
        index = {r: i for i, r in enumerate(refs)}
        results: list[TaskOutcome | None] = [None] * len(items)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                i = index[r]
                try:
                    o = ray.get(r)
                except Exception as e:  # the worker died (OOM, killed)
                    o = TaskOutcome(items[i], False, None, f"ray worker failed: {type(e).__name__}: {e}", 1)
                results[i] = o
                if on_done:
                    on_done(o)
        return [r for r in results if r is not None]

    def shutdown(self) -> None:
        if self._started_here:
            self.ray.shutdown()


def create_executor(
    name: str, workers: int = 1, address: str | None = None, retries: int = 1
) -> LocalExecutor | RayExecutor:
    if name == "local":
        return LocalExecutor(workers, retries)
    if name == "ray":
        return RayExecutor(address, num_cpus=workers, retries=retries)
    raise ConfigError(f"unknown executor {name!r}; known: local, ray")
