"""The `robodual` command: parses arguments and calls the library, nothing more.

The training and evaluation flags are generated from their config dataclasses
(`training.config`, `evaluation.config`): a field and its flag cannot drift apart.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from .config_args import add_config_args, config_from_args

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


class _Parser(argparse.ArgumentParser):
    """Errors as the rest of the CLI reports them: one usage line and one error line, exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"usage: {self.prog} [options]  ({self.prog} --help lists them)\n{self.prog}: error: {message}\n")


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def cmd_collect(a: argparse.Namespace) -> None:
    from ..envs import env_module, resolve_tasks
    from ..envs.collect import collect

    tasks = resolve_tasks(a.env, a.tasks)
    cameras = _csv(a.cameras) if a.cameras else list(env_module(a.env).DEFAULT_CAMERAS)
    summary = collect(
        a.env, tasks, a.episodes, image_size=a.image_size, cameras=cameras, out=a.out,
        seed_start=a.seed_start, resume=a.resume, use_videos=not a.images,
    )
    print(json.dumps(summary, indent=2, default=str))


def cmd_train_specialist(a: argparse.Namespace) -> None:
    from ..training.config import SpecialistTrainConfig
    from ..training.train_specialist import train_specialist

    final = train_specialist(config_from_args(SpecialistTrainConfig, a), resume=a.resume)
    print(f"policy saved to {final}")


def cmd_train_generalist(a: argparse.Namespace) -> None:
    from ..training.config import GeneralistTrainConfig
    from ..training.train_generalist import train_generalist

    final = train_generalist(config_from_args(GeneralistTrainConfig, a), resume=a.resume)
    print(f"generalist saved to {final}")


def cmd_cache_generalist(a: argparse.Namespace) -> None:
    from ..policies.generalist_policy import GeneralistPolicy
    from ..policies.pretrained import resolve_policy_dir
    from ..training.cache_generalist import cache_generalist, generalist_fingerprint

    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    from ..training.distributed import cleanup, init_distributed

    gdir = resolve_policy_dir(a.generalist)
    device = a.device
    dist_info = None
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # under torchrun: one slice of the frames per rank
        if device not in ("cpu", "cuda"):
            raise ValueError(f"--device under torchrun must be cpu or cuda (one GPU per rank), got {device!r}")
        dist_info = init_distributed(device)
        device = str(dist_info.device)
    try:
        generalist = GeneralistPolicy.from_pretrained(gdir, device=device).generalist
        summary = cache_generalist(generalist, generalist_fingerprint(gdir), a.dataset, a.out,
                                   batch_size=a.batch_size, phrasings=a.phrasings,
                                   progress=dist_info is None or dist_info.is_main)
    finally:
        cleanup()
    if dist_info is None or dist_info.is_main:
        print(json.dumps(summary, indent=2, default=str))


def cmd_eval(a: argparse.Namespace) -> None:
    from ..evaluation.config import EvalConfig, run_eval

    info = run_eval(config_from_args(EvalConfig, a))
    summary = {"per_task": {t: {k: v[k] for k in ("pc_success", "ci95", "successes", "n_episodes")}
                            for t, v in info["per_task"].items()}, "overall": info["overall"]}
    if "runtime" in info:
        summary["runtime"] = {k: info["runtime"][k] for k in ("mode", "age_ticks", "generalist_ms", "specialist_ms")}
    print(json.dumps(summary, indent=2))


def cmd_serve(a: argparse.Namespace) -> None:
    import logging

    from ..server.net import bind_socket, check_exposure

    for flag, v in (("--hello-timeout", a.hello_timeout), ("--keepalive", a.keepalive), ("--max-pending", a.max_pending),
                    ("--max-instruction-chars", a.max_instruction_chars)):
        if not v > 0:
            raise ValueError(f"{flag} must be > 0, got {v}")
    if a.idle_timeout < 0 or not a.state_margin >= 0:
        raise ValueError("--idle-timeout and --state-margin must be >= 0")
    # The address first: a bad or taken port, or an address not this machine's, fails before the policy loads.
    token = a.token or os.environ.get("ROBODUAL_TOKEN") or None
    check_exposure(a.host, token, a.insecure_no_token)
    sock = bind_socket(a.host, a.port)
    runtime = None
    try:
        import signal

        import torch

        from ..policies import from_pretrained
        from ..server.server import PolicyServer, PolicyStepper, ServerError

        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
        torch.set_num_threads(a.specialist_threads)
        policy = from_pretrained(a.policy, device=a.device)
        if policy.kind == "dual":
            from ..runtime import make_runtime

            runtime = make_runtime(policy, a.runtime, staleness_limit=a.staleness_limit,
                                   generalist_threads=a.generalist_threads, specialist_threads=a.specialist_threads,
                                   hang_timeout_s=a.hang_timeout, standby=a.standby)
            if a.runtime == "process":
                print("starting the generalist worker ...", flush=True)
                runtime.channel.wait_ready(600)
        stepper = PolicyStepper(policy, runtime, state_margin=a.state_margin,
                                max_instruction_chars=a.max_instruction_chars)
        stepper.warm_up()  # the robot's first tick should not load the text encoder or export the graph
        server = PolicyServer(stepper, host=a.host, token=token, sock=sock, hello_timeout_s=a.hello_timeout,
                              idle_timeout_s=a.idle_timeout or None, max_pending=a.max_pending,
                              max_auth_failures=a.max_auth_failures, lockout_s=a.lockout,
                              keepalive_s=a.keepalive, insecure_no_token=a.insecure_no_token)
        previous = signal.signal(signal.SIGTERM, lambda *_: server.shutdown())  # a clean stop, worker closed
        print(f"serving {a.policy} on {server.url} ({'token required' if token else 'no token'}); Ctrl-C stops",
              flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        except ServerError as e:
            print(f"robodual: error: {e}", file=sys.stderr)
            raise SystemExit(1) from None
        finally:
            signal.signal(signal.SIGTERM, previous)
    finally:
        sock.close()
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

    res = bench_specialist(a.preset, threads=a.threads, image_size=a.image_size, inference=a.inference,
                           baseline=a.baseline)
    print(json.dumps(res, indent=2 if not a.json else None))


def cmd_bench_generalist(a: argparse.Namespace) -> None:
    from ..evaluation.bench import bench_generalist

    res = bench_generalist(a.generalist, threads=a.threads)
    print(json.dumps(res, indent=2 if not a.json else None))


def cmd_quickstart(a: argparse.Namespace) -> None:
    from ..quickstart import run_quickstart

    out = a.out or ("runs/quickstart-specialist" if a.specialist_only else "runs/quickstart")
    run_quickstart(out, threads=a.threads, fast=a.fast, specialist_only=a.specialist_only,
                   generalist=a.generalist, generalist_steps=a.generalist_steps)


def cmd_pretrain_generalist(a: argparse.Namespace) -> None:
    from dataclasses import replace

    from ..pretrain import DEFAULT_ROOT, RECIPES, RESUME_ROOT, export_resume_state, run_pretrain

    plan = RECIPES[a.recipe]
    if a.steps is not None:
        plan = replace(plan, steps=a.steps)
    out = a.out or str(DEFAULT_ROOT / plan.name)
    if a.export_resume is not None:
        to = a.export_resume or str(RESUME_ROOT / plan.name)
        print(f"resume state exported to {export_resume_state(out, to)}")
        return
    resume_from = a.resume_from or (RESUME_ROOT / plan.name if (RESUME_ROOT / plan.name).is_dir() else None)
    stages = ("survey", "collect", "train", "evaluate", "ship")
    summary = run_pretrain(out, plan, threads=a.threads, stages=stages[: stages.index(a.until) + 1],
                           resume_from=resume_from)
    print(json.dumps({k: summary.get(k) for k in ("tasks", "left_out", "times_s", "policy", "eval")}, indent=2))


def cmd_export(a: argparse.Namespace) -> None:
    from ..policies.export import artefact_summary, export_checkpoint, read_instructions

    instructions = read_instructions(a.instructions) if a.instructions else None
    out = export_checkpoint(a.policy, a.out, format=a.format, instructions=instructions,
                            latent_tokens=a.latent_tokens, exporter=a.exporter)
    print(json.dumps(artefact_summary(out), indent=2))


def cmd_experiment_run(a: argparse.Namespace) -> None:
    from ..experiment import load_config, run_experiment
    from ..experiment.executor import StepFailed, make_executor

    if a.threads is not None and a.threads < 1:
        raise ValueError(f"--threads must be an integer > 0, got {a.threads}")
    if a.num_envs is not None and a.num_envs < 1:
        raise ValueError(f"--num-envs must be an integer > 0, got {a.num_envs}")
    cfg = load_config(a.config)
    options = json.loads(a.executor_options) if a.executor_options else {}
    if not isinstance(options, dict):
        raise ValueError("--executor-options must be a JSON object")
    executor = make_executor(a.executor, folder=os.path.join(a.out, "submitit"), **options)
    try:
        res = run_experiment(cfg, a.out, executor, device=a.device, threads=a.threads, report=not a.no_report,
                             num_envs=a.num_envs, only=a.only.split(",") if a.only is not None else None,
                             results=None if a.no_results else (a.results or "default"))
    except StepFailed as e:
        print(f"robodual: error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    print(json.dumps({"ran": len(res["ran"]), "skipped": len(res["skipped"]), "restored": len(res["restored"]),
                      "report": res.get("report")}))


def cmd_experiment_report(a: argparse.Namespace) -> None:
    from ..experiment.report import write_report

    if a.config:  # that config's plan over the directory's steps and the config's result store
        from ..experiment import load_config
        from ..experiment.plan import Plan
        from ..experiment.runner import note_stale
        from ..experiment.store import ResultStore, default_store

        cfg = load_config(a.config)
        plan = Plan(cfg)
        store_root = a.results or default_store(cfg.source)
        store = ResultStore(store_root)
        if not os.path.isdir(os.path.join(a.dir, "steps")) and not store.entries():
            raise FileNotFoundError(f"{a.dir} is not an experiment directory (no steps/) and the result store "
                                    f"{store_root} holds no results: run robodual experiment run first")
        plan.write(a.dir)
        restored = store.restore(plan, a.dir)
        note_stale(store, plan, a.dir)
        if restored:
            print(f"{len(restored)} result(s) from the result store {store_root}")
    print(f"report written to {write_report(a.dir)}")


def _add_quickstart(sub) -> None:
    """`robodual quickstart`."""
    q = sub.add_parser("quickstart", help="collect Meta-World demos, train the generalist and the dual specialist on "
                                          "CPU, evaluate the dual policy")
    q.add_argument("--out", default=None,
                   help="output directory (default: runs/quickstart, with --specialist-only runs/quickstart-specialist)")
    q.add_argument("--threads", type=int, default=None)
    q.add_argument("--fast", action="store_true", help="a tiny smoke-test version (minutes, no learning expected)")
    q.add_argument("--generalist", default=None, metavar="NAME|DIR",
                   help="fine-tune this pretrained generalist (a shipped name such as tiny-mt50-aux, or a generalist "
                        "directory) instead of training one from scratch ('scratch', the default)")
    q.add_argument("--generalist-steps", type=int, default=None,
                   help="the generalist's training steps (default 3000) or, with --generalist NAME, fine-tuning steps "
                        "(default 1000, at lr 3e-4)")
    q.add_argument("--specialist-only", action="store_true",
                   help="no generalist: train and evaluate the specialist alone (about half the time)")
    q.set_defaults(fn=cmd_quickstart)


def _add_pretrain(sub) -> None:
    """`robodual pretrain`."""
    from ..pretrain import DEFAULT_RECIPE, RECIPES

    pr = sub.add_parser("pretrain", help="pretrain a generalist to ship (the recipes of tiny-mt50 and tiny-mt50-aux)")
    prsub = pr.add_subparsers(dest="what", required=True, parser_class=_Parser)
    pg = prsub.add_parser("generalist", help="survey the Meta-World experts, collect every task but the held-out "
                                             "ones from several cameras, train the tiny generalist, evaluate it")
    pg.add_argument("--recipe", choices=list(RECIPES), default=DEFAULT_RECIPE,
                    help="the recipe, named after the generalist it ships (robodual.pretrain.RECIPES): tiny-mt50, "
                         "the first; tiny-mt50-aux, with an auxiliary head that regresses the arm's state, so that it reads its images")
    pg.add_argument("--out", default=None, help="the recipe's directory (default: ~/.cache/robodual/pretrain/<name>, "
                                                "outside the work tree); every stage resumes there")
    pg.add_argument("--threads", type=int, default=None)
    pg.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the recipe's)")
    pg.add_argument("--until", choices=["survey", "collect", "train", "evaluate", "ship"], default="ship",
                    help="the last stage to run (ship: write the weights and the model card into the package)")
    pg.add_argument("--resume-from", default=None,
                    help="an exported resume state to seed a fresh --out (default: pretraining/<name> of the "
                         "repository, where one is committed)")
    pg.add_argument("--export-resume", nargs="?", const="", default=None, metavar="DIR",
                    help="instead of running: export the newest resumable checkpoint of --out to DIR "
                         "(default: pretraining/<name> of the repository, replaced)")
    pg.set_defaults(fn=cmd_pretrain_generalist)


def _add_collect(sub) -> None:
    """`robodual collect`."""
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


def _add_train(sub) -> None:
    """`robodual train`."""
    from ..training.config import GeneralistTrainConfig, SpecialistTrainConfig

    t = sub.add_parser("train", help="train a model")
    tsub = t.add_subparsers(dest="what", required=True, parser_class=_Parser)
    ts = tsub.add_parser("specialist", help="train the DiT specialist")
    add_config_args(ts, SpecialistTrainConfig, rename={"overrides": "set"},
                    choices={"preset": ["paper", "cpu"], "logger": ["tensorboard", "wandb", "none"],
                             "device": ["auto", "cpu", "cuda"], "mixed_precision": ["auto", "bf16", "no"]})
    ts.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    ts.set_defaults(fn=cmd_train_specialist)

    tg = tsub.add_parser("generalist", help="train the VLA generalist (next-token loss on action tokens)")
    add_config_args(tg, GeneralistTrainConfig, rename={"overrides": "set", "model_path": "model"},
                    choices={"backend": ["tiny", "hf"], "logger": ["tensorboard", "wandb", "none"],
                             "device": ["auto", "cpu", "cuda"], "mixed_precision": ["auto", "bf16", "no"]})
    tg.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    tg.set_defaults(fn=cmd_train_generalist)


def _add_cache(sub) -> None:
    """`robodual cache`."""
    ca = sub.add_parser("cache", help="precompute model outputs")
    casub = ca.add_subparsers(dest="what", required=True, parser_class=_Parser)
    cg = casub.add_parser("generalist", help="run the generalist once over every dataset frame (and training phrasing) and "
                                                  "store its outputs; under torchrun each rank computes a slice")
    cg.add_argument("--generalist", required=True, help="a generalist training run or policy directory")
    cg.add_argument("--dataset", required=True)
    cg.add_argument("--out", required=True)
    cg.add_argument("--batch-size", type=int, default=32)
    cg.add_argument("--device", default="cpu")
    cg.add_argument("--threads", type=int, default=None)
    cg.add_argument("--phrasings", choices=["all", "task"], default="all",
                    help="records per frame: one per training phrasing of its task (all: what training with "
                         "instruction augmentation draws from; compute and disk times the phrasings) or the "
                         "task string only (task)")
    cg.set_defaults(fn=cmd_cache_generalist)


def _add_serve(sub) -> None:
    """`robodual serve`."""
    sv = sub.add_parser("serve", help="serve a policy to a robot over a websocket (msgpack messages)")
    sv.add_argument("--policy", required=True, help="a training run or policy directory")
    sv.add_argument("--host", default="127.0.0.1", help="interface to bind (default: localhost only)")
    sv.add_argument("--port", type=int, default=8000, help="TCP port (0: a free one, printed when serving)")
    sv.add_argument("--token", default=None, help="shared token clients must send (default: $ROBODUAL_TOKEN)")
    sv.add_argument("--insecure-no-token", action="store_true",
                    help="allow a --host other than loopback without a token (anyone who reaches it drives the robot)")
    sv.add_argument("--hello-timeout", type=float, default=10.0,
                    help="seconds a new connection has to authenticate (say hello) before it is closed (default 10)")
    sv.add_argument("--idle-timeout", type=float, default=60.0,
                    help="seconds without a request after which a robot's session is closed, freeing the policy "
                         "for the next robot (default 60; 0: never)")
    sv.add_argument("--keepalive", type=float, default=20.0,
                    help="seconds between the server's pings; a client that has not answered one within this "
                         "long is disconnected (default 20)")
    sv.add_argument("--max-auth-failures", type=int, default=5,
                    help="wrong tokens from one address within --lockout seconds that lock it out")
    sv.add_argument("--lockout", type=float, default=60.0, help="seconds an address is locked out for")
    sv.add_argument("--max-pending", type=int, default=16,
                    help="unauthenticated connections held at once; one more closes the oldest (default 16)")
    sv.add_argument("--max-instruction-chars", type=int, default=1000,
                    help="longest instruction accepted (default 1000 characters)")
    sv.add_argument("--state-margin", type=float, default=1.0,
                    help="states must lie in the policy's training [min, max] widened by this many times its range "
                         "on each side (default 1; inf: only finite float32 values)")
    sv.add_argument("--runtime", choices=["process", "sync"], default="process",
                    help="dual policies: the generalist in a worker process (default) or the blocking loop")
    sv.add_argument("--generalist-threads", type=int, default=1, help="torch threads of the generalist worker")
    sv.add_argument("--specialist-threads", type=int, default=1, help="torch threads of the control loop")
    sv.add_argument("--staleness-limit", type=int, default=None, help="ticks (default: the checkpoint's latency_max, what training covered)")
    sv.add_argument("--hang-timeout", type=float, default=30.0, help="seconds before a silent worker is restarted")
    sv.add_argument("--standby", action="store_true",
                    help="keep a second generalist worker loaded to take over at once after a fault (2x memory)")
    sv.add_argument("--device", default="cpu")
    sv.set_defaults(fn=cmd_serve)


def _add_eval(sub) -> None:
    """`robodual eval`."""
    from ..evaluation.config import EvalConfig
    from ..specialist.configuration import TIMESTEP_SPACINGS

    e = sub.add_parser("eval", help="roll out a policy in simulation")
    add_config_args(e, EvalConfig, choices={"runtime": ["simulated", "sync"],
                                            "inference": ["auto", "ort", "fast", "eager"],
                                            "timestep_spacing": list(TIMESTEP_SPACINGS)})
    e.set_defaults(fn=cmd_eval)


def _add_bench(sub) -> None:
    """`robodual bench`."""
    b = sub.add_parser("bench", help="measure speed")
    bsub = b.add_subparsers(dest="what", required=True, parser_class=_Parser)
    bs = bsub.add_parser("specialist", help="latency of one control step at batch 1")
    bs.add_argument("--preset", choices=["paper", "cpu"], default="paper")
    bs.add_argument("--image-size", type=int, default=None)
    bs.add_argument("--threads", type=int, default=None)
    bs.add_argument("--inference", choices=["auto", "fast", "eager", "ort"], default="auto",
                    help="the policy's inference path for the timed step")
    bs.add_argument("--baseline", action="store_true", help="also time inference='eager' in the same run")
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


def _add_export(sub) -> None:
    """`robodual export`."""
    ex = sub.add_parser("export", help="write a self-contained specialist artefact for deployment (ONNX)")
    ex.add_argument("--policy", required=True, help="a specialist or dual training run or policy directory")
    ex.add_argument("--out", required=True, help="the artefact directory (replaced atomically)")
    ex.add_argument("--format", choices=["onnx"], default="onnx")
    ex.add_argument("--instructions", default=None,
                    help="specialist-only: a JSON list of the instructions whose text latents the artefact holds "
                         "(default: the training dataset's tasks); others are refused at run time")
    ex.add_argument("--latent-tokens", type=int, default=None,
                    help="dual: the generalist latent length of the graph (default: measured from a tiny generalist)")
    ex.add_argument("--exporter", choices=["dynamo", "torchscript"], default="dynamo",
                    help="torch.onnx exporter (torchscript: the legacy tracer, faster to export)")
    ex.set_defaults(fn=cmd_export)


def _add_experiment(sub) -> None:
    """`robodual experiment`."""
    xp = sub.add_parser("experiment", help="run a whole experiment from one config file, and report it")
    xsub = xp.add_subparsers(dest="what", required=True, parser_class=_Parser)
    xr = xsub.add_parser("run", help="run every step of CONFIG not yet done (hash-addressed, resumable), then report")
    xr.add_argument("config", help="a .toml or .yaml experiment file (see experiments/)")
    xr.add_argument("--out", required=True, help="the experiment directory (steps/, results.json, report.html)")
    xr.add_argument("--executor", choices=["local", "inline", "submitit"], default="local",
                    help="local: a process per step, one at a time (default); inline: in this process; "
                         "submitit: a cluster job per step")
    xr.add_argument("--executor-options", default=None,
                    help='submitit: JSON of its parameters, e.g. \'{"slurm_partition": "gpu", "timeout_min": 600}\'')
    xr.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None, help="overrides experiment.device")
    xr.add_argument("--threads", type=int, default=None, help="torch threads per step (overrides experiment.threads)")
    xr.add_argument("--num-envs", type=int, default=None,
                    help="environments each evaluation steps together (overrides experiment.num_envs)")
    xr.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    xr.add_argument("--results", default=None, metavar="DIR",
                    help="the result store: finished evaluations are kept there (small, to commit) and reused by "
                         "hash (default: results/<config name>/ beside the config file)")
    xr.add_argument("--no-results", action="store_true", help="use no result store")
    xr.add_argument("--only", default=None, metavar="NAME[@SIZE],...",
                    help="run only what these policies (or bench) need (NAME@SIZE: at that data size only): their "
                         "training, evaluation and the steps those read from, in the whole config's step directories "
                         "(a later full run reuses them)")
    xr.set_defaults(fn=cmd_experiment_run)
    xrep = xsub.add_parser("report", help="write DIR/results.json and DIR/report.html from the finished steps "
                                          "(with --config, also from the config's committed result store)")
    xrep.add_argument("dir", help="an experiment directory (with --config, any directory: the report is then "
                                  "rebuilt from the result store alone on a machine that ran nothing)")
    xrep.add_argument("--config", default=None,
                      help="report this config's policies (default: the last config run in DIR); configs run "
                           "into one DIR share their common steps")
    xrep.add_argument("--results", default=None, metavar="DIR",
                      help="with --config: the result store (default: results/<config name>/ beside the config)")
    xrep.set_defaults(fn=cmd_experiment_report)


def build_parser() -> argparse.ArgumentParser:
    """The `robodual` command: one subcommand per `_add_*` function."""
    p = _Parser(prog="robodual", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_quickstart(sub)
    _add_pretrain(sub)
    _add_collect(sub)
    _add_train(sub)
    _add_cache(sub)
    _add_serve(sub)
    _add_eval(sub)
    _add_bench(sub)
    _add_export(sub)
    _add_experiment(sub)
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
