"""End-to-end runs of ``vlmp run`` on a small synthetic town (the full demo preset is marked slow).

One baseline run is shared: its manifests' sha256 are what the interrupted run and the Ray run
must reproduce. Runs that are compared all happen at the same ``runs`` path (the baseline is
moved aside), because manifests record their source paths.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("drivecore.synth.generate", reason="the synthetic town is not installed")

REPO = Path(__file__).resolve().parents[2]
VLMP = [sys.executable, "-m", "pipelines.cli"]
SMALL = [
    "synth.logs=3",
    "synth.duration_s=12",
    "synth.image_width=160",
    "synth.image_height=90",
    "synth.camera_hz=2",
    "train.stage0_steps=4",
    "train.stage3_steps=2",
    "train.batch_size=2",
]
DATA_ONLY = ["datasets.reasoningvqa=false", "train.enabled=false", "datasets.exports=false", "report=false"]


def vlmp(
    runs: Path, *args: str, workers: int = 1, extra: list[str] | None = None
) -> subprocess.CompletedProcess[str]:
    cmd = [
        *VLMP, "run", "--preset", "demo", "--runs-dir", str(runs), "--workers", str(workers), *args, *SMALL,
        f"cards_root={runs.parent / 'cards'}", *(extra or []),
    ]  # fmt: skip
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    if p.returncode != 0:
        raise AssertionError(f"vlmp failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def manifests(runs: Path) -> dict[str, str]:
    """sha256 of every dataset manifest under the runs folder, by stage."""
    return {
        m.parts[-4]: hashlib.sha256(m.read_bytes()).hexdigest()
        for m in sorted(runs.glob("*/*/dataset/manifest.json"))
    }


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, str], str]:
    """(the runs path later runs use, the moved baseline, its manifests, its stdout)."""
    root = tmp_path_factory.mktemp("pipeline")
    runs = root / "runs"
    p = vlmp(runs)
    ms = manifests(runs)
    moved = root / "baseline"
    runs.rename(moved)
    return runs, moved, ms, p.stdout


@pytest.mark.e2e
def test_small_demo_produces_everything_and_rerun_skips(baseline) -> None:
    runs, moved, ms, _ = baseline
    assert {"caigate", "drivevqa", "reasoningvqa", "planner_cache"} <= set(ms)
    text = next(moved.glob("report/*/report.md")).read_text()
    assert "drivevqa" in text and "## Failures" in text and "## Training" in text
    assert list((moved.parent / "cards").rglob("*.md"))
    assert list(moved.glob("exports/*/drivevqa/llava/*.json"))
    train = json.loads(next(moved.glob("train/*/_stage.json")).read_text())["summary"]
    assert train["stage0_loss"] and Path(train["stage3_checkpoint"]).name
    moved.rename(runs)
    try:
        again = vlmp(runs)
        lines = [ln for ln in again.stdout.splitlines() if ln.startswith("[vlmp] ") and "->" in ln]
        assert len(lines) >= 10 and all("skipped (complete)" in ln for ln in lines), again.stdout
        assert manifests(runs) == ms
    finally:
        runs.rename(moved)


@pytest.mark.e2e
def test_kill_during_drivevqa_then_rerun_gives_the_same_manifests(baseline) -> None:
    runs, _, want, _ = baseline
    cmd = [
        *VLMP, "run", "--preset", "demo", "--runs-dir", str(runs), "--workers", "1", "--quiet", *SMALL,
        f"cards_root={runs.parent / 'cards-kill'}", *DATA_ONLY,
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    killed = False
    try:
        while time.time() < deadline and proc.poll() is None:
            if list(runs.glob("drivevqa/*/dataset/.parts/logs/*")):
                os.kill(proc.pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.005)
        proc.wait()
        assert killed, "the run ended before the DriveVQA stage could be interrupted"
        assert not list(runs.glob("drivevqa/*/_stage.json"))
        vlmp(runs, extra=DATA_ONLY)
        got = manifests(runs)
        for stage in ("caigate", "drivevqa", "planner_cache"):
            assert got[stage] == want[stage], stage
    finally:
        shutil.rmtree(runs, ignore_errors=True)


@pytest.mark.e2e
def test_ray_executor_gives_the_same_manifests(baseline) -> None:
    pytest.importorskip("ray")
    runs, _, want, _ = baseline
    try:
        vlmp(runs, "--executor", "ray", workers=2, extra=DATA_ONLY)
        got = manifests(runs)
        for stage in ("caigate", "drivevqa", "planner_cache"):
            assert got[stage] == want[stage], stage
    finally:
        shutil.rmtree(runs, ignore_errors=True)


def _files(root: Path, pattern: str) -> dict[str, str]:
    return {
        str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.glob(pattern))
        if f.is_file() and f.name != "_timing.json"  # the only file that records a duration
    }


def _stage_rows(report: Path) -> list[str]:
    text = report.read_text()
    table = text[text.index("## Stages") : text.index("## Datasets")]
    return [ln.split("|")[1].strip() for ln in table.splitlines() if ln.startswith("| ")][1:]


@pytest.mark.slow
@pytest.mark.e2e
def test_two_workers_overlap_stages_yet_write_what_one_worker_writes(baseline) -> None:
    """With 2 workers ReasoningVQA overlaps DriveVQA and the planner cache, training runs in two
    forked processes and exports/cards overlap it: the same datasets, exports and trained
    weights as the sequential 1-worker run, and a report that lists the stages in order."""
    runs, moved, want, _ = baseline
    try:
        vlmp(runs, workers=2)
        assert manifests(runs) == want
        weights = "train/*/stage*/final/model.safetensors"
        got_w, want_w = _files(runs, weights), _files(moved, weights)
        assert len(want_w) == 4 and got_w == want_w
        assert _files(runs, "exports/**/*") == _files(moved, "exports/**/*")
        # the report's figures, but for the one of stage wall times
        # (its folder's hash covers the stage summaries, training speed included: compare by name)
        got_p = {Path(k).name: v for k, v in _files(runs, "report/*/*.png").items()}
        want_p = {Path(k).name: v for k, v in _files(moved, "report/*/*.png").items()}
        assert len(want_p) > 5 and got_p.keys() == want_p.keys()
        del got_p["stage_seconds.png"], want_p["stage_seconds.png"]
        assert got_p == want_p
        got_rows = _stage_rows(next(runs.glob("report/*/report.md")))
        assert got_rows == _stage_rows(next(moved.glob("report/*/report.md")))
        assert got_rows.index("train") < got_rows.index("exports")
    finally:
        shutil.rmtree(runs, ignore_errors=True)


@pytest.mark.e2e
def test_one_corrupt_log_among_good_ones(tmp_path: Path) -> None:
    from drivecore.synth.config import SynthConfig
    from drivecore.synth.generate import generate

    logs = tmp_path / "logs"
    generate(
        SynthConfig(n_logs=2, duration_s=11.0, image_width=160, image_height=90, camera_hz=2.0),
        logs,
        "mcap",
        progress=False,
    )
    (logs / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(2000))
    runs = tmp_path / "runs"
    p = vlmp(
        runs,
        "--source",
        str(logs),
        extra=["datasets.planner_cache=false", "train.enabled=false", "datasets.exports=false"],
    )
    report = next(runs.glob("report/*/report.md")).read_text()
    assert "broken.mcap" in report
    assert manifests(runs)["drivevqa"]
    assert "1 failure" in p.stdout


@pytest.mark.slow
@pytest.mark.e2e
def test_demo_preset_as_in_the_readme(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    cmd = [*VLMP, "run", "--preset", "demo", "--runs-dir", str(runs), f"cards_root={tmp_path / 'cards'}"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=3600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(next(runs.glob("drivevqa/*/dataset/manifest.json")).read_text())["counts"]["total"] > 0
    assert list(runs.glob("report/*/report.html"))
