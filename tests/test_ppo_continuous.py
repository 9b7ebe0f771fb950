"""Tests of cleanrl_style/ppo_continuous.py: the std schedule, the Gaussian, presets, bad input
and short runs. The returns, advantages and loss are the same functions as in ppo.py, checked
in test_ppo.py; here they are checked to agree."""

import copy
import dataclasses
import functools
import json
import os

import numpy as np
import pytest
import torch

from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing.checkpoints import read_checkpoint
from cleanrl_style.plumbing.evaluation import EVAL_SEED_OFFSET, evaluate
from cleanrl_style.plumbing.gradients import GradientStep
from helpers import (COMMON_BAD_INPUTS, CONTINUOUS_CHOICE_ENV_ID, FAILING_CONTINUOUS_ENV_ID,
                     assert_a_bad_checkpoint_falls_back_or_is_refused, assert_a_killed_learner_takes_its_workers,
                     assert_a_killed_run_resumes, assert_a_killed_worker_stops_the_run, assert_a_raising_env_stops_the_run,
                     assert_a_terminated_run_resumes_where_it_stopped, shared_memory_entries,
                     assert_resume_goes_on_as_the_uninterrupted_run, assert_cli_error, assert_gone, assert_marked_completed, assert_pipeline_hands_over_serial_rollouts,
                     assert_presets_are_valid, assert_seed_determines_run, assert_split_runs_as_sync, assert_time_shares, descendants,
                     cli_args, hand_built_rollout, interrupt_run, read_events, scalar_tags, text_tags)

TAGS = {
    "charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/actor_learning_rate",
    "charts/action_std", "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
    "losses/clipfrac", "losses/explained_variance", "charts/time_env", "charts/time_act", "charts/time_update",
}


@pytest.mark.parametrize("step, std", [(0, 0.6), (249_999, 0.6), (250_000, 0.55), (500_000, 0.5),
                                       (2_250_000, 0.15), (2_500_000, 0.1), (3_000_000, 0.1)])
def test_std_schedule_at_chosen_steps(ppo_continuous, step, std):
    assert ppo_continuous.action_std_at(step, 0.6, 0.05, 0.1, 250_000) == std


def test_gaussian_log_prob_and_entropy_match_torch(ppo_continuous):
    agent = ppo_continuous.Agent(3, 2, 8, learn_std=False, action_std_init=0.6)
    obs, actions = torch.randn(5, 3), torch.randn(5, 2)
    logprobs, entropy, _ = agent.policy_and_value(obs, actions, 0.4)
    reference = torch.distributions.Normal(agent.actor(obs), 0.4)
    torch.testing.assert_close(logprobs, reference.log_prob(actions).sum(-1))
    torch.testing.assert_close(entropy, reference.entropy().sum(-1))


@pytest.mark.parametrize("learn_std", [False, True])
def test_numpy_policy_matches_the_torch_agent(ppo_continuous, learn_std):
    torch.manual_seed(0)
    agent = ppo_continuous.Agent(3, 2, 8, learn_std=learn_std, action_std_init=0.5)
    policy = ppo_continuous.NumpyPolicy(agent, seed=0)
    obs = np.random.default_rng(1).normal(size=(4000, 3)).astype(np.float32)
    actions, logprobs, values = policy.act(obs, 0.3)
    torch_logprobs, _, torch_values = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions), 0.3)
    np.testing.assert_allclose(logprobs, torch_logprobs.detach().numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(values, torch_values.detach().numpy(), rtol=1e-5, atol=1e-6)
    noise = (actions - agent.actor(torch.from_numpy(obs)).detach().numpy()) / (0.5 if learn_std else 0.3)
    assert abs(noise.mean()) < 0.05 and abs(noise.std() - 1) < 0.05  # 8000 draws: 4 standard errors


def test_learned_std_starts_at_its_init_and_gets_gradients(ppo_continuous):
    agent = ppo_continuous.Agent(3, 2, 8, learn_std=True, action_std_init=0.5)
    torch.testing.assert_close(agent.std(0.123), torch.full((2,), 0.5))
    logprobs, entropy, _ = agent.policy_and_value(torch.randn(4, 3), torch.randn(4, 2), 0.123)
    (logprobs.sum() + entropy.sum()).backward()
    assert agent.log_std.grad is not None and agent.log_std.grad.abs().sum() > 0


def test_the_loss_weighs_its_terms_by_clip_coef_vf_coef_and_ent_coef(ppo_continuous):
    # one minibatch by hand with torch.distributions (independent of the script's Gaussian): old
    # log-probabilities about 0.3 from the agent's, so that each clip coefficient clips other rows
    torch.manual_seed(0)
    agent = ppo_continuous.Agent(3, 2, 8, False, 0.5)
    generator = torch.Generator().manual_seed(1)
    obs, actions = torch.randn(64, 3, generator=generator), torch.randn(64, 2, generator=generator)
    advantages, returns = torch.randn(64, generator=generator), torch.randn(64, generator=generator)
    with torch.no_grad():
        policy = torch.distributions.Normal(agent.actor(obs), 0.4)
        logprobs = policy.log_prob(actions).sum(-1)
        old_logprobs = logprobs + 0.3 * torch.randn(64, generator=generator)
        ratio = (logprobs - old_logprobs).exp()
        entropy = policy.entropy().sum(-1).mean()
        mse = ((agent.critic(obs)[:, 0] - returns) ** 2).mean()
    losses = set()
    for clip_coef, vf_coef, ent_coef in [(0.1, 0.5, 0.0), (0.3, 0.5, 0.0), (0.2, 2.0, 0.0), (0.2, 0.5, 0.5)]:
        args = dataclasses.replace(ppo_continuous.Args(), clip_coef=clip_coef, vf_coef=vf_coef, ent_coef=ent_coef,
                                   norm_adv=False)
        loss, stats = ppo_continuous.ppo_loss(agent, args, obs, actions, old_logprobs, advantages, returns, 0.4)
        surrogate = -torch.min(ratio * advantages, ratio.clamp(1 - clip_coef, 1 + clip_coef) * advantages).mean()
        assert loss.item() == pytest.approx((surrogate + vf_coef * mse - ent_coef * entropy).item(), rel=1e-5)
        assert stats["clipfrac"].item() == pytest.approx(((ratio - 1).abs() > clip_coef).float().mean().item())
        losses.add(round(loss.item(), 6))
    assert len(losses) == 4  # each coefficient moved the loss


def test_the_std_decays_by_its_rate_at_its_frequency_in_a_run(ppo_continuous, tmp_path):
    for rate, stds in (("0.05", [0.6, 0.55]), ("0.2", [0.6, 0.4])):
        summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path / rate, "--action-std-decay-rate", rate))
        logged = [event.value for event in read_events(summary["run_dir"]).Scalars("charts/action_std")]
        assert logged == pytest.approx(stds)  # the std at the end of each 400-step rollout


def test_the_critics_learning_rate_and_the_width_take_effect(ppo_continuous, tmp_path):
    summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--critic-learning-rate", "0.002",
                                                "--hidden-size", "16"))
    agent = summary["objects"]["agent"]
    widths = lambda network: [m.out_features for m in network.modules() if isinstance(m, torch.nn.Linear)]  # noqa: E731
    assert widths(agent.critic) == [16, 16, 1] and widths(agent.actor) == [16, 16, 1]  # Pendulum: one action
    state, _ = read_checkpoint(summary["run_dir"], "ppo_continuous.py")
    assert [group["lr"] for group in state["optimizer"]["param_groups"]] == [3e-4, 0.002]


@pytest.mark.parametrize("target_kl, steps", [(None, 12), (1e-12, 4)])
def test_the_kl_bar_ends_an_update_after_the_epoch_that_crosses_it(ppo_continuous, target_kl, steps):
    # 3 epochs x 4 minibatches: 12 Adam steps, or 4 when no step stays under the bar
    torch.manual_seed(0)
    agent = ppo_continuous.Agent(3, 2, 8, False, 0.5)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-2)
    args = dataclasses.replace(ppo_continuous.Args(), update_epochs=3, num_minibatches=4, target_kl=target_kl)
    generator = torch.Generator().manual_seed(0)
    obs, actions = torch.randn(16, 3, generator=generator), torch.randn(16, 2, generator=generator)
    with torch.no_grad():
        logprobs, _, _ = agent.policy_and_value(obs, actions, 0.5)
    step = GradientStep(functools.partial(ppo_continuous.ppo_loss, agent, args), agent, optimizer, args.max_grad_norm,
                        compile=False, dynamic_batch=True)
    ppo_continuous.update_agent(step, (obs, actions, logprobs, torch.randn(16, generator=generator),
                                       torch.randn(16, generator=generator)), args, np.random.default_rng(0), 0.5)
    assert int(next(iter(optimizer.state.values()))["step"]) == steps


def test_reward_scaler_divides_by_the_std_of_discounted_returns(ppo_continuous):
    scaler = ppo_continuous.RewardScaler(num_envs=1, gamma=0.5)
    real, running = np.array([True]), np.array([False])
    scaled = [scaler.scale(np.array([1.0]), real, running)[0] for _ in range(3)]
    # discounted returns so far: 1, 1.5, 1.75; the running variance weighs its prior by 1e-4 only
    assert scaled[2] == pytest.approx(1.0 / np.std([1.0, 1.5, 1.75]), rel=1e-3)
    scaler.scale(np.array([5.0]), np.array([False]), running)  # an autoreset step changes nothing
    assert scaler.discounted[0] == 1.75 and scaler.return_rms.count == pytest.approx(3 + 1e-4)
    scaler.scale(np.array([1.0]), real, np.array([True]))  # an episode's end restarts its return
    assert scaler.discounted[0] == 0.0


def test_reward_scaler_clips_to_ten(ppo_continuous):
    scaler = ppo_continuous.RewardScaler(num_envs=2, gamma=0.99)
    both = np.array([True, True])
    for _ in range(5000):  # enough history that one large reward cannot move the std much
        scaler.scale(np.array([0.01, -0.01]), both, np.array([False, False]))
    assert list(scaler.scale(np.array([-100.0, 100.0]), both, np.array([False, False]))) == [-10.0, 10.0]


def test_reward_scaler_agrees_with_ppo(ppo, ppo_continuous):
    rng = np.random.default_rng(0)
    scalers = ppo.RewardScaler(3, 0.9), ppo_continuous.RewardScaler(3, 0.9)
    for _ in range(20):
        rewards, real, dones = rng.normal(size=3), rng.random(3) < 0.9, rng.random(3) < 0.1
        first, second = (scaler.scale(rewards, real, dones) for scaler in scalers)
        np.testing.assert_array_equal(first, second)


def test_returns_functions_agree_with_ppo(ppo, ppo_continuous):
    rng = np.random.default_rng(0)
    rewards, values, next_values = rng.normal(size=(3, 10, 2))
    terminations, truncations = rng.random((2, 10, 2)) < 0.2
    for bootstrap in (False, True):
        np.testing.assert_array_equal(
            ppo.discounted_returns(rewards, terminations, truncations, next_values, 0.9, bootstrap),
            ppo_continuous.discounted_returns(rewards, terminations, truncations, next_values, 0.9, bootstrap))
        np.testing.assert_array_equal(
            ppo.gae_advantages(rewards, values, terminations, truncations, next_values, 0.9, 0.8, bootstrap),
            ppo_continuous.gae_advantages(rewards, values, terminations, truncations, next_values, 0.9, 0.8, bootstrap))


@pytest.mark.parametrize("gae_lambda", [None, 0.8])
def test_returns_and_advantages_agree_with_ppo(ppo, ppo_continuous, gae_lambda):
    fields = dict(gamma=0.9, gae_lambda=gae_lambda, bootstrap_truncated=gae_lambda is not None)
    last_values = np.array([4.0])
    discrete = ppo.returns_and_advantages(hand_built_rollout(ppo), last_values,
                                          dataclasses.replace(ppo.Args(), **fields))
    continuous = ppo_continuous.returns_and_advantages(hand_built_rollout(ppo_continuous, 2), last_values,
                                                       dataclasses.replace(ppo_continuous.Args(), **fields))
    for a, b in zip(discrete, continuous):
        np.testing.assert_array_equal(a, b)


BIPEDALWALKER = dict(env_id="BipedalWalker-v3", update_epochs=80, update_timesteps=6000, max_episode_steps=1500,
                     total_timesteps=3_000_000, action_std_init=0.6, action_std_decay_rate=0.05, action_std_min=0.1,
                     action_std_decay_freq=250_000, clip_coef=0.2, gamma=0.99, actor_learning_rate=3e-4,
                     critic_learning_rate=1e-3, num_envs=1, num_minibatches=1, ent_coef=0.01, vf_coef=0.5,
                     hidden_size=64, gae_lambda=None, norm_adv=False, bootstrap_truncated=False, max_grad_norm=None,
                     anneal_lr=False, target_kl=None, norm_obs=False, norm_reward=False, learn_std=False, pipeline=False)
REPORT_PRESETS = {
    "bipedalwalker": BIPEDALWALKER,
    "bipedalwalker-epochs-10": {**BIPEDALWALKER, "update_epochs": 10},
    "bipedalwalker-update-1500": {**BIPEDALWALKER, "update_timesteps": 1500},
    "bipedalwalker-update-30000": {**BIPEDALWALKER, "update_timesteps": 30_000},
    "bipedalwalker-actor-lr-3e-3": {**BIPEDALWALKER, "actor_learning_rate": 3e-3},
}


@pytest.mark.parametrize("preset", sorted(REPORT_PRESETS))
def test_report_presets_parse_to_the_reports_values(ppo_continuous, preset):
    args = cli_args(ppo_continuous, [preset])
    assert {name: getattr(args, name) for name in REPORT_PRESETS[preset]} == REPORT_PRESETS[preset]


def test_every_preset_is_known_and_valid(ppo_continuous):
    assert set(ppo_continuous.PRESETS) == set(REPORT_PRESETS) | {"bipedalwalker-fast"}
    assert_presets_are_valid(ppo_continuous, "ppo")
    assert {name for name, preset in ppo_continuous.PRESETS.items() if preset.from_report} == set(REPORT_PRESETS)
    assert ppo_continuous.cli([]) == ppo_continuous.cli(["bipedalwalker"])


BAD_INPUTS = [
    (["no-such-preset"], "unknown preset 'no-such-preset'"),
    (["--vector-mode", "native"], "gymnasium has no native vector env for 'BipedalWalker-v3'"),
    (["--env-id", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    (["--env-id", "CartPole-v1"], "needs a continuous (Box) action space"),
    (["--action-std-min", "0.7"], "--action-std-min (0.7) <= --action-std-init (0.6)"),
    (["--action-std-min", "0"], "0 < --action-std-min"),
    (["--action-std-decay-rate", "-0.1"], "--action-std-decay-rate cannot be negative"),
    (["--action-std-decay-freq", "0"], "--action-std-decay-freq must be at least 1"),
    (["--num-envs", "7"], "--num-envs (7) must divide --update-timesteps (6000)"),
    (["--num-minibatches", "7"], "--num-minibatches (7) must divide --update-timesteps (6000)"),
    (["--update-epochs", "0"], "--update-epochs must be at least 1"),
    (["--hidden-size", "1000000"], "--update-timesteps and --hidden-size need about"),
    *COMMON_BAD_INPUTS,
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(argv) for argv, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(ppo_continuous, capsys, argv, message):
    assert_cli_error(ppo_continuous, argv, message, capsys)


def pendulum_args(ppo_continuous, tmp_path, *flags):
    """Two updates of 400 steps on Pendulum, whose episodes are cut at 200 steps: fast and continuous."""
    return cli_args(ppo_continuous, ["--env-id", "Pendulum-v1", "--max-episode-steps", "200", "--update-timesteps", "400",
                               "--update-epochs", "3", "--total-timesteps", "700", "--action-std-decay-freq", "400",
                               "--runs-dir", str(tmp_path), *flags])


@pytest.mark.parametrize("vector_mode", ["sync", "async"])
@pytest.mark.slow
def test_short_run_writes_every_tag(ppo_continuous, tmp_path, vector_mode):
    summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--num-envs", "2",
                                                "--vector-mode", vector_mode))
    assert summary["updates"] == 2 and summary["episodes"] == 2  # one 200-step episode per env
    assert TAGS <= scalar_tags(summary["run_dir"])
    assert "hyperparameters" in text_tags(summary["run_dir"])
    stds = [event.value for event in read_events(summary["run_dir"]).Scalars("charts/action_std")]
    assert stds == pytest.approx([0.6, 0.55])  # the std at the end of each rollout
    assert_time_shares(summary["run_dir"])
    assert_marked_completed(summary)


@pytest.mark.slow
def test_envpool_bipedalwalker_run(ppo_continuous, tmp_path):
    summary = ppo_continuous.main(*ppo_continuous.cli(
        ["bipedalwalker-fast", "--vector-mode", "envpool", "--num-envs", "2", "--update-timesteps", "512",
         "--num-minibatches", "4", "--total-timesteps", "1024", "--runs-dir", str(tmp_path)]))
    assert summary["updates"] >= 2 and summary["global_step"] >= 1024  # a fall's autoreset step is no step
    assert TAGS - {"charts/episodic_return", "charts/episodic_length"} <= scalar_tags(summary["run_dir"])


@pytest.mark.slow
def test_learned_std_and_the_other_flags_run(ppo_continuous, tmp_path):
    summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--learn-std", "--gae-lambda", "0.95",
                                                "--norm-adv", "--bootstrap-truncated", "--norm-obs", "--norm-reward",
                                                "--anneal-lr",
                                                "--max-grad-norm", "0.5", "--num-minibatches", "4", "--save-model",
                                                "--eval-episodes", "1"))
    saved = torch.load(summary["model_path"], weights_only=True)
    # the statistics of every observation the run saw: the first, then one a step over its 2 x 400 steps
    assert "log_std" in saved["agent"] and saved["obs_rms"]["count"] == pytest.approx(1e-4 + 1 + 800)
    assert len(summary["eval_returns"]) == 1
    lrs = [event.value for event in read_events(summary["run_dir"]).Scalars("charts/actor_learning_rate")]
    assert lrs == pytest.approx([3e-4, 1.5e-4])  # annealed linearly over the 2 updates


@pytest.mark.slow
def test_same_seed_same_returns(ppo_continuous, tmp_path):
    assert_seed_determines_run(ppo_continuous, lambda seed: pendulum_args(ppo_continuous, tmp_path, "--seed", seed), "agent")


@pytest.mark.parametrize("pipeline", ["--no-pipeline", "--pipeline"])
@pytest.mark.slow
def test_split_envs_give_the_run_of_sync_envs(ppo_continuous, tmp_path, pipeline):
    assert_split_runs_as_sync(ppo_continuous, lambda mode: pendulum_args(ppo_continuous, tmp_path, "--num-envs", "2",
                                                                         "--vector-mode", mode, pipeline), "agent")


def test_pipeline_hands_over_the_serial_rollouts(ppo_continuous, tmp_path):
    # the std steps down every 100 steps, inside each rollout, and episodes end inside them: both modes alike
    args = dataclasses.replace(pendulum_args(ppo_continuous, tmp_path, "--num-envs", "2", "--norm-obs", "--norm-reward",
                                             "--action-std-decay-freq", "100"), max_episode_steps=30)
    agent = ppo_continuous.Agent(3, 1, 64, learn_std=False, action_std_init=0.6)
    assert_pipeline_hands_over_serial_rollouts(ppo_continuous, args, agent, 3, 1)


def test_pipelined_run_logs_every_tag_and_lags_one_update(ppo_continuous, tmp_path):
    summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--num-envs", "2", "--pipeline",
                                                "--learn-std"))
    assert summary["updates"] == 2 and summary["episodes"] == 2 and summary["failure"] is None
    assert TAGS | {"charts/policy_lag"} <= scalar_tags(summary["run_dir"])
    assert [event.value for event in read_events(summary["run_dir"]).Scalars("charts/policy_lag")] == [0, 1]
    assert_time_shares(summary["run_dir"], overlapping=True)
    assert_marked_completed(summary)
    assert_gone(descendants(os.getpid()))


@pytest.mark.compiled
@pytest.mark.slow
@pytest.mark.parametrize("learn_std", [False, True], ids=["scheduled-std", "learned-std"])
def test_the_compiled_update_is_the_eager_update(ppo_continuous, learn_std):
    # bipedalwalker-fast's update on a random batch, with the norm clip, normalised advantages and an
    # entropy bonus, from the same state: the same statistics and weights, compiled or eager
    pc = ppo_continuous
    args = dataclasses.replace(pc.PRESETS["bipedalwalker-fast"].args, learn_std=learn_std, norm_adv=True,
                               max_grad_norm=0.5, ent_coef=0.01, update_timesteps=2048, num_minibatches=8)
    torch.manual_seed(0)
    agent = pc.Agent(6, 2, 32, learn_std, 0.5)
    reference = copy.deepcopy(agent)

    def groups(a):
        return [{"params": list(a.actor.parameters()) + ([a.log_std] if learn_std else []),
                 "lr": args.actor_learning_rate}, {"params": a.critic.parameters(), "lr": args.critic_learning_rate}]

    rng = np.random.default_rng(0)
    n = args.update_timesteps
    obs, actions = rng.normal(size=(n, 6)).astype(np.float32), rng.normal(0, 0.6, size=(n, 2)).astype(np.float32)
    with torch.no_grad():
        logprobs, _, _ = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions), 0.5)
    batch = tuple(torch.from_numpy(x) for x in (obs, actions, (logprobs.numpy() + rng.normal(0, 0.3, n)).astype(np.float32),
                                                rng.normal(size=n).astype(np.float32), rng.normal(size=n).astype(np.float32)))
    stats = {}
    for name, network, compile in [("compiled", agent, True), ("eager", reference, False)]:
        step = GradientStep(functools.partial(pc.ppo_loss, network, args), network,
                            torch.optim.Adam(groups(network), fused=True), args.max_grad_norm, compile=compile,
                            dynamic_batch=True)
        stats[name] = pc.update_agent(step, batch, args, np.random.default_rng(1), torch.tensor(0.5))
    assert 0.0 < stats["eager"]["clipfrac"] < 1.0
    for name, value in stats["eager"].items():
        assert stats["compiled"][name] == pytest.approx(value, rel=1e-4, abs=1e-5), name
    for mine, theirs in zip(agent.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), atol=1e-5)


# --- saved models, checkpoints, resuming -------------------------------------------------------


def choice_args(ppo_continuous, runs_dir, *flags):
    """ChoiceEnv with a continuous action (returns that depend on every random draw) in 2 envs,
    updates of 12 steps that end as the envs reset, normalised observations and rewards, and a
    std schedule that moves."""
    return cli_args(ppo_continuous, [
        "--env-id", CONTINUOUS_CHOICE_ENV_ID, "--runs-dir", str(runs_dir), "--total-timesteps", "60",
        "--max-episode-steps", "5", "--num-envs", "2", "--update-timesteps", "12", "--update-epochs", "2",
        "--num-minibatches", "2", "--gae-lambda", "0.95", "--norm-obs", "--norm-reward", "--action-std-decay-freq", "20",
        *flags])


@pytest.mark.parametrize("extra", [["--no-pipeline"], ["--pipeline"], ["--pipeline", "--vector-mode", "split"]],
                         ids=["serial", "pipelined", "pipelined-split"])
@pytest.mark.slow
def test_a_resumed_run_goes_on_as_the_uninterrupted_one(ppo_continuous, tmp_path, extra):
    assert_resume_goes_on_as_the_uninterrupted_run(
        ppo_continuous, lambda runs_dir, *flags: choice_args(ppo_continuous, runs_dir, *extra, *flags), tmp_path, 60, 30,
        "agent", exact=True)


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    argv = ["--env-id", "Pendulum-v1", "--max-episode-steps", "200", "--update-timesteps", "800", "--total-timesteps",
            "6000", "--checkpoint-frequency", "1600"]
    # resumed in this process: a resume from the shell is the SIGTERMed serial run's, with the command it prints
    assert_a_killed_run_resumes("ppo_continuous", argv, tmp_path, 6000, from_shell=False)


@pytest.mark.parametrize("learn_std", [False, True], ids=["scheduled-std", "learned-std"])
@pytest.mark.slow
def test_a_saved_model_evaluates_with_its_saved_statistics(ppo_continuous, tmp_path, learn_std):
    std_flag = "--learn-std" if learn_std else "--no-learn-std"
    trained = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--norm-obs", std_flag, "--save-model",
                                                "--eval-episodes", "2"))
    flags = ["--norm-obs", std_flag, "--load-model", trained["model_path"], "--eval-episodes", "2"]
    evaluated = ppo_continuous.evaluate_saved_model(pendulum_args(ppo_continuous, tmp_path / "eval", *flags))
    assert evaluated["returns"] == trained["eval_returns"] and evaluated["deterministic"]
    with open(os.path.join(evaluated["run_dir"], "eval.json")) as f:
        assert json.load(f)["returns"] == trained["eval_returns"]
    sampled = ppo_continuous.evaluate_saved_model(pendulum_args(ppo_continuous, tmp_path / "sampled", *flags,
                                                                "--eval-stochastic"))
    # what sampling draws: test_evaluation_takes_the_gaussians_mean_unless_asked_to_sample
    assert not sampled["deterministic"] and sampled["returns"] != trained["eval_returns"]
    # the run folder without its model: its checkpoint's, std and statistics included
    os.remove(trained["model_path"])
    folder = ppo_continuous.evaluate_saved_model(pendulum_args(ppo_continuous, tmp_path / "eval", *flags[:2],
                                                               "--load-model", trained["run_dir"], "--eval-episodes",
                                                               "2", "--total-timesteps", "0"))
    assert folder["returns"] == trained["eval_returns"]


def test_a_model_of_another_env_is_refused_in_one_line(ppo_continuous, tmp_path, capsys):
    model = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--save-model"))["model_path"]
    assert_cli_error(ppo_continuous, ["--load-model", model], "trained on Pendulum-v1, not BipedalWalker-v3", capsys)


def test_the_env_gets_the_sampled_action_clipped_to_its_bounds(ppo_continuous, tmp_path):
    # a std of 100 samples actions far outside [-1, 1]; ChoiceEnv pays 1 - |a - 0.5|, at least -0.5
    # for an action in its bounds (about -50 for an action of 50): the rollout stores the sample
    # (its log-probability is of it) and the env is paid for the clipped action
    args = choice_args(ppo_continuous, tmp_path, "--action-std-init", "100", "--action-std-min", "100")
    agent = ppo_continuous.Agent(2, 1, 8, False, 100.0)
    collector = ppo_continuous.Collector(args, str(tmp_path), ppo_continuous.NumpyPolicy(agent, np.random.SeedSequence(1)), 2)
    rollout = ppo_continuous.Rollout.zeros(args.update_timesteps // args.num_envs, args.num_envs, 2, 1)
    collector.collect(rollout, 0)
    collector.close(False)
    assert np.abs(rollout.actions[rollout.real]).max() > 10
    assert rollout.raw_rewards[rollout.real].min() >= -0.5


def test_evaluation_takes_the_gaussians_mean_unless_asked_to_sample(ppo_continuous, tmp_path):
    # an actor whose mean is 0.5 everywhere: ChoiceEnv pays 1 for it, 5 per 5-step episode
    args = choice_args(ppo_continuous, tmp_path, "--eval-episodes", "3")
    agent = ppo_continuous.Agent(2, 1, 8, False, 0.6)
    with torch.no_grad():
        for parameter in agent.actor.parameters():
            parameter.zero_()
        agent.actor[0][-1].bias.fill_(float(np.arctanh(0.5)))
    writer = SummaryWriter(str(tmp_path / "eval"))
    mean_policy = ppo_continuous.evaluation_policy(agent, None, args, torch.device("cpu"), 0.6)
    assert evaluate(args, writer, str(tmp_path), *mean_policy) == pytest.approx([5.0] * 3)
    sampled = dataclasses.replace(args, eval_stochastic=True)
    sampling_policy = ppo_continuous.evaluation_policy(agent, None, sampled, torch.device("cpu"), 0.6)
    # the draws of the evaluation's generator, by hand: a = clip(0.5 + 0.6 z, -1, 1), paid 1 - |a - 0.5|
    rng = np.random.default_rng(args.seed + EVAL_SEED_OFFSET)
    actions = np.clip(0.5 + 0.6 * rng.standard_normal((3, 5)), -1.0, 1.0)
    expected = (1.0 - np.abs(actions - 0.5)).sum(axis=1)
    assert evaluate(sampled, writer, str(tmp_path), *sampling_policy) == pytest.approx(expected, rel=1e-5)
    writer.close()


@pytest.mark.slow
def test_capture_video_writes_the_first_envs_episodes(ppo_continuous, tmp_path):
    summary = ppo_continuous.main(pendulum_args(ppo_continuous, tmp_path, "--capture-video"))
    assert "rl-video-episode-0.mp4" in os.listdir(os.path.join(summary["run_dir"], "videos"))


@pytest.mark.slow
def test_ctrl_c_keeps_the_log(tmp_path):
    returncode, _, err, run_dir = interrupt_run("ppo_continuous", ["--env-id", "Pendulum-v1", "--save-model"],
                                                tmp_path)
    assert returncode == 130 and "Traceback" not in err, err
    assert os.path.getsize(os.path.join(run_dir, "ppo-bipedalwalker.cleanrl_model")) > 0
    assert "hyperparameters" in text_tags(run_dir)
    assert "losses/policy_loss" in scalar_tags(run_dir)  # the update before the signal was kept
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))  # a sweep runs it again


@pytest.mark.slow
@pytest.mark.usefixtures("compiled_processes")  # the default update, compiled: a Ctrl-C while it compiles
def test_ctrl_c_stops_the_pipeline_cleanly(tmp_path):
    before = shared_memory_entries()
    returncode, _, err, run_dir = interrupt_run("ppo_continuous", ["--env-id", "Pendulum-v1", "--pipeline",
                                                                   "--num-envs", "2", "--save-model"], tmp_path)
    assert returncode == 130 and "Traceback" not in err, err
    assert {"losses/policy_loss", "charts/policy_lag"} <= scalar_tags(run_dir)
    assert os.path.getsize(os.path.join(run_dir, "ppo-bipedalwalker.cleanrl_model")) > 0
    assert shared_memory_entries() <= before


@pytest.mark.slow
@pytest.mark.parametrize("pipeline", [False, True], ids=["serial", "pipelined"])
def test_sigterm_checkpoints_at_the_step_it_stopped_and_resumes_there(tmp_path, pipeline):
    # resumed from the shell after the serial run, in this process after the pipelined one
    assert_a_terminated_run_resumes_where_it_stopped(
        "ppo_continuous", ["--env-id", "Pendulum-v1", "--update-timesteps", "400",
                           "--pipeline" if pipeline else "--no-pipeline"], tmp_path, 2000, from_shell=not pipeline)


def test_a_bad_checkpoint_falls_back_or_is_refused(ppo_continuous, tmp_path, capsys):
    assert_a_bad_checkpoint_falls_back_or_is_refused(
        ppo_continuous, lambda runs_dir: choice_args(ppo_continuous, runs_dir, "--checkpoint-frequency", "12"), tmp_path,
        capsys)


def test_an_env_that_raises_in_the_collector_stops_the_run(ppo_continuous, tmp_path, capsys):
    # the rollouts it handed over before, 20 steps each
    args = dataclasses.replace(pendulum_args(ppo_continuous, tmp_path, "--pipeline", "--update-timesteps", "20"),
                               env_id=FAILING_CONTINUOUS_ENV_ID)
    assert_a_raising_env_stops_the_run(ppo_continuous, args, capsys, updates=2)


@pytest.mark.slow
def test_a_killed_collector_stops_the_learner_with_one_line(tmp_path):
    assert_a_killed_worker_stops_the_run("ppo_continuous", ["--env-id", "Pendulum-v1", "--max-episode-steps", "200",
                                                            "--update-timesteps", "400"],
                                         tmp_path, "collector")


@pytest.mark.slow
def test_a_killed_learner_takes_its_collector_with_it(tmp_path):
    # the collector and its two env processes
    assert_a_killed_learner_takes_its_workers("ppo_continuous", ["--env-id", "Pendulum-v1", "--update-timesteps", "400",
                                                                 "--num-envs", "2", "--vector-mode", "async"],
                                              tmp_path, workers=3)


@pytest.mark.slow
def test_a_killed_learner_takes_its_collector_and_env_helper_with_it(tmp_path):
    assert_a_killed_learner_takes_its_workers("ppo_continuous", ["--env-id", "Pendulum-v1", "--update-timesteps", "400",
                                                                 "--num-envs", "2", "--vector-mode", "split"],
                                              tmp_path, workers=2)


# --- learning ------------------------------------------------------------------------------------
# ContinuousChoiceEnv pays 1 - |a - 0.5| at each of an episode's 5 steps, whatever its observation,
# so the Gaussian's mean alone sets the deterministic evaluation: 5 * (1 - |mean - 0.5|). The
# untrained actor's mean lies near its tanh's 0 (training returns of the first episodes 2.1-3.3 over
# seeds 2-4, benchmark runs), so a policy that does not follow the surrogate's gradient evaluates
# near 2.5; one that does brings its mean within 0.03 of 0.5 in 10k steps (evaluations 4.86-4.91),
# and one that climbs the wrong way (the surrogate's advantages negated) ends at -1.8 to -2.4.
# The bar, every step's mean within 0.1 of 0.5, leaves a correct run three times its slack.
CHOICE_LEARNED_BAR = 4.5


def learn_choice(ppo_continuous, tmp_path, seed: int) -> float:
    summary = ppo_continuous.main(*ppo_continuous.cli(
        ["--env-id", CONTINUOUS_CHOICE_ENV_ID, "--num-envs", "4", "--update-timesteps", "1000",
         "--total-timesteps", "10000", "--action-std-init", "0.3", "--eval-episodes", "2", "--seed", str(seed),
         "--checkpoint-frequency", "0", "--runs-dir", str(tmp_path)]))
    return float(np.mean(summary["eval_returns"]))


@pytest.mark.slow  # eager: the compiled update is the eager one (test_the_compiled_update_is_the_eager_update)
def test_the_gaussian_policy_learns_the_best_action(ppo_continuous, tmp_path, learning_seed, monkeypatch):
    assert learn_choice(ppo_continuous, tmp_path / "correct", learning_seed) >= CHOICE_LEARNED_BAR
    # the bar fails a run that climbs the surrogate the wrong way
    clipped = ppo_continuous.clipped_policy_loss
    monkeypatch.setattr(ppo_continuous, "clipped_policy_loss", lambda ratio, advantages, clip: clipped(ratio, -advantages, clip))
    assert learn_choice(ppo_continuous, tmp_path / "reversed", learning_seed) < CHOICE_LEARNED_BAR
