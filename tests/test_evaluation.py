"""Tests of cleanrl_style/plumbing/evaluation.py: a policy's episodes on a fresh env seeded apart
from training, continuous actions clipped to the env's bounds, and a saved model's evaluation in
a run folder of its own."""

import json
import os
from dataclasses import dataclass

import numpy as np
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import evaluation
from helpers import CHOICE_ENV_ID, CONTINUOUS_CHOICE_ENV_ID, read_events, register_test_envs


@dataclass
class Args:
    env_id: str = CHOICE_ENV_ID
    max_episode_steps: int = 5
    eval_episodes: int = 3
    eval_stochastic: bool = False
    capture_video: bool = False
    seed: int = 1
    runs_dir: str = "runs"
    exp_name: str = "toy"
    load_model: str = "model.cleanrl_model"


def test_each_episode_of_the_policy_is_logged_and_returned(tmp_path, capsys):
    register_test_envs()
    writer = SummaryWriter(str(tmp_path))
    draws = []

    def act(obs, rng):
        draws.append(rng.random())
        return 1  # ChoiceEnv pays the action: 5 per 5-step episode

    assert evaluation.evaluate(Args(), writer, str(tmp_path), act, "greedy") == [5.0, 5.0, 5.0]
    writer.close()
    assert len(draws) == 15 and draws[0] == np.random.default_rng(1 + evaluation.EVAL_SEED_OFFSET).random()
    assert [e.step for e in read_events(str(tmp_path)).Scalars("eval/episodic_return")] == [0, 1, 2]
    assert capsys.readouterr().out == "eval: mean return 5.0 +/- 0.0 over 3 greedy episodes\n"


def test_continuous_actions_are_clipped_to_the_envs_bounds(tmp_path):
    register_test_envs()
    # ContinuousChoiceEnv pays 1 - |a - 0.5|: an action of 50 would pay -49.5 a step, clipped to 1 it pays 0.5
    args = Args(env_id=CONTINUOUS_CHOICE_ENV_ID, eval_episodes=1)
    returns = evaluation.evaluate(args, SummaryWriter(str(tmp_path)), str(tmp_path), lambda obs, rng: np.array([50.0]),
                                  "deterministic")
    assert returns == [2.5]


def test_a_saved_model_is_evaluated_in_a_run_folder_of_its_own(tmp_path):
    register_test_envs()
    args = Args(runs_dir=str(tmp_path), eval_episodes=0, load_model=str(tmp_path / "m.cleanrl_model"))
    result = evaluation.evaluate_saved_model(args, lambda obs, rng: 0, "greedy")
    assert os.path.basename(result["run_dir"]).startswith(f"{CHOICE_ENV_ID}__toy-eval__1__")
    assert result["returns"] == [0.0] * 10  # --eval-episodes 0: ten
    assert (result["mean"], result["std"], result["deterministic"]) == (0.0, 0.0, True)
    assert result["model"] == os.path.abspath(args.load_model)
    with open(os.path.join(result["run_dir"], "eval.json")) as f:
        assert json.load(f) == result
