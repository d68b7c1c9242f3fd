"""The viewer layout: every selected episode overlaid in one 3D view and in one time-series view per signal.

    ┌──────────────────────────┬─────────────────────────────────────────────┐
    │ 3D: eef + object paths   │ [training: loss | lr]          (RUN_DIR)    │
    ├──────────────────────────┤ grid: reward/<kind> · rtg/<kind> · success  │
    │ [camera per episode]     │       · action dx..gripper · gripper        │
    ├──────────────────────────┤       · [target vs achieved rtg] (RUN_DIR)  │
    │ [recorded: one view per  │                                             │
    │  camera, episodes tiled] │                                             │
    ├──────────────────────────┤                                             │
    │ tabs: summary · ep docs  │                                             │
    └──────────────────────────┴─────────────────────────────────────────────┘
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from dtdata import schemas as S
from dtdata.viz import episodes as V

GRID_COLUMNS = 4
LEGEND_EPISODES = 10  # the first time-series view shows a legend up to this many episodes


def signal_title(signal: str) -> str:
    head, _, tail = signal.partition("/")
    if head == "reward":
        return f"reward.{tail}" if tail != S.RECORDED else "reward (recorded)"
    if head == "rtg":
        return f"return-to-go ({tail})"
    if head == "action":
        return f"action {tail}"
    if head == "gripper":
        return "gripper opening (m)"
    if head == V.RTG_TARGET:
        return "target (light) vs achieved return-to-go"
    return signal


def build(views: Sequence[V.EpisodeView], signals: Sequence[str], *, render: bool = False,
          cameras: Sequence[str] = (), training: Sequence[str] = (), run_doc: bool = False) -> Any:
    """The blueprint for these episodes; `cameras` names the recorded cameras (one view each, episodes tiled),
    `training` lists /train entities to plot, `run_doc` adds /meta/run."""
    import rerun.blueprint as rrb

    legend = len(views) <= LEGEND_EPISODES  # a longer legend covers the plot; the summary tab lists them all
    series = [
        rrb.TimeSeriesView(origin=f"{V.SERIES}/{s}", name=signal_title(s),
                           plot_legend=rrb.PlotLegend(visible=legend and i == 0))
        for i, s in enumerate(signals)
    ]
    right: list[Any] = [rrb.Grid(*series, grid_columns=GRID_COLUMNS, name="signals")]
    shares = [3.0]
    if training:
        curves = [rrb.TimeSeriesView(origin=path, name=path.rsplit("/", 1)[-1]) for path in training]
        right.insert(0, rrb.Horizontal(*curves, name="training"))
        shares.insert(0, 1.0)
    left: list[Any] = [rrb.Spatial3DView(origin=V.WORLD, name="paths: end effector (bright), object (dark)")]
    left_shares = [3.0]
    if render:
        cams = [rrb.Spatial2DView(origin=V.camera_path(v.key), name=v.label) for v in views]
        left.append(rrb.Grid(*cams, name="scene"))
        left_shares.append(3.0)
    if cameras:
        # no visual_bounds: the view fits its tiles, and rerun 0.23's Range1D needs numpy >= 2
        recorded = [rrb.Spatial2DView(origin=V.obs_camera_path(name), name=f"{name} (recorded)")
                    for name in cameras]
        left.append(rrb.Horizontal(*recorded, name="recorded cameras"))
        left_shares.append(3.0)
    docs = [rrb.TextDocumentView(origin=V.meta_path("run"), name="run")] if run_doc else []
    docs.append(rrb.TextDocumentView(origin=V.meta_path("summary"), name="episodes"))
    docs += [rrb.TextDocumentView(origin=V.meta_path(v.key), name=v.key) for v in views]
    left.append(rrb.Tabs(*docs, name="metadata"))
    left_shares.append(2.0)
    layout = rrb.Horizontal(
        rrb.Vertical(*left, row_shares=left_shares),
        rrb.Vertical(*right, row_shares=shares) if len(right) > 1 else right[0],
        column_shares=[2.0, 3.0],
    )
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))
