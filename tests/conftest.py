"""Shared fixtures: one small generated Lift dataset per test session (real robosuite rollouts).

Under pytest-xdist (`make test` runs on every core) the expensive, read-only fixtures are built once per
session, not once per worker: the first worker to need one builds it in the session's shared temporary
folder under a file lock, and the others wait for it and read it (`shared`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
# Rich wraps tables at the terminal's width; a worker process has none. One width for every run of the tests.
os.environ["COLUMNS"] = "200"

GEN_SIZES = {"ph": 4, "mh": 6, "mg": 6}


#: The modules that take longest, longest first, with their seconds in one quiet `make test` on 2 cores
#: (2026-12-24). `make test` hands whole modules to its workers in collection order (--dist loadscope
#: --no-loadscope-reorder), so these start first and the short ones fill in after them: longest first keeps
#: one worker from starting a minute-long module while the other runs out of work. Order only: which tests run
#: and what they assert does not depend on it. A module not listed keeps its place after these.
LONGEST_FIRST = (
    "test_corpus.py",  # 86 s: robomimic's own scripts build the corpus
    "test_engines.py",  # 67 s: a Ray instance and its actors
    "test_reproduce.py",  # 65 s: the tiny reproduction, end to end
    "test_obs_semantics.py",  # 47 s
    "test_docs.py",  # 46 s: the getting-started session
    "test_obs.py",  # 35 s
    "test_store_concurrency.py",  # 32 s
    "test_relabel.py",  # 30 s
    "test_can.py",  # 27 s
    "test_cut_oracle.py",  # 22 s
    "test_evaluate.py",  # 18 s
)


def pytest_collection_modifyitems(items) -> None:
    """Every test that needs generated data (robosuite rollouts, directly or through another fixture) is
    marked `sim`; `pytest -m "not sim"` runs the rest, the fast tests `make mutate` mutates against. Then the
    modules of LONGEST_FIRST are moved to the front, in its order (a stable sort: within a module, and among the
    other modules, the order is pytest's own)."""
    for item in items:
        if "generated" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.sim)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session", autouse=True)
def model_cache_folder(tmp_path_factory) -> Path:
    """Compiled MuJoCo models (dtdata.sim.model_cache) are kept for the session, shared by its workers and by
    the dtdata processes the tests start, and never in the user's own cache (unless DTDATA_CACHE_DIR names it)."""
    if "DTDATA_CACHE_DIR" not in os.environ:
        base = tmp_path_factory.getbasetemp()
        root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
        os.environ["DTDATA_CACHE_DIR"] = str(root / "dtdata-cache")
    return Path(os.environ["DTDATA_CACHE_DIR"])


def shared(tmp_path_factory, name: str, build: Callable[[Path], Any], encode=None, decode=None) -> Any:
    """build(folder) once per test session, whatever the number of xdist workers; its result (JSON-able after
    `encode`) is handed to every worker (after `decode`). What it builds must only be read by the tests."""
    from filelock import FileLock

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:  # one process: nothing to share
        return build(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent  # the session's folder, above every worker's own
    folder, done = root / f"shared-{name}", root / f"shared-{name}.json"
    with FileLock(str(root / f"shared-{name}.lock")):
        if not done.is_file():
            folder.mkdir(exist_ok=True)
            value = build(folder)
            done.write_text(json.dumps(encode(value) if encode else value))
            return value
    value = json.loads(done.read_text())
    return decode(value) if decode else value


@pytest.fixture(scope="session")
def generated(tmp_path_factory) -> dict[str, Path]:
    """`dtdata generate` output: {"ph": path, "mh": path, "mg": path, "mg_dense": path}."""
    from dtdata.pipelines.generate import GenerateConfig, run

    def build(out: Path) -> dict[str, Path]:
        return run(GenerateConfig(out_dir=out, task="lift", seed=0, **GEN_SIZES)).files

    return shared(tmp_path_factory, "generated", build, encode=lambda files: {k: str(v) for k, v in files.items()},
                  decode=lambda files: {k: Path(v) for k, v in files.items()})


CAN_SIZES = {"ph": 2, "mh": 0, "mg": 2}  # each generated Can demo costs ~3-6 s


@pytest.fixture(scope="session")
def can_generated(tmp_path_factory) -> dict[str, Any]:
    """`dtdata generate --task can --ph 2 --mh 0 --mg 2 --seed 0` by the CLI, once per session: its --json summary
    ("doc") and its files by source ("ph", "mg", "mg_dense")."""
    from typer.testing import CliRunner

    from dtdata.cli import app

    def build(out: Path) -> dict[str, Any]:
        sizes = [f"--{k}={v}" for k, v in CAN_SIZES.items()]
        res = CliRunner().invoke(app, ["generate", str(out), "--task", "can", *sizes, "--seed", "0", "--json"])
        assert res.exit_code == 0, res.output
        doc = json.loads(res.stdout)
        return {"doc": doc, "files": {row["source"]: row["file"] for row in doc["rows"]}}

    made = shared(tmp_path_factory, "can_generated", build)
    return {"doc": made["doc"], "files": {k: Path(v) for k, v in made["files"].items()}}


@pytest.fixture(scope="session")
def generated_store(generated, tmp_path_factory) -> Path:
    """The generated PH, MH and MG (sparse) files converted into one store. Copy it before changing it."""
    from dtdata.pipelines.convert import ConvertConfig, run

    def build(folder: Path) -> Path:
        run(ConvertConfig((generated["ph"], generated["mh"], generated["mg"]), folder / "store"))
        return folder / "store"

    return shared(tmp_path_factory, "store", build, encode=str, decode=Path)
