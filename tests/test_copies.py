"""The scripts are single files, so the code they share is written in each of them on purpose.
These copies must stay word for word the same: a fix made to one copy fails here until it is made
to all of them. (The maths that the PPO scripts share is also checked for equal outputs in
test_ppo_continuous.py.)"""

import inspect

import pytest

IN_ALL_THREE = ["Preset", "make_env", "make_vector_env", "EnvPoolVectorEnv", "best_recent_mean", "PhaseTimer",
                "close_envs", "run_summary", "mark_completed", "check_vector_mode", "shared_zeros", "write_weights",
                "read_weights", "die_with_parent", "CheckpointError", "Diverged", "read_file", "write_checkpoint",
                "read_checkpoint", "resumed_args", "random_streams", "restore_random_streams", "keep_events_until",
                "check_finite", "make_eval_env", "flag_value", "fail", "check_runs_dir", "check_memory", "write_hparams",
                "log_hparam_metrics", "rng_to_words", "rng_state_from_words"]
IN_BOTH_PPO = ["mlp", "numpy_layers", "numpy_mlp", "RunningMeanStd", "cut_value_weights", "discounted_returns",
               "gae_advantages", "normalize", "returns_and_advantages", "clipped_policy_loss", "explained_variance",
               "Episodes", "Progress", "named", "CollectorFailed", "run_collector", "save_checkpoint"]
CONSTANTS = ["CHECKPOINT", "RESUMABLE", "BY_EPISODE", "HPARAM_METRICS"]


@pytest.mark.parametrize("name", IN_ALL_THREE)
def test_copies_in_all_three_scripts_are_the_same(ddqn, ppo, ppo_continuous, name):
    assert inspect.getsource(getattr(ddqn, name)) == inspect.getsource(getattr(ppo, name))
    assert inspect.getsource(getattr(ppo, name)) == inspect.getsource(getattr(ppo_continuous, name))


@pytest.mark.parametrize("name", IN_BOTH_PPO)
def test_copies_in_the_two_ppo_scripts_are_the_same(ppo, ppo_continuous, name):
    assert inspect.getsource(getattr(ppo, name)) == inspect.getsource(getattr(ppo_continuous, name))


@pytest.mark.parametrize("name", CONSTANTS)
def test_shared_constants_are_the_same(ddqn, ppo, ppo_continuous, name):
    assert getattr(ddqn, name) == getattr(ppo, name) == getattr(ppo_continuous, name)
