"""The per-episode scores and the rank statistics at their edges, against plain oracles: boundaries of each
threshold, episodes too short to score, positions not at the origin, and pair counts over several chunks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dtdata.quality import scores as SC


def ep(actions, eef=None, obj=None, success=None, dense=None) -> SC.ScoredEpisode:
    arr = lambda x: None if x is None else np.asarray(x, dtype=np.float64)  # noqa: E731
    return SC.ScoredEpisode(arr(actions), arr(eef), arr(obj), None if success is None else np.asarray(success, bool),
                            arr(dense))


def test_object_position_per_task():
    assert SC.object_position("can") == slice(7, 10)
    assert SC.object_position("lift") == slice(0, 3) and SC.object_position("stack") == slice(0, 3)


def test_short_episodes():
    one = ep([[0.3, 0.0, 0.0, 1.0]], eef=[[0, 0, 0]], dense=[0.5])
    assert SC.return_rate(one) == 0.5  # over 1 step, not 2
    assert SC.idle_fraction(one) == 0.0
    two = ep([[0.0, 0.0, 0.0, 1.0]] * 2, eef=[[0.1, 0.2, 0.3]] * 2)
    assert SC.idle_fraction(two) == 1.0  # one transition, idle
    cubic = [[t**3, 0.0, 0.0, 1.0] for t in range(4)]
    assert SC.jerk(ep(cubic)) == 36.0 and SC.jerk(ep(cubic[:3])) == 0.0  # (3!)² once four steps exist


def test_idle_counts_arm_commands_and_motion_at_their_thresholds():
    eps, still = SC.ACTION_EPS, SC.MOTION_EPS
    # the gripper (last) may move; the last step's command is not a transition's
    a = [[eps / 2, -eps / 2, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.9, 1.0]]
    assert SC.idle_fraction(ep(a, eef=np.zeros((3, 3)))) == 1.0
    at = [[eps, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]  # a command of exactly ACTION_EPS
    assert SC.idle_fraction(ep(at, eef=np.zeros((3, 3)))) == 0.5
    third = [[0.0, 0.0, eps * 2, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]  # the third arm axis moves
    assert SC.idle_fraction(ep(third, eef=np.zeros((3, 3)))) == 0.5
    moved = [[0.0, 0.0, 0.0], [still, 0.0, 0.0], [still, still / 2, 0.0]]  # exactly MOTION_EPS, then less
    assert SC.idle_fraction(ep(np.zeros((3, 4)), eef=moved)) == 0.5


def test_jerk_leaves_the_gripper_out_and_reads_every_arm_axis():
    g = [[0.0, 0.0, 0.0, (-1.0) ** t] for t in range(6)]
    assert SC.jerk(ep(g)) == 0.0
    third = [[0.0, 0.0, float(t**3), 0.0] for t in range(4)]  # the last arm axis
    assert SC.jerk(ep(third)) == 36.0


def test_grasp_from_a_table_above_zero():
    z0, lift = 0.83, SC.LIFT_EPS
    obj = [[0, 0, z0], [0, 0, z0 + lift / 2], [0, 0, z0 + lift], [0, 0, z0 + 2 * lift]]
    assert SC.grasp_step(ep(np.zeros((4, 4)), obj=obj)) == 2  # exactly LIFT_EPS above the start counts
    sink = [[0, 0, z0], [0, 0, z0 - 0.004], [0, 0, z0 + lift * 0.9], [0, 0, z0 + lift * 0.99]]
    assert SC.grasp_step(ep(np.zeros((4, 4)), obj=sink)) is None  # risen from the start, not from step 1


def test_path_efficiency_from_away_from_the_origin():
    start = np.array([0.5, -0.2, 1.0])
    obj = [[0, 0, 0.8], [0, 0, 0.8], [0, 0, 0.8], [0, 0, 0.9]]
    detour = [start, start + [0.3, 0, 0], start + [0.3, 0.4, 0], start + [0.0, 0.4, 0]]
    assert SC.path_efficiency(ep(np.zeros((4, 4)), eef=detour, obj=obj)) == pytest.approx(0.4 / 1.0)
    straight = [start, start + [0.1, 0, 0], start + [0.2, 0, 0], start + [0.3, 0, 0]]
    assert SC.path_efficiency(ep(np.zeros((4, 4)), eef=straight, obj=obj)) == pytest.approx(1.0)
    parked = [start] * 4  # grasped without moving: no path, efficiency 1
    assert SC.path_efficiency(ep(np.zeros((4, 4)), eef=parked, obj=obj)) == 1.0
    grasped_at_once = [[0, 0, 0.8], [0, 0, 0.9], [0, 0, 0.9], [0, 0, 0.9]]
    assert SC.path_efficiency(ep(np.zeros((4, 4)), eef=detour, obj=grasped_at_once)) == 1.0


def test_gripper_commands_at_the_hold_threshold_hold():
    g = SC.GRIP_EPS
    a = [[0, 0, 0, v] for v in (1.0, -g, g, 1.0, -1.0)]
    assert SC.gripper_reversals(ep(a)) == 1.0  # ±GRIP_EPS holds; 1 -> -1 is the one reversal


def test_undefined_scores_sit_one_below_the_lowest():
    assert SC.fill_undefined(np.array([np.nan, 2.0, 0.5])).tolist() == [-0.5, 2.0, 0.5]
    assert SC.fill_undefined(np.array([np.nan, np.nan])).tolist() == [0.0, 0.0]
    assert SC.fill_undefined([1, 2]).dtype == np.float64


def test_ranks_are_one_based_averages():
    assert SC._ranks(np.array([3.0, 1.0, 3.0, 2.0, 3.0])).tolist() == [4.0, 1.0, 4.0, 2.0, 4.0]
    assert SC._ranks(np.array([0.5, 0.5])).tolist() == [1.5, 1.5]
    assert SC._ranks(np.array([2.0, 1.0])).tolist() == [2.0, 1.0]


def test_spearman_of_two_episodes():
    assert SC.spearman(np.array([1.0, 2.0]), np.array([0.0, 1.0])) == pytest.approx(1.0)
    assert SC.spearman(np.array([1.0]), np.array([0.0])) is None


def brute_concordance(s: np.ndarray, t: np.ndarray) -> float:
    wins = pairs = 0.0
    for i, j in itertools.permutations(range(len(s)), 2):
        if t[i] > t[j]:
            pairs += 1
            wins += 1.0 if s[i] > s[j] else 0.5 if s[i] == s[j] else 0.0
    return wins / pairs


@pytest.mark.parametrize("chunk", [1, 3, 2048])
def test_concordance_equals_the_pair_count_over_any_chunking(chunk):
    rng = np.random.default_rng(4)
    s = rng.integers(0, 5, size=40).astype(float)
    t = rng.integers(0, 3, size=40).astype(float)
    assert SC.concordance(s, t, chunk=chunk) == pytest.approx(brute_concordance(s, t), rel=1e-12)
    first_best = np.array([5.0, 1.0, 2.0])  # the first row's pairs count too
    assert SC.concordance(first_best, np.array([2.0, 1.0, 0.0]), chunk=chunk) == pytest.approx(2 / 3)
