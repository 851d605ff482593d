"""Batch generation: simulate, render (when the renderer is available), tag and write logs in a
real-world format or straight into a scene store; and the ``vlmp synth`` command line.

``generate(cfg, out_dir, fmt)`` writes, per log, the recorded log via
:func:`drivecore.recording.write_log` (``fmt`` in mcap / ros2 / ros1 / nuplan / scenarionet) or
:class:`drivecore.store.SceneStore` (``fmt == "store"``), plus ``<log_id>.hidden.json`` (what the
visual-only cues hid). Same config and seed give the same bytes, with any number of
``workers`` (processes that simulate and render logs; the caller writes them in log order).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivecore.atomic_io import atomic_write_json
from drivecore.errors import DriveCoreError
from drivecore.schema import AgentTracks, CameraInfo, ImageRecord, Log
from drivecore.synth.config import CAMERA_RIGS, SynthConfig
from drivecore.synth.world import SimResult, simulate_log

log = logging.getLogger(__name__)

FORMATS = ("mcap", "ros2", "ros1", "nuplan", "scenarionet", "store")


def _renderer_available() -> bool:
    try:
        import drivecore.synth.render  # noqa: F401
    except ImportError:
        return False
    return True


def _rig_config(cfg: SynthConfig) -> Any:
    from drivecore.synth.render import RigConfig

    kw: dict[str, Any] = {}
    if cfg.image_width:
        kw["width"] = cfg.image_width
    if cfg.image_height:
        kw["height"] = cfg.image_height
    return RigConfig(**kw)


def synth_cameras(cfg: SynthConfig) -> list[CameraInfo]:
    """The camera rig of ``cfg`` (its rig name and image size)."""
    from drivecore.synth.render import make_rig

    return make_rig(cfg.cameras, _rig_config(cfg))


def _extras_fn(extras: AgentTracks) -> Callable[[int, int], list[Any]]:
    """Render-only objects (the hidden agents) at a time index."""
    from drivecore.synth.render import RenderObject

    def at(t_index: int, t_ns: int) -> list[Any]:
        out = []
        for a in range(len(extras)):
            if extras.valid[a, t_index]:
                out.append(
                    RenderObject(
                        extras.ids[a],
                        float(extras.x_m[a, t_index]),
                        float(extras.y_m[a, t_index]),
                        float(extras.yaw_rad[a, t_index]),
                        float(extras.length_m[a]),
                        float(extras.width_m[a]),
                        float(extras.height_m[a]),
                        agent_type=int(extras.types[a]),
                    )
                )
        return out

    return at


def _render_config(cfg: SynthConfig) -> Any:
    from drivecore.synth.render import RenderConfig

    return RenderConfig(camera_rate_hz=cfg.camera_hz)


# one renderer per thread and rig: its camera models take ~0.3 s to build, and frame tasks of the
# same rig (often of the same log: the renderer keeps the last prepared logs) reuse it. Per
# thread, because a renderer keeps the prepared log of the frame it is drawing on itself.
_RENDERERS = threading.local()


def frame_renderer(cfg: SynthConfig) -> Any:
    """This thread's :class:`~drivecore.synth.render.Renderer` for ``cfg``'s rig and render options.

    Reusing one gives the same bytes as a fresh one: its caches (prepared logs, shapes of
    render-only objects) hold pure functions of their keys."""
    from drivecore.synth.render import Renderer

    # keyed by what the rig and the render options are built from (cheap frozen configs), so
    # the key follows those builders instead of a hand-kept list of cfg fields
    key = repr((cfg.cameras, _rig_config(cfg), _render_config(cfg)))
    cached: tuple[str, Any] | None = getattr(_RENDERERS, "last", None)
    if cached is None or cached[0] != key:
        cached = _RENDERERS.last = (key, Renderer(synth_cameras(cfg), _render_config(cfg)))
    return cached[1]


def camera_frame_count(res: SimResult, cfg: SynthConfig) -> int:
    """Number of camera frames :func:`render_images` renders for ``res`` (the rate grid of
    ``cfg.camera_hz`` over the recorded ego track)."""
    from drivecore.synth.render import camera_step_indices

    return len(camera_step_indices(res.recorded.ego.t_ns, cfg.camera_hz))


def render_images(
    res: SimResult, cfg: SynthConfig, frames: tuple[int, int] | None = None
) -> tuple[list[CameraInfo], dict[tuple[str, int], bytes], dict[str, Any]]:
    """Render the recorded log's cameras (true light states, hidden objects drawn).

    ``frames = (k0, k1)`` renders only camera frames ``k0 <= k < k1`` (of
    :func:`camera_frame_count`); every frame depends only on the log and its own time, so the
    ranges of a split give, together, the bytes of the whole log.

    Returns (cameras, {(camera, t_ns): jpeg bytes}, per-frame visibility)."""
    from drivecore.synth.render import render_log

    r = frame_renderer(cfg)
    images: dict[tuple[str, int], bytes] = {}
    visibility: dict[str, Any] = {}
    for t_ns, fr in render_log(
        res.recorded,
        r.cameras,
        r.cfg,
        extras_per_step=_extras_fn(res.render_extras),
        light_states=res.truth.traffic_lights,
        renderer=r,
        frames=frames,
    ):
        for cam, data in fr.images.items():
            images[(cam, t_ns)] = data
        visibility[str(t_ns)] = fr.visibility
    return list(r.cameras), images, visibility


def _tags(log_obj: Log) -> list[Any]:
    try:
        from drivecore.scenario_tags import detect_scenario_tags
    except ImportError:
        return []
    return list(detect_scenario_tags(log_obj))


def assemble_log(res: SimResult, cams: Sequence[CameraInfo], images: dict[tuple[str, int], bytes]) -> Log:
    """The log to write: the recorded tracks, the rig, the images (time, then camera order) and
    the scenario tags."""
    size = {c.name: (c.width, c.height) for c in cams}
    recs = [
        ImageRecord(cam, t, "jpeg", size[cam][0], size[cam][1], data)
        for (cam, t), data in sorted(images.items(), key=lambda kv: (kv[0][1], kv[0][0]))
    ]
    return Log(
        meta=res.recorded.meta,
        ego=res.recorded.ego,
        agents=res.recorded.agents,
        map=res.recorded.map,
        route=res.recorded.route,
        traffic_lights=res.recorded.traffic_lights,
        cameras=list(cams),
        images=recs,
        tags=_tags(res.recorded),
    )


def build_log(
    cfg: SynthConfig, log_index: int, render: bool = True
) -> tuple[SimResult, Log, dict[tuple[str, int], bytes], dict[str, Any]]:
    """Simulate, render and tag one log: (result, the log to write, image bytes, visibility)."""
    res = simulate_log(cfg, log_index)
    images: dict[tuple[str, int], bytes] = {}
    visibility: dict[str, Any] = {}
    cams: list[CameraInfo] = []
    if render and _renderer_available():
        cams, images, visibility = render_images(res, cfg)
    return res, assemble_log(res, cams, images), images, visibility


def _built_log(
    cfg: SynthConfig, log_index: int, render: bool
) -> tuple[Log, dict[tuple[str, int], bytes], dict[str, Any], dict[str, Any]]:
    """:func:`build_log` less the simulation state the writer does not need (what a worker
    process sends back): (log, image bytes, visibility, sidecar)."""
    res, lg, images, visibility = build_log(cfg, log_index, render)
    return lg, images, visibility, res.sidecar


def _built_logs(
    cfg: SynthConfig, render: bool, workers: int
) -> Iterator[tuple[Log, dict[tuple[str, int], bytes], dict[str, Any], dict[str, Any]]]:
    """The built logs in log order. With ``workers > 1`` they are simulated and rendered in that
    many processes (each log depends only on the config and its index), at most two per worker
    in flight so finished logs waiting for their turn stay few; the caller writes them in order,
    so every output format (some keep a folder-wide index) is written by one process."""
    if workers <= 1 or cfg.n_logs <= 1:
        for i in range(cfg.n_logs):
            yield _built_log(cfg, i, render)
        return
    import multiprocessing
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # forkserver: the workers never inherit a caller's threads or big heap (fork would)
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=min(workers, cfg.n_logs), mp_context=ctx) as pool:
        queue: deque[Any] = deque()
        nxt = 0
        try:
            while nxt < cfg.n_logs or queue:
                while nxt < cfg.n_logs and len(queue) < 2 * workers:
                    queue.append(pool.submit(_built_log, cfg, nxt, render))
                    nxt += 1
                try:
                    built = queue.popleft().result()
                except BrokenProcessPool as e:
                    # the pool is broken for every log still queued: say which log it stopped at
                    raise DriveCoreError(
                        f"a synth worker process died (out of memory?) before log {nxt - len(queue) - 1} "
                        "was built; rerun with fewer --workers"
                    ) from e
                yield built
        finally:  # a failure (or a caller that stops early) does not wait for logs never used
            for f in queue:
                f.cancel()


def generate(
    cfg: SynthConfig,
    out_dir: str | Path,
    fmt: str = "store",
    progress: bool = True,
    render: bool = True,
    workers: int = 1,
) -> list[Path]:
    """Generate ``cfg.n_logs`` logs into ``out_dir`` in format ``fmt``; returns the paths written.

    Each log also gets ``<log_id>.hidden.json``, the ground truth of what was hidden. ``workers``
    processes simulate and render logs in parallel; the output is the same for any number."""
    if fmt not in FORMATS:
        raise DriveCoreError(f"unknown synth format {fmt!r}; known: {', '.join(FORMATS)}")
    if workers < 1:
        raise DriveCoreError(f"workers must be at least 1, got {workers}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if render and not _renderer_available():
        log.warning("camera renderer not available: logs are written without images")

    def one(built: tuple[Log, dict[tuple[str, int], bytes], dict[str, Any], dict[str, Any]]) -> None:
        lg, images, visibility, sidecar = built

        def image_bytes(camera: str, t_ns: int) -> bytes:
            return images[(camera, int(t_ns))]

        if fmt == "store":
            from drivecore.store import SceneStore

            written.append(SceneStore(out).write(lg))
        else:
            from drivecore.recording import write_log

            written.extend(write_log(lg, image_bytes, fmt, out))
        side = dict(sidecar)
        side["visibility_of_hidden"] = (
            {
                t: {
                    cam: {k: v for k, v in vis.items() if k in {h["id"] for h in side["hidden_agents"]}}
                    for cam, vis in cams.items()
                }
                for t, cams in visibility.items()
            }
            if side["hidden_agents"]
            else {}
        )
        side_path = out / f"{lg.meta.log_id}.hidden.json"
        atomic_write_json(side_path, side)
        written.append(side_path)

    if progress:
        from rich.progress import Progress

        with Progress(transient=False) as bar:
            task = bar.add_task(f"synth -> {fmt}", total=cfg.n_logs)
            for built in _built_logs(cfg, render, workers):
                one(built)
                bar.advance(task)
    else:
        for built in _built_logs(cfg, render, workers):
            one(built)
    return written


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one clear line, no usage dump
        raise _ArgError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vlmp synth", description="Generate synthetic driving logs with cameras.")
    p.add_argument("--logs", type=int, default=1, help="number of logs")
    p.add_argument("--duration-s", type=float, default=20.0, help="seconds per log")
    p.add_argument("--format", default="store", help=f"one of {', '.join(FORMATS)}")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", default="nuplan", help=f"one of {', '.join(CAMERA_RIGS)}")
    p.add_argument("--hide-lights", action="store_true", help="report every traffic light UNKNOWN")
    p.add_argument("--hide-obstacles", action="store_true", help="remove some obstacles from the tracks")
    p.add_argument("--left-hand-traffic", action="store_true")
    p.add_argument("--no-render", action="store_true", help="write logs without camera images")
    p.add_argument("--workers", type=int, default=1, help="processes simulating and rendering logs")
    p.add_argument("--quiet", action="store_true")
    return p


def synth_main(argv: Sequence[str] | None = None) -> int:
    """``vlmp synth ...``: returns the exit code (0 ok, 2 bad arguments, 1 other user error)."""
    p = _parser()
    try:
        ns = p.parse_args(list(sys.argv[1:] if argv is None else argv))
        if ns.workers < 1:
            raise _ArgError(f"--workers must be at least 1, got {ns.workers}")
        if ns.format not in FORMATS:
            raise _ArgError(f"--format must be one of {', '.join(FORMATS)}, got {ns.format!r}")
        from drivecore.synth.config import MapConfig

        cfg = SynthConfig(
            seed=ns.seed,
            n_logs=ns.logs,
            duration_s=ns.duration_s,
            cameras=ns.cameras,
            hide_lights=ns.hide_lights,
            hide_obstacles=ns.hide_obstacles,
        )
        if ns.left_hand_traffic:
            cfg = replace(cfg, map=MapConfig(right_hand_traffic=False))
    except (_ArgError, ValueError) as e:
        print(f"vlmp synth: error: {e}", file=sys.stderr)
        return 2
    if not ns.quiet:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        paths = generate(
            cfg, ns.out, ns.format, progress=not ns.quiet, render=not ns.no_render, workers=ns.workers
        )
    except DriveCoreError as e:
        print(f"vlmp synth: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # e.g. an output folder that cannot be written
        print(f"vlmp synth: error: {ns.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    if not ns.quiet:
        print(f"wrote {cfg.n_logs} log(s) ({len(paths)} files) to {ns.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(synth_main())
