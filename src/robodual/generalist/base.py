"""The one interface every generalist backend implements, and the backend registry.

A backend is one model file defining a `Generalist` subclass (`MODEL_CLASS`) plus its config class
in `configuration.py`; register both. A backend is a plain module: normalisation statistics and
the policy directory belong to `policies.GeneralistPolicy`, which calls `save_weights` / `load`.
"""

from __future__ import annotations

import abc
import importlib
from pathlib import Path

import torch
from torch import nn

from ..records import GeneralistOutput
from .configuration import GeneralistConfig

BACKEND_MODULES = {"tiny": "robodual.generalist.tiny", "hf": "robodual.generalist.hf"}


class Generalist(nn.Module, abc.ABC):
    """images: feature key -> uint8 (B, H, W, 3) (or float (B, 3, S, S) in [0, 1]); actions are
    normalised to [-1, 1] already."""

    config: GeneralistConfig

    @property
    @abc.abstractmethod
    def latent_dim(self) -> int:
        """Width of the latents handed to the specialist."""

    @abc.abstractmethod
    def compute_loss(self, batch: dict, model: nn.Module | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Next-token cross-entropy on the action tokens only (teacher forcing on ground truth).

        batch: "images" (key -> (B, ...)), "instructions" (B strings), "actions" (B, k_g, A)
        normalised, "action_mask" (B, k_g) True for real (not padded) steps, and optionally
        "first_step_weight" (a float: the loss weight of the chunk's first step). `model`: the module to
        call for the forward pass (this one, or a DistributedDataParallel wrapper of it).
        Returns the loss and metrics (at least "token_accuracy").
        """

    @abc.abstractmethod
    def generate(self, images: dict[str, torch.Tensor], instructions: list[str]) -> GeneralistOutput:
        """Greedy autoregressive decoding of a chunk of k_g actions.

        Returns actions as bin centres (B, k_g, A), latents = hidden states (layer
        `config.latent_layer`) of the prompt tokens followed by those of the generated action
        tokens, and their padding mask. Training of the specialist consumes exactly this output.
        """

    @abc.abstractmethod
    def save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None = None) -> dict:
        """Write what is not loadable from elsewhere (all weights, or e.g. LoRA adapters) into
        `directory`; `state_dict` (this module's keys, e.g. EMA weights) replaces the live weights.
        Returns entries for the policy's config.json that `load` reads back."""

    @classmethod
    @abc.abstractmethod
    def load(cls, config: GeneralistConfig, directory: Path, saved: dict, device: str | torch.device = "cpu",
             trainable: bool = False) -> "Generalist":
        """Rebuild a saved backend: `saved` is the policy's config.json (with `save_weights`'s entries)."""

    @property
    def augment_size(self) -> int | None:
        """The image side at which training may augment float images before `compute_loss`
        (None: the backend takes the camera's uint8 images as they are, e.g. for its own processor)."""
        return None

    def parameter_breakdown(self) -> dict[str, int]:
        """Parameter counts for reports; backends may break `total` down further."""
        return {
            "total": sum(p.numel() for p in self.parameters()),
            "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad),
        }

    def warmup(self) -> None:
        """Load whatever the first `generate` would load lazily (a runtime calls this before it
        reports the generalist ready, so the first control tick does not wait for it)."""


def backend_module(name: str):
    if name not in BACKEND_MODULES:
        raise ValueError(f"unknown generalist backend {name!r}; expected one of {sorted(BACKEND_MODULES)}")
    try:
        return importlib.import_module(BACKEND_MODULES[name])
    except ModuleNotFoundError as e:
        raise ValueError(f"generalist backend {name!r} is not available: {e}") from None


def build_generalist(config: GeneralistConfig, **kwargs) -> Generalist:
    """A freshly initialised backend for `config`."""
    return backend_module(config.backend).MODEL_CLASS(config, **kwargs)
