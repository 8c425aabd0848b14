"""SQL metrics against the av2 reference loop, side by side on one database file.

`python bench/metrics_bench.py [--scenarios 25000] [--modes 6]` builds a database with that many
scored scenarios (random ground truth and forecasts, written through the real tables and
`write_run`), then times, in the same run:

- the SQL path: `compute_metrics` (queries/metrics.sql) overall and for every slice;
- the per-mode error step that `write_run` runs once per run (fmae_eval/sql/internal/prediction_errors.sql,
  `fmae_eval.sql.prediction_errors`);
- the reference path: fetching the arrays from the same file and looping over av2's
  compute_ade / compute_fde / compute_is_missed_prediction / compute_brier_fde.

It checks the two paths agree, and prints times and ratios with the machine.

`--families` (default on; `--no-families` skips it) then times the metric families beyond the
leaderboard (`compute_metrics(..., choice=MetricChoice(...))`, `fmae metrics --metrics`) overall and for
every slice, each beside the leaderboard's time of the same slice: horizons (K = 1, 3, 6 at 1, 3, 6 s),
horizons at the full future alone (6 s: no per-step displacements to compute), brier (K = 1, 3, 6),
drivable (K = 1, 3, 6: the share of forecasts leaving each scenario's drivable area, a corridor around its
ground truth, `drivable_corridors`), all of them with the leaderboard in one query, calibration (ECE) and
overlap (over `--other-agents` other tracks per scenario, default 8, written into object_states for it);
it prints `/proc/loadavg` before and after. The write time includes the drivable-area flags (NumPy
point-in-polygon, fmae_eval/scoring.py), timed again alone at the end. The multi-agent families
(calibration of joint worlds, collisions, the actor_type slice): bench/multiagent_metrics_bench.py --families.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_ade,
    compute_brier_fde,
    compute_fde,
    compute_is_missed_prediction,
)

from fmae_eval import sql
from fmae_eval.constants import (
    AV2_CITY_NAMES,
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_MISS_THRESHOLD_M,
    AV2_SAMPLING_HZ,
    AV2_SCENARIO_NUM_TIMESTEPS,
    XY,
)
from fmae_eval.database.db import connect
from fmae_eval.database.mode_scores import score_modes
from fmae_eval.metrics import SLICES, compute_metrics
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from fmae_eval.scoring import fresh_drivable_flags
from fmae_eval.tasks import SINGLE_AGENT, TASKS
from fmae_eval.vocabulary import LEADERBOARD, MetricChoice

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import Before, interleaved, interleaved_scores, load_average, per_scenario_differences  # noqa: E402


def synthetic_ground_truth(con, rng: np.random.Generator, num: int,
                           origin_spread_m: float = 0.0) -> tuple[list[str], np.ndarray]:
    """`num` val scenarios of one focal vehicle on a gentle curve written into `scenarios` and
    `ground_truth` (rows of `focal_ground_truth`); returns their ids and the (num, 60, 2) futures. With `origin_spread_m`
    the current positions are drawn in +-that range (city coordinates are large), else at 0."""
    ids = [f"{i:08d}-bench" for i in range(num)]
    t = np.arange(1, AV2_FUTURE_NUM_TIMESTEPS + 1) / AV2_SAMPLING_HZ
    speed = rng.uniform(0, 20, num)
    heading = rng.uniform(-np.pi, np.pi, num)
    curvature = rng.normal(scale=0.05, size=num)
    angle = heading[:, None] + curvature[:, None] * speed[:, None] * t
    origin = (rng.uniform(-origin_spread_m, origin_spread_m, (num, 1, XY)) if origin_spread_m
              else np.zeros((num, 1, XY)))
    gt = origin + np.cumsum(np.stack([np.cos(angle), np.sin(angle)], -1) * speed[:, None, None] / AV2_SAMPLING_HZ,
                            axis=1)
    now = dt.datetime.now()
    scenarios = pa.table({
        "scenario_id": ids, "split": ["val"] * num, "city": [AV2_CITY_NAMES[i % 6] for i in range(num)],
        "focal_track_id": ["focal"] * num, "source": ["av2"] * num, "source_uri": ["bench"] * num,
        "num_timesteps": [AV2_SCENARIO_NUM_TIMESTEPS] * num, "num_tracks": [1] * num, "num_lane_segments": [0] * num,
        "ingested_at": pa.array([now] * num, pa.timestamp("us")),
    })
    fixed = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), AV2_FUTURE_NUM_TIMESTEPS)  # noqa: E731
    truth = pa.table({  # ground_truth rows of the focal track alone (no other scored track)
        "scenario_id": ids, "track_id": ["focal"] * num, "focal": [True] * num, "scored": [False] * num,
        "object_type": ["vehicle"] * num, "object_category": pa.array([3] * num, pa.int8()),
        "current_x": origin[:, 0, 0], "current_y": origin[:, 0, 1], "current_heading": heading,
        "current_velocity_x": speed * np.cos(heading), "current_velocity_y": speed * np.sin(heading),
        "final_heading": angle[:, -1], "x": fixed(gt[..., 0]), "y": fixed(gt[..., 1]),
    })
    con.register("s", scenarios)
    con.execute(f"insert into scenarios ({', '.join(scenarios.column_names)}) select * from s")
    con.register("g", truth)
    con.execute(f"insert into ground_truth ({', '.join(truth.column_names)}) select * from g")
    return ids, gt


CORRIDOR_HALF_WIDTH_M = 4.0  # the drivable area around each ground truth: a corridor this wide each side


def drivable_corridors(con, ids: list[str], gt: np.ndarray) -> int:
    """One drivable_areas polygon per scenario: a corridor of CORRIDOR_HALF_WIDTH_M each side of the
    ground truth from its start (its left side, then its right side reversed: 2 x 61 vertices), so that
    noisy forecasts leave it now and then. Returns the polygons' vertices in all."""
    path = np.concatenate([np.zeros((len(ids), 1, XY)), gt], axis=1)  # (num, 61, 2) from the current position
    ahead = np.gradient(path, axis=1)
    normal = np.stack([-ahead[..., 1], ahead[..., 0]], -1) / np.maximum(np.hypot(*np.moveaxis(ahead, -1, 0)),
                                                                         1e-6)[..., None]
    left, right = path + CORRIDOR_HALF_WIDTH_M * normal, path - CORRIDOR_HALF_WIDTH_M * normal
    ring = np.concatenate([left, right[:, ::-1]], axis=1)  # (num, 122, 2)
    areas = pa.table({
        "scenario_id": ids, "area_index": pa.array([0] * len(ids), pa.int32()), "area_id": pa.array([1] * len(ids)),
        "x": pa.array(list(ring[..., 0]), pa.list_(pa.float64())), "y": pa.array(list(ring[..., 1]),
                                                                                 pa.list_(pa.float64())),
        "holes_x": pa.array([[]] * len(ids), pa.list_(pa.list_(pa.float64()))),
        "holes_y": pa.array([[]] * len(ids), pa.list_(pa.list_(pa.float64()))),
    })
    con.register("d", areas)
    con.execute(f"insert into drivable_areas ({', '.join(areas.column_names)}) select * from d")
    return int(ring.shape[0] * ring.shape[1])


def build(db: Path, num: int, modes: int, other_agents: int = 0, focal_states: bool = False) -> tuple[float, float, float]:
    """The database: ground truth, drivable corridors, `other_agents` other tracks and (`focal_states`) the
    focal track's states at 3 s and 6 s, then the run (write_run computes the per-mode scores from all of
    them). Returns the seconds of write_run, of the other agents' rows and of the focal states' rows."""
    rng = np.random.default_rng(0)
    con = connect(db)
    ids, gt = synthetic_ground_truth(con, rng, num)
    drivable_corridors(con, ids, gt)  # before the run: write_run computes leaves_drivable with the errors
    con.close()
    agents_seconds = add_other_agents(db, other_agents) if other_agents else 0.0
    states_seconds = add_focal_states(db) if focal_states else 0.0
    con = connect(db)
    noise = rng.normal(scale=rng.uniform(0.2, 3.0, (num, modes, 1, 1)), size=(num, modes, AV2_FUTURE_NUM_TIMESTEPS, XY)).cumsum(axis=2) * 0.2
    forecasts = gt[:, None] + noise
    probabilities = rng.dirichlet(np.ones(modes), size=num)
    rows = predictions_table(ids, ["focal"] * num, forecasts, probabilities)
    start = time.perf_counter()
    write_run(con, RunInfo("bench", "submission"), rows)
    write_seconds = time.perf_counter() - start
    con.close()
    return write_seconds, agents_seconds, states_seconds


def reference_loop(db: Path) -> tuple[float, float, dict[str, float]]:
    start = time.perf_counter()
    con = connect(db, read_only=True)
    preds = con.sql("select scenario_id, mode, probability, x, y from predictions where run = 'bench' "
                    "order by scenario_id, mode").fetchnumpy()
    truth = con.sql("select scenario_id, x, y from focal_ground_truth order by scenario_id").fetchnumpy()
    con.close()
    num = len(truth["scenario_id"])
    modes = len(preds["mode"]) // num
    forecasts = np.stack([np.stack(preds["x"]), np.stack(preds["y"])], -1).reshape(num, modes, AV2_FUTURE_NUM_TIMESTEPS, XY)
    probabilities = preds["probability"].reshape(num, modes)
    gts = np.stack([np.stack(truth["x"]), np.stack(truth["y"])], -1)
    fetched = time.perf_counter()
    totals = dict.fromkeys(["minADE6", "minFDE6", "MR6", "brier_minFDE6"], 0.0)
    for forecast, gt, probability in zip(forecasts, gts, probabilities):
        ade = compute_ade(forecast, gt)
        fde = compute_fde(forecast, gt)
        missed = compute_is_missed_prediction(forecast, gt, miss_threshold_m=AV2_MISS_THRESHOLD_M)
        brier = compute_brier_fde(forecast, gt, probability)
        best = int(np.argmin(fde))
        totals["minADE6"] += ade[best]
        totals["minFDE6"] += fde[best]
        totals["MR6"] += missed[best]
        totals["brier_minFDE6"] += brier[best]
    done = time.perf_counter()
    return fetched - start, done - fetched, {k: v / num for k, v in totals.items()}


def add_other_agents(db: Path, num_agents: int) -> float:
    """`num_agents` other tracks per scenario in object_states over the 60 future steps (what the overlap
    family reads): random walks starting 2-30 m from the focal track's path, pedestrians, cyclists and
    vehicles in turn; returns the seconds the rows took to write."""
    rng = np.random.default_rng(1)
    con = connect(db)
    truth = con.sql("select scenario_id, x, y from focal_ground_truth order by scenario_id").fetchnumpy()
    ids = truth["scenario_id"]
    gts = np.stack([np.stack(truth["x"]), np.stack(truth["y"])], -1)  # (S, 60, 2)
    start = time.perf_counter()
    kinds = ("pedestrian", "cyclist", "vehicle")
    for agent in range(num_agents):
        offset = rng.uniform(2, 30, (len(ids), 1, 1)) * rng.choice([-1.0, 1.0], (len(ids), 1, XY))
        xy = gts + offset + np.cumsum(rng.normal(scale=0.2, size=gts.shape), axis=1)
        steps = AV2_FUTURE_NUM_TIMESTEPS
        rows = pa.table({
            "scenario_id": np.repeat(ids, steps), "track_id": [f"other{agent}"] * (len(ids) * steps),
            "timestep": pa.array(np.tile(np.arange(50, 50 + steps), len(ids)), pa.int16()),
            "observed": pa.array(np.zeros(len(ids) * steps, bool)),
            "object_type": [kinds[agent % 3]] * (len(ids) * steps),
            "object_category": pa.array(np.ones(len(ids) * steps, np.int8)),
            "position_x": xy[..., 0].reshape(-1), "position_y": xy[..., 1].reshape(-1),
            "heading": np.zeros(len(ids) * steps), "velocity_x": np.zeros(len(ids) * steps),
            "velocity_y": np.zeros(len(ids) * steps),
            "row_index": pa.array(np.arange(len(ids) * steps, dtype=np.int32)),
        })
        con.register("agents", rows)
        con.execute("insert into object_states select * from agents")
        con.unregister("agents")
    seconds = time.perf_counter() - start
    con.close()
    return seconds


def add_focal_states(db: Path, steps: tuple[int, ...] = (30, 60)) -> float:
    """The focal track's object_states rows at future `steps` (what the map family reads: its heading at
    3 s and 6 s, its speed at 6 s), heading and velocity from the ground truth's differences; returns the
    seconds the rows took to write."""
    con = connect(db)
    truth = con.sql("select scenario_id, current_x, current_y, x, y from focal_ground_truth "
                    "order by scenario_id").fetchnumpy()
    ids = truth["scenario_id"]
    path = np.concatenate([np.stack([truth["current_x"], truth["current_y"]], -1)[:, None],
                           np.stack([np.stack(truth["x"]), np.stack(truth["y"])], -1)], axis=1)  # (S, 61, 2)
    start = time.perf_counter()
    for step in steps:
        d = (path[:, step] - path[:, step - 1]) * AV2_SAMPLING_HZ
        n = len(ids)
        rows = pa.table({
            "scenario_id": ids, "track_id": ["focal"] * n,
            "timestep": pa.array(np.full(n, 49 + step), pa.int16()), "observed": pa.array(np.zeros(n, bool)),
            "object_type": ["vehicle"] * n, "object_category": pa.array(np.full(n, 3, np.int8)),
            "position_x": path[:, step, 0], "position_y": path[:, step, 1], "heading": np.arctan2(d[:, 1], d[:, 0]),
            "velocity_x": d[:, 0], "velocity_y": d[:, 1], "row_index": pa.array(np.zeros(n, np.int32)),
        })
        con.register("focal_states", rows)
        con.execute("insert into object_states select * from focal_states")
        con.unregister("focal_states")
    seconds = time.perf_counter() - start
    con.close()
    return seconds


def best_of(fn, repeats: int = 3) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


FAMILY_CHOICES: dict[str, MetricChoice] = {
    "horizons 1,3,6 s": MetricChoice(families=("horizons",), ks=(1, 3, 6), horizons_s=(1.0, 3.0, 6.0)),
    "horizons 6 s": MetricChoice(families=("horizons",), ks=(1, 3, 6), horizons_s=(6.0,)),
    "brier": MetricChoice(families=("brier",), ks=(1, 3, 6)),
    "drivable": MetricChoice(families=("drivable",), ks=(1, 3, 6)),
    "all + leaderboard": MetricChoice(families=(LEADERBOARD, "horizons", "brier", "drivable"), ks=(1, 3, 6),
                                      horizons_s=(1.0, 3.0, 6.0)),
    "calibration": MetricChoice(families=("calibration",)),
    "overlap": MetricChoice(families=("overlap",)),
    "map": MetricChoice(families=("map",)),
}
"""The families the bench times (`fmae metrics --metrics ...`), by label."""


def time_mode_scores(db: Path) -> float:
    """Seconds of the per-mode scores of the bench run alone (`score_modes`, as write_run runs it), in a
    transaction rolled back."""
    con = connect(db)
    try:
        con.execute("begin transaction")
        start = time.perf_counter()
        score_modes(con, TASKS[SINGLE_AGENT], "run = 'bench'")
        seconds = time.perf_counter() - start
        con.execute("rollback")
    finally:
        con.close()
    return seconds


def time_families(con, sql_times: dict[str, float], repeats: int = 2, before: Before | None = None,
                  only: tuple[str, ...] = ()) -> None:
    """Each FAMILY_CHOICES entry overall and per slice, printed beside the leaderboard's time of the slice;
    with `before`, the old SQL too, interleaved (old, new, old, new: best of each), and how many values differ;
    `only`: the entries whose families include one of these (all when empty)."""
    print(f"load average before the families: {load_average()}")
    if before is not None:
        before.define(con)
    for label, choice in FAMILY_CHOICES.items():
        if only and not set(only) & set(choice.families):
            continue
        for slice_name in SLICES:
            run = lambda s=slice_name, c=choice: compute_metrics(con, ["bench"], s, choice=c)  # noqa: E731
            if before is None:
                seconds, _ = best_of(run, repeats)
                print(f"family {label:18s} --by {slice_name:15s} {seconds * 1000:7.1f} ms   "
                      f"(leaderboard {sql_times[slice_name] * 1000:6.1f} ms)")
                continue
            old_s, new_s, differ, largest = interleaved(run, before, repeats)
            print(f"family {label:18s} --by {slice_name:15s} before {old_s * 1000:7.1f} ms  now "
                  f"{new_s * 1000:7.1f} ms  ({old_s / new_s:5.1f}x; leaderboard "
                  f"{sql_times[slice_name] * 1000:6.1f} ms; {differ} values differ, largest {largest:.3g}; "
                  f"load {load_average()})")
        if before is not None:
            rows, differ = per_scenario_differences(con, TASKS[SINGLE_AGENT], ["bench"], choice, before)
            print(f"family {label:18s} per-scenario rows before and now: {differ} values of {rows} rows differ bitwise")
    print(f"load average after the families: {load_average()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=25_000)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--families", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the metric families beyond the leaderboard (--metrics horizons, brier)")
    parser.add_argument("--other-agents", type=int, default=8,
                        help="other tracks per scenario in object_states, over the future (the overlap family's)")
    parser.add_argument("--before", metavar="REV", default="",
                        help="also time the families' SQL of git revision REV (e.g. main), interleaved with the "
                             "current one on the same database, and check both give the same numbers")
    parser.add_argument("--only", metavar="FAMILY,...", default="",
                        help="time only the FAMILY_CHOICES entries with one of these families (e.g. overlap,map)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    with tempfile.TemporaryDirectory(prefix="fmae-metrics-bench-") as tmp:
        db = Path(tmp) / "bench.duckdb"
        write_seconds, agents_seconds, states_seconds = build(
            db, args.scenarios, args.modes, args.other_agents if args.families else 0, args.families)
        if args.families and args.other_agents:
            print(f"{args.other_agents} other agents x {AV2_FUTURE_NUM_TIMESTEPS} steps per scenario in object_states "
                  f"({agents_seconds:.1f} s to write)")
        if args.families:
            print(f"focal track states at 3 s and 6 s in object_states, the map family's ({states_seconds:.1f} s "
                  "to write)")
        scores_seconds = time_mode_scores(db)
        print(f"per-mode scores alone (overlaps_agents, map_matched: score_modes, what write_run runs once per run): "
              f"{scores_seconds:.2f} s, {scores_seconds / args.scenarios * 1000:.3f} ms per scenario")
        if args.before:
            old_s, new_s = interleaved_scores(db, TASKS[SINGLE_AGENT], "run = 'bench'", {}, Before(args.before))
            print(f"per-mode scores with {args.before}'s macros and now, interleaved: {old_s / args.scenarios * 1000:.3f} "
                  f"and {new_s / args.scenarios * 1000:.3f} ms per scenario (load {load_average()})")
        print(f"{args.scenarios} scenarios x {args.modes} modes x {AV2_FUTURE_NUM_TIMESTEPS} steps")
        print(f"write_run incl. per-mode errors in SQL: {write_seconds:.3f} s (once per run)")
        con = connect(db, read_only=True)
        sql_times = {}
        for slice_name in SLICES:
            sql_times[slice_name], result = best_of(lambda slice_name=slice_name: compute_metrics(con, ["bench"], slice_name))
        overall = compute_metrics(con, ["bench"]).to_pylist()[0]
        errors_sql = sql.prediction_errors(TASKS[SINGLE_AGENT]).replace("staged_predictions",
                                                                        "(select * from predictions)")
        error_step, _ = best_of(lambda: con.sql(f"select count(*), sum(ade_m) from ({errors_sql})").fetchall())
        if args.families:
            time_families(con, sql_times, before=Before(args.before) if args.before else None,
                          only=tuple(f for f in args.only.split(",") if f))
        drivable_step, _ = best_of(lambda: fresh_drivable_flags(con), 1)
        con.close()
        fetch, loop, reference = min((reference_loop(db) for _ in range(3)), key=lambda r: r[0] + r[1])
        for name, value in reference.items():
            assert abs(overall[name] - value) < 1e-6, (name, overall[name], value)
        print(f"reference: fetch arrays {fetch:.3f} s + av2 loop {loop:.3f} s = {fetch + loop:.3f} s")
        for slice_name, seconds in sql_times.items():
            print(f"SQL metrics --split {slice_name:15s} {seconds * 1000:7.1f} ms   "
                  f"{(fetch + loop) / seconds:6.1f}x faster than fetch+loop, {loop / seconds:6.1f}x than the loop alone")
        print(f"per-mode error step alone (SQL, recomputed from scratch): {error_step * 1000:.1f} ms; overall metrics "
              f"including it: {(fetch + loop) / (error_step + sql_times['overall']):.1f}x faster than fetch+loop")
        print(f"drivable-area flags alone (NumPy point-in-polygon, every mode of every scenario, recomputed as fmae check "
              f"does; write_run computes them once per run): {drivable_step:.2f} s")
        print("SQL and av2 agree to 1e-6 on minADE6, minFDE6, MR6, brier_minFDE6")


if __name__ == "__main__":
    main()
