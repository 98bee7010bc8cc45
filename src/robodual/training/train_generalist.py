"""Training the generalist: what differs from the shared loop (`training.loop`) is the backend it
builds from the dataset and the batch (a chunk of k_g future actions, normalised); the loss is the
backend's own `compute_loss` (next-token cross-entropy on the action tokens).

`GeneralistTrainConfig.overrides` holds the backend config's fields (e.g. {"width": 128}).
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from ..common.images import images_to_tensor
from ..data import LeRobotDataset
from ..data.sampler import ChunkSampler
from ..generalist.base import build_generalist
from ..generalist.configuration import CONFIG_CLASSES, GeneralistConfig
from ..policies.generalist_policy import GeneralistPolicy
from .augment import augment_images
from .config import GeneralistTrainConfig
from .distributed import rank_and_world
from .inputs import ACTION_KEY, STATE_KEY, dataset_image_keys, dataset_stats, training_columns
from .loop import TrainTask, run_training


def build_generalist_config(tc: GeneralistTrainConfig, ds: LeRobotDataset) -> tuple[GeneralistConfig, dict]:
    if ACTION_KEY not in ds.features:
        raise ValueError(f"dataset {ds.root} has no {ACTION_KEY!r} feature, which the generalist needs")
    image_keys = dataset_image_keys(ds, tc.cameras)
    if not image_keys:
        raise ValueError(f"dataset {ds.root} has no image features; the generalist needs at least one camera")
    data_size = int(ds.features[image_keys[0]]["shape"][0])
    cfg = generalist_config(tc, image_keys, action_dim=int(ds.features[ACTION_KEY]["shape"][0]), data_size=data_size)
    return cfg, {"dataset": str(ds.root), "image_size": data_size, "augmentation": tc.augmentation}


def generalist_config(tc: GeneralistTrainConfig, image_keys: list[str], *, action_dim: int,
                      data_size: int) -> GeneralistConfig:
    """The backend config of a run from scratch on data of these shapes (an experiment hashes it
    with placeholder shapes, so that a changed default changes the hash of every run it affects)."""
    if tc.camera_pool:  # one view slot, named after the first camera, fed by all of them
        image_keys = image_keys[:1]
    kw: dict = {}
    if tc.backend == "tiny":
        kw["image_size"] = tc.image_size or data_size
    elif tc.image_size:
        kw["image_size"] = tc.image_size
    for name in ("chunk_size", "model_path", "lora_rank", "lr", "weight_decay"):
        if getattr(tc, name) is not None:
            kw[name] = getattr(tc, name)
    kw.update(tc.overrides)
    kw.update(action_dim=action_dim, image_keys=list(image_keys))
    cls = CONFIG_CLASSES[tc.backend]
    unknown = sorted(set(kw) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"generalist config: unknown fields {unknown} for backend {tc.backend!r}")
    return cls(**kw)


def train_generalist(tc: GeneralistTrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """Train and return the directory of the final policy (EMA weights when EMA is on). Everything
    is validated before the run directory is written."""
    return run_training(tc, build_task, resume, progress)


def _state_dim(ds: LeRobotDataset) -> int:
    """Dimensions of the dataset's robot state (0: it has none)."""
    return int(ds.features[STATE_KEY]["shape"][0]) if STATE_KEY in ds.features else 0


def start_from(tc: GeneralistTrainConfig, ds: LeRobotDataset, device: torch.device) -> GeneralistPolicy:
    """The trained generalist of `tc.init_from`, checked against the dataset, ready to train on."""
    try:
        base = GeneralistPolicy.from_pretrained(tc.init_from, device=device, trainable=True)
    except (OSError, ValueError) as e:
        raise ValueError(f"init_from: cannot load a generalist from {tc.init_from}: {e}") from None
    gcfg = base.config
    if gcfg.backend != tc.backend:
        raise ValueError(f"init_from: {tc.init_from} is a {gcfg.backend!r} generalist, the run's backend is "
                         f"{tc.backend!r}")
    want = dataset_image_keys(ds, tc.cameras)
    if tc.camera_pool:
        want = want[:1]
    slots = list(gcfg.image_keys)
    if len(slots) != len(want):
        raise ValueError(f"init_from: the generalist has {len(slots)} view slot(s) {slots}, the run gives "
                         f"{len(want)} camera(s) {want}; choose {len(slots)} with --cameras")
    camera_map = {}
    if slots != list(want):  # the dataset's cameras fill the generalist's view slots, in order
        camera_map = {new: old for new, old in zip(want, slots) if new != old}
        gcfg.image_keys = list(want)
    dim = int(ds.features[ACTION_KEY]["shape"][0]) if ACTION_KEY in ds.features else None
    if dim != gcfg.action_dim:
        raise ValueError(f"init_from: the generalist acts in {gcfg.action_dim} dimensions, the dataset's "
                         f"{ACTION_KEY!r} has {dim}")
    size = int(ds.features[want[0]]["shape"][0])  # resized to the generalist's input
    if tc.image_size is not None and tc.image_size != getattr(gcfg, "image_size", tc.image_size):
        raise ValueError(f"init_from: image_size {tc.image_size} differs from the generalist's {gcfg.image_size}"
                         " (the dataset's images are resized to it; leave image_size unset)")
    base.extra.update(dataset=str(ds.root), image_size=size, init_from=str(tc.init_from),
                      augmentation=tc.augmentation)
    aux = getattr(gcfg, "aux_state_dim", 0)
    state_dim = _state_dim(ds)
    if aux and aux != state_dim:  # the head is training-only; another robot's state cannot feed it
        print(f"init_from: the auxiliary state head is dropped: it regresses a {aux}-d state, the dataset's "
              f"{STATE_KEY!r} has {state_dim or 'no'} dimensions", flush=True)
        gcfg.aux_state_dim = 0
        base.generalist.state_head = None
        base.extra["aux_state_head"] = f"dropped ({aux}-d, the dataset's state is {state_dim}-d)"
    if tc.init_reset:  # those parts start from a fresh model's weights (seeded: the same every run)
        base.generalist.reinitialize(tc.init_reset, seed=tc.seed)
        base.extra["init_reset"] = list(tc.init_reset)
    if camera_map:
        base.extra["camera_map"] = camera_map
    base.generalist.train()
    return base


def build_task(tc: GeneralistTrainConfig, device: torch.device) -> TrainTask:
    ds = LeRobotDataset(tc.dataset)
    torch.manual_seed(tc.seed)  # identical initial weights on every rank and every run
    if tc.init_from is not None:  # fine-tuning: the checkpoint's config, weights and action statistics
        policy = start_from(tc, ds, device)
        model, gcfg = policy.generalist, policy.config
    else:
        gcfg, extra = build_generalist_config(tc, ds)
        stats = dataset_stats(ds, (ACTION_KEY,))
        model = build_generalist(gcfg).to(device)
        policy = GeneralistPolicy(model, stats, ACTION_KEY, extra)

    aux_dim = getattr(gcfg, "aux_state_dim", 0)
    if aux_dim:  # the auxiliary head's target: the state at the chunk's first frame, in [-1, 1]
        have = _state_dim(ds)
        if have != aux_dim:
            raise ValueError(f"generalist config: aux_state_dim is {aux_dim}, but the dataset's {STATE_KEY!r} has "
                             f"{have or 'no'} dimensions; set aux_state_dim to {have} or 0")
        state_stats = dataset_stats(ds, (STATE_KEY,))[STATE_KEY]
    image_keys = gcfg.image_keys
    # camera_pool: every camera of the run is read, and each sample's view slot takes one of them
    read_keys = dataset_image_keys(ds, tc.cameras) if tc.camera_pool else list(image_keys)
    keys = [*read_keys, STATE_KEY, ACTION_KEY, "episode_index", "task_index"]
    rank, world = rank_and_world()
    sampler = ChunkSampler(training_columns(ds, keys, tc), image_keys=read_keys, chunk_size=gcfg.chunk_size,
                           rank=rank, world_size=world)  # frames on disk or in memory (tc.frame_store)
    tasks = list(ds.tasks)
    # Instruction augmentation: each sample's prompt is drawn from its task's phrasings (one per
    # task, the task string, for a dataset without meta/robodual_phrasings.json or with it off).
    phrasings = [ds.phrasings()[t] for t in tasks] if tc.instruction_augmentation else [[t] for t in tasks]
    n_phrasings = np.array([len(p) for p in phrasings], dtype=np.int64)
    draw_phrasings = bool((n_phrasings > 1).any())
    aug_size = model.augment_size  # None: the backend takes raw camera images (its own processor)

    def make_batch(rng: np.random.Generator, gen: torch.Generator) -> dict:
        b = sampler.sample(tc.batch_size, rng)
        ti = np.asarray(b["task_index"]).reshape(-1).astype(np.int64)
        if draw_phrasings:  # after the sampler's draws: without phrasings the stream is today's
            pick = rng.integers(0, n_phrasings[ti])
            instructions = [phrasings[i][j] for i, j in zip(ti, pick)]
        else:
            instructions = [phrasings[i][0] for i in ti]
        if tc.camera_pool:
            views = rng.integers(0, len(read_keys), size=len(ti))
            b[image_keys[0]] = np.stack([b[k] for k in read_keys])[views, np.arange(len(ti))]
        if aug_size is None:
            images = {k: torch.as_tensor(b[k], device=device) for k in image_keys}
        else:
            images = {k: augment_images(images_to_tensor(b[k], aug_size, device), tc, gen)
                      for k in image_keys}
        return {
            "images": images,
            "instructions": instructions,
            "actions": policy.action_stats.normalize(torch.as_tensor(b["actions"], device=device)),
            "action_mask": torch.as_tensor(b["action_mask"], device=device),
            **({"state": state_stats.normalize(torch.as_tensor(b["state"], device=device))} if aux_dim else {}),
            **({"first_step_weight": float(tc.first_step_weight)} if tc.first_step_weight != 1 else {}),
        }

    return TrainTask(
        name="generalist", model=model, policy=policy, make_batch=make_batch,
        compute_loss=lambda batch, gen, module: model.compute_loss(batch, model=module),
        lr=gcfg.lr if tc.lr is None else tc.lr,
        weight_decay=gcfg.weight_decay if tc.weight_decay is None else tc.weight_decay,
        betas=tuple(gcfg.betas), grad_accum=gcfg.grad_accum,
        summary={"params": model.parameter_breakdown()},
    )
