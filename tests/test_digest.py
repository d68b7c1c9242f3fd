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



def test_a_caller_takes_over_from_the_threads_last_chunk(tmp_path):
    path = tmp_path / "a.hdf5"
    data = os.urandom(10_000)
    path.write_bytes(data)
    hashing = digest.Hashing(path, chunk=1024)
    published = hashlib.sha256(b"X" * 3072)  # as if the thread had published 3 chunks (of other bytes: to tell)
    hashing._sha, hashing._offset = published.copy(), 3072
    assert not hashing.done()
    published.update(data[3072:])
    assert hashing.result() == published.hexdigest()  # went on from the published state and offset
    hashing._run_in_background()  # the thread, coming to it now, leaves it as it is
    assert hashing.result() == published.hexdigest()


def test_the_thread_stops_at_its_next_chunk_once_a_caller_took_over(tmp_path):
    path = tmp_path / "a.hdf5"
    path.write_bytes(os.urandom(10_000))
    hashing = digest.Hashing(path, chunk=1024)

    class TakenOnThirdUse:  # the hashing's lock, taken over by a caller as the thread publishes its 2nd chunk
        def __init__(self) -> None:
            self.lock, self.uses = threading.Lock(), 0

        def __enter__(self) -> None:
            self.lock.acquire()
            self.uses += 1
            if self.uses == 3:
                hashing._taken = True

        def __exit__(self, *exc: object) -> None:
            self.lock.release()

    hashing._lock = TakenOnThirdUse()
    hashing._run_in_background()
    assert not hashing.done()  # left for the caller
    assert hashing._offset == 1024  # only the first chunk was published


def test_the_thread_publishes_its_progress_and_a_hash_it_finished_is_not_hashed_again(tmp_path):
    path = tmp_path / "a.hdf5"
    data = b"abc" * 1000
    path.write_bytes(data)
    hashing = digest.Hashing(path, chunk=256)
    hashing._run_in_background()
    assert hashing.done() and hashing._offset == len(data)
    path.write_bytes(b"changed")  # result() reads nothing more
    assert hashing.result() == hashlib.sha256(data).hexdigest()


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
