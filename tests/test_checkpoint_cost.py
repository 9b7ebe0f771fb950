"""benchmarks/checkpoint_cost.py in its quick mode: it measures every checkpoint of each case and
writes its files. Its timings are benchmark output, never test assertions."""

import json

import pytest

import checkpoint_cost


@pytest.mark.slow
def test_quick_mode_measures_every_checkpoint_and_writes_the_table(tmp_path):
    output = str(tmp_path / "checkpoint_cost")
    cases = ["ddqn:cartpole", "ppo:lunarlander-fast", "ppo_continuous:bipedalwalker-fast"]
    rows = checkpoint_cost.main(checkpoint_cost.Config(cases=cases, quick=True, output=output))
    assert [row["case"] for row in rows] == cases
    # ddqn: a checkpoint every 400 of its 2000 steps, the last at its end; PPO checks after each update,
    # and one update of these presets is longer than the quick run
    assert [row["checkpoints"] for row in rows] == [5, 1, 1]
    for row in rows:
        assert row["megabytes"] > 0 and 0 < row["seconds_mean"] <= row["seconds_max"] and row["share_at_default"] > 0
    with open(output + ".json") as f:
        assert json.load(f) == rows
    assert "| ppo:lunarlander-fast |" in open(output + ".md").read()
