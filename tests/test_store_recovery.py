"""kill -9 of a command inside its commit (before and after the COMMITTED marker), an interrupted
roll-forward, and staging folders whose writer is alive or gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from filelock import Timeout

from dtdata import schemas as S
from dtdata.io import commit as C
from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig, run
from tests.factories import make_file

# a select that stops inside its commit, holding the store's lock: at `where`, it writes READY and sleeps
HANG = """
import sys, time
from pathlib import Path
from dtdata.io import commit as C, rebase as RB
where, ready = sys.argv[1], Path(sys.argv[2])
def hang(*a, **k):
    ready.write_text("1")
    time.sleep(600)
if where == "after-marker":
    C.roll_forward = hang
else:
    RB.merge_manifest = hang
from dtdata.pipelines import quality
quality.run(quality.QualityConfig(Path(sys.argv[3]), rewards=("recorded",)))
"""


@pytest.fixture
def store(tmp_path) -> Path:
    path = tmp_path / "store"
    run(ConvertConfig((make_file(tmp_path / "lift_mg.hdf5", 3),), path))
    return path


def _killed_inside_commit(store: Path, where: str, tmp_path: Path) -> None:
    ready = tmp_path / "ready"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", HANG, where, str(ready), str(store)], env=env)
    deadline = time.time() + 120
    while not ready.exists():
        assert proc.poll() is None and time.time() < deadline, "the command never reached its commit"
        time.sleep(0.05)
    with pytest.raises(Timeout):  # it holds the store's lock
        C.store_lock(store, timeout=0).acquire()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def test_kill_after_marker_is_rolled_forward_by_the_next_open(store, tmp_path):
    _killed_inside_commit(store, "after-marker", tmp_path)
    assert list(store.glob(f"{C.STAGING_PREFIX}*/{C.COMMITTED}"))
    s = Store.open(store)  # finishes the commit: the lock died with its holder
    assert "return.recorded" in s.episodes("lift").columns
    assert "recorded" in s.task("lift")["quality"]
    assert not [p for p in store.glob(f"{C.STAGING_PREFIX}*") if p.is_dir()]
    assert (store / "lift").resolve() == s.task_dir("lift").resolve()


def test_kill_before_marker_is_dropped_and_the_next_command_commits(store, tmp_path):
    manifest = (store / S.MANIFEST).read_text()
    _killed_inside_commit(store, "before-marker", tmp_path)
    assert [p for p in store.glob(f"{C.STAGING_PREFIX}*") if p.is_dir()]
    s = Store.open(store)
    assert (store / S.MANIFEST).read_text() == manifest  # as the command found it
    assert not [p for p in store.glob(f"{C.STAGING_PREFIX}*") if p.is_dir()]
    assert "return.recorded" not in s.episodes("lift").columns
    from dtdata.pipelines import quality

    quality.run(quality.QualityConfig(store, rewards=("recorded",)))  # the lock is free again
    assert "return.recorded" in Store.open(store).episodes("lift").columns


def test_roll_forward_interrupted_midway_is_finished(store, monkeypatch):
    from dtdata.pipelines import quality

    real = C._point
    monkeypatch.setattr(C, "_point", lambda *a: (_ for _ in ()).throw(OSError("power cut")))
    with pytest.raises(OSError):
        quality.run(quality.QualityConfig(store, rewards=("recorded",)))
    monkeypatch.setattr(C, "_point", real)
    assert list(store.glob(f"{C.STAGING_PREFIX}*/{C.COMMITTED}"))  # the manifest is in, the link is not
    s = Store.open(store)
    assert "return.recorded" in s.episodes("lift").columns
    assert (store / "lift").resolve() == s.task_dir("lift").resolve()
    assert not [p for p in store.glob(f"{C.STAGING_PREFIX}*") if p.is_dir()]


def test_a_live_writers_old_staging_folder_is_kept(store):
    txn = Store.open(store).transaction("test")
    txn.touch("lift")
    old = time.time() - 3600
    os.utime(txn.staging, (old, old))  # age says nothing: the writer still holds its lock
    Store.open(store)
    assert txn.staging.is_dir()
    txn._lock.release()  # the writer is gone
    Store.open(store)
    assert not txn.staging.exists()
