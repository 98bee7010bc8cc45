"""Caching the generalist sharded over two gloo processes gives the single-process cache, bit for bit."""

from __future__ import annotations

import json
import os
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from safetensors.numpy import load_file

from robodual.data.generalist_cache import INFO_NAME, GeneralistCache
from robodual.generalist.fingerprint import generalist_fingerprint
from robodual.policies.generalist_policy import GeneralistPolicy
from robodual.training.cache_generalist import cache_generalist
from test_cache_phrasings import PHRASINGS, with_phrasings

ARGS = {"batch_size": 9, "shard_frames": 36, "progress": False}  # 36 frames x 3 phrasings: 12 batches, 3 shards


def _worker(rank: int, world: int, init: str, gdir: str, ds: str, root: str) -> None:
    torch.set_num_threads(1)
    report = {}
    gen = GeneralistPolicy.from_pretrained(gdir).generalist
    if rank == 0:  # the reference: one process, no process group, a generalist fresh as the ranks'
        cache_generalist(gen, generalist_fingerprint(gdir), ds, f"{root}/single", **ARGS)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        report["summary"] = cache_generalist(gen, generalist_fingerprint(gdir), ds, f"{root}/sharded", **ARGS)
        if rank == 1:  # a crash on one rank reaches every rank
            def boom(*a, **k):
                raise RuntimeError("boom on rank 1")
            gen.generate = boom
        try:
            cache_generalist(gen, generalist_fingerprint(gdir), ds, f"{root}/failed", **ARGS, phrasings="task")
            report["failed"] = None
        except Exception as e:  # noqa: BLE001
            report["failed"] = f"{type(e).__name__}: {e}"
    except Exception:  # noqa: BLE001
        report["error"] = traceback.format_exc()
    finally:
        dist.destroy_process_group()
        Path(f"{root}/rank{rank}.json").write_text(json.dumps(report, default=str))
    # Leave without the interpreter's teardown: gloo's threads can abort a process at exit
    # ("terminate called without an active exception") after its report is written. Everything
    # the test checks is in the report, and a rank that dies before writing it still fails it.
    os._exit(0)


@pytest.mark.slow
def test_two_gloo_processes_write_the_single_process_cache(dual, tmp_path):
    ds = with_phrasings(dual["dataset"], tmp_path / "ds", PHRASINGS)
    gdir = dual["generalist"]
    single = tmp_path / "single"
    mp.spawn(_worker, args=(2, f"file://{tmp_path / 'pg'}", str(gdir), str(ds), str(tmp_path)), nprocs=2, join=True)
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for r in reports:
        assert "error" not in r, r.get("error")
    sums = [r["summary"] for r in reports]
    assert [s["world_size"] for s in sums] == [2, 2]
    assert [s["rank_records"] for s in sums] == [54, 54]  # 6 batches each: the split is mid-shard
    assert sums[0]["total_records"] == 108 and sums[0]["records_per_frame"] == 3

    sharded = tmp_path / "sharded"
    a, b = GeneralistCache(single), GeneralistCache(sharded)
    assert a.complete and b.complete
    b.check(generalist_fingerprint(gdir), ds, phrasings={t: a.phrasings[t] for t in a.phrasings})
    assert json.loads((single / INFO_NAME).read_text()) == json.loads((sharded / INFO_NAME).read_text())
    assert sorted(p.name for p in sharded.iterdir()) == sorted(p.name for p in single.iterdir())  # no part files
    for s in a.info["shards"]:  # the same tensors (the header's metadata order may differ)
        ta, tb = load_file(str(single / s["file"])), load_file(str(sharded / s["file"]))
        assert ta.keys() == tb.keys()
        for k in ta:
            assert ta[k].dtype == tb[k].dtype and ta[k].tobytes() == tb[k].tobytes(), k
    frames = np.repeat(np.arange(a.total_frames), 3)
    slots = np.tile(np.arange(3), a.total_frames)
    ra, rb = a.get_numpy(frames, slots=slots), b.get_numpy(frames, slots=slots)
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k])

    # one rank failing: every rank raises, and what is left is no complete cache and no parts
    assert "boom on rank 1" in reports[1]["failed"]
    assert "failed on rank 1" in reports[0]["failed"] and "boom" in reports[0]["failed"]
    failed = tmp_path / "failed"
    assert not GeneralistCache(failed).complete
    assert not (failed / ".parts").exists()
