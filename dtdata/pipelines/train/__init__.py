"""`dtdata train`: the one-shot pipeline convert -> relabel -> quality -> (select) -> train -> evaluate.

Given robomimic files, the store goes to RUN_DIR/store unless `store` names one; given a store, it is used as
it is. Finished stages are reused: a file already converted with the same name and size is not converted
again, a reward already relabelled is not recomputed, quality columns computed with the current reward
definition are kept, a `--top` selection with the same definition is not made again.

The run folder holds `run.json` (the config, the resolved model and training options, the data summary and
the env_args evaluation needs), `checkpoint.pt` and `metrics.parquet` (the trainer's, with the evaluation
added on the last step), then `eval.json` and `rollouts/` from `dtdata evaluate`.

Beside it: `config` (TrainPipelineConfig and its checks), `stages` (each stage reused or run, and logged), and
the loaders of the training data: `training_data` (windows of one store), `mixing_data` (`--mix`), `prompt_data`
(`--prompt`).
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

import dtdata
from dtdata import schemas as S
from dtdata.errors import ConfigError, TrainingError
from dtdata.io.atomic import atomic_path, write_table_atomic
from dtdata.io.runs import (
    CHECKPOINT,
    EVAL_FILE,
    METRICS,
    ROLLOUTS_DIR,
    RUN_FILE,
    RUN_FILES,
    STORE_DIR,
    RunRecord,
)
from dtdata.io.store import Store
from dtdata.learn import distributed
from dtdata.learn.prompts import PromptSource
from dtdata.learn.windows import episode_returns
from dtdata.pipelines import evaluate
from dtdata.pipelines.evaluate import EvaluateResult
from dtdata.pipelines.train import stages as ST
from dtdata.pipelines.train import training_data
from dtdata.pipelines.train.config import TrainPipelineConfig, usage_error
from dtdata.pipelines.train.mixing_data import window_mix
from dtdata.pipelines.train.prompt_data import training_pool
from dtdata.pipelines.train.stages import StageLog, StageSummary, require_inputs
from dtdata.pipelines.train.training_data import DataSpec, TrainingData
from dtdata.progress import Progress
from dtdata.sim import memory

log = logging.getLogger(__name__)
T = TypeVar("T")

__all__ = ["CHECKPOINT", "METRICS", "STORE_DIR", "TrainPipelineConfig", "TrainPipelineResult", "require_inputs",
           "run"]


@dataclass(frozen=True)
class TrainPipelineResult:
    run_dir: Path
    store: Path
    stages: list[StageSummary]
    data: dict[str, Any]
    train: dict[str, Any]
    evaluation: EvaluateResult | None = None
    selection: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir), "store": str(self.store), "selection": self.selection,
            "stages": [asdict(s) for s in self.stages], "data": self.data, "train": self.train,
            "evaluation": None if self.evaluation is None else self.evaluation.to_dict(),
        }


def run(config: TrainPipelineConfig, progress: Progress | None = None) -> TrainPipelineResult:
    from dtdata.learn.trainer import resolve_device

    memory.cap_arenas()  # before the stages start their thread pools
    world = distributed.world_from_env()
    device = distributed.rank_device(resolve_device(config.device), world)
    stages = StageLog()
    run_dir = _check_run_dir(config.out)
    # Under torchrun only rank 0 prepares the store: the others join the process group first, which waits for
    # rank 0 to join after its stages, and then find every stage done (each is reused, not redone).
    follower = world.distributed and not world.is_main
    with distributed.process_group(device) if follower else contextlib.nullcontext():
        store, task, select, files = _prepare(config, stages, progress)
        with distributed.process_group(device) if not follower else contextlib.nullcontext():
            with stages.stage("load") as note:
                data = _load(config, store, task, select, files)
                mix = _mix(config, store, task, select, files)
                prompts = _prompts(config, store, task, select, files, data)
                note["detail"] = f"{data.arrays.n_episodes} episodes, {data.arrays.states.shape[0]} steps"
                if mix is not None:
                    note["detail"] += "; mixed " + ", ".join(f"{m['name']} {m['ratio']:g}" for m in mix[1])
                if prompts is not None:
                    note["detail"] += f"; prompts of {config.prompt} steps from {prompts.record['from']}"
            with stages.stage("train") as note:
                trained, resolved = _learn_errors(lambda: _train(config, data, run_dir, progress, mix, prompts))
                note["detail"] = f"{trained.steps} steps, loss {trained.final_loss:.4f}, {trained.device}"
    if follower:  # rank 0 writes the run folder and evaluates
        return TrainPipelineResult(run_dir, store.path, stages.done, data.summary(), {}, None, select)
    train_info = {"steps": trained.steps, "final_loss": trained.final_loss, "elapsed_s": trained.elapsed_s,
                  "device": trained.device, "n_params": trained.n_params, "target_return": trained.target_return}
    resolved.update(store=str(store.path), task=task, selection=select,
                    eval_horizon=config.eval_horizon or S.horizon_for(data.sources))
    _write_run(run_dir, config, resolved, data, train_info, stages)
    evaluation = None
    if config.eval_episodes > 0:
        # evaluation reads the run folder: the training arrays and the trained model go before its envs come
        keep = _RunRecord(data.summary(), data.env_args)
        del data, trained
        memory.release()
        memory.hold_mmap_threshold()  # the env builds and resets would otherwise keep their peaks
        with stages.stage("evaluate") as note:
            evaluation = _evaluate(config, run_dir, progress)
            note["detail"] = f"{evaluation.successes}/{evaluation.episodes} succeeded"
        _write_run(run_dir, config, resolved, keep, train_info, stages)
        data = keep
    return TrainPipelineResult(run_dir, store.path, stages.done, data.summary(), train_info, evaluation, select)


@dataclass(frozen=True)
class _RunRecord:
    """What run.json needs of the training data once the arrays are gone."""

    summary_: dict[str, Any]
    env_args: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        return self.summary_


def _prepare(config: TrainPipelineConfig, stages: StageLog,
             progress: Progress | None) -> tuple[Store, str, str | None, tuple[str, ...] | None]:
    """convert -> relabel -> quality -> select, each reused when already done."""
    store_path, files = ST.store_stage(config, stages, progress)
    store = Store.open(store_path)
    task = config.task or store.only_task()
    store = ST.relabel_stage(config, store, task, stages, progress)
    store = ST.quality_stage(config, store, task, stages)
    select, store = ST.select_stage(config, store, task, stages)
    return store, task, select, files


def _check_run_dir(out: Path) -> Path:
    """The run folder: new, or one that holds a run (or only its store), never another kind of folder."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if out.is_dir() and (out / S.MANIFEST).exists():
        raise ConfigError(f"--out {out} is a dtdata store; give a run folder")
    if out.is_dir() and not (out / RUN_FILE).exists():
        strangers = [p.name for p in out.iterdir() if p.name not in RUN_FILES and not p.name.startswith(".")]
        if strangers:
            raise ConfigError(f"--out {out} is not empty and not a run folder (it holds {strangers[0]})")
    return out


def _load(config: TrainPipelineConfig, store: Store, task: str, select: str | None,
          files: tuple[str, ...] | None) -> TrainingData:

    return training_data.load(store, _spec(config, task, select, files))


def _spec(config: TrainPipelineConfig, task: str, select: str | None, files: tuple[str, ...] | None) -> DataSpec:
    return DataSpec(reward=config.reward, obs_keys=config.obs_keys, task=task, sources=config.sources,
                    select=select, source_files=files)


def _mix(config: TrainPipelineConfig, store: Store, task: str, select: str | None,
         files: tuple[str, ...] | None) -> tuple[Any, list[dict[str, Any]]] | None:
    """With --mix or --priority: the WindowMix to train on and what run.json records of its sources."""
    if config.mix is None and config.priority is None:
        return None

    return window_mix(store, task, _spec(config, task, select, files), config.mix, config.priority, config.alpha)


def _prompts(config: TrainPipelineConfig, store: Store, task: str, select: str | None,
             files: tuple[str, ...] | None, data: TrainingData) -> Any:
    """With --prompt K: the prompt pool (pipelines/train/prompt_data.PromptData)."""
    if not config.prompt:
        return None

    return training_pool(store, task, _spec(config, task, select, files), config.prompt_from, config.prompt,
                         int(data.arrays.states.shape[1]))


def _learn_errors(fn: Callable[[], T]) -> T:
    """learn/ speaks ValueError (an option out of range) and FloatingPointError (the loss diverged); at this
    boundary they become a ConfigError naming the CLI option, and a TrainingError naming --lr."""
    try:
        return fn()
    except FloatingPointError as exc:
        raise TrainingError(str(exc), field="--lr") from None
    except ValueError as exc:
        if "nan" in str(exc):  # torch.distributions refusing a non-finite policy output: the loss diverged
            raise TrainingError("training diverged (the policy's outputs are not finite); try a lower lr",
                                field="--lr") from None
        raise usage_error(exc) from None


def _train(config: TrainPipelineConfig, data: TrainingData, run_dir: Path, progress: Progress | None,
           mix: tuple[Any, list[dict[str, Any]]] | None = None, prompts: Any = None) -> tuple[Any, dict[str, Any]]:
    from dtdata.learn.trainer import train

    run_dir.mkdir(parents=True, exist_ok=True)
    # a previous run's evaluation would describe the old checkpoint
    (run_dir / EVAL_FILE).unlink(missing_ok=True)
    shutil.rmtree(run_dir / ROLLOUTS_DIR, ignore_errors=True)
    arrays = data.arrays if mix is None else mix[0].combined()  # a mix normalises over all its steps
    model_config = config.model_config(int(arrays.states.shape[1]), int(arrays.actions.shape[1]))
    train_config = config.train_config(data_steps=int(arrays.states.shape[0]))
    scale = config.rtg_scale
    if scale is None:
        largest = float(np.abs(episode_returns(arrays.rewards, arrays.offsets)).max())
        scale = 1.0 / max(largest, 1.0)
    steps = train_config.steps

    def report(step: int, loss: float) -> None:
        if progress:
            progress("train", step, steps, f"loss {loss:.4f}")

    if progress:
        progress("train", 0, steps, "")
    source = None
    if prompts is not None:
        source = PromptSource(prompts.arrays, prompts.ids, data.episode_ids)
    result = train(model_config, train_config, arrays, scale, run_dir, progress=report,
                   mix=None if mix is None else mix[0], prompts=source)

    if distributed.is_main():  # the checkpoint is rank 0's
        _annotate_checkpoint(result.checkpoint_path, data)
    distributed.barrier()
    resolved = {"model_config": asdict(model_config), "train_config": asdict(train_config), "rtg_scale": scale}
    if mix is not None:
        resolved["mix"] = {"sources": mix[1], "priority": config.priority, "alpha": config.alpha}
    if prompts is not None:
        resolved["prompt"] = prompts.record
    return result, resolved


def _annotate_checkpoint(path: Path, data: TrainingData) -> None:
    """Add what feeding the policy needs besides its own metadata: the obs keys, the reward, the env."""
    import torch

    payload = torch.load(path, map_location="cpu", weights_only=True)
    payload["data"] = {"task": data.task, "obs_keys": list(data.obs_keys), "reward": data.reward,
                       "reward_definition": data.reward_definition, "sources": data.sources}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _write_run(run_dir: Path, config: TrainPipelineConfig, resolved: dict[str, Any],
               data: TrainingData | _RunRecord, train_info: dict[str, Any], stages: StageLog) -> None:

    RunRecord(name=run_dir.name, model=config.model, config=config.to_dict(), resolved=resolved,
              data=data.summary(), env_args=data.env_args, train=train_info,
              stages=[asdict(s) for s in stages.done], checkpoint=CHECKPOINT, metrics=METRICS,
              dtdata=dtdata.__version__).write(run_dir)


def _evaluate(config: TrainPipelineConfig, run_dir: Path, progress: Progress | None) -> EvaluateResult:
    result = evaluate.run(evaluate.EvaluateConfig(run_dir, episodes=config.eval_episodes, workers=config.workers,
                                                  horizon=config.eval_horizon, seed=config.eval_seed), progress)
    _add_eval_metrics(run_dir / METRICS, result)
    return result


def _add_eval_metrics(path: Path, result: EvaluateResult) -> None:
    """The evaluation as metrics.parquet columns, on the last training step (null before it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    n = table.num_rows
    values = {"eval.success_rate": result.success_rate, "eval.success_ci95_low": result.success_ci95[0],
              "eval.success_ci95_high": result.success_ci95[1], "eval.return_mean": result.return_mean,
              "eval.episodes": float(result.episodes)}
    for name, value in values.items():
        column = pa.array([None] * (n - 1) + [value], pa.float64())
        table = table.drop_columns([name]) if name in table.column_names else table
        table = table.append_column(name, column)
    write_table_atomic(table, path)
