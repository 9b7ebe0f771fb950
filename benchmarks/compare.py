"""Sweeps of the same presets side by side: what a change of flags does to learning and time.

    python benchmarks/reproduce.py --sweep pipeline-serial --presets ppo:lunarlander-fast --seeds 3 --workers 1
    python benchmarks/reproduce.py --sweep pipeline-on --presets ppo:lunarlander-fast --seeds 3 --workers 1 \\
        --extra='--pipeline'
    python benchmarks/compare.py --sweeps pipeline-serial pipeline-on --labels serial pipelined \\
        --output results/pipeline

For every preset the sweeps share: per sweep, the final return (the mean of the last 100
episodes of each seed; mean +/- std over seeds), the best 100-episode mean, the deterministic
evaluation of the final policies where the runs made one, SPS, wall seconds, and
the wall seconds until the 100-episode mean first reached the env's solved level; then whether
every seed of each later sweep ended within the first sweep's spread over seeds (its lowest to
its highest final return), or above it. One figure per preset: every sweep's mean +/- std
against environment steps and against wall seconds. Writes <output>/table.md and the PNGs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import tyro

from common import (RECORDS_DIR, RUNS_DIR, evaluation_means, fail, final_return, load_sweep, make_folder, mean_std,
                    script_presets, seconds_to_reach)
from plot import SOLVED, X_LABELS, draw, save


@dataclass
class Config:
    sweeps: list[str] = field(default_factory=lambda: ["pipeline-serial", "pipeline-on"])
    """the sweeps' names (two or more), as given to reproduce.py: the reference first"""
    labels: list[str] = field(default_factory=lambda: ["serial", "pipelined"])
    """what each sweep changed, for the table and the legends"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps (runs/ at the top of the repository)"""
    records_root: str = RECORDS_DIR
    """the sweeps' records (reproduce.py --records-root), read for seeds without a run folder under --runs-root"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "pipeline")
    """where table.md and the PNGs go"""
    smooth: int = 20
    """each seed's returns are averaged over this many episodes before the mean over seeds"""


def verdict(reference: list[float], other: list[float]) -> str:
    """Where the other sweep's seeds ended against the reference's spread over seeds."""
    low, high = min(reference), max(reference)
    if all(low <= value <= high for value in other):
        return "within"
    if all(value >= low for value in other):
        return "within or above"
    return f"{sum(value < low for value in other)} of {len(other)} seeds below"


def solved_text(runs, threshold: float | None) -> str:
    if threshold is None:
        return "-"
    times = [seconds_to_reach(run.returns, run.seconds, threshold) for run in runs]
    reached = [t for t in times if t is not None]
    return f"{np.mean(reached):.0f} ({len(reached)}/{len(runs)})" if reached else f"never (0/{len(runs)})"


def shared(sweeps: list[dict]) -> list[tuple[str, str]]:
    """The presets that every sweep has finished runs of."""
    return sorted(set.intersection(*(set(sweep) for sweep in sweeps)))


def evaluation_text(runs) -> tuple[str, str]:
    """The deterministic evaluation of the final policies: mean +/- std over seeds of each seed's
    mean, and each seed's, or 'not evaluated' where no run evaluated."""
    means = evaluation_means(runs)
    if not means:
        return "not evaluated", "-"
    return mean_std(means), ", ".join(f"{v:.1f}" for v in means)


def rows(sweeps: list[dict], labels: list[str]) -> list[str]:
    lines = ["| script:preset | run | seeds | final return (last 100) | best 100-episode mean | evaluation return "
             "| SPS | wall s | s to reach solved (seeds) | seeds' final returns | seeds' evaluation returns "
             "| against the first |",
             "|-|-|-|-|-|-|-|-|-|-|-|-|"]
    for key in shared(sweeps):
        finals = [[final_return(run) for run in sweep[key]] for sweep in sweeps]
        for i, (sweep, label) in enumerate(zip(sweeps, labels)):
            runs = sweep[key]
            threshold = SOLVED.get(script_presets(key[0])[key[1]].args.env_id)
            best = [run.summary["best_recent_return"] for run in runs]
            sps = [run.summary["sps"] for run in runs]
            seconds = [run.summary["seconds"] for run in runs]
            evaluation, evaluations = evaluation_text(runs)
            lines.append(f"| {key[0]}:{key[1]} | {label} | {len(runs)} | {mean_std(finals[i])} | {mean_std(best)} | "
                         f"{evaluation} | {np.mean(sps):.0f} | {np.mean(seconds):.0f} | {solved_text(runs, threshold)} | "
                         f"{', '.join(f'{v:.1f}' for v in finals[i])} | {evaluations} | "
                         f"{'-' if i == 0 else verdict(finals[0], finals[i])} |")
    return lines


def figures(sweeps: list[dict], labels: list[str], config: Config) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for script, preset in shared(sweeps):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
        for ax, x in zip(axes, ("steps", "seconds")):
            for sweep, label in zip(sweeps, labels):
                draw(ax, sweep[(script, preset)], x, config.smooth, label)
            ax.set(xlabel=X_LABELS[x])
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[0].set_ylabel(f"episodic return (mean of {config.smooth}), mean +/- std")
        fig.suptitle(f"{script}.py {preset}: {' against '.join(labels)}", fontsize=10)
        written.append(save(fig, config.output, f"{script}_{preset}.png"))
    return written


def main(config: Config) -> list[str]:
    if len(config.sweeps) < 2 or len(config.labels) != len(config.sweeps):
        fail("compare.py", "--sweeps takes two names or more, and --labels one per sweep")
    sweeps = [load_sweep(config.runs_root, name, config.records_root) for name in config.sweeps]
    if not shared(sweeps):
        fail("compare.py", f"the sweeps {' and '.join(config.sweeps)} have no finished preset in common")
    make_folder("compare.py", config.output, "--output")
    lines = rows(sweeps, config.labels)
    names = ", ".join(f"`{name}`" for name in config.sweeps)
    header = [f"# {', '.join(config.labels[1:])} against {config.labels[0]}", "",
              f"Sweeps {names}, written by `benchmarks/compare.py`.", ""]
    with open(os.path.join(config.output, "table.md"), "w") as f:
        f.write("\n".join(header + lines) + "\n")
    print("\n".join(lines))
    return figures(sweeps, config.labels, config)


if __name__ == "__main__":
    main(tyro.cli(Config))
