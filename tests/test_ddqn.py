"""Tests of cleanrl_style/ddqn.py: the maths on hand-built inputs, the loop on a hand-countable
environment, the CLI, the TensorBoard file, interruption and one learning run."""

import copy
import dataclasses
import functools
import json
import os
import re
import sys

import numpy as np
import pytest
import torch

from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing.checkpoints import read_checkpoint
from cleanrl_style.plumbing.evaluation import EVAL_SEED_OFFSET, evaluate
from cleanrl_style.plumbing.gradients import GradientStep
from cleanrl_style.plumbing.numpy_nets import NumpyForward, acting_forward
from helpers import (CHOICE_ENV_ID, COMMON_BAD_INPUTS, COUNTING_ENV_ID, FAILING_ENV_ID, INFINITE_REWARD_ENV_ID,
                     assert_a_bad_checkpoint_falls_back_or_is_refused, assert_a_full_disk_stops_the_run_keeping_the_checkpoint_before,
                     assert_a_killed_learner_takes_its_workers, assert_a_terminated_run_resumes_where_it_stopped,
                     assert_a_killed_run_resumes, assert_a_killed_worker_stops_the_run, assert_a_raising_env_stops_the_run,
                     assert_bars_below_every_measured_seed, assert_cartpole_learned, assert_cli_error, assert_gone,
                     assert_marked_completed, assert_presets_are_valid, assert_resume_goes_on_as_the_uninterrupted_run,
                     assert_seed_determines_run, assert_split_runs_as_sync, assert_time_shares, cli_args, descendants, interrupt_run, read_events,
                     run_from_shell, scalar_tags, shared_memory_entries, text_tags)

TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/epsilon",
    "charts/SPS",
    "losses/td_loss",
    "losses/q_values",
    "charts/episodic_return_by_episode",
    "charts/time_env",
    "charts/time_act",
    "charts/time_update",
}


def short_args(ddqn, tmp_path, *flags):
    """A CartPole run of 1200 steps with 300 gradient steps: enough for every tag."""
    return cli_args(ddqn, ["cartpole", "--runs-dir", str(tmp_path), "--total-timesteps", "1200", *flags])


# --- replay buffer ----------------------------------------------------------------------------


def test_replay_buffer_wraps_around_oldest_first(ddqn):
    rb = ddqn.ReplayBuffer(capacity=5, obs_dim=1, seed=0)
    for start in (0, 3):  # 3 transitions, then 4 more: 7 in a buffer of 5
        values = np.arange(start, start + (3 if start == 0 else 4), dtype=np.float32)
        rb.add(values[:, None], values.astype(np.int64), values, values[:, None] + 0.5, np.zeros_like(values))
    # slots 0 and 1 were overwritten by transitions 5 and 6; 2, 3, 4 hold the surviving 2, 3, 4
    assert rb.size == 5 and rb.pos == 2
    np.testing.assert_array_equal(rb.obs[:, 0], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(rb.actions, [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(rb.next_obs[:, 0], [5.5, 6.5, 2.5, 3.5, 4.5])


def test_replay_buffer_samples_only_stored_rows_whole(ddqn):
    rb = ddqn.ReplayBuffer(capacity=100, obs_dim=2, seed=0)
    values = np.arange(10, dtype=np.float32)
    rb.add(np.stack([values, -values], 1), values.astype(np.int64), values * 10, np.stack([values + 1, values], 1),
           (values == 9).astype(np.float32))
    obs, actions, rewards, next_obs, terminations = rb.sample(1000)
    assert obs.shape == (1000, 2) and obs.dtype == np.float32 and actions.dtype == np.int64
    rows = obs[:, 0]
    assert set(rows.tolist()) == set(range(10))  # never an empty slot, every stored row reachable
    np.testing.assert_array_equal(actions, rows)
    np.testing.assert_array_equal(rewards, rows * 10)
    np.testing.assert_array_equal(next_obs[:, 0], rows + 1)
    np.testing.assert_array_equal(terminations, (rows == 9).astype(np.float32))


# --- schedules and targets --------------------------------------------------------------------


def test_epsilon_decays_per_episode_down_to_its_floor(ddqn):
    assert ddqn.epsilon_at(0, 1.0, 0.0, 0.98) == 1.0
    assert ddqn.epsilon_at(2, 1.0, 0.0, 0.98) == pytest.approx(0.9604)
    assert ddqn.epsilon_at(10, 0.5, 0.1, 0.5) == 0.1
    assert ddqn.epsilon_at(1, 0.5, 0.1, 0.5) == 0.25
    assert ddqn.epsilon_at(1000, 1.0, 0.05, 1.0) == 1.0


def test_targets_on_a_hand_built_batch(ddqn):
    # transition 0: ordinary; 1: terminal (no bootstrap); 2: truncated by the time limit (bootstraps)
    rewards = torch.tensor([1.0, 2.0, 3.0])
    terminations = torch.tensor([0.0, 1.0, 0.0])
    next_q_target = torch.tensor([[10.0, 20.0], [5.0, 7.0], [4.0, 1.0]])
    next_q_online = torch.tensor([[3.0, 0.0], [0.0, 1.0], [0.0, 9.0]])  # picks a'=0, 1, 1
    double = ddqn.td_target(rewards, terminations, next_q_target, 0.5, next_q_online)
    torch.testing.assert_close(double, torch.tensor([1.0 + 0.5 * 10.0, 2.0, 3.0 + 0.5 * 1.0]))
    vanilla = ddqn.td_target(rewards, terminations, next_q_target, 0.5)
    torch.testing.assert_close(vanilla, torch.tensor([1.0 + 0.5 * 20.0, 2.0, 3.0 + 0.5 * 4.0]))


def test_acting_follows_the_q_network_and_the_optimizer(ddqn):
    torch.manual_seed(0)
    q_network = ddqn.QNetwork(4, 3, 16)
    acting = acting_forward(q_network.network, 4, "the Q network", reference=q_network)
    assert isinstance(acting, NumpyForward)
    obs = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)
    np.testing.assert_allclose(acting(obs), q_network(torch.from_numpy(obs)).detach().numpy(), rtol=1e-5, atol=1e-6)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=0.1)
    q_network(torch.from_numpy(obs)).sum().backward()
    optimizer.step()  # in place: the numpy views see it without a sync
    np.testing.assert_allclose(acting(obs), q_network(torch.from_numpy(obs)).detach().numpy(), rtol=1e-5, atol=1e-6)


def td_step(ddqn, q_network, target_network, optimizer, args, compile=False) -> GradientStep:
    """The script's gradient step on its own loss, as main builds it."""
    return GradientStep(functools.partial(ddqn.td_loss, q_network, target_network, args), q_network, optimizer,
                        compile=compile)


def test_gamma_discounts_the_bootstrapped_value_by_hand(ddqn):
    # one transition per row: reward 1, the target network values s' at [2, 6], the online one picks action 1
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 2, 16), ddqn.QNetwork(4, 2, 16)
    obs, actions = torch.randn(3, 4), torch.tensor([0, 1, 0])
    rewards, next_obs, terminations = torch.ones(3), torch.randn(3, 4), torch.tensor([0.0, 0.0, 1.0])
    with torch.no_grad():
        q_taken = torch.stack([q_network(obs)[i, int(actions[i])] for i in range(3)])
        online, target = q_network(next_obs), target_network(next_obs)
    for gamma in (0.0, 0.5, 0.99):
        args = dataclasses.replace(ddqn.Args(), gamma=gamma)
        loss, _ = ddqn.td_loss(q_network, target_network, args, obs, actions, rewards, next_obs, terminations)
        targets = [1.0 + gamma * (1 - float(terminations[i])) * float(target[i, int(online[i].argmax())])
                   for i in range(3)]
        assert loss.item() == pytest.approx(float(np.mean([(float(q) - y) ** 2 for q, y in zip(q_taken, targets)])),
                                            rel=1e-5)


def test_the_huber_loss_is_smooth_l1_of_the_td_errors_by_hand(ddqn):
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 2, 16), ddqn.QNetwork(4, 2, 16)
    obs, actions, next_obs = torch.randn(6, 4), torch.randint(0, 2, (6,)), torch.randn(6, 4)
    rewards, terminations = torch.tensor([3.0, -2.0, 0.1, 0.0, 5.0, -0.4]), torch.zeros(6)
    with torch.no_grad():
        q_taken = [float(q_network(obs)[i, int(actions[i])]) for i in range(6)]
        online, target = q_network(next_obs), target_network(next_obs)
        targets = [float(rewards[i]) + 0.99 * float(target[i, int(online[i].argmax())]) for i in range(6)]
    errors = [q - y for q, y in zip(q_taken, targets)]
    assert any(abs(e) > 1 for e in errors) and any(abs(e) < 1 for e in errors)  # both branches of the Huber loss
    huber = np.mean([0.5 * e * e if abs(e) < 1 else abs(e) - 0.5 for e in errors])
    for flag, expected in ((True, huber), (False, np.mean([e * e for e in errors]))):
        args = dataclasses.replace(ddqn.Args(), huber=flag)
        loss, _ = ddqn.td_loss(q_network, target_network, args, obs, actions, rewards, next_obs, terminations)
        assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_tau_moves_the_target_that_share_of_the_way_to_the_online_network(ddqn):
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 2, 8), ddqn.QNetwork(4, 2, 8)
    before = {k: v.clone() for k, v in target_network.state_dict().items()}
    ddqn.sync_target(target_network, q_network, 0.25)
    for key, value in target_network.state_dict().items():
        torch.testing.assert_close(value, 0.25 * q_network.state_dict()[key] + 0.75 * before[key])
    ddqn.sync_target(target_network, q_network, 1.0)  # the report's sync: a copy
    for key, value in target_network.state_dict().items():
        assert torch.equal(value, q_network.state_dict()[key])


@pytest.mark.slow
def test_a_polyak_target_lags_where_a_copied_one_matches(ddqn, tmp_path):
    # after a run the copied target equals the online network at its last sync; a Polyak one does not
    copied = ddqn.main(short_args(ddqn, tmp_path / "copied", "--target-network-frequency", "1"))["objects"]
    polyak = ddqn.main(short_args(ddqn, tmp_path / "polyak", "--target-network-frequency", "1", "--tau", "0.01"))
    polyak = polyak["objects"]
    for objects, same in ((copied, True), (polyak, False)):
        pairs = zip(objects["q_network"].state_dict().values(), objects["target_network"].state_dict().values())
        assert all(torch.equal(a, b) for a, b in pairs) == same


def test_the_learning_rate_anneals_to_0_over_the_step_budget(ddqn, tmp_path):
    assert ddqn.annealed_lr(1e-3, 0, 1000) == 1e-3 and ddqn.annealed_lr(1e-3, 250, 1000) == pytest.approx(7.5e-4)
    assert ddqn.annealed_lr(1e-3, 1200, 1000) == 0.0
    # paused about halfway: the step size the last gradient step took (one every 4 env steps) is that step's share
    summary = ddqn.main(short_args(ddqn, tmp_path, "--anneal-lr", "--learning-rate", "0.002", "--pause-at-step", "601"))
    state, _ = read_checkpoint(summary["run_dir"], "ddqn.py")
    last_gradient_step = state["global_step"] - state["global_step"] % 4
    assert 600 <= last_gradient_step < 700
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.002 * (1 - last_gradient_step / 1200))


@pytest.mark.slow
def test_the_gradient_clip_reaches_the_gradient_step(ddqn, tmp_path, monkeypatch):
    # plumbing's GradientStep clips to the norm it is given (tests/test_gradients.py): the script gives it the flag
    given = []
    real = ddqn.GradientStep

    def recording(loss, network, optimizer, max_grad_norm=None, **kwargs):
        given.append(max_grad_norm)
        return real(loss, network, optimizer, max_grad_norm, **kwargs)

    monkeypatch.setattr(ddqn, "GradientStep", recording)
    ddqn.main(short_args(ddqn, tmp_path / "clipped", "--max-grad-norm", "0.5"))
    ddqn.main(short_args(ddqn, tmp_path / "plain"))
    assert given == [0.5, None]


@pytest.mark.slow
def test_the_learning_rate_and_the_width_take_effect(ddqn, tmp_path):
    summary = ddqn.main(short_args(ddqn, tmp_path, "--learning-rate", "0.002", "--hidden-size", "16"))
    q_network = summary["objects"]["q_network"]
    # the report's network: one hidden layer of that width, then a Q value per action
    assert [layer.out_features for layer in q_network.modules() if isinstance(layer, torch.nn.Linear)] == [16, 2]
    state, _ = read_checkpoint(summary["run_dir"], "ddqn.py")
    assert [group["lr"] for group in state["optimizer"]["param_groups"]] == [0.002]
    assert [p.shape[0] for p in state["q_network"].values()][:1] == [16]  # the saved network is that width too


def test_gradient_step_descends_the_td_loss(ddqn):
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 2, 16), ddqn.QNetwork(4, 2, 16)
    step = td_step(ddqn, q_network, target_network, torch.optim.SGD(q_network.parameters(), lr=0.01),
                   dataclasses.replace(ddqn.Args(), gamma=0.9))
    batch = (torch.randn(8, 4), torch.randint(0, 2, (8,)), torch.randn(8), torch.randn(8, 4), torch.zeros(8))
    with torch.no_grad():  # Double DQN's target by hand: the target network's value of the online argmax
        online, target = q_network(batch[3]), target_network(batch[3])
        targets = torch.stack([batch[2][i] + 0.9 * target[i, int(online[i].argmax())] for i in range(8)])
        q_taken = torch.stack([q_network(batch[0])[i, int(batch[1][i])] for i in range(8)])
    stats = step(*batch)
    torch.testing.assert_close(stats["td_loss"], torch.mean((q_taken - targets) ** 2))
    torch.testing.assert_close(stats["q_values"], q_taken.mean())
    assert step(*batch)["td_loss"] < stats["td_loss"]  # a small step against the gradient lowers the same batch's loss


def test_the_gradient_step_takes_the_target_it_is_told(ddqn):
    # the online network's argmax and the target network's disagree on the next state: the loss
    # before the step is the MSE to van Hasselt's target, or with double_q=False to the max over the target
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 2, 16), ddqn.QNetwork(4, 2, 16)
    batch = (torch.randn(32, 4), torch.randint(0, 2, (32,)), torch.randn(32), torch.randn(32, 4), torch.zeros(32))
    with torch.no_grad():
        q_taken = q_network(batch[0]).gather(1, batch[1].unsqueeze(1)).squeeze(1)
        next_target, next_online = target_network(batch[3]), q_network(batch[3])
        assert (next_online.argmax(1) != next_target.argmax(1)).any()
    for double_q, next_value in [(True, next_target.gather(1, next_online.argmax(1, keepdim=True)).squeeze(1)),
                                 (False, next_target.max(1).values)]:
        network = ddqn.QNetwork(4, 2, 16)
        network.load_state_dict(q_network.state_dict())
        optimizer = torch.optim.SGD(network.parameters(), lr=0.0)  # the loss as it was, the weights left alone
        args = dataclasses.replace(ddqn.Args(), gamma=0.9, double_q=double_q)
        stats = td_step(ddqn, network, target_network, optimizer, args)(*batch)
        torch.testing.assert_close(stats["td_loss"], torch.mean((q_taken - (batch[2] + 0.9 * next_value)) ** 2))


def replay_batches(rng, count: int, obs_dim: int = 4, n_actions: int = 3):
    """Random replay batches of 64 with 5% terminations."""
    return [(torch.from_numpy(rng.normal(size=(64, obs_dim)).astype(np.float32)), torch.from_numpy(rng.integers(0, n_actions, 64)),
             torch.from_numpy(rng.normal(size=64).astype(np.float32)), torch.from_numpy(rng.normal(size=(64, obs_dim)).astype(np.float32)),
             torch.from_numpy((rng.random(64) < 0.05).astype(np.float32))) for _ in range(count)]


@pytest.mark.compiled
@pytest.mark.slow
@pytest.mark.parametrize("double_q", [True, False], ids=["double-q", "max-over-target"])
def test_the_compiled_gradient_step_is_the_eager_one(ddqn, double_q):
    # 30 Adam steps on random replay batches, a LayerNorm away from the identity, a target synced at
    # step 15 in place (as the loop does): the same losses, mean Q-values and weights either way
    torch.manual_seed(0)
    q_network, target_network = ddqn.QNetwork(4, 3, 32), ddqn.QNetwork(4, 3, 32)
    with torch.no_grad():
        q_network.network[1].weight.uniform_(0.5, 1.5)
        q_network.network[1].bias.uniform_(-0.3, 0.3)
    reference, reference_target = copy.deepcopy(q_network), copy.deepcopy(target_network)
    args = dataclasses.replace(ddqn.Args(), double_q=double_q)
    compiled = td_step(ddqn, q_network, target_network, torch.optim.Adam(q_network.parameters(), lr=1e-3, fused=True),
                       args, compile=True)
    eager = td_step(ddqn, reference, reference_target, torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True),
                    args)
    for i, batch in enumerate(replay_batches(np.random.default_rng(0), 30)):
        if i == 15:
            target_network.load_state_dict(q_network.state_dict())
            reference_target.load_state_dict(reference.state_dict())
        stats, eager_stats = compiled(*batch), eager(*batch)
        for name, value in eager_stats.items():
            assert stats[name].item() == pytest.approx(value.item(), rel=1e-5, abs=1e-6), name
    assert compiled.compiled is not None
    for mine, theirs in zip(q_network.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), atol=1e-5)


def test_steps_crossed_counts_every_multiple_in_a_jump(ddqn):
    assert ddqn.steps_crossed(0, 4, 4) == 1
    assert ddqn.steps_crossed(3, 4, 4) == 1
    assert ddqn.steps_crossed(4, 7, 4) == 0
    assert ddqn.steps_crossed(0, 16, 4) == 4  # 16 envs stepping at once with f=4: four gradient steps
    assert ddqn.steps_crossed(5, 5, 4) == 0  # a step of autoresets only


# --- the loop on a hand-countable environment -----------------------------------------------


def counting_args(ddqn, tmp_path, **fields):
    base = dict(env_id=COUNTING_ENV_ID, num_envs=2, seed=1, runs_dir=str(tmp_path), total_episodes=6,
                max_episode_steps=100, buffer_size=1000, batch_size=1, learning_starts=10**6)
    return dataclasses.replace(ddqn.Args(), **{**base, **fields})


def stored_transitions(rb):
    return rb.obs[: rb.size], rb.next_obs[: rb.size], rb.rewards[: rb.size], rb.terminations[: rb.size]


@pytest.mark.parametrize("vector_mode, pipeline", [("sync", False), ("async", False), ("sync", True)])
def test_autoreset_boundaries_match_a_hand_count(ddqn, tmp_path, vector_mode, pipeline):
    # env 0 (L=3) ends at vector steps 3, 7, 11; env 1 (L=4) at 4, 9, 14; each end is followed by
    # one autoreset step that is no transition. Six episodes end at step 14, after 11 + 12 transitions.
    # With --pipeline the collector process stores them into the shared memory that the test reads.
    summary = ddqn.main(counting_args(ddqn, tmp_path, vector_mode=vector_mode, pipeline=pipeline))
    assert summary["episode_returns"] == [6.0, 10.0, 6.0, 10.0, 6.0, 10.0]
    assert summary["global_step"] == 23
    assert summary["episode_steps"] == [6, 7, 12, 15, 18, 23]
    assert (summary["best_recent_return"], summary["best_recent_return_episode"],
            summary["best_recent_return_step"]) == (8.0, 6, 23)
    obs, next_obs, rewards, terminations = stored_transitions(summary["objects"]["replay_buffer"])
    assert len(obs) == 23
    np.testing.assert_array_equal(next_obs[:, :2], obs[:, :2])  # same env, same episode
    np.testing.assert_array_equal(next_obs[:, 2], obs[:, 2] + 1)  # one step on: never a reset
    np.testing.assert_array_equal(rewards, next_obs[:, 2])
    np.testing.assert_array_equal(terminations, next_obs[:, 2] == next_obs[:, 0])


def test_truncation_is_stored_as_not_terminal(ddqn, tmp_path):
    # a time limit of 3 cuts env 1's 4-step episodes: truncated, so its flag stays 0
    summary = ddqn.main(counting_args(ddqn, tmp_path, max_episode_steps=3, total_episodes=4))
    assert summary["episode_returns"] == [6.0, 6.0, 6.0, 6.0]
    obs, next_obs, _, terminations = stored_transitions(summary["objects"]["replay_buffer"])
    ends = next_obs[:, 2] == 3
    np.testing.assert_array_equal(terminations[ends], next_obs[ends, 0] == 3)
    assert terminations[ends].sum() == 2 and (~terminations[ends].astype(bool)).sum() == 2


def test_total_timesteps_stops_before_total_episodes(ddqn, tmp_path):
    summary = ddqn.main(counting_args(ddqn, tmp_path, num_envs=1, total_timesteps=5, total_episodes=100))
    assert summary["global_step"] == 5 and summary["episodes"] == 1  # one 3-step episode, then 2 steps


def loop_args(ddqn, runs_dir, *flags):
    """ChoiceEnv in one env: 40 steps of 5-step episodes, batches of 4, a gradient step every 2 steps."""
    return cli_args(ddqn, ["--env-id", CHOICE_ENV_ID, "--runs-dir", str(runs_dir), "--total-timesteps", "40",
                           "--max-episode-steps", "5", "--batch-size", "4", "--buffer-size", "40", "--train-frequency", "2",
                           "--epsilon-decay", "0.7", "--start-e", "0.9", "--end-e", "0.1", *flags])


@pytest.mark.parametrize("learning_starts, steps", [(0, 20 - 1), (20, 20 - 9)])
def test_learning_starts_after_learning_starts_steps(ddqn, tmp_path, learning_starts, steps):
    # a gradient step per multiple of f=2 crossed from the vector step that first meets the start (and
    # a batch of 4 stored: at step 4): from step 3 (multiple 1 of 20 crossed before) or step 19 (9)
    summary = ddqn.main(loop_args(ddqn, tmp_path, "--learning-starts", str(learning_starts)))
    assert summary["global_step"] == 40 and summary["gradient_steps"] == steps


def test_the_target_network_is_synced_every_c_environment_steps(ddqn, tmp_path):
    # C=8: synced at step 40 after that step's gradient step, the target is the online network; synced
    # at 40 before the gradient step of 42, it is not. C=16: last synced at 32, the target is the
    # online network of the same run stopped at 32. Never synced (C beyond the run), it is the
    # network as it was made
    def weights_equal(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))

    def run(folder, every, *flags):
        return ddqn.main(loop_args(ddqn, tmp_path / folder, "--target-network-frequency", str(every), *flags))["objects"]

    at_40 = run("a", 8)
    assert weights_equal(at_40["q_network"], at_40["target_network"])
    after_40 = run("b", 8, "--total-timesteps", "42")
    assert not weights_equal(after_40["q_network"], after_40["target_network"])
    every_16, stopped_at_32 = run("c", 16), run("d", 16, "--total-timesteps", "32")
    assert weights_equal(every_16["target_network"], stopped_at_32["q_network"])
    assert not weights_equal(every_16["target_network"], every_16["q_network"])
    never = run("e", 1000)
    torch.manual_seed(1)  # as the run seeds torch before it makes the online network, the target's copy
    assert weights_equal(never["target_network"], ddqn.QNetwork(2, 2, 64))
    assert not weights_equal(never["target_network"], never["q_network"])


def test_epsilon_decays_once_per_episode_in_the_loop(ddqn, tmp_path):
    summary = ddqn.main(loop_args(ddqn, tmp_path))
    logged = read_events(summary["run_dir"]).Scalars("charts/epsilon")
    assert [event.step for event in logged] == summary["episode_steps"] == [5, 10, 15, 20, 25, 30, 35, 40]
    assert [event.value for event in logged] == pytest.approx([max(0.1, 0.9 * 0.7**k) for k in range(1, 9)])


def test_the_loop_takes_the_target_double_q_names(ddqn, tmp_path, monkeypatch):
    # eager, every gradient step calls the script's td_loss (compiled, only its tracing would)
    told = []
    td_loss = ddqn.td_loss

    def recorded(q_network, target_network, args, *batch):
        told.append(args.double_q)
        return td_loss(q_network, target_network, args, *batch)

    monkeypatch.setattr(ddqn, "td_loss", recorded)
    for flag, double_q in [("--double-q", True), ("--no-double-q", False)]:
        told.clear()
        summary = ddqn.main(loop_args(ddqn, tmp_path / flag, flag, "--no-compile"))
        assert told == [double_q] * summary["gradient_steps"] and told


@pytest.mark.compiled
@pytest.mark.slow
def test_a_q_network_without_layer_norm_and_a_huber_loss_train_as_written(ddqn, tmp_path, monkeypatch, capsys):
    # the default run (compiled, on the CPU) learns with the script's network and loss as they stand
    def weights(summary):
        return torch.cat([p.detach().ravel() for p in summary["objects"]["q_network"].parameters()])

    plain = ddqn.main(loop_args(ddqn, tmp_path / "plain"))

    class PlainQNetwork(torch.nn.Module):
        def __init__(self, obs_dim, n_actions, hidden_size):
            super().__init__()
            self.network = torch.nn.Sequential(torch.nn.Linear(obs_dim, hidden_size), torch.nn.ReLU(),
                                               torch.nn.Linear(hidden_size, n_actions))

        def forward(self, x):
            return self.network(x)

    def huber_loss(q_network, target_network, args, obs, actions, rewards, next_obs, terminations):
        with torch.no_grad():
            targets = ddqn.td_target(rewards, terminations, target_network(next_obs), args.gamma, q_network(next_obs))
        q_taken = q_network(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = torch.nn.functional.smooth_l1_loss(q_taken, targets)
        return loss, {"td_loss": loss.detach(), "q_values": q_taken.detach().mean()}

    monkeypatch.setattr(ddqn, "QNetwork", PlainQNetwork)
    no_norm = ddqn.main(loop_args(ddqn, tmp_path / "no-norm", "--save-model"))
    assert "in torch" not in capsys.readouterr().err  # acting derived from the new layers, and agreed
    assert set(no_norm["objects"]["q_network"].state_dict()) == {"network.0.weight", "network.0.bias",
                                                                 "network.2.weight", "network.2.bias"}
    assert len(weights(no_norm)) != len(weights(plain))
    mse = weights(no_norm)
    monkeypatch.setattr(ddqn, "td_loss", huber_loss)
    huber = ddqn.main(loop_args(ddqn, tmp_path / "huber"))
    assert not torch.allclose(weights(huber), mse)
    # the same Huber run with the eager update: the compiled one took the same steps
    eager = ddqn.main(loop_args(ddqn, tmp_path / "huber-eager", "--no-compile"))
    torch.testing.assert_close(weights(huber), weights(eager), atol=1e-5, rtol=1e-4)


def test_the_run_flags_take_effect(ddqn, tmp_path):
    summary = ddqn.main(loop_args(ddqn, tmp_path, "--exp-name", "mine", "--torch-threads", "2",
                                  "--no-torch-deterministic"))
    assert os.path.basename(summary["run_dir"]).startswith(f"{CHOICE_ENV_ID}__mine__1__")
    assert torch.get_num_threads() == 2 and not torch.backends.cudnn.deterministic
    ddqn.main(loop_args(ddqn, tmp_path / "again"))  # the defaults: one thread, deterministic
    assert torch.get_num_threads() == 1 and torch.backends.cudnn.deterministic


# --- presets and command line -----------------------------------------------------------------

CARTPOLE = dict(env_id="CartPole-v1", learning_rate=1e-3, batch_size=16, buffer_size=1000, target_network_frequency=10,
                train_frequency=4, start_e=1.0, end_e=0.0, epsilon_decay=0.98, total_episodes=500,
                max_episode_steps=500, gamma=0.99, hidden_size=64, num_envs=1, double_q=True, pipeline=False)
LUNARLANDER = dict(env_id="LunarLander-v3", learning_rate=1e-4, batch_size=64, buffer_size=2000,
                   target_network_frequency=40, train_frequency=4, start_e=1.0, end_e=0.0, epsilon_decay=0.99,
                   learning_starts=10_000, total_episodes=1000, max_episode_steps=2000, gamma=0.99, hidden_size=64,
                   num_envs=1, double_q=True, pipeline=False)
REPORT_PRESETS = {
    "cartpole": CARTPOLE,
    "cartpole-buffer-3000": {**CARTPOLE, "buffer_size": 3000},
    "cartpole-buffer-500": {**CARTPOLE, "buffer_size": 500},
    "cartpole-train-freq-10": {**CARTPOLE, "train_frequency": 10},
    "lunarlander": LUNARLANDER,
    "lunarlander-buffer-5000": {**LUNARLANDER, "buffer_size": 5000},
    "lunarlander-buffer-1000": {**LUNARLANDER, "buffer_size": 1000},
    "lunarlander-train-freq-12": {**LUNARLANDER, "train_frequency": 12},
}


# each changes one field of the report's LunarLander setting
DIAGNOSES = {
    "lunarlander-end-e-0.05": {"end_e": 0.05},
    "lunarlander-buffer-50000": {"buffer_size": 50_000},
    "lunarlander-hidden-256": {"hidden_size": 256},
    "lunarlander-lr-5e-4": {"learning_rate": 5e-4},
    "lunarlander-max-target": {"double_q": False},
}


@pytest.mark.parametrize("preset", sorted(DIAGNOSES))
def test_diagnosis_presets_change_one_field_of_the_lunarlander_setting(ddqn, preset):
    args, best = cli_args(ddqn, [preset]), cli_args(ddqn, ["lunarlander"])
    changed = {f.name: getattr(args, f.name) for f in dataclasses.fields(args)
               if f.name != "exp_name" and getattr(args, f.name) != getattr(best, f.name)}
    assert changed == DIAGNOSES[preset]
    assert not ddqn.PRESETS[preset].from_report


@pytest.mark.parametrize("preset", sorted(REPORT_PRESETS))
def test_report_presets_parse_to_the_reports_values(ddqn, preset):
    args = cli_args(ddqn, [preset])
    assert {name: getattr(args, name) for name in REPORT_PRESETS[preset]} == REPORT_PRESETS[preset]


def test_every_preset_is_known_and_valid(ddqn):
    assert set(ddqn.PRESETS) == set(REPORT_PRESETS) | {"cartpole-fast", "lunarlander-fast", "lunarlander-fast-tuned"} | set(
        DIAGNOSES)
    assert_presets_are_valid(ddqn, "ddqn")
    assert {name for name, preset in ddqn.PRESETS.items() if preset.from_report} == set(REPORT_PRESETS)


def test_no_preset_means_cartpole_and_flags_override(ddqn):
    assert ddqn.cli([]) == ddqn.cli(["cartpole"])
    args = cli_args(ddqn, ["lunarlander-buffer-5000", "--buffer-size", "4096", "--no-double-q", "--seed", "7"])
    assert (args.buffer_size, args.double_q, args.seed, args.env_id) == (4096, False, 7, "LunarLander-v3")


def test_help_lists_every_preset_with_its_description(ddqn, capsys):
    with pytest.raises(SystemExit) as exit_info:
        ddqn.cli(["--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for name, preset in ddqn.PRESETS.items():
        assert name in out and " ".join(preset.description.split())[:40] in out


BAD_INPUTS = [
    (["no-such-preset"], "unknown preset 'no-such-preset'"),
    (["lunarlander", "--vector-mode", "native"], "gymnasium has no native vector env for 'LunarLander-v3'"),
    (["--vector-mode", "native", "--capture-video"], "--capture-video needs --vector-mode sync, async or split"),
    (["--env-id", COUNTING_ENV_ID, "--vector-mode", "envpool"], f"EnvPool has no '{COUNTING_ENV_ID}'"),
    (["--env-id", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    (["--env-id", "Pendulum-v1"], "discrete action space"),
    (["--buffer-size", "0"], "--buffer-size must be at least 1"),
    (["--batch-size", "-1"], "--batch-size must be at least 1"),
    (["--target-network-frequency", "0"], "--target-network-frequency must be at least 1"),
    (["--train-frequency", "0"], "--train-frequency must be at least 1"),
    (["--hidden-size", "0"], "--hidden-size must be at least 1"),
    (["--batch-size", "2000"], "--batch-size (2000) cannot exceed --buffer-size (1000)"),
    (["--start-e", "1.5"], "--start-e must lie in [0, 1]"),
    (["--end-e", "-0.1"], "--end-e must lie in [0, 1]"),
    (["--epsilon-decay", "0"], "--epsilon-decay must lie in (0, 1]"),
    (["--epsilon-decay", "1.01"], "--epsilon-decay must lie in (0, 1]"),
    (["--tau", "0"], "--tau must lie in (0, 1], got 0.0"),
    (["--tau", "1.5"], "--tau must lie in (0, 1], got 1.5"),
    (["--max-grad-norm", "0"], "--max-grad-norm must be positive"),
    (["--num-envs", "0"], "--num-envs must be at least 1"),
    (["--learning-rate", "0"], "--learning-rate must be positive"),
    (["--gamma", "1.5"], "--gamma must lie in [0, 1]"),
    # 48 bytes per CartPole transition (two observations of 4 float32, an int64 action, two float32)
    (["--buffer-size", "100000000000"], "--buffer-size and --hidden-size need about 4470.3 GiB of memory"),
    (["--hidden-size", "10000000000"], "--buffer-size and --hidden-size need about"),
    (["--end-e", "0.5", "--start-e", "0.4"], "--end-e (0.5) cannot exceed --start-e (0.4)"),
    (["--num-envs", "8", "--buffer-size", "4", "--batch-size", "4"], "--num-envs (8) cannot exceed --buffer-size (4)"),
    (["--learning-starts", "-1"], "cannot be negative"),
    *COMMON_BAD_INPUTS,
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(argv) for argv, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(ddqn, capsys, argv, message):
    assert_cli_error(ddqn, argv, message, capsys)


@pytest.mark.slow
def test_bad_input_from_the_shell_gives_no_traceback(tmp_path):
    result = run_from_shell("ddqn", "cartpole", "--env-id", "NoSuchEnv-v0", "--runs-dir", str(tmp_path))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "ddqn.py: error: unknown environment id 'NoSuchEnv-v0' (not in gymnasium's registry)"]
    assert not os.listdir(tmp_path)  # nothing started


# --- TensorBoard, seeding, model, video, interruption -----------------------------------------


@pytest.mark.parametrize("vector_mode", ["sync", "async", "native", "envpool"])
@pytest.mark.slow
def test_short_run_writes_every_tag(ddqn, tmp_path, vector_mode):
    summary = ddqn.main(short_args(ddqn, tmp_path, "--num-envs", "2", "--vector-mode", vector_mode))
    # a gradient step per multiple of f=4 crossed once the memory holds a batch of 16: the vector step
    # that first brings it to 16 starts at step 14 or 15 (2 envs), so the steps from 16 on count
    assert summary["global_step"] in (1200, 1201) and summary["gradient_steps"] == summary["global_step"] // 4 - 3
    assert os.path.dirname(summary["run_dir"]) == str(tmp_path)
    assert os.path.basename(summary["run_dir"]).startswith("CartPole-v1__ddqn-cartpole__1__")
    assert TAGS <= scalar_tags(summary["run_dir"])
    assert "hyperparameters" in text_tags(summary["run_dir"])
    events = read_events(summary["run_dir"])
    by_episode = [event.step for event in events.Scalars("charts/episodic_return_by_episode")]
    assert by_episode == list(range(1, summary["episodes"] + 1))
    returns = [event.value for event in events.Scalars("charts/episodic_return")]
    assert returns == pytest.approx(summary["episode_returns"])
    assert_time_shares(summary["run_dir"])
    assert_marked_completed(summary)


def test_hyperparameter_table_has_a_row_per_field(ddqn, tmp_path):
    summary = ddqn.main(short_args(ddqn, tmp_path, "--total-timesteps", "50"))
    events = read_events(summary["run_dir"])
    text = events.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    for field in dataclasses.fields(ddqn.Args):
        assert f"|{field.name}|" in text


@pytest.mark.slow
def test_same_seed_same_returns(ddqn, tmp_path):
    assert_seed_determines_run(ddqn, lambda seed: short_args(ddqn, tmp_path, "--seed", seed), "q_network")


@pytest.mark.slow
def test_split_envs_give_the_run_of_sync_envs(ddqn, tmp_path):
    assert_split_runs_as_sync(ddqn, lambda mode: short_args(ddqn, tmp_path, "--num-envs", "4", "--vector-mode", mode),
                              "q_network")


@pytest.mark.slow
def test_saved_model_loads_and_evaluates(ddqn, tmp_path):
    summary = ddqn.main(short_args(ddqn, tmp_path, "--save-model", "--eval-episodes", "3"))
    loaded = ddqn.load_q_network(short_args(ddqn, tmp_path, "--load-model", summary["model_path"]), 4, 2)
    x = torch.randn(5, 4)
    torch.testing.assert_close(loaded(x), summary["objects"]["q_network"](x))
    assert len(summary["eval_returns"]) == 3
    assert len(read_events(summary["run_dir"]).Scalars("eval/episodic_return")) == 3
    with open(os.path.join(summary["run_dir"], "completed.json")) as f:
        assert json.load(f)["eval_returns"] == pytest.approx(list(summary["eval_returns"]))
    # evaluated alone, the saved network acts as it did at the end of training: the same returns
    evaluated = ddqn.evaluate_saved_model(short_args(ddqn, tmp_path / "eval", "--load-model", summary["model_path"],
                                                     "--eval-episodes", "3"))
    assert evaluated["returns"] == summary["eval_returns"] and evaluated["deterministic"]
    with open(os.path.join(evaluated["run_dir"], "eval.json")) as f:
        assert json.load(f)["returns"] == summary["eval_returns"]
    assert len(read_events(evaluated["run_dir"]).Scalars("eval/episodic_return")) == 3
    # the run's checkpoint holds the network it ended with: it evaluates the same, with no budget
    checkpoint = os.path.join(summary["run_dir"], "checkpoint.pt")
    again = ddqn.evaluate_saved_model(short_args(ddqn, tmp_path / "eval", "--load-model", checkpoint,
                                                 "--eval-episodes", "3", "--total-timesteps", "0"))
    assert again["returns"] == summary["eval_returns"]


def test_eval_stochastic_explores_at_end_e(ddqn, tmp_path):
    # epsilon-greedy at --end-e, not --start-e: at an end of 0 it is the greedy policy, at 1 another
    summary = ddqn.main(short_args(ddqn, tmp_path, "--save-model", "--total-timesteps", "50"))
    flags = ["--load-model", summary["model_path"], "--eval-episodes", "3", "--start-e", "1.0"]
    greedy = ddqn.evaluate_saved_model(short_args(ddqn, tmp_path / "a", *flags))
    at_end_0 = ddqn.evaluate_saved_model(short_args(ddqn, tmp_path / "b", *flags, "--eval-stochastic", "--end-e", "0"))
    at_end_1 = ddqn.evaluate_saved_model(short_args(ddqn, tmp_path / "c", *flags, "--eval-stochastic", "--end-e", "1"))
    assert not at_end_0["deterministic"] and at_end_0["returns"] == greedy["returns"] != at_end_1["returns"]


def test_a_model_of_another_env_or_script_is_refused_in_one_line(ddqn, ppo, tmp_path, capsys):
    model = ddqn.main(short_args(ddqn, tmp_path, "--save-model", "--total-timesteps", "50"))["model_path"]
    assert_cli_error(ddqn, ["lunarlander", "--load-model", model], "trained on CartPole-v1, not LunarLander-v3",
                     capsys)
    ppo_model = ppo.main(*ppo.cli(["cartpole", "--runs-dir", str(tmp_path / "ppo"), "--total-timesteps", "64",
                                  "--update-timesteps", "32", "--save-model"]))["model_path"]
    assert_cli_error(ddqn, ["--load-model", ppo_model], "not a model saved by ddqn.py --save-model", capsys)
    torch.save({"script": "ddqn.py", "env_id": "CartPole-v1", "hidden_size": 64,
                "q_network": {"network.0.weight": torch.zeros(64, 3)}}, tmp_path / "narrow.cleanrl_model")
    assert_cli_error(ddqn, ["--load-model", str(tmp_path / "narrow.cleanrl_model")],
                     "its weights do not fit the network", capsys)


# --- checkpoints, resuming, divergence ---------------------------------------------------------


def choice_args(ddqn, runs_dir, *flags):
    """ChoiceEnv (returns that depend on every random draw): 40 steps, a gradient step every 2."""
    return cli_args(ddqn, ["--env-id", CHOICE_ENV_ID, "--runs-dir", str(runs_dir), "--total-timesteps", "40",
                     "--max-episode-steps", "5", "--batch-size", "4", "--buffer-size", "30", "--train-frequency", "2",
                     "--target-network-frequency", "6", "--epsilon-decay", "0.7", *flags])


@pytest.mark.parametrize("checkpoint_at, exact", [(20, True), (22, False)], ids=["after-an-episode", "mid-episode"])
def test_a_resumed_run_goes_on_as_the_uninterrupted_one(ddqn, tmp_path, checkpoint_at, exact):
    assert_resume_goes_on_as_the_uninterrupted_run(ddqn, lambda runs_dir, *flags: choice_args(ddqn, runs_dir, *flags),
                                                   tmp_path, 40, checkpoint_at, "q_network", exact)


def test_a_pipelined_run_resumes_from_its_checkpoint(ddqn, tmp_path):
    # the collector and the learner take their steps in an order the machine decides, so the resumed run
    # is checked as a resumed one, not against an uninterrupted one step for step
    assert_resume_goes_on_as_the_uninterrupted_run(
        ddqn, lambda runs_dir, *flags: choice_args(ddqn, runs_dir, "--pipeline", *flags), tmp_path, 40, 20, "q_network",
        exact=False)


@pytest.mark.slow
def test_a_killed_pipelined_run_resumes_from_its_checkpoint(tmp_path):
    # killed at its first checkpoint (step 5000), resumed for the 15000 steps after it
    # resumed in this process: the serial one below is resumed from the shell
    assert_a_killed_run_resumes("ddqn", ["cartpole-fast", "--pipeline", "--total-timesteps", "20000",
                                         "--checkpoint-frequency", "5000"], tmp_path, 20000, from_shell=False)


def test_the_restored_replay_memory_equals_the_saved_one(ddqn, tmp_path):
    first = ddqn.main(choice_args(ddqn, tmp_path, "--buffer-size", "16"))  # 40 transitions wrapped in 16 slots
    again = ddqn.main(choice_args(ddqn, tmp_path, "--buffer-size", "16", "--resume", first["run_dir"]))
    saved, restored = first["objects"]["replay_buffer"], again["objects"]["replay_buffer"]
    assert (restored.pos, restored.size) == (saved.pos, saved.size) == (8, 16)
    for name in ddqn.ReplayBuffer.FIELDS:
        np.testing.assert_array_equal(getattr(restored, name), getattr(saved, name))
    assert restored.rng.bit_generator.state == saved.rng.bit_generator.state


def test_a_bad_checkpoint_falls_back_or_is_refused(ddqn, tmp_path, capsys):
    assert_a_bad_checkpoint_falls_back_or_is_refused(
        ddqn, lambda runs_dir: choice_args(ddqn, runs_dir, "--checkpoint-frequency", "10"), tmp_path, capsys)


def test_resuming_with_other_flags_names_the_flag(ddqn, tmp_path, capsys):
    first = ddqn.main(choice_args(ddqn, tmp_path))
    assert_cli_error(ddqn, ["--resume", first["run_dir"], "--learning-rate", "0.5"],
                     "--learning-rate is 0.5 but the checkpoint's run has 0.001", capsys)
    # the budgets may grow, and without a preset the flags are the checkpoint's
    args = cli_args(ddqn, ["--resume", first["run_dir"], "--total-timesteps", "60"])
    assert args.env_id == CHOICE_ENV_ID and args.batch_size == 4 and args.total_timesteps == 60


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    # resumed in this process: a resume from the shell is the SIGTERMed serial run's, with the command it prints
    assert_a_killed_run_resumes("ddqn", ["cartpole", "--total-timesteps", "6000", "--checkpoint-frequency", "1000"],
                                tmp_path, 6000, from_shell=False)


def test_an_infinite_reward_stops_the_run_naming_the_step(ddqn, tmp_path, capsys):
    summary = ddqn.main(choice_args(ddqn, tmp_path, "--env-id", INFINITE_REWARD_ENV_ID, "--total-timesteps", "2000",
                                    "--checkpoint-frequency", "100", "--save-model"))
    assert re.fullmatch(r"diverged at step \d+ \((td_loss (nan|inf)|a weight that is not finite)\); the last good checkpoint is .*checkpoint\.pt",
                        summary["failure"]), summary["failure"]
    state, _ = read_checkpoint(summary["run_dir"], "ddqn.py")
    assert state["global_step"] <= 300 and all(torch.isfinite(v).all() for v in state["q_network"].values())
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))
    assert summary["model_path"] and not os.path.exists(summary["model_path"])  # a diverged network is not saved
    assert "charts/episodic_return" in scalar_tags(summary["run_dir"])


@pytest.mark.parametrize("vector_mode", ["native", "envpool"])
@pytest.mark.slow
def test_cartpole_episodes_count_each_real_step_once(ddqn, tmp_path, vector_mode):
    # CartPole pays 1 per step, so an episode's length equals its return unless an autoreset step
    # (reward 0) were counted; the steps and the stored transitions are the real steps alone
    summary = ddqn.main(short_args(ddqn, tmp_path, "--num-envs", "4", "--vector-mode", vector_mode))
    events = read_events(summary["run_dir"])
    returns = [event.value for event in events.Scalars("charts/episodic_return")]
    lengths = [event.value for event in events.Scalars("charts/episodic_length")]
    assert returns == lengths and len(returns) == summary["episodes"] > 4
    assert sum(lengths) <= summary["global_step"] < sum(lengths) + 4 * 500
    assert summary["objects"]["replay_buffer"].size == min(summary["global_step"], 1000)


def test_evaluation_is_greedy_unless_asked_to_sample(ddqn, tmp_path):
    # a Q network that prefers action 1 (paid 1 in ChoiceEnv) by a hair everywhere: greedy, every
    # 5-step episode returns 5; epsilon-greedy at --end-e 0.25 (from a --start-e of 1) explores on a
    # quarter of its draws, each a random action: the returns the same draws give, by hand
    args = choice_args(ddqn, tmp_path, "--eval-episodes", "4", "--start-e", "1.0", "--end-e", "0.25")
    q_network = ddqn.QNetwork(2, 2, 8)
    with torch.no_grad():
        for parameter in q_network.parameters():
            parameter.zero_()
        q_network.network[3].bias.copy_(torch.tensor([0.0, 0.01]))
    writer = SummaryWriter(str(tmp_path / "eval"))
    greedy = evaluate(args, writer, str(tmp_path), *ddqn.evaluation_policy(q_network, args, torch.device("cpu")))
    assert greedy == [5.0] * 4
    sampled = dataclasses.replace(args, eval_stochastic=True)
    rng, expected = np.random.default_rng(args.seed + EVAL_SEED_OFFSET), []
    for _ in range(4):
        expected.append(float(sum(int(rng.integers(2)) if rng.random() < 0.25 else 1 for _ in range(5))))
    assert 5.0 > min(expected)  # the draws explore and pick action 0 somewhere
    assert evaluate(sampled, writer, str(tmp_path), *ddqn.evaluation_policy(q_network, sampled, torch.device("cpu"))) \
        == expected
    writer.close()


def test_a_missing_envpool_is_one_line(ddqn, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "envpool", None)  # `import envpool` now raises ImportError
    assert_cli_error(ddqn, ["--vector-mode", "envpool"], '--vector-mode envpool needs EnvPool: pip install -e ".[envpool]"',
                     capsys)


@pytest.mark.slow
def test_capture_video_writes_the_first_envs_episodes(ddqn, tmp_path):
    summary = ddqn.main(*ddqn.cli(["--runs-dir", str(tmp_path), "--total-episodes", "2", "--capture-video"]))
    videos = os.listdir(os.path.join(summary["run_dir"], "videos"))
    assert {"rl-video-episode-0.mp4", "rl-video-episode-1.mp4"} <= set(videos)


@pytest.mark.slow
def test_ctrl_c_keeps_the_log_and_saves_the_model(tmp_path):
    returncode, out, err, run_dir = interrupt_run("ddqn", ["cartpole", "--save-model", "--total-episodes", "100000"],
                                                  tmp_path)
    assert returncode == 130, err
    assert "Traceback" not in err
    episodes = int(re.search(r"interrupted at step \d+, episode (\d+)", err).group(1))
    assert episodes >= 1  # the signal came from inside the training loop
    logged = read_events(run_dir).Scalars("charts/episodic_return_by_episode")
    assert [event.step for event in logged] == list(range(1, episodes + 1))  # every finished episode kept
    assert os.path.exists(os.path.join(run_dir, "ddqn-cartpole.cleanrl_model"))
    assert f"run folder: {run_dir}" in out and "best 100-episode mean" in out
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))  # a sweep runs it again


# --- --pipeline: a collector process beside the learner ---------------------------------------------


@pytest.mark.slow
def test_pipelined_run_holds_the_replay_ratio_and_logs_every_tag(ddqn, tmp_path):
    before = shared_memory_entries()
    summary = ddqn.main(*ddqn.cli(["cartpole-fast", "--pipeline", "--total-timesteps", "20000", "--save-model",
                                  "--runs-dir", str(tmp_path)]))
    assert summary["failure"] is None and summary["global_step"] >= 20000
    assert TAGS | {"charts/policy_lag", "charts/replay_ratio"} <= scalar_tags(summary["run_dir"])
    events = read_events(summary["run_dir"])
    # transitions sampled per env step: batch 64 every f=16 steps, 4; the learner and the collector
    # each wait when they run ahead, so every log stays within 5% of it
    ratios = np.array([event.value for event in events.Scalars("charts/replay_ratio")])
    assert len(ratios) >= 10 and np.all(np.abs(ratios / 4.0 - 1) <= 0.05), ratios
    # the collector takes the weights at every vector step; between two, the learner can take at most
    # the gradient steps it may run ahead (2 here) and those one vector step makes due (1), so a
    # lag far above 3 means the weights stopped reaching the collector
    assert max(event.value for event in events.Scalars("charts/policy_lag")) <= 6
    by_episode = [event.step for event in events.Scalars("charts/episodic_return_by_episode")]
    assert by_episode == list(range(1, summary["episodes"] + 1))
    assert_time_shares(summary["run_dir"], overlapping=True)
    assert os.path.exists(summary["model_path"])
    assert_marked_completed(summary)
    assert_gone(descendants(os.getpid()))
    assert shared_memory_entries() <= before


def test_an_env_that_raises_in_the_collector_stops_the_run(ddqn, tmp_path, capsys):
    # the steps it took and stored before
    args = dataclasses.replace(short_args(ddqn, tmp_path, "--pipeline"), env_id=FAILING_ENV_ID)
    assert_a_raising_env_stops_the_run(ddqn, args, capsys, global_step=49)


@pytest.mark.slow
@pytest.mark.usefixtures("compiled_processes")  # the default update, compiled: a Ctrl-C while it compiles
def test_ctrl_c_stops_the_pipeline_cleanly(tmp_path):
    before = shared_memory_entries()
    returncode, out, err, run_dir = interrupt_run(
        "ddqn", ["cartpole-fast", "--pipeline", "--save-model", "--total-episodes", "100000"], tmp_path)
    assert returncode == 130 and "Traceback" not in err, err
    episodes = int(re.search(r"interrupted at step \d+, episode (\d+)", err).group(1))
    logged = read_events(run_dir).Scalars("charts/episodic_return_by_episode")
    assert episodes >= 1 and [event.step for event in logged] == list(range(1, episodes + 1))
    assert os.path.exists(os.path.join(run_dir, "ddqn-cartpole-fast.cleanrl_model"))
    assert shared_memory_entries() <= before


@pytest.mark.slow
def test_a_killed_collector_stops_the_learner_with_one_line(tmp_path):
    assert_a_killed_worker_stops_the_run("ddqn", ["cartpole-fast"], tmp_path, "collector")


@pytest.mark.slow
def test_a_killed_learner_takes_its_collector_with_it(tmp_path):
    # the collector and its two env processes
    assert_a_killed_learner_takes_its_workers("ddqn", ["cartpole-fast", "--num-envs", "2", "--vector-mode", "async"],
                                             tmp_path, workers=3)


@pytest.mark.slow
@pytest.mark.parametrize("pipeline", [False, True], ids=["serial", "pipelined"])
def test_sigterm_checkpoints_at_the_step_it_stopped_and_resumes_there(tmp_path, pipeline):
    # resumed from the shell after the serial run, in this process after the pipelined one
    assert_a_terminated_run_resumes_where_it_stopped(
        "ddqn", ["cartpole-fast", "--pipeline" if pipeline else "--no-pipeline"], tmp_path, 2000, from_shell=not pipeline)


# cartpole-fast's checkpoints grow with its replay memory: about 80 KB at step 1000, 130 KB at
# 2000, so with files held under 100 KB the second cannot be written
@pytest.mark.slow
@pytest.mark.parametrize("pipeline", [False, True], ids=["serial", "pipelined"])
def test_a_full_disk_stops_the_run_keeping_the_checkpoint_before(tmp_path, pipeline):
    assert_a_full_disk_stops_the_run_keeping_the_checkpoint_before(
        "ddqn", ["cartpole-fast", "--total-timesteps", "3000", "--checkpoint-frequency", "1000",
                 "--pipeline" if pipeline else "--no-pipeline"], tmp_path, limit=100_000,
        from_shell=not pipeline)  # the pipelined run's resume in this process: the serial one's is from the shell


@pytest.mark.slow
def test_an_infinite_reward_stops_a_pipelined_run_and_exits_1_from_the_shell(tmp_path):
    result = run_from_shell("ddqn", "--env-id", INFINITE_REWARD_ENV_ID, "--runs-dir", str(tmp_path), "--pipeline",
                            "--total-timesteps", "20000", "--checkpoint-frequency", "100", "--learning-starts", "0",
                            "--batch-size", "4", "--max-episode-steps", "5", test_envs=True)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert re.search(r"diverged at step (\d+) \(.*\); the last good checkpoint is .*checkpoint\.pt; stopping the run at "
                     r"step \d+\n", result.stderr), result.stderr
    (run_dir,) = [os.path.join(tmp_path, name) for name in os.listdir(tmp_path)]
    state, _ = read_checkpoint(run_dir, "ddqn.py")
    assert all(torch.isfinite(v).all() for v in state["q_network"].values())
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))


# --- learning -----------------------------------------------------------------------------------


# A seed takes another trajectory on another CPU or BLAS build (near-equal Q-values, another
# argmax), and DDQN forgets after it learns (the report's own figure dips): on seeds 1-20 of
# cartpole-fast (150k steps over 8 envs) the last-100 mean ran from 224.8 to 500.0, so it decides
# nothing. Those seeds' best 100-episode means ran from 480.5 to 500.0 and 120 to 254 of their
# episodes reached the 500-step limit
# (benchmarks/results/learning_bars.md), so the bars sit at 60% and a fifth of the lowest, room
# for another machine's trajectories. Random play averages about 22 and never reaches 500.
CARTPOLE_BEST_MEAN_BAR = 300
CARTPOLE_FULL_EPISODES_BAR = 25


def test_cartpole_bars_lie_below_every_measured_seed():
    assert_bars_below_every_measured_seed("ddqn:cartpole-fast", CARTPOLE_BEST_MEAN_BAR, CARTPOLE_FULL_EPISODES_BAR)


@pytest.mark.compiled
@pytest.mark.slow
def test_cartpole_fast_preset_learns(ddqn, tmp_path, learning_seed):
    summary = ddqn.main(*ddqn.cli(["cartpole-fast", "--seed", str(learning_seed), "--runs-dir", str(tmp_path)]))
    assert summary["global_step"] >= 150_000
    assert_cartpole_learned(summary, CARTPOLE_BEST_MEAN_BAR, CARTPOLE_FULL_EPISODES_BAR)
