"""Visual-only cues (hidden lights / obstacles + sidecar), determinism and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivecore.schema import AgentType, TrafficLightState
from drivecore.store import SceneStore
from drivecore.synth.config import SynthConfig
from drivecore.synth.generate import generate, synth_main
from drivecore.synth.scenarios import SCENARIO_KINDS

OBSTACLE_KINDS = ("stopped_vehicle", "road_work_cones", "fallen_cargo", "ped_between_parked")


def test_hidden_obstacles_absent_from_recorded_present_in_truth(sim) -> None:
    cfg = SynthConfig(seed=5, duration_s=8.0, hide_obstacles=True)
    for kind in OBSTACLE_KINDS:
        res = sim(cfg, SCENARIO_KINDS.index(kind))
        hidden = {h["id"] for h in res.sidecar["hidden_agents"]}
        assert hidden, kind
        truth_ids, rec_ids = set(res.truth.agents.ids), set(res.recorded.agents.ids)
        assert hidden <= truth_ids
        assert not hidden & rec_ids
        assert truth_ids - hidden == rec_ids
        assert set(res.render_extras.ids) == hidden
        if kind == "ped_between_parked":
            types = {res.truth.agents.types[res.truth.agents.ids.index(h)] for h in hidden}
            assert types == {int(AgentType.PEDESTRIAN)}
        reasons = {h["reason"] for h in res.sidecar["hidden_agents"]}
        assert len(reasons) == 1


def test_without_hiding_obstacles_are_recorded(sim) -> None:
    cfg = SynthConfig(seed=5, duration_s=8.0)
    res = sim(cfg, SCENARIO_KINDS.index("fallen_cargo"))
    assert not res.sidecar["hidden_agents"]
    assert res.truth.agents.ids == res.recorded.agents.ids
    assert (res.recorded.agents.types == int(AgentType.STATIC_OBJECT)).any()


def test_hidden_lights_are_unknown_in_recorded_only(sim) -> None:
    cfg = SynthConfig(seed=5, duration_s=6.0, hide_lights=True)
    res = sim(cfg, 0)
    rec, tru = res.recorded.traffic_lights, res.truth.traffic_lights
    assert len(rec) == len(tru) > 0 and rec.lane_ids == tru.lane_ids
    assert (rec.states == int(TrafficLightState.UNKNOWN)).all()
    assert set(np.unique(tru.states)) & {int(TrafficLightState.RED), int(TrafficLightState.GREEN)}
    assert res.sidecar["hide_lights"] and res.sidecar["hidden_light_rows"] == len(rec)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_store_bytes_and_sidecar(tmp_path: Path) -> None:
    cfg = SynthConfig(seed=7, n_logs=2, duration_s=3.0, hide_obstacles=True)
    a, b = tmp_path / "a", tmp_path / "b"
    # log 14 is an obstacle scenario; start the batch there via n_logs over indices 0..1 and 14
    generate(cfg, a, "store", progress=False, render=False)
    generate(cfg, b, "store", progress=False, render=False)
    ta, tb = _tree_bytes(a), _tree_bytes(b)
    assert ta.keys() == tb.keys() and ta == tb
    store = SceneStore(a)
    assert len(store) == 2
    lg = store.open(store.log_ids()[0]).load()
    assert lg.meta.source_format == "synth" and len(lg.ego) == cfg.n_steps
    side = json.loads((a / f"{store.log_ids()[0]}.hidden.json").read_text())
    assert side["log_id"] == store.log_ids()[0]
    other = tmp_path / "c"
    generate(SynthConfig(seed=8, n_logs=1, duration_s=3.0), other, "store", progress=False, render=False)
    assert _tree_bytes(other) != {k: v for k, v in ta.items() if k in _tree_bytes(other)}


def test_sidecar_file_matches_hidden_objects(tmp_path: Path) -> None:
    idx = SCENARIO_KINDS.index("stopped_vehicle")
    cfg = SynthConfig(seed=9, n_logs=idx + 1, duration_s=2.0, hide_obstacles=True)
    from drivecore.synth import generate as gen

    res, lg, _, _ = gen.build_log(cfg, idx, render=False)
    SceneStore(tmp_path).write(lg)
    stored = SceneStore(tmp_path).open(lg.meta.log_id).agents
    hidden = {h["id"] for h in res.sidecar["hidden_agents"]}
    assert hidden and not hidden & set(stored.ids)
    assert hidden <= set(res.truth.agents.ids)


@pytest.mark.parametrize(
    "argv",
    [
        ["--logs", "0", "--out", "x"],
        ["--logs", "two", "--out", "x"],
        ["--format", "zip", "--out", "x"],
        ["--cameras", "fisheye", "--out", "x"],
        ["--duration-s", "-3", "--out", "x"],
        ["--logs", "1"],
        ["--workers", "0", "--out", "x"],
    ],
)
def test_cli_bad_arguments_give_one_clear_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert synth_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmp synth: error:") and "\n" not in err


def test_cli_writes_logs(tmp_path: Path) -> None:
    out = tmp_path / "o"
    rc = synth_main(
        ["--logs", "1", "--duration-s", "2", "--out", str(out), "--quiet", "--no-render", "--seed", "1"]
    )
    assert rc == 0
    assert len(SceneStore(out)) == 1 and list(out.glob("*.hidden.json"))


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["store", "mcap"])
def test_rendered_output_is_deterministic(tmp_path: Path, fmt: str) -> None:
    pytest.importorskip("drivecore.synth.render")
    cfg = SynthConfig(seed=3, n_logs=1, duration_s=1.0, hide_obstacles=True)
    generate(cfg, tmp_path / "a", fmt, progress=False)
    generate(cfg, tmp_path / "b", fmt, progress=False)
    ta, tb = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert ta == tb and any(len(v) > 10_000 for v in ta.values())


@pytest.mark.parametrize("fmt", ["store", "mcap", "nuplan", "ros2", "scenarionet"])
def test_workers_give_the_same_output_as_one_process(tmp_path: Path, fmt: str) -> None:
    """Logs built in two worker processes are written in log order by the caller: the same
    files and bytes as one process (scenarionet keeps a folder-wide summary of all logs)."""
    cfg = SynthConfig(seed=4, n_logs=3, duration_s=2.0)
    one = generate(cfg, tmp_path / "one", fmt, progress=False, render=False)
    two = generate(cfg, tmp_path / "two", fmt, progress=False, render=False, workers=2)
    assert [p.relative_to(tmp_path / "one") for p in one] == [p.relative_to(tmp_path / "two") for p in two]
    ta, tb = _tree_bytes(tmp_path / "one"), _tree_bytes(tmp_path / "two")
    assert ta == tb and len([k for k in ta if k.endswith(".hidden.json")]) == 3


def test_rendering_workers_give_the_same_bytes_as_one_process(tmp_path: Path) -> None:
    """Cameras rendered in worker processes (each with its own renderer) give the JPEG bytes of
    one process's renderer."""
    pytest.importorskip("drivecore.synth.render")
    cfg = SynthConfig(seed=5, n_logs=2, duration_s=1.0, image_width=160, image_height=90, camera_hz=2.0)
    generate(cfg, tmp_path / "one", "store", progress=False)
    generate(cfg, tmp_path / "two", "store", progress=False, workers=2)
    ta, tb = _tree_bytes(tmp_path / "one"), _tree_bytes(tmp_path / "two")
    assert ta == tb
    assert sum(len(v) for k, v in ta.items() if k.endswith("images.bin")) > 10_000


def test_cli_unwritable_output_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert (
        synth_main(["--logs", "1", "--duration-s", "1", "--out", str(blocker), "--quiet", "--no-render"]) == 1
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("vlmp synth: error:") and str(blocker) in err and "\n" not in err


def _dies_on_log_1(cfg: SynthConfig, log_index: int, render: bool):  # type: ignore[no-untyped-def]
    """Run in a worker process in place of the real builder: exits like an out-of-memory kill.
    (The worker imports the module afresh, so its ``_built_log`` is the real one.)"""
    import os

    from drivecore.synth.generate import _built_log

    if log_index == 1:
        os._exit(137)
    return _built_log(cfg, log_index, render)


def test_a_dead_worker_is_one_clear_error(tmp_path: Path, monkeypatch) -> None:
    import drivecore.synth.generate as gen
    from drivecore.errors import DriveCoreError

    monkeypatch.setattr(gen, "_built_log", _dies_on_log_1)
    cfg = SynthConfig(seed=4, n_logs=3, duration_s=1.0)
    with pytest.raises(DriveCoreError, match=r"worker process died \(out of memory\?\) before log [01] "):
        generate(cfg, tmp_path / "o", "store", progress=False, render=False, workers=2)
