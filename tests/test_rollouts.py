"""Tests of cleanrl_style/plumbing/rollouts.py with a hand-built collector: the serial source fills
its one rollout with the latest weights; the pipelined one hands over rollouts filled in a second
process, in order, one update behind, and takes each update's weights; several collectors fill their
columns and their statistics merge into those of every value; the run's parts; the checkpoint's
fields. (The scripts' own collectors are compared serial against pipelined in test_ppo*.py.)"""

import dataclasses
import os
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn as nn
from gymnasium.wrappers.utils import RunningMeanStd

from cleanrl_style.plumbing.checkpoints import statistics_values
from cleanrl_style.plumbing.rollouts import (Part, Pipeline, Serial, checkpoint, columns, merge_statistics,
                                             split_run, statistics_increment)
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

    def __init__(self, agent, part=None):
        self.policy, self.filled, self.closed = Policy(agent), 0, None

    def collect(self, rollout, version, stop=None):
        self.filled += 1
        rollout.obs[:] = float(self.policy.agent.weight.detach()[0, 0])
        rollout.terminations[-1] = [True, False]
        return {"policy_version": version, "filled": self.filled, "state": {"mean": np.full(2, 0.5)}}

    def close(self, interrupted):
        self.closed = interrupted


WHOLE = Part(None, None, np.random.SeedSequence(0), slice(0, 2))


def agent_with(value: float) -> nn.Linear:
    agent = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        agent.weight.fill_(value)
    return agent


def test_serial_collects_with_the_learners_weights_and_syncs_after_each_update():
    agent = agent_with(1.0)
    serial = Serial(CountingCollector, make_rollout, agent, [WHOLE])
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
    pipeline = Pipeline(CountingCollector, make_rollout, agent, [WHOLE])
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


@dataclass
class Args:
    num_envs: int = 8
    seed: int = 3
    capture_video: bool = True


def test_a_run_splits_into_consecutive_envs_seeded_as_one_vector_env():
    whole, = split_run(Args(), None, np.random.SeedSequence(7), 1)
    assert whole.args == Args() and whole.envs == slice(0, 8) and whole.restored is None
    parts = split_run(Args(), None, np.random.SeedSequence(7), 2)
    assert [(p.envs, p.args.num_envs, p.args.seed, p.args.capture_video) for p in parts] == [
        (slice(0, 4), 4, 3, True), (slice(4, 8), 4, 7, False)]  # env i is seeded 3 + i in either part
    assert [p.acting_seed.spawn_key for p in parts] == [(0,), (1,)]
    restored = {"updates": 2, "collector": {"acting_rngs": ["a", "b"], "autoreset": [True] * 5 + [False] * 3, "n": 1}}
    parts = split_run(Args(), restored, np.random.SeedSequence(7), 2)
    assert [p.restored["collector"]["acting_rng"] for p in parts] == ["a", "b"]
    assert [p.restored["collector"]["autoreset"] for p in parts] == [[True] * 4, [True, False, False, False]]
    assert parts[1].restored["collector"]["n"] == 1 and parts[1].restored["updates"] == 2


def test_a_rollouts_columns_are_views_of_it():
    rollout = make_rollout(np.zeros)
    right = columns(rollout, slice(1, 2))
    right.obs[:] = 5.0
    right.terminations[2] = True
    np.testing.assert_array_equal(rollout.obs, [[0.0, 5.0]] * 4)
    assert rollout.terminations[2].tolist() == [False, True] and not rollout.terminations[[0, 1, 3]].any()


def statistics(values: np.ndarray) -> dict:
    """The values' own mean, variance and count, by numpy."""
    return {"obs_mean": values.mean(0), "obs_var": values.var(0), "obs_count": float(len(values))}


def test_statistics_merge_into_those_of_every_value_and_an_increment_is_what_was_added():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 3)) for n in (5, 40, 1, 300)]
    one = RunningMeanStd(shape=(3,))  # every batch in order, as one collector sees them
    for batch in batches:
        one.update(batch)
    fresh = statistics_values(RunningMeanStd(shape=(3,)), prefix="obs_")
    merged = merge_statistics(fresh, *(statistics(batch) for batch in batches))
    np.testing.assert_allclose(merged["obs_mean"], one.mean, rtol=1e-12)
    np.testing.assert_allclose(merged["obs_var"], one.var, rtol=1e-12)
    assert merged["obs_count"] == one.count == 346 + 1e-4
    # and by the direct formula: the pooled values' own mean and variance (the 1e-4 prior aside)
    pooled = np.concatenate(batches)
    np.testing.assert_allclose(merged["obs_mean"], pooled.mean(0), rtol=1e-5)
    np.testing.assert_allclose(merged["obs_var"], pooled.var(0), rtol=1e-5)
    before = merge_statistics(fresh, statistics(batches[0]))
    added = statistics_increment(merged, before)
    rest = np.concatenate(batches[1:])
    np.testing.assert_allclose(added["obs_mean"], rest.mean(0), rtol=1e-10)
    np.testing.assert_allclose(added["obs_var"], rest.var(0), rtol=1e-9)
    assert added["obs_count"] == pytest.approx(341)
    nothing = statistics_increment(before, before)
    assert nothing["obs_count"] == 0
    assert merge_statistics(before, nothing)["obs_mean"].tolist() == before["obs_mean"].tolist()
    assert merge_statistics({"obs_mean": None, "obs_var": None, "obs_count": None}) == {}  # no statistics: none merged


class StatisticsCollector:
    """Observes values known in advance, 3 a step per env: those of env i at step t of rollout k are
    100 k + 10 t + i, in a running statistic it normalises nothing by; hands over its state, and the
    statistics it began the rollout with (its last part's collector hands them over)."""

    def __init__(self, agent, part):
        self.part, self.rollouts, self.closed = part, 0, None
        self.rms = RunningMeanStd(shape=())
        self.policy = Policy(agent)

    def collect(self, rollout, version, stop=None):
        started = statistics_values(self.rms, prefix="x_")
        for t in range(len(rollout.obs)):
            values = np.arange(self.part.envs.start, self.part.envs.stop) + 100.0 * self.rollouts + 10.0 * t
            rollout.obs[t] = values
            self.rms.update(np.repeat(values, 3))
        self.rollouts += 1
        return {"policy_version": version, "env_seconds": 1.0, "act_seconds": 0.5, "state": self.state(),
                "started": started}

    def state(self):
        return {**statistics_values(self.rms, prefix="x_"), "acting_rng": self.part.envs.start}

    def set_statistics(self, state):
        self.rms.mean, self.rms.var, self.rms.count = state["x_mean"], state["x_var"], state["x_count"]

    def close(self, interrupted):
        pass


def test_several_collectors_fill_their_columns_and_merge_their_statistics_exactly():
    def rollout4(alloc):
        return Storage(alloc((4, 4), dtype=np.float32), alloc((4, 4), dtype=bool), alloc((4, 4), dtype=bool))

    parts = split_run(dataclasses.replace(Args(), num_envs=4), None, np.random.SeedSequence(0), 2)
    agent = agent_with(1.0)
    pipeline = Pipeline(StatisticsCollector, rollout4, agent, parts)
    def values(k, envs=slice(0, 4)):
        return (np.arange(4) + 100.0 * k + 10.0 * np.arange(4)[:, None])[:, envs]

    try:
        every = RunningMeanStd(shape=())  # every value of every env, in the order one collector would see them
        for k in range(4):
            rollout, report = pipeline.next_rollout()
            np.testing.assert_array_equal(rollout.obs, values(k))
            # the first part began rollout k from every value up to rollout k-2 and its own of rollout k-1
            began = RunningMeanStd(shape=())
            for earlier in range(k - 1):
                for row in values(earlier):
                    began.update(np.repeat(row, 3))
            if k > 0:
                for row in values(k - 1, parts[0].envs):
                    began.update(np.repeat(row, 3))
            started = report["started"]
            np.testing.assert_allclose([started["x_mean"], started["x_var"], started["x_count"]],
                                       [began.mean, began.var, began.count], rtol=1e-10)
            for row in values(k):
                every.update(np.repeat(row, 3))
            state = report["state"]
            np.testing.assert_allclose([state["x_mean"], state["x_var"]], [every.mean, every.var], rtol=1e-10)
            assert state["x_count"] == pytest.approx(every.count, rel=1e-12) and state["acting_rngs"] == [0, 2]
            assert (report["env_seconds"], report["act_seconds"], report["policy_version"]) == (1.0, 0.5, max(k - 1, 0))
            pipeline.publish(agent, k + 1)
    finally:
        pipeline.close(False)
    assert_gone(descendants(os.getpid()))
