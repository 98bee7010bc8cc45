"""The `robodual` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def cmd_collect(a: argparse.Namespace) -> None:
    from ..envs import resolve_tasks
    from ..envs.collect import collect

    from ..envs import env_module

    tasks = resolve_tasks(a.env, a.tasks)
    cameras = _csv(a.cameras) if a.cameras else list(env_module(a.env).DEFAULT_CAMERAS)
    summary = collect(
        a.env, tasks, a.episodes, image_size=a.image_size, cameras=cameras, out=a.out,
        seed_start=a.seed_start, resume=a.resume, use_videos=not a.images,
    )
    print(json.dumps(summary, indent=2, default=str))


def _train_config(a: argparse.Namespace, **kw):
    from ..training.config import TrainConfig

    try:
        overrides = json.loads(a.set) if a.set else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"--set must be a JSON object: {e}") from None
    return TrainConfig(
        dataset=a.dataset, out=a.out, steps=a.steps, batch_size=a.batch_size, lr=a.lr,
        seed=a.seed, save_every=a.save_every, logger=a.logger, device=a.device,
        cameras=_csv(a.cameras) if a.cameras else None, image_size=a.image_size, overrides=overrides, **kw,
    )


def cmd_train_specialist(a: argparse.Namespace) -> None:
    from ..training.train_specialist import train_specialist

    tc = _train_config(a, preset=a.preset, generalist=a.generalist, cache=a.cache, latency_max=a.latency_max)
    final = train_specialist(tc, resume=a.resume, threads=a.threads)
    print(f"policy saved to {final}")


def cmd_train_generalist(a: argparse.Namespace) -> None:
    from ..training.train_generalist import train_generalist

    tc = _train_config(a, backend=a.backend, model_path=a.model, lora_rank=a.lora_rank, chunk_size=a.chunk_size,
                       ema_decay=a.ema_decay)
    final = train_generalist(tc, resume=a.resume, threads=a.threads)
    print(f"generalist saved to {final}")


def cmd_cache_generalist(a: argparse.Namespace) -> None:
    from ..policies.base import resolve_policy_dir
    from ..policies.generalist_policy import GeneralistPolicy
    from ..training.cache_generalist import cache_generalist, generalist_fingerprint

    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    gdir = resolve_policy_dir(a.generalist)
    generalist = GeneralistPolicy.from_pretrained(gdir, device=a.device).generalist
    summary = cache_generalist(generalist, generalist_fingerprint(gdir), a.dataset, a.out, batch_size=a.batch_size)
    print(json.dumps(summary, indent=2, default=str))


def cmd_eval(a: argparse.Namespace) -> None:
    from ..envs import resolve_tasks
    from ..evaluation.rollout import evaluate, load_instructions, parse_seeds
    from ..policies import from_pretrained

    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    policy = from_pretrained(a.policy, device=a.device)
    specialist = getattr(policy, "specialist", policy)  # a dual policy's specialist, or the policy
    if a.guidance_scale is not None:
        if not hasattr(specialist, "config") or not hasattr(specialist.config, "specialist"):
            raise ValueError("--guidance-scale applies to policies with a specialist")
        specialist.config.specialist.guidance_scale = a.guidance_scale
    if a.replan_every is not None:
        if not hasattr(policy, "replan_every"):
            raise ValueError("--replan-every applies to generalist-only policies")
        policy.replan_every = a.replan_every
    dual_flags = (a.generalist_latency, a.staleness_limit, a.generalist_every)
    if not hasattr(policy, "generalist_path"):
        if a.runtime is not None or any(f is not None for f in dual_flags):
            raise ValueError("--runtime, --generalist-latency, --staleness-limit and --generalist-every apply to dual policies")
    else:
        from ..runtime import RuntimePolicy, make_runtime

        mode = a.runtime or "simulated"
        if mode == "process":
            raise ValueError("--runtime: evaluation in simulation uses 'simulated' (real latencies on simulated "
                             "time) or 'sync'; 'process' is for robots (robodual serve) and bench dual")
        policy = RuntimePolicy(policy, make_runtime(
            policy, mode, control_hz=a.control_hz, staleness_limit=a.staleness_limit,
            generalist_every=a.generalist_every, generalist_latency_s=a.generalist_latency,
        ), mode)
    tasks = resolve_tasks(a.env, a.tasks)
    info = evaluate(
        policy, env_name=a.env, tasks=tasks, episodes=a.episodes, out=a.out,
        seeds=parse_seeds(a.seeds, a.episodes), instructions=load_instructions(a.instructions, tasks),
        max_steps=a.max_steps, videos=a.videos,
    )
    summary = {"per_task": {t: v["pc_success"] for t, v in info["per_task"].items()}, "overall": info["overall"]}
    if "runtime" in info:
        summary["runtime"] = {k: info["runtime"][k] for k in ("mode", "age_ticks", "generalist_ms", "specialist_ms")}
    print(json.dumps(summary, indent=2))


def cmd_serve(a: argparse.Namespace) -> None:
    from ..policies import from_pretrained
    from ..server.server import PolicyServer, PolicyStepper

    import torch

    torch.set_num_threads(a.specialist_threads)
    policy = from_pretrained(a.policy, device=a.device)
    runtime = None
    if hasattr(policy, "generalist_path"):
        from ..runtime import make_runtime

        runtime = make_runtime(policy, a.runtime, staleness_limit=a.staleness_limit,
                               generalist_threads=a.generalist_threads, specialist_threads=a.specialist_threads,
                               hang_timeout_s=a.hang_timeout, standby=a.standby)
        if a.runtime == "process":
            print("starting the generalist worker ...", flush=True)
            runtime.channel.wait_ready(600)
    token = a.token or os.environ.get("ROBODUAL_TOKEN") or None
    server = PolicyServer(PolicyStepper(policy, runtime), host=a.host, port=a.port, token=token)
    server.start()
    print(f"serving {a.policy} on {server.url} ({'token required' if token else 'no token'}); Ctrl-C stops",
          flush=True)
    try:
        server._thread.join()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        if runtime is not None:
            runtime.close()


def cmd_bench_dual(a: argparse.Namespace) -> None:
    from ..evaluation.bench_dual import bench_dual

    res = bench_dual(generalist=a.generalist, specialist_preset=a.preset, seconds=a.seconds,
                     generalist_threads=a.generalist_threads, specialist_threads=a.specialist_threads,
                     generalist_only_steps=a.generalist_only_steps)
    print(json.dumps(res, indent=2 if not a.json else None))


def cmd_bench_specialist(a: argparse.Namespace) -> None:
    from ..evaluation.bench import bench_specialist

    res = bench_specialist(a.preset, threads=a.threads, image_size=a.image_size)
    print(json.dumps(res, indent=2 if not a.json else None))


def cmd_bench_generalist(a: argparse.Namespace) -> None:
    from ..evaluation.bench import bench_generalist

    res = bench_generalist(a.generalist, threads=a.threads)
    print(json.dumps(res, indent=2 if not a.json else None))


def cmd_quickstart(a: argparse.Namespace) -> None:
    from ..quickstart import run_quickstart

    run_quickstart(a.out, threads=a.threads, fast=a.fast)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="robodual", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("quickstart", help="collect Meta-World demos, train a specialist on CPU, evaluate it")
    q.add_argument("--out", default="runs/quickstart")
    q.add_argument("--threads", type=int, default=None)
    q.add_argument("--fast", action="store_true", help="a tiny smoke-test version (minutes, no learning expected)")
    q.set_defaults(fn=cmd_quickstart)

    c = sub.add_parser("collect", help="record scripted-expert demonstrations as a LeRobot v3.0 dataset")
    c.add_argument("--env", default="metaworld")
    c.add_argument("--tasks", required=True, help="comma list of task names, or mt10 / mt50")
    c.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    c.add_argument("--image-size", type=int, default=64)
    c.add_argument("--cameras", default=None,
                   help="comma list, e.g. topview,corner (default: the env's, metaworld topview, aloha top)")
    c.add_argument("--out", required=True)
    c.add_argument("--seed-start", type=int, default=0)
    c.add_argument("--resume", action="store_true", help="continue an interrupted collection in --out")
    c.add_argument("--images", action="store_true", help="store frames as PNG images instead of mp4 video")
    c.set_defaults(fn=cmd_collect)

    t = sub.add_parser("train", help="train a model")
    tsub = t.add_subparsers(dest="what", required=True)
    ts = tsub.add_parser("specialist", help="train the DiT specialist")
    ts.add_argument("--dataset", required=True)
    ts.add_argument("--preset", choices=["paper", "cpu"], default="cpu")
    ts.add_argument("--steps", type=int, default=10_000)
    ts.add_argument("--batch-size", type=int, default=64)
    ts.add_argument("--lr", type=float, default=1e-4)
    ts.add_argument("--out", required=True)
    ts.add_argument("--resume", action="store_true")
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--save-every", type=int, default=1000)
    ts.add_argument("--cameras", default=None, help="subset of the dataset's cameras (default: all)")
    ts.add_argument("--image-size", type=int, default=None)
    ts.add_argument("--logger", choices=["tensorboard", "wandb", "none"], default="tensorboard")
    ts.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    ts.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ts.add_argument("--set", default=None, help='JSON of specialist config overrides, e.g. \'{"guidance_scale": 1.0}\'')
    ts.add_argument("--generalist", default=None,
                    help="dual system: condition on this trained generalist (run or policy directory)")
    ts.add_argument("--cache", default=None,
                    help="the generalist's outputs on --dataset (robodual cache generalist); without it the "
                         "generalist runs on the fly (slow)")
    ts.add_argument("--latency-max", type=int, default=None,
                    help="latency-aware augmentation: largest offset tau in ticks (default k_g; 0 = off)")
    ts.set_defaults(fn=cmd_train_specialist)

    tg = tsub.add_parser("generalist", help="train the VLA generalist (next-token loss on action tokens)")
    tg.add_argument("--dataset", required=True)
    tg.add_argument("--backend", choices=["tiny", "hf"], default="tiny")
    tg.add_argument("--model", default=None, help="hf backend: local directory of the base VLM")
    tg.add_argument("--lora-rank", type=int, default=None, help="hf backend: LoRA rank (paper: 32; 0 = frozen)")
    tg.add_argument("--chunk-size", type=int, default=None, help="k_g, actions per generated chunk (default 8)")
    tg.add_argument("--steps", type=int, default=10_000)
    tg.add_argument("--batch-size", type=int, default=32)
    tg.add_argument("--lr", type=float, default=1e-3, help="tiny backend default; the paper's hf rate is 2e-5")
    tg.add_argument("--ema-decay", type=float, default=0.0, help="0 = no EMA")
    tg.add_argument("--out", required=True)
    tg.add_argument("--resume", action="store_true")
    tg.add_argument("--seed", type=int, default=0)
    tg.add_argument("--save-every", type=int, default=1000)
    tg.add_argument("--cameras", default=None)
    tg.add_argument("--image-size", type=int, default=None)
    tg.add_argument("--logger", choices=["tensorboard", "wandb", "none"], default="tensorboard")
    tg.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    tg.add_argument("--threads", type=int, default=None)
    tg.add_argument("--set", default=None, help="JSON of generalist config overrides, e.g. '{\"grad_accum\": 4}'")
    tg.set_defaults(fn=cmd_train_generalist)

    ca = sub.add_parser("cache", help="precompute model outputs")
    casub = ca.add_subparsers(dest="what", required=True)
    cg = casub.add_parser("generalist", help="run the generalist once over every dataset frame and store its outputs")
    cg.add_argument("--generalist", required=True, help="a generalist training run or policy directory")
    cg.add_argument("--dataset", required=True)
    cg.add_argument("--out", required=True)
    cg.add_argument("--batch-size", type=int, default=32)
    cg.add_argument("--device", default="cpu")
    cg.add_argument("--threads", type=int, default=None)
    cg.set_defaults(fn=cmd_cache_generalist)

    sv = sub.add_parser("serve", help="serve a policy to a robot over a websocket (msgpack messages)")
    sv.add_argument("--policy", required=True, help="a training run or policy directory")
    sv.add_argument("--host", default="127.0.0.1", help="interface to bind (default: localhost only)")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--token", default=None, help="shared token clients must send (default: $ROBODUAL_TOKEN)")
    sv.add_argument("--runtime", choices=["process", "sync"], default="process",
                    help="dual policies: the generalist in a worker process (default) or the blocking loop")
    sv.add_argument("--generalist-threads", type=int, default=1, help="torch threads of the generalist worker")
    sv.add_argument("--specialist-threads", type=int, default=1, help="torch threads of the control loop")
    sv.add_argument("--staleness-limit", type=int, default=None, help="ticks (default 4 k_g)")
    sv.add_argument("--hang-timeout", type=float, default=30.0, help="seconds before a silent worker is restarted")
    sv.add_argument("--standby", action="store_true",
                    help="keep a second generalist worker loaded to take over at once after a fault (2x memory)")
    sv.add_argument("--device", default="cpu")
    sv.set_defaults(fn=cmd_serve)

    e = sub.add_parser("eval", help="roll out a policy in simulation")
    e.add_argument("--policy", required=True, help="a training run or policy directory")
    e.add_argument("--env", default="metaworld")
    e.add_argument("--tasks", required=True)
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--out", required=True)
    e.add_argument("--seeds", default=None, help="'A-B' or 'A,B,C' (default: seeds collection never uses)")
    e.add_argument("--instructions", default=None, help="JSON file: task -> list of instructions")
    e.add_argument("--max-steps", type=int, default=None)
    e.add_argument("--videos", type=int, default=1, help="episodes per task to record")
    e.add_argument("--guidance-scale", type=float, default=None, help="override the policy's guidance scale")
    e.add_argument("--replan-every", type=int, default=None,
                   help="generalist-only: execute this many actions of each chunk (1 = re-plan every step)")
    e.add_argument("--runtime", choices=["simulated", "sync"], default=None,
                   help="dual policies: 'simulated' (default): the generalist asynchronous on simulated time, its "
                        "outputs arriving after their measured latency; 'sync': the paper's blocking loop")
    e.add_argument("--control-hz", type=float, default=20.0, help="dual policies: control rate of simulated time")
    e.add_argument("--generalist-latency", type=float, default=None,
                   help="dual, simulated: a fixed generalist latency in seconds instead of the measured one "
                        "(e.g. a 7B VLA's)")
    e.add_argument("--staleness-limit", type=int, default=None,
                   help="dual: ticks after which a stale generalist makes the robot hold (default 4 k_g)")
    e.add_argument("--generalist-every", type=int, default=None, help="dual, sync: ticks between generalist calls")
    e.add_argument("--device", default="cpu")
    e.add_argument("--threads", type=int, default=None)
    e.set_defaults(fn=cmd_eval)

    b = sub.add_parser("bench", help="measure speed")
    bsub = b.add_subparsers(dest="what", required=True)
    bs = bsub.add_parser("specialist", help="latency of one control step at batch 1")
    bs.add_argument("--preset", choices=["paper", "cpu"], default="paper")
    bs.add_argument("--image-size", type=int, default=None)
    bs.add_argument("--threads", type=int, default=None)
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(fn=cmd_bench_specialist)
    bg = bsub.add_parser("generalist", help="time to decode one action chunk at batch 1")
    bg.add_argument("--generalist", default=None, help="a trained generalist (default: a random tiny one)")
    bg.add_argument("--threads", type=int, default=None)
    bg.add_argument("--json", action="store_true")
    bg.set_defaults(fn=cmd_bench_generalist)
    bd = bsub.add_parser("dual", help="control rate of the dual system vs the generalist alone")
    bd.add_argument("--generalist", default=None,
                    help="a trained generalist (default: a ~300M-parameter timing configuration, random weights)")
    bd.add_argument("--preset", choices=["paper", "cpu"], default="cpu", help="the specialist's preset")
    bd.add_argument("--seconds", type=float, default=20.0, help="duration of the dual run")
    bd.add_argument("--generalist-threads", type=int, default=1)
    bd.add_argument("--specialist-threads", type=int, default=1)
    bd.add_argument("--generalist-only-steps", type=int, default=3)
    bd.add_argument("--json", action="store_true", help="one line of JSON")
    bd.set_defaults(fn=cmd_bench_dual)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError, NotADirectoryError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"robodual: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("robodual: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
