"""Patched models equal full compiles, field by field; patching declines what it cannot do exactly."""

from __future__ import annotations

import h5py
import numpy as np
import pytest


def _xmls(path, n=5):
    with h5py.File(path, "r") as h5:
        names = sorted(h5["data"])[:n]
        return [h5[f"data/{d}"].attrs["model_file"] for d in names]


def _arrays(model):
    return {f: getattr(model, f) for f in dir(model)
            if not f.startswith("_") and isinstance(getattr(model, f, None), np.ndarray)}


@pytest.fixture(scope="module")
def lift_xmls(generated):
    from dtdata.sim import env as E

    env = E.make_env(E.default_env_args("lift", reward_shaping=True))
    return [E.edit_model_xml(env, x) for x in _xmls(generated["mg"]) + _xmls(generated["ph"], 2)]


def test_patched_model_equals_full_compile(lift_xmls):
    import mujoco

    from dtdata.sim.models import ModelPatcher

    assert len(set(lift_xmls)) > 3  # Lift demos differ in their cube
    live = mujoco.MjModel.from_xml_string(lift_xmls[0])
    patcher = ModelPatcher(lift_xmls[0], live)
    for xml in [*lift_xmls[1:], lift_xmls[0], lift_xmls[2]]:  # and back: earlier patches are undone
        assert patcher.patch(xml)
        full = mujoco.MjModel.from_xml_string(xml)
        want, got = _arrays(full), _arrays(live)
        assert want.keys() == got.keys()
        for name in want:
            assert np.array_equal(want[name], got[name], equal_nan=True), name
        for key in ("extent", "meaninertia", "meanmass", "meansize"):
            assert getattr(full.stat, key) == getattr(live.stat, key)


def test_patch_declines_other_meshes_and_structures(lift_xmls):
    import mujoco

    from dtdata.sim.models import ModelPatcher

    live = mujoco.MjModel.from_xml_string(lift_xmls[0])
    patcher = ModelPatcher(lift_xmls[0], live)
    before = live.geom_size.copy()
    scaled = lift_xmls[1].replace('<mesh name="robot0_link1"', '<mesh scale="1.01 1 1" name="robot0_link1"', 1)
    assert scaled != lift_xmls[1]
    assert not patcher.patch(scaled)
    renamed = lift_xmls[1].replace('name="cube_g0"', 'name="cube_other"', 1)
    assert not patcher.patch(renamed)
    assert np.array_equal(live.geom_size, before)  # a declined patch leaves the live model alone
