"""Sending EpisodeViews, frames (rendered, or recorded and encoded) and training curves to a rerun recording,
a column at a time.

Per entity: its style (colour, name, radius) once as static data, then every step in one `send_columns` call
on the `step` timeline. Nothing here is called per step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from dtdata.viz import episodes as V

LINE_WIDTH = 1.5
PATH_RADIUS = 0.002  # metres: the workspace is ~0.3 m across
POINT_RADIUS = 0.008
TRAIN_TIMELINE = "train_step"


def _shade(color: tuple[int, int, int], factor: float) -> tuple[int, int, int]:
    """Darker (< 1) or towards white (> 1)."""
    c = np.asarray(color, dtype=np.float64)
    out = c * factor if factor <= 1 else c + (255 - c) * (factor - 1)
    return tuple(int(round(v)) for v in np.clip(out, 0, 255))  # type: ignore[return-value]


#: above this many episodes, the 3D markers carry no labels (they would cover the paths); hovering names them
LABELLED_EPISODES = 10


def log_episode(rec: Any, view: V.EpisodeView, *, label: bool = True) -> int:
    """Every series, both paths and the current-step markers of one episode; returns the entities written."""
    import rerun as rr

    index = [rr.TimeColumn(V.TIMELINE, sequence=view.steps)]
    n = 0
    for signal, values in view.series.items():
        path = V.series_path(signal, view.key)
        rec.log(path, _series_style(signal, view), static=True)
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
        n += 1
    for name, positions in view.paths.items():
        color = view.color if name == "eef" else _shade(view.color, 0.6)
        rec.log(V.world_path(view.key, f"{name}_path"),
                rr.LineStrips3D([positions], colors=[color], radii=[PATH_RADIUS]), static=True)
        marker = V.world_path(view.key, name)
        labels = [view.key] if label and name == "eef" else None  # one label an episode: its end effector
        rec.log(marker, rr.Points3D.from_fields(colors=[color], radii=[POINT_RADIUS], labels=labels), static=True)
        rec.send_columns(marker, indexes=index, columns=rr.Points3D.columns(positions=positions))
        n += 2
    rec.log(V.meta_path(view.key), rr.TextDocument(episode_markdown(view), media_type=rr.MediaType.MARKDOWN),
            static=True)
    return n + 1


def _series_style(signal: str, view: V.EpisodeView) -> Any:
    import rerun as rr

    if signal == V.RTG_TARGET:
        return rr.SeriesLines(colors=[_shade(view.color, 1.5), view.color], widths=[LINE_WIDTH, 2 * LINE_WIDTH],
                              names=[f"{view.label} target", f"{view.label} achieved"])
    return rr.SeriesLines(colors=[view.color], widths=[LINE_WIDTH], names=[view.label])


def log_episodes(rec: Any, views: Sequence[V.EpisodeView], *, title: str, notes: Sequence[str]) -> int:
    """All episodes plus the summary document; returns the entities written."""
    import rerun as rr

    n = sum(log_episode(rec, v, label=len(views) <= LABELLED_EPISODES) for v in views)
    rec.log(V.meta_path("summary"), rr.TextDocument(summary_markdown(views, title, notes),
                                                    media_type=rr.MediaType.MARKDOWN), static=True)
    return n + 1


def log_frames(rec: Any, key: str, steps: np.ndarray, frames: np.ndarray) -> None:
    """Scene frames [F, H, W, 3] uint8 of one episode at `steps` [F]."""
    import rerun as rr

    path = V.camera_path(key)
    _, h, w, _ = frames.shape
    fmt = rr.components.ImageFormat(width=w, height=h, color_model="RGB", channel_datatype="U8")
    rec.log(path, rr.Image.from_fields(format=fmt), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(V.TIMELINE, sequence=np.asarray(steps, np.int64))],
                     columns=rr.Image.columns(buffer=np.ascontiguousarray(frames).reshape(len(frames), -1)))


def log_camera_tile(rec: Any, camera: str, view: V.EpisodeView, corner: np.ndarray, size: tuple[int, int],
                    media_type: str) -> None:
    """Where one episode's recorded frames of `camera` sit in the camera's view: a tile at `corner` (x, y
    pixels) of `size` (height, width), outlined in the episode's colour. The label shows on hover: drawn, rerun
    0.23 places one label of the grid over the tiles and hides the others."""
    import rerun as rr

    h, w = size
    path = V.obs_frame_path(camera, view.key)
    rec.log(path, rr.EncodedImage.from_fields(media_type=media_type),
            rr.Transform3D(translation=[float(corner[0]), float(corner[1]), 0.0]), static=True)
    rec.log(V.obs_label_path(camera, view.key),
            rr.Boxes2D(mins=[0, 0], sizes=[w, h], labels=[view.label], colors=[view.color], show_labels=False),
            static=True)


def log_encoded_frames(rec: Any, path: str, steps: np.ndarray, blobs: Sequence[bytes]) -> None:
    """Encoded frames (one blob each, [F]) of one entity at `steps` [F]."""
    import rerun as rr

    rec.send_columns(path, indexes=[rr.TimeColumn(V.TIMELINE, sequence=np.asarray(steps, np.int64))],
                     columns=rr.EncodedImage.columns(blob=list(blobs)))


def log_training(rec: Any, metrics: dict[str, np.ndarray], text: str) -> list[str]:
    """Training curves (`step` plus loss, lr, ... [T]) under /train, on `step` and `train_step` both.

    They go on `step` too, so that they show without switching timelines; `train_step` names what they are.
    Columns with a value on only some steps (the evaluation, on the last one) are left to the text.
    """
    import rerun as rr

    steps = np.asarray(metrics["step"], dtype=np.int64)
    index = [rr.TimeColumn(V.TIMELINE, sequence=steps), rr.TimeColumn(TRAIN_TIMELINE, sequence=steps)]
    names = []
    for name, values in metrics.items():
        values = np.asarray(values, dtype=np.float64)
        if name == "step" or not np.isfinite(values).all():
            continue
        path = f"{V.TRAIN}/{V.signal_name(name)}"
        rec.log(path, rr.SeriesLines(names=[name], widths=[LINE_WIDTH]), static=True)
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
        names.append(path)
    rec.log(V.meta_path("run"), rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    return names


# --- text -----------------------------------------------------------------------------------------------------


def fmt(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ", ".join(map(str, value)) or "–"
    return str(value)


def episode_markdown(view: V.EpisodeView) -> str:
    lines = [f"## {view.label}", "", "| | |", "|---|---|", f"| episode | {view.episode} |"]
    lines += [f"| {k} | {fmt(v)} |" for k, v in view.meta.items() if k != "ep_meta"]
    lines.append(f"| colour | rgb{view.color} |")
    if "ep_meta" in view.meta:
        lines += ["", "ep_meta:", "", "```", fmt(view.meta["ep_meta"]), "```"]
    return "\n".join(lines) + "\n"


def summary_markdown(views: Sequence[V.EpisodeView], title: str, notes: Sequence[str]) -> str:
    ret_cols = sorted({k for v in views for k in v.meta if k.startswith(("return.", "percentile."))})
    head = ["episode", "source", "demo", "length", "success_step", *ret_cols, "filter_keys"]
    lines = [f"## {title}", ""] + [line for note in notes for line in (note, "")]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in views:
        cells = [str(v.episode)] + [fmt(v.meta.get(k)) for k in head[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
