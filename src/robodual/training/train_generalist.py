"""Training the generalist: the same loop as the specialist's (torchrun/DDP, AdamW + cosine
warm-up, optional EMA, clipping after backward, atomic checkpoints, exact resume), on next-token
cross-entropy over the action tokens of a chunk of k_g future actions.

The run layout is the specialist's: RUN/train_config.json, RUN/checkpoints/step-*/{pretrained_model,
training_state.pt}, RUN/checkpoints/last, RUN/logs, RUN/train_summary.json. `TrainConfig.overrides`
holds GeneralistConfig fields (e.g. {"width": 128, "layers": 4}); `ema_decay <= 0` turns EMA off.
"""

from __future__ import annotations

import contextlib

import json
import time
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm.auto import tqdm

from ..data.lerobot_format import LeRobotDataset
from ..data.sampler import ChunkSampler
from ..data.stats import NormStats
from ..generalist.base import backend_module
from ..generalist.configuration import TINY_DEFAULTS
from ..generalist.configuration import GeneralistConfig
from ..policies.specialist_policy import images_to_tensor
from ..policies.text_condition import TextEmbedder
from .augment import random_shift
from .checkpoint import load_training_state, save_checkpoint
from .config import TrainConfig
from .distributed import DistInfo, cleanup, init_distributed
from .logger import make_logger
from .train_specialist import _resolve_run, dataset_image_keys

STATE_KEY, ACTION_KEY = "observation.state", "action"


def build_generalist_config(tc: TrainConfig, ds: LeRobotDataset) -> tuple[GeneralistConfig, dict]:
    if ACTION_KEY not in ds.features:
        raise ValueError(f"dataset {ds.root} has no {ACTION_KEY!r} feature, which the generalist needs")
    image_keys = dataset_image_keys(ds, tc.cameras)
    if not image_keys:
        raise ValueError(f"dataset {ds.root} has no image features; the generalist needs at least one camera")
    data_size = int(ds.features[image_keys[0]]["shape"][0])
    kw: dict = {}
    if tc.backend == "tiny":
        kw.update(TINY_DEFAULTS)
        kw["image_size"] = tc.image_size or data_size
    elif tc.image_size:
        kw["image_size"] = tc.image_size
    if tc.chunk_size:
        kw["chunk_size"] = tc.chunk_size
    if tc.model_path:
        kw["model_path"] = tc.model_path
    if tc.lora_rank is not None:
        kw["lora_rank"] = tc.lora_rank
    kw.update(tc.overrides)
    kw.update(backend=tc.backend, action_dim=int(ds.features[ACTION_KEY]["shape"][0]), image_keys=image_keys,
              lr=tc.lr, weight_decay=tc.weight_decay)
    cfg = GeneralistConfig.from_dict(kw)  # validates (and rejects unknown override names)
    extra = {"dataset": str(ds.root), "image_size": data_size}
    return cfg, extra


def train_generalist(tc: TrainConfig, resume: bool = False, progress: bool = True, threads: int | None = None) -> Path:
    """Train and return the directory of the final policy (EMA weights when EMA is on)."""
    tc.validate()
    info = init_distributed(tc.device)
    try:
        return _train(tc, resume, progress, info, threads)
    finally:
        cleanup()


def _train(tc: TrainConfig, resume: bool, progress: bool, info: DistInfo, threads: int | None) -> Path:
    if threads:
        torch.set_num_threads(threads)
    tc, ckpt = _resolve_run(tc, resume)
    run, device = Path(tc.out), info.device
    amp = tc.mixed_precision == "bf16" or (tc.mixed_precision == "auto" and device.type == "cuda")

    ds = LeRobotDataset(tc.dataset)
    gcfg, extra = build_generalist_config(tc, ds)  # validates the dataset before anything is written
    try:
        model_cls = backend_module(gcfg.backend).MODEL_CLASS
    except ModuleNotFoundError as e:
        raise ValueError(f"generalist backend {gcfg.backend!r} is not available: {e}") from None
    if info.is_main and ckpt is None:
        run.mkdir(parents=True, exist_ok=True)
        (run / "train_config.json").write_text(tc.to_json())
    info.barrier()
    stats = {ACTION_KEY: NormStats.from_stats(ds.stats[ACTION_KEY])}
    torch.manual_seed(tc.seed)  # identical initial weights on every rank and every run
    model = model_cls(gcfg, stats, extra=extra).to(device)
    # The tiny backend takes frozen sentence-encoder states of the instruction; a Hugging Face
    # VLM tokenizes the instruction itself.
    text_states = gcfg.backend == "tiny"
    if text_states:
        text = TextEmbedder(gcfg.text_model_path, gcfg.text_max_tokens)
        model._text = text
        task_lat, task_mask = text.encode(list(ds.tasks))
        task_lat, task_mask = task_lat.to(device), task_mask.to(device)

    image_keys = gcfg.image_keys
    keys = [*image_keys, STATE_KEY, ACTION_KEY, "episode_index", "task_index"]
    sampler = ChunkSampler(ds.load_columns(keys), image_keys=image_keys, chunk_size=gcfg.chunk_size)
    action_stats = stats[ACTION_KEY]

    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay, betas=(0.9, 0.95))
    lr_sched = get_cosine_schedule_with_warmup(optimizer, tc.effective_warmup, tc.steps)
    ema = EMAModel(params, decay=tc.ema_decay, use_ema_warmup=True, power=tc.ema_power) if tc.ema_decay > 0 else None
    start = 0
    if ckpt is not None:
        state = load_training_state(ckpt)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        lr_sched.load_state_dict(state["lr_scheduler"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        start = int(state["step"])
    if ema is not None:
        ema.to(device)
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
        return save_checkpoint(run, step, model, ema_sd, state, keep=tc.keep_checkpoints)

    logger = make_logger(tc.logger, run, tc) if info.is_main else None
    bar = tqdm(total=tc.steps, initial=start, disable=not (progress and info.is_main), desc="train generalist",
               dynamic_ncols=True)
    t0, done, loss_acc, acc_acc, loss_n = time.perf_counter(), 0, 0.0, 0.0, 0
    last = {}
    for step in range(start, tc.steps):
        # Randomness is a function of (seed, rank, step), as in train_specialist.
        rng = np.random.default_rng([tc.seed, info.rank, step])
        gen = torch.Generator(device).manual_seed(int(rng.integers(2**62)))
        optimizer.zero_grad(set_to_none=True)
        loss_sum = acc_sum = 0.0
        for micro in range(gcfg.grad_accum):  # gradient accumulation: grad_accum micro-batches per step
            b = sampler.sample(tc.batch_size, rng)
            actions = action_stats.normalize(torch.as_tensor(b["actions"], device=device))
            mask = torch.as_tensor(b["action_mask"], device=device)
            sync = micro == gcfg.grad_accum - 1 or not info.enabled
            with (contextlib.nullcontext() if sync else train_model.no_sync()):
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                    if text_states:
                        ti = torch.as_tensor(b["task_index"], device=device)
                        images = {k: random_shift(images_to_tensor(b[k], gcfg.image_size, device), tc.random_shift, gen)
                                  for k in image_keys}
                        loss, acc = train_model(images, task_lat[ti], task_mask[ti], actions, mask, return_accuracy=True)
                    else:
                        images = {k: torch.as_tensor(b[k], device=device) for k in image_keys}
                        instructions = [ds.tasks[i] for i in b["task_index"]]
                        loss, acc = train_model(images, instructions, actions, mask, return_accuracy=True)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"training loss became {loss.item()} at step {step}")
                (loss / gcfg.grad_accum).backward()
            loss_sum += loss.item() / gcfg.grad_accum
            acc_sum += acc.item() / gcfg.grad_accum
        grad_norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)  # after backward
        optimizer.step()
        lr_sched.step()
        if ema is not None:
            ema.step(params)
        done += 1
        loss_acc += loss_sum
        acc_acc += acc_sum
        loss_n += 1
        if info.is_main and ((step + 1) % tc.log_every == 0 or step + 1 == tc.steps):
            elapsed = time.perf_counter() - t0
            sps = done * tc.batch_size * info.world_size / elapsed
            last = {"loss": loss_acc / loss_n, "token_acc": acc_acc / loss_n}
            bar.set_postfix(loss=f"{last['loss']:.4f}", acc=f"{last['token_acc']:.3f}", samples_s=f"{sps:.0f}")
            if logger:
                logger.log({"train/loss": last["loss"], "train/token_accuracy": last["token_acc"],
                            "train/lr": lr_sched.get_last_lr()[0], "train/grad_norm": float(grad_norm),
                            "train/samples_per_s": sps}, step + 1)
            loss_acc, acc_acc, loss_n = 0.0, 0.0, 0
        bar.update(1)
        if (step + 1) % tc.save_every == 0 or step + 1 == tc.steps:
            if info.is_main:
                checkpoint(step + 1)
            info.barrier()
    bar.close()
    if logger:
        logger.close()
    elapsed = time.perf_counter() - t0
    final = run / "checkpoints" / f"step-{tc.steps:07d}" / "pretrained_model"
    if info.is_main:
        if start >= tc.steps and not final.exists():
            checkpoint(tc.steps)
        summary = {"steps": tc.steps, "resumed_from": start, "steps_this_run": done, "wall_s": round(elapsed, 1),
                   "samples_per_s": round(done * tc.batch_size * info.world_size / max(elapsed, 1e-9), 1),
                   "world_size": info.world_size, "final_loss": last.get("loss"),
                   "final_token_accuracy": last.get("token_acc"), "params": model.parameter_breakdown()}
        (run / "train_summary.json").write_text(json.dumps(summary, indent=2))
    info.barrier()
    return final
