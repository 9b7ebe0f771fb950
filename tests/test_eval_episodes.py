"""benchmarks/eval_episodes.py: a seed's evaluation split at the bar, pooled over folders, on hand-built records."""

import json

import numpy as np
import pytest

import eval_episodes
from cleanrl_style.plumbing.runfolder import Run
from common import record_path, write_record


def write(root, sweep, seed, eval_returns):
    run = Run(returns=np.array([1.0]), steps=np.array([10]), seconds=np.array([0.5]),
              summary={} if eval_returns is None else {"eval_returns": eval_returns})
    write_record(run, record_path(str(root), sweep, "ppo_continuous", "bipedalwalker-fast", seed))


def test_a_seed_is_split_at_the_bar():
    row = eval_episodes.seed_row(3, np.array([300.0, 310.0, -50.0, 200.0]), bar=200.0)
    assert row == {"seed": 3, "episodes": 4, "below": 1, "mean": 190.0, "kept_mean": 270.0, "kept_lowest": 200.0}
    none_kept = eval_episodes.seed_row(1, np.array([-100.0, 0.0]), bar=200.0)
    assert none_kept["kept_mean"] is None and none_kept["kept_lowest"] is None and none_kept["below"] == 2


def test_folders_are_read_in_seed_order_pooled_and_written(tmp_path):
    write(tmp_path, "a", 10, [305.0, 300.0, -60.0, 310.0])
    write(tmp_path, "a", 2, [320.0, 318.0])
    write(tmp_path, "a", 5, None)  # a run that did not evaluate is left out
    write(tmp_path, "b", 1, [-100.0, 290.0, 295.0, 300.0])
    folders = [str(tmp_path / sweep / "ppo_continuous" / "bipedalwalker-fast") for sweep in ("a", "b")]
    output = tmp_path / "out" / "bw"
    assert eval_episodes.main(eval_episodes.Config(folders=folders, bar=200.0, episodes=10, output=str(output))) == 0
    written = json.loads((tmp_path / "out" / "bw.json").read_text())
    assert [row["seed"] for row in written["folders"]["a bipedalwalker-fast"]] == [2, 10]
    assert written["folders"]["a bipedalwalker-fast"][1]["kept_mean"] == pytest.approx(305.0)
    every = written["pooled"]
    assert (every["seeds"], every["seeds_without"], every["episodes"], every["below"]) == (3, 1, 10, 2)
    assert every["share"] == pytest.approx(0.2) and every["all_kept_chance"] == pytest.approx(0.8 ** 10)
    text = (tmp_path / "out" / "bw.md").read_text()
    assert "| a bipedalwalker-fast | 10 | 4 | 1 | 213.8 | 305.0 | 300.0 |" in text
    assert "| b bipedalwalker-fast | 1 | 4 | 1 | 196.2 | 295.0 | 290.0 |" in text
    assert "2 of 10 episodes below 200 (20.0%); 1 of 3 seeds with none" in text
    assert "10 episodes all end at or above it with a chance of 0.11." in text


def test_a_folder_without_evaluations_is_refused_in_one_line(tmp_path, capsys):
    write(tmp_path, "a", 1, None)
    with pytest.raises(SystemExit) as exit_info:
        eval_episodes.main(eval_episodes.Config(folders=[str(tmp_path / "a" / "ppo_continuous" / "bipedalwalker-fast")],
                                                output=str(tmp_path / "out")))
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().endswith("holds no evaluated records (seed-<k>.npz)")
    assert not (tmp_path / "out.md").exists()
    with pytest.raises(SystemExit):
        eval_episodes.main(eval_episodes.Config(folders=[], output=str(tmp_path / "out")))
