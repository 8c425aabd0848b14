"""Named facts of the Forecast-MAE input convention (docs/CONVENTIONS.md).

Changing any value here changes the features: bump FEATURE_VERSION with it, so cached
features of the old extractor are rebuilt instead of silently mixed with new ones.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Final

from fmae_eval.constants import AV2_SCORED_CATEGORY_MIN, CENTERLINE_NUM_POINTS
from fmae_eval.tasks import TASKS, Task

FEATURE_VERSION: Final[int] = 1
"""Version of the extractor and of the cached tensor layout; bump on any change of either."""

LANE_MID_POINT: Final[int] = CENTERLINE_NUM_POINTS // 2  # point 10; lane centre and angle use points 9 and 10

SCENE_RADIUS_M: Final[float] = 150.0
"""Agents: Euclidean distance to the origin at the current step (kept when <=).
Lanes: L-infinity box of the av2 map query (kept when <), and the lane point box (padded when >)."""

LANE_AGENT_MAX_DISTANCE_M: Final[float] = 5.0
"""A non-focal agent this far or farther from every kept lane point (at the current step) is dropped."""

LANE_SEARCH_INTERP_POINTS: Final[int] = 50
"""Points av2 resamples each lane boundary to before its L-infinity test
(``av2.map.lane_segment.WPT_INFINITY_NORM_INTERP_NUM``)."""

LANE_PREFILTER_MARGIN_M: Final[float] = 1.0
"""Slack of the bounding-box shortcuts of the lane test (the SQL prefilter, and deciding "out"
without resampling), so rounding never drops a lane that the exact test keeps."""

OBJECT_TYPE_INDEX: Final[dict[str, int]] = {
    "vehicle": 0,
    "pedestrian": 1,
    "motorcyclist": 2,
    "cyclist": 3,
    "bus": 4,
    "static": 5,
    "background": 6,
    "construction": 7,
    "riderless_bicycle": 8,
    "unknown": 9,
}
FIRST_NO_FUTURE_TYPE: Final[int] = 5
"""Object types from this index on (static .. unknown) have their whole future padded."""

COMBINED_TYPE: Final[tuple[int, ...]] = (0, 1, 2, 2, 0, 3, 3, 3, 3, 3)
"""Object type index -> combined type: vehicle and bus 0, pedestrian 1, motorcyclist and cyclist 2, others 3."""

LANE_TYPE_INDEX: Final[dict[str, int]] = {"VEHICLE": 0, "BIKE": 1, "BUS": 2}

UNKNOWN_INDEX: Final[int] = -1  # what the SQL type mappings give a value outside the tables above

# --- the two tasks' features (fmae_eval/features/multiagent.py; README "Multi-agent features") ---

MULTIAGENT_FEATURE_VERSION: Final[int] = 1
"""Version of the multi-agent extractor (its own counter and cache table): bump on any change of
what multi-agent features hold; a single-agent change that reaches them (shared code) bumps both."""

WOMD_FEATURE_VERSION: Final[int] = 1
"""Version of the WOMD task's features (the multi-agent extractor on WOMD's 11 + 80 steps, its own
cache table ``scenario_features_womd``): bump on any change of what they hold."""

SCORED_CATEGORY_MIN: Final[int] = AV2_SCORED_CATEGORY_MIN  # the tracks the multi-agent task scores: category 2, 3

AV_TRACK_ID: Final[str] = "AV"
"""The ego track of an AV2 scenario; the multi-agent scene is centred on it (the paper code's extractor)."""


@dataclass(frozen=True)
class FeatureTask:
    """Where one task's features are cached and which extractor version they must have: the
    feature fields of its `Task` (fmae_eval/tasks.py).

    ``version`` is read from this module when asked (tests bump the constants), so the two
    tasks' caches never mix: separate tables, separate versions, ``feature_errors.task``.
    """

    task: Task

    @property
    def name(self) -> str:
        """The task's name (runs.task, feature_errors.task)."""
        return self.task.name

    @property
    def table(self) -> str:
        """The table of the task's cached features."""
        return self.task.feature_table

    @property
    def version_name(self) -> str:
        """The constant holding the task's extractor version: a name of this module, or
        `fmae_eval.features.MODULE:NAME` for one in the task's own extractor module."""
        return self.task.feature_version_name

    @property
    def steps(self) -> tuple[int, int]:
        """(history, future): the task's step layout, the shapes of its samples' tensors."""
        return self.task.history_steps, self.task.future_steps

    @property
    def version(self) -> int:
        """The task's current extractor version (read from its module now)."""
        module, named, name = self.task.feature_version_name.rpartition(":")
        if not named:
            return int(globals()[name])
        if not module.startswith(f"{__package__}."):
            raise ValueError(f"the {self.name} task's feature_version_name {self.version_name!r} is not in "
                             f"{__package__}")
        return int(getattr(importlib.import_module(module), name))


FEATURE_TASKS: Final[dict[str, FeatureTask]] = {name: FeatureTask(task) for name, task in TASKS.items()
                                                if task.has_model}
"""The tasks with features (a task whose model is not built yet, Task.has_model False, has none)."""


def feature_task(task: "str | Task | FeatureTask") -> FeatureTask:
    """The FeatureTask of a task name or Task (or the FeatureTask itself)."""
    if isinstance(task, FeatureTask):
        return task
    if isinstance(task, Task):
        return FEATURE_TASKS[task.built("features").name]
    if task in TASKS:
        TASKS[task].built("features")  # a task without features (Task.has_model False): one line saying so
    if task not in FEATURE_TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(FEATURE_TASKS)}")
    return FEATURE_TASKS[task]
