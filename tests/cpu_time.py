"""Where the suite's CPU goes: a pytest plugin that records each test's CPU time, its own and its children's.

    DTDATA_CPU_TIMES=cpu-times .venv/bin/python -m pytest -n auto --dist loadscope -p tests.cpu_time
    .venv/bin/python -m tests.cpu_time cpu-times          # per module, most CPU first (--tests: per test)

Wall time misleads on a busy machine and across xdist workers (a session fixture's build lands on whichever
test asks first, the other worker waits for it); CPU seconds add up to what the suite costs the cores. A test's
CPU is this process's user + system time over its set-up, call and tear-down, and its children's: the processes
it started and waited for (dtdata commands, robomimic's scripts, pools). Processes it did not wait for (Ray's
actors, started by Ray's own daemons) are not counted. Each xdist worker appends to its own file in the folder.
"""

from __future__ import annotations

import json
import os
import resource
import sys
from collections import defaultdict
from pathlib import Path

import pytest

FOLDER = os.environ.get("DTDATA_CPU_TIMES")


def _usage() -> tuple[float, ...]:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return (me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime, me.ru_stime + kids.ru_stime,
            me.ru_minflt + kids.ru_minflt)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not FOLDER:
        yield
        return
    before = _usage()
    yield
    own, children, system, faults = (b - a for a, b in zip(before, _usage(), strict=True))
    Path(FOLDER).mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(Path(FOLDER) / f"{worker}.jsonl", "a") as f:
        f.write(json.dumps({"test": item.nodeid, "own": own, "children": children,
                            "system": system, "minor_faults": faults}) + "\n")


def table(folder: Path, per_test: bool = False, top: int = 30) -> str:
    """Per module (or test), CPU seconds own + children, most first, with the total."""
    rows = [json.loads(line) for path in sorted(folder.glob("*.jsonl")) for line in path.open()]
    if not rows:
        raise SystemExit(f"{folder}: no records (run pytest with -p tests.cpu_time and DTDATA_CPU_TIMES set)")
    sums: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0.0, 0.0])
    for r in rows:
        key = r["test"] if per_test else r["test"].split("::")[0]
        s = sums[key]
        s[0] += r["own"]
        s[1] += r["children"]
        s[2] += r["system"]
        s[3] += r["minor_faults"]
    total = sum(s[0] + s[1] for s in sums.values())
    lines = [f"{len(rows)} tests, {total:.0f} CPU seconds ({sum(s[2] for s in sums.values()):.0f} of them system)",
             "", f"{'CPU s':>7} {'own':>7} {'children':>8} {'system':>7} {'faults':>7}  {'test' if per_test else 'module'}"]
    for key, (own, kids, system, faults) in sorted(sums.items(), key=lambda kv: -(kv[1][0] + kv[1][1]))[:top]:
        lines.append(f"{own + kids:7.1f} {own:7.1f} {kids:8.1f} {system:7.1f} {faults / 1e6:6.2f}M  {key}")
    return "\n".join(lines)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    print(table(Path(args[0] if args else "cpu-times"), per_test="--tests" in sys.argv))
