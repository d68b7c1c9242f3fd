"""dtdata.io.digest: sha256 of input files on a background thread, hashed once per unchanged file, finished by
its caller when the thread has not."""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import time

import pytest

from dtdata.io import digest


def test_a_started_hash_is_the_files_sha256_and_is_shared_until_the_file_changes(tmp_path):
    path = tmp_path / "a.hdf5"
    path.write_bytes(os.urandom(3 << 20) + b"tail")  # not a multiple of the read buffer
    first = digest.start(path)
    assert digest.start(path) is first  # asked again unchanged: the same hash
    assert first.result() == hashlib.sha256(path.read_bytes()).hexdigest() == digest.start(path).result()
    st = path.stat()
    path.write_bytes(b"other content")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # changed: even within one mtime tick
    changed = digest.start(path)
    assert changed is not first
    assert changed.result() == hashlib.sha256(b"other content").hexdigest()


def test_a_missing_file_raises_and_start_all_skips_what_is_not_a_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        digest.start(tmp_path / "missing.hdf5")
    before = dict(digest._started)
    digest.start_all([tmp_path, tmp_path / "missing.hdf5"])  # left for the command to report
    assert digest._started == before  # nothing was queued


def test_an_unreadable_file_fails_its_result_not_the_thread(tmp_path):
    bad, good = tmp_path / "bad.hdf5", tmp_path / "good.hdf5"
    bad.mkdir()  # stat succeeds, open fails on the hashing thread
    good.write_bytes(b"x")
    with pytest.raises(IsADirectoryError):
        digest.start(bad).result()
    assert digest.start(good).result() == hashlib.sha256(b"x").hexdigest()  # the thread goes on


def test_a_caller_takes_over_a_hash_in_progress_and_the_thread_stops(tmp_path):
    path = tmp_path / "a.hdf5"
    data = os.urandom(10_000)
    path.write_bytes(data)
    hashing = digest.Hashing(path, chunk=1024)
    with hashing._step_lock:
        hashing._owner = "background"  # as the hashing thread begins it
    for _ in range(3):
        assert not hashing._step("background")  # three chunks hashed in the background
    assert not hashing.done()
    assert hashing.result() == hashlib.sha256(data).hexdigest()  # the rest hashed by the caller
    assert hashing._step("background")  # the thread's next step stops it


def test_a_hash_nobody_began_is_hashed_by_its_caller_and_skipped_by_the_thread(tmp_path):
    path = tmp_path / "a.hdf5"
    path.write_bytes(b"abc" * 1000)
    hashing = digest.Hashing(path, chunk=256)
    assert hashing.result() == hashlib.sha256(b"abc" * 1000).hexdigest()
    hashing._run_in_background()  # dequeued afterwards: nothing to do
    assert hashing.result() == hashlib.sha256(b"abc" * 1000).hexdigest()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_the_hashing_thread_runs_at_the_lowest_priority(tmp_path):
    path = tmp_path / "a.hdf5"
    path.write_bytes(b"x" * 100)
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    digest.start(path).result()
    deadline = time.monotonic() + 10
    while os.getpriority(os.PRIO_PROCESS, digest._worker.native_id) != 19 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert os.getpriority(os.PRIO_PROCESS, digest._worker.native_id) == 19
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine  # the thread alone
