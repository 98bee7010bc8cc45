"""The DiT specialist (paper section 3.2): action tokens denoised by causal self-attention with
RoPE, cross-attention over sensor and generalist tokens, and adaLN-Zero on proprio + time."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..records import SpecialistCondition
from .configuration import SpecialistConfig
from .encoders import SensorEncoder
from .layers import MLP, CrossAttention, SelfAttention, timestep_embedding

KV = tuple[torch.Tensor, torch.Tensor]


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

    def forward(self, x: torch.Tensor, c: torch.Tensor, kv: KV, key_mask: torch.Tensor) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = self.ada(c).chunk(9, dim=-1)
        x = x + g1[:, None] * self.self_attn(modulate(self.norm1(x), s1, b1))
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

    def repeat_for_guidance(self, uncond: "EncodedCondition") -> "EncodedCondition":
        """Stack the conditional and unconditional branches along the batch."""
        cat = lambda a, b: None if a is None else torch.cat([a, b])  # noqa: E731
        return EncodedCondition(
            cond_vec=torch.cat([self.cond_vec, uncond.cond_vec]),
            context_mask=torch.cat([self.context_mask, uncond.context_mask]),
            context_kv=[(torch.cat([k, k2]), torch.cat([v, v2])) for (k, v), (k2, v2) in zip(self.context_kv, uncond.context_kv)],
            gen_actions=cat(self.gen_actions, uncond.gen_actions),
            gen_mask=cat(self.gen_mask, uncond.gen_mask),
        )


class SpecialistModel(nn.Module):
    """Predicts the clean action chunk from a noisy one, a diffusion time and a condition."""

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
                self.sensors[_key(s.name)] = SensorEncoder(s, W)
        if cfg.use_latents:
            self.latent_proj = nn.Linear(cfg.latent_dim, W)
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
            tokens.append(self.sensors[_key(s.name)](images[s.name]))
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
            parts.append(self.latent_proj(cond.latents))
            masks.append(lat_mask & ~drop.get("latents", no)[:, None])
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
        return EncodedCondition(
            cond_vec=cond_vec,
            context_mask=context_mask,
            context_kv=[b.cross_attn.context_kv(context) for b in self.blocks],
            gen_actions=gen_actions,
            gen_mask=gen_mask,
        )

    # --- denoiser ----------------------------------------------------------------------------
    def denoise(self, noisy: torch.Tensor, timesteps: torch.Tensor, enc: EncodedCondition) -> torch.Tensor:
        """noisy: (B, k_s, A); timesteps: (B,) -> model output (B, k_s, A)."""
        x = noisy
        if self.cfg.use_generalist_actions:
            x = torch.cat([x, enc.gen_actions.to(x.dtype), enc.gen_mask[..., None].to(x.dtype)], dim=-1)
        x = self.action_in(x)
        c = self.time_mlp(timestep_embedding(timesteps, self.cfg.width).to(x.dtype)) + enc.cond_vec
        for block, kv in zip(self.blocks, enc.context_kv):
            x = block(x, c, kv, enc.context_mask)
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
            enc = self.sensors[_key(s.name)]
            out[f"encoder[{s.name}]"] = count(enc.encoder)
            out[f"resampler[{s.name}]"] = count(enc.resampler)
        out["dit"] = count(self) - sum(out.values())
        out["total"] = count(self)
        out["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return out


def _key(name: str) -> str:
    """ModuleDict keys may not contain dots."""
    return name.replace(".", "__")
