"""Steps per second of each script against its vector env's own step rate, measured side by side.

    python benchmarks/throughput.py              # every case x vector mode x num_envs (31 min on 2 cores)
    python benchmarks/throughput.py --quick      # a small table in under a minute (what the tests run)
    python benchmarks/throughput.py --cases ppo:lunarlander-fast --num-envs 8 16 --vector-modes sync envpool

For each case (a script with one of its presets), vector mode and number of envs it measures, in
one process and one after the other:
  1. the ceiling: the same vector env stepped with random actions (drawn ahead of time);
  2. the trainer: the script's own `main` with the preset's update schedule, timed from its own
     TensorBoard logs over whole rollout + update cycles after a warm-up (PPO; vector steps x
     envs, as for the ceiling) or over env steps after learning starts (DDQN);
  3. where the trainer's wall time goes, as the script logs it: env step, action selection,
     update (returns and advantages included), and the rest (storage, bookkeeping, logging);
     with --pipeline the collector's (PPO) or actor's (DDQN) env and acting seconds overlap the
     learner's update, so there is no "rest" and the shares may sum past 1;
  4. the cores it keeps busy: the CPU seconds of the trainer's whole process tree (its collector
     and env processes included) over the wall seconds of its `main`.
Every case runs serial and, where `--pipelines` asks, pipelined (`--pipeline`).
For ddqn it also times the script's full gradient step against a bare forward + backward +
Adam step of the same network on the same batch size.

Writes <output>.csv, <output>.md and <output>.png.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
import resource
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import tyro

from cleanrl_style.plumbing.envs import make_vector_env
from cleanrl_style.plumbing.gradients import GradientStep
from cleanrl_style.plumbing.runfolder import read_events
from common import check_cases, make_folder, script_module

CASES = [
    "ddqn:cartpole", "ddqn:cartpole-fast", "ddqn:lunarlander-fast",
    "ppo:cartpole", "ppo:lunarlander", "ppo:lunarlander-fast",
    "ppo_continuous:bipedalwalker", "ppo_continuous:bipedalwalker-fast",
]
QUICK_CASES = ["ddqn:cartpole", "ppo:cartpole", "ppo_continuous:bipedalwalker-fast"]
PHASES = ["env", "act", "update", "other"]  # the first three logged by the scripts, other the rest


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs to measure"""
    num_envs: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16])
    """vector env sizes; sizes that do not divide a PPO preset's update are skipped"""
    vector_modes: list[Literal["sync", "async", "split", "native", "envpool"]] = field(
        default_factory=lambda: ["sync", "async", "native", "envpool"])
    """vector modes; a mode the env does not have (native: CartPole only) is skipped"""
    min_steps: int = 30_000
    """at least this many env steps in each timed window"""
    ceiling_steps: int = 30_000
    """env steps of the random-action ceiling"""
    pipelines: list[bool] = field(default_factory=lambda: [False, True])
    """serial (False) and pipelined (True) runs of each case"""
    floor_iterations: int = 2000
    """ddqn: gradient steps timed for the update floor"""
    quick: bool = False
    """a few small cases with tiny windows, to check that everything runs"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "throughput")
    """path prefix of the CSV, Markdown and PNG files (default: results/throughput beside this file)"""
    torch_threads: int = 1
    """torch threads in this process (the scripts' default)"""


def case_args(script, preset: str, mode: str, num_envs: int, runs_dir: str, quick: bool, pipeline: bool = False):
    """The preset's Args with this vector mode, size and pipelining, or None where they cannot run."""
    if pipeline and not hasattr(script.Args, "pipeline"):
        return None
    args = dataclasses.replace(script.PRESETS[preset].args, vector_mode=mode, num_envs=num_envs, runs_dir=runs_dir,
                               torch_threads=1, capture_video=False, save_model=False, eval_episodes=0)
    if hasattr(args, "pipeline"):  # as asked, whatever the preset's own choice
        args = dataclasses.replace(args, pipeline=pipeline)
    if quick and hasattr(args, "update_timesteps"):
        args = dataclasses.replace(args, update_timesteps=64 * num_envs, num_minibatches=min(args.num_minibatches, 4),
                                   update_epochs=min(args.update_epochs, 2))
    if hasattr(args, "update_timesteps") and args.update_timesteps % num_envs:
        return None
    try:
        script.check(args)
    except ValueError:
        return None
    return args


def measure_ceiling(script, args, steps: int, envs=None) -> float:
    """Env steps per second of the vector env alone (args' or `envs`), under random actions drawn beforehand."""
    envs = envs or make_vector_env(args, script.make_env, tempfile.gettempdir())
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


def cpu_seconds() -> float:
    """User and system CPU seconds of this process and of every descendant it has waited for."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


class ProcessTree:
    """While it is entered, a thread of this process samples every `interval` seconds, for this process
    (the trainer, or with --pipeline the learner; the sampling thread left out) and each process it
    forked, directly or not, the seconds its threads ran on a core and waited in the run queue for one
    (Linux's /proc/<pid>/task/<tid>/schedstat, in nanoseconds). A process is named by its comm:
    plumbing.processes names the collector and the env helper; other children are env workers."""

    def __init__(self, interval: float = 0.05):
        self.interval, self.samples = interval, {}  # pid -> (role, [(time, on a core, queued)])
        self.threads = {}  # pid -> {tid: (on a core, queued)}, as last read
        self.done, self.thread = threading.Event(), threading.Thread(target=self.run, daemon=True)

    def __enter__(self) -> "ProcessTree":
        self.sample(skip=None)  # before the trainer starts (and before this thread: nothing to leave out)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()
        self.thread.join()

    def run(self) -> None:
        sampler = threading.get_native_id()
        while not self.done.wait(self.interval):
            self.sample(sampler)
        self.sample(sampler)  # after the trainer ends

    def sample(self, skip: int | None) -> None:
        me = os.getpid()
        for pid in [me, *descendants(me)]:
            threads = self.threads.setdefault(pid, {})
            try:
                for task in os.listdir(f"/proc/{pid}/task"):
                    if skip is None or int(task) != skip:
                        fields = (read_text(f"/proc/{pid}/task/{task}/schedstat") or "").split()
                        if fields:
                            threads[task] = (int(fields[0]) / 1e9, int(fields[1]) / 1e9)
            except OSError:  # it ended since it was listed
                continue
            role = "main" if pid == me else read_text(f"/proc/{pid}/comm")
            if role is None:  # it ended since its threads were read: its name is gone, not changed
                continue
            role = role if role in ROLES else "env worker"  # a child of the forked process or of gymnasium's
            points = self.samples.get(pid, (role, []))[1]
            # a thread that ended keeps its last seconds: the process's sums never go back
            points.append((time.time(), sum(on for on, _ in threads.values()), sum(q for _, q in threads.values())))
            self.samples[pid] = (role, points)  # as last named: a worker names itself once forked

    def breakdown(self, start: float, end: float) -> list[dict]:
        """Per role, over the wall seconds [start, end] (time.time()): how many processes, the cores they
        kept busy (their seconds on a core over the wall seconds, summed), and per process on average the
        shares of wall time on a core, waiting for one (runnable: the cores were taken), and blocked (the
        rest: waiting for another process, a pipe, a sleep). A process counts if it lived through 90% of the
        window or was sampled within two intervals of both ends (a worker stopped as the run ends may miss
        its last sample); short-lived compilers are left out."""
        roles = {}
        for role, points in self.samples.values():
            times, on_core, queued = (np.array(column) for column in zip(*points))
            lived = min(times[-1], end) - max(times[0], start)
            sampled_through = times[0] <= start + 2 * self.interval and times[-1] >= end - 2 * self.interval
            if lived < 0.9 * (end - start) and not sampled_through:  # a compiler, or gone early
                continue
            on, waited = (max(0.0, float(np.diff(np.interp([start, end], times, x))[0]) / (end - start))
                          for x in (on_core, queued))
            roles.setdefault(role, []).append((on, waited))
        return [{"process": role, "count": len(values), "cores": sum(on for on, _ in values),
                 "on_core": float(np.mean([on for on, _ in values])),
                 "waiting_for_core": float(np.mean([w for _, w in values])),
                 "blocked": max(0.0, 1.0 - float(np.mean([on + w for on, w in values])))}
                for role, values in sorted(roles.items(), key=lambda item: ROLES.index(item[0]))]


ROLES = ["main", "collector", "env helper", "env worker"]


def read_text(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def descendants(pid: int) -> list[int]:
    """Every process forked by `pid`, its children's children included."""
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:  # it ended since it was listed
            continue
        for task in tasks:
            children = read_text(f"/proc/{parent}/task/{task}/children") or ""
            for child in map(int, children.split()):
                found.append(child)
                frontier.append(child)
    return found


def measure_trainer(name: str, args, min_steps: int) -> tuple[float, dict[str, float], float, list[dict]]:
    """The trainer's env steps per second over a window after a warm-up, the shares of its wall
    time that the script itself logs (charts/time_env, time_act, time_update; `other` is the rest:
    storage, bookkeeping, logging, the loop; None with --pipeline, whose shares overlap), the
    cores its process tree kept busy over its whole `main`, and over the window each of its
    processes' time on a core, waiting for one and blocked (ProcessTree.breakdown). The window runs
    from one of the script's time logs to its last: PPO logs after every update, so the window is
    whole rollout + update cycles counted as vector steps x envs, as for the ceiling; DDQN logs every
    1000 env steps, counted as it counts them (autoreset steps, which store nothing, left out)."""
    script = script_module(name)
    # a folder of its own: run folders are named to the second, and two short runs can share one
    args = dataclasses.replace(args, runs_dir=tempfile.mkdtemp(dir=args.runs_dir))
    if hasattr(args, "update_timesteps"):  # PPO: one warm-up cycle, then whole rollout + update cycles
        cycles = max(1, math.ceil(min_steps / args.update_timesteps))
        args = dataclasses.replace(args, total_timesteps=args.update_timesteps * (1 + cycles))
    else:  # DDQN: the window opens at the first log 1000 steps after learning starts
        start = args.learning_starts + 1000
        args = dataclasses.replace(args, total_timesteps=start + max(min_steps, 2000), total_episodes=10**9)
    cpu_before, wall_before = cpu_seconds(), time.perf_counter()
    with ProcessTree() as tree:
        summary = script.main(args)
    cores_busy = (cpu_seconds() - cpu_before) / (time.perf_counter() - wall_before)
    events = read_events(summary["run_dir"])
    logs = {phase: events.Scalars(f"charts/time_{phase}") for phase in PHASES[:-1]}
    wall = np.array([event.wall_time for event in logs["env"]])
    steps = np.array([event.step for event in logs["env"]])
    first = 0 if hasattr(args, "update_timesteps") else int(np.searchsorted(steps, start))
    durations = np.diff(wall[first:])  # each log's share is of the time since the one before
    shares = {phase: float(np.dot([e.value for e in logs[phase][first + 1:]], durations) / durations.sum())
              for phase in PHASES[:-1]}
    shares["other"] = None if getattr(args, "pipeline", False) else 1.0 - sum(shares.values())
    if hasattr(args, "update_timesteps"):
        window_steps = (len(steps) - 1 - first) * args.update_timesteps
    else:
        window_steps = steps[-1] - steps[first]
    processes = tree.breakdown(wall[first], wall[-1])
    for process in processes:  # the main process is the learner beside a collector, else the whole trainer
        if process["process"] == "main":
            process["process"] = "learner" if getattr(args, "pipeline", False) else "trainer"
    return window_steps / durations.sum(), shares, cores_busy, processes


def measure_ddqn_floor(args, iterations: int) -> tuple[float, float]:
    """Milliseconds per gradient step: the script's as its run takes it (replay sampling, the step on its
    td_loss, compiled unless --no-compile) and a bare torch forward + backward + Adam step of the same
    network on a fixed batch of the same size."""
    script = script_module("ddqn")
    envs = make_vector_env(dataclasses.replace(args, num_envs=1, vector_mode="sync"), script.make_env,
                           tempfile.gettempdir())
    obs_dim, n_actions = int(np.prod(envs.single_observation_space.shape)), int(envs.single_action_space.n)
    envs.close()
    rng = np.random.default_rng(0)
    rb = script.ReplayBuffer(args.buffer_size, obs_dim, seed=0)
    for _ in range(args.buffer_size // 100):
        rb.add(rng.normal(size=(100, obs_dim)).astype(np.float32), rng.integers(0, n_actions, 100), rng.normal(size=100),
               rng.normal(size=(100, obs_dim)).astype(np.float32), rng.random(100) < 0.05)
    q_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    target_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    gradient_step = GradientStep(functools.partial(script.td_loss, q_network, target_network, args), q_network,
                                 torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True),
                                 compile=args.compile)
    bare_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    optimizer = torch.optim.Adam(bare_network.parameters(), lr=args.learning_rate, fused=True)

    def full_step():
        gradient_step(*(torch.from_numpy(x) for x in rb.sample(args.batch_size)))

    x = torch.randn(args.batch_size, obs_dim)
    a = torch.randint(0, n_actions, (args.batch_size, 1))
    y = torch.randn(args.batch_size)

    def bare_step():
        loss = ((bare_network(x).gather(1, a).squeeze(1) - y) ** 2).mean()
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
            for pipeline, style, label in ((False, "o-", "trainer"), (True, "s:", "pipelined")):
                points = [row for row in rows if row["case"] == case and row["vector_mode"] == mode
                          and row["pipeline"] == pipeline]
                if points:
                    ax.plot([row["num_envs"] for row in points], [row["trainer_sps"] for row in points], style,
                            color=color, label=f"{mode} {label}")
            points = [row for row in rows if row["case"] == case and row["vector_mode"] == mode and not row["pipeline"]]
            if not points:
                continue
            ax.plot([row["num_envs"] for row in points], [row["ceiling_sps"] for row in points], "--", color=color,
                    alpha=0.7, label=f"{mode} ceiling")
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
    cases = QUICK_CASES if config.quick and config.cases == CASES else config.cases
    num_envs = [1, 2] if config.quick and config.num_envs == Config().num_envs else config.num_envs
    min_steps = 200 if config.quick else config.min_steps
    ceiling_steps = 500 if config.quick else config.ceiling_steps
    floor_iterations = 50 if config.quick else config.floor_iterations
    pairs = check_cases("throughput.py", cases)
    make_folder("throughput.py", os.path.dirname(os.path.abspath(config.output)), "--output's folder")  # before hours of timing
    torch.set_num_threads(config.torch_threads)  # once the flags are checked: a refusal changes nothing

    rows, floors = [], []
    runs_dir = tempfile.mkdtemp(prefix="throughput-runs-")
    for case, (name, preset) in zip(cases, pairs):
        script = script_module(name)
        for mode in config.vector_modes:
            for n in num_envs:
                runs = [(pipeline, case_args(script, preset, mode, n, runs_dir, config.quick, pipeline))
                        for pipeline in config.pipelines]
                runs = [(pipeline, args) for pipeline, args in runs if args is not None]
                if not runs:
                    continue
                ceiling = measure_ceiling(script, runs[0][1], ceiling_steps)
                for pipeline, args in runs:  # side by side with the one ceiling
                    sps, shares, cores_busy, _ = measure_trainer(name, args, min_steps)
                    row = {"case": case, "env_id": args.env_id, "vector_mode": mode, "num_envs": n,
                           "pipeline": pipeline, "ceiling_sps": round(ceiling), "trainer_sps": round(sps),
                           "ratio": round(sps / ceiling, 3), "cores_busy": round(cores_busy, 2),
                           **{f"{phase}_share": None if share is None else round(share, 3)
                              for phase, share in shares.items()}}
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
        "Steps are vector steps x envs for both columns; shares are of the trainer's wall time "
        "(pipelined: the second process's env and act seconds overlap the learner's update); cores busy are the "
        "CPU seconds of the trainer's process tree over its wall seconds.",
        "",
        "| case | env | mode | envs | pipeline | ceiling SPS | trainer SPS | trainer/ceiling | cores busy "
        "| env | act | update | other |",
        "|-|-|-|-|-|-|-|-|-|-|-|-|-|",
    ]
    for row in rows:
        shares = " | ".join("-" if row[f"{phase}_share"] is None else f"{100 * row[f'{phase}_share']:.0f}%"
                            for phase in PHASES)
        lines.append(f"| {row['case']} | {row['env_id']} | {row['vector_mode']} | {row['num_envs']} | "
                     f"{'yes' if row['pipeline'] else 'no'} | {row['ceiling_sps']} | {row['trainer_sps']} | "
                     f"{row['ratio']:.2f} | {row['cores_busy']:.2f} | {shares} |")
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
