"""The vector envs of --vector-mode: gymnasium's SyncVectorEnv and AsyncVectorEnv over a script's
own env factory, gymnasium's numpy-vectorised CartPole, and EnvPool behind the part of
gymnasium's VectorEnv that the scripts use. Every mode autoresets on the next step: the step
after an episode ends only resets that env."""

from __future__ import annotations

import os
import select
import time

import gymnasium as gym
import numpy as np


def make_vector_env(args, make_env, run_dir: str) -> gym.vector.VectorEnv:
    """args.num_envs envs of args.env_id in args.vector_mode; sync and async make each env with the
    script's `make_env(env_id, idx, max_episode_steps, capture_video, run_dir)`, a thunk."""
    if args.vector_mode == "native":
        return gym.make_vec(args.env_id, num_envs=args.num_envs, vectorization_mode="vector_entry_point",
                            max_episode_steps=args.max_episode_steps)
    if args.vector_mode == "envpool":
        # beside --pipeline's learner, one thread fewer than the cores: the learner keeps a core (its update
        # bounds the run: benchmarks/results/both_cores.md); alone, EnvPool's own choice (a thread per core)
        threads = max(1, (os.cpu_count() or 2) - 1) if getattr(args, "pipeline", False) else 0
        return EnvPoolVectorEnv(args.env_id, args.num_envs, args.seed, args.max_episode_steps, threads)
    thunks = [make_env(args.env_id, i, args.max_episode_steps, args.capture_video, run_dir) for i in range(args.num_envs)]
    if args.vector_mode == "async":
        return gym.vector.AsyncVectorEnv(thunks)
    if args.vector_mode == "split" and args.num_envs > 1:
        return SplitVectorEnv(thunks)
    return gym.vector.SyncVectorEnv(thunks)


class EnvPoolVectorEnv:
    """EnvPool's C++ envs, stepped in its own threads, behind the part of gymnasium's VectorEnv
    that the loop uses. Seeds are fixed when the pool is made; its Box2D observation bounds are
    wrong ([1.2e-38, 3.4e38]) and are never read here."""

    def __init__(self, env_id: str, num_envs: int, seed: int, max_episode_steps: int, num_threads: int = 0):
        import warnings

        import envpool

        with warnings.catch_warnings():  # its spaces' float64 bounds, cast to float32, warn
            warnings.simplefilter("ignore", UserWarning)
            self.pool = envpool.make_gymnasium(env_id, num_envs=num_envs, seed=seed, num_threads=num_threads,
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
    except (OSError, EOFError):  # async workers that died with the interrupt: their pipes are broken
        if vector_mode != "async":
            raise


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


class SplitVectorEnv:
    """--vector-mode split: the envs of a SyncVectorEnv in two halves, the first stepped in the process
    that calls `step`, the second at the same time in a helper process forked here, the two in lockstep
    each vector step. Env i is env i and is seeded as SyncVectorEnv seeds it, so every return is that of
    SyncVectorEnv over the same thunks, bit for bit, and the rollout, its statistics and the acting
    stream are unchanged. The halves meet through shared memory and a counter each: a pipe's wake-up
    per step costs about what stepping four LunarLanders does (docs/performance.md), so each side first
    spins, yielding its core to any other process (the learner) on every turn, and only then sleeps.
    The helper is a plumbing.processes.Worker: it dies with its parent, leaves Ctrl-C and SIGTERM to it,
    and an env that raises in it stops the run with one line."""

    SPIN_SECONDS = 0.0005  # a wait spins (yielding) this long before it sleeps on its eventfd

    def __init__(self, thunks: list, split: int | None = None):
        from cleanrl_style.plumbing.processes import Worker, shared_zeros

        self.num_envs = len(thunks)
        self.split = split if split is not None else self.num_envs // 2
        self.local = gym.vector.SyncVectorEnv(thunks[:self.split])
        self.single_observation_space = self.local.single_observation_space
        self.single_action_space = self.local.single_action_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        remote = self.num_envs - self.split
        self.actions = shared_zeros((remote,) + self.single_action_space.shape, self.single_action_space.dtype)
        self.obs = shared_zeros((remote,) + self.single_observation_space.shape, self.single_observation_space.dtype)
        self.rewards = shared_zeros(remote, np.float64)
        self.ends = shared_zeros((2, remote), np.bool_)  # terminations, truncations
        self.counters = shared_zeros(4, np.int64)  # asked, answered, command (STEP, RESET, CLOSE), reset seed
        self.sleeping = shared_zeros(2, np.int64)  # the caller, the helper: asleep on its eventfd
        self.wakers = [os.eventfd(0, os.EFD_NONBLOCK) for _ in range(2)]
        self.closed = False
        self.helper = Worker("env helper", serve_half, self, thunks[self.split:])

    STEP, RESET, CLOSE = 1, 2, 3

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        self.counters[3] = -1 if seed is None else seed + self.split  # SyncVectorEnv seeds env i with seed + i
        self._ask(self.RESET)
        obs = self.local.reset(seed=seed)[0]
        self._wait()
        return np.concatenate([obs, self.obs]), {}

    def step(self, actions: np.ndarray):
        self.actions[:] = actions[self.split:]
        self._ask(self.STEP)
        obs, rewards, terminations, truncations, _ = self.local.step(actions[:self.split])
        self._wait()
        return (np.concatenate([obs, self.obs]), np.concatenate([rewards, self.rewards]),
                np.concatenate([terminations, self.ends[0]]), np.concatenate([truncations, self.ends[1]]), {})

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.helper.process.is_alive():
            self._ask(self.CLOSE)
        self.helper.close(timeout=5)
        self.local.close()
        for fd in self.wakers:
            os.close(fd)

    def _ask(self, command: int) -> None:
        self.counters[2] = command
        self.counters[0] += 1
        self._wake(1)

    def _wait(self) -> None:
        if not self._await(1, int(self.counters[0]), 0, self.helper.process.is_alive):
            error = self.helper.died()  # read before close() shuts the pipe that may hold its error
            self.close()
            raise error

    def _await(self, index: int, value: int, me: int, alive, differs: bool = False) -> bool:
        """Until counters[index] == value (or, `differs`, until it no longer is): spin, then sleep on this
        side's eventfd with a 1 ms timeout, which bounds the cost of a wake-up missed in the race between
        the flag and the counter. False once the other side is found gone."""
        done = (lambda: self.counters[index] != value) if differs else (lambda: self.counters[index] == value)
        deadline = time.perf_counter() + self.SPIN_SECONDS
        while time.perf_counter() < deadline:
            if done():
                return True
            os.sched_yield()
        turns = 0
        while not done():
            self.sleeping[me] = 1
            if not done():
                select.select([self.wakers[me]], [], [], 0.001)
                try:
                    os.eventfd_read(self.wakers[me])
                except BlockingIOError:
                    pass
            self.sleeping[me] = 0
            turns += 1
            if turns % 256 == 0 and not alive():
                return False
        return True

    def _wake(self, other: int) -> None:
        if self.sleeping[other]:
            os.eventfd_write(self.wakers[other], 1)


def serve_half(connection, control, split: SplitVectorEnv, thunks: list) -> None:
    """The helper process of a SplitVectorEnv: step its half whenever the caller asks, until it asks to
    close or is gone (the kernel also kills it then)."""
    envs = gym.vector.SyncVectorEnv(thunks)
    parent, answered = os.getppid(), 0
    try:
        while split._await(0, answered, 1, lambda: os.getppid() == parent, differs=True):
            command = int(split.counters[2])
            if command == split.CLOSE:
                return
            if command == split.RESET:
                seed = int(split.counters[3])
                split.obs[:] = envs.reset(seed=None if seed < 0 else seed)[0]
            else:
                obs, rewards, terminations, truncations, _ = envs.step(split.actions)
                split.obs[:], split.rewards[:] = obs, rewards
                split.ends[0], split.ends[1] = terminations, truncations
            answered += 1
            split.counters[1] = answered
            split._wake(0)
    finally:
        envs.close()
