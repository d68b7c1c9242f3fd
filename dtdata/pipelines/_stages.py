"""The data stages of the one-shot `dtdata train`: each decides whether its work is already done, and runs the
pipeline of its verb (convert, relabel, quality, select) when it is not."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from dtdata import quality as Q
from dtdata import schemas as S
from dtdata.io.store import Store

log = logging.getLogger(__name__)


def store_stage(config: Any, stages: Any, progress: Any) -> tuple[Path, tuple[str, ...] | None]:
    """The store to train from, converting the HDF5 inputs not yet in it; and the file names to train on."""
    from dtdata.errors import ConfigError
    from dtdata.pipelines import convert
    from dtdata.pipelines.train import STORE_DIR, require_inputs

    require_inputs(config)
    if config.inputs[0].is_dir():
        if config.store is not None and Path(config.store).resolve() != config.inputs[0].resolve():
            raise ConfigError("--store names a second store; give the store to train from as the input")
        with stages.stage("convert") as note:
            note.update(status="reused", detail="training from a store")
        return config.inputs[0], None
    store_path = Path(config.store) if config.store is not None else config.out / STORE_DIR
    with stages.stage("convert") as note:  # convert itself skips the files the store holds unchanged (sha256)
        result = convert.run(convert.ConvertConfig(tuple(config.inputs), store_path), _bar(progress))
        done = [f.file for f in result.files if not f.skipped]
        if done:
            note["detail"] = ", ".join(done)
        else:
            note.update(status="reused", detail=f"{len(config.inputs)} files already in {store_path}")
    return store_path, tuple(p.name for p in config.inputs)


def relabel_stage(config: Any, store: Store, task: str, stages: Any, progress: Any) -> Store:
    """Relabel when the training reward is missing: every reward if none is there yet, else only this one."""
    from dtdata import rewards as R
    from dtdata.pipelines import relabel

    tm = store.task(task)
    with stages.stage("relabel") as note:
        if config.reward in tm["rewards"] and S.reward_column(config.reward) in store.steps_schema(task).names:
            definition = tm["rewards"][config.reward]
            params = ", ".join(f"{k} {definition[k]}" for k in ("horizon", "base") if k in definition)
            note.update(status="reused", detail=f"{config.reward} ({params})" if params else config.reward)
            return store
        names = tuple(R.REWARDS) if not tm["rewards"] else (config.reward,)
        relabel.run(relabel.RelabelConfig(store.path, rewards=names, workers=config.workers, tasks=(task,)),
                    _bar(progress))
        note["detail"] = ", ".join(names)
    return Store.open(store.path)


def quality_stage(config: Any, store: Store, task: str, stages: Any) -> Store:
    """Returns, success and percentiles of every relabelled reward whose columns are missing or stale."""
    from dtdata.pipelines import quality

    tm = store.task(task)
    columns = store.episodes(task).columns
    with stages.stage("quality") as note:
        if quality.is_current(tm, columns, config.reward):
            note.update(status="reused", detail=f"{S.return_column(config.reward)} is current")
            return store
        stale = tuple(r for r in tm["rewards"] if not quality.is_current(tm, columns, r))
        quality.run(quality.QualityConfig(store.path, rewards=stale, task=task))
        note["detail"] = ", ".join(stale)
    return Store.open(store.path)


def selection_name(config: Any) -> str:
    """`top10`, `top10-steps`, and with --sources `top10-ph-mh`: a name per distinct selection rule."""
    name = Q.default_selection_name(config.top, config.top_by)
    name += f"-{config.score}" if getattr(config, "score", None) else ""
    return name + ("-" + "-".join(config.sources) if config.sources else "")


def select_stage(config: Any, store: Store, task: str, stages: Any) -> tuple[str | None, Store]:
    """With --top, the top-X selection (made unless one with the same definition exists); else --select."""
    from dtdata.pipelines import select

    if config.top is None:
        return (config.select, store) if config.select is None else _fresh_selection(config.select, store, task, stages)
    name = selection_name(config)
    with stages.stage("select") as note:
        have = store.task(task).get("selections", {}).get(name)
        score = getattr(config, "score", None)  # a selection by a score records no reward
        want = {"top": config.top, "by": config.top_by, "reward": None if score else config.reward,
                "sources": list(config.sources) if config.sources is not None else None,
                "score": score}
        if have is not None and all(have.get(k) == v for k, v in want.items()) \
                and select.stale_reason(store.task(task), name) is None:
            note.update(status="reused", detail=f"{name}: {have.get('episodes')} episodes")
            return name, store
        result = select.run(select.SelectConfig(store.path, top=config.top, by=config.top_by, reward=config.reward,
                                                name=name, sources=config.sources, task=task,
                                                score=score))
        note["detail"] = f"{name}: {sum(t.episodes for t in result.tasks)} episodes"
    return name, Store.open(store.path)


def _fresh_selection(name: str, store: Store, task: str, stages: Any) -> tuple[str, Store]:
    """`--select NAME`: made again first when what it was made from has changed since."""
    from dtdata.errors import DtdataError, StoreError
    from dtdata.pipelines import select

    reason = select.stale_reason(store.task(task), name)
    if reason is None:
        return name, store
    with stages.stage("select") as note:
        record = store.task(task)["selections"][name]
        try:
            result = select.run(select.config_of(store.path, name, record, task))
        except DtdataError as exc:
            raise StoreError(f"selection {name!r} is stale ({reason}) and cannot be made again: {exc}",
                             file=store.path, field="--select") from exc
        note["detail"] = f"{name} made again ({reason}): {sum(t.episodes for t in result.tasks)} episodes"
    return name, Store.open(store.path)


def _bar(progress: Any) -> Any:
    """Other pipelines report (description, done, total)."""
    return None if progress is None else (lambda desc, done, total: progress(desc, done, total))
