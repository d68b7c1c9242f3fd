"""The fast success/reward path equals robosuite's own reward() and _check_success(), bit for bit, on every state
of generated and robomimic-processed Lift files; replay with it gives the same signals and fidelity as without."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from dtdata.sim import env as E
from dtdata.sim import fast_signals as FS
from dtdata.sim.replay import FIDELITY_KEYS, EpisodeInput, Replayer


@pytest.fixture(scope="module")
def processed(generated, tmp_path_factory) -> Path:
    """robomimic's own dataset_states_to_obs.py --shaped --done_mode 2 of the generated MG file."""
    out = tmp_path_factory.mktemp("robomimic") / "mg.hdf5"
    shutil.copyfile(generated["mg"], out)
    subprocess.run([sys.executable, "-m", "tests.robomimic_oracle", "dataset_states_to_obs", "--dataset", str(out),
                    "--output_name", "processed.hdf5", "--done_mode", "2", "--shaped"],
                   check=True, capture_output=True)
    return out.parent / "processed.hdf5"


def _episodes(path: Path) -> tuple[dict, list[EpisodeInput]]:
    with h5py.File(path, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        eps = []
        for i, name in enumerate(sorted(f["data"], key=lambda n: int(n.split("_")[1]))):
            g = f["data"][name]
            obs = {k: g["obs"][k][()] for k in FIDELITY_KEYS if "obs" in g and k in g["obs"]}
            eps.append(EpisodeInput(i, g.attrs["model_file"], g["states"][()], g["actions"][()], obs,
                                    g["rewards"][()] if "rewards" in g else None))
    return env_args, eps


def _assert_same_observations(got: dict, want: dict, where: tuple) -> None:
    """A fast path's observations against observe_fidelity's: both modes, every fidelity key, dtype and bits."""
    assert got.keys() == want.keys() == set(E.OBS_MODES)
    for mode in want:
        assert got[mode].keys() == want[mode].keys() == set(FIDELITY_KEYS)
        for key in want[mode]:
            assert got[mode][key].dtype == want[mode][key].dtype
            assert np.array_equal(got[mode][key], want[mode][key]), (*where, mode, key)


@pytest.fixture(scope="module")
def replayers(generated):
    env_args, _ = _episodes(generated["mg"])
    signals = frozenset({"success", "dense"})
    return {fast: Replayer(env_args, "lift", signals, fast=fast) for fast in (True, False)}


@pytest.mark.parametrize("kind", ["ph", "mg", "processed"])
def test_lift_fast_signals_equal_robosuite_on_every_state(kind, generated, processed, replayers):
    path = processed if kind == "processed" else generated[kind]
    _, eps = _episodes(path)
    rep = replayers[False]
    env = rep.env
    checked = lifted = grasped = 0
    for ep in eps:
        rep.load_model(ep.model_xml)
        fast = FS.build(env, "Lift")
        assert fast is not None
        for state in ep.states:
            FS.light_forward(env, state)  # what replay computes per state (over the previous state's data)
            got = fast(True)
            E.set_state(env, state)  # robosuite's definition, on a fully forwarded state
            shaping = env.reward_shaping
            env.reward_shaping = True
            want = (bool(env._check_success()), float(env.reward(None)))
            env.reward_shaping = shaping
            assert got == want
            assert fast(True) == want
            assert fast(False) == (want[0], None)
            checked += 1
            lifted += want[0]
            grasped += bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.cube))
    assert checked == sum(len(ep.states) for ep in eps) > 0
    if kind == "ph":  # the scripted expert grasps and lifts: both reward branches and the grasp bonus ran
        assert lifted > 0 and grasped > lifted


@pytest.mark.parametrize("kind", ["mg", "processed"])
def test_replay_with_fast_path_equals_robosuite_path(kind, generated, processed, replayers):
    path = processed if kind == "processed" else generated[kind]
    _, eps = _episodes(path)
    for ep in eps:
        a, b = replayers[True].replay(ep), replayers[False].replay(ep)
        assert a.signals.keys() == b.signals.keys() == {"success", "dense"}
        for name in a.signals:
            assert np.array_equal(a.signals[name], b.signals[name]), (kind, ep.episode, name)
        assert a.fidelity == b.fidelity, (kind, ep.episode)
        if ep.recorded_obs:
            assert a.fidelity.obs_mode != "diverged"


def test_task_without_fast_path_reads_robosuite(generated, replayers):
    _, eps = _episodes(generated["ph"])
    for rep in replayers.values():
        rep.load_model(eps[0].model_xml)
    assert FS.build(replayers[True].env, "NutAssemblySquare") is None
    assert {"Lift", "PickPlaceCan"} <= FS.FAST_SIGNALS.keys()
    assert replayers[True]._fast is not None and replayers[False]._fast is None


@pytest.mark.parametrize("kind", ["ph", "processed"])
def test_lift_fast_observations_equal_robosuite_on_every_state(kind, generated, processed, replayers):
    path = processed if kind == "processed" else generated[kind]
    _, eps = _episodes(path)
    rep = replayers[False]
    env = rep.env
    checked = 0
    for ep in eps:
        rep.load_model(ep.model_xml)
        fast = FS.build(env, "Lift")
        assert fast.observe is not None
        E.prime_observations(env)
        for state in ep.states:
            FS.light_forward(env, state)
            got = fast.observe()
            E.set_state(env, state)
            want = E.observe_fidelity(env)
            _assert_same_observations(got, want, (kind, ep.episode))
            checked += 1
    assert checked == sum(len(ep.states) for ep in eps) > 0


@pytest.fixture(scope="module")
def can_replayers(can_generated):
    env_args, _ = _episodes(can_generated["files"]["ph"])
    signals = frozenset({"success", "dense"})
    return {fast: Replayer(env_args, "can", signals, fast=fast) for fast in (True, False)}


@pytest.mark.parametrize("kind", ["ph", "mg"])
def test_can_fast_signals_equal_robosuite_on_every_state(kind, can_generated, can_replayers):
    """PickPlaceCan's success and shaped reward (all four objects, staged reach / grasp / lift / hover) from
    cached ids after kinematics and collision only, against robosuite's on a fully forwarded state."""
    _, eps = _episodes(can_generated["files"][kind])
    rep = can_replayers[False]
    env = rep.env
    checked, stages = 0, {"success": 0, "grasp": 0, "lift": 0}
    for ep in eps:
        rep.load_model(ep.model_xml)
        fast = FS.build(env, "PickPlaceCan")
        assert fast is not None and fast.observe is not None
        for state in ep.states:
            FS.light_forward(env, state)
            got = fast(True)
            E.set_state(env, state)
            shaping = env.reward_shaping
            env.reward_shaping = True
            want = (bool(env._check_success()), float(env.reward(None)))
            staged = env.staged_rewards()
            env.reward_shaping = shaping
            assert got == want, (kind, ep.episode, checked)
            assert fast(False) == (want[0], None) and fast.success() == want[0]
            stages["success"] += want[0]
            stages["grasp"] += staged[1] > 0
            stages["lift"] += staged[2] > 0
            checked += 1
    assert checked == sum(len(ep.states) for ep in eps) > 0
    if kind == "ph":  # the scripted expert grasps, lifts and places: every branch of the staged reward ran
        assert all(n > 0 for n in stages.values()), stages


def test_can_replay_with_fast_path_equals_robosuite_path(can_generated, can_replayers):
    _, eps = _episodes(can_generated["files"]["mg"])
    for ep in eps:
        a, b = can_replayers[True].replay(ep), can_replayers[False].replay(ep)
        assert can_replayers[True]._fast is not None and can_replayers[False]._fast is None
        assert a.signals.keys() == b.signals.keys() == {"success", "dense"}
        for name in a.signals:
            assert np.array_equal(a.signals[name], b.signals[name]), (ep.episode, name)
        assert a.fidelity == b.fidelity, ep.episode


@pytest.mark.parametrize("kind", ["ph", "mg"])
def test_can_fast_observations_equal_robosuite_on_every_state(kind, can_generated, can_replayers):
    """Both semantics, robomimic's single pass (the object-to-eef values read the can pose the observation
    cache holds from the state before) and fresh, and the cache each leaves behind, bit for bit."""
    _, eps = _episodes(can_generated["files"][kind])
    rep = can_replayers[False]
    env = rep.env
    checked = stale = 0
    for ep in eps:
        rep.load_model(ep.model_xml)
        fast = FS.build(env, "PickPlaceCan")
        assert fast.observe is not None
        E.prime_observations(env)
        for state in ep.states:
            before = E.observation_cache(env)
            FS.light_forward(env, state)
            got = fast.observe()
            after_fast = E.observation_cache(env)
            E.restore_observation_cache(env, before)
            E.set_state(env, state)
            want = E.observe_fidelity(env)
            assert after_fast.keys() == env._obs_cache.keys()
            for key, value in env._obs_cache.items():
                assert np.array_equal(after_fast[key], value), (kind, ep.episode, checked, key)
            _assert_same_observations(got, want, (kind, ep.episode))
            stale += not np.array_equal(want["robomimic"]["object"], want["fresh"]["object"])
            checked += 1
    assert checked == sum(len(ep.states) for ep in eps) > 0
    assert stale > 0  # the two semantics differ on these states: both were checked
