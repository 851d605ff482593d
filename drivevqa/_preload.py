"""Imported once by the build pool's forkserver, so that every forked worker starts warm.

Without it each worker pays, on its first log, for the lazy imports of the first parquet read
(``pyarrow.dataset``), of the seeded RNGs (``numpy.random``), of ``numpy.ma`` (which the first
``np.unique`` imports: ~10 ms) and for parsing the default templates (tens of ms per worker and build: a noticeable share of a small build). Importing
has no other effect: the template cache is keyed by the file's path and content. The objects
created so far are then frozen out of the garbage collector (``gc.freeze``): the forked workers
neither rescan them in every collection nor copy their pages by touching them.

The workers are fresh processes that live for one build, and on them a large allocation is
paid in kernel time: every page is faulted in for the first time. Two allocator settings made
that cost several times what the work itself needed (measured on the 8-log realistic bench,
two fresh workers per build: 0.33 s of system time in the describe phase against 0.03 s in
one long-lived process, for the same 0.9 s of user time): Arrow's default jemalloc pool, whose
fresh arenas fault and purge their pages, and numpy's transparent-huge-page advice, which has
the kernel zero (and compact memory for) a 2 MiB page where a few KiB are touched. So the
forkserver, and every worker forked from it, uses the system allocator for Arrow and no huge
page advice for numpy (with both: 0.05 s). The build's parent process is not touched; an
explicit setting of either variable in the environment is kept. Neither changes any output.
"""

from __future__ import annotations

import gc

from drivevqa._allocators import use_short_lived_allocators

use_short_lived_allocators()  # before numpy and pyarrow are imported

import numpy.ma  # noqa: E402, F401
import numpy.random  # noqa: E402, F401
import pyarrow.dataset  # noqa: E402, F401
import pyarrow.parquet  # noqa: E402, F401
import shapely  # noqa: E402, F401

import drivevqa.build  # noqa: E402, F401
from drivevqa.templates import load_templates  # noqa: E402

load_templates()
gc.freeze()
