"""Where a PPO script's rollouts come from: its own collector in the learner's process (the report's
order), or with --pipeline a second process that fills one of two shared rollouts while the learner
updates on the other; and the checkpoint of a PPO run between two updates.

A script gives `make_collector(agent)`, which builds its collector (the envs, its numpy policy of
`agent`, the statistics that must see every step in order: it has `collect(rollout, version, stop)`,
`policy.sync()` and `close(interrupted)`), and `make_rollout(alloc)`, which allocates its storage.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn as nn

from cleanrl_style.plumbing.checkpoints import random_streams
from cleanrl_style.plumbing.processes import SharedWeights, Worker, read_weights, shared_zeros


class Serial:
    """The report's order, in one process: collect a rollout with the latest weights, then update."""

    def __init__(self, make_collector, make_rollout, agent: nn.Module, restored: dict | None = None):
        self.collector = make_collector(agent)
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
    and the published weights lie in shared memory; the collector's report crosses the pipe."""

    def __init__(self, make_collector, make_rollout, agent: nn.Module, restored: dict | None = None):
        self.rollouts = [make_rollout(shared_zeros) for _ in range(2)]
        self.weights = SharedWeights(agent)
        acting_agent = copy.deepcopy(agent).cpu()  # the collector never touches the learner's device
        if restored is not None:  # the checkpoint's next rollout acts with the weights of the update before
            self.weights.flat[:] = restored["acting_weights"].numpy()
            read_weights(self.weights.flat, acting_agent)
        self.worker = Worker("collector", run_collector, make_collector, acting_agent, self.rollouts, self.weights,
                             restored)

    def next_rollout(self):
        _, index, report = self.worker.receive()
        return self.rollouts[index], report

    def publish(self, agent: nn.Module, version: int) -> None:
        """The weights after update `version`, for the next rollout: once the last is read, as it is refilled next."""
        self.weights.publish(agent, version)
        self.worker.send(("weights", version))

    def acting_weights(self) -> torch.Tensor:
        """For a checkpoint: the weights the rollout in flight acts with (those of the update before)."""
        return torch.from_numpy(self.weights.flat.copy())

    def close(self, interrupted: bool) -> None:
        self.worker.close(("stop", interrupted))  # a rollout in flight ends at its next step


def run_collector(connection, control, make_collector, agent: nn.Module, rollouts: list, weights: SharedWeights,
                  restored: dict | None = None) -> None:
    """The collector process: fill rollout k, wait for update k's weights (none before the first, unless resumed),
    take them, hand rollout k over, and go on with rollout k+1 in the other memory."""
    collector, interrupted = None, False
    try:
        collector = make_collector(agent)
        version, handed = (0, 0) if restored is None else (restored["updates"] - 1, 1)
        while not control.stop[0]:
            report = collector.collect(rollouts[handed % 2], version, control.stop)
            if handed > 0:  # the learner's update on the rollout before brings the weights that act next
                message = connection.recv()
                if message[0] == "stop":
                    interrupted = message[1]
                    break
                version = message[1]
                weights.take(agent)
            connection.send(("rollout", handed % 2, report))
            handed += 1
    finally:
        if collector is not None:  # politely at the end (a video's last episode is written), abruptly on Ctrl-C
            collector.close(interrupted)


def checkpoint(run, global_step: int, updates: int, agent: nn.Module, optimizer: torch.optim.Optimizer, rollout,
               collected: dict, acting_weights: torch.Tensor | None, minibatch_rng: np.random.Generator) -> None:
    """All that a PPO loop needs to go on after this update: the agent, the optimizer, the weights that act
    next (--pipeline's, one update behind), the collector's state (`collected`: what it handed over with the
    rollout), which envs autoreset next, the streams."""
    collector_state = {name: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                       for name, value in collected["state"].items()}
    collector_state["autoreset"] = (rollout.terminations[-1] | rollout.truncations[-1]).tolist()
    run.checkpoint(global_step, updates=updates, agent=agent.state_dict(), optimizer=optimizer.state_dict(),
                   acting_weights=acting_weights, collector=collector_state,
                   random_streams=random_streams({"minibatch": minibatch_rng}))
