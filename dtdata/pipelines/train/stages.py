"""The data stages of the one-shot `dtdata train`: each decides whether its work is already done, and runs the
pipeline of its verb (convert, relabel, quality, select) when it is not.

Imports: train_config (the config type) and the verbs' pipelines; pipelines/train/__init__.py imports this module,
never the other way round. Each stage records itself in a `StageLog` (done or reused, how long, a detail).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.errors import ConfigError, DtdataError, InputError, StoreError
from dtdata.io.runs import STORE_DIR
from dtdata.io.store import Store
from dtdata.pipelines import quality, relabel, select
from dtdata.pipelines.train.config import TrainPipelineConfig
from dtdata.progress import Progress
from dtdata.quality import episodes as Q
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageSummary:
    stage: str
    status: str  # "done" or "reused"
    seconds: float
    detail: str = ""


@dataclass
class StageLog:
    """The stages run so far, in order."""

    done: list[StageSummary] = field(default_factory=list)

    @contextmanager
    def stage(self, name: str) -> Iterator[dict[str, str]]:
        """Times a stage; the body sets note["status"] to "reused" when it had nothing to do."""
        note = {"status": "done", "detail": ""}
        t0 = time.perf_counter()
        yield note
        self.done.append(StageSummary(name, note["status"], time.perf_counter() - t0, note["detail"]))
        log.info("stage %s: %s %s", name, note["status"], note["detail"])


def require_inputs(config: TrainPipelineConfig) -> None:
    """Every input exists: a store folder, or robomimic files."""
    for p in config.inputs:
        if not p.exists():
            raise InputError("no such file or folder", file=p)
        if p.is_file() and p.suffix.lower() not in (".hdf5", ".h5"):
            raise InputError("is neither a dtdata store folder nor a robomimic .hdf5 file", file=p)


def store_stage(config: TrainPipelineConfig, stages: StageLog,
                progress: Progress | None) -> tuple[Path, tuple[str, ...] | None]:
    """The store to train from, converting the HDF5 inputs not yet in it; and the file names to train on."""
    from dtdata.pipelines import convert

    require_inputs(config)
    if config.inputs[0].is_dir():
        if config.store is not None and Path(config.store).resolve() != config.inputs[0].resolve():
            raise ConfigError("--store names a second store; give the store to train from as the input")
        with stages.stage("convert") as note:
            note.update(status="reused", detail="training from a store")
        return config.inputs[0], None
    store_path = Path(config.store) if config.store is not None else config.out / STORE_DIR
    with stages.stage("convert") as note:  # convert itself skips the files the store holds unchanged (sha256)
        result = convert.run(convert.ConvertConfig(tuple(config.inputs), store_path), progress)
        done = [f.file for f in result.files if not f.skipped]
        if done:
            note["detail"] = ", ".join(done)
        else:
            note.update(status="reused", detail=f"{len(config.inputs)} files already in {store_path}")
    return store_path, tuple(p.name for p in config.inputs)


def relabel_stage(config: TrainPipelineConfig, store: Store, task: str, stages: StageLog,
                  progress: Progress | None) -> Store:
    """Relabel when the training reward is missing: every reward if none is there yet, else only this one."""

    have = store.meta(task).rewards
    with stages.stage("relabel") as note:
        if config.reward in have and S.reward_column(config.reward) in store.steps_schema(task).names:
            definition = have[config.reward]
            params = ", ".join(f"{k} {definition[k]}" for k in ("horizon", "base") if k in definition)
            note.update(status="reused", detail=f"{config.reward} ({params})" if params else config.reward)
            return store
        names = tuple(R.REWARDS) if not have else (config.reward,)
        relabel.run(relabel.RelabelConfig(store.path, rewards=names, workers=config.workers, tasks=(task,)),
                    progress)
        note["detail"] = ", ".join(names)
    return Store.open(store.path)


def quality_stage(config: TrainPipelineConfig, store: Store, task: str, stages: StageLog) -> Store:
    """Returns, success and percentiles of every relabelled reward whose columns are missing or stale."""

    meta = store.meta(task)
    columns = store.episodes(task).columns
    with stages.stage("quality") as note:
        if quality_store.returns_are_current(meta, columns, config.reward):
            note.update(status="reused", detail=f"{S.return_column(config.reward)} is current")
            return store
        stale = tuple(r for r in meta.rewards if not quality_store.returns_are_current(meta, columns, r))
        quality.run(quality.QualityConfig(store.path, rewards=stale, task=task))
        note["detail"] = ", ".join(stale)
    return Store.open(store.path)


def selection_name(config: TrainPipelineConfig) -> str:
    """`top10`, `top10-steps`, `top10-dense` (ranked by a reward other than semi-sparse), `top10-jerk` (by a
    quality score), and with --sources `top10-ph-mh`: a name per distinct selection rule."""
    name = Q.default_selection_name(config.top, config.top_by)
    if config.score:
        name += f"-{config.score}"
    elif config.reward != TrainPipelineConfig.reward:
        name += f"-{config.reward}"
    return name + ("-" + "-".join(config.sources) if config.sources else "")


def select_stage(config: TrainPipelineConfig, store: Store, task: str, stages: StageLog) -> tuple[str | None, Store]:
    """With --top, the top-X selection (made unless one with the same definition exists); else --select."""

    if config.top is None:
        return (config.select, store) if config.select is None else _fresh_selection(config.select, store, task, stages)
    name = selection_name(config)
    with stages.stage("select") as note:
        meta = store.meta(task)
        have = meta.selection(name)
        score = config.score  # a selection by a score records no reward
        same = have is not None and (have.top, have.by, have.reward, have.sources, have.score) == (
            config.top, config.top_by, None if score else config.reward,
            tuple(config.sources) if config.sources is not None else None, score)
        if have is not None and same and select.stale_reason(meta, name) is None:
            note.update(status="reused", detail=f"{name}: {have.episodes} episodes")
            return name, store
        result = select.run(select.SelectConfig(store.path, top=config.top, by=config.top_by, reward=config.reward,
                                                name=name, sources=config.sources, task=task,
                                                score=score))
        note["detail"] = f"{name}: {sum(t.episodes for t in result.tasks)} episodes"
    return name, Store.open(store.path)


def _fresh_selection(name: str, store: Store, task: str, stages: StageLog) -> tuple[str, Store]:
    """`--select NAME`: made again first when what it was made from has changed since."""

    meta = store.meta(task)
    reason = select.stale_reason(meta, name)
    record = meta.selection(name)
    if reason is None or record is None:
        return name, store
    with stages.stage("select") as note:
        try:
            result = select.run(select.config_of(store.path, name, record, task))
        except DtdataError as exc:
            raise StoreError(f"selection {name!r} is stale ({reason}) and cannot be made again: {exc}",
                             file=store.path, field="--select") from exc
        note["detail"] = f"{name} made again ({reason}): {sum(t.episodes for t in result.tasks)} episodes"
    return name, Store.open(store.path)

