"""The typed records that cross the seams between data, models and runtime.

Kept free of model code so that `data/` (which caches generalist outputs) can import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class GeneralistOutput:
    """What one generalist call yields for the specialist.

    actions: (B, k_g, action_dim) discretized action chunk as bin centres in [-1, 1].
    latents: (B, L, D) task + action latents (hidden states).
    latents_mask: (B, L) bool, True where a latent token is real (not padding).
    tick: control tick of the observation the output was computed from.
    """

    actions: torch.Tensor
    latents: torch.Tensor
    latents_mask: torch.Tensor
    tick: int = 0


@dataclass
class SpecialistCondition:
    """Everything the specialist is conditioned on for one control step.

    proprio: (B, P) normalised robot state.
    images: sensor name -> (B, C, H, W) float in [0, 1].
    latents / latents_mask: condition tokens for cross-attention (generalist latents, or a text
        embedding for specialist-only runs); (B, L, D) and (B, L) bool, True = real token.
    generalist_actions: (B, k_s, action_dim) discretized actions aligned with the specialist's
        chunk (already shifted by the conditioning's age), or None.
    generalist_actions_mask: (B, k_s) bool, True where a generalist action is present.
    """

    proprio: torch.Tensor
    images: dict[str, torch.Tensor] = field(default_factory=dict)
    latents: torch.Tensor | None = None
    latents_mask: torch.Tensor | None = None
    generalist_actions: torch.Tensor | None = None
    generalist_actions_mask: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.proprio.shape[0]

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> "SpecialistCondition":
        def mv(t: torch.Tensor | None, floating: bool = True) -> torch.Tensor | None:
            if t is None:
                return None
            if floating and dtype is not None and t.is_floating_point():
                return t.to(device=device, dtype=dtype, non_blocking=True)
            return t.to(device=device, non_blocking=True)

        return SpecialistCondition(
            proprio=mv(self.proprio),
            images={k: mv(v) for k, v in self.images.items()},
            latents=mv(self.latents),
            latents_mask=mv(self.latents_mask),
            generalist_actions=mv(self.generalist_actions),
            generalist_actions_mask=mv(self.generalist_actions_mask),
        )
