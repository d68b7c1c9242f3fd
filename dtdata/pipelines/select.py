"""`dtdata select`: a named selection of episodes (%BC's top X% by return, and/or filters), stored as a filter
key on the selected episodes and described in the manifest, so it is usable everywhere a robomimic mask is."""

from __future__ import annotations

import logging
import re
from dataclasses import KW_ONLY, asdict, dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.manifest import SelectionRecord, TaskMeta, selection_stale_reason
from dtdata.io.store import Store, Transaction
from dtdata.quality import episodes as Q
from dtdata.quality import scores as SC
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class SelectConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
    top: float | None = None  # share of the candidate episodes (or steps), in (0, 1]; None: every candidate
    by: str = "trajectories"  # a key of quality.TOP_BY
    reward: str = S.DEFAULT_REWARD  # the return ranked by ("recorded" = the recorded reward column)
    name: str | None = None  # None: top10 / top10-steps from --top
    where: str | None = None  # an expression over episode columns (quality.parse_where)
    sources: tuple[str, ...] | None = None
    masks: tuple[str, ...] = ()  # filter keys every selected episode must carry
    task: str | None = None  # None: every task, each ranked among its own episodes
    score: str | None = None  # rank --top by this quality score (dtdata.quality.scores) instead of the return

    def __post_init__(self) -> None:
        if self.score is not None:
            quality_store.check_rank_by(self.score, self.top)
        if self.top is not None and not (0 < self.top <= 1):
            raise ConfigError(f"--top must be in (0, 100%], got {self.top!r}")
        if self.by not in Q.TOP_BY:
            raise ConfigError(f"--by must be one of {', '.join(Q.TOP_BY)}, got {self.by!r}")
        if self.sources is not None:
            bad = [s for s in self.sources if s not in S.SOURCES]
            if bad or not self.sources:
                raise ConfigError(f"--sources must list some of {', '.join(S.SOURCES)}, got {','.join(self.sources)!r}")
        if self.top is None and self.where is None and self.sources is None and not self.masks:
            raise ConfigError("nothing to select by: give --top, --where, --sources or --mask")
        if self.name is None and self.top is None:
            raise ConfigError("--name is needed when selecting without --top")
        if self.name is not None and not _NAME.fullmatch(self.name):
            raise ConfigError(f"--name must be letters, digits, '_', '-' or '.', got {self.name!r}")
        if self.where is not None and not self.where.strip():
            raise ConfigError("--where is empty")

    @property
    def rank_column(self) -> str:
        """The column --top ranks by: `quality.<score>` with --by-score, else `return.<reward>`."""
        return S.return_column(self.reward) if self.score is None else SC.score_column(self.score)

    @property
    def selection_name(self) -> str:
        assert self.name is not None or self.top is not None  # checked on construction
        if self.name is not None:
            return self.name
        default = Q.default_selection_name(self.top, self.by)  # type: ignore[arg-type]
        return default if self.score is None else f"{default}-{self.score}"


@dataclass(frozen=True)
class TaskSelection:
    task: str
    candidates: int  # episodes passing --where/--sources/--mask
    candidate_steps: int
    episodes: int
    steps: int
    by_source: dict[str, int]
    min_return: float | None  # the lowest return selected (None without --top)
    max_return: float | None


@dataclass(frozen=True)
class SelectResult:
    store: Path
    name: str
    definition: str
    tasks: list[TaskSelection] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"] = str(self.store)
        return d


def run(config: SelectConfig) -> SelectResult:
    store = Store.open(config.store)
    tasks = [config.task] if config.task is not None else store.tasks
    if not tasks:
        raise StoreError("holds no tasks; run `dtdata convert` first", file=store.path)
    name = config.selection_name
    definition = describe(config)
    results = []
    with store.transaction("select") as txn:
        for task in tasks:
            results.append(_select_task(store, txn, task, name, definition, config))
        txn.commit()
    return SelectResult(store.path, name, definition, results)


def _select_task(store: Store, txn: Transaction, task: str, name: str, definition: str,
                 config: SelectConfig) -> TaskSelection:
    _check_name(store, task, name)
    episodes = _episodes_ranked_by(store, txn, task, config)
    _check_masks(episodes, config.masks, store.path / task / S.EPISODES_FILE)
    candidates = Q.filter_episodes(episodes, config.where, config.masks, config.sources)
    if candidates.height == 0:
        raise StoreError(f"no episode of task {task!r} passes the filters ({_filters(config) or 'none'})",
                         file=store.path)
    chosen = candidates
    if config.top is not None:
        chosen = Q.TOP_BY[config.by](candidates, config.rank_column, config.top)
    # what the choice was made from: the returns ranked by (or every column, for --where)
    txn.reads(task, columns=["*"] if config.where else [config.rank_column, Q.SOURCE])
    _write_filter_key(txn, task, episodes, chosen[S.EPISODE], name)
    ranked_by = config.reward if config.top is not None and config.score is None else None
    record = SelectionRecord(
        definition=definition, episodes=chosen.height, steps=int(chosen[Q.LENGTH].sum()), reward=ranked_by,
        top=config.top, by=config.by if config.top is not None else None, where=config.where,
        sources=config.sources, masks=config.masks, candidates=candidates.height,
        candidate_steps=int(candidates[Q.LENGTH].sum()),
        basis=txn.selection_basis(task, config.reward if config.top is not None else None, config.where is not None,
                                  config.score),
        score=config.score,
    )
    txn.record_selection(task, name, record)
    log.info("selection %s of %s: %d of %d episodes", name, task, chosen.height, candidates.height)
    ret = config.rank_column
    lo, hi = (chosen[ret].min(), chosen[ret].max()) if config.top is not None else (None, None)
    counts = dict(chosen.group_by(Q.SOURCE).len().sort(Q.SOURCE).iter_rows())
    return TaskSelection(task, candidates.height, record.candidate_steps or 0, chosen.height, record.steps,
                         {s: counts[s] for s in S.by_tier(counts)}, lo, hi)


def _episodes_ranked_by(store: Store, txn: Transaction, task: str, config: SelectConfig) -> pl.DataFrame:
    """The task's episodes, with current `return.<reward>` columns (computed and written here if missing)."""
    episodes = store.episodes(task)
    if config.score is not None and config.top is not None:
        return quality_store.ranked_by_score(store, txn, task, episodes, config.score)
    if config.top is None or quality_store.returns_are_current(store.meta(task), episodes.columns, config.reward):
        return episodes
    rewards = quality_store.rewards_to_compute(store, task, (config.reward,))
    log.info("computing quality of %s by %s first", task, config.reward)
    frame = quality_store.compute_returns(store, task, rewards)
    quality_store.write_returns(txn, task, frame, rewards)
    return frame


def stale_reason(meta: TaskMeta, name: str) -> str | None:
    """Why a named selection no longer matches the task (None: it does, or it predates this record)."""
    return selection_stale_reason(meta, name)


def config_of(store: Path, name: str, record: SelectionRecord, task: str) -> SelectConfig:
    """The select run that made a recorded selection (to make it again)."""
    return SelectConfig(store, top=record.top, by=record.by or "trajectories",
                        reward=record.reward or S.DEFAULT_REWARD, name=name, where=record.where,
                        sources=record.sources or None, masks=record.masks, task=task, score=record.score)


def _check_name(store: Store, task: str, name: str) -> None:
    """A selection must not shadow a robomimic mask of a converted file (export writes those back)."""
    for entry in store.meta(task).files():
        if name in entry.masks:
            raise ConfigError(f"--name {name!r} is a robomimic mask of {entry.name}; choose another name")


def _check_masks(episodes: pl.DataFrame, masks: tuple[str, ...], path: Path) -> None:
    if not masks:
        return
    have = set(episodes[Q.FILTER_KEYS].explode().drop_nulls().unique().to_list())
    for mask in masks:
        if mask not in have:
            raise StoreError(f"no episode has filter key {mask!r} (filter keys: {', '.join(sorted(have)) or 'none'})",
                             file=path, field=Q.FILTER_KEYS)


def _write_filter_key(txn: Transaction, task: str, episodes: pl.DataFrame, chosen: pl.Series, name: str) -> None:
    """`name` appended to the chosen episodes' filter keys and removed from every other episode's."""
    others = pl.col(Q.FILTER_KEYS).list.eval(pl.element().filter(pl.element() != name))
    keys = (pl.when(pl.col(S.EPISODE).is_in(chosen.implode()))
            .then(others.list.concat(pl.lit([name], pl.List(pl.String))))
            .otherwise(others))
    table = episodes.select(pl.col(S.EPISODE), keys.alias(Q.FILTER_KEYS)).to_arrow()
    schema = pa.schema([(S.EPISODE, pa.int64()), (Q.FILTER_KEYS, pa.list_(pa.string()))])
    txn.set_episode_columns(task, table.cast(schema))


def _filters(config: SelectConfig) -> str:
    parts = []
    if config.sources is not None:
        parts.append(f"from sources {','.join(config.sources)}")
    parts += [f"in mask {m}" for m in config.masks]
    if config.where is not None:
        parts.append(f"where {config.where}")
    return ", ".join(parts)


def describe(config: SelectConfig) -> str:
    """The selection in words, as the manifest and `dtdata info` show it."""
    filters = _filters(config)
    if config.top is None:
        return f"episodes {filters}"
    pct = Q.default_selection_name(config.top, "trajectories").removeprefix("top")
    unit = "trajectories" if config.by == "trajectories" else "steps (whole episodes)"
    by = f"return.{config.reward.replace('-', '_')}" if config.score is None else config.rank_column
    head = f"top {pct}% of {unit} by {by}, ties by episode id"
    return head + (f", among episodes {filters}" if filters else "")
