"""Content hashes (sha256) of input files, computed on a thread of their own.

hashlib releases the GIL, so a command can start hashing its inputs before its heavy libraries import
(`start`), and its pipeline picks up the same result later (`start` again): a file asked for twice
unchanged (same path, size, modification time and inode) is hashed once. One daemon thread hashes the files in
the order they were asked for; a command that fails meanwhile exits without waiting for it. This module imports
nothing heavy.
"""

from __future__ import annotations

import hashlib
import os
import queue
import threading
from concurrent.futures import Future
from pathlib import Path

_lock = threading.Lock()
_todo: queue.SimpleQueue[tuple[Path, Future[str]]] = queue.SimpleQueue()
_worker: threading.Thread | None = None
_started: dict[tuple[str, int, int, int], Future[str]] = {}


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """The file's sha256, read through one reused buffer. (A memory map would skip the copy, but its pages count
    in the process's resident set: a 2.7 GB file would make convert a 2.7 GB process.)"""
    digest = hashlib.sha256()
    buf = bytearray(chunk)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):
            digest.update(view[:n])
    return digest.hexdigest()


def start(path: Path | str) -> Future[str]:
    """The sha256 of `path`, hashed on the hashing thread: the future of an earlier start when the file is
    unchanged since. OSError (the file is missing or unreadable) is raised here or by the future's result."""
    path = Path(path)
    st = os.stat(path)
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    global _worker
    with _lock:
        future = _started.get(key)
        if future is None:
            future = _started[key] = Future()
            _todo.put((path, future))
            if _worker is None:
                _worker = threading.Thread(target=_work, name="dtdata-sha256", daemon=True)
                _worker.start()
    return future


def _work() -> None:
    while True:
        path, future = _todo.get()
        if not future.set_running_or_notify_cancel():
            continue
        try:
            future.set_result(file_sha256(path))
        except BaseException as exc:  # the waiting command reports it
            future.set_exception(exc)


def start_all(paths: list[Path] | tuple[Path, ...]) -> None:
    """`start` for each regular file of `paths`; the others are left for the command to report."""
    for path in paths:
        if Path(path).is_file():
            start(path)
