"""`make reproduce`'s script: a tiny run end to end (real generate, train, evaluate), its resume, and the findings."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

from reproduce_report import findings  # noqa: E402


def _reproduce(out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPTS / "reproduce.py"), "--tiny", "--tasks", "lift", "--rows", "dt1",
           "--episodes", "1", "--targets", "p10,max", "--out", str(out), "--results", str(out / "RESULTS.md"), *extra]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_tiny_reproduction_writes_every_section_and_resumes(tmp_path):
    out = tmp_path / "rep"
    first = _reproduce(out)
    assert first.returncode == 0, first.stderr
    text = (out / "RESULTS.md").read_text()
    assert "| DT-1 (GMM) | ph+mh+mg |" in text and "85% / 397" in text  # the seed's figure beside the row
    assert "### Return conditioning (dt1" in text and "| p10 |" in text and "| max |" in text
    assert "--tiny: a check that it runs" in text
    results = json.loads((out / "results.json").read_text())
    (lift,) = results["tasks"]
    assert [c["target"] for c in lift["conditioning"]] == ["p10", "max"]
    stats = lift["conditioning"]
    assert stats[0]["target_return"] < stats[1]["target_return"]  # p10 of the training returns below their max
    assert all(c["episodes"] == 1 for c in stats)
    trains = (out / "commands.log").read_text().count("$ dtdata train ")
    assert trains == 1

    again = _reproduce(out)  # the same command: finished runs are kept, nothing is trained or evaluated again
    assert again.returncode == 0, again.stderr
    log = (out / "commands.log").read_text()
    assert log.count("$ dtdata train ") == 1 and log.count("$ dtdata evaluate ") == 2

    bad = _reproduce(out, "--rows", "dt7")
    assert bad.returncode != 0 and "unknown rows ['dt7']" in bad.stderr


def _row(key, rate, lo, hi, context=1):
    return {"key": key, "label": key, "context": context, "success_rate": rate, "success_ci95": [lo, hi]}


def test_findings_compare_success_by_wilson_intervals():
    task = {"rows": [_row("bc", 0.3, 0.2, 0.45), _row("dt1", 0.5, 0.36, 0.64),
                     _row("dt20", 0.95, 0.85, 0.99, context=20), _row("dt20-gaussian", 0.9, 0.79, 0.96, context=20),
                     _row("pbc25", 0.6, 0.46, 0.72)]}
    text = "\n".join(findings(task))
    assert "DT-20 against naive BC: above (95% vs 30%" in text
    assert "GMM head against Gaussian (DT-20): level (intervals overlap)" in text
    assert "1: 50% → 20: 95%; K=20 against K=1: above" in text
    assert "pbc25: against naive BC above, against DT-20 below" in text
