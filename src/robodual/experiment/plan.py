"""The plan of an experiment: every step (collect, subset, train generalist, cache, train
specialist, evaluate, bench) once, each in a directory named by a hash of its inputs.

A step's hash covers its kind, its parameters as written, the values in effect once every default
is resolved (`resolved`: the trainer's and the model's configs, the evaluation's config, the
collector's defaults), the hashes of the steps it depends on and the step kind's format version;
so an unchanged step keeps its directory (and is skipped once done), while a changed setting or
a changed default gives it a new directory, and everything downstream of it too.
How a step runs (device, threads) is not an input: a run continued on another machine reuses
what is done. Policies that share a step (e.g. two evaluations of one training at guidance 1
and 3) share its directory.

Layout of an experiment directory::

    DIR/config.json          the experiment config as parsed
    DIR/plan.json            every step: kind, hash, directory, title, dependencies, labels; and
                             "only": the policies the last run was limited to (`Plan.select`; null:
                             all); the plan is still the whole config's
    DIR/steps/<kind>-<hash>/ step.json (inputs), what the step writes, done.json (the marker)
    DIR/results.json, DIR/report.html
"""

from __future__ import annotations

import hashlib
import inspect
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .config import ExperimentConfig, PolicySpec

#: Bump a kind's version when what its step writes changes: its directories (and all downstream) are
#: redone. Version 2: hashes cover the resolved values (`resolved`), no longer robodual's version.
STEP_VERSIONS = {"collect": 2, "subset": 2, "train_generalist": 2, "cache": 2, "train_specialist": 2,
                 "eval": 2, "bench": 2}
#: How a step runs, not what it computes: left out of the resolved values a hash covers, so that a
#: run continued on another machine (or with other paths, threads or environments) reuses it.
HOW_TO_RUN = frozenset({"dataset", "out", "policy", "generalist", "cache", "init_from", "device", "threads",
                        "num_envs", "logger", "frame_store", "frame_store_dir", "log_every", "save_every",
                        "keep_checkpoints", "progress", "resume", "inference", "video_size", "video_camera"})
#: Trainer fields added after results were first stored, at the value that computes what was
#: computed before they existed: left out of a hash at that value, so that adding one stales no
#: stored result; set to anything else, they count. (A field whose default changes is never here.)
NEUTRAL_ADDITIONS = {"first_step_weight": 1.0, "init_reset": None}
#: The same for model-config fields (the tiny generalist's auxiliary state head, off at 0).
NEUTRAL_MODEL_ADDITIONS = {"aux_state_dim": 0, "aux_state_weight": 1.0}
#: Steps that use the whole machine; the local executor runs one at a time.
HEAVY = {"collect", "train_generalist", "cache", "train_specialist", "eval", "bench"}
DONE_MARKER = "done.json"
STEP_FILE = "step.json"


def step_hash(kind: str, values: dict, dep_hashes: dict[str, str]) -> str:
    """A step's hash: its kind and that kind's format version, the values in effect, and the
    hashes of the steps it reads, by role."""
    return hashlib.sha256(json.dumps({
        "kind": kind, "version": STEP_VERSIONS.get(kind), "values": values, "deps": dict(sorted(dep_hashes.items())),
    }, sort_keys=True, default=str).encode()).hexdigest()


def _what(values: dict) -> dict:
    """`values` without the HOW_TO_RUN fields, as JSON values."""
    return json.loads(json.dumps({k: v for k, v in values.items() if k not in HOW_TO_RUN}, default=str))


def function_defaults(fn) -> dict:
    """The keyword defaults of `fn` that say what it computes (not HOW_TO_RUN)."""
    return _what({k: p.default for k, p in inspect.signature(fn).parameters.items()
                  if p.default is not inspect.Parameter.empty})


def init_fingerprint(init_from: str) -> str:
    """The fingerprint of the generalist a run fine-tunes from (a shipped name or a directory)."""
    from ..generalist.fingerprint import generalist_fingerprint
    from ..policies.pretrained import resolve_policy_dir

    try:
        return generalist_fingerprint(resolve_policy_dir(init_from))
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"experiment config: init_from {init_from!r}: {e}") from None


def resolved_eval(params: dict) -> dict:
    """The evaluation config an eval step runs with, every default resolved (an unset override,
    such as the guidance scale, is the checkpoint's, which the training step's hash covers)."""
    from ..evaluation.config import EvalConfig

    p = {k: v for k, v in params.items() if k != "instructions_file"}
    out = {}
    if "instructions_file" in params:
        p["instructions"] = "<file>"
        out["instructions_file"] = params["instructions_file"]  # its content is the input, not its name
    out["eval"] = _what(asdict(EvalConfig(policy="<policy>", out="<out>", **p)))
    return out


def _without_neutral(values: dict, neutral: dict) -> dict:
    """`values` without the fields that sit at their value in `neutral` (`NEUTRAL_ADDITIONS`,
    `NEUTRAL_MODEL_ADDITIONS`), so that adding such a field leaves existing hashes unchanged."""
    return {k: v for k, v in values.items() if not (k in neutral and v == neutral[k])}


def resolved_training(train, cameras: list[str], image_size: int, pretrained: bool = False) -> dict:
    """The values a training step runs with once every default is resolved: its trainer config
    and, for a run from scratch, the model config the trainer builds (with placeholder shapes;
    a fine-tuned generalist keeps its pretrained config, which the pretraining step's hash covers)."""
    from ..training.config import GeneralistTrainConfig

    values = _without_neutral(asdict(train), NEUTRAL_ADDITIONS)
    if values.get("overrides"):  # model fields stated at their neutral value count as unset
        values["overrides"] = _without_neutral(values["overrides"], NEUTRAL_MODEL_ADDITIONS)
    out = {"train": _what(values)}
    if pretrained:
        return out
    keys = [f"observation.images.{c}" for c in (train.cameras or cameras)]  # the run's own, else the data's
    if isinstance(train, GeneralistTrainConfig):
        from ..training.train_generalist import generalist_config

        model = _without_neutral(generalist_config(train, keys, action_dim=1, data_size=image_size).to_dict(),
                                 NEUTRAL_MODEL_ADDITIONS)
    else:
        from ..training.train_specialist import specialist_config

        model = specialist_config(train, keys, action_dim=1, proprio_dim=1, text_dim=1, data_size=image_size).to_dict()
    out["model"] = _what(model)
    return out


@dataclass
class Step:
    """One unit of work.

    Args:
        kind: one of STEP_VERSIONS.
        params: its inputs (JSON values); together with `deps` they define its hash.
        deps: the steps it reads from, by role (e.g. {"data": subset, "generalist": train}).
        title: one line for the progress display.
        units: its budget in the kind's work units (episodes, optimiser steps, frames, seconds),
            for the ETA.
        labels: what the report calls its results (policy, size, instruction set, ...).
    """

    kind: str
    params: dict
    deps: dict[str, "Step"] = field(default_factory=dict)
    title: str = ""
    units: float = 1.0
    labels: list[dict] = field(default_factory=list)
    resolved: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in STEP_VERSIONS:
            raise ValueError(f"step kind must be one of {sorted(STEP_VERSIONS)}, got {self.kind!r}")
        # the values in effect (the params as written where nothing resolves them): a row that
        # states a default has the hash of one that leaves it unset
        self.hash = step_hash(self.kind, self.resolved or self.params, {r: d.hash for r, d in self.deps.items()})

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.hash[:12]}"

    def directory(self, root: Path) -> Path:
        return Path(root) / "steps" / self.name

    def is_done(self, root: Path) -> bool:
        return (self.directory(root) / DONE_MARKER).is_file()

    def spec(self) -> dict:
        """What step.json holds: everything a runner needs, dependencies by directory name."""
        return {"kind": self.kind, "hash": self.hash, "params": self.params, "resolved": self.resolved,
                "title": self.title, "deps": {r: d.name for r, d in self.deps.items()}}


def read_done(step_dir: Path) -> dict | None:
    """The completion marker of a step directory (None: not done)."""
    p = Path(step_dir) / DONE_MARKER
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


class Plan:
    """Every step of an experiment, in an order where each follows its dependencies."""

    def __init__(self, cfg: ExperimentConfig):
        self.cfg = cfg
        self.steps: list[Step] = []
        self._by_hash: dict[str, Step] = {}
        self.only: list[str] | None = None  # `select`'s policy names (None: the whole plan)
        self._build()

    def select(self, names: list[str]) -> "Plan":
        """Keep only what the policies `names` need (the name "bench" stands for the benchmark):
        their training and evaluation steps and, transitively, every step those read from (a
        dual policy's generalist is trained, and evaluated only if it is named too). `NAME@N`
        keeps that policy's steps at data size N only (N one of its sizes). The steps kept are the
        full plan's, with the same hashes and directories, so a later run of the whole config
        reuses them (running a one-size copy of the config instead would change the evaluations'
        hashes: videos are recorded at the largest size only). Returns the plan itself."""
        by = {p.name: p for p in self.cfg.policies}
        valid = list(by) + (["bench"] if self.cfg.bench.enabled else [])
        names = [str(n).strip() for n in names if str(n).strip()]
        unknown = [n for n in names if n.partition("@")[0] not in valid]
        if not names or unknown:
            raise ValueError(f"experiment: --only must name policies of the config (or bench), comma-separated, each "
                             f"optionally NAME@SIZE; {'unknown: ' + ', '.join(unknown) if unknown else 'none given'}; "
                             f"valid: {', '.join(valid)}")
        chosen: dict[str, set[int] | None] = {}  # policy -> the sizes kept (None: all)
        for n in names:
            name, at, size = n.partition("@")
            if not at:
                chosen[name] = None
                continue
            sizes = self.cfg.sizes_of(by[name]) if name in by else []
            if not size.isdigit() or int(size) not in sizes:
                raise ValueError(f"experiment: --only {n}: the size after '@' must be one of {name}'s data sizes "
                                 f"{sizes}; got {size!r}")
            if name in chosen and chosen[name] is None:
                continue
            chosen.setdefault(name, set()).add(int(size))

        def wanted(s: Step) -> bool:
            for lab in s.labels:
                if lab.get("pretrain"):
                    continue  # pretraining is kept only as a dependency of what is chosen
                pol = lab.get("policy")
                if pol in chosen and (s.kind == "eval" or s.kind.startswith("train")) and (
                        chosen[pol] is None or lab.get("size") in chosen[pol]):
                    return True
                if lab.get("bench") and "bench" in chosen:
                    return True
            return False

        keep: set[str] = set()
        todo = [s for s in self.steps if wanted(s)]
        while todo:
            s = todo.pop()
            if s.hash not in keep:
                keep.add(s.hash)
                todo.extend(s.deps.values())
        self.steps = [s for s in self.steps if s.hash in keep]
        self.only = names
        return self

    def _add(self, step: Step, label: dict | None = None) -> Step:
        step = self._by_hash.setdefault(step.hash, step)
        if step not in self.steps:
            self.steps.append(step)
        if label is not None and label not in step.labels:
            step.labels.append(label)
        return step

    def _build(self) -> None:
        from ..envs.collect import collect as collect_fn
        from ..training.cache_generalist import cache_generalist

        cfg, d = self.cfg, self.cfg.data
        collect_defaults, cache_defaults = function_defaults(collect_fn), function_defaults(cache_generalist)
        params = {"env": d.env, "tasks": d.tasks, "cameras": d.cameras, "image_size": d.image_size,
                  "episodes": d.episodes, "seed_start": d.seed_start, "max_episode_steps": d.max_episode_steps}
        collect = self._add(Step("collect", params, title=f"collect {d.episodes} demos x {len(d.tasks)} tasks",
                                 units=d.episodes * len(d.tasks), resolved={**collect_defaults, **params}))
        subsets = {n: self._add(Step("subset", {"episodes": n, "seed": d.subset_seed}, {"data": collect},
                                     title=f"subset {n} demos/task", units=n * len(d.tasks)))
                   for n in d.sizes}
        trained: dict[tuple[str, int], Step] = {}
        caches: dict[tuple[str, int, str], Step] = {}
        pretrain_data = None
        if cfg.pretrain is not None and any(p.pretrain is not None for p in cfg.policies):
            from ..envs import resolve_tasks

            pt = cfg.pretrain
            tasks = resolve_tasks(d.env, pt.tasks if isinstance(pt.tasks, str) else ",".join(pt.tasks))
            params = {"env": d.env, "tasks": tasks, "cameras": d.cameras, "image_size": d.image_size,
                      "episodes": pt.episodes, "seed_start": pt.seed_start, "max_episode_steps": pt.max_episode_steps}
            pretrain_data = self._add(Step("collect", params,
                                           title=f"collect {pt.episodes} demos x {len(tasks)} tasks (pretraining)",
                                           units=pt.episodes * len(tasks), resolved={**collect_defaults, **params}))
        by_name = {p.name: p for p in cfg.policies}
        order = sorted(cfg.policies, key=lambda p: p.kind != "generalist")  # generalists first
        for p in order:
            for n in cfg.sizes_of(p):
                label = {"policy": p.name, "size": n}
                if p.pretrain is None:
                    train = p.train_config("<dataset>", "<out>")
                params = dict(p.train)  # the settings as written; the hash also covers them resolved
                if p.kind == "generalist" and p.pretrain is not None:
                    pre_cfg = p.train_config("<dataset>", "<out>", table=p.pretrain)
                    pre = self._add(Step("train_generalist", {"train": dict(p.pretrain)}, {"data": pretrain_data},
                                         title=f"pretrain generalist {p.name}", units=pre_cfg.steps,
                                         resolved=resolved_training(pre_cfg, d.cameras, d.image_size)),
                                    {"policy": p.name, "pretrain": True})
                    if not p.finetunes:  # the pretrained generalist as it is, at every size
                        trained[p.name, n] = self._add(pre, label)
                        continue
                    ft = p.train_config("<dataset>", "<out>", init_from="<pretrained>")
                    trained[p.name, n] = self._add(Step("train_generalist", {"train": params},
                                                        {"data": subsets[n], "init": pre},
                                                        title=f"fine-tune generalist {p.name} @ {n}", units=ft.steps,
                                                        resolved=resolved_training(ft, d.cameras, d.image_size,
                                                                                   pretrained=True)), label)
                    continue
                init = getattr(train, "init_from", None)
                resolved = resolved_training(train, d.cameras, d.image_size, pretrained=init is not None)
                if init is not None:  # fine-tuned from a shipped or saved generalist: its weights are an input
                    resolved["init"] = init_fingerprint(init)
                if p.kind == "generalist":
                    trained[p.name, n] = self._add(Step("train_generalist", {"train": params}, {"data": subsets[n]},
                                                        title=f"train generalist {p.name} @ {n}",
                                                        units=train.steps, resolved=resolved), label)
                    continue
                deps = {"data": subsets[n]}
                if p.kind == "dual":
                    g = trained[p.generalist, n]
                    # one record per training phrasing only where the policy draws phrasings
                    phrasings = "all" if train.instruction_augmentation else "task"
                    key = (p.generalist, n, phrasings)
                    cparams = {"batch_size": 32, "phrasings": phrasings}
                    cache = caches.get(key) or self._add(Step(
                        "cache", cparams, {"generalist": g, "data": subsets[n]},
                        title=f"cache generalist {p.generalist} @ {n} ({phrasings} phrasings)",
                        units=n * len(d.tasks), resolved={**cache_defaults, **cparams}))
                    caches[key] = cache
                    deps.update(generalist=g, cache=cache)
                trained[p.name, n] = self._add(Step("train_specialist", {"train": params}, deps,
                                                    title=f"train {p.kind} {p.name} @ {n}", units=train.steps,
                                                    resolved=resolved), label)
        for p in cfg.policies:
            if not p.evaluate:
                continue  # trained only, for the dual policies it conditions
            for n in cfg.sizes_of(p):
                scenes = cfg.eval.scenes
                for i, spec in enumerate(cfg.eval.instructions):
                    if i > 0 and (n != d.largest or p.ablates):
                        continue  # instruction robustness: the main policies at the largest data size
                    self._add(self._eval_step(p, n, spec, trained[p.name, n], scenes[0]),
                              {"policy": p.name, "size": n, "instructions": spec})
                if n == d.largest:  # scene variations: every evaluated policy, the first instruction set
                    spec = cfg.eval.instructions[0]
                    for scene in scenes[1:]:
                        self._add(self._eval_step(p, n, spec, trained[p.name, n], scene),
                                  {"policy": p.name, "size": n, "instructions": spec, "scene": scene})
        if cfg.bench.enabled:
            b = asdict(cfg.bench)
            del b["enabled"]
            deps = {}
            if cfg.bench.generalist == "trained":
                dual = next(p for p in cfg.policies if p.kind == "dual")
                deps = {"generalist": trained[dual.generalist, max(cfg.sizes_of(by_name[dual.generalist]))]}
            self._add(Step("bench", b, deps, title=f"bench dual ({cfg.bench.preset} specialist, "
                                                   f"{cfg.bench.generalist} generalist)",
                           units=cfg.bench.seconds), {"bench": True})

    def _eval_step(self, p: PolicySpec, n: int, spec: str, train: Step, scene: str = "clean") -> Step:
        cfg, e = self.cfg, self.cfg.eval
        # videos only where the report shows them: the largest size, the first instruction set
        videos = e.videos if n == cfg.data.largest and spec == e.instructions[0] and scene == e.scenes[0] else 0
        params = {"env": cfg.data.env, "tasks": ",".join(cfg.data.tasks), "episodes": e.episodes, "seeds": e.seeds,
                  "max_steps": e.max_steps, "videos": videos, "guidance_scale": p.guidance_scale}
        path = cfg.instruction_file(spec)
        if path is None:
            params["instructions"] = spec
        else:
            try:
                params["instructions_file"] = json.loads(path.read_text())  # its content is the input, not its name
            except (OSError, json.JSONDecodeError) as err:
                raise ValueError(f"experiment config: eval.instructions: cannot read the JSON file {path}: {err}") from None
        if p.kind == "dual":
            params.update(runtime=e.runtime, control_hz=e.control_hz, generalist_latency=e.generalist_latency)
        # evaluation-time overrides, set only when given: the other evaluations keep their hashes
        if p.timestep_spacing is not None:
            params["timestep_spacing"] = p.timestep_spacing
        if p.guidance_interval is not None:
            params["guidance_interval"] = [float(v) for v in p.guidance_interval]
        if p.staleness_limit is not None:
            params["staleness_limit"] = p.staleness_limit
        if e.opposite and spec != e.instructions[0]:
            params["opposite"] = True  # set only when on: the other evaluations keep their hashes
        if scene != "clean":
            params["variations"] = scene  # set only for a varied scene, as above
        resolved = resolved_eval(params)
        if "variations" not in params:  # the field's default (None) is left out: unchanged hashes
            resolved["eval"].pop("variations", None)
        where = spec if scene == "clean" else f"{spec}, {scene}"
        return Step("eval", params, {"policy": train}, title=f"eval {p.name} @ {n} ({where})",
                    units=e.episodes * len(cfg.data.tasks), resolved=resolved)

    def write(self, root: Path) -> None:
        """plan.json and config.json, and each pending step's step.json."""
        from ..atomic import atomic_write_json

        root = Path(root)
        for s in self.steps:
            sd = s.directory(root)
            sd.mkdir(parents=True, exist_ok=True)
            if not (sd / STEP_FILE).is_file():
                atomic_write_json(s.spec(), sd / STEP_FILE)
        atomic_write_json({"steps": [{**s.spec(), "dir": s.name, "labels": s.labels, "units": s.units}
                                     for s in self.steps], "only": self.only}, root / "plan.json")
        cfg = asdict(self.cfg)
        atomic_write_json(cfg, root / "config.json")
