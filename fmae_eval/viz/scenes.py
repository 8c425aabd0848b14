"""Figures of scenes: one scenario with every run's forecast (`fmae viz scenario`), and a contact
sheet of several (`fmae viz worst`, the report's gallery)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from fmae_eval.viz.data import Scene
from fmae_eval.viz.draw import draw_scene, forecast_label
from fmae_eval.viz.output import new_figure, styled

if TYPE_CHECKING:
    from matplotlib.figure import Figure

SHEET_COLUMNS = 4
PANEL_IN = 3.2  # a contact sheet's panel, inches
MODES_NOTE = ("modes translucent, opacity by probability; the most probable mode thickest, its end a white-rimmed "
              "dot;\nthe ground truth drawn above the forecasts")
WORLDS_NOTE = ("one colour per joint world, drawn across every scored track, opacity by probability;\nthe best "
               "world (lowest average FDE) thickest, its ends white-rimmed dots;\nthe ground truth drawn above the "
               "forecasts")
JOINT_COLUMNS = 2  # panels per row of a multi-agent scene: one run each
LEGEND_LINE_IN = 0.14  # one line of a 7 pt legend, inches


def scene_title(scene: Scene) -> str:
    """The figure title: scenario id, then city, source and split."""
    return f"scenario {scene.scenario_id}\n{scene.city} · source {scene.source} · split {scene.split}"


def scenario_figure(scene: Scene, runs: Sequence[str] | None = None, size_in: float = 7.0,
                    colors: Mapping[str, str] | None = None) -> "Figure":
    """The scene with each run's modes, a legend (run, minFDE6, minADE6) below it, title and scale bar;
    `colors` each run's (`fmae_eval.viz.colors.run_colors`; default: the palette in `runs` order).

    A multi-agent scene (its task joint) draws each run in a panel of its own, titled with the run and its
    AvgMinFDE6 / AvgMinADE6 there, its joint worlds one colour each with their probabilities in the
    panel's legend and the best world marked."""
    if scene.task.joint:
        return _joint_figure(scene, size_in)
    with styled():
        fig = new_figure(size_in, size_in + 0.5 + 0.2 * (len(scene.forecasts) + 3))
        ax = fig.add_subplot()
        handles = draw_scene(ax, scene, runs=list(runs) if runs is not None else None, colors=colors)
        fig.suptitle(scene_title(scene), x=0.02, ha="left", fontsize=10, linespacing=1.5)
        notes = MODES_NOTE
        fig.legend(handles=handles, loc="outside lower left", frameon=False, title=notes,
                   title_fontproperties={"size": 7, "style": "italic"}, alignment="left")
    return fig


def _joint_figure(scene: Scene, size_in: float) -> "Figure":
    """One panel per run of a multi-agent scene (one panel without a forecast), each a subfigure with its
    own legend below it: the tracks, the ground truth and each joint world, the most probable first."""
    parts = [dataclasses.replace(scene, forecasts=(f,)) for f in scene.forecasts] or [scene]
    columns = min(JOINT_COLUMNS, len(parts))
    rows = math.ceil(len(parts) / columns)
    most_worlds = max((len(f.probability) for f in scene.forecasts), default=0)
    panel_h = size_in + 0.3 + LEGEND_LINE_IN * (most_worlds + 3 + WORLDS_NOTE.count("\n") + 1)
    with styled():
        fig = new_figure(size_in * columns, panel_h * rows + 0.6)
        fig.suptitle(scene_title(scene), x=0.02, ha="left", fontsize=10, linespacing=1.5)
        panels = fig.subfigures(rows, columns, squeeze=False)
        for panel, part in zip(panels.flat, parts):
            ax = panel.add_subplot()
            handles = draw_scene(ax, part)
            ax.set_anchor("N")  # panels with shorter legends stay level with the others
            if part.forecasts:
                ax.set_title(forecast_label(part.forecasts[0], part.task), loc="left", fontsize=8.5)
            panel.legend(handles=handles, loc="outside lower left", frameon=False, fontsize=7, title=WORLDS_NOTE,
                         title_fontproperties={"size": 6.5, "style": "italic"}, alignment="left")
    return fig


def scene_panel(scene: Scene, runs: Sequence[str] | None = None, size_in: float = 4.0,
                colors: Mapping[str, str] | None = None, run_worlds: bool = False) -> "Figure":
    """The scene alone (no title, no legend): a gallery picture whose caption lives beside it;
    `run_worlds`: a multi-agent run's worlds in the run's colour (`draw_scene`)."""
    with styled():
        fig = new_figure(size_in, size_in)
        fig.get_layout_engine().set(w_pad=0.02, h_pad=0.02)
        draw_scene(fig.add_subplot(), scene, runs=list(runs) if runs is not None else None, colors=colors,
                   run_worlds=run_worlds)
    return fig


def contact_sheet(scenes: Sequence[Scene], captions: Sequence[str], title: str,
                  runs: Sequence[str] | None = None, columns: int = SHEET_COLUMNS,
                  colors: Mapping[str, str] | None = None) -> "Figure":
    """A grid of small scene panels, each with its caption (e.g. rank, id and metric); one legend."""
    columns = max(1, min(columns, len(scenes)))
    rows = max(1, math.ceil(len(scenes) / columns))
    with styled():
        fig = new_figure(PANEL_IN * columns, PANEL_IN * rows + 0.9)
        axes = fig.subplots(rows, columns, squeeze=False)
        handles: dict[str, object] = {}
        for ax, scene, caption in zip(axes.flat, scenes, captions):
            for handle in draw_scene(ax, scene, thumb=True, runs=list(runs) if runs is not None else None,
                                     colors=colors):
                gid = handle.get_gid()  # a joint world's colour differs from scenario to scenario: one entry
                handles.setdefault("worlds" if gid.startswith("world:") else gid, handle)
            ax.set_title(caption, fontsize=6.5, loc="left")
        for ax in list(axes.flat)[len(scenes):]:
            ax.set_axis_off()
        _legend_for_sheet(fig, handles, runs)
        fig.suptitle(title, x=0.01, ha="left", fontsize=10)
    return fig


def _legend_for_sheet(fig: "Figure", handles: dict[str, object], runs: Sequence[str] | None) -> None:
    """What the lines are, and the run names only: each panel's numbers are in its caption."""
    from matplotlib.lines import Line2D  # lazy: matplotlib: only when a figure is drawn

    labels = {"focal": "focal track: history, position now", "agents": "other agents", "truth": "ground truth",
              "worlds": "joint worlds: one colour each, across every scored track; the best thickest"}
    if "worlds" in handles:
        labels["focal"] = "scored tracks: history, position now"
    shown = []
    for gid, handle in sorted(handles.items(), key=lambda item: _legend_rank(item[0], runs)):
        label = labels.get(gid, gid.removeprefix("run:"))
        shown.append(Line2D([], [], color=handle.get_color(), lw=handle.get_linewidth(), marker=handle.get_marker(),
                            mfc=handle.get_markerfacecolor(), ms=handle.get_markersize(), label=label))
    fig.legend(handles=shown, loc="outside lower left", ncols=min(4, len(shown)), frameon=False, fontsize=7)


def _legend_rank(gid: str, runs: Sequence[str] | None) -> tuple[int, int]:
    fixed = {"focal": 0, "agents": 1, "truth": 2}
    if gid in fixed:
        return fixed[gid], 0
    name = gid.removeprefix("run:")
    order = list(runs or [])
    return 3, order.index(name) if name in order else len(order)
