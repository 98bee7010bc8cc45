"""Configuration of the generalist (paper section 3.1, appendix B): the fields every backend
shares, and one config per backend (`TinyGeneralistConfig`, `HFGeneralistConfig`).

`GeneralistConfig.from_dict` picks the backend's class from the dict's `backend`; a new backend
is one new config class here (registered in `CONFIG_CLASSES`) and one model file.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar


def _positive(cfg, *names: str) -> None:
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or (isinstance(v, float) and not math.isfinite(v)):
            raise ValueError(f"generalist config: {name} must be a finite number > 0, got {v!r}")


@dataclass
class GeneralistConfig:
    """Fields every generalist backend shares.

    Args:
        backend: which model file implements it: "tiny" (trained from scratch) or "hf" (a local
            Hugging Face VLM, LoRA-tuned).
        action_dim: dimensions of one action.
        chunk_size: k_g, actions per generated chunk (paper: 8 on CALVIN).
        n_bins: action bins per dimension; the actions are tokens on the last `n_bins` vocabulary
            ids (paper: 256, as OpenVLA).
        image_keys: dataset feature keys of the cameras the generalist sees.
        image_size: side of the square image the model takes.
        latent_layer: which hidden layer the task/action latents come from (-1: the last).
        lr: AdamW learning rate (paper, appendix B: 2e-5 for the LoRA-tuned VLA).
        weight_decay: AdamW weight decay (paper: 0.01).
        betas: AdamW betas.
        grad_accum: micro-batches accumulated per optimiser step.
    """

    backend: ClassVar[str] = ""
    action_dim: int = 7
    chunk_size: int = 8
    n_bins: int = 256
    image_keys: list[str] = field(default_factory=lambda: ["observation.images.rgb"])
    image_size: int = 224
    latent_layer: int = -1
    lr: float = 2e-5
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    grad_accum: int = 1

    def __post_init__(self) -> None:
        self.image_keys = list(self.image_keys)
        self.betas = tuple(self.betas)
        self.validate()

    def validate(self) -> None:
        _positive(self, "action_dim", "chunk_size", "n_bins", "image_size", "grad_accum", "lr")
        if not isinstance(self.weight_decay, (int, float)) or not 0 <= self.weight_decay < math.inf:
            raise ValueError(f"generalist config: weight_decay must be >= 0, got {self.weight_decay!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"generalist config: betas must be two numbers in [0, 1), got {self.betas!r}")
        if not self.image_keys:
            raise ValueError("generalist config: image_keys must name at least one camera")

    def to_dict(self) -> dict[str, Any]:
        return {"backend": self.backend, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "GeneralistConfig":
        """The backend's config from a dict (a saved `config.json`'s "generalist" entry, brought to
        the current format by `policies.pretrained.migrate`). An unknown field is an error."""
        d = dict(d)
        backend = d.pop("backend", cls.backend or "tiny")
        if backend not in CONFIG_CLASSES:
            raise ValueError(f"generalist config: unknown backend {backend!r}; expected one of {sorted(CONFIG_CLASSES)}")
        target = CONFIG_CLASSES[backend]
        if cls is not GeneralistConfig and cls is not target:
            raise ValueError(f"generalist config: {cls.__name__} cannot load backend {backend!r}")
        known = {f.name for f in fields(target)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"generalist config: unknown fields {unknown} for backend {backend!r}")
        return target(**d)


#: The parts of a tiny generalist that fine-tuning can start from fresh weights
#: (`GeneralistTrainConfig.init_reset`, `TinyGeneralist.reinitialize`): name -> module prefixes.
TINY_MODULE_GROUPS = {"vision": ("vision", "vision_proj"), "text": ("text_proj",),
                      "decoder": ("embed", "pos", "blocks", "norm", "head")}


@dataclass
class TinyGeneralistConfig(GeneralistConfig):
    """The `tiny` backend: a small VLA trained from scratch (a CPU trains it in minutes). Its
    defaults are its CPU size.

    Args:
        width: decoder (and per-camera ViT) width.
        layers: decoder layers.
        heads: attention heads.
        patch_size: ViT patch side in pixels (image_size must be a multiple of it).
        vision_layers: layers of each camera's ViT.
        mlp_ratio: MLP hidden width / width.
        text_model_path: frozen sentence encoder for the instruction (None: the bundled
            all-MiniLM-L6-v2).
        text_max_tokens: instruction tokens kept (padded / truncated).
        text_dim: hidden size of that encoder (all-MiniLM-L6-v2: 384).
        lr: AdamW learning rate for training from scratch.
        aux_state_dim: dimensions of the robot's own state (proprio) that an auxiliary head
            regresses, in training only, from the prompt's last (BOS) hidden state; 0: no head.
            Not in the paper, whose generalist starts from a vision encoder pretrained on web
            images. Ours starts from random weights, and on many tasks it learns to act from the
            instruction alone and never reads its images (docs/experiments.md, "Does the
            generalist read its images?"). The state is not among its inputs: only the image
            shows where the arm is, so the head makes the decoder take it from there.
        aux_state_weight: weight of that head's mean squared error (on the state normalised to
            [-1, 1]) beside the token loss.
    """

    backend: ClassVar[str] = "tiny"
    width: int = 128
    layers: int = 4
    heads: int = 4
    patch_size: int = 8
    vision_layers: int = 2
    mlp_ratio: float = 4.0
    text_model_path: str | None = None
    text_max_tokens: int = 16
    text_dim: int = 384
    lr: float = 1e-3
    aux_state_dim: int = 0
    aux_state_weight: float = 1.0

    def validate(self) -> None:
        super().validate()
        _positive(self, "width", "layers", "heads", "patch_size", "vision_layers", "mlp_ratio", "text_max_tokens",
                  "text_dim")
        if isinstance(self.aux_state_dim, bool) or not isinstance(self.aux_state_dim, int) or self.aux_state_dim < 0:
            raise ValueError(f"generalist config: aux_state_dim must be an integer >= 0 (0: no auxiliary state head), "
                             f"got {self.aux_state_dim!r}")
        w = self.aux_state_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < math.inf:
            raise ValueError(f"generalist config: aux_state_weight must be a finite number >= 0, got {w!r}")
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


@dataclass
class HFGeneralistConfig(GeneralistConfig):
    """The `hf` backend: any image-text-to-text model from a local directory (see
    docs/generalist_hf.md).

    Args:
        model_path: local directory of the base model with its processor (required).
        prompt: the prompt; `{instruction}` is replaced (OpenVLA's by default).
        lora_rank: LoRA rank (paper: 32); 0 trains nothing but keeps the model frozen.
        lora_alpha: LoRA alpha.
        lora_dropout: LoRA dropout.
        lora_target_modules: peft's target modules ("all-linear" or a list of names).
        full_finetune: train every weight instead of LoRA adapters.
        trust_remote_code: allow the checkpoint's own model code (OpenVLA/Prismatic).
        separator_token: token between action steps (None: the tokenizer's token for " ").
        action_vocab_size: vocabulary whose last n_bins ids are the actions (None: the tokenizer's
            base vocabulary, without added tokens).
        action_token_order: "ascending" (bin 0 -> the first action id) or "descending" (bin 0 ->
            the last id: OpenVLA's order). None (default): read from the checkpoint: descending
            for an OpenVLA checkpoint (model_type "openvla", or a config carrying OpenVLA's
            norm_stats), ascending otherwise; saved resolved.
        separator_after_prompt: append the separator to the prompt (OpenVLA's token 29871).
        image_placeholder: image token per camera in the prompt (None: the processor's).
        dtype: "auto" (bfloat16 on CUDA, float32 on CPU), "bfloat16", "float16" or "float32".
        attn_implementation: e.g. "sdpa", "flash_attention_2" (None: the model's default).
        gradient_checkpointing: trade compute for memory in training.
    """

    backend: ClassVar[str] = "hf"
    model_path: str | None = None
    prompt: str = "In: What action should the robot take to {instruction}?\nOut:"
    lora_rank: int = 32
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    lora_target_modules: list[str] | str = "all-linear"
    full_finetune: bool = False
    trust_remote_code: bool = False
    separator_token: str | None = None
    action_vocab_size: int | None = None
    action_token_order: str | None = None
    separator_after_prompt: bool = False
    image_placeholder: str | None = None
    dtype: str = "auto"
    attn_implementation: str | None = None
    gradient_checkpointing: bool = False

    def validate(self) -> None:
        super().validate()
        if not self.model_path:
            raise ValueError("generalist config: backend 'hf' needs model_path (a local model directory)")
        if self.action_token_order not in (None, "ascending", "descending"):
            raise ValueError(
                f"generalist config: action_token_order must be 'ascending' or 'descending', got {self.action_token_order!r}"
            )
        if self.dtype not in ("auto", "bfloat16", "float16", "float32"):
            raise ValueError(f"generalist config: dtype must be auto/bfloat16/float16/float32, got {self.dtype!r}")
        if not isinstance(self.lora_rank, int) or self.lora_rank < 0:
            raise ValueError(f"generalist config: lora_rank must be an int >= 0, got {self.lora_rank!r}")


CONFIG_CLASSES: dict[str, type[GeneralistConfig]] = {"tiny": TinyGeneralistConfig, "hf": HFGeneralistConfig}
BACKENDS = tuple(CONFIG_CLASSES)
