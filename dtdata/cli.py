"""The `dtdata` command line: parse -> config -> pipelines.<verb>.run -> summary. No logic lives here."""

from __future__ import annotations

import contextlib
import json
import logging
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from dtdata.engines import ENGINE_HELP
from dtdata.errors import ConfigError, DtdataError
from dtdata.io import digest
from dtdata.learn.distributed import world_from_env  # no torch: reads torchrun's environment
from dtdata.viz.sink import serve_until_interrupted

app = typer.Typer(
    name="dtdata",
    help="robomimic demonstrations as a Parquet store: convert, relabel, rank, train and inspect.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
out = Console()
err = Console(stderr=True)
#: `--engine`'s help, from the engine registry
ENGINE_CHOICES = "; ".join(f"{name} ({what})" for name, what in ENGINE_HELP.items()) + "."
T = TypeVar("T")

JsonOpt = Annotated[bool, typer.Option("--json", help="Print a machine-readable summary instead of tables.")]


def _call(fn: Callable[[], T]) -> T:
    """Run a pipeline; its errors become one `error:` line and an exit code (1 bad input, 2 bad usage)."""
    try:
        return fn()
    except ConfigError as exc:
        _error(exc)
        raise typer.Exit(2) from None
    except DtdataError as exc:
        _error(exc)
        raise typer.Exit(1) from None


def _error(exc: Exception) -> None:
    """One line on stderr, never wrapped, whatever the terminal width."""
    sys.stderr.write(f"error: {' '.join(str(exc).split())}\n")


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=1, default=str) + "\n")


def _print_task_rates(result: Any) -> None:
    """A replay pipeline's result (relabel, obs) as JSON: the store, and each task's summary with its rate."""
    _print_json({"store": str(result.store), "tasks": [
        {**t.__dict__, "states_per_s": t.states_per_s} for t in result.tasks]})


def _table(title: str, columns: list[str], rows: list[list[Any]]) -> Table:
    table = Table(title=title, title_justify="left")
    for i, c in enumerate(columns):
        table.add_column(c, justify="left" if i == 0 else "right")
    for r in rows:
        table.add_row(*("" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)) for v in r))
    return table


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


# --- generate ---------------------------------------------------------------------------------------------


@app.command()
def generate(
    out_dir: Annotated[Path, typer.Argument(help="Folder for <task>_ph.hdf5, <task>_mh.hdf5, <task>_mg.hdf5.")],
    task: Annotated[str, typer.Option(help="lift or can.")] = "lift",
    ph: Annotated[int | None, typer.Option(help="Proficient-human demos (a clean scripted expert).")] = None,
    mh: Annotated[int | None, typer.Option(help="Multi-human demos (6 operators, better/okay/worse).")] = None,
    mg: Annotated[int | None, typer.Option(help="Machine-generated rollouts (policies of widely varying skill).")] = None,
    seed: Annotated[int, typer.Option(help="Same seed, identical files.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 1,
    as_json: JsonOpt = False,
) -> None:
    """Make the embedded default dataset: scripted robosuite demos in the exact robomimic layout."""
    from dtdata.pipelines import generate as pipeline

    sizes = {k: v for k, v in {"ph": ph, "mh": mh, "mg": mg}.items() if v is not None}
    with _progress(not as_json) as progress:
        result = _call(lambda: pipeline.run(
            pipeline.GenerateConfig(out_dir=out_dir, task=task, seed=seed, workers=workers, **sizes), progress
        ))
    if as_json:
        _print_json({"files": {k: str(v) for k, v in result.files.items()}, "rows": result.rows})
        return
    cols = ["file", "source", "episodes", "success", "mean length", "steps", "seconds"]
    rows = [[Path(r["file"]).name, r["source"], r["episodes"], _pct(r["success_rate"]), r["mean_length"], r["steps"],
             r["seconds"]] for r in result.rows]
    out.print(_table(f"generated {task} data in {out_dir}", cols, rows))


# --- convert / export ---------------------------------------------------------------------------------------


@app.command()
def convert(
    files: Annotated[list[Path], typer.Argument(help="robomimic HDF5 files (MG, PH, MH).")],
    out_store: Annotated[Path, typer.Option("--out", help="Store folder (created, or merged into).")],
    source: Annotated[str, typer.Option(help="auto, ph, mh or mg.")] = "auto",
    force: Annotated[bool, typer.Option(help="Convert files again even when the store holds them unchanged.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Convert robomimic HDF5 files into a partitioned Parquet store, losslessly (unchanged files are skipped)."""
    digest.start_all(files)  # hashing (for the skip check) overlaps the imports below
    from dtdata.pipelines import convert as pipeline

    with _progress(not as_json) as progress:
        result = _call(lambda: pipeline.run(pipeline.ConvertConfig(tuple(files), out_store, source=source, force=force),
                                            progress))
    rows = [
        {**f.__dict__, "steps_per_s": f.steps / f.seconds if f.seconds and not f.skipped else 0.0,
         "mb_per_s": f.bytes_read / 1e6 / f.seconds if f.seconds else 0.0}
        for f in result.files
    ]
    if as_json:
        _print_json({"store": str(result.store), "files": rows})
        return
    cols = ["file", "task", "source", "episodes", "steps", "steps/s", "MB/s", "replaced"]
    out.print(_table(f"converted into {result.store}", cols, [
        [r["file"], r["task"], r["source"], r["episodes"], r["steps"], f"{r['steps_per_s']:,.0f}",
         f"{r['mb_per_s']:.1f}", "skipped (unchanged)" if r["skipped"] else "yes" if r["replaced"] else "no"]
        for r in rows
    ]))


@app.command()
def export(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    format: Annotated[str, typer.Option("--format", help="robomimic (one converted file, bit-exact), lerobot or minari.")] = "robomimic",
    source: Annotated[str | None, typer.Option(help="ph, mh or mg: the source whose file to write.")] = None,
    file: Annotated[str | None, typer.Option("--file", help="The converted file's name, when a source has several.")] = None,
    task: Annotated[str | None, typer.Option(help="Task, when the store has several.")] = None,
    out_file: Annotated[Path | None, typer.Option("--out", help=(
        "Output file (default: ./<original name>); a folder for lerobot; for minari the datasets root "
        "(default: MINARI_DATASETS_PATH or ~/.minari/datasets), the dataset going to DIR/<dataset id>."))] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing output.")] = False,
    select: Annotated[str | None, typer.Option(help="lerobot, minari: only a selection's (or filter key's) episodes.")] = None,
    where: Annotated[str | None, typer.Option(help="lerobot, minari: only episodes for which this holds, e.g. 'percentile.dense >= 50'.")] = None,
    reward: Annotated[str | None, typer.Option(help=(
        "lerobot: the relabelled reward of next.reward (default: the recorded one); minari: the rewards "
        "(default: semi-sparse)."))] = None,
    state_keys: Annotated[str | None, typer.Option("--state-keys", help="lerobot: comma-separated low-dim obs keys of observation.state.")] = None,
    fps: Annotated[int, typer.Option(help="lerobot: frames per second (timestamps).")] = 20,
    task_text: Annotated[str | None, typer.Option("--task-text", help="lerobot: the task's text (default: the env name).")] = None,
    video: Annotated[bool, typer.Option("--video", help=(
        "lerobot: cameras as LeRobot video features (AV1 mp4, LeRobot's default encoding; lossy) rather than "
        "PNG images; needs the video extra."))] = False,
    dataset_id: Annotated[str | None, typer.Option("--dataset-id", help=(
        "minari: the dataset id, (namespace/)name-vN (default: dtdata/<task>/<reward>-v0)."))] = None,
    as_json: JsonOpt = False,
) -> None:
    """Write a converted file back in the robomimic layout, or chosen episodes as a LeRobot v3.0 or Minari dataset."""
    from dtdata.pipelines import export as pipeline

    keys = tuple(k.strip() for k in state_keys.split(",")) if state_keys is not None else None
    result = _call(lambda: pipeline.run(pipeline.ExportConfig(
        store, out=out_file, source=source, file=file, task=task, format=format, force=force, select=select,
        where=where, reward=reward, state_keys=keys, fps=fps, task_text=task_text, dataset_id=dataset_id,
        video=video)))
    if format == "minari":
        summary = {"path": str(result.path), "dataset_id": result.dataset_id, "task": result.task,
                   "episodes": result.episodes, "steps": result.steps, "reward": result.reward,
                   "observation_keys": list(result.observation_keys), "left_out": list(result.left_out),
                   "terminated": result.terminated,
                   "truncated": result.truncated}
        if as_json:
            _print_json(summary)
            return
        out.print(f"wrote {result.path} (Minari dataset {result.dataset_id}: {result.episodes} episodes, "
                  f"{result.steps} steps, reward {result.reward}; {result.terminated} end at a success, "
                  f"{result.truncated} truncated)")
        if result.left_out:
            out.print(f"obs keys without next_obs, left out: {', '.join(result.left_out)}")
        return
    if format == "lerobot":
        summary = {"path": str(result.path), "task": result.task, "episodes": result.episodes,
                   "frames": result.frames, "reward": result.reward, "state_keys": list(result.state_keys),
                   "cameras": list(result.cameras), "video": result.video}
        if as_json:
            _print_json(summary)
            return
        cams = ', '.join(result.cameras) or 'none'
        out.print(f"wrote {result.path} (LeRobot v3.0: {result.episodes} episodes, {result.frames} frames, "
                  f"reward {result.reward}, cameras {cams}{' as videos' if result.video else ''})")
        return
    if as_json:
        _print_json({"path": str(result.path), "source_file": result.source_file, "episodes": result.episodes,
                     "steps": result.steps})
        return
    out.print(f"wrote {result.path} ({result.episodes} demos, {result.steps} steps) from {result.source_file}")


# --- relabel ------------------------------------------------------------------------------------------------


@app.command()
def relabel(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    reward: Annotated[str, typer.Option(help="all, dense, sparse, semi-sparse, or a comma-separated list.")] = "all",
    horizon: Annotated[int, typer.Option("--bonus-horizon", "--horizon", help=(
        "Semi-sparse H: the success bonus is max(H - t* - 1, 0) (--horizon is the older spelling)."))] = 500,
    base: Annotated[str, typer.Option(help="Semi-sparse base reward: dense, sparse or zero.")] = "dense",
    workers: Annotated[int, typer.Option(help="Worker processes, one env each.")] = 1,
    engine: Annotated[str, typer.Option(help=ENGINE_CHOICES)] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address for --engine ray (default: RAY_ADDRESS, else a local Ray).")] = None,
    strict: Annotated[float | None, typer.Option(
        help="Fail if any episode's recomputed obs deviate from the recorded ones by more than this.")] = None,
    fidelity: Annotated[bool, typer.Option(help="Compare recomputed obs with the recorded ones.")] = True,
    as_json: JsonOpt = False,
) -> None:
    """Recompute rewards by replaying the recorded MuJoCo states, and check the replay against the recording."""
    from dtdata.pipelines import relabel as pipeline
    from dtdata.rewards import RewardParams

    def go():
        config = pipeline.RelabelConfig(
            store, rewards=pipeline.parse_rewards(reward), params=RewardParams(horizon, base), workers=workers,
            engine=engine, address=address, strict=strict, fidelity=fidelity,
        )
        with _progress(not as_json) as progress:
            return pipeline.run(config, progress)

    result = _call(go)
    if as_json:
        _print_task_rates(result)
        return
    rows = []
    for t in result.tasks:
        if t.up_to_date:
            rows.append([t.task, ", ".join(t.rewards), "up to date", "", "", "", "", "", ""])
            continue
        rows.append([t.task, ", ".join(t.rewards), t.episodes, t.states, f"{t.states_per_s:,.0f}",
                     " ".join(f"{k} {v:.1e}" for k, v in t.max_obs_err.items()) or "-", t.diverged,
                     t.reward_mismatch_episodes, t.done_mismatch_episodes])
    out.print(_table(f"relabelled {result.store}", [
        "task", "rewards", "episodes", "states", "states/s", "max obs error", "diverged",
        "recorded reward disagrees", "recorded done disagrees"], rows))


# --- obs ----------------------------------------------------------------------------------------------------


@app.command()
def obs(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    keys: Annotated[str, typer.Option(help="low-dim (every low-dim key robomimic records), none, or KEY,...")] = "low-dim",
    cameras: Annotated[str | None, typer.Option(help="Cameras to render, e.g. agentview,robot0_eye_in_hand.")] = None,
    size: Annotated[int, typer.Option(help="Frame height and width in pixels.")] = 84,
    mode: Annotated[str, typer.Option(
        help="robomimic (dataset_states_to_obs.py's single-pass reads) or fresh (every value of its own state).")] = "robomimic",
    next_obs: Annotated[bool, typer.Option("--next-obs", help="Also write next_obs.<key> (the observation of s_{t+1}).")] = False,
    workers: Annotated[int, typer.Option(help="Worker processes, one env (and renderer) each.")] = 1,
    engine: Annotated[str, typer.Option(help=ENGINE_CHOICES)] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address for --engine ray.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Compute observations (low-dim keys, camera frames) from the recorded states by replay, as robomimic's
    dataset_states_to_obs.py does."""
    from dtdata.pipelines import obs as pipeline

    def go():
        config = pipeline.ObsConfig(store, keys=pipeline.parse_keys(keys), cameras=pipeline.parse_cameras(cameras),
                                    size=size, mode=mode, next_obs=next_obs, workers=workers, engine=engine,
                                    address=address)
        with _progress(not as_json) as progress:
            return pipeline.run(config, progress)

    result = _call(go)
    if as_json:
        _print_task_rates(result)
        return
    rows = [[t.task, t.episodes, t.states, f"{t.states_per_s:,.1f}", len(t.columns), t.renderer or "-",
             len(t.blank_frames)] for t in result.tasks]
    out.print(_table(f"observations in {result.store}", [
        "task", "episodes", "states", "states/s", "columns", "renderer", "blank frames"], rows))
    for t in result.tasks:
        for b in t.blank_frames[:10]:
            out.print(f"blank frame: {b['file']}: {b['demo']}: {b['column']} step {b['step']}")


# --- info / validate ----------------------------------------------------------------------------------------


@app.command()
def info(
    path: Annotated[Path, typer.Argument(help="A store folder or a robomimic HDF5 file.")],
    as_json: JsonOpt = False,
) -> None:
    """Summarise a store or an HDF5 file: tasks, sources, episodes, steps, columns, filter keys, rewards."""
    from dtdata.pipelines import info as pipeline

    result = _call(lambda: pipeline.run(pipeline.InfoConfig(path)))
    if as_json:
        _print_json(result.to_dict())
        return
    rows = [[s.task, s.source, ", ".join(s.files), s.episodes, s.steps, f"{s.mean_length:.1f}", _pct(s.success_rate)]
            for s in result.sources]
    out.print(_table(f"{result.kind} {result.path}", ["task", "source", "files", "episodes", "steps", "mean length",
                                                       "success"], rows))
    out.print(_table("columns", ["column", "dataset", "dtype", "shape"],
                     [[c, d.dataset, d.dtype, list(d.shape)] for c, d in result.columns.items()]))
    if result.filter_keys:
        out.print(_table("filter keys", ["name", "episodes"], [[k, v] for k, v in result.filter_keys.items()]))
    rewards = [[t, name, json.dumps(p)] for t, r in result.rewards.items() for name, p in r.items()]
    out.print(_table("rewards", ["task", "reward", "definition"], rewards) if rewards else "rewards: as recorded only")
    if result.selections:
        out.print(_table("selections", ["name", "episodes", "steps", "definition"], [
            [k, v.episodes, v.steps, v.definition + (f" (stale: {result.stale[k]})" if k in result.stale else "")]
            for k, v in result.selections.items()
        ]))


@app.command()
def validate(
    path: Annotated[Path, typer.Argument(help="A store folder or a robomimic HDF5 file.")],
    as_json: JsonOpt = False,
) -> None:
    """Check layout and values (shapes, lengths, dtypes, NaN/inf, action range, masks); list every problem."""
    from dtdata.pipelines import validate as pipeline

    result = _call(lambda: pipeline.run(pipeline.ValidateConfig(path)))
    if as_json:
        _print_json({"path": str(path), "ok": result.ok, "episodes": result.episodes,
                     "problems": [p.__dict__ for p in result.problems]})
    else:
        for p in result.problems:
            sys.stderr.write(f"problem: {p}\n")
        out.print(f"{result.kind} {path}: {result.episodes} episodes, {len(result.problems)} problems")
    if not result.ok:
        raise typer.Exit(1)


# --- quality / select ---------------------------------------------------------------------------------------


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:,.2f}"


@app.command()
def quality(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    reward: Annotated[list[str] | None, typer.Option(
        "--reward", help="Reward to rank by, repeatable: a relabelled one (dense, sparse, semi-sparse) or `recorded` "
        "(the recorded reward column). Default (or all): every relabelled reward.")] = None,
    task: Annotated[str | None, typer.Option(help="Only this task (default: every task).")] = None,
    score: Annotated[list[str] | None, typer.Option(
        "--score", help="Quality score to compute as quality.<name>, repeatable: length, return-rate, "
        "time-to-success, idle, jerk, path-efficiency, gripper-chatter, bc-loglik; all (every one); default: every "
        "one the store's columns allow but the learned bc-loglik.")] = None,
    against: Annotated[str | None, typer.Option(
        help="Judge every score against an ordering: masks (or sources) best first, e.g. better,okay,worse, or "
        "one numeric episodes column: Spearman ρ and AUROC, beside the length-only baseline.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Rank episodes: return, success, success_step and percentile per episode into episodes.parquet; a table per
    source and the rank correlations that show whether a reward ranks PH above MH above MG; quality scores."""
    from dtdata.pipelines import quality as pipeline
    from dtdata.quality import store as quality_store

    result = _call(lambda: pipeline.run(pipeline.QualityConfig(
        store, rewards=tuple(reward or ()), task=task, scores=tuple(score or ("auto",)),
        against=quality_store.parse_against(against))))
    if as_json:
        _print_json(result.to_dict())
        return
    _print_quality(result)


def _print_quality(result: Any) -> None:
    cols = ["source", "episodes", "success", "mean length", "return p10", "return p50", "return p90", "mean pct"]
    for t, rewards in result.rewards.items():
        for r in rewards:
            rows = [[s.source, s.episodes, _pct(s.success_rate), f"{s.mean_length:.1f}", _num(s.return_p10),
                     _num(s.return_p50), _num(s.return_p90), f"{s.mean_percentile:.0f}"]
                    for s in result.sources if s.task == t and s.reward == r]
            out.print(_table(f"{t}: {r} return by source", cols, rows))
    out.print(_table("Spearman ρ of the return with success, with -length among successes, with the tier "
                     "(ph > mh > mg)", ["task", "reward", "episodes", "successes", "ρ success", "ρ -length",
                                        "ρ tier"],
                     [[k.task, k.reward, k.episodes, k.successes, _num(k.rho_success), _num(k.rho_speed),
                       _num(k.rho_tier)] for k in result.rankings]))
    for a in result.against:
        levels = ", ".join(f"{k} {v}" for k, v in a.levels.items()) or "a column"
        rows = [[j.score, j.episodes, _num(j.rho), _num(j.auroc),
                 "baseline" if j.score == "length" else {True: "yes", False: "no", None: "-"}[j.beats_baseline]]
                for j in a.scores]
        out.print(_table(f"{a.task}: scores against {a.ordering} ({levels}); higher score = better",
                         ["score", "episodes", "ρ", "AUROC", "beats length"], rows))


@app.command(name="returns")
def returns_(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    reward: Annotated[list[str] | None, typer.Option(
        "--reward", help="Relabelled reward, repeatable (default: every relabelled reward).")] = None,
    gamma: Annotated[float, typer.Option(help="Discount γ in [0, 1].")] = 0.99,
    n: Annotated[int, typer.Option("--n", help="Steps of the n-step return (DQfD: 10).")] = 10,
    task: Annotated[str | None, typer.Option(help="Only this task (default: every task).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Discounted return-to-go and n-step returns (with bootstrap step and discount γ^n, 0 where the episode ends
    first) of relabelled rewards, as steps columns for Q-learners."""
    from dtdata.pipelines import returns as pipeline
    from dtdata.returns import ReturnParams

    result = _call(lambda: pipeline.run(pipeline.ReturnsConfig(store, rewards=tuple(reward or ()),
                                                               params=ReturnParams(gamma, n), task=task)))
    if as_json:
        _print_json(result.to_dict())
        return
    rows = [[t.task, t.reward, t.gamma, t.n, "up to date" if t.up_to_date else "computed", t.episodes, t.steps,
             _num(t.mean_discounted_start), _pct(t.bootstrapped)] for t in result.tasks]
    out.print(_table(f"returns in {result.store}", ["task", "reward", "γ", "n", "status", "episodes", "steps",
                                                   "mean G_0", "bootstrapped"], rows))


@app.command(name="select")
def select_episodes(
    store: Annotated[Path, typer.Argument(help="Store folder.")],
    top: Annotated[str | None, typer.Option(
        help="Share to keep: 10%, 0.1 or 10 (= 10%). Taken among the episodes that pass --where, --sources and "
        "--mask, per task.")] = None,
    by: Annotated[str, typer.Option(
        help="trajectories: the max(1, floor(X·n)) best episodes; steps (the DT paper's %BC): best whole episodes "
        "while their steps stay within X of the candidates' steps. Ties by lower episode id.")] = "trajectories",
    reward: Annotated[str, typer.Option(help="Return to rank by: dense, sparse, semi-sparse or recorded.")] = "semi-sparse",
    name: Annotated[str | None, typer.Option(
        help="Filter key to store the selection under (default from --top: top10, top10-steps).")] = None,
    where: Annotated[str | None, typer.Option(
        help="Condition over episode columns, e.g. 'source == \"mh\" and success', '\"better\" in filter_keys', "
        "'percentile.dense >= 50'.")] = None,
    sources: Annotated[str | None, typer.Option(help="Only these sources, comma-separated: ph,mh.")] = None,
    mask: Annotated[list[str] | None, typer.Option(
        "--mask", help="Filter key the episodes must carry (a robomimic mask such as better, or a selection); "
        "repeatable.")] = None,
    task: Annotated[str | None, typer.Option(help="Only this task (default: every task).")] = None,
    by_score: Annotated[str | None, typer.Option(
        help="Rank --top by this quality score (quality.<name>, computed first if missing) instead of the "
        "return, e.g. path-efficiency or bc-loglik.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Select episodes (%BC's top X% by return or a quality score, and/or filters) and store them as a named
    filter key."""
    from dtdata.pipelines import select as pipeline
    from dtdata.quality import episodes as lib

    src = None if sources is None else tuple(s.strip() for s in sources.split(",") if s.strip())
    result = _call(lambda: pipeline.run(pipeline.SelectConfig(
        store, top=None if top is None else lib.parse_top(top), by=by, reward=reward, name=name, where=where,
        sources=src, masks=tuple(mask or ()), task=task, score=by_score,
    )))
    if as_json:
        _print_json(result.to_dict())
        return
    rows = [[t.task, t.candidates, t.episodes, t.steps, ", ".join(f"{k} {v}" for k, v in t.by_source.items()),
             _num(t.min_return), _num(t.max_return)] for t in result.tasks]
    out.print(_table(f"selection {result.name}: {result.definition}",
                     ["task", "candidates", "episodes", "steps", "by source", "min " + (by_score or "return"),
                      "max " + (by_score or "return")], rows))


# --- train / evaluate / compare -----------------------------------------------------------------------------


@contextlib.contextmanager
def _progress(enabled: bool = True) -> Iterator[Callable[..., None]]:
    """Rich progress bars keyed by description, with counts, ETA and an optional note after each bar (the
    training loss); the callback is (description, done, total[, note])."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    if not enabled or not err.is_terminal:
        yield lambda desc, done, total, note="": None
        return
    bars: dict[str, Any] = {}
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=False,
    ) as prog:

        def update(desc: str, done: int, total: int, note: str = "") -> None:
            if desc not in bars:
                bars[desc] = prog.add_task(desc, total=total, note=note)
            prog.update(bars[desc], completed=done, total=total, note=note)

        yield update


def _results_table(title: str, rows: list[Any]) -> Table:
    cols = ["run", "model", "data", "episodes", "success", "95% CI", "return"]
    body = []
    for r in rows:
        model = f"{r.model} K={r.context} {r.head}" if r.model == "dt" else f"{r.model} {r.head}"
        ci = "-" if r.success_ci95 is None else f"{100 * r.success_ci95[0]:.0f}–{100 * r.success_ci95[1]:.0f}%"
        digits = 1 if r.return_mean is not None and abs(r.return_mean) < 100 else 0
        ret = "-" if r.return_mean is None else f"{r.return_mean:.{digits}f} ± {r.return_std:.{digits}f}"
        success = "-" if r.success_rate is None else f"{_pct(r.success_rate)} ({r.successes}/{r.eval_episodes})"
        body.append([r.run, model, r.data, r.episodes, success, ci, ret])
    return _table(title, cols, body)


def _split_list(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(s.strip() for s in text.split(",") if s.strip())


@app.command()
def train(
    inputs: Annotated[list[Path], typer.Argument(help="A store folder, or robomimic HDF5 files (one-shot pipeline).")],
    out_dir: Annotated[Path, typer.Option("--out", help="Run folder: run.json, checkpoint.pt, metrics, eval.")],
    model: Annotated[str, typer.Option(help="dt, bc (naive BC: state only, K=1) or bc-action.")] = "dt",
    context: Annotated[int | None, typer.Option(help="Steps per window K (DT default 20; BC uses 1).")] = None,
    head: Annotated[str, typer.Option(help="gmm, gaussian or deterministic.")] = "gmm",
    tokens: Annotated[str, typer.Option(help="stacked (one token per step) or interleaved (R, s, a tokens).")] = "stacked",
    size: Annotated[str, typer.Option(help="small or large.")] = "small",
    prev_action: Annotated[bool | None, typer.Option(
        "--prev-action/--no-prev-action",
        help="DT: the previous action among the inputs (default no; yes is the seed's layout).")] = None,
    reward: Annotated[str, typer.Option(help="The relabelled reward the returns-to-go sum: dense, sparse, semi-sparse.")] = "semi-sparse",
    select: Annotated[str | None, typer.Option(help="Train on a selection or filter key (%BC: a `dtdata select` name).")] = None,
    top: Annotated[str | None, typer.Option(help="Select the top X% by return first (e.g. 10%) and train on it.")] = None,
    by: Annotated[str, typer.Option(help="--top counts trajectories or steps.")] = "trajectories",
    score: Annotated[str | None, typer.Option(help="--top ranks by this quality score instead of the return "
                                              "(e.g. path-efficiency; see `dtdata quality --score`).")] = None,
    sources: Annotated[str | None, typer.Option(help="Comma-separated sources to train on (ph,mh,mg).")] = None,
    task: Annotated[str | None, typer.Option(help="Task, when the store has several.")] = None,
    store: Annotated[Path | None, typer.Option(help="Store for HDF5 inputs (default RUN_DIR/store); reused if there.")] = None,
    obs_keys: Annotated[str | None, typer.Option(help="Comma-separated obs keys forming the state (default robomimic low-dim).")] = None,
    steps: Annotated[int | None, typer.Option(help="Gradient steps (default 3000, unless --epochs).")] = None,
    epochs: Annotated[float | None, typer.Option(
        help="Training length in passes over the training data: ceil(E x its steps / batch size) gradient steps.")] = None,
    min_steps: Annotated[int, typer.Option(help="With --epochs: at least this many gradient steps.")] = 1,
    max_steps: Annotated[int | None, typer.Option(help="With --epochs: at most this many gradient steps.")] = None,
    batch_size: Annotated[int, typer.Option(help="Windows per batch.")] = 64,
    lr: Annotated[float, typer.Option(help="AdamW learning rate (after a 100-step linear warm-up).")] = 5e-4,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    device: Annotated[str, typer.Option(help="auto (CUDA when present), cpu, cuda, cuda:1, ...")] = "auto",
    eval_episodes: Annotated[int, typer.Option(help="Evaluation episodes after training (0: none).")] = 50,
    eval_seed: Annotated[int, typer.Option(help="First env seed of the evaluation (episode i: seed + i).")] = 0,
    horizon: Annotated[int | None, typer.Option("--eval-horizon", "--horizon", help=(
        "Steps per evaluation episode (default: the sources', PH 400, MH 500, MG 400; --horizon is the older "
        "spelling)."))] = None,
    workers: Annotated[int, typer.Option(help="Worker processes for relabelling and evaluation.")] = 1,
    mix: Annotated[str | None, typer.Option(help=(
        "Draw every batch from several sources at fixed ratios, e.g. demos:0.75,RUN_DIR/rollouts:0.25. A source is "
        "demos (the episodes the other options choose), a source or filter key of the store, or a store or run "
        "folder (its rollouts), optionally PATH#MASK."))] = None,
    priority: Annotated[str | None, typer.Option(help=(
        "Draw windows by an episodes or steps column (PER: p^alpha), e.g. percentile.semi_sparse."))] = None,
    alpha: Annotated[float, typer.Option(help="PER exponent alpha of --priority (DT's loss is not reweighted).")] = 0.6,
    prompt: Annotated[int, typer.Option(help=(
        "DT: prepend a K-step segment of another demonstration to every window (Prompt-DT); 0: none."))] = 0,
    prompt_from: Annotated[str | None, typer.Option(help=(
        "Demonstrations the prompts come from, named as a --mix source (e.g. ph); default: the training data."))] = None,
    as_json: JsonOpt = False,
) -> None:
    """Train DT or a BC baseline; given HDF5 files, convert, relabel, rank, train and evaluate in one go."""
    digest.start_all(inputs)  # a store folder is skipped; see convert
    from dtdata.pipelines import compare as compare_pipeline
    from dtdata.pipelines import train as pipeline
    from dtdata.pipelines.train.mixing_data import parse_mix
    from dtdata.quality.episodes import parse_top

    def go():
        from dtdata.schemas import DEFAULT_OBS_KEYS

        config = pipeline.TrainPipelineConfig(
            inputs=tuple(inputs), out=out_dir, model=model, context=context, head=head, tokens=tokens, size=size,
            prev_action=prev_action, reward=reward, select=select, top=None if top is None else parse_top(top),
            top_by=by, score=score, sources=_split_list(sources), task=task, store=store, obs_keys=_split_list(obs_keys) or DEFAULT_OBS_KEYS,
            steps=steps, epochs=epochs, min_steps=min_steps, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, device=device,
            eval_episodes=eval_episodes, eval_seed=eval_seed, eval_horizon=horizon, workers=workers,
            mix=None if mix is None else tuple(parse_mix(mix)), priority=priority, alpha=alpha,
            prompt=prompt, prompt_from=prompt_from,
        )
        with _progress(not as_json) as progress:
            return pipeline.run(config, progress)

    result = _call(go)

    if not world_from_env().is_main:  # under torchrun, rank 0 reports
        return
    if as_json:
        _print_json(result.to_dict())
        return
    out.print(_table(f"stages of {result.run_dir}", ["stage", "status", "seconds", "detail"],
                     [[s.stage, s.status, f"{s.seconds:.1f}", s.detail] for s in result.stages]))
    out.print(_results_table("result", [_call(lambda: compare_pipeline.run_row(result.run_dir))]))


@app.command()
def evaluate(
    run_dir: Annotated[Path, typer.Argument(help="A run folder made by `dtdata train`.")],
    episodes: Annotated[int, typer.Option(help="Seeded episodes (seeds SEED..SEED+N-1).")] = 50,
    target_return: Annotated[str, typer.Option(help="p95 (of the training returns), p10, p25, p50, p90, max, mean, or a number.")] = "p95",
    workers: Annotated[int, typer.Option(help="Worker processes; each steps its envs together.")] = 1,
    horizon: Annotated[int | None, typer.Option("--eval-horizon", "--horizon", help=(
        "Steps per episode (default: the training sources', PH 400, MH 500, MG 400; --horizon is the older "
        "spelling)."))] = None,
    seed: Annotated[int, typer.Option(help="First env seed.")] = 0,
    record: Annotated[bool, typer.Option(help="Record the rollouts as a store in RUN_DIR/rollouts.")] = True,
    engine: Annotated[str, typer.Option(help=f"Where the rollouts are played: {ENGINE_CHOICES}")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address for --engine ray (default: RAY_ADDRESS, else a local Ray).")] = None,
    prompt_from: Annotated[str | None, typer.Option(help=(
        "A prompted policy's demonstrations to prompt from (a source such as ph or mg, a filter key, a store "
        "folder[#MASK]); default: those it was trained with. Each episode's prompt is drawn by its seed."))] = None,
    as_json: JsonOpt = False,
) -> None:
    """Play the run's policy in robosuite: success rate with a 95% Wilson interval, returns, recorded rollouts."""
    from dtdata.pipelines import compare as compare_pipeline
    from dtdata.pipelines import evaluate as pipeline

    def go():
        config = pipeline.EvaluateConfig(run_dir, episodes=episodes, target_return=target_return, workers=workers,
                                         horizon=horizon, seed=seed, record=record, engine=engine, address=address,
                                         prompt_from=prompt_from)
        with _progress(not as_json) as progress:
            return pipeline.run(config, progress)

    result = _call(go)
    if as_json:
        _print_json(result.to_dict())
        return
    out.print(_results_table(f"evaluated {run_dir} (horizon {result.horizon}, target return "
                             f"{result.target_return:.1f}, {result.seconds:.0f} s)",
                             [_call(lambda: compare_pipeline.run_row(run_dir))]))
    if result.rollouts is not None:
        out.print(f"rollouts: {result.rollouts}")


@app.command()
def compare(
    runs: Annotated[list[Path], typer.Argument(help="Run folders made by `dtdata train`.")],
    as_json: JsonOpt = False,
) -> None:
    """The results of several runs side by side: data, model, success rate with interval, return. Runs that
    differ only in their training seed are grouped: each seed's success, the mean and a 95% interval over seeds
    and episodes (hierarchical bootstrap); two groups are tested against each other (Welch's t-test)."""
    from dtdata.pipelines import compare as pipeline

    result = _call(lambda: pipeline.run(pipeline.CompareConfig(tuple(runs))))
    if as_json:
        _print_json(result.to_dict())
        return
    out.print(_results_table("runs", result.rows))
    if any(len(g.runs) > 1 for g in result.groups) or result.verdict is not None:
        rows = [[g.name, len(g.runs), " ".join(_pct(r) for r in g.summary.success_rates), _pct(g.summary.success_mean),
                 f"{100 * g.summary.success_ci95[0]:.0f}–{100 * g.summary.success_ci95[1]:.0f}%",
                 f"{g.summary.return_mean:.0f}"] for g in result.groups]
        out.print(_table("learners (runs that differ only in their seed)",
                         ["group", "seeds", "success per seed", "mean", "95% CI (seeds and episodes)", "return"], rows))
    if result.verdict is not None:
        a, b = result.groups[0].name, result.groups[1].name
        p = "" if result.verdict.p is None else f", p = {result.verdict.p:.3g}"
        out.print(f"{a} against {b}: {result.verdict.verdict} ({result.verdict.test}{p})")


# --- inspect ------------------------------------------------------------------------------------------------


@app.command()
def inspect(
    path: Annotated[Path, typer.Argument(help="A store folder, or a run folder made by `dtdata train`.")],
    episode: Annotated[list[int] | None, typer.Option(
        "--episode", help="Episode id to show, repeatable (all named are shown).")] = None,
    where: Annotated[str | None, typer.Option(
        help="Condition over episode columns, e.g. 'source == \"mg\" and not success', 'percentile.dense >= 90'.")] = None,
    max_episodes: Annotated[int, typer.Option(
        help="Most episodes shown without --episode: spread over the percentiles within each source.")] = 20,
    task: Annotated[str | None, typer.Option(help="Task, when the store has several.")] = None,
    color_by: Annotated[str | None, typer.Option(
        help="Reward whose percentile colours the episodes red → green (default: semi-sparse when ranked).")] = None,
    render: Annotated[bool, typer.Option(
        help="Scene images replayed from the recorded states (CPU: ~50 ms a frame, ~1 s an episode to load).")] = False,
    render_every: Annotated[int, typer.Option(help="Render every K-th step.")] = 1,
    image_size: Annotated[int, typer.Option(help="Rendered image width and height, pixels.")] = 128,
    camera: Annotated[str, typer.Option(help="robosuite camera to render.")] = "agentview",
    cameras: Annotated[str | None, typer.Option(
        help="Recorded camera observations to show, comma-separated (e.g. agentview,robot0_eye_in_hand), "
             "or 'none' (default: every <camera>_image in the store).")] = None,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of the recorded frames in the recording.")] = 90,
    save: Annotated[Path | None, typer.Option(
        help="Write the recording to this .rrd file (default where no display exists: PATH/inspect.rrd).")] = None,
    serve: Annotated[bool, typer.Option("--serve", help="Serve the web viewer on --port and wait.")] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="Spawn the native rerun viewer.")] = False,
    port: Annotated[int, typer.Option(help="Web viewer port for --serve.")] = 9090,
    as_json: JsonOpt = False,
) -> None:
    """Show episodes side by side in rerun (rewards, returns-to-go, actions, paths, camera frames, renders), or a
    run's curves."""
    from dtdata.pipelines import inspect as pipeline

    def go():
        config = pipeline.InspectConfig(
            path, episodes=tuple(episode or ()), where=where, max_episodes=max_episodes, task=task,
            color_by=color_by, render=render, render_every=render_every, image_size=image_size, camera=camera,
            cameras=pipeline.parse_cameras(cameras), jpeg_quality=jpeg_quality, save=save, serve=serve,
            spawn=spawn, port=port,
        )
        with _progress(not as_json) as progress:
            return pipeline.run(config, progress)

    result = _call(go)
    if result.note:
        sys.stderr.write(f"note: {result.note}\n")
    if as_json:
        _print_json(result.to_dict())
    else:
        rendered = f", {result.frames} frames rendered in {result.render_seconds:.1f} s" if result.frames else ""
        if result.camera_frames:
            rendered += (f", {result.camera_frames} recorded frames of {', '.join(result.cameras)} "
                         f"({result.camera_bytes / 1e6:.1f} MB as JPEG) in {result.camera_seconds:.1f} s")
        opened = {"save": f"wrote {result.target}; open it with `rerun {result.target}`",
                  "spawn": f"sent to the {result.target}", "serve": f"serving at {result.target} (Ctrl-C stops)"}
        for line in (f"{result.chosen}; {result.entities} entities, {result.steps} steps logged in "
                     f"{result.log_seconds:.2f} s{rendered}", opened[result.sink]):
            out.print(line, soft_wrap=True, markup=False, highlight=False)  # paths and commands stay copyable
    if result.sink == "serve":
        serve_until_interrupted()


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
