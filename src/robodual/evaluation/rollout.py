"""Policy rollouts in simulation and the `eval_info.json` they produce (LeRobot's key names).

eval_info.json: "per_episode" (task, seed, success, steps, sum_reward, instruction, video,
held_ticks: ticks the robot held position because the dual runtime's generalist output was
older than its staleness limit), "per_task" (pc_success, n_episodes, successes, ci95 = Wilson 95% interval [lo, hi] in
percent, avg_sum_reward, avg_steps, video_paths, and "per_instruction": {instruction: {n,
successes, pc_success, ci95}}), "overall" (pc_success, n_episodes, successes, ci95,
avg_sum_reward, eval_s), "env", "num_envs" (environments stepped together), "video" (camera,
size), "variations" (the scene variations of `envs.variations`, [] for none) with, when there are
any, "variation_ranges" (their stated ranges) and each per-episode record's "variation_params"
(what its seed drew), and, from `robodual eval`, "instructions" (the set or file used)
and "opposite" (see `evaluation.robustness`)."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..envs import IMAGE_KEY_PREFIX, env_module, make_env
from .vector import Controllers, Episode, run_episodes
from .video import video_frame, write_video

DEFAULT_EVAL_SEED_START = 100_000  # collection uses seeds from 0 upward


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    steps: int
    sum_reward: float
    instruction: str
    video: str | None = None
    held_ticks: int = 0  # ticks the policy raised a fault (stale generalist) and the robot held


def parse_seeds(spec: str | None, n: int) -> list[int]:
    """'A-B' (inclusive) or 'A,B,C'; default: n seeds from DEFAULT_EVAL_SEED_START."""
    if not spec:
        return list(range(DEFAULT_EVAL_SEED_START, DEFAULT_EVAL_SEED_START + n))
    try:
        if "-" in spec and "," not in spec:
            a, b = (int(x) for x in spec.split("-"))
            if b < a:
                raise ValueError
            return list(range(a, b + 1))
        return [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds must look like 'A-B' or 'A,B,C' with integers, got {spec!r}") from None


#: `--instructions` values that name an instruction set instead of a file.
INSTRUCTION_SETS = ("train", "heldout", "phrasings")


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95% by default) of a success rate of k in n, in percent; n = 0 gives
    (0, 100)."""
    k, n = int(k), int(n)
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 100.0
    p, z2 = k / n, z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    return 100.0 * max(0.0, center - half), 100.0 * min(1.0, center + half)


def instruction_set(spec: str, env: str, task: str) -> list[str]:
    """The instructions of one named set for `task`: "train" (the training instruction),
    "heldout" (the held-out paraphrases) or "phrasings" (the training phrasings)."""
    from ..envs.instructions import heldout_phrasings, training_phrasings

    if spec == "train":
        return training_phrasings(env, task)[:1]
    if spec == "phrasings":
        return training_phrasings(env, task)
    if spec == "heldout":
        texts = heldout_phrasings(env, task)
        if not texts:
            raise ValueError(f"--instructions heldout: {env} task {task!r} has no held-out paraphrases")
        return texts
    raise ValueError(f"--instructions: unknown instruction set {spec!r}; expected one of {INSTRUCTION_SETS} or a JSON file")


def load_instructions(path: str | Path | None, tasks: list[str], env: str | None = None) -> dict[str, list[str]]:
    """The instructions of each task, used one per episode in turn: episode i (seed i of the
    seed list) gets instruction i mod m, so each of m instructions gets about episodes/m episodes.

    `path`: None or "train" ({}: each task's training instruction, the env's), "heldout" (the
    held-out paraphrases), "phrasings" (the training phrasings), or a JSON file {task:
    [instruction, ...]} (a task it does not name keeps its training instruction)."""
    if path is None or path == "train":
        return {}
    if path in INSTRUCTION_SETS:
        if env is None:
            raise ValueError(f"--instructions {path}: the env is needed to look its instructions up")
        return {task: instruction_set(str(path), env, task) for task in tasks}
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--instructions {path}: cannot read a JSON object: {e}") from None
    if not isinstance(d, dict) or not all(
        isinstance(v, list) and v and all(isinstance(s, str) for s in v) for v in d.values()
    ):
        raise ValueError(f"--instructions {path}: expected a JSON object mapping task -> non-empty list of strings")
    unknown = set(d) - set(tasks)
    if unknown:
        raise ValueError(f"--instructions {path}: tasks {sorted(unknown)} are not being evaluated ({tasks})")
    return d


def policy_cameras(policy) -> list[str]:
    cams = []
    for key in policy.image_keys:
        if not key.startswith(IMAGE_KEY_PREFIX):
            raise ValueError(f"policy image key {key!r} is not a camera ('{IMAGE_KEY_PREFIX}<name>')")
        cams.append(key[len(IMAGE_KEY_PREFIX):])
    return cams


def check_compatible(policy, env) -> None:
    """The policy's action and proprio (when it uses any) dimensions must be the environment's."""
    if policy.action_dim != env.action_dim:
        raise ValueError(f"policy action_dim is {policy.action_dim} but {env.task} has action_dim {env.action_dim}")
    if policy.proprio_dim is not None and policy.proprio_dim != env.proprio_dim:
        raise ValueError(f"policy proprio_dim is {policy.proprio_dim} but {env.task} has proprio_dim {env.proprio_dim}")


@contextmanager
def task_envs(policy, env_name: str, task: str, n: int, *, seed: int, image_size: int | None = None,
              variations: list[str] | None = None):
    """`n` environments of `task`, made for `policy`'s cameras at `image_size` (None: the policy's)
    with the scene variations `variations` (None or []: none), and checked against its action and
    proprio dimensions; all are closed on leaving, whatever happens inside. What an evaluation of
    one task steps together (`vector.run_episodes`)."""
    cams, size = policy_cameras(policy), image_size or policy.image_size
    kw = {"variations": list(variations)} if variations else {}  # none: the env exactly as collection built it
    envs = []
    try:
        for _ in range(n):
            envs.append(make_env(env_name, task, seed=seed, cameras=cams, image_size=size, **kw))
        check_compatible(policy, envs[0])
        yield envs
    finally:
        for e in envs:
            e.close()


def episode_result(task: str, out) -> EpisodeResult:
    """The `EpisodeResult` of task `task` for an `evaluation.vector.EpisodeOutcome`."""
    ep = out.episode
    return EpisodeResult(task, ep.seed, out.success, out.steps, out.sum_reward, ep.instruction,
                         held_ticks=out.held_ticks)


def video_frames(policy, env_name: str, camera: str | None, size: int):
    """What a video frame is made of (`video.video_frame`): the env's viewing camera `camera`
    (None: its default) at `size`, beside the policy's first camera. Returns frame(env, obs)."""
    key = policy.image_keys[0] if policy.image_keys else None

    def frame(env, obs):
        view = env.render_view(camera or env.view_camera, size)
        return video_frame(view, None if key is None else obs[key], size)

    return frame


def evaluate(
    policy,
    *,
    env_name: str,
    tasks: list[str],
    episodes: int,
    out: str | Path,
    seeds: list[int] | None = None,
    instructions: dict[str, list[str]] | None = None,
    image_size: int | None = None,
    max_steps: int | None = None,
    videos: int = 1,
    progress: bool = True,
    extra: dict | None = None,
    num_envs: int = 1,
    video_size: int = 256,
    video_camera: str | None = None,
    variations: str | list[str] | None = None,
) -> dict:
    """Roll out `policy` for `episodes` episodes of each task and write `out/eval_info.json`.

    Episode i of a task runs seed `seeds[i]` with instruction i mod len(instructions[task]) (the
    env's training instruction for a task `instructions` does not name); its sampling noise is
    seeded with the same seed. `num_envs` environments per task run at once, the policy batched
    across them (`evaluation.vector`; 1: one after the other, the same results). The first
    `videos` episodes of each task are recorded to `videos/<task>_ep<i>_seed<seed>.mp4`: the
    env's viewing camera `video_camera` (None: the env's default) at `video_size` pixels beside
    the policy's view. `variations` (names of `envs.variations.VARIATIONS`, a list or a comma
    string): the scene variations every environment applies, drawn from each episode's seed; an
    unknown name, or one the env does not support, is refused before anything runs. A policy with
    a `summary()` (a runtime) adds its timing summary under "runtime"; `extra` is added as is."""
    from ..envs.variations import check_supported, describe, parse_variations

    names = parse_variations(variations)
    check_supported(env_name, names)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = seeds if seeds is not None else parse_seeds(None, episodes)
    if len(seeds) < episodes:
        raise ValueError(f"{episodes} episodes per task need at least {episodes} seeds, got {len(seeds)}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    policy_cameras(policy)  # a policy without cameras is refused before anything runs
    if videos and video_camera is not None:
        valid = list(getattr(env_module(env_name), "CAMERAS", [video_camera]))
        if video_camera not in valid:
            raise ValueError(f"--video-camera: {env_name} has no camera {video_camera!r}; valid cameras: {valid}")
    frame = video_frames(policy, env_name, video_camera, video_size) if videos else None
    results: list[EpisodeResult] = []
    drawn: list[dict] = []  # each result's variation_params
    view_cameras: list[str] = []
    t0 = time.perf_counter()
    bar = tqdm(total=episodes * len(tasks), desc="eval", disable=not progress, dynamic_ncols=True)
    ctl = Controllers(policy, min(num_envs, episodes))
    try:
        for task in tasks:
            with task_envs(policy, env_name, task, min(num_envs, episodes), seed=seeds[0], image_size=image_size,
                           variations=names) as envs:
                env = envs[0]
                if frame is not None:
                    view_cameras.append(video_camera or env.view_camera)
                texts = (instructions or {}).get(task) or [env.instruction]
                limit = max_steps or env.max_episode_steps
                todo = [Episode(i, seeds[i], texts[i % len(texts)], record=i < videos) for i in range(episodes)]
                done: list[int] = []
                paths: dict[int, str] = {}

                def finished(o, task=task, fps=env.fps):
                    if o.frames:  # written as soon as the episode ends; its frames are let go
                        name = f"{task}_ep{o.episode.index:03d}_seed{o.episode.seed}.mp4"
                        paths[o.episode.index] = str(write_video(out / "videos" / name, o.frames, fps).relative_to(out))
                        o.frames = []
                    done.append(int(o.success))
                    bar.update(1)
                    k = sum(r.success for r in results) + sum(done)
                    bar.set_postfix(task=task, success=f"{k}/{len(results) + len(done)}")

                for o in run_episodes(envs, ctl, todo, limit, frame=frame, on_done=finished):
                    res = episode_result(task, o)
                    res.video = paths.get(o.episode.index)
                    results.append(res)
                    drawn.append(o.variation_params)
        summary = ctl.summary()
    finally:
        ctl.close()
        bar.close()
    info = summarize(results, time.perf_counter() - t0)
    info["env"] = env_name
    info["num_envs"] = int(num_envs)
    info["variations"] = names
    if names:
        info["variation_ranges"] = describe(names)
        for rec, params in zip(info["per_episode"], drawn):
            rec["variation_params"] = params
    if videos:
        info["video"] = {"camera": (view_cameras or [video_camera])[0], "size": int(video_size),
                         "layout": "viewing camera | policy view (upscaled)"}
    if summary is not None:
        info["runtime"] = summary
    elif hasattr(policy, "summary"):
        info["runtime"] = policy.summary()
    info.update(extra or {})
    write_eval_info(out, info)
    return info


def write_eval_info(out: str | Path, info: dict) -> Path:
    """Write `out/eval_info.json` atomically."""
    from ..atomic import atomic_write_json

    path = Path(out) / "eval_info.json"
    atomic_write_json(info, path)
    return path


def success_stats(results: list[EpisodeResult]) -> dict:
    """n, successes, pc_success and the Wilson 95% interval ci95 [lo, hi] (percent) of `results`."""
    n, k = len(results), sum(bool(r.success) for r in results)
    lo, hi = wilson_interval(k, n)
    return {"n": n, "successes": k, "pc_success": 100.0 * k / n if n else 0.0, "ci95": [round(lo, 2), round(hi, 2)]}


def per_instruction(results: list[EpisodeResult]) -> dict[str, dict]:
    """success_stats of each instruction, in the order they were first used."""
    return {text: success_stats([r for r in results if r.instruction == text])
            for text in dict.fromkeys(r.instruction for r in results)}


def summarize(results: list[EpisodeResult], eval_s: float) -> dict:
    per_task: dict[str, dict] = {}
    for task in dict.fromkeys(r.task for r in results):
        rs = [r for r in results if r.task == task]
        st = success_stats(rs)
        per_task[task] = {
            "pc_success": st["pc_success"],
            "n_episodes": len(rs),
            "successes": st["successes"],
            "ci95": st["ci95"],
            "avg_sum_reward": float(np.mean([r.sum_reward for r in rs])),
            "avg_steps": float(np.mean([r.steps for r in rs])),
            "video_paths": [r.video for r in rs if r.video],
            "per_instruction": per_instruction(rs),
        }
    st = success_stats(results)
    return {
        "per_episode": [r.__dict__ for r in results],
        "per_task": per_task,
        "overall": {
            "pc_success": st["pc_success"],
            "n_episodes": len(results),
            "successes": st["successes"],
            "ci95": st["ci95"],
            "avg_sum_reward": float(np.mean([r.sum_reward for r in results])) if results else 0.0,
            "eval_s": round(eval_s, 1),
        },
    }
