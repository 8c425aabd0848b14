"""fmae_eval/tasks.py is the one description of each task: every field of a Task names something
that exists, the command line's --task choices are TASKS, and no code branches on a task's name."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from fmae_eval import sql
from fmae_eval.commands import options
from fmae_eval.database.db import Database
from fmae_eval.ensemble.build import ENSEMBLED
from fmae_eval.errors import FmaeError
from fmae_eval.exports.submission import LAYOUTS
from fmae_eval.exports.submission_layout import SubmissionLayout
from fmae_eval.features import constants
from fmae_eval.models.kinds import MODEL_KINDS
from fmae_eval.predict.model_runner import MODEL_TASKS
from fmae_eval.tasks import MODEL_KIND_TASKS, SINGLE_AGENT, TASK_TABLES, TASKS, Task, get_task, named_part
from fmae_eval.vocabulary import metric_names
from trainers.phases import PHASES, phase_for

ROOT = Path(__file__).resolve().parents[1]

# A comparison with a task name: a task's behaviour belongs in a field of its Task instead.
NAME_COMPARISON = re.compile(
    r"""(==|!=|\bis\b)\s*(MULTI_AGENT|SINGLE_AGENT|"multi-agent"|"single-agent"|Task\.\w+_agent)"""
    r"""|(MULTI_AGENT|SINGLE_AGENT|"multi-agent"|"single-agent")\s*(==|!=)"""
    r"""|kind\s*(==|!=)\s*"(forecast|multiagent|pretrain)\"""")
# the comparisons that stay: a default omitted from what is written
KEPT = {"trainers/config.py": "if self.task != SINGLE_AGENT:"}  # the default task's config.json has no task key


def test_every_field_of_a_task_names_what_exists(tmp_path: Path) -> None:
    with Database(tmp_path / "tasks.duckdb").writer() as con:
        tables = {r[0] for r in con.execute("select table_name from information_schema.tables").fetchall()}
        columns = {(r[0], r[1]) for r in con.execute(
            "select table_name, column_name from information_schema.columns").fetchall()}
    for task in TASKS.values():
        assert get_task(task.name) is task and TASK_TABLES[task.name] == task.predictions_table
        assert {task.predictions_table, task.ground_truth, task.scenario_metrics, task.truth_table} <= tables
        assert sql.internal(task.cv_fragment) and sql.prediction_errors(task) and sql.internal(task.truth_rows)
        assert sql.load_query(task.metrics_query)
        assert task.count_columns[0] == "count" and (task.task_flag == "") == (task.qualifier == "")
        assert task.submittable().submission_layout in LAYOUTS  # every task has its challenge's submission layout
        if not task.has_model:  # its model kind and features not built yet (none at present)
            assert (task.model_kind, task.feature_table) == ("", "")
            assert task.model_kind not in MODEL_KIND_TASKS and not task.ensembles
            for part in ("model", "features"):
                with pytest.raises(FmaeError, match=f"the {task.name} task has no {part} yet"):
                    task.built(part)
            continue
        assert task.feature_table in tables
        assert constants.feature_task(task).version == getattr(constants, task.feature_version_name)
        assert constants.feature_task(task).table == task.feature_table
        assert task.submission_layout in LAYOUTS
        assert task.model_kind in MODEL_KINDS and MODEL_KIND_TASKS[task.model_kind] is task
        kind = MODEL_KINDS[task.model_kind]  # its model kind forecasts it, is fine-tuned and validated
        assert kind.task is task and MODEL_TASKS[task.model_kind] == task.name and kind.forecaster is not None
        assert phase_for(task.model_kind).kind == task.model_kind and kind.for_encoder is not None
        assert phase_for(task.model_kind).line and not kind.pretraining
        assert task.count_columns[0] == "count" and (task.task_flag == "") == (task.qualifier == "")
        # its figures: metrics of its own, the validation curves' among those training validation computes
        assert set(task.figure_metrics) <= set(metric_names(task.name, training=True))
        assert task.rank_metric in metric_names(task.name)
        assert task.best_forecast_column is None or (task.scenario_metrics, task.best_forecast_column) in columns
    assert TASKS[SINGLE_AGENT].task_flag == ""  # the default task needs no --task
    assert [t for t in TASKS.values() if t.ensembles] == [ENSEMBLED]
    assert set(PHASES) == set(MODEL_KINDS)  # one Phase per model kind (its training half)
    # each the PHASE of the module of trainers/phases/ named as its kind, and no module without a kind
    phase_modules = {p.stem for p in (ROOT / "trainers" / "phases").glob("*.py")} - {"__init__", "base"}
    assert phase_modules == set(MODEL_KINDS) and all(PHASES[kind].kind == kind for kind in PHASES)


def test_the_task_option_is_made_from_tasks() -> None:
    assert [member.value for member in options.Task] == list(TASKS)
    assert options.Task.single_agent.value == "single-agent" and options.Task.multi_agent.value == "multi-agent"
    assert options.DEFAULT_TASK is options.Task(SINGLE_AGENT)


def test_no_code_compares_task_names() -> None:
    found = []
    for package in ("fmae_eval", "trainers"):
        for path in sorted((ROOT / package).rglob("*.py")):
            relative = path.relative_to(ROOT).as_posix()
            if relative == "fmae_eval/tasks.py":
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if NAME_COMPARISON.search(code) and KEPT.get(relative, "\0") not in line:
                    found.append(f"{relative}:{number}: {line.strip()}")
    assert found == [], "read a field of the task's Task (fmae_eval/tasks.py) instead of comparing its name"


def test_a_task_s_feature_version_may_live_in_its_own_extractor_module(monkeypatch: pytest.MonkeyPatch) -> None:
    """A new task's extractor version is a constant of its own module (`fmae_eval.features.MODULE:NAME`),
    so adding the task edits no features/constants.py; it is read when asked, and only from fmae_eval.features."""
    import dataclasses

    from fmae_eval.features import multiagent

    monkeypatch.setattr(multiagent, "FOURTH_FEATURE_VERSION", 7, raising=False)
    fourth = dataclasses.replace(TASKS[SINGLE_AGENT], name="fourth",
                                 feature_version_name="fmae_eval.features.multiagent:FOURTH_FEATURE_VERSION")
    assert constants.FeatureTask(fourth).version == 7
    monkeypatch.setattr(multiagent, "FOURTH_FEATURE_VERSION", 8)
    assert constants.FeatureTask(fourth).version == 8  # a bump reaches every reader
    elsewhere = dataclasses.replace(fourth, feature_version_name="fmae_eval.constants:AV2_CURRENT_TIMESTEP_INDEX")
    with pytest.raises(ValueError, match="not in fmae_eval.features"):
        _ = constants.FeatureTask(elsewhere).version


def test_a_submission_layout_of_its_own_is_read_from_its_task_s_module() -> None:
    """LAYOUTS holds av2's two layouts and, for every other Task.submission_layout NAME, the LAYOUT of
    fmae_eval/exports/NAME_submission.py (WOMD's), so a task of a new format adds a module instead of
    editing submission.py."""
    from fmae_eval.exports import submission, womd_submission

    assert LAYOUTS["womd"] is womd_submission.LAYOUT
    assert set(LAYOUTS) == {"focal", "joint"} | {t.submission_layout for t in TASKS.values() if t.submission_layout}
    assert "from fmae_eval.exports.womd_submission" not in Path(submission.__file__).read_text()  # not imported there


def test_the_tasks_of_the_scored_tracks_share_one_constant_velocity_fragment() -> None:
    """The constant-velocity baseline is one fragment per choice of tracks, bound to each task's current
    step and future steps (fmae_eval/predict/store.py cv_forecasts): the multi-agent task and WOMD's (every
    scored track) name the same one, and every cv fragment in sql/internal/ is some task's."""
    scored = {t.cv_fragment for t in TASKS.values() if not t.one_track}
    assert len(scored) == 1
    fragments = {p.stem for p in (ROOT / "fmae_eval" / "sql" / "internal").glob("*cv_forecasts.sql")}
    assert fragments == {t.cv_fragment for t in TASKS.values()}


def test_every_missing_part_of_a_task_is_refused_by_the_one_requires_mechanism() -> None:
    """Task.requires is the one guard (built, submittable and drawable ask it): each REQUIREMENTS entry names
    a Task field, and a task without that part gets one line naming the task and the command that works."""
    import dataclasses

    from fmae_eval.tasks import REQUIREMENTS

    fields = {f.name for f in dataclasses.fields(TASKS[SINGLE_AGENT])}
    for part, requirement in REQUIREMENTS.items():
        assert requirement.field in fields
        for task in TASKS.values():
            lacking = dataclasses.replace(task, **{requirement.field: type(getattr(task, requirement.field))()})
            with pytest.raises(FmaeError) as refused:
                lacking.requires(part)
            line = str(refused.value)
            assert "\n" not in line and line.startswith(f"the {task.name} task") and f"fmae metrics{task.task_flag}`" in line
            if getattr(task, requirement.field):
                assert task.requires(part) is task


def test_a_part_a_task_names_is_its_modules_and_of_its_type() -> None:
    # the model kinds, the phases and the submission layouts are each read from the module a Task field names
    assert named_part("fmae_eval.exports.womd_submission", "LAYOUT", SubmissionLayout) is LAYOUTS["womd"]
    with pytest.raises(ImportError, match=r"^fmae_eval.tasks: its TASKS must be a Task, found dict$"):
        named_part("fmae_eval.tasks", "TASKS", Task)
    with pytest.raises(ImportError, match=r"^fmae_eval.tasks: its KIND must be a Task, found NoneType$"):
        named_part("fmae_eval.tasks", "KIND", Task)
