"""Reading small local Parquet files (a log's tables, a dataset's parts and shards) cheaply."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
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


def polyline_column(table: pa.Table, name: str) -> list[np.ndarray | None]:
    """The list-of-float64 column ``name`` (a polyline per row, flattened x0, y0, x1, y1, ...) as
    one (N, 2) float64 array per row, None for a null row.

    The same values as ``np.asarray(row_list, np.float64).reshape(-1, 2)`` of each row's
    ``to_pylist`` (the same doubles), without building a Python float per coordinate: the rows
    are slices of one writable copy of the column's values (not overlapping, so each row's
    array is its own to modify)."""
    col = table.column(name).combine_chunks()
    n = len(col)
    if n == 0:
        return []
    offsets = col.offsets.to_numpy(zero_copy_only=False).tolist()
    values = np.array(col.values.to_numpy(zero_copy_only=False), np.float64)  # a copy: writable
    nulls = col.is_null().to_numpy(zero_copy_only=False).tolist() if col.null_count else [False] * n
    return [None if nulls[k] else values[offsets[k] : offsets[k + 1]].reshape(-1, 2) for k in range(n)]


def column_pylist(table: pa.Table, name: str) -> list[Any]:
    """``table.column(name).to_pylist()``: the same Python values, for a null-free integer,
    floating point or boolean column through numpy's ``tolist`` (Arrow builds a scalar object
    per value on the way to each Python value, several times the cost); other columns as
    ``to_pylist``."""
    col = table.column(name)
    t = col.type
    if col.null_count == 0 and (pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)):
        return col.to_numpy().tolist()  # type: ignore[no-any-return]
    return col.to_pylist()  # type: ignore[no-any-return]
