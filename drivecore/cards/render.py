"""Render a dataset's card (see :mod:`drivecore.cards`)."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from drivecore.atomic_io import atomic_write_text
from drivecore.parquet_io import read_small_parquet
from drivecore.shards.layout import CARD, read_manifest

_TOP_ANSWERS = 10
_MAX_CELL = 60


def _size_category(n: int) -> str:
    bounds = [(1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")]
    for b, label in bounds:
        if n < b:
            return label
    if n < 10_000_000:
        return "1M<n<10M"
    if n < 100_000_000:
        return "10M<n<100M"
    return "100M<n<1B" if n < 1_000_000_000 else "n>1B"


def _cell(v: Any) -> str:
    s = str(v).replace("|", "\\|").replace("\n", " ")
    return s if len(s) <= _MAX_CELL else s[: _MAX_CELL - 3] + "..."


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _pct(n: int, total: int) -> str:
    return f"{100.0 * n / total:.1f}%" if total else "-"


STAT_COLUMNS = ("task", "answer", "complexity_grade")


def shard_counts(table: Any) -> dict[str, Any]:
    """The card's counts of one sample shard (a pyarrow table with any of :data:`STAT_COLUMNS`):
    ``{"answers": {task: {answer: n}}, "complexity": {grade: n}}`` (JSON-able, so a writer can
    keep them with the shard's record)."""
    names = set(table.column_names)
    answers: dict[str, dict[str, int]] = {}
    complexity: dict[str, int] = {}
    if "answer" in names:
        tasks = table.column("task").to_pylist() if "task" in names else ["all"] * table.num_rows
        for task, ans in zip(tasks, table.column("answer").to_pylist()):
            d = answers.setdefault(str(task), {})
            d[str(ans)] = d.get(str(ans), 0) + 1
    if "complexity_grade" in names:
        for g in table.column("complexity_grade").to_pylist():
            complexity[str(g)] = complexity.get(str(g), 0) + 1
    return {"answers": answers, "complexity": complexity}


def dataset_statistics(
    dataset_dir: str | Path,
    manifest: Mapping[str, Any] | None = None,
    *,
    shard_stats: Sequence[Mapping[str, Any] | None] | None = None,
    image_cameras: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """Numbers computed from the shards: answer distributions (per task when a ``task`` column
    exists), the complexity histogram (``complexity_grade``), images per camera, per split.

    A writer that has just built the shards may pass what it counted on the way instead of
    having them read back: ``shard_stats`` (:func:`shard_counts` of each sample shard, in the
    manifest's order; None where unknown) and ``image_cameras`` (images per camera)."""
    root = Path(dataset_dir)
    m = manifest if manifest is not None else read_manifest(root)
    names = {c["name"] for c in m["columns"]["schema"]}
    want = [c for c in STAT_COLUMNS if c in names]
    answers: dict[str, dict[str, int]] = {}
    complexity: dict[str, dict[str, int]] = {}
    for i, rec in enumerate(m["shards"]):
        if not want:
            break
        known = shard_stats[i] if shard_stats is not None and i < len(shard_stats) else None
        if known is None:
            # a few columns of each shard (this runs serially at the end of every build)
            known = shard_counts(read_small_parquet(root / rec["path"], columns=want))
        for task, hist in known["answers"].items():
            d = answers.setdefault(task, {})
            for ans, n in hist.items():
                d[ans] = d.get(ans, 0) + n
        if "complexity_grade" in want:
            d = complexity.setdefault(rec["split"], {})
            for g, n in known["complexity"].items():
                d[g] = d.get(g, 0) + n
    cameras: dict[str, int] = dict(image_cameras or {})
    if image_cameras is None:
        for rec in m.get("image_shards", []):
            for cam in read_small_parquet(root / rec["path"], columns=["camera"]).column(0).to_pylist():
                cameras[cam] = cameras.get(cam, 0) + 1
    return {
        "answers": {
            k: dict(sorted(v.items(), key=lambda kv: (-kv[1], kv[0]))) for k, v in sorted(answers.items())
        },
        "complexity": {s: dict(sorted(v.items())) for s, v in complexity.items()},
        "images_per_camera": {c: cameras.get(c, 0) for c in m["cameras"]},
    }


_LICENSE_ID = re.compile(r"^[a-z0-9][a-z0-9.+-]*$")


_Dumper: Any = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # libyaml when installed: same text, faster


def _yaml(obj: Any, sort_keys: bool) -> str:
    return yaml.dump(obj, Dumper=_Dumper, sort_keys=sort_keys, allow_unicode=True)


def _license_fields(text: str) -> dict[str, str]:
    """Hugging Face wants a licence identifier; free text ("same as the source logs") becomes
    ``license: other`` with the text as ``license_name``."""
    key = text.strip().lower()
    if _LICENSE_ID.match(key):
        return {"license": key}
    return {"license": "other", "license_name": text.strip()}


def _front_matter(m: Mapping[str, Any], card: Mapping[str, Any]) -> str:
    splits = [s for s in m["splits"]["names"] if m["counts"]["samples"].get(s, 0) > 0]
    sources = card.get("sources") or []
    fm: dict[str, Any] = {
        "pretty_name": card.get("pretty_name", m["name"]),
        **_license_fields(str(card.get("license", "other"))),
        "task_categories": list(card.get("task_categories", ["visual-question-answering"])),
        "annotations_creators": ["machine-generated"],
        "language": list(card.get("language", ["en"])),
        "size_categories": [_size_category(int(m["counts"]["total"]))],
        "source_datasets": list(
            card.get("source_datasets", [s.get("name", "") for s in sources] or ["original"])
        ),
        "tags": list(card.get("tags", ["autonomous-driving", "motion-planning", "multi-view"])),
        "configs": [
            {
                "config_name": "default",
                "data_files": [{"split": s, "path": f"{s}-*.parquet"} for s in splits],
            }
        ],
    }
    return "---\n" + _yaml(fm, sort_keys=False) + "---\n"


def _render_value(v: Any) -> str:
    if isinstance(v, Mapping):
        return _table(["key", "value"], [[k, v[k]] for k in v])
    if isinstance(v, list | tuple):
        return "\n".join(f"- {x}" for x in v)
    return str(v)


def _sections(spec: Any) -> list[tuple[str, Any]]:
    """Sections as (title, body): a mapping (in its order) or a list of [title, body] pairs."""
    if not spec:
        return []
    if isinstance(spec, Mapping):
        return [(str(k), v) for k, v in spec.items()]
    return [(str(t), b) for t, b in spec]


def render_card_from_manifest(
    dataset_dir: str | Path,
    manifest: Mapping[str, Any],
    extra_sections: Mapping[str, Any] | None = None,
    *,
    shard_stats: Sequence[Mapping[str, Any] | None] | None = None,
    image_cameras: Mapping[str, int] | None = None,
) -> str:
    """Render and write ``<dataset>/README.md`` from a manifest (used by the writer before it
    writes the manifest); returns the text. ``shard_stats``, ``image_cameras``: counts the
    writer already has (see :func:`dataset_statistics`); the same text as reading them."""
    root = Path(dataset_dir)
    m = manifest
    card: dict[str, Any] = dict(m.get("card") or {})
    stats = dataset_statistics(root, m, shard_stats=shard_stats, image_cameras=image_cameras)
    counts = m["counts"]
    total = int(counts["total"])
    split_names = list(m["splits"]["names"])
    parts: list[str] = [_front_matter(m, card)]
    parts.append(f"# {card.get('pretty_name', m['name'])} (version {m['version']})\n")
    parts.append(
        f"{total} samples from {sum(counts['logs'].values())} logs, {counts['images']} distinct camera images "
        f"({len(m['cameras'])} cameras: {', '.join(m['cameras'])}). Generated by "
        f"`{m['generator'].get('component', m['generator']['package'])}` "
        f"({m['generator']['package']} {m['generator']['version']}, git {m['generator']['git_sha'][:12]}), "
        f"config hash `{m['config_hash']}`.\n"
    )

    # -- Motivation
    parts.append("## Motivation\n")
    parts.append(
        str(
            card.get(
                "description",
                "Training and evaluation data for vision-language-guided motion planning in autonomous "
                "driving (after VLMPlanner, Tang et al. 2025), generated from driving logs by the "
                "vlmplanner-toolkit.",
            )
        )
        + "\n"
    )

    # -- Composition
    parts.append("## Composition\n")
    parts.append(
        "Samples and logs per split (splits are assigned per log, so no log appears in two splits):\n"
    )
    parts.append(
        _table(
            ["split", "samples", "share", "logs"],
            [
                [
                    s,
                    counts["samples"].get(s, 0),
                    _pct(counts["samples"].get(s, 0), total),
                    counts["logs"].get(s, 0),
                ]
                for s in split_names
            ]
            + [["total", total, _pct(total, total), sum(counts["logs"].values())]],
        )
        + "\n"
    )
    for col, per_split in counts.get("by", {}).items():
        values = sorted({v for d in per_split.values() for v in d})
        if not values:
            continue
        parts.append(f"Samples per `{col}`:\n")
        rows = []
        for v in values:
            row = [v] + [per_split.get(s, {}).get(v, 0) for s in split_names]
            row.append(sum(per_split.get(s, {}).get(v, 0) for s in split_names))
            rows.append(row)
        parts.append(_table([col, *split_names, "total"], rows) + "\n")
    if stats["answers"]:
        parts.append(f"Answer distributions (top {_TOP_ANSWERS} per task, all splits):\n")
        for task, dist in stats["answers"].items():
            n = sum(dist.values())
            top = list(dist.items())[:_TOP_ANSWERS]
            parts.append(f"- `{task}`: {n} answers, {len(dist)} distinct\n")
            parts.append(_table(["answer", "count", "share"], [[a, c, _pct(c, n)] for a, c in top]) + "\n")
    if stats["complexity"]:
        grades = sorted({g for d in stats["complexity"].values() for g in d})
        parts.append("Scene complexity (`complexity_grade`) histogram:\n")
        parts.append(
            _table(
                ["grade", *split_names],
                [[g] + [stats["complexity"].get(s, {}).get(g, 0) for s in split_names] for g in grades],
            )
            + "\n"
        )
    parts.append(
        "Images per camera (each encoded image stored once, content-addressed by their XXH3-128 digest):\n"
    )
    parts.append(_table(["camera", "images"], list(stats["images_per_camera"].items())) + "\n")
    cols = m["columns"]
    parts.append("Columns:\n")
    col_rows = []
    for c in cols["schema"]:
        kind = "json" if c["name"] in cols["json"] else ("tensor" if c["name"] in cols["tensors"] else "")
        if kind == "tensor":
            t = cols["tensors"][c["name"]]
            kind = f"tensor {t['dtype']}{list(t['shape'])}"
        col_rows.append([c["name"], c["type"], kind])
    parts.append(_table(["column", "arrow type", "kind"], col_rows) + "\n")
    for name, value in (card.get("statistics") or {}).items():
        parts.append(f"**{name}**:\n\n{_render_value(value)}\n")

    # -- Collection
    parts.append("## Collection process\n")
    src_rows = [
        [s.get("name", ""), s.get("license", "unknown"), s.get("url", "")] for s in card.get("sources") or []
    ]
    if src_rows:
        parts.append("Source datasets and their licences:\n")
        parts.append(_table(["source", "licence", "url"], src_rows) + "\n")
    if m.get("sources"):
        parts.append("Source files (fingerprints):\n")
        parts.append(
            _table(
                ["path", "bytes", "sha256"],
                [[Path(s["path"]).name, s["size"], s["sha256"][:16]] for s in m["sources"]],
            )
            + "\n"
        )
    parts.append(
        "Samples are generated deterministically from the logs (every random draw seeded by "
        "sha256(seed | key | purpose)); two runs with the same inputs and config give byte-identical shards.\n"
    )

    # -- Preprocessing
    salt = f"salt `{m['splits']['salt']}`" if m["splits"]["salt"] else "no salt"
    parts.append("## Preprocessing, cleaning and labelling\n")
    parts.append(
        "All labels are machine-generated from the logs (annotations_creators: machine-generated). "
        f"Split assignment: sha256 bucket of the log id ({salt}), ratios "
        + ", ".join(f"{s} {m['splits']['ratios'][s]:.3f}" for s in split_names)
        + ".\n"
    )
    parts.append("Generator config (resolved):\n")
    parts.append("```yaml\n" + (_yaml(m["config"], sort_keys=True) if m["config"] else "{}\n") + "```\n")

    # -- Uses
    parts.append("## Uses\n")
    parts.append(
        str(
            card.get(
                "uses",
                "Research on vision-language-guided motion planning and driving VQA. Not validated for "
                "deploying driving functions; answers are rule-generated and inherit the logs' perception errors.",
            )
        )
        + "\n"
    )
    if card.get("limitations"):
        parts.append(f"Limitations: {card['limitations']}\n")

    # -- Distribution
    parts.append("## Distribution\n")
    parts.append(
        f"Licence: `{str(card.get('license', 'other')).lower()}` (and the licences of the sources above). "
        f"Format: Parquet shards `{{split}}-{{index:05d}}.parquet` ({len(m['shards'])} sample shards, "
        f"{sum(r['bytes'] for r in m['shards'])} bytes) and an image store `images/` ({len(m['image_shards'])} "
        f"shards, {sum(r['bytes'] for r in m['image_shards'])} bytes); sha256 of every shard in `manifest.json`. "
        "Readable with pyarrow, DuckDB and Hugging Face `datasets`; exports to LLaVA JSON and WebDataset.\n"
    )

    # -- Maintenance
    parts.append("## Maintenance\n")
    parts.append(
        f"Regenerate with the same config (hash `{m['config_hash']}`) and toolkit git sha "
        f"`{m['generator']['git_sha']}` to reproduce these bytes; shard layout schema {m['schema_version']}. "
        "Report problems in the toolkit's issue tracker.\n"
    )

    for title, body in [*_sections(card.get("sections")), *_sections(extra_sections)]:
        parts.append(f"## {title}\n")
        parts.append(_render_value(body) + "\n")
    text = "\n".join(parts)
    atomic_write_text(root / CARD, text)
    os.chmod(root / CARD, 0o644)
    return text


def render_card(dataset_dir: str | Path, extra_sections: Mapping[str, Any] | None = None) -> str:
    """Render the card of a finished dataset, write ``<dataset>/README.md``, return the text."""
    return render_card_from_manifest(dataset_dir, read_manifest(dataset_dir), extra_sections)


def write_card(
    dataset_dir: str | Path, cards_root: str | Path, extra_sections: Mapping[str, Any] | None = None
) -> Path:
    """:func:`render_card`, and also write ``<cards_root>/<name>/<version>.md``; returns that path."""
    m = read_manifest(dataset_dir)
    text = render_card_from_manifest(dataset_dir, m, extra_sections)
    out = Path(cards_root) / m["name"] / f"{m['version']}.md"
    atomic_write_text(out, text)
    os.chmod(out, 0o644)
    return out
