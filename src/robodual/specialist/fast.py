"""Inference fast path of the specialist's denoising loop.

`SpecialistModel.denoise` is written for training: every call recomputes the time embedding, the
adaLN modulation of every block (a 256 x 2304 matmul per block) and the generalist part of the
action embedding, and a sampling loop calls it once per DDIM step. At batch 1 the loop is
dominated by those small matmuls and by per-op overhead. `FastDenoiser` computes exactly the same
function, with the same parameters (no copies, so it never goes stale), but

* evaluates the time MLP, the adaLN modulations of all blocks and the final adaLN for *all*
  inference time steps at once, when the control step starts (they depend only on the time step
  and on the condition vector);
* computes the generalist-action part of `action_in` once (it does not change across steps) and
  the noisy-action part once for both guidance branches (they share the noisy sample);
* applies RoPE to queries and keys in one go and uses fused multiply-adds for modulation and the
  gated residuals;
* turns the key-padding mask into an additive mask once.

Results equal `model.denoise` up to float rounding (~1e-6); `tests/test_bench.py` checks it on
random weights. `supports(model)` says whether a model has the structure this mirrors; otherwise
callers use `model.denoise`. `layers.FAST_INFERENCE = False`, the environment variable
`ROBODUAL_FAST_INFERENCE=0` or a `layers.reference_inference()` block switch it off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import layers as _layers
from .layers import MLP, CrossAttention, SelfAttention, reference_inference, timestep_embedding
from .modeling import DiTBlock, EncodedCondition, SpecialistModel

__all__ = ["FastDenoiser", "reference_inference", "supports"]


def _has_hooks(m: nn.Module) -> bool:
    return bool(m._forward_hooks or m._forward_pre_hooks)


def supports(model: nn.Module) -> bool:
    """True if `model` is a plain SpecialistModel whose denoiser this module mirrors exactly."""
    if not _layers.FAST_INFERENCE or type(model) is not SpecialistModel:
        return False
    if model.training and model.cfg.dropout > 0:
        return False
    if nn.modules.module._global_forward_hooks or nn.modules.module._global_forward_pre_hooks:
        return False
    parts = [model, model.action_in, model.time_mlp, model.final_ada, model.final_norm, model.action_out]
    for b in model.blocks:
        if type(b) is not DiTBlock or type(b.self_attn) is not SelfAttention or type(b.cross_attn) is not CrossAttention:
            return False
        if type(b.mlp) is not MLP or len(b.mlp) != 4 or type(b.mlp[1]) is not nn.GELU:
            return False
        if not (type(b.ada) is nn.Sequential and len(b.ada) == 2 and type(b.ada[0]) is nn.SiLU):
            return False
        parts += [b, b.self_attn, b.cross_attn, b.mlp, b.ada, b.self_attn.qkv, b.cross_attn.q, b.mlp[0], b.mlp[3]]
    if not (len(model.final_ada) == 2 and type(model.final_ada[0]) is nn.SiLU):
        return False
    return not any(_has_hooks(m) for m in parts)


def _ln(x: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def _lin(x: torch.Tensor, m: nn.Linear) -> torch.Tensor:
    return F.linear(x, m.weight, m.bias)


class FastDenoiser:
    """`model.denoise` for a fixed condition and a fixed list of time steps.

    enc holds `repeats * B` rows (repeats = 2 with guidance: conditional rows first, then the
    unconditional ones, as `EncodedCondition.repeat_for_guidance` stacks them); every call takes
    the shared noisy sample (B, k_s, A) and returns the model output (repeats * B, k_s, A) that
    `model.denoise(torch.cat([x] * repeats), t, enc)` would, for t = timesteps[i].
    """

    def __init__(self, model: SpecialistModel, enc: EncodedCondition, timesteps: torch.Tensor, repeats: int = 1):
        cfg = model.cfg
        self.model, self.repeats = model, repeats
        N, W = enc.cond_vec.shape
        if N % repeats:
            raise ValueError(f"condition batch {N} is not a multiple of repeats={repeats}")
        self.N, self.B, self.W, self.H = N, N // repeats, W, cfg.heads
        self.T, self.A = cfg.chunk_size, cfg.action_dim
        dtype = enc.cond_vec.dtype
        self.dtype = dtype
        S = len(timesteps)

        # time embedding + condition for every step: (S, N, W), then every adaLN at once.
        temb = timestep_embedding(timesteps.reshape(-1), W).to(device=enc.cond_vec.device, dtype=dtype)
        c = (model.time_mlp(temb)[:, None] + enc.cond_vec[None]).reshape(S * N, W)
        sc = F.silu(c)
        self.mods = []  # [block] -> 9 lists over steps of (N, 1, W): shift, 1 + scale, gate (x3)
        for b in model.blocks:
            a = _lin(sc, b.ada[1]).view(S, N, 9, 1, W)
            per = []
            for k in range(3):
                per.append(a[:, :, 3 * k].unbind(0))
                per.append((a[:, :, 3 * k + 1] + 1).unbind(0))
                per.append(a[:, :, 3 * k + 2].unbind(0))
            self.mods.append(per)
        f = _lin(sc, model.final_ada[1]).view(S, N, 2, 1, W)
        self.final_shift, self.final_scale1p = f[:, :, 0].unbind(0), (f[:, :, 1] + 1).unbind(0)

        # action_in: the generalist columns are constant across steps.
        w, bias = model.action_in.weight, model.action_in.bias
        if cfg.use_generalist_actions:
            extra = torch.cat([enc.gen_actions.to(dtype), enc.gen_mask[..., None].to(dtype)], dim=-1)
            self.in_const = F.linear(extra, w[:, self.A:], bias).view(repeats, self.B, self.T, W)
            self.in_w, self.in_b = w[:, : self.A], None
        else:
            self.in_const, self.in_w, self.in_b = None, w, bias

        # RoPE tables, per block (they are buffers of each block's own rotary module).
        self.rope = []
        for b in model.blocks:
            r = b.self_attn.rope
            cos, sin = r.cos[: self.T].to(dtype), r.sin[: self.T].to(dtype)
            self.rope.append((cos[:, None, None, :], sin[:, None, None, :]))  # (T, 1, 1, D) over (N, T, 2, H, D)

        self.kv = enc.context_kv
        m = enc.context_mask
        if m is not None:
            add = torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill_(~m, float("-inf"))
            m = add[:, None, None, :]
        self.mask = m
        self.gelu = [b.mlp[1].approximate for b in model.blocks]

    @torch.no_grad()
    def __call__(self, i: int, x: torch.Tensor) -> torch.Tensor:
        model = self.model
        N, B, T, W, H, R = self.N, self.B, self.T, self.W, self.H, self.repeats
        D = W // H
        xin = F.linear(x.to(self.dtype), self.in_w, self.in_b)  # (B, T, W)
        if self.in_const is not None:
            h = (self.in_const + xin).view(N, T, W)
        else:
            h = xin if R == 1 else xin.expand(R, B, T, W).reshape(N, T, W)
        for j, b in enumerate(model.blocks):
            sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = (m[i] for m in self.mods[j])
            # self-attention (causal, RoPE on queries and keys)
            y = torch.addcmul(sh1, _ln(h, b.norm1), sc1)
            qkv = _lin(y, b.self_attn.qkv).view(N, T, 3, H, D)
            qk = qkv[:, :, :2]
            cos, sin = self.rope[j]
            x1, x2 = qk.chunk(2, dim=-1)
            qk = qk * cos + torch.cat([-x2, x1], dim=-1) * sin
            q, k = qk.permute(2, 0, 3, 1, 4).unbind(0)
            v = qkv[:, :, 2].transpose(1, 2)
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True).transpose(1, 2).reshape(N, T, W)
            h = torch.addcmul(h, g1, _lin(y, b.self_attn.proj))
            # cross-attention to the condition tokens
            y = torch.addcmul(sh2, _ln(h, b.norm2), sc2)
            q = _lin(y, b.cross_attn.q).view(N, T, H, D).transpose(1, 2)
            k, v = self.kv[j]
            if k.shape[0] != N:
                k, v = k.expand(N, -1, -1, -1), v.expand(N, -1, -1, -1)
            mask = self.mask
            if mask is not None and mask.shape[0] != N:
                mask = mask.expand(N, -1, -1, -1)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask).transpose(1, 2).reshape(N, T, W)
            h = torch.addcmul(h, g2, _lin(y, b.cross_attn.proj))
            # MLP
            y = torch.addcmul(sh3, _ln(h, b.norm3), sc3)
            y = _lin(F.gelu(_lin(y, b.mlp[0]), approximate=self.gelu[j]), b.mlp[3])
            h = torch.addcmul(h, g3, y)
        y = torch.addcmul(self.final_shift[i], _ln(h, model.final_norm), self.final_scale1p[i])
        return _lin(y, model.action_out)
