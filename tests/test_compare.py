"""benchmarks/compare.py on hand-built sweeps of the same presets."""

import os

import numpy as np
import pytest

import compare
from helpers import write_returns


def hand_built_sweep(root, sweep, preset, finals, sps, evaluated=False):
    """A sweep of ddqn.py `preset`: seed k's 150 episodes all return finals[k-1], episode i ending
    i seconds in at step 100 i; evaluated, its final policy returns finals[k-1] - 10 and + 30."""
    for seed, final in enumerate(finals, start=1):
        evaluation = {"eval_returns": [final - 10.0, final + 30.0]} if evaluated else {}
        write_returns(str(root / sweep / "ddqn" / preset / f"seed-{seed}" / "run"), np.full(150, final),
                      np.arange(1, 151) * 100, episode_seconds=np.arange(1.0, 151.0), sps=sps,
                      best_recent_return=final, **evaluation)


@pytest.mark.slow
def test_the_table_puts_the_second_sweep_against_the_firsts_spread(tmp_path):
    root = tmp_path / "runs"
    hand_built_sweep(root, "ref", "cartpole-fast", [400.0, 480.0], sps=1000)
    hand_built_sweep(root, "new", "cartpole-fast", [450.0, 490.0], sps=2000, evaluated=True)
    hand_built_sweep(root, "ref", "cartpole", [100.0, 300.0], sps=500)
    hand_built_sweep(root, "new", "cartpole", [50.0, 200.0], sps=900)
    hand_built_sweep(root, "new", "lunarlander", [10.0], sps=900)  # in one sweep only: left out
    output = str(tmp_path / "out")
    written = compare.main(compare.Config(sweeps=["ref", "new"], labels=["serial", "pipelined"],
                                          runs_root=str(root), output=output))
    assert sorted(os.path.basename(path) for path in written) == ["ddqn_cartpole-fast.png", "ddqn_cartpole.png"]
    table = open(os.path.join(output, "table.md")).read().splitlines()
    assert table[0] == "# pipelined against serial"
    rows = [line for line in table if line.startswith("| ddqn:")]
    # CartPole is solved at a 100-episode mean of 475: the 480 and 490 seeds reach it at episode 100
    # an evaluated seed's mean is its final return + 10
    assert rows == [
        "| ddqn:cartpole | serial | 2 | 200.0 +/- 100.0 | 200.0 +/- 100.0 | not evaluated | 500 | 12 | never (0/2) "
        "| 100.0, 300.0 | - | - |",
        "| ddqn:cartpole | pipelined | 2 | 125.0 +/- 75.0 | 125.0 +/- 75.0 | not evaluated | 900 | 12 | never (0/2) "
        "| 50.0, 200.0 | - | 1 of 2 seeds below |",
        "| ddqn:cartpole-fast | serial | 2 | 440.0 +/- 40.0 | 440.0 +/- 40.0 | not evaluated | 1000 | 12 "
        "| 100 (1/2) | 400.0, 480.0 | - | - |",
        "| ddqn:cartpole-fast | pipelined | 2 | 470.0 +/- 20.0 | 470.0 +/- 20.0 | 480.0 +/- 20.0 | 2000 | 12 "
        "| 100 (1/2) | 450.0, 490.0 | 460.0, 500.0 | within or above |",
    ]


@pytest.mark.slow
def test_a_third_sweep_is_judged_against_the_first(tmp_path):
    root = tmp_path / "runs"
    for sweep, finals in [("ref", [400.0, 480.0]), ("a", [450.0, 490.0]), ("b", [300.0, 500.0])]:
        hand_built_sweep(root, sweep, "cartpole-fast", finals, sps=1000)
    output = str(tmp_path / "out")
    compare.main(compare.Config(sweeps=["ref", "a", "b"], labels=["preset", "flag a", "flag b"], runs_root=str(root),
                                output=output))
    table = open(os.path.join(output, "table.md")).read().splitlines()
    assert table[0] == "# flag a, flag b against preset"
    assert [line.rsplit("|", 2)[-2].strip() for line in table if line.startswith("| ddqn:")] == [
        "-", "within or above", "1 of 2 seeds below"]


def test_verdicts():
    assert compare.verdict([1.0, 3.0], [1.0, 2.0, 3.0]) == "within"
    assert compare.verdict([1.0, 3.0], [2.0, 4.0]) == "within or above"
    assert compare.verdict([1.0, 3.0], [0.5, 0.9, 2.0]) == "2 of 3 seeds below"


def test_sweeps_without_a_preset_in_common_are_one_line(tmp_path, capsys):
    hand_built_sweep(tmp_path / "runs", "ref", "cartpole", [100.0], sps=1)
    with pytest.raises(SystemExit) as exit_info:
        compare.main(compare.Config(sweeps=["ref", "none"], runs_root=str(tmp_path / "runs"),
                                    output=str(tmp_path / "out")))
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "compare.py: error: the sweeps ref and none have no finished preset in common\n"
