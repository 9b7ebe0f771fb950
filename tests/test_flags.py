"""Every flag of every script is checked for its effect: FLAG_TESTS names, for each Args field, the
test that checks what it does, in each script that has it ("*": a run flag that plumbing handles
once for every script, tested there). A new field without an entry fails here until its test is
written and named; NO_EFFECT_TEST lists the fields that cannot have one, each with its reason."""

import ast
import dataclasses
import os

import pytest

from helpers import ROOT

SCRIPTS = ("ddqn", "ppo", "ppo_continuous")
SAME = {script: f"test_{script}.py::" for script in SCRIPTS}  # a test of the same name in each script's file


def each(name: str, scripts=SCRIPTS) -> dict[str, str]:
    """The test of this name in each script's own test file."""
    return {script: SAME[script] + name for script in scripts}


PPO = ("ppo", "ppo_continuous")
FLAG_TESTS = {
    # --- run flags (plumbing.cli.RunFlags)
    "exp_name": {"*": "test_ddqn.py::test_the_run_flags_take_effect"},  # the run folder's name
    "seed": each("test_same_seed_same_returns"),
    "torch_deterministic": {"*": "test_ddqn.py::test_the_run_flags_take_effect"},
    "torch_threads": {"*": "test_ddqn.py::test_the_run_flags_take_effect"},
    "cuda": {"*": "test_checks.py::test_cuda_without_a_gpu_is_one_line_and_exit_2"},  # and on a GPU, the test after it
    "compile": {"ddqn": "test_ddqn.py::test_the_compiled_gradient_step_is_the_eager_one",
                **each("test_the_compiled_update_is_the_eager_update", PPO)},
    "runs_dir": {"*": "test_training.py::test_a_run_makes_its_folder_and_seeds_everything"},
    "capture_video": each("test_capture_video_writes_the_first_envs_episodes"),
    "save_model": {"ddqn": "test_ddqn.py::test_saved_model_loads_and_evaluates",
                   **each("test_a_saved_model_evaluates_with_its_saved_statistics", PPO)},
    "eval_episodes": {"ddqn": "test_ddqn.py::test_evaluation_is_greedy_unless_asked_to_sample",
                      "ppo": "test_ppo.py::test_evaluation_is_greedy_unless_asked_to_sample",
                      "ppo_continuous": "test_ppo_continuous.py::test_evaluation_takes_the_gaussians_mean_unless_asked_to_sample"},
    "eval_stochastic": {"ddqn": "test_ddqn.py::test_eval_stochastic_explores_at_end_e",
                        "ppo": "test_ppo.py::test_evaluation_is_greedy_unless_asked_to_sample",
                        "ppo_continuous": "test_ppo_continuous.py::test_evaluation_takes_the_gaussians_mean_unless_asked_to_sample"},
    "load_model": {"ddqn": "test_ddqn.py::test_saved_model_loads_and_evaluates",
                   "ppo": "test_ppo.py::test_a_checkpoint_or_a_run_folder_evaluates_as_its_model",
                   "ppo_continuous": "test_ppo_continuous.py::test_a_saved_model_evaluates_with_its_saved_statistics"},
    "checkpoint_frequency": {"*": "test_training.py::test_checkpoints_fall_due_every_so_many_steps_and_at_the_end"},
    "resume": each("test_a_resumed_run_goes_on_as_the_uninterrupted_one"),
    "pause_at_step": {"*": "test_training.py::test_pause_at_step_makes_a_checkpoint_due_there_that_ends_the_loop_as_sigterm_does"},
    # --- the env and its stepping
    "env_id": {"ddqn": "test_ddqn.py::test_autoreset_boundaries_match_a_hand_count",
               "ppo": "test_ppo.py::test_autoreset_steps_are_no_transitions",
               "ppo_continuous": "test_ppo_continuous.py::test_short_run_writes_every_tag"},  # Pendulum's 200-step episodes
    "num_envs": each("test_cartpole_episodes_count_each_real_step_once", ("ddqn", "ppo"))
    | {"ppo_continuous": "test_ppo_continuous.py::test_short_run_writes_every_tag"},  # one episode per env
    "vector_mode": each("test_split_envs_give_the_run_of_sync_envs") | {"*": "test_envs.py::test_every_mode_gives_num_envs_envs_with_the_time_limit"},
    "pipeline": {"ddqn": "test_ddqn.py::test_pipelined_run_holds_the_replay_ratio_and_logs_every_tag",
                 **each("test_pipelined_run_logs_every_tag_and_lags_one_update", PPO)},
    "num_collectors": {"ppo": "test_ppo.py::test_several_collectors_step_their_envs_and_merge_their_statistics"},
    "max_episode_steps": {"ddqn": "test_ddqn.py::test_truncation_is_stored_as_not_terminal",
                          "ppo": "test_ppo.py::test_autoreset_steps_are_no_transitions",
                          "ppo_continuous": "test_ppo_continuous.py::test_short_run_writes_every_tag"},
    "total_timesteps": {"ddqn": "test_ddqn.py::test_total_timesteps_stops_before_total_episodes",
                        **each("test_sigterm_checkpoints_at_the_step_it_stopped_and_resumes_there", PPO)},
    "total_episodes": {"ddqn": "test_ddqn.py::test_total_timesteps_stops_before_total_episodes"},
    # --- DDQN
    "learning_rate": {"ddqn": "test_ddqn.py::test_the_learning_rate_and_the_width_take_effect"},
    "gamma": {"ddqn": "test_ddqn.py::test_gamma_discounts_the_bootstrapped_value_by_hand",
              "ppo": "test_ppo.py::test_returns_and_advantages_of_a_hand_built_rollout",
              "ppo_continuous": "test_ppo_continuous.py::test_returns_and_advantages_agree_with_ppo"},
    "hidden_size": {"ddqn": "test_ddqn.py::test_the_learning_rate_and_the_width_take_effect",
                    **each("test_the_critics_learning_rate_and_the_width_take_effect", PPO)},
    "buffer_size": {"ddqn": "test_ddqn.py::test_replay_buffer_wraps_around_oldest_first"},
    "batch_size": {"ddqn": "test_ddqn.py::test_replay_buffer_samples_only_stored_rows_whole"},
    "target_network_frequency": {"ddqn": "test_ddqn.py::test_the_target_network_is_synced_every_c_environment_steps"},
    "train_frequency": {"ddqn": "test_ddqn.py::test_pipelined_run_holds_the_replay_ratio_and_logs_every_tag"},
    "learning_starts": {"ddqn": "test_ddqn.py::test_learning_starts_after_learning_starts_steps"},
    "start_e": {"ddqn": "test_ddqn.py::test_epsilon_decays_once_per_episode_in_the_loop"},
    "end_e": {"ddqn": "test_ddqn.py::test_epsilon_decays_once_per_episode_in_the_loop"},
    "epsilon_decay": {"ddqn": "test_ddqn.py::test_epsilon_decays_once_per_episode_in_the_loop"},
    "double_q": {"ddqn": "test_ddqn.py::test_the_loop_takes_the_target_double_q_names"},
    "tau": {"ddqn": "test_ddqn.py::test_tau_moves_the_target_that_share_of_the_way_to_the_online_network"},
    "huber": {"ddqn": "test_ddqn.py::test_the_huber_loss_is_smooth_l1_of_the_td_errors_by_hand"},
    # --- PPO
    "update_timesteps": each("test_short_run_writes_every_tag", PPO),  # its updates counted
    "update_epochs": {"ppo": "test_ppo.py::test_an_update_takes_epochs_times_minibatches_steps_unless_the_kl_stops_it",
                      "ppo_continuous": "test_ppo_continuous.py::test_the_kl_bar_ends_an_update_after_the_epoch_that_crosses_it"},
    "num_minibatches": {"ppo": "test_ppo.py::test_an_update_takes_epochs_times_minibatches_steps_unless_the_kl_stops_it",
                        "ppo_continuous": "test_ppo_continuous.py::test_the_kl_bar_ends_an_update_after_the_epoch_that_crosses_it"},
    "actor_learning_rate": each("test_the_critics_learning_rate_and_the_width_take_effect", PPO),  # the actor's group
    "critic_learning_rate": each("test_the_critics_learning_rate_and_the_width_take_effect", PPO),
    "clip_coef": {"ppo": "test_ppo.py::test_clip_coef_bounds_the_ratio_in_the_surrogate_by_hand",
                  "ppo_continuous": "test_ppo_continuous.py::test_the_loss_weighs_its_terms_by_clip_coef_vf_coef_and_ent_coef"},
    "ent_coef": {"ppo": "test_ppo.py::test_the_loss_is_the_clipped_surrogate_plus_the_weighted_value_loss_minus_the_entropy",
                 "ppo_continuous": "test_ppo_continuous.py::test_the_loss_weighs_its_terms_by_clip_coef_vf_coef_and_ent_coef"},
    "vf_coef": {"ppo": "test_ppo.py::test_the_loss_is_the_clipped_surrogate_plus_the_weighted_value_loss_minus_the_entropy",
                "ppo_continuous": "test_ppo_continuous.py::test_the_loss_weighs_its_terms_by_clip_coef_vf_coef_and_ent_coef"},
    "gae_lambda": {"ppo": "test_ppo.py::test_gae_on_a_hand_built_rollout",
                   "ppo_continuous": "test_ppo_continuous.py::test_returns_and_advantages_agree_with_ppo"},
    "norm_adv": {"ppo": "test_ppo.py::test_advantages_are_normalised_per_minibatch_when_asked",
                 "ppo_continuous": "test_ppo_continuous.py::test_the_compiled_update_is_the_eager_update"},
    "bootstrap_truncated": {"ppo": "test_ppo.py::test_truncation_bootstraps_only_when_asked",
                            "ppo_continuous": "test_ppo_continuous.py::test_returns_and_advantages_agree_with_ppo"},
    "max_grad_norm": {"ddqn": "test_ddqn.py::test_the_gradient_clip_reaches_the_gradient_step",
                      "ppo": "test_ppo.py::test_the_gradient_is_clipped_to_max_grad_norm",
                      "ppo_continuous": "test_ppo_continuous.py::test_learned_std_and_the_other_flags_run"},
    "anneal_lr": {"ddqn": "test_ddqn.py::test_the_learning_rate_anneals_to_0_over_the_step_budget",
                  "ppo": "test_ppo.py::test_a_paused_run_resumes_as_the_uninterrupted_one",
                  "ppo_continuous": "test_ppo_continuous.py::test_learned_std_and_the_other_flags_run"},  # lr halves
    "target_kl": {"ppo": "test_ppo.py::test_an_update_takes_epochs_times_minibatches_steps_unless_the_kl_stops_it",
                  "ppo_continuous": "test_ppo_continuous.py::test_the_kl_bar_ends_an_update_after_the_epoch_that_crosses_it"},
    "norm_obs": {"ppo": "test_ppo.py::test_observations_are_normalised_by_their_running_statistics_and_clipped",
                 "ppo_continuous": "test_ppo_continuous.py::test_learned_std_and_the_other_flags_run"},  # its exact count
    "norm_reward": {"ppo": "test_ppo.py::test_beyond_the_report_flags_run",
                    "ppo_continuous": "test_ppo_continuous.py::test_reward_scaler_agrees_with_ppo"},
    # --- the Gaussian policy's std
    "action_std_init": {"ppo_continuous": "test_ppo_continuous.py::test_std_schedule_at_chosen_steps"},
    "action_std_decay_rate": {"ppo_continuous": "test_ppo_continuous.py::test_the_std_decays_by_its_rate_at_its_frequency_in_a_run"},
    "action_std_min": {"ppo_continuous": "test_ppo_continuous.py::test_std_schedule_at_chosen_steps"},
    "action_std_decay_freq": {"ppo_continuous": "test_ppo_continuous.py::test_short_run_writes_every_tag"},
    "learn_std": {"ppo_continuous": "test_ppo_continuous.py::test_learned_std_starts_at_its_init_and_gets_gradients"},
}
# fields no test can give an effect to: none so far (a field that only names or documents belongs here, with why)
NO_EFFECT_TEST: dict[str, str] = {}


def named_tests() -> set[str]:
    """Every 'file::test_name' of this folder."""
    found = set()
    folder = os.path.join(ROOT, "tests")
    for name in os.listdir(folder):
        if name.startswith("test_") and name.endswith(".py"):
            tree = ast.parse(open(os.path.join(folder, name)).read())
            found |= {f"{name}::{node.name}" for node in tree.body
                      if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")}
    return found


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_field_of_the_script_names_the_test_of_its_effect(script, request):
    fields = [field.name for field in dataclasses.fields(request.getfixturevalue(script).Args)]
    missing = [name for name in fields if name not in NO_EFFECT_TEST
               and script not in FLAG_TESTS.get(name, {}) and "*" not in FLAG_TESTS.get(name, {})]
    assert not missing, f"{script}.py: no test named for the effect of --{', --'.join(missing)} (tests/test_flags.py)"


def test_every_named_test_exists_and_every_entry_is_a_field():
    tests = named_tests()
    named = {test for entry in FLAG_TESTS.values() for test in entry.values()}
    assert named <= tests, sorted(named - tests)
    fields = {field.name for script in SCRIPTS
              for field in dataclasses.fields(__import__(f"cleanrl_style.{script}", fromlist=["Args"]).Args)}
    assert set(FLAG_TESTS) | set(NO_EFFECT_TEST) <= fields, sorted((set(FLAG_TESTS) | set(NO_EFFECT_TEST)) - fields)
    for name, entry in FLAG_TESTS.items():  # a script's own test sits in its own file
        for script, test in entry.items():
            assert script == "*" or test.startswith(f"test_{script}.py::"), (name, script, test)
