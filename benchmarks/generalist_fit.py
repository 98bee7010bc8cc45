"""How close a generalist's own chunks are to the demonstrations, read from its generalist cache.

    python benchmarks/generalist_fit.py --cache RUN/cache --dataset DATA --generalist GEN_RUN

The cache holds, for every training frame, the chunk the generalist generated (greedy decoding,
no teacher forcing) on that frame's images and task string. This sets each chunk against the
demonstration's next k_g actions, in the generalist's normalised action units ([-1, 1] per
dimension, the space its 256 bins cover), and prints JSON: the mean absolute error per chunk
step (step 0 is what the robot would execute first), the error of the first step alone, and the
same per task. Teacher-forced token accuracy rewards copying the previous action step inside a
chunk; this measures what a rollout sees. Steps past an episode's end are left out. No model
is run: the cost is reading the cache.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from robodual.data import LeRobotDataset
from robodual.data.generalist_cache import GeneralistCache
from robodual.policies.generalist_policy import GeneralistPolicy


def fit(cache_dir: str, dataset_dir: str, generalist_dir: str) -> dict:
    ds = LeRobotDataset(dataset_dir)
    policy = GeneralistPolicy.from_pretrained(generalist_dir)
    cols = ds.load_columns([policy.action_key, "episode_index", "task_index"])
    actions = np.asarray(policy.action_stats.normalize(cols[policy.action_key].astype(np.float32)))
    episodes, tasks = cols["episode_index"], ds.frame_tasks(cols["task_index"])
    cache = GeneralistCache(cache_dir)
    n, k = len(actions), cache.k_g
    chunks = cache.get_numpy(np.arange(n))["actions"]  # (n, k_g, A), slot 0: the task string
    err = np.full((n, k), np.nan)
    for j in range(k):  # the demonstration's action j steps ahead, inside the same episode
        idx = np.arange(n) + j
        ok = idx < n
        ok[ok] &= episodes[idx[ok]] == episodes[np.arange(n)[ok]]
        err[ok, j] = np.abs(chunks[ok, j] - actions[idx[ok]]).mean(axis=1)

    def summary(rows: np.ndarray) -> dict:
        per_step = np.nanmean(err[rows], axis=0)
        return {"frames": int(rows.sum()), "mean_abs_error": float(np.nanmean(err[rows])),
                "first_step_abs_error": float(per_step[0]), "per_step_abs_error": [round(float(e), 4) for e in per_step]}

    tasks = np.asarray(tasks)
    return {"cache": cache_dir, "generalist": generalist_dir, "dataset": dataset_dir, "k_g": k,
            "units": "normalised actions ([-1, 1] per dimension)", **summary(np.ones(n, bool)),
            "per_task": {t: summary(tasks == t) for t in sorted(set(tasks.tolist()))}}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True, help="a generalist cache directory")
    ap.add_argument("--dataset", required=True, help="the LeRobot dataset the cache was made for")
    ap.add_argument("--generalist", required=True, help="the generalist run or policy directory that made it")
    args = ap.parse_args(argv)
    print(json.dumps(fit(args.cache, args.dataset, args.generalist), indent=2))


if __name__ == "__main__":
    main()
