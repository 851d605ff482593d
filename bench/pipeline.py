"""End-to-end throughput of the demo preset: samples/s with 1 and 2 local workers and with Ray on
2 CPUs, with the per-stage breakdown. Samples = rows of every dataset the run writes.

    .venv/bin/python bench/pipeline.py [--quick] [key=value overrides...]

``--quick`` shrinks the town (3 logs of 12 s, small images) so a run takes a minute or two.

Each run happens in a fresh interpreter (as ``vlmp run`` does), timed around ``run(cfg)``: no
run inherits another's imports (torch imported by the 1-worker run's training) or warm processes
(the 2-worker run's training forkserver), so the 1-worker baseline and the parallel runs start
alike. (Before, the three ran in one process; the workload is unchanged.) The 1-minute
load average before each run is recorded: other work on the machine inflates parallel runs most.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import table, write_json  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.run import run  # noqa: E402
from pipelines.stages import stage_seconds  # noqa: E402

QUICK = [
    "synth.logs=3",
    "synth.duration_s=12",
    "synth.image_width=320",
    "synth.image_height=180",
    "train.stage0_steps=10",
    "train.stage3_steps=4",
]


def one(label: str, workers: int, executor: str, overrides: list[str], root: Path) -> dict:
    runs = root / label
    cfg = load_pipeline_config(
        "demo",
        None,
        [
            *overrides,
            f"workers={workers}",
            f"executor={executor}",
            f"runs_dir={runs}",
            f"cards_root={root / 'cards'}",
        ],
    )
    t0 = time.perf_counter()
    st = run(cfg, quiet=True)
    wall = time.perf_counter() - t0
    stages = {name: round(stage_seconds(res.folder), 2) for name, res in st.results.items()}
    samples = sum(
        int(res.summary.get("counts", {}).get("total", 0))
        for res in st.results.values()
        if isinstance(res.summary.get("counts"), dict)
    )
    return {
        "run": label,
        "workers": workers,
        "executor": executor,
        "wall_s": round(wall, 2),
        "samples": samples,
        "samples_per_s": samples / wall,
        "stages": stages,
    }


def fresh(label: str, workers: int, executor: str, overrides: list[str], root: Path) -> dict:
    """:func:`one` in a new interpreter; its row plus the load average before it started."""
    load = os.getloadavg()[0]
    cmd = [sys.executable, __file__, "--one", label, str(workers), executor, str(root), *overrides]
    p = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise SystemExit(f"{label} failed:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    row = json.loads(p.stdout.strip().splitlines()[-1])
    row["load_1m"] = round(load, 2)
    return row


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--one":
        label, workers, executor, root = sys.argv[2:6]
        print(json.dumps(one(label, int(workers), executor, sys.argv[6:], Path(root))))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    overrides = (QUICK if a.quick else []) + list(a.overrides)
    root = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    try:
        rows = [fresh("local-1", 1, "local", overrides, root), fresh("local-2", 2, "local", overrides, root)]
        try:
            import ray  # noqa: F401

            rows.append(fresh("ray-2", 2, "ray", overrides, root))
        except ImportError:
            print("ray not installed: skipping the Ray run")
        print(table(rows, ["run", "workers", "executor", "wall_s", "samples", "samples_per_s", "load_1m"]))
        names = list(rows[0]["stages"])
        print()
        print(
            table(
                [{"stage": n, **{r["run"]: r["stages"].get(n, "") for r in rows}} for n in names],
                ["stage", *[r["run"] for r in rows]],
            )
        )
        speedup = rows[0]["wall_s"] / rows[1]["wall_s"]
        msg = f"2 workers vs 1: {speedup:.2f}x (goal >= 1.7x)"
        if len(rows) > 2:
            overhead = rows[2]["wall_s"] / rows[1]["wall_s"] - 1.0
            msg += f"; Ray overhead vs local at 2 workers: {overhead:+.0%} (goal < 25%)"
        print(msg)
        write_json("pipeline", {"rows": rows, "speedup_2w": speedup, "overrides": overrides})
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
