"""States-only robomimic files, as robomimic's conversion script (convert_robosuite.py) leaves them, made from
any robomimic file by keeping only each demo's states, actions and model_file."""

from __future__ import annotations

from pathlib import Path

import h5py


def states_only(src: Path, dst: Path, *, demos: int | None = None, steps: int | None = None) -> Path:
    """A copy of robomimic file `src` as convert_robosuite.py leaves one: per demo only states, actions and
    model_file (the first `demos` demos, each cut to its first `steps` states), no masks."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        names = sorted(f["data"], key=lambda d: int(d.split("_")[1]))[:demos]
        data = g.create_group("data")
        total = 0
        for name in names:
            states, actions = f["data"][name]["states"][:steps], f["data"][name]["actions"][:steps]
            grp = data.create_group(name)
            grp.create_dataset("states", data=states)
            grp.create_dataset("actions", data=actions)
            grp.attrs["model_file"] = f["data"][name].attrs["model_file"]
            grp.attrs["num_samples"] = len(actions)
            total += len(actions)
        data.attrs["env_args"] = f["data"].attrs["env_args"]
        data.attrs["total"] = total
    return dst
