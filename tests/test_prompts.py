"""Demonstration prompts (Prompt-DT): the prompted model, prompt segments and their choice, `dtdata train --prompt
K --prompt-from SRC` and `dtdata evaluate --prompt-from SRC`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy import stats
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.learn import prompts as P
from dtdata.learn.model import ModelConfig, Policy
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler, returns_to_go, to_torch
from tests.quality_helpers import add_rewards, make_store

runner = CliRunner()
IDENTITY = Normalizer(np.zeros(3, np.float32), np.ones(3, np.float32))


def episodes(lengths: list[int], first_id: int = 0) -> tuple[EpisodeArrays, np.ndarray]:
    """Steps whose state[0] is the episode id and state[1] the step, so a window or prompt shows its origin."""
    ids = np.arange(first_id, first_id + len(lengths))
    ep = np.repeat(ids, lengths).astype(np.float32)
    step = np.concatenate([np.arange(n) for n in lengths]).astype(np.float32)
    states = np.stack([ep, step, np.ones_like(ep)], axis=1)
    actions = np.stack([step / 10, -step / 10], axis=1).astype(np.float32)
    rewards = (0.5 + step).astype(np.float32)
    return EpisodeArrays(states, actions, rewards, np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)), ids


def test_segments_are_the_pool_episodes_steps():
    data, ids = episodes([6, 2, 4], first_id=10)
    pool = P.PromptPool(data, ids, 3, IDENTITY, rtg_scale=0.5)
    seg = pool.segments(np.array([0, 1, 2]), np.array([4, 1, 2]))
    # episode 10 steps 2..4; episode 11 has 2 steps: left-padded; episode 12 steps 0..2
    assert seg["prompt_mask"].tolist() == [[True] * 3, [False, True, True], [True] * 3]
    assert seg["prompt_states"][:, :, 1].tolist() == [[2, 3, 4], [0, 0, 1], [0, 1, 2]]
    assert seg["prompt_states"][:, :, 0].tolist() == [[10] * 3, [0, 11, 11], [12] * 3]
    rtg = returns_to_go(data.rewards, data.offsets) * 0.5
    np.testing.assert_array_equal(seg["prompt_rtg"][0, :, 0], rtg[2:5])
    np.testing.assert_array_equal(seg["prompt_actions"][2], data.actions[8:11])
    assert not seg["prompt_actions"][1, 0].any() and seg["prompt_rtg"][1, 0, 0] == 0


def test_segment_ends_cover_every_full_segment_alike():
    data, ids = episodes([7, 2])
    pool = P.PromptPool(data, ids, 3, IDENTITY, 1.0)
    rng = np.random.default_rng(0)
    ends = pool.draw_ends(np.zeros(20000, np.int64), rng)
    assert stats.chisquare(np.bincount(ends, minlength=7)[2:]).pvalue > 1e-3 and ends.min() == 2
    assert set(pool.draw_ends(np.ones(50, np.int64), rng).tolist()) == {1}  # shorter than k: its last step


def test_prompts_come_from_other_episodes_uniformly():
    rng = np.random.default_rng(1)
    pool_ids = np.array([3, 5, 8, 9])
    own = np.full(30000, 5)
    chosen = P.other_episodes(own, pool_ids, rng)
    counts = np.bincount(chosen, minlength=4)
    assert counts[1] == 0 and stats.chisquare(counts[[0, 2, 3]]).pvalue > 1e-3
    assert set(P.other_episodes(np.full(100, 7), pool_ids, rng).tolist()) == {0, 1, 2, 3}  # not in the pool
    assert set(P.other_episodes(np.array([3, 3]), np.array([3]), rng).tolist()) == {0}  # nothing else


def test_prompted_sampler_never_prompts_a_window_with_itself():
    data, ids = episodes([5, 6, 4])
    base = WindowSampler(data, 2, 0.1, IDENTITY, seed=0)
    sampler = P.PromptedSampler(base, ids, P.PromptPool(data, ids, 3, IDENTITY, 0.1), seed=0)
    plain = WindowSampler(data, 2, 0.1, IDENTITY, seed=0)
    for _ in range(20):
        w = sampler.sample(64)
        same = plain.sample(64)
        np.testing.assert_array_equal(w.states, same.states)  # the windows are the unprompted sampler's
        own = w.states[:, -1, 0]
        prompt_ep = w.prompt_states[:, -1, 0]
        assert np.all(own != prompt_ep) and w.prompt_mask[:, -1].all()
        assert isinstance(w, P.PromptWindows)


def test_prompt_for_seed_is_fixed_by_the_seed():
    data, ids = episodes([5, 6, 4, 7])
    pool = P.PromptPool(data, ids, 3, IDENTITY, 1.0)
    a, b = P.prompt_for_seed(pool, 7), P.prompt_for_seed(pool, 7)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["prompt_states"].shape == (1, 3, 3)
    picks = {(int(p["prompt_states"][0, -1, 0]), int(p["prompt_states"][0, -1, 1]))
             for p in (P.prompt_for_seed(pool, s) for s in range(40))}
    assert len(picks) > 5


def _batch(cfg: ModelConfig, b: int = 4) -> dict[str, torch.Tensor]:
    data, ids = episodes([8, 9, 7])
    norm = Normalizer.from_data(data.states)
    sampler = P.PromptedSampler(WindowSampler(data, cfg.context, 0.05, norm, 0), ids,
                                P.PromptPool(data, ids, cfg.prompt, norm, 0.05), 0)
    return to_torch(sampler.sample(b))


def test_prompted_policy():
    torch.manual_seed(0)
    cfg = ModelConfig(state_dim=3, act_dim=2, context=3, d_model=16, n_head=2, d_ff=32, n_layer=2, dropout=0.0,
                      head="deterministic", prompt=4)
    policy = Policy(cfg).eval()
    batch = _batch(cfg)
    keys = cfg.input_keys
    out = policy(**{k: batch[k] for k in keys})
    assert out.shape == (4, 3, 2)
    other = dict(batch, prompt_states=batch["prompt_states"] + 1.0)
    assert not torch.allclose(out, policy(**{k: other[k] for k in keys}))  # the prompt is seen
    # garbage in padded prompt steps changes nothing
    masked = dict(batch, prompt_mask=batch["prompt_mask"].clone())
    masked["prompt_mask"][:, 0] = False
    garbage = dict(masked, prompt_states=masked["prompt_states"].clone())
    garbage["prompt_states"][:, 0] = 1e6
    torch.testing.assert_close(policy(**{k: masked[k] for k in keys}), policy(**{k: garbage[k] for k in keys}))
    assert torch.isfinite(policy.loss(batch))
    with pytest.raises(ValueError, match="takes a 4-step prompt"):
        policy(**{k: batch[k] for k in keys if not k.startswith("prompt")})
    unprompted = Policy(ModelConfig(state_dim=3, act_dim=2, context=3, d_model=16, n_head=2, d_ff=32, n_layer=2))
    assert not any(k.startswith("prompt") for k in unprompted.state_dict())  # old checkpoints load as they did
    with pytest.raises(ValueError, match="prompt must be an integer >= 0"):
        ModelConfig(state_dim=3, act_dim=2, context=3, prompt=-1)


# --- the pipelines ----------------------------------------------------------------------------------------

FAST = ["--steps", "4", "--batch-size", "8", "--eval-episodes", "0", "--device", "cpu", "--context", "3"]


@pytest.fixture(scope="module")
def prompted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("prompts")
    store = make_store(tmp, {"ph": [6, 5, 7], "mg": [7, 5, 8]})
    add_rewards(store, {0: 1.0, 1: 2.0, 2: 0.5, 3: 0.25, 4: 0.1, 5: 0.3}, {0: 4, 1: 5, 2: 6})
    out = tmp / "run"
    res = runner.invoke(app, ["train", str(store), "--out", str(out), "--model", "dt", *FAST, "--prompt", "4",
                              "--prompt-from", "ph"])
    assert res.exit_code == 0, res.output
    return store, out


def test_train_records_the_prompt_pool(prompted):
    store, out = prompted
    info = json.loads((out / "run.json").read_text())
    assert info["resolved"]["prompt"] == {"k": 4, "from": "ph", "store": str(store), "task": "lift",
                                          "episodes": [0, 1, 2], "steps": 18}
    assert info["config"]["prompt"] == 4 and info["resolved"]["model_config"]["prompt"] == 4
    payload = torch.load(out / "checkpoint.pt", weights_only=True)
    assert payload["model_config"]["prompt"] == 4 and any(k.startswith("prompt.") for k in payload["model"])


@pytest.mark.parametrize(("args", "message"), [
    (["--model", "bc", "--prompt", "3"], "error: --prompt conditions a DT on a demonstration; --model bc takes none"),
    (["--prompt-from", "ph"], "error: --prompt-from needs --prompt K (the prompt's steps)"),
    (["--prompt", "3", "--mix", "demos:1"], "error: --prompt cannot be combined with --mix or --priority yet"),
    (["--prompt", "3", "--prompt-from", "nope"], "error: --mix: source 'nope' is not demos"),
])
def test_bad_prompt_usage(prompted, tmp_path, args, message):
    store, _ = prompted
    res = runner.invoke(app, ["train", str(store), "--out", str(tmp_path / "bad"), *FAST, *args])
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith(message)
    assert not (tmp_path / "bad").exists()


@pytest.mark.sim  # robosuite runs the rollouts
def test_evaluate_prompts_from_a_chosen_source(prompted):
    """Real robosuite: each episode's prompt is drawn from the named demonstrations by its seed."""
    _, out = prompted
    rows = {}
    for src in ("mg", "ph", None):
        args = ["evaluate", str(out), "--episodes", "2", "--eval-horizon", "6", "--no-record", "--json"]
        res = runner.invoke(app, args + ([] if src is None else ["--prompt-from", src]))
        assert res.exit_code == 0, res.output
        result = json.loads(res.stdout)
        rows[src] = [r["return"] for r in result["rows"]]
        saved = json.loads((out / "eval.json").read_text())
        assert saved["prompt"]["episodes"] == ([3, 4, 5] if src == "mg" else [0, 1, 2])
        assert saved["prompt"]["from"] == (src or "demos")
    assert rows["ph"] == rows[None]  # the recorded pool is ph: the same prompts, the same episodes
    assert rows["mg"] != rows["ph"]  # another demonstration steers the policy elsewhere


def test_evaluate_prompt_from_an_unprompted_run(prompted, tmp_path):
    store, _ = prompted
    out = tmp_path / "plain"
    assert runner.invoke(app, ["train", str(store), "--out", str(out), "--model", "bc", *FAST[:-2]]).exit_code == 0
    res = runner.invoke(app, ["evaluate", str(out), "--episodes", "1", "--prompt-from", "ph"])
    assert res.exit_code == 2
    assert res.stderr == "error: --prompt-from: the run's policy takes no prompt (train it with --prompt K)\n"
