"""`dtdata info`: what a store or a robomimic file holds, as plain data the CLI renders."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import InputError
from dtdata.io import robomimic as rm
from dtdata.io.manifest import SelectionRecord, selection_stale_reason
from dtdata.io.store import Store
from dtdata.pipelines.convert import detect_source


@dataclass(frozen=True)
class InfoConfig:
    path: Path


@dataclass(frozen=True)
class SourceInfo:
    task: str
    source: str
    files: list[str]
    episodes: int
    steps: int
    mean_length: float
    success_rate: float | None  # from recorded rewards (file) or the quality columns (store); None if unknown


@dataclass(frozen=True)
class InfoResult:
    path: Path
    kind: str  # "store" | "hdf5"
    sources: list[SourceInfo]
    columns: dict[str, S.ColumnSpec]  # task/column -> its dataset, dtype and per-step shape
    filter_keys: dict[str, int]  # mask name -> episodes
    rewards: dict[str, dict[str, Any]]  # task -> reward name -> parameters
    selections: dict[str, SelectionRecord] = field(default_factory=dict)  # task/name -> the selection
    env: dict[str, str] = field(default_factory=dict)  # task -> env_name
    stale: dict[str, str] = field(default_factory=dict)  # task/name of a stale selection -> why

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("stale")
        d["path"] = str(self.path)
        d["columns"] = {k: {"dataset": c.dataset, "dtype": c.dtype, "shape": list(c.shape)}
                        for k, c in self.columns.items()}
        d["selections"] = {k: {**sel.to_dict(), **({"stale": self.stale[k]} if k in self.stale else {})}
                           for k, sel in self.selections.items()}
        return d


def run(config: InfoConfig) -> InfoResult:
    path = Path(config.path)
    if path.is_dir():
        return _store_info(Store.open(path))
    if not path.exists():
        raise InputError("no such file or store", file=path)
    return _file_info(path)


def _file_info(path: Path) -> InfoResult:
    with rm.RobomimicReader(path) as reader:
        meta = reader.meta
        task = S.task_of(meta.env_args["env_name"])
        source = detect_source(path, meta) or "?"
        lengths, successes = [], []
        for name in meta.demo_names:
            f = reader.read_fields(name, ["actions", "rewards"])
            if "actions" not in f:
                raise InputError("missing dataset", file=path, episode=name, field="actions")
            lengths.append(len(f["actions"]))
            if "rewards" in f:
                successes.append(bool((f["rewards"] >= 1.0).any()))
        first = reader.describe_demo(meta.demo_names[0])
    columns = {f"{task}/{S.column_for_dataset(p)}": S.ColumnSpec(S.column_for_dataset(p), p, dt, tuple(shape[1:]))
               for p, (shape, dt) in sorted(first.items())}
    info = SourceInfo(
        task, source, [path.name], len(lengths), int(sum(lengths)), float(np.mean(lengths)),
        float(np.mean(successes)) if successes else None,
    )
    masks = {k: len(rm.mask_names(v)) for k, v in meta.masks.items()}
    return InfoResult(path, "hdf5", [info], columns, masks, {}, env={task: meta.env_args["env_name"]})


def _store_info(store: Store) -> InfoResult:
    sources: list[SourceInfo] = []
    columns: dict[str, S.ColumnSpec] = {}
    masks: dict[str, int] = {}
    rewards: dict[str, dict[str, Any]] = {}
    selections: dict[str, SelectionRecord] = {}
    stale: dict[str, str] = {}
    env: dict[str, str] = {}
    for task in store.tasks:
        meta = store.meta(task)
        env[task] = meta.env_name
        eps = store.episodes(task)
        for src in S.by_tier(eps["source"].unique().to_list()):
            sub = eps.filter(source=src)
            succ = float(sub["success"].mean()) if "success" in sub.columns else None
            files = [f.name for f in meta.files([src])]
            sources.append(
                SourceInfo(task, src, files, sub.height, int(sub["length"].sum()), float(sub["length"].mean()), succ)
            )
        columns.update({f"{task}/{col}": spec for col, spec in meta.columns.items()})
        for keys in eps["filter_keys"].to_list():
            for k in keys:
                masks[k] = masks.get(k, 0) + 1
        rewards[task] = meta.rewards
        for name, sel in meta.selections.items():
            selections[f"{task}/{name}"] = sel
            if why := selection_stale_reason(meta, name):
                stale[f"{task}/{name}"] = why
    return InfoResult(store.path, "store", sources, columns, dict(sorted(masks.items())), rewards, selections, env,
                      stale)
