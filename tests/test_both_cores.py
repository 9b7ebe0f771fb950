"""benchmarks/both_cores.py: its 2-core limit on hand-built numbers, and its quick mode writes every
layout of every case. Its timings are benchmark output, never test assertions."""

import json

import pytest

import both_cores


def test_the_limit_spreads_a_steps_cpu_seconds_over_two_cores():
    # envs at 10,000 SPS in one process (100 us a step), 60 us of acting, update and the rest: 80 us a step
    assert both_cores.two_core_limit(10_000, 10e-6, 40e-6, 10e-6) == pytest.approx(1 / 80e-6)
    assert both_cores.two_core_limit(10_000, 0, 0, 0) == pytest.approx(20_000)
    # the serial run's shares over its SPS are its CPU seconds per step: 40% act at 1000 SPS is 400 us
    row = {"ceiling_sync_sps": 2000.0, "layouts": {"sync": {"sps": 1000.0, "act_share": 0.4, "update_share": 0.1,
                                                           "other_share": 0.0}}}
    assert both_cores.limit_of(row) == pytest.approx(2 / (500e-6 + 400e-6 + 100e-6))


@pytest.mark.slow
def test_quick_mode_measures_every_layout_and_writes_its_files(tmp_path):
    output = str(tmp_path / "both_cores")
    (cases,) = both_cores.main(both_cores.Config(cases=["ppo:lunarlander-fast"], quick=True, output=output))
    (row,) = cases
    assert list(row["layouts"]) == ["sync", "split", "sync pipelined", "split pipelined", "envpool",
                                    "envpool pipelined", "sync pipelined x2 collectors"]
    assert all(row[f"ceiling_{mode}_sps"] > 0 for mode in ("sync", "split", "envpool", "envpool_one_thread"))
    assert row["limit_sps"] > 0 and row["limit_envpool_sps"] > 0
    assert all(layout["sps"] > 0 and layout["cores_busy"] > 0 for layout in row["layouts"].values())
    # each layout's processes, by the names plumbing gives them
    names = {layout: [process["process"] for process in m["processes"]] for layout, m in row["layouts"].items()}
    assert names["sync"] == names["envpool"] == ["trainer"] and names["split"] == ["trainer", "env helper"]
    assert names["sync pipelined"] == names["envpool pipelined"] == ["learner", "collector"]
    assert names["split pipelined"] == ["learner", "collector", "env helper"]
    assert names["sync pipelined x2 collectors"] == ["learner", "collector"]  # the second counted with the first
    assert json.load(open(output + ".json"))["rounds"] == [[json.loads(json.dumps(row))]]
    table = open(output + ".md").read()
    assert "| ppo:lunarlander-fast | 8 |" in table and "|  | split pipelined |" in table
    assert "|  |  | env helper |" in table
    # the tables written again from the JSON alone are the same
    both_cores.main(both_cores.Config(output=output, rewrite=True))
    assert open(output + ".md").read() == table
