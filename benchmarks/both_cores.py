"""Both cores: each -fast preset serial and pipelined, its envs in one process (sync) or split over two
(--vector-mode split), against its 2-core limit, in interleaved rounds.

    python benchmarks/both_cores.py                 # 3 rounds of the three -fast presets (about 20 min on 2 cores)
    python benchmarks/both_cores.py --quick         # tiny windows, to check that everything runs

Each round measures, one after the other, for each case:
  1. the env ceilings: the preset's vector env under random actions drawn beforehand, in one process
     (sync) and split over two (split: half the envs in a helper process, in lockstep);
  2. the trainer in four layouts: serial or --pipeline, sync or split (throughput.measure_trainer: SPS
     over whole cycles after a warm-up, the shares of wall time the script logs, the cores its process
     tree kept busy);
  3. the 2-core limit: the whole run's CPU work spread over both cores. Per env step, the env's CPU
     seconds at its one-process random-action rate (1 / sync ceiling) and the serial sync run's acting,
     update and other seconds (its logged shares over its SPS: one process, so CPU seconds), all halved:
     limit = 2 / (1 / sync ceiling + act + update + other). The split ceiling is below twice the sync
     one (the halves wait for each other every step), so env stepping on two processes cannot beat
     this limit; a layout reaches it only where both cores do the run's work, nothing else, all the time.
Every trainer row is given as a fraction of the limit and of the serial sync run of its round.
Nothing else should run beside it. Writes <output>.json and <output>.md.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import torch
import tyro

from common import check_cases, make_folder, script_module
from throughput import case_args, measure_ceiling, measure_trainer

CASES = ["ppo:lunarlander-fast", "ppo_continuous:bipedalwalker-fast", "ddqn:cartpole-fast"]
LAYOUTS = [("sync", False), ("split", False), ("sync", True), ("split", True)]  # (vector mode, pipelined)


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs, each at its preset's number of envs"""
    rounds: int = 3
    """interleaved rounds: each measures every case in every layout"""
    min_steps: int = 60_000
    """at least this many env steps in each trainer's timed window"""
    ceiling_steps: int = 30_000
    """env steps of each random-action ceiling"""
    quick: bool = False
    """tiny windows and one round, to check that everything runs"""
    rewrite: bool = False
    """measure nothing: write <output>.md again from <output>.json (its limits recomputed)"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "both_cores")
    """path prefix of the JSON and Markdown files"""


def two_core_limit(sync_ceiling_sps: float, act_s: float, update_s: float, other_s: float) -> float:
    """Env steps per second with a step's CPU seconds (the env's at the one-process ceiling, acting,
    update, other, per env step) spread evenly over two cores."""
    return 2.0 / (1.0 / sync_ceiling_sps + act_s + update_s + other_s)


def limit_of(row: dict) -> float:
    serial = row["layouts"]["sync"]
    per_step = {phase: serial[f"{phase}_share"] / serial["sps"] for phase in ("act", "update", "other")}
    return two_core_limit(row["ceiling_sync_sps"], per_step["act"], per_step["update"], per_step["other"])


def measure_round(name: str, preset: str, config: Config, runs_dir: str) -> dict:
    script = script_module(name)
    num_envs = script.PRESETS[preset].args.num_envs
    min_steps = 500 if config.quick else config.min_steps
    ceiling_steps = 500 if config.quick else config.ceiling_steps
    row = {"case": f"{name}:{preset}", "num_envs": num_envs, "layouts": {}}
    for mode in ("sync", "split"):
        args = case_args(script, preset, mode, num_envs, runs_dir, config.quick)
        row[f"ceiling_{mode}_sps"] = measure_ceiling(script, args, ceiling_steps)
    for mode, pipeline in LAYOUTS:
        args = case_args(script, preset, mode, num_envs, runs_dir, config.quick, pipeline)
        sps, shares, cores_busy = measure_trainer(name, args, min_steps)
        row["layouts"][f"{mode}{' pipelined' if pipeline else ''}"] = {"sps": sps, "cores_busy": cores_busy,
                                                                        **{f"{k}_share": v for k, v in shares.items()}}
    row["limit_sps"] = limit_of(row)
    print(json.dumps(row), flush=True)
    return row


def main(config: Config) -> list[dict]:
    if config.rewrite:
        with open(config.output + ".json") as f:
            rounds = json.load(f)["rounds"]
        for row in (row for cases in rounds for row in cases):
            row["limit_sps"] = limit_of(row)
        write(rounds, config.output)
        return rounds
    torch.set_num_threads(1)
    pairs = check_cases("both_cores.py", config.cases)
    make_folder("both_cores.py", os.path.dirname(os.path.abspath(config.output)), "--output's folder")
    runs_dir = tempfile.mkdtemp(prefix="both-cores-runs-")
    rounds = [[measure_round(name, preset, config, runs_dir) for name, preset in pairs]
              for _ in range(1 if config.quick else config.rounds)]
    write(rounds, config.output)
    return rounds


def write(rounds: list[list[dict]], output: str) -> None:
    with open(output + ".json", "w") as f:
        json.dump({"torch": torch.__version__, "cpus": os.cpu_count(), "rounds": rounds}, f, indent=1)
    layouts = [f"{mode}{' pipelined' if pipeline else ''}" for mode, pipeline in LAYOUTS]
    lines = [f"Measured on {os.cpu_count()} CPU cores, torch {torch.__version__}, one torch thread, by "
             "[both_cores.py](../both_cores.py), the rounds one after the other. SPS: env steps per second over whole "
             "cycles after a warm-up; x serial: over the serial sync run of the same round; of limit: over the "
             "round's 2-core limit (the env's CPU seconds at the sync ceiling and the serial run's other CPU seconds, "
             "spread over two cores); cores: the CPU seconds of the trainer's process tree over its wall seconds.", ""]
    for i, cases in enumerate(rounds):
        lines += [f"Round {i + 1}", "", "| case | envs | ceiling sync | ceiling split | 2-core limit | layout | SPS "
                  "| x serial | of limit | cores | env | act | update |", "|-|-|-|-|-|-|-|-|-|-|-|-|-|"]
        for row in cases:
            serial = row["layouts"]["sync"]["sps"]
            for layout in layouts:
                m = row["layouts"][layout]
                head = (f"| {row['case']} | {row['num_envs']} | {row['ceiling_sync_sps']:.0f} | "
                        f"{row['ceiling_split_sps']:.0f} | {row['limit_sps']:.0f} |" if layout == layouts[0]
                        else "| | | | | |")
                shares = " | ".join(f"{100 * m[f'{phase}_share']:.0f}%" for phase in ("env", "act", "update"))
                lines.append(f"{head} {layout} | {m['sps']:.0f} | {m['sps'] / serial:.2f} | "
                             f"{m['sps'] / row['limit_sps']:.2f} | {m['cores_busy']:.2f} | {shares} |")
        lines.append("")
    summary = ["Over the rounds (min - max):", "", "| case | layout | x serial | of limit | cores |", "|-|-|-|-|-|"]
    for j, row in enumerate(rounds[0]):
        for layout in layouts:
            ratios = [r[j]["layouts"][layout]["sps"] / r[j]["layouts"]["sync"]["sps"] for r in rounds]
            limits = [r[j]["layouts"][layout]["sps"] / r[j]["limit_sps"] for r in rounds]
            cores = [r[j]["layouts"][layout]["cores_busy"] for r in rounds]
            summary.append(f"| {row['case']} | {layout} | {min(ratios):.2f} - {max(ratios):.2f} | "
                           f"{min(limits):.2f} - {max(limits):.2f} | {min(cores):.2f} - {max(cores):.2f} |")
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines + summary) + "\n")
    print("\n".join(summary))


if __name__ == "__main__":
    main(tyro.cli(Config))
