"""Rendering a log in camera-frame ranges (what the pipeline's parallel synth tasks do) gives the
bytes of rendering it whole, with a reused or a fresh renderer, from a pickled simulation too."""

from __future__ import annotations

import pickle

import pytest

import drivecore.synth.generate as gen
from drivecore.synth.config import SynthConfig
from drivecore.synth.scenarios import SCENARIO_KINDS

# hidden obstacles: the frames carry render-only extras, the part that depends on the time index
CFG = SynthConfig(
    seed=4,
    n_logs=SCENARIO_KINDS.index("stopped_vehicle") + 1,
    duration_s=3.0,
    image_width=96,
    image_height=54,
    camera_hz=5.0,
    hide_obstacles=True,
)
INDEX = SCENARIO_KINDS.index("stopped_vehicle")


def test_frame_ranges_join_to_the_whole_log(sim) -> None:
    res = sim(CFG, INDEX)
    assert res.sidecar["hidden_agents"]
    cams, whole, vis_whole = gen.render_images(res, CFG)
    n = gen.camera_frame_count(res, CFG)
    assert len(whole) == n * len(cams) and len(vis_whole) == n
    # a fresh process's view: the simulation through pickle, another log rendered in between
    again = pickle.loads(pickle.dumps(res))
    gen.render_images(sim(CFG, 0), CFG)
    joined: dict[tuple[str, int], bytes] = {}
    vis: dict[str, object] = {}
    for k0 in range(n - 1, -1, -4):  # ranges out of order, the first one short
        _, part, v = gen.render_images(again, CFG, frames=(max(k0 - 3, 0), k0 + 1))
        assert not part.keys() & joined.keys()
        joined.update(part)
        vis.update(v)
    assert joined == whole and vis == vis_whole
    # and the log assembled from the pieces is the log build_log writes
    assert gen.assemble_log(res, cams, joined).images == gen.build_log(CFG, INDEX)[1].images


def test_a_fresh_renderer_gives_the_same_bytes(sim) -> None:
    res = sim(CFG, INDEX)
    _, first, _ = gen.render_images(res, CFG, frames=(2, 4))
    del gen._RENDERERS.last
    _, fresh, _ = gen.render_images(res, CFG, frames=(2, 4))
    assert first == fresh and len(first) == 2 * len(gen.synth_cameras(CFG))


def test_frame_ranges_outside_the_log_are_refused(sim) -> None:
    res = sim(CFG, INDEX)
    n = gen.camera_frame_count(res, CFG)
    with pytest.raises(IndexError, match="camera frames"):
        gen.render_images(res, CFG, frames=(0, n + 1))
    assert gen.render_images(res, CFG, frames=(n, n))[1] == {}
