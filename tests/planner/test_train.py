from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from planner.features import collate
from planner.train import TrainConfig, build_model, train
from planner.train.checkpoint import latest_checkpoint, load_weights, save_checkpoint
from planner.train.config import lr_at
from planner.train.data import MixedSource, SampleAdapter, random_source
from planner.vlm import VLMConfig

REPO = Path(__file__).resolve().parents[2]
NO_DROP = {"dropout": 0.0}


@pytest.fixture(scope="module")
def vqa_source():
    return random_source(4, 0, with_vqa=True)


def _overfit(cfg: TrainConfig, source, tmp: Path) -> list[float]:
    res = train(cfg, source, tmp, quiet=True)
    return res.losses


@pytest.mark.parametrize(
    "variant,lr,steps",
    [("gameformer-tiny", 3e-3, 25), ("plantf-tiny", 2e-2, 60)],
)
def test_stage0_overfits_a_tiny_batch(variant, lr, steps, tmp_path):
    over = {"dropout": 0.0, "state_dropout": 0.0} if variant.startswith("plantf") else NO_DROP
    cfg = TrainConfig(
        stage=0, variant=variant, steps=steps, batch_size=2, lr=lr, min_lr_ratio=1.0, planner_overrides=over
    )
    losses = _overfit(cfg, random_source(2), tmp_path)
    assert losses[-1] <= 0.2 * losses[0], (losses[0], losses[-1])


@pytest.mark.parametrize("stage", [1, 2])
def test_vqa_stages_overfit(stage, vqa_source, tmp_path):
    cfg = TrainConfig(
        stage=stage, steps=40, batch_size=2, lr=1e-2, min_lr_ratio=1.0, vlm=VLMConfig(lora_dropout=0.0)
    )
    src = random_source(2, 0, with_vqa=True)
    if stage == 2:  # one "ReasoningVQA" row plus a share of "DriveVQA" rows
        src = MixedSource([random_source(1, 5, with_vqa=True)], [vqa_source], share=1.0, seed=0)
        assert len(src) == 2
    losses = _overfit(cfg, src, tmp_path)
    assert losses[-1] <= 0.2 * losses[0], (losses[0], losses[-1])


def test_stage3_overfits_from_stage0_and_stage2(vqa_source, tmp_path):
    s0 = TrainConfig(stage=0, steps=2, batch_size=2, lr=1e-3, planner_overrides=NO_DROP)
    train(s0, vqa_source, tmp_path / "s0", quiet=True)
    s2 = TrainConfig(stage=2, steps=2, batch_size=2, lr=1e-3, planner_overrides=NO_DROP)
    train(s2, vqa_source, tmp_path / "s2", quiet=True)
    cfg = TrainConfig(
        stage=3,
        steps=25,
        batch_size=2,
        lr=3e-3,
        min_lr_ratio=1.0,
        planner_overrides=NO_DROP,
        init_planner=str(tmp_path / "s0" / "final"),
        init_vlm=str(tmp_path / "s2" / "final"),
    )
    model = build_model(cfg)
    p0 = load_file(str(tmp_path / "s0" / "final" / "model.safetensors"))
    assert torch.equal(model.planner.state_dict()["plan_head.3.weight"], p0["plan_head.3.weight"])
    p2 = load_file(str(tmp_path / "s2" / "final" / "model.safetensors"))
    k = next(k for k in p2 if "lora_B" in k)
    assert torch.equal(model.state_dict()[k], p2[k])
    losses = _overfit(cfg, random_source(2, 0, with_vqa=True), tmp_path / "s3")
    assert losses[-1] <= 0.2 * losses[0], (losses[0], losses[-1])


def test_lr_schedule_warmup_and_cosine():
    cfg = TrainConfig(steps=100, lr=1.0, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_at(cfg, 0) == pytest.approx(0.1)
    assert lr_at(cfg, 9) == pytest.approx(1.0)
    assert lr_at(cfg, 10) == pytest.approx(1.0)
    assert lr_at(cfg, 100) == pytest.approx(0.1)
    assert lr_at(cfg, 30) > lr_at(cfg, 60) > lr_at(cfg, 90)


@pytest.mark.parametrize("stage", [0, 3])
def test_checkpoint_roundtrip_gives_identical_outputs(stage, vqa_source, tmp_path):
    cfg = TrainConfig(stage=stage, steps=1, batch_size=2)
    model = build_model(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():  # make it differ from a fresh init
            p.add_(0.01 * torch.randn_like(p))
    save_checkpoint(tmp_path / "ck", model, cfg, 1)
    other = build_model(dataclasses.replace(cfg, seed=7)).eval()
    load_weights(other, tmp_path / "ck", cfg)
    ad = SampleAdapter(stage, "gameformer", 64 if stage else None)
    batch = collate([ad(vqa_source, i) for i in range(2)])
    with torch.no_grad():
        a = model(batch) if stage == 0 else model(batch)[0]
        b = other(batch) if stage == 0 else other(batch)[0]
    assert torch.equal(a["plan"], b["plan"])


@pytest.mark.parametrize("variant", ["gameformer-tiny", "plantf-tiny"])
def test_killed_and_resumed_run_matches_uninterrupted(variant, tmp_path):
    # dropout left on: the restored RNG state must reproduce the same masks
    cfg = TrainConfig(
        stage=0, variant=variant, steps=6, batch_size=2, lr=1e-3, grad_accum=2, warmup_steps=2, ckpt_every=2
    )
    src = random_source(5)
    full = train(cfg, src, tmp_path / "full", quiet=True)
    part = train(cfg, src, tmp_path / "part", stop_after=3, quiet=True)
    assert part.step == 3 and latest_checkpoint(tmp_path / "part").name == "step-00000003"
    rest = train(cfg, src, tmp_path / "part", quiet=True)
    assert rest.step == 6 and len(rest.losses) == 3
    assert rest.losses == full.losses[3:]
    a = load_file(str(tmp_path / "full" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    log = (tmp_path / "part" / "train_log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in log[1:]] == ["1", "2", "3", "4", "5", "6"]
    again = train(cfg, src, tmp_path / "part", quiet=True)  # a finished run: nothing to do
    assert again.losses == [] and again.step == 6
    c = load_file(str(tmp_path / "part" / "final" / "model.safetensors"))
    assert all(torch.equal(a[k], c[k]) for k in a)


def test_cli_train_info_predict(tmp_path, capsys):
    from planner.cli import main

    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--stage",
                "0",
                "--data",
                "random:4",
                "--out",
                str(run),
                "--steps",
                "2",
                "--batch-size",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    assert (run / "final" / "model.safetensors").is_file() and (run / "train_log.csv").is_file()
    capsys.readouterr()
    assert main(["info", str(run / "final")]) == 0
    assert '"step": 2' in capsys.readouterr().out
    assert main(["predict", str(run), "random:2", "--limit", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and '"plan_xyyaw"' in lines[0]
    assert main(["info", str(tmp_path / "nope")]) == 2


@pytest.mark.slow
def test_ddp_two_process_gloo_matches_single_process(tmp_path):
    args = [
        "train",
        "--stage",
        "0",
        "--data",
        "random:8",
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--quiet",
        "--set",
        "planner_overrides.dropout=0.0",
        "lr=0.001",
        "--no-resume",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    single = subprocess.run(
        [sys.executable, "-m", "planner.cli", *args, "--out", str(tmp_path / "one")],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            "29517",
            "-m",
            "planner.cli",
            *args,
            "--out",
            str(tmp_path / "two"),
        ],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    import csv

    def losses(run):
        with (run / "train_log.csv").open() as f:
            return [float(r["loss"]) for r in csv.DictReader(f)]

    # the same global batches: equal losses; equal weights up to float summation order
    assert losses(tmp_path / "one") == pytest.approx(losses(tmp_path / "two"), rel=1e-5)
    a = load_file(str(tmp_path / "one" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "final" / "model.safetensors"))
    # Adam normalises each gradient element, so an element whose gradient is ~0 can move by up to
    # lr = 1e-3 on float summation noise alone; require nearly all elements to agree tightly
    diffs = torch.cat([(a[k].float() - b[k].float()).abs().flatten() for k in a])
    assert float(diffs.max()) < 1e-3
    assert float((diffs > 1e-5).float().mean()) < 0.01


def test_cli_vlm_checkpoint_reloads_with_its_tokenizer_and_answers(tmp_path, capsys):
    from planner.cli import main

    run = tmp_path / "s1"
    args = [
        "train",
        "--stage",
        "1",
        "--data",
        "random-vqa:2",
        "--out",
        str(run),
        "--steps",
        "1",
        "--batch-size",
        "2",
    ]
    assert main([*args, "--quiet", "--set", "vlm.num_queries=4"]) == 0
    assert (run / "final" / "tokenizer" / "tokenizer.json").is_file()
    capsys.readouterr()
    assert (
        main(["predict", str(run / "final"), "random-vqa:1", "--limit", "1", "--answer", "what is ahead ?"])
        == 0
    )
    rec = capsys.readouterr().out.strip().splitlines()
    assert len(rec) == 1 and '"answer"' in rec[0] and '"plan_xyyaw"' in rec[0]
    assert main(["info", str(run)]) == 0
    assert '"num_queries": 4' in capsys.readouterr().out


@pytest.mark.parametrize("stage", [0, 3])
def test_prefetching_batches_trains_the_same_weights(stage, tmp_path):
    """Loading batches ahead in a thread changes neither the batches nor the RNG stream that
    dropout draws from (dropout stays on here): the same losses and bit-identical weights."""
    cfg = TrainConfig(stage=stage, steps=4, batch_size=2, lr=1e-3, grad_accum=2 if stage == 0 else 1)
    src = random_source(6, 0, with_vqa=stage == 3)
    runs = {k: train(cfg, src, tmp_path / f"p{k}", quiet=True, prefetch=k) for k in (0, 2)}
    assert runs[0].losses == runs[2].losses and len(runs[0].losses) == 4
    a = load_file(str(tmp_path / "p0" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "p2" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
