"""Every verb on files made by robosuite's and robomimic's own code (tests/corpus.py), against robomimic's output.

Rewards: dtdata's relabelled rewards equal those robomimic's dataset_states_to_obs.py wrote on every step but the
last (robomimic steps the final action with stale controller state; dtdata restores it). Observations: the
replay agrees with robomimic's within --strict 1e-6.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.io.store import Store
from tests.conftest import shared
from tests.corpus import DEMOS, KINDS, LOW_DIM, TASKS, build, load
from tests.h5compare import differences
from tests.test_bad_input import snapshot

runner = CliRunner()

WITH_OBS = tuple(k for k in KINDS if k != "raw")
TRAINED = ("ld_d2", "image", "pre15")


@pytest.fixture(scope="session")
def corpus(tmp_path_factory):
    reuse = os.environ.get("DTDATA_TEST_CORPUS")  # a folder `python -m tests.corpus` made: skips the build
    if reuse:
        return load(Path(reuse))

    def made(folder: Path) -> str:
        build(folder)
        return str(folder)

    return load(Path(shared(tmp_path_factory, "corpus", made)))  # built once, whatever the xdist workers


def _cli(*args: str):
    result = runner.invoke(app, [*map(str, args)])
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="session")
def stores(corpus, tmp_path_factory):
    """(task, kind) -> a store holding that one file (as the ph source), relabelled (--strict 1e-6 first)."""
    root = tmp_path_factory.mktemp("corpus_stores")
    out = {}
    for task, kinds in corpus.items():
        for kind, path in kinds.items():
            store = root / f"{task}_{kind}"
            _cli("convert", path, "--out", store, "--source", "ph")
            strict = runner.invoke(app, ["relabel", str(store), "--strict", "1e-6"])
            if strict.exit_code != 0:  # recorded for test_relabel_strict; the rest still gets its rewards
                _cli("relabel", store)
            out[task, kind] = store
            STRICT[task, kind] = (strict.exit_code, strict.output)
    return out


STRICT: dict[tuple[str, str], tuple[int, str]] = {}


def _robomimic(path, name="rewards"):
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"], key=lambda d: int(d.split("_")[1]))
        return {d: f["data"][d][name][()] for d in demos}


def _dtdata(store, task, column):
    s = Store.open(store)
    eps = s.episodes(task, ["episode", "demo"]).to_dicts()
    demo_of = {r["episode"]: r["demo"] for r in eps}
    table = s.read_steps(task, [column]).sort_by([("episode", "ascending"), ("step", "ascending")])
    ep = table.column("episode").to_numpy()
    values = np.asarray(table.column(column).to_numpy(zero_copy_only=False), dtype=np.float64)
    return {demo_of[e]: values[ep == e] for e in np.unique(ep)}


CASES = [(t, k) for t in TASKS for k in KINDS]


@pytest.mark.parametrize("task,kind", CASES)
def test_convert_info_validate_export_bit_exact(corpus, stores, tmp_path, task, kind):
    src = corpus[task][kind]
    with h5py.File(src, "r") as f:
        n_demos = len(f["data"])
        n_steps = sum(f["data"][d]["actions"].shape[0] for d in f["data"])
    assert n_demos == (1 if kind == "image" else DEMOS[task])
    for path in (src, stores[task, kind]):
        info = json.loads(_cli("info", path, "--json").stdout)
        assert [(s["episodes"], s["steps"]) for s in info["sources"]] == [(n_demos, n_steps)], info
        assert info["env"] == {task: TASKS[task]}
        validate = json.loads(_cli("validate", path, "--json").stdout)
        assert validate["problems"] == [], validate
    _cli("export", stores[task, kind], "--out", tmp_path / "back.hdf5")
    assert differences(src, tmp_path / "back.hdf5") == []


@pytest.mark.parametrize("task,kind", CASES)
def test_relabel_strict(stores, task, kind):
    """The replay reproduces every recorded observation within 1e-6 (no recorded obs: nothing to deviate)."""
    code, output = STRICT[task, kind]
    assert code == 0, output


@pytest.mark.parametrize("task,kind", [(t, k) for t in TASKS for k in WITH_OBS])
def test_relabelled_rewards_equal_robomimics_on_every_non_final_step(corpus, stores, task, kind):
    """Sparse files: success equals robomimic's reward; --shaped files: dense equals it, bit for bit."""
    theirs = _robomimic(corpus[task][kind])
    column = S.reward_column("dense" if "shaped" in kind else "sparse")
    ours = _dtdata(stores[task, kind], task, column)
    assert ours.keys() == theirs.keys()
    for demo, r in theirs.items():
        assert ours[demo].shape == r.shape
        assert np.array_equal(ours[demo][:-1], r[:-1]), (demo, np.abs(ours[demo][:-1] - r[:-1]).max())


@pytest.mark.parametrize("task", TASKS)
def test_raw_demos_relabel_like_robomimic_processes_them(corpus, stores, task):
    """convert_robosuite output holds only states and actions; dtdata's rewards from them equal the rewards
    dataset_states_to_obs.py computes from the same file (sparse and --shaped)."""
    for kind, column in (("ld_d2", "sparse"), ("ld_d2_shaped", "dense")):
        theirs = _robomimic(corpus[task][kind])
        ours = _dtdata(stores[task, "raw"], task, S.reward_column(column))
        for demo, r in theirs.items():
            assert np.array_equal(ours[demo][:-1], r[:-1]), (kind, demo)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("kind", sorted(LOW_DIM))
def test_dones_follow_robomimics_done_mode(corpus, stores, task, kind):
    """done_mode 0: done = success at s'; 2: that or the last step. dtdata's success column gives both."""
    dones = _robomimic(corpus[task][kind], "dones")
    success = _dtdata(stores[task, kind], task, S.SUCCESS)
    for demo, d in dones.items():
        want = success[demo].astype(bool)
        if kind.startswith("ld_d2"):
            want[-1] = True
        assert np.array_equal(d[:-1].astype(bool), want[:-1]), demo
        assert d.any()


@pytest.mark.parametrize("task", TASKS)
def test_quality_of_expert_demos(corpus, stores, task):
    """Median returns equal those of robomimic's rewards (sparse: its --done_mode 2 file, dense: --shaped)."""
    from dtdata.pipelines.quality import QualityConfig, run

    theirs = {"sparse": _robomimic(corpus[task]["ld_d2"]), "dense": _robomimic(corpus[task]["ld_d2_shaped"])}
    for kind in ("raw", "ld_d2"):
        result = run(QualityConfig(stores[task, kind]))
        rows = {q.reward: q for q in result.sources if q.task == task}
        assert set(rows) >= {"dense", "sparse", "semi-sparse"}
        for reward, rewards in theirs.items():
            q = rows[reward]
            assert q.episodes == DEMOS[task] and q.success_rate == 1.0  # collected demos all succeed
            assert q.mean_length == pytest.approx(np.mean([len(r) for r in rewards.values()]))
            assert q.return_p50 == pytest.approx(np.median([r.sum() for r in rewards.values()]), abs=1e-9)


@pytest.mark.parametrize("task,kind", [(t, k) for t in TASKS for k in TRAINED])
def test_train_evaluate_inspect(stores, tmp_path, task, kind):
    from dtdata.pipelines.evaluate import EvaluateConfig
    from dtdata.pipelines.evaluate import run as evaluate
    from dtdata.pipelines.inspect import InspectConfig
    from dtdata.pipelines.inspect import run as inspect
    from dtdata.pipelines.train import TrainPipelineConfig
    from dtdata.pipelines.train import run as train

    store = tmp_path / "store"
    shutil.copytree(stores[task, kind], store)
    run = train(TrainPipelineConfig((store,), tmp_path / "run", context=3, steps=3, batch_size=4,
                                    warmup_steps=1, eval_episodes=0, device="cpu"))
    assert run.train["steps"] == 3 and np.isfinite(run.train["final_loss"])
    ev = evaluate(EvaluateConfig(run.run_dir, episodes=1, horizon=8, envs_per_worker=1))
    assert ev.episodes == 1 and ev.length_mean == 8 and np.isfinite(ev.return_mean)
    shown = inspect(InspectConfig(store, save=tmp_path / "store.rrd", max_episodes=2))
    lengths = _lengths(store, task)
    assert len(shown.episodes) == min(2, len(lengths)) and shown.steps == sum(lengths[e] for e in shown.episodes)
    assert (tmp_path / "store.rrd").stat().st_size
    shown = inspect(InspectConfig(run.run_dir, save=tmp_path / "run.rrd"))
    assert shown.kind == "run" and (tmp_path / "run.rrd").stat().st_size


def _lengths(store, task):
    return {r["episode"]: r["length"] for r in Store.open(store).episodes(task, ["episode", "length"]).to_dicts()}


def test_train_on_raw_demos_names_the_missing_obs(stores, tmp_path):
    """convert_robosuite output holds no observations: training says so in one line, and writes nothing."""
    store = tmp_path / "store"
    shutil.copytree(stores["lift", "raw"], store)
    result = runner.invoke(app, ["train", str(store), "--out", str(tmp_path / "run"), "--steps", "3",
                                 "--eval-episodes", "0"])
    assert result.exit_code == 2  # the obs keys asked for (the defaults) are not in the data
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "'object'" in lines[0], result.output
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("task", TASKS)
def test_inspect_renders_raw_demos(stores, tmp_path, task):
    from dtdata.pipelines.inspect import InspectConfig, run

    shown = run(InspectConfig(stores[task, "raw"], episodes=(0,), render=True, render_every=20, image_size=32,
                              save=tmp_path / "raw.rrd"))
    length = _lengths(stores[task, "raw"], task)[0]
    assert shown.frames == len(range(0, length, 20)) or shown.frames == len(range(0, length, 20)) + 1


# --- env_args as robomimic reads them ---------------------------------------------------------------------


def test_top_level_env_name_wins_over_env_kwargs(corpus):
    from dtdata.io.robomimic import RobomimicReader
    from dtdata.sim import env as E

    with RobomimicReader(corpus["lift"]["raw"]) as reader:
        env_args = reader.meta.env_args
    assert env_args["env_kwargs"]["env_name"] == "Lift"  # as convert_robosuite.py leaves it
    env_args["env_name"], env_args["env_kwargs"]["env_name"] = "PickPlaceCan", "Lift"
    assert type(E.make_env(env_args)).__name__ == "PickPlaceCan"


def test_version_mismatch_is_one_warning_naming_both(corpus, caplog):
    import robosuite

    from dtdata.io.robomimic import RobomimicReader
    from dtdata.sim import env as E

    with RobomimicReader(corpus["lift"]["pre15"]) as reader:
        env_args = reader.meta.env_args
    env_args["env_version"] = "1.4.0"  # one this process has not warned about
    with caplog.at_level(logging.WARNING, logger="dtdata.sim.env"):
        E.make_env(env_args)
        E.make_env(env_args)
    named = [r.getMessage() for r in caplog.records if "1.4.0" in r.getMessage()]
    assert len(named) == 1 and robosuite.__version__ in named[0]
    caplog.clear()
    env_args["env_version"] = robosuite.__version__
    with caplog.at_level(logging.WARNING, logger="dtdata.sim.env"):
        E.make_env(env_args)
    assert not [r for r in caplog.records if "record robosuite" in r.getMessage()]


def _as_robosuite_14(xml: str) -> str:
    """The markers of a robosuite 1.4 recording (PLATFORM: mount meshes under mounts/, gripper0_grip_site)."""
    assert "/bases/meshes/" in xml and '"gripper0_right_grip_site"' in xml
    return xml.replace("/bases/meshes/", "/mounts/meshes/").replace('"gripper0_right_grip_site"',
                                                                    '"gripper0_grip_site"')


def test_robosuite_14_models_stop_replay_with_a_pointer_to_v15_files(corpus, tmp_path):
    src = tmp_path / "low_dim_14.hdf5"
    shutil.copyfile(corpus["lift"]["pre15"], src)
    with h5py.File(src, "a") as f:
        for demo in f["data"].values():
            demo.attrs["model_file"] = _as_robosuite_14(demo.attrs["model_file"])
    store = tmp_path / "store"
    _cli("convert", src, "--out", store, "--source", "ph")
    _cli("export", store, "--out", tmp_path / "back.hdf5")
    assert differences(src, tmp_path / "back.hdf5") == []  # lossless all the same
    before = snapshot(store)
    result = runner.invoke(app, ["relabel", str(store)])
    assert result.exit_code == 1
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, result.output
    assert "recorded by robosuite 1.4" in lines[0] and "v1.5" in lines[0] and "model_file" in lines[0]
    assert snapshot(store) == before
    result = runner.invoke(app, ["inspect", str(store), "--render", "--save", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1 and "recorded by robosuite 1.4" in result.output
    assert not (tmp_path / "x.rrd").exists()
