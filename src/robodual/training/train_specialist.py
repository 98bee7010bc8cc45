"""Training the specialist: what differs from the shared loop (`training.loop`) is the policy it
builds from the dataset, and the batch, which conditions on a text embedding of the instruction or,
in the dual system, on the generalist's outputs with latency-aware augmentation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..common.images import images_to_tensor
from ..data import LeRobotDataset
from ..data.sampler import ChunkSampler
from ..policies.conditioning import latency_pairs, latency_pairs_generalist_first
from ..policies.specialist_policy import GENERALIST_ACTION_STATS, SpecialistPolicy, SpecialistPolicyConfig
from ..specialist.configuration import preset
from .augment import augment_images, perturb_generalist_actions
from .config import SpecialistTrainConfig
from .distributed import rank_and_world
from .generalist_source import GeneralistSource
from .inputs import ACTION_KEY, STATE_KEY, dataset_image_keys, dataset_stats, training_columns
from .loop import TrainTask, run_training

def build_policy_config(tc: SpecialistTrainConfig, ds: LeRobotDataset, text_dim: int) -> SpecialistPolicyConfig:
    for key in (STATE_KEY, ACTION_KEY):
        if key not in ds.features:
            raise ValueError(f"dataset {ds.root} has no {key!r} feature, which the specialist needs")
    image_keys = dataset_image_keys(ds, tc.cameras)
    if not image_keys:
        raise ValueError(f"dataset {ds.root} has no image features; the {tc.preset!r} preset needs at least one camera")
    data_size = int(ds.features[image_keys[0]]["shape"][0])
    spec = specialist_config(tc, image_keys, action_dim=int(ds.features[ACTION_KEY]["shape"][0]),
                             proprio_dim=int(ds.features[STATE_KEY]["shape"][0]), text_dim=text_dim,
                             data_size=data_size)
    extra = {"dataset": str(ds.root), "preset": tc.preset, "image_size": data_size, "augmentation": tc.augmentation}
    return SpecialistPolicyConfig(specialist=spec, text_pooling=tc.text_pooling, extra=extra)


def specialist_config(tc: SpecialistTrainConfig, image_keys: list[str], *, action_dim: int, proprio_dim: int,
                      text_dim: int, data_size: int):
    """The specialist's model config for the run `tc` on data of these shapes: the preset with the
    run's overrides (an experiment hashes it with placeholder shapes, so that a changed default
    changes the hash of every run it affects)."""
    kwargs = {}
    if tc.preset == "cpu":
        kwargs["image_size"] = tc.image_size or data_size
    overrides = dict(tc.overrides)
    for name in ("lr", "weight_decay"):
        if getattr(tc, name) is not None:
            overrides[name] = getattr(tc, name)
    spec = preset(tc.preset, sensor_names=image_keys, action_dim=action_dim, proprio_dim=proprio_dim,
                  latent_dim=text_dim, **kwargs, **overrides)
    if tc.preset == "paper" and tc.image_size:
        for s in spec.sensors:
            s.image_size = tc.image_size
        spec.validate()
    return spec


def train_specialist(tc: SpecialistTrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """Train and return the directory of the final policy (EMA weights). Everything is validated
    (config, dataset, stats, generalist, cache) before the run directory is written."""
    return run_training(tc, build_task, resume, progress)


def build_task(tc: SpecialistTrainConfig, device: torch.device) -> TrainTask:
    ds = LeRobotDataset(tc.dataset)
    stats = dataset_stats(ds, (STATE_KEY, ACTION_KEY))
    # Dual system: condition on the generalist's outputs (cache or on the fly); otherwise on a
    # text embedding of the instruction.
    gsrc = GeneralistSource(tc.generalist, ds, device, tc.cache,
                            instruction_augmentation=tc.instruction_augmentation) if tc.generalist else None
    latency_max = None
    if gsrc:
        pcfg = build_policy_config(tc, ds, gsrc.latent_dim)
        latency_max = gsrc.k_g if tc.latency_max is None else tc.latency_max
        pcfg.generalist_path, pcfg.generalist_fingerprint = str(gsrc.path.resolve()), gsrc.fingerprint
        pcfg.latency_max = latency_max
        pcfg.extra["generalist_cache"] = str(tc.cache) if tc.cache else None
        stats[GENERALIST_ACTION_STATS] = gsrc.action_stats
    else:
        from ..common.text import shared_text_embedder

        text_dim = shared_text_embedder(SpecialistPolicyConfig.text_encoder_path,
                                        SpecialistPolicyConfig.text_max_tokens).dim
        pcfg = build_policy_config(tc, ds, text_dim)
    torch.manual_seed(tc.seed)  # identical initial weights on every rank and every run
    policy = SpecialistPolicy(pcfg, stats).to(device)
    tasks = list(ds.tasks)
    # Instruction augmentation: each sample's instruction is drawn from its task's phrasings (one
    # per task, the task string, for a dataset without meta/robodual_phrasings.json or with it off).
    phrasings = [ds.phrasings()[t] for t in tasks] if tc.instruction_augmentation else [[t] for t in tasks]
    n_phrasings = np.array([len(p) for p in phrasings], dtype=np.int64)
    draw_phrasings = bool((n_phrasings > 1).any())
    if gsrc is None:
        policy.text_latents(tasks)  # encode every task once, before the first step
        others = list(dict.fromkeys(p for ps in phrasings for p in ps).keys() - set(tasks))
        if others:
            policy.text_latents(sorted(others))  # and the other phrasings (fills the encoder's cache)

    keys = [*pcfg.image_keys, STATE_KEY, ACTION_KEY, "episode_index", "task_index"]
    on_the_fly = gsrc is not None and gsrc.cache is None
    if on_the_fly:
        keys += [k for k in gsrc.image_keys if k not in keys]
    columns = training_columns(ds, keys, tc)  # frames on disk or in memory (tc.frame_store)
    rank, world = rank_and_world()
    sampler = ChunkSampler(columns, image_keys=pcfg.image_keys, chunk_size=pcfg.specialist.chunk_size,
                           rank=rank, world_size=world)
    sensors = pcfg.specialist.sensors

    def make_batch(rng: np.random.Generator, gen: torch.Generator) -> dict:
        if gsrc is None:
            b = sampler.sample(tc.batch_size, rng)
            ti = np.asarray(b["task_index"]).reshape(-1).astype(np.int64)
            if draw_phrasings:  # after the sampler's draws: without phrasings the stream is today's
                pick = rng.integers(0, n_phrasings[ti])
                cond = {"instructions": [phrasings[i][j] for i, j in zip(ti, pick)]}
            else:
                cond = {"instructions": [phrasings[i][0] for i in ti]}
        else:
            # Latency-aware augmentation: the specialist sees frame s (uniform over the data) and
            # denoises the actions from s on, conditioned on the output of the generalist for
            # frame t = s - tau through the shifted window; with instruction augmentation, for a
            # phrasing of t's task drawn per sample (after the other draws).
            if tc.latency_pairing == "generalist":  # the ablation arm: t uniform, s = t + tau
                t = sampler.draw(tc.batch_size, rng)
                s, tau = latency_pairs_generalist_first(t, sampler.episode_end, latency_max, rng)
            else:
                s = sampler.draw(tc.batch_size, rng)  # this rank's shard
                t, tau = latency_pairs(s, sampler.episode_start, latency_max, rng)
            b = sampler.gather(s)
            gout = gsrc.outputs(t, columns, rng)
            # drawn from gen before the image shifts (nothing is drawn at std 0)
            gout.actions = perturb_generalist_actions(gout.actions, tc.generalist_action_noise,
                                                      gsrc.generalist.tokenizer, gen)
            cond = {"generalist": gout, "age": torch.as_tensor(tau, device=device)}
        return {
            "state": torch.as_tensor(b["state"], device=device),
            "actions": torch.as_tensor(b["actions"], device=device),
            "action_mask": torch.as_tensor(b["action_mask"], device=device),
            "images": {s.name: augment_images(images_to_tensor(b[s.name], s.image_size, device), tc, gen)
                       for s in sensors},
            **cond,
        }

    spec = pcfg.specialist
    return TrainTask(
        name="specialist", model=policy.model, policy=policy, make_batch=make_batch,
        compute_loss=lambda batch, gen, module: policy.compute_loss(batch, gen, model=module),
        lr=spec.lr, weight_decay=spec.weight_decay, betas=tuple(spec.betas),
        summary={"params": policy.model.parameter_breakdown()},
    )
