"""A run folder: what `dtdata train` and `dtdata evaluate` write there, every file name, and typed records.

    RUN_DIR/
      run.json         RunRecord: the config, the resolved model and training options, the data summary,
                       the env_args evaluation builds its env from, the stages and their times
      checkpoint.pt    the trainer's checkpoint, annotated with the data it was trained on
      metrics.parquet  the trainer's metrics, with the evaluation added on the last step
      eval.json        EvalRecord (`dtdata evaluate`): success rate and interval, returns, one row per episode
      rollouts/        a dtdata store of the evaluation's episodes (source `eval`)
      store/           where `dtdata train` converts HDF5 inputs unless told otherwise

Every reader and writer of these files goes through this module; writes are atomic (io/atomic.py).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dtdata.errors import InputError
from dtdata.io.atomic import write_json_atomic
from dtdata.stats import EpisodeRow

RUN_FILE = "run.json"
EVAL_FILE = "eval.json"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.parquet"
ROLLOUTS_DIR = "rollouts"
STORE_DIR = "store"
#: every name a run folder may hold (besides dot-files)
RUN_FILES = frozenset({RUN_FILE, EVAL_FILE, CHECKPOINT, METRICS, ROLLOUTS_DIR, STORE_DIR})


def is_run_dir(path: Path) -> bool:
    return (Path(path) / RUN_FILE).is_file()


@dataclass(frozen=True)
class RunRecord:
    """`run.json`. `data` is the training data's summary (task, sources, obs keys, reward and its definition)."""

    name: str
    model: str | None
    config: dict[str, Any]
    resolved: dict[str, Any]  # model_config, train_config, rtg_scale, store, task, selection, eval_horizon
    data: dict[str, Any]
    env_args: dict[str, Any]
    train: dict[str, Any] = field(default_factory=dict)
    stages: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: str = CHECKPOINT
    metrics: str = METRICS
    dtdata: str | None = None

    @classmethod
    def of(cls, d: dict[str, Any]) -> RunRecord:
        """From a run.json document (what it lacks is empty; readers that need it say so)."""
        return cls(name=d.get("name", ""), model=d.get("model"), config=d.get("config", {}),
                   resolved=d.get("resolved", {}), data=d.get("data", {}), env_args=d.get("env_args", {}),
                   train=d.get("train", {}), stages=d.get("stages", []), checkpoint=d.get("checkpoint", CHECKPOINT),
                   metrics=d.get("metrics", METRICS), dtdata=d.get("dtdata"))

    @classmethod
    def read(cls, run_dir: Path) -> RunRecord:
        return cls.of(read_run_json(run_dir))

    def write(self, run_dir: Path) -> None:
        write_json_atomic(Path(run_dir) / RUN_FILE, self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "model": self.model, "checkpoint": self.checkpoint, "metrics": self.metrics,
                "config": self.config, "resolved": self.resolved, "data": self.data, "env_args": self.env_args,
                "train": self.train, "stages": self.stages, "dtdata": self.dtdata}

    @property
    def task(self) -> str:
        return self.data["task"]

    @property
    def reward(self) -> str:
        return self.data["reward"]

    @property
    def reward_definition(self) -> dict[str, Any]:
        return dict(self.data.get("reward_definition", {}))

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.data["obs_keys"])

    @property
    def sources(self) -> list[str]:
        """The training sources, best tier first."""
        return list(self.data.get("by_source", {}))

    @property
    def store(self) -> Path | None:
        """The store the run trained from (None in a run.json that does not say)."""
        path = self.resolved.get("store")
        return None if path is None else Path(path)


def read_run_json(run_dir: Path) -> dict[str, Any]:
    """The raw run.json document of a run folder."""
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise InputError(f"not a run folder (no {RUN_FILE}; make one with `dtdata train`)", file=run_dir)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"is not valid JSON ({exc})", file=path) from None


@dataclass(frozen=True)
class EvalRecord:
    """`eval.json`, the fields `compare` and `inspect` show; `raw` holds the whole document."""

    episodes: int
    successes: int
    success_rate: float
    success_ci95: tuple[float, float]
    return_mean: float
    return_std: float
    target_return: float
    success_step_mean: float | None
    rows: tuple[EpisodeRow, ...] = ()  # one per played episode
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def read(cls, run_dir: Path) -> EvalRecord | None:
        """The run's evaluation; None when it was not evaluated."""
        path = Path(run_dir) / EVAL_FILE
        if not path.is_file():
            return None
        try:
            ev = json.loads(path.read_text())
            return cls(int(ev["episodes"]), int(ev["successes"]), float(ev["success_rate"]),
                       tuple(ev["success_ci95"]), float(ev["return_mean"]), float(ev["return_std"]),
                       float(ev["target_return"]), ev.get("success_step_mean"),
                       tuple(EpisodeRow.of(r) for r in ev.get("rows", ())), ev)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise InputError(f"is not an evaluation written by `dtdata evaluate` ({exc})", file=path) from None


def read_eval_json(run_dir: Path) -> dict[str, Any] | None:
    """The raw eval.json document (None: not evaluated), for display; `EvalRecord.read` checks its fields."""
    path = Path(run_dir) / EVAL_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read ({exc})", file=path) from None


def write_eval(run_dir: Path, document: dict[str, Any]) -> Path:
    path = Path(run_dir) / EVAL_FILE
    write_json_atomic(path, document)
    return path
