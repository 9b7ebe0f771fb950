"""Double DQN on Gymnasium vector environments, as in the report's DDQN sections.

Experience replay in a ring buffer, a target network synced every C environment steps,
a gradient step every f environment steps, and an epsilon that decays exponentially at
the end of every episode. By default the target is van Hasselt's Double DQN (the online
network picks the next action, the target network evaluates it); `--no-double-q` gives
the max over the target network, as the report's pseudocode writes it. Acting runs the
Q-network's forward pass in numpy on views of its weights; the gradient steps run in torch.

Run a preset of the report (no preset means `cartpole`), overriding any field by flag:

    python cleanrl_style/ddqn.py cartpole
    python cleanrl_style/ddqn.py lunarlander --seed 3 --num-envs 4
    python cleanrl_style/ddqn.py --help

Logs go to runs/{env_id}__{exp_name}__{seed}__{unix_time}/ for TensorBoard.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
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

    env_id: str = "CartPole-v1"
    """the Gymnasium environment id (discrete actions)"""
    num_envs: int = 1
    """parallel environments (the report used 1)"""
    vector_mode: Literal["sync", "async", "native", "envpool"] = "sync"
    """SyncVectorEnv (one process), AsyncVectorEnv (a process per env), gymnasium's numpy-vectorised env (CartPole), or EnvPool"""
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


def _preset(description: str, **fields) -> tuple[str, Args]:
    return description, Args(**fields)


_CARTPOLE = dict(exp_name="ddqn-cartpole")
_LUNARLANDER = dict(
    env_id="LunarLander-v3",
    max_episode_steps=2000,
    total_episodes=1000,
    learning_rate=1e-4,
    batch_size=64,
    buffer_size=2000,
    target_network_frequency=40,
    train_frequency=4,
    learning_starts=10_000,
    epsilon_decay=0.99,
)

PRESETS: dict[str, tuple[str, Args]] = {
    "cartpole": _preset(
        "report's best CartPole setting: learns to hold 500 steps, with dips that shrink over 500 episodes",
        **_CARTPOLE,
    ),
    "cartpole-buffer-3000": _preset(
        "capacity 3000: still reaches 500, but the dips grow larger (outdated transitions)",
        **{**_CARTPOLE, "exp_name": "ddqn-cartpole-buffer-3000", "buffer_size": 3000},
    ),
    "cartpole-buffer-500": _preset(
        "capacity 500: like the best setting, but worse towards the end (too little diversity)",
        **{**_CARTPOLE, "exp_name": "ddqn-cartpole-buffer-500", "buffer_size": 500},
    ),
    "cartpole-train-freq-10": _preset(
        "f=10: large variance until about episode 380, then a tight convergence (best late)",
        **{**_CARTPOLE, "exp_name": "ddqn-cartpole-train-freq-10", "train_frequency": 10},
    ),
    "cartpole-fast": _preset(
        "beyond the report: 8 envs, a gradient step of 64 every 16 env steps; reaches 475 about 4x sooner",
        exp_name="ddqn-cartpole-fast",
        num_envs=8,
        learning_rate=2e-3,
        batch_size=64,
        buffer_size=5000,
        target_network_frequency=40,
        train_frequency=16,
        total_episodes=100_000,
        total_timesteps=150_000,
    ),
    "lunarlander": _preset(
        "report's best LunarLander setting: from -200 to barely touching an average of 200",
        exp_name="ddqn-lunarlander",
        **_LUNARLANDER,
    ),
    "lunarlander-buffer-5000": _preset(
        "capacity 5000: wavers greatly and never reaches 200 (outdated transitions)",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-buffer-5000", "buffer_size": 5000},
    ),
    "lunarlander-buffer-1000": _preset(
        "capacity 1000: larger variance, hovering around 0 (too little diversity)",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-buffer-1000", "buffer_size": 1000},
    ),
    "lunarlander-train-freq-12": _preset(
        "f=12: similar variance, worse overall, trending down in the last 200 episodes",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-train-freq-12", "train_frequency": 12},
    ),
    "lunarlander-fast": _preset(
        "beyond the report: 8 envs, a wider network, a 50k buffer, batches of 128; reaches 200 in 300k steps",
        **{
            **_LUNARLANDER,
            "exp_name": "ddqn-lunarlander-fast",
            "num_envs": 8,
            "hidden_size": 256,
            "learning_rate": 5e-4,
            "batch_size": 128,
            "buffer_size": 50_000,
            "target_network_frequency": 250,
            "train_frequency": 4,
            "learning_starts": 5000,
            "epsilon_decay": 0.98,
            "end_e": 0.05,
            "total_episodes": 100_000,
            "total_timesteps": 300_000,
        },
    ),
    # One change each to the report's LunarLander setting, to find what keeps it from learning
    "lunarlander-end-e-0.05": _preset(
        "beyond the report (diagnosis): the best LunarLander setting with epsilon kept at 0.05 or more",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-end-e-0.05", "end_e": 0.05},
    ),
    "lunarlander-buffer-50000": _preset(
        "beyond the report (diagnosis): the best LunarLander setting with a 50k replay memory",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-buffer-50000", "buffer_size": 50_000},
    ),
    "lunarlander-hidden-256": _preset(
        "beyond the report (diagnosis): the best LunarLander setting with 256 hidden units",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-hidden-256", "hidden_size": 256},
    ),
    "lunarlander-lr-5e-4": _preset(
        "beyond the report (diagnosis): the best LunarLander setting with a learning rate of 5e-4",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-lr-5e-4", "learning_rate": 5e-4},
    ),
    "lunarlander-max-target": _preset(
        "beyond the report (diagnosis): the best LunarLander setting with the pseudocode's max over the target network",
        **{**_LUNARLANDER, "exp_name": "ddqn-lunarlander-max-target", "double_q": False},
    ),
}
DEFAULT_PRESET = "cartpole"


def cli(argv: list[str] | None = None) -> Args:
    """Parse `[PRESET] [--flag value ...]`; bad input ends the process with one line on stderr."""
    argv = list(sys.argv[1:] if argv is None else argv)
    name = DEFAULT_PRESET
    if argv and not argv[0].startswith("-"):
        name = argv.pop(0)
        if name not in PRESETS:
            fail(f"unknown preset '{name}'; choose one of: {', '.join(PRESETS)}")
    listing = "\n".join(f"  {key:<27} {description}" for key, (description, _) in PRESETS.items())
    description = (
        f"Double DQN. Usage: ddqn.py [PRESET] [FLAGS]; this is preset '{name}'.\n\n"
        f"Presets (default '{DEFAULT_PRESET}'):\n{listing}"
    )
    args = tyro.cli(Args, default=PRESETS[name][1], args=argv, description=description, prog="ddqn.py")
    try:
        check_args(args)
        check_env(args.env_id)
        check_vector_mode(args)
    except ValueError as error:
        fail(str(error))
    return args


def fail(message: str) -> None:
    print(f"ddqn.py: error: {message}", file=sys.stderr)
    sys.exit(2)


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
    if args.learning_starts < 0 or args.eval_episodes < 0:
        raise ValueError("--learning-starts and --eval-episodes cannot be negative")


def check_env(env_id: str) -> None:
    """Raise ValueError unless env_id names a registered environment with discrete actions."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id '{env_id}' (not in gymnasium's registry)")
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:  # a registered env whose dependency is missing
        raise ValueError(f"cannot make '{env_id}': {error}") from None
    action_space = env.action_space
    env.close()
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"DDQN needs a discrete action space; '{env_id}' has {action_space}")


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
    """A ring buffer of transitions in preallocated numpy arrays; the oldest is overwritten first."""

    def __init__(self, capacity: int, obs_dim: int, seed: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminations = np.zeros(capacity, dtype=np.float32)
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

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """Uniformly, with replacement, as torch tensors sharing the sampled arrays' memory."""
        idx = self.rng.integers(0, self.size, size=batch_size)
        return tuple(
            torch.from_numpy(array[idx])
            for array in (self.obs, self.actions, self.rewards, self.next_obs, self.terminations)
        )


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


def evaluate(q_network: QNetwork, args: Args, device: torch.device) -> np.ndarray:
    """Returns of `args.eval_episodes` greedy episodes on a fresh env seeded apart from training."""
    env = gym.make(args.env_id, max_episode_steps=args.max_episode_steps)
    returns = []
    obs, _ = env.reset(seed=args.seed + 100_000)
    while len(returns) < args.eval_episodes:
        episode_return, done = 0.0, False
        while not done:
            with torch.inference_mode():
                action = q_network(torch.as_tensor(obs, device=device).unsqueeze(0)).argmax(1).item()
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
        obs, _ = env.reset()
    env.close()
    return np.array(returns)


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


def mark_completed(run_dir: str, summary: dict) -> None:
    """Write the summary's plain values to `completed.json`, atomically and last: a sweep
    (benchmarks/reproduce.py) skips a run folder that has it and re-runs one that does not."""
    fields = {key: value for key, value in summary.items() if isinstance(value, (bool, int, float, str))}
    if summary.get("eval_returns") is not None:
        fields["eval_returns"] = [float(x) for x in summary["eval_returns"]]
    partial = os.path.join(run_dir, "completed.json.partial")
    with open(partial, "w") as f:
        json.dump(fields, f, indent=1)
    os.replace(partial, os.path.join(run_dir, "completed.json"))


def main(args: Args) -> dict:
    """Train; return a summary (run folder, steps, episodes, returns, SPS, interrupted)."""
    check_args(args)
    check_env(args.env_id)
    check_vector_mode(args)
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, run_name)
    writer = SummaryWriter(run_dir)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()),
    )

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    if args.cuda and device.type == "cpu":
        print("CUDA is not available; training on the CPU", file=sys.stderr)

    envs = make_vector_env(args, run_dir)
    envs.action_space.seed(args.seed)
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    n_actions = int(envs.single_action_space.n)

    q_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network = QNetwork(obs_dim, n_actions, args.hidden_size).to(device)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)
    acting_q_network = NumpyQNetwork(q_network)
    rb = ReplayBuffer(args.buffer_size, obs_dim, args.seed)
    explore_rng = np.random.default_rng(args.seed + 1)

    global_step = gradient_steps = episodes_done = 0
    epsilon = epsilon_at(0, args.start_e, args.end_e, args.epsilon_decay)
    episode_returns = np.zeros(args.num_envs)
    episode_lengths = np.zeros(args.num_envs, dtype=np.int64)
    # Envs whose previous step ended an episode: their next step() is gymnasium's autoreset,
    # which ignores the action and returns the first observation of a new episode.
    autoreset = np.zeros(args.num_envs, dtype=bool)
    all_returns: list[float] = []
    episode_seconds: list[float] = []  # wall time at each episode's end, for time-to-solve figures
    episode_steps: list[int] = []  # the global step at each episode's end
    recent_returns: deque[float] = deque(maxlen=100)
    progress = Progress(args.total_episodes, args.total_timesteps)
    interrupted = False
    start_time = time.perf_counter()

    obs, _ = envs.reset(seed=args.seed)
    try:
        while episodes_done < args.total_episodes and global_step < args.total_timesteps:
            explore = explore_rng.random(args.num_envs) < epsilon
            if explore.all():
                actions = envs.action_space.sample()
            else:
                actions = acting_q_network(obs).argmax(axis=1)
                if explore.any():
                    actions = np.where(explore, envs.action_space.sample(), actions)

            next_obs, rewards, terminations, truncations, _ = envs.step(actions)

            # An autoreset step is no transition: store and count only the real ones.
            real = ~autoreset
            rb.add(obs[real], actions[real], rewards[real], next_obs[real], terminations[real])
            step_before, global_step = global_step, global_step + int(real.sum())
            episode_returns += np.where(real, rewards, 0.0)
            episode_lengths += real

            dones = terminations | truncations
            if dones.any():
                finished = np.flatnonzero(dones)[: args.total_episodes - episodes_done]
                for i in finished:
                    episodes_done += 1
                    ret, length = float(episode_returns[i]), int(episode_lengths[i])
                    all_returns.append(ret)
                    episode_seconds.append(time.perf_counter() - start_time)
                    episode_steps.append(global_step)
                    recent_returns.append(ret)
                    writer.add_scalar("charts/episodic_return", ret, global_step)
                    writer.add_scalar("charts/episodic_length", length, global_step)
                    writer.add_scalar("charts/episodic_return_by_episode", ret, episodes_done)
                episode_returns[dones] = 0.0
                episode_lengths[dones] = 0
                epsilon = epsilon_at(episodes_done, args.start_e, args.end_e, args.epsilon_decay)
                writer.add_scalar("charts/epsilon", epsilon, global_step)
                sps = int(global_step / (time.perf_counter() - start_time))
                progress.update(episodes_done, global_step, float(np.mean(recent_returns)), sps)
            autoreset = dones
            obs = next_obs

            if global_step >= args.learning_starts and rb.size >= args.batch_size:
                for _ in range(steps_crossed(step_before, global_step, args.train_frequency)):
                    batch = tuple(t.to(device) for t in rb.sample(args.batch_size))
                    loss, q_taken = gradient_step(q_network, target_network, optimizer, batch, args.gamma,
                                                  args.double_q)
                    gradient_steps += 1
                    if device.type != "cpu":
                        acting_q_network.sync()
                    if gradient_steps % 100 == 0:
                        writer.add_scalar("losses/td_loss", loss.item(), global_step)
                        writer.add_scalar("losses/q_values", q_taken.item(), global_step)
            if steps_crossed(step_before, global_step, args.target_network_frequency):
                target_network.load_state_dict(q_network.state_dict())
            if steps_crossed(step_before, global_step, 1000):
                writer.add_scalar("charts/SPS", int(global_step / (time.perf_counter() - start_time)), global_step)
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted at step {global_step}, episode {episodes_done}; closing the run", file=sys.stderr)
    finally:
        sps = int(global_step / max(time.perf_counter() - start_time, 1e-9))
        writer.add_scalar("charts/SPS", sps, global_step)
        progress.update(episodes_done, global_step, float(np.mean(recent_returns)) if recent_returns else 0.0, sps)
        progress.close()
        try:
            envs.close(terminate=interrupted) if args.vector_mode == "async" else envs.close()
        except Exception:  # workers that died with the interrupt cannot be closed politely
            pass
        model_path = None
        if args.save_model:
            model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model")
            torch.save(q_network.state_dict(), model_path)
        writer.flush()

    eval_returns = None
    if args.eval_episodes and not interrupted:
        eval_returns = evaluate(q_network, args, device)
        for i, ret in enumerate(eval_returns):
            writer.add_scalar("eval/episodic_return", ret, i)
        print(f"eval: mean return {eval_returns.mean():.1f} +/- {eval_returns.std():.1f} over {len(eval_returns)} greedy episodes")
    writer.close()

    best_return, best_episode = best_recent_mean(all_returns)
    summary = {
        "run_dir": run_dir,
        "global_step": global_step,
        "gradient_steps": gradient_steps,
        "episodes": episodes_done,
        "episode_returns": all_returns,
        "episode_seconds": episode_seconds,
        "episode_steps": episode_steps,
        "mean_recent_return": float(np.mean(recent_returns)) if recent_returns else float("nan"),
        "best_recent_return": best_return,
        "best_recent_return_episode": best_episode,
        "best_recent_return_step": episode_steps[best_episode - 1] if best_episode else 0,
        "sps": sps,
        "seconds": time.perf_counter() - start_time,
        "interrupted": interrupted,
        "model_path": model_path,
        "q_network": q_network,
        "replay_buffer": rb,
        "eval_returns": eval_returns,
    }
    if not interrupted:
        mark_completed(run_dir, summary)
    return summary


if __name__ == "__main__":
    summary = main(cli())
    print(f"run folder: {summary['run_dir']}")
    print(f"episodes {summary['episodes']}, steps {summary['global_step']}, SPS {summary['sps']}")
    print(f"mean return of the last 100 episodes {summary['mean_recent_return']:.1f}; best 100-episode mean "
          f"{summary['best_recent_return']:.1f}, reached at episode {summary['best_recent_return_episode']} "
          f"(step {summary['best_recent_return_step']})")
    print(f"view it with: tensorboard --logdir {os.path.dirname(summary['run_dir'])}")
    sys.exit(130 if summary["interrupted"] else 0)
