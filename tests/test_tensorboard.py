"""What the scripts write, as a real TensorBoard serves it: a server started over two runs of each
script answers its HTTP data endpoints with the scalars, the hyperparameters table and the
HParams dashboard's experiment and session groups, with each run's metric values."""

import time

import pytest

from cleanrl_style.plumbing.logs import HPARAM_METRICS
from helpers import cli_args, tensorboard_server

ALL_STATUSES = ["STATUS_UNKNOWN", "STATUS_SUCCESS", "STATUS_FAILURE", "STATUS_RUNNING"]
RUNS = {
    "ddqn": ["cartpole", "--total-timesteps", "600"],
    "ppo": ["cartpole", "--total-timesteps", "600", "--update-timesteps", "300"],
    "ppo_continuous": ["bipedalwalker-fast", "--env-id", "Pendulum-v1", "--max-episode-steps", "200",
                       "--total-timesteps", "1600", "--update-timesteps", "800", "--num-envs", "2"],
}


def session_groups(query, expected: int, timeout: float = 60) -> list[dict]:
    """The HParams session groups once the server has loaded `expected` of them (it reads in the background)."""
    deadline = time.monotonic() + timeout
    while True:
        groups = query("/data/plugin/hparams/session_groups", {
            "experimentName": "", "allowedStatuses": ALL_STATUSES, "colParams": [], "startIndex": 0,
            "sliceSize": 100})["sessionGroups"]
        done = [g for g in groups if len(g["metricValues"]) >= 4]  # the run's end logged its metrics
        if len(done) >= expected or time.monotonic() > deadline:
            return groups
        time.sleep(0.5)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_tensorboard_serves_the_scalars_the_table_and_the_hparams(request, tmp_path, name):
    script = request.getfixturevalue(name)
    logdir = tmp_path / "runs"
    summaries = [script.main(*script.cli([*RUNS[name], "--runs-dir", str(logdir), "--seed", "1", "--eval-episodes", "2"])),
                 script.main(*script.cli([*RUNS[name], "--runs-dir", str(logdir), "--seed", "2"]))]
    runs = {s["run_dir"].rsplit("/", 1)[1]: s for s in summaries}
    with tensorboard_server(logdir) as query:
        groups = session_groups(query, expected=2)
        assert sorted(query("/data/runs")) == sorted(runs)
        tags = query("/data/plugin/scalars/tags")
        for run in runs:
            assert {"charts/episodic_return", "charts/SPS", "hparams/final_return"} <= set(tags[run])
            (table,) = query(f"/data/plugin/text/text?run={run}&tag=hyperparameters/text_summary")
            assert "<td>seed</td>" in table["text"] and "<td>env_id</td>" in table["text"]
        experiment = query("/data/plugin/hparams/experiment", {"experimentName": ""})
        fields = {field for field in script.Args.__dataclass_fields__}
        assert {info["name"] for info in experiment["hparamInfos"]} == fields | {"preset"}
        assert [info["name"]["tag"] for info in experiment["metricInfos"]] == list(HPARAM_METRICS)
    assert sorted(group["name"] for group in groups) == sorted(runs)
    preset = RUNS[name][0]
    for group in groups:
        summary = runs[group["name"]]
        assert group["hparams"]["preset"] == preset and group["hparams"]["env_id"] == cli_args(script, RUNS[name]).env_id
        metrics = {value["name"]["tag"]: value["value"] for value in group["metricValues"]}
        assert metrics["hparams/final_return"] == pytest.approx(summary["mean_recent_return"], rel=1e-6)
        assert metrics["hparams/best_return"] == pytest.approx(summary["best_recent_return"], rel=1e-6)
        assert metrics["hparams/sps"] == summary["sps"]
        if summary["eval_returns"]:
            assert metrics["hparams/eval_return"] == pytest.approx(sum(summary["eval_returns"]) / 2, rel=1e-6)
        else:
            assert "hparams/eval_return" not in metrics
    assert sorted(group["hparams"]["seed"] for group in groups) == [1.0, 2.0]
