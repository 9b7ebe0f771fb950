"""Episode bookkeeping over vector steps: each env's running return and length over its real
steps (gymnasium's autoreset step, which only resets an env whose episode ended, is none), and
every finished episode, logged to TensorBoard as it ends."""

from __future__ import annotations

import signal
import threading
import time
from collections import deque
from contextlib import contextmanager

import numpy as np
from torch.utils.tensorboard import SummaryWriter


@contextmanager
def signals_held():
    """Ctrl-C and SIGTERM that arrive in the block take effect when it ends (in the main thread,
    where Python runs its signal handlers; elsewhere nothing is held)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived = []
    handlers = {signum: signal.signal(signum, lambda signum, frame: arrived.append(signum))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        for signum in arrived:
            if callable(handlers[signum]):
                handlers[signum](signum, None)
            elif handlers[signum] == signal.SIG_DFL:
                signal.raise_signal(signum)


class RunningEpisodes:
    """Each env's running return and length; a subclass says what `record` does with an episode
    that ends (log it, or hand it to another process)."""

    def __init__(self, num_envs: int):
        self.running_returns = np.zeros(num_envs)
        self.running_lengths = np.zeros(num_envs, dtype=np.int64)

    def add_step(self, rewards: np.ndarray, real: np.ndarray, dones: np.ndarray, global_step: int,
                 ended_at: float | None = None, limit: int | None = None) -> int:
        """One vector step: add the rewards of the envs whose step was `real`, and record the
        episodes that `dones` ends at `global_step` and `ended_at` (a time.perf_counter() value,
        now by default), at most `limit` of them (an episode budget); return how many it recorded."""
        self.running_returns += np.where(real, rewards, 0.0)
        self.running_lengths += real
        if not dones.any():
            return 0
        ended = np.flatnonzero(dones)[:limit]
        ended_at = time.perf_counter() if ended_at is None else ended_at
        for i in ended:  # `ended_at` is one time, or each env's
            self.record(float(self.running_returns[i]), int(self.running_lengths[i]), global_step,
                        float(ended_at[i]) if np.ndim(ended_at) else ended_at)
        self.running_returns[dones] = 0.0
        self.running_lengths[dones] = 0
        return len(ended)

    def record(self, ret: float, length: int, global_step: int, ended_at: float) -> None:
        raise NotImplementedError


class Episodes(RunningEpisodes):
    """Every finished episode's return, global step and wall second, written to TensorBoard as it
    ends (charts/episodic_return and charts/episodic_length at its global step, and with
    `by_episode` charts/episodic_return_by_episode at its number, for a run that counts episodes)."""

    def __init__(self, num_envs: int, writer: SummaryWriter, start_time: float, by_episode: bool = False):
        super().__init__(num_envs)
        self.writer, self.start_time, self.by_episode = writer, start_time, by_episode
        self.returns: list[float] = []
        self.steps: list[int] = []  # the global step at each episode's end
        self.seconds: list[float] = []  # wall seconds at each episode's end, for time-to-solve figures
        self.recent: deque[float] = deque(maxlen=100)

    def record(self, ret: float, length: int, global_step: int, ended_at: float) -> None:
        """One finished episode, ended at `ended_at` (a time.perf_counter() value). A Ctrl-C or
        SIGTERM waits until the episode is both counted and logged, so that the two always agree."""
        with signals_held():
            self.returns.append(ret)
            self.steps.append(global_step)
            self.seconds.append(float(ended_at - self.start_time))
            self.recent.append(ret)
            self.writer.add_scalar("charts/episodic_return", ret, global_step)
            self.writer.add_scalar("charts/episodic_length", length, global_step)
            if self.by_episode:
                self.writer.add_scalar("charts/episodic_return_by_episode", ret, len(self.returns))

    def add_rollout(self, rewards: np.ndarray, real: np.ndarray, dones: np.ndarray, ended_at: np.ndarray,
                    global_step: int) -> int:
        """A rollout's vector steps ([steps, envs] arrays; `ended_at` [steps] or [steps, envs]) after `global_step`,
        autoreset steps left out of the count; return the global step after it."""
        for step in range(len(real)):
            global_step += int(real[step].sum())
            self.add_step(rewards[step], real[step], dones[step], global_step, ended_at[step])
        return global_step

    def recent_mean(self, empty: float = float("nan")) -> float:
        return float(np.mean(self.recent)) if self.recent else empty

    def state(self) -> dict:
        return {"returns": self.returns, "steps": self.steps, "seconds": self.seconds}

    def restore(self, state: dict) -> None:
        """The finished episodes of a checkpoint; the episodes that were running are dropped."""
        self.returns, self.steps, self.seconds = list(state["returns"]), list(state["steps"]), list(state["seconds"])
        self.recent.extend(self.returns[-self.recent.maxlen:])
