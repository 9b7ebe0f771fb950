"""Tests of cleanrl_style/plumbing/processes.py: memory a forked process shares, weights published
under version counters, random streams, counters and episodes handed across, and the second
process's life: its messages, its failure in one line, its pause for a checkpoint, its end."""

import os
import time

import numpy as np
import pytest
import torch.nn as nn
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import processes
from cleanrl_style.plumbing.episodes import Episodes
from helpers import assert_gone, shared_memory_entries


def test_shared_memory_is_seen_by_a_forked_process_and_leaves_no_file():
    before = shared_memory_entries()
    array = processes.shared_zeros((3, 2), np.float32)
    assert array.shape == (3, 2) and not array.any() and processes.shared_zeros(0, bool).size == 0
    pid = os.fork()
    if pid == 0:  # the child writes, then leaves at once
        array[1, 1] = 7.0
        os._exit(0)
    os.waitpid(pid, 0)
    assert array[1, 1] == 7.0 and shared_memory_entries() <= before


def test_weights_round_trip_through_a_flat_array():
    a, b = nn.Linear(3, 2), nn.Linear(3, 2)
    flat = np.zeros(8, np.float32)
    processes.write_weights(a, flat)
    view = b.weight.detach().numpy()  # a numpy view of b's weights, as the numpy policies hold
    processes.read_weights(flat, b)
    np.testing.assert_array_equal(view, a.weight.detach().numpy())
    np.testing.assert_array_equal(b.bias.detach().numpy(), a.bias.detach().numpy())


def test_published_weights_are_taken_once_and_a_copy_raced_with_is_not():
    learner, acting = nn.Linear(2, 1), nn.Linear(2, 1)
    weights = processes.SharedWeights(learner, version=3)
    assert (weights.published, weights.taken) == (3, 3) and not weights.take(acting)  # nothing newer
    weights.publish(learner, 4)
    assert weights.take(acting) and weights.taken == 4 and not weights.take(acting)
    np.testing.assert_array_equal(acting.weight.detach().numpy(), learner.weight.detach().numpy())
    weights.versions[0] = 6  # the learner began copying version 6 over version 5's
    weights.versions[1] = 5
    assert not weights.take(acting) and weights.taken == 4  # it keeps its weights and tries again


def test_random_streams_cross_as_words_and_come_back_as_generators():
    a, b = np.random.default_rng(1), np.random.default_rng(2)
    a.random(3)
    b.integers(0, 10, size=1)
    streams = processes.SharedStreams("a", "b")
    streams.write({"a": a, "b": b})
    again = streams.generators()
    assert again["a"].random() == a.random() and again["b"].integers(1 << 30) == b.integers(1 << 30)


def test_counters_are_named():
    counters = processes.SharedCounters(global_step=5, learning_from=-1)
    counters["global_step"] += 3
    assert (counters["global_step"], counters["learning_from"]) == (8, -1)


def test_episodes_cross_in_order_through_the_ring_and_a_full_ring_says_so(tmp_path):
    ring = processes.SharedEpisodes(num_envs=1, finished=10, capacity=3)
    for ret in (1.0, 2.0, 3.0):
        ring.record(ret, length=4, global_step=int(ret) * 10, ended_at=ret)
    assert ring.finished == 13 and ring.full()
    writer = SummaryWriter(str(tmp_path))
    episodes = Episodes(1, writer, start_time=0.0)
    assert list(ring.drain(episodes)) == [10, 20, 30] and not ring.full()
    assert episodes.returns == [1.0, 2.0, 3.0] and list(ring.drain(episodes)) == []
    ring.record(4.0, 1, 40, 4.0)  # the slot of the first, read already
    assert list(ring.drain(episodes)) == [40] and episodes.returns[-1] == 4.0
    writer.close()


def echo(connection, control, prefix):
    while not control.stop[0]:
        if connection.poll(0.01):
            message = connection.recv()
            connection.send((prefix, message))


def raise_at_once(connection, control):
    raise RuntimeError("the simulator broke")


def exit_at_once(connection, control):
    os._exit(3)


def test_messages_cross_and_close_stops_the_process():
    worker = processes.Worker("collector", echo, "got")
    worker.send(("hello",))
    assert worker.receive() == ("got", ("hello",))
    pid = worker.process.pid
    worker.close()
    assert worker.control.done[0] and worker.process.exitcode == 0
    assert_gone({pid})


def test_the_process_is_named_as_the_worker_for_top_and_the_breakdown():
    worker = processes.Worker("env helper", echo, "got")
    worker.send(("hello",))
    worker.receive()  # it runs its target, so it has named itself
    with open(f"/proc/{worker.process.pid}/comm") as f:
        assert f.read().strip() == "env helper"
    worker.close()


def test_an_exception_in_the_process_reaches_the_learner_in_one_line():
    worker = processes.Worker("collector", raise_at_once)
    with pytest.raises(processes.WorkerFailed) as error:
        worker.receive()
    assert str(error.value) == "the collector process failed: RuntimeError: the simulator broke"
    worker.close()


def test_a_process_that_dies_is_reported_with_its_exit_code():
    worker = processes.Worker("collector", exit_at_once)
    with pytest.raises(processes.WorkerFailed, match=r"^the collector process died \(exit code 3\)$"):
        worker.receive()
    with pytest.raises(processes.WorkerFailed, match=r"died \(exit code 3\)"):
        worker.check()
    worker.close()


def hold_when_asked(connection, control, steps):
    while not control.stop[0]:
        control.wait_while(lambda: False)
        if control.pause[0]:
            control.hold()
            continue
        steps[0] += 1
        time.sleep(0.001)


def test_a_paused_process_waits_until_it_is_resumed():
    steps = processes.shared_zeros(1, np.int64)
    worker = processes.Worker("collector", hold_when_asked, steps)
    while steps[0] < 3:
        time.sleep(0.001)
    worker.pause()
    assert worker.control.paused[0]
    held = int(steps[0])
    time.sleep(0.05)
    assert steps[0] == held  # it took no step while paused
    worker.resume()
    while steps[0] <= held:
        time.sleep(0.001)
    worker.close()
    assert worker.process.exitcode == 0


def test_waiting_ends_when_the_condition_does_or_when_the_learner_asks():
    control = processes.Control()
    checks = iter([True, True, False])
    control.wait_while(lambda: next(checks))  # returns once busy() is False
    control.stop[0] = 1
    start = time.monotonic()
    control.wait_while(lambda: True)  # a stop ends it at once
    assert time.monotonic() - start < 1.0
