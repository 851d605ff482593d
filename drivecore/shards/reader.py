"""Map-style dataset loader, image store reader, samplers and verification.

Nothing is opened at construction beyond the manifest (and, with ``verify``, a checksum pass);
Parquet files are opened lazily per process, so a :class:`ShardDataset` pickles small and is safe
in ``torch.utils.data.DataLoader`` workers (fork or spawn) without shared memory.
"""

from __future__ import annotations

import bisect
import hashlib
import os
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from drivecore.hashing import image_id_matches, rng_for
from drivecore.shards.columns import ColumnDecoder, DecodedBlock
from drivecore.shards.errors import CorruptShardError, ShardError
from drivecore.shards.images import ImageMeta, decode
from drivecore.shards.layout import CAMERAS, IMAGE_IDS, MANIFEST, read_manifest

Verify = bool | Literal["size", "full"]


def _check_file(root: Path, rec: Mapping[str, Any], full: bool) -> tuple[Path, str] | None:
    """(path, problem) for a missing / resized / altered shard, or None when it is intact."""
    path = root / rec["path"]
    if not path.is_file():
        return path, f"missing (listed in {root / MANIFEST})"
    size = path.stat().st_size
    if size != rec["bytes"]:
        return path, f"truncated or altered: {size} bytes, manifest says {rec['bytes']}"
    if full:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        if h.hexdigest() != rec["sha256"]:
            return (
                path,
                f"altered: sha256 {h.hexdigest()[:16]}... differs from the manifest's {rec['sha256'][:16]}...",
            )
    return None


def _raise_problems(problems: Sequence[tuple[Path, str]]) -> None:
    if problems:
        path, what = problems[0]
        more = "; ".join(f"{p}: {w}" for p, w in problems[1:])
        raise CorruptShardError(path, what + (f" (and {len(problems) - 1} more: {more})" if more else ""))


def verify_dataset(
    dataset_dir: str | Path, full: bool = True, splits: Sequence[str] | None = None, images: bool = True
) -> dict[str, Any]:
    """Check every shard (size, and sha256 when ``full``) against the manifest.

    Returns ``{"shards": n_checked, "bytes": total}``; raises :class:`CorruptShardError` naming
    every corrupt or missing file (the first one in ``.path``).
    """
    root = Path(dataset_dir)
    manifest = read_manifest(root)
    recs = [r for r in manifest["shards"] if splits is None or r["split"] in splits]
    if images:
        recs += manifest.get("image_shards", [])
    _raise_problems([p for r in recs if (p := _check_file(root, r, full))])
    return {"shards": len(recs), "bytes": sum(r["bytes"] for r in recs)}


class _ParquetSet:
    """Lazily opened Parquet files of one kind; row groups addressed by global row index."""

    def __init__(self, root: Path, recs: Sequence[Mapping[str, Any]]) -> None:
        self.root = root
        self.recs = list(recs)
        self._pid = -1
        self._files: dict[int, pq.ParquetFile] = {}
        self._starts: list[int] | None = None  # global first row of every row group
        self._where: list[tuple[int, int]] = []  # (file index, row group) per row group

    def _own(self) -> None:
        if self._pid != os.getpid():  # forked: never share file handles with the parent
            self._files = {}
            self._pid = os.getpid()

    def file(self, i: int) -> pq.ParquetFile:
        self._own()
        f = self._files.get(i)
        if f is None:
            path = self.root / self.recs[i]["path"]
            try:
                f = pq.ParquetFile(path, memory_map=False)
            except (OSError, pa.ArrowInvalid) as e:
                raise CorruptShardError(path, f"unreadable Parquet ({e}); run `vlmp shards verify`") from e
            self._files[i] = f
        return f

    def index(self) -> tuple[list[int], list[tuple[int, int]]]:
        if self._starts is None:
            starts: list[int] = []
            where: list[tuple[int, int]] = []
            total = 0
            for i, rec in enumerate(self.recs):
                md = self.file(i).metadata
                if md.num_rows != rec["rows"]:
                    raise CorruptShardError(
                        self.root / rec["path"], f"{md.num_rows} rows, manifest says {rec['rows']}"
                    )
                for g in range(md.num_row_groups):
                    starts.append(total)
                    where.append((i, g))
                    total += md.row_group(g).num_rows
            self._starts, self._where = starts, where
        return self._starts, self._where

    def read_group(self, g: int, columns: Sequence[str] | None = None) -> pa.Table:
        i, rg = self.index()[1][g]
        try:
            return self.file(i).read_row_group(rg, columns=list(columns) if columns is not None else None)
        except (OSError, pa.ArrowInvalid) as e:
            raise CorruptShardError(
                self.root / self.recs[i]["path"], f"unreadable row group {rg} ({e})"
            ) from e

    def locate(self, row: int) -> tuple[int, int]:
        starts, _ = self.index()
        g = bisect.bisect_right(starts, row) - 1
        return g, row - starts[g]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_files"] = {}
        state["_pid"] = -1
        return state


class ImageStore:
    """Read access to a dataset's content-addressed images (``images/*.parquet``).

    Images of one sample sit next to each other (store order is log, t_ns, camera), so a small
    per-process LRU cache of row groups (~``cache_bytes``) serves a sample's views with one read.
    """

    def __init__(self, root: Path, recs: Sequence[Mapping[str, Any]], cache_bytes: int = 64 << 20) -> None:
        self._set = _ParquetSet(root, recs)
        # Compact id index (16 bytes per image, not a dict of strings): the first 64 bits of
        # each id, sorted, with its row group and row; built lazily once per process.
        self._keys: np.ndarray | None = None
        self._loc: np.ndarray | None = None
        self._cache_bytes = int(cache_bytes)
        self._cache: OrderedDict[int, pa.Table] = OrderedDict()
        self._cached = 0

    def _index(self) -> tuple[np.ndarray, np.ndarray]:
        if self._keys is None or self._loc is None:
            starts, _ = self._set.index()
            key_parts = []
            for i in range(len(self._set.recs)):
                col = self._set.file(i).read(columns=["image_id"]).column(0)
                prefixes = "".join(pc.utf8_slice_codeunits(col, 0, 16).to_pylist())
                try:
                    raw = bytes.fromhex(prefixes)
                except ValueError as e:
                    path = self._set.root / self._set.recs[i]["path"]
                    raise CorruptShardError(path, "image ids are not hex digests") from e
                if len(raw) != 8 * len(col):
                    raise CorruptShardError(self._set.root / self._set.recs[i]["path"], "short image ids")
                key_parts.append(np.frombuffer(raw, dtype=">u8").astype(np.uint64))
            keys = np.concatenate(key_parts) if key_parts else np.zeros(0, np.uint64)
            rows = np.arange(len(keys), dtype=np.int64)
            g = np.searchsorted(np.asarray(starts, dtype=np.int64), rows, side="right") - 1
            order = np.argsort(keys, kind="stable")
            self._keys = keys[order]
            self._loc = (
                np.stack([g, rows - np.asarray(starts, dtype=np.int64)[g]], axis=1)[order]
                if len(keys)
                else np.zeros((0, 2), np.int64)
            )
        return self._keys, self._loc

    def _find(self, iid: str) -> tuple[int, int] | None:
        if not isinstance(iid, str) or len(iid) not in (32, 64):  # XXH3-128 ids; sha256 in old datasets
            return None
        try:
            k = np.uint64(int(iid[:16], 16))
        except ValueError:
            return None
        keys, loc = self._index()
        pos = int(np.searchsorted(keys, k, side="left"))
        while pos < len(keys) and keys[pos] == k:
            g, j = int(loc[pos, 0]), int(loc[pos, 1])
            if self._group(g).column("image_id")[j].as_py() == iid:
                return g, j
            pos += 1
        return None

    def __contains__(self, iid: object) -> bool:
        return isinstance(iid, str) and self._find(iid) is not None

    def __len__(self) -> int:
        return int(sum(int(r["rows"]) for r in self._set.recs))

    def _group(self, g: int) -> pa.Table:
        t = self._cache.get(g)
        if t is not None:
            self._cache.move_to_end(g)
            return t
        t = self._set.read_group(g)
        self._cache[g] = t
        self._cached += t.nbytes
        while self._cached > self._cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached -= old.nbytes
        return t

    def _locate(self, iid: str) -> tuple[int, int]:
        loc = self._find(iid)
        if loc is None:
            raise KeyError(f"image {iid!r} is not in this dataset's image store")
        return loc

    def meta(self, iid: str) -> ImageMeta:
        """Camera, log id, t_ns, width/height (pixels) and format of an image (for an image
        stored from several cameras or logs: its first occurrence)."""
        g, j = self._locate(iid)
        t = self._group(g)

        def col(name: str) -> Any:
            return t.column(name)[j].as_py()

        return ImageMeta(
            iid, col("camera"), col("log_id"), col("t_ns"), col("width"), col("height"), col("format")
        )

    def bytes(self, iid: str) -> bytes:
        """The encoded bytes; their content id is checked against ``iid`` (names the shard if not)."""
        g, j = self._locate(iid)
        data: bytes = self._group(g).column("data")[j].as_py()
        if not image_id_matches(data, iid):
            i, _ = self._set.index()[1][g]
            raise CorruptShardError(
                self._set.root / self._set.recs[i]["path"], f"image {iid[:16]}... altered"
            )
        return data

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        state["_cached"] = 0
        return state

    def iter_all(self) -> Iterator[dict[str, Any]]:
        """Every image row (image_id, camera, log_id, t_ns, width, height, format, data), store order."""
        _, where = self._set.index()
        for g in range(len(where)):
            yield from self._set.read_group(g).to_pylist()


class ShardDataset:
    """A map-style view of one split (or all): exact ``len``, random access, rows as dicts.

    Rows carry ``sample_id``, ``log_id``, ``split``, ``image_ids`` (camera order), ``cameras`` and the
    producer's columns; JSON columns come back as Python values, tensors as numpy arrays.
    Decoded row groups are kept in a per-process LRU cache of about ``cache_bytes``.
    """

    def __init__(
        self,
        path: str | Path,
        split: str | Sequence[str] | None = None,
        verify: Verify = True,
        cache_bytes: int = 256 << 20,
        columns: Sequence[str] | None = None,
    ) -> None:
        self.root = Path(path)
        self.manifest = read_manifest(self.root)
        names = list(self.manifest["splits"]["names"])
        if split is None:
            wanted = names
        else:
            wanted = [split] if isinstance(split, str) else list(split)
            for s in wanted:
                if s not in names:
                    raise ShardError(self.root / MANIFEST, f"no split {s!r} (has {names})")
        self.splits = wanted
        self.split = split if isinstance(split, str) else None
        recs = [r for s in wanted for r in self.manifest["shards"] if r["split"] == s]
        if verify:
            # Sample shards: sha256 unless "size". Image shards: sha256 only for "full", since
            # every image read is checked against its content id anyway (names the shard).
            rows_full = verify is True or verify == "full"
            img_full = verify == "full"
            problems = [p for r in recs if (p := _check_file(self.root, r, rows_full))]
            problems += [
                p for r in self.manifest["image_shards"] if (p := _check_file(self.root, r, img_full))
            ]
            _raise_problems(problems)
        self._rows = _ParquetSet(self.root, recs)
        self._len = sum(int(r["rows"]) for r in recs)
        self.images = ImageStore(self.root, self.manifest["image_shards"])
        self.columns = list(columns) if columns is not None else None
        self._cache_bytes = int(cache_bytes)
        self._cache: OrderedDict[int, DecodedBlock] = OrderedDict()
        self._cached = 0
        self._decoder: ColumnDecoder | None = None

    # ------------------------------------------------------------------ facts
    @property
    def name(self) -> str:
        return str(self.manifest["name"])

    @property
    def version(self) -> str:
        return str(self.manifest["version"])

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest["cameras"])

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"ShardDataset({self.name} {self.version}, splits={self.splits}, rows={self._len})"

    # ------------------------------------------------------------------ rows
    def _block(self, g: int) -> DecodedBlock:
        blk = self._cache.get(g)
        if blk is not None:
            self._cache.move_to_end(g)
            return blk
        table = self._rows.read_group(g, self.columns)
        if self._decoder is None:
            self._decoder = ColumnDecoder(table.schema)
        blk = self._decoder.decode(table)
        self._cache[g] = blk
        self._cached += blk.nbytes_estimate()
        while self._cached > self._cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached -= old.nbytes_estimate()
        return blk

    def __getitem__(self, index: int) -> dict[str, Any]:
        i = int(index)
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"row {index} out of range for {self._len} rows")
        g, j = self._rows.locate(i)
        return self._block(g).row(j)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(self._len):
            yield self[i]

    def table(self, columns: Sequence[str] | None = None) -> pa.Table:
        """The whole selection as one Arrow table (for analysis; loads it into memory)."""
        parts = [pq.read_table(self.root / r["path"], columns=columns) for r in self._rows.recs]
        return pa.concat_tables(parts) if parts else pa.table({})

    # ------------------------------------------------------------------ images
    def image_bytes(self, image_id: str) -> bytes:
        return self.images.bytes(image_id)

    def decode_image(
        self, image_id: str, size: tuple[int, int] | None = None, rgb: bool = True
    ) -> np.ndarray:
        """Decode one image with OpenCV: uint8 (H, W, 3), RGB unless ``rgb=False``;
        ``size`` = (width, height) in pixels to resize to."""
        try:
            return decode(self.images.bytes(image_id), size, rgb)
        except ValueError as e:
            raise CorruptShardError(self.root / "images", f"image {image_id[:16]}...: {e}") from e

    def row_images(
        self, row: Mapping[str, Any], size: tuple[int, int] | None = None, rgb: bool = True
    ) -> list[np.ndarray]:
        """The row's images, decoded, in the dataset's camera order."""
        return [self.decode_image(i, size, rgb) for i in row[IMAGE_IDS]]

    def row_cameras(self, row: Mapping[str, Any]) -> list[str]:
        """The camera name of each of the row's ``image_ids``."""
        return list(row[CAMERAS])

    # ------------------------------------------------------------------ order
    def order(self, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
        """A permutation of ``range(len)`` that is a pure function of (seed, epoch, dataset, split)."""
        if not shuffle:
            return np.arange(self._len, dtype=np.int64)
        key = f"{self.name}/{self.version}/{'+'.join(self.splits)}"
        return rng_for(seed, key, f"shards.order/epoch={int(epoch)}").permutation(self._len).astype(np.int64)

    def indices(
        self,
        seed: int,
        epoch: int,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = False,
    ) -> np.ndarray:
        """This rank's indices for an epoch: the epoch order padded by wrap-around (or cut when
        ``drop_last``) to a multiple of ``world_size``, then every ``world_size``-th from ``rank``.
        All ranks get equal lengths; together they cover every row."""
        return rank_indices(self.order(seed, epoch, shuffle), rank, world_size, drop_last)

    def sampler(
        self, seed: int, rank: int = 0, world_size: int = 1, shuffle: bool = True, drop_last: bool = False
    ) -> EpochSampler:
        return EpochSampler(self, seed, rank, world_size, shuffle, drop_last)

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        state["_cached"] = 0
        return state


def rank_indices(order: np.ndarray, rank: int, world_size: int, drop_last: bool = False) -> np.ndarray:
    """Shard an epoch order across ``world_size`` ranks with equal lengths (see ShardDataset.indices)."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} / world_size {world_size} invalid")
    n = len(order)
    if n == 0:
        return order[:0]
    if drop_last:
        total = (n // world_size) * world_size
        order = order[:total]
    else:
        total = -(-n // world_size) * world_size
        if total > n:
            reps = -(-total // n)
            order = np.tile(order, reps)[:total]
    return order[rank::world_size]


class EpochSampler:
    """An index sampler (usable as a torch ``sampler``): ``set_epoch(e)`` then iterate."""

    def __init__(
        self,
        dataset: ShardDataset,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = False,
    ) -> None:
        self.dataset = dataset
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = 0
        rank_indices(np.zeros(0, dtype=np.int64), self.rank, self.world_size)  # validates

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[int]:
        idx = self.dataset.indices(
            self.seed, self.epoch, self.rank, self.world_size, self.shuffle, self.drop_last
        )
        return iter(idx.tolist())

    def __len__(self) -> int:
        n = len(self.dataset)
        return n // self.world_size if self.drop_last else -(-n // self.world_size)


def open_dataset(
    path: str | Path,
    split: str | Sequence[str] | None = None,
    verify: Verify = True,
    cache_bytes: int = 256 << 20,
    columns: Sequence[str] | None = None,
) -> ShardDataset:
    """Open a finished dataset folder (see :class:`ShardDataset`).

    ``verify``: True checks sizes of all shards and sha256 of the selected sample shards (image
    bytes are checked against their content id on every read); "full" also hashes the image
    shards; "size" only sizes; False nothing. ``columns`` restricts the decoded columns.
    Raises :class:`IncompleteDatasetError` (no manifest), :class:`SchemaVersionError`,
    :class:`CorruptShardError` (naming the file).
    """
    return ShardDataset(path, split=split, verify=verify, cache_bytes=cache_bytes, columns=columns)
