"""Synthetic-town throughput: simulated seconds per wall second (no rendering) and rendered
images per second per core for the 8-camera nuPlan rig at the default resolution.

Baselines measured in the same run: the simulator on an empty town (ego only, no traffic) and
the renderer with one camera. Prints a table and writes ``bench/results/synth.json``.

    python bench/synth.py [--logs 4] [--render-frames 6] [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

from drivecore.synth.config import SynthConfig
from drivecore.synth.world import simulate_log

OUT = Path(__file__).resolve().parent / "results" / "synth.json"


def _sim_rate(cfg: SynthConfig, indices: list[int]) -> tuple[list[float], list[float], list[int]]:
    wall, cpu, agents = [], [], []
    for i in indices:
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate_log(cfg, i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        agents.append(len(res.truth.agents))
    return wall, cpu, agents


def _render_rate(cfg: SynthConfig, n_frames: int, cameras: int) -> tuple[float, float, int]:
    """(wall s per image, cpu s per image, images) rendering the first frames of one log."""
    from drivecore.synth.generate import _extras_fn, synth_cameras
    from drivecore.synth.render import RenderConfig, Renderer

    short = replace(cfg, duration_s=max(1.0, (n_frames - 1) * 0.1))
    res = simulate_log(short, 0)
    cams = synth_cameras(cfg)[:cameras]
    r = Renderer(cams, RenderConfig())
    r.prepare(res.recorded)
    extras = _extras_fn(res.render_extras)
    r.render(res.recorded, 0, extras(0, 0), res.truth.traffic_lights)  # warm-up (caches)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for k in range(1, min(n_frames, len(res.recorded.ego))):
        fr = r.render(res.recorded, k, extras(k, 0), res.truth.traffic_lights)
        n += len(fr.images)
    return (time.perf_counter() - t0) / max(n, 1), (time.process_time() - c0) / max(n, 1), n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--render-frames", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="2 logs, 3 frames")
    a = ap.parse_args()
    n_logs, n_frames = (2, 3) if a.quick else (a.logs, a.render_frames)
    cfg = SynthConfig(seed=0, duration_s=20.0)
    simulate_log(cfg, 0)  # warm the town cache
    idx = list(range(n_logs))
    w, c, ag = _sim_rate(cfg, idx)
    wb, cb, _ = _sim_rate(replace(cfg, traffic_density=0.0), idx)
    sim_s = cfg.duration_s
    rows = {
        "sim_wall_s_per_log_median": statistics.median(w),
        "sim_cpu_s_per_log_median": statistics.median(c),
        "sim_seconds_per_wall_second": sim_s / statistics.median(w),
        "sim_seconds_per_cpu_second": sim_s / statistics.median(c),
        "agents_per_log_median": statistics.median(ag),
        "baseline_empty_town_cpu_s_per_log_median": statistics.median(cb),
        "traffic_cost_ratio": statistics.median(c) / max(statistics.median(cb), 1e-9),
    }
    try:
        pw8, pc8, n8 = _render_rate(cfg, n_frames, 8)
        pw1, pc1, _ = _render_rate(cfg, n_frames, 1)
        frames = int(cfg.duration_s * 10) + 1
        rows.update(
            {
                "render_images": n8,
                "render_images_per_cpu_second_8cam": 1.0 / pc8,
                "render_images_per_wall_second_8cam": 1.0 / pw8,
                "baseline_1cam_cpu_s_per_image": pc1,
                "ratio_8cam_vs_1cam_per_image": pc8 / max(pc1, 1e-9),
                "est_one_20s_log_8cam_cpu_s": statistics.median(c) + frames * 8 * pc8,
                "goal_one_20s_log_8cam_under_s": 60.0,
            }
        )
        if not a.quick:
            # end to end: one 20 s log, 8 cameras, simulated + rendered + tagged + stored
            import tempfile

            from drivecore.synth.generate import generate

            with tempfile.TemporaryDirectory() as tmp:
                t0, c0 = time.perf_counter(), time.process_time()
                generate(replace(cfg, n_logs=1), tmp, "store", progress=False)
                rows["e2e_one_20s_log_8cam_wall_s"] = time.perf_counter() - t0
                rows["e2e_one_20s_log_8cam_cpu_s"] = time.process_time() - c0
    except ImportError as e:
        rows["render"] = f"renderer not available: {e}"
    width = max(len(k) for k in rows)
    print(f"{'metric':<{width}}  value")
    for k, v in rows.items():
        print(f"{k:<{width}}  {v:.3f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(
        json.dumps({"bench": "synth", "logs": n_logs, "duration_s": sim_s, **rows}, indent=2, sort_keys=True)
        + "\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
