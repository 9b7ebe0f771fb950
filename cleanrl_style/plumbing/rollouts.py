"""Where a PPO script's rollouts come from: its own collector in the learner's process (the report's
order), or with --pipeline collector processes that fill one of two shared rollouts while the learner
updates on the other (with --num-collectors, each its share of the envs); and the checkpoint of a PPO
run between two updates.

A script gives `make_collector(agent, part)`, which builds its collector for a `Part` of the run (the
envs, its numpy policy of `agent`, the statistics that must see every step in order: it has
`collect(rollout, version, stop)`, `state()` (its running statistics as `name_mean`, `name_var` and
`name_count`, before its first rollout those it starts from, nothing observed yet), `set_statistics(state)`,
`policy.sync()` and `close(interrupted)`), and `make_rollout(alloc)`, which allocates its storage.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
from gymnasium.wrappers.utils import update_mean_var_count_from_moments

from cleanrl_style.plumbing.checkpoints import random_streams
from cleanrl_style.plumbing.processes import SharedWeights, Worker, read_weights, shared_zeros


class Part(NamedTuple):
    """What one collector steps: its flags (its envs' count, the seed of its first env), the checkpoint
    it goes on from (its own acting stream and autoresets), its acting seed, and its columns of a rollout."""
    args: object
    restored: dict | None
    acting_seed: np.random.SeedSequence
    envs: slice


def split_run(args, restored: dict | None, acting_seed: np.random.SeedSequence, count: int) -> list[Part]:
    """The run's envs in `count` consecutive parts: part c steps envs c*w .. (c+1)*w-1, seeded as one
    vector env seeds them (env i with seed + i), with the video (env 0) in part 0 and acting streams
    spawned from `acting_seed`; one part is the whole run, as it always was."""
    if count == 1:
        return [Part(args, restored, acting_seed, slice(0, args.num_envs))]
    width, parts = args.num_envs // count, []
    for c, seed in enumerate(acting_seed.spawn(count)):
        envs = slice(c * width, (c + 1) * width)
        part_restored = None
        if restored is not None:
            state = restored["collector"]
            part_restored = {**restored, "collector": {**state, "acting_rng": state["acting_rngs"][c],
                                                       "autoreset": list(state["autoreset"][envs])}}
        part_args = dataclasses.replace(args, num_envs=width, seed=args.seed + envs.start,
                                        capture_video=args.capture_video and c == 0)
        parts.append(Part(part_args, part_restored, seed, envs))
    return parts


def rollout_source(args, make_collector, make_rollout, agent: nn.Module, restored: dict | None,
                   acting_seed: np.random.SeedSequence):
    """Serial, or with --pipeline a Pipeline of --num-collectors processes (1 where a script has no such flag)."""
    parts = split_run(args, restored, acting_seed, getattr(args, "num_collectors", 1))
    return (Pipeline if args.pipeline else Serial)(make_collector, make_rollout, agent, parts, restored)


def columns(rollout, envs: slice):
    """Views of a rollout's columns `envs`: of each [steps, envs, ...] array, and of each [envs] one."""
    return dataclasses.replace(rollout, **{field.name: value[:, envs] if value.ndim > 1 else value[envs]
                                          for field in dataclasses.fields(rollout)
                                          for value in [getattr(rollout, field.name)]})


# Running statistics in a collector's state: `name_mean`, `name_var`, `name_count` (None without them).
MOMENTS = ("mean", "var", "count")


def statistics_names(state: dict) -> list[str]:
    return [key[:-len("_count")] for key, value in state.items() if key.endswith("_count") and value is not None]


def merge_statistics(base: dict, *increments: dict) -> dict:
    """`base`'s running statistics combined with each increment's in turn, by the parallel formula of
    Chan et al. that gymnasium's RunningMeanStd updates by: those of every value behind them all."""
    merged = {}
    for name in statistics_names(base):
        moments = tuple(np.asarray(base[f"{name}_{m}"], dtype=np.float64) for m in MOMENTS)
        for increment in increments:
            moments = update_mean_var_count_from_moments(*moments, *(increment[f"{name}_{m}"] for m in MOMENTS))
        merged.update({f"{name}_mean": np.asarray(moments[0]), f"{name}_var": np.asarray(moments[1]),
                       f"{name}_count": float(moments[2])})
    return merged


def statistics_increment(now: dict, before: dict) -> dict:
    """The statistics of the values that `now` holds beyond `before` (merge_statistics(before, increment)
    is `now`), by the same formula solved for the increment."""
    increment = {}
    for name in statistics_names(now):
        mean, var, count = (np.asarray(now[f"{name}_{m}"], dtype=np.float64) for m in MOMENTS)
        mean_0, var_0, count_0 = (np.asarray(before[f"{name}_{m}"], dtype=np.float64) for m in MOMENTS)
        added = float(count - count_0)
        if added <= 0:  # nothing new (a rollout stopped before its first step)
            increment.update({f"{name}_mean": np.zeros_like(mean), f"{name}_var": np.zeros_like(var),
                              f"{name}_count": 0.0})
            continue
        added_mean = (count * mean - count_0 * mean_0) / added
        added_var = (var * count - var_0 * count_0 - np.square(added_mean - mean_0) * count_0 * added / count) / added
        increment.update({f"{name}_mean": added_mean, f"{name}_var": np.maximum(added_var, 0.0),
                          f"{name}_count": added})
    return increment


class Serial:
    """The report's order, in one process: collect a rollout with the latest weights, then update."""

    def __init__(self, make_collector, make_rollout, agent: nn.Module, parts: list[Part], restored: dict | None = None):
        self.collector = make_collector(agent, parts[0])
        self.rollout, self.version = make_rollout(np.zeros), 0

    def next_rollout(self):
        return self.rollout, self.collector.collect(self.rollout, self.version)

    def publish(self, agent: nn.Module, version: int) -> None:
        self.collector.policy.sync()  # free on the CPU, where the numpy policy views the weights
        self.version = version

    def acting_weights(self) -> None:
        return None  # the next rollout acts with the learner's own weights

    def close(self, interrupted: bool) -> None:
        self.collector.close(interrupted)


class Pipeline:
    """--pipeline: a collector process fills one of two rollouts while the learner updates on the
    other. It starts rollout k+1 as soon as it hands over rollout k, acting with the weights of
    the update before: a lag of one update, which PPO's ratio against the stored log-probabilities
    of the acting policy corrects, as asynchronous PPO does (Sample Factory's APPO). The rollouts
    and the published weights lie in shared memory; the collector's report crosses the pipe.

    With several parts (--num-collectors), a collector process per part fills its columns of the
    rollouts, so that the envs step on every core while the learner updates; they meet once a
    rollout. Statistics that must see every step (the observation and reward normalisers) are
    merged exactly: each collector hands over with its rollout the statistics of its own steps
    since the last hand-over, the learner merges every collector's into those of all the rollouts
    read, and sends them back with the weights; a collector then goes on from them plus its own
    steps since (it sees the other collectors' steps one rollout late)."""

    def __init__(self, make_collector, make_rollout, agent: nn.Module, parts: list[Part], restored: dict | None = None):
        self.rollouts = [make_rollout(shared_zeros) for _ in range(2)]
        self.merges = len(parts) > 1
        self.statistics = None if restored is None else merge_statistics(restored["collector"])
        self.collectors = []
        for part in parts:
            weights = SharedWeights(agent)
            acting_agent = copy.deepcopy(agent).cpu()  # the collector never touches the learner's device
            if restored is not None:  # the checkpoint's next rollout acts with the weights of the update before
                weights.flat[:] = restored["acting_weights"].numpy()
                read_weights(weights.flat, acting_agent)
            rollouts = [columns(rollout, part.envs) for rollout in self.rollouts] if self.merges else self.rollouts
            self.collectors.append((Worker("collector", run_collector, make_collector, acting_agent, rollouts, weights,
                                           part, self.merges), weights))

    def next_rollout(self):
        handed = [worker.receive() for worker, _ in self.collectors]
        index, report = handed[0][1], handed[0][2]
        if not self.merges:
            return self.rollouts[index], report
        reports = [message[2] for message in handed]
        if self.statistics is None:  # a new run: the statistics the collectors started from
            self.statistics = merge_statistics(report["started_from"])
        self.statistics = merge_statistics(self.statistics, *(r["increment"] for r in reports))
        state = {**report["state"], **self.statistics, "acting_rngs": [r["state"]["acting_rng"] for r in reports]}
        return self.rollouts[index], {**report, "policy_version": min(r["policy_version"] for r in reports),
                                      "env_seconds": float(np.mean([r["env_seconds"] for r in reports])),
                                      "act_seconds": float(np.mean([r["act_seconds"] for r in reports])),
                                      "state": state}

    def publish(self, agent: nn.Module, version: int) -> None:
        """The weights after update `version`, for the next rollout: once the last is read, as it is refilled
        next (with several collectors, with the statistics of every rollout read)."""
        for worker, weights in self.collectors:
            weights.publish(agent, version)
            worker.send(("weights", version, self.statistics) if self.merges else ("weights", version))

    def acting_weights(self) -> torch.Tensor:
        """For a checkpoint: the weights the rollout in flight acts with (those of the update before)."""
        return torch.from_numpy(self.collectors[0][1].flat.copy())

    def close(self, interrupted: bool) -> None:
        for worker, _ in self.collectors:  # every rollout in flight ends at its next step
            worker.control.stop[0] = 1
        for worker, _ in self.collectors:
            worker.close(("stop", interrupted))


def run_collector(connection, control, make_collector, agent: nn.Module, rollouts: list, weights: SharedWeights,
                  part: Part, merges: bool = False) -> None:
    """A collector process: fill rollout k, wait for update k's weights (none before the first, unless resumed),
    take them, hand rollout k over, and go on with rollout k+1 in the other memory. Where its statistics are
    merged with other collectors', it hands over its own steps' with each rollout and goes on from the merged."""
    collector, interrupted = None, False
    try:
        collector = make_collector(agent, part)
        version, handed = (0, 0) if part.restored is None else (part.restored["updates"] - 1, 1)
        started_from = handed_at = collector.state() if merges else None
        while not control.stop[0]:
            report = collector.collect(rollouts[handed % 2], version, control.stop)
            increment = statistics_increment(report["state"], handed_at) if merges else None
            if handed > 0:  # the learner's update on the rollout before brings the weights that act next
                message = connection.recv()
                if message[0] == "stop":
                    interrupted = message[1]
                    break
                version = message[1]
                weights.take(agent)
                if merges:  # every collector's steps up to the rollout before, and this one's since
                    collector.set_statistics(merge_statistics(message[2], increment))
            if merges:
                handed_at = collector.state()
                report = {**report, "increment": increment, "started_from": started_from}
            connection.send(("rollout", handed % 2, report))
            handed += 1
    finally:
        if collector is not None:  # politely at the end (a video's last episode is written), abruptly on Ctrl-C
            collector.close(interrupted)


def checkpoint(run, global_step: int, updates: int, agent: nn.Module, optimizer: torch.optim.Optimizer, rollout,
               collected: dict, acting_weights: torch.Tensor | None, minibatch_rng: np.random.Generator) -> None:
    """All that a PPO loop needs to go on after this update: the agent, the optimizer, the weights that act
    next (--pipeline's, one update behind), the collector's state (`collected`: what it handed over with the
    rollout; with several collectors, each one's acting stream), which envs autoreset next, the streams."""
    collector_state = {name: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                       for name, value in collected["state"].items()}
    collector_state["autoreset"] = (rollout.terminations[-1] | rollout.truncations[-1]).tolist()
    run.checkpoint(global_step, updates=updates, agent=agent.state_dict(), optimizer=optimizer.state_dict(),
                   acting_weights=acting_weights, collector=collector_state,
                   random_streams=random_streams({"minibatch": minibatch_rng}))
