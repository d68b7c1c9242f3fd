"""The `--where` language's exact errors (each names the offending part), literals with signs, multi-line
expressions, and the ranking helpers' edges — plain polars frames, no store."""

from __future__ import annotations

import polars as pl
import pytest

from dtdata.errors import ConfigError
from dtdata.quality import episodes as Q

ALLOWED = '(allowed: column names, literals, comparisons, and/or/not, in [list], "key" in filter_keys, arithmetic)'


@pytest.fixture
def eps() -> pl.DataFrame:
    return pl.DataFrame({"episode": [0, 1, 2], "source": ["ph", "mh", "mg"], "return.dense": [3.0, 1.0, None],
                         "length": [10, 20, 30], "filter_keys": [["a"], [], ["b"]], "success": [True, False, True]})


@pytest.mark.parametrize(("where", "message"), [
    ("~success", "bitwise operators are not allowed (write and/or/not): '~success' " + ALLOWED),
    ("length & 3", "bitwise operators are not allowed (write and/or/not): 'length & 3' " + ALLOWED),
    ("b'x' == source", "bytes literals are not allowed: \"b'x'\" " + ALLOWED),
    ("foo > 1", "unknown column: 'foo' (columns: episode, source, return.dense, length, filter_keys, success)"),
    ("return.sparse > 1", "an attribute access is not allowed (and no column has that name); `dtdata quality` "
                          "computes return and percentile columns: 'return.sparse' " + ALLOWED),
    ("percentile.dense > 3", "an attribute access is not allowed (and no column has that name); `dtdata quality` "
                             "computes return and percentile columns: 'percentile.dense' " + ALLOWED),
    ("x.y > 1", "an attribute access is not allowed (and no column has that name): 'x.y' " + ALLOWED),
    ("source is 'ph'", "`is` only compares with None: \"source is 'ph'\" " + ALLOWED),
    ("source in 'ph'", '`in` needs a list literal like ["ph", "mh"] or a list column such as filter_keys: '
                       "\"source in 'ph'\" " + ALLOWED),
    ("source in ['ph', length]", "list members must be literals: 'length' " + ALLOWED),
    ("source in ['ph', -1]", "list members must be of one kind (this list mixes number and text): \"['ph', -1]\" "
                             + ALLOWED),
    ("lambda x: x", "a lambda is not allowed: 'lambda x: x' " + ALLOWED),
    ("length > 3 if success else 2", "a conditional expression is not allowed: 'length > 3 if success else 2' "
                                     + ALLOWED),
    ("length.sum() > 3", "a function call is not allowed: 'length.sum()' " + ALLOWED),
    ("length > 3 +", "'length > 3 +' is not a valid expression (invalid syntax)"),
    ("length + 1", "length + 1 is not a condition (it gives Int64, not true/false)"),
])
def test_errors_name_the_part(eps, where, message):
    with pytest.raises(ConfigError) as info:
        Q.filter_episodes(eps, where)
    assert str(info.value) == f"--where: {message}"


@pytest.mark.parametrize(("where", "episodes"), [
    ("length > -15 and length < +25", [0, 1]),
    ("length in [10, -20, 30]", [0, 2]),
    ("length == +10", [0]),
    ("-length < -25", [2]),
    ("(length > 5 and\n  return.dense >= 1)", [0, 1]),
    ("((success and\n return.dense > 2) or\n source == 'mg')", [0, 2]),
    ("return.dense is None", [2]),
    ("return.dense is not None and return.dense < 2", [1]),
    ("1 < length < 25", [0, 1]),
    ("'a' in filter_keys or 'b' in filter_keys", [0, 2]),
    ("source not in ['ph', 'mh']", [2]),
    ("success in [True]", [0, 2]),
])
def test_expressions_select(eps, where, episodes):
    assert Q.filter_episodes(eps, where)["episode"].to_list() == episodes


def test_polars_errors_become_one_line(eps):
    with pytest.raises(ConfigError) as info:
        Q.filter_episodes(eps, "source > 3")
    text = str(info.value)
    assert text.startswith("--where: source > 3 cannot be evaluated: ") and "\n" not in text


def test_top_and_ranking_edges(eps):
    assert [Q.parse_top(x) for x in ("10%", "0.5", "25", " 5 % ", "1")] == [0.1, 0.5, 0.25, 0.05, 0.01]
    with pytest.raises(ConfigError) as info:
        Q.ranked(eps, "return.nope")
    assert str(info.value) == "no column 'return.nope' to rank by"
    assert Q.ranked(eps, "return.dense")["episode"].to_list() == [0, 1, 2]  # the null last
    ties = pl.DataFrame({"episode": [5, 3, 4], "r": [None, 1.0, 1.0]})
    assert Q.ranked(ties, "r")["episode"].to_list() == [3, 4, 5]  # ties by episode id, the null last
    assert Q._floor(0.29 * 100) == 29 and Q._floor(2.9999999999) == 3 and Q._floor(2.99999) == 2


def test_more_edges_of_the_language(eps):
    assert Q.filter_episodes(eps, where=pl.col("length") > 15)["episode"].to_list() == [1, 2]  # an expression too
    assert Q.filter_episodes(eps, "length in [+10]")["episode"].to_list() == [0]
    with pytest.raises(ConfigError, match=r"^--where: list members must be literals: \"-'ph'\""):
        Q.filter_episodes(eps, "source in [-'ph']")
    with pytest.raises(ConfigError, match=r"list members must be of one kind \(this list mixes bool and number\)"):
        Q.filter_episodes(eps, "success in [True, 1]")
    with pytest.raises(ConfigError) as info:
        Q.filter_episodes(eps, "source > 3")
    polars_first_line = str(info.value).split("cannot be evaluated: ", 1)[1]
    assert polars_first_line and polars_first_line != "None" and "compar" in polars_first_line.lower()
    assert Q.parse_top("0.5%") == 0.005


def test_rank_statistics_of_two_and_of_the_tiers():
    two = pl.DataFrame({"episode": [0, 1], "source": ["ph", "mg"], "length": [5, 9], "success": [True, False],
                        "return.dense": [2.0, 1.0]})
    assert Q.rank_correlations(two, "dense") == {"success": pytest.approx(1.0), "speed": None,
                                                 "tier": pytest.approx(1.0)}
    three = pl.DataFrame({"episode": [0, 1, 2], "source": ["ph", "ph", "ph"], "length": [5, 6, 7],
                          "success": [True, True, True], "return.dense": [0.0, 10.0, 20.0],
                          "percentile.dense": [0.0, 50.0, 100.0]})
    (row,) = Q.source_summary(three, "dense")
    assert (row["return_p10"], row["return_p50"], row["return_p90"]) == (2.0, 10.0, 18.0)  # linear interpolation


def test_scores_registry_errors_and_judging_order():
    import numpy as np

    from dtdata.quality import scores as SC

    with pytest.raises(ConfigError) as info:
        SC.get("speed")
    assert str(info.value).endswith("unknown score 'speed' (known: " + ", ".join(SC.SCORES) + ")")
    assert SC.available(SC.get("return-rate"), ["action"]) == \
        "score 'return-rate' needs steps column 'reward.dense' (run `dtdata relabel` first)"
    assert SC.available(SC.get("idle"), ["action"]) == "score 'idle' needs steps column 'obs.robot0_eef_pos'"
    assert SC.available(SC.get("bc-loglik"), ["action"]) == "score 'bc-loglik' needs steps column 'obs.*'"
    assert SC.available(SC.get("bc-loglik"), ["action", "obs.object"]) is None
    truth = np.array([3.0, 2.0, 1.0, 0.0])
    scores = {"jerk": np.array([1.0, 2.0, 3.0, 4.0]), "zz-other": truth.copy(), "length": truth.copy(),
              "idle": truth.copy()}
    judged = SC.judge(scores, truth)
    assert [j.score for j in judged] == ["length", "idle", "jerk", "zz-other"]  # baseline, registry order, others
    assert judged[1].rho == judged[0].rho and judged[1].beats_baseline is False  # level with it: no win


def test_no_parts_combine_to_an_empty_frame_of_the_full_schema():
    empty = Q.combine_stats([], ["dense", "semi-sparse"], success=True)
    assert empty.height == 0 and dict(empty.schema) == {
        "episode": pl.Int64, Q.STEPS_SEEN: pl.Int64, "return.dense": pl.Float64, "return.semi_sparse": pl.Float64,
        "success": pl.Boolean, "success_step": pl.Int64}
    assert list(Q.combine_stats([], ["dense"], success=False).columns) == ["episode", Q.STEPS_SEEN, "return.dense"]
