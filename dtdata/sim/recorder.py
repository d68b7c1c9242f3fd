"""Recording scripted rollouts in robosuite: the simulator half of `dtdata generate`.

A `Recorder` owns one env and the model variants it has built, and records an `Episode` from an `EpisodeSpec`
alone (`rollout` steps the scripted policy, `extract` reads observations, rewards and success from the
recorded states as robomimic's dataset_states_to_obs.py does). `init_worker` / `record_in_worker` run it in a
process pool. Writing the files (robomimic layout, masks) stays in pipelines/generate.py.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata.sim import scripted, stepper

SOURCE_CODE = {"ph": 0, "mh": 1, "mg": 2}  # folded into every episode's seed


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything one episode depends on: it is recorded identically in any process, in any order."""

    task: str
    source: str
    index: int
    seed: int
    skill: Any  # dtdata.sim.scripted.Skill
    max_steps: int
    stop_after_success: int  # steps recorded after the first success; -1 records to max_steps
    variant: int = 0  # which of the file's model variants (object sizes) the episode runs on


@dataclass
class Episode:
    spec: EpisodeSpec
    model_file: str
    states: np.ndarray  # [N, 1+nq+nv] float64, before actions[t]
    actions: np.ndarray  # [N, 7] float64 in [-1, 1]
    final_state: np.ndarray  # [1+nq+nv] the state after the last action, s_N
    # what extract() reads from the states, as robomimic's dataset_states_to_obs.py does:
    rewards: np.ndarray | None = None  # [N] float64, env.reward() at s_{t+1}, reward_shaping False
    rewards_dense: np.ndarray | None = None  # [N] float64, the same with reward_shaping True (--shaped)
    success: np.ndarray | None = None  # [N] bool, the task's check at s_{t+1}
    obs: dict[str, np.ndarray] = field(default_factory=dict)  # key -> [N+1, ...]: states[0..N-1] and s_N
    seconds: float = 0.0


_RECORDER: Recorder | None = None


def init_worker(task: str) -> None:
    global _RECORDER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _RECORDER = Recorder(task)


def record_in_worker(spec: EpisodeSpec) -> Episode:
    assert _RECORDER is not None
    return _RECORDER.record(spec)


class Recorder:
    """One env and the model variants it has built; records episodes from their specs alone.

    Building an episode's own model XML costs two compiles (robosuite's, then the recorded XML's), about
    0.3 s: more than a fast expert episode. So each file draws its object sizes for `MODEL_VARIANTS` models
    and episodes reuse them; placement and joint noise are drawn per episode on a soft reset.
    """

    def __init__(self, task: str) -> None:
        from dtdata.sim.env import default_env_args, make_env

        self.task = task
        # The make-time seed only fixes the env's start-up draws: every model and episode reseeds.
        self.env = make_env(default_env_args(task, reward_shaping=False), seed=0)
        self._xml: dict[tuple[int, str, int], str] = {}
        self._loaded: tuple[int, str, int] | None = None

    def _reseed(self, *key: int) -> None:
        # Reseeding the env's generator in place reaches every sampler holding it (object size, placement,
        # joint noise), whatever happened in this env before.
        self.env.rng.bit_generator.state = np.random.default_rng(list(key)).bit_generator.state

    def load_variant(self, spec: EpisodeSpec) -> str:
        """Load the model of `spec`'s variant (built on first use) and return its recorded XML."""
        from dtdata.sim.env import hard_reset, model_xml, restore_model

        key = (spec.seed, spec.source, spec.variant)
        if key not in self._xml:
            self._reseed(spec.seed, SOURCE_CODE[spec.source], spec.variant, 3)
            hard_reset(self.env)  # builds the model from freshly drawn object sizes
            self._xml[key] = model_xml(self.env)
            self._loaded = None
        if self._loaded != key:
            # Run on the model compiled from the recorded XML: it differs from the live one in the last
            # digits, enough to change contact-heavy steps, and a file should replay its own dynamics.
            restore_model(self.env, self._xml[key])
            self._loaded = key
        return self._xml[key]

    def record(self, spec: EpisodeSpec) -> Episode:
        from dtdata.sim import env as sim

        started = time.perf_counter()
        env = self.env
        model_file = self.load_variant(spec)
        self._reseed(spec.seed, SOURCE_CODE[spec.source], spec.index, 0)
        env.hard_reset = False
        env.reset()  # soft: fresh sim data, controllers and gripper; object placement and joint noise drawn
        sim.refresh_controllers(env)
        ep = rollout(env, spec, model_file)
        extract(env, ep)
        ep.seconds = time.perf_counter() - started
        return ep


def rollout(env: Any, spec: EpisodeSpec, model_file: str) -> Episode:
    """Run `spec`'s policy from the env's current state until it stops; what is read from states is extract's."""
    from dtdata.sim import env as sim

    code = SOURCE_CODE[spec.source]
    policy = scripted.PickPolicy(spec.skill, np.random.default_rng([spec.seed, code, spec.index, 1]),
                                 scripted.task_geometry(env, spec.task))
    states, actions = [], []
    first_success: int | None = None
    for t in range(spec.max_steps):
        states.append(sim.get_state(env))
        action = policy.act(*scripted.task_inputs(env, spec.task))
        stepper.step(env, action)
        actions.append(action)
        if first_success is None and sim.check_success(env):
            first_success = t
        if first_success is not None and t - first_success >= spec.stop_after_success >= 0:
            break
    return Episode(spec, model_file, np.array(states), np.array(actions, dtype=np.float64),
                   final_state=sim.get_state(env))


def extract(env: Any, ep: Episode) -> None:
    """Observations, rewards and success of every recorded state, as dataset_states_to_obs.py reads them.

    From freshly reset sim data (zero ctrl) with the observation cache a model load leaves, each state is set
    and forwarded and read once (sim.env OBS_MODES "robomimic"); the rewards are env.reward() of s_{t+1}, the
    final one of the true s_N.
    """
    from dtdata.sim import env as sim

    states = np.concatenate([ep.states, ep.final_state[None]])
    env.sim.reset()
    sim.prime_observations(env)
    rows, sparse, dense, success = [], [], [], []
    for k, state in enumerate(states):
        sim.set_state(env, state)
        rows.append(sim.observe(env, "robomimic"))
        if k > 0:
            sparse.append(sim.read_reward(env, shaped=False))
            dense.append(sim.read_reward(env, shaped=True))
            success.append(bool(sim.check_success(env)))
    ep.obs = {key: np.stack([r[key] for r in rows]) for key in rows[0]}
    ep.rewards, ep.rewards_dense, ep.success = np.array(sparse), np.array(dense), np.array(success)
