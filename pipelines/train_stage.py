"""The demo's ``train`` stage: stage 0 (the real-time planner alone) on the planner cache; when the
run built DriveVQA (and ReasoningVQA), a short stage 1 on DriveVQA (and stage 2 on ReasoningVQA
plus a share of DriveVQA) so that the VLM has seen driving language; then a short stage 3 (the
VLM-guided planner) on the cache, initialised from stage 0 and the last VLM stage. Only
configuration: the training loop is :func:`planner.train.loop.train`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any


def _open(path: Path, split: str) -> Any:
    """``split`` of a dataset, or None when it is absent or has no rows."""
    from drivecore.errors import DriveCoreError
    from planner.train.data import open_source

    try:
        src = open_source(str(path), split)
    except DriveCoreError:
        return None
    return src if len(src) else None


def _train_source(path: Path) -> Any:
    """The train split, or every row when a tiny run put all logs in val / test."""
    from planner.train.data import open_source

    return _open(path, "train") or open_source(str(path), None)


def _summary(res: Any, data: list[str], steps: int) -> dict[str, Any]:
    xs = [float(x) for x in res.losses]
    out: dict[str, Any] = {
        "data": data,
        "steps": steps,
        "checkpoint": str(res.run_dir / "final"),
        "loss_first": round(xs[0], 4) if xs else None,
        "loss_last": round(xs[-1], 4) if xs else None,
        "samples_per_s": round(float(res.samples_per_s), 2),
    }
    if res.val:
        out["val"] = {k: round(float(v), 4) for k, v in res.val[-1].items()}
    return out


def _stage_config(
    stage: int, variant: str, steps: int, batch_size: int, seed: int, **init: str | None
) -> Any:
    """The demo's training config for one stage: AdamW at 1e-3 (2e-4 for the joint stage 3, which
    starts from trained weights) with a 10% warm-up; ``init`` names the checkpoints it starts from."""
    from planner.train.config import TrainConfig

    return TrainConfig(
        stage=stage,
        variant=variant,
        steps=steps,
        batch_size=batch_size,
        lr=2e-4 if stage == 3 else 1e-3,
        seed=seed,
        warmup_steps=max(1, steps // 10),
        **init,
    )


def _run_stage0(args: tuple[Path, Path, str, int, int, int]) -> tuple[dict[str, Any], list[float]]:
    """Stage 0 (the real-time planner alone) on the planner cache."""
    import torch

    from planner.train.loop import train

    cache, folder, variant, steps, batch_size, seed = args
    torch.set_num_threads(1)
    cfg = _stage_config(0, variant, steps, batch_size, seed)
    res = train(
        cfg,
        _train_source(cache),
        folder / "stage0",
        val_source=_open(cache, "val"),
        data_names=[str(cache)],
        quiet=True,
    )
    return _summary(res, [str(cache)], steps), [round(float(x), 4) for x in res.losses]


def _run_vlm_stages(
    args: tuple[Path | None, Path | None, Path, str, int, int, int],
) -> tuple[dict[str, Any], dict[str, list[float]], str]:
    """Stage 1 on DriveVQA, then stage 2 on ReasoningVQA plus a share of DriveVQA (each when its
    dataset exists); returns their summaries, loss curves and the last VLM checkpoint."""
    import torch

    from planner.train.data import MixedSource
    from planner.train.loop import train

    drivevqa, reasoning, folder, variant, steps, batch, seed = args
    torch.set_num_threads(1)
    stages: dict[str, Any] = {}
    curves: dict[str, list[float]] = {}
    init_vlm = ""
    dv = _train_source(drivevqa) if drivevqa is not None and steps > 0 else None
    rs = _train_source(reasoning) if reasoning is not None and steps > 0 else None
    if dv is not None:
        # the paper's 2e-5 is for a pretrained 7B LLM; a random tiny one needs more
        s1 = _stage_config(1, variant, steps, batch, seed)
        r1 = train(
            s1,
            dv,
            folder / "stage1",
            val_source=_open(drivevqa, "val"),
            data_names=[str(drivevqa)],
            quiet=True,
        )  # type: ignore[arg-type]
        stages["stage1"] = _summary(r1, [str(drivevqa)], steps)
        curves["stage1"] = [round(float(x), 4) for x in r1.losses]
        init_vlm = str(r1.run_dir / "final")
    if rs is not None:
        s2 = _stage_config(2, variant, steps, batch, seed, init_vlm=init_vlm)
        mixed = MixedSource([rs], [dv] if dv is not None else [], s2.drivevqa_share, seed)
        names = [str(reasoning)] + ([str(drivevqa)] if dv is not None else [])
        r2 = train(s2, mixed, folder / "stage2", data_names=names, quiet=True)
        stages["stage2"] = _summary(r2, names, steps)
        curves["stage2"] = [round(float(x), 4) for x in r2.losses]
        init_vlm = str(r2.run_dir / "final")
    return stages, curves, init_vlm


def training_context() -> Any:
    """The multiprocessing context of the training processes: a forkserver that has imported
    torch, transformers, peft and the planner once (:mod:`pipelines._train_preload`), so each
    training process forks warm in milliseconds instead of importing them again (seconds of CPU
    each); spawn where there is no forkserver. The forkserver process is single-threaded apart
    from library threads that survive ``fork`` (see the preload's docstring) and runs no torch
    operation, so the children start torch's thread pool fresh."""
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    # the preload is global to multiprocessing's one forkserver and only read when it starts: if
    # another forkserver already runs in this process, children fork from it (still correct, only
    # they import torch themselves)
    ctx.set_forkserver_preload(["pipelines._train_preload"])
    return ctx


def start_training_processes() -> None:
    """Start the training forkserver now, without waiting for it: its preload runs in the
    background (call it where a core is idle, e.g. while the last synthetic logs render), so that
    the ``train`` stage later finds it warm. Safe to call more than once."""
    ctx = training_context()
    if ctx.get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def _run_stage3(
    args: tuple[Path, Path, str, int, int, int, str, int],
) -> tuple[dict[str, Any], list[float], str]:
    """Stage 3 (the VLM-guided planner) on the cache, from stage 0's planner and the last VLM
    checkpoint (``init_vlm``, empty: untrained guidance); ``prefetch`` batches are loaded ahead
    in a thread (see :func:`planner.train.loop.train`)."""
    import torch

    from planner.train.loop import train

    cache, folder, variant, steps, batch, seed, init_vlm, prefetch = args
    torch.set_num_threads(1)
    src = _train_source(Path(cache))
    val = _open(Path(cache), "val")
    s3 = _stage_config(
        3, variant, steps, batch, seed, init_planner=str(folder / "stage0" / "final"), init_vlm=init_vlm
    )
    r3 = train(
        s3, src, folder / "stage3", val_source=val, data_names=[str(cache)], quiet=True, prefetch=prefetch
    )
    return _summary(r3, [str(cache)], steps), [round(float(x), 4) for x in r3.losses], s3.init_planner


def train_demo(
    cache: Path,
    drivevqa: Path | None,
    reasoning: Path | None,
    folder: Path,
    variant: str = "tiny",
    stage0_steps: int = 60,
    stage3_steps: int = 20,
    batch_size: int = 8,
    seed: int = 0,
    vlm_steps: int | None = None,
    workers: int = 1,
    on_last_stage: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Train the demo's stages into ``folder`` (stage0/, stage1/, stage2/, stage3/); returns the
    report: per stage the first and last training loss, samples/s, validation metrics and the
    checkpoint. ``vlm_steps`` optimiser steps for each of stages 1 and 2 (0 skips them; default:
    as many as stage 3, so the pipelines' step budget scales all VLM stages together).

    Stage 0 and the VLM stages (1 -> 2) do not depend on each other: with ``workers >= 2`` they
    train at the same time in two processes forked warm from the training forkserver
    (:func:`training_context`), and stage 3 then runs in one of them, so the calling process
    never imports torch. Every stage is single-threaded and seeded by its config, so the
    weights do not depend on the worker count or on which process trained them.
    ``on_last_stage()`` is called when only stage 3 is left (with two processes a core is then
    free for the caller's other work)."""
    folder = Path(folder)
    planner_variant = variant if "-" in variant else f"gameformer-{variant}"
    vlm_batch = max(1, batch_size // 2)
    if vlm_steps is None:
        vlm_steps = stage3_steps
    a0 = (Path(cache), folder, planner_variant, stage0_steps, batch_size, seed)
    av = (
        Path(drivevqa) if drivevqa is not None else None,
        Path(reasoning) if reasoning is not None else None,
        folder, planner_variant, vlm_steps, vlm_batch, seed,
    )  # fmt: skip

    def a3(init_vlm: str, prefetch: int) -> tuple[Path, Path, str, int, int, int, str, int]:
        return (Path(cache), folder, planner_variant, stage3_steps, vlm_batch, seed, init_vlm, prefetch)

    if workers >= 2:
        import concurrent.futures as cf

        with cf.ProcessPoolExecutor(2, mp_context=training_context()) as pool:
            f0 = pool.submit(_run_stage0, a0)
            fv = pool.submit(_run_vlm_stages, av)
            s0_summary, s0_curve = f0.result()
            vlm_stages, vlm_curves, init_vlm = fv.result()
            if on_last_stage is not None:
                on_last_stage()
            # stage 3 alone leaves the second core to its batch loading (and the caller)
            s3_summary, s3_curve, init_planner = pool.submit(_run_stage3, a3(init_vlm, 2)).result()
    else:
        import torch

        torch.set_num_threads(1)
        s0_summary, s0_curve = _run_stage0(a0)
        vlm_stages, vlm_curves, init_vlm = _run_vlm_stages(av)
        if on_last_stage is not None:
            on_last_stage()
        s3_summary, s3_curve, init_planner = _run_stage3(a3(init_vlm, 0))
    stages: dict[str, Any] = {"stage0": s0_summary, **vlm_stages, "stage3": s3_summary}
    curves: dict[str, list[float]] = {"stage0": s0_curve, **vlm_curves, "stage3": s3_curve}
    stages["stage3"]["init_planner"] = init_planner
    stages["stage3"]["init_vlm"] = init_vlm or None

    return {
        "variant": planner_variant,
        "stages": stages,
        "vlm_guidance": "stage2" if "stage2" in stages else "stage1" if "stage1" in stages else "untrained",
        # flat keys kept for the report's existing readers
        "stage0_checkpoint": stages["stage0"]["checkpoint"],
        "stage3_checkpoint": stages["stage3"]["checkpoint"],
        "stage0_loss": {"first": stages["stage0"]["loss_first"], "last": stages["stage0"]["loss_last"]},
        "stage3_loss": {"first": stages["stage3"]["loss_first"], "last": stages["stage3"]["loss_last"]},
        "stage0_samples_per_s": stages["stage0"]["samples_per_s"],
        "stage3_samples_per_s": stages["stage3"]["samples_per_s"],
        "loss_curves": curves,
        "drivevqa": str(drivevqa) if drivevqa else None,
        "reasoningvqa": str(reasoning) if reasoning else None,
    }
