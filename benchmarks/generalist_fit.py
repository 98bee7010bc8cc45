"""How close a generalist's own chunks are to the demonstrations of a dataset.

    python benchmarks/generalist_fit.py --dataset HELD_OUT_DATA --generalist GEN_RUN [--frames 128]
    python benchmarks/generalist_fit.py --dataset DATA --generalist GEN_RUN --cache RUN/cache

Sets the chunk the generalist generates itself (greedy decoding, no teacher forcing, on the
frame's images and task string) against the demonstration's next k_g actions, in the
generalist's normalised action units ([-1, 1] per dimension, the space its 256 bins cover), and
prints JSON: the mean absolute error per chunk step (step 0 is what the robot executes first),
the first step's error per action dimension, the same per task, and the teacher-forced token and
first-step accuracies on the same frames. Teacher-forced token accuracy rewards copying the
previous action step inside a chunk; the decoded error measures what a rollout sees.

Without `--cache` the generalist decodes `--frames` frames drawn from the dataset (seeded): run
it on demonstrations collected on seeds that neither training nor evaluation uses, to choose a
fine-tuning recipe without rollouts. With `--cache` (a generalist cache made for the dataset) it
reads the chunks the cache holds for every frame and runs no model.

`--shuffle-images` decodes each frame on the images of another drawn frame (a seeded permutation;
the frame's own task string and targets): how much the generalist reads its images. A generalist
whose error barely moves under it acts from its instruction alone.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from robodual.data import LeRobotDataset
from robodual.data.generalist_cache import GeneralistCache
from robodual.policies.generalist_policy import GeneralistPolicy


def _summary(err: np.ndarray, rows: np.ndarray) -> dict:
    """err: (n, k_g, A) absolute errors, NaN past an episode's end."""
    per_step = np.nanmean(err[rows].mean(-1), axis=0)
    return {"frames": int(rows.sum()), "mean_abs_error": float(np.nanmean(err[rows].mean(-1))),
            "first_step_abs_error": float(per_step[0]),
            "first_step_abs_error_per_dim": [round(float(e), 4) for e in np.nanmean(err[rows, 0], axis=0)],
            "per_step_abs_error": [round(float(e), 4) for e in per_step]}


def fit(dataset_dir: str, generalist_dir: str, cache_dir: str | None = None, frames: int = 128,
        seed: int = 0, batch_size: int = 32, shuffle_images: bool = False) -> dict:
    if shuffle_images and cache_dir:
        raise ValueError("generalist_fit: --shuffle-images decodes the frames itself; it cannot read a --cache")
    ds = LeRobotDataset(dataset_dir)
    policy = GeneralistPolicy.from_pretrained(generalist_dir)
    model = policy.generalist.eval()
    # a fine-tuned generalist reads the dataset's camera in its view slot (camera_map: slot -> camera)
    camera_of = {k: policy.extra.get("camera_map", {}).get(k, k) for k in policy.image_keys}
    keys = [policy.action_key, "episode_index", "task_index"]
    cols = ds.load_columns(keys + ([] if cache_dir else sorted(set(camera_of.values()))))
    actions = np.asarray(policy.action_stats.normalize(cols[policy.action_key].astype(np.float32)))
    episodes, tasks = cols["episode_index"], np.asarray(ds.frame_tasks(cols["task_index"]))
    n, k = len(actions), policy.chunk_size
    if cache_dir:
        rows = np.arange(n)
        chunks = GeneralistCache(cache_dir).get_numpy(rows)["actions"]  # (n, k_g, A), slot 0: the task string
    else:
        rows = np.sort(np.random.default_rng(seed).choice(n, min(frames, n), replace=False))
    # the frame whose images each decoded frame sees: its own, or another drawn frame's (no fixed points)
    image_rows = rows
    if shuffle_images and len(rows) > 1:
        image_rows = rows[(np.arange(len(rows)) + np.random.default_rng(seed + 1).integers(1, len(rows))) % len(rows)]
    target = np.stack([actions[np.minimum(rows + j, n - 1)] for j in range(k)], 1)  # (m, k_g, A)
    real = np.stack([(rows + j < n) & (episodes[np.minimum(rows + j, n - 1)] == episodes[rows])
                     for j in range(k)], 1)
    metrics = {}
    if not cache_dir:
        out, tf = [], []
        with torch.no_grad():
            for s in range(0, len(rows), batch_size):
                b = rows[s: s + batch_size]
                images = {slot: cols[cam][image_rows[s: s + batch_size]] for slot, cam in camera_of.items()}
                texts = tasks[b].tolist()
                out.append(model.generate(images, texts).actions.numpy())
                if hasattr(model, "encode_text"):  # the tiny backend's teacher-forced metrics
                    states, mask = model.encode_text(texts)
                    _, m = model(images, states, mask, torch.as_tensor(target[s: s + batch_size]),
                                 torch.as_tensor(real[s: s + batch_size]), return_accuracy=True)
                    tf.append({a: float(v) * len(b) for a, v in m.items()})
        chunks = np.concatenate(out)
        metrics = {a: sum(t[a] for t in tf) / len(rows) for a in (tf[0] if tf else {})}
    err = np.abs(chunks - target)
    err[~real] = np.nan
    t = tasks[rows]
    return {"dataset": dataset_dir, "generalist": generalist_dir, "cache": cache_dir, "k_g": k,
            "images": "another frame's (shuffled)" if shuffle_images else "the frame's own",
            "units": "normalised actions ([-1, 1] per dimension)", "teacher_forced": metrics,
            **_summary(err, np.ones(len(rows), bool)),
            "per_task": {name: _summary(err, t == name) for name in sorted(set(t.tolist()))}}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, help="a LeRobot dataset (held-out demonstrations, or the cache's)")
    ap.add_argument("--generalist", required=True, help="a generalist run or policy directory")
    ap.add_argument("--cache", help="read the chunks from this generalist cache (made for --dataset) instead")
    ap.add_argument("--frames", type=int, default=128, help="frames to decode without --cache (default 128)")
    ap.add_argument("--seed", type=int, default=0, help="the frame draw's seed")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--shuffle-images", action="store_true",
                    help="decode each frame on another drawn frame's images (how much the generalist reads them)")
    args = ap.parse_args(argv)
    if args.frames <= 0:
        ap.error(f"--frames must be > 0, got {args.frames}")
    torch.set_num_threads(args.threads)
    try:
        result = fit(args.dataset, args.generalist, args.cache, args.frames, args.seed,
                     shuffle_images=args.shuffle_images)
    except ValueError as e:  # fit's own checks of the arguments (one home for each)
        ap.error(str(e))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
