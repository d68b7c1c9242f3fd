"""`dtdata evaluate`: eval.json, the Wilson interval, the recorded rollouts store, the return-to-go bookkeeping,
observations and rewards that mean what the dataset's mean, workers, and bad usage."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata import rewards as R
from dtdata.cli import app
from dtdata.errors import ConfigError, InputError
from dtdata.io.store import Store
from dtdata.pipelines import evaluate as E
from dtdata.pipelines import train as T

runner = CliRunner()
HORIZON = 12


@pytest.fixture(scope="module")
def run_dir(generated_store, tmp_path_factory) -> Path:
    """A tiny DT trained on a copy of the generated store (relabelled here), not yet evaluated."""
    root = tmp_path_factory.mktemp("eval")
    store = root / "store"
    shutil.copytree(generated_store, store)
    out = root / "run"
    T.run(T.TrainPipelineConfig(inputs=(store,), out=out, model="dt", context=3, steps=20, batch_size=16, lr=1e-3,
                                warmup_steps=2, device="cpu", eval_episodes=0))
    return out


@pytest.fixture(scope="module")
def evaluated(run_dir) -> E.EvaluateResult:
    return E.run(E.EvaluateConfig(run_dir, episodes=2, horizon=HORIZON, seed=3))


def _steps(run_dir: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """Scalar steps columns of the rollouts store, in episode and step order."""
    table = Store.open(run_dir / "rollouts").read_steps("lift", columns)
    table = table.sort_by([("episode", "ascending"), ("step", "ascending")])
    return {c: table[c].to_numpy() for c in table.column_names}


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        (8, 10, 0.4901625, 0.9433178),  # Wilson's interval by hand: (p + z²/2n ± z√(p(1-p)/n + z²/4n²)) / (1 + z²/n)
        (0, 10, 0.0, 0.2775328),
        (10, 10, 0.7224672, 1.0),
        (1, 2, 0.0945312, 0.9054688),
    ],
)
def test_wilson_interval_by_hand(k, n, low, high):
    assert E.wilson_interval(k, n) == pytest.approx((low, high), abs=1e-6)


def test_eval_json_fields(evaluated, run_dir):
    doc = json.loads((run_dir / "eval.json").read_text())
    for key in ("episodes", "successes", "success_rate", "success_ci95", "return_mean", "return_std", "rows",
                "target_return", "horizon", "seed", "reward", "model"):
        assert key in doc, key
    assert doc["episodes"] == 2 and doc["horizon"] == HORIZON and doc["seed"] == 3
    assert doc["success_ci95"] == pytest.approx(list(E.wilson_interval(doc["successes"], 2)))
    meta = json.loads((run_dir / "run.json").read_text())
    assert doc["target_return"] == pytest.approx(meta["train"]["target_return"]["p95"])
    assert [r["seed"] for r in doc["rows"]] == [3, 4]
    for row in doc["rows"]:
        assert set(row) == {"seed", "success", "success_step", "length", "return", "target_return"}
        assert row["length"] == (row["success_step"] if row["success"] else HORIZON)
    returns = [r["return"] for r in doc["rows"]]
    assert doc["return_mean"] == pytest.approx(np.mean(returns))
    assert doc["return_std"] == pytest.approx(np.std(returns))
    assert not list(run_dir.glob(".*"))  # nothing staged is left behind


def test_rollouts_are_a_store(evaluated, run_dir):
    store = Store.open(run_dir / "rollouts")
    tm = store.task("lift")
    assert list(tm["sources"]) == ["eval"]
    assert set(tm["rewards"]) == set(R.REWARDS)
    episodes = store.episodes("lift")
    assert episodes["source"].to_list() == ["eval", "eval"]
    assert episodes["length"].to_list() == [r.length for r in evaluated.rows]
    assert episodes["return.semi_sparse"].to_list() == pytest.approx([r.ret for r in evaluated.rows])
    assert [json.loads(m)["seed"] for m in episodes["ep_meta"]] == [3, 4]
    names = store.steps_schema("lift").names
    for col in ("obs.object", "action", "state", "reward", "done", "rtg", "reward.semi_sparse", "success"):
        assert col in names, col


def test_return_to_go_drops_by_the_reward_received(evaluated, run_dir):
    steps = _steps(run_dir, ["rtg", "reward.semi_sparse"])
    meta = json.loads((run_dir / "run.json").read_text())
    scale = meta["resolved"]["rtg_scale"]
    for ep in np.unique(steps["episode"]):
        at = steps["episode"] == ep
        rtg, reward = steps["rtg"][at], steps["reward.semi_sparse"][at]
        assert rtg[0] == pytest.approx(evaluated.target_return, rel=1e-6)
        # the policy sees R̂ * scale in float32: compare at that precision
        np.testing.assert_allclose(rtg[1:] * scale, (rtg[:-1] - reward[:-1]) * scale, atol=1e-6)
        assert np.any(reward != 0)  # the dense base reward really is received


def test_rollouts_replay_to_the_same_observations_and_rewards(evaluated, run_dir, tmp_path):
    """Relabelling the recorded rollouts gives back the rewards evaluation computed online, and the policy's
    observations are those of the recorded states (as the dataset stores obs[t] for states[t])."""
    from dtdata.pipelines import relabel

    copy = tmp_path / "rollouts"
    shutil.copytree(run_dir / "rollouts", copy)
    online = Store.open(copy).read_steps("lift", ["reward.semi_sparse", "reward.dense", "success"])
    manifest = json.loads((copy / "dtdata.json").read_text())
    manifest["tasks"]["lift"]["rewards"] = {}  # forget the online rewards, so that relabel recomputes them
    (copy / "dtdata.json").write_text(json.dumps(manifest))
    result = relabel.run(relabel.RelabelConfig(copy, rewards=("semi-sparse", "dense")))
    summary = result.tasks[0]
    assert not summary.up_to_date
    assert max(summary.max_obs_err.values()) < 1e-6
    replayed = Store.open(copy).read_steps("lift", ["reward.semi_sparse", "reward.dense", "success"])
    for col in ("reward.semi_sparse", "reward.dense"):
        np.testing.assert_allclose(replayed[col].to_numpy(), online[col].to_numpy(), atol=1e-4)
    assert replayed["success"].to_pylist() == online["success"].to_pylist()


def test_policy_observations_are_those_of_the_recorded_states(evaluated, run_dir):
    """obs[t] the policy acted on == robomimic's obs of states[t] on the episode's model, key by key."""
    from dtdata.schemas import DEFAULT_OBS_KEYS
    from dtdata.sim import env as sim

    store = Store.open(run_dir / "rollouts")
    episode = store.episodes("lift").row(0, named=True)
    cols = [f"obs.{k}" for k in DEFAULT_OBS_KEYS]
    steps = store.read_steps("lift", ["state", *cols], episodes=[episode["episode"]]).sort_by("step")
    env = sim.make_env(store.task("lift")["sources"]["eval"]["env_args"])
    sim.restore_model(env, store.model_xml("lift", episode["model_sha256"]))
    for t in range(steps.num_rows):
        sim.set_state(env, np.asarray(steps["state"][t].as_py()))
        obs = sim.observe(env)
        for key, col in zip(DEFAULT_OBS_KEYS, cols, strict=True):
            np.testing.assert_allclose(obs[key], steps[col][t].as_py(), atol=1e-9, err_msg=f"{key} at step {t}")


def test_target_return_as_a_number(run_dir, evaluated, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("rollouts", "eval.json"))
    result = E.run(E.EvaluateConfig(copy, episodes=1, horizon=3, seed=3, target_return="123.5", record=False))
    assert result.rollouts is None and not (copy / "rollouts").exists()
    assert result.target_return == 123.5 and result.rows[0].target_return == 123.5


def test_rollouts_do_not_depend_on_how_episodes_are_split(run_dir, tmp_path):
    """An episode is the same bit for bit whichever chunk, worker count or batch it was played in: one chunk of
    three envs, chunks of two and one, three worker processes of one env each (the DT's window slides past K)."""
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("rollouts", "eval.json"))
    splits = [dict(workers=1, envs_per_worker=3), dict(workers=1, envs_per_worker=2),
              dict(workers=2, envs_per_worker=1)]
    played = []
    for split in splits:
        result = E.run(E.EvaluateConfig(copy, episodes=3, horizon=HORIZON, seed=0, **split))
        steps = Store.open(copy / "rollouts").read_steps("lift", ["episode", "step", "action", "rtg"])
        steps = steps.sort_by([("episode", "ascending"), ("step", "ascending")])
        played.append((result.rows, steps["action"].to_pylist(), steps["rtg"].to_pylist()))
    assert [r.seed for r in played[0][0]] == [0, 1, 2]
    assert max(r.length for r in played[0][0]) > 3  # past the context K = 3
    for other in played[1:]:
        assert other == played[0]  # rows (returns, lengths, successes), every action and return-to-go: ==


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"episodes": 0}, "--episodes must be an integer >= 1"),
        ({"workers": 0}, "--workers must be an integer >= 1"),
        ({"horizon": 0}, "--horizon must be an integer >= 1"),
        ({"target_return": "nan"}, "--target-return must be finite"),
    ],
)
def test_bad_config(tmp_path, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        E.EvaluateConfig(tmp_path, **kwargs)


def test_unknown_target_statistic(run_dir):
    with pytest.raises(ConfigError, match=r"--target-return 'p99' is not a statistic of the training returns"):
        E.run(E.EvaluateConfig(run_dir, episodes=1, horizon=2, target_return="p99", record=False))


def test_cli_errors(tmp_path):
    res = runner.invoke(app, ["evaluate", str(tmp_path)])
    assert res.exit_code == 1
    assert f"error: {tmp_path}: not a run folder (no run.json" in res.output
    res = runner.invoke(app, ["evaluate", str(tmp_path), "--episodes", "0"])
    assert res.exit_code == 2
    with pytest.raises(InputError):
        E.read_run(tmp_path)


@pytest.mark.parametrize("verb", ["evaluate", "train"])
def test_eval_horizon_and_its_older_spelling_reach_the_config(verb, tmp_path):
    for spelling in ("--eval-horizon", "--horizon"):
        args = [verb, str(tmp_path)] + (["--out", str(tmp_path / "r")] if verb == "train" else [])
        res = runner.invoke(app, [*args, spelling, "0"])
        assert res.exit_code == 2, res.output
        assert "--horizon must be" in res.output and ">= 1, got 0" in res.output


def test_bonus_horizon_and_its_older_spelling_reach_the_reward_params(tmp_path):
    for spelling in ("--bonus-horizon", "--horizon"):
        res = runner.invoke(app, ["relabel", str(tmp_path), spelling, "-1"])
        assert res.exit_code == 2, res.output
        assert "--horizon must be >= 0, got -1" in res.output
