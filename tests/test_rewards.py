"""The reward registry on constructed signals: semi-sparse by hand, failures get no bonus."""

from __future__ import annotations

import numpy as np
import pytest

from dtdata import rewards as R
from dtdata.errors import ConfigError


def semi(base, success, horizon=10, kind="dense"):
    sig = {"success": np.array(success, bool), "dense": np.array(base, float)}
    return R.get("semi-sparse").compute(sig, R.RewardParams(horizon, kind)).tolist()


def test_success_at_first_transition():
    # t* = 0: bonus H - 1, then zeros: the task is done
    assert semi([0.5, 0.6, 0.7], [1, 1, 1]) == [0.5 + 9, 0.0, 0.0]


def test_never_succeeds_keeps_base_and_gets_no_bonus():
    assert semi([0.1, 0.2, 0.3], [0, 0, 0]) == [0.1, 0.2, 0.3]


def test_success_only_at_last_transition():
    assert semi([0.1, 0.2, 0.3, 0.4], [0, 0, 0, 1]) == [0.1, 0.2, 0.3, 0.4 + 10 - 4]


def test_horizon_smaller_than_success_step_gives_no_negative_bonus():
    assert semi([0.1, 0.2, 0.3, 0.4], [0, 0, 1, 0], horizon=2) == [0.1, 0.2, 0.3, 0.0]


def test_first_success_counts_even_if_lost_again():
    assert semi([1.0, 1.0, 1.0, 1.0], [0, 1, 0, 1], horizon=5) == [1.0, 1.0 + 3, 0.0, 0.0]


@pytest.mark.parametrize("kind,want", [("sparse", [0.0, 1.0 + 8, 0.0]), ("zero", [0.0, 8.0, 0.0])])
def test_bases(kind, want):
    assert semi([0.3, 0.4, 0.5], [0, 1, 1], kind=kind) == want


def test_sparse_and_dense():
    sig = {"success": np.array([0, 1, 0], bool), "dense": np.array([0.2, 1.0, 0.4])}
    p = R.RewardParams()
    assert R.get("sparse").compute(sig, p).tolist() == [0.0, 1.0, 0.0]
    assert R.get("dense").compute(sig, p).tolist() == [0.2, 1.0, 0.4]


def test_signals_needed():
    assert R.signals_needed(["sparse"], R.RewardParams()) == {"success"}
    assert R.signals_needed(["semi-sparse"], R.RewardParams(base="zero")) == {"success"}
    assert R.signals_needed(["semi-sparse"], R.RewardParams()) == {"success", "dense"}


def test_bad_parameters():
    with pytest.raises(ConfigError, match="--base must be one of dense, sparse, zero"):
        R.RewardParams(base="other")
    with pytest.raises(ConfigError, match="--horizon must be >= 0"):
        R.RewardParams(horizon=-1)
    with pytest.raises(ConfigError, match="unknown reward 'shaped'"):
        R.get("shaped")


def test_horizon_zero_is_no_bonus():
    assert semi([0.3, 0.4, 0.5], [0, 1, 1], kind="zero", horizon=0) == [0.0, 0.0, 0.0]
    assert R.RewardParams(horizon=0).horizon == 0


def test_signals_of_several_rewards_are_their_union():
    assert R.signals_needed(["sparse", "dense"], R.RewardParams()) == {"success", "dense"}
    assert R.signals_needed(["dense", "sparse"], R.RewardParams()) == {"success", "dense"}
    assert R.signals_needed([], R.RewardParams()) == {"success"}  # success is always written


def test_missing_signals_and_unknown_names_say_what():
    with pytest.raises(ConfigError) as info:
        R.get("dense").compute({"success": np.array([True])}, R.RewardParams())
    assert str(info.value) == "reward 'dense' needs replay signals ['dense']"
    with pytest.raises(ConfigError) as info:
        R.get("semi-sparse").compute({"success": np.array([True])}, R.RewardParams())
    assert str(info.value) == "reward 'semi-sparse' needs replay signals ['dense']"
    assert R.get("semi-sparse").compute({"success": np.array([True])}, R.RewardParams(base="zero")).tolist() == [499.0]
    with pytest.raises(ConfigError) as info:
        R.get("shaped")
    assert str(info.value) == "unknown reward 'shaped' (known: dense, sparse, semi-sparse)"
    with pytest.raises(ConfigError) as info:
        R.RewardParams(horizon=-1)
    assert str(info.value) == "--horizon must be >= 0, got -1"


def test_computed_rewards_are_float64():
    sig = {"success": np.array([0, 1], bool), "dense": np.array([0.25, 0.5], np.float32)}
    for name in R.REWARDS:
        assert R.get(name).compute(sig, R.RewardParams()).dtype == np.float64, name


def test_definitions_say_what_each_column_means():
    p, kwargs = R.RewardParams(horizon=400, base="dense"), {"reward_scale": 2.0}
    assert R.definition("dense", p, kwargs) == {"reward_shaping": True, "reward_scale": 2.0}
    assert R.definition("dense", p, {}) == {"reward_shaping": True, "reward_scale": 1.0}
    assert R.definition("sparse", p, kwargs) == {}
    assert R.definition("semi-sparse", p, kwargs) == {"horizon": 400, "base": "dense", "reward_shaping": True,
                                                      "reward_scale": 2.0}
    assert R.definition("semi-sparse", R.RewardParams(base="sparse"), kwargs) == {"horizon": 500, "base": "sparse"}
