"""`make reproduce`'s script: a tiny run end to end (real generate, train, evaluate), its resume, and the findings."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

from reproduce_report import findings  # noqa: E402


def _reproduce(out: Path, *extra: str) -> subprocess.CompletedProcess:
    """The tiny table, one process per command (--workers 1): the suite already keeps every core busy, so a pool
    would only add its start-up; the pools themselves are tested beside the commands that use them."""
    cmd = [sys.executable, str(SCRIPTS / "reproduce.py"), "--tiny", "--tasks", "lift", "--rows", "dt1",
           "--seeds", "0,1", "--episodes", "1", "--targets", "p10,max", "--workers", "1", "--out", str(out),
           "--results", str(out / "RESULTS.md"), *extra]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_tiny_reproduction_writes_every_section_and_resumes(tmp_path):
    out = tmp_path / "rep"
    first = _reproduce(out, "--records", str(out / "records"))
    assert first.returncode == 0, first.stderr
    assert sorted(p.name for p in (out / "records" / "lift" / "runs" / "dt1" / "seed0").iterdir()) == [
        "eval.json", "metrics.parquet", "reproduce.json", "run.json"]
    # the store's stages keep their stamps in the records, not their data
    assert sorted(str(p.relative_to(out / "records" / "lift")) for p in (out / "records" / "lift").glob("[dp]*/**/*")
                  if p.is_file()) == ["data/reproduce.json", "prepared/convert/reproduce.json",
                                      "prepared/quality/reproduce.json", "prepared/relabel/reproduce.json"]
    text = (out / "RESULTS.md").read_text()
    assert "| DT-1 (GMM) | ph+mh+mg |" in text and "85% / 397" in text  # the seed's figure beside the row
    assert "### Return conditioning (dt1" in text and "| p10 |" in text and "| max |" in text
    assert "--tiny: a check that it runs" in text and "training seeds S = 0, 1" in text
    results = json.loads((out / "results.json").read_text())
    (lift,) = results["tasks"]
    (row,) = lift["rows"]
    assert row["seeds"] == [0, 1] and len(row["success_rates"]) == 2 and row["eval_episodes"] == 1
    assert [c["target"] for c in lift["conditioning"]] == ["p10", "max"]
    stats = lift["conditioning"]
    assert stats[0]["target_return"] < stats[1]["target_return"]  # p10 of the training returns below their max
    assert all(c["episodes"] == 1 for c in stats)
    log = (out / "commands.log").read_text()
    assert log.count("$ dtdata train ") == 2 and "--seed 0" in log and "--seed 1" in log
    assert "--eval-seed 100000" in log and "--eval-horizon 60" in log  # --tiny: 60-step episodes
    runs = [json.loads((out / "lift" / "runs" / "dt1" / f"seed{s}" / "eval.json").read_text()) for s in (0, 1)]
    assert [r["seed"] for r in runs] == [100000, 100000]  # every seed's run on the same evaluation episodes
    seconds = results["meta"]["seconds"]

    again = _reproduce(out, "--records", str(out / "records"))  # the same command: finished runs are kept, nothing is trained or evaluated again
    assert again.returncode == 0, again.stderr
    log = (out / "commands.log").read_text()
    assert log.count("$ dtdata train ") == 2 and log.count("$ dtdata evaluate ") == 2
    assert json.loads((out / "results.json").read_text())["meta"]["seconds"] == seconds  # carried across sittings

    # records keep no checkpoint: the conditioning check trains the best DT's first seed again, and stops unless
    # that gives the recorded evaluation, episode for episode
    seed0 = out / "lift" / "runs" / "dt1" / "seed0"
    (seed0 / "checkpoint.pt").unlink()
    for folder in (out / "lift" / "runs" / "dt1@max", out / "records" / "lift" / "runs" / "dt1@max"):
        shutil.rmtree(folder)
    recorded = (seed0 / "eval.json").read_text()
    tampered = json.loads(recorded)
    tampered["rows"][0]["return"] += 1e-9
    (seed0 / "eval.json").write_text(json.dumps(tampered))
    differs = _reproduce(out, "--records", str(out / "records"))
    assert differs.returncode != 0 and "differs from its record in 1 of 1 episodes" in differs.stderr
    assert not (out / "lift" / "runs" / "dt1@max" / "eval.json").exists()
    (seed0 / "eval.json").write_text(recorded)
    restored = _reproduce(out, "--records", str(out / "records"))
    assert restored.returncode == 0, restored.stderr
    log = (out / "commands.log").read_text()
    assert log.count("$ dtdata train ") == 4 and log.count("$ dtdata evaluate ") == 3  # two retrains, one evaluate
    assert (seed0 / "checkpoint.pt").is_file() and not (seed0.parent / "seed0.retrain").exists()
    timings = dict(json.loads((out / "results.json").read_text())["meta"]["timings"])
    assert timings["lift: dt1 seed 0 trained again for its checkpoint"] > 0
    assert json.loads((out / "records" / "lift" / "runs" / "dt1@max" / "reproduce.json").read_text())["retrained"]
    assert json.loads((out / "results.json").read_text())["tasks"][0]["conditioning"] == stats
    again = _reproduce(out, "--records", str(out / "records"))  # resumed: the retrain's time is carried, not redone
    assert again.returncode == 0 and (out / "commands.log").read_text().count("$ dtdata train ") == 4
    assert dict(json.loads((out / "results.json").read_text())["meta"]["timings"]) == timings

    # another machine: a fresh work folder and the records of the first; --report runs nothing, and neither does
    # the table itself, every run being finished (no data is generated for nothing); both count the same time
    elsewhere = tmp_path / "elsewhere"
    report = _reproduce(elsewhere, "--records", str(out / "records"), "--report")
    assert report.returncode == 0, report.stderr
    assert not (elsewhere / "commands.log").exists() or "$ dtdata" not in (elsewhere / "commands.log").read_text()
    assert dict(json.loads((elsewhere / "results.json").read_text())["meta"]["timings"]) == timings
    finished = _reproduce(tmp_path / "finished", "--records", str(out / "records"))
    assert finished.returncode == 0, finished.stderr
    assert not (tmp_path / "finished" / "commands.log").exists()  # no command ran
    assert not (tmp_path / "finished" / "lift" / "data").exists()
    assert dict(json.loads((tmp_path / "finished" / "results.json").read_text())["meta"]["timings"]) == timings
    moved = json.loads((elsewhere / "results.json").read_text())["tasks"][0]
    assert moved["rows"][0]["success_rates"] == row["success_rates"] and moved["unfinished"] == []
    assert [c["target"] for c in moved["conditioning"]] == ["p10", "max"]

    # an interrupted relabel: the store is prepared again from that stage on, on the converted store it had
    from reproduce import TINY, Runner, Store

    (out / "lift" / "prepared" / "relabel" / "reproduce.json").unlink()
    converted = (out / "lift" / "prepared" / "convert" / "reproduce.json").read_text()
    Store(Runner([sys.executable, "-m", "dtdata.cli"], out, out / "records"), "lift", TINY["lift"], out / "lift",
          1).ensure()
    log = (out / "commands.log").read_text()
    assert log.count("$ dtdata relabel ") == 2 and log.count("$ dtdata quality ") == 2
    assert log.count("$ dtdata generate ") == 1 and log.count("$ dtdata convert ") == 1
    assert (out / "lift" / "prepared" / "convert" / "reproduce.json").read_text() == converted

    bad = _reproduce(out, "--rows", "dt7")
    assert bad.returncode != 0 and "unknown rows ['dt7']" in bad.stderr


def _row(key, rates, context=1):
    return {"key": key, "label": key, "context": context, "success_rates": rates,
            "success_mean": sum(rates) / len(rates)}


def test_findings_say_holds_level_or_fails_by_welchs_test():
    task = {"rows": [_row("bc", [0.3, 0.35, 0.25]), _row("dt1", [0.5, 0.2, 0.8]),
                     _row("dt20", [0.95, 0.9, 0.92], context=20), _row("dt20-gaussian", [0.9, 0.96, 0.94], context=20),
                     _row("pbc25", [0.99, 0.97, 0.98]), _row("bc-action", [0.6, 0.7, 0.65])]}
    text = "\n".join(findings(task))
    assert "DT-All far above BC-All (DT-20 against naive BC): **holds**" in text
    assert "GMM above Gaussian (DT-20): **level**" in text
    assert "context helps (DT-20 against DT-1): **level**" in text  # DT-1's seeds disagree: no difference found
    assert "%BC 25% below DT-20: **fails**" in text  # the test finds %BC-25% above DT-20
    assert "the previous action hurts BC (naive BC against BC + previous action): **fails**" in text
    assert "context length (K: mean success): 1: 50% → 20: 92%" in text
    assert "DT-3" not in text  # rows not measured are not claimed
    one = {"rows": [_row("bc", [0.3]), _row("dt20", [0.9], context=20)]}
    assert "**no verdict**" in "\n".join(findings(one))
