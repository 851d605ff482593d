"""The split synth stage (simulate / render frame ranges / store) writes exactly what the
per-log tasks write, resumes from the files an interrupted run left, and reports a failed log."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

pytest.importorskip("drivecore.synth.generate", reason="the synthetic town is not installed")

from pipelines import run as run_mod  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.executors import LocalExecutor  # noqa: E402
from pipelines.run import RunState, stage_synth  # noqa: E402

SMALL = [
    "synth.logs=2",
    "synth.duration_s=6",
    "synth.image_width=96",
    "synth.image_height=54",
    "synth.camera_hz=5",
    "train.enabled=false",
]


def _state(runs: Path, workers: int) -> RunState:
    cfg = load_pipeline_config("demo", None, [*SMALL, f"workers={workers}", f"runs_dir={runs}"])
    return RunState(cfg, LocalExecutor(workers, retries=0), set(), True)


def _outputs(folder: Path) -> dict[str, str]:
    """sha256 of the store's and the sidecars' files, by path under the stage folder."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for sub in ("store", "sidecars")
        for p in sorted((folder / sub).rglob("*"))
        if p.is_file() and not p.name.startswith(".tmp-")
    }


def _synth(runs: Path, workers: int) -> tuple[Path, dict[str, object]]:
    st = _state(runs, workers)
    try:
        res = stage_synth(st)
    finally:
        st.executor.shutdown()
    assert not st.failures, st.failures
    return res.folder, res.summary


@pytest.fixture(scope="module")
def per_log(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """What one worker's per-log tasks write."""
    folder, summary = _synth(tmp_path_factory.mktemp("one") / "runs", 1)
    assert len(summary["logs"]) == 2  # type: ignore[arg-type]
    return _outputs(folder)


def test_split_tasks_write_the_per_log_bytes(per_log: dict[str, str], tmp_path: Path, monkeypatch) -> None:
    # small ranges, so each log is rendered in several pieces (and one short last piece)
    monkeypatch.setattr(run_mod, "SYNTH_CHUNK_FRAMES", 7)
    folder, _ = _synth(tmp_path / "runs", 2)
    assert _outputs(folder) == per_log
    assert len([k for k in per_log if k.startswith("sidecars/")]) == 2
    assert not (folder / "work").exists()  # the intermediate pickles are gone


def test_an_interrupted_split_stage_resumes_to_the_same_bytes(
    per_log: dict[str, str], tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setattr(run_mod, "SYNTH_CHUNK_FRAMES", 7)
    runs = tmp_path / "runs"
    st = _state(runs, 2)
    cfg_dict = run_mod.synth_config_dict(st.cfg)

    # what a kill leaves: log 0 stored, log 1 simulated and partly rendered, a torn temp file
    def body_until_killed(folder: Path) -> dict[str, object]:
        store = str(folder / "store")
        run_mod._synth_task((cfg_dict, 0, store))
        n = run_mod._synth_sim_task((cfg_dict, 1, store))
        assert n > 7
        run_mod._synth_render_task((cfg_dict, 1, store, 0, 7))
        work = run_mod._synth_work(store, 1)
        (work / ".tmp-frames-00007-00014.pkl.x").write_bytes(b"torn")
        raise KeyboardInterrupt  # the stage never finishes

    orig = run_mod._stage

    def interrupted(st_: RunState, name: str, inputs: object, config: object, body: object) -> object:
        return orig(st_, name, inputs, config, body_until_killed)

    monkeypatch.setattr(run_mod, "_stage", interrupted)
    with pytest.raises(KeyboardInterrupt):
        stage_synth(st)
    st.executor.shutdown()
    monkeypatch.setattr(run_mod, "_stage", orig)

    # the rerun must not redo what exists: count the frames it renders
    rendered: list[tuple[int, int, int]] = []
    real_render = run_mod._synth_render_task

    def counting(args: tuple) -> str:  # type: ignore[type-arg]
        if not run_mod._frames_path(args[2], args[1], args[3], args[4]).exists():
            rendered.append((args[1], args[3], args[4]))
        return real_render(args)

    monkeypatch.setattr(run_mod, "_synth_render_task", counting)
    st = _state(runs, 1)  # in this process (the counting wrapper is not importable in a worker)
    # the split path (the config says 2 workers) with one real slot: the maps run in this process
    st.cfg = load_pipeline_config("demo", None, [*SMALL, "workers=2", f"runs_dir={runs}"])
    try:
        res = stage_synth(st)
    finally:
        st.executor.shutdown()
    folder, summary = res.folder, res.summary
    assert not st.failures
    assert len(summary["resumed_logs"]) == 1  # log 0, stored before the kill
    assert rendered and all(i == 1 and k0 >= 7 for i, k0, _ in rendered)
    assert _outputs(folder) == per_log


def test_a_log_whose_simulation_fails_is_reported_and_the_others_are_stored(
    tmp_path: Path, monkeypatch
) -> None:
    real_sim = run_mod._synth_sim_task

    def sim_fails_for_log_1(args: tuple) -> int:  # type: ignore[type-arg]
        if args[1] == 1:
            raise RuntimeError("simulated crash")
        return real_sim(args)

    monkeypatch.setattr(run_mod, "_synth_sim_task", sim_fails_for_log_1)
    st = _state(tmp_path / "runs", 1)
    st.cfg = load_pipeline_config("demo", None, [*SMALL, "workers=2", f"runs_dir={tmp_path / 'runs'}"])
    try:
        res = stage_synth(st)
    finally:
        st.executor.shutdown()
    assert [f["item"] for f in st.failures] == ["log 1"]
    assert "simulated crash" in st.failures[0]["error"]
    assert len(res.summary["logs"]) == 1 and res.summary["failed"] == 1


@pytest.mark.slow
def test_kill_9_during_the_split_synth_stage_then_rerun_gives_the_same_store(
    per_log: dict[str, str], tmp_path: Path
) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    runs = tmp_path / "runs"
    off = [f"datasets.{d}=false" for d in ("caigate", "drivevqa", "reasoningvqa", "planner_cache", "exports")]
    cmd = [
        sys.executable, "-m", "pipelines.cli", "run", "--preset", "demo", "--runs-dir", str(runs),
        "--workers", "2", "--quiet", *SMALL, *off, "report=false", f"cards_root={tmp_path / 'cards'}",
    ]  # fmt: skip
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    killed = False
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if list(runs.glob("synth/*/work/*/frames-*.pkl")):
                os.killpg(proc.pid, signal.SIGKILL)  # the run and its workers
                killed = True
                break
            time.sleep(0.002)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert killed, "the run ended before the synth stage could be interrupted"
    (folder,) = runs.glob("synth/*")
    assert not (folder / "_stage.json").exists()
    p = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert _outputs(folder) == per_log
