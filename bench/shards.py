"""Shard layer throughput against plain pyarrow on the same bytes, in the same run.

A synthetic VQA-like dataset: ``--samples`` rows, 8 camera JPEGs per sample (distinct), a few
text/number columns and a float32 tensor. Measures (median of ``--repeats``):

* write: DatasetWriter (content ids, validation, per-log parts, merge, sha256 of every shard,
  manifest, card) vs ``pa.Table.from_pylist`` + ``pq.write_table`` of the same columns (the
  baseline computes the images' sha256 ids too, but no shard checksums);
* read: iterate every row through the loader and fetch every image's bytes vs
  ``pq.read_table`` + ``to_pylist`` of the same files;
* random access: ``ds[i]`` in a random order (images not decoded), samples/s on one core.

Prints a table and writes ``bench/results/shards.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivecore.schema import NUPLAN_CAMERAS  # noqa: E402
from drivecore.shards import DatasetWriter, TensorSpec, image_id, open_dataset  # noqa: E402

SCHEMA = pa.schema(
    [("task", pa.string()), ("question", pa.string()), ("answer", pa.string()), ("t_ns", pa.int64())]
)


def make_data(n_samples: int, per_log: int, img_wh: tuple[int, int]) -> list[tuple[str, list, list]]:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (img_wh[1], img_wh[0], 3), dtype=np.uint8)
    logs = []
    for lg in range(0, n_samples, per_log):
        log_id = f"log-{lg // per_log:04d}"
        images, rows = [], []
        for s in range(lg, min(n_samples, lg + per_log)):
            t_ns = s * 100_000_000
            ids = []
            for cam in NUPLAN_CAMERAS:
                img = base.copy()
                img[:16, :16] = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)  # distinct bytes
                data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                images.append((cam, t_ns, data))
                ids.append(image_id(data))
            rows.append(
                {
                    "sample_id": f"{log_id}/{s:07d}",
                    "image_ids": ids,
                    "task": ["speed", "turn", "lane"][s % 3],
                    "question": f"What should the ego vehicle do at t={t_ns}? Consider the lead vehicle.",
                    "answer": ["keep lane and slow down", "turn left", "stop"][s % 3],
                    "t_ns": t_ns,
                    "feat": rng.normal(size=(4, 16)).astype(np.float32),
                }
            )
        logs.append((log_id, images, rows))
    return logs


class _Timer:
    """Wall and process CPU time (all threads); CPU time is the steadier figure on a shared box."""

    def __init__(self) -> None:
        self.wall = time.perf_counter()
        self.cpu = time.process_time()

    def stop(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def write_ours(out: Path, logs: list) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    t = _Timer()
    w = DatasetWriter(
        out,
        "bench",
        "1",
        {"bench": True},
        SCHEMA,
        tensor_columns={"feat": TensorSpec((4, 16))},
        splits={"train": 1.0},
        shard_rows=100_000,
    )
    for log_id, images, rows in logs:
        w.add_log(log_id, rows, images)
    w.finalize()
    return t.stop()


def write_plain(out: Path, logs: list, wh: tuple[int, int]) -> tuple[float, float]:
    """The same columns (rows with ids/split/cameras; images with their sha256 content id,
    camera, log, t_ns, size, format, bytes) as two plain pyarrow tables, same codecs. No
    manifest, checksums, parts, sorting or validation."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    t = _Timer()
    rows_all: list[dict[str, Any]] = []
    names = ("image_id", "camera", "log_id", "t_ns", "width", "height", "format", "data")
    img_cols: dict[str, list] = {k: [] for k in names}
    for log_id, images, rows in logs:
        for r in rows:
            rr = dict(r)
            rr["feat"] = r["feat"].reshape(-1).tolist()
            rr["log_id"] = log_id
            rr["split"] = "train"
            rr["cameras"] = list(NUPLAN_CAMERAS)
            rows_all.append(rr)
        for cam, t_ns, data in images:
            img_cols["image_id"].append(image_id(data))
            img_cols["camera"].append(cam)
            img_cols["log_id"].append(log_id)
            img_cols["t_ns"].append(t_ns)
            img_cols["width"].append(wh[0])
            img_cols["height"].append(wh[1])
            img_cols["format"].append("jpeg")
            img_cols["data"].append(data)
    pq.write_table(pa.Table.from_pylist(rows_all), out / "rows.parquet", compression="snappy")
    comp = {k: "snappy" for k in names}
    comp["data"] = "none"
    pq.write_table(pa.table(img_cols), out / "images.parquet", compression=comp, row_group_size=16)
    return t.stop()


def read_ours(out: Path) -> tuple[float, float]:
    t = _Timer()
    ds = open_dataset(out, verify="size")
    n = 0
    for row in ds:
        for iid in row["image_ids"]:
            n += len(ds.image_bytes(iid))
    assert n > 0
    return t.stop()


def read_ours_bulk(out: Path) -> tuple[float, float]:
    """Sequential rows through the loader + all images by store order (ImageStore.iter_all)."""
    t = _Timer()
    ds = open_dataset(out, verify="size")
    rows = sum(1 for _ in ds)
    n = sum(len(r["data"]) for r in ds.images.iter_all())
    assert rows and n
    return t.stop()


def read_plain(out: Path) -> tuple[float, float]:
    t = _Timer()
    rows = pq.read_table(out / "rows.parquet").to_pylist()
    imgs = pq.read_table(out / "images.parquet").to_pylist()
    n = sum(len(r["data"]) for r in imgs)
    assert rows and n
    return t.stop()


def random_access(out: Path, n: int) -> float:
    ds = open_dataset(out, verify=False)
    order = ds.order(0, 0)[:n]
    t0 = time.perf_counter()
    for i in order:
        ds[int(i)]
    return len(order) / (time.perf_counter() - t0)


def random_access_cold(out: Path, n: int) -> float:
    """Random access with a cache too small to hold the dataset (every row group re-read)."""
    ds = open_dataset(out, verify=False, cache_bytes=1)
    order = ds.order(0, 1)[:n]
    t0 = time.perf_counter()
    for i in order:
        ds[int(i)]
    return len(order) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1500)
    ap.add_argument("--per-log", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image", default="160x90", help="image width x height (pixels)")
    ap.add_argument("--tmp", default=None, help="scratch folder (default: the system temp dir)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "shards.json"))
    args = ap.parse_args()
    wh = tuple(int(v) for v in args.image.split("x"))
    logs = make_data(args.samples, args.per_log, (wh[0], wh[1]))
    n_rows = args.samples
    tmp = Path(tempfile.mkdtemp(prefix="bench-shards-", dir=args.tmp))
    keys = ("write_ours", "write_plain", "read_ours", "read_bulk", "read_plain")
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in keys}
    try:
        for _ in range(args.repeats):
            res["write_plain"].append(write_plain(tmp / "plain", logs, (wh[0], wh[1])))
            res["write_ours"].append(write_ours(tmp / "ours", logs))
            res["read_plain"].append(read_plain(tmp / "plain"))
            res["read_ours"].append(read_ours(tmp / "ours"))
            res["read_bulk"].append(read_ours_bulk(tmp / "ours"))
        ours_bytes = sum(p.stat().st_size for p in (tmp / "ours").rglob("*.parquet"))
        plain_bytes = sum(p.stat().st_size for p in (tmp / "plain").rglob("*.parquet"))
        ra = statistics.median(random_access(tmp / "ours", min(n_rows, 3000)) for _ in range(args.repeats))
        ra_cold = statistics.median(
            random_access_cold(tmp / "ours", min(n_rows, 500)) for _ in range(args.repeats)
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = {k: statistics.median(v[0] for v in res[k]) for k in keys}
    cpu = {k: statistics.median(v[1] for v in res[k]) for k in keys}
    table = [
        ("write", "shards", "write_ours", "write_plain", ours_bytes),
        ("write", "plain pyarrow", "write_plain", "write_plain", plain_bytes),
        ("read (row + its 8 images)", "loader", "read_ours", "read_plain", ours_bytes),
        ("read (rows, then images)", "loader", "read_bulk", "read_plain", ours_bytes),
        ("read", "plain pyarrow", "read_plain", "read_plain", plain_bytes),
    ]
    print(
        f"{args.samples} samples x 8 images ({wh[0]}x{wh[1]} JPEG), median of {args.repeats}, tmp {tmp.parent}"
    )
    print(
        f"{'op':<28}{'impl':<15}{'wall s':>8}{'rows/s':>9}{'MB/s':>8}{'x plain':>8}{'cpu s':>8}{'x plain':>8}"
    )
    for op, impl, k, base, nbytes in table:
        s_ = wall[k]
        print(
            f"{op:<28}{impl:<15}{s_:>8.3f}{n_rows / s_:>9.0f}{nbytes / s_ / 1e6:>8.1f}{s_ / wall[base]:>8.2f}"
            f"{cpu[k]:>8.3f}{cpu[k] / cpu[base]:>8.2f}"
        )
    print(f"random access, warm cache (default 256 MB): {ra:>9.0f} samples/s (images not decoded)")
    print(
        f"random access, cache disabled:              {ra_cold:>9.0f} samples/s (every access reads a row group)"
    )
    out = {
        "samples": args.samples,
        "images_per_sample": 8,
        "image_wh": list(wh),
        "repeats": args.repeats,
        "seconds_median_wall": wall,
        "seconds_median_cpu": cpu,
        "bytes": {"shards": ours_bytes, "plain": plain_bytes},
        "ratio_vs_plain_wall": {
            "write": wall["write_ours"] / wall["write_plain"],
            "read": wall["read_ours"] / wall["read_plain"],
            "read_bulk": wall["read_bulk"] / wall["read_plain"],
        },
        "ratio_vs_plain_cpu": {
            "write": cpu["write_ours"] / cpu["write_plain"],
            "read": cpu["read_ours"] / cpu["read_plain"],
            "read_bulk": cpu["read_bulk"] / cpu["read_plain"],
        },
        "random_access_samples_per_s": {"warm": ra, "cache_disabled": ra_cold},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
