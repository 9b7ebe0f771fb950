"""benchmarks/throughput.py in its quick mode: it runs every measurement and writes its files.
Its timings are benchmark output, never test assertions."""

import csv
import os

import throughput


def test_quick_mode_writes_the_table_the_csv_and_the_plot(tmp_path):
    output = str(tmp_path / "throughput")
    rows = throughput.main(throughput.Config(quick=True, vector_modes=["sync", "native"], output=output))
    with open(output + ".csv") as f:
        written = list(csv.DictReader(f))
    # native exists for CartPole only, so BipedalWalker has sync rows alone
    expected = {(case, mode, n) for case in throughput.QUICK_CASES for mode in ("sync", "native") for n in (1, 2)
                if mode == "sync" or "cartpole" in case}
    assert {(row["case"], row["vector_mode"], int(row["num_envs"])) for row in written} == expected
    assert len(rows) == len(written)
    for row in rows:
        assert row["ceiling_sps"] > 0 and row["trainer_sps"] > 0
        # the scripts log env, act and update; other is the rest and must not come out negative
        assert {key for key in row if key.endswith("_share")} == {f"{phase}_share" for phase in throughput.PHASES}
        assert all(0 < row[f"{phase}_share"] < 1 for phase in ("env", "act", "update")), row
        assert row["other_share"] >= 0, row
    table = open(output + ".md").read()
    assert "| ddqn:cartpole | CartPole-v1 | native | 2 |" in table and "full/bare" in table
    assert os.path.getsize(output + ".png") > 10_000
