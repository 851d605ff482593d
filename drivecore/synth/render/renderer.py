"""Multi-view camera rendering of a canonical :class:`drivecore.schema.Log`.

``Renderer(cameras, cfg)`` draws, for one ego time step, every camera's JPEG plus the
per-camera visibility of every object (tracked agents, render-only extras, traffic-light heads):

* ``"visible"``: at least ``min_visible_px`` pixels (or half of its silhouette, for tiny objects)
  survive the depth test;
* ``"occluded"``: it projects into the image but is hidden (or nearly) behind nearer things;
* ``"out_of_view"``: it projects to no pixel (outside the frustum, or beyond ``max_distance_m``).

Poses are world-frame (x, y, yaw) as in the log; objects stand on the ground (z = 0 at their
footprint). Traffic lights show their true state: ``log.traffic_lights`` at the frame time unless
the caller passes ``light_states`` (the simulator does when the recorded lights are hidden).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from drivecore.samples import LogLike  # a Log or a store LogReader
from drivecore.schema import (
    AgentTracks,
    CameraInfo,
    EgoTrack,
    TrafficLightState,
    TrafficLightStates,
)
from drivecore.synth.render.models import LAMP_LIT, MODELS, Shape, build_shape, model_parts
from drivecore.synth.render.raster import (
    FIRST_OBJECT_ID,
    CameraModel,
    FrameBuffers,
    Pending,
    count_visible,
    cull,
    draw_shape,
    flush_batch,
    ground_pass,
    make_camera_model,
)
from drivecore.synth.render.rigs import nuplan_rig
from drivecore.synth.render.scene import TERRAIN, StaticScene, build_static_scene

PREPARED_LOGS = 2
VISIBLE = "visible"
OCCLUDED = "occluded"
OUT_OF_VIEW = "out_of_view"


@dataclass(frozen=True)
class RenderConfig:
    """Rendering options. Distances in metres, angles in degrees (config boundary)."""

    jpeg_quality: int = 85
    near_m: float = 0.3
    max_distance_m: float = 150.0  # objects farther from the ego are not drawn
    fog_start_m: float = 60.0
    fog_end_m: float = 260.0
    ground_res_m: float = 0.1
    ground_margin_m: float = 130.0
    max_ground_texels: int = 24_000_000
    min_visible_px: int = 6
    camera_rate_hz: float = 10.0
    agent_time_tolerance_ns: int = 50_000_000
    ambient: float = 0.5
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 50.0
    sky_top_rgb: tuple[float, float, float] = (96.0, 140.0, 205.0)
    haze_rgb: tuple[float, float, float] = (190.0, 200.0, 212.0)
    debug: bool = False  # keep depth / id / colour buffers in each FrameRender
    batch_small_objects: bool = True  # trace far (small on screen) objects together: same image, faster

    def __post_init__(self) -> None:
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in [1, 100]")
        if not self.near_m > 0:
            raise ValueError("near_m must be > 0")
        if not self.max_distance_m > self.near_m:
            raise ValueError("max_distance_m must exceed near_m")
        if not self.fog_end_m > self.fog_start_m >= 0:
            raise ValueError("need 0 <= fog_start_m < fog_end_m")
        if not self.ground_res_m > 0 or self.ground_margin_m < 0 or self.max_ground_texels < 1:
            raise ValueError("ground_res_m must be > 0, ground_margin_m >= 0, max_ground_texels >= 1")
        if self.min_visible_px < 1:
            raise ValueError("min_visible_px must be >= 1")
        if not self.camera_rate_hz > 0:
            raise ValueError("camera_rate_hz must be > 0")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError("ambient must be in [0, 1]")


@dataclass(frozen=True)
class RenderObject:
    """A render-only object (e.g. an obstacle hidden from the recorded tracks), world frame.

    ``model``: one of :data:`drivecore.synth.render.models.MODELS` ("auto" derives it from
    ``agent_type``, an :class:`drivecore.schema.AgentType` value). ``z_m`` lifts its base.
    """

    object_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float
    model: str = "auto"
    agent_type: int = 5
    z_m: float = 0.0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"RenderObject {self.object_id}: unknown model {self.model!r} (known: {MODELS})")
        if min(self.length_m, self.width_m, self.height_m) <= 0:
            raise ValueError(f"RenderObject {self.object_id}: dimensions must be > 0")


@dataclass(eq=False)
class FrameRender:
    """All cameras at one time step.

    ``images[camera]``: JPEG bytes. ``visibility[camera][object_id]``: visible / occluded /
    out_of_view. ``pixels[camera][object_id]``: (visible pixels, unoccluded silhouette pixels).
    Debug mode adds ``depth`` (camera z in metres, inf = sky), ``ids`` (index into
    ``id_names``: 0 sky, 1 ground, then objects) and ``bgr`` buffers per camera.
    """

    t_ns: int
    t_index: int
    images: dict[str, bytes]
    visibility: dict[str, dict[str, str]]
    pixels: dict[str, dict[str, tuple[int, int]]]
    id_names: list[str]
    depth: dict[str, np.ndarray] | None = None
    ids: dict[str, np.ndarray] | None = None
    bgr: dict[str, np.ndarray] | None = None

    def cameras_seeing(self, object_id: str) -> list[str]:
        return [c for c, vis in self.visibility.items() if vis.get(object_id) == VISIBLE]


LightStates = Mapping[str, TrafficLightState | int] | TrafficLightStates


@dataclass(eq=False)
class _Item:
    """One object to draw this frame (world pose)."""

    name: str
    shape: Shape
    x: float
    y: float
    yaw: float
    z: float
    report: bool
    lamp: str | None = None  # lit lamp slot for traffic-light heads


@dataclass(eq=False)
class _Prepared:
    key: tuple[str, int]
    scene: StaticScene
    ego: EgoTrack
    agent_index: np.ndarray  # ego step -> agent column (-1: none)
    agent_shapes: list[Shape] = field(default_factory=list)
    source: Any = None  # the prepared log itself: holding it keeps id(log) from being reused


def _lamp_for(state: TrafficLightState | int | None) -> str | None:
    if state is None:
        return None
    s = int(state)
    return {
        int(TrafficLightState.RED): "red",
        int(TrafficLightState.YELLOW): "yellow",
        int(TrafficLightState.GREEN): "green",
    }.get(s)


class Renderer:
    """Renders a log's cameras; build once per rig, :meth:`prepare` once per log."""

    def __init__(self, cameras: Sequence[CameraInfo] | None = None, cfg: RenderConfig | None = None) -> None:
        self.cfg = cfg or RenderConfig()
        self.cameras = list(cameras) if cameras else nuplan_rig()
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate camera names {names}")
        self._cams: list[CameraModel] = [
            make_camera_model(
                c, self.cfg.sky_top_rgb, self.cfg.haze_rgb, self.cfg.fog_start_m, self.cfg.fog_end_m
            )
            for c in self.cameras
        ]
        az, el = math.radians(self.cfg.sun_azimuth_deg), math.radians(self.cfg.sun_elevation_deg)
        self._sun = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        self._prep: _Prepared | None = None
        self._prepared: list[_Prepared] = []  # the last PREPARED_LOGS logs, most recent last
        self._extra_shapes: dict[tuple[Any, ...], Shape] = {}

    # ------------------------------------------------------------------ preparation
    def prepare(self, log: LogLike) -> StaticScene:
        """Build (and cache) the static scene and agent models of ``log``.

        The last ``PREPARED_LOGS`` logs stay cached (keyed by log id and object identity), so
        alternating between e.g. a simulator's true and recorded log does not rebuild them."""
        key = (log.meta.log_id, id(log))
        for p in self._prepared:
            if p.key == key:
                self._prep = p
                return p.scene
        ego = log.ego
        scene = build_static_scene(
            log.map,
            ego.xy if len(ego) else None,
            right_hand_traffic=log.meta.right_hand_traffic,
            res_m=self.cfg.ground_res_m,
            margin_m=self.cfg.ground_margin_m,
            max_texels=self.cfg.max_ground_texels,
        )
        ag = log.agents
        if len(ag.t_ns) and len(ego):
            j = np.clip(np.searchsorted(ag.t_ns, ego.t_ns), 0, len(ag.t_ns) - 1)
            jm = np.clip(j - 1, 0, len(ag.t_ns) - 1)
            pick = np.where(np.abs(ag.t_ns[jm] - ego.t_ns) < np.abs(ag.t_ns[j] - ego.t_ns), jm, j)
            ok = np.abs(ag.t_ns[pick] - ego.t_ns) <= self.cfg.agent_time_tolerance_ns
            index = np.where(ok, pick, -1)
        else:
            index = np.full(len(ego), -1)
        shapes = [
            build_shape(
                model_parts(
                    "auto",
                    int(ag.types[a]),
                    float(ag.length_m[a]),
                    float(ag.width_m[a]),
                    float(ag.height_m[a]),
                    ag.ids[a],
                )
            )
            for a in range(len(ag))
        ]
        self._prep = _Prepared(key, scene, ego, index.astype(np.int64), shapes, source=log)
        self._prepared = [*self._prepared[-(PREPARED_LOGS - 1) :], self._prep]
        return scene

    def _extra_shape(self, ob: RenderObject) -> Shape:
        k = (
            ob.object_id,
            ob.model,
            ob.agent_type,
            round(ob.length_m, 3),
            round(ob.width_m, 3),
            round(ob.height_m, 3),
        )
        s = self._extra_shapes.get(k)
        if s is None:
            s = build_shape(
                model_parts(ob.model, ob.agent_type, ob.length_m, ob.width_m, ob.height_m, ob.object_id)
            )
            if len(self._extra_shapes) > 4096:
                self._extra_shapes.clear()
            self._extra_shapes[k] = s
        return s

    # ------------------------------------------------------------------ one frame
    def render(
        self,
        log: LogLike,
        t_index: int,
        extras: Sequence[RenderObject] = (),
        light_states: LightStates | None = None,
    ) -> FrameRender:
        """Render every camera at ego step ``t_index`` of ``log``."""
        self.prepare(log)
        prep = self._prep
        assert prep is not None  # for mypy: prepare() sets it
        ego = prep.ego
        if not 0 <= t_index < len(ego):
            raise IndexError(f"t_index {t_index} outside the ego track (0..{len(ego) - 1})")
        t_ns = int(ego.t_ns[t_index])
        ex, ey, eyaw = float(ego.x_m[t_index]), float(ego.y_m[t_index]), float(ego.yaw_rad[t_index])

        if light_states is None:
            lights: Mapping[str, TrafficLightState | int] = log.traffic_lights.at(t_ns)
        elif isinstance(light_states, TrafficLightStates):
            lights = light_states.at(t_ns)
        else:
            lights = light_states

        items: list[_Item] = []
        ag = log.agents
        col = int(prep.agent_index[t_index])
        if col >= 0:
            for a in np.flatnonzero(ag.valid[:, col]):
                items.append(
                    _Item(
                        ag.ids[a],
                        prep.agent_shapes[a],
                        float(ag.x_m[a, col]),
                        float(ag.y_m[a, col]),
                        float(ag.yaw_rad[a, col]),
                        0.0,
                        True,
                    )
                )
        for ob in extras:
            items.append(_Item(ob.object_id, self._extra_shape(ob), ob.x_m, ob.y_m, ob.yaw_rad, ob.z_m, True))
        for so in prep.scene.objects:
            lamp = _lamp_for(lights.get(so.lane_id)) if so.lane_id is not None else None
            items.append(_Item(so.object_id, so.shape, so.x_m, so.y_m, so.yaw_rad, so.z_m, so.report, lamp))
        names = [it.name for it in items]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"object ids drawn at t_ns={t_ns} are not unique: {dup[:5]}")

        # ego_from_obj for all items, then distance culling
        c, s = math.cos(eyaw), math.sin(eyaw)
        n = len(items)
        poses = np.array([[it.x, it.y, it.yaw, it.z] for it in items], np.float64).reshape(n, 4)
        dx, dy = poses[:, 0] - ex, poses[:, 1] - ey
        rel_x, rel_y = c * dx + s * dy, -s * dx + c * dy
        rel_yaw = poses[:, 2] - eyaw
        centres = np.zeros((n, 3))
        radii = np.zeros(n)
        for i, it in enumerate(items):
            cy, sy = math.cos(rel_yaw[i]), math.sin(rel_yaw[i])
            cx, cyy, cz = it.shape.centre
            centres[i] = (rel_x[i] + cy * cx - sy * cyy, rel_y[i] + sy * cx + cy * cyy, it.z + cz)
            radii[i] = it.shape.radius
        near_enough = np.hypot(centres[:, 0], centres[:, 1]) - radii <= self.cfg.max_distance_m
        dists = np.hypot(centres[:, 0], centres[:, 1])
        colours: dict[int, np.ndarray] = {}

        tex_from_ego = prep.scene.tex_from_ego(ex, ey, eyaw)
        border = (int(TERRAIN[2]), int(TERRAIN[1]), int(TERRAIN[0]))
        images: dict[str, bytes] = {}
        visibility: dict[str, dict[str, str]] = {}
        pixels: dict[str, dict[str, tuple[int, int]]] = {}
        dbg_depth: dict[str, np.ndarray] = {}
        dbg_ids: dict[str, np.ndarray] = {}
        dbg_bgr: dict[str, np.ndarray] = {}
        for cm in self._cams:
            buf: FrameBuffers = ground_pass(cm, prep.scene.texture_bgr, tex_from_ego, border)
            silhouettes = np.zeros(n, np.int64)
            boxes: dict[int, tuple[int, int, int, int]] = {}
            batch: list[Pending] | None = [] if self.cfg.batch_small_objects else None
            cand = np.flatnonzero(
                near_enough & cull(cm, centres, radii, self.cfg.near_m, self.cfg.max_distance_m)
            )
            for i in cand.tolist():
                cyw, syw = math.cos(rel_yaw[i]), math.sin(rel_yaw[i])
                ego_from_obj = np.array(
                    [
                        [cyw, -syw, 0.0, rel_x[i]],
                        [syw, cyw, 0.0, rel_y[i]],
                        [0.0, 0.0, 1.0, items[i].z],
                        [0, 0, 0, 1.0],
                    ]
                )
                sil, bb = draw_shape(
                    cm,
                    buf,
                    items[i].shape,
                    cm.cam_from_ego @ ego_from_obj,
                    FIRST_OBJECT_ID + int(i),
                    self._colours_for(colours, i, items[i], float(dists[i])),
                    self.cfg.near_m,
                    batch,
                )
                silhouettes[i] = sil
                if bb is not None:
                    boxes[int(i)] = bb
            if batch:
                for oid, sil in flush_batch(cm, buf, batch, self.cfg.near_m).items():
                    silhouettes[oid - FIRST_OBJECT_ID] = sil
            vis: dict[str, str] = {}
            px: dict[str, tuple[int, int]] = {}
            for i, it in enumerate(items):
                if not it.report:
                    continue
                sil = int(silhouettes[i])
                seen = count_visible(buf, FIRST_OBJECT_ID + i, boxes.get(i)) if sil else 0
                if sil == 0:
                    vis[it.name] = OUT_OF_VIEW
                elif seen >= self.cfg.min_visible_px or (seen > 0 and 2 * seen >= sil):
                    vis[it.name] = VISIBLE
                else:
                    vis[it.name] = OCCLUDED
                px[it.name] = (seen, sil)
            name = cm.info.name
            visibility[name], pixels[name] = vis, px
            ok, enc = cv2.imencode(".jpg", buf.bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for camera {name}")
            images[name] = enc.tobytes()
            if self.cfg.debug:
                dbg_depth[name], dbg_ids[name], dbg_bgr[name] = buf.depth(), buf.ids, buf.bgr
        id_names = ["<sky>", "<ground>", *names]
        if self.cfg.debug:
            return FrameRender(
                t_ns, t_index, images, visibility, pixels, id_names, dbg_depth, dbg_ids, dbg_bgr
            )
        return FrameRender(t_ns, t_index, images, visibility, pixels, id_names)

    def _colours_for(self, cache: dict[int, np.ndarray], i: int, it: _Item, dist_m: float) -> np.ndarray:
        """Colours of item ``i`` for this frame, computed on first use (most items are culled)."""
        c = cache.get(i)
        if c is None:
            c = cache[i] = self._colours(it, dist_m)
        return c

    def _colours(self, it: _Item, dist_m: float) -> np.ndarray:
        """Per-plane BGR uint8: lambert-shaded base colours, lit lamps, distance haze."""
        sh = it.shape
        cy, sy = math.cos(it.yaw), math.sin(it.yaw)
        nz = sh.normals[:, 2]
        nx = cy * sh.normals[:, 0] - sy * sh.normals[:, 1]
        ny = sy * sh.normals[:, 0] + cy * sh.normals[:, 1]
        lam = np.maximum(nx * self._sun[0] + ny * self._sun[1] + nz * self._sun[2], 0.0)
        amb = self.cfg.ambient
        shade = np.where(sh.emissive, 1.0, amb + (1.0 - amb) * lam)
        rgb = sh.base_rgb * shade[:, None]
        if it.lamp is not None and it.lamp in sh.slots:
            rgb[sh.slots[it.lamp]] = LAMP_LIT[it.lamp]
        f = min(max((dist_m - self.cfg.fog_start_m) / (self.cfg.fog_end_m - self.cfg.fog_start_m), 0.0), 1.0)
        if f > 0:
            rgb = (1 - f) * rgb + f * np.asarray(self.cfg.haze_rgb)
        return np.clip(rgb[:, ::-1], 0, 255).round().astype(np.uint8)


# ---------------------------------------------------------------------- whole logs


def camera_step_indices(t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """Ego step indices nearest to a ``rate_hz`` grid starting at the first step (unique, sorted)."""
    t = np.asarray(t_ns, np.int64)
    if not len(t):
        return np.zeros(0, np.int64)
    period = 1e9 / rate_hz
    n = int(math.floor((t[-1] - t[0]) / period + 1e-6)) + 1
    targets = t[0] + np.round(np.arange(n) * period).astype(np.int64)
    j = np.clip(np.searchsorted(t, targets), 0, len(t) - 1)
    jm = np.clip(j - 1, 0, len(t) - 1)
    best = np.where(np.abs(t[jm] - targets) <= np.abs(t[j] - targets), jm, j)
    return np.unique(best)


def extras_from_tracks(
    tracks: AgentTracks, tolerance_ns: int = 50_000_000
) -> Callable[[int, int], list[RenderObject]]:
    """Render-only objects from agent tracks (e.g. obstacles hidden from the recorded log), as an
    ``extras_per_step`` callable: at ``t_ns`` it returns the valid agents of the nearest track
    time within ``tolerance_ns`` (models chosen from the agent types)."""

    def at(_t_index: int, t_ns: int) -> list[RenderObject]:
        if not len(tracks) or not len(tracks.t_ns):
            return []
        j = int(np.argmin(np.abs(tracks.t_ns - t_ns)))
        if abs(int(tracks.t_ns[j]) - t_ns) > tolerance_ns:
            return []
        return [
            RenderObject(
                object_id=tracks.ids[a],
                x_m=float(tracks.x_m[a, j]),
                y_m=float(tracks.y_m[a, j]),
                yaw_rad=float(tracks.yaw_rad[a, j]),
                length_m=float(tracks.length_m[a]),
                width_m=float(tracks.width_m[a]),
                height_m=float(tracks.height_m[a]),
                agent_type=int(tracks.types[a]),
            )
            for a in np.flatnonzero(tracks.valid[:, j]).tolist()
        ]

    return at


ExtrasPerStep = Mapping[int, Sequence[RenderObject]] | Callable[[int, int], Sequence[RenderObject]]


def render_log(
    log: LogLike,
    cameras: Sequence[CameraInfo] | None = None,
    cfg: RenderConfig | None = None,
    extras_per_step: ExtrasPerStep | None = None,
    progress: Callable[[int, int], None] | None = None,
    light_states: TrafficLightStates | None = None,
    renderer: Renderer | None = None,
    frames: tuple[int, int] | None = None,
) -> Iterator[tuple[int, FrameRender]]:
    """Render ``log`` at ``cfg.camera_rate_hz``; yields ``(t_ns, FrameRender)`` in time order.

    ``cameras`` default to the log's own, else nuPlan's rig. ``extras_per_step`` maps a frame's
    ``t_ns`` to render-only objects, or is a callable ``(t_index, t_ns) -> objects``.
    ``light_states`` replaces ``log.traffic_lights`` as the lights' truth. ``progress(done,
    total)`` is called after each frame. ``frames = (k0, k1)`` renders only the camera frames
    ``k0 <= k < k1`` of the rate grid (a frame depends on the log and its own time alone, so a
    log split into frame ranges renders the same bytes); ``progress`` then counts within it.
    """
    cfg = cfg or RenderConfig()
    cams = list(cameras) if cameras else list(getattr(log, "cameras", []) or [])
    r = renderer or Renderer(cams or None, cfg)
    r.prepare(log)
    steps = camera_step_indices(log.ego.t_ns, cfg.camera_rate_hz)
    if frames is not None:
        k0, k1 = frames
        if not 0 <= k0 <= k1 <= len(steps):
            raise IndexError(f"frames {frames} outside the {len(steps)} camera frames")
        steps = steps[k0:k1]
    for k, ti in enumerate(steps):
        t_ns = int(log.ego.t_ns[ti])
        extras: Sequence[RenderObject] = ()
        if extras_per_step is not None:
            extras = (
                extras_per_step(int(ti), t_ns) if callable(extras_per_step) else extras_per_step.get(t_ns, ())
            )
        fr = r.render(log, int(ti), extras, light_states)
        if progress is not None:
            progress(k + 1, len(steps))
        yield t_ns, fr
