"""Training configuration: what every trainer shares (`TrainConfig`) and what each adds
(`SpecialistTrainConfig`, `GeneralistTrainConfig`).

Optimiser hyper-parameters have one default each, in the model's own config
(`SpecialistConfig.lr`, `GeneralistConfig.lr`, ...: the paper's appendix B values); `lr` and
`weight_decay` here override them for one run (None: the model's).
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from ..generalist.configuration import TINY_MODULE_GROUPS


def _check(ok: bool, name: str, expected: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"train config: {name} must be {expected}, got {value!r}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class TrainConfig:
    """What every trainer shares.

    Args:
        dataset: the LeRobot v3.0 dataset directory to train on.
        out: the run directory (train_config.json, checkpoints/, logs/, train_summary.json).
        steps: optimiser steps in all (a resumed run may be extended by raising it).
        batch_size: samples per step and process.
        lr: AdamW learning rate for this run (None: the model config's default).
        weight_decay: AdamW weight decay for this run (None: the model config's default).
        warmup_steps: linear warm-up of the cosine schedule (paper: 1000), capped at a tenth of
            the run for short runs.
        grad_clip: gradient-norm clipping, applied after backward.
        ema_decay: decay of the EMA weights that checkpoints save for evaluation (0: no EMA).
        ema_power: EMA warm-up power (as in Diffusion Policy).
        seed: seed of initial weights and of every random draw (a function of seed, rank, step).
        save_every: steps between checkpoints.
        keep_checkpoints: checkpoints kept (the oldest are removed).
        log_every: steps between log lines.
        random_shift: pixels of random-shift image augmentation (0: off); not in the paper.
        color_jitter: strength of the per-sample brightness, contrast, saturation and hue jitter
            (`augment.color_jitter`; 1: LeRobot's default ranges; 0: off, the default); not in
            the paper. Saved with the checkpoint (its config's `extra.augmentation`).
        instruction_augmentation: draw each sample's instruction uniformly from its task's phrasings
            (the dataset's meta/robodual_phrasings.json; a dataset without it has one per task, and
            then, as with this off, every sample gets its task string); for the specialist's text
            condition and the generalist's prompt; a dual specialist gets the generalist's outputs
            for the drawn phrasing (from a cache made with --phrasings all, or on the fly).
        cameras: the dataset cameras to use (None: all).
        frame_store: where training reads camera frames from: "disk" (decoded once into a raw
            frame store beside the dataset, reused while the dataset is unchanged; a batch reads
            only its frames, so memory does not grow with the dataset) or "memory" (every frame
            decoded into RAM at start). Both give identical batches.
        frame_store_dir: where the disk frame store lives (None: <dataset>/.robodual, or the user cache
            directory when the dataset's directory cannot be written).
        image_size: model input size (None: the preset's for paper, the dataset's otherwise).
        logger: tensorboard, wandb or none.
        device: auto, cpu or cuda.
        mixed_precision: auto (bf16 on CUDA), bf16 or no.
        threads: torch CPU threads (None: torch's default).
        overrides: model config fields to override, e.g. {"guidance_scale": 1.0}.
    """

    dataset: str
    out: str
    steps: int = 10_000
    batch_size: int = 64
    lr: float | None = None
    weight_decay: float | None = None
    warmup_steps: int = 1000
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    ema_power: float = 0.75
    seed: int = 0
    save_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 25
    random_shift: int = 4
    color_jitter: float = 0.0
    instruction_augmentation: bool = True
    cameras: list[str] | None = None
    frame_store: str = "disk"
    frame_store_dir: str | None = None
    image_size: int | None = None
    logger: str = "tensorboard"
    device: str = "auto"
    mixed_precision: str = "auto"
    threads: int | None = None
    overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "save_every", "log_every", "keep_checkpoints"):
            v = getattr(self, name)
            _check(_is_int(v) and v > 0, name, "an integer > 0", v)
        for name in ("warmup_steps", "random_shift", "seed"):
            v = getattr(self, name)
            _check(_is_int(v) and v >= 0, name, "an integer >= 0", v)
        _check(self.lr is None or (_is_num(self.lr) and self.lr > 0), "lr", "a finite number > 0", self.lr)
        _check(self.weight_decay is None or (_is_num(self.weight_decay) and self.weight_decay >= 0),
               "weight_decay", "a finite number >= 0", self.weight_decay)
        _check(_is_num(self.grad_clip) and self.grad_clip > 0, "grad_clip", "a finite number > 0", self.grad_clip)
        _check(_is_num(self.color_jitter) and 0 <= self.color_jitter <= 2, "color_jitter", "a number in [0, 2]",
               self.color_jitter)
        _check(_is_num(self.ema_decay) and 0 <= self.ema_decay < 1, "ema_decay", "a number in [0, 1)", self.ema_decay)
        _check(_is_num(self.ema_power) and self.ema_power > 0, "ema_power", "a finite number > 0", self.ema_power)
        _check(isinstance(self.instruction_augmentation, bool), "instruction_augmentation", "true or false",
               self.instruction_augmentation)
        _check(self.frame_store in ("disk", "memory"), "frame_store", "disk or memory", self.frame_store)
        _check(self.frame_store_dir is None or (isinstance(self.frame_store_dir, str) and self.frame_store_dir),
               "frame_store_dir", "a directory path", self.frame_store_dir)
        _check(self.logger in ("tensorboard", "wandb", "none"), "logger", "tensorboard, wandb or none", self.logger)
        _check(self.device in ("auto", "cpu", "cuda"), "device", "auto, cpu or cuda", self.device)
        _check(self.mixed_precision in ("auto", "bf16", "no"), "mixed_precision", "auto, bf16 or no",
               self.mixed_precision)
        _check(self.threads is None or (_is_int(self.threads) and self.threads > 0), "threads", "an integer > 0",
               self.threads)
        _check(self.image_size is None or (_is_int(self.image_size) and self.image_size > 0), "image_size",
               "an integer > 0", self.image_size)
        _check(isinstance(self.overrides, dict), "overrides", "a JSON object of model config fields", self.overrides)
        if self.cameras is not None:
            _check(isinstance(self.cameras, list) and all(isinstance(c, str) and c for c in self.cameras),
                   "cameras", "a list of camera names", self.cameras)

    #: fields that name files or directories: saved resolved (absolute), so that a run resumed
    #: from another working directory finds them; on --resume a path given again wins
    PATH_FIELDS = ("dataset", "out", "frame_store_dir", "generalist", "cache", "init_from")

    def with_resolved_paths(self, given: "TrainConfig | None" = None) -> "TrainConfig":
        """This config with every path field absolute; with `given` (this invocation's config on
        --resume), each path field `given` sets replaces the saved one. A shipped policy's name
        (init_from = "tiny-mt50") stays a name."""
        from ..policies.shipped import is_name

        out = copy.copy(self)
        for name in self.PATH_FIELDS:
            if not hasattr(out, name):
                continue
            value = getattr(given, name) if given is not None and getattr(given, name, None) is not None else getattr(out, name)
            if value is not None and not (name in ("generalist", "init_from") and is_name(value)):
                value = str(Path(value).expanduser().resolve())
            setattr(out, name, value)
        return out

    @property
    def augmentation(self) -> dict:
        """The image augmentation a checkpoint records it was trained with."""
        return {"random_shift": self.random_shift, "color_jitter": self.color_jitter}

    @property
    def effective_warmup(self) -> int:
        return min(self.warmup_steps, max(1, self.steps // 10))

    def to_json(self) -> str:
        from ..policies.pretrained import FORMAT_VERSIONS

        return json.dumps({"format_version": FORMAT_VERSIONS["train_config"], **asdict(self)}, indent=2)

    @classmethod
    def load(cls, path: Path) -> "TrainConfig":
        try:
            d = json.loads(Path(path).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"corrupt train config {path}: {e}") from None
        if not isinstance(d, dict):
            raise ValueError(f"corrupt train config {path}: not a JSON object")
        from ..policies.pretrained import migrate

        d = migrate("train_config", d, cls.__name__)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"train config {path}: unknown fields {unknown} for {cls.__name__}")
        return cls(**d)


@dataclass
class SpecialistTrainConfig(TrainConfig):
    """Training the DiT specialist (specialist-only, or conditioned on a generalist).

    Args:
        preset: the specialist's preset: "paper" (Table 5) or "cpu".
        generalist: dual system: the trained generalist (run or policy directory) to condition on.
        cache: the generalist's outputs on the dataset (robodual cache generalist); without it the
            generalist runs on the fly (slow).
        latency_max: latency-aware augmentation, the largest offset tau in ticks (None: k_g; 0: off).
        latency_pairing: "specialist" (default): the specialist's frame s is drawn uniformly and the
            generalist's is s - tau; "generalist": the paper's released code's pairing, the
            generalist's frame t uniform and s = t + tau clipped at the episode's end (skews s
            towards episode ends; an ablation arm).
        generalist_action_noise: dual: std (normalised action units) of Gaussian noise added to
            every training sample's generalist chunk, which is then snapped back to the bin
            centres (0: off, the paper). The cache holds the generalist's outputs on its own
            training frames; where it is more accurate there than on new episodes, the noise
            stands in for that gap.
        text_pooling: specialist-only: the latents made of the frozen text encoder's output,
            "mean" (its sentence embedding, the default: paraphrases of a training instruction
            are followed as well as the instruction itself, docs/experiments.md), "tokens" (its
            token states, the default before) or "tokens+mean" (`common.text.TEXT_POOLINGS`).
            None: "mean"; for a dual specialist, whose latents are the generalist's and not the
            text encoder's, it resolves to "tokens" and may not be set to anything else.
    """

    preset: str = "cpu"
    generalist: str | None = None
    cache: str | None = None
    latency_max: int | None = None
    latency_pairing: str = "specialist"
    generalist_action_noise: float = 0.0
    text_pooling: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        from ..common.text import TEXT_POOLINGS
        from ..policies.conditioning import LATENCY_PAIRINGS

        if self.text_pooling is None:
            self.text_pooling = "tokens" if self.generalist else "mean"
        _check(self.text_pooling in TEXT_POOLINGS, "text_pooling", " or ".join(TEXT_POOLINGS), self.text_pooling)
        _check(self.text_pooling == "tokens" or not self.generalist, "text_pooling",
               "tokens for a dual specialist (its latents are the generalist's, not the text encoder's)",
               self.text_pooling)

        _check(self.preset in ("paper", "cpu"), "preset", "paper or cpu", self.preset)
        _check(self.latency_pairing in LATENCY_PAIRINGS, "latency_pairing", " or ".join(LATENCY_PAIRINGS),
               self.latency_pairing)
        _check(_is_num(self.generalist_action_noise) and self.generalist_action_noise >= 0,
               "generalist_action_noise", "a finite number >= 0",
               self.generalist_action_noise)
        _check(self.generalist_action_noise == 0 or bool(self.generalist), "generalist_action_noise",
               "0 without a generalist (specialist-only training has no generalist actions)",
               self.generalist_action_noise)
        if self.cache and not self.generalist:
            raise ValueError("train config: cache needs generalist (the run that made the cache)")
        _check(self.latency_max is None or (_is_int(self.latency_max) and self.latency_max >= 0), "latency_max",
               "an integer >= 0", self.latency_max)


@dataclass
class GeneralistTrainConfig(TrainConfig):
    """Training the VLA generalist (next-token loss on the action tokens).

    Args:
        backend: tiny (trained from scratch) or hf (a local Hugging Face VLM with LoRA).
        model_path: hf backend: local directory of the base VLM.
        lora_rank: hf backend: LoRA rank (None: the config's, the paper's 32; 0: frozen).
        chunk_size: k_g, actions per generated chunk (None: the config's, 8).
        init_from: a trained generalist (run or policy directory, or a shipped name such as
            "tiny-mt50") the run starts from instead of fresh weights (fine-tuning a broadly
            pretrained generalist on target tasks): its backend config and action statistics are
            kept, so the dataset must have its action dimension and one camera per view slot,
            and backend, model_path, chunk_size and overrides are left unset. The dataset may record other cameras and another image size: its
            cameras are mapped in order onto the generalist's view slots (the mapping is saved
            with the run) and its images are resized to the generalist's input.
        camera_pool: the generalist gets one view slot, named after the first of the run's
            cameras (`cameras`, or all the dataset's), and each sample fills it from a camera
            drawn uniformly from all of them: pretraining on several views, so that no one
            camera is the only one the generalist knows.
        first_step_weight: weight of the chunk's first action step in the next-token loss
            (every other token weighs 1; 1: the plain loss, the paper's). Teacher forcing shows
            each later step the demonstration's previous one, which it can copy; the first step
            has nothing to copy and is what the robot executes first. tiny backend only.
        init_reset: with init_from, parts of the starting generalist given fresh weights before
            fine-tuning, from "vision" (the image encoders and their projection), "text" (the
            instruction projection) and "decoder" (token and position embeddings, the
            transformer, the output head); the rest keeps the pretrained weights (None: none,
            every weight is the checkpoint's). tiny backend only.
    """

    batch_size: int = 32
    ema_decay: float = 0.0
    backend: str = "tiny"
    model_path: str | None = None
    lora_rank: int | None = None
    chunk_size: int | None = None
    init_from: str | None = None
    camera_pool: bool = False
    first_step_weight: float = 1.0
    init_reset: list[str] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.backend in ("tiny", "hf"), "backend", "tiny or hf", self.backend)
        _check(isinstance(self.camera_pool, bool), "camera_pool", "true or false", self.camera_pool)
        _check(_is_num(self.first_step_weight) and 0 < self.first_step_weight <= 100, "first_step_weight",
               "a number in (0, 100]", self.first_step_weight)
        _check(self.first_step_weight == 1 or self.backend == "tiny", "first_step_weight",
               "1 with backend hf (only the tiny backend weights the first step)", self.first_step_weight)
        _check(self.init_from is None or (isinstance(self.init_from, str) and self.init_from.strip() != ""),
               "init_from", "a generalist run or policy directory", self.init_from)
        if self.init_reset is not None:
            groups = tuple(TINY_MODULE_GROUPS)
            _check(isinstance(self.init_reset, list) and bool(self.init_reset)
                   and all(g in groups for g in self.init_reset) and len(set(self.init_reset)) == len(self.init_reset),
                   "init_reset", f"a non-empty list of distinct groups from {list(groups)}", self.init_reset)
            _check(self.init_from is not None, "init_reset", "unset without init_from (a fresh model is all fresh)",
                   self.init_reset)
            _check(self.backend == "tiny", "init_reset", "unset with backend hf (only the tiny backend's parts are "
                   "re-initialised)", self.init_reset)
        if self.init_from is not None:
            for name in ("model_path", "chunk_size", "lora_rank"):
                _check(getattr(self, name) is None, name, "unset with init_from (the checkpoint's config is kept)",
                       getattr(self, name))
            _check(not self.overrides, "overrides", "empty with init_from (the checkpoint's config is kept)",
                   self.overrides)
        _check(self.chunk_size is None or (_is_int(self.chunk_size) and self.chunk_size > 0), "chunk_size",
               "an integer > 0", self.chunk_size)
        _check(self.lora_rank is None or (_is_int(self.lora_rank) and self.lora_rank >= 0), "lora_rank",
               "an integer >= 0", self.lora_rank)
