"""`dtdata relabel` imports neither torch, rerun nor ray: they would add seconds to every start."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

HEAVY = ("torch", "rerun", "ray")

PROBE = f"""
HEAVY = {HEAVY!r}
import json, runpy, sys
sys.argv = ["dtdata", "relabel", sys.argv[1], "--workers", sys.argv[2], "--json"]
try:
    runpy.run_module("dtdata.cli", run_name="__main__")
except SystemExit as exc:
    code = exc.code
else:
    code = 0
heavy = sorted({{m.split(".")[0] for m in sys.modules}} & set(HEAVY))
print(json.dumps({{"code": code, "heavy": heavy, "robosuite": "robosuite" in sys.modules}}), file=sys.stderr)
"""


def test_relabel_imports_no_torch_rerun_or_ray(generated_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(generated_store, store)
    done = subprocess.run([sys.executable, "-c", PROBE, str(store), "1"], capture_output=True, text=True)
    report = json.loads(done.stderr.strip().splitlines()[-1])
    assert report["code"] in (0, None), done.stderr
    assert report["robosuite"]  # it really replayed
    assert json.loads(done.stdout)["tasks"][0]["states"] > 0
    assert report["heavy"] == []
