"""The trainer end to end on the datasets the toolkit really produces (not random rows).

One module-scope fixture builds a scene store of three hand-made logs with a calibrated
four-camera rig, then DriveVQA (``drivevqa.build``), ReasoningVQA (``reasoningvqa.annotate``, rule
backend) and the planning cache (``planner.cache.build_cache``) from it, and runs the CLI in
process: stage 0 on the cache, stage 1 on DriveVQA, stage 2 on ReasoningVQA + DriveVQA, stage 3 on
the cache initialised from stages 0 and 2, ``info`` and ``predict``. The log ids put two logs in
train, one in val and none in test, so the empty-split paths run too.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from drivecore.errors import ConfigError
from drivecore.schema import CameraInfo
from drivecore.shards import open_dataset
from planner.cli import _sources, main
from planner.features import collate
from planner.train import TrainConfig, train
from planner.train.data import SampleAdapter, open_source, pad_cameras
from planner.vlm import VLMConfig
from planner.vlm.model import VLMPlanner
from planner.vlm.prompt import prepare_images, scale_intrinsics
from tests.drivecore.test_features_logs import straight_log, turn_log
from tests.drivevqa.helpers import CAMS, store_of, with_cameras
from tests.planner.helpers import save_tiny_llama_and_clip

IMG_W, IMG_H = 48, 24
CAM_YAW = {"CAM_F0": 0.0, "CAM_L0": np.pi / 2, "CAM_R0": -np.pi / 2, "CAM_B0": np.pi}


def _ego_from_camera(name: str) -> np.ndarray:
    yaw = CAM_YAW[name]
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical -> ego
    m[:3, 3] = (1.5 if name == "CAM_F0" else 0.5, 0.0, 1.6)
    return m


def _rigged(log):
    """``with_cameras`` images plus a real, per-camera-distinct pinhole calibration."""
    log = with_cameras(log, every=2)
    log.cameras = [
        CameraInfo(
            c, IMG_W, IMG_H, [[30.0 + i, 0, IMG_W / 2], [0, 28.0, IMG_H / 2], [0, 0, 1]], _ego_from_camera(c)
        )
        for i, c in enumerate(CAMS)
    ]
    return log


def _losses(run: Path) -> list[float]:
    with (run / "train_log.csv").open() as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    from drivevqa.build import build
    from drivevqa.generate import DriveVQAConfig
    from planner.cache import CacheConfig, build_cache
    from reasoningvqa.annotate import AnnotateConfig, annotate

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("real")
    accel = straight_log(speed=lambda t: 4.0 + 1.0 * t, n_steps=150, log_id="straight-2")  # -> val
    logs = [_rigged(turn_log("left", n_steps=150)), _rigged(turn_log("right", n_steps=150)), _rigged(accel)]
    store = store_of(root, logs)
    d = {"root": root, "store": store}
    d["dvqa_manifest"] = build([store], root / "drivevqa", DriveVQAConfig(), progress=False)
    d["rvqa_report"] = annotate([store], root / "reasoningvqa", AnnotateConfig())
    d["cache_manifest"] = build_cache([store], root / "cache", CacheConfig(), progress=False)
    d["dvqa"], d["rvqa"], d["cache"] = root / "drivevqa", root / "reasoningvqa", root / "cache"
    runs = root / "runs"
    common = ["--steps", "3", "--batch-size", "2", "--quiet"]
    rc = {}
    rc["s0"] = main(["train", "--stage", "0", "--data", str(d["cache"]), "--out", str(runs / "s0"), *common])
    rc["s1"] = main(["train", "--stage", "1", "--data", str(d["dvqa"]), "--out", str(runs / "s1"), *common])
    rc["s2"] = main(
        ["train", "--stage", "2", "--data", str(d["rvqa"]), str(d["dvqa"]), "--out", str(runs / "s2")]
        + ["--init-vlm", str(runs / "s1" / "final"), *common]
    )
    rc["s3"] = main(
        ["train", "--stage", "3", "--data", str(d["cache"]), "--out", str(runs / "s3")]
        + ["--init-planner", str(runs / "s0" / "final"), "--init-vlm", str(runs / "s2" / "final"), *common]
    )
    d["rc"], d["runs"] = rc, runs
    return d


def test_the_real_datasets_have_rows_and_an_empty_test_split(real):
    for key in ("dvqa_manifest", "cache_manifest"):
        n = real[key]["counts"]["samples"]
        assert n["train"] > 0 and n["val"] > 0 and n["test"] == 0, (key, n)
    assert real["rvqa_report"].written > 0
    assert len(open_dataset(real["cache"], split="test")) == 0


def test_cache_rows_decode_images_and_use_their_calibration(real):
    ds = open_dataset(real["cache"], split="train")
    row = ds[0]
    s = SampleAdapter(3, "gameformer", 64)(ds, 0)
    assert s["images"].shape == (4, 3, 64, 64)
    # the images are the shard image store's JPEGs, decoded and resized
    assert np.allclose(s["images"], prepare_images(ds.row_images(row), 64))
    assert len({float(s["images"][i, 1].mean()) for i in range(4)}) == 4  # the per-camera stripes
    calib = row["camera_calibration"]
    for i, cam in enumerate(row["cameras"]):
        K = scale_intrinsics(np.asarray([calib[cam]["K"]], np.float32), np.array([[IMG_W, IMG_H]]), 64)[0]
        assert np.allclose(s["camera_intrinsics"][i], K)
        assert np.allclose(s["camera_ego_from_camera"][i], _ego_from_camera(cam))
    assert s["instruction"] == row["instruction_gt"]
    # the route-derived instruction for inference
    s_route = SampleAdapter(3, "gameformer", 64, instruction_keys=("instruction_route",))(ds, 0)
    assert s_route["instruction"] == row["instruction_route"]


def test_drivevqa_rows_tokenise_and_fall_back_to_the_named_rig(real):
    ds = open_dataset(real["dvqa"], split="train")
    ad = SampleAdapter(1, "gameformer", 64)
    samples = [ad(ds, i) for i in range(2)]
    s = samples[0]
    assert s["images"].shape == (4, 3, 64, 64) and "gf_ego_past" not in s
    # no calibration in DriveVQA rows: cameras point where their names say (optical axis = col 2)
    axis = {cam: s["camera_ego_from_camera"][i, :3, 2] for i, cam in enumerate(ds[0]["cameras"])}
    assert axis["CAM_F0"][0] > 0.99 and axis["CAM_B0"][0] < -0.99
    assert axis["CAM_L0"][1] > 0.8 and axis["CAM_R0"][1] < -0.8
    torch.manual_seed(0)
    m = VLMPlanner("gameformer-tiny", VLMConfig())
    # byte-level BPE: real question text (digits, signs, brackets, capitals) round-trips
    ids = m.tokenizer(s["question"], add_special_tokens=False)["input_ids"]
    assert m.tokenizer.decode(ids)[1:] == s["question"]  # [1:]: the byte-level prefix space
    # an over-long question keeps its head and its tail (the ask and the "answer:" cue)
    long_q = f"question: {s['question']} {s['question']} answer:"
    cut = m.tokenizer.decode(m._ids(long_q, tail=32))
    assert len(m._ids(long_q, tail=32)) == m.cfg.max_text_tokens
    assert cut.strip().startswith("question: Ego state") and cut.endswith("indicator. answer:")
    loss, _ = m.lm_loss(collate(samples))
    assert torch.isfinite(loss) and float(loss.detach()) > 0


def test_every_stage_trains_through_the_cli(real):
    assert real["rc"] == {"s0": 0, "s1": 0, "s2": 0, "s3": 0}
    for name in ("s0", "s1", "s2", "s3"):
        run = real["runs"] / name
        assert (run / "final" / "model.safetensors").is_file()
        losses = _losses(run)
        assert len(losses) == 3 and all(math.isfinite(x) and x > 0 for x in losses), (name, losses)
    # the cache has a val split: stages 0 and 3 evaluate on it (plan ADE in metres)
    for name in ("s0", "s3"):
        with (real["runs"] / name / "val_log.csv").open() as f:
            val = list(csv.DictReader(f))
        assert val and float(val[-1]["val_ade_m"]) > 0
    # stage 2 mixed ReasoningVQA with a share of DriveVQA
    n_r = len(open_source(str(real["rvqa"]), "train"))
    mixed = _sources([str(real["rvqa"]), str(real["dvqa"])], "train", 2, 0.3, 0)
    assert len(mixed) == n_r + round(0.3 * n_r)


def test_stage3_starts_from_stage0_and_stage2_weights(real):
    from planner.train.checkpoint import read_config
    from planner.train.loop import build_model

    runs = real["runs"]
    cfg = read_config(runs / "s3" / "final")
    assert cfg.init_planner.endswith("s0/final") and cfg.init_vlm.endswith("s2/final")
    model = build_model(cfg)
    p0 = load_file(str(runs / "s0" / "final" / "model.safetensors"))
    sd = model.planner.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in p0.items())
    p2 = load_file(str(runs / "s2" / "final" / "model.safetensors"))
    p1 = load_file(str(runs / "s1" / "final" / "model.safetensors"))
    lora = [k for k in p2 if "lora_B" in k]
    assert lora and all(torch.equal(model.state_dict()[k], p2[k]) for k in lora)
    # stage 2 continued from stage 1 (LoRA B starts at zero, so equality would mean "not loaded")
    assert any(not torch.equal(p1[k], torch.zeros_like(p1[k])) for k in lora)


def test_info_and_predict_on_the_real_cache(real, capsys):
    runs, cache = real["runs"], real["cache"]
    capsys.readouterr()
    assert main(["info", str(runs / "s3")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["stage"] == 3 and info["step"] == 3 and info["parameters"] > info["planner_parameters"] > 0
    q = "What should the ego vehicle do next?"
    assert main(["predict", str(runs / "s3"), str(cache), "--limit", "2", "--answer", q]) == 0
    recs = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    val = open_dataset(cache, split="val")
    assert [r["sample_id"] for r in recs] == [val[i]["sample_id"] for i in range(2)]
    for r, i in zip(recs, range(2)):
        assert np.asarray(r["plan_xyyaw"]).shape == (80, 3)
        assert isinstance(r["answer"], str) and r["question"] == q
        assert r["instruction"] == val[i]["instruction_route"]  # inference never sees the future
    # a stage-1 checkpoint answers DriveVQA rows' own questions
    assert (
        main(["predict", str(runs / "s1"), str(real["dvqa"]), "--limit", "1", "--max-new-tokens", "4"]) == 0
    )
    rec = json.loads(capsys.readouterr().out)
    ds = open_dataset(real["dvqa"], split="val")
    assert rec["question"] == ds[0]["question"] and rec["reference_answer"] == ds[0]["answer"]
    assert "plan_xyyaw" not in rec
    # an empty split is a clear error, not a traceback
    assert main(["predict", str(runs / "s0"), str(cache), "--split", "test"]) == 2
    assert "no rows" in capsys.readouterr().err


def test_training_on_an_empty_split_is_a_clear_error(real, tmp_path):
    empty = open_source(str(real["cache"]), "test")
    with pytest.raises(ConfigError, match="no rows"):
        train(
            TrainConfig(stage=0, steps=1), empty, tmp_path / "r", data_names=[str(real["cache"])], quiet=True
        )


def test_stage0_and_stage1_overfit_two_real_rows(real, tmp_path):
    from planner.train.data import ListIndex

    cache = ListIndex(open_dataset(real["cache"], split="train"), np.array([0, 1]))
    cfg0 = TrainConfig(
        stage=0, steps=30, batch_size=2, lr=3e-3, min_lr_ratio=1.0, planner_overrides={"dropout": 0.0}
    )
    l0 = train(cfg0, cache, tmp_path / "s0", quiet=True).losses
    assert l0[-1] <= 0.2 * l0[0], (l0[0], l0[-1])
    dv = ListIndex(open_dataset(real["dvqa"], split="train"), np.array([0, 1]))
    cfg1 = TrainConfig(
        stage=1,
        steps=30,
        batch_size=2,
        lr=1e-2,
        min_lr_ratio=1.0,
        vlm=VLMConfig(lora_dropout=0.0, max_text_tokens=48),
    )
    l1 = train(cfg1, dv, tmp_path / "s1", quiet=True).losses
    assert l1[-1] <= 0.2 * l1[0], (l1[0], l1[-1])


def test_train_demo_reports_real_numbers_and_guides_stage3_with_the_vlm(real, tmp_path):
    from pipelines.train_stage import train_demo

    rep = train_demo(
        real["cache"],
        real["dvqa"],
        real["rvqa"],
        tmp_path,
        stage0_steps=3,
        stage3_steps=2,
        batch_size=2,
        vlm_steps=2,
    )
    st = rep["stages"]
    assert list(st) == ["stage0", "stage1", "stage2", "stage3"] and rep["vlm_guidance"] == "stage2"
    for name, s in st.items():
        assert math.isfinite(s["loss_first"]) and math.isfinite(s["loss_last"]) and s["samples_per_s"] > 0
        assert _losses(tmp_path / name)[0] == pytest.approx(s["loss_first"], rel=1e-4)
        assert len(rep["loss_curves"][name]) == s["steps"]
    assert st["stage0"]["val"]["val_ade_m"] > 0 and st["stage3"]["val"]["val_ade_m"] > 0
    assert st["stage3"]["init_vlm"] == str(tmp_path / "stage2" / "final")
    assert st["stage3"]["init_planner"] == str(tmp_path / "stage0" / "final")
    assert rep["stage3_loss"]["first"] == st["stage3"]["loss_first"]
    # without VQA datasets the guidance stays untrained, stages 1 and 2 are skipped
    rep2 = train_demo(
        real["cache"], None, None, tmp_path / "plain", stage0_steps=1, stage3_steps=1, batch_size=2
    )
    assert list(rep2["stages"]) == ["stage0", "stage3"] and rep2["vlm_guidance"] == "untrained"


def test_batches_mixing_camera_counts_pad_and_mask_the_missing_cameras():
    from planner.testing import random_vqa_rows
    from planner.train.data import ListSource

    rows = [*random_vqa_rows(1, 0, n_cams=4), *random_vqa_rows(1, 1, n_cams=2)]
    src = ListSource(rows)
    ad = SampleAdapter(1, "gameformer", 64)
    samples = [ad(src, 0), ad(src, 1)]
    padded = pad_cameras(samples)
    assert pad_cameras([samples[0], samples[0]])[0] is samples[0]  # agreeing samples: untouched
    assert padded[1]["images"].shape == (4, 3, 64, 64)
    assert padded[1]["camera_valid"].tolist() == [True, True, False, False]
    torch.manual_seed(0)
    m = VLMPlanner("gameformer-tiny", VLMConfig()).eval()
    with torch.no_grad():
        both = m.image_tokens(collate(padded))
        alone = m.image_tokens(collate([samples[1]]))
        unmasked = m.image_tokens({k: v for k, v in collate(padded).items() if k != "camera_valid"})
    # the padding is invisible: the 2-camera sample's tokens equal those it gets on its own
    assert torch.allclose(both[1], alone[0], atol=1e-5)
    assert not torch.allclose(unmasked[1], alone[0], atol=1e-3)
    loss, _ = m.lm_loss(collate(padded))
    assert torch.isfinite(loss)


@pytest.mark.parametrize("variant", ["gameformer-tiny", "plantf-tiny"])
def test_guided_planner_on_real_rows_equals_its_base_at_init(real, variant):
    from planner.models.registry import family

    ds = open_dataset(real["cache"], split="train")
    ad = SampleAdapter(3, family(variant), 64)
    batch = collate(pad_cameras([ad(ds, i) for i in range(2)]))
    torch.manual_seed(0)
    m = VLMPlanner(variant, VLMConfig()).eval()
    with torch.no_grad():
        guided, vout = m(batch)
        base = m.planner(batch)
    assert guided["plan"].shape == (2, 80, 3) and vout.guidance.shape == (2, 1, m.planner.dim)
    assert torch.equal(guided["plan"], base["plan"]) and vout.guidance.abs().sum() > 0
    loss, parts = m.guided_loss(batch)
    assert torch.isfinite(loss) and "aux_total" in parts


def test_pretrained_llm_and_clip_load_through_the_cli_paths(real, tmp_path, capsys):
    llm_dir, vis_dir, llama, _ = save_tiny_llama_and_clip(tmp_path)
    run = tmp_path / "run"
    args = ["train", "--stage", "1", "--data", str(real["dvqa"]), "--out", str(run), "--steps", "2"]
    args += ["--batch-size", "2", "--llm-path", str(llm_dir), "--vision-path", str(vis_dir), "--quiet"]
    assert main(args) == 0
    saved = load_file(str(run / "final" / "model.safetensors"))
    # frozen pretrained weights reload from their paths: only LoRA (and trained parts) are saved
    assert not any(k.startswith("llm.") and "lora_" not in k for k in saved)
    assert not any(k.startswith("vision.") for k in saved)
    assert any("lora_B" in k and not torch.equal(v, torch.zeros_like(v)) for k, v in saved.items())
    from planner.cli import load_model

    model, cfg = load_model(run)
    assert cfg.vlm.llm_path == str(llm_dir) and model.hidden == 48 and model.vision.image_size == 32
    q = dict(model.llm.named_parameters())
    key = next(k for k in q if k.endswith("layers.0.self_attn.q_proj.base_layer.weight"))
    assert torch.equal(q[key], llama.model.layers[0].self_attn.q_proj.weight)  # LoRA left it frozen
    capsys.readouterr()
    assert main(["predict", str(run), str(real["dvqa"]), "--limit", "1", "--max-new-tokens", "2"]) == 0
    assert "answer" in json.loads(capsys.readouterr().out)


def test_stage3_on_real_rows_killed_and_resumed_matches_uninterrupted(real, tmp_path):
    # dropout (planner and LoRA) left on: the restored RNG state must reproduce the same masks
    cfg = TrainConfig(
        stage=3,
        steps=4,
        batch_size=2,
        lr=1e-3,
        ckpt_every=2,
        init_planner=str(real["runs"] / "s0" / "final"),
        init_vlm=str(real["runs"] / "s2" / "final"),
    )
    src = open_source(str(real["cache"]), "train")
    full = train(cfg, src, tmp_path / "full", quiet=True)
    train(cfg, src, tmp_path / "part", stop_after=2, quiet=True)
    rest = train(cfg, src, tmp_path / "part", quiet=True)
    assert rest.losses == full.losses[2:]
    a = load_file(str(tmp_path / "full" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
