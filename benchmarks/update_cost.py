"""What one update costs, and what makes it cheaper: the optimizer's implementation, torch.compile,
and the scripts' numpy update (the loss's gradient by hand, Adam on flat buffers).

    python benchmarks/update_cost.py              # every case (about 3 minutes on 2 cores)
    python benchmarks/update_cost.py --quick      # tiny batches and no compile (what the tests run)

For each case (a script with one of its presets) it builds the script's own networks and runs the
script's own update on a random batch of the preset's size, in one process, one torch thread:
  1. the autograd update with each Adam implementation torch offers (the per-parameter loop,
     foreach, fused) and the numpy update the scripts run on the CPU, interleaved, the second of
     two rounds timed;
  2. with the networks wrapped in torch.compile (CPU inductor): the seconds the first update takes
     (compiling) and the steady-state time, beside the uncompiled one.
PPO's update is K epochs of minibatch steps (`update_agent`); DDQN's is one gradient step.
The run's gain from compiling is its steady-state saving times the updates of a run, minus the
compile seconds; the table gives both for the preset's length.

Writes <output>.json and <output>.md.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
import tyro
from threadpoolctl import threadpool_limits

from cleanrl_style.plumbing.numpy_nets import FlatAdam, linear_layers
from common import check_cases, make_folder, script_module

CASES = ["ddqn:cartpole", "ddqn:cartpole-fast", "ppo:lunarlander", "ppo:lunarlander-fast",
         "ppo_continuous:bipedalwalker-fast"]
OPTIMIZERS = {"loop": dict(foreach=False, fused=False), "foreach": dict(foreach=True), "fused": dict(fused=True)}


@dataclass
class Config:
    cases: list[str] = field(default_factory=lambda: list(CASES))
    """script:preset pairs to measure"""
    repeats: int = 0
    """updates timed per variant (0: enough for about a second each)"""
    compile: bool = True
    """also time the networks under torch.compile"""
    quick: bool = False
    """tiny batches, two repeats and no compile, to check that everything runs"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "update_cost")
    """path prefix of the JSON and Markdown files"""


@dataclass
class Case:
    """A script's networks, an optimizer factory and one update on a fixed random batch."""

    networks: list[torch.nn.Module]
    make_optimizer: callable
    update: callable  # update(optimizer) -> None
    updates_per_run: int
    numpy_update: callable  # the script's update on the CPU: numpy, on copies of the networks


def ppo_case(name: str, preset: str, quick: bool) -> Case:
    script = script_module(name)
    args = script.PRESETS[preset].args
    if quick:
        args = dataclasses.replace(args, update_timesteps=64, update_epochs=2, num_minibatches=2)
    obs_dim, action_size = script.check(args)  # the number of actions, or the size of one
    n = args.update_timesteps
    obs = torch.randn(n, obs_dim)
    if name == "ppo":
        agent = script.Agent(obs_dim, action_size, args.hidden_size)
        actions = torch.randint(0, action_size, (n,))
        extra = ()
    else:
        action_dim = action_size
        agent = script.Agent(obs_dim, action_dim, args.hidden_size, args.learn_std, args.action_std_init)
        actions = torch.randn(n, action_dim)
        extra = (args.action_std_init,)
    batch = (obs, actions, torch.full((n,), -1.0), torch.randn(n), torch.randn(n))

    def make_optimizer(**kwargs):
        return torch.optim.Adam([{"params": agent.actor.parameters(), "lr": args.actor_learning_rate},
                                 {"params": agent.critic.parameters(), "lr": args.critic_learning_rate}], **kwargs)

    rng = np.random.default_rng(0)
    numpy_agent = copy.deepcopy(agent)
    adam = FlatAdam(torch.optim.Adam([{"params": numpy_agent.actor.parameters(), "lr": args.actor_learning_rate},
                                      {"params": numpy_agent.critic.parameters(), "lr": args.critic_learning_rate}]))
    actor = linear_layers(numpy_agent.actor if name == "ppo" else numpy_agent.actor[0])
    critic = linear_layers(numpy_agent.critic)
    if name == "ppo":
        def minibatch_step(mb):
            return script.numpy_policy_step(actor, critic, mb, args)
    else:
        def minibatch_step(mb):
            return script.numpy_policy_step(actor, critic, None, mb, args, args.action_std_init)
    numpy_batch = tuple(x.numpy() for x in batch)
    return Case([agent.actor, agent.critic], make_optimizer,
                lambda optimizer: script.update_agent(agent, optimizer, batch, args, rng, *extra),
                -(-args.total_timesteps // args.update_timesteps),
                lambda: script.numpy_update_agent(minibatch_step, adam, numpy_batch, args, rng))


def ddqn_case(preset: str, quick: bool) -> Case:
    script = script_module("ddqn")
    args = script.PRESETS[preset].args
    env = gym.make(args.env_id)
    obs_dim, n_actions = int(np.prod(env.observation_space.shape)), int(env.action_space.n)
    env.close()
    q_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    target_network = script.QNetwork(obs_dim, n_actions, args.hidden_size)
    b = args.batch_size if not quick else 8
    batch = (torch.randn(b, obs_dim), torch.randint(0, n_actions, (b,)), torch.randn(b), torch.randn(b, obs_dim),
             (torch.rand(b) < 0.05).float())
    # `cartpole` ends after 500 episodes, its step budget a ceiling: it runs about 145k steps
    steps = min(args.total_timesteps, 145_000) if args.env_id == "CartPole-v1" else args.total_timesteps
    numpy_q, numpy_target = copy.deepcopy(q_network), copy.deepcopy(target_network)
    learner = script.NumpyQLearner(numpy_q, numpy_target, torch.optim.Adam(numpy_q.parameters(), lr=args.learning_rate))
    numpy_batch = tuple(x.numpy() for x in batch)
    return Case([q_network, target_network],
                lambda **kwargs: torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, **kwargs),
                lambda optimizer: script.gradient_step(q_network, target_network, optimizer, batch, args.gamma,
                                                       args.double_q),
                steps // args.train_frequency,
                lambda: learner.step(numpy_batch, args.gamma, args.double_q))


def seconds_per_update(case: Case, optimizer, repeats: int) -> float:
    """Seconds per update with `optimizer`, or with None the numpy update's."""
    start = time.perf_counter()
    for _ in range(repeats):
        case.update(optimizer) if optimizer is not None else case.numpy_update()
    return (time.perf_counter() - start) / repeats


def measure(case: Case, repeats: int, with_compile: bool) -> dict:
    optimizers = {name: case.make_optimizer(**kwargs) for name, kwargs in OPTIMIZERS.items()}
    optimizers["numpy"] = None  # the script's own update on the CPU
    case.update(optimizers["loop"])
    case.numpy_update()
    if not repeats:  # about a second per variant
        repeats = max(2, int(1.0 / seconds_per_update(case, optimizers["loop"], 2)))
    row = {}
    for round_ in range(2):  # interleaved; the second round counts
        for name, optimizer in optimizers.items():
            row[f"{name}_ms"] = 1000 * seconds_per_update(case, optimizer, repeats)
    if with_compile:
        originals = []
        for network in case.networks:
            originals.append(network.forward)
            network.forward = torch.compile(network.forward)
        start = time.perf_counter()
        case.update(optimizers["fused"])
        row["compile_s"] = time.perf_counter() - start
        row["compiled_fused_ms"] = 1000 * seconds_per_update(case, optimizers["fused"], repeats)
        for network, forward in zip(case.networks, originals):
            network.forward = forward
        row["fused_again_ms"] = 1000 * seconds_per_update(case, optimizers["fused"], repeats)
        saving = (row["fused_again_ms"] - row["compiled_fused_ms"]) / 1000 * case.updates_per_run
        row["compile_run_gain_s"] = saving - row["compile_s"]
    row["updates_per_run"] = case.updates_per_run
    row["repeats"] = repeats
    return {key: round(value, 4) if isinstance(value, float) else value for key, value in row.items()}


def main(config: Config) -> list[dict]:
    torch.set_num_threads(1)
    threadpool_limits(1, user_api="blas")  # the numpy update's BLAS, on one thread as the scripts run it
    cases = CASES[:2] + CASES[3:4] if config.quick and config.cases == CASES else config.cases
    rows = []
    make_folder("update_cost.py", os.path.dirname(os.path.abspath(config.output)), "--output's folder")  # before hours of timing
    for entry, (name, preset) in zip(cases, check_cases("update_cost.py", cases)):
        torch.manual_seed(0)
        case = ddqn_case(preset, config.quick) if name == "ddqn" else ppo_case(name, preset, config.quick)
        row = {"case": entry, **measure(case, 2 if config.quick else config.repeats,
                                        config.compile and not config.quick)}
        rows.append(row)
        print(row, flush=True)
    write(rows, config.output)
    return rows


def write(rows: list[dict], output: str) -> None:
    os.makedirs(os.path.dirname(output) or ".", exist_ok=True)
    with open(output + ".json", "w") as f:
        json.dump(rows, f, indent=1)
    compiled = "compile_s" in rows[0]
    lines = [f"Measured on {os.cpu_count()} CPU cores, torch {torch.__version__}, one torch thread; "
             "milliseconds per update (PPO: all K epochs; DDQN: one gradient step).", "",
             "Autograd with each Adam implementation torch offers, and the scripts' own update on the CPU: the same "
             "loss, its gradient by hand in numpy, Adam on flat buffers (plumbing/numpy_nets.py).", "",
             "| case | Adam loop | foreach | fused | fused/loop | numpy | numpy/fused |"
             + (" compile s | compiled (fused) | uncompiled (fused) | updates per run | run's gain from compiling, s |"
                if compiled else ""),
             "|-|-|-|-|-|-|-|" + ("-|-|-|-|-|" if compiled else "")]
    for row in rows:
        line = (f"| {row['case']} | {row['loop_ms']:.3f} | {row['foreach_ms']:.3f} | {row['fused_ms']:.3f} | "
                f"{row['fused_ms'] / row['loop_ms']:.2f} | {row['numpy_ms']:.3f} | "
                f"{row['numpy_ms'] / row['fused_ms']:.2f} |")
        if compiled:
            line += (f" {row['compile_s']:.1f} | {row['compiled_fused_ms']:.3f} | {row['fused_again_ms']:.3f} | "
                     f"{row['updates_per_run']} | {row['compile_run_gain_s']:.1f} |")
        lines.append(line)
    with open(output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Config))
