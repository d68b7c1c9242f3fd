"""Every bad input: one `error:` line naming file, demo and field; exit 1; the store exactly as it was."""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from tests.factories import make_file

runner = CliRunner()


def snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*")) if p.is_file()
    }


def _edit(path: Path, fn) -> Path:
    with h5py.File(path, "r+") as h5:
        fn(h5)
    return path


def _replace(h5, key, value):
    del h5[key]
    h5[key] = value


def _bad_files(tmp: Path) -> dict[str, tuple[Path, list[str]]]:
    """name -> (file, strings the error line must contain)."""
    def base(name):
        return make_file(tmp / f"{name}_ph.hdf5", 3, lengths=[6, 7, 8])

    cases: dict[str, tuple[Path, list[str]]] = {}
    p = base("truncated")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])
    cases["truncated"] = (p, ["truncated_ph.hdf5"])
    p = tmp / "text_ph.hdf5"
    p.write_text("not hdf5 at all\n")
    cases["not-hdf5"] = (p, ["text_ph.hdf5", "not a readable HDF5 file"])
    p = _edit(base("nodata"), lambda h: h.move("data", "other"))
    cases["missing-group"] = (p, ["nodata_ph.hdf5", "data", "missing group"])
    p = _edit(base("noenv"), lambda h: h["data"].attrs.__delitem__("env_args"))
    cases["missing-attribute"] = (p, ["noenv_ph.hdf5", "env_args", "missing attribute"])
    p = _edit(base("badjson"), lambda h: h["data"].attrs.__setitem__("env_args", "{not json"))
    cases["env-args-not-json"] = (p, ["badjson_ph.hdf5", "env_args", "not valid JSON"])
    p = _edit(base("noactions"), lambda h: h.__delitem__("data/demo_1/actions"))
    cases["missing-dataset"] = (p, ["noactions_ph.hdf5", "demo_1", "actions", "missing dataset"])
    p = _edit(base("short"), lambda h: _replace(h, "data/demo_2/obs/object", np.zeros((5, 10))))
    cases["length-mismatch"] = (p, ["short_ph.hdf5", "demo_2", "obs/object", "length mismatch"])
    p = _edit(base("width"), lambda h: _replace(h, "data/demo_1/obs/object", np.zeros((7, 9))))
    cases["wrong-width"] = (p, ["width_ph.hdf5", "demo_1", "obs/object", "differs from the file's first demo"])
    p = _edit(base("dtype"), lambda h: _replace(h, "data/demo_1/states", np.zeros((7, 32), np.float32)))
    cases["wrong-dtype"] = (p, ["dtype_ph.hdf5", "demo_1", "states", "<f4"])
    p = _edit(base("strings"), lambda h: _replace(h, "data/demo_0/rewards", np.array([b"x"] * 6)))
    cases["string-dtype"] = (p, ["strings_ph.hdf5", "demo_0", "rewards", "unsupported dtype"])

    def put_nan(h):
        a = h["data/demo_1/actions"][()]
        a[3, 2] = np.nan
        _replace(h, "data/demo_1/actions", a)

    cases["nan"] = (_edit(base("nan"), put_nan), ["nan_ph.hdf5", "demo_1", "actions", "NaN or inf (first at step 3)"])

    def put_inf(h):
        a = h["data/demo_2/obs/robot0_eef_pos"][()]
        a[5, 0] = np.inf
        _replace(h, "data/demo_2/obs/robot0_eef_pos", a)

    cases["inf"] = (_edit(base("inf"), put_inf), ["inf_ph.hdf5", "demo_2", "obs/robot0_eef_pos", "NaN or inf"])

    def empty(h):
        for k in list(h["data/demo_0"].keys()):
            del h[f"data/demo_0/{k}"]
        h["data/demo_0/actions"] = np.zeros((0, 7))
        h["data/demo_0"].attrs["num_samples"] = 0

    cases["empty-demo"] = (_edit(base("empty"), empty), ["empty_ph.hdf5", "demo_0", "actions", "empty demo"])
    p = make_file(tmp / "mask_ph.hdf5", 2, masks={"train": ["demo_0", "demo_7"]})
    cases["mask-unknown-demo"] = (p, ["mask_ph.hdf5", "mask/train", "unknown demo 'demo_7'"])
    p = _edit(base("range"), lambda h: _replace(h, "data/demo_1/actions", np.full((7, 7), 1.5)))
    cases["action-range"] = (p, ["range_ph.hdf5", "demo_1", "actions", "outside [-1, 1]"])
    p = _edit(base("count"), lambda h: h["data/demo_1"].attrs.__setitem__("num_samples", 99))
    cases["num-samples"] = (p, ["count_ph.hdf5", "demo_1", "num_samples"])
    p = make_file(tmp / "unknown.hdf5", 2)
    cases["unknown-source"] = (p, ["unknown.hdf5", "cannot tell the source tier"])
    p = tmp / "missing_ph.hdf5"
    cases["missing-file"] = (p, ["missing_ph.hdf5", "no such file"])
    return cases


CASES = [
    "truncated", "not-hdf5", "missing-group", "missing-attribute", "env-args-not-json", "missing-dataset",
    "length-mismatch", "wrong-width", "wrong-dtype", "string-dtype", "nan", "inf", "empty-demo",
    "mask-unknown-demo", "action-range", "num-samples", "unknown-source", "missing-file",
]


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    return _bad_files(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("case", CASES)
def test_bad_input_fails_cleanly(case, bad_files, tmp_path):
    store = tmp_path / "store"
    good = make_file(tmp_path / "good_mg.hdf5", 2)
    assert runner.invoke(app, ["convert", str(good), "--out", str(store)]).exit_code == 0
    before = snapshot(store)
    path, needles = bad_files[case]
    result = runner.invoke(app, ["convert", str(good), str(path), "--out", str(store)])
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert snapshot(store) == before  # staged writes never reached the store


def test_validate_lists_every_problem(bad_files, tmp_path):
    p = make_file(tmp_path / "multi_ph.hdf5", 3, lengths=[6, 7, 8])

    def break_two(h):
        _replace(h, "data/demo_0/obs/object", np.zeros((2, 10)))
        a = h["data/demo_2/actions"][()]
        a[0, 0] = np.nan
        _replace(h, "data/demo_2/actions", a)

    _edit(p, break_two)
    result = runner.invoke(app, ["validate", str(p)])
    assert result.exit_code == 1
    problems = [ln for ln in result.stderr.splitlines() if ln.startswith("problem:")]
    assert any("demo_0" in ln and "obs/object" in ln for ln in problems)
    assert any("demo_2" in ln and "actions" in ln and "NaN" in ln for ln in problems)


def test_validate_good_file_and_store(tmp_path):
    good = make_file(tmp_path / "good_ph.hdf5", 3)
    assert runner.invoke(app, ["validate", str(good)]).exit_code == 0
    store = tmp_path / "store"
    assert runner.invoke(app, ["convert", str(good), "--out", str(store)]).exit_code == 0
    result = runner.invoke(app, ["validate", str(store)])
    assert result.exit_code == 0, result.output
    assert "0 problems" in result.stdout


def test_bad_usage_exits_2(tmp_path):
    good = make_file(tmp_path / "good_ph.hdf5", 2)
    result = runner.invoke(app, ["convert", str(good), "--out", str(tmp_path / "s"), "--source", "xx"])
    assert result.exit_code == 2
    assert "error: --source must be auto or one of ph, mh, mg" in result.stderr
