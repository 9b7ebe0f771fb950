"""The twenty-seed measurements behind the learning tests' bars (tests/test_ddqn.py, tests/test_ppo.py).

    python benchmarks/learning_bars.py          # runs what is not finished yet (resumable), then writes the table
    python benchmarks/learning_bars.py --cases ddqn:cartpole-fast   # one case; the others keep their rows

A learning test trains one seed and must pass for a correct implementation on any machine. Another
CPU or BLAS build rounds near-equal values differently, a greedy argmax then picks the other action,
and the seed follows another trajectory; on this machine it behaves like some other seed. So a bar
is set well below every one of seeds 1-20 here, on statistics that do not care whether a seed held its
best to the end: the best 100-episode mean and the number of episodes that reach CartPole's
500-step limit. The last-100 mean is shown beside them, for what it is: a seed that learned and then
forgot ends high on one machine and low on another. Ten seeds were once not enough (seeds 11-20
held a late learner with half the 500-step episodes of the first ten), so the bars rest on twenty
and keep a wide margin below the lowest of them.

Each case runs as a sweep of reproduce.py (runs/<sweep>/...); the table and the per-seed values go
to results/learning_bars.md and results/learning_bars.json, which the tests read to check that
their bars lie below every seed.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

import numpy as np
import tyro

import reproduce
from cleanrl_style.plumbing.runfolder import best_recent_mean, read_run
from common import RUNS_DIR

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
FULL_LENGTH = 500  # CartPole-v1's time limit; its reward is 1 a step, so a return of 500 is a full episode


@dataclass(frozen=True)
class Case:
    sweep: str
    preset: str
    """script:preset, as reproduce.py takes it"""
    extra: str = ""
    """the flags the learning test adds to the preset"""


CASES = (
    Case("learning-bars-ddqn-fast", "ddqn:cartpole-fast"),
    Case("learning-bars-ppo", "ppo:cartpole", "--total-timesteps 100000"),
)


@dataclass
class Config:
    seeds: int = 20
    """each case runs with seeds 1..seeds"""
    workers: int = os.cpu_count() or 1
    """runs at a time (the statistics are not timings, so runs may share the cores)"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps"""
    output: str = os.path.join(RESULTS, "learning_bars")
    """path prefix of the .md and .json written"""
    cases: tuple[str, ...] = ()
    """the cases (script:preset) to run; the others keep what <output>.json holds for them (default: all)"""


def seed_statistics(returns: np.ndarray, steps: np.ndarray) -> dict:
    """What the learning tests check, for one run's episodic returns in the order they ended and
    the global step at each end; the best mean is the one a run's summary gives."""
    best, episode = best_recent_mean(list(returns))
    return {
        "episodes": len(returns),
        "final_return": float(np.mean(returns[-100:])),
        "best_recent_return": best,
        "best_recent_return_episode": episode,
        "best_recent_return_step": int(steps[episode - 1]),
        "full_length_episodes": int(np.sum(returns >= FULL_LENGTH)),
    }


def measure(config: Config, case: Case) -> dict:
    """Run (or resume) the case's sweep and return {seed: statistics} of its finished runs."""
    sweep = reproduce.Config(sweep=case.sweep, presets=[case.preset], seeds=config.seeds, workers=config.workers,
                             runs_root=config.runs_root, extra=case.extra)
    jobs = reproduce.plan(sweep)
    if reproduce.print_outcome(reproduce.sweep(sweep, jobs), sweep) != 0:
        raise SystemExit(1)
    statistics = {}
    for job in jobs:
        (run_dir,) = reproduce.completed_runs(job.job_dir)
        run = read_run(run_dir)
        statistics[job.seed] = seed_statistics(run.returns, run.steps)
    return statistics


def table(case: Case, statistics: dict) -> str:
    command = f"{case.preset.replace(':', '.py ')} --seed K {case.extra}".strip()
    lines = [f"### `{command}`", "",
             "| seed | episodes | last-100 mean | best 100-episode mean (at episode, step) | episodes of 500 |",
             "|---|---|---|---|---|"]
    for seed, s in statistics.items():
        lines.append(f"| {seed} | {s['episodes']} | {s['final_return']:.1f} | {s['best_recent_return']:.1f} "
                     f"({s['best_recent_return_episode']}, {s['best_recent_return_step']}) | {s['full_length_episodes']} |")
    lowest = {key: min(s[key] for s in statistics.values())
              for key in ("final_return", "best_recent_return", "full_length_episodes")}
    lines.append(f"| lowest | | {lowest['final_return']:.1f} | {lowest['best_recent_return']:.1f} | "
                 f"{lowest['full_length_episodes']} |")
    return "\n".join(lines)


def main(config: Config) -> None:
    unknown = set(config.cases) - {case.preset for case in CASES}
    if unknown:
        raise SystemExit(f"learning_bars.py: error: --cases takes {', '.join(c.preset for c in CASES)}; "
                         f"not {', '.join(sorted(unknown))}")
    kept = {}
    if config.cases and os.path.exists(config.output + ".json"):
        with open(config.output + ".json") as f:
            kept = json.load(f)
    to_run = [case for case in CASES if not config.cases or case.preset in config.cases]
    for case in CASES:  # before any run
        if case not in to_run and case.preset not in kept:
            raise SystemExit(f"learning_bars.py: error: {config.output}.json has no {case.preset}: run it too")
    measured = {case.preset: {"extra": case.extra, "seeds": measure(config, case)} if case in to_run
                else kept[case.preset] for case in CASES}
    sections = [table(case, measured[case.preset]["seeds"]) for case in CASES]
    header = (f"# The learning tests' bars, measured on seeds 1-{config.seeds}\n\n"
              "Written by `benchmarks/learning_bars.py`; each test's bar lies below the lowest row here.\n")
    with open(config.output + ".md", "w") as f:
        f.write(header + "\n" + "\n\n".join(sections) + "\n")
    with open(config.output + ".json", "w") as f:
        json.dump(measured, f, indent=1)
    print(f"wrote {config.output}.md and {config.output}.json")


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Config)))
