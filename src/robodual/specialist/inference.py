"""Every inference optimisation of the specialist, in one place; `modeling.py` stays plain.

`diffusion.sample(..., inference="fast")` (or "auto", when `supports` says yes) runs a control
step through this module instead of the module code. Everything here reads the parameters of the
plain modules (no copies, so nothing goes stale after training or `load_state_dict`) and
computes the same functions:

* `encode_sensors`: the sensor encoders and resamplers. `vit_forward` writes the ViT out with the
  patchify convolution (stride = kernel) as one matmul over flattened patches (the convolution
  re-packs its weight on every call) and each pre-norm layer with fused SDPA attention;
  `resampler_forward` skips `nn.MultiheadAttention`'s generic (and at batch 1 slow) path.
* `FastDenoiser`: `SpecialistModel.denoise` for a fixed condition and a fixed list of time
  steps. `denoise` recomputes per call the time embedding, the adaLN modulation of every block
  (a 256 x 2304 matmul per block) and the generalist part of the action embedding; at batch 1 a
  sampling loop is dominated by those small matmuls and per-op overhead. `FastDenoiser`
  evaluates the time MLP and every adaLN for *all* inference steps at once, computes the
  generalist columns of `action_in` once and the noisy-action columns once for both guidance
  branches, applies RoPE to queries and keys in one go, uses fused multiply-adds for modulation
  and gated residuals, and turns the key-padding mask into an additive mask once.
* `DDIMSteps`: `DDIMScheduler.step` (eta = 0) with the per-step coefficients computed once per
  `set_timesteps`; bitwise equal to `schedulers.DDIMScheduler.step`.

Results equal the module code up to float rounding (~1e-6; `DDIMSteps` exactly), checked by
tests/test_bench.py. `supports(model, scheduler)` returns None when this module covers the model
and scheduler, else the reason: the fast path covers a plain `SpecialistModel` (no hooks, no
active dropout) sampled with `schedulers.DDIMScheduler` (no dynamic thresholding); other
schedulers run the plain code and their own `step`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from .schedulers import DDIMScheduler
from torch import nn

from .modeling import (
    MLP,
    CrossAttention,
    DiTBlock,
    EncodedCondition,
    PerceiverResampler,
    SensorEncoder,
    SelfAttention,
    SpecialistModel,
    ViTEncoder,
    sensor_key,
    timestep_embedding,
)

__all__ = ["DDIMSteps", "FastDenoiser", "encode_sensors", "resampler_forward", "supports", "vit_forward"]

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


# --- what the fast path covers --------------------------------------------------------------
def _hooked(*modules: nn.Module) -> nn.Module | None:
    for m in modules:
        if m._forward_hooks or m._forward_pre_hooks:
            return m
    return None


def _scheduler_reason(scheduler) -> str | None:
    # DDIMSteps reproduces DDIMScheduler.step from `previous_timestep`, which a subclass may change
    if not isinstance(scheduler, DDIMScheduler) or type(scheduler).step is not DDIMScheduler.step:
        return (f"the scheduler is {type(scheduler).__module__}.{type(scheduler).__name__}; the fast path covers "
                "only robodual.specialist.schedulers.DDIMScheduler (noise_scheduler_type 'DDIM') and subclasses "
                "that keep its step")
    c = scheduler.config
    if c.thresholding:
        return "the DDIM scheduler uses dynamic thresholding, which the fast path does not reproduce"
    if c.prediction_type not in PREDICTION_TYPES:
        return f"the DDIM scheduler's prediction_type {c.prediction_type!r} is not one of {PREDICTION_TYPES}"
    return None


def _vit_reason(enc: ViTEncoder) -> str | None:
    if enc.blocks.norm is not None:
        return "a ViT encoder has a final norm inside its nn.TransformerEncoder"
    for layer in enc.blocks.layers:
        a = layer.self_attn
        if not (type(layer) is nn.TransformerEncoderLayer and layer.norm_first and a.batch_first
                and a._qkv_same_embed_dim and a.bias_k is None and not a.add_zero_attn):
            return "a ViT encoder layer is not a plain pre-norm nn.TransformerEncoderLayer"
        if layer.training and (a.dropout or layer.dropout.p or layer.dropout1.p or layer.dropout2.p):
            return "a ViT encoder is in training mode with dropout"
        if _hooked(layer, a):
            return "a ViT encoder layer has forward hooks"
    return None


def _resampler_reason(res: PerceiverResampler) -> str | None:
    for layer in res.layers:
        a = layer["attn"]
        if type(a) is not nn.MultiheadAttention or not (a.batch_first and a._qkv_same_embed_dim):
            return "a resampler's attention is not a plain batch-first nn.MultiheadAttention"
        if a.bias_k is not None or a.add_zero_attn:
            return "a resampler's attention has bias_k / add_zero_attn"
        if a.training and a.dropout > 0:
            return "a resampler is in training mode with attention dropout"
        if _hooked(a):
            return "a resampler's attention has forward hooks"
    return None


def _model_reason(model: nn.Module) -> str | None:
    if type(model) is not SpecialistModel:
        return f"the model is a {type(model).__name__}, not a plain SpecialistModel"
    if model.training and model.cfg.dropout > 0:
        return "the model is in training mode with dropout > 0"
    if model.cfg.use_latents and model.cfg.latent_conditioning != "cross_attention":
        return (f"latent_conditioning is {model.cfg.latent_conditioning!r}; the fast path covers the paper's "
                "cross-attention only")
    if nn.modules.module._global_forward_hooks or nn.modules.module._global_forward_pre_hooks:
        return "global forward hooks are registered"
    parts = [model, model.action_in, model.time_mlp, model.final_ada, model.final_norm, model.action_out]
    for b in model.blocks:
        if type(b) is not DiTBlock:
            return "a DiT block has been replaced by another module type"
        sa, ca, mlp, ada = b.self_attn, b.cross_attn, b.mlp, b.ada
        if type(sa) is not SelfAttention or type(ca) is not CrossAttention:
            return "a DiT block's attention has been replaced by another module type"
        if type(mlp) is not MLP or len(mlp) != 4 or type(mlp[1]) is not nn.GELU:
            return "a DiT block's MLP has been replaced"
        if not (type(ada) is nn.Sequential and len(ada) == 2 and type(ada[0]) is nn.SiLU):
            return "a DiT block's adaLN has been replaced"
        parts += [b, sa, ca, mlp, ada, sa.qkv, ca.q, mlp[0], mlp[3]]
    if not (len(model.final_ada) == 2 and type(model.final_ada[0]) is nn.SiLU):
        return "the final adaLN has been replaced"
    if _hooked(*parts):
        return "the DiT has forward hooks"
    for name, sensor in model.sensors.items():
        if type(sensor) is not SensorEncoder:
            return f"sensor {name!r} is a {type(sensor).__name__}, not a SensorEncoder"
        if _hooked(sensor, sensor.encoder, sensor.resampler):
            return f"sensor {name!r} has forward hooks"
        # Other encoder types (the frozen pretrained one) run their own module code.
        reason = _vit_reason(sensor.encoder) if type(sensor.encoder) is ViTEncoder else None
        if reason is None and type(sensor.resampler) is PerceiverResampler:
            reason = _resampler_reason(sensor.resampler)
        if reason is not None:
            return f"sensor {name!r}: {reason}"
    return None


def supports(model: nn.Module, scheduler=None) -> str | None:
    """None if this module's fast path covers `model` sampled with `scheduler`, else the reason.

    scheduler None checks the model only (e.g. for `encode_sensors` alone).
    """
    reason = _model_reason(model)
    if reason is None and scheduler is not None:
        reason = _scheduler_reason(scheduler)
    return reason


# --- sensor encoders ------------------------------------------------------------------------
def vit_forward(enc: ViTEncoder, images: torch.Tensor) -> torch.Tensor:
    """`enc(images)` as one patch matmul and SDPA layers (see the module doc)."""
    images = images.to(enc.patch.weight.dtype)
    p = enc.patch.kernel_size[0]
    if images.ndim != 4 or images.shape[-2] % p or images.shape[-1] % p or \
            (images.shape[-2] // p) * (images.shape[-1] // p) != enc.pos.shape[1]:
        return enc(images)  # a shape the model does not take: its own code raises the error
    x = (images - enc.mean) / enc.std
    B, C, Hh, Ww = x.shape
    gh, gw = Hh // p, Ww // p
    patches = x.reshape(B, C, gh, p, gw, p).permute(0, 2, 4, 1, 3, 5).reshape(B, gh * gw, C * p * p)
    w = enc.patch.weight
    x = F.linear(patches, w.reshape(w.shape[0], -1), enc.patch.bias) + enc.pos
    N, W = x.shape[1], x.shape[2]
    for layer in enc.blocks.layers:
        a = layer.self_attn
        H = a.num_heads
        h = F.layer_norm(x, (W,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
        q, k, v = F.linear(h, a.in_proj_weight, a.in_proj_bias).view(B, N, 3, H, W // H).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, W)
        x = x + F.linear(y, a.out_proj.weight, a.out_proj.bias)
        h = F.layer_norm(x, (W,), layer.norm2.weight, layer.norm2.bias, layer.norm2.eps)
        h = layer.activation(F.linear(h, layer.linear1.weight, layer.linear1.bias))
        x = x + F.linear(h, layer.linear2.weight, layer.linear2.bias)
    return enc.norm(x)


def resampler_forward(res: PerceiverResampler, tokens: torch.Tensor) -> torch.Tensor:
    """`res(tokens)` with the query and key/value projections taken from the packed in_proj
    weight and fused SDPA, instead of `nn.MultiheadAttention`'s generic path."""
    kv = res.inp(tokens)
    B, L, W = kv.shape
    q = res.queries.expand(B, -1, -1)
    Q = q.shape[1]
    for layer in res.layers:
        a = layer["attn"]
        H = a.num_heads
        kvn = layer["norm_kv"](kv)
        w, b = a.in_proj_weight, a.in_proj_bias
        bq, bkv = (None, None) if b is None else (b[:W], b[W:])
        qh = F.linear(layer["norm_q"](q), w[:W], bq).view(B, Q, H, W // H).transpose(1, 2)
        k, v = F.linear(kvn, w[W:], bkv).view(B, L, 2, H, W // H).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(qh, k, v).transpose(1, 2).reshape(B, Q, W)
        q = q + F.linear(y, a.out_proj.weight, a.out_proj.bias)
        q = q + layer["mlp"](layer["norm_mlp"](q))
    return res.norm(q)


def _sensor_forward(sensor: SensorEncoder, images: torch.Tensor) -> torch.Tensor:
    if images.shape[1] != sensor.cfg.channels:
        return sensor(images)  # raises the model's error
    enc, res = sensor.encoder, sensor.resampler
    tokens = vit_forward(enc, images) if type(enc) is ViTEncoder else enc(images)
    return resampler_forward(res, tokens) if type(res) is PerceiverResampler else res(tokens)


@torch.no_grad()
def encode_sensors(model: SpecialistModel, images: dict[str, torch.Tensor]) -> torch.Tensor | None:
    """`model.encode_sensors(images)` through `vit_forward` / `resampler_forward`."""
    cfg = model.cfg
    if any(s.name not in images for s in cfg.sensors if cfg.use_sensors):
        return model.encode_sensors(images)  # raises the model's error
    tokens = [_sensor_forward(model.sensors[sensor_key(s.name)], images[s.name])
              for s in (cfg.sensors if cfg.use_sensors else [])]
    return torch.cat(tokens, dim=1) if tokens else None


# --- the DDIM update ------------------------------------------------------------------------
class DDIMSteps:
    """`DDIMScheduler.step` for the deterministic (eta = 0) sampler, with the per-step
    coefficients computed once per `set_timesteps` instead of once per call.

    The coefficients are the same 0-d tensors, combined by the same operations in the same order
    as in `schedulers.DDIMScheduler.step`, so results are bitwise identical (checked by
    tests/test_bench.py for every `timestep_spacing`). A scheduler it does not reproduce (`exact` False: dynamic
    thresholding, another scheduler class) is stepped by its own `step`.
    """

    def __init__(self, scheduler: DDIMScheduler, num_inference_steps: int, device: torch.device | str | None = None):
        scheduler.set_timesteps(num_inference_steps, device=device)
        self.scheduler = scheduler
        self.timesteps = scheduler.timesteps
        c = scheduler.config
        self.prediction_type = c.prediction_type
        self.clip = float(c.clip_sample_range) if c.clip_sample else None
        self.exact = _scheduler_reason(scheduler) is None
        self.coefs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self._n = len(self.timesteps)
        if not self.exact:
            return
        for t in self.timesteps.tolist():
            # the next listed timestep (schedulers.DDIMScheduler; -1 after the last step ->
            # final_alpha_cumprod, 1 with set_alpha_to_one)
            prev = scheduler.previous_timestep(t)
            a_t = scheduler.alphas_cumprod[t]
            a_prev = scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.final_alpha_cumprod
            b_t = 1 - a_t
            # eta = 0: std_dev_t = 0, so the direction coefficient is (1 - a_prev - 0) ** 0.5
            self.coefs.append((a_t ** (0.5), b_t ** (0.5), a_prev ** (0.5), (1 - a_prev) ** (0.5)))

    def __len__(self) -> int:
        return self._n

    def step(
        self, i: int, model_output: torch.Tensor, sample: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_{t_i} -> x_{t_{i+1}} (the `prev_sample` of `scheduler.step(model_output, timesteps[i], sample)`)."""
        if not self.exact:
            return self.scheduler.step(model_output, self.timesteps[i], sample, generator=generator).prev_sample
        sa, sb, sa_prev, dir_coef = self.coefs[i]
        if self.prediction_type == "sample":
            x0 = model_output
            eps = (sample - sa * x0) / sb
        elif self.prediction_type == "epsilon":
            x0 = (sample - sb * model_output) / sa
            eps = model_output
        else:  # v_prediction
            x0 = sa * sample - sb * model_output
            eps = sa * model_output + sb * sample
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        return sa_prev * x0 + dir_coef * eps


# --- the denoiser ---------------------------------------------------------------------------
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
    def __call__(self, i: int, x: torch.Tensor, branches: int | None = None) -> torch.Tensor:
        """The model output at step i for the noisy sample x (B, k_s, A): (repeats * B, k_s, A),
        or with branches=1 the first (conditional) branch's B rows alone, which cost a
        1 / repeats share of the work (a step guidance skips)."""
        model = self.model
        B, T, W, H = self.B, self.T, self.W, self.H
        R = self.repeats if branches is None else branches
        if not 1 <= R <= self.repeats:
            raise ValueError(f"branches must be 1 to {self.repeats}, got {branches}")
        N, part = R * B, R != self.repeats  # part: the leading rows of every precomputed tensor
        D = W // H
        xin = F.linear(x.to(self.dtype), self.in_w, self.in_b)  # (B, T, W)
        if self.in_const is not None:
            h = (self.in_const[:R] + xin).view(N, T, W)
        else:
            h = xin if R == 1 else xin.expand(R, B, T, W).reshape(N, T, W)
        for j, b in enumerate(model.blocks):
            sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = (m[i][:N] if part else m[i] for m in self.mods[j])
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
            if part and k.shape[0] == self.N:
                k, v = k[:N], v[:N]
            if k.shape[0] != N:
                k, v = k.expand(N, -1, -1, -1), v.expand(N, -1, -1, -1)
            mask = self.mask
            if part and mask is not None and mask.shape[0] == self.N:
                mask = mask[:N]
            if mask is not None and mask.shape[0] != N:
                mask = mask.expand(N, -1, -1, -1)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask).transpose(1, 2).reshape(N, T, W)
            h = torch.addcmul(h, g2, _lin(y, b.cross_attn.proj))
            # MLP
            y = torch.addcmul(sh3, _ln(h, b.norm3), sc3)
            y = _lin(F.gelu(_lin(y, b.mlp[0]), approximate=self.gelu[j]), b.mlp[3])
            h = torch.addcmul(h, g3, y)
        shift, scale1p = self.final_shift[i], self.final_scale1p[i]
        if part:
            shift, scale1p = shift[:N], scale1p[:N]
        y = torch.addcmul(shift, _ln(h, model.final_norm), scale1p)
        return _lin(y, model.action_out)
