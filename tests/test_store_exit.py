"""Store.read_steps reads each part with its own ParquetFile: pyarrow 25's multi-file dataset scan left threads that
aborted the interpreter at exit (exit -6, "terminate called without an active exception") in about one process in
three, after its work was done."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from dtdata.api import open_store
from tests.quality_helpers import make_store


def test_processes_that_read_chosen_episodes_exit_cleanly(tmp_path):
    store = make_store(tmp_path, {"ph": [6, 5, 4], "mh": [5, 6], "mg": [7, 5, 3]})
    code = (f"from dtdata.api import open_store; s = open_store({str(store)!r}).select(); "
            "t = s.store.read_steps(s.task, ['action'], episodes=s.episode_ids); "
            "assert t.num_rows == int(s.lengths.sum()), t.num_rows")
    failed = []
    for _ in range(15):  # before, ~12 in 30 runs aborted: 15 clean runs in a row by chance ~0.05%
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if res.returncode != 0:
            failed.append((res.returncode, res.stderr.strip()[-200:]))
    assert not failed


def test_chosen_episodes_are_the_rows_of_a_whole_read(tmp_path):
    store = make_store(tmp_path, {"ph": [6, 5, 4], "mh": [5, 6], "mg": [7, 5, 3]})
    sel = open_store(store).select()
    whole = sel.store.read_steps(sel.task, ["action"])
    chosen = sel.episode_ids[[0, 3, 4, 7]]
    part = sel.store.read_steps(sel.task, ["action"], episodes=[int(e) for e in chosen[::-1]])
    keep = np.isin(whole["episode"].to_numpy(), chosen)
    assert part.schema == whole.schema
    assert part.to_pydict() == whole.filter(keep).to_pydict()
    assert sel.store.read_steps(sel.task, ["action"], episodes=[10_000]).num_rows == 0
    assert sel.store.read_steps(sel.task, ["action"], episodes=[]).schema == whole.schema
