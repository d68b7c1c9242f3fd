"""Writers in separate processes at the same time, over several rounds: each either succeeds with its work
present afterwards, or fails with one `error:` line naming what changed, leaving the other's work whole.
Readers in a loop meanwhile only ever see committed snapshots."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dtdata import schemas as S
from dtdata.api import open_store
from dtdata.io.store import Store
from tests.factories import make_file

ROUNDS = 3
CLI = "import sys; from dtdata.cli import main; sys.argv[0] = 'dtdata'; main()"


def _start(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _pair(a: list[str], b: list[str]) -> list[tuple[int, str]]:
    procs = [_start(*a), _start(*b)]
    out = []
    for p in procs:
        _, err = p.communicate(timeout=300)
        out.append((p.returncode, err))
    return out


def _check_failure(rc: int, err: str) -> bool:
    """True if the command succeeded; else it must have failed with exactly one error line about a conflict."""
    if rc == 0:
        return True
    noise = ("[robosuite", "WARNING:", "INFO:")  # robosuite's import-time logging
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(noise)]
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "while this command ran" in lines[0], lines[0]
    return False


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    return {name: make_file(d / f"{name}.hdf5", 3, seed=i) for i, name in enumerate(["lift_mg", "lift_ph", "more_mg"])}


def _consistent(store: Path) -> Store:
    s = Store.open(store)
    eps = s.episodes("lift")
    assert eps["episode"].n_unique() == eps.height
    assert eps.height == sum(f.episodes for f in s.files("lift"))
    steps = s.read_steps("lift", [S.ACTION])
    assert steps.num_rows == eps["length"].sum() == sum(f.steps for f in s.files("lift"))
    return s


def test_two_converts_of_different_files_both_land(tmp_path, files):
    table = []
    for r in range(ROUNDS):
        store = tmp_path / f"store{r}"
        (rc1, e1), (rc2, e2) = _pair(["convert", str(files["lift_mg"]), "--out", str(store)],
                                     ["convert", str(files["more_mg"]), "--out", str(store), "--source", "mg"])
        assert rc1 == 0 and rc2 == 0, (e1, e2)  # disjoint changes: both re-base
        s = _consistent(store)
        assert sorted(f.name for f in s.files("lift")) == ["lift_mg.hdf5", "more_mg.hdf5"]
        assert len({f.part for f in s.files("lift")}) == 2
        table.append((rc1, rc2))
    assert len(table) == ROUNDS


def _quality_store(tmp_path, files) -> Path:
    base = tmp_path / "base"
    subprocess.run([sys.executable, "-c", CLI, "convert", str(files["lift_mg"]), str(files["lift_ph"]), "--out",
                    str(base)], check=True, capture_output=True,
                   env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    from dtdata.pipelines import quality

    quality.run(quality.QualityConfig(base, rewards=("recorded",)))
    return base


def _has_selection(s: Store, name: str) -> None:
    record = s.task("lift")["selections"][name]
    eps = s.episodes("lift")
    assert eps.filter(eps["filter_keys"].list.contains(name)).height == record["episodes"]


@pytest.mark.parametrize("other", ["select", "quality", "convert"])
def test_select_beside_another_writer(tmp_path, files, other):
    base = _quality_store(tmp_path, files)
    for r in range(ROUNDS):
        store = tmp_path / f"store{r}"
        shutil.copytree(base, store, symlinks=True)
        a = ["select", str(store), "--top", "50%", "--reward", "recorded", "--name", "best"]
        b = {"select": ["select", str(store), "--top", "34%", "--reward", "recorded", "--name", "third"],
             "quality": ["quality", str(store), "--reward", "recorded"],
             "convert": ["convert", str(files["more_mg"]), "--out", str(store), "--source", "mg"]}[other]
        (rc1, e1), (rc2, e2) = _pair(a, b)
        ok1, ok2 = _check_failure(rc1, e1), _check_failure(rc2, e2)
        s = _consistent(store)
        if ok1:
            _has_selection(s, "best")
        if other == "select":
            assert ok1 and ok2, (e1, e2)  # other names of the same filter_keys column re-base
            _has_selection(s, "third")
        if other == "quality" and ok2:
            assert "return.recorded" in s.episodes("lift").columns
        if other == "convert":
            assert ok2, e2  # convert reads nothing select wrote
            assert "more_mg.hdf5" in [f.name for f in s.files("lift")]
            if ok1:
                from dtdata.pipelines import select

                # made before the convert: stale; made after it (select started once it had committed): not
                last = s.task("lift")["history"][-1]["command"]
                assert (select.stale_reason(s.meta("lift"), "best") is not None) == (last == "convert")


def test_readers_see_committed_snapshots_while_commits_run(tmp_path, files):
    base = _quality_store(tmp_path, files)
    writers = [_start("select", str(base), "--top", f"{p}%", "--reward", "recorded", "--name", f"s{p}")
               for p in (20, 40, 60, 80)]
    writers.append(_start("convert", str(files["more_mg"]), "--out", str(base), "--source", "mg"))
    reads = 0
    while reads < 5 or any(w.poll() is None for w in writers):
        ds = open_store(base)
        assert ds.episodes("lift").height >= 6
        sel = ds.select(task="lift")  # the Dataset follows new commits; a Selection keeps its snapshot
        steps = sel.steps([S.ACTION])  # raises if the parts read disagree with the episodes table
        assert len(steps[S.ACTION]) == sel.num_steps
        _consistent(base)
        reads += 1
    done = [_check_failure(w.returncode, w.communicate()[1]) for w in writers]
    assert done[-1]  # the convert read nothing a select wrote
    s = _consistent(base)
    for p, ok in zip((20, 40, 60, 80), done, strict=False):
        if ok:
            _has_selection(s, f"s{p}")


RELABEL_PAIRS = {
    "select": lambda st, f: ["select", str(st), "--top", "50%", "--reward", "recorded", "--name", "best"],
    "quality": lambda st, f: ["quality", str(st), "--reward", "recorded"],
    "convert": lambda st, f: ["convert", str(f["mh"]), "--out", str(st)],
    "relabel": lambda st, f: ["relabel", str(st), "--reward", "sparse"],
}


@pytest.mark.parametrize("other", list(RELABEL_PAIRS))
def test_relabel_beside_another_writer(tmp_path, generated, other):
    base = tmp_path / "base"
    from dtdata.pipelines import convert

    convert.run(convert.ConvertConfig((generated["ph"],), base))
    for r in range(2):
        store = tmp_path / f"store{r}"
        shutil.copytree(base, store, symlinks=True)
        a = ["relabel", str(store), "--reward", "dense"]
        b = RELABEL_PAIRS[other](store, generated)
        (rc1, e1), (rc2, e2) = _pair(a, b)
        ok1, ok2 = _check_failure(rc1, e1), _check_failure(rc2, e2)
        assert ok1 or ok2, (e1, e2)  # the first to commit always lands
        s = _consistent(store)
        schema = s.steps_schema("lift").names
        if ok1 and (other != "convert" or not ok2):
            assert "reward.dense" in schema and "dense" in s.task("lift")["rewards"]
        if other == "convert" and ok2:
            assert "mh" in {f.source for f in s.files("lift")}
            assert not s.task("lift")["rewards"] or ok1 and "dense" in s.task("lift")["rewards"]
            if s.task("lift")["rewards"]:  # relabel came last: every part has its rewards
                assert s.read_steps("lift", ["reward.dense"])["reward.dense"].null_count == 0
        if other == "select" and ok2:
            _has_selection(s, "best")
        if other == "relabel" and ok2:
            assert "reward.sparse" in schema
