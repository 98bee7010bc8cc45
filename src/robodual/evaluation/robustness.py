"""Does the policy follow what it is told, or what the scene suggests?

Meta-World has three pairs of tasks on one scene (the same model file), where the start state of
one task is the solved state of the other: drawer-open / drawer-close, door-open / door-close,
window-open / window-close.  A policy that keys on the scene instead of the words does the
scene's task whatever it is told.  Two measurements:

* :func:`opposite_task_rate`: each scene (say drawer-close: the drawer starts open) is run with
  the instructions of its *opposite* task ("open the drawer", or its held-out paraphrases); the
  episode counts when the scene's own success condition is met (the drawer got closed), i.e. the
  policy did the opposite of what it was told.  It is the env's own success check, so it costs
  what an evaluation episode costs.  (The opposite task's own success condition cannot serve on
  that scene: it holds at the start.)  Lower is better; a policy that ignores the instruction
  scores its success rate on the scene's task.
* :func:`instruction_motion_gap`: the same observations, two instructions: the mean distance
  between the first actions the policy chooses for each (freshly reset, same sampling noise), so
  only the instruction differs.  0 means the instruction is ignored.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm.auto import tqdm

from ..envs import make_env
from .rollout import (
    EpisodeResult,
    check_compatible,
    episode_result,
    instruction_set,
    parse_seeds,
    policy_cameras,
    success_stats,
    task_envs,
)
from .vector import Controllers, Episode, run_episodes

__all__ = ["SHARED_SCENE_PAIRS", "instruction_motion_gap", "opposite_task", "opposite_task_rate"]

#: env -> pairs of tasks that share one scene and undo each other.
SHARED_SCENE_PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "metaworld": (("drawer-open", "drawer-close"), ("door-open", "door-close"), ("window-open", "window-close")),
}


def opposite_task(env: str, task: str) -> str | None:
    """The task that shares `task`'s scene and undoes it (None: it has none)."""
    name = str(task).strip().removesuffix("-v3")
    for a, b in SHARED_SCENE_PAIRS.get(str(env).strip().lower(), ()):
        if name == a:
            return b
        if name == b:
            return a
    return None


def shared_scene_tasks(env: str) -> list[str]:
    return [t for pair in SHARED_SCENE_PAIRS.get(str(env).strip().lower(), ()) for t in pair]


def _texts(instructions: str | dict[str, list[str]], env: str, task: str) -> list[str]:
    if isinstance(instructions, dict):
        return list(instructions.get(task) or instruction_set("train", env, task))
    return instruction_set(instructions, env, task)


def opposite_task_rate(
    policy,
    *,
    env_name: str = "metaworld",
    tasks: list[str] | None = None,
    episodes: int = 10,
    seeds: list[int] | None = None,
    instructions: str | dict[str, list[str]] = "heldout",
    image_size: int | None = None,
    max_steps: int | None = None,
    num_envs: int = 1,
    progress: bool = False,
) -> dict:
    """Run each scene task of `tasks` (default: every task of a shared-scene pair; tasks without an
    opposite are skipped) for `episodes` episodes with its opposite task's instructions, one per
    episode in turn, and count the episodes where the scene's task succeeded anyway.

    `instructions`: "heldout" (the opposite task's held-out paraphrases), "train", "phrasings", or
    a dict {task: [instruction, ...]} (a task it does not name: its training instruction).
    `num_envs` environments per scene run at once, the policy batched across them, as in
    `rollout.evaluate` (1: one after the other, the same results).

    Returns {"instructions", "episodes", "per_scene": {scene task: {"instructed_task", "n",
    "opposite", "pc_opposite", "ci95", "per_instruction": {instruction: {"n", "opposite",
    "pc_opposite", "ci95"}}}}, "overall": {"n", "opposite", "pc_opposite", "ci95"}, "per_episode"}.
    "opposite" counts episodes in which the policy did the scene's task although told its
    opposite; ci95 is the Wilson 95% interval in percent."""
    scenes = [t for t in (tasks if tasks is not None else shared_scene_tasks(env_name))
              if opposite_task(env_name, t) is not None]
    seeds = seeds if seeds is not None else parse_seeds(None, episodes)
    if len(seeds) < episodes:
        raise ValueError(f"{episodes} episodes per task need at least {episodes} seeds, got {len(seeds)}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    policy_cameras(policy)  # a policy without cameras is refused before anything runs
    n = min(num_envs, episodes)
    results: list[EpisodeResult] = []
    per_scene: dict[str, dict] = {}
    bar = tqdm(total=episodes * len(scenes), desc="opposite", disable=not progress, dynamic_ncols=True)
    ctl = Controllers(policy, n)
    try:
        for scene in scenes:
            told = opposite_task(env_name, scene)
            texts = _texts(instructions, env_name, told)
            with task_envs(policy, env_name, scene, n, seed=seeds[0], image_size=image_size) as envs:
                limit = max_steps or envs[0].max_episode_steps
                todo = [Episode(i, seeds[i], texts[i % len(texts)], record=False) for i in range(episodes)]
                rs = [episode_result(scene, o) for o in
                      run_episodes(envs, ctl, todo, limit, on_done=lambda o: bar.update(1))]
            results += rs
            per_scene[scene] = {"instructed_task": told, **_opposite_stats(rs), "per_instruction": {
                text: _opposite_stats([r for r in rs if r.instruction == text]) for text in dict.fromkeys(texts)
                if any(r.instruction == text for r in rs)}}
    finally:
        ctl.close()
        bar.close()
    return {
        "instructions": instructions if isinstance(instructions, str) else "file",
        "episodes": int(episodes),
        "num_envs": int(num_envs),
        "per_scene": per_scene,
        "overall": _opposite_stats(results),
        "per_episode": [r.__dict__ for r in results],
    }


def _opposite_stats(results: list[EpisodeResult]) -> dict:
    st = success_stats(results)
    return {"n": st["n"], "opposite": st["successes"], "pc_opposite": st["pc_success"], "ci95": st["ci95"]}


def _first_action(policy, obs: dict, instruction: str, seed: int) -> np.ndarray:
    """The action a freshly reset policy picks on `obs`, with the sampling noise of `seed`."""
    dev = getattr(policy, "device", None)
    cuda = [dev] if isinstance(dev, torch.device) and dev.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        policy.reset()
        return np.asarray(policy.select_action(obs, instruction), dtype=np.float64)


def instruction_motion_gap(
    policy,
    *,
    env_name: str = "metaworld",
    task: str,
    instructions: tuple[str, str] | None = None,
    seeds: list[int] | None = None,
    steps: int = 10,
    image_size: int | None = None,
) -> dict:
    """Same observations, two instructions: how much does the chosen action change?

    For each seed the policy runs `steps` steps on `task`'s scene with the first instruction;
    on every observation of that rollout a freshly reset policy is asked for its action under
    each instruction with the same sampling noise, so only the instruction differs.
    `instructions` defaults to (the task's training instruction, its opposite task's).

    Returns {"task", "instructions", "n_observations", "gap" (mean L2 distance between the two
    actions), "action_norm" (mean L2 norm of the actions), "relative_gap" (gap / action_norm),
    "per_dim" (mean absolute difference per action dimension), "first_step_gap" (the gap on the
    reset observations alone)}."""
    if instructions is None:
        other = opposite_task(env_name, task)
        if other is None:
            raise ValueError(f"{env_name} task {task!r} has no opposite task; pass two instructions")
        instructions = (instruction_set("train", env_name, task)[0], instruction_set("train", env_name, other)[0])
    a_text, b_text = instructions
    seeds = seeds if seeds is not None else parse_seeds(None, 3)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = make_env(env_name, task, seed=seeds[0], cameras=policy_cameras(policy), image_size=image_size or policy.image_size)
    diffs, norms, first = [], [], []
    try:
        check_compatible(policy, env)
        for seed in seeds:
            policy.reset()
            obs = env.reset(seed=seed)
            observations = []
            for _ in range(steps):
                observations.append(obs)
                obs, _, terminated, truncated, _ = env.step(np.asarray(policy.select_action(obs, a_text), np.float32))
                if terminated or truncated:
                    break
            for j, o in enumerate(observations):
                noise_seed = int(seed) * 1000 + j
                a = _first_action(policy, o, a_text, noise_seed)
                b = _first_action(policy, o, b_text, noise_seed)
                diffs.append(a - b)
                norms += [np.linalg.norm(a), np.linalg.norm(b)]
                if j == 0:
                    first.append(float(np.linalg.norm(a - b)))
            policy.reset()
    finally:
        env.close()
    d = np.stack(diffs)
    gap, norm = float(np.linalg.norm(d, axis=1).mean()), float(np.mean(norms))
    return {
        "task": task,
        "instructions": [a_text, b_text],
        "n_observations": int(d.shape[0]),
        "gap": gap,
        "action_norm": norm,
        "relative_gap": gap / norm if norm > 0 else 0.0,
        "per_dim": np.abs(d).mean(axis=0).tolist(),
        "first_step_gap": float(np.mean(first)),
    }

