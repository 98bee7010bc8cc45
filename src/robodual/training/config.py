"""Training hyper-parameters (paper appendix B: AdamW lr 1e-4, weight decay 1e-3, cosine with 1000 warm-up steps)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path


@dataclass
class TrainConfig:
    dataset: str
    out: str
    preset: str = "cpu"
    steps: int = 10_000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 1000  # capped at a tenth of the run for short runs
    grad_clip: float = 1.0
    ema_decay: float = 0.999  # not given by the paper; with warm-up as in Diffusion Policy
    ema_power: float = 0.75
    seed: int = 0
    save_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 25
    random_shift: int = 4  # pixels of random-shift augmentation (0 = off); not in the paper
    cameras: list[str] | None = None  # subset of the dataset's image features (default: all)
    image_size: int | None = None  # sensor input size (default: the preset's for paper, the dataset's for cpu)
    logger: str = "tensorboard"  # tensorboard | wandb | none
    device: str = "auto"  # auto | cpu | cuda
    mixed_precision: str = "auto"  # auto (bf16 on CUDA) | bf16 | no
    overrides: dict = field(default_factory=dict)  # SpecialistConfig fields, e.g. {"guidance_scale": 1.0}
    # generalist training (train_generalist); overrides then holds GeneralistConfig fields
    backend: str = "tiny"  # tiny | hf
    model_path: str | None = None  # hf backend: a local model directory
    lora_rank: int | None = None  # hf backend: None = the config's default (the paper's 32)
    chunk_size: int | None = None  # k_g; None = the GeneralistConfig default
    # dual system (train_specialist with a generalist): its run/policy directory, an optional
    # cache of its outputs on this dataset, and the largest latency offset tau (None: k_g; 0: off)
    generalist: str | None = None
    cache: str | None = None
    latency_max: int | None = None

    def validate(self) -> None:
        for name in ("steps", "batch_size", "save_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) <= 0:
                raise ValueError(f"train config: {name} must be > 0, got {getattr(self, name)}")
        if self.logger not in ("tensorboard", "wandb", "none"):
            raise ValueError(f"train config: logger must be tensorboard, wandb or none, got {self.logger!r}")
        if self.mixed_precision not in ("auto", "bf16", "no"):
            raise ValueError(f"train config: mixed_precision must be auto, bf16 or no, got {self.mixed_precision!r}")
        if self.cache and not self.generalist:
            raise ValueError("train config: cache needs generalist (the run that made the cache)")
        if self.latency_max is not None and self.latency_max < 0:
            raise ValueError(f"train config: latency_max must be >= 0, got {self.latency_max}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"train config: device must be auto, cpu or cuda, got {self.device!r}")

    @property
    def effective_warmup(self) -> int:
        return min(self.warmup_steps, max(1, self.steps // 10))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def load(cls, path: Path) -> "TrainConfig":
        d = json.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})
