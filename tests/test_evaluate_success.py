"""Evaluation episodes that succeed, and evaluation windows that slide.

A scripted expert plays an evaluation seed from the very initial state evaluation sets up; its actions are
then replayed by the evaluation loop itself (an actor in place of the trained policy, acting on the same
windows). So the loop plays a known successful episode: it must stop at the first success, report its step,
and the rewards it computes online must be exactly what `dtdata relabel` computes from the recorded rollout.
The windows the loop hands the actor, on episodes far longer than the context, must be the training
sampler's windows of the recorded episode.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dtdata import rewards as R
from dtdata.io.store import Store
from dtdata.pipelines import evaluate as E
from dtdata.pipelines import train as T
from dtdata.sim import rollout as RO

SEED = 11
CONTEXT = 4  # far shorter than the episodes: every window after the 4th evicts a step
AFTER = 8  # expert actions kept past the first success, which the loop must never play


@pytest.fixture(scope="module")
def run_dir(generated_store, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval_success")
    store = root / "store"
    shutil.copytree(generated_store, store)
    out = root / "run"
    T.run(T.TrainPipelineConfig(inputs=(store,), out=out, model="dt", context=CONTEXT, steps=3, batch_size=8,
                                warmup_steps=1, device="cpu", eval_episodes=0))
    return out


def rollout_spec(run_dir: Path, horizon: int) -> RO.RolloutSpec:
    """The spec `dtdata evaluate` builds for a run (p95 target)."""
    from dtdata.learn.trainer import load_policy

    info = E.read_run(run_dir)
    checkpoint = run_dir / info.checkpoint
    _, meta = load_policy(checkpoint)
    data = info.data
    return RO.RolloutSpec(checkpoint=str(checkpoint), env_args=info.env_args, obs_keys=tuple(data["obs_keys"]),
                          reward=data["reward"], reward_params=E.reward_params(data["reward_definition"]),
                          horizon=horizon, target_return=E.resolve_target("p95", meta.target_return))


def expert_actions(spec: RO.RolloutSpec, seed: int, task: str = "lift") -> tuple[np.ndarray, int]:
    """The scripted expert's actions from the evaluation's initial state of `seed` (as float32, as a policy
    emits them), AFTER steps past its first success; and that success's 1-based step."""
    from dtdata.sim import env as sim
    from dtdata.sim import scripted

    env = sim.make_env(spec.env_args, reward_shaping=True, seed=0)
    ep = RO.EpisodeRollout(seed=seed, target_return=0.0)
    RO._begin(env, ep, spec.obs_mode)
    policy = scripted.PickPolicy(scripted.EXPERT, np.random.default_rng(seed), scripted.task_geometry(env, task))
    first = None
    while ep.length < spec.horizon and (first is None or ep.length < first + AFTER):
        action = policy.act(*scripted.task_inputs(env, task)).astype(np.float32).astype(np.float64)
        RO._step(env, ep, action, spec.obs_mode)
        if first is None and ep.success[-1]:
            first = ep.length
    env.close()
    assert first is not None, "the scripted expert did not succeed: pick another seed"
    return np.stack(ep.actions), first


class ActionReplay:
    """An actor that plays recorded actions in order (one env), then zeros, and keeps every window it is given."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = actions.astype(np.float32)
        self.windows: list[dict[str, np.ndarray]] = []

    def act(self, **window):
        import torch

        self.windows.append({k: v.numpy().copy() for k, v in window.items()})
        t = len(self.windows) - 1
        return torch.from_numpy(self.actions[t][None].copy() if t < len(self.actions) else np.zeros((1, 7), np.float32))


@pytest.fixture(scope="module")
def played(run_dir):
    spec = rollout_spec(run_dir, horizon=150)
    actions, first = expert_actions(spec, SEED)
    actor = ActionReplay(actions)
    (episode,) = RO.rollout_seeds(spec, [SEED], actor=actor)
    return spec, actions, first, actor, episode


def test_episode_ends_at_its_first_success(played):
    spec, actions, first, actor, ep = played
    assert first < spec.horizon and len(actions) == first + AFTER
    assert ep.success_step == first and ep.length == first and len(actor.windows) == first
    assert ep.success == [False] * (first - 1) + [True]
    row = ep.row()
    assert row.success and row.success_step == first and row.length == first
    np.testing.assert_array_equal(np.stack(ep.actions), actions[:first])


def test_online_semi_sparse_bonus(played):
    spec, _, first, _, ep = played
    assert spec.reward == "semi-sparse" and spec.reward_params.base == "dense"
    bonus = spec.reward_params.horizon - first  # H - (t* + 1) with t* = first - 1
    assert bonus > 0
    want = list(ep.dense)
    want[-1] += bonus
    assert ep.reward == want  # exactly: the base reward everywhere, the bonus once, at the first success
    assert ep.ret == pytest.approx(sum(ep.dense) + bonus, rel=1e-12)


def test_online_rewards_equal_relabel_exactly(played, run_dir, tmp_path):
    """Every registry reward the loop computed online == what `dtdata relabel` gets from the recorded states."""
    from dtdata import schemas as S
    from dtdata.pipelines import relabel

    spec, _, first, _, ep = played
    rollouts = E.write_rollouts(tmp_path, "lift", spec, [ep])
    columns = [S.reward_column(name) for name in R.REWARDS] + [S.SUCCESS]
    online = Store.open(rollouts).read_steps("lift", columns)
    assert Store.open(rollouts).episodes("lift")["success_step"].to_list() == [first]
    manifest = json.loads((rollouts / "dtdata.json").read_text())
    manifest["tasks"]["lift"]["rewards"] = {}  # forget the online rewards, so that relabel recomputes them
    (rollouts / "dtdata.json").write_text(json.dumps(manifest))
    relabel.run(relabel.RelabelConfig(rollouts, rewards=tuple(R.REWARDS), params=spec.reward_params))
    replayed = Store.open(rollouts).read_steps("lift", columns)
    for col in columns:
        assert replayed[col].to_pylist() == online[col].to_pylist(), col
    assert replayed[S.reward_column(spec.reward)].to_pylist() == ep.reward


def test_sliding_windows_are_the_training_samplers(played, run_dir, tmp_path):
    """On an episode ~10x the context, every window the loop acted on (evicting the oldest step once full) is
    the training sampler's window at that step of the recorded rollout, read back as training reads a store."""
    from dtdata.learn.trainer import load_policy
    from dtdata.learn.windows import EpisodeArrays, WindowSampler
    from dtdata.pipelines.train.training_data import DataSpec, load

    spec, _, first, actor, ep = played
    assert first > 5 * CONTEXT
    _, meta = load_policy(Path(spec.checkpoint))
    data = load(Store.open(E.write_rollouts(tmp_path, "lift", spec, [ep])), DataSpec(reward=spec.reward)).arrays
    # The loop's return-to-go counts down from the target; the sampler's from the episode's return: the same
    # windows once the last reward carries the difference.
    rewards = data.rewards.astype(np.float64)
    rewards[-1] += spec.target_return - rewards.sum()
    data = EpisodeArrays(data.states, data.actions, rewards, data.offsets)
    sampler = WindowSampler(data, CONTEXT, meta.rtg_scale, meta.normalizer, seed=0)
    offline = sampler.windows_at(np.zeros(first, np.int64), np.arange(first, dtype=np.int64))
    online = {k: np.concatenate([w[k] for w in actor.windows]) for k in actor.windows[0]}
    assert online["mask"].all(axis=1)[CONTEXT - 1 :].all() and not online["mask"][0, :-1].any()
    for name in ("timesteps", "mask", "prev_actions"):
        np.testing.assert_array_equal(online[name], getattr(offline, name), err_msg=name)
    np.testing.assert_allclose(online["states"], offline.states, atol=1e-5)
    np.testing.assert_allclose(online["rtg"], offline.rtg, rtol=1e-5, atol=1e-6)
    assert set(online) == {"states", "prev_actions", "rtg", "timesteps", "mask"}  # never the targets a_t


def test_summary_and_eval_json_count_a_played_success_and_a_played_failure(played, run_dir, tmp_path):
    """The scripted success and an episode of zero actions (which never lifts the cube), each played by the
    evaluation loop, through the summary and eval.json's writer: one success of two, at the expert's step."""
    from dtdata.io.runs import EvalRecord, write_eval

    spec, _, first, _, success = played
    short = rollout_spec(run_dir, horizon=10)
    (failure,) = RO.rollout_seeds(short, [SEED + 1], actor=ActionReplay(np.zeros((0, 7))))
    assert not failure.succeeded and failure.length == 10
    config = E.EvaluateConfig(tmp_path, episodes=2, seed=SEED)
    result = E.summarise(config, spec, [success, failure], None, 0.0)
    assert (result.successes, result.success_rate) == (1, 0.5)
    assert result.success_ci95 == E.wilson_interval(1, 2) == pytest.approx((0.0945312, 0.9054688), abs=1e-6)
    info = E.read_run(run_dir)
    write_eval(tmp_path, E._eval_json(result, config, info))
    record = EvalRecord.read(tmp_path)
    assert (record.episodes, record.successes, record.success_step_mean) == (2, 1, float(first))
    assert [r["success_step"] for r in record.raw["rows"]] == [first, None]
    assert [r["length"] for r in record.raw["rows"]] == [first, 10]
