"""Ingest cost vs the bare library read, and peak memory vs log length (issue 5, Performance).

For a synthetic log (straight road, agents, a light, N cameras with real JPEG bytes) written with
the project's writers as Foxglove MCAP and as a ROS 2 bag (sqlite3), measured in the same run:

* ``bare``: iterate and decode every message with the underlying library alone
  (``mcap`` + ``mcap_protobuf`` decoder factory / ``rosbags`` AnyReader + deserialize);
* ``bare+store``: the same, plus putting every image into a scene store (its XXH3-128
  content digest and the durable write of ``images.bin``): the library read plus what keeping
  the images costs (ingest has its own reader, faster than the library's, so it can come in
  under this);
* ``bare+crc`` (MCAP only, for reference): the library read with ``validate_crcs=True``, the
  chunk check ingest always does;
* ``ingest``: the drivecore source (decode, assemble, check images, stream them into the store).

The variants run interleaved (one of each per round, ``--repeats`` rounds) so a change of load
on the shared host hits them alike; medians are reported, with the load average at the start.

Goal: ingest <= 2x bare. Memory: tracemalloc peak of one ingest for the log and a 4x longer one
(goal: ratio < 1.5, images are streamed), plus the peak RSS of each ingest in a fresh process.

Usage: ``python bench/ingest.py [--duration-s 10] [--cameras 6] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import table, write_json  # noqa: E402
from drivecore.ingest import IngestOptions, create_source  # noqa: E402
from drivecore.recording import write_log  # noqa: E402
from drivecore.schema import AgentType, CameraInfo, ImageRecord, Log  # noqa: E402
from drivecore.store import SceneStore  # noqa: E402
from drivecore.testing import straight_road_log  # noqa: E402

CAMS = ("CAM_F0", "CAM_L0", "CAM_R0", "CAM_B0", "CAM_L1", "CAM_R1", "CAM_L2", "CAM_R2")


_BASE = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8), (5, 5), 2)


def image_bytes(camera: str, t_ns: int) -> bytes:
    """A distinct 640x360 JPEG per (camera, time), as in a real recording (no two alike, so the
    MCAP's chunk compression cannot shrink them)."""
    k = t_ns // 100_000_000 + 37 * CAMS.index(camera)
    img = np.roll(_BASE, (k * 7) % 360, axis=0)
    img = np.roll(img, (k * 13) % 640, axis=1)
    cv2.putText(img, f"{camera} {k}", (20, 200), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 4)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def make_log(duration_s: float, n_cams: int, log_id: str) -> Log:
    n = int(round(duration_s * 10))
    k = np.array([[320.0, 0, 320], [0, 320.0, 180], [0, 0, 1]])
    cams = []
    for i, name in enumerate(CAMS[:n_cams]):
        yaw = 2 * np.pi * i / n_cams
        c, s = np.cos(yaw), np.sin(yaw)
        e = np.eye(4)
        e[:3, :3] = np.stack([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], axis=1)
        e[:3, 3] = [1.0, 0.0, 1.6]
        cams.append(CameraInfo(name, 640, 360, k, e))
    agents = [(20.0 + 8 * i, 3.5 * (i % 2), 5.0 + i, 0.0, AgentType.VEHICLE) for i in range(12)]
    log = straight_road_log(n, agents=agents, light_state=2, log_id=log_id, cameras=cams)
    log.images = [ImageRecord(c.name, int(t), "jpeg", 640, 360) for t in log.ego.t_ns for c in cams]
    return log


def _store_sink(store_dir: Path):  # type: ignore[no-untyped-def]
    """A LogWriter and a finisher: the floor cost of putting the images into the store."""
    from drivecore.schema import LogMeta
    from drivecore.testing import straight_ego

    _RUN[0] += 1
    w = SceneStore(store_dir.with_name(f"{store_dir.name}-{_RUN[0]}")).writer("floor")

    def done() -> None:
        w.finish(Log(LogMeta("floor", "bench"), straight_ego(2)))

    return w, done


def bare_mcap(path: Path, store_dir: Path | None = None, validate_crcs: bool = False) -> int:
    from mcap.decoder import DecoderFactory
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as Proto

    class Json(DecoderFactory):
        def decoder_for(self, message_encoding, schema):  # type: ignore[no-untyped-def]
            return json.loads if message_encoding == "json" else None

    n = 0
    sink = _store_sink(store_dir) if store_dir else None
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=validate_crcs, decoder_factories=[Proto(), Json()])
        for _, ch, m, msg in reader.iter_decoded_messages():
            n += 1
            if sink and ch.topic.endswith("image_rect_compressed"):
                sink[0].add_image(ch.topic, m.log_time, msg.data)
    if sink:
        sink[1]()
    return n


def bare_ros2(path: Path, store_dir: Path | None = None) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    sink = _store_sink(store_dir) if store_dir else None
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            n += 1
            if sink and conn.topic.endswith("/compressed"):
                sink[0].add_image(conn.topic, t, msg.data.tobytes())
    if sink:
        sink[1]()
    return n


_RUN = [0]


def median_wall_cpu(fns: dict[str, Any], repeats: int) -> dict[str, tuple[float, float]]:
    """Per variant (median wall s, median CPU s of this process), the variants interleaved
    round by round. The host is shared and loaded, so CPU time (user + system of this process,
    all its threads: what the code itself costs) is the steadier figure."""
    walls: dict[str, list[float]] = {k: [] for k in fns}
    cpus: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            gc.collect()
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            cpus[k].append(time.process_time() - c0)
            walls[k].append(time.perf_counter() - w0)
    return {k: (statistics.median(walls[k]), statistics.median(cpus[k])) for k in fns}


def ingest(src: str, path: Path, store_dir: Path) -> None:
    """One ingest into a fresh store folder (old ones are removed outside the timed call), as
    the first file of a process: the decoders ingest keeps for the process's later files are
    dropped first, since the bare read builds its decoders for every file too (kept, they
    made the MCAP ingest ~2-3 ms cheaper from the second round on)."""
    from drivecore.ingest.mcap_source import clear_decoder_caches

    clear_decoder_caches()
    _RUN[0] += 1
    create_source(src).ingest(
        path, SceneStore(store_dir.with_name(f"{store_dir.name}-{_RUN[0]}")), IngestOptions()
    )


def _clean(tmp: Path) -> None:
    for p in tmp.glob("store*"):
        shutil.rmtree(p, ignore_errors=True)


def traced_peak(fn) -> int:  # type: ignore[no-untyped-def]
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def rss_child(src: str, path: Path, store_dir: Path) -> int:
    """Peak RSS (bytes) of one ingest in a fresh interpreter."""
    code = (
        "import resource,sys,shutil;from pathlib import Path;"
        "from drivecore.ingest import IngestOptions,create_source;from drivecore.store import SceneStore;"
        f"shutil.rmtree({str(store_dir)!r},ignore_errors=True);"
        f"create_source({src!r}).ingest(Path({str(path)!r}),SceneStore({str(store_dir)!r}),IngestOptions());"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) * 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        rows, mem_rows = [], []
        files: dict[tuple[str, str], Path] = {}
        for label, dur in (("1x", args.duration_s), ("4x", 4 * args.duration_s)):
            log = make_log(dur, args.cameras, f"bench-{label}")
            files[("mcap", label)] = write_log(
                log, image_bytes, "mcap", tmp / f"mcap-{label}", lanelet2=False
            )[0]
            files[("ros2", label)] = write_log(log, image_bytes, "ros2", tmp / f"ros2-{label}")[0].parent
        for fmt, src, bare in (("mcap", "mcap", bare_mcap), ("ros2", "ros2bag", bare_ros2)):
            path = files[(fmt, "1x")]
            n_msgs = bare(path)  # warm-up (imports, page cache) for both sides
            ingest(src, path, tmp / "store")
            load = os.getloadavg()[0]
            variants: dict[str, Any] = {
                "bare": lambda p=path, b=bare: b(p),
                "floor": lambda p=path, b=bare: b(p, tmp / "store"),
                "ingest": lambda p=path, s=src: ingest(s, p, tmp / "store"),
            }
            if fmt == "mcap":
                variants["crc"] = lambda p=path: bare_mcap(p, validate_crcs=True)
            med = median_wall_cpu(variants, args.repeats)
            (t_bare, c_bare), (t_floor, c_floor), (t_ing, c_ing) = med["bare"], med["floor"], med["ingest"]
            c_crc = med["crc"][1] if "crc" in med else None
            _clean(tmp)
            size = sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir()))
            rows.append(
                {
                    "format": fmt,
                    "messages": n_msgs,
                    "MB": size / 1e6,
                    "bare_s": t_bare,
                    "bare+store_s": t_floor,
                    "ingest_s": t_ing,
                    "ratio": t_ing / t_bare,
                    "ratio_vs_bare+store": t_ing / t_floor,
                    "bare_cpu_s": c_bare,
                    "bare+store_cpu_s": c_floor,
                    "ingest_cpu_s": c_ing,
                    "cpu_ratio": c_ing / c_bare,
                    "cpu_ratio_vs_bare+store": c_ing / c_floor,
                    "bare+crc_cpu_s": c_crc,
                    "cpu_ratio_vs_bare+crc": c_ing / c_crc if c_crc else None,
                    "load_avg_1min": load,
                    "goal": "<=2",
                }
            )
            peaks = {}
            rss = {}
            for label in ("1x", "4x"):
                p = files[(fmt, label)]
                peaks[label] = traced_peak(lambda p=p, s=src: ingest(s, p, tmp / "store"))
                _clean(tmp)
                rss[label] = rss_child(src, p, tmp / "store-rss")
            mem_rows.append(
                {
                    "format": fmt,
                    "py_peak_1x_MB": peaks["1x"] / 1e6,
                    "py_peak_4x_MB": peaks["4x"] / 1e6,
                    "py_ratio": peaks["4x"] / peaks["1x"],
                    "rss_1x_MB": rss["1x"] / 1e6,
                    "rss_4x_MB": rss["4x"] / 1e6,
                    "rss_ratio": rss["4x"] / rss["1x"],
                    "goal": "<1.5",
                }
            )
        print(
            f"ingest vs bare library read ({args.duration_s:g} s log, {args.cameras} cameras @ 10 Hz, 640x360 JPEG)"
        )
        print(
            table(
                rows,
                [
                    "format",
                    "messages",
                    "MB",
                    "bare_s",
                    "bare+store_s",
                    "ingest_s",
                    "ratio",
                    "ratio_vs_bare+store",
                    "goal",
                ],
            )
        )
        print("\nsame, CPU time of this process (steadier on a shared host)")
        print(
            table(
                rows,
                [
                    "format",
                    "bare_cpu_s",
                    "bare+crc_cpu_s",
                    "bare+store_cpu_s",
                    "ingest_cpu_s",
                    "cpu_ratio",
                    "cpu_ratio_vs_bare+store",
                    "load_avg_1min",
                    "goal",
                ],
            )
        )
        print()
        print(f"peak memory of one ingest: {args.duration_s:g} s log vs {4 * args.duration_s:g} s log")
        print(
            table(
                mem_rows,
                [
                    "format",
                    "py_peak_1x_MB",
                    "py_peak_4x_MB",
                    "py_ratio",
                    "rss_1x_MB",
                    "rss_4x_MB",
                    "rss_ratio",
                    "goal",
                ],
            )
        )
        out = write_json(
            "ingest",
            {
                "config": vars(args),
                "speed": rows,
                "memory": mem_rows,
                "host_maxrss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            },
        )
        print(f"\nwrote {out}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
