"""PPO with a Gaussian policy for continuous actions, as in the report's BipedalWalker section.

The report's update (that of a well-known minimal PyTorch PPO): separate actor and critic MLPs,
the actor's mean squashed by tanh and a diagonal Gaussian whose std is lowered on a schedule
(0.6, minus 0.05 every 250,000 steps, to at least 0.1); every `update_timesteps` steps,
Monte-Carlo rewards-to-go normalised to zero mean and unit std, A = R - V(s), then K epochs of
one full-batch step on -min(r A, clip(r) A) + 0.5 MSE(V, R) - 0.01 entropy. GAE, advantage
normalisation, bootstrapping at cuts, gradient clipping, learning-rate annealing, a KL stop,
observation and reward normalisation and a learned std are flags beyond the report. Acting runs
the networks in numpy on views of the torch weights; with --pipeline a collector process steps
the envs while the learner updates, one update behind.

    python cleanrl_style/ppo_continuous.py bipedalwalker       # a preset of the report (the default)
    python cleanrl_style/ppo_continuous.py bipedalwalker-fast --seed 2
    python cleanrl_style/ppo_continuous.py --help              # every preset and flag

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
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    """PPO for continuous actions (see the module docstring); every field can be set by flag."""

    exp_name: str = "ppo-continuous"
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
    """save the agent (and the observation statistics) into the run folder at the end, also when interrupted"""
    eval_episodes: int = 0
    """after training, run this many greedy episodes and log their mean and std"""
    eval_stochastic: bool = False
    """evaluate by sampling: sample from the Gaussian (at the std the training ended with) instead of taking its mean"""
    load_model: str | None = None
    """evaluate this saved model (--save-model's file) for --eval-episodes episodes (10 if 0), without training"""
    checkpoint_frequency: int = 500_000
    """environment steps between checkpoints into the run folder, plus one at the end (0: none)"""
    resume: str | None = None
    """continue the run in this run folder from its checkpoint; other flags must match it, except the budgets"""

    env_id: str = "BipedalWalker-v3"
    """the Gymnasium environment id (continuous actions)"""
    total_timesteps: int = 3_000_000
    """environment steps to train for"""
    num_envs: int = 1
    """parallel environments (the report used 1)"""
    vector_mode: Literal["sync", "async", "native", "envpool"] = "sync"
    """SyncVectorEnv (one process), AsyncVectorEnv (a process per env), gymnasium's numpy-vectorised env (CartPole), or EnvPool"""
    pipeline: bool = False
    """collect the next rollout in a second process while the learner updates, one update behind (beyond the report)"""
    max_episode_steps: int = 1500
    """time limit of one episode (the report's max_ep_len)"""
    update_timesteps: int = 6000
    """environment steps over all envs between updates (the report's update frequency)"""
    update_epochs: int = 80
    """epochs over the batch per update (the report's K)"""
    num_minibatches: int = 1
    """minibatches per epoch; 1 is the report's single full-batch step"""
    actor_learning_rate: float = 3e-4
    """Adam's step size for the actor"""
    critic_learning_rate: float = 1e-3
    """Adam's step size for the critic"""
    gamma: float = 0.99
    """discount factor"""
    clip_coef: float = 0.2
    """the surrogate's clipping range (the report's epsilon)"""
    ent_coef: float = 0.01
    """weight of the entropy bonus (the report's beta)"""
    vf_coef: float = 0.5
    """weight of the value loss"""
    hidden_size: int = 64
    """units in each of the two hidden layers of actor and critic"""
    action_std_init: float = 0.6
    """the policy's std at the start (the report's sigma)"""
    action_std_decay_rate: float = 0.05
    """subtracted from the std every --action-std-decay-freq steps"""
    action_std_min: float = 0.1
    """the std never goes below this"""
    action_std_decay_freq: int = 250_000
    """environment steps between two decreases of the std"""

    gae_lambda: float | None = None
    """GAE's lambda (beyond the report); unset: the report's Monte-Carlo rewards-to-go"""
    norm_adv: bool = False
    """normalise advantages per minibatch (beyond the report)"""
    bootstrap_truncated: bool = False
    """value the last state when the time limit or the rollout's end cuts an episode (beyond the report)"""
    max_grad_norm: float | None = None
    """clip the gradient's global norm to this (beyond the report)"""
    anneal_lr: bool = False
    """anneal both learning rates linearly to 0 (beyond the report)"""
    target_kl: float | None = None
    """stop an update's epochs once the approximate KL exceeds this (beyond the report)"""
    norm_obs: bool = False
    """normalise observations by running statistics, saved with the model (beyond the report)"""
    norm_reward: bool = False
    """divide rewards by the running std of the discounted return, clipped to +/-10 (beyond the report)"""
    learn_std: bool = False
    """learn a state-independent log-std, starting at --action-std-init, instead of the schedule"""


@dataclass(frozen=True)
class Preset:
    """A setting: one line on what the report found with it (or what it adds beyond the report),
    its Args, and whether it is one of the report's own settings."""

    description: str
    args: Args
    from_report: bool = True


def named(presets: dict[str, Preset]) -> dict[str, Preset]:
    """Each preset's runs are named after it: exp_name 'ppo-<key>'."""
    return {key: dataclasses.replace(preset, args=dataclasses.replace(preset.args, exp_name=f"ppo-{key}"))
            for key, preset in presets.items()}


BEYOND = dict(from_report=False)

PRESETS: dict[str, Preset] = named({
    "bipedalwalker": Preset(
        "report's best BipedalWalker setting, K=80, update every 6000 steps, std 0.6 to 0.1: stable, fast learning",
        Args()),  # the defaults are this setting
    "bipedalwalker-epochs-10": Preset(
        "K=10: less stable and slower, with a larger variance (higher K is better)",
        Args(update_epochs=10)),
    "bipedalwalker-update-1500": Preset(
        "update every 1500 steps: too frequent, never ends up learning",
        Args(update_timesteps=1500)),
    "bipedalwalker-update-30000": Preset(
        "update every 30000 steps: learns gradually, greatly reducing the speed of learning",
        Args(update_timesteps=30_000)),
    "bipedalwalker-actor-lr-3e-3": Preset(
        "actor lr 3e-3, above the critic's 1e-3: not beneficial (the critic should learn faster)",
        Args(actor_learning_rate=3e-3)),
    "bipedalwalker-fast": Preset(
        "beyond the report: 8 envs, GAE, minibatches, a learned std from 0.6, normalised observations and rewards",
        Args(num_envs=8, max_episode_steps=1600, update_timesteps=16384, update_epochs=10, num_minibatches=32,
             actor_learning_rate=3e-4, critic_learning_rate=3e-4, gae_lambda=0.95, norm_adv=True,
             bootstrap_truncated=True, max_grad_norm=0.5, anneal_lr=True, norm_obs=True, norm_reward=True,
             learn_std=True, action_std_init=0.6, ent_coef=0.0),
        **BEYOND),
})
DEFAULT_PRESET = "bipedalwalker"
SCRIPT = "ppo_continuous.py"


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


def mlp(in_dim: int, out_dim: int, hidden_size: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden_size), nn.Tanh(),
        nn.Linear(hidden_size, hidden_size), nn.Tanh(),
        nn.Linear(hidden_size, out_dim),
    )


class Agent(nn.Module):
    """Separate actor (a tanh-squashed mean) and critic, as in the report; the std comes from the
    schedule, or with `learn_std` from a state-independent learned log-std."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_size: int, learn_std: bool, action_std_init: float):
        super().__init__()
        self.actor = nn.Sequential(mlp(obs_dim, action_dim, hidden_size), nn.Tanh())
        self.critic = mlp(obs_dim, 1, hidden_size)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(np.log(action_std_init)))) if learn_std else None

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def std(self, scheduled_std: float) -> torch.Tensor:
        return self.log_std.exp() if self.log_std is not None else torch.tensor(scheduled_std)

    def policy_and_value(self, obs: torch.Tensor, actions: torch.Tensor, scheduled_std: float):
        """Log-probabilities of `actions`, the policy's entropy, and the values, with gradients."""
        mean = self.actor(obs)
        std = self.std(scheduled_std).expand_as(mean)
        entropy = (0.5 + 0.5 * np.log(2 * np.pi) + torch.log(std)).sum(-1)
        return gaussian_log_prob(actions, mean, std), entropy, self.value(obs)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over action dimensions."""
    return (-0.5 * ((actions - mean) / std) ** 2 - torch.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)


def numpy_layers(network: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """(weight, bias) of each Linear layer as numpy arrays; on the CPU they share the torch
    parameters' memory, so every in-place optimizer step shows in them."""
    return [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in network if isinstance(m, nn.Linear)]


def numpy_mlp(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """The forward pass of `mlp` (tanh between layers) in numpy."""
    for i, (weight, bias) in enumerate(layers):
        x = x @ weight.T + bias
        if i < len(layers) - 1:
            x = np.tanh(x)
    return x


class NumpyPolicy:
    """The agent's acting in numpy, beside `Agent.policy_and_value` (a test keeps the two equal).
    Acting runs once per vector step on a few observations, where torch's per-op dispatch costs
    more than the maths. Call `sync` after each update (free on the CPU, where the arrays are
    views; a copy on CUDA)."""

    def __init__(self, agent: Agent, seed: int | np.random.SeedSequence):
        self.agent = agent
        self.rng = np.random.default_rng(seed)
        self.sync()

    def sync(self) -> None:
        self.actor, self.critic = numpy_layers(self.agent.actor[0]), numpy_layers(self.agent.critic)
        self.log_std = None if self.agent.log_std is None else self.agent.log_std.detach().cpu().numpy()

    def act(self, obs: np.ndarray, scheduled_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample actions; return them with their log-probabilities and the states' values."""
        mean = np.tanh(numpy_mlp(self.actor, obs))
        std = np.full_like(mean, scheduled_std) if self.log_std is None else np.broadcast_to(np.exp(self.log_std), mean.shape)
        noise = self.rng.standard_normal(mean.shape, dtype=np.float32)
        actions = mean + std * noise
        log_probs = (-0.5 * noise**2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
        return actions, log_probs, self.value(obs)

    def value(self, obs: np.ndarray) -> np.ndarray:
        return numpy_mlp(self.critic, obs)[:, 0]


@dataclass
class Rollout:
    """One rollout's storage, preallocated as [steps, envs, ...]. `real` is False on autoreset
    steps, which gymnasium spends resetting an env whose episode ended: no transition, left out
    of the loss. The collector also records what the learner needs from it and nothing else:
    each step's raw rewards and wall clock (for the episode log), and after the last step the
    values of the observations it stopped at, the observation statistics, the seconds it spent
    in the env and in acting, the version of the weights it acted with, and for a checkpoint the
    reward statistics and the acting stream's state."""

    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray  # scaled with --norm-reward, else the raw rewards
    raw_rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    real: np.ndarray
    ended_at: np.ndarray  # [steps]: time.perf_counter() when each vector step returned
    last_values: np.ndarray  # [envs]
    obs_mean: np.ndarray  # [obs_dim], with --norm-obs
    obs_var: np.ndarray
    obs_count: np.ndarray  # [1]
    phase_seconds: np.ndarray  # [2]: in the env, in acting
    policy_version: np.ndarray  # [1]: the number of updates behind the weights that acted
    return_stats: np.ndarray  # [3]: with --norm-reward, the scaler's mean, var and count of discounted returns
    acting_rng: np.ndarray  # [6]: the acting stream's state after the last step (`rng_to_words`)
    action_std: np.ndarray  # [1]: the scheduled std of the last step, which the update uses

    @classmethod
    def zeros(cls, num_steps: int, num_envs: int, obs_dim: int, action_dim: int, alloc=np.zeros) -> Rollout:
        """Zeroed storage; `alloc` is np.zeros, or `shared_zeros` for a rollout that crosses processes."""
        shape = (num_steps, num_envs)
        return cls(obs=alloc((*shape, obs_dim), dtype=np.float32),
                   actions=alloc((*shape, action_dim), dtype=np.float32),
                   logprobs=alloc(shape, dtype=np.float32), values=alloc(shape, dtype=np.float32),
                   rewards=alloc(shape, dtype=np.float64), raw_rewards=alloc(shape, dtype=np.float64),
                   terminations=alloc(shape, dtype=bool), truncations=alloc(shape, dtype=bool),
                   real=alloc(shape, dtype=bool), ended_at=alloc((num_steps,), dtype=np.float64),
                   last_values=alloc((num_envs,), dtype=np.float32), obs_mean=alloc((obs_dim,), dtype=np.float64),
                   obs_var=alloc((obs_dim,), dtype=np.float64), obs_count=alloc((1,), dtype=np.float64),
                   phase_seconds=alloc((2,), dtype=np.float64), policy_version=alloc((1,), dtype=np.int64),
                   return_stats=alloc((3,), dtype=np.float64), acting_rng=alloc((6,), dtype=np.uint64),
                   action_std=alloc((1,), dtype=np.float64))


def shared_zeros(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A zeroed array in anonymous shared memory: a process forked after this call sees every
    write to it, nothing appears in /dev/shm, and the kernel frees it with the last process that
    maps it, however the processes end."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    return np.frombuffer(mmap.mmap(-1, max(count * dtype.itemsize, 1)), dtype=dtype, count=count).reshape(shape)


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


class RunningMeanStd:
    """Running mean and variance of observations (Chan et al.'s parallel update)."""

    def __init__(self, shape: tuple[int, ...]):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = 1e-4

    def update(self, batch: np.ndarray) -> None:
        batch_mean, batch_var, batch_count = batch.mean(0), batch.var(0), batch.shape[0]
        delta, total = batch_mean - self.mean, self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        self.var = (self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total) / total
        self.count = total

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + 1e-8), -10.0, 10.0).astype(np.float32)


class RewardScaler:
    """Divides each reward by the running std of the envs' discounted returns, as gymnasium's
    NormalizeReward does, so that the critic's targets stay near unit scale whatever the env
    pays (BipedalWalker's -100 at a fall would otherwise dominate every value loss)."""

    def __init__(self, num_envs: int, gamma: float):
        self.return_rms = RunningMeanStd(())
        self.discounted = np.zeros(num_envs)
        self.gamma = gamma

    def scale(self, rewards: np.ndarray, real: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Scaled rewards of one vector step; `real` is False on autoreset steps, which are skipped."""
        self.discounted = np.where(real, self.gamma * self.discounted + rewards, self.discounted)
        if real.any():
            self.return_rms.update(self.discounted[real])
        self.discounted[dones] = 0.0
        return np.clip(rewards / np.sqrt(self.return_rms.var + 1e-8), -10.0, 10.0)


def action_std_at(global_step: int, std_init: float, decay_rate: float, std_min: float, decay_freq: int) -> float:
    """The report's schedule: std_init lowered by decay_rate every decay_freq steps, at least std_min
    (rounded to 4 decimals as the report's code does, so 0.6 - 10 x 0.05 is exactly 0.1)."""
    return max(round(std_init - decay_rate * (global_step // decay_freq), 4), std_min)


def cut_value_weights(terminations: np.ndarray, truncations: np.ndarray, bootstrap_truncated: bool) -> np.ndarray:
    """Weight of V(s_{t+1}) at an episode's cut: 0 at terminations, and at truncations unless asked."""
    return np.where(terminations, 0.0, float(bootstrap_truncated) * truncations)


def discounted_returns(
    rewards: np.ndarray,
    terminations: np.ndarray,
    truncations: np.ndarray,
    next_values: np.ndarray,
    gamma: float,
    bootstrap_truncated: bool,
) -> np.ndarray:
    """Monte-Carlo rewards-to-go over a rollout of shape [steps, envs], reset at every episode end.

    The caller marks the rollout's last step as truncated where no episode ended there, so a
    return never runs past the data. At a truncation the return continues as V(s_{t+1}) when
    `bootstrap_truncated`, else as 0 (the report's estimator treats every cut as terminal).
    """
    returns = np.zeros_like(rewards, dtype=np.float64)
    future = np.zeros(rewards.shape[1])
    ends = terminations | truncations
    cut_weights = cut_value_weights(terminations, truncations, bootstrap_truncated)
    for t in reversed(range(len(rewards))):
        future = np.where(ends[t], cut_weights[t] * next_values[t], future)
        returns[t] = rewards[t] + gamma * future
        future = returns[t]
    return returns


def gae_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    terminations: np.ndarray,
    truncations: np.ndarray,
    next_values: np.ndarray,
    gamma: float,
    gae_lambda: float,
    bootstrap_truncated: bool,
) -> np.ndarray:
    """Generalised advantage estimates over a rollout [steps, envs], with the cuts of
    `discounted_returns`; next_values[t] is V(s_{t+1})."""
    advantages = np.zeros_like(rewards, dtype=np.float64)
    last = np.zeros(rewards.shape[1])
    ends = terminations | truncations
    next_weights = np.where(ends, cut_value_weights(terminations, truncations, bootstrap_truncated), 1.0)
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_weights[t] * next_values[t] - values[t]
        last = delta + gamma * gae_lambda * (1.0 - ends[t]) * last
        advantages[t] = last
    return advantages


def normalize(x: np.ndarray) -> np.ndarray:
    """Zero mean, unit std (the report normalises its returns this way before every update)."""
    return (x - x.mean()) / (x.std() + 1e-7)


def returns_and_advantages(rollout: Rollout, last_values: np.ndarray, args: Args) -> tuple[np.ndarray, np.ndarray]:
    """The critic's targets and the advantages of a rollout: the report's normalised Monte-Carlo
    returns with A = R - V, or GAE with R = A + V. V(s_{t+1}) of a stored step is the next row's
    value, and after the last row `last_values`, those of the observations the rollout stops at.
    On a step that ended an episode the next row is the autoreset step, whose observation is the
    episode's final one."""
    next_values = np.concatenate([rollout.values[1:], last_values[None]], axis=0)
    truncations = rollout.truncations.copy()
    truncations[-1] |= ~rollout.terminations[-1]  # the rollout's end cuts every episode still running
    if args.gae_lambda is None:
        returns = discounted_returns(rollout.rewards, rollout.terminations, truncations, next_values, args.gamma,
                                     args.bootstrap_truncated)
        returns[rollout.real] = normalize(returns[rollout.real])
        return returns, returns - rollout.values
    advantages = gae_advantages(rollout.rewards, rollout.values, rollout.terminations, truncations, next_values,
                                args.gamma, args.gae_lambda, args.bootstrap_truncated)
    return advantages + rollout.values, advantages


def clipped_policy_loss(ratio: torch.Tensor, advantages: torch.Tensor, clip_coef: float) -> torch.Tensor:
    """PPO's clipped surrogate, negated for gradient descent: -E[min(r A, clip(r, 1-eps, 1+eps) A)]."""
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantages
    return -torch.min(unclipped, clipped).mean()


def update_agent(agent: Agent, optimizer: torch.optim.Optimizer, batch: tuple[torch.Tensor, ...], args: Args,
                 minibatch_rng: np.random.Generator, action_std: float) -> dict[str, float]:
    """K epochs over the batch (obs, actions, old log-probs, advantages, returns), each in
    `num_minibatches` gradient steps of the clipped loss; return the last step's statistics."""
    b_obs, b_actions, b_logprobs, b_advantages, b_returns = batch
    batch_size = len(b_obs)
    clipfracs = []
    for epoch in range(args.update_epochs):
        # the report's one full-batch step indexes nothing; minibatches index with a torch tensor,
        # which torch need not convert as it does a numpy index array
        minibatches = [slice(None)] if args.num_minibatches == 1 else torch.from_numpy(
            minibatch_rng.permutation(batch_size)).to(b_obs.device).tensor_split(args.num_minibatches)
        for mb in minibatches:
            new_logprobs, entropy, new_values = agent.policy_and_value(b_obs[mb], b_actions[mb], action_std)
            log_ratio = new_logprobs - b_logprobs[mb]
            ratio = log_ratio.exp()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - log_ratio).mean()
                clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean())
            mb_advantages = b_advantages[mb]
            if args.norm_adv:
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
            policy_loss = clipped_policy_loss(ratio, mb_advantages, args.clip_coef)
            value_loss = ((new_values - b_returns[mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = policy_loss + args.vf_coef * value_loss - args.ent_coef * entropy_loss
            optimizer.zero_grad()
            loss.backward()
            if args.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kl.item() > args.target_kl:
            break
    # one host sync per update, not one per minibatch
    return {"policy_loss": policy_loss.item(), "value_loss": value_loss.item(), "entropy": entropy_loss.item(),
            "approx_kl": approx_kl.item(), "clipfrac": torch.stack(clipfracs).mean().item()}


def explained_variance(predicted: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - predicted) / Var(target): 1 is perfect, 0 no better than the mean."""
    target_var = np.var(target)
    return float("nan") if target_var == 0 else float(1 - np.var(target - predicted) / target_var)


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


class Collector:
    """Steps the envs with the numpy policy and fills rollouts. It owns what must see every step in
    order: the observations the envs stopped at, which envs autoreset next, the acting random
    stream, and the running observation and reward statistics. With --pipeline it runs in the
    collector process, and so do the statistics: each observation is normalised with those of
    every step before it, which only the process that steps the envs sees in time. The learner
    trains on the observations as stored (already normalised), takes the observation statistics
    from each rollout to save and evaluate the model, and never needs the reward statistics."""

    def __init__(self, args: Args, run_dir: str, policy: NumpyPolicy, obs_dim: int, restored: dict | None = None):
        self.envs = make_vector_env(args, run_dir)
        self.vector_mode = args.vector_mode
        self.policy = policy
        self.action_low, self.action_high = self.envs.single_action_space.low, self.envs.single_action_space.high
        self.std_schedule = (args.action_std_init, args.action_std_decay_rate, args.action_std_min,
                             args.action_std_decay_freq)
        self.global_step = 0  # the std's schedule counts the steps that the learner counts
        self.obs_rms = RunningMeanStd((obs_dim,)) if args.norm_obs else None
        self.reward_scaler = RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None
        self.timer = PhaseTimer("env", "act")
        self.autoreset = np.zeros(args.num_envs, dtype=bool)  # envs whose next step is gymnasium's autoreset
        self.restart_obs = None
        if restored is None:
            self.obs = self.observe(self.envs.reset(seed=args.seed)[0])
        else:
            self.restore(restored, self.envs.reset(seed=(args.seed + restored["global_step"]) % 2**31)[0])

    def restore(self, restored: dict, raw_obs: np.ndarray) -> None:
        """A checkpoint's statistics and acting stream, with the envs just reset: each env starts a
        new episode (the interrupted ones are dropped). Where an episode ended on the checkpoint's
        last step, the first step stands for gymnasium's autoreset, so that a run resumed after an
        episode goes on exactly as the uninterrupted run."""
        state = restored["collector"]
        if self.obs_rms is not None:
            self.obs_rms.mean, self.obs_rms.var = state["obs_mean"].numpy(), state["obs_var"].numpy()
            self.obs_rms.count = state["obs_count"]
        if self.reward_scaler is not None:
            rms = self.reward_scaler.return_rms
            rms.mean, rms.var, rms.count = (np.float64(x) for x in state["return_stats"])
        self.policy.rng.bit_generator.state = state["acting_rng"]
        self.global_step = restored["global_step"]
        self.obs = raw_obs if self.obs_rms is None else self.obs_rms.normalize(raw_obs)
        if any(state["autoreset"]):
            self.autoreset[:], self.restart_obs = True, raw_obs

    def observe(self, raw_obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return raw_obs
        self.obs_rms.update(raw_obs)
        return self.obs_rms.normalize(raw_obs)

    def collect(self, rollout: Rollout, policy_version: int, stop: np.ndarray | None = None) -> Rollout:
        """Fill `rollout` with len(rollout.obs) vector steps; a nonzero `stop[0]` ends it early."""
        for step in range(len(rollout.obs)):
            if stop is not None and stop[0]:
                break
            real = ~self.autoreset
            rollout.obs[step] = self.obs
            rollout.real[step] = real
            action_std = action_std_at(self.global_step, *self.std_schedule)
            with self.timer("act"):
                actions, rollout.logprobs[step], rollout.values[step] = self.policy.act(self.obs, action_std)
            # the sampled action is stored (its log-probability is of it); the env gets it clipped
            with self.timer("env"):
                if self.restart_obs is None:
                    raw_obs, rewards, terminations, truncations, _ = self.envs.step(
                        np.clip(actions, self.action_low, self.action_high))
                else:  # the autoreset that a resume stands for: no env steps
                    raw_obs, rewards, terminations, truncations = self.restarted()
            rollout.ended_at[step] = time.perf_counter()
            dones = terminations | truncations
            rollout.actions[step] = actions
            rollout.raw_rewards[step] = rewards
            rollout.rewards[step] = (rewards if self.reward_scaler is None
                                     else self.reward_scaler.scale(rewards, real, dones))
            rollout.terminations[step] = terminations
            rollout.truncations[step] = truncations
            self.autoreset = dones
            self.global_step += int(real.sum())
            self.obs = self.observe(raw_obs)
        rollout.action_std[0] = action_std
        rollout.last_values[:] = self.policy.value(self.obs)
        if self.obs_rms is not None:
            rollout.obs_mean[:], rollout.obs_var[:] = self.obs_rms.mean, self.obs_rms.var
            rollout.obs_count[0] = self.obs_rms.count
        rollout.phase_seconds[:] = self.timer.seconds["env"], self.timer.seconds["act"]
        self.timer.seconds = dict.fromkeys(self.timer.seconds, 0.0)
        rollout.policy_version[0] = policy_version
        if self.reward_scaler is not None:
            rms = self.reward_scaler.return_rms
            rollout.return_stats[:] = rms.mean, rms.var, rms.count
        rng_to_words(self.policy.rng, rollout.acting_rng)
        return rollout

    def restarted(self) -> tuple[np.ndarray, ...]:
        """The step after a resume, as gymnasium's autoreset returns it: the first observations, no
        reward, no episode end."""
        raw_obs, self.restart_obs = self.restart_obs, None
        none = np.zeros(len(raw_obs), dtype=bool)
        return raw_obs, np.zeros(len(raw_obs)), none, none.copy()

    def close(self, interrupted: bool) -> None:
        close_envs(self.envs, self.vector_mode, interrupted)


class Serial:
    """The report's order, in one process: collect a rollout with the latest weights, then update."""

    def __init__(self, args: Args, run_dir: str, agent: Agent, acting_seed: np.random.SeedSequence, obs_dim: int,
                 action_dim: int, restored: dict | None = None):
        self.collector = Collector(args, run_dir, NumpyPolicy(agent, acting_seed), obs_dim, restored)
        self.rollout = Rollout.zeros(args.update_timesteps // args.num_envs, args.num_envs, obs_dim, action_dim)
        self.version = 0

    def next_rollout(self) -> Rollout:
        return self.collector.collect(self.rollout, self.version)

    def publish(self, agent: Agent, version: int) -> None:
        """The weights after update `version`; the numpy policy views them, so only the version moves."""
        self.collector.policy.sync()
        self.version = version

    def acting_weights(self) -> None:
        """None: the next rollout acts with the learner's own weights."""
        return None

    def close(self, interrupted: bool) -> None:
        self.collector.close(interrupted)


class CollectorFailed(RuntimeError):
    """The collector process died or raised; the message says how."""


class Pipeline:
    """--pipeline: a collector process fills one of two rollouts while the learner updates on the
    other. It starts rollout k+1 as soon as it hands over rollout k, acting with the weights of
    the update before: a lag of one update, which PPO's ratio against the stored log-probabilities
    of the acting policy corrects, as asynchronous PPO does (Sample Factory's APPO). The rollouts
    and one copy of the weights are numpy arrays in anonymous shared memory, mapped before the
    fork: only a few small messages per rollout are pickled. The collector ignores Ctrl-C, which
    the learner handles for both, and the kernel kills it when the learner dies."""

    def __init__(self, args: Args, run_dir: str, agent: Agent, acting_seed: np.random.SeedSequence, obs_dim: int,
                 action_dim: int, restored: dict | None = None):
        num_steps = args.update_timesteps // args.num_envs
        self.rollouts = [Rollout.zeros(num_steps, args.num_envs, obs_dim, action_dim, alloc=shared_zeros)
                         for _ in range(2)]
        self.weights = shared_zeros((sum(p.numel() for p in agent.parameters()),), np.float32)
        self.stop = shared_zeros((1,), np.int8)
        write_weights(agent, self.weights)
        acting_agent = copy.deepcopy(agent).cpu()  # the collector never touches the learner's device
        if restored is not None:  # the checkpoint's next rollout acts with the weights of the update before
            self.weights[:] = restored["acting_weights"].numpy()
            read_weights(self.weights, acting_agent)
        context = multiprocessing.get_context("fork")  # the shared memory and the objects pass by inheritance
        self.connection, child_end = context.Pipe()
        self.process = context.Process(target=run_collector, name="collector", args=(
            child_end, os.getpid(), args, run_dir, acting_agent, acting_seed, obs_dim, self.rollouts, self.weights,
            self.stop, restored))
        self.process.start()
        child_end.close()

    def next_rollout(self) -> Rollout:
        message = self.receive()
        if message[0] == "error":
            raise CollectorFailed(f"the collector process failed: {message[1]}")
        return self.rollouts[message[1]]

    def publish(self, agent: Agent, version: int) -> None:
        """Copy the weights after update `version` for the collector's next rollout. Call it once
        the last rollout has been read: the collector then refills that rollout's memory."""
        write_weights(agent, self.weights)
        try:
            self.connection.send(("weights", version))
        except OSError:
            raise self.died() from None

    def acting_weights(self) -> torch.Tensor:
        """The weights the rollout in flight acts with (those of the update before the last), for a
        checkpoint taken before the last update's weights are published."""
        return torch.from_numpy(self.weights.copy())

    def receive(self) -> tuple:
        # a dead collector closes its end of the pipe, but envs it forked may hold a copy open
        while not self.connection.poll(1.0):
            if not self.process.is_alive():
                break
        try:
            return self.connection.recv()
        except (EOFError, OSError):
            raise self.died() from None

    def died(self) -> CollectorFailed:
        """How the collector ended: an error it reported before it exited, or its exit code."""
        try:
            if self.connection.poll() and (message := self.connection.recv())[0] == "error":
                return CollectorFailed(f"the collector process failed: {message[1]}")
        except (EOFError, OSError):
            pass
        self.process.join(5)
        return CollectorFailed(f"the collector process died (exit code {self.process.exitcode})")

    def close(self, interrupted: bool) -> None:
        self.stop[0] = 1  # ends a rollout in flight at its next step
        try:
            self.connection.send(("stop", interrupted))
        except OSError:  # the collector is gone
            pass
        self.process.join(30)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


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


def run_collector(connection, parent_pid: int, args: Args, run_dir: str, agent: Agent,
                  acting_seed: np.random.SeedSequence, obs_dim: int, rollouts: list[Rollout], weights: np.ndarray,
                  stop: np.ndarray, restored: dict | None = None) -> None:
    """The collector process: fill rollout k, wait for the weights of update k (none before the
    first), take them, hand rollout k over, and go on with k+1 in the other rollout's memory. A
    resumed collector's first rollout is no first: it waits for the weights of the checkpoint."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    collector, interrupted = None, False
    try:
        collector = Collector(args, run_dir, NumpyPolicy(agent, acting_seed), obs_dim, restored)
        version, handed = (0, 0) if restored is None else (restored["updates"] - 1, 1)
        while not stop[0]:
            collector.collect(rollouts[handed % 2], version, stop)
            if handed > 0:  # the learner's update on the rollout before brings the weights that act next
                message = connection.recv()
                if message[0] == "stop":
                    interrupted = message[1]
                    break
                version = message[1]
                read_weights(weights, agent)
            connection.send(("rollout", handed % 2))
            handed += 1
    except (EOFError, OSError):  # the learner is gone
        pass
    except Exception as error:  # an env that raised: the learner reports it and stops
        try:
            connection.send(("error", f"{type(error).__name__}: {error}"))
        except OSError:
            pass
    finally:
        if collector is not None:  # politely at the end (a video's last episode is written), abruptly on Ctrl-C
            collector.close(interrupted)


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

    def end(self, dones: np.ndarray, global_step: int, ended_at: float) -> None:
        """Count and log the episodes that `dones` ends at `ended_at` (a time.perf_counter() value)."""
        for i in np.flatnonzero(dones):
            ret = float(self.running_returns[i])
            self.returns.append(ret)
            self.steps.append(global_step)
            self.seconds.append(float(ended_at - self.start_time))
            self.recent.append(ret)
            self.writer.add_scalar("charts/episodic_return", ret, global_step)
            self.writer.add_scalar("charts/episodic_length", int(self.running_lengths[i]), global_step)
        self.running_returns[dones] = 0.0
        self.running_lengths[dones] = 0

    def record(self, rollout: Rollout, global_step: int) -> int:
        """Count a rollout's steps (autoreset steps left out) and log the episodes that end in it;
        return the global step after it."""
        dones = rollout.terminations | rollout.truncations
        for step in range(len(rollout.real)):
            global_step += int(rollout.real[step].sum())
            self.add(rollout.raw_rewards[step], rollout.real[step])
            if dones[step].any():
                self.end(dones[step], global_step, rollout.ended_at[step])
        return global_step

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
    """A tqdm bar on a terminal; elsewhere (logs, CI) a plain line every few seconds."""

    def __init__(self, total_timesteps: int, every_seconds: float = 5.0):
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total_timesteps, unit="step", unit_scale=True, dynamic_ncols=True)
        self.every_seconds = every_seconds
        self.next_print = time.perf_counter() + every_seconds

    def update(self, global_step: int, recent_return: float, sps: int) -> None:
        if self.bar is not None:
            self.bar.update(min(global_step, self.bar.total) - self.bar.n)
            self.bar.set_postfix(ret=f"{recent_return:.1f}", sps=sps)
        elif time.perf_counter() >= self.next_print:
            print(f"step {global_step} mean return {recent_return:.1f} SPS {sps}", flush=True)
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


def evaluate(agent: Agent, obs_rms: RunningMeanStd | None, args: Args, device: torch.device,
             writer: SummaryWriter, run_dir: str, action_std: float) -> list[float]:
    """Returns of `args.eval_episodes` episodes on a fresh env seeded apart from training, acting
    with the Gaussian's mean (with --eval-stochastic a sample, at the scheduled `action_std` or the
    learned std), clipped to the env's bounds; logged as eval/episodic_return and printed."""
    env = make_eval_env(args, run_dir)
    rng = np.random.default_rng(args.seed + 100_000)
    returns = []
    obs, _ = env.reset(seed=args.seed + 100_000)
    while len(returns) < args.eval_episodes:
        episode_return, done = 0.0, False
        while not done:
            x = obs_rms.normalize(obs[None]) if obs_rms is not None else obs[None].astype(np.float32)
            with torch.inference_mode():
                mean = agent.actor(torch.as_tensor(x, device=device))
                action = (mean + agent.std(action_std) * torch.as_tensor(rng.standard_normal(mean.shape), dtype=mean.dtype)
                          if args.eval_stochastic else mean)[0].cpu().numpy()
            action = np.clip(action, env.action_space.low, env.action_space.high)
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        writer.add_scalar("eval/episodic_return", episode_return, len(returns))
        returns.append(episode_return)
        obs, _ = env.reset()
    env.close()
    kind = f"sampled (std {action_std:g} or learned)" if args.eval_stochastic else "deterministic (mean-action)"
    print(f"eval: mean return {np.mean(returns):.1f} +/- {np.std(returns):.1f} over {len(returns)} {kind} episodes")
    return returns


def save_model(path: str, agent: Agent, obs_rms: RunningMeanStd | None, args: Args, action_std: float) -> None:
    """The agent's weights and the observation statistics, all tensors and numbers, so that
    `torch.load(path, weights_only=True)` reads it back without running code from the file, with
    what `load_model` checks: the script, the env, the width."""
    obs_stats = None if obs_rms is None else {
        "mean": torch.from_numpy(obs_rms.mean), "var": torch.from_numpy(obs_rms.var), "count": float(obs_rms.count)}
    torch.save({"script": SCRIPT, "env_id": args.env_id, "hidden_size": args.hidden_size, "agent": agent.state_dict(),
                "obs_rms": obs_stats, "learn_std": agent.log_std is not None, "action_std": action_std}, path)


def load_model(args: Args, obs_dim: int, n_outputs: int) -> tuple[Agent, RunningMeanStd | None, float]:
    """The agent and observation statistics of the --load-model file; CheckpointError where the
    file is another script's or another env's, or its weights do not fit."""
    path = args.load_model
    saved = read_file(path)
    if not isinstance(saved, dict) or saved.get("script") != SCRIPT or "agent" not in saved:
        raise CheckpointError(f"--load-model {path}: not a model saved by {SCRIPT} --save-model")
    if saved["env_id"] != args.env_id:
        raise CheckpointError(f"--load-model {path}: trained on {saved['env_id']}, not {args.env_id} "
                              f"(pass its preset or --env-id {saved['env_id']})")
    agent = Agent(obs_dim, n_outputs, int(saved["hidden_size"]), bool(saved["learn_std"]), 1.0)
    try:
        agent.load_state_dict(saved["agent"])
    except RuntimeError as error:
        raise CheckpointError(f"--load-model {path}: its weights do not fit the network "
                              f"({str(error).splitlines()[-1].strip()})") from None
    obs_rms = None
    if saved["obs_rms"] is not None:
        obs_rms = RunningMeanStd((obs_dim,))
        obs_rms.mean, obs_rms.var = saved["obs_rms"]["mean"].numpy(), saved["obs_rms"]["var"].numpy()
        obs_rms.count = saved["obs_rms"]["count"]
    return agent, obs_rms, float(saved["action_std"])


def evaluate_saved_model(args: Args) -> dict:
    """--load-model: no training; evaluate the saved agent with its saved observation statistics,
    write eval.json into a run folder of its own, and return what it holds."""
    observation_space, action_space = check_env(args.env_id)
    agent, obs_rms, action_std = load_model(args, int(np.prod(observation_space.shape)), int(np.prod(action_space.shape)))
    args = dataclasses.replace(args, eval_episodes=args.eval_episodes or 10)
    run_dir = os.path.join(args.runs_dir, f"{args.env_id}__{args.exp_name}-eval__{args.seed}__{int(time.time())}")
    writer = SummaryWriter(run_dir)
    returns = evaluate(agent, obs_rms, args, torch.device("cpu"), writer, run_dir, action_std)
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


def save_checkpoint(run_dir: str, args: Args, global_step: int, updates: int, seconds: float, episodes: Episodes,
                    agent: Agent, optimizer: torch.optim.Optimizer, rollout: Rollout,
                    acting_weights: torch.Tensor | None, generators: dict) -> str:
    """All that the loop needs to go on after this update: the agent, the optimizer, the weights
    that act in the next rollout (--pipeline's, one update behind), the collector's statistics and
    acting stream as of the rollout's end, every other random stream, the counters and the
    finished episodes."""
    collector = {"obs_mean": torch.from_numpy(rollout.obs_mean.copy()), "obs_var": torch.from_numpy(rollout.obs_var.copy()),
                 "obs_count": float(rollout.obs_count[0]), "return_stats": rollout.return_stats.tolist(),
                 "acting_rng": rng_state_from_words(rollout.acting_rng),
                 "autoreset": (rollout.terminations[-1] | rollout.truncations[-1]).tolist()}
    return write_checkpoint(run_dir, {
        "script": SCRIPT, "args": dataclasses.asdict(args), "global_step": global_step, "updates": updates,
        "seconds": seconds, "episodes": episodes.state(), "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(), "acting_weights": acting_weights, "collector": collector,
        "random_streams": random_streams(generators)})


def main(args: Args) -> dict:
    """Train, or with --load-model only evaluate; return the run's summary (see `run_summary`),
    with the trained agent under "objects"."""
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

    # --- set-up: seeding, the agent, and the source of rollouts (the envs, the numpy policy, the storage)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    if args.cuda and device.type == "cpu":
        print("CUDA is not available; training on the CPU", file=sys.stderr)

    obs_dim = int(np.prod(observation_space.shape))
    action_dim = int(np.prod(action_space.shape))
    agent = Agent(obs_dim, action_dim, args.hidden_size, args.learn_std, args.action_std_init).to(device)
    actor_params = list(agent.actor.parameters()) + ([agent.log_std] if args.learn_std else [])
    # one fused kernel for all parameters: 0.77-0.93 of the per-parameter loop's update time here
    # (benchmarks/results/update_cost.md)
    optimizer = torch.optim.Adam([
        {"params": actor_params, "lr": args.actor_learning_rate},
        {"params": agent.critic.parameters(), "lr": args.critic_learning_rate},
    ], fused=True)
    initial_lrs = [args.actor_learning_rate, args.critic_learning_rate]
    acting_seed, minibatch_seed = np.random.SeedSequence(args.seed).spawn(2)
    minibatch_rng = np.random.default_rng(minibatch_seed)
    obs_rms = RunningMeanStd((obs_dim,)) if args.norm_obs else None  # the acting statistics, as of the last rollout

    global_step = updates = 0
    progress = Progress(args.total_timesteps)
    timer = PhaseTimer("env", "act", "update")
    interrupted, failure, diverged, checkpoint_seconds, sps_logged_at = False, None, False, [], -1
    num_updates = -(-args.total_timesteps // args.update_timesteps)
    start_time = time.perf_counter() - (restored["seconds"] if restored else 0.0)
    episodes = Episodes(args.num_envs, writer, start_time)
    action_std = action_std_at(0, args.action_std_init, args.action_std_decay_rate, args.action_std_min,
                               args.action_std_decay_freq)
    if restored:
        agent.load_state_dict(restored["agent"])
        optimizer.load_state_dict(restored["optimizer"])
        restore_random_streams(restored["random_streams"], {"minibatch": minibatch_rng})
        episodes.restore(restored["episodes"])
        global_step, updates = restored["global_step"], restored["updates"]
        if obs_rms is not None:
            state = restored["collector"]
            obs_rms.mean, obs_rms.var, obs_rms.count = state["obs_mean"].numpy(), state["obs_var"].numpy(), state["obs_count"]
        print(f"resuming {run_dir} at step {global_step}, update {updates}", file=sys.stderr)
    # a resumed run's envs start new episodes; the interrupted ones are dropped
    source = (Pipeline if args.pipeline else Serial)(args, run_dir, agent, acting_seed, obs_dim, action_dim, restored)
    if restored:
        source.publish(agent, updates)  # the weights of the checkpoint's last update act next
    try:
        while global_step < args.total_timesteps:
            if args.anneal_lr:
                for group, lr in zip(optimizer.param_groups, initial_lrs):
                    group["lr"] = lr * max(1.0 - updates / num_updates, 0.0)

            # --- rollout: update_timesteps / num_envs vector steps with the numpy policy
            rollout = source.next_rollout()
            step_before, global_step = global_step, episodes.record(rollout, global_step)
            timer.add("env", rollout.phase_seconds[0])
            timer.add("act", rollout.phase_seconds[1])
            if obs_rms is not None:
                obs_rms.mean, obs_rms.var = rollout.obs_mean.copy(), rollout.obs_var.copy()
                obs_rms.count = float(rollout.obs_count[0])

            # --- returns, advantages and the update: K epochs of the clipped loss
            with timer("update"):
                returns, advantages = returns_and_advantages(rollout, rollout.last_values, args)
                batch = tuple(torch.from_numpy(x[rollout.real]).to(device) for x in (
                    rollout.obs, rollout.actions, rollout.logprobs, advantages.astype(np.float32),
                    returns.astype(np.float32)))
                action_std = float(rollout.action_std[0])
                stats = update_agent(agent, optimizer, batch, args, minibatch_rng, action_std)

            # --- logging, once per update
            sps = int(global_step / (time.perf_counter() - start_time))
            writer.add_scalar("charts/actor_learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/action_std", agent.std(action_std).detach().mean().item(), global_step)
            writer.add_scalar("charts/policy_lag", updates - int(rollout.policy_version[0]), global_step)
            for name, value in stats.items():
                writer.add_scalar(f"losses/{name}", value, global_step)
            writer.add_scalar("losses/explained_variance",
                              explained_variance(rollout.values[rollout.real], returns[rollout.real]), global_step)
            timer.log(writer, global_step)
            progress.update(global_step, episodes.recent_mean(empty=0.0), sps)
            sps_logged_at, updates = global_step, updates + 1
            check_finite(stats, agent, global_step, checkpoint_path)

            # --- checkpoint: every checkpoint_frequency env steps, and at the end
            every = args.checkpoint_frequency
            if every and (global_step >= args.total_timesteps or global_step // every > step_before // every):
                started = time.perf_counter()
                checkpoint_path = save_checkpoint(run_dir, args, global_step, updates, started - start_time, episodes,
                                                  agent, optimizer, rollout, source.acting_weights(),
                                                  {"minibatch": minibatch_rng})
                checkpoint_seconds.append(time.perf_counter() - started)
            source.publish(agent, updates)  # the rollout is read: the collector may refill it
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted at step {global_step}; closing the run", file=sys.stderr)
    except (CollectorFailed, Diverged) as error:
        failure, diverged = str(error), isinstance(error, Diverged)
        print(f"\n{failure}; stopping the run at step {global_step}", file=sys.stderr)
    finally:
        # --- teardown: whatever stopped the loop, the log and the model are kept
        seconds = time.perf_counter() - start_time
        sps = int(global_step / max(seconds, 1e-9))
        if sps_logged_at != global_step:  # once per step
            writer.add_scalar("charts/SPS", sps, global_step)
        progress.close()
        source.close(interrupted or failure is not None)
        model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model") if args.save_model else None
        if model_path and not diverged:  # a diverged agent is no model; its last checkpoint is
            save_model(model_path, agent, obs_rms, args, action_std)
        writer.flush()

    stopped = interrupted or failure is not None
    eval_returns = evaluate(agent, obs_rms, args, device, writer, run_dir, action_std) if args.eval_episodes and not stopped else None
    summary = run_summary(run_dir, episodes, global_step, sps, seconds, updates=updates, interrupted=interrupted,
                          failure=failure, model_path=model_path, eval_returns=eval_returns,
                          checkpoint=checkpoint_path, checkpoint_seconds=checkpoint_seconds,
                          resumed_at_step=restored["global_step"] if restored else None)
    log_hparam_metrics(writer, summary)
    writer.close()
    if not stopped:
        mark_completed(run_dir, summary)
    return {**summary, "objects": {"agent": agent}}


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
        f"PPO, continuous actions. Usage: {SCRIPT} [PRESET] [FLAGS]; this is {this}.\n\n"
        f"Presets (default '{DEFAULT_PRESET}'):\n{listing}"
    )
    args = tyro.cli(Args, default=default, args=argv, description=description, prog=SCRIPT)
    try:
        check_args(args)
        observation_space, action_space = check_env(args.env_id)
        check_vector_mode(args)
        check_runs_dir(args.runs_dir)
        obs_dim, n_outputs = int(np.prod(observation_space.shape)), int(np.prod(action_space.shape))
        # the rollouts (two with --pipeline) and the batch made of one; the networks with their gradients,
        # Adam's moments and the acting copy
        per_step = 2 * 4 * obs_dim + 8 * n_outputs + 80
        check_memory((3 if args.pipeline else 2) * args.update_timesteps * per_step
                     + 5 * 4 * 2 * args.hidden_size * (obs_dim + args.hidden_size + n_outputs + 3),
                     "--update-timesteps and --hidden-size")
        if saved is not None:
            resumed_args(args, saved)
        if args.load_model:
            load_model(args, obs_dim, n_outputs)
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
    positive = ["num_envs", "total_timesteps", "max_episode_steps", "update_timesteps", "update_epochs",
                "num_minibatches", "hidden_size", "torch_threads", "action_std_decay_freq"]
    for name in positive:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.update_timesteps % args.num_envs:
        raise ValueError(f"--num-envs ({args.num_envs}) must divide --update-timesteps ({args.update_timesteps})")
    if args.update_timesteps % args.num_minibatches:
        raise ValueError(
            f"--num-minibatches ({args.num_minibatches}) must divide --update-timesteps ({args.update_timesteps})")
    for name in ["actor_learning_rate", "critic_learning_rate"]:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not 0 <= args.gamma <= 1:
        raise ValueError(f"--gamma must lie in [0, 1], got {args.gamma}")
    if args.gae_lambda is not None and not 0 <= args.gae_lambda <= 1:
        raise ValueError(f"--gae-lambda must lie in [0, 1], got {args.gae_lambda}")
    if not args.clip_coef > 0:
        raise ValueError(f"--clip-coef must be positive, got {args.clip_coef}")
    if args.ent_coef < 0 or args.vf_coef < 0:
        raise ValueError("--ent-coef and --vf-coef cannot be negative")
    for name in ["max_grad_norm", "target_kl"]:
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.bootstrap_truncated and args.gae_lambda is None:
        # the report's critic learns normalised returns, which are not on the rewards' scale
        raise ValueError("--bootstrap-truncated needs --gae-lambda (the report's returns are normalised)")
    if not 0 < args.action_std_min <= args.action_std_init:
        raise ValueError(f"the std must satisfy 0 < --action-std-min ({args.action_std_min}) "
                         f"<= --action-std-init ({args.action_std_init})")
    if args.action_std_decay_rate < 0:
        raise ValueError(f"--action-std-decay-rate cannot be negative, got {args.action_std_decay_rate}")
    if args.eval_episodes < 0 or args.checkpoint_frequency < 0:
        raise ValueError("--eval-episodes and --checkpoint-frequency cannot be negative")
    if not 0 <= args.seed < 2**31:
        raise ValueError(f"--seed must lie in [0, 2**31), got {args.seed}")
    if args.resume and args.load_model:
        raise ValueError("--resume continues a training run: not with --load-model")


def check_env(env_id: str) -> tuple[gym.Space, gym.Space]:
    """Raise ValueError unless env_id names a registered environment with a Box action space;
    return its observation and action spaces."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id '{env_id}' (not in gymnasium's registry)")
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:  # a registered env whose dependency is missing
        raise ValueError(f"cannot make '{env_id}': {error}") from None
    observation_space, action_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"ppo_continuous.py needs a continuous (Box) action space; '{env_id}' has {action_space} "
                         "(see ppo.py)")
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
