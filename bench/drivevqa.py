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

The floor (the goal's baseline) is what any build of this dataset must do with the store:
read what the build reads from it, through the same :class:`LogReader` API the build uses,
and copy the image bytes. Per log: ``meta.json`` (meta, cameras, route), the ego, agent, map
and scenario-tag tables, and the image index (``images.parquet``); then every image the build
puts into the dataset (the exact (log, camera, t_ns) set of the built dataset's image shards)
is read with the store's fastest path, the gathered read (:meth:`LogReader.read_images`: reads
straight into one buffer, one per run of images adjacent in the file), and written out to one file in a temp folder (no
fsync: the fastest write there is; a new file each time, the previous one deleted untimed, as
the build's output folder is). Traffic lights are left out because the build does not
read them (``drivecore.behavior`` never touches them), so the floor reads no more than a
build has to. A build cannot do less than this: its answers come from those tables, and a
dataset that passes its images through holds a copy of every image's bytes. The map is read
through the same process-wide cache as the build's (:attr:`LogReader.map`: the logs of one town
read its files once, the others get a copy), and every timed run, floor and builds alike,
starts with that cache and the map indexes empty (:func:`cold_maps`), as a CLI build does.

A third reference row, "shard write", is the build's write phase alone: the same rows and
images, from the build's own describe and selection (done untimed), written by the same
function (:func:`drivevqa.build.write_log_rows`) and merged, checked first to give the very
shards of the build (same sha256). It is what the dataset contract of :mod:`drivecore.shards`
adds to the floor, whatever the describe phase costs: Parquet encoding of rows and images, the
sha256 of every file for the manifest, and the fsyncs of a crash-safe write. The last line
of the report puts the two goals together: 1 worker within 2x the floor and 2 workers 1.8x
faster than that need a build of at most busy * 2 * floor / 1.8 CPU seconds, busy being the
cores a 2-worker build can keep busy (2 here; a 2-worker build does at least the 1-worker
build's work); it gives the shard write's and the
build's CPU against that budget, and the most a second worker can gain given the cores the
1-worker build already keeps busy (its encoding and hashing run on a second thread).

The two narrower floors of earlier runs are kept beside it as reference rows, so old figures
stay comparable: "reads only" opens the image index and reads the used images into memory
(the floor of the runs before this one; 0.030 s for the realistic preset, where the build was
at ~3% of it), and "reads + log tables" adds the log tables to it (without the write). The
floor before those opened ``images.bin`` once per image (``LogReader.image_bytes``) and read
every sample time's images, ~4x slower than "reads only".
"""

from __future__ import annotations

import argparse
import contextlib
import json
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
from drivecore.mapquery import clear_map_indexes  # noqa: E402
from drivecore.samples import SampleConfig, sample_times  # noqa: E402
from drivecore.store import LogReader, SceneStore, clear_map_cache, open_logs  # noqa: E402
from drivevqa.build import _phase1_here, _shared_images, _writer, build, write_log_rows  # noqa: E402
from drivevqa.generate import DriveVQAConfig, select  # noqa: E402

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


def floor(
    store: Path,
    used: dict[str, list[tuple[str, int]]],
    tables: bool = True,
    sink: Path | None = None,
) -> int:
    """The floor: per log, read what a build reads from the store (``tables``: meta, cameras,
    route, ego, agents, map, tags; always the image index) and the bytes of every image the
    build uses (one gathered read per log), written to the file ``sink`` when given. Returns the
    number of image bytes read. ``tables=False, sink=None`` is the older, reads-only floor."""
    n = 0
    with contextlib.ExitStack() as stack:
        out = stack.enter_context(open(sink, "wb")) if sink is not None else None
        for r in SceneStore(store):
            if tables:
                _ = (r.meta, r.cameras, r.route, r.ego, r.agents, r.map, r.tags)
            keys = used.get(r.log_id, [])
            _ = r.image_rows  # the index (the build needs it for offsets and ids too)
            data, _ = r.read_images(keys)
            if out is not None:
                out.write(memoryview(data))
            n += len(data)
    return n


def cold_maps() -> None:
    """Forget the maps and map indexes this process kept from earlier runs (untimed, before
    every timed run): each run then reads and indexes a town's map once, as a CLI build (one
    process) does, and as the pool worker of a 2-worker build (a fresh process) does anyway.
    Kept warm, they would spare the floor and the 1-worker build that work in every repeat
    after the first, but not the worker, which made the 2-worker build look slower than it is."""
    clear_map_cache()
    clear_map_indexes()


WritePlan = list[tuple[Path, list[dict[str, object]], list[str]]]


def write_plan(store: Path, dataset: Path, cfg: DriveVQAConfig) -> tuple[WritePlan, dict[str, object]]:
    """What the build's write phase gets, per log in log-id order (untimed, for
    :func:`write_floor`): (log folder, its selected rows in the build's order, the image ids an
    earlier log's part stores), from the build's own describe and selection; and the rows'
    provenance (as in the built ``dataset``, less the per-log fingerprint)."""
    readers = sorted(open_logs(store), key=lambda r: r.log_id)
    cands = [_phase1_here(r, cfg) for r in readers]
    selected, _ = select(cands, cfg)
    by_log: dict[str, list[dict[str, object]]] = {}
    for r in selected:
        by_log.setdefault(str(r["log_id"]), []).append(r)
    shared = _shared_images(readers, by_log, {c.log_id: c.image_ids for c in cands})
    first = sorted(dataset.glob("*.parquet"))[0]
    prov = json.loads(pq.read_table(first, columns=["provenance"]).column(0)[0].as_py())
    prov.pop("log_fingerprint")
    plan = [(r.folder, by_log.get(r.log_id, []), shared.get(r.log_id, [])) for r in readers]
    return plan, prov


def write_floor(
    plan: WritePlan, prov: dict[str, object], out: Path, cfg: DriveVQAConfig, cameras: list[str], source: Path
) -> None:
    """The build's write phase alone: the same rows and images written by the same function
    (:func:`drivevqa.build.write_log_rows`, one worker, seals deferred as in the build), then
    merged into shards and a manifest; no describe, no selection. What any generator of this
    dataset has to do once it knows its rows: Arrow and Parquet encoding of rows and images, the
    sha256 of every file for the manifest, and the fsyncs that make the dataset durable. Each
    log is opened afresh, so its image index is read here (the build reads it while describing)."""
    writer = _writer(out, cfg, [str(source)], cameras)
    with writer.deferred_commits():
        for folder, rows, shared in plan:
            if rows:
                write_log_rows(writer, LogReader(folder), rows, cfg, prov, shared)  # type: ignore[arg-type]
    writer.finalize()


def same_shards(a: dict[str, object], b: dict[str, object]) -> bool:
    """Whether two manifests list the same row and image shards (paths, rows, sha256)."""

    def key(m: dict[str, object]) -> list[tuple[object, ...]]:
        return [
            (s["path"], s["rows"], s["sha256"])
            for k in ("shards", "image_shards")
            for s in m[k]  # type: ignore[attr-defined]
        ]

    return key(a) == key(b)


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


def timed(
    fn: Callable[[], object], repeats: int, setup: Callable[[], object] | None = None
) -> tuple[float, float, list[float]]:
    """Median wall seconds, median CPU seconds (all processes), and the wall times. ``setup``
    runs before each repeat, untimed."""
    walls, cpus = [], []
    for _ in range(repeats):
        if setup is not None:
            setup()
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
        sink = tmp / "floor-images.bin"
        n_bytes = floor(store, used, sink=sink)

        # a new file each time, as the build writes new files: the previous copy is deleted
        # untimed (as the build's output folder is), not truncated inside the timed write
        def floor_setup() -> None:
            sink.unlink(missing_ok=True)
            cold_maps()

        t_floor, c_floor, _ = timed(lambda: floor(store, used, sink=sink), a.repeats, setup=floor_setup)
        rows = [
            {
                "run": "floor (store tables + index, images read and written)",
                "seconds": t_floor,
                "cpu_s": c_floor,
                "samples_per_s": n_samples / t_floor,
                "ratio": 1.0,
                "cpu_ratio": 1.0,
            }
        ]
        # the narrower floors of earlier runs, for comparison with their figures
        t_reads, c_reads, _ = timed(lambda: floor(store, used, tables=False), a.repeats, setup=cold_maps)
        t_tab, c_tab, _ = timed(lambda: floor(store, used), a.repeats, setup=cold_maps)
        for label, t, c in (
            ("reference: index + image reads only (old floor)", t_reads, c_reads),
            ("reference: log tables + index + image reads", t_tab, c_tab),
        ):
            rows.append(
                {
                    "run": label,
                    "seconds": t,
                    "cpu_s": c,
                    "samples_per_s": n_samples / t,
                    "ratio": t_floor / t,
                    "cpu_ratio": c_floor / c,
                }
            )
        # the shard write alone, checked to write the very shards of the build first
        cold_maps()
        plan, prov = write_plan(store, tmp / "warm", cfg)
        cams = list(manifest["cameras"])
        wf_out = tmp / "write-floor"
        write_floor(plan, prov, wf_out, cfg, cams, store)
        if not same_shards(json.loads((wf_out / "manifest.json").read_text()), manifest):
            raise SystemExit(
                "the shard-write floor did not write the build's shards: its figure would mislead"
            )

        def write_setup() -> None:
            shutil.rmtree(wf_out, ignore_errors=True)
            cold_maps()

        t_write, c_write, _ = timed(
            lambda: write_floor(plan, prov, wf_out, cfg, cams, store), a.repeats, setup=write_setup
        )
        rows.append(
            {
                "run": "reference: shard write of the built rows + images (no describe)",
                "seconds": t_write,
                "cpu_s": c_write,
                "samples_per_s": n_samples / t_write,
                "ratio": t_floor / t_write,
                "cpu_ratio": c_floor / c_write,
            }
        )
        # 1 and 2 workers alternate, so both see the same (shared-machine) load over the run
        walls: dict[int, list[float]] = {1: [], 2: []}
        cpus: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(a.repeats):
            for wk in (1, 2):
                out = tmp / f"out-{wk}"
                shutil.rmtree(out, ignore_errors=True)
                cold_maps()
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
            f"of the floor (goal >= 50%; CPU: {c_floor / cpu[1]:.0%}); "
            f"{t_reads / res[1]:.0%} of the old reads-only floor"
        )
        # Both goals at once: 1 worker within 2x the floor's wall time, and 2 workers 1.8x faster
        # than that, need a 2-worker build of at most busy * (2 * floor) / 1.8 CPU seconds, where
        # busy is the most cores it can keep busy (the CPUs, or two copies of the 1-worker
        # build's threads); a 2-worker build does at least the 1-worker build's work.
        cores_1w = cpu[1] / res[1]
        n_cpus = os.cpu_count() or 1
        busy = min(n_cpus, 2 * cores_1w)
        cpu_budget = busy * 2 * t_floor / 1.8
        # two workers split the work in two, and on n CPUs run at most n / cores_1w copies of a
        # 1-worker build's load at once
        max_speedup = min(2.0, n_cpus / cores_1w)
        print(
            f"both goals need a build of <= {cpu_budget:.3f} CPU s ({busy:.2f} cores x 2 x floor / 1.8); the shard write "
            f"alone uses {c_write:.3f} CPU s ({c_write / cpu_budget:.0%} of it), the 1-worker build "
            f"{cpu[1]:.3f} ({cpu[1] / cpu_budget:.0%}); the 1-worker build keeps {cores_1w:.2f} cores busy, "
            f"so 2 workers on {n_cpus} CPUs can be at most {max_speedup:.2f}x faster"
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
                "floor_definition": "store tables + image index read, used images read and written to one file",
                "reads_only_floor_fraction_1w": t_reads / res[1],
                "write_floor_fraction_1w": t_write / res[1],
                "write_floor_cpu_s": c_write,
                "cpu_budget_both_goals_s": cpu_budget,
                "cores_busy_1w": cores_1w,
                "max_speedup_2w_from_cores": max_speedup,
                "reads_only_floor_cpu_fraction_1w": c_reads / cpu[1],
                "ms_per_sample_reads_only_floor": 1000 * t_reads / n_samples,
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
