"""Drawing one scene on a matplotlib Axes: lanes, agents, the tracks the task forecasts, their ground
truth and each run's forecast: a single-agent run's modes of the focal track, or a multi-agent run's
joint worlds, each across every scored track in a colour of its own. Shared by `fmae viz scenario`,
the contact sheet of `fmae viz worst` and the report's gallery."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task
from fmae_eval.viz.colors import WORLD_COLORS, colors_in_order
from fmae_eval.viz.data import Forecast, Scene, Track
from fmae_eval.viz.output import (
    AGENT_COLOR,
    CENTERLINE_COLOR,
    DRIVABLE_COLOR,
    HISTORY_COLOR,
    TRUTH_COLOR,
)

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes

VIEW_MARGIN_M = 10.0  # around the focal track's history, future and forecasts
VIEW_MIN_EXTENT_M = 50.0  # a parked car's scene still shows its street
MODE_ALPHA = (0.18, 0.5)  # the other modes: translucent, from the least probable to one as likely as the top
TOP_MODE_ALPHA = 0.8  # the most probable mode: the most opaque, thickest, its end a white-rimmed dot
FORECAST_Z = 6  # forecasts above the map and agents
TRUTH_Z = 8  # the ground truth above every forecast: it stays visible where they overlap
SCALE_BAR_STEPS_M = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
INSET_WHEN_FUTURE_BELOW = 0.3  # of the view: a future this small (a stop, a slow turn) gets a zoomed inset
INSET_MARGIN_M = 2.0
INSET_MIN_EXTENT_M = 6.0
INSET_SIZE = 0.42  # of the axes
EMPTY = np.zeros((0, 2))


def _history(xy: np.ndarray, steps: np.ndarray) -> np.ndarray:
    return xy[steps <= AV2_CURRENT_TIMESTEP_INDEX]


def _now(xy: np.ndarray, steps: np.ndarray) -> np.ndarray | None:
    at = np.flatnonzero(steps == AV2_CURRENT_TIMESTEP_INDEX)
    return xy[at[0]] if at.size else None


def _truths(scene: Scene) -> list[np.ndarray]:
    """The ground truth drawn: every track's the task scores (the focal's, of a single-agent scene built
    without `truths`)."""
    if scene.truths or scene.task.joint:
        return list(scene.truths.values())
    return [] if scene.future is None else [scene.future]


def _forecast_points(scene: Scene) -> list[np.ndarray]:
    return [f.paths.reshape(-1, 2) for f in scene.forecasts]


def scene_view(scene: Scene) -> tuple[float, float, float, float]:
    """A square window (x0, x1, y0, y1) around what matters: the tracks the task forecasts (the focal
    track; multi-agent: every scored track), their ground truth and the forecasts."""
    parts = [_history(t.xy, t.steps) for t in scene.subjects] + _truths(scene) + _forecast_points(scene)
    points = np.concatenate([p for p in parts if len(p)] or [EMPTY])
    points = points[np.isfinite(points).all(axis=1)]
    if not len(points):  # no focal track stored: fall back to whatever there is
        points = np.concatenate([t.xy for t in scene.tracks] + [lane.centerline for lane in scene.lanes] + [EMPTY])
    if not len(points):
        return -VIEW_MIN_EXTENT_M / 2, VIEW_MIN_EXTENT_M / 2, -VIEW_MIN_EXTENT_M / 2, VIEW_MIN_EXTENT_M / 2
    low, high = points.min(axis=0), points.max(axis=0)
    center = (low + high) / 2
    half = max(float((high - low).max()) / 2 + VIEW_MARGIN_M, VIEW_MIN_EXTENT_M / 2)
    return center[0] - half, center[0] + half, center[1] - half, center[1] + half


def scale_bar_length(extent_m: float) -> int:
    """The longest of 1, 2, 5 x 10^k metres that fits in a fifth of the view."""
    fitting = [s for s in SCALE_BAR_STEPS_M if s <= extent_m / 5]
    return fitting[-1] if fitting else SCALE_BAR_STEPS_M[0]


def add_scale_bar(ax: "Axes", extent_m: float, fontsize: float = 8) -> None:
    """Draws a 1/2/5 x 10^k metre scale bar in the lower right of `ax`."""
    from matplotlib.font_manager import FontProperties  # lazy: matplotlib: only when a figure is drawn
    from mpl_toolkits.axes_grid1.anchored_artists import (
        AnchoredSizeBar,  # lazy: matplotlib: only when a figure is drawn
    )

    length = scale_bar_length(extent_m)
    bar = AnchoredSizeBar(ax.transData, length, f"{length} m", "lower right", pad=0.4, borderpad=0.6, sep=3,
                          frameon=True, size_vertical=extent_m / 250, fontproperties=FontProperties(size=fontsize))
    bar.patch.set(facecolor="white", alpha=0.85, edgecolor="none")
    ax.add_artist(bar)


def draw_lanes(ax: "Axes", scene: Scene, thumb: bool) -> None:
    """The drivable area (lane polygons) and dashed centerlines, beneath everything else."""
    from matplotlib.collections import LineCollection, PolyCollection  # lazy: matplotlib: only when a figure is drawn

    polygons = [np.concatenate([lane.left, lane.right[::-1]]) for lane in scene.lanes if len(lane.left)]
    ax.add_collection(PolyCollection(polygons, facecolors=DRIVABLE_COLOR, edgecolors="#dadada",
                                     linewidths=0.3 if thumb else 0.5, zorder=0))
    ax.add_collection(LineCollection([lane.centerline for lane in scene.lanes], colors=CENTERLINE_COLOR,
                                     linewidths=0.5 if thumb else 0.7, linestyles=(0, (4, 3)), zorder=1))


def _subjects_label(scene: Scene, subjects: tuple[Track, ...]) -> str:
    if scene.task.joint:
        return f"{scene.task.tracks} ({len(subjects)}): history, position now"
    return f"focal track {subjects[0].track_id}: history, position now"


def _draw_agents(ax: "Axes", scene: Scene, thumb: bool) -> list["Artist"]:
    from matplotlib.collections import LineCollection  # lazy: matplotlib: only when a figure is drawn
    from matplotlib.lines import Line2D  # lazy: matplotlib: only when a figure is drawn

    subjects = scene.subjects
    forecast = {t.track_id for t in subjects}
    others = [t for t in scene.tracks if t.track_id not in forecast]
    lines = [h for h in (_history(t.xy, t.steps) for t in others) if len(h) > 1]
    ax.add_collection(LineCollection(lines, colors=AGENT_COLOR, linewidths=0.8 if thumb else 1.1, alpha=0.8,
                                     zorder=2))
    now = np.array([p for p in (_now(t.xy, t.steps) for t in others) if p is not None]).reshape(-1, 2)
    ax.scatter(now[:, 0], now[:, 1], s=6 if thumb else 14, color=AGENT_COLOR, zorder=2, linewidths=0)
    handles: list[Artist] = [Line2D([], [], color=AGENT_COLOR, lw=1.1, marker="o", ms=3.5, gid="agents",
                                    label="other agents: history, position now")]
    for track in subjects:
        history = _history(track.xy, track.steps)
        ax.plot(history[:, 0], history[:, 1], color=HISTORY_COLOR, lw=1.6 if thumb else 2.2, zorder=4,
                solid_capstyle="round")
        current = _now(track.xy, track.steps)
        if current is not None:
            # under the forecasts: a forecast that stays put must still show
            ax.scatter([current[0]], [current[1]], s=22 if thumb else 50, color="white", edgecolors=HISTORY_COLOR,
                       linewidths=1.4, zorder=5.5)
    if subjects:
        handles.insert(0, Line2D([], [], color=HISTORY_COLOR, lw=2.2, marker="o", mfc="white", ms=6, gid="focal",
                                 label=_subjects_label(scene, subjects)))
    return handles


def mode_styles(forecast: Forecast, thumb: bool) -> list[tuple[int, float, float, bool]]:
    """(mode, line width, opacity, is the most probable) per mode, the most probable last (drawn on
    top): translucent, opacity by probability; the most probable thickest and most opaque."""
    p = forecast.probability
    top = int(np.argmax(p)) if len(p) else -1
    peak = float(p.max()) if len(p) and p.max() > 0 else 1.0
    low, high = MODE_ALPHA
    styles = []
    for mode in np.argsort(p, kind="stable"):
        if mode == top:
            styles.append((int(mode), 1.8 if thumb else 2.6, TOP_MODE_ALPHA, True))
        else:
            styles.append((int(mode), 0.8 if thumb else 1.2, low + (high - low) * float(p[mode]) / peak, False))
    return styles


def _draw_forecast(ax: "Axes", forecast: Forecast, color: str, thumb: bool) -> None:
    """Each mode translucent (opacity by probability), the most probable one distinct: thickest, most
    opaque, drawn last, its end a white-rimmed dot; the others thin with a small end dot."""
    for mode, width, alpha, top in mode_styles(forecast, thumb):
        for track_modes in forecast.paths:
            xy = track_modes[mode]
            z = FORECAST_Z + (0.5 if top else 0)
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=width, alpha=alpha, zorder=z, solid_capstyle="round",
                    gid=f"{'top' if top else 'mode'}:{forecast.run}")
            if top:
                ax.scatter([xy[-1, 0]], [xy[-1, 1]], s=22 if thumb else 48, color=color, edgecolors="white",
                           linewidths=0.8 if thumb else 1.2, zorder=z, gid=f"end:{forecast.run}")
            else:
                ax.scatter([xy[-1, 0]], [xy[-1, 1]], s=5 if thumb else 10, color=color, alpha=alpha, zorder=z,
                           linewidths=0, gid=f"end:{forecast.run}")


def world_color(world: int) -> str:
    """The colour of joint world `world` (a mode index) in a multi-agent scene."""
    return WORLD_COLORS[world % len(WORLD_COLORS)]


def world_styles(forecast: Forecast, thumb: bool) -> list[tuple[int, float, float, bool]]:
    """(world, line width, opacity, is the best) per joint world, the best last (drawn on top): the
    others translucent, opacity by probability; the best world (the scenario's lowest average FDE,
    `Forecast.best`) thickest and most opaque. Without a best (no ground truth) none stands out."""
    p = forecast.probability
    peak = float(p.max()) if len(p) and p.max() > 0 else 1.0
    low, high = MODE_ALPHA
    styles = []
    for world in sorted(range(len(p)), key=lambda k: (k == forecast.best, float(p[k]), -k)):
        if world == forecast.best:
            styles.append((world, 1.8 if thumb else 2.6, TOP_MODE_ALPHA, True))
        else:
            styles.append((world, 0.8 if thumb else 1.3, low + (high - low) * float(p[world]) / peak, False))
    return styles


def world_label(forecast: Forecast, world: int, fde: str) -> str:
    """A joint world's legend line: its number, probability, and whether it is the best (`fde`: the
    task's FDE metric, whose per-scenario value the best world has)."""
    label = f"world {world}: p = {forecast.probability[world]:.2f}"
    if world == forecast.best:
        value = forecast.metrics.get(fde)
        label += f", the best ({fde} {value:.2f} m)" if value is not None else ", the best"
    return label


def _draw_worlds(ax: "Axes", forecast: Forecast, fde: str, thumb: bool, color: str | None = None) -> list["Artist"]:
    """Each joint world as one group of lines across every track it forecasts, in the world's colour (or
    every world in `color`, the run's, when several runs share the panel: opacity and width then tell the
    worlds apart), an end dot per track (white-rimmed and larger on the best world); returns a legend handle
    per world, the most probable first, each with gid world:RUN:K."""
    from matplotlib.collections import LineCollection  # lazy: matplotlib: only when a figure is drawn
    from matplotlib.lines import Line2D  # lazy: matplotlib: only when a figure is drawn

    for world, width, alpha, best in world_styles(forecast, thumb):
        shade, paths = color or world_color(world), forecast.paths[:, world]
        z = FORECAST_Z + (0.5 if best else 0)
        ax.add_collection(LineCollection(list(paths), colors=shade, linewidths=width, alpha=alpha, zorder=z,
                                         capstyle="round", gid=f"world:{forecast.run}:{world}"))
        ends = paths[:, -1]
        if best:
            ax.scatter(ends[:, 0], ends[:, 1], s=22 if thumb else 48, color=shade, edgecolors="white",
                       linewidths=0.8 if thumb else 1.2, zorder=z, gid=f"best:{forecast.run}:{world}")
        else:
            ax.scatter(ends[:, 0], ends[:, 1], s=5 if thumb else 10, color=shade, alpha=alpha, zorder=z,
                       linewidths=0, gid=f"end:{forecast.run}")
    order = sorted(range(len(forecast.probability)), key=lambda k: (-float(forecast.probability[k]), k))
    return [Line2D([], [], color=color or world_color(k), lw=2.6 if k == forecast.best else 1.6, marker="o",
                   ms=5 if k == forecast.best else 3, mec="white" if k == forecast.best else None,
                   gid=f"world:{forecast.run}:{k}", label=world_label(forecast, k, fde)) for k in order]


def truth_halo(thumb: bool) -> tuple[float, list]:
    """The ground truth's line width and its white halo (path effects): it stays visible over forecasts."""
    from matplotlib import patheffects  # lazy: matplotlib: only when a figure is drawn

    width = 1.5 if thumb else 2.2
    return width, [patheffects.Stroke(linewidth=width + (1.4 if thumb else 2.0), foreground="white"),
                   patheffects.Normal()]


def draw_truth(ax: "Axes", future: np.ndarray, thumb: bool) -> None:
    """The ground truth above the forecasts: opaque, with a white halo, a star at its end."""
    width, halo = truth_halo(thumb)
    ax.plot(future[:, 0], future[:, 1], color=TRUTH_COLOR, lw=width, zorder=TRUTH_Z, solid_capstyle="round",
            path_effects=halo, gid="truth")
    ax.scatter([future[-1, 0]], [future[-1, 1]], marker="*", s=60 if thumb else 130, color=TRUTH_COLOR,
               edgecolors="white", linewidths=0.6 if thumb else 0.9, zorder=TRUTH_Z + 0.5, gid="truth-end")


def forecast_label(forecast: Forecast, task: Task = TASKS[SINGLE_AGENT]) -> str:
    """The legend line of a forecast: run, the task's FDE / ADE on the scenario in metres (minFDE6 /
    minADE6; multi-agent AvgMinFDE6 / AvgMinADE6), or no ground truth, and its modes (joint worlds)."""
    ade, fde, _ = task.figure_metrics
    m = forecast.metrics
    scores = (f"{fde} {m[fde]:.2f} m, {ade} {m[ade]:.2f} m" if fde in m and ade in m
              else "no ground truth to score")
    modes = len(forecast.probability)
    return f"{forecast.run}: {scores} ({modes} {task.forecast_word}{'' if modes == 1 else 's'})"


def future_region(scene: Scene) -> np.ndarray | None:
    """(2, 2) low/high corners of the forecast tracks' positions now, their ground truth and the forecasts."""
    parts = [now[None] for now in (_now(t.xy, t.steps) for t in scene.subjects) if now is not None]
    parts += _truths(scene) + _forecast_points(scene)
    points = np.concatenate(parts) if parts else EMPTY
    points = points[np.isfinite(points).all(axis=1)]
    return np.stack([points.min(axis=0), points.max(axis=0)]) if len(points) else None


def _inset_corner(ax: "Axes", scene: Scene, view: tuple[float, float, float, float]) -> list[float]:
    """The axes corner ([x, y, w, h] in axes fractions) holding the fewest of the forecast tracks' points."""
    x0, x1, y0, y1 = view
    points = [t.xy for t in scene.subjects] + _truths(scene)
    xy = np.concatenate(points + _forecast_points(scene) + [EMPTY])
    fx, fy = (xy[:, 0] - x0) / (x1 - x0), (xy[:, 1] - y0) / (y1 - y0)
    corners = [(0.02, 1 - INSET_SIZE - 0.02), (1 - INSET_SIZE - 0.02, 1 - INSET_SIZE - 0.02), (0.02, 0.1),
               (1 - INSET_SIZE - 0.02, 0.1)]
    def inside(c: tuple[float, float]) -> int:
        return int(((fx >= c[0]) & (fx <= c[0] + INSET_SIZE) & (fy >= c[1]) & (fy <= c[1] + INSET_SIZE)).sum())
    best = min(corners, key=inside)
    return [best[0], best[1], INSET_SIZE, INSET_SIZE]


def _draw_layers(ax: "Axes", scene: Scene, thumb: bool, colors: Mapping[str, str],
                 run_worlds: bool = False) -> list["Artist"]:
    from matplotlib.lines import Line2D  # lazy: matplotlib: only when a figure is drawn

    draw_lanes(ax, scene, thumb)
    handles = _draw_agents(ax, scene, thumb)
    truths = _truths(scene)
    for future in truths:
        draw_truth(ax, future, thumb)
    if truths:
        whose = f" of {scene.task.tracks}" if scene.task.joint else ""
        handles.append(Line2D([], [], color=TRUTH_COLOR, lw=2.2, marker="*", ms=9, gid="truth",
                              label=f"ground truth{whose} (6 s), drawn above the forecasts"))
    for forecast in scene.forecasts:
        color = colors.get(forecast.run) or colors_in_order([*colors, forecast.run])[forecast.run]
        if scene.task.joint:  # one colour per world, the run named by the panel; or every world in the run's
            handles += _draw_worlds(ax, forecast, scene.task.figure_metrics[1], thumb, color if run_worlds else None)
            continue
        _draw_forecast(ax, forecast, color, thumb)
        handles.append(Line2D([], [], color=color, lw=2.4, marker="o", ms=5, gid=f"run:{forecast.run}",
                              label=forecast_label(forecast, scene.task)))
    return handles


def frame_axes(ax: "Axes", view: tuple[float, float, float, float], fontsize: float = 8) -> None:
    """A map panel: the view (x0, x1, y0, y1) at equal scale, no ticks, a light frame, a scale bar."""
    x0, x1, y0, y1 = view
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("#bbbbbb")
    add_scale_bar(ax, x1 - x0, fontsize=fontsize)


def _add_inset(ax: "Axes", scene: Scene, view: tuple[float, float, float, float],
               colors: Mapping[str, str], run_worlds: bool = False) -> None:
    """A zoom on the future when it is small in the view, so a stop or a slow turn stays readable."""
    region = future_region(scene)
    if region is None:
        return
    extent = view[1] - view[0]
    size = float((region[1] - region[0]).max())
    if size >= INSET_WHEN_FUTURE_BELOW * extent:
        return
    center = region.mean(axis=0)
    half = max(size / 2 + INSET_MARGIN_M, INSET_MIN_EXTENT_M / 2)
    zoom = (center[0] - half, center[0] + half, center[1] - half, center[1] + half)
    inset = ax.inset_axes(_inset_corner(ax, scene, view))
    _draw_layers(inset, scene, False, colors, run_worlds)
    frame_axes(inset, zoom, fontsize=7)
    inset.set_title(f"zoom ×{extent / (2 * half):.0f}: the next 6 s", fontsize=7, loc="left", pad=2)
    for spine in inset.spines.values():
        spine.set_color("#666666")
    ax.indicate_inset_zoom(inset, edgecolor="#666666", alpha=0.8)


def draw_scene(ax: "Axes", scene: Scene, thumb: bool = False, runs: list[str] | None = None,
               colors: Mapping[str, str] | None = None, run_worlds: bool = False) -> list["Artist"]:
    """Draws `scene` on `ax` (equal scale, square window, scale bar); returns the legend handles,
    each with a gid saying what it stands for: focal (the tracks forecast), agents, truth, and run:NAME
    per single-agent run or world:NAME:K per joint world of a multi-agent run.

    `colors`: each run's colour (`fmae_eval.viz.colors.run_colors`, the same in every figure of
    one database); without it, the palette in the order of `runs` (default: the scene's forecasts).
    `run_worlds`: a multi-agent run's joint worlds all in the run's colour (opacity by probability, the best
    world thickest), for several runs in one picture (the report's gallery); else one colour per world.
    """
    if colors is None:
        colors = colors_in_order(runs if runs is not None else [f.run for f in scene.forecasts])
    handles = _draw_layers(ax, scene, thumb, colors, run_worlds)
    view = scene_view(scene)
    frame_axes(ax, view, fontsize=6 if thumb else 8)
    if not thumb:
        _add_inset(ax, scene, view, colors, run_worlds)
    return handles
