"""Re-basing a transaction onto the commits other commands made while it ran.

Three versions meet: the base the transaction started from, ours (its staged result) and theirs (what is
committed now). The manifest merges key by key; a task folder file by file (unchanged files are hard links
of the base, so a changed file is one with another inode); the episodes table column by column and episode by
episode. Changes on one side only are kept; changes on both sides to the same thing, or a change on their side
to something the transaction read, are a `Conflict` naming it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io import commit as C
from dtdata.io import manifest as M
from dtdata.io.atomic import link_or_copy, write_table_atomic

if TYPE_CHECKING:  # polars is imported where a merge needs it: every writing command imports this module
    import polars as pl

_MISSING: Any = object()
FILTER_KEYS = "filter_keys"
PENDING_PART = "pending-"  # a steps part staged before its final name is known (chosen at commit)  # a set per episode: selections add and remove their own names


class Conflict(Exception):
    """What changed on both sides (or under something read): a manifest key, a file, an episodes column; `task`
    is the task it is in (None for a store-wide key)."""

    def __init__(self, what: str, task: str | None = None) -> None:
        super().__init__(what)
        self.what = what
        self.task = task


@dataclass(frozen=True)
class TaskBase:
    """What a transaction staged a task folder from: each committed file's (size, mtime) when it was linked in,
    and a link to the episodes table then (None for a task the transaction created)."""

    index: dict[str, tuple[int, int]]
    episodes: Path | None


@dataclass
class Reads:
    """What a transaction's result was computed from, per task: a change there by another command is a conflict."""

    rows: bool = False  # the task's set of episodes
    columns: set[str] = field(default_factory=set)  # episodes columns ("*": all of them)
    files: set[str] = field(default_factory=set)  # paths inside the task folder (steps parts)


def rebase_transaction(txn: Any, theirs: dict[str, Any]) -> dict[str, Any]:
    """The manifest a transaction commits on top of `theirs`, its staged task folders re-based to match;
    raises StoreError naming what changed when they cannot be."""
    try:
        final = merge_manifest(txn.base, txn.manifest, theirs)
    except Conflict as exc:
        raise _conflict(txn, theirs, exc.what, exc.task) from None
    for task in sorted(txn.touched):
        was = (M.task_version(txn.base, task), M.snapshot_name(txn.base, task))
        now = (M.task_version(theirs, task), M.snapshot_name(theirs, task))
        if task in theirs.get("tasks", {}) and now != was:
            try:
                rebase_task(txn.staging / task, C.task_dir(txn.store.path, theirs, task), txn.base_of(task),
                            txn.read.get(task, Reads()))
            except Conflict as exc:
                raise _conflict(txn, theirs, f"{task}/{exc.what}", task) from None
        M.name_pending_parts(final, task, PENDING_PART,
                             lambda old, new: os.rename(txn.staging / old, txn.staging / new))
        M.record_commit(final, task, max(was[0], now[0]) + 1, txn.command, f"{task}-{txn.id}")
    return final


def _conflict(txn: Any, theirs: dict[str, Any], what: str, task: str | None) -> StoreError:
    who = M.changed_by(theirs, task, M.task_version(txn.base, task)) if task else "another command"
    return StoreError(f"{what} was changed by {who} while this command ran; nothing was written "
                      "(run the command again)", file=txn.store.path)


# --- the manifest ----------------------------------------------------------------------------------------

def merge_manifest(base: dict[str, Any], ours: dict[str, Any], theirs: dict[str, Any]) -> dict[str, Any]:
    return _merge(base, ours, theirs, ())


def _merge(b: Any, o: Any, t: Any, path: tuple[str, ...], rules: bool = True) -> Any:
    if o == b:
        return t
    if t == b or o == t:
        return o
    rule = _RULES.get(_rule_key(path)) if rules else None
    if rule is not None:
        return rule(b, o, t, path)
    if isinstance(o, dict) and isinstance(t, dict) and (b is _MISSING or isinstance(b, dict)):
        b = {} if b is _MISSING else b
        out = {}
        for k in dict.fromkeys([*t, *o, *b]):
            v = _merge(b.get(k, _MISSING), o.get(k, _MISSING), t.get(k, _MISSING), (*path, k))
            if v is not _MISSING:
                out[k] = v
        return out
    raise Conflict(".".join(path), path[1] if len(path) > 1 and path[0] == "tasks" else None)


def _rule_key(path: tuple[str, ...]) -> tuple[str, ...]:
    if len(path) == 3 and path[0] == "tasks":
        return ("tasks", "*", path[2])
    return path[:1] if path[:1] == ("provenance",) else path


def _merge_files(b: Any, o: Any, t: Any, path: tuple[str, ...]) -> list[dict[str, Any]]:
    """The converted files of a task, keyed by name (two commands converting different files both land)."""
    key = {name: {f["name"]: f for f in (v if v is not _MISSING else [])} for name, v in (("b", b), ("o", o), ("t", t))}
    merged = _merge(key["b"], key["o"], key["t"], path, rules=False)
    return list(merged.values())


def _newest(b: Any, o: Any, t: Any, path: tuple[str, ...]) -> Any:
    return o


def _highest(b: Any, o: Any, t: Any, path: tuple[str, ...]) -> Any:
    return max(v for v in (o, t) if v is not _MISSING)


_RULES: dict[tuple[str, ...], Callable[[Any, Any, Any, tuple[str, ...]], Any]] = {
    ("tasks", "*", "files"): _merge_files,
    ("tasks", "*", "rows"): _newest,  # a token: any new one says "the episodes changed"
    ("provenance",): _newest,
    ("next_episode",): _highest,
}


# --- a task folder ---------------------------------------------------------------------------------------

def ident(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def index(folder: Path) -> dict[str, tuple[int, int]]:
    """rel path -> file identity of every file in a task folder."""
    if not folder.is_dir():
        return {}
    return {p.relative_to(folder).as_posix(): ident(p) for p in folder.rglob("*")  # type: ignore[misc]
            if p.is_file() and not p.name.startswith(".")}


def rebase_task(ours: Path, theirs: Path, base: TaskBase, reads: Reads) -> None:
    """Make the staged task folder `ours` hold our changes on top of `theirs`, or raise Conflict."""
    their_index = index(theirs)
    our_index = index(ours)
    both: list[str] = []
    for rel in sorted(set(base.index) | set(their_index) | set(our_index)):
        b, o, t = base.index.get(rel), our_index.get(rel), their_index.get(rel)
        if t == b:
            continue
        if rel in reads.files:
            raise Conflict(rel)
        if o == b:  # only they changed it: take theirs
            (ours / rel).unlink(missing_ok=True)
            if t is not None:
                (ours / rel).parent.mkdir(parents=True, exist_ok=True)
                link_or_copy(str(theirs / rel), str(ours / rel))
        elif rel in (S.EPISODES_FILE, S.MODELS_FILE):
            both.append(rel)
        else:
            raise Conflict(rel)
    their_eps = theirs / S.EPISODES_FILE
    if S.EPISODES_FILE in both:
        merged = merge_episodes(_table(base.episodes), pq.read_table(ours / S.EPISODES_FILE),
                                pq.read_table(their_eps), reads)
        _write(merged, ours / S.EPISODES_FILE)
    elif (reads.rows or reads.columns) and their_index.get(S.EPISODES_FILE) != base.index.get(S.EPISODES_FILE):
        b, t = _table(base.episodes), _table(their_eps)
        _check_reads(b, t, reads)
    if S.MODELS_FILE in both:
        _merge_models(ours, theirs)


def _table(path: Path | None) -> pa.Table | None:
    return pq.read_table(path) if path is not None and path.exists() else None


def _write(table: pa.Table, path: Path) -> None:
    write_table_atomic(table, path)  # renamed over the entry: a hard-linked committed file is never written through


def _changes(base: pl.DataFrame, other: pl.DataFrame) -> tuple[set[int], set[int], set[str]]:
    """Episodes added, removed, and columns changed (on the episodes both hold) from base to other."""
    import polars as pl

    ids_b, ids_o = set(base[S.EPISODE].to_list()), set(other[S.EPISODE].to_list())
    common = pl.Series(sorted(ids_b & ids_o), dtype=pl.Int64)
    bc = base.filter(pl.col(S.EPISODE).is_in(common.implode())).sort(S.EPISODE)
    oc = other.filter(pl.col(S.EPISODE).is_in(common.implode())).sort(S.EPISODE)
    cols = dict.fromkeys([*base.columns, *other.columns])
    changed = {c for c in cols if c not in base.columns or c not in other.columns or not bc[c].equals(oc[c])}
    return ids_o - ids_b, ids_b - ids_o, changed - {S.EPISODE}


def _frame(table: pa.Table | None, like: pa.Table) -> pl.DataFrame:
    import polars as pl

    return pl.from_arrow(table if table is not None else like.schema.empty_table())  # type: ignore[return-value]


def _check_reads(base: pa.Table | None, theirs: pa.Table | None, reads: Reads) -> None:
    if theirs is None:
        return
    b, t = _frame(base, theirs), _frame(theirs, theirs)
    added, removed, changed = _changes(b, t)
    if reads.rows and (added or removed):
        raise Conflict(f"{S.EPISODES_FILE} (episodes added or removed)")
    hit = sorted(changed if "*" in reads.columns else changed & reads.columns)
    if hit:
        raise Conflict(f"{S.EPISODES_FILE} column {hit[0]}")


def merge_episodes(base: pa.Table | None, ours: pa.Table, theirs: pa.Table, reads: Reads) -> pa.Table:
    """Our episode and column changes applied to their table."""
    import polars as pl

    _check_reads(base, theirs, reads)
    b, o, t = _frame(base, ours), _frame(ours, ours), _frame(theirs, theirs)
    added_o, removed_o, changed_o = _changes(b, o)
    _, _, changed_t = _changes(b, t)
    for c in sorted((changed_o & changed_t) - {FILTER_KEYS}):
        if c not in o.columns or c not in t.columns or not _same(o, t, c):
            raise Conflict(f"{S.EPISODES_FILE} column {c}")
    merged = t.filter(~pl.col(S.EPISODE).is_in(pl.Series(sorted(removed_o), dtype=pl.Int64).implode()))
    for c in sorted(changed_o):
        if c not in o.columns:
            merged = merged.drop(c, strict=False)
        elif c == FILTER_KEYS and c in changed_t:
            merged = _merge_keys(b, o, merged)
        else:
            order = merged.columns if c in merged.columns else [*merged.columns, c]
            merged = merged.drop(c, strict=False).join(o.select(S.EPISODE, c), on=S.EPISODE, how="left").select(order)
    new = o.filter(pl.col(S.EPISODE).is_in(pl.Series(sorted(added_o), dtype=pl.Int64).implode()))
    merged = pl.concat([merged, new.select([c for c in new.columns if c in merged.columns])],
                       how="diagonal_relaxed").sort(S.EPISODE)
    types = {f.name: f.type for f in ours.schema} | {f.name: f.type for f in theirs.schema}
    table = merged.to_arrow()
    return table.cast(pa.schema([(n, types.get(n, table.schema.field(n).type)) for n in table.column_names]))


def _same(o: pl.DataFrame, t: pl.DataFrame, c: str) -> bool:
    j = o.select(S.EPISODE, c).join(t.select(S.EPISODE, c), on=S.EPISODE, how="inner", suffix="_t")
    return j[c].equals(j[f"{c}_t"])


def _merge_keys(b: pl.DataFrame, o: pl.DataFrame, merged: pl.DataFrame) -> pl.DataFrame:
    """filter_keys: their keys, less the names we removed, plus the names we added (episode by episode)."""
    import polars as pl

    before = dict(zip(b[S.EPISODE].to_list(), b[FILTER_KEYS].to_list(), strict=True))
    ours = dict(zip(o[S.EPISODE].to_list(), o[FILTER_KEYS].to_list(), strict=True))
    out = []
    for ep, keys in zip(merged[S.EPISODE].to_list(), merged[FILTER_KEYS].to_list(), strict=True):
        was, now, keys = set(before.get(ep) or []), ours.get(ep) or [], keys or []
        if ep not in ours:
            out.append(keys)
            continue
        gone = was - set(now)
        out.append([k for k in keys if k not in gone] + [k for k in now if k not in was and k not in keys])
    return merged.with_columns(pl.Series(FILTER_KEYS, out, dtype=pl.List(pl.String)))


def _merge_models(ours: Path, theirs: Path) -> None:
    """Models are keyed by sha256: the union of both, less those no episode uses."""
    have: dict[str, str] = {}
    for path in (theirs / S.MODELS_FILE, ours / S.MODELS_FILE):
        if path.exists():
            t = pq.read_table(path)
            have.update(zip(t["model_sha256"].to_pylist(), t["model_xml"].to_pylist(), strict=True))
    used = set(pq.read_table(ours / S.EPISODES_FILE, columns=["model_sha256"])["model_sha256"].to_pylist())
    keep = {k: v for k, v in have.items() if k in used}
    _write(pa.table({"model_sha256": list(keep), "model_xml": list(keep.values())}, schema=S.MODELS_SCHEMA),
           ours / S.MODELS_FILE)
