"""Both cores: each -fast preset serial and pipelined, its envs in one process (sync) or split over two
(--vector-mode split), or over two collector processes (--num-collectors 2), against its 2-core limit,
in interleaved rounds.

    python benchmarks/both_cores.py                 # 3 rounds of the three -fast presets (about 20 min on 2 cores)
    python benchmarks/both_cores.py --quick         # tiny windows, to check that everything runs

Each round measures, one after the other, for each case:
  1. the env ceilings: the preset's vector env under random actions drawn beforehand, in one process
     (sync) and split over two (split: half the envs in a helper process, in lockstep);
  2. the trainer in four layouts (and pipelined with two collectors for --collectors-cases, on
     EnvPool for --envpool-cases): serial or --pipeline, sync or split (throughput.measure_trainer: SPS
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
from cleanrl_style.plumbing.envs import EnvPoolVectorEnv
from throughput import case_args, measure_ceiling, measure_trainer

CASES = ["ppo:lunarlander-fast", "ppo_continuous:bipedalwalker-fast", "ddqn:cartpole-fast"]
# (vector mode, pipelined, collector processes)
LAYOUTS = [("sync", False, 1), ("split", False, 1), ("sync", True, 1), ("split", True, 1)]
ENVPOOL_LAYOUTS = [("envpool", False, 1), ("envpool", True, 1)]  # for --envpool-cases
COLLECTORS_LAYOUTS = [("sync", True, 2)]  # for --collectors-cases


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs, each at its preset's number of envs"""
    envpool_cases: list[str] = field(default_factory=lambda: ["ppo:lunarlander-fast"])
    """of those, the ones also measured with --vector-mode envpool, serial and pipelined"""
    collectors_cases: list[str] = field(default_factory=lambda: ["ppo:lunarlander-fast"])
    """of those, the ones also measured pipelined with two collector processes (--num-collectors 2)"""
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


def limit_of(row: dict, mode: str = "sync") -> float:
    """The 2-core limit of the case's envs in `mode`: sync (the env's CPU seconds at the one-process
    ceiling) or envpool (at its one-thread ceiling), with the serial run's other seconds in that mode."""
    serial = row["layouts"][mode]
    per_step = {phase: serial[f"{phase}_share"] / serial["sps"] for phase in ("act", "update", "other")}
    ceiling = row["ceiling_sync_sps"] if mode == "sync" else row["ceiling_envpool_one_thread_sps"]
    return two_core_limit(ceiling, per_step["act"], per_step["update"], per_step["other"])


def layouts_of(name: str, config: Config) -> list[tuple[str, bool, int]]:
    return (LAYOUTS + (ENVPOOL_LAYOUTS if name in config.envpool_cases else [])
            + (COLLECTORS_LAYOUTS if name in config.collectors_cases else []))


def layout_name(mode: str, pipeline: bool, collectors: int) -> str:
    return f"{mode}{' pipelined' if pipeline else ''}{f' x{collectors} collectors' if collectors > 1 else ''}"


def measure_round(name: str, preset: str, config: Config, runs_dir: str) -> dict:
    script = script_module(name)
    num_envs = script.PRESETS[preset].args.num_envs
    min_steps = 500 if config.quick else config.min_steps
    ceiling_steps = 500 if config.quick else config.ceiling_steps
    row = {"case": f"{name}:{preset}", "num_envs": num_envs, "layouts": {}}
    layouts = layouts_of(f"{name}:{preset}", config)
    for mode in dict.fromkeys(mode for mode, _, _ in layouts):
        args = case_args(script, preset, mode, num_envs, runs_dir, config.quick)
        row[f"ceiling_{mode}_sps"] = measure_ceiling(script, args, ceiling_steps)
        if mode == "envpool":  # its CPU seconds a step: one thread, as beside a pipelined learner on 2 cores
            one_thread = EnvPoolVectorEnv(args.env_id, num_envs, args.seed, args.max_episode_steps, num_threads=1)
            row["ceiling_envpool_one_thread_sps"] = measure_ceiling(script, args, ceiling_steps, one_thread)
    for mode, pipeline, collectors in layouts:
        args = case_args(script, preset, mode, num_envs, runs_dir, config.quick, pipeline)
        if collectors > 1:
            args = dataclasses.replace(args, num_collectors=collectors)
        sps, shares, cores_busy, processes = measure_trainer(name, args, min_steps)
        row["layouts"][layout_name(mode, pipeline, collectors)] = {
            "sps": sps, "cores_busy": cores_busy, **{f"{k}_share": v for k, v in shares.items()},
            "processes": processes}
    row["limit_sps"] = limit_of(row)
    if "envpool" in row["layouts"]:
        row["limit_envpool_sps"] = limit_of(row, "envpool")
    print(json.dumps(row), flush=True)
    return row


def main(config: Config) -> list[dict]:
    if config.rewrite:
        with open(config.output + ".json") as f:
            rounds = json.load(f)["rounds"]
        for row in (row for cases in rounds for row in cases):
            row["limit_sps"] = limit_of(row)
            if "envpool" in row["layouts"]:
                row["limit_envpool_sps"] = limit_of(row, "envpool")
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
    lines = [f"Measured on {os.cpu_count()} CPU cores, torch {torch.__version__}, one torch thread, by "
             "[both_cores.py](../both_cores.py), the rounds one after the other. Ceilings: the vector env alone under "
             "random actions (envpool: its own thread count, and one thread for its CPU seconds a step). 2-core limit: "
             "the env's CPU seconds a step (sync ceiling; envpool rows: its one-thread ceiling) and the serial run's "
             "other CPU seconds a step, spread over two cores. SPS: env steps per second over whole cycles after a "
             "warm-up; x serial: over the serial sync run of the same round; of limit: over its mode's 2-core limit; "
             "cores: the CPU seconds of the trainer's process tree over its wall seconds; env, act, update: the shares "
             "of wall time the script logs (pipelined: env and act are the collector's, update the learner's).", "",
             "Per process, over the same window: cores, the seconds its threads ran over the wall seconds; on a core, "
             "waiting for one (runnable while both cores were taken) and blocked (the rest: waiting on another "
             "process) as shares of wall time, per process (a multi-threaded process, EnvPool's collector, counts "
             "its threads, so its first two may pass 100%). The env helper's time on a core includes its spin while "
             "it waits for the next step (at most 0.5 ms, yielding).", ""]
    for i, cases in enumerate(rounds):
        lines += [f"Round {i + 1}", "", "| case | envs | ceiling sync | ceiling split | ceiling envpool | envpool one "
                  "thread | 2-core limit | envpool 2-core limit |", "|-|-|-|-|-|-|-|-|"]
        for row in cases:
            cells = [f"{row[key]:.0f}" if key in row else "-" for key in (
                "ceiling_sync_sps", "ceiling_split_sps", "ceiling_envpool_sps", "ceiling_envpool_one_thread_sps",
                "limit_sps", "limit_envpool_sps")]
            lines.append(f"| {row['case']} | {row['num_envs']} | " + " | ".join(cells) + " |")
        lines += ["", "| case | layout | SPS | x serial | of limit | cores | env | act | update |",
                  "|-|-|-|-|-|-|-|-|-|"]
        processes = ["| case | layout | process | cores | on a core | waiting for a core | blocked |", "|-|-|-|-|-|-|-|"]
        for row in cases:
            serial = row["layouts"]["sync"]["sps"]
            for j, (layout, m) in enumerate(row["layouts"].items()):
                limit = row["limit_envpool_sps"] if layout.startswith("envpool") else row["limit_sps"]
                shares = " | ".join(f"{100 * m[f'{phase}_share']:.0f}%" for phase in ("env", "act", "update"))
                lines.append(f"| {row['case'] if j == 0 else ''} | {layout} | {m['sps']:.0f} | {m['sps'] / serial:.2f} "
                             f"| {m['sps'] / limit:.2f} | {m['cores_busy']:.2f} | {shares} |")
                for k, process in enumerate(m.get("processes", [])):
                    count = f" x {process['count']}" if process["count"] > 1 else ""
                    processes.append(
                        f"| {row['case'] if j == k == 0 else ''} | {layout if k == 0 else ''} | "
                        f"{process['process']}{count} | {process['cores']:.2f} | {100 * process['on_core']:.0f}% | "
                        f"{100 * process['waiting_for_core']:.0f}% | {100 * process['blocked']:.0f}% |")
        lines += [""] + processes + [""]
    summary = ["Over the rounds (min - max):", "", "| case | layout | x serial | of limit | cores |", "|-|-|-|-|-|"]
    for j, row in enumerate(rounds[0]):
        for layout in row["layouts"]:
            limit = "limit_envpool_sps" if layout.startswith("envpool") else "limit_sps"
            ratios = [r[j]["layouts"][layout]["sps"] / r[j]["layouts"]["sync"]["sps"] for r in rounds]
            limits = [r[j]["layouts"][layout]["sps"] / r[j][limit] for r in rounds]
            cores = [r[j]["layouts"][layout]["cores_busy"] for r in rounds]
            summary.append(f"| {row['case']} | {layout} | {min(ratios):.2f} - {max(ratios):.2f} | "
                           f"{min(limits):.2f} - {max(limits):.2f} | {min(cores):.2f} - {max(cores):.2f} |")
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines + summary) + "\n")
    print("\n".join(summary))


if __name__ == "__main__":
    main(tyro.cli(Config))
