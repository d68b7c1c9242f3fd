"""How a store's writers take turns and its readers see whole snapshots.

- Every committed task folder is a snapshot, `.snapshots/<task>-<commit id>`, named by the manifest
  (`tasks.<task>.dir`); `<task>` beside the manifest is a symlink to the current one. Readers resolve paths
  through the manifest they opened, so a commit swapping in new folders never shows them a half-made state.
  Superseded snapshots are kept `SNAPSHOT_GRACE_S` for readers still on them, then removed by a later commit.
- One committer at a time: the commit holds the store's lock (`filelock`); the long work before it does not.
  Under the lock the commit re-reads the manifest and, when other commands committed meanwhile, re-bases onto
  what they left (`rebase`) or fails naming what changed.
- A transaction holds its staging folder's own lock while it lives: a staging folder whose lock is free
  belongs to a command that is gone, and is dropped (or, past its `COMMITTED` marker, rolled forward).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io import manifest as M
from dtdata.io.atomic import write_json_atomic

log = logging.getLogger(__name__)

STAGING_PREFIX = ".staging-"
SNAPSHOTS = ".snapshots"
COMMITTED = "COMMITTED"
LOCK_FILE = ".lock"
IDS_FILE = ".episode-ids"
RETIRED = ".retired"
BASES = "BASES"
SNAPSHOT_GRACE_S = 600.0  # a superseded snapshot outlives its last commit by this long (readers still on it)
LOCK_TIMEOUT_S = 600.0  # how long a commit waits for another command's commit


# --- locks -----------------------------------------------------------------------------------------------

def store_lock(root: Path, timeout: float = LOCK_TIMEOUT_S) -> FileLock:
    return FileLock(str(root / LOCK_FILE), timeout=timeout)


def acquire_store_lock(root: Path) -> FileLock:
    lock = store_lock(root)
    try:
        lock.acquire()
    except Timeout:
        raise StoreError(f"another command has held the store's lock for over {LOCK_TIMEOUT_S:.0f} s",
                         file=root / LOCK_FILE) from None
    return lock


def staging_lock(staging: Path) -> FileLock:
    return FileLock(str(staging.with_name(staging.name + ".lock")), timeout=0)


def in_use(staging: Path) -> bool:
    """Whether a staging folder's writer is still running (it holds the folder's lock while it lives)."""
    lock = staging_lock(staging)
    try:
        lock.acquire()
    except Timeout:
        return True
    lock.release()
    return False


def drop_staging(staging: Path) -> None:
    """Remove a dead staging folder and its lock file (under its lock, so never a live writer's)."""
    lock = staging_lock(staging)
    try:
        lock.acquire()
    except Timeout:
        return
    try:
        shutil.rmtree(staging, ignore_errors=True)
        Path(lock.lock_file).unlink(missing_ok=True)
    finally:
        lock.release()


def reserve_episode_ids(root: Path, manifest_next: int, n: int) -> int:
    """The first of `n` store-wide episode ids no other command holds (a counter beside the manifest)."""
    root.mkdir(parents=True, exist_ok=True)
    lock = acquire_store_lock(root)
    try:
        path = root / IDS_FILE
        have = int(path.read_text()) if path.exists() else 0
        current = read_manifest(root)
        first = max(have, manifest_next, M.next_episode(current))
        write_json_atomic(path, first + n)
        return first
    finally:
        lock.release()


def release_episode_ids(root: Path, first: int, end: int) -> None:
    """Give back ids reserved by a command that wrote nothing, when no other command reserved ids since."""
    lock = acquire_store_lock(root)
    try:
        path = root / IDS_FILE
        if path.exists() and int(path.read_text()) == end:
            if first == 0 and not (root / S.MANIFEST).exists():
                path.unlink()
            else:
                write_json_atomic(path, first)
    finally:
        lock.release()


# --- reading the manifest --------------------------------------------------------------------------------

def read_manifest(root: Path) -> dict[str, Any] | None:
    mf = root / S.MANIFEST
    if not mf.is_file():
        return None
    try:
        return json.loads(mf.read_text())
    except json.JSONDecodeError as exc:
        raise StoreError(f"manifest is not valid JSON ({exc})", file=mf) from exc


def task_dir(root: Path, manifest: dict[str, Any], task: str) -> Path:
    """Where a task's committed folder is for readers of `manifest` (stores made before snapshots: `<task>`)."""
    name = M.snapshot_name(manifest, task)
    return root / SNAPSHOTS / name if name else root / task


# --- committing ------------------------------------------------------------------------------------------

def roll_forward(root: Path, staging: Path) -> None:
    """Swap a committed staging folder in: snapshots first, then the manifest (the commit point), then links.

    Restartable at every step: each one checks whether it is done already.
    """
    marker = json.loads((staging / COMMITTED).read_text())
    snaps = root / SNAPSHOTS
    snaps.mkdir(exist_ok=True)
    for task, name in marker["tasks"].items():
        if (staging / task).exists():
            os.rename(staging / task, snaps / name)
    if (staging / S.MANIFEST).exists():
        os.replace(staging / S.MANIFEST, root / S.MANIFEST)
    for task, name in marker["tasks"].items():
        _point(root, task, name)


def _point(root: Path, task: str, name: str) -> None:
    """Make `<task>` a symlink to its current snapshot (a folder left by an older dtdata is retired)."""
    link, target = root / task, f"{SNAPSHOTS}/{name}"
    if link.is_symlink() and os.readlink(link) == target:
        return
    if link.exists() and not link.is_symlink():
        os.rename(link, root / SNAPSHOTS / f"{task}-{uuid.uuid4().hex[:12]}")
    tmp = root / f".{task}.{uuid.uuid4().hex[:8]}.link"
    os.symlink(target, tmp)
    os.replace(tmp, link)


def pin_bases(staging: Path, manifest: dict[str, Any]) -> None:
    """Record the snapshots a transaction starts from: they are kept while it runs (it re-bases from them)."""
    staging.mkdir(parents=True)
    (staging / BASES).write_text(json.dumps(sorted(M.snapshot_names(manifest))) + "\n")


def collect(root: Path, manifest: dict[str, Any], grace_s: float = SNAPSHOT_GRACE_S) -> None:
    """Retire snapshots the manifest no longer names; remove those retired longer than `grace_s` ago, unless
    a running transaction started from them."""
    snaps = root / SNAPSHOTS
    if not snaps.is_dir():
        return
    live = M.snapshot_names(manifest)
    for staging in root.glob(f"{STAGING_PREFIX}*"):
        try:
            live.update(json.loads((staging / BASES).read_text()))
        except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError):
            continue
    now = time.time()
    for snap in snaps.iterdir():
        if snap.name in live or not snap.is_dir():
            continue
        marker = snap / RETIRED
        if not marker.exists():
            marker.write_text(f"{now}\n")
        elif now - float(marker.read_text() or 0) > grace_s:
            shutil.rmtree(snap, ignore_errors=True)


def recover(root: Path) -> None:
    """Finish commits interrupted after their marker, drop staging folders of writers that are gone.

    Takes the store's lock only if it is free: a commit under way will finish its own work.
    """
    if not root.is_dir():
        return
    stagings = [p for p in sorted(root.glob(f"{STAGING_PREFIX}*")) if p.is_dir()]
    if any((p / COMMITTED).exists() for p in stagings):
        lock = store_lock(root, timeout=0)
        try:
            lock.acquire()
        except Timeout:
            return
        try:
            recover_locked(root)
        finally:
            lock.release()
        return
    for staging in stagings:
        if not in_use(staging):
            drop_staging(staging)


def recover_locked(root: Path) -> None:
    for staging in sorted(root.glob(f"{STAGING_PREFIX}*")):
        if not staging.is_dir() or in_use(staging):
            continue
        if (staging / COMMITTED).exists():
            log.warning("finishing an interrupted commit in %s", staging)
            roll_forward(root, staging)
        drop_staging(staging)


def cleanup_new_store(root: Path) -> None:
    """After an aborted first command: remove the folder it made if nothing else is there."""
    if (root / S.MANIFEST).exists() or not root.is_dir():
        return
    names = {p.name for p in root.iterdir()}
    if names <= {LOCK_FILE, IDS_FILE}:
        for name in names:
            (root / name).unlink(missing_ok=True)
        try:
            root.rmdir()
        except OSError:
            pass
