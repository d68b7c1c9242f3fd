"""Content hashes (sha256) of input files, computed in the background and finished by whoever needs them.

hashlib releases the GIL, so a command can start hashing its inputs before its heavy libraries import
(`start`), and its pipeline picks up the same result later (`start` again): a file asked for twice
unchanged (same path, size, modification time and inode) is hashed once. One daemon thread hashes the files in
the order they were asked for, at the lowest CPU priority (on Linux), so that it takes only the time the
command's own work leaves idle. A caller that needs a hash not finished yet (`Hashing.result`) takes over from
where the thread got to and finishes it at its own priority, so a hash never waits on a thread that other
programs starve. A command that fails meanwhile exits without waiting for it. This module imports nothing heavy.
"""

from __future__ import annotations

import hashlib
import os
import queue
import sys
import threading
from pathlib import Path

#: bytes read and hashed per step
CHUNK = 1 << 23

_lock = threading.Lock()
_todo: queue.SimpleQueue[Hashing] = queue.SimpleQueue()
_worker: threading.Thread | None = None
_started: dict[tuple[str, int, int, int], Hashing] = {}


class Hashing:
    """The sha256 of one file: hashed by the background thread until a caller of `result` takes over.

    The thread publishes its progress (bytes hashed, and a copy of the hash state) after every chunk; a caller
    taking over goes on from the last published chunk, and the thread drops what it was doing. Files are read
    through one reused buffer (a memory map would skip the copy, but its pages count in the process's resident
    set: a 2.7 GB file would make convert a 2.7 GB process).
    """

    def __init__(self, path: Path | str, chunk: int = CHUNK) -> None:
        self.path, self._chunk = Path(path), chunk
        self._lock = threading.Lock()
        self._taken = False  # one side (the thread or a caller) finishes it: set before it is done
        self._offset = 0  # bytes hashed into _sha, as the background thread last published
        self._sha = hashlib.sha256()
        self._done = threading.Event()
        self._value: str | None = None
        self._error: BaseException | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self) -> str:
        """The hex digest. What the background thread has not hashed yet is hashed here, on the caller's thread.
        Raises the OSError of a missing or unreadable file."""
        with self._lock:
            take = not self._taken
            if take:
                self._taken = True
                sha, offset = self._sha.copy(), self._offset
        if take:
            try:
                value = self._hash_from(sha, offset)
            except BaseException as exc:  # raised below, and by any other caller's result()
                self._finish(None, exc)
            else:
                self._finish(value, None)
        self._done.wait()
        if self._error is not None:
            raise self._error
        assert self._value is not None
        return self._value

    def _hash_from(self, sha: hashlib._Hash, offset: int, publish: bool = False) -> str | None:
        """The digest of the file from `offset` on, hashed into `sha`; with `publish` (the background thread),
        progress is published after each chunk and None returned once a caller has taken over."""
        buf = bytearray(self._chunk)
        view = memoryview(buf)
        with open(self.path, "rb", buffering=0) as f:
            f.seek(offset)
            while n := f.readinto(buf):
                sha.update(view[:n])
                offset += n
                if publish:
                    with self._lock:
                        if self._taken:
                            return None
                        self._sha, self._offset = sha.copy(), offset
        return sha.hexdigest()

    def _run_in_background(self) -> None:
        with self._lock:
            if self._taken:
                return
        try:
            value, error = self._hash_from(hashlib.sha256(), 0, publish=True), None
        except Exception as exc:  # the caller reports it; the thread goes on to the next file
            value, error = None, exc
        with self._lock:
            if self._taken:  # a caller took over (and reports what it finds itself)
                return
            self._taken = True
        self._finish(value, error)

    def _finish(self, value: str | None, error: BaseException | None) -> None:
        self._value, self._error = value, error
        self._done.set()


def start(path: Path | str) -> Hashing:
    """The sha256 of `path`, begun on the hashing thread: the same `Hashing` as an earlier start when the file
    is unchanged since. OSError (the file is missing or unreadable) is raised here or by its `result()`."""
    path = Path(path)
    st = os.stat(path)
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    global _worker
    with _lock:
        hashing = _started.get(key)
        if hashing is None:
            hashing = _started[key] = Hashing(path)
            _todo.put(hashing)
            if _worker is None:
                _worker = threading.Thread(target=_work, name="dtdata-sha256", daemon=True)
                _worker.start()
    return hashing


def _work() -> None:
    _lowest_priority()
    while True:
        _todo.get()._run_in_background()


def _lowest_priority() -> None:
    """Nice 19 for this thread alone (on Linux, where setpriority takes a thread's id; elsewhere it would name a
    process, and nothing is changed)."""
    if sys.platform.startswith("linux"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except OSError:  # a sandbox that forbids it: the hash runs at the command's priority
            pass


def start_all(paths: list[Path] | tuple[Path, ...]) -> None:
    """`start` for each regular file of `paths`; the others are left for the command to report."""
    for path in paths:
        if Path(path).is_file():
            start(path)
