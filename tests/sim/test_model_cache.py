"""dtdata.sim.model_cache: compiled MuJoCo models kept on disk (MJB), with real MuJoCo and robosuite."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dtdata.sim import model_cache as C

# a tetrahedron mesh, so that the key must cover an asset's bytes
TETRA = "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def _xml(mesh: Path | str, mass: float = 1.0) -> str:
    return textwrap.dedent(f"""\
        <mujoco>
          <asset><mesh name="tetra" file="{mesh}"/></asset>
          <worldbody>
            <body pos="0 0 1"><freejoint/><geom type="mesh" mesh="tetra" mass="{mass}"/></body>
            <geom type="plane" size="1 1 0.1"/>
          </worldbody>
        </mujoco>""")


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv(C.ENV_DIR, str(tmp_path / "cache"))
    monkeypatch.delenv(C.ENV_OFF, raising=False)
    monkeypatch.delenv(C.ENV_LIMIT, raising=False)
    monkeypatch.setattr(C, "stats", C.Stats())
    return tmp_path / "cache" / "mjb"


@pytest.fixture
def mesh(tmp_path) -> Path:
    path = tmp_path / "tetra.obj"
    path.write_text(TETRA)
    return path


def _arrays(model) -> dict[str, np.ndarray]:
    return {name: np.asarray(getattr(model, name)) for name in dir(model)
            if not name.startswith("_") and isinstance(getattr(model, name, None), np.ndarray)}


def _roll(model, steps: int = 200) -> np.ndarray:
    data = mujoco.MjData(model)
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


def test_a_second_compile_loads_the_same_model_bit_for_bit(cache, mesh):
    xml = _xml(mesh)
    compiled = C.compile_model(xml)
    assert (C.stats.hits, C.stats.writes) == (0, 1)
    assert len(list(cache.glob("*.mjb"))) == 1
    loaded = C.compile_model(xml)
    assert (C.stats.hits, C.stats.writes) == (1, 1)
    fresh = mujoco.MjModel.from_xml_string(xml)
    a, b, c = _arrays(compiled), _arrays(loaded), _arrays(fresh)
    assert a.keys() == b.keys() == c.keys() and len(a) > 50
    for name in a:
        assert a[name].tobytes() == b[name].tobytes() == c[name].tobytes(), name
    assert _roll(loaded).tobytes() == _roll(fresh).tobytes()


def test_the_key_covers_xml_asset_bytes_and_mujoco(cache, mesh):
    xml = _xml(mesh)
    key = C.model_key(xml)
    assert key is not None and key == C.model_key(xml)
    assert C.model_key(_xml(mesh, mass=2.0)) != key  # another XML
    mesh.write_text(TETRA.replace("v 0.1 0 0", "v 0.25 0 0"))  # the same XML, another mesh
    assert C.model_key(xml) != key
    assert C.model_key(_xml("tetra.obj")) is None  # a relative asset path: not cacheable
    assert C.model_key(_xml(mesh.parent / "missing.obj")) is None


def test_a_changed_asset_compiles_anew(cache, mesh):
    xml = _xml(mesh)
    C.compile_model(xml)
    mesh.write_text(TETRA.replace("v 0 0 0.1", "v 0 0 0.35"))
    model = C.compile_model(xml)
    assert (C.stats.hits, C.stats.writes) == (0, 2)
    assert model.mesh_vert.max() == pytest.approx(mujoco.MjModel.from_xml_string(xml).mesh_vert.max())


def test_off_by_environment_variable(cache, mesh, monkeypatch):
    for value in ("0", "off", "False", "no"):
        monkeypatch.setenv(C.ENV_OFF, value)
        C.compile_model(_xml(mesh))
    assert not cache.exists()
    assert (C.stats.hits, C.stats.writes, C.stats.uncached) == (0, 0, 4)


def test_a_torn_file_is_replaced(cache, mesh, caplog, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    xml = _xml(mesh)
    C.compile_model(xml)
    (path,) = cache.glob("*.mjb")
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])  # as a disk error, or a crash mid-write were it not renamed, leaves it
    with caplog.at_level(logging.WARNING, logger="dtdata.sim.model_cache"):
        model = C.compile_model(xml)
    assert "does not load" in caplog.text and path.name in caplog.text and "Truncated model file" in caplog.text
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # MuJoCo's warning went to the log, not into the cwd
    assert C.stats.writes == 2 and path.read_bytes() == whole
    assert _roll(model).tobytes() == _roll(mujoco.MjModel.from_xml_string(xml)).tobytes()


def test_bounded_least_recently_used_go_first(cache, mesh, monkeypatch):
    xmls = [_xml(mesh, mass=m) for m in (1.0, 2.0, 3.0)]
    C.compile_model(xmls[0])
    size = next(cache.glob("*.mjb")).stat().st_size
    monkeypatch.setenv(C.ENV_LIMIT, str(2.5 * size / 2**20))  # room for two
    C.compile_model(xmls[1])
    old = os.stat(cache / f"{C.model_key(xmls[0])}.mjb").st_mtime
    os.utime(cache / f"{C.model_key(xmls[1])}.mjb", (old - 100, old - 100))  # xmls[1] used longest ago
    C.compile_model(xmls[2])
    kept = {p.stem for p in cache.glob("*.mjb")}
    assert kept == {C.model_key(xmls[0]), C.model_key(xmls[2])}


def test_a_stale_temporary_file_is_swept_and_a_fresh_one_kept(cache, mesh):
    cache.mkdir(parents=True)
    stale, fresh, link = cache / ".abc.1.partial", cache / ".abc.2.partial", cache / ".abc.3.load"
    for p in (stale, fresh, link):
        p.write_bytes(b"x")
    os.utime(stale, (1, 1))
    os.utime(link, (1, 1))
    C.compile_model(_xml(mesh))
    assert not stale.exists() and not link.exists() and fresh.exists()


def test_an_unwritable_cache_compiles_as_without_it(tmp_path, mesh, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(C.ENV_DIR, str(blocker))
    monkeypatch.setattr(C, "stats", C.Stats())
    model = C.compile_model(_xml(mesh))
    assert model.nbody == 2 and C.stats.uncached == 1


def test_the_default_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv(C.ENV_DIR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert C.cache_dir() == tmp_path / "dtdata" / "mjb"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert C.cache_dir() == Path.home() / ".cache" / "dtdata" / "mjb"


def test_concurrent_writers_leave_one_loadable_model(cache, mesh):
    xml = _xml(mesh)
    script = textwrap.dedent(f"""\
        import sys
        from dtdata.sim import model_cache as C
        for _ in range(20):
            for f in C.cache_dir().glob("*.mjb"):
                f.unlink(missing_ok=True)  # every round a fresh write, racing the other process
            C.compile_model({xml!r})
        print(C.stats.hits + C.stats.writes)
        """)
    env = {**os.environ, C.ENV_DIR: str(cache.parent)}
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0] and [o.strip() for o in outs] == ["20", "20"]
    assert sorted(p.name for p in cache.iterdir()) == [f"{C.model_key(xml)}.mjb"]  # no temporary file or link left
    (path,) = cache.glob("*.mjb")
    assert _roll(mujoco.MjModel.from_binary_path(str(path))).tobytes() == _roll(
        mujoco.MjModel.from_xml_string(xml)).tobytes()


def test_robosuite_env_builds_hit_the_cache_and_behave_the_same(cache):
    """make_env's compile and a hard reset's go through the cache; the env from a cached model steps the same."""
    from dtdata.sim import env as E

    args = E.default_env_args("can", reward_shaping=True)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(15, 7))

    def play() -> np.ndarray:
        env = E.make_env(args, seed=3)
        E.hard_reset(env)
        out = [env.sim.get_state().flatten()]
        for a in actions:
            env.step(a)
            out.append(env.sim.get_state().flatten())
        E.close(env)
        return np.stack(out)

    first = play()
    assert C.stats.writes >= 1
    hits, writes = C.stats.hits, C.stats.writes
    second = play()
    assert C.stats.hits > hits and C.stats.writes == writes  # nothing compiled twice
    assert first.tobytes() == second.tobytes()


def _plain(xml: str) -> str:
    """MuJoCo writes a mesh's content_type only after a process's first decode of its file, cache or not."""
    return re.sub(r' content_type="[^"]*"', "", xml)


@pytest.mark.parametrize("task", ["lift", "can"])
def test_get_xml_of_a_cached_model_is_robosuites_own(cache, monkeypatch, task):
    """robosuite's get_xml saves MuJoCo's last compiled model, whatever model it is given: a simulation on a
    model from the cache (on-disk or in-process) still gets its own text, after the env build (robosuite changes
    the model after compiling it: Can's visual objects move) and after recorded-model loads, even when another
    model was compiled in between."""
    from dtdata.sim import env as E

    args = E.default_env_args(task, reward_shaping=True)
    other = E.default_env_args("lift" if task == "can" else "can", reward_shaping=True)

    def texts() -> list[str]:
        E.clear_model_cache()
        env = E.make_env(args, seed=4)
        built = env.sim.model.get_xml()
        E.close(E.make_env(other, seed=4))  # MuJoCo's last compile is now another task's
        E.restore_model(env, built)
        loaded = env.sim.model.get_xml()
        E.restore_model(env, E.make_env(args, seed=5).sim.model.get_xml())
        E.restore_model(env, built)  # from the in-process cache
        return [_plain(t) for t in (built, loaded, env.sim.model.get_xml())]

    monkeypatch.setenv(C.ENV_OFF, "0")
    off = texts()
    monkeypatch.setenv(C.ENV_OFF, "1")
    cold = texts()
    warm = texts()
    assert C.stats.hits >= 4
    assert off == cold == warm
    assert "VisualCan_main\" pos=" in off[0] if task == "can" else True
