"""How far robosuite's env.step() observations are from each observation semantics (sim.env.OBS_MODES).

Plays scripted episodes (generate's PH expert and MG skills) and, after every env.step, compares the `object`
values step() returned with the same state read fresh (forwarded, two passes) and as robomimic's
dataset_states_to_obs.py reads it (forwarded, one pass over the cache the previous state's read left).
Not a timing: the numbers are deterministic for a seed.

    python -m benchmarks.obs_semantics --task can --episodes 6
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def _diff(a: np.ndarray, b: np.ndarray, task: str) -> np.ndarray:
    """|a - b| per entry, quaternions up to sign (q and -q are one rotation), as relabel's fidelity compares."""
    from dtdata.sim.replay import OBJECT_QUATERNIONS

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.abs(a - b)
    for sl in OBJECT_QUATERNIONS.get(task, []):
        d[sl] = np.minimum(d[sl], np.abs(a[sl] + b[sl]))
    return d


def measure(task: str, episodes: int, seed: int = 0) -> dict:
    from dtdata.pipelines import generate as G
    from dtdata.sim import env as E
    from dtdata.sim import scripted
    from dtdata.sim.recorder import SOURCE_CODE, EpisodeSpec, Recorder

    recorder = Recorder(task)
    env = recorder.env
    diffs: dict[str, list[np.ndarray]] = {"step() vs fresh": [], "step() vs robomimic": [], "robomimic vs fresh": []}
    for i in range(episodes):
        source = "ph" if i % 2 == 0 else "mg"
        skill = scripted.EXPERT if source == "ph" else scripted.sample_mg_skill(np.random.default_rng([seed, i]), i)
        spec = EpisodeSpec(task, source, i, seed, skill, G.MAX_STEPS[task][source], 3, variant=0)
        recorder.load_variant(spec)
        recorder._reseed(seed, SOURCE_CODE[source], i, 0)
        env.hard_reset = False
        env.reset()
        E.refresh_controllers(env)
        E.prime_observations(env)
        E.observe(env, "robomimic")
        policy = scripted.PickPolicy(skill, np.random.default_rng([seed, i, 1]), scripted.task_geometry(env, task))
        for _ in range(spec.max_steps):
            cache = E.observation_cache(env)
            raw, _, _, _ = env.step(policy.act(*scripted.task_inputs(env, task)))
            stepped = np.array(raw["object-state"])
            env.sim.forward()
            fresh = E.observe(env, "fresh")["object"]
            E.restore_observation_cache(env, cache)
            single = E.observe(env, "robomimic")["object"]
            diffs["step() vs fresh"].append(_diff(stepped, fresh, task))
            diffs["step() vs robomimic"].append(_diff(stepped, single, task))
            diffs["robomimic vs fresh"].append(_diff(single, fresh, task))
            if env._check_success():
                break
    out = {"task": task, "episodes": episodes, "steps": len(diffs["step() vs fresh"])}
    halves = {"can-to-eef pos [0:3]": slice(0, 3), "can-to-eef quat [3:7]": slice(3, 7),
              "can pos [7:10]": slice(7, 10), "can quat [10:14]": slice(10, 14)} if task == "can" else {
        "object": slice(None)}
    for name, rows in diffs.items():
        d = np.stack(rows)
        for part, sl in halves.items():
            per_step = d[:, sl].max(axis=1)
            out[f"{name}: {part}"] = {"median": float(np.median(per_step)), "max": float(per_step.max())}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="can")
    parser.add_argument("--episodes", type=int, default=6)
    args = parser.parse_args()
    print(json.dumps(measure(args.task, args.episodes), indent=2))


if __name__ == "__main__":
    main()
