"""safetensors weights of a plain module, saved and loaded with errors that say what is wrong."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def save_weights(module_or_state: torch.nn.Module | dict[str, torch.Tensor], path: str | Path) -> None:
    sd = module_or_state.state_dict() if isinstance(module_or_state, torch.nn.Module) else module_or_state
    save_file({k: v.detach().contiguous().cpu() for k, v in sd.items()}, str(path))


def load_weights(module: torch.nn.Module, path: str | Path) -> None:
    """Load a safetensors file into `module` strictly; a corrupt, missing or mismatched file is a
    ValueError naming it."""
    path = Path(path)
    d = path.parent
    try:
        sd = load_file(str(path))
    except FileNotFoundError:
        raise ValueError(f"checkpoint {d} has no {path.name}") from None
    except Exception as e:  # safetensors raises several types for truncated files
        raise ValueError(f"corrupt weights file {path}: {e}") from None
    try:
        missing, unexpected = module.load_state_dict(sd, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise ValueError(f"checkpoint {d} does not match its config: {str(e).splitlines()[-1].strip()}") from None
    if missing or unexpected:
        raise ValueError(f"checkpoint {d} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}")
