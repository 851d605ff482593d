"""The staged trainer: one readable loop for stages 0-3 (see :class:`TrainConfig`).

Determinism: the model is built after ``torch.manual_seed(seed)``, the data order is a pure
function of (seed, step) (:func:`planner.train.data.position_to_index`), and a checkpoint holds the
optimiser and torch RNG state, so a resumed run continues bit-for-bit like an uninterrupted one.
DDP: started by ``torchrun`` (env ``WORLD_SIZE`` > 1), gloo on CPU / NCCL on GPU; each rank takes
an equal share of the global batch and losses are means of per-sample losses, so the averaged
gradient equals the single-process one.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import logging
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from planner.features import collate, to_device
from planner.models.base import count_parameters
from planner.models.registry import create_planner, family
from planner.train.checkpoint import (
    latest_checkpoint,
    load_training_state,
    load_weights,
    save_checkpoint,
    write_latest,
    write_run_record,
)
from planner.train.config import TrainConfig, lr_at
from planner.train.data import SampleAdapter, batch_positions, pad_cameras, position_to_index

log = logging.getLogger("planner.train")


def build_model(cfg: TrainConfig) -> nn.Module:
    """The stage's model, initialised from ``init_planner`` / ``init_vlm`` checkpoints when given."""
    torch.manual_seed(cfg.seed)
    if cfg.stage == 0:
        model: nn.Module = create_planner(cfg.variant, cfg.planner_overrides)
        if cfg.init_planner:
            load_weights(model, cfg.init_planner)
        return model
    from planner.vlm.model import VLMPlanner, trainable_for_stage
    from planner.vlm.tokenizer import load_tokenizer

    tok = None
    if cfg.init_vlm and (Path(cfg.init_vlm) / "tokenizer").is_dir():
        tok = load_tokenizer(Path(cfg.init_vlm) / "tokenizer")
    vm = VLMPlanner(cfg.variant, cfg.vlm, cfg.planner_overrides, tokenizer=tok)
    trainable_for_stage(vm, cfg.stage)
    if cfg.init_vlm:
        from planner.train.checkpoint import read_config

        load_weights(vm, cfg.init_vlm, read_config(cfg.init_vlm), strict=False)
    if cfg.init_planner:
        # a stage-0 planner has no injection blocks: those stay at their zero-gated init
        missing = load_weights(vm.planner, cfg.init_planner, strict=False)
        bad = [k for k in missing if ".inject." not in f".{k}"]
        if bad:
            from drivecore.errors import StoreError

            raise StoreError(f"{cfg.init_planner}: planner weights missing for {bad[:5]}")
    return vm


class StageModule(nn.Module):
    """Wraps the model so that ``forward(batch) -> (loss, parts)`` (what DDP needs to sync)."""

    def __init__(self, model: nn.Module, stage: int) -> None:
        super().__init__()
        self.model = model
        self.stage = stage

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        m: Any = self.model
        if self.stage == 0:
            return m.loss(m(batch), batch)
        if self.stage in (1, 2):
            return m.lm_loss(batch)
        return m.guided_loss(batch)


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    losses: list[float] = field(default_factory=list)
    val: list[dict[str, float]] = field(default_factory=list)
    samples_per_s: float = 0.0


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _device(cfg: TrainConfig) -> torch.device:
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def _image_size(cfg: TrainConfig) -> int | None:
    if cfg.stage == 0:
        return None
    if cfg.vlm.vision_path:
        from transformers import CLIPVisionConfig

        return int(CLIPVisionConfig.from_pretrained(cfg.vlm.vision_path, local_files_only=True).image_size)
    return cfg.vlm.image_size


class _CsvLog:
    def __init__(self, path: Path, start_step: int) -> None:
        self.path = path
        rows: list[dict[str, str]] = []
        if path.exists() and start_step > 0:
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        self.fields: list[str] | None = list(rows[0].keys()) if rows else None
        self.rows = rows

    def add(self, row: dict[str, Any]) -> None:
        if self.fields is None:
            self.fields = list(row.keys())
        self.rows.append({k: (f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in row.items()})

    def flush(self) -> None:
        if not self.fields:
            return
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.path)


def _host_batch(adapter: SampleAdapter, source: Any, positions: range, seed: int) -> dict:
    """The collated batch of stream ``positions`` on the host (reading, decoding, resizing)."""
    n = len(source)
    rows = [adapter(source, position_to_index(p, n, seed)) for p in positions]
    return collate(pad_cameras(rows))


def _host_batches(
    adapter: SampleAdapter, source: Any, positions: Sequence[range], seed: int, prefetch: int
) -> Iterator[dict]:
    """The host batches of ``positions`` in order; with ``prefetch > 0`` a background thread
    loads up to that many batches ahead, so that reading and decoding images (cv2 and numpy
    release the GIL) overlap the model's steps on a core the step leaves idle. A batch is a
    pure function of its positions (no global RNG is drawn), so prefetching does not change
    what is trained on, nor the RNG stream the model's dropout draws from."""
    if prefetch <= 0:
        for pos in positions:
            yield _host_batch(adapter, source, pos, seed)
        return
    import collections
    import concurrent.futures as cf

    with cf.ThreadPoolExecutor(1, thread_name_prefix="planner-prefetch") as pool:
        pending: collections.deque[cf.Future[dict]] = collections.deque()
        todo = iter(positions)
        try:
            for pos in itertools.islice(todo, prefetch + 1):
                pending.append(pool.submit(_host_batch, adapter, source, pos, seed))
            while pending:
                batch = pending.popleft().result()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append(pool.submit(_host_batch, adapter, source, nxt, seed))
                yield batch
        finally:
            for f in pending:
                f.cancel()


@torch.no_grad()
def evaluate(
    module: StageModule, adapter: SampleAdapter, source: Any, cfg: TrainConfig, device: torch.device
) -> dict[str, float]:
    """Mean loss over up to ``eval_batches`` batches of ``source`` in order; ADE / FDE of the
    plan (m) for the planner stages."""
    module.eval()
    n = len(source)
    losses, ade, fde = [], [], []
    for b in range(min(cfg.eval_batches, math.ceil(n / cfg.batch_size))):
        idx = range(b * cfg.batch_size, min(n, (b + 1) * cfg.batch_size))
        batch = to_device(collate(pad_cameras([adapter(source, i) for i in idx])), device)
        loss, _ = module(batch)
        losses.append(float(loss))
        if cfg.stage in (0, 3):
            m: Any = module.model
            out = m(batch) if cfg.stage == 0 else m(batch)[0]
            if "gf_ego_future" in batch:
                gt, valid = batch["gf_ego_future"][..., :2], batch["gf_ego_future_mask"]
            else:
                gt, valid = batch["ptf_agent_position"][:, 0, 21:], batch["ptf_agent_valid"][:, 0, 21:]
            err = torch.linalg.norm(out["plan"][..., :2] - gt, dim=-1)
            ade.append(float((err * valid).sum() / valid.sum().clamp_min(1)))
            fde.append(float(err[:, -1].mean()))
    module.train()
    res = {"val_loss": sum(losses) / max(len(losses), 1)}
    if ade:
        res.update(val_ade_m=sum(ade) / len(ade), val_fde_m=sum(fde) / len(fde))
    return res


def train(
    cfg: TrainConfig,
    source: Any,
    run_dir: str | Path,
    val_source: Any = None,
    resume: bool = True,
    stop_after: int | None = None,
    data_names: Sequence[str] = (),
    quiet: bool = False,
    prefetch: int = 0,
) -> TrainResult:
    """Train ``cfg.steps`` optimiser steps on ``source`` into ``run_dir``.

    ``resume``: continue from ``run_dir``'s latest checkpoint. ``stop_after``: stop (with a
    checkpoint) after that many steps in total, as if killed there; a later call resumes.
    ``prefetch``: load up to that many batches ahead in a background thread (worth it where a
    core is idle; the trained weights are the same either way)."""
    rank, world = _dist()
    if len(source) == 0:
        from drivecore.errors import ConfigError

        names = ", ".join(data_names) or str(getattr(source, "name", "source"))
        raise ConfigError(f"{names}: the training data has no rows (empty split?)")
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} must be divisible by the world size {world}")
    device = _device(cfg)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    run_dir = Path(run_dir)
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_run_record(run_dir, cfg, list(data_names))
    model = build_model(cfg).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    if rank == 0 and not quiet:
        log.info(
            "stage %d %s: %d parameters, %d trainable",
            cfg.stage,
            cfg.variant,
            count_parameters(model),
            sum(p.numel() for p in params),
        )
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
    )
    start = 0
    ck = latest_checkpoint(run_dir) if resume else None
    if ck is not None:
        from planner.train.checkpoint import read_config

        load_weights(model, ck, read_config(ck))
        start = load_training_state(ck, opt)
        if not quiet and rank == 0:
            log.info("resumed from %s at step %d", ck, start)
    module: nn.Module = StageModule(model, cfg.stage)
    if world > 1:
        module = nn.parallel.DistributedDataParallel(module, find_unused_parameters=True)
    adapter = SampleAdapter(cfg.stage, family(cfg.variant), _image_size(cfg))
    csv_log = _CsvLog(run_dir / "train_log.csv", start) if rank == 0 else None
    result = TrainResult(run_dir, start)
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    use_bf16 = cfg.bf16 and device.type == "cuda"
    module.train()
    t0 = time.perf_counter()
    seen = 0
    step = start
    batches = _host_batches(
        adapter,
        source,
        [
            batch_positions(st, micro, cfg.grad_accum, cfg.batch_size, rank, world)
            for st in range(start, end)
            for micro in range(cfg.grad_accum)
        ],
        cfg.seed,
        prefetch,
    )
    # closed on any exit, so a failing step also stops the prefetch thread
    with contextlib.closing(batches):
        for step in range(start, end):
            lr = lr_at(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            total = 0.0
            parts: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                batch = to_device(next(batches), device)
                sync = (
                    contextlib.nullcontext()
                    if (world == 1 or micro == cfg.grad_accum - 1)
                    else module.no_sync()
                )  # type: ignore[operator]
                amp = torch.autocast("cuda", dtype=torch.bfloat16) if use_bf16 else contextlib.nullcontext()
                with sync, amp:
                    loss, p = module(batch)
                    (loss / cfg.grad_accum).backward()
                total += float(loss.detach()) / cfg.grad_accum
                for k, v in p.items():
                    parts[k] = parts.get(k, 0.0) + v / cfg.grad_accum
                seen += cfg.batch_size // world
            if world > 1:  # log the global-batch loss, not rank 0's share
                t_loss = torch.tensor([total], dtype=torch.float64, device=device)
                torch.distributed.all_reduce(t_loss)
                total = float(t_loss) / world
            gnorm = (
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                if cfg.grad_clip > 0
                else torch.zeros(())
            )
            opt.step()
            opt.zero_grad(set_to_none=True)
            result.losses.append(total)
            done = step + 1
            if csv_log is not None and (done % cfg.log_every == 0 or done == end):
                rate = seen * world / max(time.perf_counter() - t0, 1e-9)
                csv_log.add(
                    {
                        "step": done,
                        "lr": lr,
                        "loss": total,
                        "grad_norm": float(gnorm),
                        "samples_per_s": rate,
                        **parts,
                    }
                )
            if val_source is not None and cfg.eval_every and done % cfg.eval_every == 0 and rank == 0:
                ev = {
                    "step": done,
                    **evaluate(module.module if world > 1 else module, adapter, val_source, cfg, device),
                }  # type: ignore[arg-type]
                result.val.append(ev)
                _append_val(run_dir, ev)
            if rank == 0 and cfg.ckpt_every and done % cfg.ckpt_every == 0 and done < end:
                _checkpoint(run_dir, model, cfg, done, opt, csv_log)
    result.step = end
    result.samples_per_s = seen * world / max(time.perf_counter() - t0, 1e-9)
    if rank == 0:
        if val_source is not None and (not result.val or result.val[-1]["step"] != end):
            ev = {
                "step": end,
                **evaluate(module.module if world > 1 else module, adapter, val_source, cfg, device),
            }  # type: ignore[arg-type]
            result.val.append(ev)
            _append_val(run_dir, ev)
        if end > start or ck is None:  # never rewrite the checkpoint this run resumed from
            _checkpoint(run_dir, model, cfg, end, opt, csv_log)
        if end == cfg.steps and (end > start or not (run_dir / "final" / "state.json").is_file()):
            save_checkpoint(run_dir / "final", model, cfg, end, opt)
    if world > 1:
        torch.distributed.barrier()
    return result


def _checkpoint(
    run_dir: Path,
    model: nn.Module,
    cfg: TrainConfig,
    step: int,
    opt: torch.optim.Optimizer,
    csv_log: _CsvLog | None,
) -> None:
    if csv_log is not None:
        csv_log.flush()
    name = f"step-{step:08d}"
    save_checkpoint(run_dir / "checkpoints" / name, model, cfg, step, opt)
    write_latest(run_dir, name, cfg.keep_checkpoints)


def _append_val(run_dir: Path, ev: dict[str, float]) -> None:
    path = run_dir / "val_log.csv"
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ev.keys()))
        if new:
            w.writeheader()
        w.writerow(ev)
