"""`dtdata validate`: check a robomimic file or a store and list every problem found, not just the first."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import DtdataError, InputError
from dtdata.io import robomimic as rm
from dtdata.io.manifest import FileEntry
from dtdata.io.store import Store


@dataclass(frozen=True)
class ValidateConfig:
    path: Path


@dataclass(frozen=True)
class Problem:
    file: str
    episode: str | None
    field: str | None
    message: str

    def __str__(self) -> str:
        return ": ".join(str(p) for p in (self.file, self.episode, self.field, self.message) if p)


@dataclass(frozen=True)
class ValidateResult:
    path: Path
    kind: str
    episodes: int
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def run(config: ValidateConfig) -> ValidateResult:
    path = Path(config.path)
    if path.is_dir():
        return _validate_store(path)
    return _validate_file(path)


def _validate_file(path: Path) -> ValidateResult:
    problems: list[Problem] = []
    try:
        reader = rm.RobomimicReader(path)
    except DtdataError as exc:
        return ValidateResult(path, "hdf5", 0, [Problem(str(path), _s(exc.episode), exc.field, exc.message)])
    with reader:
        meta = reader.meta
        first_shapes: dict[str, tuple[tuple[int, ...], str]] | None = None
        for name in meta.demo_names:
            try:
                demo = reader.read_demo_unchecked(name)
            except InputError as exc:
                problems.append(Problem(str(path), name, exc.field, exc.message))
                continue
            problems += [Problem(str(path), name, f, m) for f, m in rm.demo_problems(demo)]
            shapes = {p: (a.shape[1:], a.dtype.str) for p, a in demo.datasets.items()}
            if first_shapes is None:
                first_shapes = shapes
                continue
            for p in sorted(set(first_shapes) | set(shapes)):
                if p not in shapes:
                    problems.append(Problem(str(path), name, p, f"missing dataset (present in {meta.demo_names[0]})"))
                elif p not in first_shapes:
                    problems.append(Problem(str(path), name, p, f"dataset not in {meta.demo_names[0]}"))
                elif shapes[p] != first_shapes[p]:
                    problems.append(
                        Problem(str(path), name, p, f"shape/dtype {shapes[p]} differs from {meta.demo_names[0]} {first_shapes[p]}")
                    )
        total = meta.data_attrs.get("total")
        lengths = [int(reader.demo_attrs(n).get("num_samples", -1)) for n in meta.demo_names]
        if total is not None and int(total) != sum(lengths):
            problems.append(Problem(str(path), None, "data.attrs[total]", f"is {int(total)}, demos sum to {sum(lengths)}"))
        for mask, arr in meta.masks.items():
            if arr.dtype.kind not in "SOU":
                problems.append(Problem(str(path), None, f"mask/{mask}", f"dtype {arr.dtype} is not a string array"))
    return ValidateResult(path, "hdf5", len(meta.demo_names), problems)


def _validate_store(path: Path) -> ValidateResult:
    try:
        store = Store.open(path)
    except DtdataError as exc:
        return ValidateResult(path, "store", 0, [Problem(str(exc.file or path), None, exc.field, exc.message)])
    problems: list[Problem] = []
    n_eps = 0
    for task in store.tasks:
        ep_path = store.path / task / S.EPISODES_FILE
        if not ep_path.exists():
            problems.append(Problem(str(ep_path), None, None, "missing episodes table"))
            continue
        eps = store.episodes(task)
        n_eps += eps.height
        if eps["episode"].n_unique() != eps.height:
            problems.append(Problem(str(ep_path), None, "episode", "episode ids are not unique"))
        lengths = dict(zip(eps["episode"].to_list(), eps["length"].to_list(), strict=True))
        schema = store.steps_schema(task)
        for entry in store.meta(task).files():
            part = store.path / entry.part
            if not part.exists():
                problems.append(Problem(str(part), None, None, f"missing steps part of {entry.name}"))
                continue
            pf = pq.ParquetFile(part)
            for name in schema.names:
                if name in pf.schema_arrow.names and pf.schema_arrow.field(name).type != schema.field(name).type:
                    problems.append(Problem(str(part), None, name, f"type {pf.schema_arrow.field(name).type} != {schema.field(name).type}"))
            t = pq.read_table(part, columns=[S.EPISODE, S.STEP])
            problems += _frames_problems(store, entry, t)
            ids, steps = t[S.EPISODE].to_numpy(), t[S.STEP].to_numpy()
            uniq, first, counts = np.unique(ids, return_index=True, return_counts=True)
            for ep, lo, c in zip(uniq, first, counts, strict=True):
                want = lengths.get(int(ep))
                if want is None:
                    problems.append(Problem(str(part), str(ep), S.EPISODE, "not in the episodes table"))
                elif c != want or not np.array_equal(steps[lo : lo + c], np.arange(c)):
                    problems.append(Problem(str(part), str(ep), S.STEP, f"{c} rows, steps not 0..{want - 1}"))
    return ValidateResult(path, "store", n_eps, problems)


def _frames_problems(store: Store, entry: FileEntry, keys) -> list[Problem]:
    """A file's frames part must exist and hold the same rows as its steps part, in the same order."""
    if not entry.frames_part:
        return []
    path = store.path / entry.frames_part
    if not path.exists():
        return [Problem(str(path), None, None, f"missing frames part of {entry.name}")]
    missing = [c for c in entry.frames_columns if c not in pq.read_schema(path).names]
    if missing:
        return [Problem(str(path), None, missing[0], "column missing from the frames part")]
    frames = pq.read_table(path, columns=[S.EPISODE, S.STEP])
    if not (frames[S.EPISODE].equals(keys[S.EPISODE]) and frames[S.STEP].equals(keys[S.STEP])):
        return [Problem(str(path), None, S.EPISODE, "rows differ from its steps part (episode, step)")]
    return []


def _s(x: object) -> str | None:
    return None if x is None else str(x)
