"""Steps per second of ppo.py against CleanRL's ppo.py at CleanRL's own settings, side by side.

    python benchmarks/versus_cleanrl.py --cleanrl-script PATH/TO/cleanrl/ppo.py   # 3 rounds, about 4 minutes

CleanRL's script is not part of this project: give the path of a copy of `cleanrl/ppo.py`
(github.com/vwxyzjn/cleanrl). On gymnasium 1.x it needs two edits to run as written for gym
0.26: its SyncVectorEnv made with `autoreset_mode=gym.vector.AutoresetMode.SAME_STEP` (the
reset it expects), episodes read through `infos["_episode"]`; and it must take `--runs-dir`
(where its TensorBoard folder goes) and set `torch.set_num_threads(1)` as ours do. It must
print `SPS: N` at its end (CleanRL prints it after every update; the last counts).

Each round runs, one after the other: CleanRL's script, ppo.py with `--pipeline`, ppo.py
serial and, where EnvPool is installed, ppo.py with `--pipeline --vector-mode envpool` (EnvPool's
C++ LunarLander in place of gymnasium's, beyond CleanRL's settings), every run `--total-timesteps` steps of LunarLander-v3 at CleanRL's settings (8 envs x
256 steps, 8 minibatches x 10 epochs, GAE 0.95, normalised advantages, gradient clip 0.5:
ppo.py's `lunarlander-fast` shape; its own flags for rewards and bootstrapping stay as the
preset has them). The SPS are each script's own (steps over the seconds since its loop began).
Nothing else should run beside it. Writes <output>.json and <output>.md.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass

import numpy as np
import tyro

from cleanrl_style.plumbing.runfolder import read_completed
from common import make_folder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass
class Config:
    cleanrl_script: str
    """path of CleanRL's ppo.py, edited for gymnasium 1.x (see the module docstring)"""
    rounds: int = 3
    """rounds of the three runs, interleaved"""
    total_timesteps: int = 200_000
    """environment steps of every run"""
    seed: int = 1
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "versus_cleanrl")
    """where to write the results (.json and .md are added)"""


def run_cleanrl(config: Config, runs_dir: str) -> int:
    result = subprocess.run([sys.executable, config.cleanrl_script, "--env-id", "LunarLander-v3", "--num-envs", "8",
                             "--num-steps", "256", "--num-minibatches", "8", "--update-epochs", "10",
                             "--total-timesteps", str(config.total_timesteps), "--seed", str(config.seed),
                             "--runs-dir", runs_dir], capture_output=True, text=True, env={**os.environ, **ONE_THREAD})
    found = re.findall(r"SPS: (\d+)", result.stdout)
    if result.returncode != 0 or not found:
        sys.exit(f"versus_cleanrl.py: {config.cleanrl_script} failed (exit {result.returncode}): "
                 f"{result.stderr.strip().splitlines()[-1:] or result.stdout[-200:]}")
    return int(found[-1])


# ppo.py's layouts, by the row's name: its flags beyond lunarlander-fast's
OURS = {"ppo.py lunarlander-fast --pipeline": ["--pipeline"], "ppo.py lunarlander-fast (serial)": ["--no-pipeline"],
        "ppo.py lunarlander-fast --pipeline --vector-mode envpool": ["--pipeline", "--vector-mode", "envpool"]}


def run_ours(config: Config, runs_dir: str, flags: list[str]) -> int:
    result = subprocess.run([sys.executable, os.path.join(ROOT, "cleanrl_style", "ppo.py"), "lunarlander-fast",
                             "--total-timesteps", str(config.total_timesteps), "--seed", str(config.seed),
                             *flags, "--eval-episodes", "0", "--checkpoint-frequency", "0", "--runs-dir", runs_dir],
                            capture_output=True, text=True, env={**os.environ, **ONE_THREAD})
    if result.returncode != 0:
        sys.exit(f"versus_cleanrl.py: ppo.py failed (exit {result.returncode}): {result.stderr.strip()[-300:]}")
    (run_dir,) = [os.path.join(runs_dir, name) for name in os.listdir(runs_dir)]
    return int(read_completed(run_dir)["sps"])


def main(config: Config) -> dict:
    if not os.path.isfile(config.cleanrl_script):
        sys.exit(f"versus_cleanrl.py: --cleanrl-script {config.cleanrl_script} is no file")
    make_folder("versus_cleanrl.py", os.path.dirname(config.output) or ".", "--output's folder")
    try:
        import envpool  # noqa: F401
        ours = list(OURS)
    except ImportError:
        ours = list(OURS)[:2]
    sps = {"CleanRL ppo.py": [], **{name: [] for name in ours}}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(config.rounds):
            for layout, name in enumerate(sps):
                runs_dir = os.path.join(scratch, f"round-{round_}-layout-{layout}")
                os.makedirs(runs_dir)
                if name.startswith("CleanRL"):
                    sps[name].append(run_cleanrl(config, runs_dir))
                else:
                    sps[name].append(run_ours(config, runs_dir, OURS[name]))
                print(f"round {round_ + 1}: {name}: {sps[name][-1]} SPS", flush=True)
    reference = float(np.mean(sps["CleanRL ppo.py"]))
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    # each round's ratio to CleanRL's run of the same round, as well as the means'
    per_round = {name: [round(value / cleanrl, 2) for value, cleanrl in zip(values, sps["CleanRL ppo.py"])]
                 for name, values in sps.items()}
    results = {"machine": machine, "total_timesteps": config.total_timesteps, "seed": config.seed, "sps": sps,
               "ratio_to_cleanrl": {name: round(float(np.mean(values)) / reference, 2) for name, values in sps.items()},
               "ratio_per_round": per_round}
    with open(config.output + ".json", "w") as f:
        json.dump(results, f, indent=2)
    lines = ["# ppo.py against CleanRL's ppo.py, side by side", "",
             f"`python benchmarks/versus_cleanrl.py` on {machine}, nothing else running: {config.rounds} rounds, each "
             f"CleanRL's ppo.py, then ppo.py pipelined, serial and pipelined on EnvPool's envs; LunarLander-v3, "
             f"{config.total_timesteps} steps, "
             "8 envs x 256 steps, 8 minibatches x 10 epochs, one torch thread, seed "
             f"{config.seed}. SPS as each script reports it.", "",
             "| script | SPS per round | mean SPS | of CleanRL's (means) | of CleanRL's, each round |", "|-|-|-|-|-|"]
    for name, values in sps.items():
        lines.append(f"| {name} | {', '.join(str(v) for v in values)} | {np.mean(values):.0f} | "
                     f"{results['ratio_to_cleanrl'][name]:.2f}x | "
                     f"{', '.join(f'{r:.2f}x' for r in per_round[name])} |")
    with open(config.output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
