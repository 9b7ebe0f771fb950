"""benchmarks/tune.py: the search space and its refusals, the scores on hand-built runs, and tiny
studies of a short CartPole run end to end: continued after a kill, a learning rate of 0 pruned,
the report's command line run."""

import dataclasses
import glob
import importlib
import json
import math
import os
import shlex
import subprocess
import sys
import time

import numpy as np
import pytest

import optuna
from optuna.trial import TrialState

import tune
from cleanrl_style import ppo
from helpers import ROOT, assert_gone, command_line, descendants, write_returns

TUNE = os.path.join(ROOT, "benchmarks", "tune.py")


def config(tmp_path, **changes) -> tune.Config:
    fields = dict(study="tiny", presets=["ppo:cartpole"], seeds=2, trials=2, space=["actor-learning-rate=log:1e-4:1e-2"],
                  extra="--total-timesteps 1800", prune_at=[0.5], eval_episodes=2, workers=2, parallel_trials=1,
                  runs_root=str(tmp_path / "runs"), output=str(tmp_path / "out"))
    return tune.Config(**{**fields, **changes})


# --- the space --------------------------------------------------------------------------------


def test_space_entries_become_dimensions_and_flags():
    D = tune.Dimension
    assert tune.parse_dimension("learning-rate=log:1e-4:1e-2", set()) == D("learning-rate", "log", 1e-4, 1e-2)
    assert tune.parse_dimension("--ent-coef=float:0:0.02", set()) == D("ent-coef", "float", 0.0, 0.02)
    assert tune.parse_dimension("num-minibatches=int:4:32:4", set()) == D("num-minibatches", "int", 4, 32, step=4)
    assert tune.parse_dimension("update-epochs=cat:5,10", set()) == D("update-epochs", "cat", values=(5, 10))
    assert tune.parse_dimension("gamma=cat:0.99,1", set()).values == (0.99, 1)
    assert tune.parse_dimension("vector-mode=cat:sync,async", set()).values == ("sync", "async")
    switch = tune.parse_dimension("anneal-lr=cat:true,false", {"anneal-lr"})
    assert switch == D("anneal-lr", "cat", values=(True, False), boolean=True)
    assert tune.flag_argv(switch, True) == ["--anneal-lr"] and tune.flag_argv(switch, False) == ["--no-anneal-lr"]
    assert tune.flag_argv(D("ent-coef", "float", 0.0, 0.02), 0.005) == ["--ent-coef", "0.005"]
    dims = [D("gamma", "float", 0.9, 0.999), switch]
    assert tune.trial_argv(dims, {"gamma": 0.95, "anneal-lr": False}) == ["--gamma", "0.95", "--no-anneal-lr"]


def test_a_space_file_takes_one_entry_a_line(tmp_path):
    path = tmp_path / "space.txt"
    path.write_text("# PPO's step size and entropy\nactor-learning-rate=log:1e-4:1e-2\n\nent-coef=float:0:0.02  # off to 0.02\n")
    assert tune.read_space_file(str(path)) == ["actor-learning-rate=log:1e-4:1e-2", "ent-coef=float:0:0.02"]


BAD_INPUTS = [
    (dict(space=["nope=float:0:1"]), "--space: ppo.py has no flag --nope"),
    (dict(space=["gamma=float:0.99:0.99"]), "--space gamma=float:0.99:0.99: the range is empty"),
    (dict(space=["ent-coef=log:0:1"]), "--space ent-coef=log:0:1: LOW must be above 0"),
    (dict(space=["num-envs=int:0:4"]), "--space: ppo.py cartpole refuses --num-envs 0 ("),
    (dict(space=["gamma=cat:0.99,1.5"]), "--space: ppo.py cartpole refuses --gamma 1.5 ("),
    (dict(space=["actor-learning-rate=float:0:0.01"]), "--space: ppo.py cartpole refuses --actor-learning-rate 0.0 "
                                                       "(--actor-learning-rate must be positive, got 0.0)"),
    (dict(space=["seed=int:1:4"]), "--space: --seed is set by the tuner for each run"),
    (dict(space=["gamma"]), "--space gamma: not FLAG=KIND:... with KIND one of int, float, log, cat"),
    (dict(space=["gamma=int:a:b"]), "--space gamma=int:a:b: not int:LOW:HIGH[:STEP] with numbers"),
    (dict(space=["norm-adv=float:0:1"]), "--space norm-adv=float:0:1: --norm-adv is a switch: use cat:true,false"),
    (dict(space=["gamma=cat:0.9,"]), "the values must be distinct and not empty"),
    (dict(space=["gamma=float:0.9:0.99", "gamma=float:0.8:0.9"]), "--space names --gamma twice"),
    (dict(space=[]), "--space (or --space-file) names no flag to tune"),
    (dict(space=[], space_file="/no/such/space"), "--space-file /no/such/space: No such file or directory"),
    (dict(presets=["ppo:nope"]), "ppo.py has no preset 'nope'"),
    (dict(presets=["sac:cartpole"]), "'sac:cartpole' is not script:preset"),
    (dict(prune_at=[0.5, 0.25]), "--prune-at takes increasing fractions between 0 and 1"),
    (dict(extra="--num-envs 0"), "ppo.py cartpole refuses --extra='--num-envs 0' ("),
    (dict(eval_episodes=0), "--objective eval needs --eval-episodes of at least 1"),
    (dict(seed_quantile=1.5), "--seed-quantile must lie in [0, 1], got 1.5"),
    (dict(prune_from=1.0), "--prune-from takes a fraction from 0 to below 1, got 1"),
    (dict(prune_from=0.5, pruner="hyperband"), "--prune-from is the median pruner's; --pruner hyperband does not"),
    (dict(score_ranges=["CartPole-v1=5:1"]), "--score-ranges CartPole-v1=5:1: LOW must be below HIGH"),
    (dict(enqueue=["gamma=0.99"]), "--enqueue gamma=0.99: not FLAG=VALUE with FLAG one of the space's"),
    (dict(enqueue=["actor-learning-rate=0.1"]), "--enqueue actor-learning-rate=0.1: outside the space's"),
]


@pytest.mark.parametrize("changes, message", BAD_INPUTS, ids=[m for _, m in BAD_INPUTS])
def test_bad_input_is_one_line_before_any_run(tmp_path, capsys, changes, message):
    with pytest.raises(SystemExit) as stop:
        tune.main(config(tmp_path, **changes))
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith("tune.py: error: ") and message in err, err
    assert not os.path.exists(tmp_path / "runs" / "tune")  # no study, no run


@pytest.mark.slow
def test_the_command_line_refuses_a_bad_space_in_one_line(tmp_path):
    result = subprocess.run([sys.executable, TUNE, "--study", "s", "--presets", "ppo:cartpole", "--space",
                             "ent-coef=float:0.1:0", "--runs-root", str(tmp_path)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2 and result.stderr == "tune.py: error: --space ent-coef=float:0.1:0: the range is empty\n"


# --- scores ------------------------------------------------------------------------------------


def test_a_trial_is_scored_by_the_iqm_over_seeds_normalised_per_env(tmp_path):
    assert tune.seeds_score([1.0, 2.0, 3.0, 10.0]) == 2.5  # the middle two of four
    assert tune.seeds_score([math.nan, 2.0, 4.0]) == pytest.approx(8 / 3)  # no episodes yet: as the lowest seed
    assert tune.seeds_score([math.nan, math.nan]) == -math.inf
    # a low quantile: the worst seed at 0; at 0.25 of five seeds, the second lowest (index 1 of 0-4)
    assert tune.seeds_score([250.0, 40.0, 260.0, 255.0, 230.0], 0.0) == 40.0
    assert tune.seeds_score([250.0, 40.0, 260.0, 255.0, 230.0], 0.25) == 230.0
    assert tune.seeds_score([10.0, 20.0], 0.5) == 15.0  # linear between order statistics
    assert tune.seeds_score([math.nan, 5.0, 7.0], 0.0) == 5.0
    assert [tune.seed_statistic(q) for q in (None, 0.0, 0.25)] == ["the IQM over seeds", "the worst seed",
                                                                   "the seeds' 0.25-quantile"]
    assert tune.combined_score([120.0], ["LunarLander-v3"], {}) == 120.0  # one env: its own units
    ranges = {"CartPole-v1": (0.0, 500.0), "LunarLander-v3": (-200.0, 200.0)}
    assert tune.combined_score([250.0, 100.0], ["CartPole-v1", "LunarLander-v3"], ranges) == (0.5 + 0.75) / 2

    run_dir = str(tmp_path / "run")
    os.makedirs(run_dir)
    write_returns(run_dir, np.arange(150.0), np.arange(1, 151) * 10, eval_returns=[7.0, 9.0], best_recent_return=99.5)
    assert tune.run_value(run_dir, "recent") == np.mean(np.arange(50.0, 150.0))
    assert tune.run_value(run_dir, "eval") == 8.0 and tune.run_value(run_dir, "best-mean") == 99.5
    assert math.isnan(tune.run_value(str(tmp_path), "eval"))  # not finished: no evaluation


def test_score_ranges_default_to_a_random_policy_and_the_reward_threshold():
    given = tune.parse_score_ranges(["LunarLander-v3=-150:250"])
    ranges = tune.score_ranges(["CartPole-v1", "LunarLander-v3"], given)
    assert ranges["LunarLander-v3"] == (-150.0, 250.0)
    low, high = ranges["CartPole-v1"]
    # random actions keep CartPole's pole up for about 22 steps; gymnasium counts 475 as solved
    assert low == tune.random_policy_return("CartPole-v1") and 12 < low < 35 and high == 475.0


def test_the_best_trial_becomes_a_preset_entry():
    entry = tune.preset_entry("ppo", "cartpole", {"actor-learning-rate": 0.002, "norm-adv": True}, "s", 3)
    assert entry == ('"cartpole-tuned": Preset(\n'
                     '    "beyond the report: cartpole with the flags of trial 3 of the study s (benchmarks/tune.py)",\n'
                     "    Args(env_id='CartPole-v1', total_timesteps=200000, max_episode_steps=500, "
                     "actor_learning_rate=0.002, norm_adv=True),\n"
                     "    **BEYOND),")


# (script, tuned preset, the preset it tunes, study, trial): each adopted after its confirmation on seeds 1-5
TUNED_PRESETS = [("ppo", "lunarlander-fast-tuned", "lunarlander-fast", "ppo-lunarlander-fast", 18),
                 ("ddqn", "lunarlander-fast-tuned", "lunarlander-fast", "ddqn-lunarlander-tuned-narrow", 0)]


@pytest.mark.parametrize("script, tuned, preset, study_name, number", TUNED_PRESETS,
                         ids=[f"{t[0]}-{t[1]}" for t in TUNED_PRESETS])
@pytest.mark.slow
def test_a_tuned_preset_is_its_preset_with_the_flags_of_its_studys_trial(script, tuned, preset, study_name, number):
    folder = os.path.join(ROOT, "benchmarks", "results", "tuning", study_name)
    study = optuna.load_study(study_name=study_name, storage=f"sqlite:///{os.path.join(folder, tune.STUDY_FILE)}")
    trial = study.trials[number]
    assert trial.state == TrialState.COMPLETE
    dimensions = tune.check_space(tune.read_space_file(os.path.join(folder, "space.txt")), [(script, preset)], [])
    module = importlib.import_module(f"cleanrl_style.{script}")
    extra = shlex.split(study.user_attrs["settings"]["extra"])  # the flags every trial of the study ran with
    drawn, _ = module.cli([preset, *extra, *tune.trial_argv(dimensions, trial.params)])
    adopted, _ = module.cli([tuned])
    assert dataclasses.replace(adopted, exp_name=drawn.exp_name) == drawn


@pytest.mark.slow
def test_a_study_keeps_its_settings(tmp_path):
    study = tune.open_study(config(tmp_path))
    tune.keep_settings(study, config(tmp_path), ["actor-learning-rate=log:1e-4:1e-2"])
    tune.keep_settings(study, config(tmp_path), ["actor-learning-rate=log:1e-4:1e-2"])  # the same: fine
    with pytest.raises(ValueError, match=r"^study 'tiny' was made with other settings \(--seeds was 2; --space was "):
        tune.keep_settings(study, config(tmp_path, seeds=3), ["ent-coef=float:0:0.1"])


def test_enqueued_values_are_the_spaces_types_inside_its_ranges():
    dimensions = tune.check_space(["ent-coef=float:0:0.1", "update-epochs=int:2:8", "gamma=cat:0.99,0.999",
                                   "norm-adv=cat:true,false"], [("ppo", "cartpole")], [])
    assert tune.enqueued_values(["--ent-coef=0.05", "update-epochs=4", "gamma=0.999", "norm-adv=false"],
                                dimensions) == {"ent-coef": 0.05, "update-epochs": 4, "gamma": 0.999, "norm-adv": False}
    for entry in ("ent-coef=0.2", "update-epochs=four", "gamma=0.9", "norm-adv=0", "ent-coef"):
        with pytest.raises(ValueError, match=f"^--enqueue {entry}: "):
            tune.enqueued_values([entry], dimensions)


def test_the_enqueued_setting_is_the_next_trial_once_and_the_sampler_draws_the_rest(tmp_path):
    dimensions = tune.check_space(["ent-coef=float:0:0.1", "gamma=cat:0.99,0.999"], [("ppo", "cartpole")], [])
    study_config = config(tmp_path, enqueue=["gamma=0.999"])
    study = tune.open_study(study_config)
    tune.enqueue(study, study_config, dimensions)
    tune.enqueue(study, study_config, dimensions)  # a second invocation: queued already
    assert [t.state for t in study.trials] == [TrialState.WAITING]
    trial = study.ask()
    values = tune.sample(trial, dimensions)
    assert trial.number == 0 and values["gamma"] == 0.999 and 0 <= values["ent-coef"] <= 0.1
    study.tell(trial, 1.0)
    tune.enqueue(tune.open_study(study_config), study_config, dimensions)  # it ran: not queued again
    assert [t.state for t in study.trials] == [TrialState.COMPLETE]


@pytest.mark.slow
def test_a_continued_study_draws_new_flags_and_the_same_ones_again_from_the_same_trials(tmp_path):
    dimensions = tune.check_space(["ent-coef=float:0:0.1", "gamma=cat:0.99,0.999"], [("ppo", "cartpole")], [])

    def draw(study_config, trials_to_finish: int) -> list[dict]:
        """Open the study as an invocation of the tuner does, ask one trial per finished trial wanted."""
        drawn = []
        for _ in range(trials_to_finish):
            study = tune.open_study(study_config)  # each trial a new invocation, as after a kill
            trial = study.ask()
            drawn.append(tune.sample(trial, dimensions))
            study.tell(trial, 1.0)
        return drawn

    first, again = draw(config(tmp_path / "a"), 3), draw(config(tmp_path / "b"), 3)
    assert first == again  # the same study stopped at the same trials draws the same flags
    assert len({tuple(values.items()) for values in first}) == 3  # and no trial repeats an earlier one


@pytest.mark.parametrize("prune_from, pruned_at", [(0.0, [0, 1, 2]), (0.5, [1, 2]), (0.75, [2]), (0.8, [])])
@pytest.mark.slow
def test_the_median_pruner_prunes_from_its_fraction_on(tmp_path, prune_from, pruned_at):
    """Three finished trials reported 0, 10, 20 at each of the stages 0.25, 0.5 and 0.75; a trial
    that reports -1 at a stage is pruned there only where the stage is at --prune-from or later."""
    study = tune.open_study(config(tmp_path, prune_at=[0.25, 0.5, 0.75], prune_from=prune_from, startup_trials=3))
    for value in (0.0, 10.0, 20.0):
        trial = study.ask()
        for stage in range(3):
            trial.report(value, stage)
        study.tell(trial, value)
    pruned = []
    for stage in range(3):
        trial = study.ask()
        trial.report(-1.0, stage)
        if trial.should_prune():
            pruned.append(stage)
        study.tell(trial, state=TrialState.PRUNED)
    assert pruned == pruned_at


def test_each_trial_keeps_its_pruner_and_the_report_lists_them_by_trial(tmp_path):
    assert [tune.pruner_label(config(tmp_path, **c)) for c in
            (dict(), dict(prune_from=0.75), dict(pruner="hyperband"), dict(pruner="none"))] == \
        ["median", "median from 0.75", "hyperband", "none"]
    study = tune.open_study(config(tmp_path))
    for label in (None, None, "median", "median", "median from 0.75", "median", "median from 0.75"):
        trial = study.ask()
        if label:
            trial.set_user_attr("pruner", label)
        study.tell(trial, 1.0)
    assert tune.pruners_by_trial(study.get_trials()) == [
        ("not recorded", "0-1"), ("median", "2-3, 5"), ("median from 0.75", "4, 6")]
    assert tune.number_spans([3]) == "3" and tune.number_spans([0, 1, 2, 5, 7, 8]) == "0-2, 5, 7-8"


def test_spearman_is_pearsons_correlation_of_the_ranks():
    assert tune.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert tune.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks 0 1 2 3 against 0 2 1 3: 1 - 6 * (0 + 1 + 1 + 0) / (4 * 15)
    assert tune.spearman([5, 6, 7, 8], [1, 9, 3, 20]) == pytest.approx(0.8)
    # a tie shares its mean rank: ranks 0 1.5 1.5 3 against 0 1 2 3, centred -1.5 0 0 1.5 and -1.5 -0.5 0.5 1.5
    assert tune.spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(4.5 / math.sqrt(4.5 * 5))
    assert math.isnan(tune.spearman([1, 1, 1], [1, 2, 3]))


def test_the_report_tells_how_well_each_stage_foretells_the_final_value(tmp_path):
    study = tune.open_study(config(tmp_path, prune_at=[0.25, 0.5]))
    for early, late, final in [(3, 1, 1), (2, 2, 2), (1, 3, 3), (0, 4, 4)]:
        trial = study.ask()
        trial.report(early, 0)
        trial.report(late, 1)
        study.tell(trial, final)
    assert tune.stage_agreement(study.get_trials(), [0.25, 0.5])[-2:] == [
        "- at 0.25 of the steps: -1.00 over 4 trials", "- at 0.5 of the steps: 1.00 over 4 trials"]


# --- studies end to end ------------------------------------------------------------------------


def trials(study_config) -> list:
    return tune.open_study(study_config, create=False).get_trials(deepcopy=False)


@pytest.mark.slow
def test_a_tiny_study_continues_after_a_kill_and_reports_a_command_that_runs(tmp_path, capsys):
    # one seed a trial: how a trial's seeds make its value is the hand-built runs' test above (seeds_score)
    study_config = config(tmp_path, seeds=1, extra="--total-timesteps 3600")
    command = [sys.executable, TUNE, "--study", "tiny", "--presets", "ppo:cartpole", "--seeds", "1", "--trials", "2",
               "--space", "actor-learning-rate=log:1e-4:1e-2", "--extra=--total-timesteps 3600", "--prune-at", "0.5",
               "--eval-episodes", "2", "--workers", "2", "--parallel-trials", "1", "--runs-root", study_config.runs_root,
               "--output", study_config.output]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    study_dir = os.path.join(study_config.runs_root, "tune", "tiny")
    logs = os.path.join(study_dir, "trial-0", "ppo", "cartpole", "seed-*", "log.txt")
    deadline = time.monotonic() + 300
    try:  # kill it once trial 0's run paused at half its steps and went on from there
        while not glob.glob(logs) or not all("resuming" in open(p).read() for p in glob.glob(logs)):
            assert first.poll() is None and time.monotonic() < deadline, first.stdout.read() if first.poll() else ""
            time.sleep(0.05)
        children = descendants(first.pid)
        runs = [pid for pid in children if "ppo.py" in command_line(pid)]
        first.kill()
        first.wait()
    finally:
        first.kill()
    assert len(runs) == 1, children
    assert_gone(children)  # its run died with it
    assert [t.state for t in trials(study_config)] == [TrialState.RUNNING]

    again = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "trial 0 goes on at stage 2: --actor-learning-rate " in again.stdout
    done = trials(study_config)
    assert [t.state for t in done] == [TrialState.COMPLETE] * 2 and all(len(t.intermediate_values) == 1 for t in done)
    for trial in done:  # the killed trial, resumed, and the one drawn after it
        (path,) = glob.glob(os.path.join(study_dir, f"trial-{trial.number}", "ppo", "cartpole", "seed-*", "*",
                                         "completed.json"))
        summary = json.load(open(path))
        assert summary["global_step"] >= 3600 and len(summary["eval_returns"]) == 2
        # the pause comes at the first update at or past step 1800 (an update is 900 vector steps, autoresets left out)
        assert 1800 <= summary["resumed_at_step"] < 2700
        # a trial's value is its seed's evaluation: the mean of its episodes
        assert trial.value == pytest.approx(np.mean(summary["eval_returns"]))

    out = study_config.output
    assert sorted(os.listdir(out)) == ["optimization_history.png", "parallel_coordinate.png", "param_importances.png",
                                       "report.md", "table.md"]
    report = open(os.path.join(out, "report.md")).read()
    best = max(done, key=lambda t: t.value)
    assert f"Best: trial {best.number}, eval {best.value:.2f}" in report and "Importances (PED-ANOVA):" in report
    (line,) = [line for line in report.splitlines() if line.startswith("python cleanrl_style/ppo.py")]
    assert line.endswith(f"cartpole --total-timesteps 3600 --actor-learning-rate {best.params['actor-learning-rate']}")
    rows = [line for line in open(os.path.join(out, "table.md")).read().splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + 2  # the header and a row a trial
    assert "Pruners, by trial: median: 0-1." in report  # each trial kept the pruner it ran under
    # the report's command line runs as it stands, through ppo.py's own command line (a shorter budget here;
    # a script run from the shell is the runs' above)
    script, *argv = line.split()[1:]
    assert script == "cleanrl_style/ppo.py"
    summary = ppo.main(*ppo.cli([*argv, "--total-timesteps", "300", "--no-compile", "--runs-dir", str(tmp_path / "best")]))
    assert summary["global_step"] >= 300

    # the study has its trials: running it again runs nothing; other settings are refused in one line (in this
    # process: study_config is the command's settings, which a refusal below would show)
    capsys.readouterr()
    assert tune.main(study_config) == 0 and len(trials(study_config)) == 2 and "trial 2" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as changed:
        tune.main(dataclasses.replace(study_config, seeds=3))
    err = capsys.readouterr().err
    assert changed.value.code == 2 and err.count("\n") == 1
    assert err.startswith("tune.py: error: study 'tiny' was made with other settings (--seeds was 1)")


@pytest.mark.slow
def test_a_trial_whose_learning_rate_is_about_0_is_pruned(tmp_path):
    # the scripts refuse a learning rate of 0 (a space holding it is refused before any run, BAD_INPUTS);
    # 1e-9 is the nearest: its actor stays the uniform random policy
    # one seed a trial (a trial's value over several seeds is seeds_score's test): the pruned trial's part is the
    # pruner's, which compares trials
    study_config = config(tmp_path, study="zero", space=["actor-learning-rate=cat:0.003,1e-9"], prune_at=[0.5],
                          startup_trials=1, extra="--total-timesteps 9000", eval_episodes=1, seeds=1)
    study = tune.open_study(study_config)
    study.enqueue_trial({"actor-learning-rate": 0.003})
    study.enqueue_trial({"actor-learning-rate": 1e-9})
    assert tune.main(study_config) == 0
    learned, still = trials(study_config)
    assert learned.state == TrialState.COMPLETE and still.state == TrialState.PRUNED
    # a random policy keeps CartPole's pole up for about 22 steps an episode
    assert still.intermediate_values[0] < min(30, learned.intermediate_values[0])
    assert "actor_learning_rate=0.003)" in open(os.path.join(study_config.output, "report.md")).read()
    # its runs stopped at the pause and were not resumed
    for path in glob.glob(os.path.join(study_config.runs_root, "tune", "zero", "trial-1", "*", "*", "seed-*", "*")):
        assert not os.path.exists(os.path.join(path, "completed.json"))


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance at a time (Makefile: --dist loadgroup)
def test_a_study_runs_its_stages_on_ray(tmp_path):
    study_config = config(tmp_path, study="ray", seeds=1, trials=1, backend="ray")
    assert tune.main(study_config) == 0
    (trial,) = trials(study_config)
    assert trial.state == TrialState.COMPLETE and list(trial.intermediate_values) == [0]
    # the task returned the paused run's files, and the next task resumed it from them
    (path,) = glob.glob(os.path.join(study_config.runs_root, "tune", "ray", "trial-0", "ppo", "cartpole", "seed-1001",
                                     "*", "completed.json"))
    summary = json.load(open(path))
    assert summary["global_step"] >= 1800 and 900 <= summary["resumed_at_step"] < 1800
    assert trial.value == pytest.approx(np.mean(summary["eval_returns"]))
