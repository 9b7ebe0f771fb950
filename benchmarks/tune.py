"""Tune a preset's flags with Optuna: each trial runs N seeds of one or more presets with the
flags it samples, as a sweep on reproduce.py's backends (`--workers` at a time here, or a Ray
cluster), and is judged by the IQM over seeds of the final evaluation return.

    python benchmarks/tune.py --study lunar --presets ppo:lunarlander-fast --seeds 3 --trials 24 \\
        --space learning-rate=log:1e-4:3e-3 num-minibatches=cat:4,8,16 ent-coef=float:0:0.02 \\
        --extra='--total-timesteps 300000'
    python benchmarks/tune.py --study lunar --report      # the best trial so far, as a command line and a preset

- The study is stored in SQLite, <runs-root>/tune/<study>/study.db (or --storage), and its trials'
  runs beside it, trial-<n>/<script>/<preset>/seed-<k>/: each trial a sweep, so TensorBoard's
  HParams dashboard (`tensorboard --logdir runs/tune/<study>`) shows its runs side by side.
  Running the same command again continues the study until --trials trials have finished: the
  finished ones are kept, and a trial that a kill, Ctrl-C or SIGTERM cut off goes on with the
  flags it had, each run resumed from its last checkpoint (a run with none starts again).
- The space: `FLAG=int:LOW:HIGH[:STEP]`, `FLAG=float:LOW:HIGH`, `FLAG=log:LOW:HIGH` (log-uniform)
  or `FLAG=cat:A,B,...` for any flag of the script (booleans as cat:true,false), on the command
  line or one per line in --space-file (# starts a comment). A flag the script lacks, an empty
  range or a bound or value the script refuses stops the tuner in one line before any run.
- Seeds: a trial runs seeds --first-seed.. (1001 on), so that the settings it finds can be
  confirmed by reproduce.py on seeds 1-5, which tuning never saw.
- The objective: the IQM over seeds of each run's final evaluation (--objective eval; its mean
  over --eval-episodes deterministic episodes) or of its best 100-episode mean (best-mean); with
  --seed-quantile Q, the seeds' Q-quantile instead (a low one, for a setting that must hold on
  every seed: the IQM forgives one bad seed in four). With
  several presets, each preset's IQM is normalised by its env's score range (--score-ranges,
  default: a random policy's mean return over 20 seeded episodes, measured when the study is
  made, and gymnasium's reward threshold, CleanRL's tuner's normalisation) and the mean taken.
- Pruning: a trial's runs stop at the fractions --prune-at of their steps (the scripts'
  --pause-at-step, which writes a checkpoint there), the trial reports its intermediate value
  (the IQM over seeds of the last 100 episodes' mean return, normalised and averaged as above),
  and Optuna's pruner (median or Hyperband) decides: a pruned trial's runs are not resumed, the
  others go on from their checkpoints. A resumed run continues exactly where it stopped. With
  --prune-from F the median pruner leaves alone the stages before F (rl-baselines3-zoo waits a
  third of the evaluations): a run that starts slowly can still end best. Each trial keeps the
  pruner it ran under, and the report lists them.
- The sampler (TPE) is seeded (--sampler-seed, and the number of trials the study holds when an
  invocation starts, so that a continued study does not draw its first flags again): a study whose
  trials run one at a time, stopped and continued at the same trials, is repeatable on one
  machine; trials that run side by side finish in an order that depends on timing.
- The report (at the end, and with --report at any time) goes to --output: report.md (the best
  trial's flags as a command line per preset and as a preset entry, the parameters' importances),
  table.md (every trial), and optimization_history.png, param_importances.png and
  parallel_coordinate.png from optuna.visualization.matplotlib.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import shlex
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import tyro

import reproduce
from cleanrl_style.plumbing.cli import refusals
from cleanrl_style.plumbing.runfolder import read_completed, read_run
from common import RUNS_DIR, fail, iqm, make_folder, parse_case, script_module

RESULTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "tuning")
STUDY_FILE, LOCK_FILE = "study.db", "tune.lock"
KINDS = ("int", "float", "log", "cat")
# the tuner's own flags: a trial's runs get these from it
MANAGED = ("seed", "runs_dir", "resume", "pause_at_step", "load_model", "torch_threads", "eval_episodes", "exp_name")
RANDOM_EPISODES = 20
PAUSED = 143  # a run stopped by --pause-at-step exits as after SIGTERM, its checkpoint written


@dataclass
class Config:
    study: str
    """the study's name: it lives in <runs-root>/tune/<study>/ (running again continues it)"""
    presets: list[str] = field(default_factory=list)
    """'script:preset' pairs each trial runs; several are combined by a score normalised per env"""
    space: list[str] = field(default_factory=list)
    """FLAG=int:LOW:HIGH[:STEP], FLAG=float:LOW:HIGH, FLAG=log:LOW:HIGH or FLAG=cat:A,B,..."""
    space_file: str | None = None
    """a file of space entries, one per line (# starts a comment), added to --space"""
    trials: int = 20
    """finished trials (complete, pruned or failed) the study should have; running again goes on to this count"""
    seeds: int = 3
    """seeds per preset in each trial"""
    first_seed: int = 1001
    """a trial's seeds are first_seed, first_seed + 1, ...: apart from reproduce.py's 1-5, to confirm on"""
    extra: str = ""
    """flags for every run, as one string after '=': --extra='--total-timesteps 300000'"""
    objective: Literal["eval", "best-mean"] = "eval"
    """the IQM over seeds of the final evaluation return (eval) or of the best 100-episode mean (best-mean)"""
    eval_episodes: int = 10
    """deterministic episodes of each run's final policy (the eval objective needs at least one)"""
    seed_quantile: float | None = None
    """over a trial's seeds, their q-quantile instead of the IQM (0.25: a low quantile; 0: the worst seed)"""
    pruner: Literal["median", "hyperband", "none"] = "median"
    """Optuna's MedianPruner, HyperbandPruner, or no pruning"""
    prune_at: list[float] = field(default_factory=lambda: [0.25, 0.5, 0.75])
    """fractions of a run's --total-timesteps where its trial reports an intermediate value to the pruner"""
    startup_trials: int = 5
    """the median pruner prunes nothing until this many trials have finished"""
    prune_from: float = 0.0
    """the median pruner prunes no trial at a --prune-at fraction below this (its value is still reported)"""
    sampler_seed: int = 0
    """seed of the TPE sampler"""
    enqueue: list[str] = field(default_factory=list)
    """FLAG=VALUE pairs the study's next trial takes before the sampler draws the rest (a known setting to
    start from; once: a trial with these values already in the study is not queued again)"""
    score_ranges: list[str] = field(default_factory=list)
    """ENV=LOW:HIGH for the normalised score (default: a random policy's return and the env's reward threshold)"""
    workers: int = os.cpu_count() or 1
    """runs at a time on the local backend (each with one torch thread)"""
    parallel_trials: int = 0
    """trials at once at most (0: as many as keep the workers busy; 1: one at a time, a repeatable study)"""
    backend: Literal["local", "ray"] = "local"
    """local: subprocesses on this machine; ray: one Ray task per run (pip install -e '.[ray]')"""
    ray_address: str | None = None
    """the Ray cluster to join ('auto', 'ray://head:10001'); none starts Ray on this machine"""
    runs_root: str = RUNS_DIR
    """the folder that holds tune/<study>/ (runs/ at the top of the repository)"""
    storage: str | None = None
    """the study's SQLite file (default <runs-root>/tune/<study>/study.db)"""
    output: str | None = None
    """the report's folder (default benchmarks/results/tuning/<study>)"""
    report: bool = False
    """write the report of the study as it stands, and run nothing"""
    log_lines: int = 15
    """how many of a failed run's last log lines are shown"""


# --- the search space ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Dimension:
    """One flag's range: kind int, float, log (a float sampled log-uniformly) or cat (`values`)."""

    flag: str
    kind: str
    low: float | None = None
    high: float | None = None
    step: int = 1
    values: tuple = ()
    boolean: bool = False  # the flag is a switch: --flag / --no-flag


def parse_dimension(entry: str, boolean_flags: set[str]) -> Dimension:
    """'learning-rate=log:1e-4:1e-2' -> Dimension; ValueError on bad syntax or an empty range."""
    name, sep, spec = entry.partition("=")
    kind, _, bounds = spec.partition(":")
    flag = name.strip().removeprefix("--")
    if not sep or not flag or kind not in KINDS or not bounds:
        raise ValueError(f"--space {entry}: not FLAG=KIND:... with KIND one of {', '.join(KINDS)}")
    if kind == "cat":
        values = tuple(v.strip() for v in bounds.split(","))
        if not all(values) or len(set(values)) != len(values):
            raise ValueError(f"--space {entry}: the values must be distinct and not empty")
        if flag in boolean_flags:
            if not set(values) <= {"true", "false"}:
                raise ValueError(f"--space {entry}: --{flag} is a switch, its values are true and false")
            values = tuple(v == "true" for v in values)
        else:
            values = tuple(number_or_text(v) for v in values)
        return Dimension(flag, kind, values=values, boolean=flag in boolean_flags)
    if flag in boolean_flags:
        raise ValueError(f"--space {entry}: --{flag} is a switch: use cat:true,false")
    parts = bounds.split(":")
    try:
        if kind == "int":
            if len(parts) not in (2, 3):
                raise ValueError
            low, high, step = int(parts[0]), int(parts[1]), int(parts[2]) if len(parts) == 3 else 1
        else:
            if len(parts) != 2:
                raise ValueError
            (low, high), step = map(float, parts), 1
    except ValueError:
        form = "int:LOW:HIGH[:STEP]" if kind == "int" else f"{kind}:LOW:HIGH"
        raise ValueError(f"--space {entry}: not {form} with numbers") from None
    if not low < high or step < 1 or (kind == "log" and low <= 0):
        why = "LOW must be above 0" if kind == "log" and low <= 0 else "the range is empty" if not low < high else \
            "STEP must be at least 1"
        raise ValueError(f"--space {entry}: {why}")
    return Dimension(flag, kind, low, high, step)


def number_or_text(value: str) -> int | float | str:
    """A categorical value as the flag's type would take it: an int, a float, or the text (a choice)."""
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def read_space_file(path: str) -> list[str]:
    try:
        with open(path) as f:
            lines = [line.split("#", 1)[0].strip() for line in f]
    except OSError as error:
        raise ValueError(f"--space-file {path}: {error.strerror}") from None
    return [line for line in lines if line]


def flag_argv(dimension: Dimension, value) -> list[str]:
    """A sampled value as the script's flags."""
    if dimension.boolean:
        return [f"--{dimension.flag}" if value else f"--no-{dimension.flag}"]
    return [f"--{dimension.flag}", str(value)]


def script_refusal(module, argv: list[str]) -> str | None:
    """The one line a script prints when it refuses `argv` (PRESET and flags), or None if it takes them."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            module.cli(argv)
    except SystemExit as error:
        if error.code:
            lines = captured.getvalue().strip().splitlines()
            return lines[-1] if lines else f"exit status {error.code}"
    return None


def check_space(entries: list[str], cases: list[tuple[str, str]], extra: list[str]) -> list[Dimension]:
    """The space's dimensions, each checked against every case's script: the flag exists, is not
    the tuner's own, and the script takes its bounds (cat: each value). ValueError otherwise."""
    if not entries:
        raise ValueError("--space (or --space-file) names no flag to tune")
    modules = {script: script_module(script) for script, _ in cases}
    fields = {script: {f.name for f in dataclasses.fields(module.Args)} for script, module in modules.items()}
    boolean = {name.replace("_", "-") for script, preset in cases
               for name, value in vars(modules[script].PRESETS[preset].args).items() if isinstance(value, bool)}
    dimensions = [parse_dimension(entry, boolean) for entry in entries]
    seen = set()
    for dimension in dimensions:
        name = dimension.flag.replace("-", "_")
        if dimension.flag in seen:
            raise ValueError(f"--space names --{dimension.flag} twice")
        seen.add(dimension.flag)
        if name in MANAGED:
            raise ValueError(f"--space: --{dimension.flag} is set by the tuner for each run")
        for script, preset in cases:
            if name not in fields[script]:
                raise ValueError(f"--space: {script}.py has no flag --{dimension.flag}")
            points = dimension.values if dimension.kind == "cat" else (
                (int(dimension.low), int(dimension.high)) if dimension.kind == "int" else (dimension.low, dimension.high))
            for value in points:
                refusal = script_refusal(modules[script], [preset, *extra, *flag_argv(dimension, value)])
                if refusal:
                    shown = " ".join(flag_argv(dimension, value))
                    raise ValueError(f"--space: {script}.py {preset} refuses {shown} ({refusal.split(': error: ')[-1]})")
    return dimensions


def sample(trial, dimensions: list[Dimension]) -> dict:
    """The trial's value of each dimension (Optuna names each parameter after its flag)."""
    values = {}
    for d in dimensions:
        if d.kind == "int":
            values[d.flag] = trial.suggest_int(d.flag, int(d.low), int(d.high), step=d.step)
        elif d.kind in ("float", "log"):
            values[d.flag] = trial.suggest_float(d.flag, d.low, d.high, log=d.kind == "log")
        else:
            values[d.flag] = trial.suggest_categorical(d.flag, list(d.values))
    return values


def enqueued_values(entries: list[str], dimensions: list[Dimension]) -> dict:
    """'FLAG=VALUE' entries as the trial parameters they fix; ValueError for a flag outside the space
    or a value outside its range."""
    by_flag, values = {d.flag: d for d in dimensions}, {}
    for entry in entries:
        name, sep, text = (part.strip() for part in entry.partition("="))
        dimension = by_flag.get(name.removeprefix("--"))
        if not sep or dimension is None:
            raise ValueError(f"--enqueue {entry}: not FLAG=VALUE with FLAG one of the space's")
        if dimension.boolean:
            value = {"true": True, "false": False}.get(text)
        elif dimension.kind == "cat":
            value = number_or_text(text)
        else:
            try:
                value = int(text) if dimension.kind == "int" else float(text)
            except ValueError:
                value = None
        inside = value in dimension.values if dimension.kind == "cat" else \
            value is not None and dimension.low <= value <= dimension.high
        if not inside:
            raise ValueError(f"--enqueue {entry}: outside the space's --{dimension.flag}")
        values[dimension.flag] = value
    return values


def enqueue(study, config: Config, dimensions: list[Dimension]) -> None:
    """Queue --enqueue's values as the study's next trial, unless a trial of the study has them already."""
    if config.enqueue:
        study.enqueue_trial(enqueued_values(config.enqueue, dimensions), skip_if_exists=True)


def trial_argv(dimensions: list[Dimension], values: dict) -> list[str]:
    return [arg for d in dimensions for arg in flag_argv(d, values[d.flag])]


# --- scores ----------------------------------------------------------------------------------------


def random_policy_return(env_id: str, episodes: int = RANDOM_EPISODES, seed: int = 0) -> float:
    """The mean return of uniformly random actions over `episodes` seeded episodes."""
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    total = 0.0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    env.close()
    return total / episodes


def parse_score_ranges(entries: list[str]) -> dict[str, tuple[float, float]]:
    ranges = {}
    for entry in entries:
        env_id, _, bounds = entry.partition("=")
        try:
            low, high = map(float, bounds.split(":"))
        except ValueError:
            raise ValueError(f"--score-ranges {entry}: not ENV=LOW:HIGH") from None
        if not low < high:
            raise ValueError(f"--score-ranges {entry}: LOW must be below HIGH")
        ranges[env_id] = (low, high)
    return ranges


def score_ranges(env_ids: list[str], given: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """Each env's (low, high): as given, else (a random policy's return, gymnasium's reward threshold)."""
    import gymnasium as gym

    ranges = {}
    for env_id in env_ids:
        if env_id in given:
            ranges[env_id] = given[env_id]
            continue
        threshold = gym.spec(env_id).reward_threshold
        if threshold is None:
            raise ValueError(f"{env_id} has no reward threshold in gymnasium: give --score-ranges {env_id}=LOW:HIGH")
        ranges[env_id] = (random_policy_return(env_id), float(threshold))
    return ranges


def combined_score(per_case: list[float], env_ids: list[str], ranges: dict[str, tuple[float, float]]) -> float:
    """One case: its value as it is; several: the mean of each normalised by its env's range."""
    if len(per_case) == 1:
        return float(per_case[0])
    return float(np.mean([(value - ranges[env][0]) / (ranges[env][1] - ranges[env][0])
                          for value, env in zip(per_case, env_ids)]))


def run_value(run_dir: str, kind: str) -> float:
    """A run's value: 'recent' (the mean return of its last 100 episodes so far), 'eval' (the mean of
    its final evaluation) or 'best-mean' (its best 100-episode mean); nan where it has none."""
    if kind == "recent":
        returns = read_run(run_dir).returns
        return float(np.mean(returns[-100:])) if len(returns) else math.nan
    summary = read_completed(run_dir)
    if kind == "eval":
        return float(np.mean(summary["eval_returns"])) if summary.get("eval_returns") else math.nan
    return float(summary.get("best_recent_return", math.nan))


def seed_statistic(quantile: float | None) -> str:
    """How a trial's seeds make its value, in words."""
    return "the IQM over seeds" if quantile is None else "the worst seed" if quantile == 0 else \
        f"the seeds' {quantile:g}-quantile"


def seeds_score(values: list[float], quantile: float | None = None) -> float:
    """The IQM over seeds, or with `quantile` q their q-quantile (linear between order statistics; 0:
    the worst seed); a seed without a value (no episode yet) counts as the lowest of the others (or
    -inf alone), so that it can only pull a trial down."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return -math.inf
    values = [v if math.isfinite(v) else min(finite) for v in values]
    return float(iqm(values) if quantile is None else np.quantile(values, quantile))


# --- trials --------------------------------------------------------------------------------------


@dataclass(eq=False)
class TrialRuns:
    """A trial in progress: its runs, the stage they are at (stage k < len(pauses) ends at pauses[k]
    of each run's steps; the last stage runs to the end) and the runs still to finish it."""

    trial: object  # optuna.Trial
    values: dict
    jobs: list[reproduce.Job]
    pauses: dict  # Job -> [the env step of each pause]
    stage: int = 0
    pending: set = field(default_factory=set)
    failed: bool = False


def trial_jobs(config: Config, cases: list[tuple[str, str]], number: int, argv: list[str],
               extra: list[str]) -> tuple[list[reproduce.Job], dict]:
    """A trial's runs (presets x seeds) under trial-<number>/, and the steps each pauses at."""
    study_dir = study_folder(config)
    jobs, pauses = [], {}
    for script, preset in cases:
        args, _ = script_module(script).cli([preset, *extra, *argv])
        steps = [max(int(fraction * args.total_timesteps), 1) for fraction in config.prune_at]
        for seed in range(config.first_seed, config.first_seed + config.seeds):
            job = reproduce.Job(script, preset, seed, os.path.join(study_dir, f"trial-{number}", script, preset,
                                                                   f"seed-{seed}"),
                                [preset, "--seed", str(seed), "--torch-threads", "1", "--eval-episodes",
                                 str(config.eval_episodes), *extra, *argv])
            jobs.append(job)
            pauses[job] = steps
    return jobs, pauses


def stage_argv(runs: TrialRuns, job: reproduce.Job) -> list[str]:
    """The job's flags for its trial's current stage: a pause, or none for the last stage."""
    pauses = runs.pauses[job]
    return job.argv + (["--pause-at-step", str(pauses[runs.stage])] if runs.stage < len(pauses) else [])


def study_folder(config: Config) -> str:
    return os.path.join(config.runs_root, "tune", config.study)


def output_folder(config: Config) -> str:
    return config.output or os.path.join(RESULTS_DIR, config.study)


def open_study(config: Config, create: bool = True):
    """The study in its SQLite file (made if `create` and missing), with the sampler and pruner."""
    import optuna

    storage = config.storage or os.path.join(study_folder(config), STUDY_FILE)
    if not create and not os.path.exists(storage):
        raise ValueError(f"no study '{config.study}' at {storage}")
    os.makedirs(os.path.dirname(os.path.abspath(storage)), exist_ok=True)
    warmup = sum(fraction < config.prune_from for fraction in config.prune_at)  # reports before pruning starts
    pruner = {"median": lambda: optuna.pruners.MedianPruner(n_startup_trials=config.startup_trials,
                                                            n_warmup_steps=warmup),
              "hyperband": lambda: optuna.pruners.HyperbandPruner(min_resource=1, max_resource=len(config.prune_at) + 1),
              "none": optuna.pruners.NopPruner}[config.pruner]()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=config.study, storage=f"sqlite:///{os.path.abspath(storage)}",
                                pruner=pruner, direction="maximize", load_if_exists=True)
    study.sampler = optuna.samplers.TPESampler(seed=sampler_seed(config.sampler_seed, len(study.trials)))
    return study


def pruner_label(config: Config) -> str:
    """How the trials an invocation runs are pruned, kept with each trial: the pruner is not one of
    a study's settings (a complete trial ran the same whatever pruned the others), so it may change."""
    if config.pruner == "median" and config.prune_from > 0:
        return f"median from {config.prune_from:g}"
    return config.pruner


def pruners_by_trial(trials) -> list[tuple[str, str]]:
    """Each pruner label with the numbers of the trials it ran under, as spans: [("median", "0-19"), ...]."""
    numbers: dict[str, list[int]] = {}
    for trial in trials:
        numbers.setdefault(trial.user_attrs.get("pruner", "not recorded"), []).append(trial.number)
    return [(label, number_spans(sorted(found))) for label, found in numbers.items()]


def number_spans(numbers: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    spans, start = [], 0
    for i in range(1, len(numbers) + 1):
        if i == len(numbers) or numbers[i] != numbers[i - 1] + 1:
            first, last = numbers[start], numbers[i - 1]
            spans.append(f"{first}" if first == last else f"{first}-{last}")
            start = i
    return ", ".join(spans)


def sampler_seed(seed: int, trials_so_far: int) -> int:
    """The sampler's seed for an invocation that finds `trials_so_far` trials in the study. The seed
    alone would replay the first invocation's random draws in every continued one, sampling its
    first trials' flags again; seeded by the study's length too, a continued study draws anew
    and a study stopped at the same trials draws the same again."""
    return seed + 1_000_003 * trials_so_far


# what a study keeps: continuing it with other values would compare trials that ran differently
SETTINGS = ("presets", "seeds", "first_seed", "extra", "objective", "eval_episodes", "prune_at", "score_ranges",
            "seed_quantile")


def settings(config: Config, entries: list[str]) -> dict:
    return {**{name: getattr(config, name) for name in SETTINGS}, "space": entries}


def keep_settings(study, config: Config, entries: list[str]) -> None:
    """A new study records its settings; a continued one must be given the same (ValueError otherwise)."""
    given, kept = settings(config, entries), study.user_attrs.get("settings")
    if kept is None:
        study.set_user_attr("settings", given)
        return
    changed = [name for name in given if given[name] != kept.get(name)]
    if changed:
        shown = "; ".join(f"--{name.replace('_', '-')} was {kept.get(name)!r}" for name in changed)
        raise ValueError(f"study '{config.study}' was made with other settings ({shown}): "
                         "continue it with them, or name a new --study")


def lock_study(config: Config) -> int:
    """Hold the study's lock for this process (the kernel releases it when the process dies): one
    tuner per study, so a trial left RUNNING in the study is one that a dead tuner cut off."""
    fd = reproduce.lock_folder(study_folder(config), LOCK_FILE)
    if fd is None:
        raise ValueError(f"study '{config.study}' is being tuned by another process "
                         f"({os.path.join(study_folder(config), LOCK_FILE)})")
    return fd


class Tuner:
    """Asks the study for trials, runs their stages on a backend, reports and tells."""

    def __init__(self, config: Config, cases: list[tuple[str, str]], dimensions: list[Dimension], study,
                 make_backend: Callable | None = None):
        self.config, self.cases, self.dimensions, self.study = config, cases, dimensions, study
        self.extra = shlex.split(config.extra)
        self.env_ids = [script_module(s).PRESETS[p].args.env_id for s, p in cases]
        ranges = study.user_attrs.get("score_ranges")
        if ranges is None and len(cases) > 1:
            ranges = score_ranges(sorted(set(self.env_ids)), parse_score_ranges(config.score_ranges))
            study.set_user_attr("score_ranges", ranges)
        self.ranges = {env: tuple(bounds) for env, bounds in (ranges or {}).items()}
        self.backend_config = reproduce.Config(sweep=config.study, workers=config.workers, backend=config.backend,
                                               ray_address=config.ray_address, runs_root=config.runs_root)
        self.make_backend = make_backend or (reproduce.RayBackend if config.backend == "ray" else reproduce.LocalBackend)
        self.active: list[TrialRuns] = []
        self.queue: list[tuple[TrialRuns, reproduce.Job]] = []

    # --- the study's trials
    def finished(self) -> int:
        from optuna.trial import TrialState

        return len(self.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED,
                                                                  TrialState.FAIL)))

    def start(self, trial, values: dict, stage: int = 0) -> TrialRuns:
        trial.set_user_attr("pruner", pruner_label(self.config))  # the pruner that decides its stages from here
        jobs, pauses = trial_jobs(self.config, self.cases, trial.number, trial_argv(self.dimensions, values), self.extra)
        runs = TrialRuns(trial, values, jobs, pauses, stage=stage)
        self.active.append(runs)
        self.queue_stage(runs)
        return runs

    def new_trial(self) -> TrialRuns:
        trial = self.study.ask()
        values = sample(trial, self.dimensions)
        print(f"trial {trial.number}: {shlex.join(trial_argv(self.dimensions, values))}", flush=True)
        return self.start(trial, values)

    def cut_off_trials(self) -> None:
        """Trials a dead tuner left running go on: the same flags, their runs from their checkpoints."""
        import optuna
        from optuna.trial import TrialState

        for frozen in self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            trial = optuna.trial.Trial(self.study, frozen._trial_id)
            values = {d.flag: frozen.params[d.flag] for d in self.dimensions if d.flag in frozen.params}
            if len(values) != len(self.dimensions):  # cut off before its flags were sampled
                values = sample(trial, self.dimensions)
            stage = len(frozen.intermediate_values)
            print(f"trial {frozen.number} goes on at stage {stage + 1}: "
                  f"{shlex.join(trial_argv(self.dimensions, values))}", flush=True)
            if stage and trial.should_prune():  # cut off between its report and its pruning
                self.study.tell(trial, state=TrialState.PRUNED)
                print(f"trial {frozen.number} pruned", flush=True)
                continue
            self.start(trial, values, stage)

    def queue_stage(self, runs: TrialRuns) -> None:
        """Queue the runs of the trial's current stage that have not finished; a stage with none to
        run is over at once."""
        todo = [job for job in runs.jobs if not reproduce.completed_runs(job.job_dir)]
        runs.pending = set(todo)
        self.queue.extend((runs, job) for job in todo)
        if not todo:
            self.stage_over(runs)

    def stage_over(self, runs: TrialRuns) -> None:
        """Report the stage's value and prune, go on to the next stage, or tell the trial's value."""
        from optuna.trial import TrialState

        number = runs.trial.number
        if runs.stage < len(self.config.prune_at):
            value = self.value(runs, "recent")
            runs.trial.report(value, runs.stage)
            if runs.trial.should_prune():
                self.study.tell(runs.trial, state=TrialState.PRUNED)
                self.active.remove(runs)
                print(f"trial {number} pruned at {self.config.prune_at[runs.stage]:g} of its steps "
                      f"(intermediate value {value:.2f})", flush=True)
                return
            runs.stage += 1
            self.queue_stage(runs)
            return
        value = self.value(runs, self.config.objective)
        self.study.tell(runs.trial, value if math.isfinite(value) else None,
                        state=TrialState.COMPLETE if math.isfinite(value) else TrialState.FAIL)
        self.active.remove(runs)
        print(f"trial {number} finished: {self.config.objective} {value:.2f}", flush=True)

    def value(self, runs: TrialRuns, kind: str) -> float:
        per_case = []
        for script, preset in self.cases:
            seeds = [job for job in runs.jobs if (job.script, job.preset) == (script, preset)]
            per_case.append(seeds_score([run_value(self.run_dir(job), kind) for job in seeds], self.config.seed_quantile))
        return combined_score(per_case, self.env_ids, self.ranges)

    @staticmethod
    def run_dir(job: reproduce.Job) -> str:
        finished = reproduce.completed_runs(job.job_dir)
        return finished[-1] if finished else os.path.join(job.job_dir, reproduce.resumable_run(job.job_dir) or "")

    def ended(self, runs: TrialRuns, job: reproduce.Job, returncode: int) -> None:
        """A run's stage ended: it paused at its step, finished, or failed (the trial fails with it)."""
        from optuna.trial import TrialState

        if runs.failed:
            return
        done = returncode == 0 and reproduce.completed_runs(job.job_dir)
        paused = returncode == PAUSED and runs.stage < len(runs.pauses[job]) and reproduce.resumable_run(job.job_dir)
        if not (done or paused):
            runs.failed = True
            self.study.tell(runs.trial, state=TrialState.FAIL)
            self.active.remove(runs)
            self.queue = [(r, j) for r, j in self.queue if r is not runs]
            print(f"trial {runs.trial.number} failed: {job.name} exited with {returncode}; "
                  f"{os.path.join(job.job_dir, reproduce.LOG_FILE)} ends:", file=sys.stderr)
            for line in reproduce.log_tail(job.job_dir, self.config.log_lines):
                print(f"    {line}", file=sys.stderr)
            return
        runs.pending.discard(job)
        if not runs.pending:
            self.stage_over(runs)

    # --- the loop
    def run(self) -> dict:
        """Run trials until the study has --trials finished; {'interrupted': bool, 'terminated': bool}."""
        self.cut_off_trials()
        backend = self.make_backend(self.backend_config)
        futures = {}
        outcome = {"interrupted": False, "terminated": False}
        on_main_thread = threading_main()
        before = signal.signal(signal.SIGTERM, reproduce.terminate_on_sigterm) if on_main_thread else None
        try:
            while True:
                # a new trial whenever the runs queued and running would leave a slot idle
                while len(futures) + len(self.queue) < backend.slots and \
                        self.finished() + len(self.active) < self.config.trials and \
                        (not self.config.parallel_trials or len(self.active) < self.config.parallel_trials):
                    self.new_trial()
                if not futures and not self.queue:
                    break
                while self.queue and len(futures) < backend.slots:
                    runs, job = self.queue.pop(0)
                    os.makedirs(job.job_dir, exist_ok=True)
                    reproduce.prepare(job)
                    submitted = dataclasses.replace(job, argv=stage_argv(runs, job))
                    futures[backend.submit(submitted)] = (runs, job)
                for future in backend.wait(list(futures), timeout=1.0):
                    runs, job = futures.pop(future)
                    returncode, _ = backend.result(future)
                    self.ended(runs, job, returncode)
            backend.close()
        except KeyboardInterrupt:
            outcome["interrupted"] = True
            print(f"\ninterrupted: {len(self.active)} trials go on when the study runs again", file=sys.stderr)
            backend.close(cancel=True)
        except reproduce.Terminated:
            outcome["interrupted"] = outcome["terminated"] = True
            print(f"\nterminated (SIGTERM): the runs write their checkpoints; {len(self.active)} trials go on when "
                  "the study runs again", file=sys.stderr)
            backend.close(cancel=True, signum=signal.SIGTERM)
        finally:
            if on_main_thread:
                signal.signal(signal.SIGTERM, before)
        return outcome


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# --- the report ----------------------------------------------------------------------------------


def preset_entry(script: str, preset: str, values: dict, study: str, number: int) -> str:
    """The best trial as an entry of the script's PRESETS: the preset's own flags and the tuned ones."""
    module = script_module(script)
    args = module.PRESETS[preset].args
    defaults = module.Args()
    tuned = {flag.replace("-", "_"): value for flag, value in values.items()}
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(args)
              if f.name != "exp_name" and getattr(args, f.name) != getattr(defaults, f.name)}
    fields.update(tuned)
    listed = ", ".join(f"{name}={value!r}" for name, value in fields.items())
    return (f'"{preset}-tuned": Preset(\n'
            f'    "beyond the report: {preset} with the flags of trial {number} of the study {study} (benchmarks/tune.py)",\n'
            f"    Args({listed}),\n"
            f"    **BEYOND),")


def write_report(config: Config, study, cases: list[tuple[str, str]],
                 dimensions: list[Dimension] | None = None) -> list[str]:
    """report.md, table.md and the three figures in the output folder; return their paths."""
    import optuna
    from optuna.trial import TrialState

    folder = output_folder(config)
    os.makedirs(folder, exist_ok=True)
    trials = study.get_trials(deepcopy=False)
    finished = [t for t in trials if t.state == TrialState.COMPLETE]
    params = sorted({name for t in trials for name in t.params})
    extra = shlex.split(config.extra)
    lines = ["| trial | state | value | intermediate values | " + " | ".join(params) + " | seconds |",
             "|-" * (len(params) + 5) + "|"]
    for t in trials:
        seconds = (t.datetime_complete - t.datetime_start).total_seconds() if t.datetime_complete else None
        steps = " ".join(f"{v:.2f}" for _, v in sorted(t.intermediate_values.items()))
        value = f"{t.value:.2f}" if t.state == TrialState.COMPLETE else ""
        lines.append(f"| {t.number} | {t.state.name.lower()} | {value} | {steps} | "
                     + " | ".join(format_value(t.params.get(p)) for p in params)
                     + f" | {'' if seconds is None else f'{seconds:.0f}'} |")
    written = [os.path.join(folder, "table.md")]
    with open(written[0], "w") as f:
        f.write(f"# Study {config.study}: its trials\n\n" + "\n".join(lines) + "\n\n"
                "seconds: wall time from a trial's start to its end; a trial that one invocation cut off and a "
                "later one continued counts the time between them.\n")

    counts = {state: sum(t.state == state for t in trials) for state in TrialState}
    hours, invocations = study.user_attrs.get("seconds", 0.0) / 3600, study.user_attrs.get("invocations", 0)
    kept = study.user_attrs.get("settings", {})
    report = [f"# Study {config.study}", "",
              f"{len(trials)} trials: {counts[TrialState.COMPLETE]} complete, {counts[TrialState.PRUNED]} pruned, "
              f"{counts[TrialState.FAIL]} failed, {counts[TrialState.RUNNING]} running; every trial in "
              f"[`table.md`](table.md). Tuned for {hours:.2f} h of wall time in {invocations} invocations.", "",
              f"Presets {', '.join(kept.get('presets', config.presets))}, {kept.get('seeds', config.seeds)} seeds a trial "
              f"from {kept.get('first_seed', config.first_seed)}, objective {config.objective} "
              f"({seed_statistic(kept.get('seed_quantile', config.seed_quantile))}), extra flags "
              f"`{kept.get('extra', config.extra)}`, pruned at {kept.get('prune_at', config.prune_at)} of the steps; "
              f"the space:", ""] + [f"- `{entry}`" for entry in kept.get("space", [])] + [""]
    report += ["Pruners, by trial: " + "; ".join(f"{label}: {spans}" for label, spans in pruners_by_trial(trials)) + ".", ""]
    if finished:
        best = study.best_trial
        flags = [arg for name in params if name in best.params
                 for arg in flag_argv(dimension_of(dimensions, name, best.params[name]), best.params[name])]
        report += [f"Best: trial {best.number}, {config.objective} {best.value:.2f}.", "", "```bash"]
        report += [f"python cleanrl_style/{script}.py {shlex.join([preset, *extra, *flags])}" for script, preset in cases]
        report += ["```", "", "As a preset (the preset's own flags and the tuned ones):", "", "```python"]
        report += [preset_entry(script, preset, best.params, config.study, best.number) for script, preset in cases]
        report += ["```", ""]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # with few trials Optuna warns that importances are rough
                importances = optuna.importance.get_param_importances(study, evaluator=importance_evaluator())
            report += ["Importances (PED-ANOVA):", ""] + [f"- `{name}`: {value:.2f}" for name, value in importances.items()]
        except (RuntimeError, ValueError) as error:
            report += [f"Importances: not yet ({error})"]
        report += stage_agreement(finished, kept.get("prune_at", config.prune_at))
    else:
        report += ["No trial has finished yet."]
    written.append(os.path.join(folder, "report.md"))
    with open(written[-1], "w") as f:
        f.write("\n".join(report) + "\n")
    written += write_figures(study, folder, len(finished))
    return written


def stage_agreement(finished, prune_at: list[float]) -> list[str]:
    """How well each stage's value foretells the final one over the complete trials (Spearman's
    rank correlation): a stage whose ranking does not hold is one to prune from later (--prune-from)."""
    lines = []
    for stage, fraction in enumerate(prune_at):
        pairs = [(t.intermediate_values[stage], t.value) for t in finished if stage in t.intermediate_values]
        if len(pairs) >= 3:
            lines.append(f"- at {fraction:g} of the steps: {spearman(*zip(*pairs)):.2f} over {len(pairs)} trials")
    return ["", "Each stage's value against the final one (Spearman's rank correlation, complete trials):", "",
            *lines] if lines else []


def spearman(xs, ys) -> float:
    """Spearman's rank correlation: Pearson's of the ranks, tied values sharing their mean rank."""
    def ranks(values):
        values = np.asarray(values, dtype=float)
        order = np.argsort(values, kind="stable")
        ranked = np.empty(len(values))
        ranked[order] = np.arange(len(values), dtype=float)
        for value in np.unique(values):  # ties: the mean of their ranks
            ranked[values == value] = ranked[values == value].mean()
        return ranked
    rx, ry = ranks(xs), ranks(ys)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    spread = math.sqrt(float((rx ** 2).sum() * (ry ** 2).sum()))
    return float((rx * ry).sum() / spread) if spread else float("nan")


def importance_evaluator():
    """PED-ANOVA (Watanabe et al., IJCAI 2023), Optuna's default importance evaluator, named here
    so that the report's label holds; fANOVA would need scikit-learn."""
    import optuna

    return optuna.importance.PedAnovaImportanceEvaluator()


def dimension_of(dimensions: list[Dimension] | None, flag: str, value) -> Dimension:
    for d in dimensions or []:
        if d.flag == flag:
            return d
    return Dimension(flag, "cat", values=(value,), boolean=isinstance(value, bool))


def format_value(value) -> str:
    if value is None:
        return ""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_figures(study, folder: str, finished: int) -> list[str]:
    """Optuna's matplotlib figures of the study (importances and parallel coordinates from two finished trials)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as figures

    wanted = [("optimization_history", figures.plot_optimization_history)]
    if finished >= 2:
        wanted += [("param_importances", lambda study: figures.plot_param_importances(study, evaluator=importance_evaluator())),
                   ("parallel_coordinate", figures.plot_parallel_coordinate)]
    written = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna marks its matplotlib figures experimental
        for name, plot in wanted:
            ax = plot(study)
            figure = (ax.flat[0] if isinstance(ax, np.ndarray) else ax).figure
            figure.set_size_inches(9, 5)
            figure.tight_layout()
            path = os.path.join(folder, f"{name}.png")
            figure.savefig(path, dpi=100)
            plt.close(figure)
            written.append(path)
    return written


# --- the command line ----------------------------------------------------------------------------


def checked(config: Config) -> tuple[list[tuple[str, str]], list[Dimension]]:
    """The cases and the space, or ValueError naming the first bad input."""
    if not config.presets:
        raise ValueError("--presets names no 'script:preset' to tune")
    cases = []
    for entry in config.presets:
        script, preset = parse_case(entry)
        if preset not in script_module(script).PRESETS:
            raise ValueError(f"{script}.py has no preset '{preset}'")
        cases.append((script, preset))
    for name in ("trials", "seeds", "workers"):
        if getattr(config, name) < 1:
            raise ValueError(f"--{name} must be at least 1, got {getattr(config, name)}")
    if not all(0 < f < 1 for f in config.prune_at) or sorted(set(config.prune_at)) != list(config.prune_at):
        raise ValueError(f"--prune-at takes increasing fractions between 0 and 1, got {config.prune_at}")
    if not 0 <= config.prune_from < 1:
        raise ValueError(f"--prune-from takes a fraction from 0 to below 1, got {config.prune_from:g}")
    if config.prune_from > 0 and config.pruner != "median":
        raise ValueError(f"--prune-from is the median pruner's; --pruner {config.pruner} does not take it")
    if config.seed_quantile is not None and not 0 <= config.seed_quantile <= 1:
        raise ValueError(f"--seed-quantile must lie in [0, 1], got {config.seed_quantile}")
    if config.objective == "eval" and config.eval_episodes < 1:
        raise ValueError("--objective eval needs --eval-episodes of at least 1")
    extra = shlex.split(config.extra)
    for script, preset in cases:
        refusal = script_refusal(script_module(script), [preset, *extra])
        if refusal:
            raise ValueError(f"{script}.py {preset} refuses --extra='{config.extra}' ({refusal.split(': error: ')[-1]})")
    parse_score_ranges(config.score_ranges)
    dimensions = check_space(space_entries(config), cases, extra)
    enqueued_values(config.enqueue, dimensions)
    return cases, dimensions


def space_entries(config: Config) -> list[str]:
    return list(config.space) + (read_space_file(config.space_file) if config.space_file else [])


def main(config: Config, make_backend: Callable | None = None) -> int:
    try:
        import optuna  # noqa: F401
    except ImportError:
        fail("tune.py", "the tuner needs Optuna: pip install -e '.[tune]'")
    make_folder("tune.py", config.runs_root, "--runs-root")
    if config.report:
        try:
            study = open_study(config, create=False)
        except ValueError as error:
            fail("tune.py", str(error))
        kept = study.user_attrs.get("settings", {})
        config = dataclasses.replace(config, presets=kept.get("presets", []), extra=kept.get("extra", ""),
                                     objective=kept.get("objective", config.objective))
        for path in write_report(config, study, [parse_case(entry) for entry in config.presets]):
            print(path)
        return 0
    try:
        cases, dimensions = checked(config)
        lock = lock_study(config)
    except ValueError as error:
        fail("tune.py", str(error))
    try:
        study = open_study(config)
        with refusals("tune.py"):
            keep_settings(study, config, space_entries(config))
        enqueue(study, config, dimensions)
        started = time.perf_counter()
        try:
            outcome = Tuner(config, cases, dimensions, study, make_backend).run()
        finally:  # the study's wall time over every invocation, for the report
            seconds = time.perf_counter() - started
            study.set_user_attr("seconds", study.user_attrs.get("seconds", 0.0) + seconds)
            study.set_user_attr("invocations", study.user_attrs.get("invocations", 0) + 1)
        for path in write_report(config, study, cases, dimensions):
            print(path)
        print(f"study '{config.study}': {len(study.trials)} trials, {seconds:.0f} s this time; "
              f"runs in {study_folder(config)}")
    finally:
        os.close(lock)
    if outcome["interrupted"]:
        return 143 if outcome["terminated"] else 130
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Config)))
