"""The DiT specialist (paper section 3.2, appendix B), in one file read top to bottom.

1. Transformer layers: RoPE, causal self-attention, cross-attention with reusable keys/values,
   MLP, the diffusion-time embedding.
2. Sensor encoders: a ViT per image-like modality (or a frozen pretrained vision model), each
   followed by a perceiver resampler that distils its patch tokens into a few learned queries.
3. The DiT block (adaLN-Zero) and `SpecialistModel`: action tokens denoised by causal
   self-attention, cross-attention over sensor and generalist tokens, and adaLN on proprio + time.

This is the reference code, used for training and by `diffusion.sample(..., inference="eager")`.
Inference optimisations live in `specialist/inference.py` only; they read these modules'
parameters and compute the same functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..records import SpecialistCondition
from .configuration import SensorConfig, SpecialistConfig

KV = tuple[torch.Tensor, torch.Tensor]


# --- 1. transformer layers ---------------------------------------------------------------------
class RotaryEmbedding(nn.Module):
    """Rotary position embeddings over the action-token axis (rotate-half convention)."""

    def __init__(self, head_dim: int, max_len: int = 512, base: float = 10000.0):
        super().__init__()
        inv_freq = 1.0 / (base ** (torch.arange(0, head_dim, 2).float() / head_dim))
        t = torch.arange(max_len).float()
        freqs = torch.outer(t, inv_freq)
        emb = torch.cat([freqs, freqs], dim=-1)
        self.register_buffer("cos", emb.cos(), persistent=False)
        self.register_buffer("sin", emb.sin(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, heads, T, head_dim)."""
        T = x.shape[-2]
        cos, sin = self.cos[:T].to(x.dtype), self.sin[:T].to(x.dtype)
        x1, x2 = x.chunk(2, dim=-1)
        return x * cos + torch.cat([-x2, x1], dim=-1) * sin


class SelfAttention(nn.Module):
    """Causal multi-head self-attention with RoPE: action token i sees tokens <= i only."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.rope = RotaryEmbedding(width // heads)
        self.dropout = dropout

    def prefix_kv(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of condition tokens placed before the action tokens (in-context
        conditioning); no RoPE: they have no position on the action axis."""
        B, L, W = tokens.shape
        _, k, v = self.qkv(tokens).view(B, L, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, prefix: tuple | None = None, prefix_mask: torch.Tensor | None = None) -> torch.Tensor:
        """prefix: (keys, values) of condition tokens every action token also attends to, with
        `prefix_mask` (B, L) bool, True = attend (in-context conditioning)."""
        B, T, W = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        q, k = self.rope(q), self.rope(k)
        drop = self.dropout if self.training else 0.0
        if prefix is None:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=drop)
        else:
            pk, pv = prefix
            if pk.shape[0] != B:
                pk, pv = pk.expand(B, -1, -1, -1), pv.expand(B, -1, -1, -1)
            causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()
            mask = torch.cat([prefix_mask[:, None, :].expand(B, T, -1), causal.expand(B, T, T)], dim=-1)
            y = F.scaled_dot_product_attention(q, torch.cat([pk, k], 2), torch.cat([pv, v], 2),
                                               attn_mask=mask[:, None], dropout_p=drop)
        return self.proj(y.transpose(1, 2).reshape(B, T, W))


class CrossAttention(nn.Module):
    """Attention from action tokens to condition tokens with a key-padding mask.

    The keys and values depend only on the condition, so `context_kv` is computed once per
    control step and reused by every denoising step.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, L, W = context.shape
        k, v = self.kv(context).view(B, L, 2, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(
        self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], key_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """key_mask: (B, L) bool, True = attend. Must keep at least one key per row."""
        B, T, W = x.shape
        q = self.q(x).view(B, T, self.heads, W // self.heads).transpose(1, 2)
        k, v = kv
        if k.shape[0] != B:  # condition shared across a batch of noisy samples
            k, v = k.expand(B, -1, -1, -1), v.expand(B, -1, -1, -1)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        if mask is not None and mask.shape[0] != B:
            mask = mask.expand(B, -1, -1, -1)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(y.transpose(1, 2).reshape(B, T, W))


class MLP(nn.Sequential):
    """Linear, tanh-GELU, dropout, linear."""

    def __init__(self, width: int, ratio: float, out: int | None = None, dropout: float = 0.0):
        hidden = int(width * ratio)
        super().__init__(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(hidden, out or width)
        )


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of (possibly fractional) diffusion time steps, shape (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


# --- 2. sensor encoders -----------------------------------------------------------------------
# ImageNet statistics; a pretrained model brings its own through its image processor config.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class ViTEncoder(nn.Module):
    """Plain pre-norm ViT. The patchify layer takes any channel count (RGB, depth, tactile maps)."""

    def __init__(self, cfg: SensorConfig):
        super().__init__()
        self.patch = nn.Conv2d(cfg.channels, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        n = (cfg.image_size // cfg.patch_size) ** 2
        self.pos = nn.Parameter(torch.randn(1, n, cfg.width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            cfg.width, cfg.heads, int(cfg.width * cfg.mlp_ratio), dropout=0.0,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        c = cfg.channels
        mean = torch.tensor(_MEAN if c == 3 else (0.5,) * c).view(1, c, 1, 1)
        std = torch.tensor(_STD if c == 3 else (0.5,) * c).view(1, c, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.out_dim = cfg.width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, C, H, W) in [0, 1] -> tokens (B, N, width)."""
        images = images.to(self.patch.weight.dtype)  # e.g. float images into a bf16 encoder
        x = (images - self.mean) / self.std
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.blocks(x))


class PretrainedEncoder(nn.Module):
    """A frozen Hugging Face vision model (e.g. DINO / DINOv2 ViT) loaded from a local directory."""

    def __init__(self, cfg: SensorConfig):
        super().__init__()
        from transformers import AutoConfig, AutoModel

        path = Path(cfg.pretrained_path or "")
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"sensor {cfg.name!r}: pretrained_path {str(path)!r} has no config.json")
        hf_cfg = AutoConfig.from_pretrained(path)
        self.model = AutoModel.from_pretrained(path)
        self.model.requires_grad_(False).eval()
        hidden = getattr(hf_cfg, "hidden_size", None)
        if hidden is None:
            raise ValueError(f"sensor {cfg.name!r}: model at {path} has no hidden_size")
        size = getattr(hf_cfg, "image_size", cfg.image_size)
        self.image_size = size if isinstance(size, int) else size[0]
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        self.out_dim = hidden

    def train(self, mode: bool = True) -> "PretrainedEncoder":
        super().train(mode)
        self.model.eval()  # frozen: no dropout, no running-stat updates
        return self

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-1] != self.image_size:
            images = F.interpolate(images, size=(self.image_size,) * 2, mode="bilinear", antialias=True)
        return self.model(pixel_values=(images - self.mean) / self.std).last_hidden_state


class PerceiverResampler(nn.Module):
    """Learned queries attend to the encoder tokens (attention pooling) followed by an MLP."""

    def __init__(self, in_dim: int, width: int, num_tokens: int, layers: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.inp = nn.Linear(in_dim, width) if in_dim != width else nn.Identity()
        self.queries = nn.Parameter(torch.randn(1, num_tokens, width) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleDict(
                dict(
                    norm_q=nn.LayerNorm(width), norm_kv=nn.LayerNorm(width),
                    attn=nn.MultiheadAttention(width, heads, batch_first=True),
                    norm_mlp=nn.LayerNorm(width), mlp=MLP(width, mlp_ratio),
                )
            )
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(width)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        kv = self.inp(tokens)
        q = self.queries.expand(tokens.shape[0], -1, -1)
        for layer in self.layers:
            kvn = layer["norm_kv"](kv)
            q = q + layer["attn"](layer["norm_q"](q), kvn, kvn, need_weights=False)[0]
            q = q + layer["mlp"](layer["norm_mlp"](q))
        return self.norm(q)


class SensorEncoder(nn.Module):
    """Encoder + resampler for one sensor: (B, C, H, W) -> (B, resampler_tokens, out_width)."""

    def __init__(self, cfg: SensorConfig, out_width: int):
        super().__init__()
        self.cfg = cfg
        self.encoder = ViTEncoder(cfg) if cfg.encoder == "vit" else PretrainedEncoder(cfg)
        self.resampler = PerceiverResampler(
            self.encoder.out_dim, out_width, cfg.resampler_tokens, cfg.resampler_layers,
            cfg.heads if out_width % cfg.heads == 0 else 1, cfg.resampler_mlp_ratio,
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[1] != self.cfg.channels:
            raise ValueError(
                f"sensor {self.cfg.name!r}: expected {self.cfg.channels} channels, got shape {tuple(images.shape)}"
            )
        return self.resampler(self.encoder(images))


# --- 3. the diffusion transformer ---------------------------------------------------------------
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each adaLN-modulated with a zero-initialised gate."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attn = SelfAttention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attn = CrossAttention(width, heads, dropout)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(width, mlp_ratio, dropout=dropout)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor, kv: KV, key_mask: torch.Tensor,
                prefix: KV | None = None, prefix_mask: torch.Tensor | None = None) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = self.ada(c).chunk(9, dim=-1)
        x = x + g1[:, None] * self.self_attn(modulate(self.norm1(x), s1, b1), prefix, prefix_mask)
        x = x + g2[:, None] * self.cross_attn(modulate(self.norm2(x), s2, b2), kv, key_mask)
        x = x + g3[:, None] * self.mlp(modulate(self.norm3(x), s3, b3))
        return x


@dataclass
class EncodedCondition:
    """A condition turned into what the denoiser consumes; reused across all denoising steps."""

    cond_vec: torch.Tensor  # (B, W) proprio embedding (or the learned null), added to the time embedding
    context_mask: torch.Tensor  # (B, L) bool, True = attend
    context_kv: list[KV]  # per block, keys/values of the context tokens
    gen_actions: torch.Tensor | None  # (B, k_s, A)
    gen_mask: torch.Tensor | None  # (B, k_s) bool
    prefix_kv: list[KV] | None = None  # in-context latents: per block, self-attention keys/values
    prefix_mask: torch.Tensor | None = None  # (B, L) bool

    def head(self, n: int) -> "EncodedCondition":
        """The first n rows: with both guidance branches stacked, n = B gives the conditional one."""
        cut = lambda a: None if a is None else a[:n]  # noqa: E731
        return EncodedCondition(cond_vec=self.cond_vec[:n], context_mask=self.context_mask[:n],
                                context_kv=[(k[:n], v[:n]) for k, v in self.context_kv],
                                gen_actions=cut(self.gen_actions), gen_mask=cut(self.gen_mask),
                                prefix_kv=None if self.prefix_kv is None else [(k[:n], v[:n]) for k, v in self.prefix_kv],
                                prefix_mask=cut(self.prefix_mask))

    def repeat_for_guidance(self, uncond: "EncodedCondition") -> "EncodedCondition":
        """Stack the conditional and unconditional branches along the batch."""
        cat = lambda a, b: None if a is None else torch.cat([a, b])  # noqa: E731
        pairs = lambda a, b: [(torch.cat([k, k2]), torch.cat([v, v2])) for (k, v), (k2, v2) in zip(a, b)]  # noqa: E731
        return EncodedCondition(
            cond_vec=torch.cat([self.cond_vec, uncond.cond_vec]),
            context_mask=torch.cat([self.context_mask, uncond.context_mask]),
            context_kv=pairs(self.context_kv, uncond.context_kv),
            gen_actions=cat(self.gen_actions, uncond.gen_actions),
            gen_mask=cat(self.gen_mask, uncond.gen_mask),
            prefix_kv=None if self.prefix_kv is None else pairs(self.prefix_kv, uncond.prefix_kv),
            prefix_mask=cat(self.prefix_mask, uncond.prefix_mask),
        )


def sensor_key(name: str) -> str:
    """The key of a sensor in `SpecialistModel.sensors` (ModuleDict keys may not contain dots)."""
    return name.replace(".", "__")


class SpecialistModel(nn.Module):
    """Denoises an action chunk: from a noisy chunk, a diffusion time and a condition it predicts
    the clean chunk (or the noise / velocity, as `cfg.prediction_type` says)."""

    def __init__(self, cfg: SpecialistConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        W, A = cfg.width, cfg.action_dim
        in_dim = A + (A + 1 if cfg.use_generalist_actions else 0)  # + generalist action + presence flag
        self.action_in = nn.Linear(in_dim, W)
        self.time_mlp = nn.Sequential(nn.Linear(W, W), nn.SiLU(), nn.Linear(W, W))
        if cfg.use_proprio:
            self.proprio_mlp = nn.Sequential(nn.Linear(cfg.proprio_dim, W), nn.SiLU(), nn.Linear(W, W))
            self.null_proprio = nn.Parameter(torch.zeros(W))
        self.sensors = nn.ModuleDict()
        if cfg.use_sensors:
            for s in cfg.sensors:
                self.sensors[sensor_key(s.name)] = SensorEncoder(s, W)
        if cfg.use_latents:
            self.latent_proj = nn.Linear(cfg.latent_dim, W)
            if cfg.latent_conditioning == "film":  # pooled latents -> the adaLN condition vector
                self.latent_film = nn.Sequential(nn.SiLU(), nn.Linear(W, W))
                self.null_latent = nn.Parameter(torch.zeros(W))
        # An always-visible register token keeps cross-attention defined when every other key is masked.
        self.register = nn.Parameter(torch.randn(1, 1, W) * 0.02)
        self.blocks = nn.ModuleList(DiTBlock(W, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.layers))
        self.final_norm = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(W, 2 * W))
        self.action_out = nn.Linear(W, A)
        self._init_weights()

    def _init_weights(self) -> None:
        for name, m in self.named_modules():
            # The sensor encoders keep their own initialisation (or pretrained weights).
            if isinstance(m, nn.Linear) and ".encoder." not in f".{name}.":
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for block in self.blocks:  # adaLN-Zero: every residual branch starts closed
            nn.init.zeros_(block.ada[-1].weight)
            nn.init.zeros_(block.ada[-1].bias)
        for m in (self.final_ada[-1], self.action_out):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    # --- condition ---------------------------------------------------------------------------
    def encode_sensors(self, images: dict[str, torch.Tensor]) -> torch.Tensor | None:
        tokens = []
        for s in self.cfg.sensors if self.cfg.use_sensors else []:
            if s.name not in images:
                raise KeyError(f"condition is missing sensor {s.name!r}; it has {sorted(images)}")
            tokens.append(self.sensors[sensor_key(s.name)](images[s.name]))
        return torch.cat(tokens, dim=1) if tokens else None

    def encode_condition(
        self,
        cond: SpecialistCondition,
        drop: dict[str, torch.Tensor] | None = None,
        sensor_tokens: torch.Tensor | None = None,
    ) -> EncodedCondition:
        """drop: condition name -> (B,) bool, True replaces that condition by its null (guidance)."""
        B, W = cond.batch_size, self.cfg.width
        device = cond.proprio.device
        drop = drop or {}
        no = torch.zeros(B, dtype=torch.bool, device=device)
        prefix = None  # in-context latents (tokens, mask)

        if self.cfg.use_proprio:
            p = self.proprio_mlp(cond.proprio)
            cond_vec = torch.where(drop.get("proprio", no)[:, None], self.null_proprio.to(p.dtype), p)
        else:
            cond_vec = torch.zeros(B, W, device=device, dtype=self.register.dtype)

        parts = [self.register.expand(B, -1, -1).to(cond_vec.dtype)]
        masks = [torch.ones(B, 1, dtype=torch.bool, device=device)]
        if sensor_tokens is None:
            sensor_tokens = self.encode_sensors(cond.images)
        if sensor_tokens is not None:
            parts.append(sensor_tokens)
            masks.append(torch.ones(B, sensor_tokens.shape[1], dtype=torch.bool, device=device))
        if self.cfg.use_latents and cond.latents is not None:
            if cond.latents.shape[-1] != self.cfg.latent_dim:
                raise ValueError(
                    f"condition latents have width {cond.latents.shape[-1]}, the model expects latent_dim={self.cfg.latent_dim}"
                )
            lat_mask = cond.latents_mask if cond.latents_mask is not None else torch.ones(
                cond.latents.shape[:2], dtype=torch.bool, device=device)
            lat_mask = lat_mask & ~drop.get("latents", no)[:, None]
            lat = self.latent_proj(cond.latents)
            how = self.cfg.latent_conditioning
            if how == "cross_attention":
                parts.append(lat)
                masks.append(lat_mask)
            elif how == "film":  # masked mean; a row without latents (dropped) takes the learned null
                m = lat_mask[..., None].to(lat.dtype)
                n = m.sum(1)
                pooled = torch.where(n > 0, (lat * m).sum(1) / n.clamp(min=1), self.null_latent.to(lat.dtype))
                cond_vec = cond_vec + self.latent_film(pooled)
            else:  # in_context: keys/values of every block's self-attention
                prefix = (lat, lat_mask)
        context = torch.cat(parts, dim=1)
        context_mask = torch.cat(masks, dim=1)

        gen_actions = gen_mask = None
        if self.cfg.use_generalist_actions:
            k, A = self.cfg.chunk_size, self.cfg.action_dim
            if cond.generalist_actions is None:
                gen_actions = torch.zeros(B, k, A, device=device, dtype=cond_vec.dtype)
                gen_mask = torch.zeros(B, k, dtype=torch.bool, device=device)
            else:
                if cond.generalist_actions.shape[1:] != (k, A):
                    raise ValueError(
                        f"generalist_actions must be (B, {k}, {A}), got {tuple(cond.generalist_actions.shape)}"
                    )
                gen_mask = cond.generalist_actions_mask
                if gen_mask is None:
                    gen_mask = torch.ones(B, k, dtype=torch.bool, device=device)
                gen_mask = gen_mask & ~drop.get("generalist_actions", no)[:, None]
                gen_actions = cond.generalist_actions * gen_mask[..., None]
        if self.cfg.use_latents and self.cfg.latent_conditioning == "in_context" and prefix is None:
            # no latents given: one always-masked token keeps the prefix's shape defined
            prefix = (torch.zeros(B, 1, W, device=device, dtype=cond_vec.dtype),
                      torch.zeros(B, 1, dtype=torch.bool, device=device))
        return EncodedCondition(
            cond_vec=cond_vec,
            context_mask=context_mask,
            context_kv=[b.cross_attn.context_kv(context) for b in self.blocks],
            gen_actions=gen_actions,
            gen_mask=gen_mask,
            prefix_kv=None if prefix is None else [b.self_attn.prefix_kv(prefix[0]) for b in self.blocks],
            prefix_mask=None if prefix is None else prefix[1],
        )

    # --- denoiser ----------------------------------------------------------------------------
    def denoise(self, noisy: torch.Tensor, timesteps: torch.Tensor, enc: EncodedCondition) -> torch.Tensor:
        """noisy: (B, k_s, A); timesteps: (B,) -> model output (B, k_s, A)."""
        x = noisy
        if self.cfg.use_generalist_actions:
            x = torch.cat([x, enc.gen_actions.to(x.dtype), enc.gen_mask[..., None].to(x.dtype)], dim=-1)
        x = self.action_in(x)
        c = self.time_mlp(timestep_embedding(timesteps, self.cfg.width).to(x.dtype)) + enc.cond_vec
        prefixes = enc.prefix_kv or [None] * len(self.blocks)
        for block, kv, prefix in zip(self.blocks, enc.context_kv, prefixes):
            x = block(x, c, kv, enc.context_mask, prefix, enc.prefix_mask)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        return self.action_out(modulate(self.final_norm(x), shift, scale))

    def forward(
        self, noisy: torch.Tensor, timesteps: torch.Tensor, cond: SpecialistCondition,
        drop: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        return self.denoise(noisy, timesteps, self.encode_condition(cond, drop))

    def parameter_breakdown(self) -> dict[str, int]:
        """Parameter counts by part, for reports (the paper states 16.2M for DiT + 1 ViT + 1 resampler)."""
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        out: dict[str, int] = {}
        for s in self.cfg.sensors if self.cfg.use_sensors else []:
            enc = self.sensors[sensor_key(s.name)]
            out[f"encoder[{s.name}]"] = count(enc.encoder)
            out[f"resampler[{s.name}]"] = count(enc.resampler)
        out["dit"] = count(self) - sum(out.values())
        out["total"] = count(self)
        out["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return out
