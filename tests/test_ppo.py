"""Tests of cleanrl_style/ppo.py: returns, advantages and the loss on hand-built cases, the
rollout on a hand-countable environment, the CLI, the TensorBoard file and one learning run."""

import copy
import dataclasses
import errno
import functools
import glob
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import rollouts, training
from cleanrl_style.plumbing.checkpoints import read_checkpoint, read_file
from cleanrl_style.plumbing.evaluation import EVAL_SEED_OFFSET, evaluate
from cleanrl_style.plumbing.gradients import GradientStep
from helpers import (CHOICE_ENV_ID, COMMON_BAD_INPUTS, COUNTING_ENV_ID, FAILING_ENV_ID, INFINITE_REWARD_ENV_ID, ROOT,
                     assert_a_bad_checkpoint_falls_back_or_is_refused, assert_a_killed_learner_takes_its_workers,
                     assert_a_killed_run_resumes, assert_a_killed_worker_stops_the_run, assert_a_raising_env_stops_the_run,
                     assert_a_terminated_run_resumes_where_it_stopped, assert_bars_below_every_measured_seed,
                     assert_resume_goes_on_as_the_uninterrupted_run,
                     assert_cartpole_learned, assert_cli_error, assert_gone, assert_marked_completed,
                     assert_pipeline_hands_over_serial_rollouts, assert_presets_are_valid, assert_seed_determines_run, assert_split_runs_as_sync,
                     assert_time_shares, cli_args, descendants, file_size_limit, hand_built_rollout, interrupt_run,
                     read_events, scalar_tags,
                     shared_memory_entries, text_tags)

TAGS = {
    "charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/actor_learning_rate",
    "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
    "losses/explained_variance", "charts/time_env", "charts/time_act", "charts/time_update",
}

F, T = False, True


def column(*values):
    """A one-env rollout [steps, 1]."""
    return np.array(values, dtype=np.float64)[:, None]


def flags(*values):
    return np.array(values, dtype=bool)[:, None]


# --- returns and advantages --------------------------------------------------------------------


def test_rewards_to_go_over_a_rollout_cut_at_its_end(ppo):
    returns = ppo.discounted_returns(column(1, 1, 1), flags(F, F, F), flags(F, F, T), column(9, 9, 9), 0.5, False)
    np.testing.assert_allclose(returns, column(1.75, 1.5, 1.0))


def test_rewards_to_go_reset_where_an_episode_ends_mid_rollout(ppo):
    returns = ppo.discounted_returns(column(1, 2, 3, 4), flags(F, T, F, F), flags(F, F, F, T), column(9, 9, 9, 9),
                                     0.5, False)
    np.testing.assert_allclose(returns, column(1 + 0.5 * 2, 2, 3 + 0.5 * 4, 4))


def test_truncation_bootstraps_only_when_asked(ppo):
    rewards, terminations, truncations = column(1, 2, 3), flags(F, F, F), flags(F, T, T)
    next_values = column(100, 10, 20)  # V(s_{t+1}); s_2 is the final obs of the truncated episode
    without = ppo.discounted_returns(rewards, terminations, truncations, next_values, 0.5, False)
    np.testing.assert_allclose(without, column(2, 2, 3))
    with_bootstrap = ppo.discounted_returns(rewards, terminations, truncations, next_values, 0.5, True)
    np.testing.assert_allclose(with_bootstrap, column(1 + 0.5 * 7, 2 + 0.5 * 10, 3 + 0.5 * 20))


def test_two_envs_do_not_mix(ppo):
    rewards = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    terminations = np.array([[T, F], [F, F], [F, T]])
    truncations = np.array([[F, F], [F, F], [T, F]])
    returns = ppo.discounted_returns(rewards, terminations, truncations, np.zeros((3, 2)), 0.5, False)
    np.testing.assert_allclose(returns, [[1, 10 + 0.5 * 20 + 0.25 * 30], [2 + 0.5 * 3, 20 + 0.5 * 30], [3, 30]])


def test_gae_on_a_hand_built_rollout(ppo):
    rewards, values, next_values = column(1, 1), column(0.5, 0.5), column(0.5, 2.0)
    terminations, truncations = flags(F, F), flags(F, T)
    # deltas: 1 + 0.5 * 0.5 - 0.5 = 0.75 and, bootstrapped, 1 + 0.5 * 2 - 0.5 = 1.5
    bootstrapped = ppo.gae_advantages(rewards, values, terminations, truncations, next_values, 0.5, 0.5, True)
    np.testing.assert_allclose(bootstrapped, column(0.75 + 0.25 * 1.5, 1.5))
    cut = ppo.gae_advantages(rewards, values, terminations, truncations, next_values, 0.5, 0.5, False)
    np.testing.assert_allclose(cut, column(0.75 + 0.25 * 0.5, 0.5))
    ended = ppo.gae_advantages(rewards, values, flags(T, F), truncations, next_values, 0.5, 0.5, False)
    np.testing.assert_allclose(ended, column(0.5, 0.5))


def test_gae_with_lambda_1_is_the_monte_carlo_advantage(ppo):
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    terminations, truncations = rng.random((20, 3)) < 0.1, rng.random((20, 3)) < 0.1
    truncations[-1] |= ~terminations[-1]
    next_values = np.concatenate([values[1:], rng.normal(size=(1, 3))])
    for bootstrap in (False, True):
        gae = ppo.gae_advantages(rewards, values, terminations, truncations, next_values, 0.9, 1.0, bootstrap)
        # the Monte Carlo return of each step, summed forward by hand to its episode's end or the rollout's
        mc = np.zeros_like(rewards)
        for env in range(3):
            for t in range(20):
                total, discount = 0.0, 1.0
                for k in range(t, 20):
                    total += discount * rewards[k, env]
                    if terminations[k, env]:
                        break
                    if truncations[k, env]:  # a cut (every env's last step is one): V(s') only where asked
                        total += discount * 0.9 * next_values[k, env] if bootstrap else 0.0
                        break
                    discount *= 0.9
                mc[t, env] = total - values[t, env]
        np.testing.assert_allclose(gae, mc)


def test_returns_and_advantages_of_a_hand_built_rollout(ppo):
    rollout, last_values = hand_built_rollout(ppo), np.array([4.0])
    # the report's: rewards-to-go 2, 2, 3 (the end cuts the last episode with no bootstrap), normalised
    args = dataclasses.replace(ppo.Args(), gamma=0.5)
    returns, advantages = ppo.returns_and_advantages(rollout, last_values, args)
    expected = (np.array([2.0, 2.0, 3.0]) - 7 / 3) / (np.std([2.0, 2.0, 3.0]) + 1e-7)  # zero mean, unit std
    np.testing.assert_allclose(returns[:, 0], expected)
    np.testing.assert_allclose(advantages[:, 0], expected - 0.5)
    # GAE with lambda 1, the cut bootstrapped: A = 1 + 0.5 x 0.5 - 0.5 + 0.5 x 1.5, 2 - 0.5, 3 + 0.5 x 4 - 0.5
    args = dataclasses.replace(args, gae_lambda=1.0, bootstrap_truncated=True)
    returns, advantages = ppo.returns_and_advantages(rollout, last_values, args)
    np.testing.assert_allclose(advantages[:, 0], [1.5, 1.5, 4.5])
    np.testing.assert_allclose(returns[:, 0], [2.0, 2.0, 5.0])


def test_returns_normalisation(ppo):
    normalised = ppo.normalize(np.array([1.0, 2.0, 3.0, 6.0]))
    assert normalised.mean() == pytest.approx(0.0) and normalised.std() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(normalised, (np.array([1, 2, 3, 6]) - 3) / np.std([1, 2, 3, 6]), rtol=1e-6)


def test_clipped_loss_where_clipping_binds(ppo):
    ratio = torch.tensor([1.5, 0.5, 0.5, 1.1], requires_grad=True)
    advantages = torch.tensor([1.0, 1.0, -1.0, 2.0])
    loss = ppo.clipped_policy_loss(ratio, advantages, 0.2)
    # terms: min(1.5, 1.2) = 1.2 (clipped), min(0.5, 0.8) = 0.5, min(-0.5, -0.8) = -0.8 (clipped), 2.2
    assert loss.item() == pytest.approx(-(1.2 + 0.5 - 0.8 + 2.2) / 4)
    loss.backward()
    # a clipped term passes no gradient to the ratio
    torch.testing.assert_close(ratio.grad, torch.tensor([0.0, -0.25, 0.0, -0.5]))


def test_numpy_policy_matches_the_torch_agent(ppo):
    torch.manual_seed(0)
    agent = ppo.Agent(3, 4, 8)
    policy = ppo.NumpyPolicy(agent, seed=0)
    obs = np.random.default_rng(1).normal(size=(64, 3)).astype(np.float32)
    actions, logprobs, values = policy.act(obs)
    torch_logprobs, _, torch_values = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions))
    np.testing.assert_allclose(logprobs, torch_logprobs.detach().numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(values, torch_values.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_numpy_policy_samples_by_inverse_cdf(ppo):
    agent = ppo.Agent(1, 3, 4)
    with torch.no_grad():  # logits log([0.2, 0.5, 0.3]) whatever the observation
        agent.actor[-1].weight.zero_()
        agent.actor[-1].bias.copy_(torch.log(torch.tensor([0.2, 0.5, 0.3])))
    policy = ppo.NumpyPolicy(agent, seed=0)
    u = np.random.default_rng(0).random((1000, 1), dtype=np.float32)
    expected = np.where(u[:, 0] < 0.2, 0, np.where(u[:, 0] < 0.7, 1, 2))
    actions, logprobs, _ = policy.act(np.zeros((1000, 1), dtype=np.float32))
    np.testing.assert_array_equal(actions, expected)
    np.testing.assert_allclose(logprobs, np.log([0.2, 0.5, 0.3])[expected], rtol=1e-5)


def test_numpy_policy_follows_the_optimizer_without_a_copy(ppo):
    agent = ppo.Agent(3, 2, 8)
    policy = ppo.NumpyPolicy(agent, seed=0)
    obs = np.ones((1, 3), dtype=np.float32)
    before = policy.value(obs).copy()
    optimizer = torch.optim.Adam(agent.parameters(), lr=0.1)
    agent.value(torch.from_numpy(obs)).sum().backward()
    optimizer.step()
    after = policy.value(obs)
    assert after[0] != before[0]
    np.testing.assert_allclose(after, agent.value(torch.from_numpy(obs)).detach().numpy(), rtol=1e-5)


def test_observations_are_normalised_by_their_running_statistics_and_clipped(ppo):
    # gymnasium's RunningMeanStd, updated chunk by chunk as the collector does, holds the data's
    # mean and variance; normalize_obs scales by them and clips at 10 standard deviations
    rng = np.random.default_rng(1)
    data = rng.normal(3.0, 2.0, size=(300, 2))
    rms = ppo.RunningMeanStd(shape=(2,))
    for chunk in np.split(data, 30):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)
    obs = np.array([[3.0, 3.0], [5.0, 1.0], [1e3, -1e3]])
    normalised = ppo.normalize_obs(obs, rms)
    assert normalised.dtype == np.float32
    np.testing.assert_allclose(normalised[:2], (obs[:2] - rms.mean) / np.sqrt(rms.var + 1e-8), rtol=1e-6)
    np.testing.assert_array_equal(normalised[2], [10.0, -10.0])


def batch_of_the_agents_own(ppo, agent, size=16, advantages=None):
    """A batch whose log-probabilities are the agent's own, so that the first step's ratio is 1."""
    generator = torch.Generator().manual_seed(0)
    obs, actions = torch.randn(size, 3, generator=generator), torch.randint(0, 2, (size,), generator=generator)
    with torch.no_grad():
        logprobs, _, _ = agent.policy_and_value(obs, actions)
    advantages = torch.randn(size, generator=generator) if advantages is None else advantages
    return obs, actions, logprobs, advantages, torch.randn(size, generator=generator)


def ppo_step(ppo, agent, optimizer, args, compile=False) -> GradientStep:
    """The script's update step on its own loss, as main builds it."""
    return GradientStep(functools.partial(ppo.ppo_loss, agent, args), agent, optimizer, args.max_grad_norm,
                        compile=compile, dynamic_batch=True)


def adam_steps(optimizer) -> int:
    return int(next(iter(optimizer.state.values()))["step"])


@pytest.mark.parametrize("epochs, minibatches, target_kl, steps", [(3, 4, None, 12), (3, 1, None, 3),
                                                                   (3, 4, 1e-12, 4)])
def test_an_update_takes_epochs_times_minibatches_steps_unless_the_kl_stops_it(ppo, epochs, minibatches, target_kl,
                                                                                steps):
    # a KL bar no step stays under ends the update after its first epoch
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-2)
    args = dataclasses.replace(ppo.Args(), update_epochs=epochs, num_minibatches=minibatches, target_kl=target_kl)
    ppo.update_agent(ppo_step(ppo, agent, optimizer, args), batch_of_the_agents_own(ppo, agent), args,
                     np.random.default_rng(0))
    assert adam_steps(optimizer) == steps


def test_advantages_are_normalised_per_minibatch_when_asked(ppo):
    # at the first step the ratio is 1, so the policy loss is -mean(A): 0 once A is normalised
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    advantages = torch.arange(16.0) + 5.0
    batch = batch_of_the_agents_own(ppo, agent, advantages=advantages)
    for norm_adv, expected in [(False, -advantages.mean().item()), (True, 0.0)]:
        args = dataclasses.replace(ppo.Args(), update_epochs=1, num_minibatches=1, norm_adv=norm_adv)
        stats = ppo.update_agent(ppo_step(ppo, agent, torch.optim.SGD(agent.parameters(), lr=0.0), args), batch, args,
                                 np.random.default_rng(0))
        assert stats["policy_loss"] == pytest.approx(expected, abs=1e-5)


def test_the_gradient_is_clipped_to_max_grad_norm(ppo):
    # one SGD step of lr 1 moves the weights by the gradient itself: by max_grad_norm where it clips
    for max_grad_norm in (None, 0.05):
        torch.manual_seed(0)
        agent = ppo.Agent(3, 2, 8)
        before = torch.cat([p.detach().clone().ravel() for p in agent.parameters()])
        args = dataclasses.replace(ppo.Args(), update_epochs=1, num_minibatches=1, max_grad_norm=max_grad_norm)
        ppo.update_agent(ppo_step(ppo, agent, torch.optim.SGD(agent.parameters(), lr=1.0), args),
                         batch_of_the_agents_own(ppo, agent), args, np.random.default_rng(0))
        moved = (torch.cat([p.detach().ravel() for p in agent.parameters()]) - before).norm().item()
        assert moved == pytest.approx(0.05, rel=1e-4) if max_grad_norm else moved > 0.5


def random_batch(agent, rng: np.random.Generator, size: int, obs_dim: int, n_actions: int):
    """A batch whose old log-probabilities lie about 0.3 from the agent's, so that the ratio is clipped
    on some rows and not on others."""
    obs, actions = rng.normal(size=(size, obs_dim)).astype(np.float32), rng.integers(0, n_actions, size)
    with torch.no_grad():
        logprobs, _, _ = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions))
    old_logprobs = (logprobs.numpy() + rng.normal(0, 0.3, size)).astype(np.float32)
    return obs, actions, old_logprobs, rng.normal(size=size).astype(np.float32), rng.normal(size=size).astype(np.float32)


def test_the_loss_is_the_clipped_surrogate_plus_the_weighted_value_loss_minus_the_entropy(ppo):
    # one minibatch computed by hand from the agent's own outputs: ent_coef 0.5 against 0 moves the loss
    # by 0.5 times the mean entropy, vf_coef 0.7 weighs the MSE
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    obs, actions, logprobs, advantages, returns = batch_of_the_agents_own(ppo, agent)
    with torch.no_grad():
        probs = torch.softmax(agent.actor(obs), -1)
        entropy = -(probs * probs.log()).sum(-1).mean()
        mse = ((agent.critic(obs)[:, 0] - returns) ** 2).mean()
    for ent_coef, vf_coef in [(0.0, 0.5), (0.5, 0.5), (0.5, 0.7)]:
        args = dataclasses.replace(ppo.Args(), ent_coef=ent_coef, vf_coef=vf_coef)
        loss, stats = ppo.ppo_loss(agent, args, obs, actions, logprobs, advantages, returns)
        # the ratio is 1 on the agent's own log-probabilities: the surrogate is -mean(A)
        expected = -advantages.mean() + vf_coef * mse - ent_coef * entropy
        assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
        assert stats["entropy"].item() == pytest.approx(entropy.item(), rel=1e-5)
        assert stats["approx_kl"].item() == pytest.approx(0.0, abs=1e-6) and stats["clipfrac"].item() == 0.0


def test_clip_coef_bounds_the_ratio_in_the_surrogate_by_hand(ppo):
    # old log-probabilities about 0.3 from the agent's: each clip coefficient clips other rows; the
    # surrogate by hand with torch.distributions.Categorical (independent of the script's log-softmax)
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    obs, actions, old_logprobs, advantages, returns = (torch.from_numpy(x) for x in
                                                       random_batch(agent, np.random.default_rng(2), 64, 3, 2))
    with torch.no_grad():
        ratio = (torch.distributions.Categorical(logits=agent.actor(obs)).log_prob(actions) - old_logprobs).exp()
        mse = ((agent.critic(obs)[:, 0] - returns) ** 2).mean()
    found = []
    for clip_coef in (0.05, 0.2, 0.5):
        args = dataclasses.replace(ppo.Args(), clip_coef=clip_coef, ent_coef=0.0, vf_coef=0.5, norm_adv=False)
        loss, stats = ppo.ppo_loss(agent, args, obs, actions, old_logprobs, advantages, returns)
        surrogate = -torch.min(ratio * advantages, ratio.clamp(1 - clip_coef, 1 + clip_coef) * advantages).mean()
        assert loss.item() == pytest.approx((surrogate + 0.5 * mse).item(), rel=1e-5)
        found.append(stats["clipfrac"].item())
        assert found[-1] == pytest.approx(((ratio - 1).abs() > clip_coef).float().mean().item())
    assert found[0] > found[1] > found[2] >= 0  # a wider band clips fewer rows


@pytest.mark.compiled
@pytest.mark.slow
@pytest.mark.parametrize("preset, minibatches, adam_steps_per_update", [("lunarlander-fast", 8, 80), ("lunarlander", 1, 30)])
def test_the_compiled_update_is_the_eager_update(ppo, preset, minibatches, adam_steps_per_update):
    # lunarlander-fast's update (8 minibatches x 10 epochs, normalised advantages, the norm clip) and the
    # report's (K=30 full-batch epochs on raw advantages), each also with a KL stop, from the same state
    for target_kl in (None, 0.02):
        args = dataclasses.replace(ppo.PRESETS[preset].args, target_kl=target_kl)
        torch.manual_seed(0)
        agent = ppo.Agent(8, 4, args.hidden_size)
        reference = copy.deepcopy(agent)
        groups = lambda a: [{"params": a.actor.parameters(), "lr": args.actor_learning_rate},  # noqa: E731
                            {"params": a.critic.parameters(), "lr": args.critic_learning_rate}]
        optimizer, eager_optimizer = torch.optim.Adam(groups(agent), fused=True), torch.optim.Adam(groups(reference),
                                                                                                   fused=True)
        batch = tuple(torch.from_numpy(x) for x in random_batch(agent, np.random.default_rng(1), args.update_timesteps, 8, 4))
        step = ppo_step(ppo, agent, optimizer, args, compile=True)
        stats = ppo.update_agent(step, batch, args, np.random.default_rng(2))
        eager_stats = ppo.update_agent(ppo_step(ppo, reference, eager_optimizer, args), batch, args,
                                       np.random.default_rng(2))
        assert step.compiled is not None  # it did compile
        steps = adam_steps(eager_optimizer)
        # the KL stop is checked after each epoch's minibatches, so it stops on a whole epoch
        stopped = minibatches <= steps < adam_steps_per_update and steps % minibatches == 0
        assert adam_steps(optimizer) == steps and (steps == adam_steps_per_update if target_kl is None else stopped)
        for name, value in eager_stats.items():
            assert stats[name] == pytest.approx(value, rel=1e-4, abs=1e-5), name
        for mine, theirs in zip(agent.parameters(), reference.parameters()):
            np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), atol=1e-5)


@pytest.mark.compiled
@pytest.mark.slow
def test_the_update_compiles_once_whatever_the_batch_size_learning_rate_and_kl_stop(ppo):
    # batches of 900 real steps less the autoreset ones, so minibatches of varying and uneven sizes,
    # learning rates that anneal, a KL stop that ends some updates early: one graph for all
    args = dataclasses.replace(ppo.PRESETS["lunarlander-fast"].args, target_kl=0.01, anneal_lr=True)
    torch.manual_seed(0)
    agent = ppo.Agent(8, 4, 16)  # a width no other test compiles, so that this process compiles it here
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3)
    step = ppo_step(ppo, agent, optimizer, args, compile=True)
    rng = np.random.default_rng(0)
    for update, size in enumerate([900, 897, 893, 899, 881]):
        optimizer.param_groups[0]["lr"] = 1e-3 * (1 - update / 5)
        ppo.update_agent(step, tuple(torch.from_numpy(x) for x in random_batch(agent, rng, size, 8, 4)), args, rng)
    assert step.compiles == 1


@pytest.mark.compiled
@pytest.mark.slow
def test_a_replaced_policy_loss_changes_what_a_run_learns(ppo, tmp_path, monkeypatch):
    # the run's default update (compiled, on the CPU) is the script's ppo_loss: a surrogate replaced in
    # the script, or another value weight, gives other weights after the first update
    def run(name, *flags):
        args = cli_args(ppo, ["cartpole", "--runs-dir", str(tmp_path / name), "--total-timesteps", "256",
                              "--update-timesteps", "128", "--update-epochs", "2", *flags])
        assert args.compile
        return torch.cat([p.detach().ravel() for p in ppo.main(args)["objects"]["agent"].parameters()])

    plain, weighted = run("plain"), run("vf-coef", "--vf-coef", "2.0")
    # a surrogate that pushes up every action taken, whatever its advantage
    monkeypatch.setattr(ppo, "clipped_policy_loss", lambda ratio, advantages, clip_coef: -(ratio * advantages.abs()).mean())
    replaced = run("replaced")
    assert not torch.allclose(plain, weighted) and not torch.allclose(plain, replaced)
    monkeypatch.undo()
    assert torch.equal(run("plain-again"), plain)  # the same run again is the same run


@pytest.mark.compiled
@pytest.mark.slow
def test_an_mlp_with_relu_trains_acts_and_saves_with_relu(ppo, tmp_path, monkeypatch, capsys):
    def relu_mlp(in_dim, out_dim, hidden_size):
        return torch.nn.Sequential(torch.nn.Linear(in_dim, hidden_size), torch.nn.ReLU(),
                                   torch.nn.Linear(hidden_size, hidden_size), torch.nn.ReLU(),
                                   torch.nn.Linear(hidden_size, out_dim))

    monkeypatch.setattr(ppo, "mlp", relu_mlp)
    args = cli_args(ppo, ["cartpole", "--runs-dir", str(tmp_path), "--total-timesteps", "256", "--update-timesteps",
                          "128", "--update-epochs", "2", "--save-model"])
    summary = ppo.main(args)
    assert "in torch" not in capsys.readouterr().err  # the numpy forward was derived and agreed
    agent = summary["objects"]["agent"]
    assert isinstance(agent.actor[1], torch.nn.ReLU)
    obs = np.random.default_rng(0).normal(0, 2, size=(64, 4)).astype(np.float32)
    actions, logprobs, values = ppo.NumpyPolicy(agent, seed=0).act(obs)
    torch_logprobs, _, torch_values = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions))
    np.testing.assert_allclose(logprobs, torch_logprobs.detach().numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(values, torch_values.detach().numpy(), rtol=1e-5, atol=1e-6)
    saved, _ = ppo.load_agent(dataclasses.replace(args, load_model=summary["run_dir"]), 4, 2)
    act, _ = ppo.evaluation_policy(saved, None, args, torch.device("cpu"))
    greedy = agent.actor(torch.from_numpy(obs)).argmax(-1).numpy()
    assert [act(o, np.random.default_rng(0)) for o in obs] == greedy.tolist()


def test_a_layer_without_a_numpy_forward_acts_in_torch_with_one_line(ppo, capsys):
    torch.manual_seed(0)
    agent = ppo.Agent(3, 4, 8)
    agent.actor[1] = torch.nn.GELU()
    policy = ppo.NumpyPolicy(agent, seed=0)
    assert capsys.readouterr().err == "acting with the actor in torch: GELU has no numpy forward\n"
    obs = np.random.default_rng(1).normal(size=(64, 3)).astype(np.float32)
    actions, logprobs, _ = policy.act(obs)
    torch_logprobs, _, _ = agent.policy_and_value(torch.from_numpy(obs), torch.from_numpy(actions))
    np.testing.assert_allclose(logprobs, torch_logprobs.detach().numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.compiled
@pytest.mark.slow
@pytest.mark.parametrize("first, then", [("--no-compile", "--compile"), ("--compile", "--no-compile")])
def test_a_run_resumes_under_the_other_update(ppo, tmp_path, first, then):
    # a checkpoint holds the agent and the optimizer, whichever update wrote it; the resumed run goes
    # on under the one it is given, to the same budget, and learns on from the same weights
    flags = ["cartpole", "--runs-dir", str(tmp_path), "--update-timesteps", "128", "--update-epochs", "2",
             "--checkpoint-frequency", "256"]
    paused = ppo.main(cli_args(ppo, [*flags, "--total-timesteps", "768", "--pause-at-step", "256", first]))
    assert 256 <= paused["global_step"] < 768 and paused["failure"] is None
    saved = read_checkpoint(paused["run_dir"], "ppo.py")[0]
    resumed_args = cli_args(ppo, ["--resume", paused["run_dir"], then, "--pause-at-step", "0"])
    assert resumed_args.compile == (then == "--compile")
    resumed = ppo.main(resumed_args)
    assert resumed["global_step"] >= 768 and resumed["updates"] > paused["updates"] and resumed["failure"] is None
    assert not torch.equal(resumed["objects"]["agent"].actor[0].weight, saved["agent"]["actor.0.weight"])


# --- the rollout on a hand-countable environment -------------------------------------------


@pytest.mark.parametrize("flags", [{}, {"norm_reward": True}, {"pipeline": True}, {"vector_mode": "async"}],
                         ids=["sync", "norm-reward", "pipelined", "async"])
def test_autoreset_steps_are_no_transitions(ppo, tmp_path, flags):
    # as in test_ddqn: env 0 (L=3) and env 1 (L=4) end episodes at vector steps 3, 7, 11 and 4, 9, 14;
    # two updates of 7 vector steps each hold 11 + 12 real transitions. --norm-reward scales what
    # the critic learns, never the returns logged.
    args = dataclasses.replace(ppo.Args(), env_id=COUNTING_ENV_ID, num_envs=2, update_timesteps=14,
                               total_timesteps=20, update_epochs=1, max_episode_steps=100, runs_dir=str(tmp_path),
                               **flags)
    summary = ppo.main(args)
    assert summary["updates"] == 2 and summary["global_step"] == 23
    assert summary["episode_returns"] == [6.0, 10.0, 6.0, 10.0, 6.0, 10.0]
    assert summary["episode_steps"] == [6, 7, 12, 15, 18, 23]
    assert (summary["best_recent_return"], summary["best_recent_return_episode"],
            summary["best_recent_return_step"]) == (8.0, 6, 23)


# --- presets and command line -------------------------------------------------------------------

LUNARLANDER = dict(env_id="LunarLander-v3", update_epochs=30, update_timesteps=900, max_episode_steps=300,
                   total_timesteps=1_000_000, clip_coef=0.2, gamma=0.99, actor_learning_rate=3e-4,
                   critic_learning_rate=1e-3, num_envs=1, num_minibatches=1, ent_coef=0.01, vf_coef=0.5,
                   hidden_size=64, gae_lambda=None, norm_adv=False, bootstrap_truncated=False, max_grad_norm=None,
                   anneal_lr=False, target_kl=None, norm_obs=False, norm_reward=False, pipeline=False)
REPORT_PRESETS = {
    "lunarlander": LUNARLANDER,
    "lunarlander-epochs-5": {**LUNARLANDER, "update_epochs": 5},
    "lunarlander-update-150": {**LUNARLANDER, "update_timesteps": 150},
    "lunarlander-update-6000": {**LUNARLANDER, "update_timesteps": 6000},
    "lunarlander-actor-lr-3e-3": {**LUNARLANDER, "actor_learning_rate": 3e-3},
    "cartpole": {**LUNARLANDER, "env_id": "CartPole-v1", "max_episode_steps": 500, "total_timesteps": 200_000},
}


@pytest.mark.parametrize("preset", sorted(REPORT_PRESETS))
def test_report_presets_parse_to_the_reports_values(ppo, preset):
    args = cli_args(ppo, [preset])
    assert {name: getattr(args, name) for name in REPORT_PRESETS[preset]} == REPORT_PRESETS[preset]


def test_every_preset_is_known_and_valid(ppo):
    assert set(ppo.PRESETS) == set(REPORT_PRESETS) | {"lunarlander-fast", "lunarlander-fast-tuned"}
    assert_presets_are_valid(ppo, "ppo")
    assert {name for name, preset in ppo.PRESETS.items() if not preset.from_report} == {"cartpole", "lunarlander-fast",
                                                                                     "lunarlander-fast-tuned"}
    assert "300" in ppo.PRESETS["lunarlander"].description and "900" in ppo.PRESETS["lunarlander"].description


def test_no_preset_means_lunarlander_and_flags_override(ppo):
    assert ppo.cli([]) == ppo.cli(["lunarlander"])
    args = cli_args(ppo, ["lunarlander-epochs-5", "--gae-lambda", "0.9", "--target-kl", "0.02", "--norm-obs"])
    assert (args.update_epochs, args.gae_lambda, args.target_kl, args.norm_obs) == (5, 0.9, 0.02, True)


BAD_INPUTS = [
    (["no-such-preset"], "unknown preset 'no-such-preset'"),
    (["--vector-mode", "native"], "gymnasium has no native vector env for 'LunarLander-v3'"),
    (["--env-id", COUNTING_ENV_ID, "--vector-mode", "envpool"], f"EnvPool has no '{COUNTING_ENV_ID}'"),
    (["--env-id", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    (["--env-id", "Pendulum-v1"], "needs a discrete action space"),
    (["--num-envs", "0"], "--num-envs must be at least 1"),
    (["--update-epochs", "0"], "--update-epochs must be at least 1"),
    (["--num-envs", "7"], "--num-envs (7) must divide --update-timesteps (900)"),
    (["--num-minibatches", "7"], "--num-minibatches (7) must divide --update-timesteps (900)"),
    (["--actor-learning-rate", "0"], "--actor-learning-rate must be positive"),
    (["--gamma", "2"], "--gamma must lie in [0, 1]"),
    (["--gae-lambda", "1.5"], "--gae-lambda must lie in [0, 1]"),
    (["--clip-coef", "0"], "--clip-coef must be positive"),
    (["--bootstrap-truncated"], "--bootstrap-truncated needs --gae-lambda"),
    (["--ent-coef", "-0.1"], "--ent-coef and --vf-coef cannot be negative"),
    (["--vf-coef", "-1"], "--ent-coef and --vf-coef cannot be negative"),
    (["--max-grad-norm", "0"], "--max-grad-norm must be positive"),
    (["--target-kl", "0"], "--target-kl must be positive"),
    (["--update-timesteps", "100000000000"], "--update-timesteps and --hidden-size need about"),
    (["--num-collectors", "0"], "--num-collectors must be at least 1"),
    (["--num-envs", "4", "--pipeline", "--num-collectors", "3"], "--num-collectors (3) must divide --num-envs (4)"),
    (["--num-envs", "4", "--num-collectors", "2"], "--num-collectors above 1 needs --pipeline"),
    *COMMON_BAD_INPUTS,
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(argv) for argv, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(ppo, capsys, argv, message):
    assert_cli_error(ppo, argv, message, capsys)


# --- TensorBoard, seeding, model, interruption ----------------------------------------------


def short_args(ppo, tmp_path, *flags):
    return cli_args(ppo, ["cartpole", "--runs-dir", str(tmp_path), "--total-timesteps", "1700", "--update-epochs", "3",
                    *flags])


@pytest.mark.slow
def test_split_envs_give_the_run_of_sync_envs(ppo, tmp_path):
    assert_split_runs_as_sync(ppo, lambda mode: short_args(ppo, tmp_path, "--num-envs", "4", "--vector-mode", mode,
                                                            "--pipeline", "--norm-obs", "--norm-reward"), "agent")


@pytest.mark.parametrize("vector_mode", ["sync", "async", "native", "envpool"])
@pytest.mark.slow
def test_short_run_writes_every_tag(ppo, tmp_path, vector_mode):
    summary = ppo.main(short_args(ppo, tmp_path, "--num-envs", "2", "--vector-mode", vector_mode))
    assert summary["updates"] == 2 and summary["global_step"] >= 1700
    assert TAGS <= scalar_tags(summary["run_dir"])
    assert "hyperparameters" in text_tags(summary["run_dir"])
    returns = [event.value for event in read_events(summary["run_dir"]).Scalars("charts/episodic_return")]
    assert returns == pytest.approx(summary["episode_returns"])
    assert_time_shares(summary["run_dir"])
    assert_marked_completed(summary)


@pytest.mark.slow
def test_beyond_the_report_flags_run(ppo, tmp_path):
    summary = ppo.main(short_args(ppo, tmp_path, "--gae-lambda", "0.95", "--norm-adv", "--bootstrap-truncated",
                                  "--max-grad-norm", "0.5", "--anneal-lr", "--target-kl", "0.01", "--norm-obs",
                                  "--norm-reward", "--num-minibatches", "4", "--save-model", "--eval-episodes", "2"))
    lrs = [event.value for event in read_events(summary["run_dir"]).Scalars("charts/actor_learning_rate")]
    assert lrs == pytest.approx([3e-4, 1.5e-4])  # annealed linearly over the 2 updates
    saved = torch.load(summary["model_path"], weights_only=True)
    # the statistics of every observation the run saw: the first, then one a step over its 2 x 900 steps
    assert saved["obs_rms"]["count"] == pytest.approx(1e-4 + 1 + 1800) and len(summary["eval_returns"]) == 2


def test_the_critics_learning_rate_and_the_width_take_effect(ppo, tmp_path):
    summary = ppo.main(short_args(ppo, tmp_path, "--critic-learning-rate", "0.002", "--hidden-size", "16",
                                  "--total-timesteps", "900"))
    agent = summary["objects"]["agent"]
    assert [layer.out_features for layer in agent.critic if isinstance(layer, torch.nn.Linear)] == [16, 16, 1]
    assert [layer.out_features for layer in agent.actor if isinstance(layer, torch.nn.Linear)] == [16, 16, 2]
    state, _ = read_checkpoint(summary["run_dir"], "ppo.py")
    assert [group["lr"] for group in state["optimizer"]["param_groups"]] == [3e-4, 0.002]


@pytest.mark.slow
def test_same_seed_same_returns(ppo, tmp_path):
    assert_seed_determines_run(ppo, lambda seed: short_args(ppo, tmp_path, "--seed", seed), "agent")


@pytest.mark.slow
def test_ctrl_c_keeps_the_log_and_saves_the_model(tmp_path):
    returncode, out, err, run_dir = interrupt_run("ppo", ["cartpole", "--save-model"], tmp_path)
    assert returncode == 130 and "Traceback" not in err, err
    assert {"charts/episodic_return", "losses/policy_loss"} <= scalar_tags(run_dir)
    assert os.path.exists(os.path.join(run_dir, "ppo-cartpole.cleanrl_model"))
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))  # a sweep runs it again


# --- saved models, checkpoints, resuming, divergence -------------------------------------------


def choice_args(ppo, runs_dir, *flags):
    """ChoiceEnv (returns that depend on every random draw) in 2 envs, with normalised observations
    and rewards, so that their statistics must be restored too."""
    return cli_args(ppo, ["cartpole", "--env-id", CHOICE_ENV_ID, "--runs-dir", str(runs_dir), "--total-timesteps", "60",
                    "--max-episode-steps", "5", "--num-envs", "2", "--update-timesteps", "12", "--update-epochs", "2",
                    "--num-minibatches", "2", "--gae-lambda", "0.95", "--norm-obs", "--norm-reward", *flags])


# 12 steps per update: an update ends as the envs reset; 10: as their episodes end; 16: in the middle. Two
# collectors: each goes on from the statistics of every step before the checkpoint, where in the uninterrupted
# run it saw the other's last rollout one rollout late, so the run is not the same (its episodes are kept)
SERIAL, PIPELINED, TWO_COLLECTORS = ["--no-pipeline"], ["--pipeline"], ["--pipeline", "--num-collectors", "2"]
RESUME_CASES = [(12, 30, True, SERIAL), (12, 30, True, PIPELINED), (12, 30, False, TWO_COLLECTORS),
                (10, 10, True, SERIAL), (16, 14, False, SERIAL)]


@pytest.mark.parametrize("update_timesteps, checkpoint_at, exact, layout", RESUME_CASES,
                         ids=["after-a-reset", "after-a-reset-pipelined", "after-a-reset-two-collectors",
                              "after-an-episode", "mid-episode"])
@pytest.mark.slow
def test_a_resumed_run_goes_on_as_the_uninterrupted_one(ppo, tmp_path, update_timesteps, checkpoint_at, exact, layout):
    extra = ["--update-timesteps", str(update_timesteps), *layout]
    assert_resume_goes_on_as_the_uninterrupted_run(ppo, lambda runs_dir, *flags: choice_args(ppo, runs_dir, *extra, *flags),
                                                   tmp_path, 60, checkpoint_at, "agent", exact)


@pytest.mark.parametrize("pipeline", [False, True], ids=["serial", "pipelined"])
@pytest.mark.slow
def test_a_paused_run_resumes_as_the_uninterrupted_one(ppo, tmp_path, pipeline):
    # --pause-at-step 30 stops at the update ending at step 36, its budget (and so its lr schedule) untouched
    extra = ["--update-timesteps", "12", "--anneal-lr", "--pipeline" if pipeline else "--no-pipeline"]
    assert_resume_goes_on_as_the_uninterrupted_run(ppo, lambda runs_dir, *flags: choice_args(ppo, runs_dir, *extra, *flags),
                                                   tmp_path, 60, 30, "agent", True, stop_flag="--pause-at-step")


def test_a_bad_checkpoint_falls_back_or_is_refused(ppo, tmp_path, capsys):
    assert_a_bad_checkpoint_falls_back_or_is_refused(
        ppo, lambda runs_dir: choice_args(ppo, runs_dir, "--checkpoint-frequency", "24"), tmp_path, capsys)


@pytest.mark.slow
@pytest.mark.parametrize("pipeline", [False, True], ids=["serial", "pipelined"])
def test_a_killed_run_resumes_from_its_checkpoint(tmp_path, pipeline):
    # killed at its first checkpoint (step 2000), resumed for the 6 updates after it
    argv = ["cartpole", "--total-timesteps", "8000", "--update-timesteps", "1000", "--checkpoint-frequency", "2000",
            "--pipeline" if pipeline else "--no-pipeline"]
    # resumed in this process: a resume from the shell is the SIGTERMed serial run's, with the command it prints
    assert_a_killed_run_resumes("ppo", argv, tmp_path, 8000, from_shell=False)


@pytest.mark.slow
def test_a_saved_model_evaluates_with_its_saved_statistics(ppo, tmp_path):
    trained = ppo.main(short_args(ppo, tmp_path, "--norm-obs", "--save-model", "--eval-episodes", "3"))
    assert read_file(trained["model_path"])["obs_rms"]["count"] == pytest.approx(1e-4 + 1 + 1800)
    evaluated = ppo.evaluate_saved_model(short_args(ppo, tmp_path / "eval", "--norm-obs", "--load-model",
                                                    trained["model_path"], "--eval-episodes", "3"))
    assert evaluated["returns"] == trained["eval_returns"] and evaluated["deterministic"]
    with open(os.path.join(evaluated["run_dir"], "eval.json")) as f:
        assert json.load(f)["returns"] == trained["eval_returns"]
    sampled = ppo.evaluate_saved_model(short_args(ppo, tmp_path / "sampled", "--load-model", trained["model_path"],
                                                  "--eval-episodes", "3", "--eval-stochastic"))
    assert not sampled["deterministic"]  # what sampling draws: test_evaluation_is_greedy_unless_asked_to_sample


@pytest.mark.slow
def test_a_checkpoint_or_a_run_folder_evaluates_as_its_model(ppo, tmp_path, capsys):
    # a finished run's checkpoint holds the model it ended with: the same returns as the saved model,
    # from the checkpoint file, from the run folder (its model), and with no training budget at all
    trained = ppo.main(short_args(ppo, tmp_path, "--norm-obs", "--save-model", "--eval-episodes", "3"))
    flags = ["--norm-obs", "--eval-episodes", "3", "--total-timesteps", "0"]
    for target in (os.path.join(trained["run_dir"], "checkpoint.pt"), trained["run_dir"]):
        evaluated = ppo.evaluate_saved_model(cli_args(ppo, ["cartpole", "--runs-dir", str(tmp_path / "eval"), *flags,
                                                            "--load-model", target]))
        assert evaluated["returns"] == trained["eval_returns"]
    os.remove(trained["model_path"])  # a folder without a model: its checkpoint's
    evaluated = ppo.evaluate_saved_model(cli_args(ppo, ["cartpole", "--runs-dir", str(tmp_path / "eval"), *flags,
                                                        "--load-model", trained["run_dir"]]))
    assert evaluated["returns"] == trained["eval_returns"]
    assert_cli_error(ppo, ["cartpole", "--load-model", __file__], "cannot be read", capsys)
    assert_cli_error(ppo, ["cartpole", "--total-timesteps", "0"], "--total-timesteps must be at least 1", capsys)


def test_a_model_of_another_env_or_script_is_refused_in_one_line(ppo, ppo_continuous, tmp_path, capsys):
    model = ppo.main(short_args(ppo, tmp_path, "--save-model", "--total-timesteps", "100"))["model_path"]
    assert_cli_error(ppo, ["lunarlander", "--load-model", model], "trained on CartPole-v1, not LunarLander-v3", capsys)
    assert_cli_error(ppo_continuous, ["--env-id", "Pendulum-v1", "--load-model", model],
                     "not a model saved by ppo_continuous.py --save-model", capsys)


@pytest.mark.filterwarnings("ignore:invalid value encountered")
@pytest.mark.slow
def test_an_infinite_reward_stops_the_run_naming_the_step(ppo, tmp_path):
    summary = ppo.main(choice_args(ppo, tmp_path, "--env-id", INFINITE_REWARD_ENV_ID, "--total-timesteps", "2000",
                                   "--checkpoint-frequency", "100", "--save-model", "--no-norm-reward"))
    assert summary["failure"].startswith("diverged at step ") and "the last good checkpoint is " in summary["failure"]
    state, _ = read_checkpoint(summary["run_dir"], "ppo.py")
    # each of the 2 envs pays infinity from its 201st step, global step 400
    assert state["global_step"] <= 400 and all(torch.isfinite(v).all() for v in state["agent"].values())
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))
    assert not os.path.exists(summary["model_path"])  # a diverged agent is not saved


@pytest.mark.filterwarnings("ignore:invalid value encountered")
@pytest.mark.slow
def test_an_infinite_reward_stops_a_pipelined_run_and_its_collector(ppo, tmp_path, capsys):
    summary = ppo.main(choice_args(ppo, tmp_path, "--env-id", INFINITE_REWARD_ENV_ID, "--total-timesteps", "4000",
                                   "--checkpoint-frequency", "100", "--no-norm-reward", "--pipeline"))
    assert re.fullmatch(r"diverged at step \d+ \(.*\); the last good checkpoint is .*checkpoint\.pt", summary["failure"])
    assert f"{summary['failure']}; stopping the run at step " in capsys.readouterr().err
    state, _ = read_checkpoint(summary["run_dir"], "ppo.py")
    assert state["global_step"] <= 400 and all(torch.isfinite(v).all() for v in state["agent"].values())
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))
    assert_gone(descendants(os.getpid()))


@pytest.mark.parametrize("vector_mode", ["native", "envpool"])
def test_cartpole_episodes_count_each_real_step_once(ppo, tmp_path, vector_mode):
    # CartPole pays 1 per step: an episode's length equals its return unless an autoreset step were counted
    summary = ppo.main(short_args(ppo, tmp_path, "--num-envs", "4", "--vector-mode", vector_mode,
                                  "--update-timesteps", "400"))
    events = read_events(summary["run_dir"])
    returns = [event.value for event in events.Scalars("charts/episodic_return")]
    lengths = [event.value for event in events.Scalars("charts/episodic_length")]
    assert returns == lengths and len(returns) == summary["episodes"] > 4
    assert sum(lengths) <= summary["global_step"] < sum(lengths) + 4 * 500


def test_evaluation_is_greedy_unless_asked_to_sample(ppo, tmp_path):
    # an actor that prefers action 1 (paid 1 in ChoiceEnv) by a hair: greedy, every 5-step episode
    # returns 5; sampled, the actions the evaluation's draws give, by hand, from softmax([0, 0.01])
    args = choice_args(ppo, tmp_path, "--eval-episodes", "4")
    agent = ppo.Agent(2, 2, 8)
    with torch.no_grad():
        for parameter in agent.actor.parameters():
            parameter.zero_()
        agent.actor[-1].bias.copy_(torch.tensor([0.0, 0.01]))
    writer = SummaryWriter(str(tmp_path / "eval"))
    greedy = evaluate(args, writer, str(tmp_path), *ppo.evaluation_policy(agent, None, args, torch.device("cpu")))
    assert greedy == [5.0] * 4
    sampled = dataclasses.replace(args, eval_stochastic=True)
    probs = torch.softmax(torch.tensor([0.0, 0.01], dtype=torch.float64), -1).numpy()
    rng = np.random.default_rng(args.seed + EVAL_SEED_OFFSET)
    expected = [float(sum(rng.choice(2, p=probs / probs.sum()) for _ in range(5))) for _ in range(4)]
    assert min(expected) < 5.0
    assert evaluate(sampled, writer, str(tmp_path), *ppo.evaluation_policy(agent, None, sampled, torch.device("cpu"))) \
        == expected
    writer.close()


@pytest.mark.slow
def test_capture_video_writes_the_first_envs_episodes(ppo, tmp_path):
    summary = ppo.main(short_args(ppo, tmp_path, "--total-timesteps", "300", "--update-timesteps", "100",
                                  "--capture-video"))
    videos = os.listdir(os.path.join(summary["run_dir"], "videos"))
    assert "rl-video-episode-0.mp4" in videos and "rl-video-episode-1.mp4" in videos


# --- --pipeline: a collector process beside the learner -------------------------------------------


def test_pipeline_hands_over_the_serial_rollouts(ppo, tmp_path):
    args = dataclasses.replace(ppo.PRESETS["lunarlander-fast"].args, env_id="CartPole-v1", num_envs=2,
                               update_timesteps=256, norm_obs=True, runs_dir=str(tmp_path))
    assert_pipeline_hands_over_serial_rollouts(ppo, args, ppo.Agent(4, 2, 64), 4)


@pytest.mark.slow
def test_pipelined_run_logs_every_tag_and_lags_one_update(ppo, tmp_path):
    before = shared_memory_entries()
    summary = ppo.main(short_args(ppo, tmp_path, "--num-envs", "2", "--pipeline", "--update-timesteps", "300",
                                  "--norm-obs", "--save-model"))
    assert summary["updates"] == 6 and summary["global_step"] >= 1700 and summary["failure"] is None
    assert TAGS | {"charts/policy_lag"} <= scalar_tags(summary["run_dir"])
    events = read_events(summary["run_dir"])
    assert [event.value for event in events.Scalars("charts/policy_lag")] == [0, 1, 1, 1, 1, 1]
    returns = [event.value for event in events.Scalars("charts/episodic_return")]
    assert returns == pytest.approx(summary["episode_returns"])
    assert_time_shares(summary["run_dir"], overlapping=True)
    # the statistics as of the last rollout handed over, not of the one in flight: 2 first observations
    # and 2 a step over 6 rollouts of 150 steps
    assert torch.load(summary["model_path"], weights_only=True)["obs_rms"]["count"] == pytest.approx(1e-4 + 2 + 1800)
    assert_marked_completed(summary)
    assert_gone(descendants(os.getpid()))
    assert shared_memory_entries() <= before


@pytest.mark.slow
def test_several_collectors_step_their_envs_and_merge_their_statistics(ppo, tmp_path, monkeypatch):
    forked = []

    class Counted(rollouts.Worker):
        def __init__(self, name, *rest):
            super().__init__(name, *rest)
            forked.append(name)

    monkeypatch.setattr(rollouts, "Worker", Counted)
    before = shared_memory_entries()
    flags = ("--num-envs", "4", "--pipeline", "--num-collectors", "2", "--update-timesteps", "300", "--norm-obs",
             "--norm-reward", "--save-model")
    summary = ppo.main(short_args(ppo, tmp_path / "a", *flags))
    assert forked == ["collector", "collector"] and summary["updates"] == 6 and summary["failure"] is None
    events = read_events(summary["run_dir"])
    assert [event.value for event in events.Scalars("charts/policy_lag")] == [0, 1, 1, 1, 1, 1]
    # merged: every collector's observations of the 6 rollouts handed over, 4 first ones and 4 a step over 75 steps
    saved = torch.load(summary["model_path"], weights_only=True)["obs_rms"]
    assert saved["count"] == pytest.approx(1e-4 + 4 + 6 * 300)
    # the checkpoint keeps each collector's acting stream; a layout's run is reproducible
    state, _ = read_checkpoint(summary["run_dir"], "ppo.py")
    assert len(state["collector"]["acting_rngs"]) == 2 and state["collector"]["return_count"] > 1000
    again = ppo.main(short_args(ppo, tmp_path / "b", *flags))
    assert again["episode_returns"] == summary["episode_returns"]
    one = ppo.main(short_args(ppo, tmp_path / "c", "--num-envs", "4", "--pipeline", "--update-timesteps", "300",
                              "--norm-obs", "--norm-reward"))  # one collector
    assert one["episode_returns"] != summary["episode_returns"]  # each collector acts with its own stream
    assert_gone(descendants(os.getpid()))
    assert shared_memory_entries() <= before


@pytest.mark.slow
def test_serial_run_logs_no_lag(ppo, tmp_path):
    summary = ppo.main(short_args(ppo, tmp_path))
    assert {event.value for event in read_events(summary["run_dir"]).Scalars("charts/policy_lag")} == {0}


def test_an_env_that_raises_in_the_collector_stops_the_run(ppo, tmp_path, capsys):
    # the rollouts it handed over before, 20 steps each
    args = dataclasses.replace(short_args(ppo, tmp_path, "--pipeline", "--update-timesteps", "20"),
                               env_id=FAILING_ENV_ID)
    assert_a_raising_env_stops_the_run(ppo, args, capsys, updates=2)


@pytest.mark.slow
@pytest.mark.parametrize("vector_mode", ["sync", "async"])
@pytest.mark.usefixtures("compiled_processes")  # the default update, compiled: a Ctrl-C while it compiles
def test_ctrl_c_stops_the_pipeline_cleanly(tmp_path, vector_mode):
    before = shared_memory_entries()
    returncode, out, err, run_dir = interrupt_run(
        "ppo", ["cartpole", "--pipeline", "--num-envs", "2", "--vector-mode", vector_mode, "--save-model"], tmp_path)
    assert returncode == 130 and "Traceback" not in err, err
    assert {"charts/episodic_return", "losses/policy_loss", "charts/policy_lag"} <= scalar_tags(run_dir)
    assert os.path.exists(os.path.join(run_dir, "ppo-cartpole.cleanrl_model"))
    assert shared_memory_entries() <= before


@pytest.mark.slow
def test_sigterm_checkpoints_at_the_step_it_stopped_and_resumes_there(tmp_path):
    # to the script alone, as Kubernetes and `kill` send it; the second, a moment later, lands
    # while the checkpoint is being written and leaves it whole
    assert_a_terminated_run_resumes_where_it_stopped("ppo", ["cartpole", "--num-envs", "2", "--no-pipeline"], tmp_path, 3000,
                                                     signals=2)


@pytest.mark.slow
@pytest.mark.parametrize("layout", [["--vector-mode", "async"], ["--vector-mode", "split"], ["--num-collectors", "2"]],
                         ids=["async", "split", "two-collectors"])
def test_sigterm_to_every_process_of_a_pipelined_run_stops_it_the_same_way(tmp_path, layout):
    # as Slurm and systemd send it: the learner, its collectors and their env processes (two async, one split helper)
    # resumed in this process: the serial run above is resumed from the shell with the command it printed
    assert_a_terminated_run_resumes_where_it_stopped(
        "ppo", ["cartpole", "--num-envs", "2", *layout, "--pipeline"], tmp_path, 3000, group=True, from_shell=False)


def test_a_run_folder_that_can_no_longer_be_written_stops_the_run_in_one_line(ppo, tmp_path, monkeypatch, capsys):
    # the event file's disk fills after the first checkpoint: TensorBoard's writer raises ENOSPC
    args = short_args(ppo, tmp_path, "--checkpoint-frequency", "500", "--pipeline", "--save-model")
    real_add_scalar = SummaryWriter.add_scalar

    def add_scalar(self, tag, *rest, **kwargs):
        if glob.glob(os.path.join(str(tmp_path), "*", "checkpoint.pt")) and tag == "losses/value_loss":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_add_scalar(self, tag, *rest, **kwargs)

    monkeypatch.setattr(SummaryWriter, "add_scalar", add_scalar)
    summary = ppo.main(args)
    checkpoint = os.path.join(summary["run_dir"], "checkpoint.pt")
    assert summary["failure"] == (f"cannot write the run folder at step {summary['global_step']} (No space left on "
                                  f"device); the last checkpoint, {checkpoint}, is kept")
    assert capsys.readouterr().err.strip().splitlines()[-1] == summary["failure"]
    # the checkpoint after the first update, the only one written before the second update's log failed
    kept = read_checkpoint(summary["run_dir"], "ppo.py")[0]
    assert kept["updates"] == 1 and 500 <= kept["global_step"] < summary["global_step"]
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))
    assert_gone(descendants(os.getpid()))  # the collector stopped


@pytest.mark.slow
def test_an_event_file_that_cannot_grow_stops_the_run_in_one_line(tmp_path):
    # files held under 20 KB: TensorBoard's writer thread fails on the event file after about 5k
    # steps; the loop gets the error at its next log and ends in one line, with no thread's traceback
    process = subprocess.run([sys.executable, os.path.join(ROOT, "cleanrl_style", "ppo.py"), "cartpole", "--runs-dir",
                              str(tmp_path), "--total-timesteps", "300000", "--checkpoint-frequency", "0"],
                             capture_output=True, text=True, timeout=300, preexec_fn=file_size_limit(20_000))
    assert process.returncode == 1 and "Traceback" not in process.stderr, process.stderr
    line = process.stderr.strip().splitlines()[-1]
    assert re.fullmatch(r"cannot write the run folder at step \d+ \(File too large\); no checkpoint was written", line)
    (run_dir,) = glob.glob(os.path.join(str(tmp_path), "*"))
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))


def test_a_model_that_cannot_be_written_fails_the_run_in_one_line(ppo, tmp_path, monkeypatch):
    def full(*arguments, **kwargs):
        raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))

    monkeypatch.setattr(training, "save_model", full)
    summary = ppo.main(short_args(ppo, tmp_path, "--save-model", "--eval-episodes", "1"))
    assert summary["failure"] == (f"cannot write the run folder at step {summary['global_step']} (Disk quota "
                                  f"exceeded); the last checkpoint, {summary['checkpoint']}, is kept")
    assert summary["eval_returns"] is None and not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))


@pytest.mark.slow
def test_a_killed_collector_stops_the_learner_with_one_line(tmp_path):
    assert_a_killed_worker_stops_the_run("ppo", ["cartpole"], tmp_path, "collector")


@pytest.mark.slow
@pytest.mark.parametrize("layout, workers", [(["--vector-mode", "sync"], 1), (["--vector-mode", "async"], 3),
                                             (["--num-collectors", "2"], 2)], ids=["sync", "async", "two-collectors"])
def test_a_killed_learner_takes_its_collector_with_it(tmp_path, layout, workers):
    # the collector, with async its two env processes; or both collectors
    assert_a_killed_learner_takes_its_workers("ppo", ["cartpole", "--num-envs", "2", *layout], tmp_path, workers)


# --- learning -----------------------------------------------------------------------------------


# The `cartpole` preset (the report's LunarLander setting on CartPole) at 100k steps, on seeds
# 1-20: a best 100-episode mean of 369.0 to 488.1 and 39 to 127 episodes at the 500-step limit,
# where the last-100 mean (369.0 to 488.1) depends more on where the run happens to stop
# (benchmarks/results/learning_bars.md). The bars sit at about two thirds and two fifths of the
# lowest; random play averages about 22 and never reaches 500.
CARTPOLE_BEST_MEAN_BAR = 250
CARTPOLE_FULL_EPISODES_BAR = 15


def test_cartpole_bars_lie_below_every_measured_seed():
    assert_bars_below_every_measured_seed("ppo:cartpole", CARTPOLE_BEST_MEAN_BAR, CARTPOLE_FULL_EPISODES_BAR)


@pytest.mark.compiled
@pytest.mark.slow
def test_cartpole_learns(ppo, tmp_path, learning_seed):
    summary = ppo.main(*ppo.cli(["cartpole", "--seed", str(learning_seed), "--total-timesteps", "100000",
                                "--runs-dir", str(tmp_path)]))
    assert_cartpole_learned(summary, CARTPOLE_BEST_MEAN_BAR, CARTPOLE_FULL_EPISODES_BAR)
