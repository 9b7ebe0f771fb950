"""The mechanics of --pipeline: a second process forked beside the learner (the collector, in
every script), the flags and the memory they share, weights published under version counters,
random streams and finished episodes handed across, and how the learner learns that the
collector failed. What the two processes compute, and in which order, stays in the scripts."""

from __future__ import annotations

import ctypes
import mmap
import multiprocessing
import os
import signal
import time

import numpy as np
import torch.nn as nn

from cleanrl_style.plumbing.episodes import Episodes, RunningEpisodes


def shared_zeros(shape: tuple[int, ...] | int, dtype) -> np.ndarray:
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


class SharedWeights:
    """A network's weights in shared memory, published by the learner under a version (the number
    of updates or gradient steps behind them) and taken by the collector into its own copy. Two
    counters bracket each copy, so that a reader can tell a copy it raced with (numpy's stores
    reach the other process in program order on x86-64)."""

    def __init__(self, network: nn.Module, version: int = 0):
        self.flat = shared_zeros(sum(p.numel() for p in network.parameters()), np.float32)
        self.versions = shared_zeros(3, np.int64)  # begun, published, taken
        self.staging = None
        self.publish(network, version)
        self.versions[2] = version

    @property
    def published(self) -> int:
        return int(self.versions[1])

    @property
    def taken(self) -> int:
        """The version of the weights the collector acts with."""
        return int(self.versions[2])

    def publish(self, network: nn.Module, version: int) -> None:
        self.versions[0] = version
        write_weights(network, self.flat)
        self.versions[1] = version

    def take(self, network: nn.Module) -> bool:
        """Copy newer published weights into `network`; False where there are none, or where the
        learner began another copy meanwhile (the caller keeps its weights and tries again)."""
        version = self.published
        if version == self.taken:
            return False
        if self.staging is None:
            self.staging = np.empty_like(self.flat)
        self.staging[:] = self.flat
        if self.versions[0] != version:
            return False
        read_weights(self.staging, network)
        self.versions[2] = version
        return True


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


class SharedStreams:
    """Named random generators' states in shared memory, written by the collector (`write`) for the
    learner's checkpoint (`generators`)."""

    def __init__(self, *names: str):
        self.names = names
        self.words = shared_zeros((len(names), 6), np.uint64)

    def write(self, generators: dict[str, np.random.Generator]) -> None:
        for name, words in zip(self.names, self.words):
            rng_to_words(generators[name], words)

    def generators(self) -> dict[str, np.random.Generator]:
        """Generators in the states written last."""
        generators = {name: np.random.default_rng() for name in self.names}
        for generator, words in zip(generators.values(), self.words):
            generator.bit_generator.state = rng_state_from_words(words)
        return generators


class SharedCounters:
    """Named integers in shared memory: `counters["global_step"]`."""

    def __init__(self, **initial: int):
        self.names = tuple(initial)
        self.values = shared_zeros(len(self.names), np.int64)
        self.values[:] = list(initial.values())

    def __getitem__(self, name: str) -> int:
        return int(self.values[self.names.index(name)])

    def __setitem__(self, name: str, value: int) -> None:
        self.values[self.names.index(name)] = value


class SharedEpisodes(RunningEpisodes):
    """Episodes that the collector finishes, handed to the learner through a ring in shared memory.
    `finished` counts every episode of the run (a resumed run's included); the collector waits
    while the learner is `capacity` episodes behind (`full`)."""

    def __init__(self, num_envs: int, finished: int = 0, capacity: int = 4096):
        super().__init__(num_envs)
        self.capacity = capacity
        self.returns, self.ended_at = shared_zeros(capacity, np.float64), shared_zeros(capacity, np.float64)
        self.lengths, self.steps = shared_zeros(capacity, np.int64), shared_zeros(capacity, np.int64)
        self.counts = shared_zeros(2, np.int64)  # finished, and handed to the learner's log
        self.counts[:] = finished

    @property
    def finished(self) -> int:
        return int(self.counts[0])

    def full(self) -> bool:
        return self.counts[0] - self.counts[1] >= self.capacity

    def record(self, ret: float, length: int, global_step: int, ended_at: float) -> None:
        """In the collector: one finished episode into the ring (the slot before the count)."""
        slot = self.finished % self.capacity
        self.returns[slot], self.lengths[slot], self.steps[slot], self.ended_at[slot] = ret, length, global_step, ended_at
        self.counts[0] += 1

    def drain(self, episodes: Episodes):
        """In the learner: record each episode the collector finished since the last call into
        `episodes`, in order, and yield its global step."""
        while self.counts[1] < self.counts[0]:
            slot = int(self.counts[1]) % self.capacity
            episodes.record(float(self.returns[slot]), int(self.lengths[slot]), int(self.steps[slot]),
                            float(self.ended_at[slot]))
            self.counts[1] += 1
            yield int(self.steps[slot])


class WorkerFailed(RuntimeError):
    """The second process died or raised; the message says how."""


class Control:
    """Flags the learner and the second process share: stop, pause (the learner asks the collector
    to wait, for a checkpoint), paused (it waits), done (it has ended, its last state written)."""

    def __init__(self):
        flags = shared_zeros(4, np.int8)
        self.stop, self.pause, self.paused, self.done = (flags[i:i + 1] for i in range(4))

    def wait_while(self, busy) -> None:
        """In the collector: wait while `busy()` holds, unless the learner asks it to stop or pause."""
        while busy() and not (self.stop[0] or self.pause[0]):
            time.sleep(0.0001)

    def hold(self) -> None:
        """In the collector: say it waits, and wait until the learner resumes or stops it."""
        self.paused[0] = 1
        while self.pause[0] and not self.stop[0]:
            time.sleep(0.0001)
        self.paused[0] = 0


class Worker:
    """--pipeline's second process, `target(connection, control, *args)`. It is forked, so the
    shared memory mapped before and the objects it is given pass by inheritance, and only small
    messages cross its pipe; it ignores Ctrl-C, which the learner handles for both; the kernel
    kills it when the learner dies; an exception it raises reaches the learner as one line."""

    def __init__(self, name: str, target, *args):
        self.name, self.control = name, Control()
        context = multiprocessing.get_context("fork")
        self.connection, child_end = context.Pipe()
        self.process = context.Process(target=run_worker, name=name,
                                       args=(target, child_end, self.control, os.getpid(), args))
        self.process.start()
        child_end.close()

    def send(self, message: tuple) -> None:
        try:
            self.connection.send(message)
        except OSError:
            raise self.died() from None

    def receive(self) -> tuple:
        """The next message, or WorkerFailed where the process reported an error or died."""
        # a dead process closes its end of the pipe, but envs it forked may hold a copy open
        while not self.connection.poll(1.0):
            if not self.process.is_alive():
                break
        try:
            message = self.connection.recv()
        except (EOFError, OSError):
            raise self.died() from None
        if message[0] == "error":
            raise self.failed(message)
        return message

    def check(self) -> None:
        """Raise WorkerFailed if the process has reported an error, or died before it was done."""
        if self.connection.poll():
            try:
                message = self.connection.recv()
            except (EOFError, OSError):
                message = None
            if message is not None:
                raise self.failed(message)
        if not self.process.is_alive() and not self.control.done[0]:
            raise self.died()

    def pause(self) -> None:
        """Have the process wait at its next safe point (see `Control.hold`); return once it waits
        or has ended."""
        self.control.pause[0] = 1
        while not self.control.paused[0] and not self.control.done[0]:
            self.check()
            time.sleep(0.0001)

    def resume(self) -> None:
        self.control.pause[0] = 0

    def failed(self, message: tuple) -> WorkerFailed:
        return WorkerFailed(f"the {self.name} process failed: {message[1]}")

    def died(self) -> WorkerFailed:
        """How the process ended: an error it reported before it exited, or its exit code."""
        try:
            if self.connection.poll() and (message := self.connection.recv())[0] == "error":
                return self.failed(message)
        except (EOFError, OSError):
            pass
        self.process.join(5)
        return WorkerFailed(f"the {self.name} process died (exit code {self.process.exitcode})")

    def close(self, last_message: tuple | None = None, timeout: float = 30) -> None:
        """Stop the process (the stop flag, then `last_message` if any), wait for it to end, and kill it
        if it does not within `timeout` seconds."""
        self.control.stop[0] = 1
        if last_message is not None:
            try:
                self.connection.send(last_message)
            except OSError:  # it is gone
                pass
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


def die_with_parent(parent_pid: int, name: str) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux's PR_SET_PDEATHSIG), and name it
    (PR_SET_NAME: `top`, `ps -o comm` and benchmarks/throughput.py's breakdown tell it from the learner)."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
        prctl(1, signal.SIGKILL)
        prctl(15, ctypes.c_char_p(name.encode()[:15]))
    except (OSError, AttributeError):  # no prctl: the pipe's end still stops the process
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def run_worker(target, connection, control: Control, parent_pid: int, args: tuple) -> None:
    """The second process's life around its target: it dies with the learner, leaves Ctrl-C and SIGTERM
    to it, reports an exception in one line, and says when it is done."""
    die_with_parent(parent_pid, multiprocessing.current_process().name)
    for signum in (signal.SIGINT, signal.SIGTERM):  # the learner's to handle, for both (and the envs forked here)
        signal.signal(signum, signal.SIG_IGN)
    try:
        target(connection, control, *args)
    except (EOFError, OSError):  # the learner is gone
        pass
    except Exception as error:  # an env that raised: the learner reports it and stops
        try:
            connection.send(("error", f"{type(error).__name__}: {error}"))
        except OSError:
            pass
    finally:
        control.done[0] = 1


class ReplayShared:
    """DDQN's --pipeline: a collector process steps the envs into the replay memory, shared with the
    learner; each waits when it runs ahead, the learner when it took the gradient steps due, the collector
    when more than a vector step's worth are due. They also share the counters that make stored
    transitions visible, the weights, the episodes, the collector's seconds, and its checkpoint state
    (its random `streams`, by name, and which envs autoreset next)."""

    def __init__(self, num_envs: int, network: nn.Module, rb, restored: dict | None, streams: tuple[str, ...]):
        restored = restored or {"global_step": 0, "gradient_steps": 0, "episodes": {"returns": []}}
        self.counters = SharedCounters(global_step=restored["global_step"], learning_from=restored.get("learning_from", -1),
                                       buffer_pos=rb.pos, buffer_size=rb.size, gradient_steps=restored["gradient_steps"])
        self.weights = SharedWeights(network, restored["gradient_steps"])
        self.episodes = SharedEpisodes(num_envs, finished=len(restored["episodes"]["returns"]))
        self.phase_seconds = shared_zeros(2, np.float64)  # the collector's, in the env and in acting
        self.streams, self.autoreset = SharedStreams(*streams), shared_zeros(num_envs, bool)

    def write_acting(self, streams: dict[str, np.random.Generator], autoreset: np.ndarray) -> None:
        """In the collector: what only it knows, for the learner's checkpoint."""
        self.streams.write(streams)
        self.autoreset[:] = autoreset
