"""Tests of cleanrl_style/plumbing/rollouts.py with a hand-built collector: the serial source fills
its one rollout with the latest weights; the pipelined one hands over rollouts filled in a second
process, in order, one update behind, and takes each update's weights; the checkpoint's fields.
(The scripts' own collectors are compared serial against pipelined in test_ppo*.py.)"""

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from cleanrl_style.plumbing.rollouts import Pipeline, Serial, checkpoint
from helpers import assert_gone, descendants


@dataclass
class Storage:
    obs: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray


def make_rollout(alloc):
    return Storage(alloc((4, 2), dtype=np.float32), alloc((4, 2), dtype=bool), alloc((4, 2), dtype=bool))


class Policy:
    def __init__(self, agent):
        self.agent, self.synced = agent, 0

    def sync(self):
        self.synced += 1


class CountingCollector:
    """Fills a rollout with the acting weight (the agent's one parameter) and a count of rollouts."""

    def __init__(self, agent):
        self.policy, self.filled, self.closed = Policy(agent), 0, None

    def collect(self, rollout, version, stop=None):
        self.filled += 1
        rollout.obs[:] = float(self.policy.agent.weight.detach()[0, 0])
        rollout.terminations[-1] = [True, False]
        return {"policy_version": version, "filled": self.filled, "state": {"mean": np.full(2, 0.5)}}

    def close(self, interrupted):
        self.closed = interrupted


def agent_with(value: float) -> nn.Linear:
    agent = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        agent.weight.fill_(value)
    return agent


def test_serial_collects_with_the_learners_weights_and_syncs_after_each_update():
    agent = agent_with(1.0)
    serial = Serial(CountingCollector, make_rollout, agent)
    rollout, report = serial.next_rollout()
    assert (rollout.obs == 1.0).all() and report["policy_version"] == 0 and serial.acting_weights() is None
    with torch.no_grad():
        agent.weight.fill_(2.0)
    serial.publish(agent, 1)
    rollout, report = serial.next_rollout()
    assert (rollout.obs == 2.0).all() and report["policy_version"] == 1 and serial.collector.policy.synced == 1
    serial.close(True)
    assert serial.collector.closed is True


def test_the_pipeline_hands_over_rollouts_one_update_behind_and_stops_its_process():
    agent = agent_with(1.0)
    pipeline = Pipeline(CountingCollector, make_rollout, agent)
    try:
        seen = []
        for update in range(1, 4):
            rollout, report = pipeline.next_rollout()
            seen.append((float(rollout.obs[0, 0]), report["policy_version"], report["filled"]))
            with torch.no_grad():
                agent.weight.fill_(1.0 + update)
            pipeline.publish(agent, update)
        # rollout k+1 was filled while update k ran: with the weights of update k-1
        assert seen == [(1.0, 0, 1), (1.0, 0, 2), (2.0, 1, 3)]
        np.testing.assert_array_equal(pipeline.acting_weights().numpy(), [4.0])
    finally:
        pipeline.close(False)
    assert_gone(descendants(os.getpid()))


def test_the_checkpoint_holds_what_the_loop_needs_to_go_on(tmp_path):
    written = {}

    class Run:
        def checkpoint(self, global_step, **fields):
            written.update(global_step=global_step, **fields)

    agent = agent_with(3.0)
    optimizer = torch.optim.Adam(agent.parameters())
    rollout = make_rollout(np.zeros)
    rollout.terminations[-1] = [True, False]
    rollout.truncations[-1] = [False, True]
    rng = np.random.default_rng(5)
    checkpoint(Run(), 96, 4, agent, optimizer, rollout, {"state": {"obs_mean": np.ones(2), "n": 3}}, None, rng)
    assert written["global_step"] == 96 and written["updates"] == 4 and written["acting_weights"] is None
    assert written["collector"]["autoreset"] == [True, True] and written["collector"]["n"] == 3
    torch.testing.assert_close(written["collector"]["obs_mean"], torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(written["agent"]["weight"], torch.tensor([[3.0]]))
    assert written["random_streams"]["minibatch"] == rng.bit_generator.state
