"""relabel against robosuite itself, on generated Lift data; parallel = serial; idempotence; bad input."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.relabel import RelabelConfig, run
from dtdata.rewards import RewardParams
from dtdata.runner import MAX_BATCH, batch_episodes, batched
from tests.test_bad_input import snapshot

runner = CliRunner()


@pytest.fixture(scope="module")
def relabelled(generated_store, tmp_path_factory):
    path = tmp_path_factory.mktemp("relabel") / "store"
    shutil.copytree(generated_store, path)
    result = run(RelabelConfig(path))
    return path, result


def _steps(path, columns, episodes=None):
    store = Store.open(path)
    return store.read_steps("lift", columns, episodes=episodes).sort_by([("episode", "ascending"), ("step", "ascending")])


def test_rewards_match_robosuite_on_forwarded_states(relabelled):
    """The test asks robosuite directly: a fresh env, the recorded model, each next state set and forwarded."""
    from dtdata.sim import env as E

    path, _ = relabelled
    store = Store.open(path)
    eps = store.episodes("lift")
    picks = [eps.filter(source=s)["episode"][0] for s in ("ph", "mh", "mg")]
    tm = store.task("lift")
    for ep in picks:
        row = eps.filter(episode=ep).row(0, named=True)
        args = json.loads(json.dumps(tm["sources"][row["source"]]["env_args"]))
        args["env_kwargs"]["reward_shaping"] = True
        env = E.make_env(args)
        E.restore_model(env, store.model_xml("lift", row["model_sha256"]), cache=False)
        t = _steps(path, ["state", "reward.dense", "reward.sparse", "success"], [ep])
        states = np.stack(t["state"].to_numpy(zero_copy_only=False))
        dense = t["reward.dense"].to_numpy()
        success = t["success"].to_numpy(zero_copy_only=False)
        n = len(states)
        for k in range(1, n):
            env.sim.set_state_from_flattened(states[k])
            env.sim.forward()
            assert abs(env.reward(None) - dense[k - 1]) < 1e-9
            assert bool(env._check_success()) == success[k - 1]
        # the final transition (from the unstored s_N) is checked against the cut-demo oracle, which does not
        # step through dtdata's code: tests/test_cut_oracle.py
        assert np.array_equal(t["reward.sparse"].to_numpy(), success.astype(float))


def semi_sparse_by_loop(dense: np.ndarray, success: np.ndarray, horizon: int) -> list[float]:
    """DESIGN.md's semi-sparse reward, step by step: the dense base until the first success t*, which adds
    max(H - (t* + 1), 0), and 0 after it; the dense base throughout when nothing succeeds."""
    out, done = [], False
    for t, (base, won) in enumerate(zip(dense.tolist(), success.tolist(), strict=True)):
        if done:
            out.append(0.0)
        elif won:
            out.append(base + max(horizon - (t + 1), 0))
            done = True
        else:
            out.append(base)
    return out


def test_semi_sparse_column_follows_definition(relabelled):
    path, _ = relabelled
    t = _steps(path, ["reward.dense", "reward.semi_sparse", "success"])
    ids = t["episode"].to_numpy()
    successes = 0
    for ep in np.unique(ids):
        m = ids == ep
        success = t["success"].to_numpy(zero_copy_only=False)[m]
        successes += bool(success.any())
        want = semi_sparse_by_loop(t["reward.dense"].to_numpy()[m], success, 500)
        assert t["reward.semi_sparse"].to_numpy()[m].tolist() == want
    assert 0 < successes < len(np.unique(ids))  # both kinds of episode are under test


def test_fidelity_columns_and_manifest(relabelled):
    path, result = relabelled
    store = Store.open(path)
    eps = store.episodes("lift")
    assert eps["fidelity.obs_err.robot0_eef_pos"].max() < 1e-6
    assert eps["fidelity.obs_err.object"].max() < 1e-6
    assert not eps["fidelity.diverged"].any()
    rewards = store.task("lift")["rewards"]
    assert rewards["semi-sparse"] == {"horizon": 500, "base": "dense", "reward_shaping": True, "reward_scale": 1.0}
    assert set(rewards) == {"dense", "sparse", "semi-sparse"}
    assert result.tasks[0].episodes == eps.height


def test_rerun_with_same_parameters_does_nothing(relabelled):
    path, _ = relabelled
    before = snapshot(path)
    result = run(RelabelConfig(path))
    assert result.tasks[0].up_to_date
    assert snapshot(path) == before


def test_new_parameters_replace_and_parallel_equals_serial(relabelled, tmp_path):
    path, _ = relabelled
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(path, a)
    shutil.copytree(path, b)
    params = RewardParams(horizon=100, base="sparse")
    run(RelabelConfig(a, rewards=("semi-sparse",), params=params, workers=1))
    run(RelabelConfig(b, rewards=("semi-sparse",), params=params, workers=2))
    ta, tb = _steps(a, ["reward.semi_sparse", "success"]), _steps(b, ["reward.semi_sparse", "success"])
    assert ta.equals(tb)
    assert Store.open(a).task("lift")["rewards"]["semi-sparse"] == {"horizon": 100, "base": "sparse"}
    assert not _steps(a, ["reward.semi_sparse"]).equals(_steps(path, ["reward.semi_sparse"]))


@pytest.mark.parametrize("episodes", [1, 7, 120, 300, 1500])
@pytest.mark.parametrize("workers", [1, 2, 8])
def test_pool_tasks_keep_workers_busy_to_the_end(episodes, workers):
    size = batch_episodes(episodes, workers)
    tasks = list(batched(range(episodes), size))
    assert [e for t in tasks for e in t] == list(range(episodes))  # every episode once, in order
    assert 1 <= size <= MAX_BATCH
    # enough tasks that one worker's last task is a small tail: 8 per worker, or as many as there are episodes
    assert len(tasks) >= min(episodes, 8 * workers)


def test_cli_summary(relabelled, tmp_path):
    path, _ = relabelled
    dst = tmp_path / "s"
    shutil.copytree(path, dst)
    result = runner.invoke(app, ["relabel", str(dst), "--reward", "sparse", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["tasks"][0]["up_to_date"] is True


# --- bad input ---------------------------------------------------------------------------------------


def _one_demo_copy(generated, tmp_path, name, edit):
    """A copy of the generated PH file, edited, converted into a fresh store."""
    src = tmp_path / f"{name}_ph.hdf5"
    shutil.copy(generated["ph"], src)
    with h5py.File(src, "r+") as h5:
        edit(h5)
    store = tmp_path / f"store_{name}"
    convert(ConvertConfig((src,), store))
    return store


def _relabel_fails(store, needles):
    before = snapshot(store)
    result = runner.invoke(app, ["relabel", str(store)])
    assert result.exit_code == 1, result.output
    line = result.stderr.strip()
    assert line.startswith("error: ") and "\n" not in line, line
    for n in needles:
        assert n in line, (n, line)
    assert snapshot(store) == before


def test_missing_states(generated, tmp_path):
    def drop(h5):
        for d in h5["data"]:
            del h5[f"data/{d}/states"]

    store = _one_demo_copy(generated, tmp_path, "nostates", drop)
    _relabel_fails(store, ["nostates_ph.hdf5", "states", "missing dataset"])


def test_missing_model_file(generated, tmp_path):
    store = _one_demo_copy(generated, tmp_path, "nomodel", lambda h5: h5["data/demo_1"].attrs.__delitem__("model_file"))
    _relabel_fails(store, ["nomodel_ph.hdf5", "demo_1", "model_file"])


def test_state_width_does_not_fit(generated, tmp_path):
    def widen(h5):
        for d in h5["data"]:
            s = h5[f"data/{d}/states"][()]
            del h5[f"data/{d}/states"]
            h5[f"data/{d}/states"] = np.concatenate([s, np.zeros((len(s), 2))], axis=1)

    store = _one_demo_copy(generated, tmp_path, "wide", widen)
    _relabel_fails(store, ["wide_ph.hdf5", "demo_0", "states", "state width 34"])


def test_unknown_env(generated, tmp_path):
    def rename(h5):
        args = json.loads(h5["data"].attrs["env_args"])
        args["env_name"] = "NoSuchEnv"
        h5["data"].attrs["env_args"] = json.dumps(args)

    store = _one_demo_copy(generated, tmp_path, "noenv", rename)
    _relabel_fails(store, ["noenv_ph.hdf5", "env_name", "robosuite has no environment 'NoSuchEnv'"])


def test_divergence_is_flagged_and_strict_fails(generated, tmp_path):
    def shift(h5):
        o = h5["data/demo_2/obs/robot0_eef_pos"][()]
        o[3:] += 0.01
        del h5["data/demo_2/obs/robot0_eef_pos"]
        h5["data/demo_2/obs/robot0_eef_pos"] = o

    store = _one_demo_copy(generated, tmp_path, "drift", shift)
    strict = runner.invoke(app, ["relabel", str(store), "--strict", "1e-4"])
    assert strict.exit_code == 1
    assert "drift_ph.hdf5: demo_2: obs/robot0_eef_pos: replay deviates" in strict.stderr
    assert not Store.open(store).task("lift")["rewards"]
    ok = runner.invoke(app, ["relabel", str(store), "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["tasks"][0]["diverged"] == 1
    eps = Store.open(store).episodes("lift")
    assert eps.filter(eps["fidelity.diverged"])["demo"].to_list() == ["demo_2"]
    assert S.reward_column("dense") in Store.open(store).steps_schema("lift").names


def test_interrupted_relabel_resumes_from_finished_shards(relabelled, tmp_path, monkeypatch):
    """A worker lost mid-run costs only its shard: the re-run replays only what is left, same result."""
    import dtdata.sim.replay as replay

    path, _ = relabelled
    clean, broken = tmp_path / "clean", tmp_path / "broken"
    shutil.copytree(path, clean)
    shutil.copytree(path, broken)
    params = RewardParams(horizon=300)
    run(RelabelConfig(clean, rewards=("semi-sparse",), params=params, shard_episodes=2))

    real = replay.replay_in_worker
    calls: list[int] = []

    def dies_on_episode_7(*args):
        ep = args[-1][1]
        calls.append(ep.episode)
        if ep.episode == 7:
            raise RuntimeError("worker lost")
        return real(*args)

    monkeypatch.setattr(replay, "replay_in_worker", dies_on_episode_7)
    before = snapshot(broken)
    with pytest.raises(RuntimeError, match="worker lost"):
        run(RelabelConfig(broken, rewards=("semi-sparse",), params=params, shard_episodes=2))
    assert {k: v for k, v in snapshot(broken).items() if not k.startswith(".shards-")} == before
    assert len(list(broken.glob(".shards-relabel-*/*.parquet"))) == 3  # episodes 0-5 finished, in 3 shards

    calls.clear()
    monkeypatch.setattr(replay, "replay_in_worker", lambda *a: (calls.append(a[-1][1].episode), real(*a))[1])
    result = run(RelabelConfig(broken, rewards=("semi-sparse",), params=params, shard_episodes=2))
    assert result.tasks[0].resumed_shards == 3
    assert min(calls) == 6  # nothing finished before the failure is replayed again
    assert _steps(broken, ["reward.semi_sparse", "success"]).equals(_steps(clean, ["reward.semi_sparse", "success"]))
    assert not list(broken.glob(".shards-*"))
