"""DriveVQA throughput: samples/s on 1 and 2 workers against the floor of the same run that only
reads the store and copies the image bytes (8 cameras).

    .venv/bin/python bench/drivevqa.py [--preset realistic|tiny] [--repeats 3] [--store-cache DIR]

Workload (``--preset realistic``, the default): 8 synthetic-town logs of 40 s each with the
8-camera nuPlan rig rendered at 960x540 (half of nuPlan's 1920x1080, same aspect; nuScenes is
1600x900) at 2 Hz, sampled every 1 s: ~250 sample times, ~720 QA rows, ~1800 distinct images
(~50 MB of JPEG). This replaces the earlier default (``--preset tiny``: 4 logs x 20 s at
320x180, 44 sample times, ~2.4 MB of images), where fixed costs (pool start, finalize) and the
per-log table loads dwarfed the floor, so the numbers measured overheads rather than
throughput; the tiny preset is kept for comparison (written to ``drivevqa-tiny.json``).
Rendering the realistic store takes ~80 s of CPU; ``--store-cache DIR`` keeps it between runs.

The floor is what any build must do with the images: open each log's image index
(``images.parquet``) and read every image the build puts into the dataset (the exact
(log, camera, t_ns) set of the built dataset's image shards) into memory with the store's
gathered read (:meth:`LogReader.read_images`, one read per image straight into one buffer,
the same path the build uses). The earlier floor opened ``images.bin`` once per image
(``LogReader.image_bytes``) and read every sample time's images, about 4x slower (0.024 s on
the tiny preset against ~0.006 s now), so its "% of the floor" figures read ~4x higher.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pyarrow.parquet as pq  # noqa: E402

from bench._common import table, write_json  # noqa: E402
from drivecore.samples import SampleConfig, sample_times  # noqa: E402
from drivecore.store import SceneStore  # noqa: E402
from drivevqa.build import build  # noqa: E402
from drivevqa.generate import DriveVQAConfig  # noqa: E402

CAMS_8 = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
PRESETS = {
    # logs, duration s, image width, image height
    "realistic": (8, 40.0, 960, 540),
    "tiny": (4, 20.0, 320, 180),
}


def make_store(
    root: Path, n_logs: int, duration_s: float, size: tuple[int, int], synth: bool = True
) -> tuple[Path, str]:
    """Synthetic-town logs with 8 rendered cameras (nuPlan rig, 2 Hz, ``size`` pixels) when the
    synth is available, else hand-made turn logs with 8 cameras of small JPEGs at 10 Hz."""
    store = root / "store"
    if synth:
        try:
            from drivecore.synth.config import SynthConfig
            from drivecore.synth.generate import _renderer_available, generate

            if _renderer_available():
                if not (store.is_dir() and len(SceneStore(store)) == n_logs):
                    shutil.rmtree(store, ignore_errors=True)
                    cfg = SynthConfig(
                        n_logs=n_logs,
                        duration_s=duration_s,
                        cameras="nuplan",
                        camera_hz=2.0,
                        image_width=size[0],
                        image_height=size[1],
                    )
                    generate(cfg, store, fmt="store", progress=False)
                return (
                    store,
                    f"synth town, 8 rendered cameras @ 2 Hz, {size[0]}x{size[1]}, {duration_s:g} s logs",
                )
        except ImportError:
            pass
    from tests.drivecore.test_features_logs import turn_log
    from tests.drivevqa.helpers import with_cameras

    shutil.rmtree(store, ignore_errors=True)
    s = SceneStore(store)
    for i in range(n_logs):
        lg = with_cameras(turn_log(("left", "right", "straight")[i % 3], n_steps=200), cams=CAMS_8)
        lg.meta = type(lg.meta)(**{**lg.meta.__dict__, "log_id": f"bench-{i}"})
        s.write(lg)
    return store, "hand-made turn logs, 8 cameras @ 10 Hz"


def used_images(dataset: Path) -> dict[str, list[tuple[str, int]]]:
    """The (camera, t_ns) of every image a build put into ``dataset``, per log id."""
    out: dict[str, list[tuple[str, int]]] = {}
    for p in sorted((dataset / "images").glob("*.parquet")):
        t = pq.read_table(p, columns=["log_id", "camera", "t_ns"])
        for lid, cam, ts in zip(*(t.column(c).to_pylist() for c in ("log_id", "camera", "t_ns"))):
            out.setdefault(lid, []).append((cam, int(ts)))
    return out


def floor(store: Path, used: dict[str, list[tuple[str, int]]], tables: bool = False) -> int:
    """The I/O floor: open each log's image index and read the bytes of every image the build
    uses into memory (one gathered read per log). With ``tables``, also load the log tables a
    build must read (ego, agents, map, tags): shown for reference, the goal is against the
    plain floor. Returns the number of bytes read."""
    n = 0
    for r in SceneStore(store):
        if tables:
            _ = (r.ego, r.agents, r.map, r.tags)
        keys = used.get(r.log_id, [])
        _ = r.image_rows  # the index (the build needs it for offsets and ids too)
        data, _ = r.read_images(keys)
        n += len(data)
    return n


def cpu_seconds() -> float:
    """CPU seconds (user + system) used so far by this process and every process it started,
    the pool's workers included: they are forked by the forkserver (a child of this process),
    which reaps them, so their time shows in its ``children`` times."""
    try:
        import psutil
    except ImportError:  # no worker accounting without psutil: this process and its own children
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system
    me = psutil.Process()
    c = me.cpu_times()
    # this process at ns resolution (the floor runs here; clock ticks are 10 ms)
    total = time.process_time() + c.children_user + c.children_system
    for ch in me.children(recursive=True):
        try:
            k = ch.cpu_times()
        except psutil.Error:
            continue
        total += k.user + k.system + k.children_user + k.children_system
    return float(total)


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float, list[float]]:
    """Median wall seconds, median CPU seconds (all processes), and the wall times."""
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = cpu_seconds(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(cpu_seconds() - c0)
    return statistics.median(walls), statistics.median(cpus), walls


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=sorted(PRESETS), default="realistic")
    ap.add_argument("--logs", type=int, default=0, help="override the preset's log count")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--store-cache", default="", help="keep the generated store in this folder")
    ap.add_argument("--no-synth", action="store_true", help="use the hand-made logs even if the synth exists")
    a = ap.parse_args()
    n_logs, duration_s, w, h = PRESETS[a.preset]
    n_logs = a.logs or n_logs
    tmp = Path(tempfile.mkdtemp(prefix="bench-dvqa-"))
    cache = Path(a.store_cache) / f"{a.preset}-{n_logs}" if a.store_cache else tmp
    try:
        t0 = time.perf_counter()
        store, kind = make_store(cache, n_logs, duration_s, (w, h), synth=not a.no_synth)
        setup_s = time.perf_counter() - t0
        cfg = DriveVQAConfig(stride_s=1.0)
        load0 = os.getloadavg()[0]
        n_samples = sum(len(sample_times(r, SampleConfig(stride_s=cfg.stride_s))) for r in SceneStore(store))
        # warm-up (untimed): module imports, the OS page cache and the worker pool's forkserver
        # start (about 1.5 s, once per process) are not per-build costs
        manifest = build([store], tmp / "warm", cfg, workers=1, progress=False)
        build([store], tmp / "warm2", cfg, workers=2, progress=False)
        used = used_images(tmp / "warm")
        n_bytes = floor(store, used)
        t_floor, c_floor, _ = timed(lambda: floor(store, used), a.repeats)
        rows = [
            {
                "run": "floor (read index + image bytes)",
                "seconds": t_floor,
                "cpu_s": c_floor,
                "samples_per_s": n_samples / t_floor,
                "ratio": 1.0,
                "cpu_ratio": 1.0,
            }
        ]
        t_tab, c_tab, _ = timed(lambda: floor(store, used, tables=True), a.repeats)
        rows.append(
            {
                "run": "floor + log tables (reference only)",
                "seconds": t_tab,
                "cpu_s": c_tab,
                "samples_per_s": n_samples / t_tab,
                "ratio": t_floor / t_tab,
                "cpu_ratio": c_floor / c_tab,
            }
        )
        # 1 and 2 workers alternate, so both see the same (shared-machine) load over the run
        walls: dict[int, list[float]] = {1: [], 2: []}
        cpus: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(a.repeats):
            for wk in (1, 2):
                out = tmp / f"out-{wk}"
                shutil.rmtree(out, ignore_errors=True)
                c0, t0 = cpu_seconds(), time.perf_counter()
                build([store], out, cfg, workers=wk, progress=False)
                walls[wk].append(time.perf_counter() - t0)
                cpus[wk].append(cpu_seconds() - c0)
        res = {wk: statistics.median(v) for wk, v in walls.items()}
        cpu = {wk: statistics.median(v) for wk, v in cpus.items()}
        for wk in (1, 2):
            rows.append(
                {
                    "run": f"drivevqa build, {wk} worker(s)",
                    "seconds": res[wk],
                    "cpu_s": cpu[wk],
                    "samples_per_s": n_samples / res[wk],
                    "ratio": t_floor / res[wk],
                    "cpu_ratio": c_floor / cpu[wk],
                }
            )
        speedup = res[1] / res[2]
        # the speed-up of each (1 worker, 2 workers) pair, whose runs saw about the same load
        pair_speedups = sorted(w1 / w2 for w1, w2 in zip(walls[1], walls[2]))
        load = os.getloadavg()[0]
        n_images = sum(len(v) for v in used.values())
        print(
            f"load at start {load0:.2f}; "
            f"{n_logs} logs ({kind}), {n_samples} sample times, {manifest['counts']['total']} rows, "
            f"{n_images} images ({n_bytes / 1e6:.1f} MB); median of {a.repeats}; {os.cpu_count()} CPUs, "
            f"load average {load:.1f} (speed-ups need idle cores); store setup {setup_s:.0f} s"
        )
        print(table(rows, ["run", "seconds", "cpu_s", "samples_per_s", "ratio", "cpu_ratio"]))
        print(
            f"speed-up 2 vs 1 workers: {speedup:.2f}x (pairs: {', '.join(f'{x:.2f}' for x in pair_speedups)}; "
            f"goal >= 1.8x); 1 worker at {t_floor / res[1]:.0%} "
            f"of the floor (goal >= 50%; CPU: {c_floor / cpu[1]:.0%})"
        )
        write_json(
            "drivevqa" if a.preset == "realistic" else f"drivevqa-{a.preset}",
            {
                "preset": a.preset,
                "rows": rows,
                "samples": n_samples,
                "qa_rows": manifest["counts"]["total"],
                "images": n_images,
                "image_mb": round(n_bytes / 1e6, 2),
                "image_size": [w, h],
                "duration_s": duration_s,
                "speedup_2w": speedup,
                "speedup_2w_pairs": [round(x, 3) for x in pair_speedups],
                "load_average_1min_before": round(load0, 2),
                "floor_fraction_1w": t_floor / res[1],
                "floor_cpu_fraction_1w": c_floor / cpu[1],
                "logs": n_logs,
                "data": kind,
                "repeats": a.repeats,
                "cpus": os.cpu_count(),
                "load_average_1min": round(load, 2),
                "ms_per_sample_1w": 1000 * res[1] / n_samples,
                "ms_per_sample_2w": 1000 * res[2] / n_samples,
                "ms_per_sample_floor": 1000 * t_floor / n_samples,
                "cpu_ms_per_sample_1w": 1000 * cpu[1] / n_samples,
                "cpu_ms_per_sample_2w": 1000 * cpu[2] / n_samples,
                "cpu_ms_per_sample_floor": 1000 * c_floor / n_samples,
            },
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
