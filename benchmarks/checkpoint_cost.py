"""What checkpoints cost: the seconds each one takes, its size, and its share of a run's wall time
at the default --checkpoint-frequency.

    python benchmarks/checkpoint_cost.py           # every case (about 3 minutes on 2 cores)
    python benchmarks/checkpoint_cost.py --quick   # short runs, to check that everything runs

For each case (a script with one of its presets) it runs the script in this process, one torch
thread, for the case's environment steps with a checkpoint every fifth of them, and reads the
seconds of each checkpoint and the run's SPS from the run's summary. A DDQN checkpoint holds the
whole replay memory, so each DDQN run is long enough to fill it before its last checkpoint. The
share of wall time at the default frequency is the mean seconds per checkpoint over the seconds
the run takes for that many steps (the frequency over the SPS).
Writes <output>.json and <output>.md.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import torch
import tyro

from cleanrl_style.plumbing.checkpoints import CHECKPOINT
from common import check_cases, make_folder, script_module

# script:preset and the environment steps it runs (DDQN: at least its replay memory's capacity)
CASES = {"ddqn:cartpole": 20_000, "ddqn:lunarlander": 20_000, "ddqn:lunarlander-fast": 60_000,
         "ppo:lunarlander": 40_000, "ppo:lunarlander-fast": 40_000, "ppo_continuous:bipedalwalker": 30_000,
         "ppo_continuous:bipedalwalker-fast": 40_000}


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs to measure"""
    quick: bool = False
    """a few thousand steps per case, to check that everything runs"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "checkpoint_cost")
    """path prefix of the JSON and Markdown files"""


def measure(name: str, preset: str, steps: int) -> dict:
    """One run of `steps` steps with 5 checkpoints and the final one; its checkpoint costs."""
    script = script_module(name)
    with tempfile.TemporaryDirectory() as runs_dir:
        flags = [preset, "--total-timesteps", str(steps), "--checkpoint-frequency", str(steps // 5), "--runs-dir",
                 runs_dir, "--torch-threads", "1"] + (["--total-episodes", "1000000"] if name == "ddqn" else [])
        summary = script.main(*script.cli(flags))
        size = os.path.getsize(os.path.join(summary["run_dir"], CHECKPOINT))
    seconds = summary["checkpoint_seconds"]
    default = script.Args.checkpoint_frequency
    return {"case": f"{name}:{preset}", "steps": summary["global_step"], "checkpoints": len(seconds),
            "seconds_mean": float(np.mean(seconds)), "seconds_max": float(np.max(seconds)), "megabytes": size / 2**20,
            "sps": summary["sps"], "default_frequency": default,
            "share_at_default": float(np.mean(seconds)) / (default / summary["sps"])}


def write(rows: list[dict], output: str) -> None:
    with open(output + ".json", "w") as f:
        json.dump(rows, f, indent=1)
    lines = ["# What a checkpoint costs", "",
             "Written by `benchmarks/checkpoint_cost.py`: one run per case, one torch thread, a checkpoint every fifth",
             "of its steps and one at its end. The share is the mean seconds of a checkpoint over the wall seconds of",
             "the default frequency's steps at the run's SPS.", "",
             "| case | steps | checkpoints | seconds each (mean / max) | MiB | SPS | default frequency | share of wall time |",
             "|-|-|-|-|-|-|-|-|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['steps']} | {r['checkpoints']} | {r['seconds_mean']:.3f} / "
                     f"{r['seconds_max']:.3f} | {r['megabytes']:.2f} | {r['sps']} | {r['default_frequency']:,} | "
                     f"{100 * r['share_at_default']:.2f}% |")
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")


def main(config: Config) -> list[dict]:
    torch.set_num_threads(1)
    pairs = check_cases("checkpoint_cost.py", config.cases)
    make_folder("checkpoint_cost.py", os.path.dirname(os.path.abspath(config.output)), "--output's folder")
    rows = []
    for entry, (name, preset) in zip(config.cases, pairs):
        rows.append(measure(name, preset, 2000 if config.quick else CASES.get(entry, 40_000)))
        print(rows[-1])
    write(rows, config.output)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Config))
