"""dtdata.io.digest: sha256 of input files on a thread of its own, hashed once per unchanged file."""

from __future__ import annotations

import hashlib
import os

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


def test_an_unreadable_file_fails_its_future_not_the_thread(tmp_path):
    bad, good = tmp_path / "bad.hdf5", tmp_path / "good.hdf5"
    bad.mkdir()  # stat succeeds, open fails on the hashing thread
    good.write_bytes(b"x")
    with pytest.raises(IsADirectoryError):
        digest.start(bad).result()
    assert digest.start(good).result() == hashlib.sha256(b"x").hexdigest()  # the thread goes on
