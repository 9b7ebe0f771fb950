"""Evaluation: episodes of a policy on a fresh env seeded apart from training, after training or
of a saved model (--load-model) in a run folder of its own. The policy is the script's: a
function from one observation and a random generator to one action."""

from __future__ import annotations

import dataclasses
import os
from typing import Callable

import gymnasium as gym
import numpy as np
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing.runfolder import EVAL_FILE, new_run_dir, write_json

EVAL_SEED_OFFSET = 100_000  # the evaluation env and its draws are seeded with seed + this


def make_eval_env(args, run_dir: str) -> gym.Env:
    """One env for evaluation; with --capture-video every episode is filmed into run_dir/videos-eval."""
    if not args.capture_video:
        return gym.make(args.env_id, max_episode_steps=args.max_episode_steps)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(args.env_id, max_episode_steps=args.max_episode_steps, render_mode="rgb_array")
    return gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos-eval"), episode_trigger=lambda _: True)


def evaluate(args, writer: SummaryWriter, run_dir: str, act: Callable[[np.ndarray, np.random.Generator], object],
             kind: str) -> list[float]:
    """Returns of `args.eval_episodes` episodes of `act` (`kind` says how it acts: "greedy", ...),
    its continuous actions clipped to the env's bounds; logged as eval/episodic_return and printed."""
    env = make_eval_env(args, run_dir)
    rng = np.random.default_rng(args.seed + EVAL_SEED_OFFSET)
    bounds = (env.action_space.low, env.action_space.high) if isinstance(env.action_space, gym.spaces.Box) else None
    returns = []
    obs, _ = env.reset(seed=args.seed + EVAL_SEED_OFFSET)
    while len(returns) < args.eval_episodes:
        episode_return, done = 0.0, False
        while not done:
            action = act(obs, rng)
            if bounds is not None:
                action = np.clip(action, *bounds)
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        writer.add_scalar("eval/episodic_return", episode_return, len(returns))
        returns.append(episode_return)
        obs, _ = env.reset()
    env.close()
    print(f"eval: mean return {np.mean(returns):.1f} +/- {np.std(returns):.1f} over {len(returns)} {kind} episodes")
    return returns


def evaluate_saved_model(args, act: Callable[[np.ndarray, np.random.Generator], object], kind: str) -> dict:
    """--load-model: no training; `act` (the saved model's policy) for --eval-episodes episodes (10
    if 0) in a run folder of its own, whose eval.json holds what this returns."""
    args = dataclasses.replace(args, eval_episodes=args.eval_episodes or 10)
    run_dir = new_run_dir(args, "-eval")
    writer = SummaryWriter(run_dir)
    returns = evaluate(args, writer, run_dir, act, kind)
    writer.close()
    result = {"run_dir": run_dir, "model": os.path.abspath(args.load_model), "env_id": args.env_id,
              "deterministic": not args.eval_stochastic, "returns": returns, "mean": float(np.mean(returns)),
              "std": float(np.std(returns))}
    write_json(os.path.join(run_dir, EVAL_FILE), result)
    return result
