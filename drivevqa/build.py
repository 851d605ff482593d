"""``drivevqa build``: scene stores (or raw logs, ingested on the way) -> a DriveVQA dataset."""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import logging
import multiprocessing as mp
import queue
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa

from drivecore.config import to_dict
from drivecore.errors import DriveCoreError
from drivecore.gc_freeze import frozen_heap
from drivecore.hashing import config_hash, sha256_hex
from drivecore.ingest import IngestOptions, detect_source
from drivecore.shards import DatasetWriter
from drivecore.store import LogReader, SceneStore, is_store, open_logs
from drivevqa.generate import (
    GENERATOR_VERSION,
    DriveVQAConfig,
    LogCandidates,
    camera_order,
    distributions,
    log_candidates,
    select,
    text_only_prior,
)
from drivevqa.templates import load_templates

log = logging.getLogger(__name__)

DATASET_NAME = "drivevqa"
DATASET_VERSION = "1.0.0"

ROW_SCHEMA = pa.schema(
    [
        ("t_ns", pa.int64()),
        ("template_id", pa.string()),
        ("pair_type", pa.string()),
        ("question", pa.string()),
        ("answer", pa.string()),
        ("answer_format", pa.string()),
        ("meta_action", pa.string()),
        ("instruction_source", pa.string()),
        ("scenario_tags", pa.list_(pa.string())),
        ("complexity_grade", pa.int32()),
    ]
)
JSON_COLUMNS = ["structured", "provenance"]


def resolve_sources(
    sources: Sequence[str | Path],
    work_dir: Path,
    options: IngestOptions | None = None,
    store_name: str = "ingested",
) -> list[LogReader]:
    """Readers for every log in ``sources``: scene stores are read in place, anything else is
    ingested (the ingest layer detects the format) into ``work_dir/<store_name>``."""
    readers: list[LogReader] = []
    opts = options or IngestOptions()
    for s in sources:
        p = Path(s)
        if not p.exists():
            raise DriveCoreError(f"{p}: no such file or folder")
        if is_store(p):
            readers.extend(open_logs(p))
            continue
        store = SceneStore(work_dir / store_name)
        src = detect_source(p)
        log.info("ingesting %s as %s", p, src.name)
        reports = src.ingest(p, store, opts)
        readers.extend(store.open(r.log_id) for r in reports)
    ids = [r.log_id for r in readers]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise DriveCoreError(f"the same log id appears in several sources: {dup}")
    return sorted(readers, key=lambda r: r.log_id)


def _phase1(args: tuple[str, DriveVQAConfig]) -> LogCandidates:
    folder, cfg = args
    return _describe_log(LogReader(Path(folder)), cfg)


def _phase1_here(reader: LogReader, cfg: DriveVQAConfig) -> LogCandidates:
    """Phase 1 of one log in this process (one worker): on a reader of its own, so the log's
    tables are freed with it, but the image index it read (and checked) is handed to
    ``reader``, which writes the log's images in phase 3 (read and checked once, not twice)."""
    fresh = LogReader(reader.folder)
    cands = _describe_log(fresh, cfg)
    # functools.cached_property keeps its value in the instance __dict__
    if "image_rows" in fresh.__dict__ and "image_rows" not in reader.__dict__:
        reader.__dict__["image_rows"] = fresh.__dict__["image_rows"]
        reader.image_index_checked = reader.image_index_checked or fresh.image_index_checked
    return cands


def _describe_log(reader: LogReader, cfg: DriveVQAConfig) -> LogCandidates:
    if "images.parquet" in reader.manifest.get("files", {}):
        reader.check_image_index()  # a clear error for an altered index, not a Parquet one
    cands = log_candidates(reader, cfg)
    if cfg.image_size is None and cands.rows:
        # the content ids of the images (the store's image digests), for _shared_images in the parent
        index = reader.image_rows
        refs = {(str(c), int(t)) for r in cands.rows for c, t in r["image_refs"]}
        cands.image_ids = {k: index[k][2] for k in sorted(refs)}
    return cands


def _image_bytes(reader: LogReader, cam: str, t_ns: int, size: tuple[int, int]) -> tuple[bytes, int, int]:
    """One image re-encoded at ``size`` (--image-size); pass-through images are added in one
    gathered read by :meth:`~drivecore.shards.writer.LogWriter.add_store_images` instead."""
    data = reader.image_bytes(cam, t_ns)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DriveCoreError(f"log {reader.log_id}: image {cam}@{t_ns} does not decode")
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise DriveCoreError(f"log {reader.log_id}: cannot re-encode image {cam}@{t_ns}")
    return enc.tobytes(), size[0], size[1]


def _writer(
    out: Path,
    cfg: DriveVQAConfig,
    sources: Sequence[str | Path],
    cameras: Sequence[str],
    overwrite: bool = False,
) -> DatasetWriter:
    return DatasetWriter(
        out,
        name=DATASET_NAME,
        version=DATASET_VERSION,
        config=to_dict(cfg),
        schema=ROW_SCHEMA,
        json_columns=JSON_COLUMNS,
        splits=dict(cfg.split_ratios),
        cameras=list(cameras),
        count_by=("pair_type", "meta_action", "template_id"),
        sources=[str(s) for s in sources],
        card={"license": "same as the source logs", "task_categories": ["visual-question-answering"]},
        component="drivevqa",
        overwrite=overwrite,
    )


def write_log_rows(
    writer: DatasetWriter,
    reader: LogReader,
    rows: Sequence[dict[str, Any]],
    cfg: DriveVQAConfig,
    provenance: dict[str, Any],
    shared: Sequence[str] = (),
) -> int:
    """Phase 3 for one log: rows + their images into the writer's per-log part. ``shared``:
    image ids an earlier log stores (:func:`_shared_images`), left out of this log's part."""
    cache: dict[tuple[str, int], str] = {}
    # the source fingerprint: the log's store manifest lists the sha256 of each of its files
    prov = {
        **provenance,
        "log_fingerprint": sha256_hex((Path(reader.folder) / "manifest.json").read_bytes())[:16],
    }
    with writer.log(reader.log_id) as lw:
        lw.stored_elsewhere(shared)
        if cfg.image_size is None:
            # pass-through: every image of the log in one gathered read, ids from the store's
            # checked image index (no second hash of the bytes)
            refs = list(dict.fromkeys((str(c), int(t)) for r in rows for c, t in r["image_refs"]))
            sizes = {c.name: (c.width, c.height) for c in reader.cameras}
            sizes.update({c: (0, 0) for c, _ in refs if c not in sizes})
            cache.update(zip(refs, lw.add_store_images(reader, refs, sizes)))
        for r in rows:
            ids = []
            for cam, t in r["image_refs"]:
                k = (cam, int(t))
                if k not in cache:  # resized images only: pass-through ones are all cached above
                    assert cfg.image_size is not None
                    data, w, h = _image_bytes(reader, cam, int(t), cfg.image_size)
                    cache[k] = lw.add_image(data, camera=cam, t_ns=int(t), width=w, height=h)
                ids.append(cache[k])
            row = {k: v for k, v in r.items() if k not in ("image_refs", "_order", "log_id")}
            row["image_ids"] = ids
            row["provenance"] = prov
            lw.add(row)
    return len(rows)


def _phase3(
    args: tuple[
        str, str, DriveVQAConfig, list[str], list[str], list[dict[str, Any]], dict[str, Any], list[str]
    ],
) -> int:
    out, folder, cfg, sources, cams, rows, prov, shared = args
    w = _writer(Path(out), cfg, sources, cams)
    return write_log_rows(w, LogReader(Path(folder)), rows, cfg, prov, shared)


def _phase3_handed_over(
    args: tuple[
        str, str, DriveVQAConfig, list[str], list[str], list[dict[str, Any]], dict[str, Any], list[str]
    ],
) -> list[dict[str, Any]]:
    """:func:`_phase3` in a pool worker that leaves the log's seal (the fsyncs of its image part
    and marker, :meth:`~drivecore.shards.DatasetWriter.seal_log`) to the parent: the worker
    goes on with its next log while the parent's thread waits for the disk."""
    out, folder, cfg, sources, cams, rows, prov, shared = args
    w = _writer(Path(out), cfg, sources, cams)
    with w.handed_over_commits() as pending:
        write_log_rows(w, LogReader(Path(folder)), rows, cfg, prov, shared)
    return pending


def _shared_images(
    readers: Sequence[LogReader],
    by_log: dict[str, list[dict[str, Any]]],
    known: dict[str, dict[tuple[str, int], str]],
) -> dict[str, list[str]]:
    """Per log, the ids of its selected rows' images that a log earlier in log-id order uses
    too (identical bytes: the same store digest). The dataset stores each image once, in the first
    log's image shard; telling each log up front lets its image part be final as written, so
    the merge links every part instead of rewriting the ones with a few repeated images.
    ``known``: per log, (camera, t_ns) -> id as phase 1 found them (else read from the index)."""
    seen: set[str] = set()
    out: dict[str, list[str]] = {}
    for r in sorted(readers, key=lambda r: r.log_id):
        rows = by_log.get(r.log_id, [])
        if not rows:
            continue
        refs = {(str(c), int(t)) for row in rows for c, t in row["image_refs"]}
        have = known.get(r.log_id, {})
        index = have if all(k in have for k in refs) else {k: v[2] for k, v in r.image_rows.items()}
        ids = {index[k] for k in refs}
        if ids & seen:
            out[r.log_id] = sorted(ids & seen)
        seen |= ids
    return out


def dataset_cameras(readers: Sequence[LogReader], cfg: DriveVQAConfig) -> list[str]:
    """The dataset's fixed camera order: the configured list, or every camera of the logs in
    rig order."""
    if cfg.cameras:
        return list(cfg.cameras)
    names = sorted({c.name for r in readers for c in r.cameras})
    return camera_order(names, ()) or ["CAM_F0"]


def _pool(workers: int) -> cf.ProcessPoolExecutor:
    """A process pool whose workers fork from a forkserver that has imported DriveVQA once
    (a clean single-threaded parent: no inherited locks or threads, unlike plain fork; and
    about a second cheaper per worker than spawn, which imports everything in every worker).
    The workers also use the allocator settings of short-lived processes (Arrow's system
    allocator, no numpy huge-page advice; :mod:`drivevqa._preload`): with the defaults, two fresh
    workers spent about 0.4 s of system time faulting in memory per realistic bench build, the
    reason two workers used more CPU than one. Falls back to spawn where there is no forkserver."""
    ctx: Any
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["drivevqa._preload"])
    else:
        ctx = mp.get_context("spawn")
    return cf.ProcessPoolExecutor(workers, mp_context=ctx)


@contextlib.contextmanager
def _released(pool: cf.ProcessPoolExecutor) -> Iterator[cf.ProcessPoolExecutor]:
    """The pool, shut down on exit: after a build that went through without waiting for its
    workers to exit (tearing down their heaps, ~15-20 ms, overlaps the merge instead of delaying
    it; every task is done by then); after an error, with the queued tasks cancelled and the
    running ones waited for, so no worker still writes into the output folder once the build
    has raised."""
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=False)


_HAND_OVERS_LOCK = threading.Lock()
# while builds with a pool run in this process: how many, and the interval the first one found
_HAND_OVERS = {"builds": 0, "saved_s": 0.0}


@contextlib.contextmanager
def _prompt_hand_overs(interval_s: float = 0.0005) -> Iterator[None]:
    """The interpreter's GIL switch interval lowered (from 5 ms) while this process shares the
    work with pool workers: the threads that pass results and the next items to and from the
    workers wait for the GIL while this process works on a local item, and each hand-over left
    a worker idle for up to one interval, several times per log. Measured on the 24-log bench,
    the worker's idle time between describe items roughly halved. The interval only changes how
    soon a waiting thread gets the GIL, never a result. It is process-wide: builds running at
    once (threads of one process) share one setting, and the last one to finish restores the
    interval the first one found."""
    with _HAND_OVERS_LOCK:
        if not _HAND_OVERS["builds"]:
            _HAND_OVERS["saved_s"] = sys.getswitchinterval()
            sys.setswitchinterval(min(_HAND_OVERS["saved_s"], interval_s))
        _HAND_OVERS["builds"] += 1
    try:
        yield
    finally:
        with _HAND_OVERS_LOCK:
            _HAND_OVERS["builds"] -= 1
            if not _HAND_OVERS["builds"]:
                sys.setswitchinterval(_HAND_OVERS["saved_s"])


def _map_shared(
    remote: Callable[[Any], Any],
    local: Callable[[int], Any],
    items: list[Any],
    pool: cf.Executor,
    n_remote: int,
    progress: Callable[[], None] | None,
    on_remote: Callable[[Any], None] | None = None,
    order: Sequence[int] | None = None,
    ahead: int = 2,
) -> list[Any]:
    """``remote(items[i])`` in the pool's ``n_remote`` workers and ``local(i)`` in this process,
    each taking the next item as soon as it is free; results in item order.

    With ``workers=N`` the caller is one of the N: the pool has N-1 worker processes. A fresh
    worker pays for its own heap (every page faulted in, the forkserver's pages copied as they
    are touched, torn down at the end): measured on the 24-log bench, a 2-worker build with two
    pool workers caused ~44k page faults and ~0.7 s more CPU than a 1-worker build (~11k), so
    two workers could not reach twice the speed of one; the caller's heap is already warm.

    One thread per remote slot keeps ``ahead`` items queued at its worker (one near the end) and
    waits for them (without the GIL). Why more than one: the result and the next hand-out pass through this
    process's threads, which wait for the GIL while this process works on a local item (up to
    the interpreter's 5 ms switch interval per hand-over, several per item); with one item
    queued, a worker sat idle ~10-15 ms between logs (~0.2 s of a 1.5 s bench build). With the
    next item already queued, it starts it as soon as it is done.

    ``order``: the hand-out order (a permutation of the item indices, costliest first, so the
    last items taken, which decide when both sides are done, are the short ones); item order
    by default. ``on_remote`` sees each remote result, in this thread. The first error (local
    or remote) stops the hand-out; items already running or queued at a worker are waited for,
    then it is raised."""
    res: list[Any] = [None] * len(items)
    seq = list(range(len(items))) if order is None else list(order)
    if sorted(seq) != list(range(len(items))):
        raise ValueError("order must be a permutation of the item indices")
    lock = threading.Lock()
    stop = threading.Event()
    nxt = [0]
    done: queue.SimpleQueue[tuple[int, Any, BaseException | None]] = queue.SimpleQueue()

    def take() -> int | None:
        with lock:
            if stop.is_set() or nxt[0] >= len(seq):
                return None
            nxt[0] += 1
            return seq[nxt[0] - 1]

    def depth() -> int:
        # near the end one item per worker: a worker's queued item may be the last one left,
        # and this process would wait for it instead of taking it itself
        with lock:
            return ahead if len(seq) - nxt[0] >= 2 * (n_remote + 1) else 1

    def feed() -> None:
        queued: collections.deque[tuple[int, cf.Future[Any]]] = collections.deque()
        i: int | None = None
        try:
            while True:
                while len(queued) < depth() and (i := take()) is not None:
                    queued.append((i, pool.submit(remote, items[i])))
                if not queued:
                    return
                i, fut = queued.popleft()
                done.put((i, fut.result(), None))
        except BaseException as e:  # raised by the caller's thread
            stop.set()
            done.put((-1 if i is None else i, None, e))
            for _, f in queued:  # already handed to a worker: waited for, results dropped
                if not f.cancel():
                    with contextlib.suppress(BaseException):
                        f.result()

    def drain() -> None:
        while True:
            try:
                i, r, err = done.get_nowait()
            except queue.Empty:
                return
            if err is not None:
                raise err
            res[i] = r
            if on_remote:
                on_remote(r)
            if progress:
                progress()

    feeders = [threading.Thread(target=feed, name=f"feed-{k}", daemon=True) for k in range(n_remote)]
    for t in feeders:
        t.start()
    try:
        while (i := take()) is not None:
            res[i] = local(i)
            if progress:
                progress()
            drain()
    except BaseException:
        stop.set()
        raise
    finally:
        for t in feeders:
            t.join()
    drain()
    return res


def _costliest_first(costs: Sequence[float]) -> list[int]:
    """Item indices by decreasing cost (ties in item order): the hand-out order of
    :func:`_map_shared`, so the shortest items come last and the two sides finish together."""
    return sorted(range(len(costs)), key=lambda i: -costs[i])


def _describe_cost(reader: LogReader) -> float:
    """A log's describe cost, roughly: the bytes of the tables it grows with (the ego track sets
    the sample times, the agents the lead-vehicle and scene queries), from the store manifest."""
    files = reader.manifest.get("files", {})
    return float(sum(files.get(f, {}).get("bytes", 0) for f in ("ego.parquet", "agents.parquet")))


@frozen_heap()  # the caller's heap out of the collector's sweeps during the build
def build(
    sources: Sequence[str | Path],
    out: str | Path,
    cfg: DriveVQAConfig,
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
    cards_root: str | Path | None = None,
    mapper: Callable[[Callable[[Any], Any], list[Any]], list[Any]] | None = None,
    complexity_labels: str | Path | None = None,
    images_from: Sequence[str | Path] = (),
    ingest_options: IngestOptions | None = None,
) -> dict[str, Any]:
    """Build the dataset; returns the manifest. Resumes an interrupted build of the same config.

    ``mapper(fn, items) -> results`` runs the per-log tasks (the pipelines' local or Ray
    executors); by default a process pool of ``workers``. Results never depend on it.
    ``images_from`` are keyframe sources (e.g. an mmdet3d nuScenes info with its JPEGs) whose
    images are attached to the pose-matching track log of ``sources`` (:mod:`drivevqa.keyframes`);
    ``ingest_options`` are passed to the ingest of raw sources (``trust_pickle`` ...)."""
    out = Path(out)
    work = out.parent / f".{out.name}-work"
    readers = resolve_sources(sources, work, ingest_options)
    if not readers:
        raise DriveCoreError("no logs found in the given sources")
    if images_from:
        from drivevqa.keyframes import attach_keyframe_images

        frames = resolve_sources(images_from, work, ingest_options, store_name="ingested-images")
        readers, _ = attach_keyframe_images(readers, frames, SceneStore(work / "with-images"))
        sources = [*sources, *images_from]
    templates = load_templates(cfg.templates_path or None)
    cams = dataset_cameras(readers, cfg)
    writer = _writer(out, cfg, [str(s) for s in sources], cams, overwrite=overwrite)
    prov = {
        "generator": GENERATOR_VERSION,
        "templates_version": templates.version,
        "templates_sha256": templates.sha256,
        "config_hash": config_hash(to_dict(cfg)),
    }

    from rich.progress import Progress

    with Progress(disable=not progress, transient=False) as bar, contextlib.ExitStack() as stack:
        # one pool for both parallel phases
        # this process is one of the workers (_map_shared): the pool has the others
        pool = None
        n_remote = min(workers, len(readers)) - 1
        if mapper is None and n_remote > 0:
            pool = stack.enter_context(_released(_pool(n_remote)))
            stack.enter_context(_prompt_hand_overs())
        t1 = bar.add_task("drivevqa: describe", total=len(readers))
        p1 = [(str(r.folder), cfg) for r in readers]
        if mapper is not None:
            cands = mapper(_phase1, p1)
        elif pool is None:
            cands = []
            for r in readers:
                cands.append(_phase1_here(r, cfg))
                bar.advance(t1)
        else:
            cands = _map_shared(
                _phase1,
                lambda i: _phase1_here(readers[i], cfg),
                p1,
                pool,
                n_remote,
                lambda: bar.advance(t1),
                order=_costliest_first([_describe_cost(r) for r in readers]),
            )
        # a mapper reports a log that failed as None: it is left out, the rest goes on
        failed = {r.log_id for r, c in zip(readers, cands) if c is None}
        cands = [c for c in cands if c is not None]
        readers = [r for r in readers if r.log_id not in failed]
        selected, sel_report = select(cands, cfg)
        if complexity_labels is not None:
            from drivecore.complexity_labels import grade_lookup

            grades = grade_lookup(complexity_labels)
            for r in selected:
                r["complexity_grade"] = grades.get((r["log_id"], int(r["t_ns"])))
        by_log: dict[str, list[dict[str, Any]]] = {}
        for r in selected:
            by_log.setdefault(r["log_id"], []).append(r)
        known = {c.log_id: c.image_ids for c in cands}
        shared = _shared_images(readers, by_log, known) if cfg.image_size is None else {}
        todo = [r for r in readers if not writer.has_log(r.log_id)]
        t3 = bar.add_task("drivevqa: write", total=len(todo))
        jobs = [
            (
                str(out),
                str(r.folder),
                cfg,
                [str(s) for s in sources],
                cams,
                by_log.get(r.log_id, []),
                prov,
                shared.get(r.log_id, []),
            )
            for r in todo
        ]
        if mapper is not None:
            mapper(_phase3, jobs)
        else:
            # a log's seal (the fsyncs of its image part and marker: waits for the disk) runs on
            # a thread of this process while the next log is written (here or in a worker); for
            # a log written here, so do its image part's encoding and hash (GIL-free work)
            with writer.deferred_commits():

                def write_here(i: int) -> int:
                    return write_log_rows(writer, todo[i], jobs[i][5], cfg, prov, jobs[i][7])

                if pool is None:
                    for i in range(len(todo)):
                        write_here(i)
                        bar.advance(t3)
                else:

                    def seal(pending: list[dict[str, Any]]) -> None:
                        for p in pending:
                            writer.seal_later(p)

                    _map_shared(
                        _phase3_handed_over,
                        write_here,
                        jobs,
                        pool,
                        n_remote,
                        lambda: bar.advance(t3),
                        seal,
                        order=_costliest_first([len(j[5]) for j in jobs]),
                    )
        if shared and any(not writer.has_log(r.log_id) for r in todo):
            # a mapper left failed logs out: a log that left its repeated images to one of them
            # is redone with the images it now has to store itself
            kept = [r for r in readers if writer.has_log(r.log_id)]
            now = _shared_images(kept, by_log, known)
            for r in kept:
                if r in todo and now.get(r.log_id, []) != shared.get(r.log_id, []):
                    writer.discard_log(r.log_id)
                    write_log_rows(writer, r, by_log.get(r.log_id, []), cfg, prov, now.get(r.log_id, []))
    splits = {r.log_id: writer.split_of(r.log_id) for r in readers}
    counts: dict[str, int] = {}
    for c in cands:
        for k, v in c.counts.items():
            counts[k] = counts.get(k, 0) + v
    stats = {
        "complexity_histogram": {
            str(g): sum(1 for r in selected if r["complexity_grade"] == g) for g in range(1, 6)
        },
        "distributions": distributions(selected, splits),
        "text_only_prior_baseline": text_only_prior(selected, splits),
        "generation_counts": dict(sorted(counts.items())),
        "selection": sel_report,
        "config": asdict(cfg),
    }
    manifest = writer.finalize(card={"statistics": stats, "sections": _card_sections(stats)})
    if cards_root is not None:
        from drivecore.cards import write_card

        write_card(out, cards_root)
    return manifest


def _card_sections(stats: dict[str, Any]) -> dict[str, str]:
    prior = stats["text_only_prior_baseline"]
    dist = stats["distributions"]
    lines = [
        "Templated QA on driving instructions, trajectories and control signals, combined by random",
        "pairwise permutation (all six ordered pairs), plus meta-action and ego-state questions,",
        "each with the multi-view camera images of the sample's timestamp. Answers are computed",
        "from the log by `drivecore.behavior` only.",
        "",
        "### Text-only prior baseline",
        "",
        "Accuracy of always giving the most common train answer of each template, on the held-out",
        "(val + test) rows; a model must beat this to show that it uses the images.",
        f"Overall: **{prior['overall_accuracy']}** over {prior['n']} rows.",
        "",
    ]
    if prior["per_template"]:
        lines += ["| template | accuracy | held-out rows |", "|---|---|---|"]
        lines += [f"| {t} | {v['accuracy']:.4f} | {v['n']} |" for t, v in prior["per_template"].items()]
        lines.append("")
    if dist.get("answers_by_template"):
        lines += ["### Final answer distributions of the choice templates", ""]
        lines += ["| template | answer | rows |", "|---|---|---|"]
        for t, hist in dist["answers_by_template"].items():
            lines += [f"| {t} | {k} | {n} |" for k, n in hist.items()]
        lines.append("")
    if dist.get("instruction_source"):
        src = ", ".join(f"{k}: {v}" for k, v in dist["instruction_source"].items())
        lines += [f"Instruction source of the QA text (rows): {src}. Both the gt and the route", ""]
        lines[-2] += " instruction are in every instruction answer's structured form."
    gen = stats.get("generation_counts") or {}
    if gen:
        lines += ["### Generation counts", "", "| count | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in gen.items()]
        sel = stats.get("selection") or {}
        lines += [f"| removed by meta-action / task caps | {sel.get('removed_by_caps', 0)} |"]
    return {"composition_notes": "\n".join(lines)}
