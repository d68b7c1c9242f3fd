"""`dtdata compare` on run folders written by hand: runs that differ only in their seed form one group (mean,
hierarchical interval), two groups get Welch's verdict, other evaluations or configurations stay apart."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.errors import InputError
from dtdata.pipelines import compare as C

runner = CliRunner()


def make_run(root: Path, name: str, *, seed: int, successes: list[bool], model: str = "dt", context: int = 3,
             eval_seed: int = 100, out: str | None = None, workers: int = 1) -> Path:
    path = root / name
    path.mkdir(parents=True)
    config = {"inputs": ["store"], "out": out or str(path), "model": model, "context": context, "seed": seed,
              "workers": workers, "device": "cpu", "steps": 10}
    run = {"name": name, "model": model, "config": config,
           "resolved": {"model_config": {"context": context, "head": "gmm"}, "selection": None},
           "data": {"by_source": {"ph": 1, "mh": 1}, "episodes": 5, "steps": 100},
           "train": {"steps": 10, "final_loss": 0.5}}
    (path / "run.json").write_text(json.dumps(run))
    rows = [{"seed": eval_seed + i, "success": s, "success_step": 3 if s else None, "length": 3 if s else 9,
             "return": 400.0 if s else 10.0} for i, s in enumerate(successes)]
    n, wins = len(rows), sum(successes)
    ev = {"episodes": n, "successes": wins, "success_rate": wins / n, "success_ci95": [0.0, 1.0],
          "return_mean": sum(r["return"] for r in rows) / n, "return_std": 0.0, "target_return": 400.0,
          "success_step_mean": 3.0 if wins else None, "seed": eval_seed, "target_return_spec": "p95",
          "horizon": 9, "rows": rows}
    (path / "eval.json").write_text(json.dumps(ev))
    return path


def ten(k: int) -> list[bool]:
    return [True] * k + [False] * (10 - k)


def test_seeds_group_and_two_groups_get_a_verdict(tmp_path):
    dt = [make_run(tmp_path, f"dt-s{s}", seed=s, successes=ten(k), workers=s + 1) for s, k in enumerate((9, 10, 9))]
    bc = [make_run(tmp_path, f"bc-s{s}", seed=s, successes=ten(k), model="bc", context=1)
          for s, k in enumerate((2, 3, 1))]
    result = C.run(C.CompareConfig((*dt, *bc)))
    assert len(result.rows) == 6 and [g.name for g in result.groups] == ["dt-s0", "bc-s0"]
    a, b = (g.summary for g in result.groups)
    assert a.seeds == (0, 1, 2) and a.success_rates == (0.9, 1.0, 0.9) and a.success_mean == pytest.approx(14 / 15)
    assert b.success_rates == (0.2, 0.3, 0.1) and b.return_mean == pytest.approx((2 * 400 + 8 * 10) / 10)
    assert a.success_ci95[0] < a.success_mean < a.success_ci95[1] <= 1.0
    assert result.verdict.verdict == "above" and result.verdict.p < 0.05 and "Welch" in result.verdict.test
    cli = runner.invoke(app, ["compare", *map(str, (*dt, *bc))], env={"COLUMNS": "200"})
    assert cli.exit_code == 0, cli.output
    assert "dt-s0 against bc-s0: above (Welch's t-test" in cli.output
    assert "90% 100% 90%" in cli.output
    doc = json.loads(runner.invoke(app, ["compare", *map(str, (*dt, *bc)), "--json"]).output)
    assert doc["verdict"]["verdict"] == "above" and len(doc["groups"]) == 2


def test_other_evaluations_and_configurations_are_other_groups(tmp_path):
    runs = [make_run(tmp_path, "a0", seed=0, successes=ten(5)), make_run(tmp_path, "a1", seed=1, successes=ten(6)),
            make_run(tmp_path, "other-episodes", seed=2, successes=ten(5), eval_seed=999),
            make_run(tmp_path, "k20", seed=0, successes=ten(5), context=20)]
    groups = C.run(C.CompareConfig(tuple(runs))).groups
    assert [g.runs for g in groups] == [(str(runs[0]), str(runs[1])), (str(runs[2]),), (str(runs[3]),)]
    assert C.run(C.CompareConfig(tuple(runs))).verdict is None  # three groups: no pairwise claim


def test_one_seed_each_is_no_verdict(tmp_path):
    a = make_run(tmp_path, "a", seed=0, successes=ten(9))
    b = make_run(tmp_path, "b", seed=0, successes=ten(1), model="bc", context=1)
    assert C.run(C.CompareConfig((a, b))).verdict.verdict == "no verdict"


def test_the_same_seed_twice_is_an_error(tmp_path):
    a = make_run(tmp_path, "a", seed=0, successes=ten(9), out="same")
    b = make_run(tmp_path, "b", seed=0, successes=ten(8), out="same")
    with pytest.raises(InputError, match="same configuration with the same seed"):
        C.run(C.CompareConfig((a, b)))


def test_groups_of_runs_kept_as_seed_folders_are_named_by_their_folder(tmp_path):
    """Runs laid out `<learner>/seed<S>` (as `make reproduce` keeps them) share their names across learners:
    the groups take their folder's name instead, so the verdict says which learner is which."""
    from dtdata.pipelines.compare import GroupRow, _distinct_names

    summary = object()
    groups = [GroupRow("seed0", (str(tmp_path / "bc" / "seed0"),), summary),
              GroupRow("seed0", (str(tmp_path / "bc-mix" / "seed0"),), summary)]
    assert [g.name for g in _distinct_names(groups)] == ["bc", "bc-mix"]
    same_folder = [GroupRow("seed0", (str(tmp_path / "a" / "x" / "seed0"),), summary),
                   GroupRow("seed0", (str(tmp_path / "b" / "x" / "seed0"),), summary)]
    assert [g.name for g in _distinct_names(same_folder)] == [g.runs[0] for g in same_folder]
    distinct = [GroupRow("dt-s0", ("r1",), summary), GroupRow("bc-s0", ("r2",), summary)]
    assert _distinct_names(distinct) == distinct
