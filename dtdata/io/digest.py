"""Content hashes (sha256) of input files, computed in the background and finished by whoever needs them.

hashlib releases the GIL, so a command can start hashing its inputs before its heavy libraries import
(`start`), and its pipeline picks up the same result later (`start` again): a file asked for twice
unchanged (same path, size, modification time and inode) is hashed once. One daemon thread hashes the files in
the order they were asked for, at the lowest CPU priority (on Linux), so that it only takes time the command's
own work leaves idle: on two cores the hash of a 2.7 GB file otherwise holds back convert by about 0.7 s. A
caller that needs a hash not finished yet (`Hashing.result`) takes it over and finishes it at its own priority,
so a hash is never left starving behind other programs. A command that fails meanwhile exits without waiting
for it. This module imports nothing heavy.
"""

from __future__ import annotations

import hashlib
import os
import queue
import sys
import threading
from pathlib import Path
from typing import BinaryIO

#: bytes hashed per step: a hand-over waits for at most one step of the background thread
CHUNK = 1 << 23

_lock = threading.Lock()
_todo: queue.SimpleQueue[Hashing] = queue.SimpleQueue()
_worker: threading.Thread | None = None
_started: dict[tuple[str, int, int, int], Hashing] = {}


class Hashing:
    """The sha256 of one file, advanced a chunk at a time by the background thread or by `result`'s caller.

    (The file is read through one reused buffer. A memory map would skip the copy, but its pages count in the
    process's resident set: a 2.7 GB file would make convert a 2.7 GB process.)
    """

    def __init__(self, path: Path, chunk: int = CHUNK) -> None:
        self.path, self._chunk = Path(path), chunk
        self._step_lock = threading.Lock()  # held while one chunk is hashed, by whichever thread hashes it
        self._owner: str | None = None  # "background" or "caller" once one of them has begun
        self._file: BinaryIO | None = None
        self._sha = hashlib.sha256()
        self._buf = bytearray(chunk)
        self._done = threading.Event()
        self._value: str | None = None
        self._error: BaseException | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self) -> str:
        """The hex digest; finishes the hash on this thread when the background thread has not. Raises the
        OSError of a missing or unreadable file."""
        with self._step_lock:
            mine = not self._done.is_set() and self._owner != "caller"
            if mine:
                self._owner = "caller"  # the background thread stops before its next chunk
        while mine and not self._step("caller"):
            pass
        self._done.wait()
        if self._error is not None:
            raise self._error
        assert self._value is not None
        return self._value

    def _run_in_background(self) -> None:
        with self._step_lock:
            if self._owner is not None:  # a caller took it before it came up
                return
            self._owner = "background"
        while not self._step("background"):
            pass

    def _step(self, who: str) -> bool:
        """Hash one chunk as `who`; True once this thread is to stop (the hash is done, or was taken over)."""
        with self._step_lock:
            if self._done.is_set() or self._owner != who:
                return True
            try:
                if self._file is None:
                    self._file = open(self.path, "rb", buffering=0)  # noqa: SIM115 (closed when done)
                n = self._file.readinto(self._buf)
                if n:
                    self._sha.update(memoryview(self._buf)[:n])
                    return False
                self._value = self._sha.hexdigest()
            except BaseException as exc:  # the waiting command reports it
                self._error = exc
            if self._file is not None:
                self._file.close()
            self._buf = bytearray(0)
            self._done.set()
            return True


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
    """Nice 19 for this thread alone (Linux: a thread id is a process id to setpriority; elsewhere it is not, and
    nothing is changed)."""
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
