"""Tests of cleanrl_style/plumbing/episodes.py: episodes counted over vector steps with gymnasium's
autoreset steps left out, an episode budget, rollouts, the TensorBoard log and a checkpoint's state."""

import os
import signal

import numpy as np
import pytest
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing.episodes import Episodes, RunningEpisodes
from helpers import read_events

F, T = False, True


class Recorded(RunningEpisodes):
    def __init__(self, num_envs):
        super().__init__(num_envs)
        self.ended = []

    def record(self, ret, length, global_step, ended_at):
        self.ended.append((ret, length, global_step, ended_at))


def test_autoreset_steps_add_nothing_and_each_env_counts_its_own_episode():
    episodes = Recorded(2)
    # env 0 ends at its 2nd step, autoresets at the 3rd (its reward there must not count), and goes on
    steps = [([1.0, 10.0], [T, T], [F, F]), ([2.0, 10.0], [T, T], [T, F]), ([99.0, 10.0], [F, T], [F, T]),
             ([3.0, 99.0], [T, F], [F, F]), ([4.0, 5.0], [T, T], [T, F])]
    for i, (rewards, real, dones) in enumerate(steps):
        episodes.add_step(np.array(rewards), np.array(real), np.array(dones), global_step=10 * i, ended_at=float(i))
    assert episodes.ended == [(3.0, 2, 10, 1.0), (30.0, 3, 20, 2.0), (7.0, 2, 40, 4.0)]
    np.testing.assert_array_equal(episodes.running_returns, [0.0, 5.0])  # env 1's autoreset step (99) left out
    np.testing.assert_array_equal(episodes.running_lengths, [0, 1])


def test_an_episode_budget_records_only_the_episodes_it_allows():
    episodes = Recorded(3)
    ended = episodes.add_step(np.ones(3), np.ones(3, bool), np.ones(3, bool), global_step=3, limit=2)
    assert ended == 2 and [e[0] for e in episodes.ended] == [1.0, 1.0]
    np.testing.assert_array_equal(episodes.running_returns, 0.0)  # every ended env starts afresh
    assert episodes.add_step(np.ones(3), np.ones(3, bool), np.zeros(3, bool), global_step=6) == 0


def test_a_rollout_counts_its_real_steps_and_logs_each_episode(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    episodes = Episodes(2, writer, start_time=100.0, by_episode=True)
    rewards = np.array([[1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [1.0, 1.0]])
    real = np.array([[T, T], [T, T], [F, T], [T, T]])
    dones = np.array([[F, F], [T, F], [F, F], [F, T]])
    ended_at = np.array([101.0, 102.0, 103.0, 104.0])
    assert episodes.add_rollout(rewards, real, dones, ended_at, global_step=50) == 57  # 7 real steps
    writer.close()
    assert (episodes.returns, episodes.steps, episodes.seconds) == ([2.0, 4.0], [54, 57], [2.0, 4.0])
    events = read_events(str(tmp_path))
    assert [(e.step, e.value) for e in events.Scalars("charts/episodic_return")] == [(54, 2.0), (57, 4.0)]
    assert [(e.step, e.value) for e in events.Scalars("charts/episodic_length")] == [(54, 2.0), (57, 4.0)]
    assert [(e.step, e.value) for e in events.Scalars("charts/episodic_return_by_episode")] == [(1, 2.0), (2, 4.0)]


def test_a_run_counting_steps_logs_no_episode_numbers(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    Episodes(1, writer, 0.0).record(1.0, 1, 1, 0.5)
    writer.close()
    assert "charts/episodic_return_by_episode" not in read_events(str(tmp_path)).Tags()["scalars"]


def test_the_finished_episodes_restore_from_a_checkpoint_and_the_running_ones_are_dropped(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    episodes = Episodes(1, writer, 0.0)
    for i in range(150):
        episodes.record(float(i), 1, i, float(i))
    episodes.add_step(np.array([7.0]), np.array([T]), np.array([F]), 151)
    again = Episodes(1, writer, 0.0)
    again.restore(episodes.state())
    writer.close()
    assert again.returns == episodes.returns and again.steps == episodes.steps and again.seconds == episodes.seconds
    assert again.recent_mean() == episodes.recent_mean() == np.mean(np.arange(50.0, 150.0))
    assert again.running_returns[0] == 0.0
    assert np.isnan(Episodes(1, writer, 0.0).recent_mean()) and Episodes(1, writer, 0.0).recent_mean(empty=0.0) == 0.0


def test_a_ctrl_c_while_an_episode_is_logged_waits_until_it_is_counted_and_logged():
    class InterruptingWriter:  # Ctrl-C arrives as the first scalar is written
        def __init__(self):
            self.tags = []

        def add_scalar(self, tag, value, step):
            if not self.tags:
                os.kill(os.getpid(), signal.SIGINT)
            self.tags.append(tag)

    writer = InterruptingWriter()
    episodes = Episodes(1, writer, start_time=0.0, by_episode=True)
    # Ctrl-C as an interactive shell delivers it, whatever this process inherited (a background job ignores it)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            episodes.record(1.5, 3, 3, 1.0)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # nothing left held
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert episodes.returns == [1.5] and episodes.steps == [3]
    assert writer.tags == ["charts/episodic_return", "charts/episodic_length", "charts/episodic_return_by_episode"]
