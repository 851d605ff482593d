"""``drivevqa``: build, inspect and show DriveVQA datasets.

drivevqa build SOURCE... --out DIR [--seed K --workers N --stride-s S --cameras A,B
               --allow-missing-cameras --max-samples N --image-size WxH --split-ratios 0.8,0.1,0.1]
drivevqa stats DIR
drivevqa show DIR --sample ID [--png OUT.png]
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivecore.errors import DriveCoreError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size must look like 448x252, got {text!r}") from None


def _ratios(text: str) -> dict[str, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--split-ratios needs three numbers, got {text!r}") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("--split-ratios needs three numbers: train,val,test")
    return dict(zip(("train", "val", "test"), parts))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="drivevqa", description="DriveVQA: templated driving QA with multi-view images"
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a dataset from scene stores or raw logs")
    b.add_argument("sources", nargs="+")
    b.add_argument("--out", required=True)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--workers", type=int, default=1)
    b.add_argument("--stride-s", type=float, default=1.0)
    b.add_argument("--cameras", default="", help="comma-separated camera names (default: all the logs have)")
    b.add_argument("--allow-missing-cameras", action="store_true")
    b.add_argument("--max-samples", type=int, default=None)
    b.add_argument("--tasks-per-sample", type=int, default=3)
    b.add_argument(
        "--instruction-source",
        choices=("gt", "route"),
        default="gt",
        help="instruction the QA uses: from the logged future (gt) or the route; both are in the structured answer",
    )
    b.add_argument(
        "--allow-padding",
        action="store_true",
        help="sample where history/future run past the log's ends; templates needing a truncated field are skipped",
    )
    b.add_argument(
        "--images-from",
        action="append",
        default=[],
        metavar="SRC",
        help="keyframe logs with images (e.g. an mmdet3d nuScenes info) attached to the pose-matching SOURCE log",
    )
    b.add_argument(
        "--trust-pickle", action="store_true", help="allow ingesting pickled sources (runs their code)"
    )
    b.add_argument(
        "--export-llava", default=None, metavar="DIR", help="also export LLaVA JSON + images to DIR"
    )
    b.add_argument("--export-wds", default=None, metavar="DIR", help="also export WebDataset tars to DIR")
    b.add_argument("--image-size", type=_size, default=None, help="WxH; default passes JPEG bytes through")
    b.add_argument("--split-ratios", type=_ratios, default=None)
    b.add_argument("--templates", default="", help="a template YAML file (default: the built-in set)")
    b.add_argument(
        "--cards-root", default=None, help="also write the card to CARDS_ROOT/drivevqa/<version>.md"
    )
    b.add_argument("--overwrite", action="store_true")
    b.add_argument("--quiet", action="store_true")
    s = sub.add_parser("stats", help="print a dataset's counts and distributions")
    s.add_argument("dir")
    w = sub.add_parser("show", help="print one sample and write a PNG montage of its cameras")
    w.add_argument("dir")
    w.add_argument("--sample", required=True)
    w.add_argument("--png", default=None)
    return p


def _build(a: argparse.Namespace) -> int:
    from drivevqa.build import build
    from drivevqa.generate import DriveVQAConfig

    kw: dict[str, object] = {}
    if a.split_ratios:
        kw["split_ratios"] = a.split_ratios
    try:
        cfg = DriveVQAConfig(
            seed=a.seed,
            stride_s=a.stride_s,
            tasks_per_sample=a.tasks_per_sample,
            instruction_source=a.instruction_source,
            cameras=tuple(c for c in a.cameras.split(",") if c),
            allow_missing_cameras=a.allow_missing_cameras,
            max_samples=a.max_samples,
            image_size=a.image_size,
            templates_path=a.templates,
            allow_padding=a.allow_padding,
            **kw,  # type: ignore[arg-type]
        )
    except ValueError as e:
        raise DriveCoreError(str(e)) from None
    from drivecore.ingest import IngestOptions

    m = build(
        a.sources,
        a.out,
        cfg,
        workers=a.workers,
        progress=not a.quiet,
        overwrite=a.overwrite,
        cards_root=a.cards_root,
        images_from=a.images_from,
        ingest_options=IngestOptions(trust_pickle=a.trust_pickle),
    )
    if a.export_llava:
        from drivecore.shards import export_llava

        export_llava(a.out, a.export_llava)
    if a.export_wds:
        from drivecore.shards import export_webdataset

        export_webdataset(a.out, a.export_wds)
    if not a.quiet:
        print(f"wrote {a.out}: {json.dumps(m.get('counts', {}).get('rows_per_split', m.get('counts', {})))}")
    return 0


def _manifest(folder: str) -> dict[str, Any]:
    from drivecore.shards import read_manifest

    p = Path(folder)
    if not p.is_dir():
        raise DriveCoreError(f"{p}: no such dataset folder")
    return read_manifest(p)


def _table(title: str, rows: dict[str, dict[str, int]], cols: Sequence[str]) -> list[str]:
    keys = sorted({k for r in rows.values() for k in r})
    width = max([len(title), *(len(k) for k in keys)])
    out = [f"{title:<{width}}  " + "  ".join(f"{c:>7}" for c in (*cols, "total"))]
    for k in keys:
        vals = [int(rows.get(c, {}).get(k, 0)) for c in cols]
        out.append(f"{k:<{width}}  " + "  ".join(f"{v:>7}" for v in (*vals, sum(vals))))
    return out


def _stats(a: argparse.Namespace) -> int:
    m = _manifest(a.dir)
    counts = m.get("counts", {})
    stats = (m.get("card") or {}).get("statistics", {})
    names = (m.get("splits") or {}).get("names")
    splits = [sp for sp in (names or []) if sp in counts.get("samples", {})] or list(
        counts.get("samples", {})
    )
    lines = [f"{m['name']} {m['version']}  ({a.dir})", ""]
    lines.append("split    samples  logs")
    for sp in splits:
        lines.append(f"{sp:<8} {counts['samples'][sp]:>7}  {counts.get('logs', {}).get(sp, 0):>4}")
    lines.append(f"{'total':<8} {counts.get('total', 0):>7}  images {counts.get('images', 0)}")
    by = counts.get("by", {})
    for key, title in (("pair_type", "task"), ("template_id", "template"), ("meta_action", "meta-action")):
        if key in by:
            lines += ["", *_table(title, by[key], splits)]
    dist = stats.get("distributions", {})
    answers = dist.get("answers_by_template") or {}
    if answers:
        lines += ["", "answer distributions (choice templates, all splits):"]
        for tid, hist in answers.items():
            total = sum(hist.values()) or 1
            lines.append(f"  {tid}: " + ", ".join(f"{k} {v} ({v / total:.0%})" for k, v in hist.items()))
    prior = stats.get("text_only_prior_baseline")
    if prior:
        lines += [
            "",
            f"text-only prior baseline (most common train answer per template, held-out rows): "
            f"overall accuracy {prior.get('overall_accuracy')} over {prior.get('n')} rows",
        ]
        for tid, v in prior.get("per_template", {}).items():
            lines.append(f"  {tid}: {v['accuracy']:.2%} of {v['n']}")
    gen = stats.get("generation_counts")
    if gen:
        lines += ["", "generation: " + ", ".join(f"{k} {v}" for k, v in gen.items())]
    print("\n".join(lines))
    return 0


def _show(a: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from drivecore.shards import open_dataset

    m = _manifest(a.dir)
    for split in m.get("splits", {}).get("names", ("train", "val", "test")):
        try:
            ds = open_dataset(a.dir, split=split, verify=False)
        except DriveCoreError:
            continue
        for i in range(len(ds)):
            row = ds[i]
            if row["sample_id"] != a.sample:
                continue
            print(f"sample {row['sample_id']}  log {row['log_id']}  t_ns {row['t_ns']}  split {row['split']}")
            print(f"template {row['template_id']} ({row['pair_type']})")
            print("Q:", row["question"])
            print("A:", row["answer"])
            print("structured:", json.dumps(row["structured"], sort_keys=True))
            print("images:", ", ".join(f"{c}={i[:12]}" for c, i in zip(row["cameras"], row["image_ids"])))
            imgs = ds.row_images(row, size=(320, 180))
            tiles = []
            for cam, img in zip(row["cameras"], imgs):
                tile = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
                # a dark outline keeps the label readable on bright sky or walls
                for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
                    cv2.putText(tile, cam, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, thick, cv2.LINE_AA)
                tiles.append(tile)
            if tiles:
                cols = min(4, len(tiles))
                while len(tiles) % cols:
                    tiles.append(np.zeros_like(tiles[0]))
                grid = np.vstack([np.hstack(tiles[r : r + cols]) for r in range(0, len(tiles), cols)])
                text = (
                    textwrap.wrap("Q: " + row["question"], 110)[:6]
                    + textwrap.wrap("A: " + row["answer"], 110)[:4]
                )
                pad = np.full((18 * len(text) + 10, grid.shape[1], 3), 255, np.uint8)
                for k, line in enumerate(text):
                    cv2.putText(
                        pad,
                        line,
                        (6, 18 * (k + 1)),
                        cv2.FONT_HERSHEY_SIMPLEX,
                        0.42,
                        (0, 0, 0),
                        1,
                        cv2.LINE_AA,
                    )
                png = Path(a.png or f"{row['sample_id']}.png")
                cv2.imwrite(str(png), np.vstack([grid, pad]))
                print(f"montage: {png}")
            return 0
    raise DriveCoreError(f"{a.dir}: no sample {a.sample!r}")


def _short_lived_allocators() -> None:
    """The command is a process that lives for one build: it uses the allocator settings of the
    build's pool workers (:mod:`drivevqa._preload`: Arrow's system allocator, no huge-page
    advice for numpy), which fault in fresh memory at a fraction of the kernel time. Only while
    neither library is loaded yet (never when called in-process by a program that uses them),
    and an explicit setting of either variable is kept. Outputs do not depend on it."""
    if "numpy" not in sys.modules and "pyarrow" not in sys.modules:
        from drivevqa._allocators import use_short_lived_allocators

        use_short_lived_allocators()


def main(argv: Sequence[str] | None = None) -> int:
    _short_lived_allocators()
    try:
        a = _parser().parse_args(argv)
    except SystemExit as e:  # argparse: usage errors exit 2 with one message, --help exits 0
        return int(e.code or 0)
    try:
        return {"build": _build, "stats": _stats, "show": _show}[a.cmd](a)
    except DriveCoreError as e:
        print(f"drivevqa {a.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
