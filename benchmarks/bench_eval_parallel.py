"""Wall time of an evaluation with its episodes one after the other vs. several environments
stepped together with the policy batched across them (`robodual eval --num-envs`).

    python benchmarks/bench_eval_parallel.py [--policy RUN] [--episodes 8] [--num-envs 4] [--max-steps 60] [--threads 2]

The policy is a trained run's (`--policy`) or, by default, a cpu-preset specialist with random
weights (its output layers randomised so it moves) reading the instruction, on Meta-World
topview images of 64 px. Both variants evaluate the same task on the same seeds in this process
(serial first, then parallel; no videos) and must give the same per-episode steps and successes.
Prints JSON with each wall time and their ratio.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch


def random_cpu_specialist(image_size: int = 64):
    from robodual.common.text import shared_text_embedder
    from robodual.data.stats import NormStats
    from robodual.policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
    from robodual.specialist.configuration import preset

    torch.manual_seed(0)
    dim = shared_text_embedder(SpecialistPolicyConfig.text_encoder_path, SpecialistPolicyConfig.text_max_tokens).dim
    spec = preset("cpu", sensor_names=["observation.images.topview"], action_dim=4, proprio_dim=4, latent_dim=dim,
                  image_size=image_size, guidance_scale=1.0)
    stats = {"action": NormStats.identity(4), "observation.state": NormStats.identity(4)}
    policy = SpecialistPolicy(SpecialistPolicyConfig(spec, extra={"image_size": image_size}), stats).eval()
    with torch.no_grad():
        for p in policy.model.parameters():
            if p.abs().sum() == 0:
                p.normal_(0, 0.2)
    return policy


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=None, help="a training run or policy directory (default: random cpu preset)")
    ap.add_argument("--task", default="drawer-open")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from robodual.evaluation.rollout import evaluate

    if a.policy:
        from robodual.policies import from_pretrained

        policy = from_pretrained(a.policy)
    else:
        policy = random_cpu_specialist()
    kw = dict(env_name="metaworld", tasks=[a.task], episodes=a.episodes, max_steps=a.max_steps, videos=0,
              progress=False)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        evaluate(policy, out=tmp, **{**kw, "episodes": 1, "max_steps": 2})  # warm-up: text encoder, renderer
        for n in (1, a.num_envs):
            t0 = time.perf_counter()
            info = evaluate(policy, out=tmp, num_envs=n, **kw)
            runs[n] = (time.perf_counter() - t0, info)
    (ts, serial), (tp, par) = runs[1], runs[a.num_envs]
    same = [(e["steps"], e["success"]) for e in serial["per_episode"]] == \
           [(e["steps"], e["success"]) for e in par["per_episode"]]
    steps = sum(e["steps"] for e in serial["per_episode"])
    print(json.dumps({
        "policy": a.policy or "random cpu preset (64 px topview, text latents)",
        "task": a.task, "episodes": a.episodes, "max_steps": a.max_steps, "env_steps": steps,
        "threads": a.threads, "serial_s": round(ts, 2), f"num_envs_{a.num_envs}_s": round(tp, 2),
        "speedup": round(ts / tp, 3), "same_episodes": same,
        "pc_success": [serial["overall"]["pc_success"], par["overall"]["pc_success"]],
    }, indent=2))


if __name__ == "__main__":
    main()
