"""Tests of benchmarks/same_as_before.py's comparison, on hand-built runs: the same run compares the
same, a changed scalar or weight is found, wall-clock scalars and the runs folder are left out."""

import torch
from torch.utils.tensorboard import SummaryWriter

import same_as_before
from cleanrl_style.plumbing.logs import write_hparams
from cleanrl_style.plumbing.checkpoints import save_model
from test_logs import FewArgs


def hand_run(run_dir, returns, sps, weight: float) -> str:
    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", f"|runs_dir|{run_dir.parent}|")
    write_hparams(writer, FewArgs(), "small", str(run_dir))
    for step, (ret, rate) in enumerate(zip(returns, sps)):
        writer.add_scalar("charts/episodic_return", ret, step)
        writer.add_scalar("charts/SPS", rate, step)
    writer.close()
    save_model(str(run_dir / "toy.cleanrl_model"), "toy.py", "CartPole-v1", agent={"w": torch.full((2,), weight)})
    return str(run_dir)


def test_runs_alike_but_for_their_clocks_and_folders_compare_the_same(tmp_path):
    old = hand_run(tmp_path / "old" / "run", [1.0, 2.0], [100, 200], 0.5)
    new = hand_run(tmp_path / "new" / "run", [1.0, 2.0], [150, 90], 0.5)
    assert same_as_before.differences(old, new, None, compare_weights=True) == []


def test_a_changed_return_or_weight_is_found(tmp_path):
    old = hand_run(tmp_path / "old" / "run", [1.0, 2.0], [100, 200], 0.5)
    new = hand_run(tmp_path / "new" / "run", [1.0, 2.5], [100, 200], 0.25)
    assert same_as_before.differences(old, new, None, compare_weights=True) == [
        "charts/episodic_return differs", "weight agent.w differs"]
    assert same_as_before.differences(old, new, {"charts/SPS"}, compare_weights=False) == ["no scalars compared"]
