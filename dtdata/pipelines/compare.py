"""`dtdata compare`: the results of several runs side by side (what each trained on, how it did), and what they
say about the learners behind them.

Reads each run folder's `run.json` and, when the run was evaluated, its `eval.json`; nothing is retrained or
replayed. Evaluated runs whose configuration differs only in the training seed (and the run folder, worker
count and device, which change no result) form a group: per group each seed's success, their mean and a 95%
interval over training seeds and episodes (a hierarchical bootstrap, dtdata.stats). With exactly two groups,
whether the first is above, level with or below the second by Welch's t-test on the per-seed success rates
(no verdict with fewer than two seeds a side). Runs evaluated on other episodes (seed, count, target, horizon)
are other groups: only the same evaluation makes a comparison.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from dtdata import stats
from dtdata.errors import ConfigError, InputError
from dtdata.io.runs import EvalRecord, RunRecord

#: config fields that change no result: a group's runs may differ in these and in the seed
NOT_THE_LEARNER = frozenset({"out", "seed", "workers", "device"})


@dataclass(frozen=True)
class CompareConfig:
    runs: tuple[Path, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "runs", tuple(Path(p) for p in self.runs))
        if not self.runs:
            raise ConfigError("give at least one run folder")


@dataclass(frozen=True)
class RunRow:
    run: str
    path: str
    model: str
    context: int
    head: str
    data: str  # sources and selection, e.g. "ph+mh+mg" or "ph+mh+mg top10"
    episodes: int
    steps: int
    train_steps: int
    final_loss: float
    evaluated: bool
    eval_episodes: int | None = None
    successes: int | None = None
    success_rate: float | None = None
    success_ci95: tuple[float, float] | None = None
    return_mean: float | None = None
    return_std: float | None = None
    target_return: float | None = None
    success_step_mean: float | None = None


@dataclass(frozen=True)
class GroupRow:
    """Evaluated runs that differ only in their training seed."""

    name: str  # the first run's name
    runs: tuple[str, ...]
    summary: stats.SeedGroup


@dataclass(frozen=True)
class CompareResult:
    rows: list[RunRow] = field(default_factory=list)
    groups: list[GroupRow] = field(default_factory=list)
    verdict: stats.Verdict | None = None  # the first group against the second, when there are exactly two

    def to_dict(self) -> dict[str, Any]:
        return {"runs": [asdict(r) for r in self.rows], "groups": [asdict(g) for g in self.groups],
                "verdict": None if self.verdict is None else asdict(self.verdict)}


def run(config: CompareConfig) -> CompareResult:
    records = [(p, RunRecord.read(p), EvalRecord.read(p)) for p in config.runs]  # each file read once
    rows = [_row(p, info, ev) for p, info, ev in records]
    groups = _distinct_names(seed_groups(records))
    verdict = None
    if len(groups) == 2:
        verdict = stats.compare_groups(groups[0].summary.success_rates, groups[1].summary.success_rates)
    return CompareResult(rows, groups, verdict)


def _distinct_names(groups: list[GroupRow]) -> list[GroupRow]:
    """Groups named by their first run, or, where two would share a name (runs kept as `<learner>/seed0`, ...),
    by the folder their first run is in, else by its path."""
    names = [g.name for g in groups]
    if len(set(names)) == len(names):
        return groups
    for pick in (lambda g: Path(g.runs[0]).parent.name, lambda g: g.runs[0]):
        names = [pick(g) for g in groups]
        if len(set(names)) == len(names):
            break
    return [replace(g, name=n) for g, n in zip(groups, names, strict=True)]


def seed_groups(records: list[tuple[Path, RunRecord, EvalRecord | None]]) -> list[GroupRow]:
    """The evaluated runs grouped by everything but their seed, in the order each group's first run came."""
    keyed: dict[str, list[tuple[Path, RunRecord, EvalRecord]]] = {}
    for path, info, ev in records:
        if ev is None:
            continue
        keyed.setdefault(_learner_key(info, ev), []).append((path, info, ev))
    out = []
    for members in keyed.values():
        seeds = [int(info.config.get("seed", 0)) for _, info, _ in members]
        if len(set(seeds)) < len(seeds):
            dupes = sorted(str(p) for p, info, _ in members if seeds.count(int(info.config.get("seed", 0))) > 1)
            raise InputError(f"runs {', '.join(dupes)} are the same configuration with the same seed: "
                             "compare one of them", file=members[0][0])
        successes = [[r.success for r in ev.rows] for _, _, ev in members]
        returns = [[r.ret for r in ev.rows] for _, _, ev in members]
        if any(not s for s in successes):
            raise InputError("eval.json has no per-episode rows; evaluate the run again", file=members[0][0])
        out.append(GroupRow(name=members[0][1].name or members[0][0].name,
                            runs=tuple(str(p) for p, _, _ in members),
                            summary=stats.seed_group(seeds, successes, returns)))
    return out


def _learner_key(info: RunRecord, ev: EvalRecord) -> str:
    """What makes two runs the same learner under the same evaluation: the config but for NOT_THE_LEARNER,
    and the evaluation's episodes (first seed, count, target, horizon, a prompted policy's prompt pool)."""
    config = {k: v for k, v in info.config.items() if k not in NOT_THE_LEARNER}
    evaluation = {k: ev.raw.get(k) for k in ("seed", "episodes", "target_return_spec", "horizon", "prompt")}
    return json.dumps({"config": config, "eval": evaluation}, sort_keys=True, default=str)


def run_row(path: Path) -> RunRow:
    return _row(path, RunRecord.read(path), EvalRecord.read(path))


def _row(path: Path, info: RunRecord, ev: EvalRecord | None) -> RunRow:
    try:
        if info.model is None:
            raise KeyError("model")
        data, resolved, train = info.data, info.resolved, info.train
        model_config = resolved["model_config"]
        sources = "+".join(data["by_source"])
        selection = resolved.get("selection")
        row = dict(
            run=info.name or path.name, path=str(path), model=info.model,
            context=int(model_config["context"]), head=model_config["head"],
            data=sources + (f" {selection}" if selection else ""), episodes=int(data["episodes"]),
            steps=int(data["steps"]), train_steps=int(train["steps"]), final_loss=float(train["final_loss"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"run.json lacks {exc}; was it written by `dtdata train`?", file=path) from None
    return RunRow(**row, **_evaluation(ev))


def _evaluation(ev: EvalRecord | None) -> dict[str, Any]:
    if ev is None:
        return {"evaluated": False}
    return {
        "evaluated": True, "eval_episodes": ev.episodes, "successes": ev.successes, "success_rate": ev.success_rate,
        "success_ci95": ev.success_ci95, "return_mean": ev.return_mean, "return_std": ev.return_std,
        "target_return": ev.target_return, "success_step_mean": ev.success_step_mean,
    }
