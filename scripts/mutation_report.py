"""`make mutate`'s verdict: the mutation score of the last `mutmut run`, and every surviving mutant checked
against TESTING.md's list of survivors (each with why it is harmless).

Exits 1 when the score is under 90% or a survivor is not in the list; prints the list's stale entries (mutants
that no longer survive) so that it can be kept exact.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

TARGET = 0.90
LISTED = re.compile(r"^\| `([\w.]+__mutmut_\d+)` \|", re.M)


def main() -> int:
    mutmut = [str(Path(sys.executable).with_name("mutmut"))]
    subprocess.run([*mutmut, "export-cicd-stats"], check=True, capture_output=True)
    stats = json.loads(Path("mutants/mutmut-cicd-stats.json").read_text())
    out = subprocess.run([*mutmut, "results"], check=True, capture_output=True, text=True).stdout
    survivors = {}
    for line in out.splitlines():
        name, _, status = line.strip().partition(": ")
        if name and status != "killed":
            survivors[name] = status
    tested = stats["total"] - stats["skipped"]
    score = (stats["killed"] + stats["timeout"]) / tested if tested else 0.0
    listed = set(LISTED.findall(Path("TESTING.md").read_text())) if Path("TESTING.md").is_file() else set()
    print(f"mutants {stats['total']}: killed {stats['killed']}, timed out {stats['timeout']}, survived "
          f"{stats['survived']}, no tests {stats['no_tests']}, skipped {stats['skipped']}; score {100 * score:.1f}%")
    unexplained = sorted(set(survivors) - listed)
    for name in unexplained:
        print(f"not in TESTING.md: {name} ({survivors[name]})")
    for name in sorted(listed - set(survivors)):
        print(f"listed in TESTING.md but killed now: {name}")
    if score < TARGET:
        print(f"error: the mutation score {100 * score:.1f}% is under {100 * TARGET:.0f}%")
        return 1
    return 1 if unexplained else 0


if __name__ == "__main__":
    sys.exit(main())
