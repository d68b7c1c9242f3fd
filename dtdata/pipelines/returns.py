"""`dtdata returns`: discounted and n-step returns of relabelled rewards as steps columns (dtdata/returns.py).

Per reward it writes `discounted.<r>` (G_t), `nstep.<r>` (R^(n)_t), `nstep_bootstrap.<r>` (step t+n, -1 where
the episode ends first) and `nstep_discount.<r>` (γ^n, 0 there), and records γ, n and what they were computed
from (the reward's definition, the task's episodes) in the manifest, in one transaction. Columns computed with
the same parameters from the same reward are not recomputed; columns whose reward was relabelled since, or
whose task gained episodes, are stale: readers no longer see them until they are recomputed.

Reads only `episode`, `step` and the reward columns, one row group (whole episodes) at a time, and rewrites
no other column.
"""

from __future__ import annotations

import logging
from dataclasses import KW_ONLY, asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dtdata import returns as RT
from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store, Transaction, episode_runs

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReturnsConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
    rewards: tuple[str, ...] = ()  # empty or ("all",): every relabelled reward
    params: RT.ReturnParams = field(default_factory=RT.ReturnParams)
    task: str | None = None  # None: every task

    def __post_init__(self) -> None:
        if len(set(self.rewards)) != len(self.rewards):
            raise ConfigError(f"--reward names a reward twice: {', '.join(self.rewards)}")


@dataclass(frozen=True)
class TaskReturns:
    task: str
    reward: str
    up_to_date: bool
    episodes: int
    steps: int
    gamma: float
    n: int
    mean_discounted_start: float | None  # mean G_0 over the episodes
    bootstrapped: float | None  # share of steps whose n-step target bootstraps (discount > 0)


@dataclass(frozen=True)
class ReturnsResult:
    store: Path
    tasks: list[TaskReturns]

    def to_dict(self) -> dict[str, Any]:
        return {"store": str(self.store), "tasks": [asdict(t) for t in self.tasks]}


def run(config: ReturnsConfig) -> ReturnsResult:
    store = Store.open(config.store)
    tasks = [config.task] if config.task is not None else store.tasks
    if not tasks:
        raise StoreError("holds no tasks; run `dtdata convert` first", file=store.path)
    plan = {task: rewards_to_compute(store, task, config.rewards) for task in tasks}
    out: list[TaskReturns] = []
    with store.transaction("returns") as txn:
        changed = False
        for task, rewards in plan.items():
            todo = [r for r in rewards if not is_current(store, task, r, config.params)]
            out += [_up_to_date(store, task, r, config.params) for r in rewards if r not in todo]
            if todo:
                out += compute_task(store, txn, task, todo, config.params)
                changed = True
        if changed:
            txn.commit()
    return ReturnsResult(store.path, out)


def rewards_to_compute(store: Store, task: str, asked: tuple[str, ...]) -> list[str]:
    relabelled = list(store.meta(task).rewards)
    if not relabelled:
        raise StoreError(f"task {task!r} has no relabelled rewards; run `dtdata relabel {store.path}` first",
                         file=store.path, field="rewards")
    if not asked or asked == ("all",):
        return relabelled
    for reward in asked:
        if reward not in relabelled:
            raise StoreError(f"task {task!r} has no relabelled reward {reward!r} (relabelled: "
                             f"{', '.join(relabelled)}); run `dtdata relabel {store.path} --reward {reward}` first",
                             file=store.path, field="rewards")
    return list(asked)


def is_current(store: Store, task: str, reward: str, params: RT.ReturnParams) -> bool:
    """Whether the reward's return columns exist, are current and were computed with these parameters."""
    meta = store.meta(task)
    record = meta.returns.get(reward)
    if record is None or meta.returns_stale_reason(reward) is not None:
        return False
    return {k: v for k, v in record.items() if k != "basis"} == params.describe()


def compute_task(store: Store, txn: Transaction, task: str, rewards: list[str],
                 params: RT.ReturnParams) -> list[TaskReturns]:
    """Stage the return columns of `rewards` into every steps part of a task and record them."""
    meta = store.meta(task)
    txn.reads(task, files=[f.part for f in meta.files()])  # a relabel meanwhile would make them stale
    cols = [S.STEP, *(S.reward_column(r) for r in rewards)]
    stats = {r: {"episodes": 0, "steps": 0, "g0": 0.0, "boot": 0} for r in rewards}
    for entry in meta.files():
        pieces: dict[str, list[np.ndarray]] = {f.name: [] for r in rewards for f in S.returns_fields(r)}
        for group in store.iter_part_row_groups(entry.part, [S.EPISODE, *cols]):
            offsets = _offsets(group, store.path / entry.part)
            for reward in rewards:
                values = _rewards(group, reward, offsets, store.path / entry.part)
                g = RT.discounted_returns(values, offsets, params.gamma)
                ns = RT.nstep_returns(values, offsets, params.gamma, params.n)
                for f, arr in zip(S.returns_fields(reward), (g, ns.ret, ns.bootstrap, ns.discount), strict=True):
                    pieces[f.name].append(arr)
                s = stats[reward]
                s["episodes"] += len(offsets) - 1
                s["steps"] += len(values)
                s["g0"] += float(g[offsets[:-1]].sum())
                s["boot"] += int(np.count_nonzero(ns.discount > 0))
        types = {f.name: f.type for r in rewards for f in S.returns_fields(r)}
        txn.set_step_columns(entry.part, {
            name: pa.chunked_array([pa.array(a, types[name]) for a in arrs], types[name])
            for name, arrs in pieces.items()})
    for reward in rewards:
        txn.record_returns(task, reward, params.describe())
    log.info("returns of %s: %s with gamma %g, n %d", task, ", ".join(rewards), params.gamma, params.n)
    return [TaskReturns(task, r, False, s["episodes"], s["steps"], params.gamma, params.n,
                        s["g0"] / s["episodes"] if s["episodes"] else None,
                        s["boot"] / s["steps"] if s["steps"] else None) for r, s in stats.items()]


def _up_to_date(store: Store, task: str, reward: str, params: RT.ReturnParams) -> TaskReturns:
    eps = store.episodes(task, [S.EPISODE, "length"])
    return TaskReturns(task, reward, True, eps.height, int(eps["length"].sum()), params.gamma, params.n, None, None)


def _offsets(group: pa.Table, where: Path) -> np.ndarray:
    """Episode boundaries of a row group, checked: each episode's steps are 0, 1, ..., N-1 in order."""
    ids = group[S.EPISODE].to_numpy()
    steps = group[S.STEP].to_numpy()
    runs = episode_runs(ids)
    for lo, hi in runs:
        if not np.array_equal(steps[lo:hi], np.arange(hi - lo)):
            bad = int(np.flatnonzero(steps[lo:hi] != np.arange(hi - lo))[0])
            raise StoreError(f"steps are not 0..{hi - lo - 1} in order (row {bad} holds step {steps[lo + bad]})",
                             file=where, episode=int(ids[lo]), field=S.STEP)
    if len({int(ids[lo]) for lo, _ in runs}) != len(runs):
        raise StoreError("an episode's steps are not contiguous", file=where, field=S.EPISODE)
    return np.array([0, *(hi for _, hi in runs)], dtype=np.int64)


def _rewards(group: pa.Table, reward: str, offsets: np.ndarray, where: Path) -> np.ndarray:
    column = S.reward_column(reward)
    values = group[column].to_numpy(zero_copy_only=False).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        row = int(bad[0])
        episode = int(group[S.EPISODE][row].as_py())
        step = int(group[S.STEP][row].as_py())
        raise StoreError(f"reward is {values[row]} at step {step}; returns need finite rewards",
                         file=where, episode=episode, field=column)
    return values
