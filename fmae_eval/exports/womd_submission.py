"""WOMD motion challenge submission files (waymo-open-dataset's `MotionChallengeSubmission` proto) in and out.

The schema is the part of the dataset's published `motion_submission.proto` (package
`waymo.open_dataset`, proto2) that a motion challenge submission uses, built in code with the helpers
of fmae_eval/sources/womd/schema.py (no protoc). Fields fmae does not read (the author fields,
`joint_prediction` of the interaction challenge) are kept by protobuf as unknown fields or left unset.

    MotionChallengeSubmission     scenario_predictions 1 (ChallengeScenarioPredictions),
                                  submission_type 2 (UNKNOWN 0, MOTION_PREDICTION 1,
                                  INTERACTION_PREDICTION 2), account_name 3, unique_method_name 4
    ChallengeScenarioPredictions  scenario_id 1 (string); oneof prediction_set:
                                  single_predictions 2 (PredictionSet)
    PredictionSet                 predictions 1 (SingleObjectPrediction)
    SingleObjectPrediction        object_id 1 (int32, the track's id), trajectories 2 (ScoredTrajectory)
    ScoredTrajectory              trajectory 1 (Trajectory), confidence 2 (float)
    Trajectory                    center_x 2, center_y 3 (packed float): 16 positions at 2 Hz, the
                                  scenario's steps 15, 20, ..., 90

fmae stores WOMD forecasts at 10 Hz (80 steps 11..90, womd_predictions). The export writes the stored
positions at steps 15, 20, ..., 90; the import puts the 16 given positions at those steps and fills
the steps between by linear interpolation, from the track's current position (step 10) to step 15 and
between successive samples (docs/womd-submission.md says what that means for the metrics). A
track's confidences are divided by their sum, because the run store keeps each track's modes'
probabilities summing to 1.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from fmae_eval.constants import WOMD_FUTURE_NUM_TIMESTEPS, WOMD_MAX_SCORED_MODES
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.exports.submission_layout import SubmissionLayout, SubmissionProblem
from fmae_eval.files import atomic_write, check_regular
from fmae_eval.ingest.logs.windows import DEFAULT_EGO_TRACK_ID
from fmae_eval.sources.womd.schema import Enums, Fields, Oneofs, build_message_classes
from fmae_eval.tasks import get_task

SAMPLE_EVERY = 5  # 10 Hz steps per 2 Hz sample
SAMPLES = WOMD_FUTURE_NUM_TIMESTEPS // SAMPLE_EVERY  # 16: future steps 5, 10, ..., 80 (scenario steps 15..90)
SAMPLED = np.arange(SAMPLE_EVERY - 1, WOMD_FUTURE_NUM_TIMESTEPS, SAMPLE_EVERY)  # their 0-based places in x / y
MOTION_PREDICTION = 1  # MotionChallengeSubmission.SubmissionType
INT32_MAX = 2**31 - 1

_MESSAGES: Fields = {
    "Trajectory": [("center_x", 2, "float", True, True), ("center_y", 3, "float", True, True)],
    "ScoredTrajectory": [("trajectory", 1, "Trajectory", False, False), ("confidence", 2, "float", False, False)],
    "SingleObjectPrediction": [("object_id", 1, "int32", False, False),
                               ("trajectories", 2, "ScoredTrajectory", True, False)],
    "PredictionSet": [("predictions", 1, "SingleObjectPrediction", True, False)],
    "ChallengeScenarioPredictions": [("scenario_id", 1, "string", False, False),
                                     ("single_predictions", 2, "PredictionSet", False, False)],
    "MotionChallengeSubmission": [
        ("scenario_predictions", 1, "ChallengeScenarioPredictions", True, False),
        ("submission_type", 2, "enum:MotionChallengeSubmission.SubmissionType", False, False),
        ("account_name", 3, "string", False, False), ("unique_method_name", 4, "string", False, False),
    ],
}
_ENUMS: Enums = {("MotionChallengeSubmission", "SubmissionType"): [("UNKNOWN", 0), ("MOTION_PREDICTION", 1),
                                                             ("INTERACTION_PREDICTION", 2)]}
_ONEOF: Oneofs = {"ChallengeScenarioPredictions": ("prediction_set", ("single_predictions",))}


@functools.cache
def submission_class() -> Any:
    """The `MotionChallengeSubmission` message class, built once."""
    return build_message_classes("fmae_womd_motion_submission.proto", _MESSAGES, _ENUMS, _ONEOF)[
        "MotionChallengeSubmission"]


def upsampled(current: float, samples: np.ndarray) -> np.ndarray:
    """(K, 16) positions at future steps 5, 10, ..., 80 -> (K, 80) at steps 1..80: linear between the
    current position (step 0) and the samples."""
    steps = np.arange(1, WOMD_FUTURE_NUM_TIMESTEPS + 1)
    known = np.concatenate([[0], SAMPLED + 1])
    return np.stack([np.interp(steps, known, np.concatenate([[current], s])) for s in samples])


def _scenario_problem(prediction: Any, tracks: dict[str, tuple[float, float]]) -> str | None:
    """Why a scenario's predictions cannot be imported, or None."""
    if prediction.WhichOneof("prediction_set") != "single_predictions":
        return "no single_predictions (the motion challenge's field; joint_prediction is the interaction challenge's)"
    seen: set[int] = set()
    for p in prediction.single_predictions.predictions:
        if str(p.object_id) not in tracks:
            return f"object_id {p.object_id} is not a track to predict of the scenario (womd_ground_truth)"
        if p.object_id in seen:
            return f"object_id {p.object_id} is predicted twice"
        seen.add(p.object_id)
        where = f"object_id {p.object_id}"
        if not 1 <= len(p.trajectories) <= WOMD_MAX_SCORED_MODES:
            return f"{where}: {len(p.trajectories)} trajectories; expected 1 to {WOMD_MAX_SCORED_MODES}"
        for k, t in enumerate(p.trajectories):
            xs, ys = t.trajectory.center_x, t.trajectory.center_y
            if len(xs) != SAMPLES or len(ys) != SAMPLES:
                return (f"{where}, trajectory {k}: {len(xs)} center_x and {len(ys)} center_y; expected {SAMPLES} "
                        "each (2 Hz, steps 15, 20, ..., 90)")
            if not (all(math.isfinite(v) for v in xs) and all(math.isfinite(v) for v in ys)):
                return f"{where}, trajectory {k}: non-finite center_x / center_y"
            if not (math.isfinite(t.confidence) and t.confidence >= 0):
                return f"{where}, trajectory {k}: confidence {t.confidence} is not finite and >= 0"
        if sum(t.confidence for t in p.trajectories) <= 0:
            return f"{where}: every confidence is 0; at least one must be positive"
    if not seen:
        return "no predictions"
    return None


# A track's WOMD object id: its track_id, the SDC's kept id (scenarios.ego_source_id, migration 051) for
# the ego track AV (NULL for a scenario ingested before it). Reads `g` (track_id) and `s` (scenarios).
_OBJECT_ID_SQL = (f"case when g.track_id = '{DEFAULT_EGO_TRACK_ID}' then s.ego_source_id else g.track_id end "
                  "as object_id")


def read_womd_submission(con: duckdb.DuckDBPyConnection, path: Path) -> tuple[pa.Table, list[tuple[str | None, str]]]:
    """The valid scenarios of a MotionChallengeSubmission file as womd_predictions rows, and (scenario id,
    reason) per invalid one; a file that does not parse is one reason with no scenario id. Nothing is
    written."""
    try:
        check_regular(path)  # a FIFO or a device would block the read, or never end
        data = path.read_bytes()
    except OSError as exc:
        raise FmaeError(f"{path}: cannot be read ({first_line(exc)})") from exc
    submission = submission_class()()
    try:
        submission.ParseFromString(data)
    except Exception as exc:  # protobuf's DecodeError (or its C parser's own error type)
        return _rows([]), [(None, f"not a WOMD MotionChallengeSubmission proto ({first_line(exc)})")]
    if not submission.scenario_predictions:
        return _rows([]), [(None, "no scenario_predictions: not a WOMD MotionChallengeSubmission with predictions")]
    ids = sorted({p.scenario_id for p in submission.scenario_predictions})
    tracks: dict[str, dict[str, tuple[float, float]]] = {}  # by WOMD object id (the SDC's for track AV)
    track_of: dict[tuple[str, str], str] = {}  # (scenario, WOMD object id) -> its track_id
    for sid, tid, object_id, cx, cy in con.execute(
            f"select g.scenario_id, g.track_id, {_OBJECT_ID_SQL}, g.current_x, g.current_y from womd_ground_truth g "
            "join scenarios s using (scenario_id) where g.scenario_id in (select unnest($ids))", {"ids": ids}).fetchall():
        tracks.setdefault(sid, {})[object_id] = (cx, cy)
        track_of[sid, object_id] = tid
    problems: list[tuple[str | None, str]] = []
    rows: list[tuple[str, str, int, float, np.ndarray, np.ndarray]] = []
    seen: set[str] = set()
    for prediction in submission.scenario_predictions:
        sid = prediction.scenario_id
        if not sid:
            problems.append((None, "a scenario_predictions entry without a scenario_id"))
            continue
        if sid in seen:  # one problem for the scenario, whatever its first entry was
            problems = [(p, reason) for p, reason in problems if p != sid]
            problems.append((sid, "predicted twice (two scenario_predictions entries)"))
            rows = [r for r in rows if r[0] != sid]
            continue
        seen.add(sid)
        if sid not in tracks:
            problems.append((sid, "unknown scenario id (no WOMD tracks to predict in womd_ground_truth); ingest it "
                                  "first with `fmae ingest womd`"))
            continue
        reason = _scenario_problem(prediction, tracks[sid])
        if reason is not None:
            problems.append((sid, reason))
            continue
        for p in prediction.single_predictions.predictions:
            cx, cy = tracks[sid][str(p.object_id)]
            confidences = np.array([t.confidence for t in p.trajectories], dtype=np.float64)
            xs = upsampled(cx, np.array([list(t.trajectory.center_x) for t in p.trajectories], dtype=np.float64))
            ys = upsampled(cy, np.array([list(t.trajectory.center_y) for t in p.trajectories], dtype=np.float64))
            for k, probability in enumerate(confidences / confidences.sum()):
                rows.append((sid, track_of[sid, str(p.object_id)], k, float(probability), xs[k], ys[k]))
    return _rows(rows), problems


def _rows(rows: list[tuple[str, str, int, float, np.ndarray, np.ndarray]]) -> pa.Table:
    """womd_predictions rows (PREDICTION_COLUMNS) of (scenario, track, mode, probability, x, y) tuples."""

    def steps(values: list[np.ndarray]) -> pa.FixedSizeListArray:
        flat = np.concatenate(values) if values else np.zeros(0)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), WOMD_FUTURE_NUM_TIMESTEPS)

    return pa.table({
        "scenario_id": pa.array([r[0] for r in rows], pa.string()),
        "track_id": pa.array([r[1] for r in rows], pa.string()),
        "mode": pa.array([r[2] for r in rows], pa.int8()),
        "probability": pa.array([r[3] for r in rows], pa.float64()),
        "x": steps([r[4] for r in rows]),
        "y": steps([r[5] for r in rows]),
    })


def write_womd_submission(con: duckdb.DuckDBPyConnection, run: str, table: str, out: Path) -> int:
    """Run `run` of `table` (womd_predictions) written to `out` as a MotionChallengeSubmission (atomically):
    per scenario, track and mode (in stored order) the positions at steps 15, 20, ..., 90 and the
    probability as confidence; returns the scenarios written. FmaeError when a track id is not a WOMD
    object id (an int32; the SDC's track AV has its kept id, scenarios.ego_source_id, except in a scenario
    ingested before migration 051)."""
    found = con.execute(
        f"select scenario_id, g.track_id, {_OBJECT_ID_SQL}, probability, [x[i + 1] for i in $sampled] as sx, "
        f"[y[i + 1] for i in $sampled] as sy from {table} g left join scenarios s using (scenario_id) "
        "where run = $run order by scenario_id, try_cast(g.track_id as bigint), g.track_id, mode",
        {"run": run, "sampled": [int(i) for i in SAMPLED]}).fetchall()
    if not found:
        raise FmaeError(f"run {run} has no predictions to export")
    submission = submission_class()(submission_type=MOTION_PREDICTION)
    scenarios: dict[str, Any] = {}
    objects: dict[tuple[str, str], Any] = {}
    for sid, tid, object_id, probability, sx, sy in found:
        if not (object_id is not None and object_id.isdigit() and int(object_id) <= INT32_MAX):
            why = ("the SDC's track, of a scenario ingested before fmae kept the SDC's WOMD id: ingest its file "
                   "again with `fmae ingest womd --replace`" if tid == DEFAULT_EGO_TRACK_ID else "an int32")
            raise FmaeError(f"run {run}: track {tid} of scenario {sid} has no WOMD object id ({why}), so the run "
                            "cannot be written as a submission")
        if sid not in scenarios:
            scenarios[sid] = submission.scenario_predictions.add(scenario_id=sid).single_predictions
        if (sid, tid) not in objects:
            objects[sid, tid] = scenarios[sid].predictions.add(object_id=int(object_id))
        scored = objects[sid, tid].trajectories.add(confidence=probability)
        scored.trajectory.center_x.extend(sx)
        scored.trajectory.center_y.extend(sy)
    data = submission.SerializeToString()
    atomic_write(out, lambda tmp: Path(tmp).write_bytes(data))
    return len(scenarios)


def _read_layout(con: duckdb.DuckDBPyConnection, path: Path, task: str) -> tuple[pa.Table, list[SubmissionProblem]]:
    """A WOMD MotionChallengeSubmission proto's rows, the layout's reader."""
    rows, problems = read_womd_submission(con, path)
    return rows, [SubmissionProblem(sid, reason) for sid, reason in problems]


def _write_layout(con: duckdb.DuckDBPyConnection, run: str, out: Path, task: str) -> int:
    """A run written as a WOMD MotionChallengeSubmission proto, the layout's writer."""
    return write_womd_submission(con, run, get_task(task).predictions_table, out)


LAYOUT = SubmissionLayout(_read_layout, _write_layout)
"""WOMD's submission layout (Task.submission_layout "womd"): its MotionChallengeSubmission proto, 2 Hz
(docs/womd-submission.md); fmae_eval/exports/submission.py LAYOUTS reads it from here."""
