"""Record scripted-expert demonstrations as a LeRobot v3.0 dataset.

Only successful episodes are written.  Each episode uses its own seed; a failed attempt is
skipped and the next seed is tried (at most ``max_attempts`` tries per task and call).  The
collection's bookkeeping lives in ``meta/robodual_collection.json``:

``env``, ``tasks``, ``cameras``, ``image_size``, ``fps``, ``instructions`` (task -> training
instruction), ``per_task[task]`` with ``seeds`` (seed of each committed episode, in order),
``episode_indices``, ``failed_seeds`` and ``next_seed`` (the first seed never tried), and
``max_seed_used`` over all tasks (evaluation can default to seeds above it).

``meta/robodual_phrasings.json`` maps each task string (the instruction, as in
``meta/tasks.parquet``) to its training phrasings, the instruction first
(:func:`robodual.envs.instructions.training_phrasings`); it is written before a task's first
episode, and an entry already in the file is kept.  Training with instruction augmentation draws
one phrasing per sample (:meth:`robodual.data.LeRobotDataset.phrasings`).

Consistency with the dataset under interruption: before an episode is committed its seed is
recorded as ``pending``; after the writer's atomic commit the episode is moved to ``per_task``.
On resume a pending entry is confirmed if the dataset holds its episode and dropped otherwise,
so the bookkeeping always matches the committed episodes.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from robodual.envs import env_module, make_env, resolve_tasks
from robodual.envs.base import ACTION_KEY, STATE_KEY, RobotEnv

__all__ = ["collect", "rollout_expert", "COLLECTION_META", "DEFAULT_EXTRA_STEPS_AFTER_SUCCESS"]

COLLECTION_META = "robodual_collection"
META_VERSION = 1
#: Steps recorded after the first successful step (the solved state is held briefly).
DEFAULT_EXTRA_STEPS_AFTER_SUCCESS = 10


def rollout_expert(env: RobotEnv, seed: int) -> tuple[bool, dict[str, np.ndarray]]:
    """One expert episode from ``seed``; returns ``(success, frames)``.

    ``frames[key]`` is ``(T, ...)``: observation ``t`` and the action taken in it.  The episode
    ends when the env terminates (``terminate_after_success``) or truncates.
    """
    obs = env.reset(seed=seed)
    keys = list(obs)
    buf: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    actions: list[np.ndarray] = []
    success = False
    while True:
        action = np.asarray(env.expert_action(obs), dtype=np.float32)
        for k in keys:
            buf[k].append(obs[k])
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        success = success or bool(info.get("success", False))
        if terminated or truncated:
            break
    frames = {k: np.stack(v) for k, v in buf.items()}
    frames[ACTION_KEY] = np.stack(actions).astype(np.float32)
    frames[STATE_KEY] = frames[STATE_KEY].astype(np.float32)
    return success, frames


def _new_meta(env: str, tasks: list[str], cameras: list[str], image_size: int, fps: int,
              seed_start: int, extra_steps: int | None, max_episode_steps: int) -> dict:
    return {
        "version": META_VERSION,
        "env": env,
        "tasks": [],
        "cameras": list(cameras),
        "image_size": int(image_size),
        "fps": int(fps),
        "seed_start": int(seed_start),
        "extra_steps_after_success": extra_steps,
        "max_episode_steps": int(max_episode_steps),
        "instructions": {},
        "per_task": {},
        "max_seed_used": None,
        "pending": None,
    }


def _task_entry(meta: dict, task: str, instruction: str, seed_start: int) -> dict:
    if task not in meta["per_task"]:
        meta["tasks"].append(task)
        meta["instructions"][task] = instruction
        meta["per_task"][task] = {
            "seeds": [],
            "episode_indices": [],
            "lengths": [],
            "failed_seeds": [],
            "next_seed": int(seed_start),
        }
    return meta["per_task"][task]


def _note_seed(meta: dict, seed: int) -> None:
    cur = meta.get("max_seed_used")
    meta["max_seed_used"] = int(seed) if cur is None else max(int(cur), int(seed))


def _reconcile(meta: dict, writer) -> None:
    """Resolve a pending episode against the committed dataset and check the counts agree."""
    pending = meta.get("pending")
    if pending is not None:
        idx = int(pending["episode_index"])
        entry = meta["per_task"][pending["task"]]
        if writer.num_episodes > idx:  # committed before the interruption
            entry["seeds"].append(int(pending["seed"]))
            entry["episode_indices"].append(idx)
            entry["lengths"].append(int(writer.episodes[idx]["length"]))
        entry["next_seed"] = max(int(entry["next_seed"]), int(pending["seed"]) + 1)
        _note_seed(meta, int(pending["seed"]))
        meta["pending"] = None
    recorded = sum(len(e["seeds"]) for e in meta["per_task"].values())
    if recorded != writer.num_episodes:
        raise ValueError(
            f"{writer.root}: the dataset has {writer.num_episodes} episodes but "
            f"meta/{COLLECTION_META}.json records {recorded}; it was not written (only) by collect()"
        )


def collect(
    env: str,
    tasks: list[str],
    episodes: int,
    *,
    image_size: int,
    cameras: list[str],
    out: str | Path,
    seed_start: int = 0,
    resume: bool = False,
    use_videos: bool = True,
    progress: bool = True,
    extra_steps_after_success: int | None = DEFAULT_EXTRA_STEPS_AFTER_SUCCESS,
    max_episode_steps: int | None = None,
    max_attempts: int | None = None,
    writer_kwargs: dict[str, Any] | None = None,
) -> dict:
    """Roll out the scripted expert until each task has ``episodes`` successful episodes.

    Args:
        env: simulator name (``"metaworld"``).
        tasks: task names (``resolve_tasks`` output, or names with ``-v3``).
        episodes: successful episodes wanted per task (in total, counting those already in
            ``out`` when resuming).
        image_size, cameras: rendering settings of the recorded images.
        out: dataset directory (must be empty or absent unless ``resume``).
        seed_start: first episode seed of each task; failed seeds are skipped.
        resume: continue a collection in ``out``; settings must match the stored ones.
        use_videos: store images as MP4 videos (LeRobot default) or PNG in parquet.
        extra_steps_after_success: steps recorded after the first success (``None``: run to
            ``max_episode_steps``).
        max_episode_steps: episode horizon (default: the simulator's).
        max_attempts: cap on attempts per task in this call (default ``2 * missing + 10``).
        writer_kwargs: extra keyword arguments for ``LeRobotDatasetWriter.create``.

    Returns a summary dict (per-task counts, success rates, timing).
    """
    from tqdm.auto import tqdm

    from robodual.data import LeRobotDatasetWriter

    if int(episodes) < 0:
        raise ValueError(f"episodes must be >= 0, got {episodes}")
    tasks = resolve_tasks(env, list(tasks))
    cameras = list(cameras)
    out = Path(out)
    env_kwargs: dict[str, Any] = {"terminate_after_success": extra_steps_after_success}
    if max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = int(max_episode_steps)

    # A probe env gives the feature spec / fps shared by all tasks of the simulator.
    probe = make_env(env, tasks[0], seed=seed_start, cameras=cameras, image_size=image_size, **env_kwargs)
    try:
        features, fps = probe.feature_spec(), int(probe.fps)
        robot_type, horizon = getattr(probe, "robot_type", None), int(probe.max_episode_steps)
    finally:
        probe.close()

    writer = LeRobotDatasetWriter.create(
        out, fps=fps, features=features, robot_type=robot_type, use_videos=use_videos,
        resume=resume, **(writer_kwargs or {}),
    )
    t0 = time.perf_counter()
    summary_tasks: dict[str, dict] = {}
    bar = None
    try:
        meta = writer.read_extra(COLLECTION_META)
        if meta is None:
            if writer.num_episodes:
                raise ValueError(
                    f"{out} holds {writer.num_episodes} episodes but no meta/{COLLECTION_META}.json: "
                    "cannot tell which seeds were used, so it cannot be resumed"
                )
            meta = _new_meta(env, tasks, cameras, image_size, fps, seed_start,
                             extra_steps_after_success, horizon)
        else:
            mismatch = [
                f"{k}: stored {meta.get(k)!r}, given {v!r}"
                for k, v in (("env", env), ("cameras", cameras), ("image_size", int(image_size)))
                if meta.get(k) != v
            ]
            if mismatch:
                raise ValueError(f"cannot resume {out}: settings differ ({'; '.join(mismatch)})")
            _reconcile(meta, writer)

        # Register the tasks and write the bookkeeping before the first episode.
        for task in tasks:
            probe_instruction = _instruction(env, task)
            _task_entry(meta, task, probe_instruction, seed_start)
        writer.write_extra(COLLECTION_META, meta)

        missing = {t: max(0, int(episodes) - len(meta["per_task"][t]["seeds"])) for t in tasks}
        bar = tqdm(total=sum(missing.values()), desc="collect", unit="ep",
                   disable=not progress, dynamic_ncols=True)
        counts = {"done": 0, "attempts": 0, "steps": 0}
        for task in tasks:
            need = missing[task]
            summary_tasks[task] = {"new_episodes": 0, "attempts": 0, "failed": 0, "new_lengths": []}
            if need == 0:
                continue
            cap = int(max_attempts) if max_attempts is not None else 2 * need + 10
            task_env = make_env(env, task, seed=int(meta["per_task"][task]["next_seed"]), cameras=cameras,
                                image_size=image_size, **env_kwargs)
            try:
                _collect_task(writer, meta, env, task, task_env, need, cap, summary_tasks[task], counts, bar)
            finally:
                task_env.close()
        steps_total = counts["steps"]
    finally:
        if bar is not None:
            bar.close()
        writer.close()

    return _summary(out, env, tasks, cameras, image_size, fps, writer, meta, summary_tasks, episodes,
                    time.perf_counter() - t0, steps_total)


def _collect_task(writer, meta: dict, env: str, task: str, task_env: RobotEnv, need: int, cap: int, stat: dict,
                  counts: dict, bar) -> None:
    """Roll out the expert on `task` from its next seed until `need` episodes succeeded or `cap`
    attempts were made; each success is committed (pending, then confirmed) and every seed is
    recorded, so the bookkeeping matches the dataset at any interruption."""
    entry = meta["per_task"][task]
    meta["instructions"][task] = task_env.instruction
    _register_phrasings(writer, env, task, task_env.instruction)
    while stat["new_episodes"] < need and stat["attempts"] < cap:
        seed = int(entry["next_seed"])
        ok, frames = rollout_expert(task_env, seed)
        length = int(frames[ACTION_KEY].shape[0])
        counts["steps"] += length
        stat["attempts"] += 1
        counts["attempts"] += 1
        if ok:
            meta["pending"] = {"task": task, "seed": seed, "episode_index": writer.num_episodes}
            writer.write_extra(COLLECTION_META, meta)
            idx = writer.add_episode(frames, task=task_env.instruction)
            entry["seeds"].append(seed)
            entry["episode_indices"].append(int(idx))
            entry["lengths"].append(length)
            meta["pending"] = None
            stat["new_episodes"] += 1
            stat["new_lengths"].append(length)
            counts["done"] += 1
            bar.update(1)
        else:
            entry["failed_seeds"].append(seed)
            stat["failed"] += 1
        entry["next_seed"] = seed + 1
        _note_seed(meta, seed)
        writer.write_extra(COLLECTION_META, meta)
        bar.set_postfix(task=task, success=f"{counts['done']}/{counts['attempts']}")
    if stat["new_episodes"] < need:
        bar.write(f"warning: {task}: only {stat['new_episodes']}/{need} successful episodes "
                  f"in {stat['attempts']} attempts (cap {cap})")


def _summary(out: Path, env: str, tasks: list[str], cameras: list[str], image_size: int, fps: int, writer,
             meta: dict, summary_tasks: dict, episodes: int, elapsed: float, steps_total: int) -> dict:
    """What `collect` returns: per-task counts, expert success rates, timing."""
    per_task = {}
    for task in tasks:
        entry, stat = meta["per_task"][task], summary_tasks.get(task, {})
        attempts = stat.get("attempts", 0)
        per_task[task] = {
            "episodes": len(entry["seeds"]),
            "new_episodes": stat.get("new_episodes", 0),
            "attempts": attempts,
            "failed": stat.get("failed", 0),
            "expert_success_rate": (stat.get("new_episodes", 0) / attempts) if attempts else None,
            "mean_length": float(np.mean(entry["lengths"])) if entry["lengths"] else None,
            "next_seed": entry["next_seed"],
            "complete": len(entry["seeds"]) >= int(episodes),
        }
    return {
        "out": str(out),
        "env": env,
        "tasks": tasks,
        "cameras": cameras,
        "image_size": int(image_size),
        "fps": fps,
        "total_episodes": writer.num_episodes,
        "total_frames": writer.num_frames,
        "per_task": per_task,
        "seconds": round(elapsed, 2),
        "env_steps": steps_total,
        "steps_per_s": round(steps_total / elapsed, 1) if elapsed > 0 else None,
    }


def _register_phrasings(writer, env: str, task: str, instruction: str) -> None:
    """Add ``instruction``'s training phrasings to meta/robodual_phrasings.json (before the task's
    first episode). A task string the file already names keeps its entry (a user may edit it)."""
    from robodual.data.lerobot.reader import PHRASINGS_META
    from robodual.envs.instructions import training_phrasings

    table = writer.read_extra(PHRASINGS_META) or {}
    if instruction in table:
        return
    try:
        found = training_phrasings(env, task)
    except (ValueError, KeyError):
        found = []
    table[instruction] = list(dict.fromkeys([instruction, *found]))
    writer.write_extra(PHRASINGS_META, table)


def _instruction(env: str, task: str) -> str | None:
    """The task's training instruction, from the simulator module's ``instruction_for``."""
    fn = getattr(env_module(env), "instruction_for", None)
    return fn(task) if fn is not None else None
