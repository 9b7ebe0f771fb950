"""Whole runs of the -fast presets, the scripts here against those of another commit, on one machine:
what a user waits for, the update's compile included.

    python benchmarks/wall_time.py                      # against 739a120, the numpy update (about 25 minutes)
    python benchmarks/wall_time.py --rounds 2 --cases ppo:lunarlander-fast
    python benchmarks/wall_time.py --cold-compile         # each script's first compile, cold and warm cache

Each case runs, in every round, as three subprocesses one after the other (one torch thread, seed 1,
nothing else running): the other commit's scripts (taken out of git into a temporary folder and
run with it first on the path), these scripts with their default compiled update, and these with
`--no-compile`. The wall seconds run from the process's start to its exit (imports, env creation,
compiling and evaluation-free training); the SPS is the run's own (completed.json). The compile
seconds are those the run prints. The inductor cache (TORCHINDUCTOR_CACHE_DIR, by default
/tmp/torchinductor_<user>) is warm from the first round on. `--cold-compile` measures instead what a
first run on a fresh machine pays: each script's -fast preset for one update, its compile seconds
with an empty cache folder of its own, then again with that folder warm (<output>_cold.md).

Writes <output>.json and <output>.md.
"""

from __future__ import annotations

import io
import json
import os
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field

import tyro

from cleanrl_style.plumbing.runfolder import read_completed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEFORE = "739a120"  # the last commit whose scripts learn through the hand-derived numpy update
# script:preset, then the flags that make the case (bipedalwalker-fast at 20 of its 183 updates)
CASES = ["ppo:lunarlander-fast", "ppo:lunarlander-fast --no-pipeline", "ddqn:cartpole-fast",
         "ddqn:cartpole-fast --pipeline", "ppo_continuous:bipedalwalker-fast --total-timesteps 327680",
         "ppo_continuous:bipedalwalker-fast --total-timesteps 327680 --pipeline"]
VARIANTS = ("before", "compiled", "eager")


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """'script:preset [flags]' entries"""
    commit: str = BEFORE
    """the commit whose scripts run beside these"""
    rounds: int = 1
    """rounds of every case and variant, interleaved; the median counts"""
    cold_compile: bool = False
    """measure the first compile of each script with an empty inductor cache, then a warm one, instead"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "wall_time")
    """path prefix of the JSON and Markdown files"""


COLD_CASES = ["ddqn:cartpole-fast --total-timesteps 2000", "ppo:lunarlander-fast --total-timesteps 2048",
              "ppo_continuous:bipedalwalker-fast --total-timesteps 16384"]


def export_package(commit: str, folder: str) -> str:
    archive = subprocess.run(["git", "archive", commit, "cleanrl_style"], cwd=ROOT, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(folder, filter="data")
    return folder


def run(package_root: str, script: str, flags: list[str], runs_dir: str, **environment: str) -> dict:
    """One run to its end: its wall seconds, SPS, steps and the compile seconds it printed."""
    env = {**os.environ, "PYTHONPATH": package_root, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **environment}
    os.makedirs(runs_dir, exist_ok=True)
    before = set(os.listdir(runs_dir))
    start = time.perf_counter()
    result = subprocess.run([sys.executable, os.path.join(package_root, "cleanrl_style", f"{script}.py"), *flags,
                             "--runs-dir", runs_dir, "--seed", "1", "--torch-threads", "1"],
                            capture_output=True, text=True, env=env, cwd=ROOT)
    seconds = time.perf_counter() - start
    if result.returncode:
        raise RuntimeError(f"{script}.py {' '.join(flags)} failed:\n{result.stderr[-2000:]}")
    fallback = re.search(r"^cannot compile .*$", result.stderr, re.M)
    if fallback and "--no-compile" not in flags:  # an eager run timed as a compiled one would be a wrong row
        raise RuntimeError(f"{script}.py {' '.join(flags)} did not compile: {fallback.group(0)}")
    (new,) = set(os.listdir(runs_dir)) - before
    summary = read_completed(os.path.join(runs_dir, new))
    compiles = [float(x) for x in re.findall(r"^compiling [^:]+: ([\d.]+) s$", result.stderr, re.M)]
    return {"wall_s": seconds, "sps": summary["sps"], "global_step": summary["global_step"],
            "compile_s": sum(compiles)}


def cold_compile(config: Config) -> list[dict]:
    """Each case's compile seconds with an empty inductor cache of its own, then with it warm."""
    folder, rows = tempfile.mkdtemp(prefix="cold-compile-"), []
    for case in COLD_CASES:
        target, *flags = case.split()
        script, preset = target.split(":")
        cache = os.path.join(folder, f"cache-{script}")
        cold, warm = (run(ROOT, script, [preset, *flags], os.path.join(folder, "runs"), TORCHINDUCTOR_CACHE_DIR=cache)
                      for _ in range(2))
        rows.append({"case": case, "cold_compile_s": cold["compile_s"], "cold_wall_s": cold["wall_s"],
                     "warm_compile_s": warm["compile_s"], "warm_wall_s": warm["wall_s"]})
        print(rows[-1], flush=True)
    with open(config.output + "_cold.json", "w") as f:
        json.dump(rows, f, indent=1)
    lines = [f"The first compile of each script on {os.cpu_count()} CPU cores, one torch thread, with an empty inductor "
             "cache folder (TORCHINDUCTOR_CACHE_DIR), then the same run with it warm (benchmarks/wall_time.py "
             "--cold-compile); seconds as the run prints them, and the whole process's wall seconds.", "",
             "| case | cold: compile s | cold: wall s | warm: compile s | warm: wall s |", "|-|-|-|-|-|"]
    lines += [f"| {r['case']} | {r['cold_compile_s']:.1f} | {r['cold_wall_s']:.1f} | {r['warm_compile_s']:.1f} | "
              f"{r['warm_wall_s']:.1f} |" for r in rows]
    with open(config.output + "_cold.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main(config: Config) -> list[dict]:
    if config.cold_compile:
        return cold_compile(config)
    folder = tempfile.mkdtemp(prefix="wall-time-")
    before_root = export_package(config.commit, os.path.join(folder, "before"))
    roots = {"before": before_root, "compiled": ROOT, "eager": ROOT}
    results: dict[str, dict[str, list[dict]]] = {case: {v: [] for v in VARIANTS} for case in config.cases}
    for round_ in range(config.rounds):
        for case in config.cases:
            target, *flags = case.split()
            script, preset = target.split(":")
            for variant in VARIANTS:
                extra = ["--no-compile"] if variant == "eager" else []
                outcome = run(roots[variant], script, [preset, *flags, *extra], os.path.join(folder, "runs"))
                results[case][variant].append(outcome)
                print(round_, case, variant, outcome, flush=True)
    rows = []
    for case, variants in results.items():
        row = {"case": case}
        for variant, outcomes in variants.items():
            row[f"{variant}_wall_s"] = statistics.median(o["wall_s"] for o in outcomes)
            row[f"{variant}_sps"] = statistics.median(o["sps"] for o in outcomes)
            row[f"{variant}_rounds"] = outcomes
        row["compile_s"] = statistics.median(o["compile_s"] for o in variants["compiled"])
        row["steps"] = variants["compiled"][0]["global_step"]
        rows.append(row)
    write(rows, config)
    return rows


def write(rows: list[dict], config: Config) -> None:
    os.makedirs(os.path.dirname(config.output) or ".", exist_ok=True)
    with open(config.output + ".json", "w") as f:
        json.dump(rows, f, indent=1)
    lines = [f"Whole runs, seed 1, one torch thread, on {os.cpu_count()} CPU cores, one at a time, the median of "
             f"{config.rounds} interleaved round(s) (benchmarks/wall_time.py): the scripts of {config.commit} (the "
             "numpy update) against these, compiled (the default) and eager (`--no-compile`). Wall seconds from the "
             "process's start to its end, compile included.", "",
             "| case | steps | before: wall s (SPS) | compiled: wall s (SPS) | compiled/before | compile s | "
             "eager: wall s (SPS) | eager/before |", "|-|-|-|-|-|-|-|-|"]
    for row in rows:
        lines.append(f"| {row['case']} | {row['steps']} | {row['before_wall_s']:.1f} ({row['before_sps']}) | "
                     f"{row['compiled_wall_s']:.1f} ({row['compiled_sps']}) | "
                     f"{row['compiled_wall_s'] / row['before_wall_s']:.2f} | {row['compile_s']:.1f} | "
                     f"{row['eager_wall_s']:.1f} ({row['eager_sps']}) | {row['eager_wall_s'] / row['before_wall_s']:.2f} |")
    with open(config.output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Config))
