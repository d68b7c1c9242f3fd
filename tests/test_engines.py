"""Engines: Ray relabels a store exactly as the local pool does, errors raised in a worker arrive as themselves,
a worker killed mid-run costs only unfinished shards, and a missing ray extra is one clear message."""

from __future__ import annotations

import json
import operator
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.engines import ENGINES, LocalEngine, RayEngine, get_engine
from dtdata.errors import ConfigError, EngineError, SimulationError, StoreError
from dtdata.io.store import Store
from dtdata.pipelines.relabel import RelabelConfig, run
from dtdata.sim.replay import replay_in_worker
from tests.test_bad_input import snapshot

MISSING = "the ray engine needs the ray extra: pip install 'dtdata[ray]'"
DIE_DIR = "DTDATA_TEST_DIE_DIR"  # where _replay_or_die finds the episode to die on and logs its calls


# --- functions the workers run (module level: they are pickled by reference) ------------------------------


def _raise(kind: str, item: int) -> int:
    if item == 3 and kind == "dtdata":
        raise StoreError("bad thing", file="f.hdf5", episode=item, field="obs/object")
    if item == 3:
        raise ValueError(f"plain error on {item}")
    return item


def _replay_or_die(*args):
    """replay_in_worker, except that the process exits on episode `die-at`, the first time only, once the
    episodes before it have been replayed (so that which shards finished does not depend on timing)."""
    ep, root = args[-1][1], Path(os.environ[DIE_DIR])
    with open(root / "calls", "a") as f:
        f.write(f"{ep.episode}\n")
    at = root / "die-at"
    if at.exists() and ep.episode == int(at.read_text()) and not (root / "died").exists():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(_lines(root / "done")) < ep.episode:
            time.sleep(0.05)
        time.sleep(1.0)  # let the finished results reach the driver
        (root / "died").touch()
        os._exit(1)
    out = replay_in_worker(*args)
    with open(root / "done", "a") as f:
        f.write(f"{ep.episode}\n")
    return out


def _lines(path: Path) -> list[str]:
    return path.read_text().split() if path.exists() else []


# --- fixtures -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def die_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("die")
    old = os.environ.get(DIE_DIR)
    os.environ[DIE_DIR] = str(root)  # before ray.init: Ray's workers take the environment it started with
    yield root
    if old is None:
        os.environ.pop(DIE_DIR, None)
    else:
        os.environ[DIE_DIR] = old


@pytest.fixture(scope="module")
def ray_instance(die_dir):
    import ray

    if ray.is_initialized():  # an engine may have started one earlier in this session
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(generated_store, tmp_path_factory):
    """The store relabelled by the local engine in this process."""
    path = tmp_path_factory.mktemp("reference") / "store"
    shutil.copytree(generated_store, path)
    run(RelabelConfig(path))
    return path


@pytest.fixture(scope="module")
def two_files(generated, tmp_path_factory):
    """A store of the PH file (episodes 0-3) and the MH file (episodes 4-9), and its relabelled copy."""
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert

    root = tmp_path_factory.mktemp("two_files")
    convert(ConvertConfig((generated["ph"], generated["mh"]), root / "store"))
    relabelled = _copy(root / "store", root / "relabelled")
    run(RelabelConfig(relabelled, shard_episodes=2))
    return root / "store", relabelled


def _contents(path: Path) -> dict:
    """Everything relabel writes, minus the time it ran at and which commit wrote it."""
    store = Store.open(path)
    manifest = json.loads(json.dumps(store.manifest))
    for tm in manifest["tasks"].values():
        tm.get("replay", {}).pop("at", None)
        tm.pop("dir", None)
        tm.pop("history", None)
    steps = {e.part: pq.read_table(path / e.part) for e in store.files("lift")}
    return {"manifest": manifest, "episodes": store.episodes("lift").to_dicts(), "steps": steps}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# --- engine interface -----------------------------------------------------------------------------------------


def test_registry_and_bad_names():
    assert ENGINES == ("local", "ray")
    assert get_engine("local", workers=2) == LocalEngine(2)
    with pytest.raises(ConfigError, match="--engine must be one of local, ray, got 'spark'"):
        get_engine("spark")
    with pytest.raises(ConfigError, match="--address is for --engine ray"):
        get_engine("local", address="10.0.0.1:6379")


def test_missing_ray_is_one_clear_message(generated_store, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(ConfigError) as exc:
        get_engine("ray", workers=2)
    assert str(exc.value) == MISSING
    store = _copy(generated_store, tmp_path / "store")
    before = snapshot(store)
    result = CliRunner().invoke(app, ["relabel", str(store), "--engine", "ray", "--workers", "2"])
    assert result.exit_code == 2
    assert result.stderr == f"error: {MISSING}\n"
    assert {k: v for k, v in snapshot(store).items() if not k.startswith(".shards-")} == before


def test_ray_map_is_ordered_and_errors_arrive_as_themselves(ray_instance):
    engine = get_engine("ray", workers=2)
    assert engine == RayEngine(2)
    assert list(engine.map(operator.mul, range(25), args=(3,))) == [3 * i for i in range(25)]
    # more workers than the cluster's 2 CPUs: as many as fit, rather than actors that never start
    assert list(get_engine("ray", workers=5).map(operator.mul, range(7), args=(2,))) == [2 * i for i in range(7)]
    for name in ("ray", "local"):
        with pytest.raises(StoreError) as exc:
            list(get_engine(name, workers=2).map(_raise, range(6), args=("dtdata",)))
        err = exc.value
        assert type(err) is StoreError
        assert (err.message, err.file, err.episode, err.field) == ("bad thing", "f.hdf5", 3, "obs/object")
        assert str(err) == "f.hdf5: 3: obs/object: bad thing"
        with pytest.raises(ValueError, match="^plain error on 3$"):
            list(get_engine(name, workers=2).map(_raise, range(6), args=("plain",)))


# --- relabel on Ray -------------------------------------------------------------------------------------------


def test_ray_relabels_like_the_local_engine(ray_instance, generated_store, reference, tmp_path):
    """Through the CLI, all three files: the same store, byte for byte in every value."""
    store = _copy(generated_store, tmp_path / "store")
    result = CliRunner().invoke(app, ["relabel", str(store), "--engine", "ray", "--workers", "2", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)["tasks"][0]
    assert not summary["up_to_date"] and summary["episodes"] == 16
    got, want = _contents(store), _contents(reference)
    assert got["manifest"] == want["manifest"]
    assert got["episodes"] == want["episodes"]
    assert got["steps"].keys() == want["steps"].keys()
    assert all(got["steps"][k].equals(want["steps"][k]) for k in want["steps"])


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_worker_killed_mid_run_then_rerun_resumes(engine, request, die_dir, two_files, tmp_path, monkeypatch):
    """The process replaying episode 4 exits. Shards finished before that are kept (work in flight when the
    pool broke is lost with it), and the re-run replays exactly the episodes of the unfinished shards, to the
    same store."""
    import dtdata.sim.replay as replay

    if engine == "ray":
        request.getfixturevalue("ray_instance")
    for name in ("calls", "died", "done"):
        (die_dir / name).unlink(missing_ok=True)
    (die_dir / "die-at").write_text("4")
    monkeypatch.setattr(replay, "replay_in_worker", _replay_or_die)
    store = _copy(two_files[0], tmp_path / "store")
    before = snapshot(store)
    config = RelabelConfig(store, engine=engine, workers=2, shard_episodes=2)
    with pytest.raises(SimulationError) as exc:
        run(config)
    assert isinstance(exc.value.__cause__, EngineError)
    assert str(exc.value).split(": ")[0] in ("lift_ph.hdf5", "lift_mh.hdf5")  # the file being collected
    assert str(exc.value).endswith("re-run the command to finish: completed shards are kept")
    assert (die_dir / "died").exists()
    assert {k: v for k, v in snapshot(store).items() if not k.startswith(".shards-")} == before
    kept = sorted(store.glob(".shards-relabel-*/*.parquet"))
    assert len(kept) == 2  # shards (0, 1) and (2, 3) finished; episode 4's shard never did
    left = list(range(4, 10))

    (die_dir / "calls").unlink()
    result = run(config)
    assert result.tasks[0].resumed_shards == len(kept)
    assert sorted(map(int, (die_dir / "calls").read_text().split())) == left
    assert _contents(store) == _contents(two_files[1])
    assert not list(store.glob(".shards-*"))


def test_evaluate_on_ray_plays_the_same_episodes(ray_instance, reference, tmp_path):
    """Rollout chunks as Ray actor calls, each actor building its env and policy once: the same episodes."""
    from dtdata.pipelines import evaluate as E
    from dtdata.pipelines import train as T

    store, out = _copy(reference, tmp_path / "store"), tmp_path / "run"
    T.run(T.TrainPipelineConfig(inputs=(store,), out=out, model="dt", context=2, steps=4, batch_size=8,
                                warmup_steps=1, device="cpu", eval_episodes=0))
    config = E.EvaluateConfig(out, episodes=2, horizon=8, seed=5, record=False)
    local = E.run(config)
    on_ray = E.run(replace(config, engine="ray", workers=2))
    assert [r.ret for r in on_ray.rows] == [r.ret for r in local.rows]
    assert on_ray.rows == local.rows
    with pytest.raises(ConfigError, match="--engine must be one of local, ray, got 'dask'"):
        E.EvaluateConfig(out, engine="dask")
