"""The one small interface every generalist backend implements, and the backend registry.

A backend is one module defining a `Generalist` subclass; register it in `BACKEND_MODULES`.
"""

from __future__ import annotations

import abc
import importlib

import torch
from torch import nn

from ..records import GeneralistOutput
from .configuration import GeneralistConfig

BACKEND_MODULES = {"tiny": "robodual.generalist.tiny", "hf": "robodual.generalist.hf"}


class Generalist(nn.Module, abc.ABC):
    """images: feature key -> uint8 (B, H, W, 3); actions are normalised to [-1, 1] already."""

    config: GeneralistConfig

    @property
    @abc.abstractmethod
    def latent_dim(self) -> int:
        """Width of the latents handed to the specialist."""

    @abc.abstractmethod
    def compute_loss(
        self, images: dict[str, torch.Tensor], instructions: list[str], actions: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Next-token cross-entropy on the action tokens only (teacher forcing on ground truth).

        actions: (B, k_g, A) normalised; action_mask: (B, k_g) True for real (not padded) steps.
        """

    @abc.abstractmethod
    def generate(self, images: dict[str, torch.Tensor], instructions: list[str]) -> GeneralistOutput:
        """Greedy autoregressive decoding of a chunk of k_g actions.

        Returns actions as bin centres (B, k_g, A), latents = hidden states (layer
        `config.latent_layer`) of the prompt tokens followed by those of the generated action
        tokens, and their padding mask. Training of the specialist consumes exactly this output.
        """

    def parameter_breakdown(self) -> dict[str, int]:
        """Parameter counts for reports; backends may break `total` down further."""
        return {
            "total": sum(p.numel() for p in self.parameters()),
            "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad),
        }

    def warmup(self) -> None:
        """Load whatever the first `generate` would load lazily (a runtime calls this before it
        reports the generalist ready, so the first control tick does not wait for it)."""

    @abc.abstractmethod
    def save_pretrained(self, path) -> None:
        """Write config + weights (only what is not loadable from elsewhere, e.g. LoRA adapters)."""


def backend_module(name: str):
    if name not in BACKEND_MODULES:
        raise ValueError(f"unknown generalist backend {name!r}; expected one of {sorted(BACKEND_MODULES)}")
    return importlib.import_module(BACKEND_MODULES[name])
