"""Quality scores: each measure on hand-made episodes with known answers, the registry, the rank statistics,
`dtdata quality --score/--against` on a hand-built store, and select --by-score / train --score end to end."""

from __future__ import annotations

import json
import shutil

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.errors import ConfigError, StoreError
from dtdata.io import robomimic as rm
from dtdata.io.store import Store
from dtdata.learn.loglik import LoglikConfig, bc_loglik, groups_of
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.quality import QualityConfig, run
from dtdata.quality import scores as SC
from tests.factories import LIFT_ENV_ARGS
from tests.quality_helpers import add_rewards

runner = CliRunner()


def _ep(actions, eef=None, obj=None, success=None, dense=None) -> SC.ScoredEpisode:
    f = (lambda x: None if x is None else np.asarray(x, dtype=np.float64))  # noqa: E731
    return SC.ScoredEpisode(f(actions), f(eef), f(obj), None if success is None else np.asarray(success, bool),
                            f(dense))


def _line(n: int, start=(0.0, 0.0, 0.0), end=(0.3, 0.0, 0.0)) -> np.ndarray:
    return np.linspace(start, end, n)


def _lifted_at(n: int, t: int) -> np.ndarray:
    obj = np.zeros((n, 10))
    obj[t:, 2] = 0.05  # risen 5 cm from step t
    return obj


# --- the measures on hand-made episodes -------------------------------------------------------------------------


def test_a_static_episode_is_all_idle_and_a_moving_one_not():
    static = _ep(np.zeros((10, 7)), eef=np.ones((10, 3)))
    assert SC.idle_fraction(static) == 1.0
    assert SC.get("idle").score(static) == -1.0  # stored negated: higher is better
    moving = _ep(np.full((10, 7), 0.5), eef=_line(10))
    assert SC.idle_fraction(moving) == 0.0
    assert SC.idle_fraction(_ep(np.zeros((10, 7)), eef=_line(10))) == 0.0  # no command, but drifting
    assert SC.idle_fraction(_ep(np.full((10, 7), 0.5), eef=np.ones((10, 3)))) == 0.0  # commanded, but blocked
    # half the transitions still: commands within ACTION_EPS and no motion; the gripper command does not count
    acts = np.zeros((11, 7))
    acts[:, -1] = 1.0
    acts[5:, 0] = 0.5
    eef = np.concatenate([np.zeros((6, 3)), _line(5, (0.01, 0, 0), (0.05, 0, 0))])
    assert SC.idle_fraction(_ep(acts, eef=eef)) == pytest.approx(0.5)


def test_a_straight_path_to_the_grasp_has_efficiency_one():
    assert SC.path_efficiency(_ep(np.zeros((10, 7)), eef=_line(10), obj=_lifted_at(10, 6))) == pytest.approx(1.0)
    # an L-shaped path: 0.2 m along x then 0.2 m along y, grasped at its end: straight √2·0.2 over 0.4
    eef = np.concatenate([_line(5, (0, 0, 0), (0.2, 0, 0)), _line(5, (0.2, 0.05, 0), (0.2, 0.2, 0))])
    ep = _ep(np.zeros((10, 7)), eef=eef, obj=_lifted_at(10, 9))
    assert SC.path_efficiency(ep) == pytest.approx(np.sqrt(2) / 2)
    # only the path to the grasp counts: wandering after it changes nothing
    wander = np.concatenate([_line(6), np.random.default_rng(0).normal(size=(4, 3))])
    assert SC.path_efficiency(_ep(np.zeros((10, 7)), eef=wander, obj=_lifted_at(10, 5))) == pytest.approx(1.0)
    assert SC.path_efficiency(_ep(np.zeros((10, 7)), eef=_line(10), obj=np.zeros((10, 10)))) == 0.0  # never grasped
    assert SC.grasp_step(_ep(np.zeros((10, 7)), obj=_lifted_at(10, 3))) == 3


def test_gripper_reversals_count_sign_changes_through_holds():
    g = [-1, -1, 1, 1, 0.0, 1, -1, -0.05, -1, 1]  # -1→1, 1→-1, -1→1; 0 and -0.05 hold the gripper as it is
    acts = np.zeros((len(g), 7))
    acts[:, -1] = g
    assert SC.gripper_reversals(_ep(acts)) == 3
    assert SC.get("gripper-chatter").score(_ep(acts)) == -3
    acts[:, -1] = 1
    assert SC.gripper_reversals(_ep(acts)) == 0


def test_jerk_is_zero_for_smooth_commands_and_known_for_a_cubic():
    t = np.arange(12, dtype=np.float64)
    acts = np.zeros((12, 7))
    acts[:, 0] = 0.1 * t**2  # a quadratic: third differences vanish
    acts[:, -1] = np.where(t % 2 == 0, 1, -1)  # the gripper command is chatter, not jerk
    assert SC.jerk(_ep(acts)) == pytest.approx(0.0)
    acts[:, 1] = 0.01 * t**3  # third difference 0.06 at every step
    assert SC.jerk(_ep(acts)) == pytest.approx(0.06**2)
    assert SC.jerk(_ep(np.zeros((3, 7)))) == 0.0


def test_time_to_success_and_return_rate():
    assert SC.time_to_success(_ep(np.zeros((6, 7)), success=[0, 0, 0, 1, 1, 1])) == 4
    assert SC.get("time-to-success").score(_ep(np.zeros((6, 7)), success=[0] * 6)) is None  # ranks below all
    assert SC.return_rate(_ep(np.zeros((4, 7)), dense=[0.0, 1.0, 2.0, 1.0])) == 1.0
    assert SC.get("length").score(_ep(np.zeros((7, 7)))) == -7


# --- the registry and the statistics ----------------------------------------------------------------------------


def test_registry():
    assert list(SC.SCORES)[0] == SC.BASELINE == "length"
    for name, d in SC.SCORES.items():
        assert d.name == name and d.sign in (1.0, -1.0) and d.unit and d.help
        assert d.column == "quality." + name.replace("-", "_")
        assert d.percentile == "percentile." + d.column
        assert d.learned == (d.measure is None)
    with pytest.raises(ConfigError, match="unknown score 'speed'.*known: length"):
        SC.get("speed")
    assert SC.available(SC.get("return-rate"), ["action"]).endswith("(run `dtdata relabel` first)")
    assert SC.available(SC.get("jerk"), ["action"]) is None
    assert "obs.*" in SC.available(SC.get("bc-loglik"), ["action"])


def test_rank_statistics_by_hand():
    truth = np.array([1.0, 1.0, 2.0, 2.0])
    assert SC.concordance(np.array([0.1, 0.4, 0.35, 0.8]), truth) == pytest.approx(0.75)  # the textbook AUROC
    assert SC.concordance(np.array([3.0, 2.0, 1.0]), np.array([3.0, 2.0, 1.0])) == 1.0
    assert SC.concordance(np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0])) == 0.0
    assert SC.concordance(np.array([5.0, 5.0]), np.array([1.0, 2.0])) == 0.5  # ties count half
    assert SC.concordance(np.array([5.0, 1.0]), np.array([1.0, 1.0])) is None  # no pair at different levels
    assert SC.spearman(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1.0, 3.0, 2.0, 4.0])) == pytest.approx(0.8)
    assert SC.spearman(np.array([1.0, 1.0]), np.array([1.0, 2.0])) is None
    # undefined scores (NaN) rank below every defined one
    assert SC.concordance(np.array([np.nan, -3.0]), np.array([1.0, 2.0])) == 1.0
    levels = SC.ordering_levels([["better"], ["x", "worse"], [], ["okay"]], ["mh", "mh", "ph", "mh"],
                                ("better", "okay", "worse"))
    assert np.array_equal(levels, [3.0, 1.0, np.nan, 2.0], equal_nan=True)
    judged = SC.judge({"length": np.array([1.0, 2.0, 3.0, 4.0]), "jerk": np.array([4.0, 3.0, 2.0, 1.0])},
                      np.array([4.0, 3.0, 2.0, 1.0]))
    assert [(j.score, j.beats_baseline) for j in judged] == [("length", None), ("jerk", True)]
    assert judged[0].rho == pytest.approx(-1.0) and judged[1].auroc == 1.0


def test_groups_leave_one_operator_out_else_folds():
    groups = groups_of([5, 1, 2, 3, 9, 4], [None, "better_operator_1", None, None, None, None], folds=2)
    assert groups == ["fold-1", "better_operator_1", "fold-0", "fold-1", "fold-0", "fold-0"]
    assert SC.operator_of(["train", "okay_operator_2", "okay"]) == "okay_operator_2"
    assert SC.operator_of(["okay", "operator_2"]) is None


def test_bc_loglik_finds_the_operator_whose_actions_do_not_follow_the_state():
    rng = np.random.default_rng(0)
    states, actions, groups = [], [], []
    for op in range(6):
        for _ in range(3):
            s = rng.normal(size=(40, 4))
            a = np.tanh(s[:, :2] @ np.array([[0.8, -0.5], [0.3, 0.9]])) + 0.05 * rng.normal(size=(40, 2))
            if op == 5:  # this operator's commands are noise
                a = rng.uniform(-1, 1, size=(40, 2))
            states.append(s)
            actions.append(a)
            groups.append(f"worse_operator_{op}" if op == 5 else f"better_operator_{op}")
    ll = bc_loglik(states, actions, groups, LoglikConfig(hidden=32, steps=300))
    assert np.all(np.isfinite(ll))
    assert ll[15:].max() < ll[:15].min()
    assert np.array_equal(ll, bc_loglik(states, actions, groups, LoglikConfig(hidden=32, steps=300)))  # seeded
    # an episode is scored by a model that never saw its group: its group-mates' actions do not move its score
    actions[1] = rng.uniform(-1, 1, size=actions[1].shape)
    again = bc_loglik(states, actions, groups, LoglikConfig(hidden=32, steps=300))
    assert again[0] == ll[0] and again[2] == ll[2] and again[1] != ll[1] and again[3] != ll[3]


# --- on a store ---------------------------------------------------------------------------------------------------

MASKS = {"better": ["demo_0", "demo_1"], "okay": ["demo_2", "demo_3"], "worse": ["demo_4", "demo_5"],
         "better_operator_1": ["demo_0", "demo_1"], "okay_operator_1": ["demo_2", "demo_3"],
         "worse_operator_1": ["demo_4", "demo_5"]}


def _demo(name: str, n: int, grasp: int | None, chatter: int, detour: float, can: bool = False) -> rm.Demo:
    """Moves the end effector 0.3 m along x (through a detour of `detour` m along y), grasping at `grasp`."""
    acts = np.full((n, 7), 0.5)
    acts[:, -1] = -1.0
    acts[n // 2:, -1] = 1.0
    for i in range(chatter):
        acts[n // 2 + 1 + 2 * i, -1] = -1.0  # each flip away and back: two reversals
    eef = _line(n, (0, 0, 0), (0.3, 0, 0))
    eef[:, 1] = detour * np.sin(np.linspace(0, np.pi, n))
    obj = np.zeros((n, 10)) if grasp is None else _lifted_at(n, grasp)
    if can:  # PickPlaceCan's object observation: the can-to-gripper pose (7) first, then Can_pos and Can_quat
        obj = np.concatenate([np.full((n, 7), 0.3), obj[:, :3], np.zeros((n, 4))], axis=1)
    ds = {"actions": acts, "states": np.zeros((n, 4)), "rewards": np.zeros(n), "dones": np.zeros(n, np.int64),
          "obs/robot0_eef_pos": eef, "obs/object": obj, "obs/robot0_eef_quat": np.zeros((n, 4)),
          "obs/robot0_gripper_qpos": np.zeros((n, 2))}
    return rm.Demo(name=name, attrs={"num_samples": n, "model_file": f"<mujoco model='{name}'/>"}, datasets=ds)


SPEC = [(12, 11, 0, 0.0), (14, 13, 0, 0.01), (16, 15, 1, 0.05), (18, 17, 1, 0.05), (20, None, 3, 0.2),
        (22, None, 2, 0.2)]


def _store(tmp_path, task: str = "lift"):
    """Six MH demos, two per tier: better ones short, straight and clean; worse ones long, winding, chattering."""
    demos = [_demo(f"demo_{i}", *s, can=task == "can") for i, s in enumerate(SPEC)]
    env_args = LIFT_ENV_ARGS | ({"env_name": "PickPlaceCan"} if task == "can" else {})
    meta = rm.FileMeta(root_attrs={}, data_attrs={"total": sum(s[0] for s in SPEC), "env_args": json.dumps(env_args)},
                       masks={k: rm.make_mask(v) for k, v in MASKS.items()}, demo_names=[d.name for d in demos])
    path = rm.write_file(tmp_path / f"{task}_mh.hdf5", meta, demos)
    out = convert(ConvertConfig((path,), tmp_path / "store")).store
    add_rewards(out, success_step={0: 11, 1: 13, 2: 15, 3: 17})
    return out


@pytest.fixture
def store(tmp_path):
    return _store(tmp_path)


def test_path_efficiency_reads_the_cans_position_where_pickplacecan_puts_it(tmp_path):
    path = _store(tmp_path, "can")
    run(QualityConfig(path, scores=("path-efficiency",)))
    lift_like = [1.0, None, None, None, 0.0, 0.0]
    got = Store.open(path).episodes("can").sort("episode")["quality.path_efficiency"].to_list()
    assert got[0] == pytest.approx(1.0) and got[4:] == lift_like[4:] and 0 < got[2] < 1


def test_quality_writes_score_columns_with_known_values(store):
    result = run(QualityConfig(store, scores=("all",)))
    assert result.scores == {"lift": list(SC.SCORES)}
    eps = Store.open(store).episodes("lift").sort("episode")
    assert eps["quality.length"].to_list() == [-12, -14, -16, -18, -20, -22]
    assert eps["quality.gripper_chatter"].to_list() == [-1, -1, -3, -3, -7, -5]
    assert eps["quality.time_to_success"].to_list() == [-11, -13, -15, -17, None, None]
    assert eps["percentile.quality.time_to_success"].to_list() == [100.0, 80.0, 60.0, 40.0, 10.0, 10.0]
    assert eps["quality.path_efficiency"][0] == pytest.approx(1.0)
    assert eps["quality.path_efficiency"].to_list()[4:] == [0.0, 0.0]
    assert eps["quality.idle"].to_list() == [0.0] * 6
    assert eps["percentile.quality.length"].to_list() == [100.0, 80.0, 60.0, 40.0, 20.0, 0.0]
    assert eps["quality.bc_loglik"].is_not_null().all()
    from dtdata.api import open_store

    picked = open_store(store).select(top="50%", score="path-efficiency", task="lift")
    assert sorted(picked.episode_ids.tolist()) == [0, 1, 2]  # straight paths first
    record = Store.open(store).task("lift")["quality_scores"]
    assert record["idle"] == {"unit": "share of steps", "sign": -1.0, "action_eps": 0.05, "motion_eps": 0.001}
    assert set(record) == set(SC.SCORES)


def test_against_the_tiers_reports_rho_auroc_and_the_baseline(store):
    res = runner.invoke(app, ["quality", str(store), "--against", "better,okay,worse"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "scores against better,okay,worse" in res.stdout and "(better 2, okay 2, worse 2)" in " ".join(res.stdout.split())
    rows = {line.split("│")[1].strip(): line for line in res.stdout.splitlines() if line.count("│") > 4}
    assert "baseline" in rows["length"] and "bc-loglik" not in rows  # the learned score only when asked
    doc = json.loads(runner.invoke(app, ["quality", str(store), "--against", "better,okay,worse", "--score",
                                         "gripper-chatter", "--score", "path-efficiency", "--json"]).stdout)
    judged = {j["score"]: j for j in doc["against"][0]["scores"]}
    assert list(judged) == ["length", "path-efficiency", "gripper-chatter"]
    assert judged["length"]["rho"] == pytest.approx(np.corrcoef([6, 5, 4, 3, 2, 1], [3, 3, 2, 2, 1, 1])[0, 1])
    assert judged["length"]["auroc"] == 1.0
    assert judged["gripper-chatter"]["auroc"] == 1.0 and judged["gripper-chatter"]["beats_baseline"] is False
    # against a column: the success flag
    doc = json.loads(runner.invoke(app, ["quality", str(store), "--against", "success", "--json"]).stdout)
    assert doc["against"][0]["levels"] == {} and doc["against"][0]["scores"][0]["episodes"] == 6


@pytest.mark.parametrize(("args", "code", "needle"), [
    (["--against", "better,great"], 1, "'great' is no filter key, source or episodes column (known: better,"),
    (["--against", "demo"], 1, "column 'demo' is String, not numbers"),
    (["--against", ","], 2, "--against is empty"),
    (["--score", "speed"], 2, "unknown score 'speed'"),
])
def test_bad_against_and_score_fail_with_one_line(store, args, code, needle):
    before = (store / "lift" / "episodes.parquet").read_bytes()
    res = runner.invoke(app, ["quality", str(store), *args])
    assert res.exit_code == code, res.output
    assert res.stderr.startswith("error: ") and res.stderr.count("\n") == 1 and needle in res.stderr
    assert (store / "lift" / "episodes.parquet").read_bytes() == before


def test_a_score_the_store_cannot_give_is_an_error(tmp_path):
    from tests.quality_helpers import make_store

    # a store converted without observations has no end-effector positions
    nobs = make_store(tmp_path / "nobs", {"ph": [4, 5]}, obs=False)
    add_rewards(nobs)
    with pytest.raises(StoreError, match="score 'idle' needs steps column 'obs.robot0_eef_pos'"):
        run(QualityConfig(nobs, scores=("idle",)))
    assert run(QualityConfig(nobs, scores=("auto",))).scores["lift"] == ["length", "return-rate", "time-to-success",
                                                                       "jerk", "gripper-chatter"]


# --- select --by-score and train --score ---------------------------------------------------------------------------


def test_select_by_score_on_the_generated_store(generated_store, tmp_path):
    path = tmp_path / "store"
    shutil.copytree(generated_store, path)
    res = runner.invoke(app, ["select", str(path), "--top", "25%", "--by-score", "path-efficiency"],
                        env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "selection top25-path-efficiency: top 25% of trajectories by quality.path_efficiency" in res.stdout
    eps = Store.open(path).episodes("lift")
    chosen = eps.filter(pl.col("filter_keys").list.contains("top25-path-efficiency"))
    assert chosen.height == 4  # floor(0.25 · 16)
    expected = eps.sort(["quality.path_efficiency", "episode"], descending=[True, False]).head(4)
    assert sorted(chosen["episode"].to_list()) == sorted(expected["episode"].to_list())
    record = Store.open(path).task("lift")["selections"]["top25-path-efficiency"]
    assert record["score"] == "path-efficiency" and record["basis"]["quality"]["lift_eps"] == SC.LIFT_EPS
    res = runner.invoke(app, ["select", str(path), "--by-score", "jerk", "--name", "x", "--where", "length > 1"])
    assert res.exit_code == 2 and "give --top too" in res.stderr


def test_train_top_by_score(generated_store, tmp_path):
    from dtdata.pipelines import train as T

    path = tmp_path / "store"
    shutil.copytree(generated_store, path)
    tiny = dict(steps=5, batch_size=8, lr=1e-3, warmup_steps=1, device="cpu", eval_episodes=0)
    result = T.run(T.TrainPipelineConfig(inputs=(path,), out=tmp_path / "run", model="bc", top=0.25,
                                         score="gripper-chatter", **tiny))
    assert result.selection == "top25-gripper-chatter"
    eps = Store.open(path).episodes("lift")
    best = eps.sort(["quality.gripper_chatter", "episode"], descending=[True, False]).head(4)
    assert result.data["episodes"] == 4
    chosen = eps.filter(pl.col("filter_keys").list.contains("top25-gripper-chatter"))
    assert sorted(chosen["episode"].to_list()) == sorted(best["episode"].to_list())
    again = T.run(T.TrainPipelineConfig(inputs=(path,), out=tmp_path / "run2", model="bc", top=0.25,
                                        score="gripper-chatter", **tiny))
    assert {s.stage: s.status for s in again.stages}["select"] == "reused"
    with pytest.raises(ConfigError, match="--score: a score ranks the episodes for --top"):
        T.TrainPipelineConfig(inputs=(path,), out=tmp_path / "r3", score="jerk")
    res = runner.invoke(app, ["train", str(path), "--out", str(tmp_path / "r4"), "--top", "25%", "--score", "nope"])
    assert res.exit_code == 2 and res.stderr.startswith("error: --score: unknown score 'nope'")
