"""Configuration of the generalist (paper section 3.1, appendix B)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

BACKENDS = ("tiny", "hf")
# The tiny backend's size for CPU training (fields of GeneralistConfig).
TINY_DEFAULTS = {"width": 128, "layers": 4, "heads": 4, "vision_layers": 2, "patch_size": 8, "text_max_tokens": 16}


@dataclass
class GeneralistConfig:
    backend: str = "tiny"
    action_dim: int = 7
    chunk_size: int = 8  # k_g
    n_bins: int = 256
    image_keys: list[str] = field(default_factory=lambda: ["observation.images.rgb"])
    image_size: int = 224
    latent_layer: int = -1  # which hidden layer the task/action latents come from
    # tiny backend (trained from scratch; instruction through the frozen all-MiniLM-L6-v2)
    width: int = 256
    layers: int = 4
    heads: int = 4
    patch_size: int = 8
    vision_layers: int = 2
    mlp_ratio: float = 4.0
    text_model_path: str | None = None  # None: the bundled all-MiniLM-L6-v2
    text_max_tokens: int = 32
    text_dim: int = 384  # hidden size of the frozen text encoder (all-MiniLM-L6-v2: 384)
    # hf backend (any image-text-to-text model from a local directory)
    model_path: str | None = None
    prompt: str = "In: What action should the robot take to {instruction}?\nOut:"
    lora_rank: int = 32  # the paper's LoRA rank
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    lora_target_modules: list[str] | str = "all-linear"
    full_finetune: bool = False
    trust_remote_code: bool = False
    # hf backend: tokens, prompt and loading details (see docs/generalist_hf.md)
    separator_token: str | None = None  # None: the tokenizer's token for " " ("▁" / "Ġ")
    action_vocab_size: int | None = None  # None: tokenizer.vocab_size (base vocabulary, no added tokens)
    action_token_order: str = "ascending"  # "descending": bin 0 -> the last id (OpenVLA's order)
    separator_after_prompt: bool = False  # append the separator to the prompt (OpenVLA's token 29871)
    image_placeholder: str | None = None  # None: the processor's image token (one per camera)
    dtype: str = "auto"  # "auto": bfloat16 on CUDA, float32 on CPU; or bfloat16 / float16 / float32
    attn_implementation: str | None = None  # e.g. "sdpa", "flash_attention_2"; None: the default
    gradient_checkpointing: bool = False
    # optimisation (appendix B: AdamW, constant lr 2e-5, weight decay 0.01)
    lr: float = 2e-5
    weight_decay: float = 0.01
    grad_accum: int = 1

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"generalist config: unknown backend {self.backend!r}; expected one of {BACKENDS}")
        for name in ("action_dim", "chunk_size", "n_bins", "image_size", "width", "layers", "heads", "grad_accum"):
            if getattr(self, name) <= 0:
                raise ValueError(f"generalist config: {name} must be > 0, got {getattr(self, name)}")
        if self.action_token_order not in ("ascending", "descending"):
            raise ValueError(
                f"generalist config: action_token_order must be 'ascending' or 'descending', got {self.action_token_order!r}"
            )
        if self.dtype not in ("auto", "bfloat16", "float16", "float32"):
            raise ValueError(f"generalist config: dtype must be auto/bfloat16/float16/float32, got {self.dtype!r}")
        if self.lora_rank < 0:
            raise ValueError(f"generalist config: lora_rank must be >= 0, got {self.lora_rank}")
        if self.backend == "hf" and not self.model_path:
            raise ValueError("generalist config: backend 'hf' needs model_path (a local model directory)")
        if not self.image_keys:
            raise ValueError("generalist config: image_keys must name at least one camera")
        if self.backend == "tiny":
            if self.image_size % self.patch_size:
                raise ValueError(
                    f"generalist config: image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
                )
            if self.width % self.heads:
                raise ValueError(f"generalist config: width {self.width} must be divisible by heads {self.heads}")
            if not -(self.layers + 1) <= self.latent_layer <= self.layers:
                raise ValueError(
                    f"generalist config: latent_layer {self.latent_layer} is outside [-{self.layers + 1}, {self.layers}]"
                    f" (hidden states 0 = embeddings .. {self.layers} = last layer)"
                )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "GeneralistConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"generalist config: unknown fields {sorted(unknown)}")
        cfg = cls(**d)
        cfg.validate()
        return cfg
