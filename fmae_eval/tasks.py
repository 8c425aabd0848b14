"""The forecasting tasks, as data: what a run of each task stores, where, and how it is named.

A task is one frozen `Task`; code reads its fields and never compares task names (the names are
what `runs.task` and `--task` hold). A third task is one more entry in `TASKS`, plus its model kind
(fmae_eval/models/kinds/NAME.py, trainers/phases/NAME.py) and its SQL (docs/ARCHITECTURE.md, "A new task").
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TypeVar

from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_HISTORY_NUM_TIMESTEPS,
    WOMD_FUTURE_NUM_TIMESTEPS,
    WOMD_HISTORY_NUM_TIMESTEPS,
)
from fmae_eval.errors import FmaeError

SINGLE_AGENT = "single-agent"  # forecasts of the focal track, in predictions
MULTI_AGENT = "multi-agent"  # joint forecasts of every scored track, in joint_predictions
WOMD = "womd"  # WOMD's marginal forecasts of up to 8 tracks_to_predict, 80 steps, in womd_predictions


@dataclass(frozen=True)
class Task:
    """One forecasting task.

    Where its rows live:
      name: runs.task and the --task value (a NULL runs.task is SINGLE_AGENT, the task of runs made
        before tasks existed); predictions_table: where a run's forecast rows live (the columns of
        every task's: run, scenario_id, track_id, mode, probability, x, y, ade_m, fde_m);
      ground_truth: the view of the rows of the one ground-truth table (`ground_truth`) the task
        scores; the one error fragment (`fmae_eval.sql.prediction_errors`) computes the forecast
        rows' ade_m / fde_m against it, and its metrics query takes its difficulty from it;
      scenario_metrics: the view of a run's per-scenario metrics (one row per scored scenario);
      actor_metrics: the view of a run's per-actor metrics (one row per scored track, columns named as
        scenario_metrics'), the rows of the per-actor slices (vocabulary.py Slice.per_actor); "": the
        scenario view's rows are already one actor's (the focal track);
      metrics_query: the queries/ file of the leaderboard metrics; cv_fragment: the sql/internal/
        fragment of the constant-velocity baseline (reads `selected_scenarios`, bound to the task's
        current_step and future_steps: one fragment serves every task that forecasts the same tracks).
    What it forecasts:
      joint: every scored track (category 2 or 3) jointly, one probability per joint world, the
        scene centred on the AV; False: the focal track alone, the scene centred on it;
      submission_layout: the layout of its challenge's submission files (fmae_eval/exports/submission.py
        LAYOUTS: av2's ChallengeSubmission parquet for the two AV2 tasks, WOMD's MotionChallengeSubmission
        proto); "" for a task without one (`submittable` says so);
      model_kind: the checkpoint model_kind of the model that forecasts it, NAME: the modules of its
        model kind, fmae_eval/models/kinds/NAME.py (its MODEL_KINDS entry), and of its Phase,
        trainers/phases/NAME.py, read because this field names them;
      ensembles: whether `fmae ensemble` merges its runs (the focal track's modes only).
    Its figures (fmae_eval/viz):
      figure_metrics: the metrics its figures show, (ADE, FDE, miss rate): the bars of `fmae viz
        metrics`, the validation curves of `fmae viz training` (read from train_epochs), a scene's
        legend (FDE, ADE); rank_metric: the per-scenario metric `fmae viz worst` ranks by unless --by
        says otherwise; best_forecast_column: the column of its per-scenario metrics view holding the
        best mode (joint world) of a scored forecast, which a scene marks (None: not marked).
    Its features:
      feature_table: where its cached features live; feature_version_name: the constant holding its
        extractor version, a name of fmae_eval/features/constants.py or, for a task whose extractor is a
        module of its own, `fmae_eval.features.MODULE:NAME` (read there when asked, so a bump reaches every
        reader); packed_features: whether feature packs (trainers/data.py) hold it;
        scene_on_av: its features are the multi-agent extractor's (fmae_eval/features/multiagent.py): the
        scene centred on the AV, every scored track (category 2 or 3) kept; False: centred on the focal track.
    The words of its messages:
      qualifier: put before "metrics", "features", "feature version" ("" for the single-agent task,
        whose messages predate tasks); task_flag: what a suggested command line adds to choose it;
      forecast_word: one forecast of a scenario ("mode", "joint world"); tracks: which tracks a
        forecast covers; count_columns: the count columns of its metrics (multi-agent also counts
        the actors); unscored_note: why a forecast scenario can go unscored, beyond missing
        ground truth.
    Its steps and its ground truth's rows (defaults: Argoverse 2's):
      history_steps / future_steps: the step layout of the scenarios it scores (the current step
        history_steps - 1; forecasts have future_steps positions); ingest writes a batch's rows of
        `truth_table` with the sql/internal/ fragment `truth_rows` for every task whose layout is the
        batch's source's (fmae_eval/ingest/writer.py), so a source of another layout gets its own rows;
      intervals: whether `fmae metrics` gives bootstrap intervals (a task whose metrics are not
        all means over scenarios, such as WOMD's mAP, has none).
    Its rows' keys:
      one_track: whether it forecasts and scores one track per scenario (the focal track): the keys of its
        ground truth and forecast rows leave track_id out (`fmae check`'s duplicate checks).
    Its stored per-row scores beyond ade_m / fde_m:
      step_displacements: whether its predictions table has displacement_m (schemas/046_*.sql: each
        row's displacement at every future step, which the horizons family reads), written with
        ade_m / fde_m by the run store and on re-ingest, and checked by `fmae check`;
      mode_scores: the per-mode scores its predictions table stores (columns of schemas/047_mode_scores.sql,
        fmae_eval/database/mode_scores.py MODE_SCORES: what the metric families read of each mode), written
        the same way and checked the same way.
    Not built yet (False: the commands that need it say so): has_model (a model kind and features:
    `fmae predict --model cv` and imported submissions are the forecasts of such a task), scenes (`fmae viz scenario|worst|animate`
      draw its forecasts).
    """

    name: str
    predictions_table: str
    ground_truth: str
    scenario_metrics: str
    metrics_query: str
    cv_fragment: str
    joint: bool
    submission_layout: str
    model_kind: str
    ensembles: bool
    feature_table: str
    feature_version_name: str
    packed_features: bool
    qualifier: str
    task_flag: str
    forecast_word: str
    tracks: str
    count_columns: tuple[str, ...]
    unscored_note: str
    figure_metrics: tuple[str, str, str]
    rank_metric: str
    best_forecast_column: str | None
    history_steps: int = AV2_HISTORY_NUM_TIMESTEPS
    future_steps: int = AV2_FUTURE_NUM_TIMESTEPS
    truth_table: str = "ground_truth"
    truth_rows: str = "ground_truth"
    intervals: bool = True
    step_displacements: bool = False
    mode_scores: tuple[str, ...] = ()
    has_model: bool = True
    scenes: bool = True
    actor_metrics: str = ""
    one_track: bool = False
    scene_on_av: bool = False

    @property
    def current_step(self) -> int:
        """The current step (the last of the history)."""
        return self.history_steps - 1

    def requires(self, part: str) -> Task:
        """The task itself when it has `part` (a key of REQUIREMENTS: "model", "features", "submission",
        "scenes"); an FmaeError of one line saying it has not and what works instead otherwise."""
        requirement = REQUIREMENTS[part]
        if not getattr(self, requirement.field):
            raise FmaeError(requirement.refusal.format(name=self.name, part=part, flag=self.task_flag,
                                                       future_steps=self.future_steps))
        return self

    def built(self, part: str) -> Task:
        """The task itself when it has its model and features (`part`: "model" or "features"); the one-line
        refusal of `requires` otherwise (has_model False)."""
        return self.requires(part)

    def submittable(self) -> Task:
        """The task itself when `fmae export|import submission` have its layout (submission_layout not "");
        the one-line refusal of `requires` otherwise."""
        return self.requires("submission")

    def drawable(self) -> Task:
        """The task itself when `fmae viz scenario|worst|animate` can draw its forecasts (scenes True); the
        one-line refusal of `requires` otherwise."""
        return self.requires("scenes")

    def qualified(self, noun: str) -> str:
        """`noun` with the task's qualifier ("metrics" -> "multi-agent metrics")."""
        return f"{self.qualifier} {noun}" if self.qualifier else noun


@dataclass(frozen=True)
class Requirement:
    """A part of a task that a command needs and a task may not have yet: the Task field that says it has
    it (true when it has) and the one-line refusal for a task without it (formatted with the task's name,
    the part asked for, its task_flag as flag and its future_steps)."""

    field: str
    refusal: str


_NOT_BUILT = ("the {name} task has no {part} yet (only its ground truth, the constant-velocity baseline and its "
              "metrics): use `fmae predict --model cv{flag}` and `fmae metrics{flag}`")
REQUIREMENTS: dict[str, Requirement] = {
    "model": Requirement("has_model", _NOT_BUILT),
    "features": Requirement("has_model", _NOT_BUILT),
    "submission": Requirement("submission_layout", "the {name} task has no submission layout yet: score its runs "
                              "with `fmae metrics{flag}` or write them out with `fmae export parquet`"),
    "scenes": Requirement("scenes", "the {name} task's forecasts ({future_steps} future steps) cannot be drawn as "
                          "scenes yet: score them with `fmae metrics{flag}` or look at them in Foxglove with "
                          "`fmae export mcap`"),
}
"""What `Task.requires(part)` checks, one entry per part (Task.built, submittable and drawable ask for theirs)."""

TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(
            SINGLE_AGENT, predictions_table="predictions", ground_truth="focal_ground_truth",
            scenario_metrics="scenario_metrics", metrics_query="metrics",
            cv_fragment="cv_forecasts", joint=False, submission_layout="focal", model_kind="forecast",
            ensembles=True, feature_table="scenario_features", feature_version_name="FEATURE_VERSION",
            packed_features=True, qualifier="", task_flag="", forecast_word="mode", tracks="focal track",
            count_columns=("count",), unscored_note="", figure_metrics=("minADE6", "minFDE6", "MR6"),
            rank_metric="minFDE6", best_forecast_column=None, step_displacements=True, one_track=True,
            mode_scores=("overlaps_agents", "map_matched"),
        ),
        Task(
            MULTI_AGENT, predictions_table="joint_predictions", ground_truth="scored_ground_truth",
            scenario_metrics="joint_scenario_metrics",
            metrics_query="multiagent_metrics", cv_fragment="scored_cv_forecasts", joint=True,
            submission_layout="joint", model_kind="multiagent", ensembles=False,
            feature_table="scenario_features_multiagent", feature_version_name="MULTIAGENT_FEATURE_VERSION",
            packed_features=False, qualifier="multi-agent", task_flag=f" --task {MULTI_AGENT}",
            forecast_word="joint world", tracks="every scored track", count_columns=("count", "actors"),
            unscored_note=" for every scored track (or lack a scored track's forecast)",
            figure_metrics=("AvgMinADE6", "AvgMinFDE6", "ActorMR6"), rank_metric="AvgMinFDE6",
            best_forecast_column="best_mode", actor_metrics="joint_scenario_metrics_by_actor", scene_on_av=True,
            mode_scores=("collides",),
        ),
        Task(
            WOMD, predictions_table="womd_predictions", ground_truth="womd_ground_truth",
            scenario_metrics="womd_scenario_metrics", metrics_query="womd_metrics", cv_fragment="scored_cv_forecasts",
            joint=False, submission_layout="womd", model_kind="womd", ensembles=False,
            feature_table="scenario_features_womd", feature_version_name="WOMD_FEATURE_VERSION", packed_features=False,
            qualifier="WOMD", task_flag=f" --task {WOMD}",
            forecast_word="mode", tracks="every track to predict",
            count_columns=("count", "tracks"),
            unscored_note=" for a track to predict (or lack a track's forecast)",
            history_steps=WOMD_HISTORY_NUM_TIMESTEPS, future_steps=WOMD_FUTURE_NUM_TIMESTEPS,
            figure_metrics=("minADE_8s", "minFDE_8s", "MR_8s"), rank_metric="minFDE_8s",
            best_forecast_column=None,
            truth_table="womd_ground_truth", truth_rows="womd_ground_truth", intervals=False, scenes=False,
            scene_on_av=True,
        ),
    )
}

TASK_TABLES: dict[str, str] = {name: t.predictions_table for name, t in TASKS.items()}
"""Task name -> its predictions table."""

MODEL_KIND_TASKS: dict[str, Task] = {t.model_kind: t for t in TASKS.values() if t.has_model}
"""Checkpoint model_kind -> the task its model forecasts (a pretrain checkpoint forecasts none)."""


PartT = TypeVar("PartT")


def named_part(module: str, attribute: str, part_type: type[PartT]) -> PartT:
    """The part of a task that a field of its `Task` names by the module holding it (its model kind,
    fmae_eval/models/kinds/NAME.py; its training phase, trainers/phases/NAME.py; its submission layout,
    fmae_eval/exports/NAME_submission.py): that module's `attribute`, a `part_type`; an ImportError naming
    the module and what it lacks otherwise. So a task's part is a module of its own, and no table of
    every task's parts is edited for a new one."""
    part = getattr(importlib.import_module(module), attribute, None)
    if not isinstance(part, part_type):
        raise ImportError(f"{module}: its {attribute} must be a {part_type.__name__}, found {type(part).__name__}")
    return part


def get_task(name: str) -> Task:
    """The Task of a task name; an FmaeError naming the choices for any other name."""
    if name not in TASKS:
        raise FmaeError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[name]
