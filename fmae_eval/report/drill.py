"""The drill-down's data: the scenes of the worst table and the gallery as compact JSON, which the page's
script draws into SVG when a row or a thumbnail is clicked.

A scene is cut to its view (`fmae_eval.viz.draw.scene_view`, the square the figures show, with a margin)
and its coordinates are integers relative to the view's centre, each path delta-coded (first point, then
the step to each next one): the map and the other agents in decimetres (DM), the focal track, its ground
truth and the forecasts in centimetres (CM). The other agents' histories keep every AGENT_STEP-th step
and their position now. Everything is read from the database by `collect`; nothing here queries.

A scene of a joint task (`Task.joint`: the multi-agent one) also holds every other scored track's history
(`scored`) and every scored track's ground truth (`truths`, in place of the focal track's `truth`), and each
forecast its joint worlds (`w`: per world, one path per track it forecasts, in place of the focal track's
modes `m`) and its best world (`best`, `Forecast.best`, which the drill-down marks).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX
from fmae_eval.tasks import Task
from fmae_eval.viz.data import Scene
from fmae_eval.viz.draw import scene_view
from fmae_eval.vocabulary import metric_names

DM = 10  # units per metre: the map, the other agents
CM = 100  # the focal track, its ground truth, the forecasts
AGENT_STEP = 5  # the other agents' histories: every 5th step (2 Hz) and their position now
CUT_MARGIN = 0.25  # of the view: lanes and agents kept a little beyond it (the drill-down may pan)


@dataclass(frozen=True)
class SceneInfo:
    """What the drill-down says of a scenario besides its geometry: its slices and each run's per-mode
    final errors (run -> fde_m by mode, as the predictions table stores them)."""
    object_type: str
    trajectory_type: str
    rank: int | None  # in the focus run's worst (1 = the worst); None when not among the worst table's rows
    mode_fde: Mapping[str, Sequence[float | None]] = field(default_factory=dict)


def delta_code(xy: np.ndarray, origin: np.ndarray, unit: int) -> list[int]:
    """A (N, 2) path as [x0, y0, dx1, dy1, ...] integers in 1/`unit` metres relative to `origin`; non-finite
    points dropped."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if not len(xy):
        return []
    ints = np.rint((xy - origin) * unit).astype(np.int64)
    return np.concatenate([ints[:1], np.diff(ints, axis=0)]).ravel().tolist()


def _inside(xy: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    return bool(((xy >= low) & (xy <= high)).all(axis=1).any()) if len(xy) else False


def scene_json(scene: Scene, info: SceneInfo, runs: Sequence[str]) -> dict[str, object]:
    """One scene for the drill-down: `runs` give the index each forecast carries (`r`); `origin` is the
    world position (metres, to 0.1 m) every path is relative to, `half` half the view's side."""
    x0, x1, y0, y1 = scene_view(scene)
    origin = np.array([round((x0 + x1) / 2, 1), round((y0 + y1) / 2, 1)])
    half = (x1 - x0) / 2
    reach = half * (1 + CUT_MARGIN)
    low, high = origin - reach, origin + reach
    lanes = []
    for lane in scene.lanes:
        if not (_inside(lane.centerline, low, high) or _inside(lane.left, low, high)):
            continue
        polygon = np.concatenate([lane.left, lane.right[::-1]]) if len(lane.left) and len(lane.right) else lane.left
        lanes.append([delta_code(polygon, origin, DM), delta_code(lane.centerline, origin, DM)])
    joint = scene.task.joint
    subjects = {t.track_id for t in scene.subjects} if joint else {scene.focal_track_id}
    agents, focal, scored = [], None, []
    for track in scene.tracks:
        past = track.steps <= AV2_CURRENT_TIMESTEP_INDEX
        history, steps = track.xy[past], track.steps[past]
        if track.track_id == scene.focal_track_id:
            focal = delta_code(history, origin, CM)
            continue
        if track.track_id in subjects:
            scored.append(delta_code(history, origin, CM))
            continue
        if not len(history) or not _inside(history, low, high):
            continue
        keep = (steps % AGENT_STEP == 0) | (np.arange(len(steps)) == len(steps) - 1)
        agents.append(delta_code(history[keep], origin, DM))
    forecasts = []
    for forecast in scene.forecasts:
        fde = list(info.mode_fde.get(forecast.run, ()))
        paths: dict[str, object] = (
            {"w": [[delta_code(track[world], origin, CM) for track in forecast.paths]
                   for world in range(forecast.paths.shape[1])], "best": forecast.best} if joint
            else {"m": [delta_code(mode, origin, CM) for mode in forecast.xy]})
        forecasts.append({
            "r": runs.index(forecast.run),
            "p": [round(float(p), 4) if math.isfinite(p) else None for p in forecast.probability],
            **paths,
            "fde": [round(float(v), 3) if v is not None and math.isfinite(v) else None for v in fde],
            "metrics": {k: round(v, 4) for k, v in forecast.metrics.items() if math.isfinite(v)},
        })
    truths = ({"truth": None, "scored": scored,
               "truths": [delta_code(xy, origin, CM) for xy in scene.truths.values()]} if joint else
              {"truth": None if scene.future is None else delta_code(scene.future, origin, CM)})
    return {"id": scene.scenario_id, "city": scene.city, "source": scene.source, "split": scene.split,
            "type": info.object_type, "trajectory": info.trajectory_type, "rank": info.rank,
            "focal": scene.focal_track_id, "origin": origin.tolist(), "half": round(half, 1),
            "lanes": lanes, "agents": agents, "history": focal or [], **truths,
            "forecasts": forecasts}


@dataclass(frozen=True)
class DrillSection:
    """One section's drill-down scenes (`scene_json`'s) and their task; `prefix` starts the page key of each
    (FMAE_DATA.scenes: prefix + scenario id; the section's element ids start with it too)."""
    prefix: str
    task: Task
    scenes: Sequence[dict[str, object]]
    runs: Sequence[str] = ()  # the section's runs (empty: every run of the page)


def page_data(sections: Sequence[DrillSection], runs: Sequence[str], colors: Mapping[str, str]) -> str:
    """The script's data as a JS statement: `const FMAE_DATA = {...};`, safe inside a <script> element
    (every "<" escaped, so no string can close it). Each scene carries its section's index (`s`); each
    section says what its scenes' side tables show (the task's metrics, the FDE that picks the best)."""
    described = [{"prefix": s.prefix, "task": s.task.name, "metrics": list(metric_names(s.task.name)),
                  "fde": s.task.rank_metric, "forecast": s.task.forecast_word, "runs": list(s.runs or runs)}
                 for s in sections]
    scenes = {f"{s.prefix}{scene['id']}": {**scene, "s": i} for i, s in enumerate(sections) for scene in s.scenes}
    data = {"units": {"map": DM, "path": CM}, "runs": [{"name": r, "color": colors[r]} for r in runs],
            "sections": described, "scenes": scenes}
    text = json.dumps(data, separators=(",", ":"), ensure_ascii=True, allow_nan=False).replace("<", "\\u003c")
    return f"const FMAE_DATA = {text};\n"
