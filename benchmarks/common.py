"""What the benchmarks share: the scripts (named in 'script:preset' cases), a sweep's finished runs
(each read with the package's run-folder reader, cleanrl_style/plumbing/runfolder.py, or from its
record), the summaries every table uses, and the one way to stop on bad input."""

from __future__ import annotations

import functools
import glob
import importlib
import importlib.util
import itertools
import json
import os
import sys
from types import ModuleType

import numpy as np

from cleanrl_style.plumbing.checks import check_runs_dir
from cleanrl_style.plumbing.cli import fail, refusals
from cleanrl_style.plumbing.runfolder import COMPLETED, Run, read_run

_fresh_count = itertools.count()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS_DIR = os.path.join(ROOT, "cleanrl_style")
RUNS_DIR = os.path.join(ROOT, "runs")  # the sweeps' home, wherever the benchmarks are started from
# the study's records, committed: what its figures and verdicts are computed from once runs/ is gone
RECORDS_DIR = os.path.join(ROOT, "benchmarks", "results", "records")
RECORD_SUFFIX = ".npz"
SCRIPTS = ("ddqn", "ppo", "ppo_continuous")


def make_folder(prog: str, path: str, flag: str) -> str:
    """Make the folder `path` (given by `flag`) unless it exists, or fail in one line."""
    with refusals(prog):
        check_runs_dir(path, flag)
    return path


def parse_case(entry: str) -> tuple[str, str]:
    """'script:preset' -> (script, preset); ValueError naming the scripts otherwise."""
    script, _, preset = entry.partition(":")
    if script not in SCRIPTS or not preset:
        raise ValueError(f"'{entry}' is not script:preset with script one of {', '.join(SCRIPTS)}")
    return script, preset


def check_cases(prog: str, cases: list[str]) -> list[tuple[str, str]]:
    """The (script, preset) pairs of 'script:preset' cases; bad input stops `prog` with one line."""
    pairs = []
    for entry in cases:
        try:
            name, preset = parse_case(entry)
        except ValueError as error:
            fail(prog, str(error))
        if preset not in script_module(name).PRESETS:
            fail(prog, f"{name}.py has no preset '{preset}'")
        pairs.append((name, preset))
    return pairs


def script_module(name: str, directory: str = SCRIPTS_DIR) -> ModuleType:
    """The script `name` ("ppo") as a module: cleanrl_style.<name>, or the file <directory>/<name>.py
    of a modified copy, loaded as a module of its own."""
    if os.path.abspath(directory) == SCRIPTS_DIR:
        return importlib.import_module(f"cleanrl_style.{name}")
    # registered under a name of its own: dataclasses look their module up
    module_name = f"{name}__copy{next(_fresh_count)}"
    spec = importlib.util.spec_from_file_location(module_name, os.path.join(directory, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


@functools.lru_cache(maxsize=None)
def script_presets(name: str, directory: str = SCRIPTS_DIR) -> dict:
    """The PRESETS of the script `name` in `directory`, {name: Preset(description, args, from_report)}."""
    return script_module(name, directory).PRESETS


# --- a sweep's runs ------------------------------------------------------------------------------


def load_sweep(runs_root: str, sweep: str, records_root: str | None = None) -> dict[tuple[str, str], list[Run]]:
    """{(script, preset): [Run per finished seed]} of a sweep, in seed order; unfinished runs are
    left out. A seed without a finished run folder under runs_root is read from its record under
    records_root, if one is given and holds it."""
    return {key: [seeds[seed] for seed in sorted(seeds)]
            for key, seeds in load_sweep_seeds(runs_root, sweep, records_root).items()}


def load_sweep_seeds(runs_root: str, sweep: str, records_root: str | None = None) -> dict[tuple[str, str], dict[int, Run]]:
    """load_sweep's runs by seed: {(script, preset): {seed: Run}}."""
    found: dict[tuple[str, str, str], Run] = {}
    pattern = os.path.join(glob.escape(os.path.join(runs_root, sweep)), "*", "*", "seed-*", "*", COMPLETED)
    for marker in sorted(glob.glob(pattern)):
        run_dir = os.path.dirname(marker)
        seed_dir = os.path.dirname(run_dir)
        preset_dir = os.path.dirname(seed_dir)
        key = (os.path.basename(os.path.dirname(preset_dir)), os.path.basename(preset_dir), os.path.basename(seed_dir))
        found.setdefault(key, read_run(run_dir))
    if records_root is not None:
        pattern = os.path.join(glob.escape(os.path.join(records_root, sweep)), "*", "*", "seed-*" + RECORD_SUFFIX)
        for path in sorted(glob.glob(pattern)):
            preset_dir = os.path.dirname(path)
            key = (os.path.basename(os.path.dirname(preset_dir)), os.path.basename(preset_dir),
                   os.path.basename(path)[:-len(RECORD_SUFFIX)])
            if key not in found:
                found[key] = read_record(path)
    runs: dict[tuple[str, str], dict[int, Run]] = {}
    for (script, preset, seed) in sorted(found, key=lambda k: (k[0], k[1], int(k[2].removeprefix("seed-")))):
        runs.setdefault((script, preset), {})[int(seed.removeprefix("seed-"))] = found[script, preset, seed]
    return runs


def load_sweeps(runs_root: str, sweeps: list[str], records_root: str | None = None) -> dict[tuple[str, str], list[Run]]:
    """The finished runs of several sweeps, each preset's seeds in order; a seed of a preset in two
    sweeps comes from the first named (so a sweep of later seeds, such as claims.py's more-seeds,
    adds to the settings' first five)."""
    merged: dict[tuple[str, str], dict[int, Run]] = {}
    for sweep in sweeps:
        for key, seeds in load_sweep_seeds(runs_root, sweep, records_root).items():
            for seed, run in seeds.items():
                merged.setdefault(key, {}).setdefault(seed, run)
    return {key: [seeds[seed] for seed in sorted(seeds)] for key, seeds in merged.items()}


# --- records: a finished run in a small file, to commit -----------------------------------------
# A sweep's run folders (event files, checkpoints, models) stay out of the repository; a record
# keeps what the study's figures, tables and verdicts read of a run: its episodes' returns, env
# steps and seconds, and its completed.json. It is a numpy .npz read without pickle.


def record_path(records_root: str, sweep: str, script: str, preset: str, seed: int) -> str:
    return os.path.join(records_root, sweep, script, preset, f"seed-{seed}{RECORD_SUFFIX}")


def write_record(run: Run, path: str) -> None:
    """Write `run` as a record at `path` (atomically: a record is whole or absent)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    summary = {name: value for name, value in run.summary.items() if name != "episode_seconds"}  # = seconds
    partial = path + ".partial"
    with open(partial, "wb") as f:
        np.savez_compressed(f, returns=run.returns.astype(np.float32), steps=run.steps.astype(np.int64),
                            seconds=run.seconds.astype(np.float32), summary=np.array(json.dumps(summary)))
    os.replace(partial, path)


def read_record(path: str) -> Run:
    """The run a record holds; ValueError if the file is not a record."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return Run(returns=f["returns"].astype(np.float64), steps=f["steps"].astype(np.int64),
                       seconds=f["seconds"].astype(np.float64), summary=json.loads(str(f["summary"])))
    except (OSError, KeyError, ValueError) as error:
        raise ValueError(f"{path} is not a run record ({error})") from None


# --- summaries -------------------------------------------------------------------------------


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each index (fewer at the start)."""
    sums = np.cumsum(np.insert(np.asarray(x, dtype=np.float64), 0, 0.0))
    counts = np.minimum(np.arange(1, len(x) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(x) + 1) - counts]) / counts


def final_return(run: Run, window: int = 100) -> float:
    """The mean of the last `window` episodes' returns (nan without episodes)."""
    return float(np.mean(run.returns[-window:])) if len(run.returns) else float("nan")


def evaluation_means(runs: list[Run]) -> list[float]:
    """Each evaluated run's mean return over its final policy's deterministic episodes (runs
    that did not evaluate are left out)."""
    return [float(np.mean(run.summary["eval_returns"])) for run in runs if run.summary.get("eval_returns")]


def mean_std(values: list[float]) -> str:
    """Mean +/- std over seeds (numpy's std, n in the denominator), as every table gives it."""
    return f"{np.mean(values):.1f} +/- {np.std(values):.1f}"


# --- statistics over seeds, as "Deep RL at the Edge of the Statistical Precipice" (Agarwal et al.,
# NeurIPS 2021) recommends for a few seeds; numpy only, checked against hand-computed cases

BOOTSTRAP_SAMPLES = 10_000


def iqm(values, axis: int = -1) -> np.ndarray | float:
    """The interquartile mean along `axis`: the mean of what is left when the lowest and the
    highest quarter are dropped, floor(n / 4) values each (scipy's trim_mean(x, 0.25))."""
    x = np.sort(np.asarray(values, dtype=np.float64), axis=axis)
    n = x.shape[axis]
    cut = n // 4
    return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def resample(values, reps: int, rng: np.random.Generator) -> np.ndarray:
    """`reps` bootstrap resamples of one setting's seeds, [reps, seeds], drawn with replacement.
    Resampling each setting on its own is the stratified bootstrap with one task per setting."""
    values = np.asarray(values, dtype=np.float64)
    return values[rng.integers(0, len(values), size=(reps, len(values)))]


def iqm_interval(values, confidence: float = 0.95, reps: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap interval of the seeds' IQM."""
    estimates = iqm(resample(values, reps, np.random.default_rng(seed)))
    tail = 100 * (1 - confidence) / 2
    return float(np.percentile(estimates, tail)), float(np.percentile(estimates, 100 - tail))


def difference_interval(values, reference, confidence: float = 0.95, reps: int = BOOTSTRAP_SAMPLES,
                        seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap interval of IQM(values) - IQM(reference), each resampled on its own."""
    rng = np.random.default_rng(seed)
    estimates = iqm(resample(values, reps, rng)) - iqm(resample(reference, reps, rng))
    tail = 100 * (1 - confidence) / 2
    return float(np.percentile(estimates, tail)), float(np.percentile(estimates, 100 - tail))


def probability_of_improvement(values, reference) -> float:
    """P(X > Y) for a seed X of `values` and a seed Y of `reference`, ties counting half: the
    Mann-Whitney U statistic over n m."""
    x, y = np.asarray(values, dtype=np.float64)[:, None], np.asarray(reference, dtype=np.float64)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def iqm_text(values) -> str:
    """'IQM [low, high]' of a setting's seeds, as the tables give it."""
    low, high = iqm_interval(values)
    return f"{iqm(values):.1f} [{low:.1f}, {high:.1f}]"


def seconds_to_reach(returns: list[float], seconds: list[float], threshold: float, window: int = 100) -> float | None:
    """Wall seconds at the first episode where the mean of the last `window` returns reaches
    `threshold` (None if it never does); fewer than `window` episodes never count."""
    if len(returns) < window:
        return None
    means = np.convolve(returns, np.ones(window) / window, mode="valid")
    hits = np.flatnonzero(means >= threshold)
    return float(seconds[hits[0] + window - 1]) if len(hits) else None
