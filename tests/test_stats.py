"""Claims about a learner: the hierarchical bootstrap interval over training seeds and episodes, and the
Welch test that says above / level / below (against scipy's own ttest_ind)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as st

from dtdata.stats import compare_groups, hierarchical_interval, seed_group


def episodes(rate: float, n: int = 50) -> list[bool]:
    k = round(rate * n)
    return [True] * k + [False] * (n - k)


def test_interval_holds_the_mean_and_is_deterministic():
    seeds = [episodes(0.6), episodes(0.7), episodes(0.8)]
    low, high = hierarchical_interval(seeds)
    assert low < 0.7 < high
    assert hierarchical_interval(seeds) == (low, high)
    assert 0.0 <= low and high <= 1.0


def test_seeds_that_disagree_widen_the_interval():
    """The same mean (50%), from seeds that agree and from seeds that do not: training variance counts."""
    agree = hierarchical_interval([episodes(0.5)] * 3)
    disagree = hierarchical_interval([episodes(0.1), episodes(0.5), episodes(0.9)])
    assert disagree[1] - disagree[0] > 2 * (agree[1] - agree[0])
    assert disagree[0] < 0.5 < disagree[1]


def test_one_seed_is_an_episode_bootstrap():
    """One training seed: only the episodes vary, about as wide as the binomial's normal interval."""
    low, high = hierarchical_interval([episodes(0.5, 100)])
    normal = 1.96 * np.sqrt(0.25 / 100)
    assert high - low == pytest.approx(2 * normal, rel=0.1)


def test_all_or_nothing_seeds_have_no_width():
    assert hierarchical_interval([episodes(1.0)] * 3) == (1.0, 1.0)
    assert hierarchical_interval([episodes(0.0)] * 2) == (0.0, 0.0)
    with pytest.raises(ValueError, match="at least one evaluation episode"):
        hierarchical_interval([[True], []])


def test_seed_group_summary():
    g = seed_group([0, 1, 2], [episodes(0.2), episodes(0.4), episodes(0.6, 40)], [[1.0, 3.0], [2.0], [6.0]])
    assert g.seeds == (0, 1, 2) and g.success_rates == (0.2, 0.4, 0.6)
    assert g.success_mean == pytest.approx(0.4) and g.return_mean == pytest.approx(10 / 3)
    assert g.episodes == 40 and g.success_ci95[0] < 0.4 < g.success_ci95[1]
    with pytest.raises(ValueError, match="one list of episodes per training seed"):
        seed_group([0, 1], [episodes(0.2)], [[1.0]])


@pytest.mark.parametrize(("a", "b"), [
    ([0.9, 0.94, 0.96], [0.3, 0.5, 0.4]),
    ([0.5, 0.7, 0.3], [0.4, 0.6, 0.5]),
    ([0.1, 0.12, 0.3, 0.2], [0.5, 0.62, 0.58]),
])
def test_welch_p_equals_scipys(a, b):
    verdict = compare_groups(a, b)
    want = st.ttest_ind(a, b, equal_var=False).pvalue
    assert verdict.p == pytest.approx(want, rel=1e-9)
    expected = "level" if want >= 0.05 else ("above" if np.mean(a) > np.mean(b) else "below")
    assert verdict.verdict == expected


def test_verdicts():
    assert compare_groups([0.9, 0.94, 0.96], [0.3, 0.5, 0.4]).verdict == "above"
    assert compare_groups([0.3, 0.5, 0.4], [0.9, 0.94, 0.96]).verdict == "below"
    assert compare_groups([0.5, 0.7, 0.3], [0.4, 0.6, 0.5]).verdict == "level"
    assert compare_groups([1.0, 1.0, 1.0], [0.0, 0.0, 0.0]) .verdict == "above"  # no spread: certain
    assert compare_groups([0.5, 0.5], [0.5, 0.5]).verdict == "level"
    one = compare_groups([0.9], [0.1, 0.2, 0.1])
    assert one.verdict == "no verdict" and one.p is None
    assert "Welch" in one.test


def test_wilson_at_the_edges():
    from dtdata.stats import wilson_interval

    assert wilson_interval(0, 0) == (0.0, 1.0) and wilson_interval(0, -1) == (0.0, 1.0)
    assert wilson_interval(1, 1)[1] == 1.0 and wilson_interval(1, 1)[0] == pytest.approx(0.2065493, abs=1e-6)
    assert wilson_interval(0, 1) == (0.0, pytest.approx(0.7934507, abs=1e-6))
    for n in range(1, 60):  # never past [0, 1], whatever the float rounding at k = n or k = 0
        assert wilson_interval(n, n)[1] == 1.0 and wilson_interval(0, n)[0] == 0.0


def test_summary_of_no_episodes_is_an_error():
    from dtdata.stats import summarise_rows

    with pytest.raises(ValueError, match=r"^no episodes to summarise$"):
        summarise_rows([])


def test_seed_level_quantiles_are_the_binomials():
    """40 seeds of one episode each, half successful: the bootstrap of the mean is binomial(40, 1/2) / 40, whose
    2.5% and 97.5% quantiles are 14/40 and 26/40."""
    assert hierarchical_interval([[True]] * 20 + [[False]] * 20) == (14 / 40, 26 / 40)


def test_every_episode_can_be_drawn_and_one_episode_is_enough():
    low, high = hierarchical_interval([[True, False]])  # episode 0 is the only success
    assert low == 0.0 and high == 1.0
    assert hierarchical_interval([[True], [False, True]])[1] == 1.0
    with pytest.raises(ValueError, match=r"^every training seed needs at least one evaluation episode$"):
        hierarchical_interval([])


def test_the_bootstrap_seed_fixes_the_interval():
    seeds = [episodes(0.3, 7), episodes(0.6, 9), episodes(0.5, 8)]
    few = hierarchical_interval(seeds, draws=40)
    assert few == hierarchical_interval(seeds, draws=40) == hierarchical_interval(seeds, draws=40, seed=0)
    assert few != hierarchical_interval(seeds, draws=40, seed=1)
    g = seed_group([0, 1, 2], seeds, [[1.0]] * 3, draws=40)
    assert g.success_ci95 == few  # the draws reach the interval
    with pytest.raises(ValueError, match=r"^one list of episodes per training seed, and at least one seed$"):
        seed_group([], [], [])


def test_equal_spreads_are_tested_not_taken_for_certain():
    verdict = compare_groups([0.0, 0.5], [0.25, 0.75])  # exactly the same variance on both sides
    assert verdict.verdict == "level" and verdict.p == pytest.approx(st.ttest_ind([0.0, 0.5], [0.25, 0.75],
                                                                                  equal_var=False).pvalue)
    assert compare_groups([0.5, 0.5], [0.5, 0.5]).p == 1.0
    assert compare_groups([1.0, 1.0], [0.5, 0.5]).p == 0.0
