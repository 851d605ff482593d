"""Streaming, resumable, deterministic dataset writer (two phases).

Phase 1 (any number of processes, any log order): each log's rows and images are written as
part files under ``.parts/logs/`` (atomic; a log's ``.json`` marker, written last, means the log is
complete). Phase 2 (:meth:`DatasetWriter.finalize`, one process): a plan is computed from the
markers alone (rows sorted by split, log id, sample id; images de-duplicated by content id),
then every shard of the plan is written atomically, then the data card, then ``manifest.json``.
A log's images are encoded once, in their final form, when the log is committed; the merge
hard-links that file into ``images/`` (rewriting it only to drop images an earlier log stored,
which a producer avoids by naming them up front: :meth:`LogWriter.stored_elsewhere`).
A crash anywhere leaves complete parts and complete shards, which the rerun keeps; the result is
byte-identical to an uninterrupted run because it is a pure function of the complete parts.

Durability: a log's image part is fsynced before its marker is written (and the marker itself is
fsynced), so a marker never names an image part a machine crash could lose; the seal (those two
fsyncs) may run after the commit returns, on a thread or in another process
(:meth:`DatasetWriter.deferred_commits`, :meth:`DatasetWriter.handed_over_commits`), in the
same order. Shards, the card and the manifest are fsynced. The merge's plan hash and per-shard
done records only save work on a rerun: they are not fsynced, and a torn one is redone.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import json
import logging
import mmap
import os
import re
import shutil
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence, Set
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from drivecore.atomic_io import atomic_write_bytes, atomic_write_json, clean_temp_files
from drivecore.direct_io import DirectFile, write_whole_file
from drivecore.hashing import canonical_json, file_sha256, fingerprint, sha256_hex, stable_id
from drivecore.parquet_io import read_small_parquet
from drivecore.provenance import generator_info, library_versions
from drivecore.schema import NUPLAN_CAMERAS, ImageRecord
from drivecore.shards.columns import Columns, TensorSpec, row_nbytes, rows_to_table
from drivecore.shards.errors import DatasetMismatchError, RowError, ShardError
from drivecore.shards.images import IMAGE_SCHEMA, image_id, sniff
from drivecore.shards.layout import (
    CAMERAS,
    CARD,
    DATASET_FORMAT,
    IMAGE_IDS,
    IMAGES_DIR,
    LOG_ID,
    MANIFEST,
    PARTS_DIR,
    SAMPLE_ID,
    SHARDS_SCHEMA_VERSION,
    SPLIT,
    assign_split,
    check_split_name,
    image_shard_name,
    normalize_ratios,
    shard_name,
)
from drivecore.store import is_store

log = logging.getLogger(__name__)

DEFAULT_SPLITS: dict[str, float] = {"train": 0.8, "val": 0.1, "test": 0.1}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
_SHARD_FILE_RE = re.compile(r"^[a-z][a-z0-9_]*-\d{5}\.parquet$")
_IMAGE_ROW_GROUP = 16  # images per row group: random access reads ~16 images, not a whole shard
_ROW_GROUP_TARGET_BYTES = 1 << 20
_ROW_GROUP_MAX_ROWS = 128
_PUBLIC_MODE = 0o644  # published files are world-readable (temp files are created 0600)
# finalize keeps the logs' rows parts it reads for the sample-id check, for the shard writes,
# up to this many bytes in all (parts are uncompressed: about their size in memory)
_PART_CACHE_BYTES = 64 << 20
# Parts are intermediate and read once: no compression, dictionaries or statistics (cheapest to
# encode; JPEG bytes do not compress anyway).
_PART_KW: dict[str, Any] = {"compression": "none", "use_dictionary": False, "write_statistics": False}


def _sample_parquet_kw(table: pa.Table, nbytes: int) -> dict[str, Any]:
    per_row = max(1, nbytes // max(1, table.num_rows))
    rg = int(min(_ROW_GROUP_MAX_ROWS, max(8, _ROW_GROUP_TARGET_BYTES // per_row)))
    # snappy: read by every Parquet reader, and a random-access row-group read costs about half
    # of zstd's (measured: 0.3 vs 0.6-0.9 ms CPU per 128-row group)
    return {"compression": "snappy", "row_group_size": rg, "write_statistics": True}


def _image_parquet_kw() -> dict[str, Any]:
    comp = {n: "snappy" for n in IMAGE_SCHEMA.names}
    comp["data"] = "none"  # encoded JPEG/PNG does not compress; skipping saves CPU
    return {
        "compression": comp,
        "row_group_size": _IMAGE_ROW_GROUP,
        "use_dictionary": ["camera", "log_id", "format"],
        "write_statistics": ["t_ns"],  # min/max of random hashes would prune nothing
    }


def _table_bytes(table: pa.Table, **kw: Any) -> pa.Buffer:
    """The Parquet file as one Arrow buffer (supports the buffer protocol: hash and write it
    without a copy)."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **kw)
    return sink.getvalue()


def _binary_column(
    blobs: Sequence[bytes | memoryview], spans: Sequence[tuple[int, int, int] | None] = ()
) -> pa.Array:
    """A binary array of ``blobs`` built with at most one copy of their bytes (one join into the
    data buffer), not one Python-level conversion per value.

    ``spans`` (optional, one per blob): ``(buffer, start, end)`` when the blob is the byte range
    ``start:end`` of a read buffer of :meth:`LogWriter.add_store_images`. When every blob is such a range and they follow each other without a gap in one buffer (the
    store's gathered read in the part's order), the column is a view of that buffer: no copy."""
    lens = np.fromiter((len(b) for b in blobs), np.int64, len(blobs))
    total = int(lens.sum())
    if total >= (1 << 31) - 1:  # int32 offsets of pa.binary() would overflow: let Arrow chunk it
        return pa.array([bytes(b) for b in blobs], pa.binary())
    offsets = np.zeros(len(blobs) + 1, np.int32)
    np.cumsum(lens, out=offsets[1:])
    view = _contiguous(spans, len(blobs))
    if view is not None:
        return pa.Array.from_buffers(pa.binary(), len(blobs), [None, pa.py_buffer(offsets), view])
    data = b"".join(blobs)
    return pa.Array.from_buffers(pa.binary(), len(blobs), [None, pa.py_buffer(offsets), pa.py_buffer(data)])


def _contiguous(spans: Sequence[tuple[Any, int, int] | None], n: int) -> pa.Buffer | None:
    """The one buffer range the ``spans`` cover back to back, or None."""
    if n == 0 or len(spans) != n or any(sp is None for sp in spans):
        return None
    base, start, end = spans[0]  # type: ignore[misc]
    for sp in spans[1:]:
        b, s0, s1 = sp  # type: ignore[misc]
        if b is not base or s0 != end:
            return None
        end = s1
    return pa.py_buffer(base)[start:end]


def _write_rows_part(path: Path, data: pa.Buffer) -> None:
    """A log's rows part: temp file + rename, no fsync. It only needs to survive a killed
    process (a machine crash can at worst truncate one, which the merge detects by size); the
    image parts, which become dataset files by hard link, are durable (:func:`_write_parquet`)."""
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(memoryview(data))
    os.replace(tmp, path)


class _HashingSink:
    """A write-only file object that hashes (sha256) what it writes: Parquet goes straight into
    the file, hashed on the way, instead of into a growing in-memory buffer first (one copy and
    a reallocation chain less for a part of image bytes)."""

    def __init__(self, f: Any) -> None:
        self._f = f
        self.sha256 = hashlib.sha256()
        self.size = 0
        self.closed = False

    def write(self, data: Any) -> int:
        self.sha256.update(data)
        n = self._f.write(data)
        self.size += n
        return int(n)

    def flush(self) -> None:
        self._f.flush()

    def tell(self) -> int:
        return self.size

    def writable(self) -> bool:
        return True

    def close(self) -> None:  # the caller closes the real file
        self.closed = True


def _write_parquet(path: Path, table: pa.Table, **kw: Any) -> tuple[int, str]:
    """Write ``table`` as Parquet (``kw``: the writer options) to ``path`` durably: a temp file
    beside it, hashed on the way, fsynced, renamed into place. Returns (bytes, sha256 hex); the
    bytes are those of :func:`_table_bytes`. The one write path of image parts and shards: they
    are megabytes written once and not read back here, so past the page cache where the system
    allows (:mod:`drivecore.direct_io`)."""
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")
    size, digest = _write_parquet_unsynced(tmp, table, sync=True, **kw)
    os.replace(tmp, path)
    return size, digest


def _write_parquet_unsynced(tmp: Path, table: pa.Table, *, sync: bool = False, **kw: Any) -> tuple[int, str]:
    """:func:`_write_parquet` into the temp file ``tmp`` itself, not renamed and (unless
    ``sync``) not fsynced: the file holds all its bytes, :func:`_fsync_path` makes them durable
    later (an image part is sealed after the rest of its log: :meth:`DatasetWriter.seal_log`).

    The file is encoded into one page-aligned buffer by Arrow's own sink, then hashed and written
    from it (:func:`drivecore.direct_io.write_whole_file`: whole blocks with ``O_DIRECT``, no
    copy). Measured on the 24-log bench's 140 MB of image parts: 0.25 s of CPU against 0.33 s
    through a Python sink, which Arrow hands a new ``bytes`` copy of every page and whose bytes
    :class:`DirectFile` copies again into its blocks. The bytes are the same (a sink does not
    change what the Parquet writer writes); should the encoding not fit the buffer (it is sized
    from a generous bound, :func:`_parquet_size_bound`; a write past it raises, and the result
    is checked: :func:`_parquet_complete`), it is redone in a larger one, then through the
    Python sink."""
    bound = _parquet_size_bound(table, kw)
    for _ in range(_ENCODE_TRIES):
        buf = _take_encode_buffer(bound)
        try:
            sink = pa.FixedSizeBufferWriter(pa.py_buffer(buf))
            try:
                pq.write_table(table, sink, **kw)
            except (OSError, pa.ArrowException):
                # past the buffer's end (or a bad table: the Python sink below raises it again)
                n = -1
            else:
                n = sink.tell()
            sink.close()
            del sink
            if n >= 0 and _parquet_complete(buf, n):
                return n, _hash_while_writing(tmp, buf, n, sync)
        finally:
            _give_encode_buffer(buf)
        bound *= 4
    log.debug("%s: Parquet encoding exceeded its buffer; writing through a Python sink", tmp)
    with DirectFile(tmp) as df:
        hs = _HashingSink(df)
        pq.write_table(table, hs, **kw)
        if sync:
            df.sync()
    return hs.size, hs.sha256.hexdigest()


def _write_image_part(tmp: Path, table: pa.Table) -> dict[str, Any]:
    """Write a log's image part ``table`` as the unsynced temp file ``tmp``; its marker entry
    (size in bytes and sha256)."""
    size, digest = _write_parquet_unsynced(tmp, table, **_image_parquet_kw())
    return {"bytes": size, "sha256": digest}


def _hash_while_writing(path: Path, buf: mmap.mmap, n: int, sync: bool) -> str:
    """Write the first ``n`` bytes of ``buf`` as ``path`` (:func:`write_whole_file`) and return
    their sha256 hex. Both release the GIL: the file is written on a short-lived thread while
    this one hashes, so the hash costs no wall time where the disk is the slower of the two (a
    core otherwise idle waiting for the direct write). A small file is done in line."""
    if n < _OVERLAP_MIN_BYTES:
        with memoryview(buf) as mv, mv[:n] as data:
            digest = hashlib.sha256(data).hexdigest()
        write_whole_file(path, buf, n, sync=sync)
        return digest
    err: list[BaseException] = []

    def write() -> None:
        try:
            write_whole_file(path, buf, n, sync=sync)
        except BaseException as e:  # re-raised in the caller's thread
            err.append(e)

    t = threading.Thread(target=write, name=f"write-{path.name}", daemon=True)
    t.start()
    try:
        with memoryview(buf) as mv, mv[:n] as data:
            digest = hashlib.sha256(data).hexdigest()
    finally:
        t.join()
    if err:
        raise err[0]
    return digest


_OVERLAP_MIN_BYTES = 1 << 20  # below this a thread start costs about what the overlap saves
_ENCODE_TRIES = 2
_ENCODE_KEEP_BYTES = 64 << 20  # encode buffers up to this size are kept for the next file
_ENCODE_POOL: list[mmap.mmap] = []
_ENCODE_LOCK = threading.Lock()


def _parquet_size_bound(table: pa.Table, kw: Mapping[str, Any]) -> int:
    """A generous upper bound of the Parquet file of ``table`` (bytes): twice the data (snappy
    can grow incompressible bytes by ~17%; plain encoding adds a length per value), 64 bytes per
    value and column (levels, lengths), 64 KiB per row group and column (page headers and
    statistics, up to 4 KiB per min/max), and 4 MiB for the footer. Only address space: the
    pages of an anonymous map are touched as far as the file reaches."""
    rows, cols = table.num_rows, max(1, table.num_columns)
    rg = int(kw.get("row_group_size") or 1 << 20)
    groups = max(1, -(-rows // max(1, rg)))
    return 2 * int(table.nbytes) + 64 * rows * cols + (64 << 10) * groups * cols + (4 << 20)


def _take_encode_buffer(size: int) -> mmap.mmap:
    """A page-aligned anonymous map of at least ``size`` bytes (a kept one when one fits)."""
    with _ENCODE_LOCK:
        for i, b in enumerate(_ENCODE_POOL):
            if len(b) >= size:
                return _ENCODE_POOL.pop(i)
    step = 1 << 20
    return mmap.mmap(-1, -(-size // step) * step)


def _give_encode_buffer(buf: mmap.mmap) -> None:
    """Keep ``buf`` for the next file (at most two, the largest), so that its pages, once
    faulted in, serve every later part of the process."""
    if len(buf) > _ENCODE_KEEP_BYTES:
        return
    with _ENCODE_LOCK:
        _ENCODE_POOL.append(buf)
        _ENCODE_POOL.sort(key=len, reverse=True)
        del _ENCODE_POOL[2:]


def _parquet_complete(buf: mmap.mmap, n: int) -> bool:
    """Whether the first ``n`` bytes of ``buf`` are a whole Parquet file as its writer meant it:
    magic at both ends, a readable footer, and column chunks that follow each other from byte 4
    to the footer without a gap or an overlap. Arrow's sink raises for a write past the buffer's
    end (the writer then gives up); this check is the second guard that no file written from
    the buffer can be a cut one (a refused page leaves a chunk shorter than the footer says)."""
    if n < 12 or n > len(buf) or buf[:4] != b"PAR1" or buf[n - 4 : n] != b"PAR1":
        return False
    footer = int.from_bytes(buf[n - 8 : n - 4], "little")
    end = n - 8 - footer
    if end < 4:
        return False
    try:
        with memoryview(buf) as mv:
            meta = pq.read_metadata(pa.BufferReader(pa.py_buffer(mv[:n])))
    except (pa.ArrowException, OSError, ValueError):
        return False
    spans = []
    for g in range(meta.num_row_groups):
        rg = meta.row_group(g)
        for c in range(rg.num_columns):
            cc = rg.column(c)
            start = cc.data_page_offset
            if cc.has_dictionary_page and cc.dictionary_page_offset is not None:
                start = min(start, cc.dictionary_page_offset)
            spans.append((start, start + cc.total_compressed_size))
    pos = 4
    for a, b in sorted(spans):
        if a != pos:
            return False
        pos = b
    return pos == end


def _fsync_path(path: str | Path) -> None:
    """fsync a written file by name (any descriptor of a file flushes the file's data and size)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_cache(path: Path, obj: Any) -> None:
    """An atomic JSON file that only saves work on a rerun (a merge's plan hash and per-shard
    done records): renamed into place without an fsync. A killed process leaves it whole or
    absent; a machine crash may also leave it missing or torn, which its readers treat as
    absent (the shard is written again, to the same bytes), so its durability buys nothing.
    Compact (the C encoder; a done record holds the shard's card counts, and pretty-printing
    them took the pure-Python encoder several ms per shard): only this module reads it."""
    atomic_write_bytes(path, _plain_dumps(obj).encode("utf-8"), durable=False)


def _store_fingerprint(p: Path) -> dict[str, Any]:
    """Fingerprint of a scene store (or one log folder of it) that does not grow with the
    image bytes.

    A complete log is covered by its ``manifest.json``, which lists the sha256 of every file of
    the log (the image bytes through the digests of the image index), so its manifest's hash
    stands for the whole log; hashing the files again, as :func:`drivecore.hashing.fingerprint`
    does for a plain folder, reads every image. Other files of the store folder (e.g. sidecar
    JSON) are hashed as they are; folders without a manifest (incomplete logs, invisible to
    readers) are left out."""
    if (p / "manifest.json").is_file():
        logs, loose = [p], []
    else:
        entries = sorted(p.iterdir())
        logs = [c for c in entries if (c / "manifest.json").is_file()]
        loose = [c for c in entries if c.is_file()]
    items: list[tuple[str, str, int]] = []
    for d in logs:
        m = d / "manifest.json"
        data = m.read_bytes()
        try:
            files = json.loads(data).get("files", {})
        except json.JSONDecodeError as e:
            raise ShardError(m, f"unreadable scene-store manifest ({e})") from e
        size = len(data) + sum(int(f.get("bytes", 0)) for f in files.values())
        items.append((m.relative_to(p).as_posix(), hashlib.sha256(data).hexdigest(), size))
    for f in loose:
        items.append((f.name, file_sha256(f), f.stat().st_size))
    h = hashlib.sha256()
    for rel, digest, _ in sorted(items):
        h.update(rel.encode() + b"\0" + digest.encode() + b"\0")
    return {
        "path": str(p),
        "size": sum(n for _, _, n in items),
        "sha256": h.hexdigest(),
        "scheme": "scene-store-manifests",
    }


def _plain_dumps(obj: Any) -> str:
    """Canonical JSON of data that is already plain JSON (markers, plans): the C encoder."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def _plain_json(obj: Any) -> Any:
    return json.loads(canonical_json(obj))


class LogWriter:
    """Collects one log's images and rows; :meth:`commit` writes them as atomic part files.

    Use as a context manager (commits on clean exit, discards on an exception). Add a log's
    images before the rows that reference them.
    """

    def __init__(self, writer: DatasetWriter, log_id: str, split: str) -> None:
        self._w = writer
        self.log_id = log_id
        self.split = split
        self._rows: list[dict[str, Any]] = []
        self._images: dict[str, tuple[str, int, int, int, str, bytes | memoryview]] = {}
        self._cams: dict[str, set[str]] = {}  # byte-identical frames may come from several cameras
        self._elsewhere: set[str] = set()
        # image id -> (read buffer, start, end) of the bytes add_store_images gathered
        self._spans: dict[str, tuple[Any, int, int]] = {}
        self._done = False

    def stored_elsewhere(self, ids: Iterable[str]) -> None:
        """Declare image ids that a log earlier in log-id order of this dataset stores too: rows
        still reference them (add them as usual), but this log's part leaves their bytes out, so
        the part is final as it is (the merge links it instead of rewriting it without them).
        The merge checks that an earlier log does store each of them."""
        self._elsewhere.update(ids)

    def add_image(
        self,
        data: bytes | memoryview,
        camera: str,
        t_ns: int,
        width: int = 0,
        height: int = 0,
        format: str = "",
        *,
        known_id: str | None = None,
    ) -> str:
        """Store one encoded image (once per content) and return its id (``image_id(data)``, XXH3-128 hex).

        ``width``/``height`` (pixels) and ``format`` are read from the JPEG/PNG header when 0/"".
        ``known_id`` is the content id of ``data`` when the caller already has it from a checked
        source (a scene store's image index, :meth:`add_store_images`): it is used instead of
        hashing the bytes again. ``data`` may be a read-only byte view (kept, not copied, until
        the log is committed).
        """
        if camera not in self._w._cam_index:
            raise RowError(
                f"log {self.log_id}",
                f"image of camera {camera!r}, not one of the dataset's {self._w.cameras}",
            )
        if not isinstance(data, (bytes, memoryview)):
            data = bytes(data)
        iid = known_id if known_id is not None else image_id(data)
        self._cams.setdefault(iid, set()).add(camera)
        if iid in self._images:
            return iid
        # the header is enough for the format and size (sniff stops at the frame header)
        fmt, w, h = sniff(data) if not (width and height and format) else (format, width, height)
        self._images[iid] = (
            camera,
            int(t_ns),
            int(width or w),
            int(height or h),
            format or fmt or "bin",
            data,
        )
        return iid

    def add_record(self, rec: ImageRecord) -> str:
        """:meth:`add_image` for a :class:`drivecore.schema.ImageRecord` holding its bytes."""
        if rec.data is None:
            raise RowError(f"log {self.log_id}", f"image {rec.camera}@{rec.t_ns} has no bytes")
        return self.add_image(rec.data, rec.camera, rec.t_ns, rec.width, rec.height, rec.format)

    def add_store_images(
        self,
        reader: Any,
        refs: Iterable[tuple[str, int]],
        sizes: Mapping[str, tuple[int, int]] | None = None,
    ) -> list[str]:
        """Add the images (camera, t_ns) of a scene-store log (:class:`drivecore.store.LogReader`)
        and return their ids in the order of ``refs``.

        The ids are the digests in the store's image index, which the store writer took
        from the very bytes it wrote; the index is first checked against the log's manifest
        (:meth:`LogReader.check_image_index`: a cheap check, the bytes are not rehashed). A
        reader of the dataset still checks every image against its id
        (:meth:`drivecore.shards.reader.ImageStore.bytes`). The bytes are gathered into one
        buffer (:meth:`LogReader.read_images`) and kept as views of it until the commit.
        ``sizes``: (width, height) in pixels per camera; by default the index's, else the header's.
        """
        refs = [(str(c), int(t)) for c, t in refs]
        # first-seen order: of several images with identical bytes, the first one added is the
        # one stored (as with add_image)
        uniq = list(dict.fromkeys(refs))
        reader.check_image_index()
        rows = reader.image_rows
        # Bytes are read only for images this log's part stores: not for those an earlier log
        # stores (stored_elsewhere), nor for a second (camera, t_ns) of bytes already added. They
        # are read in the order the part will hold them (t_ns, camera), so the part's data column
        # is a view of the read buffer (no copy; :func:`_binary_column`).
        want: dict[str, tuple[str, int]] = {}
        for cam, t in uniq:
            iid = rows[(cam, t)][2]
            if iid not in self._elsewhere and iid not in self._images:
                want.setdefault(iid, (cam, t))
        order = sorted(want.values(), key=lambda k: (k[1], k[0]))
        data, bounds = reader.read_images(order)
        view = memoryview(data).toreadonly()
        b = bounds.tolist()
        got = {k: (b[i], b[i + 1]) for i, k in enumerate(order)}
        ids: dict[tuple[str, int], str] = {}
        for cam, t in uniq:
            _, _, iid, fmt, w, h = rows[(cam, t)]
            if sizes is not None and cam in sizes:
                w, h = sizes[cam]
            span = got.get((cam, t))
            if span is None:  # not read: stored elsewhere, or bytes added before (earlier in uniq)
                ids[(cam, t)] = self._add_known(iid, cam, t, w, h, fmt)
                continue
            blob = view[span[0] : span[1]]
            # the format as the header says (what add_image records), the size as given
            if w and h:
                f = sniff(blob[:32])[0]
            else:
                f, w, h = sniff(blob)
            ids[(cam, t)] = self.add_image(blob, cam, t, w, h, f or "bin", known_id=iid)
            self._spans[iid] = (data, span[0], span[1])
        return [ids[k] for k in refs]

    def _add_known(self, iid: str, camera: str, t_ns: int, width: int, height: int, fmt: str) -> str:
        """Register image ``iid`` (already added, or stored by an earlier log: never written by
        this log) for ``camera`` without its bytes; as :meth:`add_image` does for such an id."""
        if camera not in self._w._cam_index:
            raise RowError(
                f"log {self.log_id}",
                f"image of camera {camera!r}, not one of the dataset's {self._w.cameras}",
            )
        self._cams.setdefault(iid, set()).add(camera)
        if iid not in self._images:
            # its bytes are another log's: the part leaves it out (commit skips elsewhere ids)
            self._images[iid] = (camera, int(t_ns), int(width), int(height), fmt or "bin", b"")
        return iid

    def add_views(self, reader: Any, t_ns: int, tolerance_ns: int = 50_000_000) -> list[str]:
        """Add, from a scene-store log (:class:`drivecore.store.LogReader`), the image of each of
        the dataset's cameras nearest to ``t_ns`` (within ``tolerance_ns``, nuPlan's 50 ms) and
        return their ids in camera order, ready for a row's ``image_ids``. Cameras the log lacks
        or without an image in the window are left out."""
        have = {c.name for c in reader.cameras}
        ids = []
        for cam in self._w.cameras:
            if cam not in have:
                continue
            rec = reader.nearest_image(cam, int(t_ns), tolerance_ns)
            if rec is None:
                continue
            data = reader.image_bytes(cam, rec.t_ns)
            ids.append(self.add_image(data, cam, rec.t_ns, rec.width, rec.height, rec.format))
        return ids

    def add(self, row: Mapping[str, Any]) -> None:
        """Add one sample row: ``sample_id`` (str, unique in the dataset), optional ``image_ids``
        (ids returned by :meth:`add_image`, in the dataset's camera order) and declared columns.

        The writer fills ``log_id``, ``split`` and ``cameras`` (the camera of each image id);
        give ``cameras`` yourself only when one image's bytes were added under two cameras."""
        where = f"log {self.log_id}"
        sid = row.get(SAMPLE_ID)
        if not isinstance(sid, str) or not sid:
            raise RowError(where, f"row without a non-empty string {SAMPLE_ID!r}: keys {sorted(row)}")
        for key, want in ((LOG_ID, self.log_id), (SPLIT, self.split)):
            if key in row and row[key] != want:
                raise RowError(where, f"sample {sid!r}: {key}={row[key]!r} but the log's is {want!r}")
        ids = list(row.get(IMAGE_IDS) or [])
        given = row.get(CAMERAS)
        if given is not None and len(given) != len(ids):
            raise RowError(where, f"sample {sid!r}: {len(given)} cameras for {len(ids)} image_ids")
        cams: list[str] = []
        for k, iid in enumerate(ids):
            have = self._cams.get(iid)
            if have is None:
                raise RowError(where, f"sample {sid!r}: image id {iid!r} was not added to this log")
            if given is not None:
                if given[k] not in have:
                    raise RowError(
                        where, f"sample {sid!r}: image {iid[:16]}... was not added as camera {given[k]!r}"
                    )
                cams.append(str(given[k]))
            elif len(have) == 1:
                cams.append(next(iter(have)))
            else:
                raise RowError(
                    where,
                    f"sample {sid!r}: image {iid[:16]}... was added for cameras {sorted(have)} (identical "
                    f"bytes); pass the row's {CAMERAS!r} explicitly",
                )
        pos = [self._w._cam_index[c] for c in cams]
        if any(b <= a for a, b in zip(pos, pos[1:])):
            raise RowError(
                where,
                f"sample {sid!r}: image_ids must follow the camera order {self._w.cameras} "
                f"(one image per camera at most); got cameras {cams}",
            )
        out = dict(row)
        out[LOG_ID] = self.log_id
        out[SPLIT] = self.split
        out[IMAGE_IDS] = ids
        out[CAMERAS] = cams
        self._rows.append(out)

    def add_many(self, rows: Iterable[Mapping[str, Any]]) -> None:
        for r in rows:
            self.add(r)

    def abort(self) -> None:
        self._done = True
        self._rows.clear()
        self._images.clear()
        self._cams.clear()
        self._spans.clear()

    def commit(self) -> None:
        """Write the log's parts (rows sorted by sample id, referenced images only), marker last."""
        if self._done:
            return
        self._done = True
        self._w._commit_log(self.log_id, self.split, self._rows, self._images, self._elsewhere, self._spans)
        self._rows = []
        self._images = {}
        self._cams = {}
        self._spans = {}

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


class DatasetWriter:
    """Write a sharded dataset into ``out_dir`` (see :mod:`drivecore.shards` for the layout).

    Args:
        out_dir: dataset folder (created). A folder holding another dataset, or other files,
            is refused with :class:`DatasetMismatchError` unless ``overwrite=True``.
        name, version: dataset name (``drivevqa``) and version (``0.1.0``): ``[A-Za-z0-9_.+-]``.
        config: the producer's resolved config (frozen dataclass or dict); hashed into the
            manifest. A different config in the same folder is a different dataset.
        schema: the producer's plain columns (pyarrow schema or fields).
        json_columns: columns holding any JSON-able value (stored as canonical JSON strings).
        tensor_columns: ``{name: TensorSpec(shape, dtype)}`` (or ``(shape, dtype)``) numpy columns.
        cameras: the fixed camera order of ``image_ids``.
        splits: ``{split: ratio}``; logs are bucketed by :func:`assign_split` with ``split_salt``.
        shard_rows, shard_bytes: bounds of one sample shard (rows; in-memory Arrow bytes).
        count_by: columns whose values are counted per split in the manifest (when declared).
        sources: source files/folders (fingerprinted at finalize) or fingerprint dicts.
        card: data-card facts: ``license``, ``sources`` ([{name, license, url}]), ``description``,
            ``task_categories``, ``sections`` ({title: markdown}), ``statistics`` ({name: value}).
        component: recorded in the manifest's generator info (e.g. ``"drivevqa"``).
    """

    def __init__(
        self,
        out_dir: str | Path,
        name: str,
        version: str,
        config: Any = None,
        schema: pa.Schema | Sequence[pa.Field] | None = None,
        *,
        json_columns: Sequence[str] = (),
        tensor_columns: Mapping[str, TensorSpec | tuple[Sequence[int], str]] | None = None,
        cameras: Sequence[str] = NUPLAN_CAMERAS,
        splits: Mapping[str, float] = DEFAULT_SPLITS,
        split_salt: str = "",
        shard_rows: int = 10_000,
        shard_bytes: int = 256 << 20,
        count_by: Sequence[str] = ("task", "category"),
        sources: Sequence[str | Path | Mapping[str, Any]] = (),
        card: Mapping[str, Any] | None = None,
        component: str = "drivecore.shards",
        overwrite: bool = False,
    ) -> None:
        for label, v in (("name", name), ("version", version)):
            if not isinstance(v, str) or not _NAME_RE.match(v):
                raise ValueError(f"dataset {label} {v!r} must match {_NAME_RE.pattern}")
        if shard_rows < 1 or shard_bytes < 1:
            raise ValueError("shard_rows and shard_bytes must be >= 1")
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras {list(cameras)} must be non-empty and unique")
        self.root = Path(out_dir)
        self.name = name
        self.version = version
        self.columns = Columns.build(schema, json_columns, tensor_columns)
        self.schema = self.columns.arrow_schema()
        self.cameras = tuple(cameras)
        self._cam_index = {c: i for i, c in enumerate(self.cameras)}
        self.ratios = normalize_ratios(splits)
        self.split_names = tuple(self.ratios)
        self.split_salt = split_salt
        self.shard_rows = int(shard_rows)
        self.shard_bytes = int(shard_bytes)
        self.count_by = tuple(c for c in count_by if c in self.schema.names)
        self.config = _plain_json(config) if config is not None else {}
        self.config_hash = sha256_hex(canonical_json(self.config))[:16]
        self._sources = list(sources)
        self.card = _plain_json(dict(card or {}))
        self.component = component
        self.identity = {
            "format": DATASET_FORMAT,
            "schema_version": SHARDS_SCHEMA_VERSION,
            "name": name,
            "version": version,
            "config_hash": self.config_hash,
            "columns": self.columns.fingerprint(),
            "cameras": list(self.cameras),
            # ordered pairs: the order of the splits changes bucketing and row order
            "splits": {"ratios": [[k, float(v)] for k, v in splits.items()], "salt": split_salt},
            "shard_rows": self.shard_rows,
            "shard_bytes": self.shard_bytes,
            "count_by": list(self.count_by),
        }
        self.identity_hash = sha256_hex(canonical_json(self.identity))[:16]
        self._complete_logs: dict[str, str] | None = None
        # where a commit sends its pending seal (None: sealed at once; see deferred_commits)
        self._seal_to: Callable[[dict[str, Any]], None] | None = None
        self._sealer: tuple[cf.ThreadPoolExecutor, list[cf.Future[None]]] | None = None
        self._image_seal: cf.Future[None] | None = None  # the last queued seal holding image bytes
        self._part_cache: dict[str, pa.Table] = {}  # finalize's rows parts, key -> table
        # the rows parts this writer committed, kept for finalize (key -> (file bytes, table)):
        # the merge then reads only the parts other processes wrote
        self._committed_rows: dict[str, tuple[int, pa.Table]] = {}
        self._committed_rows_nbytes = 0
        self._keep_rows = True  # False while commits are handed over: this writer never merges them
        self._open(overwrite)

    # ------------------------------------------------------------------ folder state
    @property
    def parts(self) -> Path:
        return self.root / PARTS_DIR

    @property
    def _logs_dir(self) -> Path:
        return self.parts / "logs"

    def _describe_existing(self, info: Mapping[str, Any]) -> str:
        return (
            f"it holds dataset {info.get('name')!r} version {info.get('version')!r} "
            f"(config {info.get('config_hash')}, layout {info.get('identity_hash', '?')}), this writer is "
            f"{self.name!r} {self.version!r} (config {self.config_hash}, layout {self.identity_hash}); "
            "pass overwrite=True to replace it or choose another folder"
        )

    def _open(self, overwrite: bool) -> None:
        root = self.root
        manifest = root / MANIFEST
        state = self.parts / "writer.json"
        if manifest.is_file():
            try:
                info = json.loads(manifest.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                info = {}
            if isinstance(info, dict) and info.get("identity_hash") == self.identity_hash:
                self._complete_logs = {k: v["split"] for k, v in info.get("logs", {}).items()}
                if self.parts.exists():  # crash after the manifest, before the clean-up
                    shutil.rmtree(self.parts, ignore_errors=True)
                return
            if not overwrite:
                raise DatasetMismatchError(
                    manifest, self._describe_existing(info if isinstance(info, dict) else {})
                )
            self._wipe()
        elif state.is_file():
            try:
                info = json.loads(state.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                info = {}
            if info.get("identity_hash") != self.identity_hash:
                if not overwrite:
                    raise DatasetMismatchError(
                        state, "unfinished write of another dataset: " + self._describe_existing(info)
                    )
                self._wipe()
        elif root.is_dir() and any(p.name != PARTS_DIR for p in root.iterdir()):
            raise DatasetMismatchError(
                root,
                "folder is not empty and holds no drivecore dataset; refusing to write into it "
                "(choose an empty or new folder)",
            )
        self._logs_dir.mkdir(parents=True, exist_ok=True)
        # No temp-file clean-up here: other worker processes may be mid-write; finalize() cleans.
        if not state.is_file():
            atomic_write_json(state, {**self.identity, "identity_hash": self.identity_hash})

    def _wipe(self) -> None:
        """Remove a previous dataset's files (manifest first, so a crash leaves it incomplete)."""
        log.info("overwriting dataset in %s", self.root)
        for name in (MANIFEST, CARD):
            with contextlib.suppress(FileNotFoundError):
                (self.root / name).unlink()
        for p in self.root.glob("*.parquet"):
            if _SHARD_FILE_RE.match(p.name):
                p.unlink()
        for d in (self.root / IMAGES_DIR, self.parts):
            shutil.rmtree(d, ignore_errors=True)

    @property
    def complete(self) -> bool:
        """True when ``out_dir`` already holds this exact dataset, finished (a rerun is a no-op)."""
        return self._complete_logs is not None

    # ------------------------------------------------------------------ phase 1: logs
    def split_of(self, log_id: str) -> str:
        """The split of a log (:func:`assign_split` with this writer's ratios and salt)."""
        return assign_split(log_id, self.ratios, self.split_salt)

    def _key(self, log_id: str) -> str:
        return stable_id(log_id, length=24)

    def has_log(self, log_id: str) -> bool:
        """True when the log is already written (skip its work on a resumed run)."""
        if self._complete_logs is not None:
            return log_id in self._complete_logs
        return (self._logs_dir / f"{self._key(log_id)}.json").is_file()

    def discard_log(self, log_id: str) -> None:
        """Forget a written (not yet merged) log: its marker first, then its parts."""
        if self._complete_logs is not None:
            raise DatasetMismatchError(
                self.root / MANIFEST, f"dataset is complete; cannot drop log {log_id!r}"
            )
        key = self._key(log_id)
        old = self._committed_rows.pop(key, None)
        if old is not None:
            self._committed_rows_nbytes -= old[1].nbytes
        for name in (f"{key}.json", f"{key}.rows.parquet", f"{key}.images.parquet"):
            with contextlib.suppress(FileNotFoundError):
                (self._logs_dir / name).unlink()

    def log(self, log_id: str, split: str | None = None) -> LogWriter:
        """Start a log. ``split`` overrides the hash split (e.g. an official split list)."""
        if not isinstance(log_id, str) or not log_id:
            raise ValueError(f"log id {log_id!r} must be a non-empty string")
        if split is None:
            split = self.split_of(log_id)
        check_split_name(split)
        if split not in self.ratios:
            raise ValueError(f"log {log_id}: split {split!r} not among {list(self.ratios)}")
        if self._complete_logs is not None and log_id not in self._complete_logs:
            raise DatasetMismatchError(
                self.root / MANIFEST,
                f"dataset is complete and has no log {log_id!r}; write a new version or pass overwrite=True",
            )
        return LogWriter(self, log_id, split)

    def add_log(
        self,
        log_id: str,
        rows: Iterable[Mapping[str, Any]],
        images: Iterable[ImageRecord | tuple[str, int, bytes]] = (),
        split: str | None = None,
    ) -> None:
        """Write one whole log: ``images`` first (ImageRecord with bytes, or (camera, t_ns, bytes)),
        then ``rows`` (their ``image_ids`` from :func:`drivecore.shards.image_id` of the bytes)."""
        if self.has_log(log_id) and self._complete_logs is not None:
            return
        with self.log(log_id, split) as lw:
            for im in images:
                if isinstance(im, ImageRecord):
                    lw.add_record(im)
                else:
                    cam, t_ns, data = im
                    lw.add_image(data, cam, t_ns)
            lw.add_many(rows)

    def _commit_log(
        self,
        log_id: str,
        split: str,
        rows: list[dict[str, Any]],
        images: Mapping[str, tuple[str, int, int, int, str, bytes | memoryview]],
        elsewhere: Set[str] = frozenset(),
        spans: Mapping[str, tuple[Any, int, int]] | None = None,
    ) -> None:
        if self._complete_logs is not None:
            return  # the finished dataset already holds this log
        where = f"log {log_id}"
        rows = sorted(rows, key=lambda r: r[SAMPLE_ID])
        for a, b in zip(rows, rows[1:]):
            if a[SAMPLE_ID] == b[SAMPLE_ID]:
                raise RowError(where, f"duplicate sample_id {a[SAMPLE_ID]!r}")
        try:
            table = rows_to_table(self.columns, rows, where)
        except ValueError as e:
            raise RowError(where, str(e)) from e
        used = {i for r in rows for i in r[IMAGE_IDS]}
        shared = sorted(used & elsewhere)
        ims = sorted(
            (im[1], im[0], iid) for iid, im in images.items() if iid in used and iid not in elsewhere
        )
        img_table = pa.Table.from_pydict(
            {
                "image_id": [iid for _, _, iid in ims],
                "camera": [cam for _, cam, _ in ims],
                "log_id": [log_id] * len(ims),
                "t_ns": [t for t, _, _ in ims],
                "width": [images[iid][2] for _, _, iid in ims],
                "height": [images[iid][3] for _, _, iid in ims],
                "format": [images[iid][4] for _, _, iid in ims],
                "data": _binary_column(
                    [images[iid][5] for _, _, iid in ims], [(spans or {}).get(iid) for _, _, iid in ims]
                ),
            },
            schema=IMAGE_SCHEMA,
        )
        key = self._key(log_id)
        rows_data = _table_bytes(table, **_PART_KW)
        _write_rows_part(self._logs_dir / f"{key}.rows.parquet", rows_data)
        self._keep_committed_rows(key, rows_data, table)
        files: dict[str, dict[str, Any]] = {"rows": {"bytes": rows_data.size}}
        images_tmp = None
        # the image part's encoding, hash and write are left to this process's seal thread
        # (inside deferred_commits, which alone sends seals to seal_later): all three release
        # the GIL, so they run on another core beside the next log's Python work; a seal handed
        # to another process gets the part written here
        encode_later = bool(ims) and self._seal_to == self.seal_later
        if ims:
            # Written once, already in its final form: the merge links it into images/ (no copy).
            # Under a temp name until sealed (fsynced, renamed), which may happen later.
            tmp = self._logs_dir / f".tmp-{key}.images.parquet.{os.getpid()}"
            images_tmp = str(tmp)
            if not encode_later:
                files["images"] = _write_image_part(tmp, img_table)
        marker = {
            "log_id": log_id,
            "split": split,
            "rows": table.num_rows,
            "row_nbytes": row_nbytes(table).tolist(),
            "images": [iid for _, _, iid in ims],
            # the camera of each stored image, for the data card's counts (no read-back)
            "image_cameras": [cam for _, cam, _ in ims],
            "files": files,
        }
        if shared:
            marker["shared_images"] = shared
        pending: dict[str, Any] = {"key": key, "images_tmp": images_tmp, "marker": marker}
        if encode_later:
            pending["images_table"] = img_table  # in-process only: never handed over
        if self._seal_to is None:
            self.seal_log(pending)
        else:
            self._seal_to(pending)

    def _keep_committed_rows(self, key: str, data: pa.Buffer, table: pa.Table) -> None:
        """Keep a committed rows part's table for finalize, within the same memory bound as
        finalize's own part cache (past it, finalize reads the parts from disk as before). Kept
        in the schema a read of the part's bytes gives (``data``: the file), which is not always
        the written one (a list's child field reads back as ``element``), so the merge writes
        the same shards from it as from the file."""
        old = self._committed_rows.pop(key, None)
        if old is not None:
            self._committed_rows_nbytes -= old[1].nbytes
        if self._keep_rows and self._committed_rows_nbytes + table.nbytes <= _PART_CACHE_BYTES:
            read_as = pq.read_schema(pa.BufferReader(data))
            held = table if table.schema.equals(read_as, check_metadata=True) else table.cast(read_as)
            self._committed_rows[key] = (data.size, held)
            self._committed_rows_nbytes += held.nbytes

    def seal_log(self, pending: Mapping[str, Any]) -> None:
        """Complete a committed log: its image part fsynced and renamed into place, then its
        marker written (fsynced), the marker last, so a marker always names durable, complete
        parts. ``pending`` is what a commit inside :meth:`handed_over_commits` gave (a plain,
        picklable dict): any writer of the same dataset folder may seal it, e.g. the process
        that started the worker which wrote the log. Until it is sealed the log does not exist
        (:meth:`has_log` is False); a crash before leaves only parts a rerun overwrites.
        A commit inside :meth:`deferred_commits` leaves its image part to be written here too
        (``images_table``, never in a handed-over seal)."""
        if self._complete_logs is not None:
            return
        key = str(pending["key"])
        marker = pending["marker"]
        if self._key(str(marker["log_id"])) != key:
            raise ShardError(
                self._logs_dir / f"{key}.json", f"seal of log {marker['log_id']!r} under another key"
            )
        tmp = pending.get("images_tmp")
        table = pending.get("images_table")
        if tmp is not None and table is not None:
            # a deferred image part (_commit_log): encoded here, then synced as any part is
            marker["files"]["images"] = _write_image_part(Path(tmp), table)
        if tmp is not None:
            _fsync_path(tmp)
            os.replace(tmp, self._logs_dir / f"{key}.images.parquet")
        atomic_write_json(self._logs_dir / f"{key}.json", marker)

    @contextlib.contextmanager
    def deferred_commits(self) -> Iterator[None]:
        """Inside the block, a committed log is sealed (:meth:`seal_log`: the image part's and
        the marker's fsync, which wait for the disk, and the image part's encoding, hash and
        write, which release the GIL) on a background thread, in commit order, while the caller
        goes on with the next log; :meth:`seal_later` queues seals handed over
        by other processes the same way. On exit every queued seal is done (also when the block
        raises) and the first seal error is raised. What ends up on disk, and in what order per
        log, is what a plain commit writes; a crash before a log's seal leaves it unwritten."""
        if self._sealer is not None:  # nested: the outer block drains
            yield
            return
        ex = cf.ThreadPoolExecutor(1, thread_name_prefix="seal-logs")
        futs: list[cf.Future[None]] = []
        prev = self._seal_to
        self._sealer = (ex, futs)
        self._seal_to = self.seal_later
        try:
            yield
        finally:
            self._seal_to = prev
            self._sealer = self._image_seal = None
            ex.shutdown(wait=True)
        for f in futs:  # reached only when the block did not raise
            f.result()

    def _drain_seals(self) -> None:
        """Wait for the seals queued so far (finalize inside a :meth:`deferred_commits` block)."""
        if self._sealer is not None:
            for f in list(self._sealer[1]):
                f.result()

    def seal_later(self, pending: Mapping[str, Any]) -> None:
        """Queue :meth:`seal_log` of ``pending`` on the background thread of the enclosing
        :meth:`deferred_commits` block (seal it now outside one). An earlier seal's error is
        raised here, so a failing disk stops the producer early."""
        if self._sealer is None:
            self.seal_log(pending)
            return
        ex, futs = self._sealer
        for f in futs:
            if f.done() and f.exception() is not None:
                f.result()
        holds_images = "images_table" in pending
        if holds_images and self._image_seal is not None:
            # a deferred image part holds its log's image bytes until sealed: the previous one
            # is waited for first, so at most one log's bytes are held besides the caller's
            self._image_seal.result()
        fut = ex.submit(self.seal_log, dict(pending))
        futs.append(fut)
        if holds_images:
            self._image_seal = fut

    @contextlib.contextmanager
    def handed_over_commits(self) -> Iterator[list[dict[str, Any]]]:
        """Inside the block, committed logs are not sealed here: their pending seals (plain
        dicts) are appended to the yielded list, for another writer of the same folder to
        :meth:`seal_log` or :meth:`seal_later` (a pool worker returns them to its parent, whose
        thread waits for the disk while the worker writes its next log)."""
        out: list[dict[str, Any]] = []
        prev, prev_keep = self._seal_to, self._keep_rows
        self._seal_to = out.append
        self._keep_rows = False  # the rows parts are merged by the writer they are handed to
        try:
            yield out
        finally:
            self._seal_to, self._keep_rows = prev, prev_keep

    # ------------------------------------------------------------------ phase 2: merge
    def _markers(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for p in sorted(self._logs_dir.glob("*.json")):
            key = p.name[: -len(".json")]
            try:
                m = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError) as e:
                raise ShardError(p, f"unreadable log marker ({e}); delete it to redo the log") from e
            for kind, info in m["files"].items():
                f = self._logs_dir / f"{key}.{kind}.parquet"
                if not f.is_file() or f.stat().st_size != info["bytes"]:
                    raise ShardError(
                        f, "log part missing or truncated; delete its .json marker to redo the log"
                    )
            out[key] = m
        return out

    def _plan(self, markers: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
        order = {s: i for i, s in enumerate(self.split_names)}
        by_split = sorted(markers, key=lambda k: (order[markers[k]["split"]], markers[k]["log_id"]))
        samples: list[dict[str, Any]] = []
        for split in self.split_names:
            samples += self._plan_split(split, [k for k in by_split if markers[k]["split"] == split], markers)
        # One image shard per log (log-id order) holding the images no earlier log stored.
        images: list[dict[str, Any]] = []
        seen: set[str] = set()
        for key in sorted(markers, key=lambda k: markers[k]["log_id"]):
            ids = markers[key]["images"]
            missing = [i for i in markers[key].get("shared_images", ()) if i not in seen]
            if missing:
                raise ShardError(
                    self._logs_dir / f"{key}.json",
                    f"log {markers[key]['log_id']} leaves {len(missing)} image(s) (e.g. {missing[0][:16]}...) "
                    "to an earlier log, which does not store them; delete its .json marker to redo the log",
                )
            keep = [j for j, iid in enumerate(ids) if iid not in seen]
            seen.update(ids)
            if keep:
                entry = {"path": image_shard_name(len(images)), "pieces": [[key, keep]], "rows": len(keep)}
                entry["link"] = len(keep) == len(ids)
                images.append(entry)
        return {
            "identity_hash": self.identity_hash,
            "logs": {k: sha256_hex(_plain_dumps(markers[k]))[:32] for k in sorted(markers)},
            "samples": samples,
            "images": images,
        }

    def _plan_split(
        self, split: str, keys: Sequence[str], markers: Mapping[str, Any]
    ) -> list[dict[str, Any]]:
        """Greedy cut of one split's rows (log order, then sample order) into bounded shards."""
        out: list[dict[str, Any]] = []
        pieces: list[list[Any]] = []
        rows = nbytes = 0
        for key in keys:
            sizes = markers[key]["row_nbytes"]
            start = 0
            for i, b in enumerate(sizes):
                if rows and (rows >= self.shard_rows or nbytes + b > self.shard_bytes):
                    if i > start:
                        pieces.append([key, start, i])
                    start = i
                    out.append(
                        {"path": shard_name(split, len(out)), "split": split, "pieces": pieces, "rows": rows}
                    )
                    pieces, rows, nbytes = [], 0, 0
                rows += 1
                nbytes += b
            if len(sizes) > start:
                pieces.append([key, start, len(sizes)])
        if rows:
            out.append({"path": shard_name(split, len(out)), "split": split, "pieces": pieces, "rows": rows})
        return out

    def _check_unique_sample_ids(self, markers: Mapping[str, dict[str, Any]]) -> dict[str, pa.Table]:
        """Refuse a sample id used by two logs. Returns the logs' rows parts (key -> table) when
        they are small enough to keep for the shard writes (which would read them again), else
        an empty dict (only the id column is read here)."""
        owner: dict[str, str] = {}
        total = sum(int(m["files"]["rows"]["bytes"]) for m in markers.values())
        keep = total <= _PART_CACHE_BYTES
        parts: dict[str, pa.Table] = {}
        for key in sorted(markers, key=lambda k: markers[k]["log_id"]):
            path = self._logs_dir / f"{key}.rows.parquet"
            held = self._committed_rows.get(key)
            if held is not None and held[0] != int(markers[key]["files"]["rows"]["bytes"]):
                held = None  # not the part on disk (written again elsewhere): read it
            if keep:
                t = parts[key] = held[1] if held is not None else read_small_parquet(path)
                ids = t.column(SAMPLE_ID)
            else:
                ids = read_small_parquet(path, columns=[SAMPLE_ID]).column(0)
            lid = markers[key]["log_id"]
            for sid in ids.to_pylist():
                other = owner.setdefault(sid, lid)
                if other != lid:
                    raise RowError(f"log {lid}", f"sample_id {sid!r} is also used by log {other!r}")
        return parts

    def finalize(
        self, card: Mapping[str, Any] | None = None, sources: Sequence[str | Path | Mapping[str, Any]] = ()
    ) -> dict[str, Any]:
        """Merge all complete logs into shards, write the data card, then the manifest (last).

        ``card`` adds data-card facts (merged over the constructor's); ``sources`` adds sources.
        Returns the manifest. Safe to rerun after a crash; a no-op on a complete dataset.
        """
        if self._complete_logs is not None:
            return json.loads((self.root / MANIFEST).read_text(encoding="utf-8"))
        self._drain_seals()
        markers = self._markers()
        if not markers:
            log.warning("%s: finalizing a dataset without any logs", self.root)
        self._part_cache = self._check_unique_sample_ids(markers)
        plan = self._plan(markers)
        plan_hash = sha256_hex(_plain_dumps(plan))
        plan_path = self.parts / "plan.json"
        done_dir = self.parts / "done"
        old = None
        if plan_path.is_file():
            with contextlib.suppress(OSError, ValueError, AttributeError):  # torn: a new plan
                old = json.loads(plan_path.read_text(encoding="utf-8")).get("plan_hash")
        if old != plan_hash:
            # The set of logs changed since a previous merge: its shards are not ours to keep.
            for p in self.root.glob("*.parquet"):
                if _SHARD_FILE_RE.match(p.name):
                    p.unlink()
            shutil.rmtree(self.root / IMAGES_DIR, ignore_errors=True)
            shutil.rmtree(done_dir, ignore_errors=True)
            _write_json_cache(plan_path, {"plan_hash": plan_hash})
        done_dir.mkdir(parents=True, exist_ok=True)
        for d in (self.root, self.root / IMAGES_DIR, self._logs_dir, self.parts):
            clean_temp_files(d)  # torn writes of a killed run (finalize runs after all workers)

        try:
            records = _map_threads(
                lambda e: self._ensure_shard(e, done_dir, markers, images=False), plan["samples"]
            )
        finally:
            self._part_cache = {}
            self._committed_rows, self._committed_rows_nbytes = {}, 0
        image_records = [self._ensure_shard(e, done_dir, markers, images=True) for e in plan["images"]]

        # Canonical key order, as it will read back from disk, so the card renders the same
        # from this dict as from the file.
        manifest = json.loads(
            json.dumps(self._manifest(markers, records, image_records, card, sources), sort_keys=True)
        )
        from drivecore.cards import render_card_from_manifest

        # the card's counts from what the merge just built, not read back from the shards
        render_card_from_manifest(
            self.root,
            manifest,
            shard_stats=[r.get("card_counts") for r in records],
            image_cameras=_image_camera_counts(plan["images"], markers),
        )
        atomic_write_json(self.root / MANIFEST, manifest)
        os.chmod(self.root / MANIFEST, _PUBLIC_MODE)
        shutil.rmtree(self.parts, ignore_errors=True)
        self._complete_logs = {m["log_id"]: m["split"] for m in markers.values()}
        return manifest

    def _ensure_shard(
        self, entry: Mapping[str, Any], done_dir: Path, markers: Mapping[str, Any], images: bool
    ) -> dict[str, Any]:
        rel = entry["path"]
        if images and entry.get("link"):
            # a link is redone on a rerun as cheaply as a done marker is checked: no marker
            return self._link_images(entry, markers)
        path = self.root / rel
        done = done_dir / (rel.replace("/", "__") + ".json")
        if done.is_file() and path.is_file():
            rec = None
            with contextlib.suppress(OSError, ValueError):  # torn by a machine crash: redo
                rec = json.loads(done.read_text(encoding="utf-8"))
            if isinstance(rec, dict) and path.stat().st_size == rec.get("bytes"):
                return dict(rec)
        rec = _write_shard(self, entry, markers, images)
        # the shard itself is durable (fsynced before its rename); the record only saves the
        # rewrite on a rerun
        _write_json_cache(done, rec)
        return rec

    def _link_images(self, entry: Mapping[str, Any], markers: Mapping[str, Any]) -> dict[str, Any]:
        """Put a log's image part in place as an image shard: a hard link (no copy), or a copy
        where the file system has no hard links."""
        key = entry["pieces"][0][0]
        src = self._logs_dir / f"{key}.images.parquet"
        dst = self.root / entry["path"]
        info = markers[key]["files"]["images"]
        # a rerun of the same plan (a crash after this shard) keeps the link or complete copy
        # (a copy lands by rename, so a present file is whole; a new plan wipes images/)
        if not (dst.is_file() and (os.path.samefile(src, dst) or dst.stat().st_size == info["bytes"])):
            dst.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                dst.unlink()
            try:
                os.link(src, dst)
            except OSError:
                tmp = dst.with_name(f".tmp-{dst.name}")
                shutil.copyfile(src, tmp)
                os.replace(tmp, dst)
        os.chmod(dst, _PUBLIC_MODE)
        return {
            "path": entry["path"],
            "rows": entry["rows"],
            "bytes": info["bytes"],
            "sha256": info["sha256"],
        }

    def _sources_fingerprints(self, extra: Sequence[str | Path | Mapping[str, Any]]) -> list[dict[str, Any]]:
        out = []
        for s in [*self._sources, *extra]:
            if isinstance(s, Mapping):
                out.append(_plain_json(dict(s)))
            else:
                p = Path(s)
                if not p.exists():
                    raise ShardError(p, "source listed for the manifest does not exist")
                out.append(_store_fingerprint(p) if is_store(p) else fingerprint(p))
        uniq = {canonical_json(s): s for s in out}
        return [uniq[k] for k in sorted(uniq)]

    def _manifest(
        self,
        markers: Mapping[str, dict[str, Any]],
        records: list[dict[str, Any]],
        image_records: list[dict[str, Any]],
        card: Mapping[str, Any] | None,
        sources: Sequence[str | Path | Mapping[str, Any]],
    ) -> dict[str, Any]:
        samples = {s: 0 for s in self.split_names}
        logs = {s: 0 for s in self.split_names}
        by: dict[str, dict[str, dict[str, int]]] = {c: {} for c in self.count_by}
        for r in records:
            samples[r["split"]] += r["rows"]
            for col, counts in r["counts"].items():
                dst = by[col].setdefault(r["split"], {})
                for v, n in counts.items():
                    dst[v] = dst.get(v, 0) + n
        for m in markers.values():
            logs[m["split"]] += 1
        merged_card = {**self.card, **_plain_json(dict(card or {}))}
        return {
            "format": DATASET_FORMAT,
            "schema_version": SHARDS_SCHEMA_VERSION,
            "name": self.name,
            "version": self.version,
            "identity_hash": self.identity_hash,
            "generator": generator_info(self.component),
            "libraries": library_versions(("numpy", "pyarrow")),
            "config_hash": self.config_hash,
            "config": self.config,
            "sources": self._sources_fingerprints(sources),
            "cameras": list(self.cameras),
            "splits": {"ratios": self.ratios, "salt": self.split_salt, "names": list(self.split_names)},
            "columns": self.columns.describe(),
            "shards": [{k: r[k] for k in ("path", "split", "rows", "bytes", "sha256")} for r in records],
            "image_shards": [{k: r[k] for k in ("path", "rows", "bytes", "sha256")} for r in image_records],
            "counts": {
                "samples": samples,
                "total": sum(samples.values()),
                "logs": logs,
                "images": sum(r["rows"] for r in image_records),
                "by": {c: {s: dict(sorted(v.items())) for s, v in by[c].items()} for c in self.count_by},
            },
            "logs": {
                m["log_id"]: {"split": m["split"], "rows": m["rows"]}
                for m in sorted(markers.values(), key=lambda m: m["log_id"])
            },
            "card": merged_card,
        }


def _map_threads(fn: Callable[[Any], Any], items: Sequence[Any], threads: int = 2) -> list[Any]:
    """``[fn(x) for x in items]`` on up to ``threads`` threads, each taking the next item when
    it is free; results in item order. The first error stops the hand-out and is raised once
    the items already started are done (no thread still writes after it). The merge's shard
    writes: Arrow encodes and the disk writes and fsyncs with the GIL released, so two shards
    written at once take about the time of one where the machine has a second core."""
    n = min(threads, len(items))
    if n < 2:
        return [fn(x) for x in items]
    out: list[Any] = [None] * len(items)
    errors: list[BaseException] = []
    lock = threading.Lock()
    nxt = [0]

    def run() -> None:
        while True:
            with lock:
                if errors or nxt[0] >= len(items):
                    return
                i = nxt[0]
                nxt[0] += 1
            try:
                out[i] = fn(items[i])
            except BaseException as e:  # raised in the caller's thread
                with lock:
                    errors.append(e)
                return

    workers = [threading.Thread(target=run, name=f"merge-shard-{k}", daemon=True) for k in range(n - 1)]
    for t in workers:
        t.start()
    try:
        run()  # this thread is one of them
    finally:
        for t in workers:
            t.join()
    if errors:
        raise errors[0]
    return out


def _image_camera_counts(
    entries: Sequence[Mapping[str, Any]], markers: Mapping[str, Any]
) -> dict[str, int] | None:
    """Images per camera over the planned image shards, from the log markers; None when a
    marker does not list its images' cameras (written by an older version)."""
    counts: dict[str, int] = {}
    for e in entries:
        for key, keep in e["pieces"]:
            cams = markers[key].get("image_cameras")
            if cams is None:
                return None
            for j in keep:
                counts[cams[j]] = counts.get(cams[j], 0) + 1
    return counts


def _write_shard(
    w: DatasetWriter, entry: Mapping[str, Any], markers: Mapping[str, Any], images: bool
) -> dict[str, Any]:
    """Build one shard from its plan pieces and write it atomically; returns its record. Rows
    parts finalize already read (``w._part_cache``) are not read again."""
    tables = []
    kind = "images" if images else "rows"
    for piece in entry["pieces"]:
        key = piece[0]
        part = None if images else w._part_cache.get(key)
        if part is None:
            part = read_small_parquet(w._logs_dir / f"{key}.{kind}.parquet")
        if images:
            tables.append(part.take(pa.array(piece[1], type=pa.int64())))
        else:
            tables.append(part.slice(piece[1], piece[2] - piece[1]))
    schema = IMAGE_SCHEMA if images else w.schema
    table = pa.concat_tables(tables).combine_chunks() if tables else schema.empty_table()
    if table.num_rows != entry["rows"]:
        raise ShardError(
            w.root / entry["path"], f"plan expects {entry['rows']} rows, parts gave {table.num_rows}"
        )
    if images:
        kw = _image_parquet_kw()
    else:
        kw = _sample_parquet_kw(table, int(np.sum(row_nbytes(table))) if table.num_rows else 0)
    path = w.root / entry["path"]
    path.parent.mkdir(parents=True, exist_ok=True)
    size, digest = _write_parquet(path, table, **kw)
    os.chmod(path, _PUBLIC_MODE)
    rec: dict[str, Any] = {"path": entry["path"], "rows": table.num_rows, "bytes": size, "sha256": digest}
    if not images:
        from drivecore.cards.render import shard_counts

        rec["card_counts"] = shard_counts(table)
        rec["split"] = entry["split"]
        rec["counts"] = {col: _value_counts(table.column(col)) for col in w.count_by}
    return rec


def _value_counts(column: pa.ChunkedArray) -> dict[str, int]:
    """How often each value occurs, keyed by its text (``null`` for a missing value); counted
    by Arrow where it can (a Python loop over a shard's rows was most of a small shard's write)."""
    counts: dict[str, int] = {}
    try:
        vc = pc.value_counts(column)
        pairs: Any = zip(vc.field("values").to_pylist(), vc.field("counts").to_pylist())
    except (pa.ArrowNotImplementedError, pa.ArrowTypeError):  # e.g. list columns
        pairs = ((v, 1) for v in column.to_pylist())
    for v, n in pairs:
        k = "null" if v is None else str(v)
        counts[k] = counts.get(k, 0) + int(n)
    return counts
