"""Tests of cleanrl_style/plumbing/envs.py: the vector env of each mode over a script's env
factory, EnvPool's adapter, the stand-in for the autoreset step after a resume, and closing."""

import os
import signal
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest

from cleanrl_style.plumbing import envs
from cleanrl_style.plumbing.processes import WorkerFailed
from helpers import FAILING_ENV_ID, assert_gone, register_test_envs


@dataclass
class Args:
    vector_mode: str
    env_id: str = "CartPole-v1"
    num_envs: int = 3
    seed: int = 1
    max_episode_steps: int = 20
    capture_video: bool = False


@dataclass
class PipelinedArgs(Args):
    pipeline: bool = False


def make_env(env_id, idx, max_episode_steps, capture_video, run_dir):
    return lambda: gym.make(env_id, max_episode_steps=max_episode_steps)


@pytest.mark.parametrize("mode", ["sync", "async", "split", "native", "envpool"])
def test_every_mode_gives_num_envs_envs_with_the_time_limit(mode):
    vector_env = envs.make_vector_env(Args(mode), make_env, "unused")
    try:
        obs, _ = vector_env.reset(seed=1)
        assert obs.shape == (3, 4) and vector_env.single_action_space.n == 2
        truncated = np.zeros(3, dtype=bool)
        for _ in range(20):  # CartPole's pole falls later than 20 steps under one fixed action only rarely
            _, _, terminated, truncations, _ = vector_env.step(np.zeros(3, dtype=np.int64))
            truncated |= truncations | terminated
        assert truncated.all()  # every env ended by its 20th step, by the time limit or the pole
    finally:
        envs.close_envs(vector_env, mode, interrupted=False)


@pytest.mark.parametrize("pipeline, threads", [(False, 0), (True, max(1, (os.cpu_count() or 2) - 1))])
def test_envpool_leaves_pipelines_learner_a_core(pipeline, threads):
    # 0 is EnvPool's own choice, a thread per core; beside a learner, one fewer
    vector_env = envs.make_vector_env(PipelinedArgs("envpool", pipeline=pipeline), make_env, "unused")
    assert vector_env.pool.config["num_threads"] == threads
    vector_env.close()


def test_sync_and_async_use_the_scripts_own_factory():
    made = []

    def factory(env_id, idx, max_episode_steps, capture_video, run_dir):
        made.append((env_id, idx, max_episode_steps, capture_video, run_dir))
        return make_env(env_id, idx, max_episode_steps, capture_video, run_dir)

    envs.make_vector_env(Args("sync", num_envs=2), factory, "RUN").close()
    assert made == [("CartPole-v1", 0, 20, False, "RUN"), ("CartPole-v1", 1, 20, False, "RUN")]


class Counted:
    """A vector env that counts its steps."""

    num_envs = 2

    def __init__(self):
        self.steps = 0

    def step(self, actions):
        self.steps += 1
        return np.full((2, 1), 7.0), np.ones(2), np.array([True, False]), np.zeros(2, bool), {}


def test_the_first_step_after_a_resume_stands_for_gymnasiums_autoreset():
    inner, reset_obs = Counted(), np.full((2, 1), 3.0)
    vector_env = envs.StandInAutoreset(inner, reset_obs)
    obs, rewards, terminations, truncations, _ = vector_env.step(np.zeros(2))
    assert inner.steps == 0  # the envs were not stepped
    np.testing.assert_array_equal(obs, reset_obs)
    assert not rewards.any() and not terminations.any() and not truncations.any()
    obs, rewards, terminations, _, _ = vector_env.step(np.zeros(2))
    assert inner.steps == 1 and obs[0, 0] == 7.0 and terminations[0]  # then the env itself answers
    assert vector_env.num_envs == 2


@pytest.mark.parametrize("interrupted", [True, False])
def test_async_envs_whose_workers_died_close_without_an_error_and_leave_no_process(interrupted):
    vector_env = envs.make_vector_env(Args("async", num_envs=2), make_env, "unused")
    vector_env.reset(seed=1)
    pids = {process.pid for process in vector_env.processes}
    for process in vector_env.processes:  # as a Ctrl-C or a SIGKILL of the group leaves them
        process.kill()
        process.join()
    envs.close_envs(vector_env, "async", interrupted)
    assert_gone(pids)


def test_an_error_closing_envs_otherwise_is_not_hidden():
    class Broken:
        unwrapped = None  # no workers to kill

        def close(self, **kwargs):
            raise RuntimeError("the video writer failed")

    with pytest.raises(RuntimeError, match="the video writer failed"):
        envs.close_envs(Broken(), "sync", interrupted=False)
    with pytest.raises(RuntimeError, match="the video writer failed"):  # async, but not a broken pipe
        envs.close_envs(Broken(), "async", interrupted=True)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "LunarLander-v3"])
@pytest.mark.slow
def test_split_envs_step_as_sync_envs_and_leave_no_helper(env_id):
    thunks = [lambda: gym.make(env_id) for _ in range(6)]
    sync, split = gym.vector.SyncVectorEnv(thunks), envs.SplitVectorEnv(thunks)
    helper = split.helper.process
    assert split.split == 3 and helper.is_alive() and helper.name == "env helper"
    np.testing.assert_array_equal(sync.reset(seed=5)[0], split.reset(seed=5)[0])
    rng, ended = np.random.default_rng(0), np.zeros(6, dtype=bool)
    for _ in range(300):
        actions = rng.integers(0, sync.single_action_space.n, size=6)
        expected = sync.step(actions)
        for a, b in zip(expected[:4], split.step(actions)[:4]):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == b.dtype
        ended |= expected[2] | expected[3]
    assert ended.all()  # every env, in both halves, went through an autoreset
    sync.close()
    split.close()
    assert not helper.is_alive() and helper.exitcode == 0


def test_split_is_a_vector_mode_of_two_processes_from_two_envs_on():
    one = envs.make_vector_env(Args("split", num_envs=1), make_env, "unused")
    assert isinstance(one, gym.vector.SyncVectorEnv)  # nothing to split
    one.close()
    two = envs.make_vector_env(Args("split", num_envs=2), make_env, "unused")
    assert isinstance(two, envs.SplitVectorEnv) and two.split == 1
    envs.close_envs(two, "split", interrupted=True)
    assert not two.helper.process.is_alive()


def test_the_helper_leaves_ctrl_c_and_sigterm_to_its_parent():
    split = envs.SplitVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(2)])
    try:
        split.reset(seed=0)
        for signum in (signal.SIGINT, signal.SIGTERM):  # a terminal's Ctrl-C reaches the whole process group
            os.kill(split.helper.process.pid, signum)
        time.sleep(0.2)
        assert split.step(np.zeros(2, dtype=np.int64))[0].shape == (2, 4)
    finally:
        split.close()


def test_a_helper_that_dies_stops_the_step_with_one_line():
    split = envs.SplitVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(2)])
    split.reset(seed=0)
    os.kill(split.helper.process.pid, signal.SIGKILL)
    split.helper.process.join()
    with pytest.raises(WorkerFailed, match=r"^the env helper process died \(exit code -9\)$"):
        split.step(np.zeros(2, dtype=np.int64))
    split.close()  # after the failure, closing is a no-op


def test_an_env_that_raises_in_the_helper_stops_the_step_with_its_error():
    register_test_envs()
    thunks = [lambda: gym.make("CartPole-v1"), lambda: gym.make(FAILING_ENV_ID)]
    split = envs.SplitVectorEnv(thunks)
    split.reset(seed=0)
    with pytest.raises(WorkerFailed, match="^the env helper process failed: RuntimeError: the simulator broke$"):
        for _ in range(100):  # FailingEnv raises at its 50th step
            split.step(np.zeros(2, dtype=np.int64))
    split.close()


def test_the_helper_dies_with_the_process_that_made_it():
    reader, writer = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child makes the split env, says its helper's pid, and waits to be killed
        os.close(reader)
        split = envs.SplitVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(2)])
        os.write(writer, str(split.helper.process.pid).encode())
        time.sleep(60)
        os._exit(0)
    os.close(writer)
    helper = int(os.read(reader, 32))
    os.close(reader)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    assert_gone({helper})
