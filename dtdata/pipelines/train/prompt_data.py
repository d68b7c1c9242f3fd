"""Prompt pools out of stores (`dtdata train --prompt K --prompt-from SRC`, `dtdata evaluate --prompt-from SRC`):
the demonstrations prompts are cut from (learn/prompts.py), chosen as a --mix source is (pipelines/train/mixing_data:
`demos`, a source or filter key of the store, a store or run folder, PATH#MASK).

A run records its pool (store, task, episode ids) in run.json, so evaluation prompts from the same
demonstrations unless told otherwise; `--prompt-from` at evaluation names another pool, resolved against the
run's store, with `demos` meaning the recorded pool.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.dataset import Selection
from dtdata.errors import ConfigError, StoreError
from dtdata.io.runs import RUN_FILE
from dtdata.io.store import Store
from dtdata.learn.prompts import PromptPool, prompt_for_seed
from dtdata.pipelines.train.mixing_data import DEMOS, MixPart, check_same_reward, episode_arrays, resolve
from dtdata.pipelines.train.training_data import choose_episodes


@dataclass(frozen=True)
class PromptData:
    """A pool's steps and the ids that tell a window's own episode apart (negative: another store's)."""

    arrays: Any  # learn.windows.EpisodeArrays
    ids: np.ndarray  # [n_episodes] int64
    record: dict[str, Any]  # what run.json keeps: k, from, store, task, episodes, steps


def pool(demos: Any, name: str, k: int, reward: str, obs_keys: Sequence[str]) -> PromptData:
    """The pool `name` names, `demos` being the selection `demos` stands for."""

    chosen = resolve(name, demos)
    where = chosen.store.path / chosen.task
    if len(chosen) == 0:
        raise ConfigError(f"{name!r} holds no episodes of {where} to prompt from", field="--prompt-from")
    check_same_reward([MixPart(DEMOS, demos, 1.0), MixPart(name, chosen, 1.0)], reward)
    arrays = episode_arrays(chosen, reward, obs_keys)
    same = Path(chosen.store.path).resolve() == Path(demos.store.path).resolve() and chosen.task == demos.task
    ids = chosen.episode_ids if same else -1 - np.arange(len(chosen), dtype=np.int64)
    record = {"k": int(k), "from": name, "store": str(chosen.store.path), "task": chosen.task,
              "episodes": chosen.episode_ids.tolist(), "steps": chosen.num_steps}
    return PromptData(arrays, ids, record)


def training_pool(store: Any, task: str, spec: Any, name: str | None, k: int, state_dim: int) -> PromptData:
    """`dtdata train --prompt K [--prompt-from SRC]`: the pool, SRC defaulting to the training data."""

    demos = Selection(store, task, choose_episodes(store, task, spec))
    data = pool(demos, name or DEMOS, k, spec.reward, spec.obs_keys)
    if data.arrays.states.shape[1] != state_dim:
        raise ConfigError(f"{name!r} has states of width {data.arrays.states.shape[1]}, the training data "
                          f"{state_dim}", field="--prompt-from")
    return data


def recorded_pool(record: dict[str, Any]) -> Any:
    """The selection a run's prompt record names (its store's episodes with those ids)."""
    import polars as pl


    store = Store.open(record["store"])
    episodes = store.episodes(record["task"]).filter(pl.col(S.EPISODE).is_in(record["episodes"])).sort(S.EPISODE)
    if episodes.height != len(record["episodes"]):
        raise StoreError("no longer holds the episodes the run was prompted from", file=store.path / record["task"],
                         field="--prompt-from")
    return Selection(store, record["task"], episodes)


def evaluation_prompts(run_dir: Path, run_info: Any, name: str | None, normalizer: Any, rtg_scale: float, k: int,
                       seeds: Sequence[int]) -> tuple[dict[int, dict[str, np.ndarray]], dict[str, Any]]:
    """The prompt of every evaluation seed, from the run's recorded pool or the one `name` names, and the
    pool's record (for eval.json)."""

    record = run_info.resolved.get("prompt")
    if record is None:
        raise StoreError("records no prompt pool for its prompted policy", file=Path(run_dir) / RUN_FILE,
                         field="resolved.prompt")
    demos = recorded_pool(record)
    data = pool(demos, name or DEMOS, k, run_info.reward, run_info.obs_keys)
    if data.arrays.states.shape[1] != normalizer.mean.shape[0]:
        raise ConfigError(f"{name!r} has states of width {data.arrays.states.shape[1]}, the policy takes "
                          f"{normalizer.mean.shape[0]}", field="--prompt-from")
    prompts = PromptPool(data.arrays, data.ids, k, normalizer, rtg_scale)
    return {int(s): prompt_for_seed(prompts, int(s)) for s in seeds}, data.record
