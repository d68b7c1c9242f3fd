"""One env step: dtdata's `sim.stepper.step` against robosuite's own `env.step`, in the same process.

Per task, two envs as dtdata builds them (`sim.env.make_env`), reset alike; each round sets both to the same
state and steps them through the same `steps` actions (uniform in the action box, fixed seed), robosuite's
side then dtdata's, for `repeats` rounds (benchmarks/timing.py). Before the timing, the two sides' states are
checked equal bit for bit after every step of one round: the figure is for the same result. One core.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def _envs(task: str) -> tuple[Any, Any]:
    from dtdata.sim import env as E

    args = E.default_env_args(task, reward_shaping=True)
    a, b = E.make_env(args), E.make_env(args)
    for env in (a, b):
        E.reset(env)
    return a, b


def bench_task(task: str, steps: int, repeats: int) -> dict[str, Any]:
    from benchmarks.timing import alternate, ratio
    from dtdata.sim import env as E
    from dtdata.sim import stepper

    reference, ours = _envs(task)
    start = E.get_state(reference)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, reference.action_dim))
    if stepper._plan(ours) is None:
        raise RuntimeError(f"{task}: sim.stepper does not take its fast path on the env dtdata builds")

    def begin(env: Any) -> None:
        E.set_state(env, start)
        E.restore_controllers(env, initial_state=start, previous_actions=actions[:0])
        env.timestep = 0

    for env in (reference, ours):
        begin(env)
    for t, action in enumerate(actions):
        reference.step(action)
        stepper.step(ours, action)
        if not np.array_equal(E.get_state(reference), E.get_state(ours)) or not np.array_equal(
                reference.sim.data.ctrl, ours.sim.data.ctrl):
            raise RuntimeError(f"{task}: sim.stepper's state differs from env.step's at step {t}")

    def side(step: Any, env: Any) -> float:
        begin(env)
        t0 = time.perf_counter()
        for action in actions:
            step(env, action)
        return time.perf_counter() - t0

    runs = alternate({"robosuite": lambda: side(lambda e, a: e.step(a), reference),
                      "dtdata": lambda: side(stepper.step, ours)}, repeats)
    speed = ratio(runs["robosuite"], runs["dtdata"])
    return {"steps": steps, "repeats": repeats,
            "robosuite_steps_per_s": steps / runs["robosuite"]["median"],
            "robosuite_steps_per_s_best": steps / runs["robosuite"]["min"],
            "dtdata_steps_per_s": steps / runs["dtdata"]["median"],
            "dtdata_steps_per_s_best": steps / runs["dtdata"]["min"],
            "speedup": speed["median"], "speedup_of_best": speed["min"], "runs": runs}


def bench_step(steps: int = 300, repeats: int = 5) -> dict[str, Any]:
    return {task: bench_task(task, steps, repeats) for task in ("lift", "can")}


def section(r: dict[str, Any]) -> list[str]:
    lines = [
        "## One env step (sim.stepper against robosuite's env.step)",
        "",
        "Per task, robosuite's `env.step` and dtdata's `sim.stepper.step` (used by evaluation, generation and "
        "relabel's final step) on two envs built alike, from the same state through the same "
        f"{r['lift']['steps']} actions, {r['lift']['repeats']} alternating rounds, one core; the states were "
        "first checked equal bit for bit after every step. dtdata runs the first of the 25 substeps through "
        "robosuite itself and the rest through the same NumPy and MuJoCo calls without robosuite's controller "
        "layers (dtdata/sim/stepper.py). Steps/s of the medians (`_best`: of the minimums).",
        "",
        "| task | robosuite env.step, steps/s | dtdata, steps/s | speed-up (median) | speed-up (best) |",
        "|---|---|---|---|---|",
    ]
    for task in ("lift", "can"):
        t = r[task]
        lines.append(f"| {task.capitalize()} | {t['robosuite_steps_per_s']:,.0f} | {t['dtdata_steps_per_s']:,.0f} | "
                     f"{t['speedup']:.2f}x | {t['speedup_of_best']:.2f}x |")
    return lines
