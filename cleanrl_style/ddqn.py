"""Double DQN on Gymnasium vector environments, as in the report's DDQN sections.

The report's estimator: y = r + gamma * (1 - terminated) * Q_target(s', argmax_a Q(s', a)), the MSE to
Q(s, a) on replay batches, a gradient step every f environment steps, the target network synced every C
steps, and an epsilon that decays exponentially at the end of every episode. `--no-double-q` takes the
max over the target network, as the report's pseudocode writes it. Learning is `td_loss` over `QNetwork`
and Adam, compiled from them (--compile) or eager; acting runs its layers in numpy, derived from the module.
With --pipeline a collector process steps the envs into a shared replay memory beside the learner.

    python cleanrl_style/ddqn.py cartpole                     # a preset of the report (the default)
    python cleanrl_style/ddqn.py lunarlander --seed 3 --num-envs 4
    python cleanrl_style/ddqn.py --help                       # every preset and flag

Logs go to runs/{env_id}__{exp_name}__{seed}__{unix_time}/ for TensorBoard; what is not the
algorithm (checkpoints, logging, the command line, processes) comes from cleanrl_style/plumbing/.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import sys
import time
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from cleanrl_style.plumbing.checkpoints import load_weights, random_streams, read_model, restore_random_streams
from cleanrl_style.plumbing.checks import (check_memory, check_script_args, require_at_least_one, require_at_most,
                                           require_not_negative, require_positive, require_unit_interval)
from cleanrl_style.plumbing.cli import BEYOND, Preset, RunFlags, Script, command_line, named
from cleanrl_style.plumbing.envs import StandInAutoreset, close_envs, make_vector_env
from cleanrl_style.plumbing.evaluation import evaluate_saved_model as evaluate_saved_policy
from cleanrl_style.plumbing.logs import PhaseTimer
from cleanrl_style.plumbing.gradients import GradientStep
from cleanrl_style.plumbing.numpy_nets import NumpyForward, TorchForward, acting_forward
from cleanrl_style.plumbing.processes import ReplayShared, Worker, shared_zeros
from cleanrl_style.plumbing.training import STOPS, Training, print_outcome


@dataclass
class Args(RunFlags):
    """Double DQN (see the module docstring); every field can be set by flag; the run's own
    flags come first, from plumbing.cli.RunFlags, those below with this script's defaults and words."""

    exp_name: str = "ddqn"
    """the name of this experiment, part of the run folder's name"""
    save_model: bool = False
    """save the Q network into the run folder at the end (also when interrupted)"""
    eval_stochastic: bool = False
    """evaluate epsilon-greedy at --end-e instead of greedily (SB3's non-deterministic DQN prediction)"""
    checkpoint_frequency: int = 100_000
    """environment steps between checkpoints into the run folder, plus one at the end (0: none)"""

    env_id: str = "CartPole-v1"
    """the Gymnasium environment id (discrete actions)"""
    num_envs: int = 1
    """parallel environments (the report used 1)"""
    vector_mode: Literal["sync", "async", "split", "native", "envpool"] = "sync"
    """SyncVectorEnv, AsyncVectorEnv (a process per env), split (half in a second process, lockstep), native (CartPole), EnvPool"""
    pipeline: bool = False
    """step the envs in an actor process beside the learner, at the preset's replay ratio (beyond the report)"""
    total_episodes: int = 500
    """training ends after this many episodes (the report's unit) ..."""
    total_timesteps: int = 10_000_000
    """... or after this many environment steps, whichever comes first"""
    max_episode_steps: int = 500
    """time limit of one episode (the report: 500 for CartPole, 2000 for LunarLander)"""

    learning_rate: float = 1e-3
    """Adam's step size (the report's alpha)"""
    gamma: float = 0.99
    """discount factor (the report writes it lambda)"""
    hidden_size: int = 64
    """units in the Q network's single hidden layer"""
    buffer_size: int = 1000
    """replay memory capacity; the oldest transition is dropped first"""
    batch_size: int = 16
    """transitions sampled per gradient step (the report's N)"""
    target_network_frequency: int = 10
    """environment steps between target network syncs (the report's C)"""
    train_frequency: int = 4
    """environment steps between gradient steps (the report's f)"""
    learning_starts: int = 0
    """environment steps before the first gradient step (the report's learning_buffer)"""
    start_e: float = 1.0
    """epsilon of the first episode"""
    end_e: float = 0.0
    """epsilon never goes below this (the report's epsilon min)"""
    epsilon_decay: float = 0.98
    """epsilon is multiplied by this at the end of every episode"""
    double_q: bool = True
    """van Hasselt's target (online argmax, target evaluates); off: max over the target network"""
    tau: float = 1.0
    """at each target sync, the online network's share of the target (1: a copy, the report's; below: Polyak)"""
    huber: bool = False
    """Huber (smooth L1) TD loss instead of the report's MSE (beyond the report)"""
    max_grad_norm: float | None = None
    """clip the gradient's global norm to this (beyond the report; unset: no clip)"""
    anneal_lr: bool = False
    """anneal the learning rate linearly to 0 over --total-timesteps (beyond the report)"""


CARTPOLE = Args()  # the defaults are the report's best CartPole setting
LUNARLANDER = Args(env_id="LunarLander-v3", max_episode_steps=2000, total_episodes=1000, learning_rate=1e-4,
                   batch_size=64, buffer_size=2000, target_network_frequency=40, train_frequency=4,
                   learning_starts=10_000, epsilon_decay=0.99)
LUNARLANDER_FAST = dataclasses.replace(LUNARLANDER, num_envs=8, hidden_size=256, learning_rate=5e-4, batch_size=128,
                                       buffer_size=50_000, target_network_frequency=250, train_frequency=4,
                                       learning_starts=5000, epsilon_decay=0.98, end_e=0.05, total_episodes=100_000,
                                       total_timesteps=300_000)

PRESETS: dict[str, Preset] = named("ddqn", {
    "cartpole": Preset(
        "report's best CartPole setting: learns to hold 500 steps, with dips that shrink over 500 episodes",
        CARTPOLE),
    "cartpole-buffer-3000": Preset("capacity 3000: still reaches 500, but the dips grow larger (outdated transitions)",
                                   dataclasses.replace(CARTPOLE, buffer_size=3000)),
    "cartpole-buffer-500": Preset(
        "capacity 500: like the best setting, but worse towards the end (too little diversity)",
        dataclasses.replace(CARTPOLE, buffer_size=500)),
    "cartpole-train-freq-10": Preset(
        "f=10: large variance until about episode 380, then a tight convergence (best late)",
        dataclasses.replace(CARTPOLE, train_frequency=10)),
    "cartpole-fast": Preset(
        "beyond the report: 8 envs, a gradient step of 64 every 16 env steps; reaches 475 about 4x sooner",
        Args(num_envs=8, learning_rate=2e-3, batch_size=64, buffer_size=5000, target_network_frequency=40,
             train_frequency=16, total_episodes=100_000, total_timesteps=150_000),
        **BEYOND),
    "lunarlander": Preset("report's best LunarLander setting: from -200 to barely touching an average of 200",
                          LUNARLANDER),
    "lunarlander-buffer-5000": Preset("capacity 5000: wavers greatly and never reaches 200 (outdated transitions)",
                                      dataclasses.replace(LUNARLANDER, buffer_size=5000)),
    "lunarlander-buffer-1000": Preset("capacity 1000: larger variance, hovering around 0 (too little diversity)",
                                      dataclasses.replace(LUNARLANDER, buffer_size=1000)),
    "lunarlander-train-freq-12": Preset("f=12: similar variance, worse overall, trending down in the last 200 episodes",
                                        dataclasses.replace(LUNARLANDER, train_frequency=12)),
    "lunarlander-fast": Preset(
        "beyond the report: 8 envs, a wider network, a 50k buffer, batches of 128; reaches 200 in 300k steps",
        LUNARLANDER_FAST, **BEYOND),
    # the values as the study drew them, which its finalists and confirmation runs used
    "lunarlander-fast-tuned": Preset(
        "beyond the report: lunarlander-fast with the flags of trial 0 of the study ddqn-lunarlander-tuned-narrow "
        "(500k steps, f=2, lr 1.31e-3 annealed, a 100k buffer, epsilon to 0.02, clip 1.0)",
        dataclasses.replace(LUNARLANDER_FAST, total_timesteps=500_000, train_frequency=2,
                            learning_rate=0.001313105712000115, anneal_lr=True, buffer_size=100_000,
                            epsilon_decay=0.9878797341593105, end_e=0.02, max_grad_norm=1.0),
        **BEYOND),
    # one change each to the report's LunarLander setting, to find what keeps it from learning
    **{key: Preset(f"beyond the report (diagnosis): the best LunarLander setting with {change}",
                   dataclasses.replace(LUNARLANDER, **fields), **BEYOND) for key, change, fields in [
        ("lunarlander-end-e-0.05", "epsilon kept at 0.05 or more", dict(end_e=0.05)),
        ("lunarlander-buffer-50000", "a 50k replay memory", dict(buffer_size=50_000)),
        ("lunarlander-hidden-256", "256 hidden units", dict(hidden_size=256)),
        ("lunarlander-lr-5e-4", "a learning rate of 5e-4", dict(learning_rate=5e-4)),
        ("lunarlander-max-target", "the pseudocode's max over the target network", dict(double_q=False))]},
})
SCRIPT = Script("ddqn.py", "Double DQN", Args, PRESETS, default_preset="cartpole", action_space=gym.spaces.Discrete,
                needs="DDQN needs a discrete action space; '{env_id}' has {action_space}")


def make_env(env_id: str, idx: int, max_episode_steps: int, capture_video: bool, run_dir: str):
    """A thunk for the vector env: the time limit first, then the video of env 0."""

    def thunk() -> gym.Env:
        if capture_video and idx == 0:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # render off-screen, with no display
            env = gym.make(env_id, max_episode_steps=max_episode_steps, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos"))
        else:
            env = gym.make(env_id, max_episode_steps=max_episode_steps)
        return env

    return thunk


class QNetwork(nn.Module):
    """One hidden layer with LayerNorm, as in the report (LayerNorm against diverging outputs)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden_size: int):
        super().__init__()
        self.network = nn.Sequential(nn.Linear(obs_dim, hidden_size), nn.LayerNorm(hidden_size), nn.ReLU(),
                                     nn.Linear(hidden_size, n_actions))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays; the oldest is overwritten first.
    `alloc` is np.zeros, or `shared_zeros` for a memory that the collector process fills."""

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations")

    def __init__(self, capacity: int, obs_dim: int, seed: int, alloc=np.zeros):
        self.capacity = capacity
        self.obs = alloc((capacity, obs_dim), dtype=np.float32)
        self.next_obs = alloc((capacity, obs_dim), dtype=np.float32)
        self.actions = alloc(capacity, dtype=np.int64)
        self.rewards = alloc(capacity, dtype=np.float32)
        self.terminations = alloc(capacity, dtype=np.float32)
        self.pos, self.size, self.rng = 0, 0, np.random.default_rng(seed)

    def add(self, obs, actions, rewards, next_obs, terminations) -> None:
        """Store a batch of n transitions (n <= capacity) at the n slots after the last one."""
        n = len(actions)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.terminations[idx] = next_obs, terminations
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def state(self) -> dict:
        """The stored transitions (the filled slots only), the write position and the sampling stream."""
        arrays = {name: torch.from_numpy(getattr(self, name)[:self.size].copy()) for name in self.FIELDS}
        return {**arrays, "pos": self.pos, "size": self.size, "rng": self.rng.bit_generator.state}

    def restore(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["size"]
        for name in self.FIELDS:
            getattr(self, name)[:self.size] = state[name].numpy()
        self.rng.bit_generator.state = state["rng"]

    def sample(self, batch_size: int, skip_next: int = 0) -> tuple[np.ndarray, ...]:
        """Uniformly, with replacement (obs, actions, rewards, next obs, terminations). With
        `skip_next`, a full buffer leaves out the slots that the next `skip_next` transitions
        overwrite, which the collector process may be writing while the learner reads."""
        if skip_next and self.size == self.capacity:
            offsets = self.rng.integers(0, self.capacity - skip_next, size=batch_size)
            idx = (self.pos + skip_next + offsets) % self.capacity
        else:
            idx = self.rng.integers(0, self.size, size=batch_size)
        return tuple(getattr(self, name)[idx] for name in self.FIELDS)


def epsilon_at(episodes_done: int, start_e: float, end_e: float, decay: float) -> float:
    """Epsilon after `episodes_done` episodes: start_e * decay**episodes, never below end_e."""
    return max(end_e, start_e * decay**episodes_done)


def td_target(rewards: torch.Tensor, terminations: torch.Tensor, next_q_target: torch.Tensor, gamma: float,
              next_q_online: torch.Tensor | None = None) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * Q_target(s', a'): with `next_q_online` a' is the online network's
    argmax (Double DQN), without it the target network's (the report's pseudocode). Only termination zeroes
    the bootstrap: a time-limit truncation is not an end of the MDP, so its s' is still valued."""
    if next_q_online is None:
        next_value = next_q_target.max(dim=1).values
    else:
        next_value = next_q_target.gather(1, next_q_online.argmax(dim=1, keepdim=True)).squeeze(1)
    return rewards + gamma * (1.0 - terminations) * next_value


def td_loss(q_network: QNetwork, target_network: QNetwork, args: Args, obs: torch.Tensor, actions: torch.Tensor,
            rewards: torch.Tensor, next_obs: torch.Tensor, terminations: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """The MSE between Q(s, a) and the TD targets of a replay batch; with it, the mean Q(s, a)."""
    with torch.no_grad():
        next_q_target = target_network(next_obs)
        next_q_online = q_network(next_obs) if args.double_q else None
        targets = td_target(rewards, terminations, next_q_target, args.gamma, next_q_online)
    q_taken = q_network(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = F.smooth_l1_loss(q_taken, targets) if args.huber else F.mse_loss(q_taken, targets)
    return loss, {"td_loss": loss.detach(), "q_values": q_taken.detach().mean()}


def sync_target(target_network: QNetwork, q_network: QNetwork, tau: float) -> None:
    """theta_target <- tau * theta + (1 - tau) * theta_target: with tau 1 a copy (the report's sync every C)."""
    with torch.no_grad():
        for target, online in zip(target_network.state_dict().values(), q_network.state_dict().values()):
            target.copy_(online if tau == 1.0 else tau * online + (1.0 - tau) * target)


def annealed_lr(learning_rate: float, global_step: int, total_timesteps: int) -> float:
    """--anneal-lr's step size at `global_step`: linear from the learning rate down to 0 at the step budget."""
    return learning_rate * max(1.0 - global_step / total_timesteps, 0.0)


def steps_crossed(before: int, after: int, every: int) -> int:
    """How many multiples of `every` lie in (before, after]: how often an every-k-steps event fires when
    the global step jumps from `before` to `after`, several envs stepping at once."""
    return after // every - before // every


def epsilon_greedy(acting_q_network: NumpyForward | TorchForward, obs: np.ndarray, epsilon: float,
                   explore_rng: np.random.Generator, action_space: gym.Space) -> np.ndarray:
    """Each env explores on its own draw: a random action with probability epsilon, else the
    greedy one. The network runs only if some env acts greedily, the space samples only if one explores."""
    explore = explore_rng.random(len(obs)) < epsilon
    if explore.all():
        return action_space.sample()
    actions = acting_q_network(obs).argmax(axis=1)
    return np.where(explore, action_space.sample(), actions) if explore.any() else actions


def allowed_gradient_steps(global_step: int, learning_from: int, train_frequency: int) -> int:
    """Gradient steps due by `global_step`: one per multiple of f after `learning_from`, the step count before
    the first vector step at which learning could start (-1: not yet), as the serial loop takes them."""
    return 0 if learning_from < 0 else global_step // train_frequency - learning_from // train_frequency


class Acting:
    """Epsilon-greedy acting and the store of every real transition: the serial loop's and the collector's
    one vector step. It owns what sees every step in order: the observations, the exploration streams,
    and which envs autoreset next (that step only returns a new episode's first observation: no transition)."""

    def __init__(self, args: Args, run_dir: str, q_network: QNetwork, rb: ReplayBuffer, global_step: int,
                 restored: dict | None = None):
        self.envs = make_vector_env(args, make_env, run_dir)
        self.envs.action_space.seed(args.seed)
        self.q_network = acting_forward(q_network.network, q_network.network[0].in_features, "the Q network",
                                        reference=q_network)
        self.rb = rb
        self.explore_rng = np.random.default_rng(args.seed + 1)
        self.streams = {"explore": self.explore_rng, "action_space": self.envs.action_space.np_random}
        self.autoreset = np.zeros(args.num_envs, dtype=bool)
        self.obs = self.envs.reset(seed=(args.seed + global_step) % 2**31)[0]
        if restored is not None:
            restore_random_streams(restored["random_streams"], self.streams)
            if any(restored["autoreset"]):
                self.envs, self.autoreset[:] = StandInAutoreset(self.envs, self.obs), True

    def step(self, epsilon: float, timer: PhaseTimer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Act, step, store; return the rewards, which envs' steps were real transitions, which ended an episode."""
        with timer("act"):
            actions = epsilon_greedy(self.q_network, self.obs, epsilon, self.explore_rng, self.envs.action_space)
        with timer("env"):
            next_obs, rewards, terminations, truncations, _ = self.envs.step(actions)
        real = ~self.autoreset
        self.rb.add(self.obs[real], actions[real], rewards[real], next_obs[real], terminations[real])
        self.autoreset, self.obs = terminations | truncations, next_obs
        return rewards, real, self.autoreset


def run_collector(connection, control, args: Args, run_dir: str, q_network: QNetwork, rb: ReplayBuffer,
                  shared: ReplayShared, restored: dict | None) -> None:
    """The collector process: act, step, store, count episodes, take new weights; wait while the learner
    is behind on the gradient steps due, or takes a checkpoint; stop at the budget or when told."""
    counters, episodes, timer = shared.counters, shared.episodes, PhaseTimer("env", "act")
    global_step, acting, interrupted = counters["global_step"], None, False
    slack = -(-args.num_envs // args.train_frequency) + 1  # the gradient steps one vector step makes due
    try:
        acting = Acting(args, run_dir, q_network, rb, global_step, restored)
        epsilon = epsilon_at(episodes.finished, args.start_e, args.end_e, args.epsilon_decay)
        while episodes.finished < args.total_episodes and global_step < args.total_timesteps:
            control.wait_while(lambda: episodes.full() or allowed_gradient_steps(
                global_step, counters["learning_from"], args.train_frequency) - counters["gradient_steps"] > slack)
            if interrupted := bool(control.stop[0]):
                break
            if control.pause[0]:  # a checkpoint: what only this process knows, then wait
                shared.write_acting(acting.streams, acting.autoreset)
                control.hold()
                continue
            shared.weights.take(q_network)
            rewards, real, dones = acting.step(epsilon, timer)
            step_before, global_step = global_step, global_step + int(real.sum())
            if episodes.add_step(rewards, real, dones, global_step, limit=args.total_episodes - episodes.finished):
                epsilon = epsilon_at(episodes.finished, args.start_e, args.end_e, args.epsilon_decay)
            # what the learner reads: the transitions before the counters that make them visible
            shared.phase_seconds[:] = timer.seconds["env"], timer.seconds["act"]
            counters["buffer_pos"], counters["buffer_size"] = rb.pos, rb.size
            if counters["learning_from"] < 0 and global_step >= args.learning_starts and rb.size >= args.batch_size:
                counters["learning_from"] = step_before
            counters["global_step"] = global_step
    finally:
        if acting is not None:
            shared.write_acting(acting.streams, acting.autoreset)  # for the checkpoint at the end
            close_envs(acting.envs, args.vector_mode, interrupted)


def learn_beside_collector(collector: Worker, shared: ReplayShared, args: Args, run: Training, q_network: QNetwork,
                           target_network: QNetwork, optimizer: torch.optim.Optimizer, step: GradientStep,
                           rb: ReplayBuffer) -> None:
    """The learner's loop with --pipeline: log the collector's episodes, take the gradient steps due, sync the
    target as their env steps cross multiples of C, publish the weights, and pause the collector for checkpoints."""
    counters, gradient_steps = shared.counters, shared.counters["gradient_steps"]
    logged_step = checkpointed_step = counters["global_step"]
    while True:
        finished = collector.control.done[0]  # read first: once it is set, the step count is final
        global_step, learning_from = counters["global_step"], counters["learning_from"]
        log_collected_episodes(shared, args, run, global_step)
        if run.checkpoint_due(checkpointed_step, global_step, at_end=False):
            collector.pause()
            global_step = checkpointed_step = counters["global_step"]
            checkpoint_beside_collector(shared, args, run, q_network, target_network, optimizer, rb)
            collector.resume()
        if gradient_steps < allowed_gradient_steps(global_step, learning_from, args.train_frequency):
            with run.timer("update"):
                rb.pos, rb.size = counters["buffer_pos"], counters["buffer_size"]
                # the environment step at which the serial loop takes this gradient step
                at_step = args.train_frequency * (learning_from // args.train_frequency + gradient_steps + 1)
                gradient_steps = replay_step(run, args, q_network, step, rb, gradient_steps, at_step,
                                             skip_next=2 * args.num_envs)
                if steps_crossed(at_step - args.train_frequency, at_step, args.target_network_frequency):
                    sync_target(target_network, q_network, args.tau)
                shared.weights.publish(q_network, gradient_steps)
                counters["gradient_steps"] = gradient_steps
        elif finished:
            break
        else:
            collector.check()
            time.sleep(0.0001)
        if steps_crossed(logged_step, global_step, 1000):
            logged_step = global_step
            run.timer.add_elsewhere(shared.phase_seconds, "env", "act")
            run.writer.add_scalar("charts/policy_lag", gradient_steps - shared.weights.taken, global_step)
            if learning_from >= 0 and global_step > learning_from:
                run.writer.add_scalar("charts/replay_ratio", gradient_steps * args.batch_size
                                      / (global_step - learning_from), global_step)
            run.log_timings(global_step)
    collector.check()
    if args.checkpoint_frequency:
        checkpoint_beside_collector(shared, args, run, q_network, target_network, optimizer, rb)


def log_collected_episodes(shared: ReplayShared, args: Args, run: Training, global_step: int) -> None:
    """Log the episodes that the collector finished since the last call, in order, with the epsilon after each."""
    for step in shared.episodes.drain(run.episodes):
        run.writer.add_scalar("charts/epsilon", epsilon_at(len(run.episodes.returns), args.start_e, args.end_e,
                                                           args.epsilon_decay), step)
        run.show_progress(global_step)


def checkpoint_beside_collector(shared: ReplayShared, args: Args, run: Training, q_network: QNetwork,
                                target_network: QNetwork, optimizer: torch.optim.Optimizer, rb: ReplayBuffer) -> None:
    """--pipeline's checkpoint, the collector paused or ended: the serial loop's, from the shared state."""
    counters = shared.counters
    log_collected_episodes(shared, args, run, counters["global_step"])
    rb.pos, rb.size = counters["buffer_pos"], counters["buffer_size"]
    checkpoint(run, counters["global_step"], counters["gradient_steps"], shared.autoreset.copy(), q_network,
               target_network, optimizer, rb, shared.streams.generators(), learning_from=counters["learning_from"])


def checkpoint(run: Training, global_step: int, gradient_steps: int, autoreset: np.ndarray, q_network: QNetwork,
               target_network: QNetwork, optimizer: torch.optim.Optimizer, rb: ReplayBuffer, generators: dict,
               **extra) -> None:
    """All that the serial loop needs to go on from this step: the networks, the optimizer, the whole
    replay memory, which envs autoreset next, every random stream (and `extra`)."""
    run.check_finite({}, q_network, global_step)
    run.checkpoint(global_step, gradient_steps=gradient_steps, autoreset=autoreset.tolist(),
                   q_network=q_network.state_dict(), target_network=target_network.state_dict(),
                   optimizer=optimizer.state_dict(), replay_buffer=rb.state(), random_streams=random_streams(generators),
                   **extra)


def replay_step(run: Training, args: Args, q_network: QNetwork, step: GradientStep, rb: ReplayBuffer,
                gradient_steps: int, global_step: int, skip_next=0) -> int:
    """The `gradient_steps`+1-th gradient step (`step`: plumbing.gradients, eager or compiled), on a replay
    batch, at env step `global_step`; every 100th logs the TD loss and the mean Q(s, a), and stops the run
    where either diverged. Return the gradient steps taken."""
    if args.anneal_lr:
        step.optimizer.param_groups[0]["lr"] = annealed_lr(args.learning_rate, global_step, args.total_timesteps)
    stats = step(*(torch.from_numpy(x).to(run.device) for x in rb.sample(args.batch_size, skip_next)))
    if (gradient_steps := gradient_steps + 1) % 100 == 0:
        td_loss, q_values = stats["td_loss"].item(), stats["q_values"].item()
        run.check_finite({"td_loss": td_loss}, q_network, global_step)
        run.writer.add_scalar("losses/td_loss", td_loss, global_step)
        run.writer.add_scalar("losses/q_values", q_values, global_step)
    return gradient_steps


def main(args: Args, preset: str = "") -> dict:
    """Train; return the run's summary (plumbing.runfolder.run_summary), the networks and memory under "objects"."""
    obs_dim, n_actions = check(args)
    run = Training.start(SCRIPT.name, args, preset)
    device, restored, episodes, timer, writer = run.device, run.restored, run.episodes, run.timer, run.writer

    # --- set-up: the networks, the replay memory, and the envs (in the collector process with --pipeline)
    q_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network.load_state_dict(q_network.state_dict())
    # one fused kernel for all parameters, the fastest here (benchmarks/results/update_cost.md)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    run.model_state = lambda: dict(hidden_size=args.hidden_size, q_network=q_network.state_dict())
    rb = ReplayBuffer(args.buffer_size, obs_dim, args.seed, alloc=shared_zeros if args.pipeline else np.zeros)
    global_step, gradient_steps = (restored["global_step"], restored["gradient_steps"]) if restored else (0, 0)
    if restored:
        run.restore({}, q_network=q_network, target_network=target_network, optimizer=optimizer)
        rb.restore(restored["replay_buffer"])
    # one optimizer step on td_loss, eager or compiled from it (--compile), the same on every device
    step = GradientStep(functools.partial(td_loss, q_network, target_network, args), q_network, optimizer,
                        args.max_grad_norm, compile=args.compile, name="the gradient step")
    if args.pipeline:
        shared = ReplayShared(args.num_envs, q_network, rb, restored, streams=("explore", "action_space"))
        acting_network = copy.deepcopy(q_network).cpu()  # the collector never touches the learner's device
        collector = Worker("collector", run_collector, args, run.dir, acting_network, rb, shared, restored)
    else:
        acting = Acting(args, run.dir, q_network, rb, global_step, restored)
    epsilon = epsilon_at(len(episodes.returns), args.start_e, args.end_e, args.epsilon_decay)
    try:
        if args.pipeline:
            learn_beside_collector(collector, shared, args, run, q_network, target_network, optimizer, step, rb)
        else:
            while len(episodes.returns) < args.total_episodes and global_step < args.total_timesteps:
                # --- act, step, store: an autoreset step is no transition, so only the real ones count
                rewards, real, dones = acting.step(epsilon, timer)
                step_before, global_step = global_step, global_step + int(real.sum())
                if episodes.add_step(rewards, real, dones, global_step, limit=args.total_episodes - len(episodes.returns)):
                    epsilon = epsilon_at(len(episodes.returns), args.start_e, args.end_e, args.epsilon_decay)
                    writer.add_scalar("charts/epsilon", epsilon, global_step)
                    run.show_progress(global_step)

                # --- learn: a gradient step every f env steps, the target synced every C
                with timer("update"):
                    if global_step >= args.learning_starts and rb.size >= args.batch_size:
                        for _ in range(steps_crossed(step_before, global_step, args.train_frequency)):
                            gradient_steps = replay_step(run, args, q_network, step, rb, gradient_steps, global_step)
                            if device.type != "cpu":
                                acting.q_network.sync()
                    if steps_crossed(step_before, global_step, args.target_network_frequency):
                        sync_target(target_network, q_network, args.tau)
                if steps_crossed(step_before, global_step, 1000):
                    run.log_timings(global_step)

                # --- checkpoint: every checkpoint_frequency env steps, and at the end
                at_end = len(episodes.returns) >= args.total_episodes or global_step >= args.total_timesteps
                if run.checkpoint_due(step_before, global_step, at_end):
                    checkpoint(run, global_step, gradient_steps, acting.autoreset, q_network, target_network, optimizer,
                               rb, acting.streams)
    except STOPS as stop:
        run.stop(stop, shared.counters["global_step"] if args.pipeline else global_step)
    finally:
        # --- teardown: whatever stopped the loop, the log and the model are kept
        if args.pipeline:
            collector.close()
            global_step, gradient_steps = shared.counters["global_step"], shared.counters["gradient_steps"]
            rb.pos, rb.size = shared.counters["buffer_pos"], shared.counters["buffer_size"]
        else:
            close_envs(acting.envs, args.vector_mode, run.interrupted)
        run.end_training(global_step)
    eval_returns = run.evaluate(*evaluation_policy(q_network, args, device))
    return run.finish(eval_returns, dict(q_network=q_network, target_network=target_network, replay_buffer=rb),
                      gradient_steps=gradient_steps)


def evaluation_policy(q_network: QNetwork, args: Args, device: torch.device):
    """Evaluation's policy and its name: greedy, or with --eval-stochastic epsilon-greedy at --end-e."""
    epsilon, n_actions = (args.end_e if args.eval_stochastic else 0.0), q_network.network[-1].out_features

    def act(obs: np.ndarray, rng: np.random.Generator) -> int:
        with torch.inference_mode():
            action = q_network(torch.as_tensor(obs, device=device).unsqueeze(0)).argmax(1).item()
        return int(rng.integers(n_actions)) if epsilon and rng.random() < epsilon else action

    return act, f"epsilon-greedy ({epsilon})" if args.eval_stochastic else "greedy"


def load_q_network(args: Args, obs_dim: int, n_actions: int) -> QNetwork:
    """The Q network of --load-model's file; CheckpointError where it cannot act here."""
    saved = read_model(args.load_model, SCRIPT.name, args.env_id, "q_network")
    return load_weights(QNetwork(obs_dim, n_actions, int(saved["hidden_size"])), saved["q_network"], args.load_model)


def evaluate_saved_model(args: Args) -> dict:
    """--load-model: no training; the saved network evaluated in a run folder of its own (eval.json)."""
    q_network = load_q_network(args, *check(args))
    return evaluate_saved_policy(args, *evaluation_policy(q_network, args, torch.device("cpu")))


def check(args: Args) -> tuple[int, int]:
    """Raise ValueError, naming the flag, for flags that cannot train; return the env's obs and action sizes."""
    observation_space, action_space = check_script_args(args, SCRIPT)
    require_at_least_one(args, "max_episode_steps", "hidden_size", "buffer_size", "batch_size",
                         "target_network_frequency", "train_frequency")
    require_at_most(args, "buffer_size", "batch_size", "num_envs")
    require_positive(args, "learning_rate", "max_grad_norm")
    require_unit_interval(args, "gamma", "start_e", "end_e")
    if not 0 < args.tau <= 1:
        raise ValueError(f"--tau must lie in (0, 1], got {args.tau}")
    require_at_most(args, "start_e", "end_e")
    if not 0 < args.epsilon_decay <= 1:
        raise ValueError(f"--epsilon-decay must lie in (0, 1], got {args.epsilon_decay}")
    require_not_negative(args, "learning_starts")
    obs_dim, n_actions = int(np.prod(observation_space.shape)), int(action_space.n)
    # the replay memory, and the networks with their gradients, Adam's moments and the acting copy
    check_memory(args.buffer_size * (2 * obs_dim * 4 + 8 + 4 + 4)
                 + 6 * 4 * (args.hidden_size * (obs_dim + 3 + n_actions) + n_actions), "--buffer-size and --hidden-size")
    return obs_dim, n_actions


def cli(argv: list[str] | None = None) -> tuple[Args, str]:
    """`[PRESET] [--flag value ...]`: the Args and their preset, checked (bad input ends the process in one line)."""
    return command_line(SCRIPT, argv, check, load_q_network)


if __name__ == "__main__":
    args, preset = cli()
    sys.exit(print_outcome(evaluate_saved_model(args) if args.load_model else main(args, preset)))
