"""`dtdata generate`: the files' robomimic layout, their replay consistency, and determinism."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from dtdata.errors import ConfigError
from dtdata.pipelines.generate import MAX_STEPS, EpisodeSpec, GenerateConfig, Recorder, run
from tests.h5compare import differences

OBS = {
    "object": (10, "float64"), "robot0_joint_pos": (7, "float64"), "robot0_joint_pos_cos": (7, "float64"),
    "robot0_joint_pos_sin": (7, "float64"), "robot0_joint_vel": (7, "float64"),
    "robot0_joint_acc": (7, "float64"), "robot0_eef_pos": (3, "float64"), "robot0_eef_quat": (4, "float64"),
    "robot0_eef_quat_site": (4, "float32"), "robot0_gripper_qpos": (2, "float64"),
    "robot0_gripper_qvel": (2, "float64"),
}
PERCENT_MASKS = {"20_percent", "20_percent_train", "20_percent_valid",
                 "50_percent", "50_percent_train", "50_percent_valid"}
OPERATORS = {f"{tier}_operator_{i}" for tier in ("better", "okay", "worse") for i in (1, 2)}
MASKS = {
    "ph": {"train", "valid"} | PERCENT_MASKS,
    "mh": {"train", "valid", "better", "okay", "worse"} | PERCENT_MASKS | OPERATORS,
    "mg": {"train", "valid"},
    "mg_dense": {"train", "valid"},
}


def _names(arr) -> list[str]:
    return [x.decode() for x in np.atleast_1d(arr)]


def _datasets(group: h5py.Group) -> dict[str, tuple[tuple[int, ...], str]]:
    found: dict[str, tuple[tuple[int, ...], str]] = {}

    def visit(name: str, obj: h5py.HLObject) -> None:
        if isinstance(obj, h5py.Dataset):
            found[name] = (obj.shape, str(obj.dtype))

    group.visititems(visit)
    return found


def _demos(f: h5py.File) -> list[str]:
    return sorted(f["data"], key=lambda n: int(n.split("_")[1]))


@pytest.mark.parametrize("source", ["ph", "mh", "mg", "mg_dense"])
def test_layout_is_robomimic(generated, source):
    with h5py.File(generated[source], "r") as f:
        assert set(f) == {"data", "mask"}
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_kwargs"]["reward_shaping"] is (source == "mg_dense")
        demos = _demos(f)
        assert demos == [f"demo_{i}" for i in range(len(demos))]
        assert f["data"].attrs["total"] == sum(int(f["data"][d].attrs["num_samples"]) for d in demos)
        for name in demos:
            g = f["data"][name]
            n = int(g.attrs["num_samples"])
            assert isinstance(g.attrs["model_file"], str) and g.attrs["model_file"].startswith("<mujoco")
            expected = {"actions": ((n, 7), "float64"), "states": ((n, 32), "float64"),
                        "rewards": ((n,), "float64"), "dones": ((n,), "int64")}
            for group in ("obs", "next_obs"):
                expected.update({f"{group}/{k}": ((n, w), d) for k, (w, d) in OBS.items()})
            assert _datasets(g) == expected
            assert np.abs(g["actions"][()]).max() <= 1.0
            for key in OBS:
                np.testing.assert_array_equal(g["next_obs"][key][:-1], g["obs"][key][1:])
        assert set(f["mask"]) == MASKS[source]
        assert all(f["mask"][m].dtype.kind == "S" for m in f["mask"])
        train, valid = _names(f["mask/train"][()]), _names(f["mask/valid"][()])
        assert sorted(train + valid, key=demos.index) == demos and len(valid) == int(0.1 * len(demos))


def test_percent_and_operator_masks(generated):
    for source in ("ph", "mh"):
        with h5py.File(generated[source], "r") as f:
            demos = set(_demos(f))
            for pct in (20, 50):
                subset = _names(f[f"mask/{pct}_percent"][()])
                assert set(subset) <= demos and len(subset) == max(1, round(pct / 100 * len(demos)))
                parts = _names(f[f"mask/{pct}_percent_train"][()]) + _names(f[f"mask/{pct}_percent_valid"][()])
                assert sorted(parts) == sorted(subset)
    with h5py.File(generated["mh"], "r") as f:
        members = {op: _names(f[f"mask/{op}"][()]) for op in OPERATORS}
        assert len({len(m) for m in members.values()}) == 1  # equal shares
        assert sorted(sum(members.values(), [])) == sorted(_demos(f))
        for tier in ("better", "okay", "worse"):
            expected = members[f"{tier}_operator_1"] + members[f"{tier}_operator_2"]
            assert sorted(_names(f[f"mask/{tier}"][()])) == sorted(expected)


def test_rewards_and_dones(generated):
    horizon = MAX_STEPS["lift"]["mg"]
    for source in ("ph", "mh"):
        with h5py.File(generated[source], "r") as f:
            for name in _demos(f):
                r, d = f["data"][name]["rewards"][()], f["data"][name]["dones"][()]
                assert set(np.unique(r)) <= {0.0, 1.0}
                assert d[-1] == 1 and np.array_equal(d[:-1], (r[:-1] == 1.0).astype(np.int64))
    with h5py.File(generated["ph"], "r") as f:  # the expert succeeds and stops a few steps later
        for name in _demos(f):
            r = f["data"][name]["rewards"][()]
            assert r.max() == 1.0 and 1 <= len(r) - int(np.argmax(r)) <= 10
    with h5py.File(generated["mg"], "r") as f, h5py.File(generated["mg_dense"], "r") as g:
        assert _demos(f) == _demos(g)
        for name in _demos(f):
            sparse, dense = f["data"][name], g["data"][name]
            r, d = sparse["rewards"][()], sparse["dones"][()]
            assert np.array_equal(d, (r == 1.0).astype(np.int64))
            assert (r[-1] == 1.0 and r[:-1].max(initial=0) == 0) or (len(r) == horizon and r.max() == 0)
            for key in ("states", "actions", "dones", "obs/object"):
                np.testing.assert_array_equal(sparse[key][()], dense[key][()])
            dr = dense["rewards"][()]
            assert dr.min() >= 0 and dr.max() <= 1 and len(np.unique(dr)) > 2
            assert np.array_equal(dr == 1.0, r == 1.0)


def test_states_replay_to_the_recorded_obs(generated):
    from dtdata.sim import env as E

    with h5py.File(generated["mh"], "r") as f:
        env = E.make_env(json.loads(f["data"].attrs["env_args"]))
        for name in ("demo_0", _demos(f)[-1]):
            g = f["data"][name]
            E.restore_model(env, g.attrs["model_file"])
            states, actions = g["states"][()], g["actions"][()]
            for t in range(min(len(states), 12)):
                E.set_state(env, states[t])
                obs = E.observe(env)
                for key in OBS:
                    np.testing.assert_allclose(obs[key], g["obs"][key][t], rtol=0, atol=1e-6, err_msg=key)
            # the final transition: the file is rolled out on its own model, so one restored step reproduces
            # the recorded next observation
            n = len(states)
            final = E.step_to_next_state(env, states[-1], actions[-1], initial_state=states[0],
                                         previous_actions=actions[: n - 1])
            E.set_state(env, final)
            obs = E.observe(env)
            for key in ("object", "robot0_eef_pos", "robot0_joint_pos", "robot0_gripper_qpos"):
                np.testing.assert_allclose(obs[key], g["next_obs"][key][-1], rtol=0, atol=1e-5, err_msg=key)


def test_episode_is_independent_of_env_history():
    from dtdata.sim.scripted import EXPERT, OPERATORS

    first = EpisodeSpec("lift", "mh", 0, 5, OPERATORS["okay_operator_1"], 60, 2, variant=0)
    second = EpisodeSpec("lift", "ph", 1, 5, EXPERT, 60, 2, variant=1)
    used = Recorder("lift")
    used.record(first)
    a = used.record(second)
    b = Recorder("lift").record(second)
    assert a.model_file == b.model_file
    for key in ("states", "actions", "rewards", "rewards_dense", "success"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key])


def test_same_seed_same_files_whatever_the_workers(tmp_path: Path):
    one = run(GenerateConfig(out_dir=tmp_path / "one", ph=1, mh=0, mg=1, seed=4))
    seen = []
    two = run(GenerateConfig(out_dir=tmp_path / "two", ph=1, mh=0, mg=1, seed=4, workers=2),
              progress=lambda src, done, total: seen.append((src, done, total)))
    assert set(one.files) == {"ph", "mg", "mg_dense"} == set(two.files)
    for key in one.files:
        assert differences(one.files[key], two.files[key]) == []
        assert one.files[key].read_bytes() == two.files[key].read_bytes()
    assert sorted(seen) == [("mg", 1, 1), ("ph", 1, 1)]
    rows = {r["source"]: r for r in one.rows}
    assert rows["ph"]["episodes"] == 1 and rows["ph"]["file"] == str(one.files["ph"])
    assert set(rows["mg"]) == {"source", "file", "episodes", "successes", "success_rate", "mean_length",
                               "steps", "seconds"}


@pytest.mark.parametrize(
    "kwargs, field, message",
    [
        ({"task": "square"}, "task", "no reliable scripted policy"),
        ({"task": "pour"}, "task", "unknown task"),
        ({"ph": -1}, "ph", "integer >= 0"),
        ({"ph": 0, "mh": 0, "mg": 0}, "ph", "at least one"),
        ({"mh": 7}, "mh", "multiple of 6"),
        ({"workers": 0}, "workers", ">= 1"),
    ],
)
def test_config_validation(tmp_path, kwargs, field, message):
    with pytest.raises(ConfigError, match=message) as err:
        GenerateConfig(out_dir=tmp_path, **kwargs)
    assert err.value.field == field
