"""Reading small local Parquet files (a log's tables, a dataset's parts and shards) cheaply."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def read_small_parquet(path: str | Path, columns: Sequence[str] | None = None) -> pa.Table:
    """``path`` (all columns, or ``columns``) as one table, read serially.

    ``ParquetFile.read`` skips the dataset-discovery layer of ``pq.read_table`` (about 2x faster
    for a store's small per-log tables), and on a small local file the coalescing pre-buffer and
    the thread pool cost more than they save: measured, about half the CPU of a log's table
    reads. For large files, read with ``pq.read_table`` instead."""
    return pq.ParquetFile(path, pre_buffer=False).read(
        columns=None if columns is None else list(columns), use_threads=False
    )
