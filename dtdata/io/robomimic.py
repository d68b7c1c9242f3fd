"""The robomimic HDF5 layout: reading, writing and checking it. The only module that imports h5py.

A robomimic file is `data/` (attrs `total`, `env_args`) holding `demo_<i>` groups (attrs `num_samples`,
`model_file`, optional `ep_meta`; datasets `actions`, `states`, `rewards`, `dones`, `obs/<key>`,
`next_obs/<key>`, and whatever else a release added) plus `mask/` name arrays. Everything is read as it is,
so that it can be written back bit for bit.
"""

from __future__ import annotations

import base64
import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dtdata.errors import InputError
from dtdata.io.atomic import partial_path

REQUIRED_DEMO_DATASETS = ("actions",)


@dataclass
class Demo:
    """One demonstration: its attributes and datasets, by path relative to the demo group."""

    name: str
    attrs: dict[str, Any]
    datasets: dict[str, np.ndarray]
    dataset_attrs: dict[str, dict[str, Any]] = field(default_factory=dict)
    group_attrs: dict[str, dict[str, Any]] = field(default_factory=dict)  # sub-groups such as "obs"

    @property
    def length(self) -> int:
        return int(self.datasets["actions"].shape[0])


@dataclass
class FileMeta:
    """Everything in a robomimic file that is not a demo."""

    root_attrs: dict[str, Any]
    data_attrs: dict[str, Any]
    masks: dict[str, np.ndarray]  # name -> array of byte strings, as stored
    demo_names: list[str]
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # other top-level datasets, by path
    extra_attrs: dict[str, dict[str, Any]] = field(default_factory=dict)  # attrs of those and of mask/*

    @property
    def env_args(self) -> dict[str, Any]:
        raw = self.data_attrs.get("env_args")
        if isinstance(raw, bytes | np.bytes_):
            raw = bytes(raw).decode()
        return json.loads(raw) if raw is not None else {}


def demo_sort_key(name: str) -> tuple[int, str]:
    """demo_2 before demo_10, as robomimic orders them."""
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


class RobomimicReader:
    """Opens a robomimic file, checks its top-level layout, and yields demos one at a time."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("no such file", file=self.path)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            detail = str(exc).split("(", 1)[-1].rstrip(")") if "(" in str(exc) else str(exc)
            raise InputError(f"not a readable HDF5 file ({detail})", file=self.path) from exc
        self.meta = self._read_meta()

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> RobomimicReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read_meta(self) -> FileMeta:
        h5 = self._h5
        if "data" not in h5 or not isinstance(h5["data"], h5py.Group):
            raise InputError("missing group", file=self.path, field="data")
        data = h5["data"]
        if "env_args" not in data.attrs:
            raise InputError("missing attribute", file=self.path, field="data.attrs[env_args]")
        meta = FileMeta(
            root_attrs=dict(h5.attrs),
            data_attrs=dict(data.attrs),
            masks={},
            demo_names=sorted((k for k in data if isinstance(data[k], h5py.Group)), key=demo_sort_key),
        )
        try:
            env_args = meta.env_args
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"not valid JSON ({exc})", file=self.path, field="data.attrs[env_args]") from exc
        if not isinstance(env_args, dict) or "env_name" not in env_args:
            raise InputError("has no env_name", file=self.path, field="data.attrs[env_args]")
        for name, obj in data.items():
            if isinstance(obj, h5py.Dataset):
                meta.extra[f"data/{name}"] = obj[()]
                meta.extra_attrs[f"data/{name}"] = dict(obj.attrs)
        if "mask" in h5:
            for name, obj in h5["mask"].items():
                meta.masks[name] = obj[()]
                if obj.attrs:
                    meta.extra_attrs[f"mask/{name}"] = dict(obj.attrs)
            if h5["mask"].attrs:
                meta.extra_attrs["mask"] = dict(h5["mask"].attrs)
        for name, obj in h5.items():
            if name not in ("data", "mask"):
                if not isinstance(obj, h5py.Dataset):
                    raise InputError("unexpected top-level group", file=self.path, field=name)
                meta.extra[name] = obj[()]
                meta.extra_attrs[name] = dict(obj.attrs)
        if not meta.demo_names:
            raise InputError("holds no demos", file=self.path, field="data")
        demo_set = set(meta.demo_names)
        for mask, names in meta.masks.items():
            for raw in np.atleast_1d(names):
                name = raw.decode() if isinstance(raw, bytes | np.bytes_) else str(raw)
                if name not in demo_set:
                    raise InputError(f"names unknown demo {name!r}", file=self.path, field=f"mask/{mask}")
        return meta

    def read_demo(self, name: str) -> Demo:
        """One demo, checked: InputError on the first problem that makes it unusable."""
        demo = self.read_demo_unchecked(name)
        check_demo(demo, self.path)
        return demo

    def read_demo_unchecked(self, name: str) -> Demo:
        grp = self._h5["data"][name]
        demo = Demo(name=name, attrs=dict(grp.attrs), datasets={})
        try:
            paths: list[bytes] = []
            h5py.h5o.visit(grp.id, paths.append)  # what visititems visits, in its order, without its objects
            for raw in paths:
                path = raw.decode()
                oid = h5py.h5o.open(grp.id, raw)
                n_attrs = h5py.h5o.get_info(oid).num_attrs
                if isinstance(oid, h5py.h5d.DatasetID):
                    try:
                        demo.datasets[path] = _read_dataset(oid)
                    except OSError as exc:
                        raise InputError(f"unreadable ({exc})", file=self.path, episode=name, field=path) from exc
                    if n_attrs:
                        demo.dataset_attrs[path] = dict(h5py.Dataset(oid).attrs)
                elif isinstance(oid, h5py.h5g.GroupID) and (n_attrs or oid.get_num_objs() == 0):
                    demo.group_attrs[path] = dict(h5py.Group(oid).attrs)
        except OSError as exc:
            raise InputError(f"unreadable ({exc})", file=self.path, episode=name) from exc
        return demo

    def describe_demo(self, name: str) -> dict[str, tuple[tuple[int, ...], str]]:
        """Dataset path -> (shape, dtype) of one demo, without reading its data."""
        out: dict[str, tuple[tuple[int, ...], str]] = {}

        def visit(path: str, obj: h5py.HLObject) -> None:
            if isinstance(obj, h5py.Dataset):
                out[path] = (tuple(obj.shape), obj.dtype.str)

        self._h5["data"][name].visititems(visit)
        return out

    def read_fields(self, name: str, paths: Iterable[str]) -> dict[str, np.ndarray]:
        """Some datasets of one demo (those present), read in full; cheaper than read_demo for summaries."""
        grp = self._h5["data"][name]
        try:
            return {p: grp[p][()] for p in paths if p in grp}
        except OSError as exc:
            raise InputError(f"unreadable ({exc})", file=self.path, episode=name) from exc

    def demo_attrs(self, name: str) -> dict[str, Any]:
        return dict(self._h5["data"][name].attrs)

    def iter_demos(self) -> Iterator[Demo]:
        for name in self.meta.demo_names:
            yield self.read_demo(name)


def _read_dataset(oid: h5py.h5d.DatasetID) -> np.ndarray:
    """A whole dataset, as `dataset[()]` reads it; numbers straight into a fresh array (h5py's high-level
    read costs about as much again per dataset, and a demo has dozens), anything else through h5py."""
    dtype = oid.dtype
    if dtype.kind not in "biuf" or dtype.metadata or oid.get_space().get_simple_extent_type() != h5py.h5s.SIMPLE:
        return h5py.Dataset(oid)[()]
    arr = np.empty(oid.shape, dtype=dtype)
    if arr.size:
        oid.read(h5py.h5s.ALL, h5py.h5s.ALL, arr)
    return arr


def check_demo(demo: Demo, path: Path | str) -> None:
    """Raise InputError on the first structural problem: the ones that make a demo unusable."""
    problems = demo_problems(demo)
    if problems:
        field_name, message = problems[0]
        raise InputError(message, file=path, episode=demo.name, field=field_name)


def demo_problems(demo: Demo) -> list[tuple[str, str]]:
    """Every problem of one demo, as (field, message)."""
    out: list[tuple[str, str]] = []
    for req in REQUIRED_DEMO_DATASETS:
        if req not in demo.datasets:
            out.append((req, "missing dataset"))
    if out:
        return out
    actions = demo.datasets["actions"]
    n = actions.shape[0] if actions.ndim else 0
    if actions.ndim != 2 or n == 0:
        return [("actions", f"empty demo or wrong shape {actions.shape}, expected (N, action_dim)")]
    if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != n:
        out.append(("attrs[num_samples]", f"is {int(demo.attrs['num_samples'])} but actions has {n} rows"))
    for path, arr in demo.datasets.items():
        if arr.ndim == 0 or arr.shape[0] != n:
            out.append((path, f"length mismatch: {arr.shape[0] if arr.ndim else 0} rows, actions has {n}"))
            continue
        if arr.dtype.kind not in "fiub":
            out.append((path, f"unsupported dtype {arr.dtype}"))
            continue
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int(np.argwhere(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0, 0])
            out.append((path, f"contains NaN or inf (first at step {bad})"))
    if "states" in demo.datasets and demo.datasets["states"].ndim != 2:
        out.append(("states", f"wrong shape {demo.datasets['states'].shape}, expected (N, 1+nq+nv)"))
    if actions.dtype.kind == "f" and np.isfinite(actions).all() and np.abs(actions).max() > 1.0 + 1e-6:
        out.append(("actions", f"outside [-1, 1] (max |a| = {np.abs(actions).max():.3g})"))
    for key in ("rewards", "dones"):
        if key in demo.datasets and demo.datasets[key].ndim != 1:
            out.append((key, f"wrong shape {demo.datasets[key].shape}, expected (N,)"))
    return out


def write_file(path: str | Path, meta: FileMeta, demos: Iterable[Demo], *, compression: str | None = None) -> Path:
    """Write a robomimic file, staged beside `path` and renamed into place when complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    try:
        with h5py.File(tmp, "w") as h5:
            _set_attrs(h5, meta.root_attrs)
            data = h5.create_group("data")
            written = 0
            for demo in demos:
                grp = data.create_group(demo.name)
                for sub, attrs in demo.group_attrs.items():
                    _set_attrs(grp.require_group(sub), attrs)
                for ds_path, arr in demo.datasets.items():
                    ds = grp.create_dataset(ds_path, data=arr, compression=compression if arr.ndim else None)
                    _set_attrs(ds, demo.dataset_attrs.get(ds_path, {}))
                _set_attrs(grp, demo.attrs)
                written += 1
            _set_attrs(data, meta.data_attrs)
            if meta.masks or "mask" in meta.extra_attrs:
                mask = h5.create_group("mask")
                _set_attrs(mask, meta.extra_attrs.get("mask", {}))
                for name, arr in meta.masks.items():
                    ds = mask.create_dataset(name, data=arr)
                    _set_attrs(ds, meta.extra_attrs.get(f"mask/{name}", {}))
            for ds_path, arr in meta.extra.items():
                ds = h5.create_dataset(ds_path, data=arr)
                _set_attrs(ds, meta.extra_attrs.get(ds_path, {}))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _set_attrs(obj: h5py.HLObject, attrs: dict[str, Any]) -> None:
    for key, value in attrs.items():
        obj.attrs[key] = value


# --- lossless attribute encoding (for storing HDF5 attributes as JSON in the Parquet store) ---


def encode_attr(value: Any) -> dict[str, Any]:
    """An HDF5 attribute value as a JSON-able dict that decode_attr turns back into the same value and type."""
    if isinstance(value, str):
        return {"t": "str", "v": value}
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "O":
            return {"t": "strarray", "shape": list(value.shape), "v": [str(x) for x in value.ravel()]}
        return {
            "t": "array",
            "dtype": value.dtype.str,
            "shape": list(value.shape),
            "v": base64.b64encode(np.ascontiguousarray(value).tobytes()).decode(),
        }
    if isinstance(value, np.generic):
        return {"t": "scalar", "dtype": value.dtype.str, "v": base64.b64encode(value.tobytes()).decode()}
    if isinstance(value, bytes):
        return {"t": "pybytes", "v": base64.b64encode(value).decode()}
    if isinstance(value, bool | int | float):
        return {"t": type(value).__name__, "v": value}
    raise TypeError(f"cannot encode attribute of type {type(value).__name__}")


def decode_attr(enc: dict[str, Any]) -> Any:
    t = enc["t"]
    if t == "str":
        return enc["v"]
    if t == "strarray":
        return np.array(enc["v"], dtype=h5py.string_dtype()).reshape(enc["shape"])
    if t == "array":
        return np.frombuffer(base64.b64decode(enc["v"]), dtype=np.dtype(enc["dtype"])).reshape(enc["shape"]).copy()
    if t == "scalar":
        return np.frombuffer(base64.b64decode(enc["v"]), dtype=np.dtype(enc["dtype"]))[0]
    if t == "pybytes":
        return base64.b64decode(enc["v"])
    return {"bool": bool, "int": int, "float": float}[t](enc["v"])


def encode_attrs(attrs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {k: encode_attr(v) for k, v in attrs.items()}


def decode_attrs(enc: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {k: decode_attr(v) for k, v in enc.items()}


def mask_names(arr: np.ndarray) -> list[str]:
    return [x.decode() if isinstance(x, bytes | np.bytes_) else str(x) for x in np.atleast_1d(arr)]


def make_mask(names: Iterable[str]) -> np.ndarray:
    """A mask array as robomimic writes it: fixed-width byte strings."""
    return np.array([n.encode() for n in names], dtype="S")
