"""evaluate's summary and eval.json, and what `train` reports from them, on hand-made rollouts with known
successes and failures (no simulator): successes, rate, Wilson interval, returns, lengths, success steps."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dtdata.io.runs import EvalRecord, write_eval
from dtdata.pipelines import evaluate as E
from dtdata.pipelines import train as T
from dtdata.sim.rollout import EpisodeRollout


def episode(seed: int, success: list[bool], reward: list[float]) -> EpisodeRollout:
    n = len(success)
    return EpisodeRollout(seed=seed, target_return=400.0, actions=[np.zeros(7)] * n, success=success,
                          dense=[0.5] * n, reward=reward)


@pytest.fixture
def rollouts() -> list[EpisodeRollout]:
    return [
        episode(7, [False, False, True], [1.0, 2.0, 300.0]),  # succeeds at step 3
        episode(8, [False] * 5, [0.5] * 5),  # runs to the horizon
        episode(9, [False, False, False, False, False, True], [1.0] * 5 + [200.0]),  # succeeds at step 6
        episode(10, [False, False], [0.0, 4.0]),
    ]


def summary(tmp_path, rollouts) -> E.EvaluateResult:
    config = E.EvaluateConfig(tmp_path, episodes=len(rollouts), seed=7)
    spec = SimpleNamespace(target_return=400.0, horizon=5, obs_mode="robomimic")
    return E.summarise(config, spec, rollouts, None, 2.5)


def test_episode_rows_count_successes_and_their_steps(rollouts):
    rows = [r.row() for r in rollouts]
    assert [r.success for r in rows] == [True, False, True, False]
    assert [r.success_step for r in rows] == [3, None, 6, None]
    assert [r.length for r in rows] == [3, 5, 6, 2]
    assert [r.ret for r in rows] == [303.0, 2.5, 205.0, 4.0]
    assert [r.seed for r in rows] == [7, 8, 9, 10]


def test_summary_counts_the_successes(tmp_path, rollouts):
    result = summary(tmp_path, rollouts)
    assert (result.episodes, result.successes, result.success_rate) == (4, 2, 0.5)
    assert result.success_ci95 == pytest.approx((0.1500, 0.8500), abs=1e-4)  # Wilson, 2 of 4, by hand
    returns = np.array([303.0, 2.5, 205.0, 4.0])
    assert result.return_mean == pytest.approx(returns.mean()) and result.return_std == pytest.approx(returns.std())
    assert result.length_mean == 4.0 and result.horizon == 5 and result.target_return == 400.0
    one = summary(tmp_path, rollouts[:2])
    assert (one.successes, one.success_rate) == (1, 0.5)
    none = summary(tmp_path, rollouts[1:2])
    assert (none.successes, none.success_rate, none.success_ci95[0]) == (0, 0.0, 0.0)
    every = summary(tmp_path, [rollouts[0], rollouts[2]])
    assert (every.successes, every.success_rate, every.success_ci95[1]) == (2, 1.0, 1.0)


def test_eval_json_says_what_the_summary_counted(tmp_path, rollouts):
    result = summary(tmp_path, rollouts)
    info = SimpleNamespace(name="run", model="dt", reward="semi-sparse")
    write_eval(tmp_path, E._eval_json(result, E.EvaluateConfig(tmp_path, episodes=4, seed=7), info))
    doc = json.loads((tmp_path / E.EVAL_FILE).read_text())
    assert (doc["episodes"], doc["successes"], doc["success_rate"]) == (4, 2, 0.5)
    assert doc["success_ci95"] == pytest.approx([0.15, 0.85], abs=1e-4)
    assert doc["success_step_mean"] == 4.5  # (3 + 6) / 2: the successful episodes only
    assert [r["success"] for r in doc["rows"]] == [True, False, True, False]
    record = EvalRecord.read(tmp_path)
    assert (record.successes, record.success_rate, record.success_step_mean) == (2, 0.5, 4.5)
    write_eval(tmp_path, E._eval_json(summary(tmp_path, rollouts[1:2]), E.EvaluateConfig(tmp_path), info))
    assert EvalRecord.read(tmp_path).success_step_mean is None  # no success, no mean


def test_train_adds_the_evaluation_to_its_metrics(tmp_path, rollouts):
    """The evaluation columns of metrics.parquet: null on every step but the last, which holds the figures."""
    path = tmp_path / "metrics.parquet"
    pq.write_table(pa.table({"step": [1, 2, 3], "loss": [3.0, 2.0, 1.0]}), path)
    T._add_eval_metrics(path, summary(tmp_path, rollouts))
    table = pq.read_table(path).to_pydict()
    assert table["eval.success_rate"] == [None, None, 0.5]
    assert table["eval.episodes"] == [None, None, 4.0]
    assert table["eval.success_ci95_low"][-1] == pytest.approx(0.15, abs=1e-4)
    assert table["eval.success_ci95_high"][-1] == pytest.approx(0.85, abs=1e-4)
    assert table["eval.return_mean"][-1] == pytest.approx(128.625)
    T._add_eval_metrics(path, summary(tmp_path, rollouts[:1]))  # evaluated again: replaced, not appended
    table = pq.read_table(path).to_pydict()
    assert table["eval.success_rate"] == [None, None, 1.0] and table["loss"] == [3.0, 2.0, 1.0]
