"""`dtdata evaluate`: play a run's policy in robosuite, write `eval.json` and record the rollouts as a store.

N seeded episodes (seed S+i for episode i) are split into chunks played over `--workers` processes, each
chunk's envs stepped together with one batched policy call per step (`sim/rollout.py`). The env comes from the
env_args the run trained on (its first source's), with reward shaping on; the horizon is the training
sources' longest (PH 400, MH 500, MG 400) unless given; the target return is the checkpoint's p95 of the
training returns unless given. The policy sees observations in the semantics of its training data
(`obs_mode`, sim.env.OBS_MODES): the one relabel's fidelity check found the training sources follow, else
robomimic's (the semantics of every file its dataset_states_to_obs.py writes, and of `dtdata generate`'s).

Outputs, each staged and renamed into place: `eval.json` (success rate with a 95% Wilson interval, return
mean/std, one row per episode) and `rollouts/`, a dtdata store with source `eval`: the episodes are written
as a robomimic file and converted as any file is (obs, actions, states, model XML, the return-to-go the
policy saw as an `rtg` column), then given the relabelled columns computed online (`reward.<r>` for every
registry reward, `success`) and the quality columns, so they can be inspected and relabelled like data.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import shutil
import time
import uuid
from dataclasses import KW_ONLY, asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.engines import EngineOptions, get_engine
from dtdata.errors import ConfigError, DtdataError, InputError
from dtdata.io.runs import EVAL_FILE, ROLLOUTS_DIR, RUN_FILE, RunRecord, write_eval
from dtdata.io.store import Store
from dtdata.progress import Progress
from dtdata.sim.env import check_obs_mode
from dtdata.sim.rollout import EpisodeRollout, RolloutSpec, rollout_seeds
from dtdata.stats import EpisodeRow, summarise_rows, wilson_interval

log = logging.getLogger(__name__)

__all__ = ["EVAL_FILE", "ROLLOUTS_DIR", "RUN_FILE", "EvaluateConfig", "EvaluateResult", "read_run", "run",
           "wilson_interval"]

EVAL_SOURCE = S.EVAL_SOURCE


@dataclass(frozen=True)
class EvaluateConfig:
    run_dir: Path
    _: KW_ONLY  # the options are keyword-only
    episodes: int = 50
    target_return: str | float = "p95"  # a statistic of the training returns (p10, p25, p50, p90, p95, max, mean) or a number
    workers: int = 1
    horizon: int | None = None  # None: the longest horizon of the training sources
    seed: int = 0  # episode i is played with env seed seed + i
    envs_per_worker: int = 10  # envs stepped together in one chunk
    device: str = "cpu"
    record: bool = True  # write the rollouts store
    engine: str = "local"  # where the chunks are played: local processes or Ray (dtdata.engines)
    address: str | None = None  # the Ray cluster, for engine "ray"
    obs_mode: str | None = None  # observation semantics fed to the policy; None: the training data's
    prompt_from: str | None = None  # a prompted policy's prompt pool (pipelines/train/prompt_data); None: the run's own

    def __post_init__(self) -> None:
        if self.obs_mode is not None:
            check_obs_mode(self.obs_mode)
        EngineOptions(self.engine, self.workers, self.address)
        object.__setattr__(self, "run_dir", Path(self.run_dir))
        object.__setattr__(self, "target_return", parse_target_return(self.target_return))
        for name in ("episodes", "envs_per_worker"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 1):
            raise ConfigError(f"--horizon must be an integer >= 1, got {self.horizon!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"--seed must be an integer >= 0, got {self.seed!r}")


@dataclass(frozen=True)
class EvaluateResult:
    run_dir: Path
    eval_path: Path
    rollouts: Path | None
    episodes: int
    successes: int
    success_rate: float
    success_ci95: tuple[float, float]
    return_mean: float
    return_std: float
    length_mean: float
    target_return: float
    horizon: int
    seconds: float
    rows: list[EpisodeRow] = field(default_factory=list)
    obs_mode: str = "robomimic"  # the observation semantics the policy was fed
    obs_mode_from: str = "default"  # where it came from: "fidelity" (of the training sources), "config", "default"
    success_step_mean: float | None = None  # mean 1-based step of the first success, over the successful episodes
    prompt: dict[str, Any] | None = None  # a prompted policy's prompt pool: k, from, store, task, episodes, steps

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(run_dir=str(self.run_dir), eval_path=str(self.eval_path),
                 rollouts=None if self.rollouts is None else str(self.rollouts), rows=[r.to_dict() for r in self.rows])
        return d


def parse_target_return(value: str | float) -> str | float:
    """`p95` (or another statistic name) stays a name; anything numeric becomes a float."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        number = float(value)
    else:
        text = str(value).strip()
        try:
            number = float(text)
        except ValueError:
            if text[:1].isalpha():
                return text
            raise ConfigError(f"--target-return must be p95, another statistic name or a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ConfigError(f"--target-return must be finite, got {value!r}")
    return number


def read_run(run_dir: Path) -> RunRecord:
    return RunRecord.read(run_dir)


def resolve_target(spec: str | float, stats: dict[str, float]) -> float:
    if isinstance(spec, float):
        return spec
    if spec not in stats:
        raise ConfigError(f"--target-return {spec!r} is not a statistic of the training returns "
                          f"({', '.join(stats)}) nor a number")
    return float(stats[spec])


def run(config: EvaluateConfig, progress: Progress | None = None) -> EvaluateResult:
    from dtdata.learn.trainer import load_policy

    t0 = time.perf_counter()
    run_info = read_run(config.run_dir)
    checkpoint = config.run_dir / run_info.checkpoint
    if not checkpoint.is_file():
        raise InputError("checkpoint is missing; train the run first", file=checkpoint)
    _, meta = load_policy(checkpoint)
    obs_mode, obs_mode_from = (config.obs_mode, "config") if config.obs_mode else training_obs_mode(run_info)
    prompts, prompt_record = None, None
    if meta.model_config.prompt:
        from dtdata.pipelines.train.prompt_data import evaluation_prompts

        seeds = [config.seed + i for i in range(config.episodes)]
        prompts, prompt_record = evaluation_prompts(config.run_dir, run_info, config.prompt_from, meta.normalizer,
                                                    meta.rtg_scale, meta.model_config.prompt, seeds)
    elif config.prompt_from is not None:
        raise ConfigError("--prompt-from: the run's policy takes no prompt (train it with --prompt K)")
    spec = RolloutSpec(
        checkpoint=str(checkpoint.resolve()),
        env_args=run_info.env_args,
        obs_keys=run_info.obs_keys,
        reward=run_info.reward,
        reward_params=reward_params(run_info.reward_definition),
        horizon=config.horizon or S.horizon_for(run_info.sources),
        target_return=resolve_target(config.target_return, meta.target_return),
        device=config.device,
        obs_mode=obs_mode,
        prompts=prompts,
    )
    rollouts = _play(spec, config, progress)
    rollouts_path = None
    if config.record:
        if progress:
            progress("record rollouts", 0, 1)
        rollouts_path = write_rollouts(config.run_dir, run_info.task, spec, rollouts)
        if progress:
            progress("record rollouts", 1, 1)
    result = summarise(config, spec, rollouts, rollouts_path, time.perf_counter() - t0, obs_mode_from)
    if prompt_record is not None:
        result = replace(result, prompt=prompt_record)
    write_eval(config.run_dir, _eval_json(result, config, run_info))
    return result


def training_obs_mode(run_info: RunRecord) -> tuple[str, str]:
    """The observation semantics of a run's training sources, as relabel's fidelity check recorded them
    (`fidelity.obs_mode` of their episodes), and where it came from: ("robomimic" | "fresh", "fidelity"), or
    ("robomimic", "default") when nothing was recorded (fidelity off, or the store is gone)."""
    resolved, column = run_info.resolved, "fidelity.obs_mode"
    try:
        eps = Store.open(Path(resolved["store"])).episodes(resolved["task"])
    except (KeyError, DtdataError, OSError):
        eps = None
    modes: dict[str, int] = {}
    if eps is not None and column in eps.columns:
        sources = set(run_info.sources) or set(eps["source"].unique().to_list())
        for mode in eps.filter(eps["source"].is_in(sorted(sources)))[column].drop_nulls().to_list():
            if mode in ("robomimic", "fresh"):
                modes[mode] = modes.get(mode, 0) + 1
    if not modes:
        log.warning("no recorded observation semantics for the training data: evaluating in robomimic's")
        return "robomimic", "default"
    mode = max(sorted(modes), key=lambda m: modes[m])
    if len(modes) > 1:
        log.warning("training episodes follow both observation semantics (%s): evaluating in %s",
                    ", ".join(f"{m} {n}" for m, n in sorted(modes.items())), mode)
    return mode, "fidelity"


def reward_params(definition: dict[str, Any]) -> R.RewardParams:
    """The parameters a relabelled reward was computed with, from its manifest definition."""
    return R.RewardParams(horizon=int(definition.get("horizon", R.DEFAULT_HORIZON)),
                          base=str(definition.get("base", R.DEFAULT_BASE)))


def _play(spec: RolloutSpec, config: EvaluateConfig, progress: Progress | None) -> list[EpisodeRollout]:
    seeds = [config.seed + i for i in range(config.episodes)]
    size = max(1, min(config.envs_per_worker, math.ceil(len(seeds) / config.workers)))
    chunks = [seeds[i : i + size] for i in range(0, len(seeds), size)]
    engine = get_engine(config.engine, workers=min(config.workers, len(chunks)), address=config.address)
    out: list[EpisodeRollout] = []
    if progress:
        progress("evaluate", 0, len(seeds))
    for played in engine.map(rollout_seeds, chunks, args=(spec,)):
        out.extend(played)
        if progress:
            progress("evaluate", len(out), len(seeds))
    return out


def summarise(config: EvaluateConfig, spec: RolloutSpec, rollouts: list[EpisodeRollout], rollouts_path: Path | None,
              seconds: float, obs_mode_from: str = "default") -> EvaluateResult:
    rows = [r.row() for r in rollouts]
    s = summarise_rows(rows)
    return EvaluateResult(
        run_dir=config.run_dir, eval_path=config.run_dir / EVAL_FILE, rollouts=rollouts_path, episodes=s.episodes,
        successes=s.successes, success_rate=s.success_rate, success_ci95=s.success_ci95,
        return_mean=s.return_mean, return_std=s.return_std, length_mean=s.length_mean,
        target_return=spec.target_return, horizon=spec.horizon, seconds=seconds, rows=rows,
        obs_mode=spec.obs_mode, obs_mode_from=obs_mode_from, success_step_mean=s.success_step_mean,
    )


def _eval_json(result: EvaluateResult, config: EvaluateConfig, run_info: RunRecord) -> dict[str, Any]:
    d = result.to_dict()
    d.pop("run_dir")
    d.pop("eval_path")
    d["rollouts"] = ROLLOUTS_DIR if result.rollouts is not None else None
    if d["prompt"] is None:  # an unprompted policy's eval.json reads as it always did
        d.pop("prompt")
    return {
        "run": run_info.name,
        "model": run_info.model,
        "reward": run_info.reward,
        "target_return_spec": config.target_return,
        "seed": config.seed,
        "workers": config.workers,
        "evaluated_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **d,
    }


def write_rollouts(run_dir: Path, task: str, spec: RolloutSpec, rollouts: list[EpisodeRollout]) -> Path:
    """The rollouts as a store at RUN_DIR/rollouts, replacing an older one only once the new one is complete."""
    from dtdata.pipelines import quality as quality_pipeline

    work = run_dir / f".rollouts-{uuid.uuid4().hex[:8]}"
    final = run_dir / ROLLOUTS_DIR
    try:
        work.mkdir(parents=True)
        h5 = _write_hdf5(work / "rollouts.hdf5", spec, rollouts)
        store_path = work / "store"
        _convert_rollouts(h5, store_path, task, spec, rollouts)
        quality_pipeline.run(quality_pipeline.QualityConfig(store_path, task=task))
        old = work / "old"
        if final.exists():
            final.rename(old)
        store_path.rename(final)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return final


def _write_hdf5(path: Path, spec: RolloutSpec, rollouts: list[EpisodeRollout]) -> Path:
    from dtdata.io import robomimic as rm

    names = [f"demo_{i}" for i in range(len(rollouts))]
    demos = (_demo(name, r) for name, r in zip(names, rollouts, strict=True))
    env_args = copy.deepcopy(spec.env_args)
    env_args.setdefault("env_kwargs", {})["reward_shaping"] = True  # as the rollouts were played
    meta = rm.FileMeta(
        root_attrs={},
        data_attrs={"total": np.int64(sum(r.length for r in rollouts)), "env_args": json.dumps(env_args)},
        masks={
            "success": rm.make_mask([n for n, r in zip(names, rollouts, strict=True) if r.succeeded]),
            "failure": rm.make_mask([n for n, r in zip(names, rollouts, strict=True) if not r.succeeded]),
        },
        demo_names=names,
    )
    return rm.write_file(path, meta, demos)


def _demo(name: str, r: EpisodeRollout) -> Any:
    from dtdata.io.robomimic import Demo

    success = np.asarray(r.success, bool)
    datasets: dict[str, np.ndarray] = {
        "actions": np.stack(r.actions).astype(np.float64),
        "states": np.stack(r.states),
        "rewards": success.astype(np.float64),  # as robosuite's sparse reward, the way robomimic records it
        "dones": success.astype(np.int64),
        "rtg": np.asarray(r.rtg, np.float64),
    }
    for key in r.obs[0]:
        datasets[f"obs/{key}"] = np.stack([o[key] for o in r.obs])
    ep_meta = json.dumps({"seed": r.seed, "target_return": r.target_return})
    return Demo(name=name, attrs={"num_samples": np.int64(r.length), "model_file": r.model_xml, "ep_meta": ep_meta},
                datasets=datasets)


def _convert_rollouts(h5: Path, store_path: Path, task: str, spec: RolloutSpec,
                      rollouts: list[EpisodeRollout]) -> None:
    """Convert the rollouts file as source `eval` and add the rewards computed online, in one transaction."""
    import pyarrow as pa

    from dtdata.io import robomimic as rm
    from dtdata.io.ingest import add_robomimic_file

    store = Store.open_or_create(store_path)
    with store.transaction("evaluate") as txn, rm.RobomimicReader(h5) as reader:
        added = add_robomimic_file(txn, reader, S.EVAL_SOURCE, task=task)
        columns: dict[str, Any] = {}
        definitions: dict[str, dict[str, Any]] = {}
        for name, definition in R.REWARDS.items():
            values = [definition.compute(r.signals(), spec.reward_params) for r in rollouts]
            columns[S.reward_column(name)] = pa.array(np.concatenate(values))
            definitions[name] = R.definition(name, spec.reward_params, spec.env_args.get("env_kwargs", {}))
        txn.set_rewards(task, definitions)
        columns[S.SUCCESS] = pa.array(np.concatenate([np.asarray(r.success, bool) for r in rollouts]))
        txn.set_step_columns(added.entry.part, columns)
        txn.commit()
