"""Train presets over several seeds, one run at a time, and tabulate what they reach.

    python benchmarks/presets.py --script ddqn --presets cartpole cartpole-fast --seeds 1 2 3

Prints (and with --output writes) a Markdown table: per preset, the final return (mean of the
last 100 episodes, mean +/- std over seeds), wall seconds, SPS, and the wall seconds until the
100-episode mean first reached --threshold.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field

import numpy as np
import tyro

from common import load_script, seconds_to_reach


@dataclass
class Config:
    script: str = "ddqn"
    """which script of cleanrl_style/ to run"""
    presets: list[str] = field(default_factory=lambda: ["cartpole"])
    """the presets to train"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """one run per seed"""
    threshold: float = 475.0
    """the 100-episode mean return whose wall time-to-reach is reported"""
    runs_dir: str = "runs/benchmarks"
    """where the runs' TensorBoard folders go"""
    output: str | None = None
    """also write the table to this Markdown file"""
    overrides: str = ""
    """extra flags for every run, as one string after '=': --overrides='--gamma 0.999 --num-envs 16'"""


def mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.1f} +/- {np.std(values):.1f}"


def main(config: Config) -> str:
    script = load_script(config.script)
    rows = ["| preset | seeds | steps | final return (last 100) | wall s | SPS | s to reach {:g} |".format(config.threshold),
            "|-|-|-|-|-|-|-|"]
    for preset in config.presets:
        finals, seconds, sps, reach, steps = [], [], [], [], []
        for seed in config.seeds:
            args = script.cli([preset, "--seed", str(seed), "--runs-dir", config.runs_dir, *shlex.split(config.overrides)])
            summary = script.main(args)
            finals.append(summary["mean_recent_return"])
            seconds.append(summary["seconds"])
            sps.append(summary["sps"])
            steps.append(summary["global_step"])
            reached = seconds_to_reach(summary["episode_returns"], summary["episode_seconds"], config.threshold)
            reach.append(reached)
            print(f"{preset} seed {seed}: final {finals[-1]:.1f}, {seconds[-1]:.0f} s, SPS {sps[-1]}, reached {reached}",
                  flush=True)
        hit = [r for r in reach if r is not None]
        reach_text = f"{np.mean(hit):.0f} ({len(hit)}/{len(reach)} seeds)" if hit else f"never (0/{len(reach)})"
        rows.append(f"| {preset} | {len(config.seeds)} | {np.mean(steps):.0f} | {mean_std(finals)} | {np.mean(seconds):.0f} | "
                    f"{np.mean(sps):.0f} | {reach_text} |")
    table = "\n".join(rows)
    print(table)
    if config.output:
        with open(config.output, "w") as f:
            f.write(table + "\n")
    return table


if __name__ == "__main__":
    main(tyro.cli(Config))
