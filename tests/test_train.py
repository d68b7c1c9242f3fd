"""The one-shot `dtdata train`: HDF5 files -> store -> relabel -> quality -> train -> evaluate, stage reuse,
%BC through --top, the run folder's files, determinism at the pipeline level, and bad usage."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.errors import ConfigError
from dtdata.io.store import Store
from dtdata.pipelines import train as T
from dtdata.schemas import DEFAULT_OBS_KEYS, horizon_for

runner = CliRunner()

TINY = dict(context=4, steps=30, batch_size=16, lr=1e-3, warmup_steps=5, device="cpu")
EVAL = dict(eval_episodes=2, eval_horizon=15)
PROGRESS: list[tuple] = []  # the one-shot run's progress calls


@pytest.fixture(scope="module")
def one_shot(generated, tmp_path_factory) -> T.TrainPipelineResult:
    files = (generated["ph"], generated["mh"], generated["mg"])
    out = tmp_path_factory.mktemp("runs") / "dt"
    calls: list[tuple] = []
    result = T.run(T.TrainPipelineConfig(inputs=files, out=out, model="dt", **TINY, **EVAL),
                   progress=lambda *a: calls.append(a))
    PROGRESS[:] = calls
    return result


def test_one_shot_runs_every_stage(one_shot):
    stages = {s.stage: s.status for s in one_shot.stages}
    assert stages == {"convert": "done", "relabel": "done", "quality": "done", "load": "done", "train": "done",
                      "evaluate": "done"}
    assert one_shot.store == one_shot.run_dir / "store"
    store = Store.open(one_shot.store)
    assert set(store.task("lift")["rewards"]) == {"dense", "sparse", "semi-sparse"}
    assert "return.semi_sparse" in store.episodes("lift").columns
    assert sorted(p.name for p in one_shot.run_dir.iterdir()) == [
        "checkpoint.pt", "eval.json", "metrics.parquet", "rollouts", "run.json", "store"]


def test_run_json_records_config_data_and_env(one_shot, generated):
    info = json.loads((one_shot.run_dir / "run.json").read_text())
    assert info["model"] == "dt" and info["checkpoint"] == "checkpoint.pt"
    assert info["config"]["steps"] == 30
    assert info["resolved"]["model_config"]["context"] == 4
    assert info["resolved"]["eval_horizon"] == 15  # as given; by default the sources' longest:
    assert horizon_for(["ph", "mh", "mg"]) == 500 and horizon_for(["ph"]) == horizon_for(["mg"]) == 400
    data = info["data"]
    assert data["obs_keys"] == list(DEFAULT_OBS_KEYS)
    assert data["obs_widths"] == {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
    assert data["state_dim"] == 19 and data["act_dim"] == 7
    assert list(data["by_source"]) == ["ph", "mh", "mg"]
    assert data["by_source"]["ph"]["episodes"] == 4 and data["by_source"]["mg"]["episodes"] == 6
    assert data["episodes"] == 16
    assert data["steps"] == sum(s["steps"] for s in data["by_source"].values())
    assert data["reward_definition"]["horizon"] == 500
    assert info["env_args"]["env_name"] == "Lift"


def test_metrics_have_loss_per_step_and_the_evaluation(one_shot):
    table = pq.read_table(one_shot.run_dir / "metrics.parquet").to_pydict()
    assert table["step"] == list(range(1, 31))
    assert all(np.isfinite(table["loss"]))
    assert table["eval.success_rate"][:-1] == [None] * 29
    assert table["eval.success_rate"][-1] == one_shot.evaluation.success_rate
    assert table["eval.episodes"][-1] == 2


def test_progress_reports_training_loss(one_shot):
    train_calls = [c for c in PROGRESS if c[0] == "train"]
    assert train_calls[-1][1:3] == (30, 30)
    assert train_calls[-1][3].startswith("loss ")
    assert any(c[0] == "evaluate" and c[1] == c[2] == 2 for c in PROGRESS)


def test_second_run_reuses_the_finished_stages(one_shot, generated, tmp_path):
    files = (generated["ph"], generated["mh"], generated["mg"])
    result = T.run(T.TrainPipelineConfig(inputs=files, out=tmp_path / "bc", model="bc", store=one_shot.store,
                                         eval_episodes=0, **{**TINY, "context": None}))
    stages = {s.stage: s.status for s in result.stages}
    assert stages == {"convert": "reused", "relabel": "reused", "quality": "reused", "load": "done",
                      "train": "done"}
    assert not (tmp_path / "bc" / "eval.json").exists()


def test_top_selects_then_trains_percent_bc(one_shot, tmp_path):
    store = tmp_path / "store"
    import shutil

    shutil.copytree(one_shot.store, store)
    config = T.TrainPipelineConfig(inputs=(store,), out=tmp_path / "pbc", model="bc", top=0.25, eval_episodes=0,
                                   **{**TINY, "context": None})
    result = T.run(config)
    assert result.selection == "top25"
    assert result.data["episodes"] == 4  # floor(0.25 * 16)
    selection = Store.open(store).task("lift")["selections"]["top25"]
    assert selection["episodes"] == 4 and selection["top"] == 0.25
    again = T.run(config)
    assert {s.stage: s.status for s in again.stages}["select"] == "reused"


def test_sources_filter(one_shot, tmp_path):
    result = T.run(T.TrainPipelineConfig(inputs=(one_shot.store,), out=tmp_path / "ph", model="dt",
                                         sources=("ph",), eval_episodes=0, **TINY))
    assert list(result.data["by_source"]) == ["ph"] and result.data["episodes"] == 4


def test_evaluation_is_deterministic(one_shot, tmp_path):
    """Evaluating the saved checkpoint again replays the same actions: reload and seeding are exact."""
    import shutil

    from dtdata.pipelines import evaluate as E

    run_dir = tmp_path / "copy"
    shutil.copytree(one_shot.run_dir, run_dir, ignore=shutil.ignore_patterns("store", "rollouts", "eval.json"))
    E.run(E.EvaluateConfig(run_dir, episodes=2, horizon=15))
    first = Store.open(one_shot.run_dir / "rollouts").read_steps("lift", ["action", "state"])
    second = Store.open(run_dir / "rollouts").read_steps("lift", ["action", "state"])
    assert first.num_rows == second.num_rows == 30
    assert first.column("action").to_pylist() == second.column("action").to_pylist()
    assert first.column("state").to_pylist() == second.column("state").to_pylist()


def test_cli_train_prints_the_results_table(one_shot, tmp_path):
    res = runner.invoke(app, ["train", str(one_shot.store), "--model", "bc", "--steps", "3", "--batch-size", "8",
                              "--eval-episodes", "0", "--device", "cpu", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "stages of" in res.output and "result" in res.output
    res = runner.invoke(app, ["compare", str(one_shot.run_dir), str(tmp_path / "r"), "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)["runs"]
    assert [r["model"] for r in rows] == ["dt", "bc"]
    assert rows[0]["evaluated"] and rows[0]["eval_episodes"] == 2 and not rows[1]["evaluated"]


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--select", "nope"], 2, "--select: no selection or filter key 'nope' in task 'lift'"),
        (["--sources", "ph,xx"], 2, "--sources: task 'lift' has no source 'xx'"),
        (["--model", "gpt"], 2, "--model must be one of dt, bc, bc-action, got 'gpt'"),
        (["--model", "bc", "--context", "5"], 2, "bc uses context 1"),
        (["--head", "mdn"], 2, "head must be one of gmm, gaussian, deterministic"),
        (["--top", "10%", "--select", "top10"], 2, "--select and --top both choose the episodes"),
        (["--top", "200%"], 2, "--top must be in (0, 100%]"),
        (["--steps", "0"], 2, "steps must be a positive integer"),
        (["--obs-keys", "object,nope"], 2, "obs key 'nope' is not in task 'lift'"),
    ],
)
def test_bad_usage(one_shot, tmp_path, args, code, message):
    res = runner.invoke(app, ["train", str(one_shot.store), "--out", str(tmp_path / "r"), "--eval-episodes", "0",
                              *args])
    assert res.exit_code == code, res.output
    assert message in res.output
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_missing_input_is_exit_1(tmp_path):
    res = runner.invoke(app, ["train", str(tmp_path / "none.hdf5"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 1
    assert f"error: {tmp_path / 'none.hdf5'}: no such file or folder" in res.output


def test_out_must_be_a_run_folder(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty and not a run folder"):
        T.run(T.TrainPipelineConfig(inputs=(tmp_path / "x.hdf5",), out=tmp_path / "busy"))


def test_diverging_loss_is_one_error_line(one_shot, tmp_path):
    res = runner.invoke(app, ["train", str(one_shot.store), "--out", str(tmp_path / "r"), "--eval-episodes", "0",
                              "--model", "bc", "--steps", "20", "--batch-size", "8", "--lr", "1e30", "--device", "cpu"])
    assert res.exit_code == 1, res.output
    assert res.output.startswith("error: --lr: training ") and res.output.rstrip().endswith("try a lower lr")
    assert len(res.output.strip().splitlines()) == 1


def test_selection_names_differ_by_rule(tmp_path):
    """Two --top selections made by different rules never share a name (one would replace the other)."""
    from dtdata.pipelines.train.config import TrainPipelineConfig
    from dtdata.pipelines.train.stages import selection_name

    base = dict(inputs=(tmp_path,), out=tmp_path / "run", top=0.25, top_by="steps")
    names = [selection_name(TrainPipelineConfig(**base, **extra))
             for extra in ({}, {"reward": "dense"}, {"reward": "sparse"}, {"score": "jerk"},
                           {"reward": "dense", "sources": ("ph", "mh")})]
    assert names == ["top25-steps", "top25-steps-dense", "top25-steps-sparse", "top25-steps-jerk",
                     "top25-steps-dense-ph-mh"]


def test_epochs_set_the_training_length_from_the_data(tmp_path):
    """--epochs E: ceil(E x training steps / batch size) gradient steps; with --steps it is a usage error."""
    from dtdata.pipelines.train.config import DEFAULT_STEPS

    config = T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "run", epochs=2.5, batch_size=64)
    assert config.gradient_steps(data_steps=1000) == 40  # ceil(2.5 * 1000 / 64) = ceil(39.06)
    assert config.train_config(data_steps=64).steps == 3  # ceil(2.5)
    assert config.gradient_steps(data_steps=1) == 1
    assert T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r").gradient_steps(10_000) == DEFAULT_STEPS
    assert T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", steps=7).gradient_steps(10_000) == 7
    bounded = T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", epochs=10.0, min_steps=200, max_steps=900)
    assert [bounded.gradient_steps(n) for n in (640, 6400, 64000)] == [200, 900, 900]  # 100, 1000, 10000 unbounded
    with pytest.raises(ConfigError, match="--min-steps and --max-steps bound --epochs"):
        T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", max_steps=10)
    with pytest.raises(ConfigError, match="need 1 <= --min-steps <= --max-steps"):
        T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", epochs=1.0, min_steps=10, max_steps=5)
    with pytest.raises(ConfigError, match="--steps and --epochs both set the training length"):
        T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", steps=7, epochs=1.0)
    for bad in (0, -1.0, float("inf")):
        with pytest.raises(ConfigError, match="--epochs must be a number > 0"):
            T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", epochs=bad)
    with pytest.raises(ConfigError, match="--eval-seed must be an integer >= 0"):
        T.TrainPipelineConfig(inputs=(tmp_path,), out=tmp_path / "r", eval_seed=-1)
