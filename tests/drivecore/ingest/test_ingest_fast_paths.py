"""The shortcuts ingest takes for speed give the same answers as the full work: the per-camera
JPEG header cache, skipping the decode of repeated camera info, the vectorised agent assembly."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivecore.ingest import IngestOptions, create_source
from drivecore.ingest import ros_common as rc
from drivecore.ingest.profiles import load_profile
from drivecore.recording import write_log
from drivecore.schema import AgentType
from drivecore.store import SceneStore

from .mcap_ros_fixtures import demo_log, jpeg


def _assembler(tmp_path: Path) -> rc.LogAssembler:
    return rc.LogAssembler(tmp_path / "x.mcap", "mcap", SceneStore(tmp_path / "s"), load_profile("foxglove"))


def test_header_cache_still_catches_bad_later_images(tmp_path: Path) -> None:
    """After a good image fills the camera's header cache, a later image with a broken header
    (zero-size SOF), one without an end marker and a good one are judged as without the cache."""
    asm = _assembler(tmp_path)
    asm.verify_images = "none"  # only the structural check decides
    good = jpeg("CAM_F0", 1)
    asm.on_image("CAM_F0", 1, good, "jpeg", "")
    assert "CAM_F0" in asm._jpeg_header and good.startswith(asm._jpeg_header["CAM_F0"])
    bad_sof = bytearray(jpeg("CAM_F0", 2))
    i = bytes(bad_sof).index(b"\xff\xc0")
    bad_sof[i + 5 : i + 9] = b"\x00\x00\x00\x00"
    no_eoi = jpeg("CAM_F0", 3)[:-40]
    for t, data in ((2, bytes(bad_sof)), (3, no_eoi), (4, jpeg("CAM_F0", 4))):
        expect = rc.image_structure_ok(data, "jpeg")
        before = asm.dropped["image_undecodable"]
        asm.on_image("CAM_F0", t, data, "jpeg", "")
        assert (asm.dropped["image_undecodable"] == before) == expect, t
    assert asm.images["CAM_F0"] == 2
    asm.abort()


def test_header_end_is_where_the_scan_data_starts() -> None:
    good = jpeg("CAM_B0", 7)
    end = rc._jpeg_header_end(good)
    sos = good.index(b"\xff\xda")
    assert end == sos + 2 + int.from_bytes(good[sos + 2 : sos + 4], "big")
    assert rc._jpeg_header_end(good[:end]) == end  # only the header decides
    assert rc._jpeg_header_end(good[: end - 1]) == 0
    assert rc._jpeg_header_end(b"\xff\xd8" + b"\x00" * 64) == 0


def test_repeated_camera_info_not_decoded(tmp_path: Path, monkeypatch) -> None:
    """Camera info repeats with every image; only the first per camera is decoded, and the
    intrinsics come through as before."""
    log = demo_log(n_steps=20, controls=False, image_every=1)
    path = write_log(log, jpeg, "mcap", tmp_path / "rec", lanelet2=False)[0]
    calls: list[str] = []
    orig = rc._h_camera_info

    def counting(asm, role, cam, msg, log_t):  # type: ignore[no-untyped-def]
        calls.append(cam)
        return orig(asm, role, cam, msg, log_t)

    monkeypatch.setitem(rc.HANDLERS, "foxglove.CameraCalibration", counting)
    monkeypatch.setattr(rc, "_h_camera_info", counting)  # what needs_decode compares with
    store = SceneStore(tmp_path / "store")
    (rep,) = create_source("mcap").ingest(path, store, IngestOptions())
    assert sorted(calls) == sorted(c.name for c in log.cameras)  # once per camera
    got = store.open(rep.log_id).load()
    for src, c in zip(log.cameras, got.cameras, strict=True):
        np.testing.assert_array_equal(c.intrinsics, src.intrinsics)


def test_needs_decode(tmp_path: Path) -> None:
    asm = _assembler(tmp_path)
    assert rc.needs_decode(asm, rc._h_camera_info, "CAM_F0")
    asm.on_camera_info("CAM_F0", 64, 48, np.eye(3).reshape(-1), [], "cam_f0")
    assert not rc.needs_decode(asm, rc._h_camera_info, "CAM_F0")
    assert rc.needs_decode(asm, rc._h_camera_info, "CAM_B0")
    assert rc.needs_decode(asm, rc._h_camera_info, None)  # camera named by the message itself
    assert rc.needs_decode(asm, rc._h_compressed_image, "CAM_F0")


def test_agent_assembly_mixed_frames_and_repeats(tmp_path: Path) -> None:
    """World- and ego-frame observations, a repeated time (the later one wins), missing
    velocities (estimated) and non-finite poses (dropped), against values worked out here."""
    asm = _assembler(tmp_path)
    for k in range(10):
        t = 1_000_000_000 + k * 100_000_000
        asm.on_tf(t, "map", "base_link", (2.0 * k, 0.0, 0.0), np.array([1.0, 0.0, 0.0, 0.0]), False)
    t0 = 1_000_000_000
    for k in range(10):
        t = t0 + k * 100_000_000
        row = {"id": "a", "type": AgentType.VEHICLE, "x": 10.0 + k, "y": 1.0, "z": 0.0, "yaw": 3.5}
        row |= {"length": 4.0, "width": 2.0, "height": 1.5, "vx": None, "vy": None}
        if k % 2:  # the same agent seen in the ego frame: ego at x = 2k, yaw 0
            row = row | {"x": 10.0 + k - 2.0 * k}
            asm.on_objects(t, "base_link", [row])
        else:
            asm.on_objects(t, "map", [row])
    asm.on_objects(t0 + 300_000_000, "map", [{**row, "x": 99.0, "vx": 1.0, "vy": 0.0}])  # repeat: wins
    asm.on_objects(t0 + 400_000_000, "map", [{**row, "x": float("nan")}])  # dropped
    ego = asm._ego()
    ag = asm._agents(ego)
    assert ag.ids == ["a"] and asm.dropped["agent_pose_nonfinite"] == 1
    assert ag.valid[0].all()
    want_x = 10.0 + np.arange(10.0)
    want_x[3] = 99.0
    np.testing.assert_allclose(ag.x_m[0], want_x, atol=1e-9)
    np.testing.assert_allclose(ag.yaw_rad[0], 3.5 - 2 * np.pi, atol=1e-12)  # wrapped to (-pi, pi]
    assert ag.vx_mps[0, 3] == 1.0  # given velocity kept, the others estimated
    assert np.isfinite(ag.vx_mps[0]).all()
    asm.abort()
