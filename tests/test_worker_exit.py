"""A killed command leaves no workers behind: the workers of every pool dtdata starts (engines.local.process_pool,
here through the local engine's map) end with the process that started them (Linux: PR_SET_PDEATHSIG), however
it died, instead of waiting for work that never comes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

# two workers, each busy for ten minutes; the parent prints its workers' pids once both have started
PARENT = """
import os, sys, time
from dtdata.engines.local import map_ordered
it = map_ordered(time.sleep, [0, 0, 600, 600], workers=2, window=4)
next(it); next(it)
kids = open(f"/proc/{os.getpid()}/task/{os.getpid()}/children").read().split()
print(" ".join(kids), flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["term", "kill"])
def test_pool_workers_end_with_a_killed_command(sig):
    proc = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    workers: list[int] = []
    try:
        line = proc.stdout.readline()
        kids = [int(p) for p in line.split()]
        workers = [p for p in kids if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text()]
        assert len(workers) == 2, line
        os.kill(proc.pid, sig)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 30  # they end within milliseconds; without the fix they sleep 600 s
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [p for p in workers if _alive(p)] == []
    finally:
        proc.kill()
        for p in workers:  # a failed run must not leave them either
            if _alive(p):
                os.kill(p, signal.SIGKILL)
