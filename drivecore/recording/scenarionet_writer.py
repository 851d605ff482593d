"""Write a :class:`~drivecore.schema.Log` as a ScenarioNet scenario pickle.

Output under ``out_dir``: ``sd_<dataset>_<log_id>.pkl`` (the scenario dict, the layout of
``metadrive.scenario.ScenarioDescription`` as the real converted files use it), plus
``dataset_summary.pkl`` (file name -> metadata) and ``dataset_mapping.pkl`` (file name -> sub
folder, ``""``), merged with the ones already in ``out_dir`` so that several logs make one
ScenarioNet database. Images are not part of the format and are not written.

Conventions of the format kept: every track has the scenario's T steps (``valid`` masks the
rest); positions are box **centres** (a rear-axle ego pose is moved forward by
``meta.ego_rear_axle_to_center_m``), velocities are world-frame, ``length``/``width``/
``height`` are (T, 1); ``metadata.ts`` is seconds from the first step. Lanes inside
intersections (our connectors) carry ``interpolating=True``; lane boundaries are ``ROAD_LINE``
features referenced from ``left_boundaries``/``right_boundaries``; lights are
``dynamic_map_states`` with Waymo's ``LANE_STATE_*`` strings.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from drivecore.atomic_io import atomic_write_bytes
from drivecore.recording import ImageBytes, register_writer
from drivecore.schema import AgentType, EgoReference, LaneKind, Log, StopLineKind

SDC_ID = "ego"
_TYPE = {
    AgentType.VEHICLE: ("VEHICLE", "vehicle.car"),
    AgentType.TRUCK_BUS: ("VEHICLE", "vehicle.truck"),
    AgentType.PEDESTRIAN: ("PEDESTRIAN", "human.pedestrian.adult"),
    AgentType.BICYCLE: ("CYCLIST", "vehicle.bicycle"),
    AgentType.MOTORCYCLE: ("CYCLIST", "vehicle.motorcycle"),
    AgentType.STATIC_OBJECT: ("TRAFFIC_OBJECT", "static_object"),
    AgentType.UNKNOWN: ("OTHER", "unknown"),
}
_LANE_STATE = {0: "LANE_STATE_STOP", 1: "LANE_STATE_CAUTION", 2: "LANE_STATE_GO", 3: "LANE_STATE_UNKNOWN"}


def _canonical(obj: Any) -> Any:
    """``obj`` with every plain array viewed with numpy's builtin descriptor of its dtype.

    Pickle writes an array's dtype object by reference (memoized), so equal arrays whose dtype
    objects differ in identity (an array that came through a pickle from a worker process, or
    from a Parquet read, has its own) pickle to different bytes; the views make the bytes a
    function of the values only."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.fields is None and obj.dtype.kind != "O":
            return obj.view(np.dtype(obj.dtype.str))
        return obj
    if isinstance(obj, dict):
        return {k: _canonical(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_canonical(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_canonical(v) for v in obj)
    return obj


def _dump(obj: Any) -> bytes:
    return pickle.dumps(_canonical(obj), protocol=4)


def log_to_scenario(log: Log) -> dict[str, Any]:
    """The ScenarioNet dict of ``log`` (on the ego's timeline)."""
    ego = log.ego
    t = ego.t_ns
    n = len(t)
    meta = log.meta
    yaw = ego.yaw_rad
    c, s = np.cos(yaw), np.sin(yaw)
    d = meta.ego_rear_axle_to_center_m if meta.ego_reference is EgoReference.REAR_AXLE else 0.0
    # the box centre is d ahead of the rear axle; its velocity gains yaw_rate x d sideways
    vx_l, vy_l = ego.vx_mps, ego.vy_mps + ego.yaw_rate_radps * d
    ego_state = {
        "position": np.stack([ego.x_m + c * d, ego.y_m + s * d, ego.z_m], -1),
        "heading": yaw.copy(),
        "velocity": np.stack([c * vx_l - s * vy_l, s * vx_l + c * vy_l], -1),
        "valid": np.ones(n, np.float64),
        "length": np.full((n, 1), meta.ego_length_m),
        "width": np.full((n, 1), meta.ego_width_m),
        "height": np.full((n, 1), meta.ego_height_m),
    }
    tracks: dict[str, Any] = {
        SDC_ID: {
            "type": "VEHICLE",
            "state": ego_state,
            "metadata": {
                "track_length": n,
                "type": "vehicle.car",
                "object_id": SDC_ID,
                "original_id": SDC_ID,
            },
        }
    }
    ag = log.agents
    # each agent sample goes to the ego step at the same time (within 1 ms); others are dropped
    if len(ag.t_ns):
        j = np.clip(np.searchsorted(t, ag.t_ns), 0, max(n - 1, 0))
        jm = np.clip(j - 1, 0, max(n - 1, 0))
        pick = np.where(np.abs(t[jm] - ag.t_ns) < np.abs(t[j] - ag.t_ns), jm, j)
        on_step = np.abs(t[pick] - ag.t_ns) <= 1_000_000
    for k, aid in enumerate(ag.ids):
        if aid == SDC_ID:
            raise ValueError(f"log {log.log_id}: an agent is named {SDC_ID!r}, the ScenarioNet ego id")
        st = {
            "position": np.zeros((n, 3)),
            "heading": np.zeros(n),
            "velocity": np.zeros((n, 2)),
            "valid": np.zeros(n, np.float64),
        }
        if len(ag.t_ns):
            m = ag.valid[k] & on_step
            dst = pick[m]
            st["position"][dst] = np.stack([ag.x_m[k, m], ag.y_m[k, m], ag.z_m[k, m]], -1)
            st["heading"][dst] = ag.yaw_rad[k, m]
            st["velocity"][dst] = np.stack([ag.vx_mps[k, m], ag.vy_mps[k, m]], -1)
            st["valid"][dst] = 1.0
        for dim, v in (("length", ag.length_m[k]), ("width", ag.width_m[k]), ("height", ag.height_m[k])):
            st[dim] = np.full((n, 1), float(v))
        coarse, fine = _TYPE.get(AgentType(int(ag.types[k])), ("OTHER", "unknown"))
        tracks[aid] = {
            "type": coarse,
            "state": st,
            "metadata": {"track_length": n, "type": fine, "object_id": aid, "original_id": aid},
        }

    feats: dict[str, Any] = {}
    for ln in log.map.lanes:
        f: dict[str, Any] = {
            "type": "LANE_SURFACE_STREET",
            "polyline": np.concatenate([ln.centerline, np.zeros((len(ln.centerline), 1))], 1),
            "entry_lanes": list(ln.predecessors),
            "exit_lanes": list(ln.successors),
            "left_neighbor": [ln.left_neighbor] if ln.left_neighbor else [],
            "right_neighbor": [ln.right_neighbor] if ln.right_neighbor else [],
            "interpolating": ln.kind is LaneKind.CONNECTOR,
            "lane_group_id": ln.lane_group_id,
            "lane_index": ln.index_in_group,
        }
        if ln.speed_limit_mps is not None:
            f["speed_limit_kmh"] = float(ln.speed_limit_mps) * 3.6
        for side, b in (("left", ln.left_boundary), ("right", ln.right_boundary)):
            if b is not None:
                bid = f"{ln.id}_{side}_boundary"
                feats[bid] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": b.copy()}
                f[f"{side}_boundaries"] = [{"feature_id": bid}]
        if ln.left_boundary is not None and ln.right_boundary is not None:
            f["polygon"] = np.concatenate([ln.left_boundary, ln.right_boundary[::-1]])
        feats[ln.id] = f
    for cw in log.map.crosswalks:
        feats[cw.id] = {"type": "CROSSWALK", "polygon": cw.polygon.copy()}
    stop_points: dict[str, np.ndarray] = {}
    for sl in log.map.stop_lines:
        centre = np.append(sl.polygon.mean(0), 0.0)
        if sl.kind is StopLineKind.STOP_SIGN:
            feats[sl.id] = {
                "type": "STOP_SIGN",
                "position": centre,
                "lane": list(sl.lane_ids),
                "polygon": sl.polygon.copy(),
            }
        for lid in sl.lane_ids:
            stop_points.setdefault(lid, centre)

    dyn: dict[str, Any] = {}
    tl = log.traffic_lights
    for lane_id in sorted(set(tl.lane_ids)):
        states: list[str | None] = [None] * n
        for k in range(len(tl)):
            if tl.lane_ids[k] == lane_id:
                i = int(np.searchsorted(t, tl.t_ns[k]))
                if i < n and t[i] == tl.t_ns[k]:
                    states[i] = _LANE_STATE[int(tl.states[k])]
        dyn[lane_id] = {
            "type": "TRAFFIC_LIGHT",
            "state": {"object_state": states},
            "lane": lane_id,
            "stop_point": stop_points.get(lane_id, np.zeros(3)),
            "metadata": {"track_length": n, "type": "TRAFFIC_LIGHT", "object_id": lane_id},
        }
    ts = (t - t[0]) * 1e-9 if n else np.zeros(0)
    dataset = str(meta.extra.get("dataset", "drivecore"))
    md: dict[str, Any] = {
        "dataset": dataset,
        "map": meta.map_name,
        "date": str(meta.extra.get("date", "")),
        "coordinate": "right-handed",
        "scenario_token": meta.log_id,
        "scenario_id": meta.log_id,
        "sample_rate": float(np.median(np.diff(ts))) if n > 1 else 0.1,
        "ts": ts,
        "sdc_id": SDC_ID,
        "metadrive_processed": False,
        "objects_of_interest": [],
        "tracks_to_predict": {},
        "t0_ns": int(t[0]) if n else 0,
        "log_id": meta.log_id,
        "rear_axle_to_center_m": float(meta.ego_rear_axle_to_center_m),
    }
    if "geo_origin" in meta.extra:
        md["geo_origin"] = dict(meta.extra["geo_origin"])
    return {
        "id": meta.log_id,
        "version": f"drivecore-{dataset}",
        "length": n,
        "metadata": md,
        "tracks": tracks,
        "dynamic_map_states": dyn,
        "map_features": feats,
    }


def _load_own(path: Path) -> dict[str, Any]:
    """Read back a summary/mapping this writer made (plain dicts only: no code can run)."""
    from drivecore.ingest.scenarionet import _DataOnlyUnpickler

    try:
        obj = _DataOnlyUnpickler(io.BytesIO(path.read_bytes())).load()
    except Exception:  # an unreadable summary is rebuilt rather than trusted
        return {}
    return obj if isinstance(obj, dict) else {}


def write_scenarionet(log: Log, image_bytes: ImageBytes, out_dir: Path, **_: Any) -> list[Path]:
    """Write ``log`` as ``out_dir/sd_<dataset>_<log_id>.pkl`` and update the database summary."""
    out_dir = Path(out_dir)
    sc = log_to_scenario(log)
    name = f"sd_{sc['metadata']['dataset']}_{log.log_id}.pkl"
    path = out_dir / name
    atomic_write_bytes(path, _dump(sc))
    summary = _load_own(out_dir / "dataset_summary.pkl")
    mapping = _load_own(out_dir / "dataset_mapping.pkl")
    summary[name] = {k: v for k, v in sc["metadata"].items()}
    mapping[name] = ""
    atomic_write_bytes(out_dir / "dataset_summary.pkl", _dump(dict(sorted(summary.items()))))
    atomic_write_bytes(out_dir / "dataset_mapping.pkl", _dump(dict(sorted(mapping.items()))))
    return [path, out_dir / "dataset_summary.pkl", out_dir / "dataset_mapping.pkl"]


register_writer("scenarionet", write_scenarionet)
