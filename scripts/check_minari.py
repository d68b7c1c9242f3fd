"""Check a `dtdata export --format minari` dataset with Minari's and d3rlpy's own code (run in the .venv-minari of
`make check-minari`, with MINARI_DATASETS_PATH set to the export's --out).

- `minari.load_dataset(ID)` reads it; every episode is compared with the store (read here with pyarrow alone, not
  through dtdata): observations (obs[0..L-1] and next_obs[L-1]), actions, rewards, terminations, truncations,
  infos (success, MuJoCo state) and the episode metadata, L the steps up to the first success;
- Minari's sampling (`sample_episodes` after `set_seed`) and `filter_episodes` by a percentile of the episodes'
  metadata give the expected episodes;
- d3rlpy builds its `MDPDataset` from the Minari episodes as its `get_minari` does (which also needs
  `recover_environment`, and robosuite's environments are not Gymnasium's), and IQL and CQL run a few training
  steps on it with finite losses.
Exits 1 on any mismatch.

    python scripts/check_minari.py STORE DATASET_ID [--reward semi-sparse] [--percentile 50] [--steps 20]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import minari
import numpy as np
import pyarrow.parquet as pq


def store_episode(store: Path, task: str, entry: dict, episode: int, columns: list[str]) -> dict[str, np.ndarray]:
    """One episode's columns from the store's steps part (and frames part), sorted by step."""
    specs = json.loads((store / "dtdata.json").read_text())["tasks"][task]["columns"]
    steps = pq.read_table(store / entry["part"], filters=[("episode", "=", episode)])
    order = np.argsort(steps["step"].to_numpy())
    out = {}
    heavy = [c for c in columns if c not in steps.column_names]
    for c in columns:
        if c in steps.column_names:
            out[c] = np.stack([np.asarray(v) for v in steps[c].to_pylist()])[order]
    if heavy:
        frames = pq.read_table(store / entry["frames"]["part"], filters=[("episode", "=", episode)])
        forder = np.argsort(frames["step"].to_numpy())
        for c in heavy:
            shape = tuple(specs[c]["shape"])
            out[c] = np.stack([np.frombuffer(b, np.uint8).reshape(shape) for b in frames[c].to_pylist()])[forder]
    return out


def check_all(ds, store: Path, task: str, reward_col: str) -> tuple[int, dict]:
    """Every episode against the store; the largest differences seen, and the number of problems."""
    manifest = json.loads((store / "dtdata.json").read_text())["tasks"][task]
    entries = {e["name"]: e for e in manifest["files"]}
    keys = list(ds.observation_space.spaces)
    specs = manifest["columns"]
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    worst = {"obs": 0.0, "action": 0.0, "reward": 0.0, "state": 0.0}
    bad = steps = 0
    flags = {"terminated": 0, "truncated": 0}
    for ep, meta in zip(ds.iterate_episodes(), metas, strict=True):
        cols = [f"obs.{k}" for k in keys] + [f"next_obs.{k}" for k in keys] + ["action", "state", "success", reward_col]
        want = store_episode(store, task, entries[meta["source_file"]], int(meta["dtdata_episode"]), cols)
        n = len(want["action"])
        hit = np.flatnonzero(want["success"])
        length = int(hit[0]) + 1 if len(hit) else n
        steps += len(ep)
        if len(ep) != length or meta["total_steps"] != length or meta["length"] != n:
            print(f"episode {ep.id}: {len(ep)} steps, expected {length} (of {n} recorded)")
            bad += 1
            continue
        for k in keys:
            o = ep.observations[k]
            want_obs = np.concatenate([want[f"obs.{k}"][:length], want[f"next_obs.{k}"][length - 1:length]])
            if o.shape != want_obs.shape or o.dtype != np.dtype(specs[f"obs.{k}"]["dtype"]):
                print(f"episode {ep.id}: observations[{k!r}] {o.dtype}{list(o.shape)}, the store's "
                      f"{specs[f'obs.{k}']['dtype']}{list(want_obs.shape)}")
                bad += 1
            worst["obs"] = max(worst["obs"], float(np.abs(o.astype(np.float64) - want_obs).max()))
        worst["action"] = max(worst["action"], float(np.abs(ep.actions - want["action"][:length]).max()))
        worst["reward"] = max(worst["reward"], float(np.abs(ep.rewards - want[reward_col][:length]).max()))
        state = ep.infos["state"]
        worst["state"] = max(worst["state"], float(np.abs(state[:length] - want["state"][:length]).max()))
        if length < n:
            worst["state"] = max(worst["state"], float(np.abs(state[length] - want["state"][length]).max()))
        elif not np.isnan(state[length]).all():
            print(f"episode {ep.id}: a final state where none is recorded")
            bad += 1
        ended = bool(len(hit))
        checks = {
            "terminations": ep.terminations.tolist() == [False] * (length - 1) + [ended],
            "truncations": ep.truncations.tolist() == [False] * (length - 1) + [not ended],
            "infos success": ep.infos["success"].tolist() == [False, *want["success"][:length].tolist()],
            "metadata success": meta["success"] == ended and meta["success_step"] == (length if ended else 0),
        }
        for name in (k for k, ok in checks.items() if not ok):
            print(f"episode {ep.id}: {name} differ from the store's")
            bad += 1
        flags["terminated" if ended else "truncated"] += 1
    print(f"minari.load_dataset: {len(metas)} episodes, {steps} steps ({ds.total_steps} in the metadata), "
          f"{flags['terminated']} terminated at a success, {flags['truncated']} truncated; largest difference from "
          f"the store: obs {worst['obs']:.3g}, action {worst['action']:.3g}, reward {worst['reward']:.3g}, "
          f"MuJoCo state {worst['state']:.3g} (obs keys: {', '.join(keys)})")
    bad += int(steps != ds.total_steps or any(v != 0 for v in worst.values()))
    return bad, {m["id"]: m for m in metas}


def check_sampling_and_filter(ds, metas: dict, reward: str, percentile: float) -> int:
    bad = 0
    ds.set_seed(7)
    first = [int(e.id) for e in ds.sample_episodes(5)]
    ds.set_seed(7)
    again = ds.sample_episodes(5)
    bad += int([int(e.id) for e in again] != first or len(set(first)) != 5)
    for e in again:  # a sampled episode is the same episode read in order
        ref = ds[int(np.flatnonzero(ds.episode_indices == e.id)[0])]
        bad += int(not np.array_equal(e.rewards, ref.rewards) or not np.array_equal(e.actions, ref.actions))
    col = f"percentile.{reward.replace('-', '_')}"
    want = sorted(i for i, m in metas.items() if m[col] >= percentile)
    picked = ds.filter_episodes(lambda ep: metas[ep.id][col] >= percentile)
    got = sorted(int(i) for i in picked.episode_indices)
    sources = sorted({metas[i]["source"] for i in got})
    steps = sum(int(metas[i]["total_steps"]) for i in want)
    print(f"sample_episodes(5) with set_seed(7): episodes {first}, the same twice; filter_episodes({col} >= "
          f"{percentile:g}): {len(got)} of {len(metas)} episodes (sources {', '.join(sources)}), "
          f"{picked.total_steps} steps (expected {len(want)} episodes, {steps} steps)")
    return bad + int(got != want or picked.total_steps != steps)


def d3rlpy_dataset(ds):
    """d3rlpy's MDPDataset from Minari episodes, as d3rlpy.datasets.get_minari builds it, the Dict observations
    flattened in key order; Minari episodes hold L+1 observations, d3rlpy's the L before each action."""
    from d3rlpy.dataset import MDPDataset

    keys = sorted(ds.observation_space.spaces)
    obs, act, rew, term, trunc = [], [], [], [], []
    for ep in ds.iterate_episodes():
        obs.append(np.concatenate([ep.observations[k][:-1].reshape(len(ep), -1) for k in keys], axis=1))
        act.append(ep.actions)
        rew.append(ep.rewards)
        term.append(ep.terminations)
        trunc.append(ep.truncations)
    return MDPDataset(observations=np.concatenate(obs).astype(np.float32), actions=np.concatenate(act),
                      rewards=np.concatenate(rew), terminals=np.concatenate(term), timeouts=np.concatenate(trunc))


def check_d3rlpy(ds, steps: int) -> int:
    import logging

    import d3rlpy
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))  # d3rlpy's info lines

    d3rlpy.seed(0)
    dataset = d3rlpy_dataset(ds)
    keys = sorted(ds.observation_space.spaces)
    worst, truncated = 0.0, 0
    for mine, ep in zip(dataset.episodes, ds.iterate_episodes(), strict=True):
        flat = np.concatenate([ep.observations[k][:-1].reshape(len(ep), -1) for k in keys], axis=1)
        worst = max(worst, float(np.abs(mine.observations - flat.astype(np.float32)).max()),
                    float(np.abs(mine.actions - ep.actions).max()),
                    float(np.abs(mine.rewards.reshape(-1) - ep.rewards).max()))
        truncated += int(not mine.terminated)
    # d3rlpy counts a truncated episode's last step as no transition (it has no next observation there)
    transitions = dataset.transition_count
    print(f"d3rlpy MDPDataset: {dataset.size()} episodes ({truncated} not terminated), {transitions} transitions "
          f"(Minari: {ds.total_episodes} episodes, {ds.total_steps} steps); largest difference of its episodes' "
          f"observations, actions and rewards from Minari's: {worst:.3g}")
    bad = int(dataset.size() != ds.total_episodes or transitions != ds.total_steps - truncated or worst != 0)
    configs = {"IQL": d3rlpy.algos.IQLConfig(batch_size=64), "CQL": d3rlpy.algos.CQLConfig(batch_size=64)}
    for name, config in configs.items():
        algo = config.create(device="cpu:0")
        losses = {}
        for _epoch, metrics in algo.fitter(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
                                           save_interval=10**9, experiment_name=f"check-minari-{name}",
                                           with_timestamp=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory()):
            losses = metrics
        losses = {k: float(v) for k, v in losses.items() if not k.startswith("time_")}
        finite = bool(losses) and all(np.isfinite(v) for v in losses.values())
        batch = np.concatenate([e.observations for e in dataset.episodes])[:4]
        action = algo.predict(batch)
        print(f"d3rlpy {name}: {steps} training steps, last losses "
              f"{ {k: round(v, 4) for k, v in losses.items()} }; predict -> {action.shape}")
        bad += int(not finite or action.shape != (4, ds.action_space.shape[0]) or not np.isfinite(action).all())
    return bad


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("store", type=Path)
    p.add_argument("dataset_id")
    p.add_argument("--reward", default="semi-sparse")
    p.add_argument("--task", default="lift")
    p.add_argument("--percentile", type=float, default=50.0)
    p.add_argument("--steps", type=int, default=20, help="d3rlpy training steps per algorithm (0: skip d3rlpy)")
    a = p.parse_args()
    ds = minari.load_dataset(a.dataset_id)
    print(f"minari {minari.__version__}: load_dataset({a.dataset_id!r}) -> {ds.total_episodes} episodes, "
          f"{ds.total_steps} steps, minari_version {ds.minari_version}, env_spec {ds.env_spec}")
    print(f"observation_space {ds.observation_space}; action_space {ds.action_space}")
    print("ds[0]:", ds[0])
    reward_col = f"reward.{a.reward.replace('-', '_')}"
    bad, metas = check_all(ds, a.store, a.task, reward_col)
    bad += check_sampling_and_filter(ds, metas, a.reward, a.percentile)
    if a.steps > 0:
        bad += check_d3rlpy(ds, a.steps)
    print("OK" if bad == 0 else f"FAILED ({bad} problems)")
    return int(bad != 0)


if __name__ == "__main__":
    sys.exit(main())
