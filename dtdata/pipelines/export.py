"""`dtdata export --format robomimic`: a converted file written back as it was, every dataset and attribute.
`--format lerobot`: chosen episodes as a LeRobot v3.0 dataset (pipelines/export_lerobot.py).
`--format minari`: chosen episodes as a Minari dataset (pipelines/export_minari.py)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io import robomimic as rm
from dtdata.io.manifest import FileEntry
from dtdata.io.store import Store, column_to_numpy, episode_runs

FORMATS = ("robomimic", "lerobot", "minari")


@dataclass(frozen=True)
class ExportConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
    out: Path | None = None
    source: str | None = None
    file: str | None = None
    task: str | None = None
    format: str = "robomimic"
    force: bool = False
    # --format lerobot only
    select: str | None = None
    where: str | None = None
    reward: str | None = None  # a relabelled reward's name; None: the recorded rewards
    state_keys: tuple[str, ...] | None = None  # low-dim obs keys of observation.state; None: robomimic's defaults
    fps: int = 20
    task_text: str | None = None  # the episodes' task text; None: the env name
    video: bool = False  # --format lerobot: cameras as video features (AV1 mp4) rather than PNG images
    dataset_id: str | None = None  # --format minari only; None: dtdata/<task>/<reward>-v0

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        lerobot_only = {"--state-keys": self.state_keys, "--task-text": self.task_text, "--video": self.video or None}
        if self.format == "minari":  # --select, --where and --reward choose episodes and rewards there too
            if self.where is not None and not self.where.strip():
                raise ConfigError("--where is empty")
        else:
            if self.dataset_id is not None:
                raise ConfigError("--dataset-id applies to --format minari only")
            lerobot_only = {"--select": self.select, "--where": self.where, "--reward": self.reward, **lerobot_only}
        given = [k for k, v in lerobot_only.items() if v is not None]
        if self.format != "lerobot" and given:
            raise ConfigError(f"{given[0]} applies to --format lerobot only")
        if self.format == "lerobot":
            if self.out is None:
                raise ConfigError("--format lerobot needs --out DIR")
            if self.fps <= 0:
                raise ConfigError(f"--fps must be positive, got {self.fps}")
            if self.where is not None and not self.where.strip():
                raise ConfigError("--where is empty")
            if self.state_keys is not None and (not self.state_keys or not all(self.state_keys)):
                raise ConfigError("--state-keys is empty or holds an empty key")
        if self.source is not None and self.source not in S.SOURCES:
            raise ConfigError(f"--source must be one of {', '.join(S.SOURCES)}, got {self.source!r}")


@dataclass(frozen=True)
class ExportResult:
    path: Path
    source_file: str
    episodes: int
    steps: int


def pick_file(store: Store, task: str | None, source: str | None, name: str | None) -> tuple[str, FileEntry]:
    """The (task, file entry) that an export names, with a clear error when the choice is ambiguous."""
    tasks = [task] if task else store.tasks
    entries = [(t, f) for t in tasks for f in store.meta(t).files()]
    if name is not None:
        entries = [(t, f) for t, f in entries if f.name == name]
    if source is not None:
        entries = [(t, f) for t, f in entries if f.source == source]
    if not entries:
        raise StoreError("holds no file that matches (see `dtdata info`)", file=store.path)
    if len(entries) > 1:
        names = ", ".join(f"{t}/{f.name}" for t, f in entries)
        raise ConfigError(f"several files match ({names}); choose one with --file, --source or --task")
    return entries[0]


def run(config: ExportConfig):
    """An ExportResult (robomimic), export_lerobot.LeRobotResult (lerobot) or export_minari.MinariResult."""
    if config.format == "minari":
        from dtdata.pipelines import export_minari

        return export_minari.run(config)
    if config.format == "lerobot":
        from dtdata.pipelines import export_lerobot

        return export_lerobot.run(config)
    store = Store.open(config.store)
    task, entry = pick_file(store, config.task, config.source, config.file)
    out = Path(config.out) if config.out is not None else Path.cwd() / entry.name
    if out.exists() and not config.force:
        raise ConfigError(f"{out} exists; pass --force to replace it")
    attrs = entry.attrs()
    meta = rm.FileMeta(
        root_attrs=rm.decode_attrs(attrs["root_attrs"]),
        data_attrs=rm.decode_attrs(attrs["data_attrs"]),
        masks={k: rm.decode_attr(v) for k, v in attrs["masks"].items()},
        demo_names=[],
        extra={k: rm.decode_attr(v) for k, v in attrs["extra"].items()},
        extra_attrs={k: rm.decode_attrs(v) for k, v in attrs["extra_attrs"].items()},
    )
    episodes = store.episodes(task).filter(source_file=entry.name).sort("demo_index")
    steps = int(episodes["length"].sum())
    rm.write_file(out, meta, iter_demos(store, task, entry, episodes))
    return ExportResult(out, entry.name, episodes.height, steps)


def iter_demos(store: Store, task: str, entry: FileEntry, episodes) -> Iterator[rm.Demo]:
    specs = store.column_specs(task)
    ep_by_id = {row["episode"]: row for row in episodes.iter_rows(named=True)}
    models: dict[str, str] = {}
    columns = [c for c in specs if c in store.steps_schema(task).names]
    for group in store.iter_part_row_groups(entry.part):
        ids = group[S.EPISODE].to_numpy()
        shas = {ep_by_id[int(i)]["model_sha256"] for i in np.unique(ids) if int(i) in ep_by_id} - {None}
        if shas - models.keys():
            models.update(store.model_xmls(task, shas - models.keys()))
        for lo, hi in episode_runs(ids):
            row = ep_by_id.get(int(ids[lo]))
            if row is None:
                raise StoreError("steps hold an episode the episodes table does not", file=entry.part, episode=int(ids[lo]))
            part = group.slice(lo, hi - lo)
            yield _demo_from(row, part, specs, columns, models)


def _demo_from(row: dict[str, Any], part: pa.Table, specs: dict[str, S.ColumnSpec], columns: list[str],
               models: dict[str, str]) -> rm.Demo:
    h5 = json.loads(row["h5_attrs"])
    attrs = rm.decode_attrs(h5["attrs"])
    if h5.get("model_file"):
        xml = models[row["model_sha256"]]
        attrs_out = {"model_file": xml if h5["model_file"] == "str" else np.bytes_(xml.encode())}
        attrs_out.update(attrs)
        attrs = attrs_out
    datasets = {}
    for col in columns:
        if col not in part.column_names:
            continue
        spec = specs[col]
        # back to the (N, *shape) array it was, in its recorded dtype
        datasets[spec.dataset] = column_to_numpy(part[col], spec.shape).astype(np.dtype(spec.dtype), copy=False)
    return rm.Demo(
        name=row["demo"],
        attrs=attrs,
        datasets=datasets,
        dataset_attrs={k: rm.decode_attrs(v) for k, v in h5["dataset_attrs"].items()},
        group_attrs={k: rm.decode_attrs(v) for k, v in h5["group_attrs"].items()},
    )


