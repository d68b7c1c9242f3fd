"""%BC selections (both definitions), filters, the --where language, and selections as filter keys."""

from __future__ import annotations

import json

import polars as pl
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.errors import ConfigError
from dtdata.io.store import Store
from dtdata.pipelines import info
from dtdata.pipelines.quality import QualityConfig
from dtdata.pipelines.quality import run as quality
from dtdata.pipelines.select import SelectConfig, run
from dtdata.quality import episodes as Q
from tests.quality_helpers import add_rewards, make_store

runner = CliRunner()


@pytest.mark.parametrize(
    ("text", "fraction"),
    [("10%", 0.1), ("0.1", 0.1), ("10", 0.1), ("100%", 1.0), ("100", 1.0), ("2.5%", 0.025), (" 25 % ", 0.25),
     ("1", 0.01), ("0.5", 0.5)],
)
def test_parse_top(text, fraction):
    assert Q.parse_top(text) == pytest.approx(fraction)


@pytest.mark.parametrize("text", ["0", "0%", "-5%", "150%", "101", "ten", "", "nan"])
def test_parse_top_rejects(text):
    with pytest.raises(ConfigError, match="--top"):
        Q.parse_top(text)


def _frame(returns, lengths=None) -> pl.DataFrame:
    n = len(returns)
    return pl.DataFrame({"episode": range(n), "return.r": [float(r) for r in returns],
                         "length": lengths or [10] * n, "source": ["mg"] * n, "filter_keys": [[]] * n})


@pytest.mark.parametrize(("n", "fraction", "k"), [(10, 0.25, 2), (10, 0.01, 1), (10, 1.0, 10), (10, 0.1, 1),
                                                  (100, 0.29, 29), (3, 0.5, 1), (7, 0.7, 4), (1, 0.1, 1)])
def test_top_trajectories_counts(n, fraction, k):
    got = Q.top_trajectories(_frame(range(n)), "return.r", fraction)
    assert got.height == k
    assert got["episode"].to_list() == list(range(n - 1, n - 1 - k, -1))  # highest returns first


def test_top_trajectories_ties_by_lower_episode_id():
    got = Q.top_trajectories(_frame([1, 5, 3, 5, 5, 0]), "return.r", 0.5)
    assert got["episode"].to_list() == [1, 3, 4]
    got = Q.top_trajectories(_frame([2, 2, 2, 2]), "return.r", 0.5)
    assert got["episode"].to_list() == [0, 1]


def test_top_steps_by_hand():
    # best first: ep 0 (5 steps), ep 1 (3), ep 2 (4), ep 3 (8); 20 steps in all
    frame = _frame([9, 8, 7, 6], [5, 3, 4, 8])
    assert Q.top_steps(frame, "return.r", 0.5)["episode"].to_list() == [0, 1]  # 5 + 3 <= 10 < 5 + 3 + 4
    assert Q.top_steps(frame, "return.r", 0.6)["episode"].to_list() == [0, 1, 2]  # 12 <= 12
    assert Q.top_steps(frame, "return.r", 0.1)["episode"].to_list() == [0]  # budget 2 < 5: at least one
    assert Q.top_steps(frame, "return.r", 1.0)["episode"].to_list() == [0, 1, 2, 3]


def test_top_steps_is_a_prefix_and_breaks_ties_by_id():
    # ep 2 does not fit the budget of 10; the shorter ep 3 after it is not taken instead
    frame = _frame([5, 5, 4, 1], [4, 4, 9, 1])
    assert Q.top_steps(frame, "return.r", 0.55)["episode"].to_list() == [0, 1]


EPISODES = pl.DataFrame({
    "episode": [0, 1, 2, 3, 4],
    "source": ["ph", "mh", "mh", "mg", "mg"],
    "length": [5, 6, 7, 8, 9],
    "success": [True, True, False, False, None],
    "filter_keys": [["train"], ["better", "train"], ["worse"], [], ["valid"]],
    "return.dense": [3.0, 1.0, 3.0, 2.0, 0.5],
    "percentile.dense": [87.5, 25.0, 87.5, 50.0, 0.0],
})


@pytest.mark.parametrize(
    ("where", "ids"),
    [
        ('source == "mh" and success', [1]),
        ("5 < length <= 8", [1, 2, 3]),
        ('"better" in filter_keys', [1]),
        ('"train" not in filter_keys and not success', [2, 3]),
        ('source in ["ph", "mg"] or length == 6', [0, 1, 3, 4]),
        ("source in ('mh',)", [1, 2]),
        ("length * 2 - 1 > 14", [3, 4]),
        ("return.dense >= 3", [0, 2]),
        ("percentile.dense > 40 and percentile.dense < 90", [0, 2, 3]),
        ("success is None", [4]),
        ("success is not None and not success", [2, 3]),
        ("length % 2 == 0", [1, 3]),
        ("-length < -8", [4]),
        ("length in [-1, 5, 9]", [0, 4]),
        ("True", [0, 1, 2, 3, 4]),
    ],
)
def test_where_language(where, ids):
    assert Q.filter_episodes(EPISODES, where)["episode"].to_list() == ids


@pytest.mark.parametrize(
    ("where", "needles"),
    [
        ("len(source) > 1", ["a function call", "'len(source)'"]),
        ("source.upper() == 'MH'", ["a function call", "source.upper()"]),
        ("source.upper", ["an attribute access", "'source.upper'"]),
        ("filter_keys[0] == 'train'", ["a subscript", "'filter_keys[0]'"]),
        ("operator == 'alice'", ["unknown column", "'operator'", "columns: episode, source"]),
        ("return.shaped > 1", ["no column has that name", "'return.shaped'", "`dtdata quality` computes"]),
        ("source ==", ["not a valid expression"]),
        ("length", ["not a condition", "Int64"]),
        ("length & 1", ["bitwise", "'length & 1'"]),
        ("source > 3", ["cannot be evaluated", "source > 3"]),
        ("length in other", ["`in` needs a list literal", "'length in other'"]),
        ("length in [len(x)]", ["list members must be literals", "'len(x)'"]),
        ("[x for x in y]", ["ListComp", "'[x for x in y]'"]),
        ("__import__('os').system('true')", ["a function call"]),
        ("lambda: 1", ["a lambda"]),
        ("success is 1", ["`is` only compares with None"]),
    ],
)
def test_bad_where_names_the_offending_part(where, needles):
    with pytest.raises(ConfigError) as info_:
        Q.filter_episodes(EPISODES, where)
    message = str(info_.value)
    assert message.startswith("--where: ")
    for needle in needles:
        assert needle in message


def test_filters_combine():
    got = Q.filter_episodes(EPISODES, "length > 5", masks=["train"], sources=["ph", "mh"])
    assert got["episode"].to_list() == [1]
    assert Q.filter_episodes(EPISODES, sources=["mg"], masks=["valid"])["episode"].to_list() == [4]


@pytest.fixture
def store(tmp_path):
    """ph 0-1, mh 2-5 (masks better: 2, 3; worse: 4, 5), mg 6-9; semi-sparse returns fixed by hand below."""
    masks = {"mh": {"better": ["demo_0", "demo_1"], "worse": ["demo_2", "demo_3"]}}
    path = make_store(tmp_path, {"ph": [4, 5], "mh": [6, 7, 8, 9], "mg": [10, 10, 12, 12]}, masks=masks)
    # semi-sparse return: dense * length without a success; dense * s + 500 - s with the first success at step s
    dense = {0: 1.0, 1: 1.0, 2: 1.0, 3: 2.0, 4: 0.5, 5: 1.0, 6: 1.0, 7: 3.0, 8: 0.25, 9: 0.25}
    add_rewards(path, dense, {0: 4, 1: 5, 2: 6, 3: 4, 5: 9})
    return path


SEMI = {0: 500.0, 1: 500.0, 2: 500.0, 3: 504.0, 4: 4.0, 5: 500.0, 6: 10.0, 7: 30.0, 8: 3.0, 9: 3.0}


def _keys(path, name) -> list[int]:
    eps = Store.open(path).episodes("lift")
    return sorted(eps.filter(pl.col("filter_keys").list.contains(name))["episode"].to_list())


def test_select_top_trajectories_on_a_store(store):
    quality(QualityConfig(store))
    eps = Store.open(store).episodes("lift").sort("episode")
    assert dict(zip(eps["episode"], eps["return.semi_sparse"], strict=True)) == SEMI
    result = run(SelectConfig(store, top=0.3))
    assert result.name == "top30"
    assert _keys(store, "top30") == [0, 1, 3]  # 504, then the 500s by id
    sel = Store.open(store).manifest["tasks"]["lift"]["selections"]["top30"]
    assert sel["episodes"] == 3 and sel["steps"] == 4 + 5 + 7
    assert sel["reward"] == "semi-sparse" and sel["top"] == 0.3 and sel["by"] == "trajectories"
    assert sel["where"] is None and sel["candidates"] == 10
    assert "top 30% of trajectories" in sel["definition"]
    task = result.tasks[0]
    assert (task.episodes, task.steps, task.min_return, task.max_return) == (3, 16, 500.0, 504.0)
    assert task.by_source == {"ph": 2, "mh": 1}


def test_select_by_steps_and_reselecting_moves_the_key(store):
    run(SelectConfig(store, top=0.27, by="steps", name="best"))
    # 83 steps, budget floor(22.41) = 22: ep 3 (7), ep 0 (4), ep 1 (5) = 16, ep 2 (6) = 22, ep 5 (9) would be 31
    assert _keys(store, "best") == [0, 1, 2, 3]
    assert Store.open(store).manifest["tasks"]["lift"]["selections"]["best"]["steps"] == 22
    run(SelectConfig(store, top=0.01, by="steps", name="best"))
    assert _keys(store, "best") == [3]  # at least one; removed from the others
    eps = Store.open(store).episodes("lift").sort("episode")
    assert eps["filter_keys"].to_list()[2] == ["better"]  # robomimic masks stay as they were
    assert eps["filter_keys"].to_list()[3] == ["better", "best"]


def test_top_is_taken_among_the_filtered_episodes(store):
    run(SelectConfig(store, top=0.5, sources=("mh", "mg"), name="half"))
    assert _keys(store, "half") == [2, 3, 5, 7]  # 8 candidates -> 4: 504, 500, 500, 30
    run(SelectConfig(store, top=0.5, masks=("worse",), name="worse-half"))
    assert _keys(store, "worse-half") == [5]  # among 4 and 5 only
    run(SelectConfig(store, top=1.0, where='source == "mg" and not success', name="mg"))
    assert _keys(store, "mg") == [6, 7, 8, 9]
    run(SelectConfig(store, where='"better" in filter_keys and length > 6', name="long-better"))
    assert _keys(store, "long-better") == [3]
    sel = Store.open(store).manifest["tasks"]["lift"]["selections"]
    assert sel["worse-half"]["masks"] == ["worse"] and sel["worse-half"]["candidates"] == 2
    assert sel["half"]["sources"] == ["mh", "mg"] and sel["long-better"]["reward"] is None


def test_selection_is_usable_as_a_mask(store):
    run(SelectConfig(store, top=0.5, name="half"))
    run(SelectConfig(store, masks=("half",), sources=("ph",), name="half-ph"))
    assert _keys(store, "half-ph") == [0, 1]


def test_select_recomputes_stale_quality(store):
    quality(QualityConfig(store))
    add_rewards(store, {i: 1.0 for i in range(10)}, {6: 2}, horizon=100)  # relabelled with H = 100
    run(SelectConfig(store, top=0.1))
    eps = Store.open(store).episodes("lift").sort("episode")
    assert eps["return.semi_sparse"][6] == 1.0 + 1.0 + 98
    assert _keys(store, "top10") == [6]


@pytest.mark.parametrize(
    ("args", "code", "needles"),
    [
        (["--top", "10%", "--where", "len(source) > 1"], 2, ["--where", "a function call", "len(source)"]),
        (["--top", "10%", "--where", "operator == 1"], 2, ["unknown column", "'operator'"]),
        (["--top", "0"], 2, ["--top must be in"]),
        (["--top", "10%", "--by", "knapsack"], 2, ["--by must be one of trajectories, steps"]),
        (["--where", "success"], 2, ["--name is needed"]),
        ([], 2, ["nothing to select by"]),
        (["--top", "10%", "--sources", "ph,xx"], 2, ["--sources"]),
        (["--top", "10%", "--name", "train"], 2, ["robomimic mask of lift_ph.hdf5"]),
        (["--top", "10%", "--name", "a b"], 2, ["--name"]),
        (["--top", "10%", "--mask", "bettr"], 1, ["no episode has filter key 'bettr'", "better"]),
        (["--top", "10%", "--where", "length > 100"], 1, ["no episode of task 'lift' passes", "length > 100"]),
        (["--top", "10%", "--reward", "shaped"], 1, ["no relabelled reward 'shaped'"]),
    ],
)
def test_cli_bad_selections_fail_cleanly(store, args, code, needles):
    before = (store / "dtdata.json").read_text(), (store / "lift" / "episodes.parquet").read_bytes()
    res = runner.invoke(app, ["select", str(store), *args])
    assert res.exit_code == code, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    for needle in needles:
        assert needle in lines[0]
    assert ((store / "dtdata.json").read_text(), (store / "lift" / "episodes.parquet").read_bytes()) == before


def test_cli_select_and_info(store):
    res = runner.invoke(app, ["select", str(store), "--top", "20%", "--sources", "ph,mh", "--mask", "train",
                              "--name", "tr20"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "selection tr20" in res.stdout and "candidates" in res.stdout
    res = runner.invoke(app, ["select", str(store), "--top", "0.3", "--by", "steps", "--json"])
    doc = json.loads(res.stdout)
    assert doc["name"] == "top30-steps" and doc["tasks"][0]["steps"] <= 0.3 * 83
    result = info.run(info.InfoConfig(store))
    assert result.selections["lift/top30-steps"].episodes == doc["tasks"][0]["episodes"]
    res = runner.invoke(app, ["info", str(store)], env={"COLUMNS": "250"})
    assert res.exit_code == 0, res.output
    row = next(line for line in res.stdout.splitlines() if "lift/top30-steps" in line)
    cells = [c.strip() for c in row.split("│") if c.strip()]
    assert cells[:3] == ["lift/top30-steps", str(doc["tasks"][0]["episodes"]), str(doc["tasks"][0]["steps"])]
    assert result.filter_keys["top30-steps"] == doc["tasks"][0]["episodes"]
