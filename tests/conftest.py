"""Shared fixtures: one small generated Lift dataset per test session (real robosuite rollouts)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

GEN_SIZES = {"ph": 4, "mh": 6, "mg": 6}


def pytest_collection_modifyitems(items) -> None:
    """Every test that needs generated data (robosuite rollouts, directly or through another fixture) is
    marked `sim`; `pytest -m "not sim"` runs the rest, the fast tests `make mutate` mutates against."""
    for item in items:
        if "generated" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.sim)


@pytest.fixture(scope="session")
def generated(tmp_path_factory) -> dict[str, Path]:
    """`dtdata generate` output: {"ph": path, "mh": path, "mg": path, "mg_dense": path}."""
    from dtdata.pipelines.generate import GenerateConfig, run

    out = tmp_path_factory.mktemp("generated")
    return run(GenerateConfig(out_dir=out, task="lift", seed=0, **GEN_SIZES)).files


@pytest.fixture(scope="session")
def generated_store(generated, tmp_path_factory) -> Path:
    """The generated PH, MH and MG (sparse) files converted into one store. Copy it before changing it."""
    from dtdata.pipelines.convert import ConvertConfig, run

    out = tmp_path_factory.mktemp("store") / "store"
    run(ConvertConfig((generated["ph"], generated["mh"], generated["mg"]), out))
    return out
