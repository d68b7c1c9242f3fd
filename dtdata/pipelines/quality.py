"""`dtdata quality`: per-episode returns, success and percentiles into episodes.parquet, and the per-source
summary and rank correlations that show whether a reward orders episodes by their quality."""

from __future__ import annotations

import logging
import time
from dataclasses import KW_ONLY, asdict, dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store
from dtdata.quality import episodes as Q
from dtdata.quality import scores as SC
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QualityConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
    rewards: tuple[str, ...] = ()  # empty or ("all",): every relabelled reward; "recorded": the recorded column
    task: str | None = None  # None: every task
    scores: tuple[str, ...] = ()  # quality scores (dtdata.quality.scores) to compute; ("all",) every one, ("auto",) the cheap
    against: tuple[str, ...] | None = None  # judge the scores against these ordered masks (best first) or a column

    def __post_init__(self) -> None:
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
    against: list[Any] = field(default_factory=list)  # quality.store.Against per task, with --against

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
    plan = {task: quality_store.rewards_to_compute(store, task, config.rewards) for task in tasks}
    asked = config.scores or (("auto",) if config.against is not None else ())
    score_plan = {task: quality_store.scores_to_compute(store, task, asked) for task in tasks}
    frames: dict[str, pl.DataFrame] = {}
    with store.transaction("quality") as txn:
        for task, rewards in plan.items():
            frames[task] = quality_store.compute_returns(store, task, rewards)
            quality_store.write_returns(txn, task, frames[task], rewards)
            frames[task] = quality_store.add_scores(store, txn, task, frames[task], score_plan[task])
        # a bad --against fails before anything is written
        judged = [quality_store.against(frames[t], t, config.against, score_plan[t], store.path / t / S.EPISODES_FILE)
                  for t in tasks] if config.against is not None else []
        txn.commit()
    sources: list[SourceQuality] = []
    rankings: list[RewardRanking] = []
    for task, rewards in plan.items():
        for reward in rewards:
            sources += [SourceQuality(task=task, reward=reward, **row) for row in Q.source_summary(frames[task], reward)]
            rankings.append(_ranking(frames[task], task, reward))
    return QualityResult(store.path, plan, sources, rankings, time.perf_counter() - t0, score_plan, judged)


def _ranking(frame: pl.DataFrame, task: str, reward: str) -> RewardRanking:
    rho = Q.rank_correlations(frame, reward)
    wins = int(frame[S.SUCCESS].sum()) if S.SUCCESS in frame.columns else None
    return RewardRanking(task, reward, frame.height, wins, rho["success"], rho["speed"], rho["tier"])
