"""Run under torchrun by test_training: train a few steps, then write this rank's weights."""

import sys

import numpy as np
import torch
from safetensors.torch import save_file

from robodual.training import train_specialist as ts
from robodual.training.config import SpecialistTrainConfig

dataset, out, dump = sys.argv[1:4]
torch.set_num_threads(1)
captured = {}
orig = ts.SpecialistPolicy


class Capture(orig):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        captured["policy"] = self


class RecordDraws(ts.ChunkSampler):
    def draw(self, *a, **k):
        idx = super().draw(*a, **k)
        captured.setdefault("frames", []).append(idx)
        return idx


ts.SpecialistPolicy = Capture
ts.ChunkSampler = RecordDraws
tc = SpecialistTrainConfig(dataset=dataset, out=out, steps=3, batch_size=4, save_every=3, logger="none", random_shift=1,
                 overrides={"layers": 1, "width": 32, "heads": 2})
ts.train_specialist(tc, progress=False)
rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else int(__import__("os").environ.get("RANK", 0))
save_file({k: v.contiguous() for k, v in captured["policy"].model.state_dict().items()}, f"{dump}/rank{rank}.safetensors")
np.save(f"{dump}/rank{rank}_frames.npy", np.concatenate(captured["frames"]))
