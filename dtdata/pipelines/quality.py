"""`dtdata quality`: per-episode returns, success and percentiles into episodes.parquet, and the per-source
summary and rank correlations that show whether a reward orders episodes by their quality."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from dtdata import quality as Q
from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.manifest import TaskMeta
from dtdata.io.store import Store, Transaction
from dtdata.pipelines import scoring

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QualityConfig:
    store: Path
    rewards: tuple[str, ...] = ()  # empty or ("all",): every relabelled reward; "recorded": the recorded column
    task: str | None = None  # None: every task
    scores: tuple[str, ...] = ()  # quality scores (dtdata.scores) to compute; ("all",) every one, ("auto",) the cheap
    against: tuple[str, ...] | None = None  # judge the scores against these ordered masks (best first) or a column

    def __post_init__(self) -> None:
        from dtdata import scores as SC

        for name in self.scores:
            if name not in ("all", "auto"):
                SC.get(name)
        for r in self.rewards:
            if not r or not r.replace("-", "").replace("_", "").isalnum():
                raise ConfigError(f"--reward must be a reward name such as semi-sparse or recorded, got {r!r}")
        if len(set(self.rewards)) != len(self.rewards):
            raise ConfigError(f"--reward names a reward twice: {', '.join(self.rewards)}")


@dataclass(frozen=True)
class SourceQuality:
    task: str
    reward: str
    source: str
    episodes: int
    success_rate: float | None  # None without relabelling (the recorded reward carries no success signal)
    mean_length: float
    return_p10: float
    return_p50: float
    return_p90: float
    mean_percentile: float


@dataclass(frozen=True)
class RewardRanking:
    """Spearman ρ of a reward's return with success, with −length among successes, with the tier (PH>MH>MG)."""

    task: str
    reward: str
    episodes: int
    successes: int | None
    rho_success: float | None
    rho_speed: float | None
    rho_tier: float | None


@dataclass(frozen=True)
class QualityResult:
    store: Path
    rewards: dict[str, list[str]]  # task -> rewards computed
    sources: list[SourceQuality] = field(default_factory=list)
    rankings: list[RewardRanking] = field(default_factory=list)
    seconds: float = 0.0
    scores: dict[str, list[str]] = field(default_factory=dict)  # task -> scores computed
    against: list[Any] = field(default_factory=list)  # pipelines.scoring.Against per task, with --against

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"] = str(self.store)
        return d


def run(config: QualityConfig) -> QualityResult:
    t0 = time.perf_counter()
    store = Store.open(config.store)
    tasks = [config.task] if config.task is not None else store.tasks
    if not tasks:
        raise StoreError("holds no tasks; run `dtdata convert` first", file=store.path)
    plan = {task: rewards_to_compute(store, task, config.rewards) for task in tasks}
    asked = config.scores or (("auto",) if config.against is not None else ())
    score_plan = {task: scoring.resolve(store, task, asked) for task in tasks}
    frames: dict[str, pl.DataFrame] = {}
    with store.transaction("quality") as txn:
        for task, rewards in plan.items():
            frames[task] = compute_task(store, task, rewards)
            write_task(txn, task, frames[task], rewards)
            frames[task] = scoring.add_to(store, txn, task, frames[task], score_plan[task])
        # a bad --against fails before anything is written
        judged = [scoring.against(frames[t], t, config.against, score_plan[t], store.path / t / S.EPISODES_FILE)
                  for t in tasks] if config.against is not None else []
        txn.commit()
    sources: list[SourceQuality] = []
    rankings: list[RewardRanking] = []
    for task, rewards in plan.items():
        for reward in rewards:
            sources += [SourceQuality(task=task, reward=reward, **row) for row in Q.source_summary(frames[task], reward)]
            rankings.append(_ranking(frames[task], task, reward))
    return QualityResult(store.path, plan, sources, rankings, time.perf_counter() - t0, score_plan, judged)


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
        if reward == Q.RECORDED:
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


def compute_task(store: Store, task: str, rewards: list[str]) -> pl.DataFrame:
    """One row per episode of a task: its episodes columns plus returns, success, success_step, percentiles.

    Reads only `episode`, `step`, the reward columns and `success`, one row group at a time.
    """
    success = bool(store.meta(task).rewards)  # relabelling writes the `success` column
    cols = [S.EPISODE, S.STEP, *(Q.steps_reward_column(r) for r in rewards)] + ([S.SUCCESS] if success else [])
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


def quality_columns(rewards: list[str], *, success: bool) -> list[str]:
    cols = [S.SUCCESS, Q.SUCCESS_STEP] if success else []
    return cols + [c for r in rewards for c in (S.return_column(r), S.percentile_column(r))]


def write_task(txn: Transaction, task: str, frame: pl.DataFrame, rewards: list[str]) -> None:
    """Stage a task's quality columns and record which reward parameters they were computed with."""
    txn.reads(task, columns=[Q.LENGTH], files=[f.part for f in txn.meta(task).files()])
    cols = quality_columns(rewards, success=S.SUCCESS in frame.columns)
    types = {S.EPISODE: pa.int64(), S.SUCCESS: pa.bool_(), Q.SUCCESS_STEP: pa.int64()}
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in [S.EPISODE, *cols]])
    txn.set_episode_columns(task, frame.select(schema.names).to_arrow().cast(schema))
    txn.record_quality(task, rewards)
    log.info("quality of %s: %d episodes by %s", task, frame.height, ", ".join(rewards))


def is_current(meta: TaskMeta, episode_columns: list[str], reward: str) -> bool:
    """Whether a task's `return.<reward>` exists and was computed with the reward's current parameters."""
    return S.return_column(reward) in episode_columns and meta.quality_is_current(reward)


def _ranking(frame: pl.DataFrame, task: str, reward: str) -> RewardRanking:
    rho = Q.rank_correlations(frame, reward)
    wins = int(frame[S.SUCCESS].sum()) if S.SUCCESS in frame.columns else None
    return RewardRanking(task, reward, frame.height, wins, rho["success"], rho["speed"], rho["tier"])
