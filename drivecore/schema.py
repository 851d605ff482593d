"""The canonical, typed picture of a driving log.

Every source (nuPlan, MCAP, ROS bags, ScenarioNet, the synthetic town) is converted once into a
:class:`Log`; everything downstream reads logs from the scene store (:mod:`drivecore.store`).

Conventions (see DESIGN.md):

* time is ``t_ns`` (int64 nanoseconds) everywhere;
* poses are x, y (metres) in a local metric *world* frame, yaw counter-clockwise from +x, wrapped
  to (-pi, pi];
* the ego track's ``vx``/``vy``/``ax``/``ay`` are **ego-local** (x forward, y left), as nuPlan's
  ``ego_pose`` stores them; agent velocities are in the **world** frame;
* tracks are struct-of-arrays with validity masks, never one object per time step;
* camera frames follow the OpenCV optical convention (x right, y down, z forward) and
  ``ego_from_camera`` maps camera coordinates into the ego frame (x forward, y left, z up).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SCHEMA_VERSION = "1.0.0"


class AgentType(enum.IntEnum):
    """Object category; values are stored in the scene store, so never renumber."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    MOTORCYCLE = 3
    TRUCK_BUS = 4
    STATIC_OBJECT = 5
    UNKNOWN = 6

    @classmethod
    def parse(cls, name: str) -> AgentType:
        """Map a free-form category name (nuPlan, nuScenes, Autoware, ScenarioNet) to a type."""
        key = name.strip().lower()
        for words, kind in _AGENT_WORDS:
            if any(w in key for w in words):
                return kind
        return cls.UNKNOWN


_AGENT_WORDS: tuple[tuple[tuple[str, ...], AgentType], ...] = (
    (("pedestrian", "person", "human", "walker"), AgentType.PEDESTRIAN),
    (("bicycle", "cyclist", "bike"), AgentType.BICYCLE),
    (("motorcycle", "motorbike", "scooter"), AgentType.MOTORCYCLE),
    (("truck", "bus", "trailer", "large_vehicle", "lorry", "construction_vehicle"), AgentType.TRUCK_BUS),
    (
        ("cone", "barrier", "czone", "generic_object", "static", "debris", "obstacle", "hazard", "cargo"),
        AgentType.STATIC_OBJECT,
    ),
    (("vehicle", "car", "van", "suv", "regular", "emergency", "police", "ambulance"), AgentType.VEHICLE),
)


class TrafficLightState(enum.IntEnum):
    """Light state. Our order is AsyncDriver's one-hot order [RED, YELLOW, GREEN, UNKNOWN]
    (nuPlan's enum is GREEN=0, YELLOW=1, RED=2, UNKNOWN=3: convert at ingest)."""

    RED = 0
    YELLOW = 1
    GREEN = 2
    UNKNOWN = 3

    @classmethod
    def parse(cls, name: str) -> TrafficLightState:
        key = name.strip().lower()
        if key in ("red", "r", "stop"):
            return cls.RED
        if key in ("yellow", "amber", "y", "caution"):
            return cls.YELLOW
        if key in ("green", "g", "go"):
            return cls.GREEN
        return cls.UNKNOWN


class TurnIndicator(enum.IntEnum):
    NONE = 0
    LEFT = 1
    RIGHT = 2
    HAZARD = 3


class EgoReference(enum.StrEnum):
    """Which point of the ego vehicle the ego pose describes."""

    REAR_AXLE = "rear_axle"
    CENTER = "center"


class LaneKind(enum.StrEnum):
    LANE = "lane"
    CONNECTOR = "connector"


class StopLineKind(enum.StrEnum):
    PED_CROSSING = "ped_crossing"
    STOP_SIGN = "stop_sign"
    TRAFFIC_LIGHT = "traffic_light"
    TURN_STOP = "turn_stop"
    YIELD = "yield"


class AreaKind(enum.StrEnum):
    INTERSECTION = "intersection"
    PICKUP_DROPOFF = "pickup_dropoff"
    CARPARK = "carpark"
    WALKWAY = "walkway"


# --------------------------------------------------------------------------------------------
# Log metadata
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogMeta:
    """Who, where and what vehicle. ``source_format`` is the ingest source's registered name."""

    log_id: str
    source_format: str
    location: str = ""
    map_name: str = ""
    ego_reference: EgoReference = EgoReference.REAR_AXLE
    right_hand_traffic: bool = True
    ego_length_m: float = 4.049
    ego_width_m: float = 1.157 * 2
    ego_height_m: float = 1.777
    ego_wheelbase_m: float = 3.089
    # distance from the rear axle to the box centre, positive forward
    ego_rear_axle_to_center_m: float = 1.461
    source_path: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.log_id:
            raise ValueError("LogMeta.log_id must be non-empty")
        if "/" in self.log_id or "\\" in self.log_id:
            raise ValueError(f"LogMeta.log_id must not contain path separators: {self.log_id!r}")
        for name in ("ego_length_m", "ego_width_m", "ego_height_m", "ego_wheelbase_m"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"LogMeta.{name} must be > 0")


# --------------------------------------------------------------------------------------------
# Tracks
# --------------------------------------------------------------------------------------------

EGO_FIELDS = ("x_m", "y_m", "z_m", "yaw_rad", "vx_mps", "vy_mps", "ax_mps2", "ay_mps2", "yaw_rate_radps")
CONTROL_FIELDS = ("steering_rad", "throttle", "brake", "turn_indicator", "gear")


def _as(a: Any, dtype: Any, n: int | None, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(a, dtype=dtype))
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows, got {arr.shape[0]}")
    return arr


@dataclass(eq=False)
class EgoTrack:
    """Ego states at the log's native rate.

    Velocities and accelerations are ego-local (x forward, y left). Control signals are ``None``
    when the source does not record them; ``throttle``/``brake`` are in [0, 1];
    ``steering_rad`` is the front-wheel (tyre) angle, left positive.
    """

    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    yaw_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    ax_mps2: np.ndarray
    ay_mps2: np.ndarray
    yaw_rate_radps: np.ndarray
    steering_rad: np.ndarray | None = None
    throttle: np.ndarray | None = None
    brake: np.ndarray | None = None
    turn_indicator: np.ndarray | None = None
    gear: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t_ns = _as(self.t_ns, np.int64, None, "ego.t_ns")
        n = len(self.t_ns)
        if n and np.any(np.diff(self.t_ns) <= 0):
            raise ValueError("ego.t_ns must be strictly increasing")
        for f in EGO_FIELDS:
            setattr(self, f, _as(getattr(self, f), np.float64, n, f"ego.{f}"))
        for f in ("steering_rad", "throttle", "brake"):
            v = getattr(self, f)
            if v is not None:
                setattr(self, f, _as(v, np.float64, n, f"ego.{f}"))
        for f in ("turn_indicator", "gear"):
            v = getattr(self, f)
            if v is not None:
                setattr(self, f, _as(v, np.int8, n, f"ego.{f}"))

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def has_controls(self) -> bool:
        return self.steering_rad is not None

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x_m, self.y_m], axis=-1)

    def speed_mps(self) -> np.ndarray:
        return np.hypot(self.vx_mps, self.vy_mps)

    def slice(self, start: int, stop: int) -> EgoTrack:
        kw = {f: getattr(self, f)[start:stop] for f in ("t_ns", *EGO_FIELDS)}
        for f in CONTROL_FIELDS:
            v = getattr(self, f)
            kw[f] = None if v is None else v[start:stop]
        return EgoTrack(**kw)

    def equals(self, other: EgoTrack) -> bool:
        for f in ("t_ns", *EGO_FIELDS, *CONTROL_FIELDS):
            a, b = getattr(self, f), getattr(other, f)
            if (a is None) != (b is None):
                return False
            if a is not None and not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
                return False
        return True


AGENT_STATE_FIELDS = ("x_m", "y_m", "z_m", "yaw_rad", "vx_mps", "vy_mps")


@dataclass(eq=False)
class AgentTracks:
    """All agents over one shared timeline ``t_ns`` (T,), struct-of-arrays (A, T).

    Poses and velocities are in the world frame. ``valid[a, t]`` says whether agent ``a`` was
    observed at ``t_ns[t]``; invalid entries hold zeros. Box sizes are per agent (A,).
    """

    t_ns: np.ndarray
    ids: list[str]
    types: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    height_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    yaw_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = _as(self.t_ns, np.int64, None, "agents.t_ns")
        t = len(self.t_ns)
        if t and np.any(np.diff(self.t_ns) <= 0):
            raise ValueError("agents.t_ns must be strictly increasing")
        self.ids = [str(i) for i in self.ids]
        a = len(self.ids)
        if len(set(self.ids)) != a:
            raise ValueError("agent ids must be unique")
        self.types = _as(self.types, np.int8, a, "agents.types")
        for f in ("length_m", "width_m", "height_m"):
            setattr(self, f, _as(getattr(self, f), np.float64, a, f"agents.{f}"))
        for f in AGENT_STATE_FIELDS:
            arr = _as(getattr(self, f), np.float64, a, f"agents.{f}").reshape(a, t)
            setattr(self, f, arr)
        self.valid = _as(self.valid, np.bool_, a, "agents.valid").reshape(a, t)

    @classmethod
    def empty(cls, t_ns: np.ndarray | None = None) -> AgentTracks:
        t = np.zeros(0, np.int64) if t_ns is None else np.asarray(t_ns, np.int64)
        z = np.zeros((0, len(t)))
        return cls(
            t,
            [],
            np.zeros(0, np.int8),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            z,
            z,
            z,
            z,
            z,
            z,
            np.zeros((0, len(t)), bool),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def equals(self, other: AgentTracks) -> bool:
        if self.ids != other.ids:
            return False
        for f in ("t_ns", "types", "length_m", "width_m", "height_m", *AGENT_STATE_FIELDS, "valid"):
            if not np.array_equal(getattr(self, f), getattr(other, f)):
                return False
        return True


# --------------------------------------------------------------------------------------------
# Vector map
# --------------------------------------------------------------------------------------------


def _poly(a: Any, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name}: expected an (N, 2) or (N, 3) polyline, got shape {arr.shape}")
    return arr[:, :2].copy() if arr.shape[1] == 3 else arr


@dataclass(eq=False)
class Lane:
    """A lane or a lane connector (``kind``). Polylines are (N, 2) world metres, in driving order.

    ``lane_group_id`` is nuPlan's roadblock / lane group; ``index_in_group`` counts from the
    left-most lane (0) to the right, as nuPlan's ``lane_index``. ``left_neighbor`` /
    ``right_neighbor`` are same-direction adjacent lanes. ``traffic_light_controlled`` marks
    connectors (or lanes) whose right of way is set by a light.
    """

    id: str
    centerline: np.ndarray
    left_boundary: np.ndarray | None = None
    right_boundary: np.ndarray | None = None
    kind: LaneKind = LaneKind.LANE
    speed_limit_mps: float | None = None
    lane_group_id: str = ""
    index_in_group: int = 0
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    left_neighbor: str | None = None
    right_neighbor: str | None = None
    is_intersection: bool = False
    traffic_light_controlled: bool = False
    stop_line_ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.id = str(self.id)
        self.centerline = _poly(self.centerline, f"lane {self.id} centerline")
        if len(self.centerline) < 2:
            raise ValueError(f"lane {self.id}: centerline needs at least 2 points")
        if self.left_boundary is not None:
            self.left_boundary = _poly(self.left_boundary, f"lane {self.id} left_boundary")
        if self.right_boundary is not None:
            self.right_boundary = _poly(self.right_boundary, f"lane {self.id} right_boundary")
        self.kind = LaneKind(self.kind)


@dataclass(eq=False)
class Crosswalk:
    id: str
    polygon: np.ndarray

    def __post_init__(self) -> None:
        self.id = str(self.id)
        self.polygon = _poly(self.polygon, f"crosswalk {self.id}")


@dataclass(eq=False)
class StopLine:
    """A stop line or stop polygon (nuPlan ``stop_polygons``); ``lane_ids`` are the lanes it gates."""

    id: str
    polygon: np.ndarray
    kind: StopLineKind = StopLineKind.TRAFFIC_LIGHT
    lane_ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.id = str(self.id)
        self.polygon = _poly(self.polygon, f"stop line {self.id}")
        self.kind = StopLineKind(self.kind)


@dataclass(eq=False)
class Area:
    """A polygonal area: intersection, pickup/drop-off zone, car park or walkway."""

    id: str
    polygon: np.ndarray
    kind: AreaKind

    def __post_init__(self) -> None:
        self.id = str(self.id)
        self.polygon = _poly(self.polygon, f"area {self.id}")
        self.kind = AreaKind(self.kind)


@dataclass(eq=False)
class VectorMap:
    """The log's map, in the same world frame as the tracks."""

    lanes: list[Lane] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    stop_lines: list[StopLine] = field(default_factory=list)
    areas: list[Area] = field(default_factory=list)
    drivable_area: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        ids = [lane.id for lane in self.lanes]
        if len(set(ids)) != len(ids):
            raise ValueError("lane ids must be unique within a map")
        self.drivable_area = [_poly(p, "drivable_area polygon") for p in self.drivable_area]
        self._by_id: dict[str, Lane] = {lane.id: lane for lane in self.lanes}

    def lane(self, lane_id: str) -> Lane:
        try:
            return self._by_id[lane_id]
        except KeyError:
            raise KeyError(f"no lane {lane_id!r} in map") from None

    def has_lane(self, lane_id: str) -> bool:
        return lane_id in self._by_id

    @property
    def is_empty(self) -> bool:
        return not self.lanes


@dataclass(eq=False)
class Route:
    """The mission: ordered lane ids and/or roadblock (lane group) ids, plus an optional goal."""

    lane_ids: list[str] = field(default_factory=list)
    roadblock_ids: list[str] = field(default_factory=list)
    goal_xy_yaw: tuple[float, float, float] | None = None


@dataclass(eq=False)
class TrafficLightStates:
    """Long-format light observations: at ``t_ns[k]`` the light of ``lane_ids[k]`` showed ``states[k]``.

    Rows are sorted by (t_ns, lane id). A lane with no observation at a time is UNKNOWN.
    """

    t_ns: np.ndarray
    lane_ids: list[str]
    states: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = _as(self.t_ns, np.int64, None, "traffic_lights.t_ns")
        n = len(self.t_ns)
        self.lane_ids = [str(x) for x in self.lane_ids]
        if len(self.lane_ids) != n:
            raise ValueError("traffic_lights: lane_ids and t_ns differ in length")
        self.states = _as(self.states, np.int8, n, "traffic_lights.states")
        order: Any = np.lexsort((np.asarray(self.lane_ids, dtype=object).astype(str), self.t_ns)) if n else []
        if n and not np.array_equal(order, np.arange(n)):
            self.t_ns = self.t_ns[order]
            self.lane_ids = [self.lane_ids[i] for i in order]
            self.states = self.states[order]
        self._times = np.unique(self.t_ns)

    @classmethod
    def empty(cls) -> TrafficLightStates:
        return cls(np.zeros(0, np.int64), [], np.zeros(0, np.int8))

    def __len__(self) -> int:
        return len(self.t_ns)

    def at(self, t_ns: int, max_age_ns: int = 1_000_000_000) -> dict[str, TrafficLightState]:
        """States of all lanes at the latest observation time <= ``t_ns`` (within ``max_age_ns``)."""
        if not len(self._times):
            return {}
        i = int(np.searchsorted(self._times, t_ns, side="right")) - 1
        if i < 0 or t_ns - int(self._times[i]) > max_age_ns:
            return {}
        t_obs = self._times[i]
        lo = int(np.searchsorted(self.t_ns, t_obs, side="left"))
        hi = int(np.searchsorted(self.t_ns, t_obs, side="right"))
        return {self.lane_ids[k]: TrafficLightState(int(self.states[k])) for k in range(lo, hi)}

    def equals(self, other: TrafficLightStates) -> bool:
        return (
            np.array_equal(self.t_ns, other.t_ns)
            and self.lane_ids == other.lane_ids
            and np.array_equal(self.states, other.states)
        )


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------

NUPLAN_CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
NUSCENES_CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


@dataclass(eq=False)
class CameraInfo:
    """Pinhole camera: ``intrinsics`` 3x3 K, ``distortion`` coefficients (OpenCV order),
    ``ego_from_camera`` 4x4 with the camera in the OpenCV optical frame."""

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    ego_from_camera: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        self.intrinsics = np.asarray(self.intrinsics, np.float64).reshape(3, 3)
        self.ego_from_camera = np.asarray(self.ego_from_camera, np.float64).reshape(4, 4)
        self.distortion = np.asarray(self.distortion, np.float64).reshape(-1)
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name}: width and height must be positive")

    def equals(self, other: CameraInfo) -> bool:
        return (
            self.name == other.name
            and self.width == other.width
            and self.height == other.height
            and np.array_equal(self.intrinsics, other.intrinsics)
            and np.array_equal(self.ego_from_camera, other.ego_from_camera)
            and np.array_equal(self.distortion, other.distortion)
        )


@dataclass(frozen=True)
class ImageRecord:
    """One encoded camera image. ``data`` holds the bytes when building a log; logs read from the
    store hold ``data=None`` and fetch bytes on request (:meth:`drivecore.store.LogReader.image_bytes`)."""

    camera: str
    t_ns: int
    format: str = "jpeg"
    width: int = 0
    height: int = 0
    data: bytes | None = None
    digest: str = ""  # content id (drivecore.hashing.image_id) of the encoded bytes


@dataclass(frozen=True)
class ScenarioTag:
    """A scenario type (nuPlan names where they apply) that holds at ``t_ns``."""

    t_ns: int
    type: str
    agent_id: str | None = None


# --------------------------------------------------------------------------------------------
# The log
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Log:
    """One driving log, canonical. ``images`` is sorted by (t_ns, camera)."""

    meta: LogMeta
    ego: EgoTrack
    agents: AgentTracks = field(default_factory=AgentTracks.empty)
    map: VectorMap = field(default_factory=VectorMap)
    route: Route = field(default_factory=Route)
    traffic_lights: TrafficLightStates = field(default_factory=TrafficLightStates.empty)
    cameras: list[CameraInfo] = field(default_factory=list)
    images: list[ImageRecord] = field(default_factory=list)
    tags: list[ScenarioTag] = field(default_factory=list)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"log {self.meta.log_id}: duplicate camera names {names}")
        known = set(names)
        for im in self.images:
            if im.camera not in known:
                raise ValueError(f"log {self.meta.log_id}: image of unknown camera {im.camera!r}")
        self.images = sorted(self.images, key=lambda r: (r.t_ns, r.camera))
        self.tags = sorted(self.tags, key=lambda g: (g.t_ns, g.type, g.agent_id or ""))

    @property
    def log_id(self) -> str:
        return self.meta.log_id

    @property
    def duration_s(self) -> float:
        if len(self.ego) < 2:
            return 0.0
        return float(self.ego.t_ns[-1] - self.ego.t_ns[0]) * 1e-9

    def camera(self, name: str) -> CameraInfo:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"log {self.log_id}: no camera {name!r} (have {[c.name for c in self.cameras]})")


def rig_order(names: list[str] | tuple[str, ...] | set[str]) -> list[str]:
    """Camera names in the fixed order datasets list images in: nuPlan's rig, then nuScenes',
    then any other name alphabetically."""
    rank = {c: i for i, c in enumerate((*NUPLAN_CAMERAS, *NUSCENES_CAMERAS))}
    return sorted(set(names), key=lambda c: (rank.get(c, len(rank)), c))
