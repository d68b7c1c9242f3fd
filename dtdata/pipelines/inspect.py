"""`dtdata inspect`: episodes of a store, or a run's training curves and evaluation rollouts, shown in rerun.

A store: the episodes named (`--episode`), or those passing `--where`, or, with neither, up to
`--max-episodes` spread evenly over the quality percentiles within each source, so the best, the worst and
those between are side by side. Stores with camera observations (robomimic's `<camera>_image`) show the
recorded frames, one view per camera, on the same `step` timeline (`dtdata.viz.cameras`). A run folder
(it holds run.json): loss and learning rate from metrics.parquet, and the rollouts store RUN_DIR/rollouts
shown like any episodes, plus the target return-to-go the policy was given against the one it achieved.

The rerun work is `dtdata.viz`'s; this module chooses what to show and where it goes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import KW_ONLY, asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from dtdata import schemas as S
from dtdata.errors import ConfigError, InputError, StoreError
from dtdata.io.runs import ROLLOUTS_DIR, RunRecord, is_run_dir, read_eval_json
from dtdata.io.store import Store
from dtdata.progress import Progress
from dtdata.quality import episodes as Q
from dtdata.viz import blueprint, sink
from dtdata.viz import cameras as C
from dtdata.viz import episodes as V
from dtdata.viz import log as L
from dtdata.viz.log import fmt
from dtdata.viz.render import render_episodes

log = logging.getLogger(__name__)

DEFAULT_FILE = "inspect.rrd"  # written inside the inspected folder when no --save is given
#: rewards whose percentile colours the episodes, in order of preference
COLOR_PREFERENCE = (S.DEFAULT_REWARD, "dense", "sparse", S.RECORDED)
ELAPSED = "elapsed_s"


@dataclass(frozen=True)
class InspectConfig:
    path: Path  # a store, or a run folder
    _: KW_ONLY  # the options are keyword-only
    episodes: tuple[int, ...] = ()
    where: str | None = None
    max_episodes: int = 20
    task: str | None = None
    color_by: str | None = None  # reward whose percentile colours episodes; None: the first of COLOR_PREFERENCE
    render: bool = False
    render_every: int = 1
    image_size: int = 128
    camera: str = "agentview"
    cameras: tuple[str, ...] | None = None  # recorded cameras shown; None: all, (): none
    jpeg_quality: int = 90
    save: Path | None = None
    serve: bool = False
    spawn: bool = False
    port: int = 9090  # the web viewer's, with serve

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "episodes", tuple(int(e) for e in self.episodes))
        if self.cameras is not None:
            object.__setattr__(self, "cameras", tuple(str(c) for c in self.cameras))
        if self.save is not None:
            object.__setattr__(self, "save", Path(self.save))
            if self.save.suffix != ".rrd":
                raise ConfigError(f"--save must name an .rrd file, got {str(self.save)!r}")
        for name in ("max_episodes", "render_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 1024:
            raise ConfigError(f"--image-size must be an integer in [16, 1024], got {self.image_size!r}")
        if isinstance(self.jpeg_quality, bool) or not isinstance(self.jpeg_quality, int) or \
                not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality must be an integer in [1, 100], got {self.jpeg_quality!r}")
        if not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ConfigError(f"--port must be in [1, 65535], got {self.port!r}")
        chosen = [flag for flag, on in (("--save", self.save is not None), ("--serve", self.serve),
                                        ("--spawn", self.spawn)) if on]
        if len(chosen) > 1:
            raise ConfigError(f"{' and '.join(chosen)} both say where the recording goes; give one")
        if self.where is not None and not self.where.strip():
            raise ConfigError("--where is empty")

    @property
    def sink(self) -> str:
        return "save" if self.save is not None else "serve" if self.serve else "spawn" if self.spawn else "auto"


@dataclass(frozen=True)
class InspectResult:
    path: Path
    kind: str  # store or run
    task: str | None
    sink: str  # save, spawn or serve
    target: str  # the file written, or where the viewer is
    note: str | None  # why the sink was chosen, when it was not asked for
    episodes: list[int]
    chosen: str  # how the episodes were chosen
    color_by: str | None  # the percentile column colouring the episodes; None: by source
    entities: int
    steps: int
    log_seconds: float
    frames: int = 0
    render_seconds: float = 0.0
    cameras: list[str] = field(default_factory=list)  # recorded cameras shown
    camera_frames: int = 0
    camera_bytes: int = 0  # encoded (JPEG) size of those frames
    camera_seconds: float = 0.0
    training: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        return d


def run(config: InspectConfig, progress: Progress | None = None) -> InspectResult:
    t0 = time.perf_counter()
    shown = _Shown.of_run(config) if is_run_dir(config.path) else _Shown.of_store(config, config.path)
    signals = V.signals_of(shown.views)
    layout = blueprint.build(shown.views, signals, render=config.render, cameras=[c.name for c in shown.cameras],
                             training=shown.training_names, run_doc=shown.kind == "run")
    target = sink.resolve(config.sink, config.save, config.path / DEFAULT_FILE, config.port)
    if target.note:
        log.info(target.note)
    recording = sink.Recording(target, layout, config.port)
    try:
        t1 = time.perf_counter()
        entities = L.log_episodes(recording.stream, shown.views, title=shown.title,
                                  notes=[shown.chosen, shown.color_note])
        if shown.metrics is not None:
            entities += len(L.log_training(recording.stream, shown.metrics, shown.run_text))
        log_seconds = time.perf_counter() - t1
        recorded = C.Logged([], 0, 0, 0.0)
        if shown.cameras and shown.views:
            assert shown.store is not None and shown.task is not None
            recorded = C.log_recorded(recording.stream, shown.store, shown.task, shown.views, shown.cameras,
                                      quality=config.jpeg_quality, progress=progress)
        frames, render_seconds = (0, 0.0)
        if config.render and shown.rows:
            frames, render_seconds = _render(config, shown, recording.stream, progress)
        recording.close()
    except BaseException:
        recording.abort()
        raise
    return InspectResult(
        path=config.path, kind=shown.kind, task=shown.task, sink=target.sink, target=target.where, note=target.note,
        episodes=[v.episode for v in shown.views], chosen=shown.chosen, color_by=shown.color_by, entities=entities,
        steps=int(sum(len(v.steps) for v in shown.views)), log_seconds=log_seconds, frames=frames,
        render_seconds=render_seconds, cameras=recorded.cameras, camera_frames=recorded.frames,
        camera_bytes=recorded.encoded_bytes, camera_seconds=recorded.seconds, training=shown.training_names,
        seconds=time.perf_counter() - t0,
    )


def _render(config: InspectConfig, shown: _Shown, stream: Any, progress: Progress | None) -> tuple[int, float]:
    t0 = time.perf_counter()
    frames = 0
    assert shown.store is not None and shown.task is not None
    for got in render_episodes(shown.store, shown.task, shown.rows, every=config.render_every,
                               size=config.image_size, camera=config.camera, progress=progress):
        L.log_frames(stream, got.key, got.steps, got.frames)
        frames += len(got.steps)
    seconds = time.perf_counter() - t0
    log.info("rendered %d frames in %.1f s (%.0f ms a frame)", frames, seconds, 1e3 * seconds / max(frames, 1))
    return frames, seconds


@dataclass
class _Shown:
    """What one inspect shows: the episodes (with their rows), and for a run its curves and text."""

    kind: str
    title: str
    store: Store | None = None
    task: str | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    views: list[V.EpisodeView] = field(default_factory=list)
    chosen: str = ""
    color_by: str | None = None
    color_note: str = ""
    metrics: dict[str, np.ndarray] | None = None
    run_text: str = ""
    training_names: list[str] = field(default_factory=list)
    cameras: list[C.Camera] = field(default_factory=list)  # the recorded cameras shown

    @classmethod
    def of_store(cls, config: InspectConfig, path: Path, *, trained: str | None = None,
                 kind: str = "store") -> _Shown:
        store = Store.open(path)
        task = config.task if config.task is not None else store.only_task()
        episodes = store.episodes(task)
        color_by = color_column(episodes, config.color_by, trained, file=store.path / task / S.EPISODES_FILE)
        frame, chosen = choose_episodes(episodes, config.episodes, config.where, config.max_episodes, color_by,
                                        file=store.path / task / S.EPISODES_FILE)
        rows = frame.to_dicts()
        views = V.load_views(store, task, rows, color_by=color_by, trained=trained)
        note = (f"colour: {color_by}, red (0) → yellow (50) → green (100)" if color_by else
                "colour: by source (" + ", ".join(f"{s} rgb{c}" for s, c in V.SOURCE_COLORS.items()) + ")")
        title = f"{store.path.name}/{task}: {len(views)} episodes"
        cameras = C.choose_cameras(C.recorded_cameras(store, task), config.cameras, file=store.path / task)
        return cls(kind, title, store, task, rows, views, chosen, color_by, note, cameras=cameras)

    @classmethod
    def of_run(cls, config: InspectConfig) -> _Shown:
        run_dir = config.path
        run_info = RunRecord.read(run_dir)
        trained = run_info.data.get("reward")
        rollouts = run_dir / ROLLOUTS_DIR
        if (rollouts / S.MANIFEST).is_file():
            shown = cls.of_store(config, rollouts, trained=trained, kind="run")
        else:
            log.info("%s has no rollouts (run `dtdata evaluate %s`); showing training only", run_dir, run_dir)
            shown = cls("run", f"{run_dir.name}: no rollouts", chosen="no rollouts")
        shown.kind = "run"
        shown.metrics = read_metrics(run_dir / run_info.metrics)
        evaluation = read_eval_json(run_dir)
        shown.run_text = run_markdown(run_dir, run_info, evaluation, shown.metrics)
        shown.training_names = [f"{V.TRAIN}/{V.signal_name(c)}" for c in training_columns(shown.metrics)]
        return shown


def parse_cameras(text: str | None) -> tuple[str, ...] | None:
    """`--cameras`: None (all recorded), `none` (no recorded frames), or comma-separated camera names."""
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    return () if names in ((), ("none",)) else names


def color_column(episodes: pl.DataFrame, asked: str | None, preferred: str | None = None, *,
                 file: Path) -> str | None:
    """The percentile column colouring the episodes: the asked reward's (it must exist), else the first present
    of `preferred` (a run's trained reward) and COLOR_PREFERENCE; None colours by source."""
    if asked is not None:
        col = S.percentile_column(asked)
        if col not in episodes.columns:
            raise StoreError(f"has no {col} column; run `dtdata quality` first (or leave out --color-by)",
                             file=file, field=col)
        return col
    for candidate in ([preferred] if preferred else []) + list(COLOR_PREFERENCE):
        if S.percentile_column(candidate) in episodes.columns:
            return S.percentile_column(candidate)
    return None


def choose_episodes(episodes: pl.DataFrame, ids: tuple[int, ...], where: str | None, max_episodes: int,
                    rank_by: str | None, *, file: Path) -> tuple[pl.DataFrame, str]:
    """The episodes to show and a sentence saying how they were chosen.

    Named ids are all shown (each must exist); otherwise those passing `where` (all episodes without it),
    capped at `max_episodes` by `spread`.
    """
    frame = Q.filter_episodes(episodes, where) if where is not None else episodes
    if ids:
        known = set(frame[S.EPISODE].to_list())
        missing = [i for i in ids if i not in known]
        if missing:
            why = "no such episode" if missing[0] not in set(episodes[S.EPISODE].to_list()) else \
                f"does not pass --where {where!r}"
            raise StoreError(why, file=file, episode=missing[0], field="--episode")
        order = {e: i for i, e in enumerate(dict.fromkeys(ids))}
        picked = frame.filter(pl.col(S.EPISODE).is_in(list(order))).sort(
            pl.col(S.EPISODE).replace_strict(order, return_dtype=pl.Int64))
        return picked, f"{picked.height} episode(s) named by --episode"
    if frame.height == 0:
        raise StoreError(f"no episode passes --where {where!r}", file=file, field="--where")
    what = f"passing --where {where!r}" if where is not None else "in the task"
    if frame.height <= max_episodes:
        return _best_first(frame, rank_by), f"all {frame.height} episodes {what}"
    picked = spread(frame, max_episodes, rank_by)
    counts = ", ".join(f"{s} {n}" for s, n in _source_counts(picked))
    how = f"spread evenly over {rank_by}" if rank_by else "spread evenly over episode ids"
    return picked, (f"{picked.height} of {frame.height} episodes {what}, {how} within each source ({counts}); "
                    "--episode, --where and --max-episodes choose others")


def _source_counts(frame: pl.DataFrame) -> list[tuple[str, int]]:
    counts = dict(frame.group_by(Q.SOURCE).len().iter_rows())
    return [(s, counts[s]) for s in S.by_tier(counts)]


def _best_first(frame: pl.DataFrame, rank_by: str | None) -> pl.DataFrame:
    """Sources by tier (ph, mh, mg, others), best percentile first within each; ties by episode id."""
    tier = pl.col(Q.SOURCE).replace_strict(Q.TIER, default=0, return_dtype=pl.Int64)
    keys = [tier, pl.col(Q.SOURCE)] + ([pl.col(rank_by)] if rank_by else []) + [pl.col(S.EPISODE)]
    desc = [True, False] + ([True] if rank_by else []) + [False]
    return frame.sort(keys, descending=desc, nulls_last=True)


def allocate(sizes: dict[str, int], n: int) -> dict[str, int]:
    """n picks over groups: one per group first (while n allows), then in proportion to size (largest deficit)."""
    total = sum(sizes.values())
    order = S.by_tier(sizes)
    k = {s: 0 for s in order}
    if n >= total:
        return dict(sizes)
    if n >= len(order):
        k = {s: 1 for s in order}
    for _ in range(n - sum(k.values())):
        best = max((s for s in order if k[s] < sizes[s]), key=lambda s: (sizes[s] * n / total - k[s], -order.index(s)))
        k[best] += 1
    return k


def spread(frame: pl.DataFrame, n: int, rank_by: str | None) -> pl.DataFrame:
    """n episodes, shared over sources by `allocate`, evenly spaced in rank within each (both ends included)."""
    sizes = dict(frame.group_by(Q.SOURCE).len().iter_rows())
    parts = []
    for source, k in allocate(sizes, n).items():
        if k == 0:
            continue
        sub = frame.filter(pl.col(Q.SOURCE) == source)
        sub = sub.sort([rank_by, S.EPISODE], nulls_last=True) if rank_by else sub.sort(S.EPISODE)
        # both ends and evenly between; a single pick is the median
        idx = np.unique(np.round(np.linspace(0, sub.height - 1, k)).astype(np.int64)) if k > 1 \
            else np.array([(sub.height - 1) // 2])
        parts.append(sub[idx.tolist()])
    return _best_first(pl.concat(parts), rank_by)


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.parquet as numeric columns; `step` is required."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise InputError("missing; train the run first", file=path)
    table = pq.read_table(path)
    if "step" not in table.column_names:
        raise InputError("has no step column", file=path, field="step")
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_integer(col.type) or pa.types.is_floating(col.type):
            out[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
    return out


def training_columns(metrics: dict[str, np.ndarray]) -> list[str]:
    """The curves: every column with a value on every step (the evaluation, on the last step only, is not),
    but the wall clock, which the run's text gives."""
    return [k for k, v in metrics.items() if k not in ("step", ELAPSED) and np.isfinite(v).all()]


def run_markdown(run_dir: Path, run_info: RunRecord, evaluation: dict[str, Any] | None,
                 metrics: dict[str, np.ndarray]) -> str:

    data = run_info.data
    lines = [f"## run {run_info.name or run_dir.name}", "", "| | |", "|---|---|",
             f"| model | {fmt(run_info.model)} |", f"| task | {fmt(data.get('task'))} |",
             f"| reward | {fmt(data.get('reward'))} |", f"| gradient steps | {len(metrics['step'])} |"]
    if ELAPSED in metrics and len(metrics[ELAPSED]):
        lines.append(f"| training time | {fmt(float(np.nanmax(metrics[ELAPSED])))} s |")
    if "loss" in metrics and len(metrics["loss"]):
        lines.append(f"| final loss | {fmt(float(metrics['loss'][-1]))} |")
    lines += [f"| data {k} | {fmt(v)} |" for k, v in data.items()
              if k not in ("task", "reward") and isinstance(v, int | float | str)]
    if evaluation is None:
        lines += ["", "not evaluated yet: `dtdata evaluate` writes eval.json and rollouts/"]
        return "\n".join(lines) + "\n"
    ci = evaluation.get("success_ci95") or [None, None]
    lines += ["", "### evaluation", "", "| | |", "|---|---|",
              f"| episodes | {fmt(evaluation.get('episodes'))} |",
              f"| success rate | {fmt(evaluation.get('success_rate'))} (95% CI {fmt(ci[0])}–{fmt(ci[1])}) |",
              f"| return | {fmt(evaluation.get('return_mean'))} ± {fmt(evaluation.get('return_std'))} |",
              f"| target return | {fmt(evaluation.get('target_return'))} |",
              f"| horizon | {fmt(evaluation.get('horizon'))} |"]
    return "\n".join(lines) + "\n"

