"""``vlmp run``: synth/ingest -> samples -> CAI-Gate labels -> DriveVQA -> ReasoningVQA ->
planner cache -> train -> exports -> cards -> report.

Orchestration only: every stage calls the package that owns its logic, through the executors of
:mod:`pipelines.executors` for per-log work. Each stage's output is ``runs/<stage>/<hash>/``
(see :mod:`pipelines.stages`): a rerun skips complete stages, resumes interrupted ones.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivecore.config import to_dict
from drivecore.errors import DriveCoreError
from drivecore.hashing import fingerprint
from pipelines.config import PipelineConfig, list_presets, load_pipeline_config
from pipelines.executors import LocalExecutor, RayExecutor, TaskOutcome, create_executor
from pipelines.stages import StageResult, run_stage

log = logging.getLogger("vlmp")

STAGE_ORDER = (
    "synth",
    "ingest",
    "samples",
    "caigate",
    "drivevqa",
    "reasoningvqa",
    "planner_cache",
    "train",
    "exports",
    "cards",
    "report",
)
CODE_VERSION = "pipeline-1"
# stages before ``train``: when one of them has work to do, the training processes warm up
WARMS_TRAINING = frozenset({"ingest", "samples", "caigate", "drivevqa", "reasoningvqa", "planner_cache"})


@dataclass
class RunState:
    cfg: PipelineConfig
    executor: LocalExecutor | RayExecutor
    force: set[str]
    quiet: bool
    results: dict[str, StageResult] = field(default_factory=dict)
    failures: list[dict[str, str]] = field(default_factory=list)

    @property
    def parallel(self) -> bool:
        """With ``workers >= 2`` independent stages run side by side and training uses two
        processes; with one worker everything runs in this process, one stage after another."""
        return self.cfg.workers >= 2

    def warm_training(self) -> None:
        """Start the training processes' forkserver in the background (torch imports while the
        dataset stages leave a core idle), when this run will train in parallel."""
        if self.parallel and self.cfg.train.enabled and self.cfg.datasets.planner_cache:
            from pipelines.train_stage import start_training_processes

            start_training_processes()

    def in_stage_order(self) -> None:
        """Results and failures in the pipeline's order, whatever order overlapping stages
        finished in (the report lists them; a sequential run already has this order)."""
        self.results = {k: self.results[k] for k in STAGE_ORDER if k in self.results}
        rank = {k: i for i, k in enumerate(STAGE_ORDER)}
        self.failures.sort(key=lambda f: rank.get(f["stage"], len(rank)))

    def mapper(self, stage: str) -> Callable[[Callable[[Any], Any], list[Any]], list[Any]]:
        """The per-log map for product builders: failures are recorded (the run goes on) and come
        back as ``None`` so the builder leaves that log out."""

        def run(fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            cols = (
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
            )
            with Progress(*cols, disable=self.quiet) as bar:
                task = bar.add_task(
                    f"{stage}: {getattr(fn, '__name__', 'task').strip('_')}", total=len(items)
                )
                outcomes = self.executor.map(fn, items, on_done=lambda _o: bar.advance(task))
            out = []
            for o in outcomes:
                if not o.ok:
                    self.failures.append(
                        {"stage": stage, "item": _describe(o.item), "error": o.error.splitlines()[0]}
                    )
                    log.warning("%s: %s failed: %s", stage, _describe(o.item), o.error.splitlines()[0])
                out.append(o.result if o.ok else None)
            return out

        return run


def _with_progress(
    st: RunState,
    label: str,
    fn: Callable[[Any], Any],
    items: list[Any],
    on_done: Callable[[TaskOutcome], None] | None = None,
) -> list[TaskOutcome]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*cols, disable=st.quiet) as bar:
        task = bar.add_task(label, total=len(items))

        def done(o: TaskOutcome) -> None:
            bar.advance(task)
            if on_done:
                on_done(o)

        return st.executor.map(fn, items, on_done=done)


def _describe(item: Any) -> str:
    if isinstance(item, tuple | list) and item:
        return (
            _describe(item[0])
            if not isinstance(item[0], str)
            else Path(item[0]).name
            if "/" in item[0]
            else item[0]
        )
    return str(item)


# --------------------------------------------------------------------------------------------
# Per-item tasks (top level: picklable for process pools and Ray)
# --------------------------------------------------------------------------------------------


def _synth_task(args: tuple[dict[str, Any], int, str]) -> str:
    """Simulate, render and store one synthetic log (skipped when a previous run stored it)."""
    synth_cfg, index, store_dir = args
    from drivecore.config import from_dict
    from drivecore.synth.config import SynthConfig
    from drivecore.synth.generate import build_log

    log_id = _synth_done(store_dir, index)
    if log_id is not None:
        return log_id
    res, lg, _, _ = build_log(from_dict(SynthConfig, synth_cfg), index)
    _write_synth_log(store_dir, index, lg, res.sidecar)
    return str(lg.meta.log_id)


# The split synth stage (``workers >= 2`` or Ray): one log is ~10 % simulation and ~85 % camera
# rendering, and the demo has few logs of uneven length, so per-log tasks leave workers idle. The
# stage runs instead (1) one simulation task per log, pickled under ``work/<log>/``, (2) as soon
# as a log is simulated, rendering tasks of ``SYNTH_CHUNK_FRAMES`` camera frames each (a frame
# depends only on the log and its own time), its short last range last, writing their JPEGs
# beside it, and (3) one task per log that joins its frames in time order and writes the store
# and sidecar: the bytes of the per-log task. Every file is written atomically, so a killed stage
# resumes from the files that exist.
SYNTH_CHUNK_FRAMES = 24  # ~1.5 s of rendering for the 8-camera rig: an idle tail of < 1 s

# the last simulation result a task loaded, so that this worker's next frames of the same log skip
# the load (and reuse the renderer's prepared scene of it); per thread, as single-item maps run in
# the stage's own threads
_SIM_LOCAL = threading.local()


def _sim_cache() -> dict[str, Any]:
    if not hasattr(_SIM_LOCAL, "cache"):
        _SIM_LOCAL.cache = {}
    cache: dict[str, Any] = _SIM_LOCAL.cache
    return cache


def _synth_done(store_dir: str, index: int) -> str | None:
    """The id of log ``index`` when a previous run stored it completely, else ``None``."""
    from drivecore.store import SceneStore

    done = Path(store_dir).parent / "done" / f"{index:05d}.txt"
    if done.exists():
        log_id = done.read_text().strip()
        if SceneStore(store_dir).has(log_id):
            return log_id
    return None


def _synth_work(store_dir: str, index: int) -> Path:
    return Path(store_dir).parent / "work" / f"{index:05d}"


def _load_sim(path: Path) -> Any:
    import pickle

    res = _sim_cache().get(str(path))
    if res is None:
        with open(path, "rb") as f:
            # written by this stage's own simulation task, inside this run's folder
            res = pickle.load(f)  # noqa: S301
        _remember_sim(path, res)
    return res


def _remember_sim(path: Path, res: Any) -> None:
    """Keep only this simulation in the thread's cache (one log's result is tens of MB)."""
    cache = _sim_cache()
    cache.clear()
    cache[str(path)] = res


def _synth_sim_task(args: tuple[dict[str, Any], int, str]) -> int:
    """Simulate log ``index`` (kept from an interrupted run when its pickle exists); returns its
    number of camera frames."""
    import pickle

    from drivecore.atomic_io import atomic_write_bytes
    from drivecore.config import from_dict
    from drivecore.synth.config import SynthConfig
    from drivecore.synth.generate import camera_frame_count
    from drivecore.synth.world import simulate_log

    synth_cfg, index, store_dir = args
    cfg = from_dict(SynthConfig, synth_cfg)
    path = _synth_work(store_dir, index) / "sim.pkl"
    if path.exists():
        res = _load_sim(path)
    else:
        res = simulate_log(cfg, index)
        atomic_write_bytes(path, pickle.dumps(res, protocol=pickle.HIGHEST_PROTOCOL))
        _remember_sim(path, res)  # this worker may get the log's first frames next
    return camera_frame_count(res, cfg)


def _frames_path(store_dir: str, index: int, k0: int, k1: int) -> Path:
    return _synth_work(store_dir, index) / f"frames-{k0:05d}-{k1:05d}.pkl"


def _synth_render_task(args: tuple[dict[str, Any], int, str, int, int]) -> str:
    """Render camera frames ``k0 <= k < k1`` of a simulated log into a file beside its pickle."""
    import pickle

    from drivecore.atomic_io import atomic_write_bytes
    from drivecore.config import from_dict
    from drivecore.synth.config import SynthConfig
    from drivecore.synth.generate import render_images

    synth_cfg, index, store_dir, k0, k1 = args
    out = _frames_path(store_dir, index, k0, k1)
    if not out.exists():
        res = _load_sim(_synth_work(store_dir, index) / "sim.pkl")
        _, images, _ = render_images(res, from_dict(SynthConfig, synth_cfg), frames=(k0, k1))
        atomic_write_bytes(out, pickle.dumps(images, protocol=pickle.HIGHEST_PROTOCOL))
    return str(out)


def _synth_store_task(args: tuple[dict[str, Any], int, str, list[tuple[int, int]]]) -> str:
    """Join a log's rendered frame ranges, tag it and write it to the store with its sidecar."""
    import pickle
    import shutil

    from drivecore.config import from_dict
    from drivecore.synth.config import SynthConfig
    from drivecore.synth.generate import assemble_log, synth_cameras

    synth_cfg, index, store_dir, ranges = args
    log_id = _synth_done(store_dir, index)
    if log_id is None:
        work = _synth_work(store_dir, index)
        res = _load_sim(work / "sim.pkl")
        images: dict[tuple[str, int], bytes] = {}
        for k0, k1 in ranges:
            with open(_frames_path(store_dir, index, k0, k1), "rb") as f:
                images.update(pickle.load(f))  # noqa: S301 (this stage's own render task)
        lg = assemble_log(res, synth_cameras(from_dict(SynthConfig, synth_cfg)), images)
        _write_synth_log(store_dir, index, lg, res.sidecar)
        log_id = lg.meta.log_id
        _sim_cache().pop(str(work / "sim.pkl"), None)
        shutil.rmtree(work, ignore_errors=True)
    return log_id


def _write_synth_log(store_dir: str, index: int, lg: Any, sidecar: dict[str, Any]) -> None:
    """The store, then the sidecar, then the ``done`` marker (what a rerun checks)."""
    from drivecore.atomic_io import atomic_write_json, atomic_write_text
    from drivecore.store import SceneStore

    SceneStore(store_dir).write(lg)
    atomic_write_json(Path(store_dir).parent / "sidecars" / f"{lg.meta.log_id}.hidden.json", sidecar)
    atomic_write_text(Path(store_dir).parent / "done" / f"{index:05d}.txt", lg.meta.log_id)


def _ingest_task(args: tuple[str, str, dict[str, Any]]) -> list[dict[str, Any]]:
    path, store_dir, opts = args
    from drivecore.config import from_dict
    from drivecore.ingest import IngestOptions, create_source, detect_source
    from drivecore.store import SceneStore

    options = from_dict(IngestOptions, {k: v for k, v in opts.items() if k != "format"})
    fmt = opts.get("format", "auto")
    src = detect_source(Path(path)) if fmt == "auto" else create_source(fmt)
    return [r.to_dict() for r in src.ingest(Path(path), SceneStore(store_dir), options)]


# --------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------


def _stage(
    st: RunState, name: str, inputs: Any, config: Any, body: Callable[[Path], dict[str, Any]]
) -> StageResult:
    t0 = time.perf_counter()
    n_before = len(st.failures)

    def wrapped(folder: Path) -> dict[str, Any]:
        if name in WARMS_TRAINING:
            st.warm_training()
        summary = body(folder)
        # kept, so a skipped rerun still reports them; by name, as stages may run side by side
        summary["failures"] = [f for f in st.failures[n_before:] if f["stage"] == name]
        return summary

    res = run_stage(
        Path(st.cfg.runs_dir), name, inputs, config, CODE_VERSION, wrapped, force=name in st.force
    )
    if res.skipped:
        st.failures.extend(res.summary.get("failures", []))
    st.results[name] = res
    if not st.quiet:
        status = "skipped (complete)" if res.skipped else f"done in {time.perf_counter() - t0:.1f} s"
        print(f"[vlmp] {name:<14} {status}  -> {res.folder}")
    return res


def _synth_per_log(st: RunState, synth_cfg: dict[str, Any], store: str) -> dict[int, str]:
    """One task per log: simulate, render, store. Returns {log index: first error line}."""
    items = [(synth_cfg, i, store) for i in range(int(synth_cfg["n_logs"]))]
    outcomes = _with_progress(st, "synth: simulate + render", _synth_task, items)
    return {o.item[1]: o.error.splitlines()[0] for o in outcomes if not o.ok}


def _synth_split(st: RunState, synth_cfg: dict[str, Any], store: str) -> dict[int, str]:
    """Simulation, frame-range rendering and store tasks (see ``SYNTH_CHUNK_FRAMES``); the logs a
    previous run stored are skipped. Returns {log index: first error line}.

    A log's frames are queued as soon as its simulation ends (one thread per log runs its render
    and store maps on the shared executor), behind the simulations still queued: no worker waits
    for the slowest simulation. The frames are queued longest range first."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    errors: dict[int, str] = {}
    lock = threading.Lock()
    todo = [i for i in range(int(synth_cfg["n_logs"])) if _synth_done(store, i) is None]
    threads: list[threading.Thread] = []
    left = {"sims": len(todo), "chunks": 0, "total": len(todo)}

    def failed(outcomes: list[TaskOutcome]) -> None:
        with lock:
            for o in outcomes:
                if not o.ok:
                    errors.setdefault(o.item[1], o.error.splitlines()[0])

    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*cols, disable=st.quiet) as bar:
        task = bar.add_task("synth: simulate + render", total=len(todo))

        def chunk_done(_o: TaskOutcome) -> None:
            bar.advance(task)
            with lock:
                left["chunks"] -= 1
                idle = left["sims"] == 0 and left["chunks"] < st.cfg.workers
            if idle:  # the last frames leave a worker idle: a core for the training processes' imports
                st.warm_training()

        def render_and_store(i: int, ranges: list[tuple[int, int]]) -> None:
            chunks = sorted(((synth_cfg, i, store, k0, k1) for k0, k1 in ranges), key=lambda c: c[3] - c[4])
            try:
                failed(st.executor.map(_synth_render_task, chunks, on_done=chunk_done))
                if i not in errors:
                    # logs with no new frames still go through it: it finishes an interrupted write
                    item = (synth_cfg, i, store, ranges)
                    failed(st.executor.map(_synth_store_task, [item], on_done=lambda _o: bar.advance(task)))
            except Exception as e:  # e.g. the executor itself failed: this log fails, the others go on
                with lock:
                    errors.setdefault(i, f"{type(e).__name__}: {e}")

        def simulated(o: TaskOutcome) -> None:
            bar.advance(task)
            with lock:
                left["sims"] -= 1
            if not o.ok:
                failed([o])
                return
            i, n = o.item[1], int(o.result)
            ranges = [(k, min(k + SYNTH_CHUNK_FRAMES, n)) for k in range(0, n, SYNTH_CHUNK_FRAMES)]
            with lock:
                left["chunks"] += len(ranges)
                left["total"] += len(ranges) + 1  # its frame ranges and its store task
                bar.update(task, total=left["total"])
            t = threading.Thread(target=render_and_store, args=(i, ranges), name=f"vlmp-synth-{i}")
            t.start()
            threads.append(t)

        try:
            st.executor.map(_synth_sim_task, [(synth_cfg, i, store) for i in todo], on_done=simulated)
        finally:
            for t in threads:
                t.join()
    return errors


def synth_config_dict(cfg: PipelineConfig) -> dict[str, Any]:
    """The :class:`drivecore.synth.config.SynthConfig` fields of a run (what the synth tasks get)."""
    s = cfg.synth
    return {
        "seed": cfg.seed,
        "n_logs": s.logs,
        "duration_s": s.duration_s,
        "cameras": s.cameras,
        "image_width": s.image_width,
        "image_height": s.image_height,
        "camera_hz": s.camera_hz,
        "hide_lights": s.hide_lights,
        "hide_obstacles": s.hide_obstacles,
        "traffic_density": s.traffic_density,
    }


def stage_synth(st: RunState) -> StageResult:
    synth_cfg = synth_config_dict(st.cfg)

    def body(folder: Path) -> dict[str, Any]:
        store = folder / "store"
        store.mkdir(parents=True, exist_ok=True)
        from drivecore.store import SceneStore

        done = set(SceneStore(store).log_ids())
        if st.cfg.workers >= 2 or st.executor.name != "local":
            errors = _synth_split(st, synth_cfg, str(store))
        else:  # one worker: per-log tasks in this process, nothing to balance
            errors = _synth_per_log(st, synth_cfg, str(store))
        for index in sorted(errors):
            st.failures.append({"stage": "synth", "item": f"log {index}", "error": errors[index]})
        import shutil

        shutil.rmtree(folder / "work", ignore_errors=True)  # what logs that failed left
        logs = SceneStore(store).log_ids()
        if not logs:
            raise DriveCoreError("synth produced no logs: " + "; ".join(errors[i] for i in sorted(errors)))
        return {"store": str(store), "logs": logs, "resumed_logs": sorted(done), "failed": len(errors)}

    return _stage(st, "synth", {"synth": synth_cfg}, synth_cfg, body)


def stage_ingest(st: RunState) -> StageResult:
    ing = st.cfg.ingest
    files: list[Path] = []
    for s in ing.sources:
        p = Path(s)
        if not p.exists():
            raise DriveCoreError(f"{p}: no such file or folder")
        if p.is_dir() and not _is_log_folder(p):
            files.extend(sorted(q for q in p.iterdir() if not q.name.startswith(".") and not _is_sidecar(q)))
        else:
            files.append(p)
    inputs = [fingerprint(f) for f in files]
    opts = {k: v for k, v in asdict(ing).items() if k not in ("sources", "filter")}
    if ing.filter:
        opts["scenario_filter"] = {"preset": ing.filter}

    def body(folder: Path) -> dict[str, Any]:
        store = folder / "store"
        store.mkdir(parents=True, exist_ok=True)
        items = [(str(f), str(store), opts) for f in files]
        outcomes: list[TaskOutcome] = _with_progress(st, "ingest", _ingest_task, items)
        reports, bad = [], []
        for o in outcomes:
            if o.ok:
                reports.extend(o.result)
            else:
                bad.append({"file": o.item[0], "error": o.error.splitlines()[0]})
                st.failures.append({"stage": "ingest", "item": o.item[0], "error": o.error.splitlines()[0]})
        from drivecore.store import SceneStore

        if not SceneStore(store).log_ids():
            raise DriveCoreError(
                "no log could be ingested: " + "; ".join(f"{b['file']}: {b['error']}" for b in bad)
            )
        return {
            "store": str(store),
            "logs": SceneStore(store).log_ids(),
            "reports": reports,
            "bad_files": bad,
        }

    return _stage(st, "ingest", inputs, opts, body)


SIDECAR_SUFFIXES = (".hidden.json", ".osm", ".json", ".yaml", ".yml", ".txt", ".md")


def _is_sidecar(p: Path) -> bool:
    """Files that sit beside recordings (maps, ground-truth sidecars, notes), not logs themselves."""
    return p.is_file() and p.name.endswith(SIDECAR_SUFFIXES)


def _is_log_folder(p: Path) -> bool:
    """A folder that is one log itself (a rosbag2 dir, a scene store, an AV2 log)."""
    return (
        (p / "metadata.yaml").exists()
        or (p / "manifest.json").exists()
        or (p / "city_SE3_egovehicle.feather").exists()
        or any((c / "manifest.json").exists() for c in p.iterdir() if c.is_dir())
    )


def stage_samples(st: RunState, store: Path, upstream: str) -> StageResult:
    stride = st.cfg.datasets.stride_s

    def body(folder: Path) -> dict[str, Any]:
        from drivecore.atomic_io import atomic_write_json
        from drivecore.samples import SampleConfig, sample_times
        from drivecore.store import SceneStore

        index = {r.log_id: sample_times(r, SampleConfig(stride_s=stride)) for r in SceneStore(store)}
        atomic_write_json(folder / "samples.json", index)
        return {
            "logs": len(index),
            "samples": sum(len(v) for v in index.values()),
            "index": str(folder / "samples.json"),
        }

    return _stage(st, "samples", upstream, {"stride_s": stride}, body)


def stage_caigate(st: RunState, store: Path, upstream: str) -> StageResult:
    from drivecore.complexity_labels import LabelConfig, build_labels

    cfg = LabelConfig(stride_s=st.cfg.datasets.stride_s, seed=st.cfg.seed)

    def body(folder: Path) -> dict[str, Any]:
        m = build_labels([store], folder / "dataset", cfg, progress=not st.quiet)
        return {
            "dataset": str(folder / "dataset"),
            "counts": m["counts"],
            "cut_points": m["card"].get("statistics", {}).get("cut_points"),
        }

    return _stage(st, "caigate", upstream, to_dict(cfg), body)


def stage_drivevqa(st: RunState, store: Path, upstream: str, labels: Path | None) -> StageResult:
    from drivecore.config import from_dict
    from drivevqa.build import build
    from drivevqa.generate import DriveVQAConfig

    opts = {"seed": st.cfg.seed, "stride_s": st.cfg.datasets.stride_s, **st.cfg.datasets.drivevqa_options}
    cfg = from_dict(DriveVQAConfig, opts)

    def body(folder: Path) -> dict[str, Any]:
        m = build(
            [store],
            folder / "dataset",
            cfg,
            progress=False,  # the mapper shows the per-log progress
            mapper=st.mapper("drivevqa"),
            complexity_labels=labels,
        )
        return {"dataset": str(folder / "dataset"), "counts": m["counts"]}

    return _stage(st, "drivevqa", [upstream, str(labels)], to_dict(cfg), body)


def stage_reasoningvqa(st: RunState, store: Path, upstream: str, labels: Path | None) -> StageResult:
    from drivecore.config import from_dict
    from drivecore.shards import read_manifest
    from reasoningvqa.annotate import AnnotateConfig, annotate

    opts = {"seed": st.cfg.seed, "stride_s": st.cfg.datasets.stride_s, **st.cfg.datasets.reasoningvqa_options}
    cfg = from_dict(AnnotateConfig, opts)

    def body(folder: Path) -> dict[str, Any]:
        # the annotator runs its own bounded concurrency (LLM calls are I/O-bound), not per-log tasks
        kw: dict[str, Any] = {
            "progress": not st.quiet,
            "cache_dir": folder / "reply-cache",
            "complexity_labels": labels,
        }
        rep = annotate([store], folder / "dataset", cfg, **kw)
        m = read_manifest(folder / "dataset")
        return {"dataset": str(folder / "dataset"), "counts": m["counts"], "annotate": _plain(rep)}

    return _stage(st, "reasoningvqa", [upstream, str(labels)], cfg.content(), body)


def _plain(obj: Any) -> Any:
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: _plain(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj if isinstance(obj, str | int | float | bool) or obj is None else str(obj)


def stage_planner_cache(st: RunState, store: Path, upstream: str, labels: Path | None) -> StageResult:
    from planner.cache import CacheConfig, build_cache

    cfg = CacheConfig(stride_s=st.cfg.datasets.stride_s)

    def body(folder: Path) -> dict[str, Any]:
        m = build_cache(
            [store],
            folder / "dataset",
            cfg,
            progress=not st.quiet,
            mapper=st.mapper("planner_cache"),
            complexity_labels=labels,
        )
        return {"dataset": str(folder / "dataset"), "counts": m["counts"]}

    return _stage(st, "planner_cache", [upstream, str(labels)], to_dict(cfg), body)


def stage_train(
    st: RunState,
    cache: Path,
    drivevqa: Path | None,
    reasoning: Path | None,
    upstream: list[str],
    on_last_stage: Callable[[], None] | None = None,
) -> StageResult:
    from pipelines.train_stage import train_demo

    t = st.cfg.train

    def body(folder: Path) -> dict[str, Any]:
        return train_demo(
            cache,
            drivevqa,
            reasoning,
            folder,
            variant=t.variant,
            stage0_steps=t.stage0_steps,
            stage3_steps=t.stage3_steps,
            batch_size=t.batch_size,
            seed=st.cfg.seed,
            workers=st.cfg.workers,
            on_last_stage=on_last_stage,
        )

    return _stage(st, "train", upstream, asdict(t), body)


def stage_exports(st: RunState, datasets: dict[str, Path], upstream: list[str]) -> StageResult:
    from drivecore.shards import export_llava, export_webdataset

    def body(folder: Path) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, ds in datasets.items():
            if name not in ("drivevqa", "reasoningvqa"):
                continue
            llava = export_llava(ds, folder / name / "llava")
            wds = export_webdataset(ds, folder / name / "wds")
            out[name] = {
                "llava": str(llava) if llava else str(folder / name / "llava"),
                "webdataset": str(wds) if wds else str(folder / name / "wds"),
            }
        return out

    return _stage(st, "exports", upstream, {"exports": sorted(datasets)}, body)


def stage_cards(st: RunState, datasets: dict[str, Path], upstream: list[str]) -> StageResult:
    from drivecore.cards import write_card

    cards_root = Path(st.cfg.cards_root)

    def body(folder: Path) -> dict[str, Any]:
        return {name: str(write_card(ds, cards_root)) for name, ds in sorted(datasets.items())}

    return _stage(st, "cards", upstream, {"cards_root": str(cards_root)}, body)


def stage_report(st: RunState, datasets: dict[str, Path], upstream: list[str]) -> StageResult:
    from pipelines.report import write_report

    def body(folder: Path) -> dict[str, Any]:
        paths = write_report(folder, st, datasets)
        return {k: str(v) for k, v in paths.items()}

    # failures and stage results are part of what the report shows, so they are part of its hash
    inputs = [upstream, st.failures, {k: v.summary for k, v in st.results.items() if k != "report"}]
    return _stage(st, "report", inputs, {"report": 1}, body)


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def run(cfg: PipelineConfig, force: Sequence[str] = (), quiet: bool = False) -> RunState:
    unknown = set(force) - set(STAGE_ORDER)
    if unknown:
        raise DriveCoreError(
            f"--force: unknown stage(s) {sorted(unknown)}; stages are {', '.join(STAGE_ORDER)}"
        )
    executor = create_executor(cfg.executor, cfg.workers, cfg.ray_address, cfg.retries)
    st = RunState(cfg, executor, set(force), quiet)
    # with workers >= 2, stages that do not depend on each other overlap: ReasoningVQA (its own
    # threads, in this process) beside DriveVQA and the planner cache (the worker pool); exports
    # and cards beside training (its own processes). Every stage's inputs, hash and outputs are
    # those of the sequential order, which one worker keeps.
    side = cf.ThreadPoolExecutor(1, thread_name_prefix="vlmp-stage") if st.parallel else None
    try:
        src = stage_ingest(st) if cfg.ingest.sources else stage_synth(st)
        store = Path(src.summary["store"])
        up = src.folder.name
        samples = stage_samples(st, store, up)
        datasets: dict[str, Path] = {}
        labels = None
        d = cfg.datasets
        if d.caigate:
            labels = Path(stage_caigate(st, store, up).summary["dataset"])
            datasets["caigate-labels"] = labels
        rvqa: cf.Future[StageResult] | None = None
        if d.reasoningvqa and side is not None:
            rvqa = side.submit(stage_reasoningvqa, st, store, up, labels)
        dv = stage_drivevqa(st, store, up, labels) if d.drivevqa else None
        if rvqa is None and d.reasoningvqa:
            rvqa_res = stage_reasoningvqa(st, store, up, labels)
        cache = stage_planner_cache(st, store, up, labels) if d.planner_cache else None
        if rvqa is not None:
            rvqa_res = rvqa.result()
        # the sequential order of the datasets, whichever finished first
        if dv is not None:
            datasets["drivevqa"] = Path(dv.summary["dataset"])
        if d.reasoningvqa:
            datasets["reasoningvqa"] = Path(rvqa_res.summary["dataset"])
        if cache is not None:
            datasets["planner-cache"] = Path(cache.summary["dataset"])
        st.in_stage_order()
        ups = sorted(st.results[k].folder.name for k in st.results)
        train: cf.Future[StageResult] | None = None
        if cfg.train.enabled and "planner-cache" in datasets:
            args = (
                st,
                datasets["planner-cache"],
                datasets.get("drivevqa"),
                datasets.get("reasoningvqa"),
                ups,
            )
            if side is not None:
                last_stage = threading.Event()
                train = side.submit(stage_train, *args, on_last_stage=last_stage.set)
                # exports and cards wait for the core that the two training processes free when
                # only stage 3 is left (or for the stage's end: skipped, failed)
                train.add_done_callback(lambda _: last_stage.set())
                last_stage.wait()
            else:
                stage_train(*args)
        if d.exports:
            stage_exports(st, datasets, ups)
        stage_cards(st, datasets, ups)
        if train is not None:
            if cfg.report and not train.done():
                from pipelines.report import render_dataset_figures

                # while stage 3 leaves a core free: the report's dataset figures (matplotlib's
                # import included; drawn from the datasets alone, the report writes these bytes)
                render_dataset_figures(st, datasets)
            train.result()
        st.in_stage_order()
        if cfg.report:
            stage_report(st, datasets, sorted(st.results[k].folder.name for k in st.results))
        del samples
    finally:
        if side is not None:
            side.shutdown(wait=True, cancel_futures=True)
        executor.shutdown()
    return st


def run_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="vlmp run", description="run the whole pipeline from a preset")
    p.add_argument("--preset", default=None, help=f"one of: {', '.join(list_presets())}")
    p.add_argument("--config", default=None, help="a pipeline YAML file instead of a preset")
    p.add_argument("--source", action="append", default=[], help="a log file/folder to ingest (repeatable)")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--executor", choices=("local", "ray"), default=None)
    p.add_argument("--address", default=None, help="a Ray cluster address")
    p.add_argument("--runs-dir", default=None)
    p.add_argument("--force", action="append", default=[], help="redo one stage (repeatable)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("overrides", nargs="*", help="config overrides like synth.logs=8")
    a = p.parse_args(list(argv))
    over = list(a.overrides)
    if a.workers is not None:
        over.append(f"workers={a.workers}")
    if a.executor:
        over.append(f"executor={a.executor}")
    if a.address:
        over.append(f"ray_address={a.address}")
    if a.runs_dir:
        over.append(f"runs_dir={a.runs_dir}")
    if a.source:
        over.append("ingest.sources=" + json.dumps(a.source))
    cfg = load_pipeline_config(a.preset or (None if a.config else "demo"), a.config, over)
    runs = Path(cfg.runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(runs / "vlmp.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    if a.quiet:
        logging.getLogger().setLevel(logging.WARNING)
    t0 = time.perf_counter()
    st = run(cfg, a.force, a.quiet)
    if not a.quiet:
        rep = st.results.get("report")
        print(f"[vlmp] finished in {time.perf_counter() - t0:.1f} s; {len(st.failures)} failure(s)")
        if rep:
            print(f"[vlmp] report: {rep.summary.get('markdown')}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(sys.argv[1:]))
