"""Why does classifier-free guidance help or hurt a specialist or dual policy? Offline, on unseen demos.

For every frame of a held-out dataset (e.g. expert episodes collected on evaluation seeds), the
specialist samples its action chunk from the same initial noise at several guidance scales
(0 = the unconditional branch alone, 1 = the conditional branch alone, 3 = the paper's scale) and
the script reports, per task and scale:

* ``mse``: mean squared error of the chunk against the expert's, in normalised action units
  (the [-1, 1] min-max range of the training data), over the valid steps;
* ``first_mse``: the same for the first action only (what temporal aggregation weighs most);
* ``saturated``: share of action entries at the edge of the [-1, 1] range (|a| >= 0.999): the
  sampler clips its clean-sample estimate there (`clip_sample`), so an extrapolation past the
  training range shows up as saturation (``expert_saturated``: the demonstrations' own share);
* ``opposite_mse``: for tasks with a shared-scene opposite (drawer-open / drawer-close, ...), the
  chunk's error against the expert's *when the opposite instruction is given* on the same frame,
  so ``mse(opposite instruction) - mse(own)`` measures how much the instruction steers the chunk;
* ``cond_uncond_gap``: mean |conditional - unconditional| chunk difference (what guidance
  amplifies by scale - 1);
* dual policies: the generalist runs on every frame (fresh, age 0) and its output conditions the
  specialist; ``generalist_mse`` is the error of its own discretized chunk (the steps it covers),
  and ``opposite_mse`` gives the generalist the opposite instruction.

Usage:
    python benchmarks/diagnose_guidance.py --policy RUN --dataset HELDOUT [--scales 0,1,2,3]
        [--max-frames-per-task 400] [--timestep-spacing leading] [--guidance-interval 0.9,1]
        [--threads 1] [--out FILE.json]
``--guidance-interval`` guides only the denoising steps whose noise level t / (T - 1) lies in it
(`SpecialistConfig.guidance_interval`; the others take the conditional branch), at every scale.
Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict

import numpy as np
import torch


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="a specialist-only or dual training run or policy directory")
    ap.add_argument("--dataset", required=True, help="a LeRobot dataset the policy was not trained on")
    ap.add_argument("--scales", default="0,1,2,3", help="guidance scales, comma list (0: unconditional)")
    ap.add_argument("--max-frames-per-task", type=int, default=400)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--timestep-spacing", default=None, choices=["trailing", "leading", "linspace"],
                    help="sample with this DDIM spacing instead of the checkpoint's")
    ap.add_argument("--guidance-interval", default=None, metavar="LOW,HIGH",
                    help="guide only the steps with t / (T - 1) in [LOW, HIGH] (default: the checkpoint's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from robodual.data import LeRobotDataset
    from robodual.data.sampler import ChunkSampler
    from robodual.evaluation.robustness import opposite_task
    from robodual.policies import from_pretrained
    from robodual.specialist.diffusion import sample
    from robodual.specialist.sampling import SamplingOptions

    loaded = from_pretrained(args.policy)
    if loaded.kind not in ("specialist", "dual"):
        sys.exit(f"diagnose_guidance: needs a specialist-only or dual policy, got a {loaded.kind} one")
    dual = loaded.kind == "dual"
    policy = loaded.specialist if dual else loaded  # the specialist samples; a dual's generalist conditions it
    try:
        interval = tuple(float(v) for v in args.guidance_interval.split(",")) if args.guidance_interval else None
        policy.set_sampling(SamplingOptions(timestep_spacing=args.timestep_spacing or None, guidance_interval=interval))
    except ValueError as e:
        sys.exit(f"diagnose_guidance: {e}")
    spec = policy.model.cfg  # the config sampling uses (the checkpoint's with these options)
    image_keys = list(loaded.image_keys)
    scales = [float(s) for s in args.scales.split(",")]
    ds = LeRobotDataset(args.dataset)
    keys = [*image_keys, policy.state_key, policy.config.action_key, "episode_index", "task_index"]
    cols = ds.load_columns(keys)
    sampler = ChunkSampler(cols, image_keys=image_keys, state_key=policy.state_key,
                           action_key=policy.config.action_key, chunk_size=spec.chunk_size)
    tasks = list(ds.tasks)
    task_of = np.asarray(cols["task_index"]).reshape(-1)
    instructions = _collection_instructions(ds)  # env task -> instruction
    by_instruction = {v: k for k, v in instructions.items()}
    rng = np.random.default_rng(args.seed)
    acc: dict[str, dict[float, dict[str, list[float]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    gaps: dict[str, list[float]] = defaultdict(list)
    gen_err: dict[str, list[float]] = defaultdict(list)  # dual: the generalist's own chunk
    expert_sat: dict[str, list[float]] = defaultdict(list)  # the demonstrations' own saturation
    astats = policy.stats[policy.config.action_key]

    def chunks(cond, noise, scale):
        return sample(policy.model, policy.scheduler, cond, noise=noise, guidance_scale=scale, inference="eager")

    def condition(state, images, instruction, n):
        if not dual:
            return policy.build_condition(state, images, [instruction] * n), None
        gimgs = {k: torch.as_tensor(images[k]) for k in loaded.generalist.config.image_keys}
        with torch.no_grad():
            out = loaded.generalist.generate(gimgs, [instruction] * n)
        return policy.build_condition(state, images, generalist=out, age=0), out

    for ti, task in enumerate(tasks):
        frames = np.flatnonzero(task_of == ti)
        if len(frames) > args.max_frames_per_task:
            frames = np.sort(rng.choice(frames, args.max_frames_per_task, replace=False))
        env_task = by_instruction.get(task)
        name = env_task or task
        opp = opposite_task("metaworld", env_task) if env_task else None
        opp_instr = instructions.get(opp) if opp else None
        for start in range(0, len(frames), args.batch):
            idx = frames[start:start + args.batch]
            b = sampler.gather(idx)
            state = torch.as_tensor(b["state"])
            images = {k: b[k] for k in image_keys}
            target = astats.normalize(torch.as_tensor(b["actions"]))
            mask = torch.as_tensor(b["action_mask"]).bool()
            expert_sat[name].append(float((target[mask].abs() >= 0.999).float().mean()))
            g = torch.Generator().manual_seed(args.seed + start)
            noise = torch.randn(len(idx), spec.chunk_size, spec.action_dim, generator=g)
            cond, gout = condition(state, images, task, len(idx))
            if gout is not None:
                ga = policy.generalist_actions_to_specialist(gout.actions)
                steps = min(ga.shape[1], spec.chunk_size)
                gerr = ((ga[:, :steps] - target[:, :steps]) ** 2).mean(-1)
                gen_err[name].append(float(gerr[mask[:, :steps]].mean()))
            out = {s: chunks(cond, noise, s) for s in scales}
            if 0.0 in out and 1.0 in out:
                gaps[name].append(float((out[1.0] - out[0.0]).abs().mean()))
            ocond = condition(state, images, opp_instr, len(idx))[0] if opp_instr else None
            for s, x in out.items():
                err = ((x - target) ** 2).mean(-1)
                a = acc[name][s]
                a["mse"].append(float(err[mask].mean()))
                a["first_mse"].append(float(err[:, 0].mean()))
                a["saturated"].append(float((x.abs() >= 0.999).float().mean()))
                if ocond is not None:
                    xo = chunks(ocond, noise, s)
                    a["opposite_mse"].append(float(((xo - target) ** 2).mean(-1)[mask].mean()))
        print(f"diagnose_guidance: {name}: {len(frames)} frames", file=sys.stderr)

    result = {
        "policy": str(args.policy), "kind": loaded.kind, "dataset": str(args.dataset), "scales": scales,
        "guided_conditions": list(spec.guided_conditions), "timestep_spacing": spec.timestep_spacing,
        "guidance_interval": list(spec.guidance_interval),
        "clip_sample": spec.clip_sample, "frames_per_task": args.max_frames_per_task,
        "per_task": {
            t: {
                **{f"scale_{s:g}": {k: round(float(np.mean(v)), 5) for k, v in per.items()} for s, per in by_scale.items()},
                **({"cond_uncond_gap": round(float(np.mean(gaps[t])), 5)} if gaps[t] else {}),
                **({"generalist_mse": round(float(np.mean(gen_err[t])), 5)} if gen_err[t] else {}),
                "expert_saturated": round(float(np.mean(expert_sat[t])), 5),
            }
            for t, by_scale in acc.items()
        },
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        from robodual.atomic import atomic_write_text

        atomic_write_text(args.out, text + "\n")
    return result


def _collection_instructions(ds) -> dict[str, str]:
    """env task name -> its instruction, from the dataset's collection record ({} if none)."""
    meta = ds.root / "meta" / "robodual_collection.json"
    return dict(json.loads(meta.read_text()).get("instructions") or {}) if meta.exists() else {}


if __name__ == "__main__":
    main()
