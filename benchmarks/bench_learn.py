"""Benchmarks of dtdata.learn against reference implementations, run in one process on the same data.

- `bench_sampler`: WindowSampler vs a per-item sampler built the way robomimic's SequenceDataset builds
  windows (index map -> episode and offset, slice each key from a dict of per-episode arrays, pad, one dict
  per item, collate with np.stack), and the sampler's share of one training step at the same batch.
- `bench_train`: training throughput (forward + backward + AdamW step) of our Policy vs Hugging Face
  `transformers.DecisionTransformerModel` at the same sizes, batch and context. `transformers` is optional.

Run: `python -m benchmarks.bench_learn` (prints a markdown table). Each side is timed `repeats` times,
alternating with the others (benchmarks/timing.py); figures are medians, `_best` ones minimums.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch

from benchmarks.timing import alternate, per_call
from dtdata.learn.model import SIZES, ModelConfig, Policy
from dtdata.learn.windows import EpisodeArrays, Normalizer, Windows, WindowSampler, returns_to_go, to_torch

SKIPPED_HF = "skipped (pip install -e .[bench])"


def synthetic_data(
    n_episodes: int, length: int, state_dim: int, act_dim: int, seed: int = 0
) -> EpisodeArrays:
    rng = np.random.default_rng(seed)
    total = n_episodes * length
    return EpisodeArrays(
        states=rng.normal(size=(total, state_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(total, act_dim)).astype(np.float32),
        rewards=rng.random(total).astype(np.float32),
        offsets=np.arange(0, total + 1, length, dtype=np.int64),
    )


# robomimic's low-dim Lift observation: object (10), robot0_eef_pos (3), robot0_eef_quat (4),
# robot0_gripper_qpos (2) = 19 values; the reference keeps them as separate keys, as robomimic does.
LIFT_OBS_KEYS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


class PerItemSampler:
    """Windows built one at a time, as robomimic's SequenceDataset.get_item + default collate do.

    Per item: index map -> (episode, index in episode); per key ("obs/<name>" or a dataset key) look the
    episode's array up in a dict cache, slice [begin, end], pad to K, build a pad mask; normalise each obs key;
    one dict per item; then collate every key with np.stack. Returns-to-go and previous actions are
    precomputed per episode (as a loader with an RTG hack would), so only the windowing is measured.
    """

    def __init__(
        self,
        data: EpisodeArrays,
        context: int,
        rtg_scale: float,
        normalizer: Normalizer,
        obs_keys: dict[str, int],
    ) -> None:
        if sum(obs_keys.values()) != data.states.shape[1]:
            raise ValueError(f"obs_keys cover {sum(obs_keys.values())} of {data.states.shape[1]} state dims")
        self.context = context
        bounds = np.cumsum([0, *obs_keys.values()])
        spans = {k: (int(bounds[i]), int(bounds[i + 1])) for i, k in enumerate(obs_keys)}  # key -> columns
        self.norm = {k: (normalizer.mean[a:b], normalizer.std[a:b]) for k, (a, b) in spans.items()}
        rtg = returns_to_go(data.rewards, data.offsets) * np.float32(rtg_scale)
        self.cache: dict[str, dict[str, dict[str, np.ndarray] | np.ndarray]] = {}
        self.index_to_demo: dict[int, str] = {}
        self.demo_start: dict[str, int] = {}
        for i in range(data.n_episodes):
            lo, hi = int(data.offsets[i]), int(data.offsets[i + 1])
            demo, actions = f"demo_{i}", data.actions[lo:hi]
            obs = {k: data.states[lo:hi, a:b] for k, (a, b) in spans.items()}
            prev = np.concatenate([np.zeros_like(actions[:1]), actions[:-1]])
            self.cache[demo] = {"obs": obs, "actions": actions, "prev_actions": prev, "rtg": rtg[lo:hi, None]}
            self.demo_start[demo] = lo
            for g in range(lo, hi):
                self.index_to_demo[g] = demo

    def _dataset_for_ep(self, demo: str, key: str) -> np.ndarray:
        if "/" in key:
            group, name = key.split("/")
            return self.cache[demo][group][name]
        return self.cache[demo][key]

    def _sequence(
        self, demo: str, end: int, keys: tuple[str, ...]
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        begin = max(0, end - self.context + 1)
        begin_pad = max(0, self.context - 1 - end)
        seq = {}
        for key in keys:
            x = self._dataset_for_ep(demo, key)[begin : end + 1]
            seq[key] = np.concatenate([np.zeros((begin_pad, *x.shape[1:]), x.dtype), x]) if begin_pad else x
        pad_mask = np.array([0] * begin_pad + [1] * (end + 1 - begin), dtype=bool)
        return seq, pad_mask

    def get_item(self, index: int) -> dict[str, np.ndarray]:
        demo = self.index_to_demo[index]
        end = index - self.demo_start[demo]
        item, mask = self._sequence(demo, end, ("actions", "prev_actions", "rtg"))
        obs, _ = self._sequence(demo, end, tuple(f"obs/{k}" for k in self.norm))
        for key, x in obs.items():
            mean, std = self.norm[key.split("/")[1]]
            obs[key] = np.where(mask[:, None], (x - mean) / std, 0).astype(np.float32)
        item["states"] = np.concatenate(list(obs.values()), axis=-1)
        local = np.arange(end - self.context + 1, end + 1)
        item["timesteps"] = np.where(local >= 0, local, 0)
        item["mask"] = mask
        return item

    def windows_at(self, indices: np.ndarray) -> Windows:
        items = [self.get_item(int(i)) for i in indices]
        return Windows(**{k: np.stack([it[k] for it in items]) for k in items[0]})


def _train_step(model: torch.nn.Module, loss_fn: Callable[[], torch.Tensor]) -> Callable[[], None]:
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.1)

    def step() -> None:
        loss = loss_fn()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        optimizer.step()

    return step


def bench_sampler(
    n_episodes: int = 300,
    length: int = 150,
    state_dim: int = 19,
    act_dim: int = 7,
    context: int = 20,
    batch_size: int = 256,
    repeats: int = 5,
) -> dict:
    """Both samplers on the same workload: windows at uniformly drawn steps of all episodes (global indices),
    checked identical first; then timed alternating with a training step, `repeats` rounds each."""
    data = synthetic_data(n_episodes, length, state_dim, act_dim)
    norm = Normalizer.from_data(data.states)
    ours = WindowSampler(data, context, 0.01, norm, seed=0)
    obs_keys = LIFT_OBS_KEYS if state_dim == sum(LIFT_OBS_KEYS.values()) else {"state": state_dim}
    reference = PerItemSampler(data, context, 0.01, norm, obs_keys)

    def reference_batch() -> Windows:
        episode, end = ours.draw(batch_size)
        return reference.windows_at(data.offsets[episode] + end)  # the same draw, as global step indices

    episode, end = ours.draw(batch_size)
    assert len(np.unique(episode)) > 1
    fast, slow = ours.windows_at(episode, end), reference.windows_at(data.offsets[episode] + end)
    for name in ("states", "actions", "prev_actions", "rtg", "timesteps", "mask"):
        np.testing.assert_allclose(getattr(fast, name), getattr(slow, name), rtol=1e-6, err_msg=name)
    torch.manual_seed(0)
    policy = Policy(ModelConfig(state_dim, act_dim, context, **SIZES["small"], head="gmm"))
    batch = to_torch(ours.sample(batch_size))
    t = alternate({
        "ours": per_call(lambda: ours.sample(batch_size), 20),
        "reference": per_call(reference_batch, 2),
        "train_step": per_call(_train_step(policy, lambda: policy.loss(batch)), 2),
    }, repeats)
    return {
        "data": f"{n_episodes} episodes x {length} steps, state {state_dim}, K={context}, batch {batch_size}",
        "repeats": repeats,
        "ours_windows_per_s": batch_size / t["ours"]["median"],
        "ours_windows_per_s_best": batch_size / t["ours"]["min"],
        "reference_windows_per_s": batch_size / t["reference"]["median"],
        "reference_windows_per_s_best": batch_size / t["reference"]["min"],
        "speedup": t["reference"]["median"] / t["ours"]["median"],
        "speedup_of_best": t["reference"]["min"] / t["ours"]["min"],
        "train_step_ms": 1e3 * t["train_step"]["median"],
        "train_step_ms_best": 1e3 * t["train_step"]["min"],
        "sampler_pct_of_train_step": 100 * t["ours"]["median"] / t["train_step"]["median"],
    }


def _hf_model(state_dim: int, act_dim: int, context: int, size: dict) -> torch.nn.Module | None:
    try:
        from transformers import DecisionTransformerConfig, DecisionTransformerModel
    except ImportError:
        return None
    config = DecisionTransformerConfig(
        state_dim=state_dim,
        act_dim=act_dim,
        hidden_size=size["d_model"],
        n_layer=size["n_layer"],
        n_head=4,
        n_inner=size["d_ff"],
        activation_function="gelu",
        max_ep_len=1000,
        n_positions=3 * context,
        resid_pdrop=0.1,
        embd_pdrop=0.1,
        attn_pdrop=0.1,
        bos_token_id=None,
        eos_token_id=None,
    )
    return DecisionTransformerModel(config)


def bench_train(
    batch_size: int = 64,
    context: int = 20,
    state_dim: int = 19,
    act_dim: int = 7,
    size: str = "small",
    repeats: int = 5,
    number: int = 5,
) -> dict:
    """Tokens/s of one training step; `interleaved` has 3 tokens per step like HF's DT, `stacked` 1."""
    data = synthetic_data(300, 150, state_dim, act_dim)
    sampler = WindowSampler(data, context, 0.01, Normalizer.from_data(data.states), seed=0)
    batch = to_torch(sampler.sample(batch_size))
    torch.manual_seed(0)
    steps: dict[str, tuple[Callable[[], None], int]] = {}
    for tokens in ("stacked", "interleaved"):
        cfg = ModelConfig(state_dim, act_dim, context, **SIZES[size], tokens=tokens, head="deterministic")
        policy = Policy(cfg).train()
        steps[f"ours-{tokens}"] = (_train_step(policy, lambda p=policy: p.loss(batch)), cfg.tokens_per_step)
    hf = _hf_model(state_dim, act_dim, context, SIZES[size])
    if hf is not None:
        hf.train()
        # HF's DT reads (R̂, s, a) with a_t as input at step t; its action head predicts a_t from s_t.
        hf_inputs = dict(
            states=batch["states"],
            actions=batch["actions"],
            returns_to_go=batch["rtg"],
            timesteps=batch["timesteps"],
            attention_mask=batch["mask"].long(),
        )

        def hf_loss() -> torch.Tensor:
            pred = hf(**hf_inputs, return_dict=True).action_preds  # [B, K, A]
            return ((pred - batch["actions"]) ** 2)[batch["mask"]].mean()

        steps["hf-decision-transformer"] = (_train_step(hf, hf_loss), 3)
    results: dict[str, object] = {
        "setup": f"{size} (d_model {SIZES[size]['d_model']}, {SIZES[size]['n_layer']} layers, "
        f"4 heads), batch {batch_size}, K={context}, threads {torch.get_num_threads()}"
    }
    # alternate models so that a noisy neighbour hits them all alike; min and median of `repeats` rounds
    t = alternate({name: per_call(step, number) for name, (step, _) in steps.items()}, repeats)
    results["repeats"] = repeats
    for name, (_, n_tok) in steps.items():
        results[f"{name}_tokens_per_s"] = batch_size * context * n_tok / t[name]["median"]
        results[f"{name}_timesteps_per_s"] = batch_size * context / t[name]["median"]
        results[f"{name}_step_ms"] = 1e3 * t[name]["median"]
        results[f"{name}_step_ms_best"] = 1e3 * t[name]["min"]
    if hf is None:
        results["hf-decision-transformer"] = SKIPPED_HF
    else:
        results["ours-interleaved_vs_hf_speed"] = (
            t["hf-decision-transformer"]["median"] / t["ours-interleaved"]["median"]
        )
        results["ours-interleaved_vs_hf_speed_of_best"] = (
            t["hf-decision-transformer"]["min"] / t["ours-interleaved"]["min"]
        )
    return results


def _table(title: str, rows: dict) -> str:
    lines = [f"### {title}", "", "| metric | value |", "|---|---|"]
    for key, value in rows.items():
        lines.append(f"| {key} | {value:,.2f} |" if isinstance(value, float) else f"| {key} | {value} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    repeats = 2 if args.quick else 5
    print(_table("Window sampler", bench_sampler(repeats=repeats)))
    print()
    print(_table("Training step", bench_train(repeats=max(repeats // 2, 2))))


if __name__ == "__main__":
    main()
