"""Shared decoding of recorded messages (Foxglove protobuf, ROS 1, ROS 2, JSON) into a canonical log.

Readers (:mod:`drivecore.ingest.mcap_source`, :mod:`drivecore.ingest.rosbag`) decode each message
with the right library and hand it to :func:`dispatch` with its topic role (from the topic
profile); :class:`LogAssembler` collects poses, tracks and lights as small arrays and streams
images straight into the scene store's :class:`~drivecore.store.LogWriter`, so memory does not
grow with the number of images.

Field access is case-insensitive once, here (:func:`fget`): ROS 1 ``CameraInfo.K`` and ROS 2
``CameraInfo.k`` read the same; times may be rosbags ``sec/nanosec``, genpy ``secs/nsecs`` or
protobuf ``seconds/nanos``.

Frames: the world frame is the profile's world frame (``map``); the ego frame ``base_link``.
Ego velocities are ego-local, agent velocities world-frame (DESIGN.md conventions).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import re
import struct
from array import array
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivecore.errors import SourceError, StoreError
from drivecore.geometry import matrix_from_quat_wxyz, wrap_angle
from drivecore.ingest.profiles import Profile, normalize_type
from drivecore.ingest.registry import IngestReport
from drivecore.schema import (
    AgentTracks,
    AgentType,
    Area,
    AreaKind,
    CameraInfo,
    Crosswalk,
    EgoReference,
    EgoTrack,
    Lane,
    LaneKind,
    Log,
    LogMeta,
    Route,
    StopLine,
    StopLineKind,
    TrafficLightState,
    TrafficLightStates,
    TurnIndicator,
    VectorMap,
)
from drivecore.store import LogWriter, SceneStore

log = logging.getLogger(__name__)

# how image bytes are checked: every image gets a cheap structural check (JPEG: SOI, a well-formed
# header segment chain with a SOF of non-zero size up to SOS, and EOI; PNG: signature, IHDR and
# IEND); a full cv2.imdecode runs on the first image of each camera, on every VERIFY_EVERY-th
# image, and on any image whose structure looks wrong. libjpeg decodes damaged entropy-coded data
# with a warning rather than failing, so beyond the header a decode proves little more than the
# structural check, at ~0.6 ms per 640x360 image; "all" still decodes every image.
VERIFY_EVERY = 100

_SOF_MARKERS = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))

# connectivity inference for lane lines without topology (metres, radians)
CONNECT_DIST_M = 1.0
CONNECT_HEADING_RAD = np.pi / 4

_AUTOWARE_TYPES = {
    0: AgentType.UNKNOWN,
    1: AgentType.VEHICLE,
    2: AgentType.TRUCK_BUS,
    3: AgentType.TRUCK_BUS,
    4: AgentType.TRUCK_BUS,
    5: AgentType.MOTORCYCLE,
    6: AgentType.BICYCLE,
    7: AgentType.PEDESTRIAN,
    8: AgentType.UNKNOWN,
    9: AgentType.STATIC_OBJECT,
    10: AgentType.STATIC_OBJECT,
    11: AgentType.STATIC_OBJECT,
}
_AUTOWARE_COLOR = {1: TrafficLightState.RED, 2: TrafficLightState.YELLOW, 3: TrafficLightState.GREEN}
_TURN = {2: int(TurnIndicator.LEFT), 3: int(TurnIndicator.RIGHT)}


# --------------------------------------------------------------------------------------------
# Field access, handled once for all encodings
# --------------------------------------------------------------------------------------------


# one agent observation as agent_obs stores it: x, y, z, yaw, vx, vy, l, w, h, type, in_ego
# (native doubles, as array("d") holds them)
_OBS = struct.Struct("11d")

_MISSING = object()
# an object of on_objects whose pose is not finite, as on_object_tuples drops (and counts) it
_DROPPED_OBJECT = ("", 0.0, *([math.nan] * 9))


# (message class, attribute name) -> whether _pb_lacks; bounded by the message types and field
# names a recording uses
_PB_LACKS: dict[tuple[type, str], bool] = {}


def _pb_lacks(tp: type, name: str) -> bool:
    """True when ``tp`` is a protobuf message class with neither a field nor a class attribute
    ``name``: no instance can have it (protobuf messages take no other attributes). Lets field
    access skip the failed ``getattr``, which raises inside and costs ~20x a hit."""
    key = (tp, name)
    lacks = _PB_LACKS.get(key)
    if lacks is None:
        fields = getattr(getattr(tp, "DESCRIPTOR", None), "fields_by_name", None)
        lacks = _PB_LACKS[key] = fields is not None and name not in fields and not hasattr(tp, name)
    return lacks


def _get(obj: Any, name: str) -> Any:
    """``getattr(obj, name, _MISSING)``."""
    if _pb_lacks(type(obj), name):
        return _MISSING
    return getattr(obj, name, _MISSING)


def fget(msg: Any, name: str, default: Any = _MISSING) -> Any:
    """``msg.name`` for rosbags/genpy/protobuf objects and dicts, falling back to the upper-case
    spelling (ROS 1 ``K``/``D``/``P``) and then to ``default``."""
    v = _get(msg, name)
    if v is not _MISSING:
        return v
    if isinstance(msg, dict):
        for k in (name, name.upper()):
            if k in msg:
                return msg[k]
    else:
        v = _get(msg, name.upper())
        if v is not _MISSING:
            return v
    if default is _MISSING:
        raise AttributeError(f"message {type(msg).__name__} has no field {name!r}")
    return default


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ROS 2 / ROS 1 / protobuf time (0 when absent)."""
    if stamp is None:
        return 0
    for s_name, n_name in (("sec", "nanosec"), ("seconds", "nanos"), ("secs", "nsecs"), ("sec", "nsec")):
        s = _get(stamp, s_name)
        if s is not _MISSING and s is not None:
            n = _get(stamp, n_name)
            if n is not _MISSING and n is not None:
                return int(s) * 1_000_000_000 + int(n)
    return 0


def header_stamp(msg: Any) -> int:
    """The message's own time: ``header.stamp``, else ``stamp`` / ``timestamp`` (0 when none)."""
    if isinstance(msg, dict):
        return 0
    hdr = _get(msg, "header")
    if hdr is not _MISSING and hdr is not None:
        st = _get(hdr, "stamp")
        return stamp_ns(None if st is _MISSING else st)
    for name in ("timestamp", "stamp"):
        st = _get(msg, name)
        if st is not _MISSING and st is not None:
            return stamp_ns(st)
    return 0


def header_frame(msg: Any) -> str:
    hdr = fget(msg, "header", None)
    return str(fget(hdr, "frame_id", "")) if hdr is not None else str(fget(msg, "frame_id", ""))


def _xyz(v: Any) -> tuple[float, float, float]:
    return float(fget(v, "x", 0.0)), float(fget(v, "y", 0.0)), float(fget(v, "z", 0.0))


def _quat_wxyz(q: Any) -> np.ndarray:
    return np.array([fget(q, "w", 1.0), fget(q, "x", 0.0), fget(q, "y", 0.0), fget(q, "z", 0.0)], np.float64)


def _yaw(q_wxyz: np.ndarray | tuple[float, float, float, float]) -> float:
    """Heading of a quaternion (NaN for a non-finite or zero one, so the pose is dropped)."""
    # plain floats: numpy scalar arithmetic costs ~10x more per call, and this runs per pose
    w, x, y, z = (float(v) for v in q_wxyz)
    return _yaw4(w, x, y, z)


def _yaw4(w: float, x: float, y: float, z: float) -> float:
    """:func:`_yaw` of the quaternion ``(w, x, y, z)`` given as plain floats."""
    n = w * w + x * x + y * y + z * z
    if not math.isfinite(n) or n == 0:
        return float("nan")
    # dividing by the norm keeps unnormalised quaternions exact
    return math.atan2(2.0 * (w * z + x * y) / n, 1.0 - 2.0 * (y * y + z * z) / n)


def _bytes(data: Any) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, np.ndarray):
        return data.tobytes()
    return bytes(data)


def _points(pts: Any) -> np.ndarray:
    """(N, 3) float64 of a sequence of points (x, y, z fields; a missing one reads 0)."""
    try:
        # the fields read directly (the common case: every point has all three), the repeated
        # field taken as a list in one call ([:], no IndexError ending the loop)
        rows = [(float(p.x), float(p.y), float(p.z)) for p in pts[:]]
    except (AttributeError, TypeError):
        rows = [_xyz(p) for p in pts]
    return np.array(rows, np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------


def image_format(data: bytes | memoryview, declared: str) -> str | None:
    """'jpeg' / 'png' from the magic bytes, else from the declared format; None if unsupported."""
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    d = declared.lower()
    if "jpeg" in d or "jpg" in d:
        return "jpeg"
    if "png" in d:
        return "png"
    return None


def image_size(data: bytes | memoryview, fmt: str) -> tuple[int, int]:
    """(width, height) from a JPEG SOF or PNG IHDR header; (0, 0) when not found."""
    if fmt == "png" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if fmt == "jpeg":
        i, n = 2, len(data)
        while i + 9 < n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            seg = int.from_bytes(data[i + 2 : i + 4], "big")
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h = int.from_bytes(data[i + 5 : i + 7], "big")
                w = int.from_bytes(data[i + 7 : i + 9], "big")
                return w, h
            i += 2 + seg
    return 0, 0


def _jpeg_header_ok(data: bytes | memoryview) -> bool:
    """SOI, then marker segments each starting with 0xFF and fitting in the data, a SOF with a
    non-zero width and height, and SOS (where the header ends). Reads the header only."""
    return _jpeg_header_end(data) > 0


def _jpeg_header_end(data: bytes | memoryview) -> int:
    """Where the SOS segment of a well-formed JPEG header ends (see :func:`_jpeg_header_ok`);
    0 when the header is not well formed. Only ``data[:end]`` decides the result."""
    n, i, sof = len(data), 2, False
    for _ in range(64):  # a JPEG header has a handful of segments
        if i + 4 > n or data[i] != 0xFF:
            return 0
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        seg = (data[i + 2] << 8) | data[i + 3]
        if seg < 2 or i + 2 + seg > n:
            return 0
        if marker == 0xDA:
            return i + 2 + seg if sof else 0
        if marker in _SOF_MARKERS:
            if seg < 8:
                return 0
            h, w = (data[i + 5] << 8) | data[i + 6], (data[i + 7] << 8) | data[i + 8]
            if h == 0 or w == 0:
                return 0
            sof = True
        i += 2 + seg
    return 0


def image_structure_ok(data: bytes | memoryview, fmt: str) -> bool:
    """Cheap structural check of encoded image bytes (no pixel decoding)."""
    if fmt == "jpeg":
        # find, not `in`: bytes.__contains__ first tries the argument as an int and raises (and
        # clears) a TypeError inside, ~1800 instructions per image
        return data[:2] == b"\xff\xd8" and bytes(data[-64:]).find(b"\xff\xd9") >= 0 and _jpeg_header_ok(data)
    if fmt == "png":
        return (
            data[:8] == b"\x89PNG\r\n\x1a\n"
            and data[12:16] == b"IHDR"
            and bytes(data[-16:]).find(b"IEND") >= 0
        )
    return False


def image_decodes(data: bytes | memoryview) -> bool:
    """True when OpenCV can decode the image (at 1/8 scale, which is enough to prove it)."""
    import cv2

    arr = np.frombuffer(data, np.uint8)
    if not arr.size:
        return False
    return cv2.imdecode(arr, cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None


# --------------------------------------------------------------------------------------------
# The assembler
# --------------------------------------------------------------------------------------------


def sanitize_log_id(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._+-]+", "_", name).strip("._") or "log"
    return s


class LogAssembler:
    """Collects decoded messages of one recording and writes one canonical log to the store.

    Call the ``on_*`` methods while reading, then :meth:`finish` (or :meth:`abort`). The store's
    staging folder is removed on abort, so a failed ingest never leaves a log looking complete.
    """

    def __init__(
        self,
        path: Path,
        source_name: str,
        store: SceneStore,
        profile: Profile,
        log_id: str | None = None,
        verify_images: str = "sample",
        map_path: str | Path | None = None,
        cameras: tuple[str, ...] = (),
    ) -> None:
        self.path = Path(path)
        self.cameras = set(cameras)  # empty: keep every camera
        # a map given by the user wins; otherwise a Lanelet2 file beside the log fills in when
        # the recording has no map of its own
        self.map_path = Path(map_path) if map_path else None
        self.source_name = source_name
        self.store = store
        self.profile = profile
        self.verify_images = verify_images
        self.log_id = log_id or sanitize_log_id(self.path.stem if self.path.is_file() else self.path.name)
        self._writer: LogWriter | None = None
        self.roles_seen: set[str] = set()
        self.dropped: Counter[str] = Counter()
        self.warnings: list[str] = []
        self.meta_json: dict[str, Any] | None = None
        # ego
        self.ego_tf: list[tuple[int, float, float, float, float]] = []
        self.odom: list[tuple[int, float, float, float, float, float, float, float]] = []
        self.accel: list[tuple[int, float, float]] = []
        self.vel_report: list[tuple[int, float, float, float]] = []
        self.static_tf: dict[str, tuple[str, np.ndarray]] = {}
        self.controls: dict[str, list[tuple[int, float]]] = defaultdict(list)
        # cameras
        self.cam_info: dict[str, dict[str, Any]] = {}
        self.cam_frame: dict[str, str] = {}
        self.cam_size: dict[str, tuple[int, int]] = {}
        self.images: Counter[str] = Counter()
        self.image_span: dict[str, tuple[int, int]] = {}
        self._verified: Counter[str] = Counter()
        # per camera, the JPEG header (SOI up to the end of SOS) of the last image whose
        # structure checked out: an encoder repeats it byte for byte, and an image starting
        # with the same bytes has the same, valid header structure (see _jpeg_header_end)
        self._jpeg_header: dict[str, bytes] = {}
        # agents: id -> list of (t, x, y, z, yaw, vx, vy, l, w, h, type); frame per observation
        # agents: id -> (times, 11 doubles per observation: x, y, z, yaw, vx, vy, l, w, h, type,
        # in_ego), compact arrays rather than tuples of floats (~100 instead of ~400 bytes each),
        # so a long recording's tracks stay small until they are assembled
        self.agent_obs: dict[str, tuple[array[int], array[float]]] = {}
        self.agent_times: list[int] = []
        # lights (t, key, state) where key is a lane id or an integer group id
        self.light_obs: list[tuple[int, str, int]] = []
        self.light_msgs = 0
        # map
        self.map_elements: dict[str, dict[str, Any]] = {}
        self.lane_int_to_id: dict[int, str] = {}
        self.topology_known = False

    # -- bookkeeping ---------------------------------------------------------------------------

    @property
    def writer(self) -> LogWriter:
        if self._writer is None:
            self._writer = self.store.writer(self.log_id)
        return self._writer

    def count(self, key: str, n: int = 1) -> None:
        self.dropped[key] += n

    def warn(self, msg: str) -> None:
        if len(self.warnings) < 50:
            self.warnings.append(msg)
        log.warning("%s: %s", self.path, msg)

    def count_and_warn_first(self, key: str, msg: str) -> None:
        """Count one skipped message under ``key``; warn with ``msg`` on the first only (a bad
        topic is one warning, not one per message)."""
        self.dropped[key] += 1
        if self.dropped[key] == 1:
            self.warn(msg)

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None

    # -- callbacks -----------------------------------------------------------------------------

    def on_tf(
        self,
        t_ns: int,
        parent: str,
        child: str,
        xyz: tuple[float, float, float],
        q_wxyz: np.ndarray | tuple[float, float, float, float],
        static: bool,
    ) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if parent in self.profile.world_frames and child in self.profile.ego_frames:
            self.ego_tf.append((t_ns, xyz[0], xyz[1], xyz[2], _yaw(q_wxyz)))
            return
        if child in self.static_tf:
            return
        # any other transform is treated as a fixed mounting (sensor extrinsics)
        q = np.asarray(q_wxyz, np.float64)
        if all(np.isfinite(xyz)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 0:
            t = np.eye(4)
            t[:3, :3] = matrix_from_quat_wxyz(q)
            t[:3, 3] = xyz
            self.static_tf[child] = (parent, t)

    def on_odometry(
        self,
        t_ns: int,
        xyz: tuple[float, float, float] | None,
        yaw: float | None,
        v_local: tuple[float, float] | None,
        yaw_rate: float | None,
        acc_local: tuple[float, float] | None = None,
    ) -> None:
        nan = float("nan")
        x, y, z = xyz if xyz is not None else (nan, nan, nan)
        vx, vy = v_local if v_local is not None else (nan, nan)
        self.odom.append(
            (t_ns, x, y, z, nan if yaw is None else yaw, vx, vy, nan if yaw_rate is None else yaw_rate)
        )
        if acc_local is not None:
            self.accel.append((t_ns, acc_local[0], acc_local[1]))

    def on_velocity_report(self, t_ns: int, v_lon: float, v_lat: float, heading_rate: float) -> None:
        """Vehicle-reported ego-local velocity; used where odometry gives no twist."""
        self.vel_report.append((t_ns, v_lon, v_lat, heading_rate))

    def on_acceleration(self, t_ns: int, ax: float, ay: float) -> None:
        self.accel.append((t_ns, ax, ay))

    def on_control(self, t_ns: int, name: str, value: float) -> None:
        self.controls[name].append((t_ns, float(value)))

    def on_camera_info(self, camera: str, width: int, height: int, k: Any, d: Any, frame_id: str) -> None:
        if camera in self.cam_info or (self.cameras and camera not in self.cameras):
            return
        kk = np.asarray(k, np.float64).reshape(-1)
        if kk.size != 9 or not np.all(np.isfinite(kk)):
            self.count("camera_info_invalid")
            return
        self.cam_info[camera] = {
            "width": int(width),
            "height": int(height),
            "K": kk.reshape(3, 3),
            "D": np.asarray(d, np.float64).reshape(-1),
        }
        if frame_id:
            self.cam_frame.setdefault(camera, frame_id.lstrip("/"))

    def on_image(
        self, camera: str, t_ns: int, data: bytes | memoryview, declared: str, frame_id: str
    ) -> None:
        """One encoded image; ``data`` may be a read-only view (it is stored without a copy)."""
        fmt = image_format(data, declared)
        if fmt is None:
            self.count("image_unsupported_format")
            return
        if self.cameras and camera not in self.cameras:
            return
        hdr = self._jpeg_header.get(camera) if fmt == "jpeg" else None
        # bytes(...) first: a memoryview compares item by item (~25 instructions a byte), bytes
        # with one memcmp, and a JPEG header is hundreds of bytes
        if hdr is not None and bytes(data[: len(hdr)]) == hdr:
            ok = bytes(data[-64:]).find(b"\xff\xd9") >= 0  # the rest of image_structure_ok's JPEG check
        else:
            ok = image_structure_ok(data, fmt)
            if ok and fmt == "jpeg":
                self._jpeg_header[camera] = bytes(data[: _jpeg_header_end(data)])
        full = (
            self.verify_images == "all"
            or not ok
            or (self.verify_images == "sample" and self._verified[camera] % VERIFY_EVERY == 0)
        )
        self._verified[camera] += 1
        if full and self.verify_images != "none":
            ok = image_decodes(data)
        if not ok:
            self.count("image_undecodable")
            if self.dropped["image_undecodable"] <= 3:
                self.warn(f"{camera} image at t_ns={t_ns} does not decode; dropped")
            return
        size = self.cam_size.get(camera)
        if size is None:
            size = image_size(data, fmt)
            self.cam_size[camera] = size
        try:
            # the writer attribute once it exists (the property's call saved on every image)
            (self._writer or self.writer).append_image(camera, t_ns, data, fmt, size[0], size[1])
        except StoreError:  # the store refuses a second image of one camera at one time
            self.count("image_duplicate")
            return
        self.images[camera] += 1
        # images come in time order: the span is set once and then moves at its end only
        span = self.image_span.get(camera)
        if span is None:
            self.image_span[camera] = (t_ns, t_ns)
        elif not span[0] <= t_ns <= span[1]:
            self.image_span[camera] = (min(span[0], t_ns), max(span[1], t_ns))
        if frame_id and camera not in self.cam_frame:
            self.cam_frame[camera] = frame_id.lstrip("/")

    def on_objects(self, t_ns: int, frame: str, rows: list[dict[str, Any]]) -> None:
        """``rows``: id, type (AgentType), x, y, z, yaw, length, width, height and optional world
        velocity vx, vy (None: estimated from positions). ``frame``: world or ego frame."""
        nan = math.nan
        tuples: list[tuple[Any, ...]] = []
        for r in rows:
            # read in this order, stopping at the first non-finite value (a pose that is not
            # finite drops the object, whatever its other fields hold)
            x = float(r["x"])
            y = float(r["y"]) if math.isfinite(x) else nan
            z = float(r["z"]) if math.isfinite(y) else nan
            yaw = float(r["yaw"]) if math.isfinite(z) else nan
            if not math.isfinite(yaw):
                tuples.append(_DROPPED_OBJECT)  # counted by on_object_tuples
                continue
            vx, vy = r.get("vx"), r.get("vy")
            tuples.append(
                (
                    str(r["id"]),
                    float(int(r["type"])),
                    x,
                    y,
                    z,
                    yaw,
                    float(r["length"]),
                    float(r["width"]),
                    float(r["height"]),
                    nan if vx is None else float(vx),
                    nan if vy is None else float(vy),
                )
            )
        self.on_object_tuples(t_ns, frame, tuples)

    def on_object_tuples(self, t_ns: int, frame: str, rows: list[tuple[Any, ...]]) -> None:
        """:meth:`on_objects` with each object as a tuple of floats (id first, then type code,
        x, y, z, yaw, length, width, height, vx, vy; NaN velocity: estimated from positions);
        an object whose x, y, z or yaw is not finite is dropped and counted."""
        self.agent_times.append(t_ns)
        in_ego = 1.0 if frame.lstrip("/") in self.profile.ego_frames else 0.0
        t = int(t_ns)
        isfinite, obs, pack = math.isfinite, self.agent_obs, _OBS.pack
        for aid, typ, x, y, z, yaw, length, width, height, vx, vy in rows:
            if not (isfinite(x) and isfinite(y) and isfinite(z) and isfinite(yaw)):
                self.count("agent_pose_nonfinite")
                continue
            track = obs.get(aid)
            if track is None:
                track = obs[aid] = (array("q"), array("d"))
            track[0].append(t)
            # packed in one call and appended as bytes: array.extend converts item by item,
            # through the generic argument parser (~200 instructions a double)
            track[1].frombytes(pack(x, y, z, yaw, vx, vy, length, width, height, typ, in_ego))

    def on_lights(self, t_ns: int, rows: list[tuple[str, int]]) -> None:
        self.light_msgs += 1
        for key, state in rows:
            self.light_obs.append((t_ns, str(key), int(state)))

    def on_map_element(self, eid: str, element: str, lines: list[np.ndarray], meta: dict[str, str]) -> None:
        if eid in self.map_elements or not lines:
            return
        self.map_elements[eid] = {"element": element, "lines": lines, "meta": meta}

    def on_meta_json(self, text: str) -> None:
        try:
            rec = json.loads(text)
        except json.JSONDecodeError:
            self.warn("log metadata is not valid JSON; ignored")
            return
        if isinstance(rec, dict) and isinstance(rec.get("meta"), dict):
            self.meta_json = rec
            lid = rec["meta"].get("log_id")
            if isinstance(lid, str) and lid and self._writer is None:
                self.log_id = sanitize_log_id(lid)

    # -- finishing -----------------------------------------------------------------------------

    def check_roles(self) -> None:
        missing = self.profile.missing(self.roles_seen)
        if missing:
            parts = [f"{role} (expected topics: {', '.join(topics) or '-'})" for role, topics in missing]
            raise SourceError(
                self.path,
                f"recording lacks roles required by topic profile '{self.profile.name}': " + "; ".join(parts),
            )

    def _sorted_stream(self, rows: list[tuple[Any, ...]], name: str) -> tuple[np.ndarray, np.ndarray]:
        """(values (N, K) float with column 0 unused, times (N,) int64): sorted by time, with
        backwards steps counted and duplicate times dropped (first kept)."""
        arr = np.array(rows, np.float64)
        t = np.array([r[0] for r in rows], np.int64)
        back = int(np.sum(np.diff(t) < 0))
        if back:
            self.count(f"{name}_non_monotonic", back)
            self.warn(f"{name}: {back} timestamps went backwards; re-sorted")
        order = np.argsort(t, kind="stable")
        arr, t = arr[order], t[order]
        keep = np.ones(len(t), bool)
        keep[1:] = np.diff(t) > 0
        if not keep.all():
            self.count(f"{name}_duplicate_time", int((~keep).sum()))
        return arr[keep], t[keep]

    def _ego(self) -> EgoTrack:
        src = self.ego_tf if self.ego_tf else [r[:5] for r in self.odom]
        name = "ego_tf" if self.ego_tf else "ego_odometry"
        if not src:
            raise SourceError(self.path, "no ego pose: no map->base_link transform and no odometry messages")
        arr, t = self._sorted_stream(src, name)
        fin = np.all(np.isfinite(arr[:, 1:5]), axis=1)
        if not fin.all():
            self.count("ego_pose_nonfinite", int((~fin).sum()))
            self.warn(f"{int((~fin).sum())} ego poses with NaN/inf dropped")
        arr, t = arr[fin], t[fin]
        if not len(t):
            raise SourceError(self.path, "no finite ego pose in the recording")
        x, y, z, yaw = arr[:, 1], arr[:, 2], arr[:, 3], np.asarray(wrap_angle(arr[:, 4]), np.float64)
        ts = (t - t[0]).astype(np.float64) * 1e-9
        n = len(t)

        def grad(v: np.ndarray) -> np.ndarray:
            return np.gradient(v, ts) if n > 1 else np.zeros(n)

        vxw, vyw = grad(x), grad(y)
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = c * vxw + s * vyw, -s * vxw + c * vyw
        yaw_rate = grad(np.unwrap(yaw))
        twist_sources = []
        if self.vel_report:
            vr, vt = self._sorted_stream(self.vel_report, "velocity_report")
            twist_sources.append((vr, vt, ((1, "vx"), (2, "vy"), (3, "yaw_rate"))))
        if self.odom:
            o, ot = self._sorted_stream(self.odom, "odometry")
            twist_sources.append((o, ot, ((5, "vx"), (6, "vy"), (7, "yaw_rate"))))
        # odometry last: its twist wins over the vehicle report where both exist
        for o, ot, cols in twist_sources:
            for col, target in cols:
                ok = np.isfinite(o[:, col])
                if ok.any():
                    vals = _sample(ot[ok], o[ok, col], t)
                    if target == "vx":
                        vx = np.where(np.isfinite(vals), vals, vx)
                    elif target == "vy":
                        vy = np.where(np.isfinite(vals), vals, vy)
                    else:
                        yaw_rate = np.where(np.isfinite(vals), vals, yaw_rate)
        ax, ay = grad(vx), grad(vy)
        if self.accel:
            a, at = self._sorted_stream(self.accel, "acceleration")
            for col in (1, 2):
                ok = np.isfinite(a[:, col])
                if ok.any():
                    vals = _sample(at[ok], a[ok, col], t)
                    if col == 1:
                        ax = np.where(np.isfinite(vals), vals, ax)
                    else:
                        ay = np.where(np.isfinite(vals), vals, ay)
        ctrl: dict[str, np.ndarray | None] = {}
        for name_ in ("steering_rad", "throttle", "brake", "turn_indicator", "gear"):
            rows = self.controls.get(name_)
            if not rows:
                ctrl[name_] = None
                continue
            rows = sorted(rows)
            ct = np.array([r[0] for r in rows], np.int64)
            cv = np.array([r[1] for r in rows], np.float64)
            idx = np.clip(np.searchsorted(ct, t, side="right") - 1, 0, len(ct) - 1)
            ctrl[name_] = cv[idx]
        return EgoTrack(t, x, y, z, yaw, vx, vy, ax, ay, yaw_rate, **ctrl)  # type: ignore[arg-type]

    def _agents(self, ego: EgoTrack) -> AgentTracks:
        if not self.agent_times:
            return AgentTracks.empty()
        times = np.unique(np.asarray(self.agent_times, np.int64))
        if int(np.sum(np.diff(np.asarray(self.agent_times, np.int64)) < 0)):
            self.count("agents_non_monotonic", int(np.sum(np.diff(np.asarray(self.agent_times)) < 0)))
        ids = sorted(self.agent_obs, key=lambda k: (min(self.agent_obs[k][0]), k))
        a, n = len(ids), len(times)
        arrs = {f: np.zeros((a, n)) for f in ("x", "y", "z", "yaw", "vx", "vy")}
        valid = np.zeros((a, n), bool)
        types = np.zeros(a, np.int8)
        dims = np.zeros((a, 3))
        for i, aid in enumerate(ids):
            o_t, o_v = self.agent_obs[aid]
            vals = np.frombuffer(o_v, np.float64).reshape(-1, 11)
            # the type and size seen most (median): one per track nearly always, and then
            # they are the first row's, without the Counter and the median's partition
            codes = vals[:, 9]
            if (codes == codes[0]).all():
                types[i] = codes[:1].astype(np.int64).tolist()[0]  # converted as below
            else:
                types[i] = Counter(codes.astype(np.int64).tolist()).most_common(1)[0][0]
            box = vals[:, 6:9]
            bits = box.view(np.int64)
            # bit for bit the same rows, finite and far from overflow: exactly what the median
            # (the middle value, or the mean of two equal ones) gives
            if (bits == bits[0]).all() and (np.abs(box[0]) < 1e300).all():
                dims[i] = box[0]
            else:
                dims[i] = np.median(box, axis=0)
            ot = np.frombuffer(o_t, np.int64)
            js = np.searchsorted(times, ot)
            cols = vals[:, :6].copy()  # x, y, z, yaw, vx, vy
            for k in np.flatnonzero(vals[:, 10] != 0.0).tolist():
                # ego frame -> world through the ego pose at that time (scalar maths, one per
                # observation, as these are rare)
                t1 = np.array([int(ot[k])])
                ex, ey = _sample(ego.t_ns, ego.x_m, t1)[0], _sample(ego.t_ns, ego.y_m, t1)[0]
                eyaw = _sample(ego.t_ns, np.unwrap(ego.yaw_rad), t1)[0]
                x, y, _, yaw, vx, vy = cols[k].tolist()
                c, s_ = np.cos(eyaw), np.sin(eyaw)
                cols[k, 0], cols[k, 1] = ex + c * x - s_ * y, ey + s_ * x + c * y
                cols[k, 4], cols[k, 5] = c * vx - s_ * vy, s_ * vx + c * vy
                cols[k, 3] = yaw + eyaw
            cols[:, 3] = wrap_angle(cols[:, 3])
            if len(js) > 1 and not np.all(np.diff(js) > 0):
                # two observations at one time: the later one wins (as a sequential fill would)
                last = len(js) - 1 - np.unique(js[::-1], return_index=True)[1]
                js, cols = js[last], cols[last]
            for c_i, f in enumerate(("x", "y", "z", "yaw", "vx", "vy")):
                arrs[f][i, js] = cols[:, c_i]
            valid[i, js] = True
            # velocities not in the source: central differences over the valid observations
            miss = valid[i] & ~(np.isfinite(arrs["vx"][i]) & np.isfinite(arrs["vy"][i]))
            if miss.any():
                vi = np.flatnonzero(valid[i])
                ts = times[vi].astype(np.float64) * 1e-9
                for f in ("vx", "vy"):
                    pos = arrs["x" if f == "vx" else "y"][i, vi]
                    est = np.gradient(pos, ts - ts[0]) if len(vi) > 1 else np.zeros(len(vi))
                    cur = arrs[f][i, vi]
                    arrs[f][i, vi] = np.where(np.isfinite(cur), cur, est)
            for f in arrs:
                arrs[f][i, ~valid[i]] = 0.0
        return AgentTracks(
            times,
            ids,
            types,
            dims[:, 0],
            dims[:, 1],
            dims[:, 2],
            arrs["x"],
            arrs["y"],
            arrs["z"],
            arrs["yaw"],
            arrs["vx"],
            arrs["vy"],
            valid,
        )

    def _external_map(self) -> VectorMap | None:
        cand = self.map_path
        if cand is None:
            side = (
                self.path.with_suffix(".osm") if self.path.is_file() else self.path / f"{self.path.name}.osm"
            )
            if not side.exists() or any(el["element"] == "lane" for el in self.map_elements.values()):
                return None
            cand = side
        if cand.suffix != ".osm":
            raise SourceError(cand, "unsupported map file for MCAP/ROS logs (expected a Lanelet2 .osm)")
        from drivecore.ingest.lanelet2_map import load_lanelet2_map

        return load_lanelet2_map(cand)

    def _map(self) -> VectorMap:
        ext = self._external_map()
        if ext is not None:
            return ext
        lanes: list[Lane] = []
        cws, sls, areas, drivable = [], [], [], []
        for eid, el in self.map_elements.items():
            kind, lines, meta = el["element"], el["lines"], el["meta"]
            try:
                if kind == "lane":
                    roles = (meta.get("line_roles") or "centerline").split(",")
                    by_role = dict(zip(roles, lines, strict=False))
                    center = by_role.get("centerline", lines[0])
                    if len(center) < 2:
                        self.count("map_lane_too_short")
                        continue
                    sl_raw = meta.get("speed_limit_mps")
                    lanes.append(
                        Lane(
                            eid,
                            center[:, :2],
                            None if "left_boundary" not in by_role else by_role["left_boundary"][:, :2],
                            None if "right_boundary" not in by_role else by_role["right_boundary"][:, :2],
                            LaneKind(meta.get("kind") or "lane"),
                            float(sl_raw) if sl_raw else None,
                            meta.get("lane_group_id", ""),
                            int(meta.get("index_in_group") or 0),
                            [s for s in (meta.get("successors") or "").split(",") if s],
                            [s for s in (meta.get("predecessors") or "").split(",") if s],
                            meta.get("left_neighbor") or None,
                            meta.get("right_neighbor") or None,
                            meta.get("is_intersection") == "true",
                            meta.get("traffic_light_controlled") == "true",
                            [s for s in (meta.get("stop_line_ids") or "").split(",") if s],
                        )
                    )
                elif kind == "crosswalk":
                    cws.append(Crosswalk(eid, _open_loop(lines[0])))
                elif kind == "stop_line":
                    sls.append(
                        StopLine(
                            eid,
                            _open_loop(lines[0]),
                            StopLineKind(meta.get("kind") or "traffic_light"),
                            [s for s in (meta.get("lane_ids") or "").split(",") if s],
                        )
                    )
                elif kind == "area":
                    areas.append(
                        Area(eid, _open_loop(lines[0]), AreaKind(meta.get("kind") or "intersection"))
                    )
                elif kind == "drivable_area":
                    drivable.append(_open_loop(lines[0]))
            except (ValueError, KeyError) as e:
                self.count("map_element_invalid")
                self.warn(f"map element {eid!r} skipped: {e}")
        if lanes and not self.topology_known:
            infer_connectivity(lanes)
        return VectorMap(lanes, cws, sls, areas, drivable)

    def _lights(self) -> TrafficLightStates:
        if not self.light_obs:
            return TrafficLightStates.empty()
        rows: dict[tuple[int, str], int] = {}
        for t, key, st in self.light_obs:
            lane = key
            if key.lstrip("-").isdigit() and int(key) in self.lane_int_to_id:
                lane = self.lane_int_to_id[int(key)]
            rows[(t, lane)] = st
        keys = sorted(rows)
        return TrafficLightStates(
            np.array([k[0] for k in keys], np.int64),
            [k[1] for k in keys],
            np.array([rows[k] for k in keys], np.int8),
        )

    def _extrinsics(self, frame: str) -> np.ndarray | None:
        """ego_from_camera by walking fixed transforms from ``frame`` up to an ego frame."""
        t = np.eye(4)
        cur, hops = frame, 0
        while cur not in self.profile.ego_frames:
            if cur not in self.static_tf or hops > 16:
                return None
            parent, tr = self.static_tf[cur]
            t = tr @ t
            cur, hops = parent, hops + 1
        return t

    def _cameras(self) -> list[CameraInfo]:
        cams = []
        for name in sorted(set(self.cam_info) | set(self.images)):
            info = self.cam_info.get(name)
            frame = self.cam_frame.get(name, name.lower())
            ext = self._extrinsics(frame)
            if ext is None:
                # case-insensitive fallback (nuscenes2mcap lower-cases frame ids)
                for f in (name, name.lower()):
                    ext = self._extrinsics(f)
                    if ext is not None:
                        break
            if ext is None:
                ext = np.eye(4)
                self.warn(f"camera {name}: no transform from {frame!r} to the ego frame; identity used")
                self.dropped[f"camera_extrinsics_missing:{name}"] += 1
            w, h = self.cam_size.get(name, (0, 0))
            if info is None:
                self.warn(f"camera {name}: no camera info; intrinsics unknown (zeros)")
                self.dropped[f"camera_info_missing:{name}"] += 1
                cams.append(CameraInfo(name, max(w, 1), max(h, 1), np.zeros((3, 3)), ext))
            else:
                cams.append(
                    CameraInfo(
                        name,
                        info["width"] or max(w, 1),
                        info["height"] or max(h, 1),
                        info["K"],
                        ext,
                        info["D"],
                    )
                )
        return cams

    def finish(self) -> IngestReport:
        """Build the canonical log, write it (manifest last) and report what came through."""
        try:
            self.check_roles()
            ego = self._ego()
            agents = self._agents(ego)
            vmap = self._map()
            lights = self._lights()
            cameras = self._cameras()
            meta_kw: dict[str, Any] = {}
            route = Route()
            if self.meta_json:
                meta_kw = dict(self.meta_json.get("meta", {}))
                r = self.meta_json.get("route") or {}
                goal = r.get("goal_xy_yaw")
                route = Route(
                    list(r.get("lane_ids", [])),
                    list(r.get("roadblock_ids", [])),
                    None if goal is None else tuple(goal),
                )
            extra = dict(meta_kw.pop("extra", {}) or {})
            if "source_format" in meta_kw:
                extra["recorded_from"] = meta_kw.pop("source_format")
            known = set(LogMeta.__dataclass_fields__)
            meta_kw = {k: v for k, v in meta_kw.items() if k in known}
            meta_kw.update(log_id=self.log_id, source_format=self.source_name, source_path=str(self.path))
            if "ego_reference" in meta_kw:
                meta_kw["ego_reference"] = EgoReference(meta_kw["ego_reference"])
            meta = LogMeta(**meta_kw, extra=extra)
            logobj = Log(
                meta=meta,
                ego=ego,
                agents=agents,
                map=vmap,
                route=route,
                traffic_lights=lights,
                cameras=cameras,
            )
            self.writer.finish(logobj)
            self._writer = None
        except BaseException:
            self.abort()
            raise
        dur = logobj.duration_s

        def rate(n: int, t0: int, t1: int) -> float | None:
            return (n - 1) / ((t1 - t0) * 1e-9) if n > 1 and t1 > t0 else None

        streams: list[tuple[str, int, int, int]] = [("ego", len(ego), int(ego.t_ns[0]), int(ego.t_ns[-1]))]
        for cam, k in sorted(self.images.items()):
            streams.append((f"camera:{cam}", k, *self.image_span[cam]))
        if len(agents.t_ns):
            streams.append(("agents", len(agents.t_ns), int(agents.t_ns[0]), int(agents.t_ns[-1])))
        if len(lights):
            u = np.unique(lights.t_ns)
            streams.append(("traffic_lights", len(u), int(u[0]), int(u[-1])))
        rates: dict[str, float] = {}
        for key, n, t0, t1 in streams:
            r = rate(n, t0, t1)
            if r is not None:
                rates[key] = r
        optional_missing = [
            role
            for role in (
                "camera_image",
                "camera_info",
                "tracked_objects",
                "traffic_lights",
                "controls",
                "map",
            )
            if role not in self.roles_seen and self.profile.topics_for(role)
        ]
        return IngestReport(
            source=self.source_name,
            path=str(self.path),
            log_id=self.log_id,
            duration_s=dur,
            rates_hz=rates,
            cameras=[c.name for c in cameras],
            agents=len(agents),
            map_elements={
                "lanes": len(vmap.lanes),
                "crosswalks": len(vmap.crosswalks),
                "stop_lines": len(vmap.stop_lines),
                "areas": len(vmap.areas),
            },
            missing=optional_missing,
            dropped=dict(sorted(self.dropped.items())),
            warnings=list(self.warnings),
        )


def _sample(t_src: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``v(t_src)`` at ``t`` (exact at equal times, held at the ends)."""
    t_src = np.asarray(t_src, np.int64)
    if len(t_src) == 1:
        return np.full(len(t), float(v[0]))
    base = t_src[0]
    return np.interp(
        (np.asarray(t, np.int64) - base).astype(np.float64), (t_src - base).astype(np.float64), v
    )


def _open_loop(pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64)[:, :2]
    if len(p) > 2 and np.allclose(p[0], p[-1]):
        p = p[:-1]
    return p


def infer_connectivity(
    lanes: list[Lane], max_dist_m: float = CONNECT_DIST_M, max_heading_rad: float = CONNECT_HEADING_RAD
) -> None:
    """Fill successors/predecessors from endpoint proximity and heading (in place).

    Lane B succeeds lane A when B's first point lies within ``max_dist_m`` of A's last point and
    the heading at A's end differs from the heading at B's start by less than ``max_heading_rad``.
    """
    if not lanes:
        return
    ends = np.array([ln.centerline[-1] for ln in lanes])
    starts = np.array([ln.centerline[0] for ln in lanes])

    def heading(p: np.ndarray, q: np.ndarray) -> float:
        return float(np.arctan2(q[1] - p[1], q[0] - p[0]))

    h_end = [heading(ln.centerline[-2], ln.centerline[-1]) for ln in lanes]
    h_start = [heading(ln.centerline[0], ln.centerline[1]) for ln in lanes]
    for i, a in enumerate(lanes):
        d = np.hypot(*(starts - ends[i]).T)
        for j in np.argsort(d, kind="stable"):
            if d[j] > max_dist_m:
                break
            if j == i:
                continue
            if abs(float(wrap_angle(h_start[j] - h_end[i]))) < max_heading_rad:
                b = lanes[j]
                if b.id not in a.successors:
                    a.successors.append(b.id)
                if a.id not in b.predecessors:
                    b.predecessors.append(a.id)


# --------------------------------------------------------------------------------------------
# Message handlers by (normalised) type
# --------------------------------------------------------------------------------------------


def _t(msg: Any, log_t: int) -> int:
    t = header_stamp(msg)
    return t if t > 0 else int(log_t)


def _h_compressed_image(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    if role != "camera_image":
        return
    frame = header_frame(msg)
    asm.on_image(
        cam or frame or "camera",
        _t(msg, log_t),
        _bytes(fget(msg, "data")),
        str(fget(msg, "format", "")),
        frame,
    )


def wire_image_handler(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    """:func:`_h_compressed_image` for an image read off the wire by
    :mod:`drivecore.ingest.pb_image`: ``msg`` is (t_ns, frame_id, data view, format)."""
    if role != "camera_image":
        return
    t, frame, data, fmt = msg
    asm.on_image(cam or frame or "camera", t if t > 0 else int(log_t), data, fmt, frame)


_RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}


def raw_to_png(data: bytes, width: int, height: int, step: int, encoding: str) -> bytes | None:
    """Losslessly encode a raw 8-bit image (sensor_msgs/Image, foxglove.RawImage) as PNG, the
    store keeping encoded images only; None for encodings we do not convert (16-bit, Bayer)."""
    import cv2

    ch = _RAW_ENCODINGS.get(encoding.lower())
    if ch is None or width <= 0 or height <= 0:
        return None
    step = step or width * ch
    if len(data) < step * height:
        return None
    arr = np.frombuffer(data, np.uint8)[: step * height].reshape(height, step)[:, : width * ch]
    img: np.ndarray = arr.reshape(height, width, ch) if ch > 1 else arr.reshape(height, width)
    enc = encoding.lower()
    if enc == "rgb8":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif enc == "rgba8":
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    return buf.tobytes() if ok else None


def _h_raw_image(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    if role != "camera_image":
        return
    camera = cam or header_frame(msg) or "camera"
    enc = str(fget(msg, "encoding", ""))
    png = raw_to_png(
        _bytes(fget(msg, "data")),
        int(fget(msg, "width")),
        int(fget(msg, "height")),
        int(fget(msg, "step", 0)),
        enc,
    )
    if png is None:
        asm.count(f"image_unsupported_encoding:{enc}")
        return
    asm.on_image(camera, _t(msg, log_t), png, "png", header_frame(msg))


def _h_camera_info(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    camera = cam or header_frame(msg) or "camera"
    if camera in asm.cam_info:  # intrinsics are taken once per camera
        return
    asm.on_camera_info(
        camera,
        int(fget(msg, "width", 0)),
        int(fget(msg, "height", 0)),
        list(fget(msg, "k")),
        list(fget(msg, "d", [])),
        header_frame(msg),
    )


def _h_tf2(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    for tr in fget(msg, "transforms"):
        x = fget(tr, "transform")
        asm.on_tf(
            _t(tr, log_t),
            header_frame(tr),
            str(fget(tr, "child_frame_id")),
            _xyz(fget(x, "translation")),
            _quat_wxyz(fget(x, "rotation")),
            role == "tf_static",
        )


def _h_foxglove_tf(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    # _get, not hasattr: a protobuf FrameTransform has no such field, and a failed getattr
    # raises (and catches) an AttributeError inside, ~20x the cost of a hit
    tfs = _get(msg, "transforms")
    items = list(tfs) if tfs is not _MISSING else [msg]
    for m in items:
        # foxglove.FrameTransform (protobuf or CDR): fields read directly, no fget fallbacks
        tr, rot = m.translation, m.rotation
        asm.on_tf(
            _t(m, log_t),
            str(m.parent_frame_id),
            str(m.child_frame_id),
            (float(tr.x), float(tr.y), float(tr.z)),
            (float(rot.w), float(rot.x), float(rot.y), float(rot.z)),
            role == "tf_static",
        )


def _h_odometry(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    pose = fget(fget(msg, "pose"), "pose")
    twist = fget(fget(msg, "twist"), "twist")
    lin, ang = _xyz(fget(twist, "linear")), _xyz(fget(twist, "angular"))
    asm.on_odometry(
        _t(msg, log_t),
        _xyz(fget(pose, "position")),
        _yaw(_quat_wxyz(fget(pose, "orientation"))),
        (lin[0], lin[1]),
        ang[2],
    )


def _h_accel(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    lin = _xyz(fget(fget(fget(msg, "accel"), "accel"), "linear"))
    asm.on_acceleration(_t(msg, log_t), lin[0], lin[1])


def _h_autoware_objects(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    rows = []
    for o in fget(msg, "objects"):
        kin = fget(o, "kinematics")
        pose = fget(fget(kin, "pose_with_covariance"), "pose")
        yaw = _yaw(_quat_wxyz(fget(pose, "orientation")))
        lin = _xyz(fget(fget(fget(kin, "twist_with_covariance"), "twist"), "linear"))
        c, s = np.cos(yaw), np.sin(yaw)
        cls = sorted(fget(o, "classification", []), key=lambda k: -float(fget(k, "probability", 0.0)))
        label = int(fget(cls[0], "label")) if cls else 0
        dims = _xyz(fget(fget(o, "shape"), "dimensions"))
        x, y, z = _xyz(fget(pose, "position"))
        uuid = _bytes(fget(fget(o, "object_id"), "uuid"))
        rows.append(
            {
                "id": uuid.hex(),
                "type": _AUTOWARE_TYPES.get(label, AgentType.UNKNOWN),
                "x": x,
                "y": y,
                "z": z,
                "yaw": yaw,
                "length": dims[0],
                "width": dims[1],
                "height": dims[2],
                # Autoware twists are in the object's frame: rotate into the world
                "vx": c * lin[0] - s * lin[1],
                "vy": s * lin[0] + c * lin[1],
            }
        )
    asm.on_objects(_t(msg, log_t), header_frame(msg) or asm.profile.world_frames[0], rows)


@functools.lru_cache(maxsize=256)
def _parse_type(name: str) -> AgentType:
    return AgentType.parse(name)


def _meta_dict(kvs: Any) -> dict[str, str]:
    return {str(kv.key): str(kv.value) for kv in kvs}


def _h_scene_update(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    if role == "map":
        for e in msg.entities:
            meta = _meta_dict(e.metadata)
            lines = [_points(ln.points) for ln in e.lines]
            if "element" in meta:
                if meta["element"] == "lane" and ("successors" in meta or "predecessors" in meta):
                    asm.topology_known = True
                asm.on_map_element(str(e.id), meta["element"], lines, meta)
            else:
                for k, ln in enumerate(lines):
                    eid = str(e.id) if len(lines) == 1 else f"{e.id}:{k}"
                    asm.on_map_element(eid, "lane", [ln], {})
        return
    if role != "tracked_objects":
        return
    rows = []
    frame = asm.profile.world_frames[0]
    nan = math.nan
    # [:] gives a list in one call: iterating a protobuf repeated field goes item by item and
    # ends on a raised IndexError (twice per entity here, with its metadata loop)
    for e in msg.entities[:]:
        cubes = e.cubes
        if not cubes:
            asm.count("scene_entity_without_cube")
            continue
        cube = cubes[0]
        frame = e.frame_id or frame
        # the three metadata keys read here, the last of a repeated key winning (as in a dict)
        md = e.metadata
        category = vx = vy = None
        for kv in md[:]:
            key = kv.key
            if key == "category":
                category = str(kv.value)
            elif key == "vx_mps":
                vx = str(kv.value)
            elif key == "vy_mps":
                vy = str(kv.value)
        category = category or (md[0].value if md else "")
        pose, size = cube.pose, cube.size
        p, q = pose.position, pose.orientation
        # the object as on_object_tuples takes it (no per-object dict: this runs per box)
        rows.append(
            (
                str(e.id),
                float(int(_parse_type(category) if category else AgentType.UNKNOWN)),
                float(p.x),
                float(p.y),
                float(p.z),
                _yaw4(float(q.w), float(q.x), float(q.y), float(q.z)),
                float(size.x),
                float(size.y),
                float(size.z),
                float(vx) if vx is not None else nan,
                float(vy) if vy is not None else nan,
            )
        )
    asm.on_object_tuples(_t(msg, log_t), frame, rows)


def _h_marker_array(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    markers = list(fget(msg, "markers"))
    if role == "map":
        for mk in markers:
            if int(fget(mk, "type")) not in (4, 5):  # LINE_STRIP, LINE_LIST
                continue
            ns, mid, text = str(fget(mk, "ns", "")), int(fget(mk, "id", 0)), str(fget(mk, "text", ""))
            eid = text or f"{ns}/{mid}"
            pts = _points(fget(mk, "points"))
            element = {"crosswalks": "crosswalk", "stop_lines": "stop_line"}.get(ns, "lane")
            if element == "lane":
                asm.lane_int_to_id[mid] = eid
            asm.on_map_element(eid, element, [pts], {})
        return
    if role != "tracked_objects":
        return
    rows = []
    frame = asm.profile.world_frames[0]
    t = 0
    for mk in markers:
        if int(fget(mk, "type")) != 1 or int(fget(mk, "action", 0)) not in (0, 1):  # CUBE, ADD/MODIFY
            continue
        frame = header_frame(mk) or frame
        t = t or header_stamp(mk)
        pose, scale = fget(mk, "pose"), _xyz(fget(mk, "scale"))
        ns, mid, text = str(fget(mk, "ns", "")), int(fget(mk, "id", 0)), str(fget(mk, "text", ""))
        x, y, z = _xyz(fget(pose, "position"))
        rows.append(
            {
                "id": f"{ns}/{mid}" if ns else str(mid),
                "type": _parse_type(text or ns),
                "x": x,
                "y": y,
                "z": z,
                "yaw": _yaw(_quat_wxyz(fget(pose, "orientation"))),
                "length": scale[0],
                "width": scale[1],
                "height": scale[2],
                "vx": None,
                "vy": None,
            }
        )
    asm.on_objects(t if t > 0 else int(log_t), frame, rows)


def _h_autoware_lights(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    rows = []
    for g in fget(msg, "traffic_light_groups"):
        els = list(fget(g, "elements"))
        circle = [e for e in els if int(fget(e, "shape", 1)) == 1] or els
        color = int(fget(circle[0], "color")) if circle else 0
        rows.append(
            (
                str(int(fget(g, "traffic_light_group_id"))),
                int(_AUTOWARE_COLOR.get(color, TrafficLightState.UNKNOWN)),
            )
        )
    asm.on_lights(_t(msg, log_t), rows)


def _h_steering(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    asm.on_control(_t(msg, log_t), "steering_rad", float(fget(msg, "steering_tire_angle")))


def _h_turn(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    t = _t(msg, log_t)
    rep = int(fget(msg, "report"))
    # hazard lights override the indicator: keep the larger code at equal times
    asm.on_control(t, "turn_indicator", _TURN.get(rep, int(TurnIndicator.NONE)))


def _h_hazard(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    if int(fget(msg, "report")) == 2:
        asm.on_control(_t(msg, log_t), "turn_indicator", int(TurnIndicator.HAZARD))


def _h_gear(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    asm.on_control(_t(msg, log_t), "gear", int(fget(msg, "report")))


def _h_actuation(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    st = fget(msg, "status")
    t = _t(msg, log_t)
    asm.on_control(t, "throttle", float(fget(st, "accel_status")))
    asm.on_control(t, "brake", float(fget(st, "brake_status")))


def _h_velocity_report(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    asm.on_velocity_report(
        _t(msg, log_t),
        float(fget(msg, "longitudinal_velocity")),
        float(fget(msg, "lateral_velocity")),
        float(fget(msg, "heading_rate")),
    )


def _h_string(asm: LogAssembler, role: str, cam: str | None, msg: Any, log_t: int) -> None:
    if role == "log_meta":
        asm.on_meta_json(str(fget(msg, "data")))


def _h_json(asm: LogAssembler, role: str, cam: str | None, obj: Any, log_t: int) -> None:
    if not isinstance(obj, dict):
        asm.count("json_not_object")
        return
    t = int(obj.get("timestamp_ns") or log_t)
    if role == "ego_odometry":
        if "x_m" in obj:
            g = obj.get
            asm.on_odometry(
                t,
                (float(g("x_m", np.nan)), float(g("y_m", np.nan)), float(g("z_m", 0.0))),
                float(g("yaw_rad", np.nan)),
                (float(g("vx_mps", np.nan)), float(g("vy_mps", np.nan))),
                float(g("yaw_rate_radps", np.nan)),
                (float(g("ax_mps2", np.nan)), float(g("ay_mps2", np.nan))),
            )
        elif "vel" in obj:  # nuScenes CAN-bus "pose" message as nuscenes2mcap writes it
            vel, acc, rr = (
                obj.get("vel") or [np.nan] * 3,
                obj.get("accel") or [np.nan] * 3,
                obj.get("rotation_rate") or [np.nan] * 3,
            )
            asm.on_odometry(
                t, None, None, (float(vel[0]), float(vel[1])), float(rr[2]), (float(acc[0]), float(acc[1]))
            )
    elif role == "controls":
        for k in ("steering_rad", "throttle", "brake", "turn_indicator", "gear"):
            if k in obj and obj[k] is not None:
                asm.on_control(t, k, float(obj[k]))
    elif role == "traffic_lights":
        rows = [
            (str(r["lane_id"]), int(TrafficLightState.parse(str(r.get("state", "")))))
            for r in obj.get("lights", [])
        ]
        asm.on_lights(t, rows)


Handler = Callable[[LogAssembler, str, "str | None", Any, int], None]

HANDLERS: dict[str, Handler] = {
    "sensor_msgs/CompressedImage": _h_compressed_image,
    "foxglove.CompressedImage": _h_compressed_image,
    "sensor_msgs/Image": _h_raw_image,
    "foxglove.RawImage": _h_raw_image,
    "sensor_msgs/CameraInfo": _h_camera_info,
    "foxglove.CameraCalibration": _h_camera_info,
    "tf2_msgs/TFMessage": _h_tf2,
    "foxglove.FrameTransform": _h_foxglove_tf,
    "foxglove.FrameTransforms": _h_foxglove_tf,
    "nav_msgs/Odometry": _h_odometry,
    "geometry_msgs/AccelWithCovarianceStamped": _h_accel,
    "autoware_perception_msgs/TrackedObjects": _h_autoware_objects,
    "autoware_auto_perception_msgs/TrackedObjects": _h_autoware_objects,
    "autoware_perception_msgs/TrafficLightGroupArray": _h_autoware_lights,
    "autoware_vehicle_msgs/SteeringReport": _h_steering,
    "autoware_vehicle_msgs/TurnIndicatorsReport": _h_turn,
    "autoware_vehicle_msgs/HazardLightsReport": _h_hazard,
    "autoware_vehicle_msgs/GearReport": _h_gear,
    "autoware_vehicle_msgs/VelocityReport": _h_velocity_report,
    "tier4_vehicle_msgs/ActuationStatusStamped": _h_actuation,
    "foxglove.SceneUpdate": _h_scene_update,
    "visualization_msgs/MarkerArray": _h_marker_array,
    "std_msgs/String": _h_string,
}


def handler_for(msgtype: str, json_encoded: bool = False) -> Handler | None:
    """The handler of a message type (normalised name); JSON channels share one handler."""
    if json_encoded:
        return _h_json
    return HANDLERS.get(normalize_type(msgtype))


def needs_decode(asm: LogAssembler, handler: Handler, camera: str | None) -> bool:
    """False when a message on this route would be ignored unread, so decoding it can be skipped:
    camera info of a camera whose intrinsics are already taken (recorders repeat it with every
    image; the first one is kept)."""
    return not (handler is _h_camera_info and camera is not None and camera in asm.cam_info)


def dispatch(
    asm: LogAssembler, handler: Handler, role: str, camera: str | None, msg: Any, log_t: int, topic: str
) -> None:
    """Run one handler; a malformed message is counted and skipped, never fatal."""
    try:
        handler(asm, role, camera, msg, int(log_t))
        asm.roles_seen.add(role)
    except (AttributeError, TypeError, ValueError, KeyError, IndexError) as e:
        malformed(asm, topic, log_t, e)


def malformed(asm: LogAssembler, topic: str, log_t: int, e: Exception) -> None:
    """Count a message whose handler failed (as :func:`dispatch` does); warn on the first."""
    asm.count_and_warn_first(
        f"malformed:{topic}",
        f"{topic}: message at t_ns={log_t} could not be read ({type(e).__name__}: {e}); skipped",
    )


__all__ = [
    "HANDLERS",
    "LogAssembler",
    "dispatch",
    "fget",
    "wire_image_handler",
    "handler_for",
    "image_decodes",
    "image_format",
    "image_size",
    "infer_connectivity",
    "malformed",
    "needs_decode",
    "sanitize_log_id",
    "stamp_ns",
]
