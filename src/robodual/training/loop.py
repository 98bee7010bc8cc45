"""The one training loop of every model: torchrun/DDP on CPU (gloo) or GPUs (nccl), AdamW with a
cosine warm-up schedule, optional EMA weights for evaluation, clipping after backward, gradient
accumulation, atomic checkpoints and exact resume, logging and a summary.

A trainer builds a `TrainTask` (the model, its optimiser settings, a function that makes a batch,
the model's own loss and a function that saves the policy) and calls `train_loop`. The run
layout is RUN/train_config.json, RUN/checkpoints/step-*/{pretrained_model,training_state.pt},
RUN/checkpoints/last, RUN/logs, RUN/train_summary.json.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm.auto import tqdm

from ..atomic import atomic_write_text
from ..policies.pretrained import POLICY_SUBDIR
from .checkpoint import latest_checkpoint, load_training_state, remove_orphans, save_checkpoint, step_of
from .config import TrainConfig
from .distributed import DistInfo, cleanup, init_distributed
from .logger import make_logger

#: (batch) -> (loss, metrics): the model's own compute_loss, called on the DDP-wrapped module
LossFn = Callable[[dict, torch.Generator, nn.Module], tuple[torch.Tensor, dict]]


@dataclass
class TrainTask:
    """What differs between trainers.

    name: for the progress bar ("specialist", "generalist").
    model: the module whose parameters train (DDP wraps it).
    policy: what checkpoints save (`save_pretrained(path, state_dict=...)` with the model's keys).
    make_batch: (rng, generator) -> batch; all randomness comes from these two.
    compute_loss: (batch, generator, module to call) -> (loss, metrics).
    lr, weight_decay, betas: AdamW settings; grad_accum: micro-batches per step.
    summary: extra entries for train_summary.json.
    """

    name: str
    model: nn.Module
    policy: object
    make_batch: Callable[[np.random.Generator, torch.Generator], dict]
    compute_loss: LossFn
    lr: float
    weight_decay: float
    betas: tuple[float, float]
    grad_accum: int = 1
    summary: dict | None = None


@contextlib.contextmanager
def distributed(device: str) -> Iterator[DistInfo]:
    info = init_distributed(device)
    try:
        yield info
    finally:
        cleanup()


def run_training(tc: TrainConfig, build_task: Callable[[TrainConfig, torch.device], TrainTask], resume: bool = False,
                 progress: bool = True) -> Path:
    """Resolve the run (resume or new), build the trainer's task on this rank's device, train."""
    with distributed(tc.device) as info:
        if tc.threads:
            torch.set_num_threads(tc.threads)
        tc, ckpt = resolve_run(tc, resume)
        return train_loop(tc, info, build_task(tc, info.device), ckpt, progress)


def resolve_run(tc: TrainConfig, resume: bool) -> tuple[TrainConfig, Path | None]:
    """The config to train with and the checkpoint to resume from; writes nothing.

    On --resume the run's saved config is used, with this invocation's `out` (the run may have
    been moved), paths (`TrainConfig.PATH_FIELDS`: a path given again wins over the saved one),
    `steps` (a run may be extended, never shortened), `threads` and `device`. Paths are resolved
    (absolute)."""
    run = Path(tc.out)
    cfg_file = run / "train_config.json"
    ckpt = latest_checkpoint(run) if run.exists() else None
    if not resume:
        if cfg_file.exists() or ckpt is not None:
            raise FileExistsError(f"run directory {run} already holds a run; pass --resume to continue it or choose another --out")
        return tc.with_resolved_paths(), None
    if not cfg_file.exists():
        raise FileNotFoundError(f"--resume: {run} holds no run (no train_config.json)")
    saved = type(tc).load(cfg_file).with_resolved_paths(tc)
    saved.steps, saved.threads, saved.device = tc.steps, tc.threads, tc.device
    if ckpt is not None and step_of(ckpt) > tc.steps:
        raise ValueError(f"--resume: run {run} has already trained {step_of(ckpt)} steps; --steps must be at least "
                         f"that (got {tc.steps})")
    return saved, ckpt


#: modules whose `weight` is decayed; every other parameter (biases, norms, embeddings, positional
#: parameters, null tokens, registers) is not, as in LeRobot and nanoGPT
DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW parameter groups: the weights of linear and convolution layers with `weight_decay`,
    all other trainable parameters without it."""
    decay: dict[int, nn.Parameter] = {}
    for module in model.modules():
        if isinstance(module, DECAYED_MODULES):
            weights = [module.weight]
        elif isinstance(module, nn.MultiheadAttention):  # its input projection is a bare parameter
            weights = [module.in_proj_weight, module.q_proj_weight, module.k_proj_weight, module.v_proj_weight]
        else:
            continue
        decay.update({id(w): w for w in weights if w is not None and w.requires_grad})
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in decay]
    return [{"params": list(decay.values()), "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def _amp(tc: TrainConfig, device: torch.device) -> bool:
    return tc.mixed_precision == "bf16" or (tc.mixed_precision == "auto" and device.type == "cuda")


def train_loop(tc: TrainConfig, info: DistInfo, task: TrainTask, ckpt: Path | None, progress: bool = True) -> Path:
    """Train `task` to `tc.steps` and return the final policy directory (EMA weights when EMA is on).

    Everything that can fail on bad input has been built before this is called; the run
    directory is written from here on only."""
    run, device = Path(tc.out), info.device
    amp = _amp(tc, device)
    model = task.model
    params = [p for p in model.parameters() if p.requires_grad]
    state = load_training_state(ckpt) if ckpt is not None else None
    if state is not None and len(state["optimizer"]["param_groups"]) == 1:
        groups = params  # a run started before weight decay was split by parameter kind resumes as it began
    else:
        groups = parameter_groups(model, task.weight_decay)
    optimizer = torch.optim.AdamW(groups, lr=task.lr, weight_decay=task.weight_decay, betas=task.betas)
    lr_sched = get_cosine_schedule_with_warmup(optimizer, tc.effective_warmup, tc.steps)
    ema = EMAModel(params, decay=tc.ema_decay, use_ema_warmup=True, power=tc.ema_power) if tc.ema_decay > 0 else None
    start = 0
    if state is not None:
        try:
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            lr_sched.load_state_dict(state["lr_scheduler"])
            if ema is not None:
                ema.load_state_dict(state["ema"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise ValueError(f"training state {ckpt} does not match this run: {e}") from None
        start = int(state["step"])
    if ema is not None:
        ema.to(device)
    if info.is_main:
        run.mkdir(parents=True, exist_ok=True)
        remove_orphans(run)
        atomic_write_text(run / "train_config.json", tc.to_json())  # a resumed (or moved) run: where it is now
    info.barrier()
    train_model = DDP(model) if info.enabled else model
    model.train()

    def checkpoint(step: int) -> Path:
        if ema is not None:
            ema.store(params)
            ema.copy_to(params)
        ema_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if ema is not None:
            ema.restore(params)
        state = dict(
            step=step, model=model.state_dict(), optimizer=optimizer.state_dict(),
            lr_scheduler=lr_sched.state_dict(), ema=ema.state_dict() if ema is not None else None,
            world_size=info.world_size,
        )
        return save_checkpoint(run, step, task.policy, ema_sd, state, keep=tc.keep_checkpoints)

    logger = make_logger(tc.logger, run, tc) if info.is_main else None
    bar = tqdm(total=tc.steps, initial=start, disable=not (progress and info.is_main), desc=f"train {task.name}",
               dynamic_ncols=True)
    t0, done, n_logged = time.perf_counter(), 0, 0
    sums: dict[str, float] = {}
    last: dict[str, float] = {}
    for step in range(start, tc.steps):
        # Randomness is a function of (seed, rank, step): a resumed run draws exactly what an
        # uninterrupted one would have, without saving generator states.
        rng = np.random.default_rng([tc.seed, info.rank, step])
        gen = torch.Generator(device).manual_seed(int(rng.integers(2**62)))
        optimizer.zero_grad(set_to_none=True)
        step_metrics: dict[str, float] = {}
        for micro in range(task.grad_accum):
            batch = task.make_batch(rng, gen)
            sync = micro == task.grad_accum - 1 or not info.enabled
            with contextlib.nullcontext() if sync else train_model.no_sync():
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                    loss, metrics = task.compute_loss(batch, gen, train_model)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"training loss became {loss.item()} at step {step}")
                (loss / task.grad_accum).backward()
            for k, v in {"loss": loss, **metrics}.items():
                step_metrics[k] = step_metrics.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / task.grad_accum
        grad_norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)  # after backward
        optimizer.step()
        lr_sched.step()
        if ema is not None:
            ema.step(params)
        done += 1
        n_logged += 1
        for k, v in step_metrics.items():
            sums[k] = sums.get(k, 0.0) + v
        if info.is_main and ((step + 1) % tc.log_every == 0 or step + 1 == tc.steps):
            sps = done * tc.batch_size * info.world_size / (time.perf_counter() - t0)
            last = {k: v / n_logged for k, v in sums.items()}
            bar.set_postfix({**{k: f"{v:.4f}" for k, v in last.items()}, "samples_s": f"{sps:.0f}"})
            if logger:
                logger.log({**{f"train/{k}": v for k, v in last.items()}, "train/lr": lr_sched.get_last_lr()[0],
                            "train/grad_norm": float(grad_norm), "train/samples_per_s": sps}, step + 1)
            sums, n_logged = {}, 0
        bar.update(1)
        if (step + 1) % tc.save_every == 0 or step + 1 == tc.steps:
            if info.is_main:
                checkpoint(step + 1)
            info.barrier()
    bar.close()
    if logger:
        logger.close()
    elapsed = time.perf_counter() - t0
    final = run / "checkpoints" / f"step-{tc.steps:07d}" / POLICY_SUBDIR
    if info.is_main:
        if start >= tc.steps and not final.exists():
            checkpoint(tc.steps)
        summary = {"steps": tc.steps, "resumed_from": start, "steps_this_run": done, "wall_s": round(elapsed, 1),
                   "samples_per_s": round(done * tc.batch_size * info.world_size / max(elapsed, 1e-9), 1),
                   "world_size": info.world_size, **{f"final_{k}": v for k, v in last.items()},
                   **(task.summary or {})}
        atomic_write_text(run / "train_summary.json", json.dumps(summary, indent=2))
    info.barrier()
    return final
