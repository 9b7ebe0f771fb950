"""The vector envs of --vector-mode: gymnasium's SyncVectorEnv and AsyncVectorEnv over a script's
own env factory, gymnasium's numpy-vectorised CartPole, and EnvPool behind the part of
gymnasium's VectorEnv that the scripts use. Every mode autoresets on the next step: the step
after an episode ends only resets that env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def make_vector_env(args, make_env, run_dir: str) -> gym.vector.VectorEnv:
    """args.num_envs envs of args.env_id in args.vector_mode; sync and async make each env with the
    script's `make_env(env_id, idx, max_episode_steps, capture_video, run_dir)`, a thunk."""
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


def close_envs(envs, vector_mode: str, interrupted: bool) -> None:
    """Close politely (a video's last episode is written), or, after a stop, end the async workers
    at once, alive or dead: SIGKILL, since a worker forked by --pipeline's collector ignores SIGINT
    and SIGTERM as the collector does, and one left to find its pipe closed would print a traceback."""
    try:
        if vector_mode == "async" and interrupted:
            for process in getattr(envs.unwrapped, "processes", []):
                if process.is_alive():
                    process.kill()
        envs.close(terminate=interrupted) if vector_mode == "async" else envs.close()
    except Exception:  # workers that died with the interrupt cannot be closed politely
        pass


class StandInAutoreset:
    """A vector env just reset for a resumed run whose checkpoint came on a step that ended an
    episode. The uninterrupted run's next step would be gymnasium's autoreset, which returns the
    first observations of new episodes and no transition; the first step here stands for it (the
    observations of the reset, no reward, no episode end, the envs not stepped), so that the
    resumed run goes on as the uninterrupted one. After it, the env itself answers."""

    def __init__(self, envs, reset_obs: np.ndarray):
        self.envs, self.reset_obs = envs, reset_obs

    def step(self, actions: np.ndarray):
        if self.reset_obs is None:
            return self.envs.step(actions)
        obs, self.reset_obs = self.reset_obs, None
        none = np.zeros(len(obs), dtype=bool)
        return obs, np.zeros(len(obs)), none, none.copy(), {}

    def __getattr__(self, name: str):
        return getattr(self.envs, name)
