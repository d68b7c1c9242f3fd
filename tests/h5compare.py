"""Compare two HDF5 files completely: every group, dataset and attribute, bit for bit."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


def _attr_equal(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, np.generic):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    return a == b


def differences(path_a: Path, path_b: Path) -> list[str]:
    """Everything that differs between two files (empty when they hold the same data and attributes)."""
    diffs: list[str] = []
    with h5py.File(path_a, "r") as a, h5py.File(path_b, "r") as b:
        items_a: dict[str, h5py.HLObject] = {"/": a}
        items_b: dict[str, h5py.HLObject] = {"/": b}
        a.visititems(lambda k, v: items_a.__setitem__(k, v))
        b.visititems(lambda k, v: items_b.__setitem__(k, v))
        for key in sorted(set(items_a) ^ set(items_b)):
            diffs.append(f"{key}: only in {'first' if key in items_a else 'second'}")
        for key in sorted(set(items_a) & set(items_b)):
            x, y = items_a[key], items_b[key]
            if type(x) is not type(y):
                diffs.append(f"{key}: group vs dataset")
                continue
            if isinstance(x, h5py.Dataset):
                vx, vy = x[()], y[()]
                if x.dtype != y.dtype or x.shape != y.shape:
                    diffs.append(f"{key}: {x.dtype}{x.shape} vs {y.dtype}{y.shape}")
                elif np.asarray(vx).tobytes() != np.asarray(vy).tobytes():
                    diffs.append(f"{key}: values differ")
            ax, ay = dict(x.attrs), dict(y.attrs)
            for name in sorted(set(ax) ^ set(ay)):
                diffs.append(f"{key}.attrs[{name}]: only in {'first' if name in ax else 'second'}")
            for name in sorted(set(ax) & set(ay)):
                if not _attr_equal(ax[name], ay[name]):
                    diffs.append(f"{key}.attrs[{name}]: {ax[name]!r:.60} vs {ay[name]!r:.60}")
    return diffs
