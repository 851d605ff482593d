"""Row kinds: the declared columns of a dataset and the row <-> Arrow conversion.

A dataset's columns are

* the reserved ``sample_id`` (string), ``log_id`` (string), ``split`` (string),
  ``image_ids`` (list<string>, content ids in the dataset's camera order) and ``cameras``
  (list<string>, the camera of each image id);
* plain columns, any pyarrow type (``schema``);
* JSON columns: any JSON-able value (nested dicts, lists), stored as canonical JSON strings
  (field metadata ``drivecore.kind=json``) and decoded back on read;
* tensor columns: fixed-shape numpy arrays, stored as ``fixed_size_list<dtype>[prod(shape)]``
  with the shape and dtype in the field metadata; read back as numpy, bit-exact.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from drivecore.hashing import canonical_json, sha256_hex
from drivecore.shards.layout import CAMERAS, IMAGE_IDS, LOG_ID, RESERVED_COLUMNS, SAMPLE_ID, SPLIT

KIND_KEY = b"drivecore.kind"
SHAPE_KEY = b"drivecore.shape"
DTYPE_KEY = b"drivecore.dtype"

_TENSOR_DTYPES = {
    "float16": pa.float16(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "uint8": pa.uint8(),
    "uint16": pa.uint16(),
    "uint32": pa.uint32(),
    "uint64": pa.uint64(),
    "bool": pa.bool_(),
}


@dataclass(frozen=True)
class TensorSpec:
    """A fixed-shape numpy column: ``shape`` (no zero or negative dims) and ``dtype`` name."""

    shape: tuple[int, ...]
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if any(s <= 0 for s in self.shape):
            raise ValueError(f"tensor shape {self.shape} must have positive dims")
        if self.dtype not in _TENSOR_DTYPES:
            raise ValueError(f"tensor dtype {self.dtype!r} not one of {sorted(_TENSOR_DTYPES)}")

    @property
    def size(self) -> int:
        return int(math.prod(self.shape))


@dataclass(frozen=True)
class Columns:
    """The declared columns of a dataset (see the module docstring)."""

    fields: tuple[pa.Field, ...] = ()
    json: tuple[str, ...] = ()
    tensors: Mapping[str, TensorSpec] = field(default_factory=dict)

    @staticmethod
    def build(
        schema: pa.Schema | Sequence[pa.Field] | None = None,
        json_columns: Sequence[str] = (),
        tensor_columns: Mapping[str, TensorSpec | tuple[Sequence[int], str] | Sequence[int]] | None = None,
    ) -> Columns:
        fields = tuple(schema) if schema is not None else ()
        tensors: dict[str, TensorSpec] = {}
        for name, spec in (tensor_columns or {}).items():
            if isinstance(spec, TensorSpec):
                tensors[name] = spec
            elif len(spec) == 2 and isinstance(spec[1], str):
                tensors[name] = TensorSpec(tuple(spec[0]), spec[1])  # type: ignore[arg-type]
            else:
                tensors[name] = TensorSpec(tuple(spec))  # type: ignore[arg-type]
        names = [f.name for f in fields] + list(json_columns) + list(tensors)
        seen: set[str] = set()
        for n in names:
            if n in RESERVED_COLUMNS:
                raise ValueError(f"column {n!r} is reserved (the writer fills {RESERVED_COLUMNS})")
            if n in seen:
                raise ValueError(f"column {n!r} declared twice")
            seen.add(n)
        return Columns(fields, tuple(json_columns), tensors)

    def arrow_schema(self) -> pa.Schema:
        out = [
            pa.field(SAMPLE_ID, pa.string(), nullable=False),
            pa.field(LOG_ID, pa.string(), nullable=False),
            pa.field(SPLIT, pa.string(), nullable=False),
            pa.field(IMAGE_IDS, pa.list_(pa.string()), nullable=False),
            pa.field(CAMERAS, pa.list_(pa.string()), nullable=False),
        ]
        out += list(self.fields)
        out += [pa.field(n, pa.string(), metadata={KIND_KEY: b"json"}) for n in self.json]
        for n, t in self.tensors.items():
            meta = {
                KIND_KEY: b"tensor",
                SHAPE_KEY: json.dumps(list(t.shape)).encode(),
                DTYPE_KEY: t.dtype.encode(),
            }
            out.append(pa.field(n, pa.list_(_TENSOR_DTYPES[t.dtype], t.size), nullable=False, metadata=meta))
        return pa.schema(out)

    def describe(self) -> dict[str, Any]:
        """JSON description for the manifest (types as Arrow's strings)."""
        return {
            "schema": [{"name": f.name, "type": str(f.type)} for f in self.arrow_schema()],
            "json": list(self.json),
            "tensors": {n: {"shape": list(t.shape), "dtype": t.dtype} for n, t in self.tensors.items()},
        }

    def fingerprint(self) -> str:
        return sha256_hex(canonical_json(self.describe()))[:16]

    @property
    def user_names(self) -> list[str]:
        return [f.name for f in self.fields] + list(self.json) + list(self.tensors)


def _str_keys_only(obj: Any) -> bool:
    """True when every dict in ``obj`` (nested in dicts and lists) has only ``str`` keys."""
    # iterative, and scalars are skipped by their exact type (a waypoint list is thousands of
    # floats): the check runs on every JSON value a dataset writes
    todo = [obj]
    while todo:
        o = todo.pop()
        if isinstance(o, dict):
            for k in o:
                if type(k) is not str:
                    return False
            vals: Any = o.values()
        elif isinstance(o, list | tuple):
            vals = o
        else:
            continue
        for v in vals:
            tv = type(v)
            if tv is float or tv is str or tv is int or tv is bool or v is None:
                continue
            if isinstance(v, dict | list | tuple):
                todo.append(v)
    return True


# json.dumps with these options builds a new encoder per call (a quarter of a small row's
# encoding time); the encoder holds no state between calls, so one serves every call
_PLAIN_ENCODER = json.JSONEncoder(sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def fast_canonical_json(obj: Any) -> str:
    """:func:`drivecore.hashing.canonical_json`, with the C encoder where that gives the same
    text: plain JSON data (dicts with ``str`` keys, lists, str, int, finite float, bool, None).
    The C encoder refuses everything canonical_json converts (numpy scalars and arrays,
    dataclasses, paths, plain enums: TypeError; NaN and infinities: ValueError) and those go
    the canonical way; the one thing it would silently write differently, non-``str`` dict
    keys (sorted by value, not by text), is checked for first."""
    if _str_keys_only(obj):
        try:
            return _PLAIN_ENCODER.encode(obj)
        except (TypeError, ValueError):
            pass
    return canonical_json(obj)


def rows_to_table(columns: Columns, rows: Sequence[Mapping[str, Any]], where: str) -> pa.Table:
    """Convert row dicts (reserved columns already filled) into a table of the full schema.

    Raises ``ValueError`` naming ``where`` (log / sample) for unknown keys, wrong types or
    tensor shapes; the writer turns it into a :class:`RowError`.
    """
    schema = columns.arrow_schema()
    allowed = set(schema.names)
    for r in rows:
        extra = set(r) - allowed
        if extra:
            raise ValueError(
                f"{where}: sample {r.get(SAMPLE_ID)!r} has undeclared columns {sorted(extra)} "
                f"(declared: {columns.user_names})"
            )
    arrays: list[pa.Array] = []
    vals: list[Any]
    for f in schema:
        name = f.name
        if name in columns.tensors:
            arrays.append(_tensor_array(columns.tensors[name], name, rows, where))
            continue
        if name in columns.json:
            vals = []
            memo: dict[int, str] = {}  # one object shared by many rows (e.g. provenance): once
            for r in rows:
                try:
                    v = r.get(name)
                    if v is None:
                        vals.append(None)
                        continue
                    text = memo.get(id(v))
                    if text is None:
                        text = memo[id(v)] = fast_canonical_json(v)
                    vals.append(text)
                except (TypeError, ValueError) as e:
                    raise ValueError(
                        f"{where}: sample {r.get(SAMPLE_ID)!r}: JSON column {name!r} is not JSON-able ({e})"
                    ) from e
        else:
            vals = [r.get(name) for r in rows]
        try:
            arrays.append(pa.array(vals, type=f.type))
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"{where}: column {name!r} ({f.type}): {e}") from e
        if not f.nullable and arrays[-1].null_count:
            raise ValueError(f"{where}: column {name!r} is required but some rows lack it")
    return pa.Table.from_arrays(arrays, schema=schema)


def _tensor_array(spec: TensorSpec, name: str, rows: Sequence[Mapping[str, Any]], where: str) -> pa.Array:
    np_dtype = np.dtype(spec.dtype)
    flat = np.empty((len(rows), spec.size), dtype=np_dtype)
    for i, r in enumerate(rows):
        if r.get(name) is None:
            raise ValueError(f"{where}: sample {r.get(SAMPLE_ID)!r}: tensor column {name!r} missing")
        a = np.asarray(r[name])
        if a.shape != spec.shape:
            raise ValueError(
                f"{where}: sample {r.get(SAMPLE_ID)!r}: tensor {name!r} has shape {a.shape}, "
                f"declared {spec.shape}"
            )
        if not np.can_cast(a.dtype, np_dtype, casting="same_kind"):
            raise ValueError(
                f"{where}: sample {r.get(SAMPLE_ID)!r}: tensor {name!r} dtype {a.dtype} != {np_dtype}"
            )
        flat[i] = a.reshape(-1)
    values = pa.array(flat.reshape(-1), type=_TENSOR_DTYPES[spec.dtype])
    return pa.FixedSizeListArray.from_arrays(values, spec.size)


def row_nbytes(table: pa.Table) -> np.ndarray:
    """Approximate in-memory bytes of every row (int64 array), used to bound shard sizes.

    Deterministic: a function of the values only. Variable-length columns count their
    payload plus a 4-byte offset; other columns fall back to a per-row slice measurement.
    """
    n = table.num_rows
    total = np.zeros(n, dtype=np.int64)
    for col in table.columns:
        arr = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
        total += _array_row_nbytes(arr, n)
    return total


def _array_row_nbytes(arr: pa.Array, n: int) -> np.ndarray:
    t = arr.type
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if (
        pa.types.is_string(t)
        or pa.types.is_binary(t)
        or pa.types.is_large_string(t)
        or pa.types.is_large_binary(t)
    ):
        lens = pc.binary_length(arr).fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
        return lens + 4
    if pa.types.is_fixed_size_list(t):
        return np.full(n, int(t.list_size) * _width(t.value_type), dtype=np.int64)
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        vt = t.value_type
        lens = pc.list_value_length(arr).fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
        if pa.types.is_string(vt) or pa.types.is_binary(vt):
            flat = pc.binary_length(pc.list_flatten(arr)).fill_null(0).to_numpy(zero_copy_only=False)
            parents = pc.list_parent_indices(arr).to_numpy(zero_copy_only=False)
            payload = np.bincount(parents, weights=flat, minlength=n).astype(np.int64)
            return payload + lens * 4 + 4
        w = _width(vt)
        if w > 0:
            return lens * w + 4
    elif _has_bit_width(t):
        return np.full(n, _width(t), dtype=np.int64)
    return np.array([arr.slice(i, 1).nbytes for i in range(n)], dtype=np.int64)


def _has_bit_width(t: pa.DataType) -> bool:
    try:
        return bool(t.bit_width)
    except ValueError:
        return False


def _width(t: pa.DataType) -> int:
    return max(1, t.bit_width // 8) if _has_bit_width(t) else 0


@dataclass
class ColumnDecoder:
    """Turns a table (one row group) into a :class:`DecodedBlock` that yields per-row values.

    The block keeps the Arrow arrays (compact; the cache is sized in Arrow bytes) and converts
    one row on access (Arrow scalars, ~1 us per column); tensors are a zero-copy numpy view
    ``(n, *shape)``; JSON strings are parsed on access.
    """

    schema: pa.Schema

    def __post_init__(self) -> None:
        self.kinds: dict[str, str] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.dtypes: dict[str, np.dtype] = {}
        for f in self.schema:
            md = f.metadata or {}
            kind = md.get(KIND_KEY, b"").decode()
            self.kinds[f.name] = kind
            if kind == "tensor":
                self.shapes[f.name] = tuple(json.loads(md[SHAPE_KEY]))
                self.dtypes[f.name] = np.dtype(md[DTYPE_KEY].decode())

    def decode(self, table: pa.Table) -> DecodedBlock:
        cols: dict[str, Any] = {}
        n = table.num_rows
        for f in self.schema:
            if f.name not in table.column_names:
                continue
            col = table.column(f.name)
            arr = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
            if self.kinds[f.name] == "tensor":
                values = arr.flatten().to_numpy(zero_copy_only=False)
                cols[f.name] = values.astype(self.dtypes[f.name], copy=False).reshape(
                    (n, *self.shapes[f.name])
                )
            else:
                cols[f.name] = arr
        return DecodedBlock(cols, {k for k, v in self.kinds.items() if v == "json"}, n, table.nbytes)


@dataclass
class DecodedBlock:
    cols: dict[str, Any]
    json_cols: set[str]
    n: int
    nbytes: int

    def row(self, i: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, vals in self.cols.items():
            if isinstance(vals, np.ndarray):
                out[name] = vals[i].copy()  # the caller may mutate it; the cached block stays intact
                continue
            v = vals[i].as_py()
            if name in self.json_cols and v is not None:
                v = json.loads(v)
            out[name] = v
        return out

    def nbytes_estimate(self) -> int:
        return self.nbytes
