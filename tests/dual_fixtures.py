"""A tiny trained dual system (generalist, its cache, a dual specialist) for the dual tests."""

from __future__ import annotations

from pathlib import Path

from helpers import write_synthetic_dataset

from robodual.generalist.fingerprint import generalist_fingerprint
from robodual.policies.generalist_policy import GeneralistPolicy
from robodual.training.cache_generalist import cache_generalist
from robodual.training.config import GeneralistTrainConfig, SpecialistTrainConfig
from robodual.training.train_generalist import train_generalist
from robodual.training.train_specialist import train_specialist

K_G = 3
GEN_TINY = {"layers": 1, "width": 32, "heads": 2, "vision_layers": 1, "patch_size": 8, "text_max_tokens": 8}
SPEC_TINY = {"layers": 1, "width": 32, "heads": 2}


def build_dual(root: Path) -> dict[str, Path]:
    ds = write_synthetic_dataset(root / "ds", episodes=3, length=12)
    gen_run = root / "gen"
    train_generalist(GeneralistTrainConfig(dataset=str(ds), out=str(gen_run), steps=2, batch_size=4, save_every=2,
                                 logger="none", random_shift=0, chunk_size=K_G, overrides=dict(GEN_TINY)),
                     progress=False)
    gdir = gen_run / "checkpoints" / "step-0000002" / "pretrained_model"
    cache = root / "cache"
    cache_generalist(GeneralistPolicy.from_pretrained(gdir).generalist, generalist_fingerprint(gdir), ds, cache,
                     batch_size=8, progress=False)
    spec_run = root / "dual"
    train_specialist(SpecialistTrainConfig(dataset=str(ds), out=str(spec_run), steps=2, batch_size=4, save_every=2,
                                 logger="none", random_shift=0, overrides=dict(SPEC_TINY),
                                 generalist=str(gen_run), cache=str(cache)), progress=False)
    return {"dataset": ds, "generalist": gdir, "generalist_run": gen_run, "cache": cache, "dual": spec_run}
