"""Oracles that do not go through the code they check.

The cut-demo oracle: relabelling must step the unstored final state s_N from states[N-1] (restoring the
controller state a flattened state lacks). Cut every demo of a file by its last step and the cut demo's s_N
*is* recorded: the original's states[N-1]. Its reward and success then follow from robosuite alone
(`set_state_from_flattened` + forward + `reward()` / `_check_success()`), and relabelling the cut file must
reproduce them on its final step. `check_final_steps_against_cut_oracle` runs the whole check on any
robomimic file (generated, or made by robomimic's own scripts). Cut by one step, a demo that ends lifted
ends on a saturated dense reward, blind to an error in the arm's pose; cut half-way (`keep=half`), it ends
mid-reach, where the reward moves with every millimetre of the gripper.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np


def all_but_last(n: int) -> int:
    return n - 1


def half(n: int) -> int:
    return n // 2


def cut_last_step(src: Path, dst: Path, keep=all_but_last) -> Path:
    """A copy of the robomimic file `src` in which every demo (of at least two steps) keeps its first keep(n)
    of n steps (by default all but the last): each per-step dataset (actions, states, rewards, dones, obs/*,
    next_obs/*, ...) and `num_samples`."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as h5:
        total = 0
        for name in list(h5["data"]):
            demo = h5[f"data/{name}"]
            n = int(demo["actions"].shape[0])
            assert n >= 2, f"{src}: {name} has {n} step(s): nothing to cut"
            m = keep(n)
            assert 1 <= m < n, (name, n, m)
            paths: list[str] = []
            demo.visit(lambda p, d=demo, out=paths: out.append(p) if isinstance(d[p], h5py.Dataset) else None)
            for path in paths:
                data = demo[path][()]
                if data.shape[:1] == (n,):
                    attrs = dict(demo[path].attrs)
                    del demo[path]
                    demo[path] = data[:m]
                    demo[path].attrs.update(attrs)
            demo.attrs["num_samples"] = m
            total += m
        h5["data"].attrs["total"] = total
    return dst


def recorded_final_signals(src: Path, keep=all_but_last) -> dict[str, tuple[float, bool]]:
    """demo name -> (dense reward, success) of its recorded state states[keep(n)] (by default its last),
    straight from robosuite."""
    from dtdata.sim import env as sim

    out: dict[str, tuple[float, bool]] = {}
    with h5py.File(src, "r") as h5:
        args = json.loads(h5["data"].attrs["env_args"])
        args["env_kwargs"]["reward_shaping"] = True
        env = sim.make_env(args)
        for name in h5["data"]:
            demo = h5[f"data/{name}"]
            xml = demo.attrs["model_file"]
            env.reset_from_xml_string(env.edit_model_xml(xml if isinstance(xml, str) else xml.decode()))
            env.sim.reset()
            n = int(demo["states"].shape[0])
            env.sim.set_state_from_flattened(demo["states"][keep(n)])
            env.sim.forward()
            out[name] = (float(env.reward(None)), bool(env._check_success()))
        env.close()
    return out


def relabelled_steps(path: Path, work: Path) -> dict[str, dict[str, np.ndarray]]:
    """Convert one robomimic file into a fresh store under `work`, relabel it (dense, sparse) and return
    demo name -> {"dense": [N], "success": [N]} in step order."""
    from dtdata import schemas as S
    from dtdata.io.store import Store
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.relabel import RelabelConfig
    from dtdata.pipelines.relabel import run as relabel

    store_path = work / f"store_{path.stem}"
    convert(ConvertConfig((path,), store_path))
    relabel(RelabelConfig(store_path, rewards=("dense", "sparse")))
    store = Store.open(store_path)
    (task,) = store.manifest["tasks"]
    names = dict(store.episodes(task).select("episode", "demo").iter_rows())
    table = store.read_steps(task, [S.reward_column("dense"), S.SUCCESS])
    table = table.sort_by([("episode", "ascending"), ("step", "ascending")])
    ids = table["episode"].to_numpy()
    dense = table[S.reward_column("dense")].to_numpy()
    success = table[S.SUCCESS].to_numpy(zero_copy_only=False)
    return {names[e]: {"dense": dense[ids == e], "success": success[ids == e]} for e in np.unique(ids)}


def check_final_steps_against_cut_oracle(src: Path, work: Path, atol: float = 1e-9, keep=all_but_last,
                                         oracle_out: dict | None = None) -> dict[str, float]:
    """Relabel `src` cut to its first keep(n) steps: each demo's final transition must carry the reward and
    success robosuite gives its recorded next state, and every earlier transition what relabelling the whole
    file gives. Returns demo name -> |final dense error| (all within `atol`); `oracle_out`, if given, receives
    demo name -> the oracle's (dense, success)."""
    work.mkdir(parents=True, exist_ok=True)
    cut = cut_last_step(src, work / f"{src.stem}_cut.hdf5", keep)
    oracle = recorded_final_signals(src, keep)
    if oracle_out is not None:
        oracle_out.update(oracle)
    got = relabelled_steps(cut, work)
    whole = relabelled_steps(src, work)
    assert set(got) == set(oracle) == set(whole)
    errors: dict[str, float] = {}
    for name, (dense, success) in oracle.items():
        steps = got[name]
        n = len(steps["dense"])
        assert n == keep(len(whole[name]["dense"]))
        errors[name] = abs(float(steps["dense"][-1]) - dense)
        assert errors[name] <= atol, (src.name, name, "dense", float(steps["dense"][-1]), dense)
        assert bool(steps["success"][-1]) == success, (src.name, name, "success")
        np.testing.assert_array_equal(steps["dense"][:-1], whole[name]["dense"][: n - 1], err_msg=name)
        np.testing.assert_array_equal(steps["success"][:-1], whole[name]["success"][: n - 1], err_msg=name)
    return errors
