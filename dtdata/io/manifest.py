"""The manifest, typed: what commands read from it and the changes they make to it, each by intent.

The manifest (`manifest.json`) is a JSON document; this module is the one place that knows its keys. Readers
get a `TaskMeta` (`Store.meta(task)`, or `Transaction.meta(task)` for the transaction's own copy); writers call
the `ManifestEdits` methods a `Transaction` carries (`add_file`, `set_rewards`, `invalidate_quality`,
`record_selection`, ...). Files and selections come back as frozen records (`FileEntry`, `SelectionRecord`).

Per task the manifest holds: `env_name`; `sources` (source -> its `env_args`); `files` (one entry per
converted robomimic file); `columns` (steps column -> its `ColumnSpec`); `rewards` (relabelled reward -> its
definition); `quality` (reward -> the parameters its quality columns were computed with); `selections`
(name -> `SelectionRecord`); `rows` (a token that changes whenever the task's episodes change); `replay` (the
provenance of the last relabel); `returns` (reward -> γ, n and the basis of its discounted and n-step return
columns: the reward definition and `rows` they were computed from).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import dtdata
from dtdata import schemas as S

QUALITY_KEY = "quality"
OBS_KEY = "obs"
#: per task: reward -> the parameters (γ, n) and basis of its discounted and n-step return columns
RETURNS_KEY = "returns"
#: per task: quality score -> the definition its `quality.<name>` column was computed with
SCORES_KEY = "quality_scores"
#: the `basis.quality` of a selection is compared whole: None when a selection ranked by nothing


def new_manifest() -> dict[str, Any]:
    return {
        "format": S.FORMAT_NAME,
        "format_version": S.FORMAT_VERSION,
        "tasks": {},
        "provenance": {"dtdata": dtdata.__version__},
    }


def converted_at(manifest: Mapping[str, Any]) -> str | None:
    """When a file was last converted into the store (None: never)."""
    return manifest.get("provenance", {}).get("converted_at")


# --- a task's commit record: its snapshot folder, version and history (written by io/commit.py's commits) ----

HISTORY = 10  # commits remembered per task, to name who changed what


def snapshot_name(manifest: Mapping[str, Any], task: str) -> str | None:
    """The folder of `task`'s current snapshot (None: a store made before snapshots, or no such task)."""
    return manifest.get("tasks", {}).get(task, {}).get("dir")


def snapshot_names(manifest: Mapping[str, Any]) -> set[str]:
    return {tm["dir"] for tm in manifest.get("tasks", {}).values() if tm.get("dir")}


def task_version(manifest: Mapping[str, Any], task: str) -> int:
    """How many commits `task` has had (0: none, or no such task)."""
    return int(manifest.get("tasks", {}).get(task, {}).get("version", 0))


def next_episode(manifest: Mapping[str, Any] | None) -> int:
    """The first episode id the manifest has not given out."""
    return int((manifest or {}).get("next_episode", 0))


def record_commit(manifest: dict[str, Any], task: str, version: int, command: str, name: str) -> None:
    """Record a commit of `task`: its version, its new snapshot folder and the command, in its history."""
    tm = manifest["tasks"][task]
    tm["version"] = version
    tm["dir"] = name
    history = [h for h in tm.get("history", []) if h.get("version", 0) < version]
    history.append({"version": version, "command": command, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    tm["history"] = history[-HISTORY:]


def changed_by(manifest: Mapping[str, Any], task: str, since: int) -> str:
    """The commands that committed to a task after version `since`, in words."""
    history = manifest.get("tasks", {}).get(task, {}).get("history", [])
    names = [h["command"] for h in history if h.get("version", 0) > since]
    return ", ".join(dict.fromkeys(names)) or "another command"


def name_pending_parts(manifest: dict[str, Any], task: str, pending: str,
                       rename: Callable[[str, str], None]) -> None:
    """Give each of `task`'s new steps parts (named with `pending`) the first free part number among the parts
    the manifest holds, and its frames part the matching name; `rename(old, new)` moves each file."""
    files = manifest["tasks"][task]["files"]
    for entry in files:
        if pending not in entry["part"].rsplit("/", 1)[-1]:
            continue
        used = {f["part"] for f in files}
        i = 0
        while S.steps_part_path(task, entry["source"], i) in used:
            i += 1
        final = S.steps_part_path(task, entry["source"], i)
        rename(entry["part"], final)
        entry["part"] = final
        if entry.get("frames"):  # a frames part is named after its steps part
            frames = S.frames_part_path(final)
            rename(entry["frames"]["part"], frames)
            entry["frames"]["part"] = frames


def new_task_manifest(env_name: str) -> dict[str, Any]:
    return {"env_name": env_name, "sources": {}, "files": [], "columns": {}, "rewards": {}, "selections": {}}


#: the robomimic attributes a file entry keeps (encoded), which export writes back
FILE_ATTR_KEYS = ("root_attrs", "data_attrs", "masks", "extra", "extra_attrs")
_FILE_KEYS = ("name", "source", "part", "episodes", "steps", "bytes", "sha256", "frames")


@dataclass(frozen=True)
class FileEntry:
    """One converted robomimic file: its steps part (and frames part), counts and robomimic attributes."""

    name: str
    source: str
    part: str  # store-relative path of its steps part
    episodes: int
    steps: int
    sha256: str | None = None
    frames_part: str | None = None
    frames_columns: tuple[str, ...] = ()
    bytes: int | None = None  # the HDF5 file's size when converted
    #: the encoded robomimic attributes (FILE_ATTR_KEYS) and any other key the entry was written with
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def of(cls, d: Mapping[str, Any]) -> FileEntry:
        frames = d.get("frames") or {}
        return cls(d["name"], d["source"], d["part"], int(d["episodes"]), int(d["steps"]), d.get("sha256"),
                   frames.get("part"), tuple(frames.get("columns", ())),
                   None if d.get("bytes") is None else int(d["bytes"]),
                   {k: v for k, v in d.items() if k not in _FILE_KEYS})

    def to_dict(self) -> dict[str, Any]:
        """The entry as the manifest holds it."""
        d: dict[str, Any] = {"name": self.name, "source": self.source, "part": self.part,
                             "episodes": self.episodes, "steps": self.steps}
        if self.bytes is not None:
            d["bytes"] = self.bytes
        if self.sha256 is not None:
            d["sha256"] = self.sha256
        if self.frames_part is not None:
            d["frames"] = {"part": self.frames_part, "columns": list(self.frames_columns)}
        return {**d, **self.raw}

    @property
    def task(self) -> str:
        return self.part.split("/", 1)[0]

    @property
    def masks(self) -> dict[str, Any]:
        """robomimic masks (filter keys) as stored, encoded (`robomimic.decode_attr` reads them)."""
        return dict(self.raw.get("masks", {}))

    def attrs(self) -> dict[str, Any]:
        """The encoded robomimic attributes export writes back: root, data, masks, extra datasets."""
        return {k: self.raw.get(k, {}) for k in FILE_ATTR_KEYS}


@dataclass(frozen=True)
class SelectionRecord:
    """A named selection, as `dtdata select` records it (enough to tell whether it is stale, and remake it)."""

    definition: str
    episodes: int
    steps: int
    reward: str | None = None  # the reward ranked by (None without --top)
    top: float | None = None
    by: str | None = None
    where: str | None = None
    sources: tuple[str, ...] | None = None
    masks: tuple[str, ...] = ()
    candidates: int | None = None
    candidate_steps: int | None = None
    basis: dict[str, Any] | None = None  # what it was made from: {"rows": token, "quality": ...}; None: older
    score: str | None = None  # the quality score ranked by (then `reward` is None)

    @classmethod
    def of(cls, d: Mapping[str, Any]) -> SelectionRecord:
        sources = d.get("sources")
        return cls(d.get("definition", ""), int(d.get("episodes", 0)), int(d.get("steps", 0)), d.get("reward"),
                   d.get("top"), d.get("by"), d.get("where"), tuple(sources) if sources is not None else None,
                   tuple(d.get("masks") or ()), d.get("candidates"), d.get("candidate_steps"), d.get("basis"),
                   d.get("score"))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sources"] = list(self.sources) if self.sources is not None else None
        d["masks"] = list(self.masks)
        return d


class TaskMeta:
    """Read access to one task's manifest entry (a view: it reads the live document it was made from)."""

    def __init__(self, task: str, d: Mapping[str, Any]) -> None:
        self.task, self._d = task, d

    @property
    def env_name(self) -> str:
        return self._d["env_name"]

    @property
    def sources(self) -> list[str]:
        """The sources converted, in conversion order."""
        return list(self._d["sources"])

    def env_args(self, source: str | None = None) -> dict[str, Any]:
        """The env_args a source's files were recorded with (None: the first source converted)."""
        sources = self._d["sources"]
        if source is None:
            return next(iter(sources.values()), {}).get("env_args", {})
        return sources[source]["env_args"]

    def files(self, sources: Sequence[str] | None = None) -> list[FileEntry]:
        return [FileEntry.of(f) for f in self._d["files"] if sources is None or f["source"] in sources]

    def file(self, name: str) -> FileEntry | None:
        return next((f for f in self.files() if f.name == name), None)

    @property
    def columns(self) -> dict[str, S.ColumnSpec]:
        """The steps columns converted from the files (not the relabelled ones)."""
        return {c: S.ColumnSpec.from_dict(d) for c, d in self._d["columns"].items()}

    def has_column(self, column: str) -> bool:
        return column in self._d["columns"]

    @property
    def rewards(self) -> dict[str, dict[str, Any]]:
        """Relabelled rewards and their definitions, in the order they were first relabelled."""
        return {k: dict(v) for k, v in self._d["rewards"].items()}

    def reward(self, name: str) -> dict[str, Any] | None:
        d = self._d["rewards"].get(name)
        return None if d is None else dict(d)

    def reward_parameters(self, reward: str) -> dict[str, Any]:
        """What a reward's quality columns depend on: its definition, or the recorded column itself."""
        return {"column": S.REWARD} if reward == S.RECORDED else dict(self._d["rewards"].get(reward, {}))

    @property
    def quality(self) -> dict[str, dict[str, Any]]:
        """reward -> the parameters its quality columns were computed with."""
        return {k: dict(v) for k, v in self._d.get(QUALITY_KEY, {}).items()}

    def quality_score(self, name: str) -> dict[str, Any] | None:
        """The definition the task's `quality.<name>` column was computed with (None: never computed)."""
        d = self._d.get(SCORES_KEY, {}).get(name)
        return None if d is None else dict(d)

    def quality_is_current(self, reward: str) -> bool:
        """Whether the quality record of a reward matches the reward's current parameters."""
        return self._d.get(QUALITY_KEY, {}).get(reward) == self.reward_parameters(reward)

    @property
    def selections(self) -> dict[str, SelectionRecord]:
        return {k: SelectionRecord.of(v) for k, v in self._d.get("selections", {}).items()}

    def selection(self, name: str) -> SelectionRecord | None:
        d = self._d.get("selections", {}).get(name)
        return None if d is None else SelectionRecord.of(d)

    @property
    def rows(self) -> str | None:
        """A token that changes whenever the task's episodes change (a file converted or replaced)."""
        return self._d.get("rows")

    @property
    def replay(self) -> dict[str, Any]:
        """What the last relabel replayed with (versions, signals)."""
        return dict(self._d.get("replay", {}))

    @property
    def returns(self) -> dict[str, dict[str, Any]]:
        """reward -> how its return columns were computed: {gamma, n, end, basis: {reward, rows}}."""
        return {k: dict(v) for k, v in self._d.get(RETURNS_KEY, {}).items()}

    def returns_stale_reason(self, reward: str) -> str | None:
        """Why a reward's return columns no longer match the task (None: they do); they must exist."""
        basis = self._d[RETURNS_KEY][reward].get("basis", {})
        if basis.get("rows") != self.rows:
            return "the task's episodes changed since they were computed (a file was converted)"
        if basis.get("reward") != self._d["rewards"].get(reward):
            return "the reward was relabelled since they were computed"
        return None

    def current_returns(self) -> list[str]:
        """The rewards whose return columns are current (the steps columns readers may use)."""
        return [r for r in self._d.get(RETURNS_KEY, {}) if self.returns_stale_reason(r) is None]

    @property
    def obs(self) -> dict[str, Any]:
        """What `dtdata obs` extracted: {image_orientation, columns: {column: {mode, versions, renderer}}}."""
        return dict(self._d.get(OBS_KEY, {}))


class ManifestEdits:
    """The changes a `Transaction` makes to its copy of the manifest, each named for what it means."""

    manifest: dict[str, Any]

    def meta(self, task: str) -> TaskMeta:
        """The task as this transaction has it so far."""
        return TaskMeta(task, self.manifest["tasks"][task])

    def has_task(self, task: str) -> bool:
        return task in self.manifest["tasks"]

    def _tm(self, task: str) -> dict[str, Any]:
        return self.manifest["tasks"][task]

    def ensure_task(self, task: str, env_name: str) -> None:
        self.manifest["tasks"].setdefault(task, new_task_manifest(env_name))

    def add_source(self, task: str, source: str, env_args: dict[str, Any]) -> None:
        """Record a source's env_args (the first file of a source sets them)."""
        self._tm(task)["sources"].setdefault(source, {"env_args": env_args})

    def forget_file(self, task: str, name: str) -> FileEntry | None:
        """Drop a file's entry (it is being converted again); returns the old entry."""
        files = self._tm(task)["files"]
        old = next((f for f in files if f["name"] == name), None)
        if old is not None:
            files.remove(old)
        return None if old is None else FileEntry.of(old)

    def add_file(self, task: str, entry: FileEntry) -> None:
        self._tm(task)["files"].append(entry.to_dict())
        if entry.frames_part is not None:
            self.manifest["format_version"] = S.FORMAT_VERSION  # an older store now holds a frames part

    def set_file_sha256(self, task: str, name: str, sha256: str | None) -> None:
        for f in self._tm(task)["files"]:
            if f["name"] == name:
                f["sha256"] = sha256

    def episodes_changed(self, task: str) -> None:
        """The task's episodes changed: selections made before are stale."""
        self._tm(task)["rows"] = uuid.uuid4().hex[:12]

    def set_file_frames(self, task: str, name: str, part: str, columns: Sequence[str]) -> None:
        """A file's frames part (written or rewritten) and the heavy columns it holds."""
        for f in self._tm(task)["files"]:
            if f["name"] == name:
                f["frames"] = {"part": part, "columns": list(columns)}
        self.manifest["format_version"] = S.FORMAT_VERSION

    def record_obs(self, task: str, orientation: str, columns: Mapping[str, dict[str, Any]]) -> None:
        """How observation columns were extracted by replay; columns not named keep their earlier record."""
        record = self._tm(task).setdefault(OBS_KEY, {"image_orientation": orientation, "columns": {}})
        record["columns"].update({c: dict(v) for c, v in columns.items()})

    def set_next_episode(self, next_id: int) -> None:
        self.manifest["next_episode"] = next_id

    def column_spec(self, task: str, column: str) -> S.ColumnSpec | None:
        d = self._tm(task)["columns"].get(column)
        return None if d is None else S.ColumnSpec.from_dict(d)

    def set_column_spec(self, task: str, spec: S.ColumnSpec) -> None:
        self._tm(task)["columns"][spec.column] = spec.to_dict()

    def stamp_converted(self) -> None:
        self.manifest["provenance"]["converted_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def set_rewards(self, task: str, definitions: Mapping[str, dict[str, Any]]) -> None:
        """Record (add or replace) the definitions of relabelled rewards."""
        self._tm(task)["rewards"].update({k: dict(v) for k, v in definitions.items()})

    def clear_rewards(self, task: str) -> None:
        self._tm(task)["rewards"] = {}

    def set_replay(self, task: str, provenance: dict[str, Any]) -> None:
        self._tm(task)["replay"] = provenance

    def record_quality(self, task: str, rewards: Sequence[str]) -> None:
        """The quality columns of these rewards were just computed, with the rewards' current parameters."""
        tm = self._tm(task)
        record = tm.setdefault(QUALITY_KEY, {})
        meta = self.meta(task)
        for reward in rewards:
            record[reward] = meta.reward_parameters(reward)

    def record_returns(self, task: str, reward: str, parameters: Mapping[str, Any]) -> None:
        """A reward's return columns were just computed with these parameters, from its current definition."""
        basis = {"reward": self.meta(task).reward(reward), "rows": self.meta(task).rows}
        self._tm(task).setdefault(RETURNS_KEY, {})[reward] = {**dict(parameters), "basis": basis}

    def record_quality_scores(self, task: str, definitions: Mapping[str, dict[str, Any]]) -> None:
        """The `quality.<name>` columns of these scores were just computed, with these definitions."""
        self._tm(task).setdefault(SCORES_KEY, {}).update({k: dict(v) for k, v in definitions.items()})

    def invalidate_quality(self, task: str) -> None:
        """Forget the quality records and drop the quality columns: returns, percentiles and scores (computed
        from replaced rewards; some scores read the rewards and success)."""
        self._tm(task).pop(QUALITY_KEY, None)
        self._tm(task).pop(SCORES_KEY, None)
        names = self.episode_column_names(task)
        stale = [c for c in names if c.startswith((S.RETURN_PREFIX, S.PERCENTILE_PREFIX, S.SCORE_PREFIX))
                 or c in (S.SUCCESS, S.SUCCESS_STEP)]
        self.drop_episode_columns(task, stale)

    def record_selection(self, task: str, name: str, record: SelectionRecord) -> None:
        self._tm(task).setdefault("selections", {})[name] = record.to_dict()

    def selection_basis(self, task: str, reward: str | None, where: bool, score: str | None = None) -> dict[str, Any]:
        """What a selection made now is made from: the task's episodes and the quality it ranks or filters by."""
        return selection_basis(self.meta(task), reward, where, score)

    # provided by Transaction
    def episode_column_names(self, task: str) -> list[str]:  # pragma: no cover - overridden
        raise NotImplementedError

    def drop_episode_columns(self, task: str, names: Sequence[str]) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def selection_basis(meta: TaskMeta, reward: str | None, where: bool, score: str | None = None) -> dict[str, Any]:
    quality = meta.quality
    if score is not None and not where:
        return {"rows": meta.rows, "quality": meta.quality_score(score)}
    return {"rows": meta.rows, "quality": quality if where else quality.get(reward) if reward else None}


def selection_stale_reason(meta: TaskMeta, name: str) -> str | None:
    """Why a named selection no longer matches the task (None: it does, or it predates its basis record)."""
    record = meta.selection(name)
    if record is None or record.basis is None:
        return None
    now = selection_basis(meta, record.reward, record.where is not None, record.score)
    if now["rows"] != record.basis.get("rows"):
        return "the task's episodes changed since it was made (a file was converted)"
    if now["quality"] != record.basis.get("quality"):
        return "the returns it was made from were recomputed since (relabel or quality)"
    return None
