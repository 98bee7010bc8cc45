"""Training checkpoints: written atomically, the newest named by an atomically replaced pointer.

RUN/checkpoints/step-000500/pretrained_model/   the policy (EMA weights) for from_pretrained
RUN/checkpoints/step-000500/training_state.pt   raw weights, optimizer, scheduler, EMA, step
RUN/checkpoints/last                            "step-000500"

The training state holds tensors and plain values only and is read back with
`torch.load(weights_only=True)`: nothing in a run directory is unpickled as code.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

import torch

from ..atomic import atomic_write_text
from ..policies.pretrained import POLICY_SUBDIR

STATE_NAME = "training_state.pt"
_STEP_DIR = re.compile(r"^step-(\d+)$")


def checkpoint_dir(run: Path) -> Path:
    return Path(run) / "checkpoints"


def step_of(ckpt: Path) -> int:
    m = _STEP_DIR.match(Path(ckpt).name)
    if not m:
        raise ValueError(f"{ckpt} is not a checkpoint directory (step-NNNNNNN)")
    return int(m.group(1))


def remove_orphans(run: Path) -> list[Path]:
    """Remove temporary directories that a process killed while writing a checkpoint left behind."""
    root = checkpoint_dir(run)
    gone = []
    if root.is_dir():
        for p in root.iterdir():
            if p.name.startswith(".step-") and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                gone.append(p)
    return gone


def save_checkpoint(run: Path, step: int, policy, ema_state: dict, state: dict, keep: int = 2) -> Path:
    """policy: a PreTrainedPolicy whose save_pretrained takes the EMA state dict for the weights."""
    root = checkpoint_dir(run)
    root.mkdir(parents=True, exist_ok=True)
    remove_orphans(run)
    name = f"step-{step:07d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        policy.save_pretrained(tmp / POLICY_SUBDIR, state_dict=ema_state)
        torch.save(state, tmp / STATE_NAME)
        final = root / name
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_text(root / "last", name)
    old = sorted(p for p in root.glob("step-*") if p.is_dir())[:-keep]
    for p in old:
        shutil.rmtree(p, ignore_errors=True)
    return final


def latest_checkpoint(run: Path) -> Path | None:
    last = checkpoint_dir(run) / "last"
    if not last.is_file():
        return None
    d = checkpoint_dir(run) / last.read_text().strip()
    if not (d / STATE_NAME).is_file():
        raise ValueError(f"checkpoint pointer {last} names {d.name}, which is missing or incomplete")
    return d


def load_training_state(ckpt: Path) -> dict:
    try:
        return torch.load(ckpt / STATE_NAME, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"corrupt training state {ckpt / STATE_NAME}: {e}") from None
