"""A task's quality columns in a store: per-episode returns and their percentiles (`return.<reward>`,
`percentile.<reward>`, success, success_step) and the quality scores (`quality.<name>`,
`percentile.quality.<name>`), computed from the steps one row group at a time, staged in a transaction with
the parameters they were computed with, and checked for being current; and the scores judged against an ordering
(`dtdata quality --against`). The pure computations are dtdata.quality.episodes and dtdata.quality.scores."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.manifest import TaskMeta
from dtdata.io.store import Store, Transaction, column_to_numpy
from dtdata.learn.loglik import LoglikConfig, bc_loglik, groups_of
from dtdata.quality import episodes as Q
from dtdata.quality import scores as SC

log = logging.getLogger(__name__)

# --- returns and percentiles (`return.<reward>`, `percentile.<reward>`) -----------------------------------


def rewards_to_compute(store: Store, task: str, asked: tuple[str, ...]) -> list[str]:
    """The rewards to rank a task by; each must be relabelled (or be `recorded` with a recorded reward column)."""
    relabelled = list(store.meta(task).rewards)
    if not asked or asked == ("all",):
        if not relabelled:
            raise StoreError(
                f"task {task!r} has no relabelled rewards; run `dtdata relabel {store.path}` first "
                "(or pass --reward recorded to rank by the recorded reward)",
                file=store.path, field="rewards",
            )
        return relabelled
    for reward in asked:
        if reward == S.RECORDED:
            if not store.meta(task).has_column(S.REWARD):
                raise StoreError(f"task {task!r} has no recorded reward column", file=store.path, field=S.REWARD)
        elif reward not in relabelled:
            have = ", ".join(relabelled) or "none"
            raise StoreError(
                f"task {task!r} has no relabelled reward {reward!r} (relabelled: {have}); "
                f"run `dtdata relabel {store.path} --reward {reward}` first",
                file=store.path, field="rewards",
            )
    return list(asked)


def compute_returns(store: Store, task: str, rewards: list[str]) -> pl.DataFrame:
    """One row per episode of a task: its episodes columns plus returns, success, success_step, percentiles.

    Reads only `episode`, `step`, the reward columns and `success`, one row group at a time.
    """
    success = bool(store.meta(task).rewards)  # relabelling writes the `success` column
    cols = [S.EPISODE, S.STEP, *(S.steps_reward_column(r) for r in rewards)] + ([S.SUCCESS] if success else [])
    parts: list[pl.DataFrame] = []
    for entry in store.meta(task).files():
        try:
            for group in store.iter_part_row_groups(entry.part, cols):
                parts.append(Q.episode_stats(pl.from_arrow(group), rewards, success=success))
        except (KeyError, pa.ArrowInvalid) as exc:
            raise StoreError(f"cannot read {', '.join(cols)} ({exc})", file=store.path / entry.part) from None
    stats = Q.combine_stats(parts, rewards, success=success)
    # quality columns a previous run wrote are replaced, not joined twice
    stale = [S.SUCCESS, Q.SUCCESS_STEP, *(c for r in rewards for c in (S.return_column(r), S.percentile_column(r)))]
    episodes = store.episodes(task).drop(stale, strict=False)
    frame = episodes.join(stats, on=S.EPISODE, how="left")
    _check_lengths(frame, store.path / task / S.EPISODES_FILE)
    return Q.add_percentiles(frame.drop(Q.STEPS_SEEN), rewards)


def _check_lengths(frame: pl.DataFrame, path: Path) -> None:
    bad = frame.filter(pl.col(Q.STEPS_SEEN).is_null() | (pl.col(Q.STEPS_SEEN) != pl.col(Q.LENGTH)))
    if bad.height:
        row = bad.row(0, named=True)
        raise StoreError(
            f"has {row[Q.STEPS_SEEN] or 0} steps in the steps parts but length {row[Q.LENGTH]}",
            file=path, episode=row[S.EPISODE], field=Q.LENGTH,
        )


def returns_columns(rewards: list[str], *, success: bool) -> list[str]:
    cols = [S.SUCCESS, Q.SUCCESS_STEP] if success else []
    return cols + [c for r in rewards for c in (S.return_column(r), S.percentile_column(r))]


def write_returns(txn: Transaction, task: str, frame: pl.DataFrame, rewards: list[str]) -> None:
    """Stage a task's quality columns and record which reward parameters they were computed with."""
    txn.reads(task, columns=[Q.LENGTH], files=[f.part for f in txn.meta(task).files()])
    cols = returns_columns(rewards, success=S.SUCCESS in frame.columns)
    types = {S.EPISODE: pa.int64(), S.SUCCESS: pa.bool_(), Q.SUCCESS_STEP: pa.int64()}
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in [S.EPISODE, *cols]])
    txn.set_episode_columns(task, frame.select(schema.names).to_arrow().cast(schema))
    txn.record_quality(task, rewards)
    log.info("quality of %s: %d episodes by %s", task, frame.height, ", ".join(rewards))


def returns_are_current(meta: TaskMeta, episode_columns: list[str], reward: str) -> bool:
    """Whether a task's `return.<reward>` exists and was computed with the reward's current parameters."""
    return S.return_column(reward) in episode_columns and meta.quality_is_current(reward)


# --- selections -------------------------------------------------------------------------------------------


def known_selections(store: Store, task: str, episodes: Any) -> list[str]:
    """Selection names and robomimic filter keys usable with --select."""
    keys = set(episodes[Q.FILTER_KEYS].explode().drop_nulls().unique().to_list())
    return sorted(keys | set(store.meta(task).selections))


def chosen_episodes(store: Store, task: str, *, select: str | None = None, where: Any = None,
                    source: str | None = None, file: str | None = None) -> pl.DataFrame:
    """The episodes rows an export takes: a selection or filter key, a `--where`, one source, one file."""
    episodes = store.episodes(task)
    if select is not None and select not in known_selections(store, task, episodes):
        names = ", ".join(known_selections(store, task, episodes)) or "none"
        raise ConfigError(f"--select: no selection or filter key {select!r} in task {task!r} (known: {names})")
    masks = (select,) if select is not None else ()
    sources = (source,) if source is not None else None
    chosen = Q.filter_episodes(episodes, where, masks, sources)
    if file is not None:
        chosen = chosen.filter(chosen["source_file"] == file)
    if chosen.height == 0:
        raise ConfigError(f"no episode of task {task!r} matches the export's --select/--where/--source/--file")
    return chosen


# --- scores (`quality.<name>`) --------------------------------------------------------------------------------

#: `--score` values beyond the names: every score the store can give; those but the learned one
ALL, AUTO = "all", "auto"


def scores_to_compute(store: Store, task: str, asked: Sequence[str]) -> list[str]:
    """The scores to compute: named ones must be computable; `all`/`auto` take those the task's columns allow."""
    columns = store.steps_schema(task).names
    if not asked:
        return []
    if tuple(asked) in ((ALL,), (AUTO,)):
        names = [n for n, d in SC.SCORES.items() if asked[0] == ALL or not d.learned]
        return [n for n in names if SC.available(SC.SCORES[n], columns) is None]
    for name in asked:
        why = SC.available(SC.get(name), columns)
        if why is not None:
            raise StoreError(f"task {task!r}: {why}", file=store.path, field="--score")
    return list(dict.fromkeys(asked))


def compute_scores(store: Store, task: str, names: Sequence[str], episodes: pl.DataFrame) -> pl.DataFrame:
    """`episode` and, per score, `quality.<name>` and `percentile.quality.<name>`, one row per episode."""
    ids = episodes[S.EPISODE].to_list()
    out = pl.DataFrame({S.EPISODE: ids}, schema={S.EPISODE: pl.Int64})
    if not names:
        return out
    defs = [SC.get(n) for n in names]
    arrays = read_arrays(store, task, defs)
    missing = [e for e in ids if e not in arrays]
    if missing:
        raise StoreError("has no steps in the steps parts", file=store.path / task / S.EPISODES_FILE,
                         episode=missing[0], field=Q.LENGTH)
    for d in defs:
        values = _learned(store, task, episodes, arrays) if d.learned else [d.score(arrays[e][0]) for e in ids]
        col = pl.Series(d.column, values, dtype=pl.Float64).fill_nan(None)
        # undefined scores (null) rank below every defined one, tied among themselves
        ranked = pl.col(d.column).fill_null(pl.col(d.column).min() - 1.0)
        out = out.with_columns(col).with_columns(_percentile_of(ranked).alias(d.percentile))
    log.info("scores of %s: %s", task, ", ".join(names))
    return out


def _percentile_of(expr: pl.Expr) -> pl.Expr:
    n, rank = expr.count(), expr.rank("average")
    return pl.when(n > 1).then(100.0 * (rank - 1) / (n - 1)).otherwise(pl.lit(100.0)).cast(pl.Float64)


def read_arrays(store: Store, task: str, defs: Sequence[SC.ScoreDef]) -> dict[int, tuple[SC.ScoredEpisode, Any]]:
    """Per episode id, its ScoredEpisode and (for the learned score) its low-dim state, one row group at a time."""
    schema = store.steps_schema(task).names
    wanted = {c for d in defs for c in d.needs if c != "obs.*"}
    state_cols = _state_columns(schema) if any(d.learned for d in defs) else []
    cols = [S.EPISODE, S.ACTION, *sorted(wanted | {c for c in (SC.EEF, SC.OBJECT) if c in schema}), *state_cols]
    cols = list(dict.fromkeys(cols))
    out: dict[int, tuple[SC.ScoredEpisode, Any]] = {}
    for entry in store.meta(task).files():
        try:
            for group in store.iter_part_row_groups(entry.part, cols):
                out.update(_episodes_of(group, state_cols, SC.object_position(task)))
        except (KeyError, pa.ArrowInvalid) as exc:
            raise StoreError(f"cannot read {', '.join(cols)} ({exc})", file=store.path / entry.part) from None
    return out


def _state_columns(schema: Sequence[str]) -> list[str]:
    default = [f"obs.{k}" for k in S.DEFAULT_OBS_KEYS if f"obs.{k}" in schema]
    return default or [c for c in schema if c.startswith("obs.")]


def _episodes_of(group: pa.Table, state_cols: Sequence[str],
                 position: slice) -> dict[int, tuple[SC.ScoredEpisode, Any]]:
    ep = group[S.EPISODE].to_numpy()
    cuts = np.flatnonzero(np.diff(ep)) + 1
    spans = zip(np.r_[0, cuts], np.r_[cuts, len(ep)], strict=True)

    def col(name: str) -> np.ndarray | None:
        if name not in group.column_names:
            return None
        values = column_to_numpy(group[name])
        return values if name in (S.SUCCESS, SC.DENSE) else values.reshape(len(values), -1)

    act, eef, obj = col(S.ACTION), col(SC.EEF), col(SC.OBJECT)
    obj = None if obj is None else obj[:, position]
    success, dense = col(S.SUCCESS), col(SC.DENSE)
    states = np.concatenate([col(c) for c in state_cols], axis=1) if state_cols else None
    out = {}
    for a, b in spans:
        cut = [None if x is None else x[a:b] for x in (eef, obj, success, dense, states)]
        out[int(ep[a])] = (SC.ScoredEpisode(act[a:b], *cut[:4]), cut[4])
    return out


def _learned(store: Store, task: str, episodes: pl.DataFrame, arrays: dict) -> list[float | None]:
    ids = episodes[S.EPISODE].to_list()
    operators = [SC.operator_of(k) for k in episodes[Q.FILTER_KEYS].to_list()]
    groups = groups_of(ids, operators)
    states = [arrays[e][1] for e in ids]
    actions = [arrays[e][0].actions for e in ids]
    values = bc_loglik(states, actions, groups)
    return [None if np.isnan(v) else float(v) for v in values]


def definition(name: str) -> dict[str, Any]:
    """What the manifest records for a score: enough to say exactly what its column means."""
    d = SC.get(name)
    record: dict[str, Any] = {"unit": d.unit, "sign": d.sign}
    if name == "idle":
        record |= {"action_eps": SC.ACTION_EPS, "motion_eps": SC.MOTION_EPS}
    elif name == "path-efficiency":
        record |= {"lift_eps": SC.LIFT_EPS}
    elif name == "gripper-chatter":
        record |= {"grip_eps": SC.GRIP_EPS}
    elif d.learned:
        c = LoglikConfig()
        record |= {"hidden": c.hidden, "steps": c.steps, "folds": c.folds, "seed": c.seed}
    return record


def write_scores(txn: Transaction, task: str, frame: pl.DataFrame, names: Sequence[str]) -> None:
    """Stage the score columns and record their definitions."""
    if not names:
        return
    cols = [S.EPISODE, *(c for n in names for c in (SC.score_column(n), SC.score_percentile_column(n)))]
    schema = pa.schema([(c, pa.int64() if c == S.EPISODE else pa.float64()) for c in cols])
    txn.set_episode_columns(task, frame.select(cols).to_arrow().cast(schema))
    txn.record_quality_scores(task, {name: definition(name) for name in names})


def score_is_current(meta: TaskMeta, episode_columns: Sequence[str], name: str) -> bool:
    return SC.score_column(name) in episode_columns and meta.quality_score(name) == definition(name)


# --- --against ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Against:
    task: str
    ordering: str  # as given: "better,okay,worse" or a column
    levels: dict[str, int]  # episodes per level, best first ({} for a column)
    scores: list[SC.Judged]


def parse_against(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise ConfigError("--against is empty: give ordered masks (better,okay,worse) or a column")
    if len(set(names)) != len(names):
        raise ConfigError(f"--against names a mask twice: {text}")
    return names


def against(frame: pl.DataFrame, task: str, order: Sequence[str], names: Sequence[str], where: Any) -> Against:
    """Each computed score (and the length baseline) judged against the ordering, best first."""
    truth, levels = _truth(frame, order, where)
    columns = {n: frame[SC.score_column(n)].cast(pl.Float64).fill_null(np.nan).to_numpy() for n in names}
    if SC.BASELINE not in columns:
        columns = {SC.BASELINE: -frame[Q.LENGTH].cast(pl.Float64).to_numpy(), **columns}
    return Against(task, ",".join(order), levels, SC.judge(columns, truth))


def _truth(frame: pl.DataFrame, order: Sequence[str], where: Any) -> tuple[np.ndarray, dict[str, int]]:
    if len(order) == 1 and order[0] in frame.columns:
        col = frame[order[0]]
        if not (col.dtype.is_numeric() or col.dtype == pl.Boolean):
            raise StoreError(f"column {order[0]!r} is {col.dtype}, not numbers or true/false",
                             file=where, field=order[0])
        return col.cast(pl.Float64).fill_null(np.nan).to_numpy(), {}
    keys = frame[Q.FILTER_KEYS].to_list()
    sources = frame[Q.SOURCE].to_list()
    have = {k for ks in keys for k in (ks or ())} | set(sources)
    for name in order:
        if name not in have:
            known = ", ".join(sorted(have))
            raise StoreError(f"{name!r} is no filter key, source or episodes column (known: {known})",
                             file=where, field="--against")
    truth = SC.ordering_levels(keys, sources, order)
    levels = {name: int(np.sum(truth == len(order) - i)) for i, name in enumerate(order)}
    return truth, levels


def add_scores(store: Store, txn: Transaction, task: str, frame: pl.DataFrame, names: Sequence[str]) -> pl.DataFrame:
    """`frame` (a task's episodes) with the scores computed, staged into `txn` and joined on."""
    if not names:
        return frame
    txn.reads(task, files=[f.part for f in store.meta(task).files()])
    scored = compute_scores(store, task, names, frame)
    write_scores(txn, task, scored, names)
    return frame.drop([c for c in scored.columns if c != S.EPISODE], strict=False).join(scored, on=S.EPISODE)


# --- ranking by a score (select --by-score, train --score) --------------------------------------------------------


def check_rank_by(score: str, top: float | None, option: str = "--by-score") -> None:
    if score not in SC.SCORES:
        raise ConfigError(f"unknown score {score!r} (known: {', '.join(SC.SCORES)})", field=option)
    if top is None:
        raise ConfigError("a score ranks the episodes for --top; give --top too", field=option)


def ranked_by_score(store: Store, txn: Transaction, task: str, episodes: pl.DataFrame, score: str) -> pl.DataFrame:
    """The task's episodes with a current `quality.<score>` column (computed and staged here if missing)."""
    if score_is_current(store.meta(task), episodes.columns, score):
        return episodes
    names = scores_to_compute(store, task, (score,))
    log.info("computing score %s of %s first", score, task)
    return add_scores(store, txn, task, episodes, names)
