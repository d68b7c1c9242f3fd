"""`dtdata inspect`: recordings saved to .rrd and read back with rerun's dataframe API, against the store."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store
from dtdata.pipelines import inspect as I
from dtdata.viz import episodes as V
from dtdata.viz import sink

runner = CliRunner()
TASK = "lift"


@pytest.fixture(scope="module")
def ranked(generated_store, tmp_path_factory) -> Path:
    """A copy of the generated store, relabelled (all rewards) and ranked by `dtdata quality`."""
    from dtdata.pipelines.quality import QualityConfig
    from dtdata.pipelines.quality import run as quality
    from dtdata.pipelines.relabel import RelabelConfig
    from dtdata.pipelines.relabel import run as relabel

    store = tmp_path_factory.mktemp("inspect") / "store"
    shutil.copytree(generated_store, store)
    relabel(RelabelConfig(store))
    quality(QualityConfig(store))
    return store


@pytest.fixture(scope="module")
def saved(ranked, tmp_path_factory) -> tuple[I.InspectResult, Path]:
    out = tmp_path_factory.mktemp("rrd") / "all.rrd"
    return I.run(I.InspectConfig(ranked, max_episodes=50, save=out)), out


def _read(rrd: Path, contents: str):
    import rerun as rr

    return rr.dataframe.load_recording(str(rrd)).view(index=V.TIMELINE, contents=contents).select().read_all()


def _static(rrd: Path, contents: str):
    """Static data (paths, documents) of entities that have nothing on the timeline."""
    import rerun as rr

    return rr.dataframe.load_recording(str(rrd)).view(index=V.TIMELINE, contents=contents).select_static().read_all()


def _entities(rrd: Path) -> set[str]:
    import rerun as rr

    return {c.entity_path for c in rr.dataframe.load_recording(str(rrd)).schema().component_columns()}


def _values(table, column: str) -> np.ndarray:
    """A data column of a one-entity view: [rows] for one value a row, [rows, k] for k."""
    rows = table.column(column).to_pylist()
    return np.array([r[0] if len(r) == 1 else r for r in rows], dtype=np.float64)


def _steps(store: Path, episode: int, columns: list[str]) -> dict[str, np.ndarray]:
    table = Store.open(store).read_steps(TASK, columns, episodes=[episode])
    return V.split_by_episode(table, columns)[episode]


def test_recording_holds_every_episode_and_signal(saved, ranked):
    result, rrd = saved
    eps = Store.open(ranked).episodes(TASK)
    assert result.sink == "save" and Path(result.target) == rrd and rrd.is_file()
    assert sorted(result.episodes) == sorted(eps["episode"].to_list()) and result.chosen.startswith("all 16")
    assert result.color_by == "percentile.semi_sparse"
    entities = _entities(rrd)
    signals = ["reward/recorded", "reward/dense", "reward/sparse", "reward/semi_sparse", "rtg/recorded", "rtg/dense",
               "rtg/sparse", "rtg/semi_sparse", "success", "gripper", *(f"action/{a}" for a in V.ACTION_NAMES)]
    for ep in eps["episode"]:
        for signal in signals:
            assert f"/series/{signal}/ep{ep}" in entities
        for part in ("eef_path", "eef", "object_path", "object"):
            assert f"/world/ep{ep}/{part}" in entities
        assert f"/meta/ep{ep}" in entities
    assert "/meta/summary" in entities
    assert not any(e.startswith(("/camera", "/train")) for e in entities)


def test_series_equal_the_store(saved, ranked):
    _, rrd = saved
    eps = Store.open(ranked).episodes(TASK).sort("episode")
    ep, length = eps["episode"][5], eps["length"][5]
    cols = [S.reward_column("dense"), S.reward_column("semi-sparse"), S.SUCCESS, S.ACTION, V.EEF_COLUMN,
            V.OBJECT_COLUMN, V.GRIPPER_COLUMN]
    want = _steps(ranked, ep, cols)
    dense = _read(rrd, f"/series/reward/dense/ep{ep}")
    assert dense.num_rows == length
    assert dense.column("step").to_pylist() == list(range(length))
    np.testing.assert_array_equal(_values(dense, f"/series/reward/dense/ep{ep}:Scalar"), want["reward.dense"])
    semi = want["reward.semi_sparse"]
    rtg = _values(_read(rrd, f"/series/rtg/semi_sparse/ep{ep}"), f"/series/rtg/semi_sparse/ep{ep}:Scalar")
    np.testing.assert_allclose(rtg, [semi[t:].sum() for t in range(length)], rtol=1e-12)
    dx = _values(_read(rrd, f"/series/action/dx/ep{ep}"), f"/series/action/dx/ep{ep}:Scalar")
    np.testing.assert_array_equal(dx, want["action"][:, 0])
    success = _values(_read(rrd, f"/series/success/ep{ep}"), f"/series/success/ep{ep}:Scalar")
    np.testing.assert_array_equal(success, want["success"].astype(float))
    grip = _values(_read(rrd, f"/series/gripper/ep{ep}"), f"/series/gripper/ep{ep}:Scalar")
    np.testing.assert_allclose(grip, want[V.GRIPPER_COLUMN][:, 0] - want[V.GRIPPER_COLUMN][:, 1])
    marker = _read(rrd, f"/world/ep{ep}/eef")
    assert marker.num_rows == length
    np.testing.assert_allclose(_values(marker, f"/world/ep{ep}/eef:Position3D"),
                               want[V.EEF_COLUMN].astype(np.float32), rtol=1e-6)
    strip = _static(rrd, f"/world/ep{ep}/object_path").column(f"/world/ep{ep}/object_path:LineStrip3D")[0].as_py()
    np.testing.assert_allclose(np.array(strip[0]), want[V.OBJECT_COLUMN][:, :3].astype(np.float32), rtol=1e-6)


def test_colours_and_metadata_follow_the_percentile(saved, ranked):
    _, rrd = saved
    eps = Store.open(ranked).episodes(TASK).sort(["percentile.semi_sparse", "episode"])
    worst, best = eps.row(0, named=True), eps.row(-1, named=True)
    for row, rgb in ((worst, (165, 0, 38)), (best, (0, 104, 55))):
        path = f"/series/reward/dense/ep{row['episode']}"
        packed = _read(rrd, path).column(f"{path}:Color")[0].as_py()[0]
        assert (packed >> 24 & 255, packed >> 16 & 255, packed >> 8 & 255) == rgb
    doc = _static(rrd, f"/meta/ep{best['episode']}").column(f"/meta/ep{best['episode']}:Text")[0].as_py()[0]
    assert f"| demo | {best['demo']} |" in doc and f"| source | {best['source']} |" in doc
    assert "| percentile.semi_sparse | 100 |" in doc and "filter_keys" in doc and "success_step" in doc
    summary = _static(rrd, "/meta/summary").column("/meta/summary:Text")[0].as_py()[0]
    assert all(f"\n| {e} |" in summary for e in eps["episode"])


def test_default_choice_spreads_over_percentiles_within_sources(ranked, tmp_path):
    config = I.InspectConfig(ranked, max_episodes=5, save=tmp_path / "five.rrd")
    first, again = I.run(config), I.run(config)
    assert first.episodes == again.episodes and len(first.episodes) == 5
    eps = Store.open(ranked).episodes(TASK)
    picked = eps.filter(pl.col("episode").is_in(first.episodes))
    assert dict(picked.group_by("source").len().iter_rows()) == {"ph": 1, "mh": 2, "mg": 2}
    for source in ("mh", "mg"):  # two picks: the worst and the best of the source
        sub = eps.filter(pl.col("source") == source).sort(["percentile.semi_sparse", "episode"])
        assert {sub["episode"][0], sub["episode"][-1]} <= set(first.episodes)
    ph = eps.filter(pl.col("source") == "ph").sort(["percentile.semi_sparse", "episode"])
    assert ph["episode"][(ph.height - 1) // 2] in first.episodes  # one pick: the median
    assert "5 of 16 episodes" in first.chosen and "(ph 1, mh 2, mg 2)" in first.chosen
    assert first.episodes[0] in ph["episode"].to_list()  # best tier first


def test_where_and_episode_choose(ranked, tmp_path):
    eps = Store.open(ranked).episodes(TASK)
    res = I.run(I.InspectConfig(ranked, where='source == "mg" and not success', save=tmp_path / "w.rrd"))
    want = eps.filter((pl.col("source") == "mg") & ~pl.col("success"))["episode"].to_list()
    assert sorted(res.episodes) == sorted(want) and "passing --where" in res.chosen
    res = I.run(I.InspectConfig(ranked, episodes=(5, 2), max_episodes=1, save=tmp_path / "e.rrd"))
    assert res.episodes == [5, 2]
    assert {e for e in _entities(tmp_path / "e.rrd") if e.startswith("/meta/ep")} == {"/meta/ep5", "/meta/ep2"}


def test_unranked_store_colours_by_source(generated_store, tmp_path):
    res = I.run(I.InspectConfig(generated_store, episodes=(0,), save=tmp_path / "raw.rrd"))
    entities = _entities(tmp_path / "raw.rrd")
    assert res.color_by is None
    assert "/series/reward/recorded/ep0" in entities and "/series/rtg/recorded/ep0" in entities
    assert not any(e.startswith(("/series/success", "/series/reward/dense")) for e in entities)
    packed = _read(tmp_path / "raw.rrd", "/series/action/dx/ep0").column("/series/action/dx/ep0:Color")[0].as_py()[0]
    assert (packed >> 24 & 255, packed >> 16 & 255, packed >> 8 & 255) == V.SOURCE_COLORS["ph"]


def test_cli_saves_where_no_display_exists(ranked, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(ranked, store)
    res = runner.invoke(app, ["inspect", str(store), "--max-episodes", "3"], env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert res.exit_code == 0, res.output
    assert (store / "inspect.rrd").is_file()
    assert f"note: no display (DISPLAY and WAYLAND_DISPLAY unset): saving to {store / 'inspect.rrd'}" in res.stderr
    assert f"open it with `rerun {store / 'inspect.rrd'}`" in res.stdout
    res = runner.invoke(app, ["inspect", str(store), "--episode", "1", "--save", str(tmp_path / "x.rrd"), "--json"])
    assert res.exit_code == 0 and '"episodes": [\n  1\n ]' in res.stdout


@pytest.mark.parametrize("args, code, message", [
    (["--save", "x.txt"], 2, "error: --save must name an .rrd file, got 'x.txt'"),
    (["--save", "x.rrd", "--serve"], 2, "error: --save and --serve both say where the recording goes; give one"),
    (["--max-episodes", "0"], 2, "error: --max-episodes must be an integer >= 1, got 0"),
    (["--render-every", "0", "--save", "x.rrd"], 2, "error: --render-every must be an integer >= 1, got 0"),
    (["--episode", "999", "--save", "x.rrd"], 1, "lift/episodes.parquet: 999: --episode: no such episode"),
    (["--where", 'source == "zz"', "--save", "x.rrd"], 1, "--where: no episode passes --where 'source == \"zz\"'"),
    (["--where", "bogus > 1", "--save", "x.rrd"], 2, "--where: unknown column: 'bogus'"),
])
def test_bad_usage_and_input(ranked, tmp_path, monkeypatch, args, code, message):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["inspect", str(ranked), *args])
    assert res.exit_code == code
    assert message in res.stderr and res.stderr.startswith("error: ")
    assert not list(tmp_path.iterdir())  # nothing written, not even a partial file


def test_color_by_needs_quality(generated_store, tmp_path):
    with pytest.raises(StoreError, match="has no percentile.dense column; run `dtdata quality` first"):
        I.run(I.InspectConfig(generated_store, color_by="dense", save=tmp_path / "c.rrd"))
    assert not list(tmp_path.iterdir())


def test_sinks(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    auto = sink.resolve("auto", None, tmp_path / "d.rrd", 9090)
    assert auto.sink == "save" and auto.where == str(tmp_path / "d.rrd") and "no display" in auto.note
    assert sink.resolve("save", tmp_path / "a.rrd", tmp_path / "d.rrd", 9090) == sink.Target("save", str(tmp_path / "a.rrd"))
    assert sink.resolve("serve", None, tmp_path / "d.rrd", 9191).where.startswith("http://localhost:9191/")
    monkeypatch.setenv("DISPLAY", ":99")
    assert sink.resolve("auto", None, tmp_path / "d.rrd", 9090).sink == ("spawn" if sink.viewer_binary() else "save")
    with pytest.raises(ConfigError, match="sink must be one of"):
        sink.resolve("print", None, tmp_path / "d.rrd", 9090)


def test_importing_starts_nothing():
    code = ("import sys, dtdata.cli, dtdata.pipelines.inspect, dtdata.viz.log, dtdata.viz.sink, dtdata.viz.blueprint, "
            "dtdata.viz.render; assert not {'rerun', 'robosuite', 'mujoco'} & set(sys.modules), sys.modules.keys()")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_render_logs_upright_frames_of_the_replayed_states(ranked, tmp_path):
    from dtdata.sim import env as E

    store = Store.open(ranked)
    row = store.episodes(TASK).filter(pl.col("episode") == 4).row(0, named=True)
    out = tmp_path / "render.rrd"
    res = I.run(I.InspectConfig(ranked, episodes=(4,), render=True, render_every=10, image_size=64, save=out))
    rendered = list(range(0, row["length"], 10))
    assert res.frames == len(rendered)
    table = _read(out, "/camera/ep4")
    assert table.column("step").to_pylist() == rendered
    fmt = table.column("/camera/ep4:ImageFormat")[0].as_py()[0]
    assert (fmt["width"], fmt["height"]) == (64, 64)
    frames = [np.array(b[0], np.uint8).reshape(64, 64, 3) for b in table.column("/camera/ep4:ImageBuffer").to_pylist()]
    # agentview: dark background above, the bright table below
    assert frames[0][:16].mean() + 40 < frames[0][-16:].mean()
    env = E.make_env(store.task(TASK)["sources"][row["source"]]["env_args"], render=True, image_size=64)
    E.restore_model(env, store.model_xml(TASK, row["model_sha256"]))
    E.set_state(env, _steps(ranked, 4, [S.STATE])[S.STATE][10])
    direct = E.render_frame(env, "agentview", 64).astype(np.int16)
    env.close()
    assert np.abs(frames[1] - direct).mean() < 2 < np.abs(frames[1] - direct[::-1]).mean()


@pytest.fixture(scope="module")
def evaluated_run(ranked, tmp_path_factory) -> Path:
    """A tiny DT trained on a copy of the ranked store, evaluated on two short rollouts."""
    from dtdata.pipelines import evaluate as E
    from dtdata.pipelines import train as T

    root = tmp_path_factory.mktemp("run")
    shutil.copytree(ranked, root / "store")
    out = root / "run"
    T.run(T.TrainPipelineConfig(inputs=(root / "store",), out=out, model="dt", context=3, steps=20, batch_size=16,
                                lr=1e-3, warmup_steps=2, device="cpu", eval_episodes=0))
    E.run(E.EvaluateConfig(out, episodes=2, horizon=15, seed=3))
    return out


def test_run_dir_shows_training_curves_and_rollouts(evaluated_run, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "run.rrd"
    res = I.run(I.InspectConfig(evaluated_run, save=out))
    assert res.kind == "run" and res.episodes == [0, 1] and res.training == ["/train/loss", "/train/lr"]
    metrics = pq.read_table(evaluated_run / "metrics.parquet")
    loss = _read(out, "/train/loss")
    assert loss.num_rows == metrics.num_rows == 20
    np.testing.assert_array_equal(_values(loss, "/train/loss:Scalar"), metrics.column("loss").to_numpy())
    rollouts = evaluated_run / "rollouts"
    for ep in (0, 1):
        want = _steps(rollouts, ep, ["rtg", S.reward_column("semi-sparse")])
        pair = _values(_read(out, f"/series/rtg_target/ep{ep}"), f"/series/rtg_target/ep{ep}:Scalar")
        assert pair.shape == (len(want["rtg"]), 2)
        np.testing.assert_allclose(pair[:, 0], want["rtg"])
        semi = want["reward.semi_sparse"]
        np.testing.assert_allclose(pair[:, 1], [semi[t:].sum() for t in range(len(semi))])
    entities = _entities(out)
    assert {"/meta/run", "/series/reward/dense/ep0", "/world/ep1/eef_path"} <= entities
    text = _static(out, "/meta/run").column("/meta/run:Text")[0].as_py()[0]
    assert "| model | dt |" in text and "success rate" in text and "| gradient steps | 20 |" in text


def test_run_dir_before_evaluation_shows_training_only(evaluated_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(evaluated_run, run, ignore=shutil.ignore_patterns("rollouts", "eval.json"))
    res = I.run(I.InspectConfig(run, save=tmp_path / "t.rrd"))
    assert res.episodes == [] and res.chosen == "no rollouts" and res.training == ["/train/loss", "/train/lr"]
    text = _static(tmp_path / "t.rrd", "/meta/run").column("/meta/run:Text")[0].as_py()[0]
    assert "not evaluated yet" in text


def test_not_a_store_nor_a_run(tmp_path):
    res = runner.invoke(app, ["inspect", str(tmp_path), "--save", str(tmp_path / "x.rrd")])
    assert res.exit_code == 1
    assert res.stderr == f"error: {tmp_path}: not a dtdata store (no dtdata.json)\n"
