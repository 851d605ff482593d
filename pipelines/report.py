"""The run report: Markdown + HTML with matplotlib plots, from the datasets' manifests and rows.

Only presentation: every number comes from a manifest, a dataset row or a stage summary.
"""

from __future__ import annotations

import hashlib
import html
import io
import json
import textwrap
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivecore.atomic_io import atomic_write_text
from pipelines.stages import stage_seconds


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# PNG bytes of figures rendered ahead of the report (:func:`render_dataset_figures`), by a key of
# everything the figure is drawn from; the report takes them instead of drawing them again
_AHEAD: dict[str, bytes] = {}


def _write_ahead(path: Path, key: str, ahead: dict[str, bytes] | None) -> Path | None:
    """Write the figure ``path`` from the bytes rendered ahead under ``key`` (used once); None
    when there are none, or when this call itself renders ahead (``ahead`` given)."""
    png = _AHEAD.pop(key, None) if ahead is None else None
    if png is None:
        return None
    path.write_bytes(png)
    return path


def _emit(path: Path, key: str, render: Callable[[], bytes], ahead: dict[str, bytes] | None) -> Path:
    """Write the figure ``path``: the bytes rendered ahead under ``key`` if any, else render
    now. With ``ahead`` given, render into it instead and write nothing."""
    if ahead is not None:
        if key not in ahead:
            ahead[key] = render()
        return path
    done = _write_ahead(path, key, ahead)
    if done is None:
        path.write_bytes(render())
    return path


def _bar_png(title: str, data: dict[str, float], xlabel: str, rotate: bool) -> bytes:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=90)
    keys = list(data)
    ax.bar(range(len(keys)), [data[k] for k in keys], color="#4C72B0")
    ax.set_xticks(range(len(keys)))
    ax.set_xticklabels(keys, rotation=35 if rotate else 0, ha="right" if rotate else "center", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    fig.tight_layout()
    buf = io.BytesIO()
    # fixed metadata so the PNG bytes do not depend on the time of the run
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _bar(
    path: Path,
    title: str,
    data: dict[str, float],
    xlabel: str = "",
    rotate: bool = True,
    ahead: dict[str, bytes] | None = None,
) -> Path | None:
    if not data:
        return None
    key = json.dumps(["bar", path.name, title, list(data.items()), xlabel, rotate])
    return _emit(path, key, lambda: _bar_png(title, data, xlabel, rotate), ahead)


def _rows(ds_dir: Path, limit: int = 5000) -> list[dict[str, Any]]:
    from drivecore.errors import DriveCoreError
    from drivecore.shards import open_dataset, read_manifest

    m = read_manifest(ds_dir)
    out: list[dict[str, Any]] = []
    for split, n in m["counts"]["samples"].items():
        if not n:
            continue
        try:
            ds = open_dataset(ds_dir, split=split, verify=False)
        except DriveCoreError:
            continue
        for i in range(min(len(ds), limit - len(out))):
            out.append(ds[i])
    return out


def _montage(path: Path, ds_dir: Path, k: int = 3, ahead: dict[str, bytes] | None = None) -> Path | None:
    """A few samples' camera images with their QA (of the first 200 rows): drawn from the
    dataset alone, so keyed by its manifest."""
    manifest = hashlib.sha256((ds_dir / "manifest.json").read_bytes()).hexdigest()
    key = json.dumps(["montage", path.name, str(ds_dir), manifest, k])
    done = _write_ahead(path, key, ahead)
    if done is not None:  # rendered ahead: no need to read the rows again
        return done
    picks = [r for r in _rows(ds_dir, 200) if r.get("image_ids")][:k]
    if not picks:
        return None
    return _emit(path, key, lambda: _montage_png(ds_dir, picks), ahead)


def _montage_png(ds_dir: Path, picks: list[dict[str, Any]]) -> bytes:
    import cv2

    from drivecore.shards import open_dataset

    ds = open_dataset(ds_dir, split=picks[0]["split"], verify=False)
    blocks = []
    for r in picks:
        imgs = ds.row_images(r, size=(200, 112))
        tiles = [np.ascontiguousarray(im[:, :, ::-1]) for im in imgs]
        for cam, tile in zip(r.get("cameras", []), tiles):
            cv2.putText(tile, cam, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cols = 4
        while len(tiles) % cols:
            tiles.append(np.zeros_like(tiles[0]))
        grid = np.vstack([np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)])
        lines = (
            textwrap.wrap("Q: " + str(r.get("question", ""))[-300:], 130)[:3]
            + textwrap.wrap("A: " + str(r.get("answer", "")), 130)[:2]
        )
        pad = np.full((16 * len(lines) + 8, grid.shape[1], 3), 255, np.uint8)
        for j, line in enumerate(lines):
            cv2.putText(
                pad, line, (4, 16 * (j + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1, cv2.LINE_AA
            )
        blocks.append(np.vstack([grid, pad]))
    width = max(b.shape[1] for b in blocks)
    blocks = [np.pad(b, ((0, 6), (0, width - b.shape[1]), (0, 0)), constant_values=255) for b in blocks]
    ok, png = cv2.imencode(".png", np.vstack(blocks))
    if not ok:
        raise RuntimeError("PNG encoding of the montage failed")
    return png.tobytes()


def _dataset_sections(
    folder: Path, st: Any, datasets: dict[str, Path], ahead: dict[str, bytes] | None = None
) -> tuple[list[str], list[tuple[str, Path]]]:
    """The report's "Datasets" Markdown and figures: drawn from the datasets alone (manifests,
    rows, cards), not from the run's timings or training."""
    from drivecore.shards import read_manifest

    md: list[str] = []
    figs: list[tuple[str, Path]] = []
    for name, ds in sorted(datasets.items()):
        m = read_manifest(ds)
        c = m["counts"]
        md.append(f"### {name} ({m['version']})")
        md.append("")
        md.append(
            f"- samples per split: {json.dumps(c['samples'])}; logs per split: {json.dumps(c['logs'])}; images: {c['images']}"
        )
        card = Path(st.cfg.cards_root) / m["name"] / f"{m['version']}.md"
        md.append(f"- data card: [{card}]({Path(card).resolve()}) and `{ds / 'README.md'}`")
        for col, per_split in c.get("by", {}).items():
            total: Counter[str] = Counter()
            for vals in per_split.values():
                total.update({str(k): int(v) for k, v in vals.items()})
            if total:
                md.append(f"- by {col}: " + ", ".join(f"{k}={v}" for k, v in sorted(total.items())))
                f = _bar(
                    folder / f"{name}_{col}.png",
                    f"{name}: samples by {col}",
                    dict(sorted(total.items())),
                    ahead=ahead,
                )
                if f:
                    figs.append((f"{name} by {col}", f))
        stats = m.get("card", {}).get("statistics", {})
        hist = stats.get("complexity_histogram")
        if hist:
            f = _bar(
                folder / f"{name}_complexity.png",
                f"{name}: complexity grades",
                {str(k): v for k, v in hist.items()},
                rotate=False,
                ahead=ahead,
            )
            if f:
                figs.append((f"{name} complexity histogram", f))
            md.append(f"- complexity histogram: {json.dumps(hist)}")
        if name == "drivevqa":
            dist = stats.get("distributions", {})
            for key in ("meta_action", "choice_answers"):
                if dist.get(key):
                    f = _bar(
                        folder / f"drivevqa_{key}.png",
                        f"DriveVQA {key.replace('_', ' ')}",
                        dist[key],
                        ahead=ahead,
                    )
                    if f:
                        figs.append((f"DriveVQA {key}", f))
            prior = stats.get("text_only_prior_baseline", {})
            if prior:
                md.append(
                    f"- text-only prior baseline accuracy (held-out): {prior.get('overall_accuracy')} over {prior.get('n')} rows"
                )
            f = _montage(folder / "drivevqa_montage.png", ds, ahead=ahead)
            if f:
                figs.append(("A few DriveVQA samples", f))
        if name == "reasoningvqa":
            ann = stats.get("Annotation", {})
            agree = stats.get("Agreement with the logged ego (verification)", {})
            planned = ann.get("samples planned") or 0
            rejected = ann.get("rejected (schema, after one re-prompt)", 0)
            failed = ann.get("failed (transport, after retries)", 0)
            if planned:
                md.append(
                    f"- backend {ann.get('backend')}: {ann.get('accepted replies')} of {planned} accepted; "
                    f"reject rate {rejected / planned:.1%}, failure rate {failed / planned:.1%}"
                )
            if agree:
                md.append(f"- consistency with what the ego did: {json.dumps(agree)}")
                rates = {k: float(v) for k, v in agree.items() if isinstance(v, int | float)}
                f = _bar(
                    folder / "reasoningvqa_consistency.png",
                    "ReasoningVQA: agreement with the log",
                    rates,
                    ahead=ahead,
                )
                if f:
                    figs.append(("ReasoningVQA consistency", f))
            reasons = stats.get("Reject and failure reasons", {})
            if reasons:
                md.append(f"- reject/failure reasons: {json.dumps(reasons)}")
        md.append("")

    return md, figs


def render_dataset_figures(st: Any, datasets: dict[str, Path]) -> None:
    """Render the dataset figures now (e.g. while training leaves a core idle); the report then
    writes these bytes instead of drawing the same figures again. Nothing is written here."""
    _dataset_sections(Path("."), st, datasets, ahead=_AHEAD)


def write_report(folder: Path, st: Any, datasets: dict[str, Path]) -> dict[str, Path]:
    """Write ``report.md`` and ``report.html`` (and PNGs) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    md: list[str] = [f"# vlmp run report: preset `{st.cfg.name}`", ""]
    figs: list[tuple[str, Path]] = []

    md += ["## Stages", "", "| stage | status | seconds | samples/s | folder |", "|---|---|---|---|---|"]
    for name, res in st.results.items():
        secs = stage_seconds(res.folder)
        n = (
            res.summary.get("counts", {}).get("total")
            if isinstance(res.summary.get("counts"), dict)
            else None
        )
        rate = f"{n / secs:.1f}" if n and secs > 0 else ""
        md.append(
            f"| {name} | {'skipped (complete)' if res.skipped else 'ran'} | {secs:.1f} | {rate} | `{res.folder}` |"
        )
    md.append("")
    thr = {n: stage_seconds(r.folder) for n, r in st.results.items() if stage_seconds(r.folder) > 0}
    f = _bar(folder / "stage_seconds.png", "wall time per stage (s)", thr)
    if f:
        figs.append(("Wall time per stage", f))

    md += ["## Datasets", ""]
    dmd, dfigs = _dataset_sections(folder, st, datasets)
    md += dmd
    figs += dfigs

    train = st.results.get("train")
    if train:
        md += ["## Training", ""]
        stages = train.summary.get("stages", {})
        if stages:
            md += [
                "| stage | steps | loss first | loss last | samples/s | val | checkpoint |",
                "|---|---|---|---|---|---|---|",
            ]
            for name, rec in stages.items():
                val = ", ".join(f"{k}={v:.3g}" for k, v in rec.get("val", {}).items() if k != "step")
                md.append(
                    f"| {name} | {rec.get('steps')} | {rec.get('loss_first')} | {rec.get('loss_last')} | "
                    f"{rec.get('samples_per_s')} | {val} | `{rec.get('checkpoint')}` |"
                )
            md.append("")
        for k, v in sorted(train.summary.items()):
            if k not in ("failures", "stages", "loss_curves"):
                md.append(f"- {k}: {json.dumps(v) if not isinstance(v, str) else v}")
        curves = train.summary.get("loss_curves", {})
        if curves:
            plt = _plt()
            fig, ax = plt.subplots(figsize=(7, 3.2), dpi=90)
            for label, ys in curves.items():
                ax.plot(ys, label=label)
            ax.set_xlabel("step")
            ax.set_ylabel("loss")
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(folder / "losses.png", metadata={"Software": None})
            plt.close(fig)
            figs.append(("Training losses", folder / "losses.png"))
        md.append("")

    md += ["## Failures", ""]
    if st.failures:
        md += ["| stage | item | error |", "|---|---|---|"]
        md += [f"| {f['stage']} | `{f['item']}` | {f['error']} |" for f in st.failures]
    else:
        md.append("none")
    md.append("")
    md += ["## Figures", ""] + [f"### {t}\n\n![{t}]({p.name})\n" for t, p in figs]
    text = "\n".join(md) + "\n"
    atomic_write_text(folder / "report.md", text)
    body = [f"<h1>{html.escape(md[0][2:])}</h1>", "<pre>" + html.escape("\n".join(md[2:])) + "</pre>"]
    body += [f"<h3>{html.escape(t)}</h3><img src='{p.name}' style='max-width:100%'>" for t, p in figs]
    atomic_write_text(
        folder / "report.html",
        "<!doctype html><meta charset='utf-8'><title>vlmp report</title>" + "\n".join(body),
    )
    return {"markdown": folder / "report.md", "html": folder / "report.html"}
