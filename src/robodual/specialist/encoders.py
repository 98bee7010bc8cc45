"""Sensor encoders: a ViT per image-like modality, or a frozen pretrained vision model, each
followed by a perceiver resampler that distils its patch tokens into a few learned queries."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .configuration import SensorConfig
from . import layers as _layers
from .layers import MLP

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
        if _layers.FAST_INFERENCE and not torch.is_grad_enabled() and self._fast_ok(images):
            return self._forward_inference(images)
        x = (images - self.mean) / self.std
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.blocks(x))

    def _fast_ok(self, images: torch.Tensor) -> bool:
        p = self.patch.kernel_size[0]
        if images.ndim != 4 or images.shape[-2] % p or images.shape[-1] % p:
            return False
        if (images.shape[-2] // p) * (images.shape[-1] // p) != self.pos.shape[1]:
            return False
        if self.blocks.norm is not None or self._forward_hooks or self._forward_pre_hooks:
            return False
        for layer in self.blocks.layers:
            a = layer.self_attn
            if not (
                type(layer) is nn.TransformerEncoderLayer and layer.norm_first and a.batch_first
                and a._qkv_same_embed_dim and a.bias_k is None and not a.add_zero_attn
                and (not layer.training or a.dropout == 0 and layer.dropout.p == layer.dropout1.p == layer.dropout2.p == 0)
            ):
                return False
            if layer._forward_hooks or layer._forward_pre_hooks or a._forward_hooks or a._forward_pre_hooks:
                return False
        return True

    def _forward_inference(self, images: torch.Tensor) -> torch.Tensor:
        """The same function as the module path, for inference: the patchify convolution (stride =
        kernel) as one matmul over flattened patches (the convolution re-packs its weight on every
        call), and each pre-norm encoder layer written out with fused SDPA attention."""
        x = (images - self.mean) / self.std
        B, C, Hh, Ww = x.shape
        p = self.patch.kernel_size[0]
        gh, gw = Hh // p, Ww // p
        patches = x.reshape(B, C, gh, p, gw, p).permute(0, 2, 4, 1, 3, 5).reshape(B, gh * gw, C * p * p)
        w = self.patch.weight
        x = F.linear(patches, w.reshape(w.shape[0], -1), self.patch.bias) + self.pos
        N, W = x.shape[1], x.shape[2]
        for layer in self.blocks.layers:
            a = layer.self_attn
            H = a.num_heads
            h = F.layer_norm(x, (W,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
            q, k, v = F.linear(h, a.in_proj_weight, a.in_proj_bias).view(B, N, 3, H, W // H).permute(2, 0, 3, 1, 4)
            y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, W)
            x = x + F.linear(y, a.out_proj.weight, a.out_proj.bias)
            h = F.layer_norm(x, (W,), layer.norm2.weight, layer.norm2.bias, layer.norm2.eps)
            h = layer.activation(F.linear(h, layer.linear1.weight, layer.linear1.bias))
            x = x + F.linear(h, layer.linear2.weight, layer.linear2.bias)
        return self.norm(x)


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
            images = nn.functional.interpolate(images, size=(self.image_size,) * 2, mode="bilinear", antialias=True)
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
        if _layers.FAST_INFERENCE and not torch.is_grad_enabled() and self._fast_ok():
            return self._forward_inference(tokens)
        kv = self.inp(tokens)
        q = self.queries.expand(tokens.shape[0], -1, -1)
        for layer in self.layers:
            kvn = layer["norm_kv"](kv)
            q = q + layer["attn"](layer["norm_q"](q), kvn, kvn, need_weights=False)[0]
            q = q + layer["mlp"](layer["norm_mlp"](q))
        return self.norm(q)

    def _fast_ok(self) -> bool:
        if self._forward_hooks or self._forward_pre_hooks:
            return False
        for layer in self.layers:
            a = layer["attn"]
            if type(a) is not nn.MultiheadAttention or not (a.batch_first and a._qkv_same_embed_dim):
                return False
            if a.bias_k is not None or a.add_zero_attn or (a.training and a.dropout > 0) or a._forward_hooks:
                return False
        return True

    def _forward_inference(self, tokens: torch.Tensor) -> torch.Tensor:
        """The same function without nn.MultiheadAttention's generic (and slow at batch 1) path:
        query and key/value projections from the packed in_proj weight, then fused SDPA."""
        kv = self.inp(tokens)
        B, L, W = kv.shape
        q = self.queries.expand(B, -1, -1)
        Q = q.shape[1]
        for layer in self.layers:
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
