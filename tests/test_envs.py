"""Tests of cleanrl_style/plumbing/envs.py: the vector env of each mode over a script's env
factory, EnvPool's adapter, the stand-in for the autoreset step after a resume, and closing."""

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest

from cleanrl_style.plumbing import envs


@dataclass
class Args:
    vector_mode: str
    env_id: str = "CartPole-v1"
    num_envs: int = 3
    seed: int = 1
    max_episode_steps: int = 20
    capture_video: bool = False


def make_env(env_id, idx, max_episode_steps, capture_video, run_dir):
    return lambda: gym.make(env_id, max_episode_steps=max_episode_steps)


@pytest.mark.parametrize("mode", ["sync", "async", "native", "envpool"])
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


def test_closing_envs_that_cannot_close_politely_raises_nothing():
    class Broken:
        def close(self, **kwargs):
            raise RuntimeError("its workers died")

    envs.close_envs(Broken(), "async", interrupted=True)
    envs.close_envs(Broken(), "sync", interrupted=False)
