"""benchmarks/learning_bars.py: what --cases refuses before any run."""

import json

import pytest

import learning_bars


def test_an_unknown_case_is_refused_in_one_line(tmp_path):
    with pytest.raises(SystemExit, match=r"^learning_bars.py: error: --cases takes ddqn:cartpole-fast, ppo:cartpole; "
                                         r"not ddqn:nope$"):
        learning_bars.main(learning_bars.Config(cases=("ddqn:nope",), runs_root=str(tmp_path / "runs"),
                                                output=str(tmp_path / "bars")))
    assert not (tmp_path / "runs").exists()


def test_one_case_needs_the_others_rows_in_the_json(tmp_path):
    (tmp_path / "bars.json").write_text(json.dumps({"ddqn:cartpole-fast": {"extra": "", "seeds": {}}}))
    with pytest.raises(SystemExit, match=r"bars.json has no ppo:cartpole: run it too$"):
        learning_bars.main(learning_bars.Config(cases=("ddqn:cartpole-fast",), runs_root=str(tmp_path / "runs"),
                                                output=str(tmp_path / "bars")))
    assert not (tmp_path / "runs").exists()
