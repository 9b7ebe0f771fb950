"""benchmarks/throughput.py in its quick mode: it runs every measurement and writes its files.
Its timings are benchmark output, never test assertions."""

import csv
import os
import time

import pytest

import throughput
from cleanrl_style.plumbing import processes


@pytest.mark.slow
def test_quick_mode_writes_the_table_the_csv_and_the_plot(tmp_path):
    output = str(tmp_path / "throughput")
    # two envs alone (quick mode's default is 1 and 2): a vector of more than one env, in every layout
    rows = throughput.main(throughput.Config(quick=True, vector_modes=["sync", "native"], num_envs=[2], output=output))
    with open(output + ".csv") as f:
        written = list(csv.DictReader(f))
    # native exists for CartPole only, so BipedalWalker has sync rows alone
    expected = {(case, mode, n, pipeline) for case in throughput.QUICK_CASES for mode in ("sync", "native")
                for n in (2,) for pipeline in (False, True) if mode == "sync" or "cartpole" in case}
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
    assert "| ddqn:cartpole | CartPole-v1 | sync | 2 | yes |" in table
    assert os.path.getsize(output + ".png") > 10_000


def spin(connection, control):
    while not control.stop[0]:
        pass


def sleep(connection, control):
    while not control.stop[0]:
        time.sleep(0.01)


def wait_until_named(*workers, timeout: float = 30) -> None:
    """A worker names itself once forked (prctl): on a loaded machine that can take a while."""
    deadline = time.monotonic() + timeout
    for worker in workers:
        while throughput.read_text(f"/proc/{worker.process.pid}/comm") != worker.process.name:
            assert time.monotonic() < deadline, f"{worker.process.name} never named itself"
            time.sleep(0.01)


@pytest.mark.slow
def test_the_breakdown_tells_a_busy_process_from_a_blocked_one_by_its_name():
    # a spinning "collector" and a sleeping "env helper" beside this process, which sleeps too
    with throughput.ProcessTree(interval=0.02) as tree:
        busy, idle = processes.Worker("collector", spin), processes.Worker("env helper", sleep)
        wait_until_named(busy, idle)
        start = time.time()
        time.sleep(1.0)
        end = time.time()
        busy.close(), idle.close()
    rows = {row["process"]: row for row in tree.breakdown(start, end)}
    assert list(rows) == ["main", "collector", "env helper"] and all(row["count"] == 1 for row in rows.values())
    for row in rows.values():  # the three shares of a one-thread process add up to its wall time
        assert row["on_core"] + row["waiting_for_core"] + row["blocked"] == pytest.approx(1, abs=0.02)
        assert row["cores"] == row["on_core"]
    # a spinner is never blocked: it runs or waits for a core (how it splits the two depends on what else
    # the machine runs, 0.40 on a core beside a 4-worker test suite); a sleeper is blocked nearly always
    assert rows["collector"]["blocked"] < 0.1
    for name in ("main", "env helper"):
        assert rows[name]["on_core"] < 0.1 < rows["collector"]["on_core"] and rows[name]["blocked"] > 0.8


def test_a_process_that_did_not_live_through_the_window_is_left_out():
    tree = throughput.ProcessTree()
    tree.samples = {1: ("main", [(0.0, 0.0, 0.0), (10.0, 5.0, 1.0)]),
                    2: ("collector", [(0.0, 0.0, 0.0), (8.0, 8.0, 0.0)]),  # gone at 80% of the window
                    3: ("env worker", [(1.0, 0.0, 0.0), (10.0, 9.0, 0.0)]),  # started at 10%: 90% counts
                    4: ("env worker", [(0.5, 0.0, 0.0), (10.0, 9.5, 0.0)])}
    rows = tree.breakdown(0.0, 10.0)
    assert [row["process"] for row in rows] == ["main", "env worker"]
    assert rows[0]["on_core"] == pytest.approx(0.5) and rows[0]["waiting_for_core"] == pytest.approx(0.1)
    assert rows[0]["blocked"] == pytest.approx(0.4)
    # two env workers: their cores add up, their shares are each one's on average (before a process starts,
    # the interpolation holds its first sample: nothing ran)
    assert rows[1]["count"] == 2 and rows[1]["cores"] == pytest.approx(1.85)
    assert rows[1]["on_core"] == pytest.approx(0.925)


def test_a_process_that_ends_between_two_reads_keeps_its_name(monkeypatch):
    # its threads were read, then it was reaped before its comm was: that sample is dropped, not renamed
    helper = processes.Worker("env helper", sleep)
    try:
        wait_until_named(helper)
        comm = f"/proc/{helper.process.pid}/comm"
        tree = throughput.ProcessTree()
        tree.sample(None)
        read = throughput.read_text
        monkeypatch.setattr(throughput, "read_text", lambda path: None if path == comm else read(path))
        tree.sample(None)
    finally:
        helper.close()
    role, points = tree.samples[helper.process.pid]
    assert role == "env helper" and len(points) == 1
