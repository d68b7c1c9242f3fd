"""`dtdata compare`: the results of several runs side by side (what each trained on, how it did).

Reads each run folder's `run.json` and, when the run was evaluated, its `eval.json`; nothing is recomputed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dtdata.errors import ConfigError, InputError
from dtdata.io.runs import EvalRecord, RunRecord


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
class CompareResult:
    rows: list[RunRow] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"runs": [asdict(r) for r in self.rows]}


def run(config: CompareConfig) -> CompareResult:
    return CompareResult([run_row(p) for p in config.runs])


def run_row(path: Path) -> RunRow:
    info = RunRecord.read(path)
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
    return RunRow(**row, **_evaluation(path))


def _evaluation(path: Path) -> dict[str, Any]:
    ev = EvalRecord.read(path)
    if ev is None:
        return {"evaluated": False}
    return {
        "evaluated": True, "eval_episodes": ev.episodes, "successes": ev.successes, "success_rate": ev.success_rate,
        "success_ci95": ev.success_ci95, "return_mean": ev.return_mean, "return_std": ev.return_std,
        "target_return": ev.target_return, "success_step_mean": ev.success_step_mean,
    }
