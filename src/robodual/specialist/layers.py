"""Transformer building blocks of the specialist: RoPE, attention with reusable keys/values, MLP."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

# Inference fast paths: `specialist.fast.FastDenoiser` in the sampling loop and the inference
# forwards of the ViT encoder and perceiver resampler (used when autograd is off). They compute
# the same functions as the module code with the same parameters. Switch them off with
# ROBODUAL_FAST_INFERENCE=0, by setting this to False, or inside `reference_inference()`.
FAST_INFERENCE = os.environ.get("ROBODUAL_FAST_INFERENCE", "1").strip().lower() not in ("0", "false", "no", "off")


@contextlib.contextmanager
def reference_inference() -> Iterator[None]:
    """Run the plain module code (no inference fast paths) inside this block, e.g. for baselines."""
    global FAST_INFERENCE
    old, FAST_INFERENCE = FAST_INFERENCE, False
    try:
        yield
    finally:
        FAST_INFERENCE = old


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, W = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        q, k = self.rope(q), self.rope(k)
        y = F.scaled_dot_product_attention(
            q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0
        )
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
