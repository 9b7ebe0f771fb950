"""benchmarks/update_cost.py in its quick mode: it times every case with every optimizer and writes
its files. Its timings are benchmark output, never test assertions."""

import json

import pytest

import update_cost


def test_quick_mode_times_each_optimizer_and_writes_the_table(tmp_path):
    output = str(tmp_path / "update_cost")
    rows = update_cost.main(update_cost.Config(quick=True, output=output))
    assert [row["case"] for row in rows] == ["ddqn:cartpole", "ddqn:cartpole-fast", "ppo:lunarlander-fast"]
    for row in rows:
        assert row["eager_ms"] > 0 and row["eager_first_s"] > 0 and row["updates_per_run"] > 0, row
    with open(output + ".json") as f:
        assert json.load(f) == rows
    table = open(output + ".md").read()
    assert "| ppo:lunarlander-fast |" in table and "| case | eager |" in table


def test_an_unknown_preset_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        update_cost.main(update_cost.Config(cases=["ppo:nope"], quick=True))
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "update_cost.py: error: ppo.py has no preset 'nope'\n"
