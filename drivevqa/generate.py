"""QA generation: per-log candidates, then a global, deterministic balancing selection.

Generation runs in three phases so that any number of workers gives the same bytes:

1. ``log_candidates`` (per log, parallel): sample times -> descriptions -> for each sample a
   random permutation of the tasks it supports, the first ``tasks_per_sample`` of them rendered
   as QA with a seeded paraphrase; near-duplicates within the log removed; a per-log cap.
2. ``select`` (once): caps per meta-action and per task, applied in a seeded hash order.
3. ``write_log_rows`` (per log, parallel): the selected rows with their multi-view images into
   the dataset writer's per-log part.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivecore.behavior.batch import SampleBatch
from drivecore.behavior.meta_actions import prefetch_lanes
from drivecore.errors import DriveCoreError
from drivecore.hashing import rng_for, sha256_hex, stable_id
from drivecore.mapquery import map_index
from drivecore.samples import SampleConfig, nearest_native_indices, sample_times
from drivecore.schema import rig_order
from drivevqa.describe import Description, describe
from drivevqa.templates import PAIR_TYPES, TASKS, Template, TemplateSet, load_templates, render

GENERATOR_VERSION = "drivevqa-1.0.0"


@dataclass(frozen=True)
class DriveVQAConfig:
    """DriveVQA generation settings. Shares are fractions of the final dataset."""

    seed: int = 0
    stride_s: float = 1.0
    tasks_per_sample: int = 3
    instruction_source: str = "gt"
    cameras: tuple[str, ...] = ()  # () = every camera the log has, in the rig's canonical order
    allow_missing_cameras: bool = False
    max_samples: int | None = None
    max_samples_per_log: int = 400
    max_share_per_meta_action: float = 0.35
    max_share_per_task: float = 0.3
    dedup: bool = True
    image_size: tuple[int, int] | None = None  # (width, height); None passes JPEG bytes through
    split_ratios: dict[str, float] = field(default_factory=lambda: {"train": 0.8, "val": 0.1, "test": 0.1})
    templates_path: str = ""
    # sample also where the 2 s history / 8 s future runs past the log's ends; the missing steps
    # are masked and templates needing an incomplete field are skipped (and counted)
    allow_padding: bool = False
    max_image_dt_s: float = 0.05  # an image belongs to a sample within this time (nuPlan's 50 ms)

    def __post_init__(self) -> None:
        if self.stride_s <= 0:
            raise ValueError("stride_s must be > 0")
        if self.tasks_per_sample < 1:
            raise ValueError("tasks_per_sample must be >= 1")
        if self.instruction_source not in ("gt", "route"):
            raise ValueError("instruction_source must be 'gt' or 'route'")
        for name in ("max_share_per_meta_action", "max_share_per_task"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"{name} must be in (0, 1]")
        if self.max_samples is not None and self.max_samples < 1:
            raise ValueError("max_samples must be >= 1")
        if not 0 < self.max_image_dt_s <= 1.0:
            raise ValueError("max_image_dt_s must be in (0, 1] seconds")
        if self.max_samples_per_log < 1:
            raise ValueError("max_samples_per_log must be >= 1")
        if abs(sum(self.split_ratios.values()) - 1.0) > 1e-6 or any(
            v < 0 for v in self.split_ratios.values()
        ):
            raise ValueError("split_ratios must be non-negative and sum to 1")


@dataclass
class LogCandidates:
    log_id: str
    rows: list[dict[str, Any]]
    counts: dict[str, int]
    # (camera, t_ns) -> content id (the store's image digest) of the candidates' images, from the store's index
    image_ids: dict[tuple[str, int], str] = field(default_factory=dict)


def camera_order(available: Sequence[str], wanted: Sequence[str]) -> list[str]:
    """The cameras to use, in a fixed order: the wanted list as given, or the log's cameras
    sorted by the nuPlan / nuScenes rig order (unknown names last, alphabetically)."""
    if wanted:
        return list(wanted)
    return rig_order(list(available))


KEYFRAMES_EXTRA = "drivevqa_keyframes_ns"


class _Fields(dict):  # type: ignore[type-arg]
    """Template fields: the description's (lazy) text plus rendered extras such as ``context``."""

    def __init__(self, text: Any) -> None:
        super().__init__()
        self._text = text

    def __missing__(self, key: str) -> str:
        value = self._text[key]
        self[key] = value
        return str(value)

    def __contains__(self, key: object) -> bool:
        return dict.__contains__(self, key) or key in self._text

    def get(self, key: str, default: Any = None) -> Any:  # type: ignore[override]
        return self[key] if key in self else default


def sample_times_for(reader: Any, cfg: DriveVQAConfig) -> list[int]:
    """The log's sample times: the ``stride_s`` grid, plus the keyframes a log with attached
    keyframe images lists (:mod:`drivevqa.keyframes`) that have a valid window."""
    sc = SampleConfig(stride_s=cfg.stride_s, allow_padding=cfg.allow_padding)
    times = set(sample_times(reader, sc))
    extra = (reader.meta.extra or {}).get(KEYFRAMES_EXTRA, "")
    if extra:
        ego_t = reader.ego.t_ns
        hist = 0 if cfg.allow_padding else int(round(sc.history_s * 1e9))
        fut = 0 if cfg.allow_padding else int(round(sc.future_s * 1e9))
        for k in (int(v) for v in str(extra).split(",") if v):
            if int(ego_t[0]) + hist <= k <= int(ego_t[-1]) - fut:
                times.add(k)
    return sorted(times)


def _tags_near_many(reader: Any, times: Sequence[int], window_ns: int = 500_000_000) -> list[list[str]]:
    """Per time in ``times``: the sorted, distinct types of the log's tags within ``window_ns``
    of it (inclusive), with the tags sorted by time once and each time's window found by two
    binary searches (not a scan of every tag)."""
    tags = sorted(((int(g.t_ns), g.type) for g in reader.tags), key=lambda g: g[0])
    if not tags:
        return [[] for _ in times]
    tag_t = [g[0] for g in tags]
    out = []
    for t in times:
        # |tag_t - t| <= window  <=>  t - window <= tag_t <= t + window (integers)
        lo = bisect_left(tag_t, int(t) - window_ns)
        hi = bisect_right(tag_t, int(t) + window_ns)
        out.append(sorted({tags[k][1] for k in range(lo, hi)}))
    return out


def log_candidates(reader: Any, cfg: DriveVQAConfig, templates: TemplateSet | None = None) -> LogCandidates:
    """Phase 1 for one log (a :class:`drivecore.store.LogReader`)."""
    ts = templates or load_templates(cfg.templates_path or None)
    counts: Counter[str] = Counter()
    times = sample_times_for(reader, cfg)
    counts["sample_times"] = len(times)
    if not times:
        counts["log_too_short"] = 1
        return LogCandidates(reader.log_id, [], dict(counts))
    have = [c.name for c in reader.cameras]
    cams = camera_order(have, cfg.cameras)
    missing_cams = [c for c in cams if c not in have]
    if missing_cams and not cfg.allow_missing_cameras:
        raise DriveCoreError(
            f"log {reader.log_id}: cameras {missing_cams} requested but the log has "
            f"{[c.name for c in reader.cameras]}; pass --allow-missing-cameras or choose --cameras"
        )
    cam_times = {c: np.asarray(reader.image_times(c), np.int64) for c in cams if c in have}
    # each camera's image nearest to every sample time, in one search per camera
    t_arr = np.asarray(times, np.int64)
    nearest = {c: _nearest_many(ct, t_arr) for c, ct in cam_times.items()}
    # the log's map index: shared with the logs of the same map this process described before
    # (the same content: the same answers), so a town's index is built once
    if not reader.map.is_empty:
        key = getattr(reader, "map_content_key", lambda: None)()  # a store reader's; else no key
        map_index(reader.map, key)
    # the current lanes the descriptions will ask for, in one batch (no result changes)
    prefetch_lanes(reader, times)
    # the behaviour facts of every sample time (waypoints, meta-actions, controls, the logged
    # instruction, the lead-vehicle candidates) computed for all of them at once: each the
    # very value of its per-sample function
    batch = SampleBatch(reader, times)
    rows: list[dict[str, Any]] = []
    seen: set[tuple[str, str, tuple[str, ...]]] = set()
    log_id = reader.log_id
    tags_at = _tags_near_many(reader, times)
    n_map_templates = sum(1 for tpl in ts.templates if tpl.map_required)
    # the fields any template needs, in first-use order: asked once per sample, not per template
    needed = list(dict.fromkeys(n for tpl in ts.templates for n in tpl.needs))
    plan = [(tpl, tpl.map_required, frozenset(tpl.needs)) for tpl in ts.templates]
    for k, t in enumerate(times):
        # images first: a sample without its images is never described (cheap, and the skip
        # counts below then only count samples that exist)
        images = _sample_images(int(t), k, cams, cfg, nearest)
        if images is None or (have and not images):
            counts["samples_missing_images"] += 1
            continue
        if not have:
            counts["samples_text_only"] += 1
        d = describe(reader, t, cfg.instruction_source, batch)
        # a template is usable when its map need is met and none of its fields is unavailable
        # (each field asked once for all templates)
        unavailable = {n for n in needed if not d.available(n)}
        usable = [
            tpl
            for tpl, map_required, needs in plan
            if (d.has_map or not map_required) and unavailable.isdisjoint(needs)
        ]
        counts["map_templates_skipped"] += 0 if d.has_map else n_map_templates
        if d.incomplete:
            counts["samples_padded"] += 1
            counts["incomplete_templates_skipped"] += sum(
                1 for tpl in ts.templates if any(n in d.incomplete for n in tpl.needs)
            )
        if not usable:
            counts["samples_without_tasks"] += 1
            continue
        key = f"{log_id}|{t}"
        rng = rng_for(cfg.seed, key, "tasks")
        # one template per task, then a random permutation over tasks (pairwise permutation)
        by_task: dict[str, list[Template]] = defaultdict(list)
        for tpl in usable:
            by_task[tpl.pair].append(tpl)
        tasks = sorted(by_task)
        order = rng.permutation(len(tasks))
        chosen = [tasks[i] for i in order[: cfg.tasks_per_sample]]
        tags = tags_at[k]
        # the fields read the description only: the same for every task of the sample (the
        # context once, the others as the templates first ask for them)
        fields = _Fields(d.text)
        fields["context"] = render(ts.context, _Fields(d.text))
        for task in chosen:
            options = by_task[task]
            tpl = options[int(rng.integers(len(options)))]
            qi = int(rng.integers(len(tpl.questions)))
            question = render(tpl.questions[qi], fields)
            answer = render(tpl.answer, fields)
            # the near-duplicate key: the template, its answer and the fields it was made from
            # (all strings; the key itself, where a hash of its JSON only named it)
            dedup_key = (tpl.id, answer, tuple(fields.get(n, "") for n in ("context", *tpl.needs)))
            if cfg.dedup and dedup_key in seen:
                counts["near_duplicates_removed"] += 1
                continue
            seen.add(dedup_key)
            rows.append(
                {
                    "sample_id": stable_id(log_id, str(t), tpl.id, length=20),
                    "log_id": log_id,
                    "t_ns": int(t),
                    "template_id": tpl.id,
                    "pair_type": tpl.pair,
                    "question": question,
                    "answer": answer,
                    "answer_format": tpl.answer_format,
                    "structured": _structured_answer(tpl, d),
                    "meta_action": d.meta_key,
                    "instruction_source": d.instruction_source_used,
                    "scenario_tags": tags,
                    "cameras": [c for c, _ in images],
                    "image_refs": [[c, int(it)] for c, it in images],
                    "complexity_grade": None,
                    "_order": sha256_hex(f"{cfg.seed}|{log_id}|{t}|{tpl.id}"),
                }
            )
    if len(rows) > cfg.max_samples_per_log:
        counts["per_log_cap_removed"] += len(rows) - cfg.max_samples_per_log
        rows = sorted(rows, key=lambda r: r["_order"])[: cfg.max_samples_per_log]
    counts["candidates"] = len(rows)
    return LogCandidates(reader.log_id, rows, dict(counts))


def _sample_images(
    t_ns: int, k: int, cams: Sequence[str], cfg: DriveVQAConfig, nearest: dict[str, list[int | None]]
) -> list[tuple[str, int]] | None:
    """(camera, image t_ns) for each camera in order; None if a required one has no image within
    ``max_image_dt_s`` of the sample time. ``nearest[camera][k]``: the camera's image nearest
    to sample ``k`` (:func:`_nearest_many`), ``t_ns`` that sample's time."""
    tol = int(round(cfg.max_image_dt_s * 1e9))
    out = []
    for cam in cams:
        near = nearest.get(cam)
        if near is None:
            continue  # allowed missing camera (checked by the caller)
        best = near[k]
        if best is None or abs(best - t_ns) > tol:
            if cfg.allow_missing_cameras:
                continue
            return None
        out.append((cam, best))
    return out


def _nearest_many(times: np.ndarray, query: np.ndarray) -> list[int | None]:
    """For each query time, the time in sorted ``times`` nearest to it (the earlier of two at
    the same distance); None for all when ``times`` is empty."""
    if not len(times):
        return [None] * len(query)
    return times[nearest_native_indices(times, query)].tolist()  # type: ignore[no-any-return]


def _structured_answer(tpl: Template, d: Description) -> dict[str, Any]:
    s = d.structured
    if tpl.answer_format == "waypoints":
        return {
            "format": "waypoints",
            "waypoints": s["future_waypoints"],
            "exact": d.exact_future,
        }
    if tpl.answer_format == "instruction":
        return {"format": "instruction", **s["instruction"]}
    if tpl.answer_format == "controls":
        return {"format": "controls", **s["controls"]}
    if tpl.answer_format == "choice":
        ma = s["meta_actions"]
        value = {
            "meta-speed-v1": ma["speed"],
            "meta-direction-v1": ma["direction"],
            "meta-lanechange-v1": ma["lane_change"],
        }.get(tpl.id, d.text.get(tpl.needs[0], ""))
        return {"format": "choice", "value": value, "choices": list(tpl.choices), "meta_actions": ma}
    if tpl.answer_format == "number":
        # the ego state's speed_mps, without the ego state's map and agent queries
        return {"format": "number", "value": d.speed_mps, "unit": "m/s"}
    return {"format": "text", "ego_state": s["ego_state"]}


def _cap(groups: dict[str, list[dict[str, Any]]], share: float) -> dict[str, int]:
    """Largest per-group limit L with L <= share * sum(min(n_g, L)); groups under L keep all."""
    sizes = {g: len(v) for g, v in groups.items()}
    if not sizes:
        return {}
    lo, hi = 0, max(sizes.values())
    while lo < hi:
        mid = (lo + hi + 1) // 2
        total = sum(min(n, mid) for n in sizes.values())
        if mid <= share * total + 1e-9:
            lo = mid
        else:
            hi = mid - 1
    limit = max(lo, 1)
    return {g: min(n, limit) for g, n in sizes.items()}


def select(
    candidates: Sequence[LogCandidates], cfg: DriveVQAConfig
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Phase 2: apply the meta-action and task caps (and ``max_samples``), deterministically."""
    rows = sorted((r for c in candidates for r in c.rows), key=lambda r: r["_order"])
    report: dict[str, Any] = {"candidates": len(rows)}
    for _ in range(4):  # the two caps interact; a few alternating passes settle them
        before = len(rows)
        for key, share in (
            ("meta_action", cfg.max_share_per_meta_action),
            ("pair_type", cfg.max_share_per_task),
        ):
            groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
            for r in rows:
                groups[r[key]].append(r)
            if len(groups) * share < 1.0:
                report[f"{key}_cap_unsatisfiable"] = sorted(groups)
                continue
            limits = _cap(groups, share)
            keep = {id(r) for g, rs in groups.items() for r in rs[: limits[g]]}
            rows = [r for r in rows if id(r) in keep]
        if len(rows) == before:
            break
    if cfg.max_samples is not None and len(rows) > cfg.max_samples:
        rows = rows[: cfg.max_samples]
    report["selected"] = len(rows)
    report["removed_by_caps"] = report["candidates"] - len(rows)
    return rows, report


def distributions(rows: Sequence[dict[str, Any]], splits: dict[str, str] | None = None) -> dict[str, Any]:
    """The final dataset's counts per task, template and meta-action (overall and per split when
    ``splits`` maps log ids to splits), and the answer histogram of each choice template."""
    answers: dict[str, Counter[str]] = defaultdict(Counter)
    for r in rows:
        if r["answer_format"] == "choice":
            answers[r["template_id"]][r["answer"]] += 1
    out: dict[str, Any] = {
        "pair_type": dict(sorted(Counter(r["pair_type"] for r in rows).items())),
        "template": dict(sorted(Counter(r["template_id"] for r in rows).items())),
        "meta_action": dict(sorted(Counter(r["meta_action"] for r in rows).items())),
        "instruction_source": dict(sorted(Counter(r["instruction_source"] for r in rows).items())),
        "answers_by_template": {t: dict(c.most_common()) for t, c in sorted(answers.items())},
        # flat "template=answer" counts (read by pipelines.report)
        "choice_answers": dict(
            sorted(
                Counter(
                    f"{r['template_id']}={r['answer']}" for r in rows if r["answer_format"] == "choice"
                ).items()
            )
        ),
    }
    if splits is not None:
        per: dict[str, dict[str, int]] = defaultdict(dict)
        for (sp, task), n in sorted(
            Counter((splits.get(r["log_id"], "?"), r["pair_type"]) for r in rows).items()
        ):
            per[sp][task] = n
        out["pair_type_by_split"] = dict(per)
    return out


def text_only_prior(rows: Sequence[dict[str, Any]], splits: dict[str, str]) -> dict[str, Any]:
    """Accuracy of always answering each template's most common TRAIN answer, on held-out rows.

    Driving VQA is often answerable without looking at the images; this is the floor a model
    must beat to show it uses them."""
    train: dict[str, Counter[str]] = defaultdict(Counter)
    for r in rows:
        if splits.get(r["log_id"]) == "train":
            train[r["template_id"]][r["answer"]] += 1
    per: dict[str, dict[str, float]] = {}
    hits = total = 0
    for tid in sorted({r["template_id"] for r in rows}):
        held = [r for r in rows if r["template_id"] == tid and splits.get(r["log_id"]) != "train"]
        if not held:
            continue
        guess = train[tid].most_common(1)[0][0] if train[tid] else ""
        h = sum(1 for r in held if r["answer"] == guess)
        per[tid] = {"accuracy": round(h / len(held), 4), "n": len(held)}
        hits += h
        total += len(held)
    return {"overall_accuracy": round(hits / total, 4) if total else None, "n": total, "per_template": per}


__all__ = [
    "GENERATOR_VERSION",
    "PAIR_TYPES",
    "TASKS",
    "DriveVQAConfig",
    "LogCandidates",
    "camera_order",
    "distributions",
    "log_candidates",
    "select",
    "text_only_prior",
]
