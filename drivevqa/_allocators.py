"""Allocator settings for processes that live for one build (the pool workers, the CLI).

Such a process pays for a large allocation in kernel time: every page is faulted in for the
first time. Arrow's default jemalloc pool (fresh arenas fault and purge their pages) and numpy's
transparent-huge-page advice (the kernel zeroes a 2 MiB page where a few KiB are touched) made
that several times what the work needed; see :mod:`drivevqa._preload` for the figures. Neither
setting changes any output. Imports nothing heavy: it must run before numpy and pyarrow load.
"""

from __future__ import annotations

import os

SHORT_LIVED = {"NUMPY_MADVISE_HUGEPAGE": "0", "ARROW_DEFAULT_MEMORY_POOL": "system"}


def use_short_lived_allocators() -> None:
    """Set the variables (an explicit setting in the environment is kept); effective only
    before numpy and pyarrow are imported, which read them once."""
    for k, v in SHORT_LIVED.items():
        os.environ.setdefault(k, v)
