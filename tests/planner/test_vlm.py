from __future__ import annotations

import numpy as np
import pytest
import torch

from planner.features import collate
from planner.testing import random_camera_rig, random_feature_sample, random_images
from planner.vlm import VLMConfig, VLMPlanner, trainable_for_stage
from planner.vlm.pe3d import PositionEncoding3D
from planner.vlm.prompt import navigation_instruction, prepare_images
from tests.planner.helpers import save_tiny_llama_and_clip


def _batch(n=2, cams=2):
    rows = []
    for i in range(n):
        r = random_feature_sample(3, i)
        r["images"] = prepare_images(random_images(3, i, cams, 64), 64)
        r.update(random_camera_rig(cams, 64, 64))
        r["question"], r["answer"] = "what is ahead ?", "a vehicle ."
        rows.append(r)
    return collate(rows)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return VLMPlanner("gameformer-tiny", VLMConfig()).eval()


def test_pe3d_lifts_patch_rays_into_the_ego_frame():
    cfg = VLMConfig(depth_bins=4)
    pe = PositionEncoding3D(cfg, grid=4, patch_px=16, out_dim=8)
    rig = random_camera_rig(1, 64, 64)
    K = torch.from_numpy(rig["camera_intrinsics"])[None]
    E = torch.from_numpy(rig["camera_ego_from_camera"])[None]
    pts = pe.points(K, E)  # (1, 1, 16, 4, 3)
    assert pts.shape == (1, 1, 16, 4, 3)
    # front camera: patch rays point forward (+x); depth grows along x; points are right of /
    # left of the centre as the patch column says (image left = ego +y)
    assert (pts[..., 0] > 1.5).all()
    assert torch.all(pts[0, 0, :, 1:, 0] > pts[0, 0, :, :-1, 0])
    assert pts[0, 0, 0, -1, 1] > 0 > pts[0, 0, 3, -1, 1]
    assert pe(K, E).shape == (1, 1, 16, 8)


def test_module_shapes(model):
    b = _batch()
    feats = model.vision(b["images"])
    assert feats.shape == (2, 2, 16, 32)
    pos = model.pe3d(b["camera_intrinsics"], b["camera_ego_from_camera"])
    assert pos.shape == (2, 2, 16, 64)
    q = model.qformer(feats, pos)
    assert q.shape == (2, 8, 64)
    assert model.qformer.reference_points.min() >= 0 and model.qformer.reference_points.max() <= 1
    img = model.image_tokens(b)
    assert img.shape == (2, 8, model.hidden)
    out = model.vlm_step(b)
    assert out.guidance.shape == (2, 1, 32) and out.hidden.shape == (2, model.hidden)
    assert out.aux["traffic_light"].shape == (2, 4) and out.aux["adjacent_lanes"].shape == (2, 2)


def test_guided_vlmplanner_at_init_equals_base_planner(model):
    b = _batch()
    with torch.no_grad():
        guided, vout = model(b)
        base = model.planner(b)  # no guidance tokens at all
    assert torch.equal(guided["plan"], base["plan"])
    assert vout.guidance.abs().sum() > 0


def test_cached_guidance_skips_the_vlm(model, monkeypatch):
    b = _batch()
    with torch.no_grad():
        _, vout = model(b)
        calls = []
        monkeypatch.setattr(model, "vlm_step", lambda *a, **k: calls.append(1))
        out, again = model(b, cached=vout)
    assert calls == [] and again is vout and out["plan"].shape == (2, 80, 3)


def test_lora_freezes_the_base_llm(model):
    trainable_for_stage(model, 1)
    for name, p in model.llm.named_parameters():
        is_adapter = "lora_" in name or "modules_to_save" in name
        assert p.requires_grad == is_adapter, name
    assert not any(p.requires_grad for p in model.planner.parameters())
    trainable_for_stage(model, 3)
    assert all(p.requires_grad for p in model.planner.parameters())


def test_last_k_guidance_tokens():
    torch.manual_seed(0)
    m = VLMPlanner("plantf-tiny", VLMConfig(guidance_tokens=3)).eval()
    b = _batch(cams=1)
    with torch.no_grad():
        out = m.vlm_step(b)
    assert out.guidance.shape == (2, 3, 32)


def test_pretrained_paths_load(tmp_path):
    llm_dir, vis_dir, llama, clip = save_tiny_llama_and_clip(tmp_path)
    m = VLMPlanner("gameformer-tiny", VLMConfig(llm_path=str(llm_dir), vision_path=str(vis_dir))).eval()
    assert m.hidden == 48 and m.vision.image_size == 32 and m.vision.hidden == 24
    ref = llama.model.layers[0].self_attn.q_proj.weight
    loaded = dict(m.llm.named_parameters())
    key = next(k for k in loaded if k.endswith("layers.0.self_attn.q_proj.base_layer.weight"))
    assert torch.equal(loaded[key], ref) and not loaded[key].requires_grad
    mine, ref_sd = m.vision.model.state_dict(), clip.state_dict()
    assert mine.keys() == ref_sd.keys() and all(torch.equal(mine[k], ref_sd[k]) for k in ref_sd)
    trainable_for_stage(m, 1)
    assert all(not p.requires_grad for n, p in m.llm.named_parameters() if "lora_" not in n)
    assert any(p.requires_grad for n, p in m.llm.named_parameters() if "lora_" in n)
    rows = []
    for i in range(2):
        r = random_feature_sample(0, i)
        r["images"] = prepare_images(random_images(0, i, 2, 80), 32)
        r["camera_intrinsics"] = random_camera_rig(2, 32, 32)["camera_intrinsics"]
        r["camera_ego_from_camera"] = random_camera_rig(2, 32, 32)["camera_ego_from_camera"]
        rows.append(r)
    with torch.no_grad():
        out, _ = m(collate(rows))
    assert out["plan"].shape == (2, 80, 3)


def test_navigation_instruction_left_is_positive():
    t = np.arange(1, 81) * 0.1
    straight = np.stack([5 * t, 0 * t, 0 * t], -1)
    assert navigation_instruction(straight) == "go straight in 40.0 meters. "
    left = straight.copy()
    left[40:, 2] = 0.8
    assert "turn left in" in navigation_instruction(left) and "right" not in navigation_instruction(left)
    assert navigation_instruction(np.zeros((80, 3))) == "stop. "
