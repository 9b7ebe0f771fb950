"""Double DQN on Gymnasium vector environments, as in the report's DDQN sections.

The report's estimator: y = r + gamma * (1 - terminated) * Q_target(s', argmax_a Q(s', a)), the
MSE to Q(s, a) on replay batches, a gradient step every f environment steps, the target network
synced every C steps, and an epsilon that decays exponentially at the end of every episode.
`--no-double-q` takes the max over the target network, as the report's pseudocode writes it.
Acting runs the Q-network in numpy on views of its weights; the gradient steps run in torch.
With --pipeline an actor process steps the envs into a shared replay memory while the learner
takes the gradient steps, each side waiting when it runs ahead, so the replay ratio holds.

    python cleanrl_style/ddqn.py cartpole                     # a preset of the report (the default)
    python cleanrl_style/ddqn.py lunarlander --seed 3 --num-envs 4
    python cleanrl_style/ddqn.py --help                       # every preset and flag

Logs go to runs/{env_id}__{exp_name}__{seed}__{unix_time}/ for TensorBoard.
"""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import glob
import json
import math
import mmap
import multiprocessing
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    """Double DQN (see the module docstring); every field can be set by flag."""

    exp_name: str = "ddqn"
    """the name of this experiment, part of the run folder's name"""
    seed: int = 1
    """seed of python, numpy, torch and the environments"""
    torch_deterministic: bool = True
    """set `torch.backends.cudnn.deterministic`"""
    cuda: bool = False
    """train on CUDA when it is present (small networks train faster on the CPU)"""
    torch_threads: int = 1
    """torch's intra-op threads; one is fastest for these small networks on a 2-core machine"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""
    capture_video: bool = False
    """record videos of the first environment's episodes into the run folder"""
    save_model: bool = False
    """save the Q network into the run folder at the end (also when interrupted)"""
    eval_episodes: int = 0
    """after training, run this many greedy episodes and log their mean and std"""
    eval_stochastic: bool = False
    """evaluate epsilon-greedy at --end-e instead of greedily (SB3's non-deterministic DQN prediction)"""
    load_model: str | None = None
    """evaluate this saved model (--save-model's file) for --eval-episodes episodes (10 if 0), without training"""
    checkpoint_frequency: int = 100_000
    """environment steps between checkpoints into the run folder, plus one at the end (0: none)"""
    resume: str | None = None
    """continue the run in this run folder from its checkpoint; other flags must match it, except the budgets"""

    env_id: str = "CartPole-v1"
    """the Gymnasium environment id (discrete actions)"""
    num_envs: int = 1
    """parallel environments (the report used 1)"""
    vector_mode: Literal["sync", "async", "native", "envpool"] = "sync"
    """SyncVectorEnv (one process), AsyncVectorEnv (a process per env), gymnasium's numpy-vectorised env (CartPole), or EnvPool"""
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


@dataclass(frozen=True)
class Preset:
    """A setting: one line on what the report found with it (or what it adds beyond the report),
    its Args, and whether it is one of the report's own settings."""

    description: str
    args: Args
    from_report: bool = True


def named(presets: dict[str, Preset]) -> dict[str, Preset]:
    """Each preset's runs are named after it: exp_name 'ddqn-<key>'."""
    return {key: dataclasses.replace(preset, args=dataclasses.replace(preset.args, exp_name=f"ddqn-{key}"))
            for key, preset in presets.items()}


CARTPOLE = Args()  # the defaults are the report's best CartPole setting
LUNARLANDER = Args(env_id="LunarLander-v3", max_episode_steps=2000, total_episodes=1000, learning_rate=1e-4,
                   batch_size=64, buffer_size=2000, target_network_frequency=40, train_frequency=4,
                   learning_starts=10_000, epsilon_decay=0.99)
BEYOND = dict(from_report=False)

PRESETS: dict[str, Preset] = named({
    "cartpole": Preset(
        "report's best CartPole setting: learns to hold 500 steps, with dips that shrink over 500 episodes",
        CARTPOLE),
    "cartpole-buffer-3000": Preset(
        "capacity 3000: still reaches 500, but the dips grow larger (outdated transitions)",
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
    "lunarlander": Preset(
        "report's best LunarLander setting: from -200 to barely touching an average of 200",
        LUNARLANDER),
    "lunarlander-buffer-5000": Preset(
        "capacity 5000: wavers greatly and never reaches 200 (outdated transitions)",
        dataclasses.replace(LUNARLANDER, buffer_size=5000)),
    "lunarlander-buffer-1000": Preset(
        "capacity 1000: larger variance, hovering around 0 (too little diversity)",
        dataclasses.replace(LUNARLANDER, buffer_size=1000)),
    "lunarlander-train-freq-12": Preset(
        "f=12: similar variance, worse overall, trending down in the last 200 episodes",
        dataclasses.replace(LUNARLANDER, train_frequency=12)),
    "lunarlander-fast": Preset(
        "beyond the report: 8 envs, a wider network, a 50k buffer, batches of 128; reaches 200 in 300k steps",
        dataclasses.replace(LUNARLANDER, num_envs=8, hidden_size=256, learning_rate=5e-4, batch_size=128,
                            buffer_size=50_000, target_network_frequency=250, train_frequency=4, learning_starts=5000,
                            epsilon_decay=0.98, end_e=0.05, total_episodes=100_000, total_timesteps=300_000),
        **BEYOND),
    # One change each to the report's LunarLander setting, to find what keeps it from learning
    "lunarlander-end-e-0.05": Preset(
        "beyond the report (diagnosis): the best LunarLander setting with epsilon kept at 0.05 or more",
        dataclasses.replace(LUNARLANDER, end_e=0.05), **BEYOND),
    "lunarlander-buffer-50000": Preset(
        "beyond the report (diagnosis): the best LunarLander setting with a 50k replay memory",
        dataclasses.replace(LUNARLANDER, buffer_size=50_000), **BEYOND),
    "lunarlander-hidden-256": Preset(
        "beyond the report (diagnosis): the best LunarLander setting with 256 hidden units",
        dataclasses.replace(LUNARLANDER, hidden_size=256), **BEYOND),
    "lunarlander-lr-5e-4": Preset(
        "beyond the report (diagnosis): the best LunarLander setting with a learning rate of 5e-4",
        dataclasses.replace(LUNARLANDER, learning_rate=5e-4), **BEYOND),
    "lunarlander-max-target": Preset(
        "beyond the report (diagnosis): the best LunarLander setting with the pseudocode's max over the target network",
        dataclasses.replace(LUNARLANDER, double_q=False), **BEYOND),
})
DEFAULT_PRESET = "cartpole"
SCRIPT = "ddqn.py"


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


def make_vector_env(args: Args, run_dir: str) -> gym.vector.VectorEnv:
    # Every mode autoresets on the next step: the step after an episode ends only resets that env.
    if args.vector_mode == "native":
        return gym.make_vec(args.env_id, num_envs=args.num_envs, vectorization_mode="vector_entry_point",
                            max_episode_steps=args.max_episode_steps)
    if args.vector_mode == "envpool":
        return EnvPoolVectorEnv(args.env_id, args.num_envs, args.seed, args.max_episode_steps)
    thunks = [make_env(args.env_id, i, args.max_episode_steps, args.capture_video, run_dir) for i in range(args.num_envs)]
    if args.vector_mode == "async":
        return gym.vector.AsyncVectorEnv(thunks)
    return gym.vector.SyncVectorEnv(thunks)


class EnvPoolVectorEnv:
    """EnvPool's C++ envs, stepped in its own threads, behind the part of gymnasium's VectorEnv
    that the loop uses. Seeds are fixed when the pool is made; its Box2D observation bounds are
    wrong ([1.2e-38, 3.4e38]) and are never read here."""

    def __init__(self, env_id: str, num_envs: int, seed: int, max_episode_steps: int):
        import warnings

        import envpool

        with warnings.catch_warnings():  # its spaces' float64 bounds, cast to float32, warn
            warnings.simplefilter("ignore", UserWarning)
            self.pool = envpool.make_gymnasium(env_id, num_envs=num_envs, seed=seed,
                                               max_episode_steps=max_episode_steps)
            self.single_observation_space = self.pool.observation_space
            self.single_action_space = self.pool.action_space
        self.num_envs = num_envs
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        return self.pool.reset()

    def step(self, actions: np.ndarray):
        return self.pool.step(actions)

    def close(self) -> None:
        self.pool.close()


class QNetwork(nn.Module):
    """One hidden layer with LayerNorm, as in the report (LayerNorm against diverging outputs)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden_size: int):
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs_dim, hidden_size),
            nn.LayerNorm(hidden_size),
            nn.ReLU(),
            nn.Linear(hidden_size, n_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class NumpyQNetwork:
    """The Q-network's forward pass in numpy, for acting: it runs once per vector step on a few
    observations, where torch's per-op dispatch costs more than the maths. On the CPU the arrays
    are views of the torch parameters, so every optimizer step shows in them; elsewhere `sync`
    copies them."""

    def __init__(self, q_network: QNetwork):
        self.q_network = q_network
        self.sync()

    def sync(self) -> None:
        first, norm, _, last = self.q_network.network
        params = (first.weight, first.bias, norm.weight, norm.bias, last.weight, last.bias)
        self.w1, self.b1, self.gain, self.shift, self.w2, self.b2 = (p.detach().cpu().numpy() for p in params)
        self.eps = norm.eps

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h = obs @ self.w1.T + self.b1
        h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + self.eps) * self.gain + self.shift
        return np.maximum(h, 0.0) @ self.w2.T + self.b2


class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays; the oldest is overwritten first.
    `alloc` is np.zeros, or `shared_zeros` for a memory that an actor process fills."""

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations")

    def __init__(self, capacity: int, obs_dim: int, seed: int, alloc=np.zeros):
        self.capacity = capacity
        self.obs = alloc((capacity, obs_dim), dtype=np.float32)
        self.next_obs = alloc((capacity, obs_dim), dtype=np.float32)
        self.actions = alloc(capacity, dtype=np.int64)
        self.rewards = alloc(capacity, dtype=np.float32)
        self.terminations = alloc(capacity, dtype=np.float32)
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, actions, rewards, next_obs, terminations) -> None:
        """Store a batch of n transitions (n <= capacity) at the n slots after the last one."""
        n = len(actions)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.actions[idx] = actions
        self.rewards[idx] = rewards
        self.next_obs[idx] = next_obs
        self.terminations[idx] = terminations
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

    def sample(self, batch_size: int, skip_next: int = 0) -> tuple[torch.Tensor, ...]:
        """Uniformly, with replacement, as torch tensors sharing the sampled arrays' memory. With
        `skip_next`, a full buffer leaves out the slots that the next `skip_next` transitions
        overwrite, which an actor process may be writing while the learner reads."""
        if skip_next and self.size == self.capacity:
            offsets = self.rng.integers(0, self.capacity - skip_next, size=batch_size)
            idx = (self.pos + skip_next + offsets) % self.capacity
        else:
            idx = self.rng.integers(0, self.size, size=batch_size)
        return tuple(torch.from_numpy(getattr(self, name)[idx]) for name in self.FIELDS)


def epsilon_at(episodes_done: int, start_e: float, end_e: float, decay: float) -> float:
    """Epsilon after `episodes_done` episodes: start_e * decay**episodes, never below end_e."""
    return max(end_e, start_e * decay**episodes_done)


def td_target(
    rewards: torch.Tensor,
    terminations: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: float,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * Q_target(s', a').

    With `next_q_online`, a' = argmax of the online network (Double DQN); without it, a' is
    the target network's own argmax (the report's pseudocode). Only termination zeroes the
    bootstrap: a time-limit truncation is not an end of the MDP, so its s' is still valued.
    """
    if next_q_online is None:
        next_value = next_q_target.max(dim=1).values
    else:
        next_value = next_q_target.gather(1, next_q_online.argmax(dim=1, keepdim=True)).squeeze(1)
    return rewards + gamma * (1.0 - terminations) * next_value


def gradient_step(q_network: QNetwork, target_network: QNetwork, optimizer: torch.optim.Optimizer,
                  batch: tuple[torch.Tensor, ...], gamma: float, double_q: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """One Adam step on the MSE between Q(s, a) and the TD targets of a replay batch
    (obs, actions, rewards, next obs, terminations); return the loss and the mean Q(s, a)."""
    b_obs, b_actions, b_rewards, b_next_obs, b_terminations = batch
    with torch.no_grad():
        next_q_target = target_network(b_next_obs)
        next_q_online = q_network(b_next_obs) if double_q else None
        targets = td_target(b_rewards, b_terminations, next_q_target, gamma, next_q_online)
    q_taken = q_network(b_obs).gather(1, b_actions.unsqueeze(1)).squeeze(1)
    loss = F.mse_loss(q_taken, targets)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.detach(), q_taken.detach().mean()


def steps_crossed(before: int, after: int, every: int) -> int:
    """How many multiples of `every` lie in (before, after]: how often an every-k-steps event fires
    when the global step jumps from `before` to `after` (several envs step at once)."""
    return after // every - before // every


def shared_zeros(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A zeroed array in anonymous shared memory: a process forked after this call sees every
    write to it, nothing appears in /dev/shm, and the kernel frees it with the last process that
    maps it, however the processes end."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    return np.frombuffer(mmap.mmap(-1, max(count * dtype.itemsize, 1)), dtype=dtype, count=count).reshape(shape)


def write_weights(network: nn.Module, flat: np.ndarray) -> None:
    """Every parameter of `network`, in order, into the flat float32 array."""
    offset = 0
    for parameter in network.parameters():
        values = parameter.detach().cpu().numpy().ravel()
        flat[offset:offset + values.size] = values
        offset += values.size


def read_weights(flat: np.ndarray, network: nn.Module) -> None:
    """The flat array back into `network`'s parameters, in place (numpy views of them see it)."""
    offset = 0
    for parameter in network.parameters():
        values = parameter.detach().numpy()
        values[...] = flat[offset:offset + values.size].reshape(values.shape)
        offset += values.size


def die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux's PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):  # no prctl: the pipe's end still stops the collector
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def epsilon_greedy(acting_q_network: NumpyQNetwork, obs: np.ndarray, epsilon: float,
                   explore_rng: np.random.Generator, action_space: gym.Space) -> np.ndarray:
    """Each env explores on its own draw: a random action with probability epsilon, else the
    greedy one. The network runs only if some env acts greedily, the space samples only if one explores."""
    explore = explore_rng.random(len(obs)) < epsilon
    if explore.all():
        return action_space.sample()
    actions = acting_q_network(obs).argmax(axis=1)
    return np.where(explore, action_space.sample(), actions) if explore.any() else actions


def allowed_gradient_steps(global_step: int, learning_from: int, train_frequency: int) -> int:
    """Gradient steps due by `global_step`: one per multiple of f after `learning_from`, the step
    count before the first vector step at which learning could start (-1: not yet). The serial
    loop takes exactly these, so the pipelined learner keeps the preset's replay ratio."""
    return 0 if learning_from < 0 else global_step // train_frequency - learning_from // train_frequency


def rng_to_words(rng: np.random.Generator, out: np.ndarray) -> None:
    """A PCG64 generator's state as six 64-bit words (its 128-bit state and increment, then its
    buffered 32-bit draw), which cross processes in shared memory."""
    state = rng.bit_generator.state
    words = (state["state"]["state"] >> 64, state["state"]["state"], state["state"]["inc"] >> 64,
             state["state"]["inc"], state["has_uint32"], state["uinteger"])
    out[:] = [word & (2**64 - 1) for word in words]


def rng_state_from_words(words: np.ndarray) -> dict:
    w = [int(word) for word in words]
    return {"bit_generator": "PCG64", "state": {"state": w[0] << 64 | w[1], "inc": w[2] << 64 | w[3]},
            "has_uint32": w[4], "uinteger": w[5]}


EPISODE_LOG = 4096  # finished episodes the actor may be ahead of the learner's log; it waits beyond


class SharedState:
    """What the actor and the learner tell each other, in anonymous shared memory (`shared_zeros`):
    counters, the published weights with their version, a ring of finished episodes, and for a
    checkpoint the actor's random streams and which envs autoreset next."""

    COUNTERS = ("global_step", "learning_from", "buffer_pos", "buffer_size", "episodes", "episodes_logged",
                "gradient_steps", "weights_begun", "weights_version", "acting_version", "actor_done", "stop",
                "pause", "paused")

    def __init__(self, num_parameters: int, num_envs: int):
        self.counters = shared_zeros((len(self.COUNTERS),), np.int64)
        self.counters[self.COUNTERS.index("learning_from")] = -1
        self.weights = shared_zeros((num_parameters,), np.float32)
        self.streams = shared_zeros((2, 6), np.uint64)  # the exploration and action-space streams (`rng_to_words`)
        self.autoreset = shared_zeros((num_envs,), bool)
        self.phase_seconds = shared_zeros((2,), np.float64)  # the actor's seconds in the env and in acting
        self.episode_returns = shared_zeros((EPISODE_LOG,), np.float64)
        self.episode_lengths = shared_zeros((EPISODE_LOG,), np.int64)
        self.episode_steps = shared_zeros((EPISODE_LOG,), np.int64)
        self.episode_ended_at = shared_zeros((EPISODE_LOG,), np.float64)

    def __getitem__(self, name: str) -> int:
        return int(self.counters[self.COUNTERS.index(name)])

    def __setitem__(self, name: str, value: int) -> None:
        self.counters[self.COUNTERS.index(name)] = value

    def publish(self, q_network: nn.Module, version: int) -> None:
        """The learner's weights after `version` gradient steps. The two version counters bracket
        the copy, so a reader can tell a copy it raced with (numpy's stores reach the other
        process in program order on x86-64)."""
        self["weights_begun"] = version
        write_weights(q_network, self.weights)
        self["weights_version"] = version

    def actor_streams(self) -> dict[str, np.random.Generator]:
        """Generators in the states the actor wrote last, as the serial loop's checkpoint holds them."""
        generators = {"explore": np.random.default_rng(), "action_space": np.random.default_rng()}
        for words, generator in zip(self.streams, generators.values()):
            generator.bit_generator.state = rng_state_from_words(words)
        return generators

    def take_weights(self, q_network: nn.Module, staging: np.ndarray) -> bool:
        """Copy newer published weights into `q_network`; False where there are none, or where the
        learner began another copy meanwhile (the actor keeps its weights and tries next step)."""
        version = self["weights_version"]
        if version == self["acting_version"]:
            return False
        staging[:] = self.weights
        if self["weights_begun"] != version:
            return False
        read_weights(staging, q_network)
        self["acting_version"] = version
        return True


class ActorFailed(RuntimeError):
    """The actor process died or raised; the message says how."""


class Actor:
    """--pipeline: an actor process steps the envs with epsilon-greedy numpy acting and writes every
    transition into the replay memory, shared with the learner, while the learner samples it and
    takes gradient steps. Each side waits when it runs ahead: the learner when it has taken the
    gradient steps due (`allowed_gradient_steps`), the actor when more than a vector step's worth
    are due and not yet taken. Epsilon, C and the learning start keep counting environment
    steps. The actor ignores Ctrl-C, which the learner handles, and the kernel kills it when the
    learner dies. For a checkpoint the learner pauses the actor (`pause`), which writes its
    random streams and autoreset flags into the shared state and waits; a resumed actor starts
    from the checkpoint's counters and streams."""

    def __init__(self, args: Args, run_dir: str, q_network: QNetwork, rb: ReplayBuffer, restored: dict | None = None):
        self.state = SharedState(sum(p.numel() for p in q_network.parameters()), args.num_envs)
        version = 0
        if restored is not None:
            version = restored["gradient_steps"]
            for name, value in [("global_step", restored["global_step"]), ("gradient_steps", version),
                                ("learning_from", restored.get("learning_from", -1)), ("buffer_pos", rb.pos),
                                ("buffer_size", rb.size), ("episodes", len(restored["episodes"]["returns"])),
                                ("episodes_logged", len(restored["episodes"]["returns"])), ("acting_version", version)]:
                self.state[name] = value
        self.state.publish(q_network, version)
        acting_network = copy.deepcopy(q_network).cpu()  # the actor never touches the learner's device
        context = multiprocessing.get_context("fork")  # the shared memory and the objects pass by inheritance
        self.connection, child_end = context.Pipe()
        self.process = context.Process(target=run_actor, name="actor", args=(
            child_end, os.getpid(), args, run_dir, acting_network, rb, self.state, restored))
        self.process.start()
        child_end.close()

    def check(self) -> None:
        """Raise ActorFailed if the actor has died or reported an error."""
        if self.connection.poll():
            try:
                message = self.connection.recv()
            except (EOFError, OSError):
                message = None
            if message is not None:
                raise ActorFailed(f"the actor process failed: {message[1]}")
        if not self.process.is_alive() and not self.state["actor_done"]:
            self.process.join(5)
            raise ActorFailed(f"the actor process died (exit code {self.process.exitcode})")

    def pause(self) -> None:
        """Stop the actor between two vector steps, its streams and flags written; return once it
        waits (or has ended)."""
        self.state["pause"] = 1
        while not self.state["paused"] and not self.state["actor_done"]:
            self.check()
            time.sleep(0.0001)

    def resume(self) -> None:
        self.state["pause"] = 0

    def close(self) -> None:
        self.state["stop"] = 1
        self.process.join(30)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


def run_actor(connection, parent_pid: int, args: Args, run_dir: str, q_network: QNetwork, rb: ReplayBuffer,
              state: SharedState, restored: dict | None = None) -> None:
    """The actor process: act, step, store, count episodes, take new weights; wait while the learner
    is behind on the gradient steps due, or while it takes a checkpoint; stop at the episode or
    step budget or when told. A resumed actor goes on from the checkpoint, as the serial loop does."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    envs, interrupted, streams = None, False, None
    autoreset = np.zeros(args.num_envs, dtype=bool)
    try:
        envs = make_vector_env(args, run_dir)
        envs.action_space.seed(args.seed)
        acting_q_network = NumpyQNetwork(q_network)
        staging = np.empty_like(state.weights)
        explore_rng = np.random.default_rng(args.seed + 1)
        running_returns, running_lengths = np.zeros(args.num_envs), np.zeros(args.num_envs, dtype=np.int64)
        timer = PhaseTimer("env", "act")
        global_step, episodes = state["global_step"], state["episodes"]
        epsilon = epsilon_at(episodes, args.start_e, args.end_e, args.epsilon_decay)
        slack = -(-args.num_envs // args.train_frequency) + 1  # the gradient steps one vector step makes due
        streams = {"explore": explore_rng, "action_space": envs.action_space.np_random}
        obs, _ = envs.reset(seed=(args.seed + global_step) % 2**31)
        if restored is not None:  # as the serial loop resumes: new episodes, the autoreset step they stand for
            restore_random_streams(restored["random_streams"], streams)
            if any(restored["autoreset"]):
                epsilon_greedy(acting_q_network, obs, epsilon, explore_rng, envs.action_space)
        while episodes < args.total_episodes and global_step < args.total_timesteps:
            while (allowed_gradient_steps(global_step, state["learning_from"], args.train_frequency)
                   - state["gradient_steps"] > slack or episodes - state["episodes_logged"] >= EPISODE_LOG):
                if state["stop"] or state["pause"]:
                    break
                time.sleep(0.0001)
            if state["pause"]:  # a checkpoint: what only this process knows, then wait
                for words, generator in zip(state.streams, streams.values()):
                    rng_to_words(generator, words)
                state.autoreset[:] = autoreset
                state["paused"] = 1
                while state["pause"] and not state["stop"]:
                    time.sleep(0.0001)
                state["paused"] = 0
                continue
            if state["stop"]:
                interrupted = True
                break
            state.take_weights(q_network, staging)
            with timer("act"):
                actions = epsilon_greedy(acting_q_network, obs, epsilon, explore_rng, envs.action_space)
            with timer("env"):
                next_obs, rewards, terminations, truncations, _ = envs.step(actions)
            real = ~autoreset
            rb.add(obs[real], actions[real], rewards[real], next_obs[real], terminations[real])
            step_before, global_step = global_step, global_step + int(real.sum())
            running_returns += np.where(real, rewards, 0.0)
            running_lengths += real
            dones = terminations | truncations
            ended_at = time.perf_counter()
            for i in np.flatnonzero(dones)[:args.total_episodes - episodes]:
                slot = episodes % EPISODE_LOG
                state.episode_returns[slot], state.episode_lengths[slot] = running_returns[i], running_lengths[i]
                state.episode_steps[slot], state.episode_ended_at[slot] = global_step, ended_at
                episodes += 1
            running_returns[dones], running_lengths[dones] = 0.0, 0
            epsilon = epsilon_at(episodes, args.start_e, args.end_e, args.epsilon_decay)
            autoreset = dones
            obs = next_obs
            # what the learner reads: the transitions before the counters that make them visible
            state.phase_seconds[:] = timer.seconds["env"], timer.seconds["act"]
            state["buffer_pos"], state["buffer_size"] = rb.pos, rb.size
            if state["learning_from"] < 0 and global_step >= args.learning_starts and rb.size >= args.batch_size:
                state["learning_from"] = step_before
            state["episodes"], state["global_step"] = episodes, global_step
    except (EOFError, OSError):  # the learner is gone
        pass
    except Exception as error:  # an env that raised: the learner reports it and stops
        try:
            connection.send(("error", f"{type(error).__name__}: {error}"))
        except OSError:
            pass
    finally:
        if streams is not None:  # for the checkpoint at the end
            for words, generator in zip(state.streams, streams.values()):
                rng_to_words(generator, words)
            state.autoreset[:] = autoreset
        state["actor_done"] = 1
        if envs is not None:
            close_envs(envs, args.vector_mode, interrupted)


def log_actor_episodes(state: SharedState, args: Args, episodes: Episodes, counts: dict, writer: SummaryWriter,
                       progress: Progress, global_step: int, start_time: float) -> None:
    """Log the episodes that the actor finished since the last call, in order."""
    while counts["episodes"] < state["episodes"]:
        slot = counts["episodes"] % EPISODE_LOG
        episodes.record(float(state.episode_returns[slot]), int(state.episode_lengths[slot]),
                        int(state.episode_steps[slot]), float(state.episode_ended_at[slot]))
        counts["episodes"] += 1
        state["episodes_logged"] = counts["episodes"]
        writer.add_scalar("charts/epsilon", epsilon_at(counts["episodes"], args.start_e, args.end_e,
                                                       args.epsilon_decay), int(state.episode_steps[slot]))
        progress.update(counts["episodes"], global_step, episodes.recent_mean(),
                        int(global_step / (time.perf_counter() - start_time)))


def checkpoint_beside_actor(run_dir: str, args: Args, actor: Actor, counts: dict, episodes: Episodes,
                            start_time: float, q_network: QNetwork, target_network: QNetwork,
                            optimizer: torch.optim.Optimizer, rb: ReplayBuffer) -> None:
    """--pipeline's checkpoint, with the actor paused (or ended) and its episodes logged: the
    serial loop's, from the shared state, plus the step from which gradient steps fall due."""
    state, started = actor.state, time.perf_counter()
    check_finite({}, q_network, state["global_step"], counts["checkpoint"])
    rb.pos, rb.size = state["buffer_pos"], state["buffer_size"]
    counts["checkpoint"] = save_checkpoint(
        run_dir, args, state["global_step"], counts["gradient_steps"], started - start_time, episodes,
        state.autoreset.copy(), q_network, target_network, optimizer, rb, state.actor_streams(),
        learning_from=state["learning_from"])
    counts["checkpoint_seconds"].append(time.perf_counter() - started)


def learn_beside_actor(actor: Actor, args: Args, run_dir: str, q_network: QNetwork, target_network: QNetwork,
                       optimizer: torch.optim.Optimizer, rb: ReplayBuffer, device: torch.device, episodes: Episodes,
                       timer: PhaseTimer, progress: Progress, writer: SummaryWriter, start_time: float,
                       counts: dict) -> None:
    """The learner's loop with --pipeline: log the episodes the actor finished, take the gradient
    steps that are due, sync the target network as their environment steps cross multiples of C,
    publish the weights after each, and every checkpoint_frequency env steps pause the actor for a
    checkpoint; `counts` holds the global and gradient steps as they grow, and the checkpoints."""
    state = actor.state
    logged_step = checkpointed_step = counts["global_step"]
    env_seconds = act_seconds = 0.0
    while True:
        finished = state["actor_done"]  # read first: once it is set, the step count is final
        global_step = state["global_step"]
        log_actor_episodes(state, args, episodes, counts, writer, progress, global_step, start_time)
        if args.checkpoint_frequency and steps_crossed(checkpointed_step, global_step, args.checkpoint_frequency):
            actor.pause()
            global_step = checkpointed_step = state["global_step"]
            log_actor_episodes(state, args, episodes, counts, writer, progress, global_step, start_time)
            checkpoint_beside_actor(run_dir, args, actor, counts, episodes, start_time, q_network, target_network,
                                    optimizer, rb)
            actor.resume()
        due = allowed_gradient_steps(global_step, state["learning_from"], args.train_frequency)
        if counts["gradient_steps"] < due:
            with timer("update"):
                rb.pos, rb.size = state["buffer_pos"], state["buffer_size"]
                batch = tuple(t.to(device) for t in rb.sample(args.batch_size, skip_next=2 * args.num_envs))
                loss, q_taken = gradient_step(q_network, target_network, optimizer, batch, args.gamma, args.double_q)
                counts["gradient_steps"] += 1
                # the environment step at which the serial loop takes this gradient step
                step = args.train_frequency * (state["learning_from"] // args.train_frequency
                                               + counts["gradient_steps"])
                if steps_crossed(step - args.train_frequency, step, args.target_network_frequency):
                    target_network.load_state_dict(q_network.state_dict())
                state.publish(q_network, counts["gradient_steps"])
                state["gradient_steps"] = counts["gradient_steps"]
            if counts["gradient_steps"] % 100 == 0:
                td_loss = loss.item()
                check_finite({"td_loss": td_loss}, q_network, step, counts["checkpoint"])
                writer.add_scalar("losses/td_loss", td_loss, step)
                writer.add_scalar("losses/q_values", q_taken.item(), step)
        elif finished:
            break
        else:
            actor.check()
            time.sleep(0.0001)
        counts["global_step"] = global_step
        if steps_crossed(logged_step, global_step, 1000):
            logged_step = global_step
            timer.add("env", state.phase_seconds[0] - env_seconds)
            timer.add("act", state.phase_seconds[1] - act_seconds)
            env_seconds, act_seconds = float(state.phase_seconds[0]), float(state.phase_seconds[1])
            writer.add_scalar("charts/SPS", int(global_step / (time.perf_counter() - start_time)), global_step)
            counts["sps_logged_at"] = global_step
            writer.add_scalar("charts/policy_lag", counts["gradient_steps"] - state["acting_version"], global_step)
            if state["learning_from"] >= 0 and global_step > state["learning_from"]:
                writer.add_scalar("charts/replay_ratio", counts["gradient_steps"] * args.batch_size
                                  / (global_step - state["learning_from"]), global_step)
            timer.log(writer, global_step)
    counts["global_step"] = state["global_step"]
    actor.check()


def best_recent_mean(returns: list[float], window: int = 100) -> tuple[float, int]:
    """The best mean return over `window` consecutive episodes (over all of them while there are
    fewer) and the 1-based number of the episode that closes the first such window; (nan, 0)
    without episodes. A run can hold its best and then forget, so the last window alone hides it."""
    if not returns:
        return float("nan"), 0
    window = min(window, len(returns))
    sums = np.cumsum(np.insert(np.asarray(returns, dtype=np.float64), 0, 0.0))
    means = (sums[window:] - sums[:-window]) / window
    best = int(np.argmax(means))
    return float(means[best]), best + window


class Episodes:
    """Each env's running return and length, and every finished episode's return, global step and
    wall second, written to TensorBoard as it ends."""

    def __init__(self, num_envs: int, writer: SummaryWriter, start_time: float):
        self.writer, self.start_time = writer, start_time
        self.running_returns = np.zeros(num_envs)
        self.running_lengths = np.zeros(num_envs, dtype=np.int64)
        self.returns: list[float] = []
        self.steps: list[int] = []  # the global step at each episode's end
        self.seconds: list[float] = []  # wall seconds at each episode's end, for time-to-solve figures
        self.recent: deque[float] = deque(maxlen=100)

    def add(self, rewards: np.ndarray, real: np.ndarray) -> None:
        self.running_returns += np.where(real, rewards, 0.0)
        self.running_lengths += real

    def end(self, dones: np.ndarray, global_step: int, limit: int) -> None:
        """Count and log the episodes that `dones` ends, at most `limit` of them (the episode budget)."""
        for i in np.flatnonzero(dones)[:limit]:
            self.record(float(self.running_returns[i]), int(self.running_lengths[i]), global_step,
                        time.perf_counter())
        self.running_returns[dones] = 0.0
        self.running_lengths[dones] = 0

    def record(self, ret: float, length: int, global_step: int, ended_at: float) -> None:
        """One finished episode, ended at `ended_at` (a time.perf_counter() value)."""
        self.returns.append(ret)
        self.steps.append(global_step)
        self.seconds.append(ended_at - self.start_time)
        self.recent.append(ret)
        self.writer.add_scalar("charts/episodic_return", ret, global_step)
        self.writer.add_scalar("charts/episodic_length", length, global_step)
        self.writer.add_scalar("charts/episodic_return_by_episode", ret, len(self.returns))

    def recent_mean(self, empty: float = float("nan")) -> float:
        return float(np.mean(self.recent)) if self.recent else empty

    def state(self) -> dict:
        return {"returns": self.returns, "steps": self.steps, "seconds": self.seconds}

    def restore(self, state: dict) -> None:
        """The finished episodes of a checkpoint; the episodes that were running are dropped."""
        self.returns, self.steps, self.seconds = list(state["returns"]), list(state["steps"]), list(state["seconds"])
        self.recent.extend(self.returns[-self.recent.maxlen:])


class PhaseTimer:
    """Wall seconds spent in the loop's phases, logged as shares of the time between two logs
    (charts/time_env, charts/time_act, charts/time_update; the rest is storage, bookkeeping and
    logging), so that a run says where its time goes. `with timer("env"): ...` times a phase.
    Seconds that another process spent in parallel (`add`) overlap, so the shares may sum past 1."""

    def __init__(self, *phases: str):
        self.seconds = dict.fromkeys(phases, 0.0)
        self.since = time.perf_counter()
        self.phase = ""

    def __call__(self, phase: str) -> PhaseTimer:
        self.phase = phase
        return self

    def __enter__(self) -> None:
        self.started = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.seconds[self.phase] += time.perf_counter() - self.started

    def add(self, phase: str, seconds: float) -> None:
        """Seconds spent in `phase` elsewhere (in another process, which overlaps with this one's)."""
        self.seconds[phase] += seconds

    def log(self, writer: SummaryWriter, global_step: int) -> None:
        now = time.perf_counter()
        for phase, seconds in self.seconds.items():
            writer.add_scalar(f"charts/time_{phase}", seconds / max(now - self.since, 1e-9), global_step)
            self.seconds[phase] = 0.0
        self.since = now


class Progress:
    """A tqdm bar on a terminal; elsewhere (logs, CI) a plain line every few seconds.

    Training ends at an episode or a step budget, whichever comes first, so the bar shows
    the larger of the two fractions done."""

    def __init__(self, total_episodes: int, total_timesteps: int, every_seconds: float = 5.0):
        self.total_episodes, self.total_timesteps = total_episodes, total_timesteps
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=100, bar_format="{l_bar}{bar}| {elapsed}<{remaining}{postfix}", dynamic_ncols=True)
        self.every_seconds = every_seconds
        self.next_print = time.perf_counter() + every_seconds

    def update(self, episodes_done: int, global_step: int, recent_return: float, sps: int) -> None:
        if self.bar is not None:
            done = 100 * max(episodes_done / self.total_episodes, global_step / self.total_timesteps)
            self.bar.update(min(done, 100) - self.bar.n)
            self.bar.set_postfix(episode=episodes_done, step=global_step, ret=f"{recent_return:.1f}", sps=sps)
        elif time.perf_counter() >= self.next_print:
            print(f"episode {episodes_done} step {global_step} mean return {recent_return:.1f} SPS {sps}", flush=True)
            self.next_print = time.perf_counter() + self.every_seconds

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def make_eval_env(args: Args, run_dir: str) -> gym.Env:
    """One env for evaluation; with --capture-video every episode is filmed into run_dir/videos-eval."""
    if not args.capture_video:
        return gym.make(args.env_id, max_episode_steps=args.max_episode_steps)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(args.env_id, max_episode_steps=args.max_episode_steps, render_mode="rgb_array")
    return gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos-eval"), episode_trigger=lambda _: True)


def evaluate(q_network: QNetwork, args: Args, device: torch.device, writer: SummaryWriter, run_dir: str) -> list[float]:
    """Returns of `args.eval_episodes` episodes on a fresh env seeded apart from training: greedy
    (argmax), or with --eval-stochastic epsilon-greedy at --end-e; logged as eval/episodic_return."""
    env = make_eval_env(args, run_dir)
    explore_rng = np.random.default_rng(args.seed + 100_000)
    epsilon = args.end_e if args.eval_stochastic else 0.0
    returns = []
    obs, _ = env.reset(seed=args.seed + 100_000)
    while len(returns) < args.eval_episodes:
        episode_return, done = 0.0, False
        while not done:
            with torch.inference_mode():
                action = q_network(torch.as_tensor(obs, device=device).unsqueeze(0)).argmax(1).item()
            if epsilon and explore_rng.random() < epsilon:
                action = int(explore_rng.integers(env.action_space.n))
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        writer.add_scalar("eval/episodic_return", episode_return, len(returns))
        returns.append(episode_return)
        obs, _ = env.reset()
    env.close()
    kind = f"epsilon-greedy ({epsilon})" if args.eval_stochastic else "greedy"
    print(f"eval: mean return {np.mean(returns):.1f} +/- {np.std(returns):.1f} over {len(returns)} {kind} episodes")
    return returns


def save_model(path: str, q_network: QNetwork, args: Args) -> None:
    """The Q network's weights with what `load_model` checks: the script, the env, the width."""
    torch.save({"script": SCRIPT, "env_id": args.env_id, "hidden_size": args.hidden_size,
                "q_network": q_network.state_dict()}, path)


def load_model(args: Args, obs_dim: int, n_actions: int) -> QNetwork:
    """The Q network of the --load-model file; CheckpointError where the file is another script's
    or another env's, or its weights do not fit."""
    path = args.load_model
    saved = read_file(path)
    if not isinstance(saved, dict) or saved.get("script") != SCRIPT or "q_network" not in saved:
        raise CheckpointError(f"--load-model {path}: not a model saved by {SCRIPT} --save-model")
    if saved["env_id"] != args.env_id:
        raise CheckpointError(f"--load-model {path}: trained on {saved['env_id']}, not {args.env_id} "
                              f"(pass its preset or --env-id {saved['env_id']})")
    q_network = QNetwork(obs_dim, n_actions, int(saved["hidden_size"]))
    try:
        q_network.load_state_dict(saved["q_network"])
    except RuntimeError as error:
        raise CheckpointError(f"--load-model {path}: its weights do not fit the network "
                              f"({str(error).splitlines()[-1].strip()})") from None
    return q_network


def evaluate_saved_model(args: Args) -> dict:
    """--load-model: no training; evaluate the saved network, write eval.json into a run folder of
    its own, and return what it holds."""
    observation_space, action_space = check_env(args.env_id)
    q_network = load_model(args, int(np.prod(observation_space.shape)), int(action_space.n))
    args = dataclasses.replace(args, eval_episodes=args.eval_episodes or 10)
    run_dir = os.path.join(args.runs_dir, f"{args.env_id}__{args.exp_name}-eval__{args.seed}__{int(time.time())}")
    writer = SummaryWriter(run_dir)
    returns = evaluate(q_network, args, torch.device("cpu"), writer, run_dir)
    writer.close()
    result = {"run_dir": run_dir, "model": os.path.abspath(args.load_model), "env_id": args.env_id,
              "deterministic": not args.eval_stochastic, "returns": returns, "mean": float(np.mean(returns)),
              "std": float(np.std(returns))}
    with open(os.path.join(run_dir, "eval.json"), "w") as f:
        json.dump(result, f, indent=1)
    return result


def close_envs(envs, vector_mode: str, interrupted: bool) -> None:
    try:
        envs.close(terminate=interrupted) if vector_mode == "async" else envs.close()
    except Exception:  # workers that died with the interrupt cannot be closed politely
        pass


def run_summary(run_dir: str, episodes: Episodes, global_step: int, sps: int, seconds: float, **fields) -> dict:
    """The run's plain values, which `main` returns and completed.json holds: steps, episodes and
    their returns, the last and the best 100-episode means, SPS, the wall seconds of training
    (the evaluation after it left out), and `fields`."""
    best_return, best_episode = best_recent_mean(episodes.returns)
    return {
        "run_dir": run_dir,
        "global_step": global_step,
        "episodes": len(episodes.returns),
        "episode_returns": episodes.returns,
        "episode_seconds": episodes.seconds,
        "episode_steps": episodes.steps,
        "mean_recent_return": episodes.recent_mean(),
        "best_recent_return": best_return,
        "best_recent_return_episode": best_episode,
        "best_recent_return_step": episodes.steps[best_episode - 1] if best_episode else 0,
        "sps": sps,
        "seconds": seconds,
        **fields,
    }


def mark_completed(run_dir: str, summary: dict) -> None:
    """Write the summary to `completed.json`, atomically and last: a sweep (benchmarks/reproduce.py)
    skips a run folder that has it and re-runs one that does not."""
    partial = os.path.join(run_dir, "completed.json.partial")
    with open(partial, "w") as f:
        json.dump(summary, f, indent=1)
    os.replace(partial, os.path.join(run_dir, "completed.json"))


CHECKPOINT = "checkpoint.pt"
# the flags a resumed run may change: its budgets, its outputs, its threads
RESUMABLE = ("total_timesteps", "total_episodes", "checkpoint_frequency", "eval_episodes", "eval_stochastic",
             "save_model", "capture_video", "torch_threads", "runs_dir", "resume")
BY_EPISODE = ("charts/episodic_return_by_episode",)  # tags whose step is the episode's number


class CheckpointError(ValueError):
    """A checkpoint or saved model that cannot be read or does not fit the run; the message says why."""


class Diverged(RuntimeError):
    """A loss or a weight that is no longer finite; the message names the step and the last good checkpoint."""


def read_file(path: str) -> dict:
    """A checkpoint or a saved model, loaded without running code from the file: tensors and plain
    values only (`weights_only`), so a tampered file is refused."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    except Exception as error:  # truncated, corrupt, or holding objects other than tensors and plain values
        lines = [line.strip() for line in str(error).splitlines() if line.strip()] or [type(error).__name__]
        refusal = [line.split(" was not an allowed")[0] for line in lines if "WeightsUnpickler error" in line]
        raise CheckpointError(f"{path} cannot be read ({(refusal or lines)[0]})") from None


def write_checkpoint(run_dir: str, state: dict) -> str:
    """`state` into run_dir/checkpoint.pt atomically (written beside it, then renamed over it); the
    checkpoint before is kept as checkpoint.pt.previous, for one that a crash leaves unreadable."""
    path = os.path.join(run_dir, CHECKPOINT)
    torch.save(state, path + ".partial")
    if os.path.exists(path):
        os.replace(path, path + ".previous")
    os.replace(path + ".partial", path)
    return path


def read_checkpoint(run_dir: str) -> tuple[dict, str]:
    """The run folder's newest readable checkpoint and its path; an unreadable one is reported in
    one line on stderr and the one before it taken."""
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"--resume {run_dir}: no such run folder")
    path = os.path.join(run_dir, CHECKPOINT)
    candidates = [p for p in (path, path + ".previous") if os.path.exists(p)]
    if not candidates:
        raise CheckpointError(f"--resume {run_dir}: the run folder has no {CHECKPOINT} (see --checkpoint-frequency)")
    for candidate in candidates:
        try:
            state = read_file(candidate)
        except CheckpointError as error:
            if candidate == candidates[-1]:
                raise CheckpointError(f"{error}, and there is no checkpoint before it") from None
            print(f"{SCRIPT}: {error}; using the checkpoint before it", file=sys.stderr)
            continue
        if not isinstance(state, dict) or state.get("script") != SCRIPT:
            raise CheckpointError(f"{candidate} is not a checkpoint of {SCRIPT}")
        return state, candidate


def resumed_args(args: Args, saved: dict) -> Args:
    """`args` for continuing a checkpoint's run, whose flags were `saved`: only RESUMABLE flags may
    differ; any other difference raises ValueError naming the flag."""
    for field in dataclasses.fields(Args):
        value, before = getattr(args, field.name), saved.get(field.name, getattr(args, field.name))
        if field.name not in RESUMABLE and value != before:
            flag = f"--{field.name.replace('_', '-')}"
            raise ValueError(f"{flag} is {value} but the checkpoint's run has {before}; a resumed run keeps "
                             f"its flags except {', '.join('--' + n.replace('_', '-') for n in RESUMABLE if hasattr(args, n))}")
    return args


def random_streams(generators: dict[str, np.random.Generator]) -> dict:
    """Every random stream's state as plain values: python's, torch's and the named numpy
    generators' (numpy's global stream is seeded, but nothing draws from it)."""
    return {"python": random.getstate(), "torch": torch.get_rng_state(),
            **{name: generator.bit_generator.state for name, generator in generators.items()}}


def restore_random_streams(states: dict, generators: dict[str, np.random.Generator]) -> None:
    random.setstate(states["python"])
    torch.set_rng_state(states["torch"])
    for name, generator in generators.items():
        generator.bit_generator.state = states[name]


def keep_events_until(paths: list[str], writer: SummaryWriter, global_step: int, episodes: int) -> None:
    """Copy the events of the run's old TensorBoard files `paths` up to the checkpoint (its global
    step, or its episode count for BY_EPISODE tags; no evaluation) into `writer`'s new file, then
    delete the old files: the resumed curves go on with nothing logged twice. Events that two
    files share (a resume cut short between the copy and the deletion) are copied once."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event

    seen = set()
    for path in paths:
        for data in RawEventFileLoader(path).Load():  # as written (the other loaders convert the values)
            event = Event.FromString(data)
            if not event.HasField("summary") or not event.summary.value:
                continue  # the file's version record, which the new file has its own of
            tag = event.summary.value[0].tag
            limit = episodes if tag in BY_EPISODE else global_step
            if event.step <= limit and not tag.startswith("eval/") and data not in seen:
                seen.add(data)
                writer.file_writer.add_event(event, walltime=event.wall_time)
    writer.flush()
    for path in paths:
        os.remove(path)


def check_finite(losses: dict[str, float], network: nn.Module, global_step: int, checkpoint: str | None) -> None:
    """Raise Diverged where a loss or a weight of `network` is NaN or infinite."""
    bad = [f"{name} {value}" for name, value in losses.items() if not math.isfinite(value)]
    if not all(bool(torch.isfinite(p).all()) for p in network.parameters()):
        bad.append("a weight that is not finite")
    if bad:
        raise Diverged(f"diverged at step {global_step} ({', '.join(bad)}); "
                       f"the last good checkpoint is {checkpoint or 'none (see --checkpoint-frequency)'}")


# the metrics of TensorBoard's HParams table, logged at a run's end: tag -> what it is
HPARAM_METRICS = {"hparams/final_return": "final return (last 100 episodes)",
                  "hparams/best_return": "best 100-episode mean", "hparams/eval_return": "evaluation return",
                  "hparams/sps": "SPS", "hparams/seconds": "wall seconds"}


def write_hparams(writer: SummaryWriter, args: Args, run_dir: str) -> None:
    """TensorBoard's HParams data (its own summary API): every Args field, and the preset its
    exp_name names, as a hyperparameter under the same keys in every run of this script, so that
    a sweep's runs share one table; a field that may be None is always text, so that each key
    keeps one type. The metrics (HPARAM_METRICS) are logged by `log_hparam_metrics`."""
    from tensorboard.plugins.hparams import summary_v2 as hp

    named_after = args.exp_name.split("-", 1)[-1]  # `named` calls a preset's runs '<algorithm>-<preset>'
    preset = named_after if named_after in PRESETS else ""
    values = {"preset": preset}
    for field in dataclasses.fields(Args):
        value = getattr(args, field.name)
        values[field.name] = str(value) if "None" in str(field.type) else value
    metrics = [hp.Metric(tag, display_name=name) for tag, name in HPARAM_METRICS.items()]
    writer.file_writer.add_summary(hp.hparams_config_pb(hparams=[hp.HParam(k) for k in values], metrics=metrics))
    writer.file_writer.add_summary(hp.hparams_pb(values, trial_id=os.path.basename(run_dir)))


def log_hparam_metrics(writer: SummaryWriter, summary: dict) -> None:
    """The HParams table's metrics from a run's summary (no evaluation return without one)."""
    values = {"hparams/final_return": summary["mean_recent_return"], "hparams/best_return": summary["best_recent_return"],
              "hparams/eval_return": np.mean(summary["eval_returns"]) if summary["eval_returns"] else None,
              "hparams/sps": summary["sps"], "hparams/seconds": summary["seconds"]}
    for tag, value in values.items():
        if value is not None and math.isfinite(value):
            writer.add_scalar(tag, value, summary["global_step"])


def save_checkpoint(run_dir: str, args: Args, global_step: int, gradient_steps: int, seconds: float,
                    episodes: Episodes, autoreset: np.ndarray, q_network: QNetwork, target_network: QNetwork,
                    optimizer: torch.optim.Optimizer, rb: ReplayBuffer, generators: dict, **extra) -> str:
    """All that the serial loop needs to go on from this step: the networks, the optimizer, the
    whole replay memory, every random stream, the counters and the finished episodes (and `extra`)."""
    return write_checkpoint(run_dir, {
        "script": SCRIPT, "args": dataclasses.asdict(args), "global_step": global_step,
        "gradient_steps": gradient_steps, "seconds": seconds, "episodes": episodes.state(),
        "autoreset": autoreset.tolist(), "q_network": q_network.state_dict(),
        "target_network": target_network.state_dict(), "optimizer": optimizer.state_dict(),
        "replay_buffer": rb.state(), "random_streams": random_streams(generators), **extra})


def main(args: Args) -> dict:
    """Train, or with --load-model only evaluate; return the run's summary (see `run_summary`),
    with the trained network and the replay buffer under "objects"."""
    check_args(args)
    if args.load_model:
        return evaluate_saved_model(args)
    observation_space, action_space = check_env(args.env_id)
    check_vector_mode(args)
    restored, checkpoint_path = read_checkpoint(args.resume) if args.resume else (None, None)
    if restored:
        resumed_args(args, restored["args"])
    run_dir = args.resume or os.path.join(args.runs_dir, f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}")
    old_events = sorted(glob.glob(os.path.join(glob.escape(run_dir), "events.out.tfevents.*"))) if restored else []
    writer = SummaryWriter(run_dir)
    if restored:  # the curves go on from the checkpoint; the run is unfinished again until its new end
        keep_events_until(old_events, writer, restored["global_step"], len(restored["episodes"]["returns"]))
        if os.path.exists(os.path.join(run_dir, "completed.json")):
            os.remove(os.path.join(run_dir, "completed.json"))
    else:
        writer.add_text(
            "hyperparameters",
            "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()),
        )
        write_hparams(writer, args, run_dir)

    # --- set-up: seeding, the envs, the networks, the replay memory
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    if args.cuda and device.type == "cpu":
        print("CUDA is not available; training on the CPU", file=sys.stderr)

    obs_dim, n_actions = int(np.prod(observation_space.shape)), int(action_space.n)
    q_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network.load_state_dict(q_network.state_dict())
    # one fused kernel for all parameters: 0.77-0.93 of the per-parameter loop's update time here
    # (benchmarks/results/update_cost.md)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    acting_q_network = NumpyQNetwork(q_network)
    rb = ReplayBuffer(args.buffer_size, obs_dim, args.seed, alloc=shared_zeros if args.pipeline else np.zeros)
    explore_rng = np.random.default_rng(args.seed + 1)
    if args.pipeline:  # the actor process makes the envs and the acting copy of the network, once restored
        envs = None
    else:
        envs = make_vector_env(args, run_dir)
        envs.action_space.seed(args.seed)
    generators = {} if args.pipeline else {"explore": explore_rng, "action_space": envs.action_space.np_random}

    global_step = gradient_steps = 0
    # Envs whose previous step ended an episode: their next step() is gymnasium's autoreset,
    # which ignores the action and returns the first observation of a new episode.
    autoreset = np.zeros(args.num_envs, dtype=bool)
    progress = Progress(args.total_episodes, args.total_timesteps)
    timer = PhaseTimer("env", "act", "update")
    interrupted, failure, diverged, checkpoint_seconds = False, None, False, []  # the seconds of each checkpoint
    start_time = time.perf_counter() - (restored["seconds"] if restored else 0.0)
    episodes = Episodes(args.num_envs, writer, start_time)
    # as --pipeline's learner counts them, the step of the last SPS logged, and its checkpoints
    counts = {"global_step": 0, "gradient_steps": 0, "episodes": 0, "sps_logged_at": -1, "checkpoint": checkpoint_path,
              "checkpoint_seconds": checkpoint_seconds}
    if restored:
        q_network.load_state_dict(restored["q_network"])
        target_network.load_state_dict(restored["target_network"])
        optimizer.load_state_dict(restored["optimizer"])
        rb.restore(restored["replay_buffer"])
        restore_random_streams(restored["random_streams"], generators)
        episodes.restore(restored["episodes"])
        global_step, gradient_steps = restored["global_step"], restored["gradient_steps"]
        autoreset = np.array(restored["autoreset"], dtype=bool)
        counts.update(global_step=global_step, gradient_steps=gradient_steps, episodes=len(episodes.returns))
        print(f"resuming {run_dir} at step {global_step}, episode {len(episodes.returns)}", file=sys.stderr)
    epsilon = epsilon_at(len(episodes.returns), args.start_e, args.end_e, args.epsilon_decay)
    actor = Actor(args, run_dir, q_network, rb, restored) if args.pipeline else None

    # a resumed run's envs start new episodes; the interrupted ones are dropped
    obs = None if args.pipeline else envs.reset(seed=(args.seed + global_step) % 2**31)[0]
    if restored and autoreset.any() and not args.pipeline:  # the step gymnasium's autoreset would spend on them
        epsilon_greedy(acting_q_network, obs, epsilon, explore_rng, envs.action_space)
        autoreset[:] = False
    try:
        if args.pipeline:
            learn_beside_actor(actor, args, run_dir, q_network, target_network, optimizer, rb, device, episodes,
                               timer, progress, writer, start_time, counts)
            if args.checkpoint_frequency:  # and one at the end
                checkpoint_beside_actor(run_dir, args, actor, counts, episodes, start_time, q_network,
                                        target_network, optimizer, rb)
        else:
            while len(episodes.returns) < args.total_episodes and global_step < args.total_timesteps:
                # --- act: epsilon-greedy, each env exploring on its own draw
                with timer("act"):
                    actions = epsilon_greedy(acting_q_network, obs, epsilon, explore_rng, envs.action_space)
                with timer("env"):
                    next_obs, rewards, terminations, truncations, _ = envs.step(actions)

                # --- store: an autoreset step is no transition, so only the real ones are stored and counted
                real = ~autoreset
                rb.add(obs[real], actions[real], rewards[real], next_obs[real], terminations[real])
                step_before, global_step = global_step, global_step + int(real.sum())
                episodes.add(rewards, real)
                dones = terminations | truncations
                if dones.any():
                    episodes.end(dones, global_step, limit=args.total_episodes - len(episodes.returns))
                    epsilon = epsilon_at(len(episodes.returns), args.start_e, args.end_e, args.epsilon_decay)
                    writer.add_scalar("charts/epsilon", epsilon, global_step)
                    sps = int(global_step / (time.perf_counter() - start_time))
                    progress.update(len(episodes.returns), global_step, episodes.recent_mean(), sps)
                autoreset = dones
                obs = next_obs

                # --- learn: a gradient step every f env steps, the target synced every C
                with timer("update"):
                    if global_step >= args.learning_starts and rb.size >= args.batch_size:
                        for _ in range(steps_crossed(step_before, global_step, args.train_frequency)):
                            batch = tuple(t.to(device) for t in rb.sample(args.batch_size))
                            loss, q_taken = gradient_step(q_network, target_network, optimizer, batch, args.gamma,
                                                          args.double_q)
                            gradient_steps += 1
                            if device.type != "cpu":
                                acting_q_network.sync()
                            if gradient_steps % 100 == 0:
                                td_loss = loss.item()
                                check_finite({"td_loss": td_loss}, q_network, global_step, checkpoint_path)
                                writer.add_scalar("losses/td_loss", td_loss, global_step)
                                writer.add_scalar("losses/q_values", q_taken.item(), global_step)
                    if steps_crossed(step_before, global_step, args.target_network_frequency):
                        target_network.load_state_dict(q_network.state_dict())
                if steps_crossed(step_before, global_step, 1000):
                    writer.add_scalar("charts/SPS", int(global_step / (time.perf_counter() - start_time)), global_step)
                    counts["sps_logged_at"] = global_step
                    timer.log(writer, global_step)

                # --- checkpoint: every checkpoint_frequency env steps, and at the end
                if args.checkpoint_frequency and (steps_crossed(step_before, global_step, args.checkpoint_frequency)
                                                  or len(episodes.returns) >= args.total_episodes
                                                  or global_step >= args.total_timesteps):
                    started = time.perf_counter()
                    check_finite({}, q_network, global_step, checkpoint_path)
                    checkpoint_path = save_checkpoint(run_dir, args, global_step, gradient_steps,
                                                      started - start_time, episodes, autoreset, q_network,
                                                      target_network, optimizer, rb, generators)
                    checkpoint_seconds.append(time.perf_counter() - started)
    except KeyboardInterrupt:
        interrupted = True
        global_step = actor.state["global_step"] if args.pipeline else global_step
        print(f"\ninterrupted at step {global_step}, episode {len(episodes.returns)}; closing the run", file=sys.stderr)
    except (ActorFailed, Diverged) as error:
        failure, diverged = str(error), isinstance(error, Diverged)
        print(f"\n{failure}; stopping the run at step {actor.state['global_step'] if args.pipeline else global_step}",
              file=sys.stderr)
    finally:
        # --- teardown: whatever stopped the loop, the log and the model are kept
        if args.pipeline:
            actor.close()
            global_step, gradient_steps = actor.state["global_step"], counts["gradient_steps"]
            checkpoint_path = counts["checkpoint"]
            rb.pos, rb.size = actor.state["buffer_pos"], actor.state["buffer_size"]
        else:
            close_envs(envs, args.vector_mode, interrupted)
        seconds = time.perf_counter() - start_time
        sps = int(global_step / max(seconds, 1e-9))
        if counts["sps_logged_at"] != global_step:  # once per step
            writer.add_scalar("charts/SPS", sps, global_step)
        progress.update(len(episodes.returns), global_step, episodes.recent_mean(empty=0.0), sps)
        progress.close()
        model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model") if args.save_model else None
        if model_path and not diverged:  # a diverged network is no model; its last checkpoint is
            save_model(model_path, q_network, args)
        writer.flush()

    stopped = interrupted or failure is not None
    eval_returns = (evaluate(q_network, args, device, writer, run_dir) if args.eval_episodes and not stopped
                    else None)
    summary = run_summary(run_dir, episodes, global_step, sps, seconds, gradient_steps=gradient_steps,
                          interrupted=interrupted, failure=failure, model_path=model_path, eval_returns=eval_returns,
                          checkpoint=checkpoint_path, checkpoint_seconds=checkpoint_seconds,
                          resumed_at_step=restored["global_step"] if restored else None)
    log_hparam_metrics(writer, summary)
    writer.close()
    if not stopped:
        mark_completed(run_dir, summary)
    return {**summary, "objects": {"q_network": q_network, "replay_buffer": rb}}


def cli(argv: list[str] | None = None) -> Args:
    """Parse `[PRESET] [--flag value ...]`; bad input ends the process with one line on stderr.
    With --resume RUN_DIR and no preset, the flags default to those the checkpoint's run had."""
    argv = list(sys.argv[1:] if argv is None else argv)
    name = None
    if argv and not argv[0].startswith("-"):
        name = argv.pop(0)
        if name not in PRESETS:
            fail(f"unknown preset '{name}'; choose one of: {', '.join(PRESETS)}")
    saved = None
    if (resume_dir := flag_value(argv, "--resume")) is not None:
        try:
            saved = read_checkpoint(resume_dir)[0]["args"]
        except CheckpointError as error:
            fail(str(error))
    names = {field.name for field in dataclasses.fields(Args)}
    default = (PRESETS[name or DEFAULT_PRESET].args if name or saved is None
               else Args(**{k: v for k, v in saved.items() if k in names}))
    listing = "\n".join(f"  {key:<27} {preset.description}" for key, preset in PRESETS.items())
    this = f"preset '{name or DEFAULT_PRESET}'" if name or saved is None else "the checkpoint's run"
    description = (
        f"Double DQN. Usage: ddqn.py [PRESET] [FLAGS]; this is {this}.\n\n"
        f"Presets (default '{DEFAULT_PRESET}'):\n{listing}"
    )
    args = tyro.cli(Args, default=default, args=argv, description=description, prog=SCRIPT)
    try:
        check_args(args)
        observation_space, action_space = check_env(args.env_id)
        check_vector_mode(args)
        check_runs_dir(args.runs_dir)
        obs_dim, n_actions = int(np.prod(observation_space.shape)), int(action_space.n)
        check_memory(args.buffer_size * (2 * obs_dim * 4 + 8 + 4 + 4)
                     + 6 * 4 * (args.hidden_size * (obs_dim + 3 + n_actions) + n_actions),
                     "--buffer-size and --hidden-size")
        if saved is not None:
            resumed_args(args, saved)
        if args.load_model:
            load_model(args, obs_dim, n_actions)
    except ValueError as error:
        fail(str(error))
    return args


def flag_value(argv: list[str], flag: str) -> str | None:
    """The value given to `flag` in argv ('--flag value' or '--flag=value'), or None."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def fail(message: str) -> None:
    print(f"{SCRIPT}: error: {message}", file=sys.stderr)
    sys.exit(2)


def check_runs_dir(path: str) -> None:
    """Raise ValueError unless run folders can be made under `path`."""
    try:
        os.makedirs(path, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"--runs-dir {path} is a file, not a folder") from None
    except OSError as error:
        raise ValueError(f"--runs-dir {path}: cannot make the folder ({error.strerror})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"--runs-dir {path}: the folder is not writable")


def check_memory(needed_bytes: int, flags: str) -> None:
    """Raise ValueError where the storage that `flags` size would not fit in the memory this
    machine has available (an estimate made before anything is allocated)."""
    try:
        with open("/proc/meminfo") as f:
            available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if needed_bytes > available:
        raise ValueError(f"{flags} need about {needed_bytes / 2**30:.1f} GiB of memory; "
                         f"this machine has {available / 2**30:.1f} GiB available")


def check_args(args: Args) -> None:
    """Raise ValueError, naming the flag, for hyperparameters that cannot train."""
    positive = ["num_envs", "total_episodes", "total_timesteps", "max_episode_steps", "hidden_size",
                "buffer_size", "batch_size", "target_network_frequency", "train_frequency", "torch_threads"]
    for name in positive:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.batch_size > args.buffer_size:
        raise ValueError(f"--batch-size ({args.batch_size}) cannot exceed --buffer-size ({args.buffer_size})")
    if args.num_envs > args.buffer_size:
        raise ValueError(f"--num-envs ({args.num_envs}) cannot exceed --buffer-size ({args.buffer_size})")
    if not args.learning_rate > 0:
        raise ValueError(f"--learning-rate must be positive, got {args.learning_rate}")
    if not 0 <= args.gamma <= 1:
        raise ValueError(f"--gamma must lie in [0, 1], got {args.gamma}")
    for name in ["start_e", "end_e"]:
        if not 0 <= getattr(args, name) <= 1:
            raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(args, name)}")
    if args.end_e > args.start_e:
        raise ValueError(f"--end-e ({args.end_e}) cannot exceed --start-e ({args.start_e})")
    if not 0 < args.epsilon_decay <= 1:
        raise ValueError(f"--epsilon-decay must lie in (0, 1], got {args.epsilon_decay}")
    if args.learning_starts < 0 or args.eval_episodes < 0 or args.checkpoint_frequency < 0:
        raise ValueError("--learning-starts, --eval-episodes and --checkpoint-frequency cannot be negative")
    if not 0 <= args.seed < 2**31:
        raise ValueError(f"--seed must lie in [0, 2**31), got {args.seed}")
    if args.resume and args.load_model:
        raise ValueError("--resume continues a training run: not with --load-model")


def check_env(env_id: str) -> tuple[gym.Space, gym.Space]:
    """Raise ValueError unless env_id names a registered environment with discrete actions;
    return its observation and action spaces."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id '{env_id}' (not in gymnasium's registry)")
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:  # a registered env whose dependency is missing
        raise ValueError(f"cannot make '{env_id}': {error}") from None
    observation_space, action_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"DDQN needs a discrete action space; '{env_id}' has {action_space}")
    return observation_space, action_space


def check_vector_mode(args: Args) -> None:
    """Raise ValueError where the vector mode cannot run this env or these flags."""
    if args.vector_mode in ("native", "envpool") and args.capture_video:
        raise ValueError(f"--capture-video needs --vector-mode sync or async, not {args.vector_mode}")
    if args.vector_mode == "native" and gym.spec(args.env_id).vector_entry_point is None:
        raise ValueError(f"gymnasium has no native vector env for '{args.env_id}' (CartPole-v1 has one); "
                         "use --vector-mode sync, async or envpool")
    if args.vector_mode == "envpool":
        try:
            import envpool
        except ImportError:
            raise ValueError('--vector-mode envpool needs EnvPool: pip install -e ".[envpool]"') from None
        if args.env_id not in envpool.list_all_envs():
            raise ValueError(f"EnvPool has no '{args.env_id}'; use --vector-mode sync or async")


if __name__ == "__main__":
    args = cli()
    summary = main(args)
    if args.load_model:
        print(f"returns written to {os.path.join(summary['run_dir'], 'eval.json')}")
        sys.exit(0)
    print(f"run folder: {summary['run_dir']}")
    print(f"episodes {summary['episodes']}, steps {summary['global_step']}, SPS {summary['sps']}")
    print(f"mean return of the last 100 episodes {summary['mean_recent_return']:.1f}; best 100-episode mean "
          f"{summary['best_recent_return']:.1f}, reached at episode {summary['best_recent_return_episode']} "
          f"(step {summary['best_recent_return_step']})")
    print(f"view it with: tensorboard --logdir {os.path.dirname(summary['run_dir'])}")
    sys.exit(130 if summary["interrupted"] else 1 if summary["failure"] else 0)
