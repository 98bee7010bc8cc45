"""Training the specialist: torchrun/DDP on CPU (gloo) or GPUs (nccl), AdamW + cosine warm-up,
EMA weights for evaluation, clipping after backward, atomic checkpoints and exact resume."""

from __future__ import annotations

import json
import math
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
from ..policies.conditioning import latency_offsets, shifted_window
from ..policies.specialist_policy import (
    GENERALIST_ACTION_STATS,
    SpecialistPolicy,
    SpecialistPolicyConfig,
    images_to_tensor,
)
from ..policies.text_condition import TextEmbedder
from ..specialist.configuration import preset
from .augment import random_shift
from .checkpoint import latest_checkpoint, load_training_state, save_checkpoint
from .config import TrainConfig
from .distributed import DistInfo, cleanup, init_distributed
from .generalist_source import GeneralistSource
from .logger import make_logger

STATE_KEY, ACTION_KEY = "observation.state", "action"


def dataset_image_keys(ds: LeRobotDataset, cameras: list[str] | None) -> list[str]:
    keys = ds.image_keys
    if not cameras:
        return keys
    out = []
    for cam in cameras:
        key = cam if cam.startswith("observation.") else f"observation.images.{cam}"
        if key not in keys:
            raise ValueError(f"camera {cam!r} is not in the dataset; it has {keys}")
        out.append(key)
    return out


def build_policy_config(tc: TrainConfig, ds: LeRobotDataset, text_dim: int) -> SpecialistPolicyConfig:
    for key in (STATE_KEY, ACTION_KEY):
        if key not in ds.features:
            raise ValueError(f"dataset {ds.root} has no {key!r} feature, which the specialist needs")
    image_keys = dataset_image_keys(ds, tc.cameras)
    if not image_keys:
        raise ValueError(f"dataset {ds.root} has no image features; the {tc.preset!r} preset needs at least one camera")
    kwargs = {}
    if tc.preset == "cpu":
        kwargs["image_size"] = tc.image_size or int(ds.features[image_keys[0]]["shape"][0])
    spec = preset(
        tc.preset, sensor_names=image_keys,
        action_dim=int(ds.features[ACTION_KEY]["shape"][0]),
        proprio_dim=int(ds.features[STATE_KEY]["shape"][0]),
        latent_dim=text_dim, **kwargs, **tc.overrides,
    )
    if tc.preset == "paper" and tc.image_size:
        for s in spec.sensors:
            s.image_size = tc.image_size
        spec.validate()
    extra = {"dataset": str(ds.root), "preset": tc.preset, "image_size": int(ds.features[image_keys[0]]["shape"][0])}
    return SpecialistPolicyConfig(specialist=spec, extra=extra)


def _resolve_run(tc: TrainConfig, resume: bool) -> tuple[TrainConfig, Path | None]:
    """The config to train with and the checkpoint to resume from; writes nothing."""
    run = Path(tc.out)
    cfg_file = run / "train_config.json"
    ckpt = latest_checkpoint(run) if run.exists() else None
    if not resume:
        if cfg_file.exists() or ckpt is not None:
            raise FileExistsError(f"run directory {run} already holds a run; pass --resume to continue it or choose another --out")
        return tc, None
    if not cfg_file.exists():
        raise FileNotFoundError(f"--resume: {run} holds no run (no train_config.json)")
    saved = TrainConfig.load(cfg_file)
    saved.steps = tc.steps  # a resumed run may be extended
    return saved, ckpt


def train_specialist(tc: TrainConfig, resume: bool = False, progress: bool = True, threads: int | None = None) -> Path:
    """Train and return the directory of the final policy (EMA weights)."""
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
    # Dual system: condition on the generalist's outputs (cache or on the fly); otherwise on a
    # text embedding of the instruction. Both are validated before anything is written.
    gsrc = GeneralistSource(tc.generalist, ds, device, tc.cache) if tc.generalist else None
    text = None if gsrc else TextEmbedder()
    pcfg = build_policy_config(tc, ds, gsrc.latent_dim if gsrc else text.dim)
    latency_max = None
    if gsrc:
        latency_max = gsrc.k_g if tc.latency_max is None else tc.latency_max
        pcfg.generalist_path, pcfg.generalist_fingerprint = str(gsrc.path.resolve()), gsrc.fingerprint
        pcfg.latency_max = latency_max
        pcfg.extra["generalist_cache"] = str(tc.cache) if tc.cache else None
    if info.is_main and ckpt is None:
        run.mkdir(parents=True, exist_ok=True)
        (run / "train_config.json").write_text(tc.to_json())
    info.barrier()
    stats = {k: NormStats.from_stats(ds.stats[k]) for k in (STATE_KEY, ACTION_KEY)}
    if gsrc:
        stats[GENERALIST_ACTION_STATS] = gsrc.action_stats
    torch.manual_seed(tc.seed)  # identical initial weights on every rank and every run
    policy = SpecialistPolicy(pcfg, stats).to(device)
    if text is not None:
        policy._text = text
        task_lat, task_mask = text.encode(list(ds.tasks))
        task_lat, task_mask = task_lat.to(device), task_mask.to(device)

    on_the_fly = gsrc is not None and gsrc.cache is None
    keys = [*pcfg.image_keys, STATE_KEY, ACTION_KEY, "episode_index", "task_index"]
    if on_the_fly:
        keys += [k for k in gsrc.image_keys if k not in keys]
    columns = ds.load_columns(keys)
    sampler = ChunkSampler(columns, image_keys=pcfg.image_keys, chunk_size=pcfg.specialist.chunk_size)

    model = policy.model
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay, betas=(0.95, 0.999))
    lr_sched = get_cosine_schedule_with_warmup(optimizer, tc.effective_warmup, tc.steps)
    ema = EMAModel(params, decay=tc.ema_decay, use_ema_warmup=True, power=tc.ema_power)
    start = 0
    if ckpt is not None:
        state = load_training_state(ckpt)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        lr_sched.load_state_dict(state["lr_scheduler"])
        ema.load_state_dict(state["ema"])
        start = int(state["step"])
    ema.to(device)
    train_model = DDP(model) if info.enabled else model
    model.train()

    def checkpoint(step: int) -> Path:
        ema.store(params)
        ema.copy_to(params)
        ema_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
        ema.restore(params)
        state = dict(
            step=step, model=model.state_dict(), optimizer=optimizer.state_dict(),
            lr_scheduler=lr_sched.state_dict(), ema=ema.state_dict(), world_size=info.world_size,
        )
        return save_checkpoint(run, step, policy, ema_sd, state, keep=tc.keep_checkpoints)

    logger = make_logger(tc.logger, run, tc) if info.is_main else None
    bar = tqdm(total=tc.steps, initial=start, disable=not (progress and info.is_main), desc="train specialist",
               dynamic_ncols=True)
    t0, done, loss_acc, loss_n = time.perf_counter(), 0, 0.0, 0
    for step in range(start, tc.steps):
        # Randomness is a function of (seed, rank, step): a resumed run draws exactly what an
        # uninterrupted one would have, without saving generator states.
        rng = np.random.default_rng([tc.seed, info.rank, step])
        gen = torch.Generator(device).manual_seed(int(rng.integers(2**62)))
        if gsrc is None:
            b = sampler.sample(tc.batch_size, rng)
        else:
            # Latency-aware augmentation: the generalist saw frame t, the specialist sees t + tau
            # and denoises the actions from t + tau on, conditioned on the shifted window.
            t = rng.integers(0, sampler.num_frames, size=tc.batch_size)
            tau = latency_offsets(t, sampler.episode_end, latency_max, rng)
            b = sampler.gather(t + tau)
            out = gsrc.outputs(t, columns)
            g_actions, g_mask = shifted_window(
                out.actions, torch.as_tensor(tau, device=device), pcfg.specialist.chunk_size
            )
        batch = {
            "state": torch.as_tensor(b["state"], device=device),
            "actions": torch.as_tensor(b["actions"], device=device),
            "action_mask": torch.as_tensor(b["action_mask"], device=device),
            "images": {
                s.name: random_shift(images_to_tensor(b[s.name], s.image_size, device), tc.random_shift, gen)
                for s in pcfg.specialist.sensors
            },
        }
        if gsrc is None:
            ti = torch.as_tensor(b["task_index"], device=device)
            batch.update(latents=task_lat[ti], latents_mask=task_mask[ti])
        else:
            batch.update(latents=out.latents, latents_mask=out.latents_mask,
                         generalist_actions=g_actions, generalist_actions_mask=g_mask)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            loss = policy.compute_loss(batch, gen, model=train_model)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {loss.item()} at step {step}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)  # after backward
        optimizer.step()
        lr_sched.step()
        ema.step(params)
        done += 1
        loss_acc += loss.item()
        loss_n += 1
        if info.is_main and ((step + 1) % tc.log_every == 0 or step + 1 == tc.steps):
            elapsed = time.perf_counter() - t0
            sps = done * tc.batch_size * info.world_size / elapsed
            mean_loss = loss_acc / loss_n
            bar.set_postfix(loss=f"{mean_loss:.4f}", samples_s=f"{sps:.0f}")
            if logger:
                logger.log({"train/loss": mean_loss, "train/lr": lr_sched.get_last_lr()[0],
                            "train/grad_norm": float(grad_norm), "train/samples_per_s": sps}, step + 1)
            loss_acc, loss_n = 0.0, 0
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
                   "world_size": info.world_size, "params": model.parameter_breakdown()}
        (run / "train_summary.json").write_text(json.dumps(summary, indent=2))
    info.barrier()
    return final


def steps_for_budget(samples_per_s: float, seconds: float, batch_size: int) -> int:
    return max(1, math.floor(samples_per_s * seconds / batch_size))
