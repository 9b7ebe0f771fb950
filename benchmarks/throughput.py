"""Steps per second of each script against its vector env's own step rate, measured side by side.

    python benchmarks/throughput.py              # every case x vector mode x num_envs (31 min on 2 cores)
    python benchmarks/throughput.py --quick      # a small table in under a minute (what the tests run)
    python benchmarks/throughput.py --cases ppo:lunarlander-fast --num-envs 8 16 --vector-modes sync envpool

For each case (a script with one of its presets), vector mode and number of envs it measures, in
one process and one after the other:
  1. the ceiling: the same vector env stepped with random actions (drawn ahead of time);
  2. the trainer: the script's own `main` with the preset's update schedule, timed over whole
     rollout + update cycles after a warm-up (PPO) or a fixed number of steps after learning
     starts (DDQN); steps are counted as vector steps x envs, as for the ceiling;
  3. where the trainer's wall time goes: env step, action selection, update (returns and
     advantages included), logging, and the rest (storage and bookkeeping).
For ddqn it also times the script's full gradient step against a bare forward + backward +
Adam step of the same network on the same batch size.

Writes <output>.csv, <output>.md and <output>.png.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import tyro

from common import load_script

CASES = [
    "ddqn:cartpole", "ddqn:cartpole-fast", "ddqn:lunarlander-fast",
    "ppo:cartpole", "ppo:lunarlander", "ppo:lunarlander-fast",
    "ppo_continuous:bipedalwalker", "ppo_continuous:bipedalwalker-fast",
]
QUICK_CASES = ["ddqn:cartpole", "ppo:cartpole", "ppo_continuous:bipedalwalker-fast"]
PHASES = ["env", "act", "update", "logging", "other"]


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs to measure"""
    num_envs: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16])
    """vector env sizes; sizes that do not divide a PPO preset's update are skipped"""
    vector_modes: list[Literal["sync", "async", "native", "envpool"]] = field(
        default_factory=lambda: ["sync", "async", "native", "envpool"])
    """vector modes; a mode the env does not have (native: CartPole only) is skipped"""
    min_steps: int = 30_000
    """at least this many env steps in each timed window"""
    ceiling_steps: int = 30_000
    """env steps of the random-action ceiling"""
    floor_iterations: int = 2000
    """ddqn: gradient steps timed for the update floor"""
    quick: bool = False
    """a few small cases with tiny windows, to check that everything runs"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "throughput")
    """path prefix of the CSV, Markdown and PNG files (default: results/throughput beside this file)"""
    torch_threads: int = 1
    """torch threads in this process (the scripts' default)"""


class Stop(Exception):
    """Raised from the env's step once the timed window is complete."""


class Clock:
    """Accumulates wall time per phase, only while the window is open."""

    def __init__(self):
        self.open = False
        self.seconds = dict.fromkeys(PHASES, 0.0)

    def timed(self, phase: str, fn):
        def wrapper(*args, **kwargs):
            if not self.open:
                return fn(*args, **kwargs)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[phase] += time.perf_counter() - start

        return wrapper


class TimedVectorEnv:
    """Wraps a vector env: times its step, opens the window at vector step `start`, and stops
    the trainer at vector step `stop` (both counted from 0, so the window is whole cycles)."""

    def __init__(self, envs, clock: Clock, start: int, stop: int):
        self.envs, self.clock, self.start, self.stop = envs, clock, start, stop
        self.calls = 0
        self.window_start = self.window_end = None

    def __getattr__(self, name):
        return getattr(self.envs, name)

    def step(self, actions):
        if self.calls == self.start:
            self.clock.open = True
            self.window_start = time.perf_counter()
        if self.calls == self.stop:
            self.window_end = time.perf_counter()
            self.clock.open = False
            raise Stop
        self.calls += 1
        begin = time.perf_counter()
        result = self.envs.step(actions)
        if self.clock.open:
            self.clock.seconds["env"] += time.perf_counter() - begin
        return result


SCRIPTS = ("ddqn", "ppo", "ppo_continuous")


def parse_case(case: str) -> tuple[str, str]:
    script, _, preset = case.partition(":")
    if script not in SCRIPTS or not preset:
        raise SystemExit(f"throughput.py: error: a case is script:preset with a script in {SCRIPTS}, got '{case}'")
    return script, preset


def case_args(script, preset: str, mode: str, num_envs: int, runs_dir: str, quick: bool):
    """The preset's Args with this vector mode and size, or None where they cannot run."""
    args = dataclasses.replace(script.PRESETS[preset].args, vector_mode=mode, num_envs=num_envs, runs_dir=runs_dir,
                               torch_threads=1, capture_video=False, save_model=False, eval_episodes=0)
    if quick and hasattr(args, "update_timesteps"):
        args = dataclasses.replace(args, update_timesteps=64 * num_envs, num_minibatches=min(args.num_minibatches, 4),
                                   update_epochs=min(args.update_epochs, 2))
    if hasattr(args, "update_timesteps") and args.update_timesteps % num_envs:
        return None
    try:
        script.check_args(args)
        script.check_vector_mode(args)
    except ValueError:
        return None
    return args


def measure_ceiling(script, args, steps: int) -> float:
    """Env steps per second of the vector env alone, under random actions drawn beforehand."""
    envs = script.make_vector_env(args, tempfile.gettempdir())
    envs.action_space.seed(args.seed)
    actions = [envs.action_space.sample() for _ in range(64)]
    envs.reset(seed=args.seed)
    for i in range(50):  # warm-up
        envs.step(actions[i % 64])
    vector_steps = max(steps // args.num_envs, 1)
    start = time.perf_counter()
    for i in range(vector_steps):
        envs.step(actions[i % 64])
    seconds = time.perf_counter() - start
    envs.close()
    return vector_steps * args.num_envs / seconds


def measure_trainer(name: str, args, min_steps: int) -> tuple[float, dict[str, float]]:
    """The trainer's env steps per second over the window, and each phase's share of it."""
    script = load_script(name, fresh=True)  # a module of its own, patched below
    clock = Clock()
    if hasattr(args, "update_timesteps"):  # PPO: one warm-up cycle, then whole rollout + update cycles
        rollout = args.update_timesteps // args.num_envs
        cycles = max(1, math.ceil(min_steps / args.update_timesteps))
        start, stop = rollout, rollout * (1 + cycles)
        args = dataclasses.replace(args, total_timesteps=10**12)
        script.NumpyPolicy.act = clock.timed("act", script.NumpyPolicy.act)
        for fn in ("update_agent", "discounted_returns", "gae_advantages"):
            setattr(script, fn, clock.timed("update", getattr(script, fn)))
    else:  # DDQN: open the window once learning has started
        start = math.ceil(args.learning_starts / args.num_envs) + math.ceil(1000 / args.num_envs)
        stop = start + math.ceil(min_steps / args.num_envs)
        args = dataclasses.replace(args, total_timesteps=10**12, total_episodes=10**9)
        script.NumpyQNetwork.__call__ = clock.timed("act", script.NumpyQNetwork.__call__)
        script.ReplayBuffer.sample = clock.timed("update", script.ReplayBuffer.sample)
        script.gradient_step = clock.timed("update", script.gradient_step)

    class TimedWriter(script.SummaryWriter):
        add_scalar = clock.timed("logging", script.SummaryWriter.add_scalar)

    script.SummaryWriter = TimedWriter
    script.Progress.update = clock.timed("logging", script.Progress.update)
    made = {}
    make_vector_env = script.make_vector_env

    def make_timed(args_, run_dir):
        made["envs"] = TimedVectorEnv(make_vector_env(args_, run_dir), clock, start, stop)
        return made["envs"]

    script.make_vector_env = make_timed
    try:
        script.main(args)
    except Stop:
        pass
    envs = made["envs"]
    wall = envs.window_end - envs.window_start
    shares = {phase: clock.seconds[phase] / wall for phase in PHASES[:-1]}
    shares["other"] = 1.0 - sum(shares.values())
    return (stop - start) * args.num_envs / wall, shares


def measure_ddqn_floor(args, iterations: int) -> tuple[float, float]:
    """Milliseconds per gradient step: the script's (replay sampling, targets, loss, step) and a
    bare forward + backward + Adam step of the same network on a fixed batch of the same size."""
    script = load_script("ddqn", fresh=True)
    envs = script.make_vector_env(dataclasses.replace(args, num_envs=1, vector_mode="sync"), tempfile.gettempdir())
    obs_dim, n_actions = int(np.prod(envs.single_observation_space.shape)), int(envs.single_action_space.n)
    envs.close()
    rng = np.random.default_rng(0)
    rb = script.ReplayBuffer(args.buffer_size, obs_dim, seed=0)
    for _ in range(args.buffer_size // 100):
        rb.add(rng.normal(size=(100, obs_dim)).astype(np.float32), rng.integers(0, n_actions, 100), rng.normal(size=100),
               rng.normal(size=(100, obs_dim)).astype(np.float32), rng.random(100) < 0.05)
    q_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    target_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)

    def full_step():
        script.gradient_step(q_network, target_network, optimizer, rb.sample(args.batch_size), args.gamma, args.double_q)

    x = torch.randn(args.batch_size, obs_dim)
    a = torch.randint(0, n_actions, (args.batch_size, 1))
    y = torch.randn(args.batch_size)

    def bare_step():
        loss = ((q_network(x).gather(1, a).squeeze(1) - y) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    timings = []
    for step in (full_step, bare_step, full_step, bare_step):  # interleaved, the second pair counts
        for _ in range(200):
            step()
        start = time.perf_counter()
        for _ in range(iterations):
            step()
        timings.append((time.perf_counter() - start) / iterations * 1000)
    return timings[2], timings[3]


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(row["case"] for row in rows))
    columns = min(len(cases), 3)
    grid_rows = math.ceil(len(cases) / columns)
    figure, axes = plt.subplots(grid_rows, columns, figsize=(5 * columns, 3.8 * grid_rows), squeeze=False)
    colors = {"sync": "tab:blue", "async": "tab:orange", "native": "tab:green", "envpool": "tab:red"}
    for ax, case in zip(axes.flat, cases):
        for mode, color in colors.items():
            points = [row for row in rows if row["case"] == case and row["vector_mode"] == mode]
            if not points:
                continue
            envs = [row["num_envs"] for row in points]
            ax.plot(envs, [row["trainer_sps"] for row in points], "o-", color=color, label=f"{mode} trainer")
            ax.plot(envs, [row["ceiling_sps"] for row in points], "--", color=color, alpha=0.7, label=f"{mode} ceiling")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        env_id = next(row["env_id"] for row in rows if row["case"] == case)
        ax.set_title(f"{case} ({env_id})", fontsize=10)
        ax.set_xlabel("num_envs")
        ax.set_ylabel("env steps / s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(cases):]:
        ax.axis("off")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(config: Config) -> list[dict]:
    torch.set_num_threads(config.torch_threads)
    cases = QUICK_CASES if config.quick and config.cases == CASES else config.cases
    num_envs = [1, 2] if config.quick and config.num_envs == Config().num_envs else config.num_envs
    min_steps = 200 if config.quick else config.min_steps
    ceiling_steps = 500 if config.quick else config.ceiling_steps
    floor_iterations = 50 if config.quick else config.floor_iterations
    for case in cases:
        name, preset = parse_case(case)
        if preset not in load_script(name).PRESETS:
            raise SystemExit(f"throughput.py: error: {name}.py has no preset '{preset}'")

    rows, floors = [], []
    runs_dir = tempfile.mkdtemp(prefix="throughput-runs-")
    for case in cases:
        name, preset = parse_case(case)
        script = load_script(name)
        for mode in config.vector_modes:
            for n in num_envs:
                args = case_args(script, preset, mode, n, runs_dir, config.quick)
                if args is None:
                    continue
                ceiling = measure_ceiling(script, args, ceiling_steps)
                sps, shares = measure_trainer(name, args, min_steps)
                row = {"case": case, "env_id": args.env_id, "vector_mode": mode, "num_envs": n,
                       "ceiling_sps": round(ceiling), "trainer_sps": round(sps), "ratio": round(sps / ceiling, 3),
                       **{f"{phase}_share": round(share, 3) for phase, share in shares.items()}}
                rows.append(row)
                print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
        if name == "ddqn":
            full, bare = measure_ddqn_floor(script.PRESETS[preset].args, floor_iterations)
            floors.append({"case": case, "batch_size": script.PRESETS[preset].args.batch_size,
                           "full_update_ms": round(full, 4), "bare_update_ms": round(bare, 4),
                           "ratio": round(full / bare, 3)})
            print(floors[-1], flush=True)
    write(rows, floors, config.output)
    return rows


def write(rows: list[dict], floors: list[dict], output: str) -> None:
    os.makedirs(os.path.dirname(output) or ".", exist_ok=True)
    with open(output + ".csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        f"Measured on {os.cpu_count()} CPU cores, torch {torch.__version__}, one torch thread. "
        "Steps are vector steps x envs for both columns; shares are of the trainer's wall time.",
        "",
        "| case | env | mode | envs | ceiling SPS | trainer SPS | trainer/ceiling | env | act | update | logging | other |",
        "|-|-|-|-|-|-|-|-|-|-|-|-|",
    ]
    for row in rows:
        shares = " | ".join(f"{100 * row[f'{phase}_share']:.0f}%" for phase in PHASES)
        lines.append(f"| {row['case']} | {row['env_id']} | {row['vector_mode']} | {row['num_envs']} | "
                     f"{row['ceiling_sps']} | {row['trainer_sps']} | {row['ratio']:.2f} | {shares} |")
    if floors:
        lines += ["", "| ddqn case | batch | full update ms | bare update ms | full/bare |", "|-|-|-|-|-|"]
        lines += [f"| {f['case']} | {f['batch_size']} | {f['full_update_ms']:.3f} | {f['bare_update_ms']:.3f} | "
                  f"{f['ratio']:.2f} |" for f in floors]
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    plot(rows, output + ".png")
    print("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Config))
