"""PPO with a Gaussian policy for continuous actions, as in the report's BipedalWalker section.

The report's update (that of a well-known minimal PyTorch PPO): separate actor and critic MLPs,
the actor's mean squashed by tanh and a diagonal Gaussian whose std is lowered on a schedule
(0.6, minus 0.05 every 250,000 steps, to at least 0.1); every `update_timesteps` steps,
Monte-Carlo rewards-to-go normalised to zero mean and unit std, A = R - V(s), then K epochs of
one full-batch step on -min(r A, clip(r) A) + 0.5 MSE(V, R) - 0.01 entropy. GAE, advantage
normalisation, bootstrapping at cuts, gradient clipping, learning-rate annealing, a KL stop,
observation and reward normalisation and a learned std are flags beyond the report. Learning is
`ppo_loss` over the `Agent`'s torch modules and Adam, compiled from them (--compile) or eager;
acting runs their layers in numpy, derived from the modules and checked against them. With
--pipeline a collector process steps the envs while the learner updates, one update behind.

    python cleanrl_style/ppo_continuous.py bipedalwalker       # a preset of the report (the default)
    python cleanrl_style/ppo_continuous.py bipedalwalker-fast --seed 2
    python cleanrl_style/ppo_continuous.py --help              # every preset and flag

Logs go to runs/{env_id}__{exp_name}__{seed}__{unix_time}/ for TensorBoard; what is not the
algorithm (checkpoints, logging, the command line, processes) comes from cleanrl_style/plumbing/.
"""

from __future__ import annotations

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
from gymnasium.wrappers.utils import RunningMeanStd

from cleanrl_style.plumbing.checkpoints import (load_weights, read_model, running_statistics, saved_statistics,
                                                statistics_values)
from cleanrl_style.plumbing.checks import (check_memory, check_script_args, require_at_least_one, require_dividing,
                                           require_not_negative, require_positive, require_unit_interval)
from cleanrl_style.plumbing.cli import BEYOND, Preset, RunFlags, Script, command_line, named
from cleanrl_style.plumbing.envs import StandInAutoreset, close_envs, make_vector_env
from cleanrl_style.plumbing.evaluation import evaluate_saved_model as evaluate_saved_policy
from cleanrl_style.plumbing.logs import PhaseTimer, explained_variance
from cleanrl_style.plumbing.gradients import GradientStep
from cleanrl_style.plumbing.numpy_nets import acting_forward
from cleanrl_style.plumbing.rollouts import checkpoint, rollout_source
from cleanrl_style.plumbing.training import STOPS, Training, print_outcome


@dataclass
class Args(RunFlags):
    """PPO for continuous actions (see the module docstring); every field can be set by flag; the run's own
    flags come first, from plumbing.cli.RunFlags, those below with this script's defaults and words."""

    exp_name: str = "ppo-continuous"
    """the name of this experiment, part of the run folder's name"""
    save_model: bool = False
    """save the agent (and the observation statistics) into the run folder at the end, also when interrupted"""
    eval_stochastic: bool = False
    """evaluate by sampling: sample from the Gaussian (at the std the training ended with) instead of taking its mean"""
    checkpoint_frequency: int = 500_000
    """environment steps between checkpoints into the run folder, plus one at the end (0: none)"""

    env_id: str = "BipedalWalker-v3"
    """the Gymnasium environment id (continuous actions)"""
    total_timesteps: int = 3_000_000
    """environment steps to train for"""
    num_envs: int = 1
    """parallel environments (the report used 1)"""
    vector_mode: Literal["sync", "async", "split", "native", "envpool"] = "sync"
    """SyncVectorEnv, AsyncVectorEnv (a process per env), split (half in a second process, lockstep), native (CartPole), EnvPool"""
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

PRESETS: dict[str, Preset] = named("ppo", {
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
        "beyond the report: 8 envs on both cores, GAE, minibatches, a learned std from 0.6, normalised obs and rewards",
        Args(num_envs=8, vector_mode="split", max_episode_steps=1600, update_timesteps=16384, update_epochs=10,
             num_minibatches=32, actor_learning_rate=3e-4, critic_learning_rate=3e-4, gae_lambda=0.95, norm_adv=True,
             bootstrap_truncated=True, max_grad_norm=0.5, anneal_lr=True, norm_obs=True, norm_reward=True,
             learn_std=True, action_std_init=0.6, ent_coef=0.0),
        **BEYOND),
})
SCRIPT = Script("ppo_continuous.py", "PPO, continuous actions", Args, PRESETS, default_preset="bipedalwalker",
                action_space=gym.spaces.Box,
                needs="ppo_continuous.py needs a continuous (Box) action space; '{env_id}' has {action_space} (see ppo.py)")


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

    def std(self, scheduled_std: float | torch.Tensor) -> torch.Tensor:
        return self.log_std.exp() if self.log_std is not None else torch.as_tensor(scheduled_std)

    def policy_and_value(self, obs: torch.Tensor, actions: torch.Tensor, scheduled_std: float | torch.Tensor):
        """Log-probabilities of `actions`, the policy's entropy, and the values, with gradients."""
        mean = self.actor(obs)
        std = self.std(scheduled_std).expand_as(mean)
        entropy = (0.5 + 0.5 * np.log(2 * np.pi) + torch.log(std)).sum(-1)
        return gaussian_log_prob(actions, mean, std), entropy, self.value(obs)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over action dimensions."""
    return (-0.5 * ((actions - mean) / std) ** 2 - torch.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)


class NumpyPolicy:
    """The agent's acting in numpy: the actor's and the critic's forward passes derived from their torch
    layers and checked against them (plumbing.numpy_nets), the Gaussian's sampling here; a test keeps it
    equal to `Agent.policy_and_value`. Call `sync` after each update (free on the CPU, where the arrays
    are views of the weights; a copy on CUDA)."""

    def __init__(self, agent: Agent, seed: int | np.random.SeedSequence):
        self.agent, obs_dim = agent, agent.critic[0].in_features
        self.actor, self.critic = acting_forward(agent.actor, obs_dim, "the actor"), acting_forward(agent.critic, obs_dim, "the critic")
        self.rng = np.random.default_rng(seed)
        self.sync()

    def sync(self) -> None:
        self.actor.sync()
        self.critic.sync()
        self.log_std = None if self.agent.log_std is None else self.agent.log_std.detach().cpu().numpy()

    def act(self, obs: np.ndarray, scheduled_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample actions; return them with their log-probabilities and the states' values."""
        mean = self.actor(obs)
        std = np.full_like(mean, scheduled_std) if self.log_std is None else np.broadcast_to(np.exp(self.log_std), mean.shape)
        noise = self.rng.standard_normal(mean.shape, dtype=np.float32)
        actions = mean + std * noise
        log_probs = (-0.5 * noise**2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
        return actions, log_probs, self.value(obs)

    def value(self, obs: np.ndarray) -> np.ndarray:
        return self.critic(obs)[:, 0]


@dataclass
class Rollout:
    """One rollout's storage, preallocated as [steps, envs, ...]. `real` is False on autoreset steps,
    which gymnasium spends resetting an env whose episode ended: no transition, left out of the loss.
    Besides, the raw rewards and wall clocks of the episode log, and the values the rollout stops at."""

    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray  # scaled with --norm-reward, else the raw rewards
    raw_rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    real: np.ndarray
    ended_at: np.ndarray  # time.perf_counter() when each env's step returned
    last_values: np.ndarray  # [envs]

    @classmethod
    def zeros(cls, num_steps: int, num_envs: int, obs_dim: int, action_dim: int, alloc=np.zeros) -> Rollout:
        """Zeroed storage; `alloc` is np.zeros, or `shared_zeros` for a rollout that crosses processes."""
        shape = (num_steps, num_envs)
        return cls(obs=alloc((*shape, obs_dim), dtype=np.float32), actions=alloc((*shape, action_dim), dtype=np.float32),
                   logprobs=alloc(shape, dtype=np.float32), values=alloc(shape, dtype=np.float32),
                   rewards=alloc(shape, dtype=np.float64), raw_rewards=alloc(shape, dtype=np.float64),
                   terminations=alloc(shape, dtype=bool), truncations=alloc(shape, dtype=bool),
                   real=alloc(shape, dtype=bool), ended_at=alloc(shape, dtype=np.float64),
                   last_values=alloc((num_envs,), dtype=np.float32))


def normalize_obs(obs: np.ndarray, obs_rms: RunningMeanStd) -> np.ndarray:
    """Observations normalised by their running statistics, clipped to +/-10."""
    return np.clip((obs - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -10.0, 10.0).astype(np.float32)


class RewardScaler:
    """Divides each reward by the running std of the envs' discounted returns, as gymnasium's
    NormalizeReward does, so that the critic's targets stay near unit scale whatever the env
    pays (LunarLander's -100 at a crash, BipedalWalker's at a fall, would otherwise dominate every
    value loss)."""

    def __init__(self, num_envs: int, gamma: float):
        self.return_rms = RunningMeanStd(shape=())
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


def discounted_returns(rewards: np.ndarray, terminations: np.ndarray, truncations: np.ndarray, next_values: np.ndarray,
                       gamma: float, bootstrap_truncated: bool) -> np.ndarray:
    """Monte-Carlo rewards-to-go over a rollout [steps, envs], reset at every episode end. The caller
    marks the rollout's last step as truncated where no episode ended there, so a return never runs
    past the data. At a truncation the return continues as V(s_{t+1}) when `bootstrap_truncated`,
    else as 0 (the report's estimator treats every cut as terminal)."""
    returns = np.zeros_like(rewards, dtype=np.float64)
    future = np.zeros(rewards.shape[1])
    ends = terminations | truncations
    cut_weights = cut_value_weights(terminations, truncations, bootstrap_truncated)
    for t in reversed(range(len(rewards))):
        future = np.where(ends[t], cut_weights[t] * next_values[t], future)
        returns[t] = rewards[t] + gamma * future
        future = returns[t]
    return returns


def gae_advantages(rewards: np.ndarray, values: np.ndarray, terminations: np.ndarray, truncations: np.ndarray,
                   next_values: np.ndarray, gamma: float, gae_lambda: float, bootstrap_truncated: bool) -> np.ndarray:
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
    """The critic's targets and the advantages of a rollout: the report's normalised Monte-Carlo returns
    with A = R - V, or GAE with R = A + V. V(s_{t+1}) of a stored step is the next row's value, and after
    the last row `last_values`, those of the observations the rollout stops at. On a step that ended an
    episode the next row is the autoreset step, whose observation is the episode's final one."""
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


def ppo_loss(agent: Agent, args: Args, obs: torch.Tensor, actions: torch.Tensor, old_logprobs: torch.Tensor,
             advantages: torch.Tensor, returns: torch.Tensor, *policy_inputs) -> tuple[torch.Tensor, dict]:
    """The loss of one minibatch: the clipped surrogate, plus vf_coef times the critic's MSE to the returns,
    minus ent_coef times the entropy; with it, what the update logs (`policy_inputs` go to the policy)."""
    new_logprobs, entropy, new_values = agent.policy_and_value(obs, actions, *policy_inputs)
    log_ratio = new_logprobs - old_logprobs
    ratio = log_ratio.exp()
    if args.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = clipped_policy_loss(ratio, advantages, args.clip_coef)
    value_loss = ((new_values - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    loss = policy_loss + args.vf_coef * value_loss - args.ent_coef * entropy_loss
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()
    return loss, {"policy_loss": policy_loss.detach(), "value_loss": value_loss.detach(),
                  "entropy": entropy_loss.detach(), "approx_kl": approx_kl, "clipfrac": clipfrac}


def update_agent(step: GradientStep, batch: tuple[torch.Tensor, ...], args: Args, minibatch_rng: np.random.Generator,
                 *policy_inputs) -> dict[str, float]:
    """K epochs over the batch (obs, actions, old log-probs, advantages, returns), each in `num_minibatches`
    optimizer steps on `ppo_loss` (`step`: plumbing.gradients, eager or compiled), the minibatches drawn
    from `minibatch_rng`; return the last step's statistics, with the clip fraction of all of them."""
    clipfracs = []
    for epoch in range(args.update_epochs):
        shuffled = batch
        if args.num_minibatches > 1:  # one gather per epoch; the minibatches are slices of it
            order = torch.from_numpy(minibatch_rng.permutation(len(batch[0]))).to(batch[0].device)
            shuffled = tuple(x[order] for x in batch)
        for minibatch in zip(*(x.tensor_split(args.num_minibatches) for x in shuffled)):
            stats = step(*minibatch, *policy_inputs)
            clipfracs.append(stats["clipfrac"])
        if args.target_kl is not None and stats["approx_kl"].item() > args.target_kl:
            break
    # one host sync per update, not one per minibatch
    return {**{name: value.item() for name, value in stats.items()}, "clipfrac": torch.stack(clipfracs).mean().item()}


class Collector:
    """Steps the envs with the numpy policy and fills rollouts. It owns what must see every step in order:
    the observations, which envs autoreset next, the acting stream, the observation and reward statistics.
    With --pipeline it runs in the collector process, and so do the statistics: each observation is
    normalised with those of every step before it, which only the process that steps the envs sees in time."""

    def __init__(self, args: Args, run_dir: str, policy: NumpyPolicy, obs_dim: int, restored: dict | None = None):
        self.envs, self.vector_mode = make_vector_env(args, make_env, run_dir), args.vector_mode
        self.policy, self.timer = policy, PhaseTimer("env", "act")
        self.action_low, self.action_high = self.envs.single_action_space.low, self.envs.single_action_space.high
        self.std_schedule = (args.action_std_init, args.action_std_decay_rate, args.action_std_min, args.action_std_decay_freq)
        self.global_step = 0  # the std's schedule counts the steps that the learner counts
        self.obs_rms = RunningMeanStd(shape=(obs_dim,)) if args.norm_obs else None
        self.reward_scaler = RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None
        self.autoreset = np.zeros(args.num_envs, dtype=bool)  # envs whose next step is gymnasium's autoreset
        self.obs, self.seed = None, args.seed  # a new run's envs reset at its first step, where they are observed
        if restored is None:
            return
        # a checkpoint's statistics and acting stream; each env starts a new episode (the interrupted are dropped)
        state, self.global_step = restored["collector"], restored["global_step"]
        self.set_statistics(state)
        self.policy.rng.bit_generator.state = state["acting_rng"]
        raw_obs = self.envs.reset(seed=(args.seed + restored["global_step"]) % 2**31)[0]
        self.obs = raw_obs if self.obs_rms is None else normalize_obs(raw_obs, self.obs_rms)
        if any(state["autoreset"]):
            self.envs, self.autoreset[:] = StandInAutoreset(self.envs, raw_obs), True

    def set_statistics(self, state: dict) -> None:
        """The observation and reward statistics of a checkpoint, or with --num-collectors the merged ones."""
        if self.obs_rms is not None:
            self.obs_rms = running_statistics(state, prefix="obs_")
        if self.reward_scaler is not None:
            self.reward_scaler.return_rms = running_statistics(state, prefix="return_")

    def state(self) -> dict:
        """What a checkpoint keeps of the collector: the observation statistics that the model keeps too,
        the reward statistics and the acting stream."""
        ret = self.reward_scaler and self.reward_scaler.return_rms
        return {**statistics_values(self.obs_rms, prefix="obs_"), **statistics_values(ret, prefix="return_"),
                "acting_rng": self.policy.rng.bit_generator.state}

    def observe(self, raw_obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return raw_obs
        self.obs_rms.update(raw_obs)
        return normalize_obs(raw_obs, self.obs_rms)

    def collect(self, rollout: Rollout, policy_version: int, stop: np.ndarray | None = None) -> dict:
        """Fill `rollout` (a nonzero `stop[0]` ends it early); return what the learner logs (the weights'
        version, the seconds in the env and in acting, the std) and as `state` the collector's at the end:
        the observation statistics that the model keeps, the reward statistics and the acting stream."""
        if self.obs is None:
            self.obs = self.observe(self.envs.reset(seed=self.seed)[0])
        for step in range(len(rollout.obs)):
            if stop is not None and stop[0]:
                break
            real = ~self.autoreset
            rollout.obs[step], rollout.real[step] = self.obs, real
            action_std = action_std_at(self.global_step, *self.std_schedule)
            with self.timer("act"):
                actions, rollout.logprobs[step], rollout.values[step] = self.policy.act(self.obs, action_std)
            with self.timer("env"):  # the sampled action is stored (its log-probability is of it), the env's clipped
                raw_obs, rewards, terminations, truncations, _ = self.envs.step(
                    np.clip(actions, self.action_low, self.action_high))
            rollout.ended_at[step] = time.perf_counter()
            dones = terminations | truncations
            rollout.actions[step], rollout.raw_rewards[step] = actions, rewards
            rollout.rewards[step] = rewards if not self.reward_scaler else self.reward_scaler.scale(rewards, real, dones)
            rollout.terminations[step], rollout.truncations[step] = terminations, truncations
            self.autoreset = dones
            self.obs = self.observe(raw_obs)
            self.global_step += int(real.sum())
        rollout.last_values[:] = self.policy.value(self.obs)
        seconds, self.timer.seconds = self.timer.seconds, dict.fromkeys(self.timer.seconds, 0.0)
        return {"policy_version": policy_version, "env_seconds": seconds["env"], "act_seconds": seconds["act"],
                "action_std": action_std, "state": self.state()}  # the std of its last step, which the update uses

    def close(self, interrupted: bool) -> None:
        close_envs(self.envs, self.vector_mode, interrupted)


def main(args: Args, preset: str = "") -> dict:
    """Train; return the run's summary (plumbing.runfolder.run_summary), the agent under "objects"."""
    obs_dim, action_dim = check(args)
    run = Training.start(SCRIPT.name, args, preset)
    device, restored, episodes, timer, writer = run.device, run.restored, run.episodes, run.timer, run.writer

    # --- set-up: the agent, and the source of rollouts (the envs, the numpy policy, the storage)
    agent = Agent(obs_dim, action_dim, args.hidden_size, args.learn_std, args.action_std_init).to(device)
    actor_params = list(agent.actor.parameters()) + ([agent.log_std] if args.learn_std else [])
    # one fused kernel for all parameters, the fastest here (benchmarks/results/update_cost.md)
    optimizer = torch.optim.Adam([{"params": actor_params, "lr": args.actor_learning_rate},
                                  {"params": agent.critic.parameters(), "lr": args.critic_learning_rate}], fused=True)
    initial_lrs = [args.actor_learning_rate, args.critic_learning_rate]
    acting_seed, minibatch_seed = np.random.SeedSequence(args.seed).spawn(2)
    minibatch_rng = np.random.default_rng(minibatch_seed)
    obs_rms = RunningMeanStd(shape=(obs_dim,)) if args.norm_obs else None  # as the last rollout acted with
    global_step = updates = 0
    num_updates = -(-args.total_timesteps // args.update_timesteps)
    action_std = action_std_at(0, args.action_std_init, args.action_std_decay_rate, args.action_std_min,
                               args.action_std_decay_freq)
    run.model_state = lambda: dict(hidden_size=args.hidden_size, agent=agent.state_dict(), obs_rms=saved_statistics(obs_rms),
                             learn_std=args.learn_std, action_std=action_std)
    if restored:
        run.restore({"minibatch": minibatch_rng}, agent=agent, optimizer=optimizer)
        global_step, updates = restored["global_step"], restored["updates"]
        if obs_rms is not None:
            obs_rms = running_statistics(restored["collector"], prefix="obs_")
    # one optimizer step on ppo_loss, eager or compiled from it (--compile), the same on every device
    step = GradientStep(functools.partial(ppo_loss, agent, args), agent, optimizer, args.max_grad_norm,
                        compile=args.compile, dynamic_batch=True)
    # the rollouts: filled here (Serial), or with --pipeline in a collector process (plumbing.rollouts)
    make_collector = lambda acting_agent, part: Collector(  # noqa: E731
        part.args, run.dir, NumpyPolicy(acting_agent, part.acting_seed), obs_dim, part.restored)
    make_rollout = functools.partial(Rollout.zeros, args.update_timesteps // args.num_envs, args.num_envs, obs_dim,
                                     action_dim)
    source = rollout_source(args, make_collector, make_rollout, agent, restored, acting_seed)
    if restored:
        source.publish(agent, updates)  # the weights of the checkpoint's last update act next
    try:
        while global_step < args.total_timesteps:
            if args.anneal_lr:
                for group, lr in zip(optimizer.param_groups, initial_lrs):
                    group["lr"] = lr * max(1.0 - updates / num_updates, 0.0)

            # --- rollout: update_timesteps / num_envs vector steps with the numpy policy
            rollout, collected = source.next_rollout()
            dones = rollout.terminations | rollout.truncations
            step_before, global_step = global_step, episodes.add_rollout(rollout.raw_rewards, rollout.real, dones,
                                                                         rollout.ended_at, global_step)
            timer.add("env", collected["env_seconds"])
            timer.add("act", collected["act_seconds"])
            if obs_rms is not None:
                obs_rms = running_statistics(collected["state"], prefix="obs_")

            # --- returns, advantages and the update: K epochs of the clipped loss
            with timer("update"):
                returns, advantages = returns_and_advantages(rollout, rollout.last_values, args)
                batch = tuple(x[rollout.real] for x in (rollout.obs, rollout.actions, rollout.logprobs,
                                                         advantages.astype(np.float32), returns.astype(np.float32)))
                action_std = collected["action_std"]
                stats = update_agent(step, tuple(torch.from_numpy(x).to(device) for x in batch), args, minibatch_rng,
                                     torch.tensor(action_std, dtype=torch.float32, device=device))

            # --- logging, once per update
            writer.add_scalar("charts/actor_learning_rate", optimizer.param_groups[0]["lr"], global_step)
            run.log_sps(global_step)
            writer.add_scalar("charts/action_std", agent.std(action_std).detach().mean().item(), global_step)
            writer.add_scalar("charts/policy_lag", updates - collected["policy_version"], global_step)
            for name, value in stats.items():
                writer.add_scalar(f"losses/{name}", value, global_step)
            writer.add_scalar("losses/explained_variance",
                              explained_variance(rollout.values[rollout.real], returns[rollout.real]), global_step)
            timer.log(writer, global_step)
            run.show_progress(global_step)
            updates += 1
            run.check_finite(stats, agent, global_step)

            # --- checkpoint: every checkpoint_frequency env steps, and at the end
            if run.checkpoint_due(step_before, global_step, at_end=global_step >= args.total_timesteps):
                checkpoint(run, global_step, updates, agent, optimizer, rollout, collected, source.acting_weights(),
                           minibatch_rng)
            source.publish(agent, updates)  # the rollout is read: the collector may refill it
    except STOPS as stop:
        run.stop(stop, global_step)
    finally:
        # --- teardown: whatever stopped the loop, the log and the model are kept
        source.close(run.stopped)
        run.end_training(global_step)
    eval_returns = run.evaluate(*evaluation_policy(agent, obs_rms, args, device, action_std))
    return run.finish(eval_returns, {"agent": agent}, updates=updates)


def evaluation_policy(agent: Agent, obs_rms: RunningMeanStd | None, args: Args, device: torch.device,
                      action_std: float):
    """Evaluation's policy and its name: the Gaussian's mean, or with --eval-stochastic a sample (clipped)."""

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = obs[None].astype(np.float32) if obs_rms is None else normalize_obs(obs[None], obs_rms)
        with torch.inference_mode():
            action = agent.actor(torch.as_tensor(x, device=device))
            if args.eval_stochastic:
                noise = torch.as_tensor(rng.standard_normal(action.shape), dtype=action.dtype)
                action = action + agent.std(action_std) * noise
        return action[0].cpu().numpy()

    return act, f"sampled (std {action_std:g} or learned)" if args.eval_stochastic else "deterministic (mean-action)"


def load_agent(args: Args, obs_dim: int, action_dim: int) -> tuple[Agent, RunningMeanStd | None, float]:
    """The agent, observation statistics and last std of --load-model's file; CheckpointError where it cannot act."""
    saved = read_model(args.load_model, SCRIPT.name, args.env_id, "agent")
    agent = Agent(obs_dim, action_dim, int(saved["hidden_size"]), bool(saved["learn_std"]), 1.0)
    load_weights(agent, saved["agent"], args.load_model)
    return agent, running_statistics(saved["obs_rms"]), float(saved["action_std"])


def evaluate_saved_model(args: Args) -> dict:
    """--load-model: no training; the saved agent evaluated in a run folder of its own (eval.json)."""
    agent, obs_rms, action_std = load_agent(args, *check(args))
    return evaluate_saved_policy(args, *evaluation_policy(agent, obs_rms, args, torch.device("cpu"), action_std))


def check(args: Args) -> tuple[int, int]:
    """Raise ValueError, naming the flag, for flags that cannot train; return the env's obs and action sizes."""
    observation_space, action_space = check_script_args(args, SCRIPT)
    require_at_least_one(args, "max_episode_steps", "update_timesteps", "update_epochs",
                         "num_minibatches", "hidden_size", "action_std_decay_freq")
    require_dividing(args, "update_timesteps", "num_envs", "num_minibatches")
    require_positive(args, "actor_learning_rate", "critic_learning_rate", "clip_coef", "max_grad_norm", "target_kl")
    require_unit_interval(args, "gamma", "gae_lambda")
    require_not_negative(args, "ent_coef", "vf_coef", "action_std_decay_rate")
    if not 0 < args.action_std_min <= args.action_std_init:
        raise ValueError(f"the std must satisfy 0 < --action-std-min ({args.action_std_min}) "
                         f"<= --action-std-init ({args.action_std_init})")
    if args.bootstrap_truncated and args.gae_lambda is None:
        # the report's critic learns normalised returns, which are not on the rewards' scale
        raise ValueError("--bootstrap-truncated needs --gae-lambda (the report's returns are normalised)")
    obs_dim, action_dim = int(np.prod(observation_space.shape)), int(np.prod(action_space.shape))
    # the rollouts (two with --pipeline) and the batch of one; the networks, gradients, Adam's moments, acting copy
    check_memory((3 if args.pipeline else 2) * args.update_timesteps * (2 * 4 * obs_dim + 8 * action_dim + 80)
                 + 5 * 4 * 2 * args.hidden_size * (obs_dim + args.hidden_size + action_dim + 3),
                 "--update-timesteps and --hidden-size")
    return obs_dim, action_dim


def cli(argv: list[str] | None = None) -> tuple[Args, str]:
    """`[PRESET] [--flag value ...]`: the Args and their preset, checked (bad input ends the process in one line)."""
    return command_line(SCRIPT, argv, check, load_agent)


if __name__ == "__main__":
    args, preset = cli()
    sys.exit(print_outcome(evaluate_saved_model(args) if args.load_model else main(args, preset)))
