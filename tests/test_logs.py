"""Tests of cleanrl_style/plumbing/logs.py: the hyperparameter table and HParams of a new run, a
resumed run's events trimmed to its checkpoint, the HParams metrics, the phase shares and the
progress line."""

import glob
import os
from dataclasses import dataclass

import numpy as np
import pytest
from google.protobuf.json_format import MessageToDict
from tensorboard.plugins.hparams import plugin_data_pb2
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import logs
from helpers import read_events


@dataclass
class FewArgs:
    seed: int = 3
    learning_rate: float = 0.5
    target_kl: float | None = None


def hparams_of(run_dir: str) -> dict:
    content = read_events(run_dir).SummaryMetadata("_hparams_/session_start_info").plugin_data.content
    return MessageToDict(plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info)["hparams"]


def test_a_new_run_starts_with_the_table_and_the_hparams_of_its_preset(tmp_path):
    writer = logs.open_writer(str(tmp_path), FewArgs(), "lunarlander-fast", restored=None)
    writer.close()
    events = read_events(str(tmp_path))
    text = events.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    assert text == "|param|value|\n|-|-|\n|seed|3|\n|learning_rate|0.5|\n|target_kl|None|"
    # the preset as given, and a field that may be None as text, so that every run's key keeps one type
    assert hparams_of(str(tmp_path)) == {"preset": "lunarlander-fast", "seed": 3.0, "learning_rate": 0.5,
                                         "target_kl": "None"}
    content = events.SummaryMetadata("_hparams_/experiment").plugin_data.content
    experiment = MessageToDict(plugin_data_pb2.HParamsPluginData.FromString(content).experiment)
    assert [m["name"]["tag"] for m in experiment["metricInfos"]] == list(logs.HPARAM_METRICS)


def write_old_run(run_dir) -> None:
    writer = SummaryWriter(str(run_dir))
    for step in (10, 20, 30):
        writer.add_scalar("charts/SPS", step, step)
    for episode in (1, 2, 3):
        writer.add_scalar("charts/episodic_return_by_episode", episode, episode)
    writer.add_scalar("eval/episodic_return", 5.0, 0)
    writer.close()


def test_a_resumed_run_keeps_its_events_up_to_the_checkpoint_once(tmp_path):
    write_old_run(tmp_path)
    (old,) = glob.glob(str(tmp_path / "events.out.tfevents.*"))
    (tmp_path / "completed.json").write_text("{}")
    writer = logs.open_writer(str(tmp_path), FewArgs(), "", restored={"global_step": 20, "episodes": {"returns": [1, 2]}})
    writer.add_scalar("charts/SPS", 25, 25)
    writer.close()
    assert not os.path.exists(old) and not (tmp_path / "completed.json").exists()  # unfinished again
    events = read_events(str(tmp_path))
    assert [(e.step, e.value) for e in events.Scalars("charts/SPS")] == [(10, 10), (20, 20), (25, 25)]
    assert [e.step for e in events.Scalars("charts/episodic_return_by_episode")] == [1, 2]  # by the episode count
    assert "eval/episodic_return" not in events.Tags()["scalars"]  # the evaluation comes again at the end
    assert "hyperparameters/text_summary" not in events.Tags()["tensors"]  # the old file had none: none is added


def test_events_two_old_files_share_are_copied_once(tmp_path):
    write_old_run(tmp_path / "a")
    (old,) = glob.glob(str(tmp_path / "a" / "events.out.tfevents.*"))
    copy = str(tmp_path / "a" / "events.out.tfevents.copy")
    with open(old, "rb") as f, open(copy, "wb") as g:
        g.write(f.read())
    writer = SummaryWriter(str(tmp_path / "b"))
    logs.keep_events_until(sorted([old, copy]), writer, global_step=30, episodes=3)
    writer.close()
    assert [e.step for e in read_events(str(tmp_path / "b")).Scalars("charts/SPS")] == [10, 20, 30]
    assert not glob.glob(str(tmp_path / "a" / "events.out.tfevents.*"))


def test_the_hparams_metrics_leave_out_what_the_run_does_not_have(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    logs.log_hparam_metrics(writer, {"mean_recent_return": 5.0, "best_recent_return": float("nan"),
                                     "eval_returns": None, "sps": 100, "seconds": 2.0, "global_step": 40})
    writer.close()
    events = read_events(str(tmp_path))
    assert set(events.Tags()["scalars"]) == {"hparams/final_return", "hparams/sps", "hparams/seconds"}
    assert [(e.step, e.value) for e in events.Scalars("hparams/final_return")] == [(40, 5.0)]


def test_explained_variance():
    assert logs.explained_variance(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0])) == 1.0
    assert logs.explained_variance(np.full(3, 2.0), np.array([1.0, 2.0, 3.0])) == 0.0
    assert np.isnan(logs.explained_variance(np.zeros(3), np.ones(3)))  # a constant target explains nothing


def test_phase_shares_are_of_the_time_between_two_logs(tmp_path, monkeypatch):
    clock = iter([0.0, 1.0, 4.0, 10.0, 20.0])
    monkeypatch.setattr(logs.time, "perf_counter", lambda: next(clock))
    timer = logs.PhaseTimer("env", "update")  # created at 0
    with timer("env"):  # 1 to 4: 3 seconds
        pass
    timer.add_elsewhere(np.array([2.0]), "update")  # another process's 2 seconds so far
    writer = SummaryWriter(str(tmp_path))
    timer.log(writer, global_step=7)  # at 10: shares of 10 seconds
    timer.add_elsewhere(np.array([6.0]), "update")  # 4 more since the last call
    timer.log(writer, global_step=8)  # at 20
    writer.close()
    events = read_events(str(tmp_path))
    assert [e.value for e in events.Scalars("charts/time_env")] == pytest.approx([0.3, 0.0])
    assert [e.value for e in events.Scalars("charts/time_update")] == pytest.approx([0.2, 0.4])


def test_off_a_terminal_the_progress_is_a_line_every_few_seconds(capsys):
    progress = logs.Progress(total_timesteps=100, total_episodes=10, every_seconds=3600.0, first_after=0.0)
    progress.update(50, 12.34, 500, episodes_done=4)
    progress.update(55, 12.34, 500, episodes_done=5)  # the next line is an hour away
    logs.Progress(total_timesteps=100, first_after=0.0).update(60, 1.0, 5)
    quiet = logs.Progress(total_timesteps=100, first_after=3600.0)
    quiet.update(70, 1.0, 5)
    assert capsys.readouterr().out.splitlines() == ["episode 4 step 50 mean return 12.3 SPS 500",
                                                    "step 60 mean return 1.0 SPS 5"]
