"""The experiment file read by `robodual experiment run`: one TOML or YAML document parsed into
documented, self-validating dataclasses (errors name the field and what it must be).

Layout (TOML; YAML has the same keys)::

    [experiment]   name, threads, device
    [data]         env, tasks, cameras, image_size, episodes, sizes, subset_seed, seed_start
    [eval]         episodes, seed_start, max_steps, instructions, videos, runtime, control_hz
    [bench]        enabled, generalist, preset, seconds, ...
    [pretrain]     tasks, episodes, seed_start, max_episode_steps
    [[policy]]     name, kind, generalist, ablates, label, sizes, guidance_scale, guidance_interval, timestep_spacing,
                   staleness_limit, evaluate, train = {...}, pretrain = {...}

See `experiments/claims_metaworld.toml` for a full example.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

POLICY_KINDS = ("specialist", "generalist", "dual")
#: train-table keys the experiment sets itself (per step), never the user.
RESERVED_TRAIN_KEYS = ("dataset", "out", "generalist", "cache", "device", "threads")


#: PolicySpec's fields that are sampling options (`specialist.sampling.SamplingOptions`).
SAMPLING_FIELDS = ("guidance_scale", "guidance_interval", "timestep_spacing")


def _fail(where: str, name: str, expected: str, value: Any) -> None:
    raise ValueError(f"experiment config: {where}{name} must be {expected}, got {value!r}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _str_list(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, str) and x.strip() for x in v)


def _build(cls, raw: Any, where: str, **extra):
    """`cls(**raw)` with unknown keys refused by name."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        _fail("", where.rstrip(".") or cls.__name__, "a table of settings", raw)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"experiment config: unknown setting(s) {', '.join(where + u for u in unknown)}; "
                         f"expected some of {sorted(known - set(extra))}")
    missing = [f.name for f in fields(cls) if f.name not in raw and f.name not in extra
               and f.default is MISSING and f.default_factory is MISSING]
    if missing:
        raise ValueError(f"experiment config: {where}{missing[0]} is required")
    return cls(**raw, **extra)


@dataclass
class RunSettings:
    """How steps run (not part of any step's hash: a run moved to a GPU machine reuses what is done).

    Args:
        name: a title for the report.
        threads: torch CPU threads of each step (None: torch's default).
        device: auto, cpu or cuda, for training and evaluation (`--device` overrides it).
        num_envs: environments each evaluation steps together, the policy batched across them
            (`robodual eval --num-envs`; the same episodes as 1, up to float rounding).
    """

    name: str = "experiment"
    threads: int | None = None
    device: str = "auto"
    num_envs: int = 1

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name.strip()):
            _fail("experiment.", "name", "a non-empty string", self.name)
        if self.threads is not None and not (_is_int(self.threads) and self.threads > 0):
            _fail("experiment.", "threads", "an integer > 0", self.threads)
        if self.device not in ("auto", "cpu", "cuda"):
            _fail("experiment.", "device", "auto, cpu or cuda", self.device)
        if not (_is_int(self.num_envs) and self.num_envs > 0):
            _fail("experiment.", "num_envs", "an integer > 0", self.num_envs)


@dataclass
class DataSpec:
    """The demonstrations: collected once, then subsampled by episode.

    Args:
        env: the simulator (metaworld, aloha).
        tasks: task names (with or without -v3).
        cameras: cameras to record.
        image_size: rendered image side in pixels.
        episodes: successful expert episodes collected per task (at least the largest size).
        sizes: demonstrations per task to train on, e.g. [3, 10, 30]; each is a subset of the
            next larger one (the first n of one fixed permutation of each task's episodes).
        subset_seed: seed of that permutation.
        seed_start: first collection seed (evaluation seeds must not overlap collection's).
        max_episode_steps: expert episode horizon (None: the simulator's).
    """

    env: str = "metaworld"
    tasks: list[str] = field(default_factory=list)
    cameras: list[str] = field(default_factory=lambda: ["topview"])
    image_size: int = 64
    episodes: int = 30
    sizes: list[int] = field(default_factory=lambda: [30])
    subset_seed: int = 0
    seed_start: int = 0
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        w = "data."
        if not (isinstance(self.env, str) and self.env):
            _fail(w, "env", "a simulator name (metaworld, aloha)", self.env)
        if not _str_list(self.tasks):
            _fail(w, "tasks", "a non-empty list of task names", self.tasks)
        if not _str_list(self.cameras):
            _fail(w, "cameras", "a non-empty list of camera names", self.cameras)
        for name in ("image_size", "episodes"):
            v = getattr(self, name)
            if not (_is_int(v) and v > 0):
                _fail(w, name, "an integer > 0", v)
        for name in ("subset_seed", "seed_start"):
            v = getattr(self, name)
            if not (_is_int(v) and v >= 0):
                _fail(w, name, "an integer >= 0", v)
        if self.max_episode_steps is not None and not (_is_int(self.max_episode_steps) and self.max_episode_steps > 0):
            _fail(w, "max_episode_steps", "an integer > 0", self.max_episode_steps)
        if not (isinstance(self.sizes, list) and self.sizes and all(_is_int(s) and 0 < s <= self.episodes
                                                                    for s in self.sizes)):
            _fail(w, "sizes", f"a non-empty list of integers in [1, episodes={self.episodes}]", self.sizes)
        if len(set(self.sizes)) != len(self.sizes):
            _fail(w, "sizes", "a list without repeats", self.sizes)
        self.sizes = sorted(self.sizes)

    @property
    def largest(self) -> int:
        return self.sizes[-1]


@dataclass
class PretrainSpec:
    """The generalist's broad pretraining data ([pretrain]): demonstrations of many tasks, the
    stand-in for a VLA's pretraining, collected once with the target data's cameras and image
    size (the generalist reads the same views at fine-tuning and evaluation).

    Args:
        tasks: task names, or "mt10" / "mt50" (Meta-World's benchmark sets).
        episodes: successful expert episodes per task.
        seed_start: first collection seed (evaluation seeds from 100000 on stay unseen).
        max_episode_steps: expert episode horizon (None: the simulator's).
    """

    tasks: list[str] | str = "mt50"
    episodes: int = 10
    seed_start: int = 0
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        w = "pretrain."
        if not (isinstance(self.tasks, str) and self.tasks.strip()) and not _str_list(self.tasks):
            _fail(w, "tasks", 'a non-empty list of task names, or "mt10" / "mt50"', self.tasks)
        if not (_is_int(self.episodes) and self.episodes > 0):
            _fail(w, "episodes", "an integer > 0", self.episodes)
        if not (_is_int(self.seed_start) and self.seed_start >= 0):
            _fail(w, "seed_start", "an integer >= 0", self.seed_start)
        if self.max_episode_steps is not None and not (_is_int(self.max_episode_steps) and self.max_episode_steps > 0):
            _fail(w, "max_episode_steps", "an integer > 0", self.max_episode_steps)


@dataclass
class EvalSpec:
    """How every policy is evaluated (`robodual eval`'s settings).

    Args:
        episodes: episodes per task.
        seed_start: first evaluation seed (episode i of a task uses seed_start + i).
        max_steps: steps per episode (None: the simulator's).
        instructions: instruction sets: "train", "heldout", "phrasings" or a JSON file {task:
            [instruction, ...]} (relative to the config file). The first is evaluated at every data
            size; the others (paraphrase robustness) at the largest size, for the policies that
            are no ablation.
        videos: episodes per task recorded as video, at the largest data size with the first
            instruction set (the report shows the first of each policy x task).
        runtime: dual policies: "simulated" (asynchronous on simulated time) or "sync".
        control_hz: dual policies: the control rate of simulated time.
        generalist_latency: dual, simulated: a fixed generalist latency in seconds (None: measured).
        opposite: with the instruction sets after the first (the paraphrase sets), also run each
            shared-scene task's scene (drawer, door, window open/close) with its opposite task's
            instructions of that set, and report how often the policy did the scene's task instead
            (`robodual eval --opposite`); needs a task with an opposite in [data].tasks.
        scenes: the scenes evaluated: "clean" (the scene collection used) or scene variations
            (`robodual eval --variations`), a comma string of names (position, distractors,
            background, object-appearance, lighting, camera; docs/generalization.md). The first
            is evaluated everywhere; the others at the largest data size with the first
            instruction set, for every evaluated policy, paired with the first on the same seeds
            (the report's "Scene variations"). Not with opposite.
    """

    episodes: int = 20
    seed_start: int = 100_000
    max_steps: int | None = None
    instructions: list[str] = field(default_factory=lambda: ["train"])
    videos: int = 1
    runtime: str = "simulated"
    control_hz: float = 20.0
    generalist_latency: float | None = None
    opposite: bool = False
    scenes: list[str] = field(default_factory=lambda: ["clean"])

    def __post_init__(self) -> None:
        w = "eval."
        if not isinstance(self.opposite, bool):
            _fail(w, "opposite", "true or false", self.opposite)
        if not _str_list(self.scenes) or len(set(self.scenes)) != len(self.scenes):
            _fail(w, "scenes", 'distinct scene names: "clean" or comma lists of variations', self.scenes)
        from ..envs.variations import parse_variations

        canonical = []
        for scene in self.scenes:
            try:  # one spelling per scene ("Distractors, lighting" is "distractors,lighting")
                canonical.append("clean" if scene.strip() == "clean" else ",".join(parse_variations(scene)))
            except ValueError as e:
                raise ValueError(f"experiment config: {w}scenes: {e}") from None
        if len(set(canonical)) != len(canonical):
            _fail(w, "scenes", "distinct scenes", self.scenes)
        self.scenes = canonical
        if self.opposite and self.scenes != ["clean"]:
            raise ValueError("experiment config: eval.scenes and eval.opposite cannot be combined (the opposite-task "
                             "runs use the clean scene)")
        if not (_is_int(self.episodes) and self.episodes > 0):
            _fail(w, "episodes", "an integer > 0", self.episodes)
        if not (_is_int(self.seed_start) and self.seed_start >= 0):
            _fail(w, "seed_start", "an integer >= 0", self.seed_start)
        if self.max_steps is not None and not (_is_int(self.max_steps) and self.max_steps > 0):
            _fail(w, "max_steps", "an integer > 0", self.max_steps)
        if not _str_list(self.instructions) or len(set(self.instructions)) != len(self.instructions):
            _fail(w, "instructions", "a non-empty list of distinct instruction sets or JSON files", self.instructions)
        if not (_is_int(self.videos) and self.videos >= 0):
            _fail(w, "videos", "an integer >= 0", self.videos)
        if self.runtime not in ("simulated", "sync"):
            _fail(w, "runtime", "simulated or sync", self.runtime)
        if not (_is_num(self.control_hz) and self.control_hz > 0):
            _fail(w, "control_hz", "a number > 0", self.control_hz)
        if self.generalist_latency is not None and not (_is_num(self.generalist_latency) and self.generalist_latency >= 0):
            _fail(w, "generalist_latency", "a number >= 0 (seconds)", self.generalist_latency)

    @property
    def seeds(self) -> str:
        return f"{self.seed_start}-{self.seed_start + self.episodes - 1}"


@dataclass
class BenchSpec:
    """`robodual bench dual`: the control rate of the dual system against the generalist alone (C3).

    Args:
        enabled: run the benchmark.
        generalist: "timing" (the ~300M-parameter timing configuration, random weights) or
            "trained" (the generalist of the first dual policy, at the largest data size).
        preset: the specialist's preset (cpu or paper).
        seconds: duration of the dual run.
        generalist_threads: torch threads of the generalist worker.
        specialist_threads: torch threads of the control loop.
        threads_alone: torch threads of the specialist alone and of the generalist alone (None:
            generalist_threads + specialist_threads, the whole budget).
        generalist_only_steps: timed calls of the generalist alone.
    """

    enabled: bool = True
    generalist: str = "timing"
    preset: str = "cpu"
    seconds: float = 20.0
    generalist_threads: int = 1
    specialist_threads: int = 1
    threads_alone: int | None = None
    generalist_only_steps: int = 3

    def __post_init__(self) -> None:
        w = "bench."
        if not isinstance(self.enabled, bool):
            _fail(w, "enabled", "true or false", self.enabled)
        if self.generalist not in ("timing", "trained"):
            _fail(w, "generalist", "timing or trained", self.generalist)
        if self.preset not in ("cpu", "paper"):
            _fail(w, "preset", "cpu or paper", self.preset)
        if not (_is_num(self.seconds) and self.seconds > 0):
            _fail(w, "seconds", "a number > 0", self.seconds)
        for name in ("generalist_threads", "specialist_threads", "generalist_only_steps"):
            v = getattr(self, name)
            if not (_is_int(v) and v > 0):
                _fail(w, name, "an integer > 0", v)
        if self.threads_alone is not None and not (_is_int(self.threads_alone) and self.threads_alone > 0):
            _fail(w, "threads_alone", "an integer > 0", self.threads_alone)


@dataclass
class PolicySpec:
    """One policy to train and evaluate at each data size.

    Args:
        name: its name in the report (letters, digits, - and _).
        kind: specialist (specialist-only, instruction embedding), generalist (generalist-only)
            or dual (a specialist conditioned on a generalist policy of this file).
        generalist: dual: the name of the generalist policy whose run (at the same data size) it
            is conditioned on.
        ablates: an ablation: the name of the policy it is compared with in the ablation table.
        label: one line saying what it is (default: its name).
        sizes: data sizes to train it at (None: every size of [data]; each must be one of them).
        guidance_scale: evaluation-time classifier-free guidance scale (None: the checkpoint's);
            policies differing only in it share their training.
        guidance_interval: evaluation-time [low, high] noise levels guidance applies to
            (`SpecialistConfig.guidance_interval`; None: the checkpoint's); it shares the training.
        timestep_spacing: evaluation-time DDIM spacing, "linspace", "trailing" or "leading" (None:
            the checkpoint's); like guidance_scale, it shares the training.
        staleness_limit: dual: evaluation-time ticks after which a stale generalist makes the robot
            hold (None: the checkpoint's latency_max, what training covered).
        evaluate: false: train it only, as the generalist of dual policies, and skip its own
            evaluations (an experiment that measures the dual policies alone saves their time).
        train: the training budget and settings: fields of the trainer's config
            (`SpecialistTrainConfig` / `GeneralistTrainConfig`: steps, batch_size, lr, preset,
            latency_max, overrides = {model config fields}, ...); dataset, out, generalist, cache,
            init_from, device and threads are set by the experiment.
        pretrain: generalist: its training settings on the [pretrain] data (a
            `GeneralistTrainConfig` table, like train). Then `train` fine-tunes the pretrained
            generalist on each target data size (from its weights: backend, overrides and
            chunk_size stay the pretrained ones), or, left empty, the pretrained generalist is
            used as it is at every size.
    """

    name: str
    kind: str
    generalist: str | None = None
    ablates: str | None = None
    label: str | None = None
    sizes: list[int] | None = None
    guidance_scale: float | None = None
    guidance_interval: list[float] | None = None
    timestep_spacing: str | None = None
    staleness_limit: int | None = None
    evaluate: bool = True
    train: dict = field(default_factory=dict)
    pretrain: dict | None = None

    @property
    def sampling(self):
        """The evaluation's sampling options (`specialist.sampling.SamplingOptions`; None fields:
        the checkpoint's)."""
        from ..specialist.sampling import SamplingOptions

        gi = self.guidance_interval
        return SamplingOptions(guidance_scale=self.guidance_scale, timestep_spacing=self.timestep_spacing,
                               guidance_interval=None if gi is None else tuple(gi))

    def __post_init__(self) -> None:
        w = f"policy {self.name!r}: " if isinstance(self.name, str) else "policy: "
        if not (isinstance(self.name, str) and self.name and all(c.isalnum() or c in "-_" for c in self.name)):
            _fail(w, "name", "a non-empty name of letters, digits, - and _", self.name)
        if self.kind not in POLICY_KINDS:
            _fail(w, "kind", "specialist, generalist or dual", self.kind)
        if (self.kind == "dual") != (self.generalist is not None):
            _fail(w, "generalist", "the name of a generalist policy for a dual policy, and absent otherwise",
                  self.generalist)
        if self.sizes is not None and not (isinstance(self.sizes, list) and self.sizes
                                           and all(_is_int(s) and s > 0 for s in self.sizes)):
            _fail(w, "sizes", "a non-empty list of data sizes", self.sizes)
        # the specialist's sampling options, checked where they live (SamplingOptions)
        set_options = {k: getattr(self, k) for k in SAMPLING_FIELDS if getattr(self, k) is not None}
        if self.kind == "generalist" and set_options:
            name, value = next(iter(set_options.items()))
            _fail(w, name, "absent for a generalist policy (it has no specialist to sample)", value)
        try:
            self.sampling
        except ValueError as e:
            raise ValueError(f"experiment config: {w}{str(e).removeprefix('sampling options: ')}") from None
        if self.staleness_limit is not None and (self.kind != "dual" or not _is_int(self.staleness_limit)
                                                 or self.staleness_limit <= 0):
            _fail(w, "staleness_limit", "an integer > 0 ticks, for a dual policy", self.staleness_limit)
        if self.kind == "dual" and self.train.get("latency_max") == 0 and self.staleness_limit is None:
            # its default limit, 0, would hold every tick on an asynchronous runtime (the runtime refuses it)
            _fail(w, "staleness_limit", "set for a dual policy trained with latency_max = 0 (e.g. 8, k_g: the "
                  "generalist's outputs are at least 1 tick old on an asynchronous runtime)", self.staleness_limit)
        if not isinstance(self.evaluate, bool):
            _fail(w, "evaluate", "true or false", self.evaluate)
        if not isinstance(self.train, dict):
            _fail(w, "train", "a table of training settings", self.train)
        bad = sorted(set(self.train) & set(RESERVED_TRAIN_KEYS))
        if bad:
            _fail(w, f"train.{bad[0]}", "left out (the experiment sets it)", self.train[bad[0]])
        init = self.train.get("init_from")
        if init is not None and (self.kind != "generalist" or self.pretrain is not None or not isinstance(init, str)):
            _fail(w, "train.init_from", "a shipped generalist's name (e.g. 'tiny-mt50') or a generalist directory, "
                  "for a generalist policy without a pretrain table (which sets it itself)", init)
        if self.pretrain is not None:
            if self.kind != "generalist":
                _fail(w, "pretrain", "absent for a specialist or dual policy (only a generalist is pretrained)",
                      self.pretrain)
            if not isinstance(self.pretrain, dict):
                _fail(w, "pretrain", "a table of training settings", self.pretrain)
            bad = sorted(set(self.pretrain) & set(RESERVED_TRAIN_KEYS + ("init_from",)))
            if bad:
                _fail(w, f"pretrain.{bad[0]}", "left out (the experiment sets it)", self.pretrain[bad[0]])
            self.train_config("<dataset>", "<out>", table=self.pretrain)
        # every train field checked now, by the trainer's own config
        if self.finetunes or self.pretrain is None:
            self.train_config("<dataset>", "<out>", **({"init_from": "<pretrained>"} if self.finetunes else {}))

    @property
    def finetunes(self) -> bool:
        """A pretrained generalist that is fine-tuned on the target data (a non-empty train)."""
        return self.pretrain is not None and bool(self.train)

    def train_config(self, dataset: str, out: str, table: dict | None = None, **extra):
        """The trainer's config for this policy at one data size (table: the settings, default
        `train`; `pretrain` for the pretraining run)."""
        from ..training.config import GeneralistTrainConfig, SpecialistTrainConfig

        table = self.train if table is None else table
        what = "train" if table is self.train else "pretrain"
        cls = GeneralistTrainConfig if self.kind == "generalist" else SpecialistTrainConfig
        if self.kind == "dual":  # the experiment sets the generalist; checked as a dual config
            extra.setdefault("generalist", "<generalist>")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"experiment config: policy {self.name!r}: unknown {what} setting(s) {unknown} "
                             f"for {cls.__name__}")
        try:
            return cls(dataset=dataset, out=out, **table, **extra)
        except ValueError as e:
            raise ValueError(f"experiment config: policy {self.name!r}: {e}") from None
        except TypeError as e:
            raise ValueError(f"experiment config: policy {self.name!r}: train: {e}") from None


@dataclass
class ExperimentConfig:
    """A whole experiment: data, policies, evaluation and benchmark.

    Args:
        run: how steps run ([experiment]).
        data: the demonstrations ([data]).
        eval: the evaluation ([eval]).
        bench: the control-rate benchmark ([bench]).
        policies: the policies ([[policy]]), at least one.
        pretrain: the generalists' pretraining data ([pretrain]; None: no generalist is pretrained).
        source: the file it was read from (relative instruction files resolve against it).
    """

    run: RunSettings
    data: DataSpec
    eval: EvalSpec
    bench: BenchSpec
    policies: list[PolicySpec]
    source: str | None = None
    pretrain: PretrainSpec | None = None

    def __post_init__(self) -> None:
        if not self.policies:
            raise ValueError("experiment config: at least one [[policy]] is required")
        names = [p.name for p in self.policies]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            _fail("", "policy names", "distinct", dup)
        by = {p.name: p for p in self.policies}
        for p in self.policies:
            w = f"policy {p.name!r}: "
            if p.generalist is not None and (p.generalist not in by or by[p.generalist].kind != "generalist"):
                _fail(w, "generalist", f"the name of a generalist policy (one of "
                      f"{[q.name for q in self.policies if q.kind == 'generalist']})", p.generalist)
            if p.ablates is not None and (p.ablates not in by or p.ablates == p.name):
                _fail(w, "ablates", f"the name of another policy (one of {names})", p.ablates)
            if p.sizes is not None and not set(p.sizes) <= set(self.data.sizes):
                _fail(w, "sizes", f"a subset of data.sizes {self.data.sizes}", p.sizes)
            if p.generalist is not None and not set(self.sizes_of(p)) <= set(self.sizes_of(by[p.generalist])):
                _fail(w, "sizes", f"sizes its generalist {p.generalist!r} is trained at "
                      f"{self.sizes_of(by[p.generalist])}", self.sizes_of(p))
            if not p.evaluate and not any(q.generalist == p.name for q in self.policies):
                _fail(w, "evaluate", "true unless it is the generalist of a dual policy (else nothing uses it)",
                      p.evaluate)
            if p.pretrain is not None and self.pretrain is None:
                _fail(w, "pretrain", "absent without a [pretrain] section (the data it pretrains on)", p.pretrain)
        if self.eval.opposite:
            from ..evaluation.robustness import opposite_task

            if len(self.eval.instructions) < 2:
                _fail("eval.", "opposite", "false with one instruction set (it runs with the paraphrase sets)",
                      self.eval.opposite)
            if not any(opposite_task(self.data.env, t) for t in self.data.tasks):
                _fail("eval.", "opposite", f"false: none of data.tasks {self.data.tasks} shares its scene with an "
                      "opposite task", self.eval.opposite)
        if self.bench.enabled and self.bench.generalist == "trained" and not any(p.kind == "dual" for p in self.policies):
            _fail("bench.", "generalist", "timing when no policy is dual", self.bench.generalist)

    def sizes_of(self, p: PolicySpec) -> list[int]:
        return sorted(p.sizes) if p.sizes is not None else list(self.data.sizes)

    def instruction_file(self, spec: str) -> Path | None:
        """The JSON file an instruction-set entry names (None for a named set)."""
        from ..evaluation.rollout import INSTRUCTION_SETS

        if spec in INSTRUCTION_SETS:
            return None
        path = Path(spec)
        if not path.is_absolute() and self.source:
            path = Path(self.source).parent / path
        return path


def parse_config(raw: dict, source: str | None = None) -> ExperimentConfig:
    """An `ExperimentConfig` from the parsed document (a dict of tables)."""
    if not isinstance(raw, dict):
        raise ValueError("experiment config: the document must be a table of sections")
    sections = {"experiment", "data", "pretrain", "eval", "bench", "policy"}
    unknown = sorted(set(raw) - sections)
    if unknown:
        raise ValueError(f"experiment config: unknown section(s) {unknown}; expected some of {sorted(sections)}")
    policies = raw.get("policy")
    if not isinstance(policies, list) or not policies:
        raise ValueError("experiment config: at least one [[policy]] is required")
    cfg = ExperimentConfig(
        run=_build(RunSettings, raw.get("experiment"), "experiment."),
        data=_build(DataSpec, raw.get("data"), "data."),
        eval=_build(EvalSpec, raw.get("eval"), "eval."),
        bench=_build(BenchSpec, raw.get("bench"), "bench."),
        policies=[_build(PolicySpec, p, f"policy[{i}].") for i, p in enumerate(policies)],
        source=source,
        pretrain=None if raw.get("pretrain") is None else _build(PretrainSpec, raw.get("pretrain"), "pretrain."),
    )
    _check_seed_ranges(cfg)
    return cfg


def _check_seed_ranges(cfg: ExperimentConfig) -> None:
    """Evaluation seeds apart from every collection's first seeds (collection goes on past
    `episodes` only over failed attempts; evaluation checks the exact seeds again at run time)."""
    e = cfg.eval
    ev = (e.seed_start, e.seed_start + e.episodes - 1)
    spans = [("data", cfg.data.seed_start, cfg.data.episodes)]
    if cfg.pretrain is not None:
        spans.append(("pretrain", cfg.pretrain.seed_start, cfg.pretrain.episodes))
    for name, start, n in spans:
        lo, hi = start, start + n - 1
        if lo <= ev[1] and ev[0] <= hi:
            raise ValueError(f"experiment config: eval seeds {ev[0]}-{ev[1]} overlap the {name} collection seeds "
                             f"{lo}-{hi}; move eval.seed_start or {name}.seed_start")


def load_config(path: str | Path) -> ExperimentConfig:
    """Read a .toml (tomllib) or .yaml/.yml (PyYAML) experiment file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"experiment config {path} does not exist")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            raw = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            import yaml

            raw = yaml.safe_load(text)
        else:
            raise ValueError(f"experiment config {path}: expected a .toml, .yaml or .yml file")
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"experiment config {path}: not valid TOML: {e}") from None
    except Exception as e:  # yaml.YAMLError without importing yaml at module level
        if type(e).__module__.startswith("yaml"):
            raise ValueError(f"experiment config {path}: not valid YAML: {e}") from None
        raise
    return parse_config(raw, source=str(path.resolve()))
