"""benchmarks/throughput.py in its quick mode: it runs every measurement and writes its files.
Its timings are benchmark output, never test assertions."""

import csv
import os

import pytest

import throughput


@pytest.mark.slow
def test_quick_mode_writes_the_table_the_csv_and_the_plot(tmp_path):
    output = str(tmp_path / "throughput")
    rows = throughput.main(throughput.Config(quick=True, vector_modes=["sync", "native"], output=output))
    with open(output + ".csv") as f:
        written = list(csv.DictReader(f))
    # native exists for CartPole only, so BipedalWalker has sync rows alone
    expected = {(case, mode, n, pipeline) for case in throughput.QUICK_CASES for mode in ("sync", "native")
                for n in (1, 2) for pipeline in (False, True) if mode == "sync" or "cartpole" in case}
    assert {(row["case"], row["vector_mode"], int(row["num_envs"]), row["pipeline"] == "True")
            for row in written} == expected
    assert len(rows) == len(written)
    for row in rows:
        assert row["ceiling_sps"] > 0 and row["trainer_sps"] > 0 and row["cores_busy"] > 0
        assert {key for key in row if key.endswith("_share")} == {f"{phase}_share" for phase in throughput.PHASES}
        # each phase the scripts log was measured; the learner's own update is a part of its time
        assert all(row[f"{phase}_share"] > 0 for phase in ("env", "act", "update")), row
        assert row["update_share"] < 1, row
        if row["pipeline"]:  # the collector's phases overlap the update: no rest to speak of
            assert row["other_share"] is None
        else:  # the rest of one process's time, which must not come out negative
            assert row["env_share"] + row["act_share"] < 1 and row["other_share"] >= 0, row
    table = open(output + ".md").read()
    assert "| ddqn:cartpole | CartPole-v1 | native | 2 | no |" in table and "full/bare" in table
    assert "| ppo:cartpole | CartPole-v1 | sync | 2 | yes |" in table
    assert "| ddqn:cartpole | CartPole-v1 | sync | 1 | yes |" in table
    assert os.path.getsize(output + ".png") > 10_000
