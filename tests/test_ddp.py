"""Data-parallel training: two gloo ranks set up as torchrun sets them up (RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR, MASTER_PORT), on a tiny synthetic dataset.

One step is checked against the same step done by hand (the gradient is the mean of the two ranks' gradients,
each rank drawing windows with seed + rank); a few steps leave identical weights on both ranks, and rank 0
alone writes a checkpoint with the single-process format that load_policy reads.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dtdata.learn import distributed
from dtdata.learn.model import ModelConfig, Policy
from dtdata.learn.trainer import TrainConfig, _optimizer, load_policy, train
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler, make_dataloader

S, A, K = 5, 2, 4
RTG_SCALE = 0.1
WORLD = 2
MODEL = ModelConfig(S, A, K, d_model=16, n_layer=1, n_head=2, d_ff=32, head="gmm")
TRAIN = TrainConfig(steps=6, batch_size=8, lr=1e-3, warmup_steps=2, log_every=3, seed=3, device="cpu")
ONE_STEP_MODEL = replace(MODEL, dropout=0.0, head="deterministic")
ONE_STEP_TRAIN = replace(TRAIN, steps=1, log_every=1)


def make_data() -> EpisodeArrays:
    rng = np.random.default_rng(0)
    lengths = rng.integers(3, 12, size=8)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    states = rng.normal(size=(int(offsets[-1]), S)).astype(np.float32)
    actions = np.tanh(states[:, :A]).astype(np.float32)
    rewards = rng.random(int(offsets[-1])).astype(np.float32)
    return EpisodeArrays(states, actions, rewards, offsets)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, root: str, ports: list[int]) -> None:
    """One torchrun-like rank: the one-step run, then the few-step run, each in its own process group."""
    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1")
    data = make_data()
    for name, model, cfg, port in (("one", ONE_STEP_MODEL, ONE_STEP_TRAIN, ports[0]), ("few", MODEL, TRAIN, ports[1])):
        os.environ["MASTER_PORT"] = str(port)
        result = train(model, cfg, data, RTG_SCALE, Path(root) / name)
        weights = Path(root) / "weights" / f"{name}-rank{rank}.pt"
        torch.save(result.policy.state_dict(), weights)
        (weights.with_suffix(".json")).write_text(json.dumps({"final_loss": result.final_loss, "main": distributed.is_main()}))


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch.multiprocessing as mp

    root = tmp_path_factory.mktemp("ddp")
    (root / "weights").mkdir()
    ctx = mp.spawn(_rank_main, args=(str(root), [_free_port(), _free_port()]), nprocs=WORLD, join=False)
    deadline = time.monotonic() + 120
    while not ctx.join(timeout=2):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail("the DDP ranks did not finish in 120 s")
    return root


def _weights(root: Path, name: str, rank: int) -> dict[str, torch.Tensor]:
    return torch.load(root / "weights" / f"{name}-rank{rank}.pt", weights_only=True)


def test_one_step_averages_the_ranks_gradients(ddp_run: Path) -> None:
    data, cfg = make_data(), ONE_STEP_TRAIN
    normalizer = Normalizer.from_data(data.states)
    torch.manual_seed(cfg.seed)
    policy = Policy(ONE_STEP_MODEL)
    losses = []
    for rank in range(WORLD):
        sampler = WindowSampler(data, K, RTG_SCALE, normalizer, seed=cfg.seed + rank)
        losses.append(policy.loss(next(make_dataloader(sampler, cfg.batch_size, 1))))
    optimizer = _optimizer(policy, cfg)
    for group in optimizer.param_groups:
        group["lr"] = cfg.lr / cfg.warmup_steps  # the warm-up's first step
    (sum(losses) / WORLD).backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
    optimizer.step()
    expected = policy.state_dict()
    got = _weights(ddp_run, "one", 0)
    assert got.keys() == expected.keys()
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=1e-5, atol=1e-6)


def test_ranks_end_with_identical_weights(ddp_run: Path) -> None:
    for name in ("one", "few"):
        a, b = _weights(ddp_run, name, 0), _weights(ddp_run, name, 1)
        assert all(torch.equal(a[k], b[k]) for k in a)
    infos = [json.loads((ddp_run / "weights" / f"few-rank{r}.json").read_text()) for r in range(WORLD)]
    assert [i["main"] for i in infos] == [True, False]
    assert infos[0]["final_loss"] == infos[1]["final_loss"]  # the logged loss is the mean over ranks


def test_rank0_checkpoint_has_the_single_process_format(ddp_run: Path, tmp_path: Path) -> None:
    single = train(MODEL, TRAIN, make_data(), RTG_SCALE, tmp_path)
    ref = torch.load(single.checkpoint_path, weights_only=True)
    got = torch.load(ddp_run / "few" / "checkpoint.pt", weights_only=True)
    assert sorted(os.listdir(ddp_run / "few")) == ["checkpoint.pt", "metrics.parquet"]
    assert got.keys() == ref.keys()
    assert {k: v.shape for k, v in got["model"].items()} == {k: v.shape for k, v in ref["model"].items()}
    assert {k: got[k] for k in got if k != "model"} == {k: ref[k] for k in ref if k != "model"}
    policy, meta = load_policy(ddp_run / "few" / "checkpoint.pt")
    rank0 = _weights(ddp_run, "few", 0)
    assert all(torch.equal(v, rank0[k]) for k, v in policy.state_dict().items())
    assert meta.model_config == MODEL
    # the second rank's windows went into the gradients: the weights are not the single-process run's
    assert not all(torch.equal(v, single.policy.state_dict()[k]) for k, v in rank0.items())


def test_without_torchrun_it_is_one_process(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in distributed.ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    with distributed.process_group(torch.device("cpu")) as world:
        assert world == distributed.World(0, 1, 0)
        assert distributed.is_main() and not torch.distributed.is_initialized()
    monkeypatch.setenv("RANK", "1")
    assert not distributed.is_main()


def test_one_shot_train_under_torchrun_prepares_once_and_reports_once(generated, tmp_path: Path) -> None:
    """`torchrun -m dtdata.cli train FILES`: rank 0 converts, relabels and ranks; rank 1 waits and finds the
    stages done; both train; one table is printed and the run folder is rank 0's."""
    import shutil
    import subprocess
    import sys

    files = [shutil.copy(generated[s], tmp_path / f"lift_{s}.hdf5") for s in ("ph", "mg")]
    port = _free_port()
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port),
           "-m", "dtdata.cli", "train", *map(str, files), "--model", "dt", "--context", "2", "--steps", "4",
           "--eval-episodes", "0", "--out", str(tmp_path / "run"), "--device", "cpu", "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)  # exactly one JSON document: rank 1 printed nothing
    assert result["train"]["steps"] == 4
    assert {"checkpoint.pt", "metrics.parquet", "run.json", "store"} <= {p.name for p in (tmp_path / "run").iterdir()}
    manifest = json.loads((tmp_path / "run" / "store" / "dtdata.json").read_text())
    assert set(manifest["tasks"]["lift"]["rewards"]) == {"dense", "sparse", "semi-sparse"}
