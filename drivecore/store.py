"""The canonical scene store: every log written once, read back lazily by everything downstream.

Layout of a store folder::

    <store>/
      <log_id>/
        meta.json           LogMeta, cameras, route, counts (small; read first)
        ego.parquet         ego track, one row per native time step
        agents.parquet      one row per agent: id, type, size, dense per-step arrays
        agent_times.parquet the agents' shared timeline
        lanes.parquet, crosswalks.parquet, stop_lines.parquet, areas.parquet, drivable.parquet
        traffic_lights.parquet
        tags.parquet
        images.parquet      image index: camera, t_ns, format, size, digest, offset, length
        images.bin          the encoded image bytes, concatenated (read by offset on request)
        manifest.json       written last: schema version + sha256 of every file above
                            (images.bin: sha256 over its images' digests, see below)

Each image's ``digest`` is its content id (:func:`drivecore.hashing.image_digest`, XXH3-128, 32
hex digits): the id datasets refer to it by. ``images.bin`` is covered without hashing its bytes
a second time: the digests are in ``images.parquet`` (itself hashed in the manifest), and the
manifest's ``digests_sha256`` is the sha256 of the 16-byte digests concatenated in file order.
:meth:`LogReader.verify` checks that the images tile the file exactly and that each one matches
its digest, which proves the same as a whole-file hash while the writer touches each image byte
for hashing once. Stores written before the switch (column ``sha256``, manifest key
``images_sha256``, sha256 per image) stay readable and verifiable.

A log folder without ``manifest.json`` is incomplete and invisible to readers; a rerun of the
write replaces it. Writes are deterministic: the same log gives byte-identical files.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import struct
import threading
from array import array
from collections.abc import Iterable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivecore.atomic_io import atomic_write_json
from drivecore.direct_io import DirectFile
from drivecore.errors import StoreError
from drivecore.hashing import IMAGE_DIGEST, IMAGE_DIGEST_BYTES, file_sha256, image_digest
from drivecore.parquet_io import column_pylist, polyline_column, read_small_parquet
from drivecore.schema import (
    AGENT_STATE_FIELDS,
    CONTROL_FIELDS,
    EGO_FIELDS,
    SCHEMA_VERSION,
    AgentTracks,
    Area,
    CameraInfo,
    Crosswalk,
    EgoReference,
    EgoTrack,
    ImageRecord,
    Lane,
    Log,
    LogMeta,
    Route,
    ScenarioTag,
    StopLine,
    TrafficLightStates,
    VectorMap,
)

STORE_FORMAT = "drivecore-scene-store"
_PARQUET_KW: dict[str, Any] = {"compression": "zstd", "use_dictionary": False, "write_statistics": False}
# Tables smaller than this are written uncompressed: zstd saves nothing worth having on a few
# kilobytes and sets up a compressor per column (half the cost of writing such a file).
_COMPRESS_MIN_BYTES = 64 << 10


def _write_table(path: Path, table: pa.Table) -> str:
    """Write ``table`` as Parquet at ``path`` (inside a log's staging folder, which is renamed
    into place whole) and return the sha256 of the bytes written, so the manifest needs no
    re-read. Encoded in memory first: one plain file write, no filesystem layer per file."""
    kw = dict(_PARQUET_KW)
    if table.nbytes < _COMPRESS_MIN_BYTES:
        kw["compression"] = "none"
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **kw)
    data = sink.getvalue()
    with open(path, "wb") as f:
        f.write(memoryview(data))
    return hashlib.sha256(memoryview(data)).hexdigest()


def _flat(poly: np.ndarray | None) -> list[float] | None:
    return None if poly is None else np.asarray(poly, np.float64).reshape(-1).tolist()


_LANE_POLYLINES = ("centerline", "left_boundary", "right_boundary")  # read by polyline_column


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _sha256_digest(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()


def _digests_key(info: dict[str, Any]) -> str | None:
    """The manifest key of ``images.bin``'s digest-of-digests (``images_sha256`` in stores of
    sha256 image digests); None for a file covered by a whole-file sha256."""
    return next((k for k in ("digests_sha256", "images_sha256") if k in info), None)


# an image index record, native byte order without padding (as _ImageIndex.rows packs it)
_ROW = np.dtype(
    [
        ("cam", "=i4"),
        ("fmt", "=i4"),
        ("t_ns", "=i8"),
        ("width", "=i4"),
        ("height", "=i4"),
        ("offset", "=i8"),
        ("length", "=i8"),
    ]
)
_ROW_PACK = struct.Struct("=iiqiiqq").pack


class _ImageIndex:
    """The image index of one log as compact columns (about 90 bytes per image, no per-image
    Python objects), so a long log's index stays small while its images stream to disk.

    Cameras and formats are stored as small integer codes into name tables; digests as 16 raw
    bytes each in one bytearray.
    """

    def __init__(self) -> None:
        self.cam_names: list[str] = []
        self._cam_code: dict[str, int] = {}
        self.fmt_names: list[str] = []
        self._fmt_code: dict[str, int] = {}
        # one packed record per image (_ROW: camera code, format code, t_ns, width, height,
        # offset, length): one struct call per image, where an append per column went through
        # the generic argument parser seven times
        self.rows = bytearray()
        self.digests = bytearray()
        # duplicate check: images of a camera nearly always arrive in time order, so a time past
        # the camera's latest is new without a lookup; an earlier one is searched for in that
        # camera's times (C-level scan of an int64 array)
        self._cam_times: list[array[int]] = []
        self._cam_last: list[int] = []

    def __len__(self) -> int:
        return len(self.rows) // _ROW.itemsize

    def _code(self, name: str, codes: dict[str, int], names: list[str]) -> int:
        c = codes.get(name)
        if c is None:
            c = codes[name] = len(names)
            names.append(name)
        return c

    def has(self, camera: str, t_ns: int) -> bool:
        c = self._cam_code.get(camera)
        if c is None or t_ns > self._cam_last[c]:
            return False
        return t_ns in self._cam_times[c]

    def add(
        self, camera: str, t_ns: int, fmt: str, width: int, height: int, digest: bytes, offset: int, n: int
    ) -> None:
        c = self._code(camera, self._cam_code, self.cam_names)
        if c == len(self._cam_times):
            self._cam_times.append(array("q"))
            self._cam_last.append(-(1 << 63))
        self._cam_times[c].append(t_ns)
        if t_ns > self._cam_last[c]:
            self._cam_last[c] = t_ns
        self.rows += _ROW_PACK(
            c, self._code(fmt, self._fmt_code, self.fmt_names), t_ns, width, height, offset, n
        )
        self.digests += digest

    def table(self) -> pa.Table:
        """The index sorted by (t_ns, camera name), as ``images.parquet`` stores it."""
        n = len(self)
        rec = np.frombuffer(self.rows, _ROW) if n else np.zeros(0, _ROW)
        cam = np.ascontiguousarray(rec["cam"])
        t = np.ascontiguousarray(rec["t_ns"])
        # rank of each camera code in name order, so the sort matches sorting by the name
        rank = np.argsort(np.argsort(np.array(self.cam_names, dtype=object), kind="stable"), kind="stable")
        order = np.lexsort((rank[cam] if n else cam, t)) if n else np.zeros(0, np.int64)
        take = pa.array(order, pa.int64())

        def col(name: str, pa_type: pa.DataType) -> pa.Array:
            return pa.array(np.ascontiguousarray(rec[name]), pa_type).take(take)

        hexed = self.digests.hex().encode("ascii")  # 2 * IMAGE_DIGEST_BYTES hex digits per image
        w = 2 * IMAGE_DIGEST_BYTES
        digest = pa.StringArray.from_buffers(
            n, pa.py_buffer(np.arange(0, w * n + 1, w, dtype=np.int32)), pa.py_buffer(hexed)
        )
        return pa.table(
            {
                "camera": pa.array(self.cam_names, pa.string()).take(col("cam", pa.int32())),
                "t_ns": col("t_ns", pa.int64()),
                "format": pa.array(self.fmt_names, pa.string()).take(col("fmt", pa.int32())),
                "width": col("width", pa.int32()),
                "height": col("height", pa.int32()),
                "digest": digest.take(take),
                "offset": col("offset", pa.int64()),
                "length": col("length", pa.int64()),
            }
        )


# Direct-write block of images.bin: a log's images are tens of megabytes, and each direct write
# costs the kernel a page pinning and a device request; 4 MiB writes (the device's largest
# request here) took 3-4 ms of system time for 34 MB against 6-7 ms with 1 MiB ones, for 12 MiB
# more of reused buffers (bench/direct_io.py measures both).
IMAGES_BLOCK = 4 << 20


class LogWriter:
    """Streams one log into the store: images are appended to ``images.bin`` as they come, so
    memory does not grow with the log; :meth:`finish` writes the tables and then the manifest.

    Each image is hashed once, while streaming (its digest goes to the index, and the manifest
    covers ``images.bin`` through those digests), so :meth:`finish` never re-reads the image
    file. Writes go to a hidden staging folder that is renamed into place only when complete.
    """

    def __init__(self, store_root: Path, log_id: str) -> None:
        self.root = Path(store_root)
        self.log_id = log_id
        self.final = self.root / log_id
        self.stage = self.root / f".staging-{log_id}"
        if self.stage.exists():
            shutil.rmtree(self.stage)
        self.stage.mkdir(parents=True)
        # bulk bytes written once and not read back here: past the page cache where possible
        self._bin = DirectFile(self.stage / "images.bin", block=IMAGES_BLOCK)
        self._offset = 0
        self._index = _ImageIndex()

    def add_image(
        self,
        camera: str,
        t_ns: int,
        data: bytes | bytearray | memoryview | np.ndarray,
        fmt: str = "jpeg",
        width: int = 0,
        height: int = 0,
    ) -> ImageRecord:
        """Append one encoded image. ``data`` may be any contiguous byte buffer (bytes, a
        memoryview, a uint8 array): it is hashed and written without a copy."""
        t = int(t_ns)
        digest = self.append_image(camera, t, data, fmt, width, height)
        return ImageRecord(camera, t, fmt, int(width), int(height), None, digest.hex())

    def append_image(
        self,
        camera: str,
        t_ns: int,
        data: bytes | bytearray | memoryview | np.ndarray,
        fmt: str = "jpeg",
        width: int = 0,
        height: int = 0,
    ) -> bytes:
        """:meth:`add_image` without building its record (a streaming ingest keeps none: one
        object and one hex string less per image); returns the image's raw digest."""
        t = int(t_ns)
        if self._index.has(camera, t):
            raise StoreError(f"log {self.log_id}: two images for camera {camera} at t_ns={t_ns}")
        buf: bytes | memoryview
        if isinstance(data, bytes):
            buf = data
        elif isinstance(data, np.ndarray):
            buf = np.ascontiguousarray(data).reshape(-1).view(np.uint8).data
        else:
            buf = memoryview(data).cast("B")
        digest = image_digest(buf)
        # copied into the file's aligned write block at once, while the bytes are still in the
        # CPU cache (the block goes to the disk on a background thread: drivecore.direct_io)
        self._bin.write(buf)
        n = len(buf)
        self._index.add(camera, t, fmt, int(width), int(height), digest, self._offset, n)
        self._offset += n
        return digest

    def abort(self) -> None:
        self._bin.abort()
        shutil.rmtree(self.stage, ignore_errors=True)

    def finish(self, log: Log) -> Path:
        """Write everything but images from ``log`` (its ``images`` with ``data`` are added here)."""
        if log.meta.log_id != self.log_id:
            raise StoreError(f"writer for {self.log_id} got log {log.meta.log_id}")
        for im in log.images:
            if im.data is not None and not self._index.has(im.camera, int(im.t_ns)):
                self.add_image(im.camera, im.t_ns, im.data, im.format, im.width, im.height)
        self._bin.finish()
        # images.bin must be on disk before the manifest says the log is complete; the fsync
        # waits on the disk without the GIL, so it runs beside the table writes below
        sync_error: list[BaseException] = []

        def _sync(fd: int = self._bin.fileno()) -> None:
            try:
                os.fsync(fd)
            except BaseException as e:  # re-raised in this thread after the join
                sync_error.append(e)

        syncer = threading.Thread(target=_sync, name=f"fsync-{self.log_id}", daemon=True)
        syncer.start()
        try:
            d = self.stage
            tables = {
                "ego.parquet": _ego_table(log.ego),
                **_agent_tables(log.agents),
                **_map_tables(log.map),
                "traffic_lights.parquet": _lights_table(log.traffic_lights),
                "tags.parquet": _tags_table(log.tags),
                "images.parquet": self._index.table(),
            }
            digests = {name: _write_table(d / name, t) for name, t in tables.items()}
        finally:
            syncer.join()
            self._bin.close()
        if sync_error:
            raise sync_error[0]
        atomic_write_json(d / "meta.json", _meta_record(log, len(self._index)))
        files = sorted(p.name for p in d.iterdir() if p.is_file() and not p.name.startswith("."))
        entries: dict[str, dict[str, Any]] = {}
        for name in files:
            if name == "images.bin":  # covered by the images' digests: the file is not read again
                entries[name] = {
                    "bytes": self._offset,
                    "image_digest": IMAGE_DIGEST,
                    "digests_sha256": hashlib.sha256(self._index.digests).hexdigest(),
                }
            else:
                digest = digests[name] if name in digests else file_sha256(d / name)
                entries[name] = {"bytes": (d / name).stat().st_size, "sha256": digest}
        manifest = {
            "format": STORE_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "log_id": self.log_id,
            "files": entries,
        }
        atomic_write_json(d / "manifest.json", manifest)
        if self.final.exists():
            shutil.rmtree(self.final)
        os.replace(d, self.final)
        return self.final


def _meta_record(log: Log, n_images: int) -> dict[str, Any]:
    meta = asdict(log.meta)
    meta["ego_reference"] = log.meta.ego_reference.value
    return {
        "schema_version": SCHEMA_VERSION,
        "meta": meta,
        "cameras": [
            {
                "name": c.name,
                "width": c.width,
                "height": c.height,
                "intrinsics": c.intrinsics.reshape(-1).tolist(),
                "ego_from_camera": c.ego_from_camera.reshape(-1).tolist(),
                "distortion": c.distortion.tolist(),
            }
            for c in log.cameras
        ],
        "route": {
            "lane_ids": list(log.route.lane_ids),
            "roadblock_ids": list(log.route.roadblock_ids),
            "goal_xy_yaw": None
            if log.route.goal_xy_yaw is None
            else [float(v) for v in log.route.goal_xy_yaw],
        },
        "counts": {
            "ego_steps": len(log.ego),
            "agents": len(log.agents),
            "agent_steps": len(log.agents.t_ns),
            "lanes": len(log.map.lanes),
            "crosswalks": len(log.map.crosswalks),
            "stop_lines": len(log.map.stop_lines),
            "traffic_light_rows": len(log.traffic_lights),
            "images": n_images,
            "tags": len(log.tags),
        },
        "time_range_ns": [int(log.ego.t_ns[0]), int(log.ego.t_ns[-1])] if len(log.ego) else [0, 0],
    }


def _ego_table(ego: EgoTrack) -> pa.Table:
    cols: dict[str, pa.Array] = {"t_ns": pa.array(ego.t_ns, pa.int64())}
    for f in EGO_FIELDS:
        cols[f] = pa.array(getattr(ego, f), pa.float64())
    for f in CONTROL_FIELDS:
        v = getattr(ego, f)
        if v is not None:
            cols[f] = pa.array(v, pa.float64() if v.dtype.kind == "f" else pa.int8())
    return pa.table(cols)


def _agent_tables(ag: AgentTracks) -> dict[str, pa.Table]:
    t = len(ag.t_ns)
    cols: dict[str, pa.Array] = {
        "id": pa.array(ag.ids, pa.string()),
        "type": pa.array(ag.types, pa.int8()),
        "length_m": pa.array(ag.length_m, pa.float64()),
        "width_m": pa.array(ag.width_m, pa.float64()),
        "height_m": pa.array(ag.height_m, pa.float64()),
    }
    for f in AGENT_STATE_FIELDS:
        flat = pa.array(getattr(ag, f).reshape(-1), pa.float64())
        cols[f] = (
            pa.FixedSizeListArray.from_arrays(flat, t)
            if t
            else pa.array([[]] * len(ag), pa.list_(pa.float64()))
        )
    vflat = pa.array(ag.valid.reshape(-1), pa.bool_())
    cols["valid"] = (
        pa.FixedSizeListArray.from_arrays(vflat, t) if t else pa.array([[]] * len(ag), pa.list_(pa.bool_()))
    )
    return {
        "agents.parquet": pa.table(cols),
        "agent_times.parquet": pa.table({"t_ns": pa.array(ag.t_ns, pa.int64())}),
    }


def _map_tables(m: VectorMap) -> dict[str, pa.Table]:
    lanes = m.lanes
    return {
        "lanes.parquet": pa.table(
            {
                "id": pa.array([x.id for x in lanes], pa.string()),
                "kind": pa.array([x.kind.value for x in lanes], pa.string()),
                "centerline": pa.array([_flat(x.centerline) for x in lanes], pa.list_(pa.float64())),
                "left_boundary": pa.array([_flat(x.left_boundary) for x in lanes], pa.list_(pa.float64())),
                "right_boundary": pa.array([_flat(x.right_boundary) for x in lanes], pa.list_(pa.float64())),
                "speed_limit_mps": pa.array([x.speed_limit_mps for x in lanes], pa.float64()),
                "lane_group_id": pa.array([x.lane_group_id for x in lanes], pa.string()),
                "index_in_group": pa.array([x.index_in_group for x in lanes], pa.int32()),
                "successors": pa.array([x.successors for x in lanes], pa.list_(pa.string())),
                "predecessors": pa.array([x.predecessors for x in lanes], pa.list_(pa.string())),
                "left_neighbor": pa.array([x.left_neighbor for x in lanes], pa.string()),
                "right_neighbor": pa.array([x.right_neighbor for x in lanes], pa.string()),
                "is_intersection": pa.array([x.is_intersection for x in lanes], pa.bool_()),
                "traffic_light_controlled": pa.array([x.traffic_light_controlled for x in lanes], pa.bool_()),
                "stop_line_ids": pa.array([x.stop_line_ids for x in lanes], pa.list_(pa.string())),
            }
        ),
        "crosswalks.parquet": pa.table(
            {
                "id": pa.array([c.id for c in m.crosswalks], pa.string()),
                "polygon": pa.array([_flat(c.polygon) for c in m.crosswalks], pa.list_(pa.float64())),
            }
        ),
        "stop_lines.parquet": pa.table(
            {
                "id": pa.array([s.id for s in m.stop_lines], pa.string()),
                "polygon": pa.array([_flat(s.polygon) for s in m.stop_lines], pa.list_(pa.float64())),
                "kind": pa.array([s.kind.value for s in m.stop_lines], pa.string()),
                "lane_ids": pa.array([s.lane_ids for s in m.stop_lines], pa.list_(pa.string())),
            }
        ),
        "areas.parquet": pa.table(
            {
                "id": pa.array([a.id for a in m.areas], pa.string()),
                "polygon": pa.array([_flat(a.polygon) for a in m.areas], pa.list_(pa.float64())),
                "kind": pa.array([a.kind.value for a in m.areas], pa.string()),
            }
        ),
        "drivable.parquet": pa.table(
            {"polygon": pa.array([_flat(p) for p in m.drivable_area], pa.list_(pa.float64()))}
        ),
    }


def _lights_table(tl: TrafficLightStates) -> pa.Table:
    return pa.table(
        {
            "t_ns": pa.array(tl.t_ns, pa.int64()),
            "lane_id": pa.array(tl.lane_ids, pa.string()),
            "state": pa.array(tl.states, pa.int8()),
        }
    )


def _tags_table(tags: list[ScenarioTag]) -> pa.Table:
    return pa.table(
        {
            "t_ns": pa.array([g.t_ns for g in tags], pa.int64()),
            "type": pa.array([g.type for g in tags], pa.string()),
            "agent_id": pa.array([g.agent_id for g in tags], pa.string()),
        }
    )


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


# the files of a stored log that its vector map is read from (LogReader.map)
MAP_FILES = ("lanes.parquet", "crosswalks.parquet", "stop_lines.parquet", "areas.parquet", "drivable.parquet")
# maps read in this process, by the sha256 of their files' bytes (the last 4 distinct ones kept,
# first in first out; a town's map is a few MB in memory): the logs of one town hold the same map
# files, and copying a map read before costs a fraction of reading it again
_MAPS: dict[tuple[str, ...], VectorMap] = {}
_MAX_MAPS = 4
_MAP_LOCK = threading.Lock()


def clear_map_cache() -> None:
    """Forget the maps kept by :attr:`LogReader.map` in this process: the next log of each
    town reads its map files again (a benchmark's cold start; nothing else needs it)."""
    with _MAP_LOCK:
        _MAPS.clear()


def _copied(obj: Any) -> Any:
    """A shallow copy of map element ``obj`` (without running its validation again: its values
    were validated when read) whose mutable values (numpy arrays, lists) are copies of their own."""
    out = object.__new__(type(obj))
    d = out.__dict__
    for k, v in obj.__dict__.items():
        if isinstance(v, np.ndarray):
            v = v.copy()  # C-contiguous and writable, as the read's arrays
        elif isinstance(v, list):
            v = list(v)  # of ids: immutable elements
        d[k] = v
    return out


def _copy_map(vmap: VectorMap) -> VectorMap:
    """A copy of a read map that shares nothing mutable with it (the same values and types)."""
    return VectorMap(
        [_copied(ln) for ln in vmap.lanes],
        [_copied(c) for c in vmap.crosswalks],
        [_copied(s) for s in vmap.stop_lines],
        [_copied(a) for a in vmap.areas],
        [p.copy() for p in vmap.drivable_area],
    )


class LogReader:
    """Lazy view of one stored log: each part is read on first access and cached.

    Reading :attr:`meta` touches only ``meta.json``; image bytes are read one at a time by
    offset from ``images.bin`` (:meth:`image_bytes`), never all at once.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.image_index_checked = False  # set by check_image_index
        mpath = self.folder / "manifest.json"
        if not mpath.exists():
            raise StoreError(f"{self.folder}: incomplete log (no manifest.json); rerun the ingest")
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise StoreError(f"{mpath}: unreadable manifest ({e})") from None
        version = str(self.manifest.get("schema_version", ""))
        if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
            raise StoreError(
                f"{self.folder}: schema version {version} is not readable by this toolkit "
                f"(schema {SCHEMA_VERSION}); re-ingest the source log"
            )

    def verify(self) -> None:
        """Check every file against the manifest's sha256; raise naming the first corrupt file.

        ``images.bin`` (manifest key ``digests_sha256``, or ``images_sha256`` in stores of sha256
        image digests) is checked last, image by image against the already verified
        ``images.parquet``; stores whose manifest lists a whole-file ``sha256`` for it are
        checked that way."""
        files = self.manifest["files"]
        for name, info in sorted(files.items(), key=lambda kv: (_digests_key(kv[1]) is not None, kv[0])):
            p = self.folder / name
            if not p.exists():
                raise StoreError(f"{p}: missing (listed in the manifest)")
            if p.stat().st_size != info["bytes"]:
                raise StoreError(f"{p}: content does not match the manifest (corrupt or altered)")
            key = _digests_key(info)
            if key is not None:
                # stores written before the image_digest field used sha256 per image
                self._verify_images(p, str(info[key]), str(info.get("image_digest", "sha256")))
            elif file_sha256(p) != info["sha256"]:
                raise StoreError(f"{p}: content does not match the manifest (corrupt or altered)")

    def _verify_images(self, path: Path, digests_sha256: str, algorithm: str) -> None:
        digest_of = {IMAGE_DIGEST: image_digest, "sha256": _sha256_digest}.get(algorithm)
        if digest_of is None:
            raise StoreError(f"{self.folder / 'manifest.json'}: unknown image digest {algorithm!r}")
        t = self._image_index
        offs = np.asarray(t.column("offset").to_numpy(), np.int64)
        lens = np.asarray(t.column("length").to_numpy(), np.int64)
        ids = t.column(self._digest_column).to_pylist()
        order = np.argsort(offs, kind="stable")
        bad = StoreError(f"{path}: content does not match the manifest (corrupt or altered)")
        # the images must tile the file exactly: no gap, no overlap, nothing after the last
        ends = np.concatenate([[0], (offs[order] + lens[order])[:-1]]) if len(order) else offs
        if len(order) and (
            not np.array_equal(ends, offs[order])
            or int(offs[order][-1] + lens[order][-1]) != path.stat().st_size
        ):
            raise bad
        if not len(order) and path.stat().st_size:
            raise bad
        whole = hashlib.sha256()
        with open(path, "rb") as f:
            for i in order:
                digest = digest_of(f.read(int(lens[i])))
                if digest.hex() != ids[i]:
                    raise bad
                whole.update(digest)
        if whole.hexdigest() != digests_sha256:
            raise bad

    @functools.cached_property
    def _meta_json(self) -> dict[str, Any]:
        return json.loads((self.folder / "meta.json").read_text())

    @property
    def log_id(self) -> str:
        return str(self.manifest["log_id"])

    @functools.cached_property
    def meta(self) -> LogMeta:
        m = dict(self._meta_json["meta"])
        m["ego_reference"] = EgoReference(m["ego_reference"])
        return LogMeta(**m)

    @functools.cached_property
    def counts(self) -> dict[str, int]:
        return dict(self._meta_json["counts"])

    @functools.cached_property
    def cameras(self) -> list[CameraInfo]:
        return [
            CameraInfo(
                c["name"], c["width"], c["height"], c["intrinsics"], c["ego_from_camera"], c["distortion"]
            )
            for c in self._meta_json["cameras"]
        ]

    @functools.cached_property
    def route(self) -> Route:
        r = self._meta_json["route"]
        goal = r.get("goal_xy_yaw")
        return Route(list(r["lane_ids"]), list(r["roadblock_ids"]), None if goal is None else tuple(goal))

    def _table(self, name: str) -> pa.Table:
        return read_small_parquet(self.folder / name)

    @functools.cached_property
    def ego(self) -> EgoTrack:
        t = self._table("ego.parquet")
        kw: dict[str, Any] = {"t_ns": t.column("t_ns").to_numpy()}
        for f in EGO_FIELDS:
            kw[f] = t.column(f).to_numpy()
        for f in CONTROL_FIELDS:
            kw[f] = t.column(f).to_numpy() if f in t.column_names else None
        return EgoTrack(**kw)

    @functools.cached_property
    def agents(self) -> AgentTracks:
        t = self._table("agents.parquet")
        times = self._table("agent_times.parquet").column("t_ns").to_numpy()
        a, n = t.num_rows, len(times)

        def dense(col: str, dtype: Any) -> np.ndarray:
            c = t.column(col).combine_chunks()
            if a == 0 or n == 0:
                return np.zeros((a, n), dtype)
            return np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype).reshape(a, n)

        return AgentTracks(
            t_ns=times,
            ids=t.column("id").to_pylist(),
            types=t.column("type").to_numpy(),
            length_m=t.column("length_m").to_numpy(),
            width_m=t.column("width_m").to_numpy(),
            height_m=t.column("height_m").to_numpy(),
            **{f: dense(f, np.float64) for f in AGENT_STATE_FIELDS},
            valid=dense("valid", np.bool_),
        )

    def map_content_key(self) -> str | None:
        """What :attr:`map` was read from, as a key of its content: the sha256 of each of its
        files' bytes (:data:`MAP_FILES`), as :attr:`map` hashed them for the process's map
        cache. Logs with the same key have the same map (e.g. to share one
        :func:`drivecore.mapquery.map_index`). None where the map was not read from files."""
        _ = self.map
        return self.__dict__.get("_map_content_key")

    @functools.cached_property
    def map(self) -> VectorMap:
        """The log's vector map: read from its tables, or, where a log read before in this
        process had map files of the same bytes (the logs of one town; sha256 of the files,
        not the manifest's word for them), a copy of that map (the same values, types and array
        layout; every array, list and object the log's own, as a read gives). A missing file
        is read, and fails as a read does."""
        key = self._map_key()
        if key is None:
            return self._read_map()
        self.__dict__["_map_content_key"] = "|".join(key)
        with _MAP_LOCK:
            pristine = _MAPS.get(key)
        if pristine is None:
            pristine = self._read_map()
            with _MAP_LOCK:
                if key not in _MAPS and len(_MAPS) >= _MAX_MAPS:
                    _MAPS.pop(next(iter(_MAPS)))
                _MAPS[key] = pristine
        # the kept map is never handed out, so no reader's change to its own map reaches it
        return _copy_map(pristine)

    def _map_key(self) -> tuple[str, ...] | None:
        """The map's key in the process-wide map cache: the sha256 of every map file's bytes
        (small files: hashing them costs a fraction of parsing them); None when one is missing.
        Hashed here rather than taken from the manifest, so a file altered behind its manifest
        is read as it is, as without the cache."""
        try:
            return tuple(file_sha256(self.folder / name) for name in MAP_FILES)
        except OSError:
            return None

    def _read_map(self) -> VectorMap:
        # column by column (the polylines as slices of one array per column, the other columns
        # as Python lists), not row dicts: the same values as ``to_pylist`` rows give
        t = self._table("lanes.parquet")
        col = {c: column_pylist(t, c) for c in t.column_names if c not in _LANE_POLYLINES}
        polys = {c: polyline_column(t, c) for c in _LANE_POLYLINES}
        empty = np.zeros((0, 2))

        def required(p: np.ndarray | None) -> np.ndarray:
            return empty.copy() if p is None else p

        lanes = [
            Lane(
                id=col["id"][k],
                centerline=required(polys["centerline"][k]),
                left_boundary=polys["left_boundary"][k],
                right_boundary=polys["right_boundary"][k],
                kind=col["kind"][k],
                speed_limit_mps=col["speed_limit_mps"][k],
                lane_group_id=col["lane_group_id"][k],
                index_in_group=col["index_in_group"][k],
                successors=list(col["successors"][k]),
                predecessors=list(col["predecessors"][k]),
                left_neighbor=col["left_neighbor"][k],
                right_neighbor=col["right_neighbor"][k],
                is_intersection=col["is_intersection"][k],
                traffic_light_controlled=col["traffic_light_controlled"][k],
                stop_line_ids=list(col["stop_line_ids"][k]),
            )
            for k in range(t.num_rows)
        ]
        t = self._table("crosswalks.parquet")
        cws = [
            Crosswalk(i, required(p))
            for i, p in zip(t.column("id").to_pylist(), polyline_column(t, "polygon"))
        ]
        t = self._table("stop_lines.parquet")
        sls = [
            StopLine(i, required(p), kind, list(lids))
            for i, p, kind, lids in zip(
                t.column("id").to_pylist(),
                polyline_column(t, "polygon"),
                t.column("kind").to_pylist(),
                t.column("lane_ids").to_pylist(),
            )
        ]
        t = self._table("areas.parquet")
        areas = [
            Area(i, required(p), kind)
            for i, p, kind in zip(
                t.column("id").to_pylist(), polyline_column(t, "polygon"), t.column("kind").to_pylist()
            )
        ]
        drivable = polyline_column(self._table("drivable.parquet"), "polygon")
        return VectorMap(lanes, cws, sls, areas, [p for p in drivable if p is not None])

    @functools.cached_property
    def traffic_lights(self) -> TrafficLightStates:
        t = self._table("traffic_lights.parquet")
        return TrafficLightStates(
            t.column("t_ns").to_numpy(), t.column("lane_id").to_pylist(), t.column("state").to_numpy()
        )

    @functools.cached_property
    def tags(self) -> list[ScenarioTag]:
        t = self._table("tags.parquet")  # column by column: the values row dicts hold
        cols = [column_pylist(t, c) for c in ("t_ns", "type", "agent_id")]
        return [ScenarioTag(ts, ty, a) for ts, ty, a in zip(*cols)]

    @functools.cached_property
    def _image_index(self) -> pa.Table:
        return self._table("images.parquet")

    @functools.cached_property
    def _digest_column(self) -> str:
        """``digest`` (XXH3-128 content ids); ``sha256`` in stores written before the switch."""
        return "digest" if "digest" in self._image_index.column_names else "sha256"

    @functools.cached_property
    def images(self) -> list[ImageRecord]:
        t = self._image_index
        names = ("camera", "t_ns", "format", "width", "height", self._digest_column)
        cols = {c: column_pylist(t, c) for c in names}
        return [
            ImageRecord(
                cols["camera"][i],
                cols["t_ns"][i],
                cols["format"][i],
                cols["width"][i],
                cols["height"][i],
                None,
                cols[self._digest_column][i],
            )
            for i in range(t.num_rows)
        ]

    def image_times(self, camera: str) -> np.ndarray:
        """Sorted timestamps of one camera's images (a copy: the caller may keep and change it)."""
        got = self._image_times_by_camera.get(camera)
        return np.zeros(0, np.int64) if got is None else got.copy()

    @functools.cached_property
    def _image_times_by_camera(self) -> dict[str, np.ndarray]:
        # grouped in one pass over the index (each camera's own scan read every row again)
        by: dict[str, list[int]] = {}
        for c, t in self.image_rows:
            by.setdefault(c, []).append(t)
        return {c: np.sort(np.asarray(ts, np.int64)) for c, ts in by.items()}

    def image_bytes(self, camera: str, t_ns: int) -> bytes:
        """The encoded bytes of one image, read by offset (nothing else is loaded)."""
        try:
            off, n = self.image_rows[(camera, int(t_ns))][:2]
        except KeyError:
            raise KeyError(f"log {self.log_id}: no image for {camera} at t_ns={t_ns}") from None
        with open(self.folder / "images.bin", "rb") as f:
            f.seek(off)
            data = f.read(n)
        if len(data) != n:
            raise StoreError(f"{self.folder / 'images.bin'}: truncated (image {camera}@{t_ns})")
        return data

    def nearest_image(self, camera: str, t_ns: int, tolerance_ns: int = 50_000_000) -> ImageRecord | None:
        """The image of ``camera`` closest in time to ``t_ns`` within ``tolerance_ns`` (nuPlan's 50 ms)."""
        times = self.image_times(camera)
        if not len(times):
            return None
        i = int(np.searchsorted(times, t_ns))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(times) and (best is None or abs(times[j] - t_ns) < abs(best - t_ns)):
                best = int(times[j])
        if best is None or abs(best - t_ns) > tolerance_ns:
            return None
        for rec in self.images:
            if rec.camera == camera and rec.t_ns == best:
                return rec
        return None

    def load(self) -> Log:
        """The full log (images as records without bytes)."""
        return Log(
            meta=self.meta,
            ego=self.ego,
            agents=self.agents,
            map=self.map,
            route=self.route,
            traffic_lights=self.traffic_lights,
            cameras=self.cameras,
            images=self.images,
            tags=self.tags,
        )

    # ---------------------------------------------------------------- bulk image reads
    @functools.cached_property
    def image_rows(self) -> dict[tuple[str, int], tuple[int, int, str, str, int, int]]:
        """The image index by (camera, t_ns): (offset, length, content id (hex digest), format,
        width, height); offset and length in bytes into ``images.bin``, width and height in pixels."""
        t = self._image_index
        cols = [  # column_pylist: to_pylist's values (the integer columns through numpy)
            column_pylist(t, c)
            for c in ("camera", "t_ns", "offset", "length", self._digest_column, "format", "width", "height")
        ]
        return {(c, int(x)): (o, n, s, f, w, h) for c, x, o, n, s, f, w, h in zip(*cols)}

    def check_image_index(self) -> None:
        """Cheap integrity check before trusting the index's digests as image ids:
        ``images.parquet`` must hash to the manifest's sha256 (a small file) and ``images.bin``
        must have the manifest's size. The image bytes themselves are not rehashed (their
        digests were taken by the store writer from the bytes it wrote; :meth:`verify` rehashes
        them). Raises :class:`StoreError` naming the file. Checked once per reader."""
        if self.image_index_checked:
            return
        files = self.manifest.get("files", {})
        idx, blob = files.get("images.parquet"), files.get("images.bin")
        if idx is None or blob is None:
            raise StoreError(f"{self.folder}: manifest lists no image index")
        p = self.folder / "images.parquet"
        if not p.is_file() or file_sha256(p) != idx["sha256"]:
            raise StoreError(f"{p}: content does not match the manifest (corrupt or altered)")
        b = self.folder / "images.bin"
        if not b.is_file() or b.stat().st_size != blob["bytes"]:
            raise StoreError(f"{b}: size does not match the manifest (corrupt or truncated)")
        self.image_index_checked = True

    def read_images(self, keys: Iterable[tuple[str, int]]) -> tuple[np.ndarray, np.ndarray]:
        """The encoded bytes of several images, (camera, t_ns) each, gathered into one buffer
        with one open of ``images.bin`` and reads straight into the buffer (no intermediate
        ``bytes``): one per run of images that follow each other in the file as in ``keys``.
        Returns ``(data, bounds)``: uint8 ``data`` and int64 ``bounds`` of len(keys) + 1 byte
        offsets (image ``i`` is ``data[bounds[i]:bounds[i + 1]]``)."""
        pos = self.image_rows
        spans = []
        for cam, t in keys:
            r = pos.get((cam, int(t)))
            if r is None:
                raise KeyError(f"log {self.log_id}: no image for {cam} at t_ns={t}")
            spans.append((r[0], r[1]))
        bounds = np.zeros(len(spans) + 1, np.int64)
        if spans:
            np.cumsum([n for _, n in spans], out=bounds[1:])
        data = np.empty(int(bounds[-1]), np.uint8)
        view = data.data  # a writable byte view of the buffer
        path = self.folder / "images.bin"
        with open(path, "rb", buffering=0) as f:
            for off, a, n in _runs_of(spans, bounds[:-1].tolist()):
                f.seek(off)
                got = 0
                while got < n:  # a raw read may return fewer bytes than asked for
                    k = f.readinto(view[a + got : a + n])
                    if not k:
                        raise StoreError(f"{path}: truncated (no bytes at offset {off + got})")
                    got += k
        return data, bounds


def _runs_of(spans: list[tuple[int, int]], starts: list[int]) -> Iterator[tuple[int, int, int]]:
    """The reads of :meth:`LogReader.read_images`: (file offset, buffer offset, bytes) of each
    run of images that follow each other in the file as in the buffer (``starts``: the images'
    consecutive buffer offsets), one read per run. The store appends a log's images in time
    order, so the cameras of one time, asked for in that order, are one read, not one each."""
    run: list[int] | None = None
    for (off, n), a in zip(spans, starts):
        if run is not None and off == run[0] + run[2]:  # next in the file, as in the buffer
            run[2] += n
            continue
        if run is not None:
            yield run[0], run[1], run[2]
        run = [off, a, n]
    if run is not None:
        yield run[0], run[1], run[2]


class SceneStore:
    """A folder of canonical logs."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def write(self, log: Log, images: Iterable[tuple[str, int, bytes]] = ()) -> Path:
        """Write a complete log; ``images`` may stream (camera, t_ns, bytes) triples as well."""
        w = self.writer(log.meta.log_id)
        try:
            for cam, t, data in images:
                w.add_image(cam, t, data)
            return w.finish(log)
        except BaseException:
            w.abort()
            raise

    def writer(self, log_id: str) -> LogWriter:
        self.root.mkdir(parents=True, exist_ok=True)
        return LogWriter(self.root, log_id)

    def has(self, log_id: str) -> bool:
        return (self.root / log_id / "manifest.json").exists()

    def log_ids(self) -> list[str]:
        """Ids of complete logs, sorted."""
        if not self.root.exists():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "manifest.json").exists())

    def incomplete(self) -> list[str]:
        if not self.root.exists():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and (p.name.startswith(".staging-") or not (p / "manifest.json").exists())
        )

    def open(self, log_id: str) -> LogReader:
        folder = self.root / log_id
        if not folder.exists():
            raise StoreError(f"{self.root}: no log {log_id!r} (have {len(self.log_ids())} logs)")
        return LogReader(folder)

    def __iter__(self) -> Iterator[LogReader]:
        for lid in self.log_ids():
            yield self.open(lid)

    def __len__(self) -> int:
        return len(self.log_ids())


def is_store(path: str | Path) -> bool:
    """True when ``path`` is a store folder (holds at least one complete log) or one log folder."""
    p = Path(path)
    if (p / "manifest.json").exists():
        try:
            return json.loads((p / "manifest.json").read_text()).get("format") == STORE_FORMAT
        except (OSError, json.JSONDecodeError):
            return False
    return p.is_dir() and any((c / "manifest.json").exists() for c in p.iterdir() if c.is_dir())


def open_logs(path: str | Path) -> list[LogReader]:
    """Readers for a store folder or a single log folder."""
    p = Path(path)
    if (p / "manifest.json").exists():
        return [LogReader(p)]
    return list(SceneStore(p))
