"""benchmarks/versus_cleanrl.py with a stand-in for CleanRL's script (it prints an SPS as CleanRL's
does): every round runs the three scripts, and the table and the ratios are written. The SPS are
benchmark output, never test assertions."""

import json
import subprocess
import sys

import pytest

import versus_cleanrl


@pytest.mark.slow
def test_the_rounds_run_every_script_and_write_the_ratios(tmp_path):
    stand_in = tmp_path / "cleanrl_ppo.py"
    stand_in.write_text("import sys\nassert '--runs-dir' in sys.argv and '--num-envs' in sys.argv\nprint('SPS: 1000')\n")
    output = str(tmp_path / "versus")
    results = versus_cleanrl.main(versus_cleanrl.Config(cleanrl_script=str(stand_in), rounds=1,
                                                        total_timesteps=4096, output=output))
    assert results["sps"]["CleanRL ppo.py"] == [1000]
    # ppo.py in each layout, EnvPool's included (in the dev extra)
    assert list(results["sps"])[1:] == list(versus_cleanrl.OURS)
    ours = [results["sps"][name][0] for name in versus_cleanrl.OURS]
    assert all(value > 0 for value in ours)
    assert results["ratio_to_cleanrl"]["CleanRL ppo.py"] == 1.0
    # each round's ratio is of that round's CleanRL run: 1000 SPS here
    assert results["ratio_per_round"] == {"CleanRL ppo.py": [1.0],
                                          **{name: [round(value / 1000, 2)] for name, value in zip(versus_cleanrl.OURS, ours)}}
    with open(output + ".json") as f:
        assert json.load(f) == results
    assert "| CleanRL ppo.py | 1000 | 1000 | 1.00x | 1.00x |" in open(output + ".md").read()


@pytest.mark.slow  # a process of its own, which imports torch
def test_a_missing_cleanrl_script_is_one_line(tmp_path):
    result = subprocess.run([sys.executable, versus_cleanrl.__file__, "--cleanrl-script", str(tmp_path / "nope.py")],
                            capture_output=True, text=True)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip() == f"versus_cleanrl.py: --cleanrl-script {tmp_path / 'nope.py'} is no file"
