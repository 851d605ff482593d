"""Bulk work without full garbage-collector sweeps of the caller's heap.

A dataset build allocates hundreds of thousands of short-lived containers; each time enough of
them survive, CPython's oldest-generation collection traverses every tracked object of the
process, the imported modules of numpy, pyarrow, shapely and torch included. Measured on the
24-log DriveVQA bench build in one process: two such sweeps cost 80-200 ms of a 2.5 s build,
the young-generation ones ~50 ms. :func:`frozen_heap` moves the objects that exist when the
work starts to the permanent generation (``gc.freeze``) for its duration, so the sweeps during
the work only look at what the work itself made; they are handed back (``gc.unfreeze``) when
the outermost block exits. Garbage that existed before is only collected later, not lost, and
nothing the work computes depends on it. The build pool's workers freeze once at start-up
instead (:mod:`drivevqa._preload`).
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Iterator

_lock = threading.Lock()
_depth = 0


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the current heap out of the collector for the block (nestable, thread-safe: only
    the outermost exit unfreezes)."""
    global _depth
    with _lock:
        _depth += 1
        if _depth == 1:
            gc.freeze()
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                gc.unfreeze()
