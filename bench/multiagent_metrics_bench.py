"""Multi-agent SQL metrics over 25,000 scenarios against the av2 reference loop, on one database file.

`python bench/multiagent_metrics_bench.py [--scenarios 25000] [--modes 6] [--runs 1]` builds a
database with that many scenarios of 2 to 4 scored tracks each (3 on average; random ground
truth and joint forecasts written through the real tables: scenarios and ground_truth rows as
ingest writes them, the runs through `write_run` into joint_predictions), then times, in the same run:

- the SQL path: `compute_metrics(..., task="multi-agent")` (queries/multiagent_metrics.sql over
  the joint_scenario_metrics view) overall and for every slice, best of 3, all runs at once;
- the reference path: fetching the arrays from the same file and looping over av2's
  compute_world_ade / compute_world_fde / compute_world_misses / compute_world_brier_fde.

It checks the two agree to 1e-6, and prints the times, the ratios, the machine and its load
(the goal: under 1 s per slice; the slices include actor_type, over the actors' rows). `--families`
(default on) also times the calibration (joint-world ECE) and collisions (ActorCR6) families per slice.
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
    compute_world_ade,
    compute_world_brier_fde,
    compute_world_fde,
    compute_world_misses,
)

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
from fmae_eval.tasks import MULTI_AGENT, TASKS
from fmae_eval.vocabulary import SLICE_BY_NAME, MetricChoice

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import Before, interleaved, interleaved_scores, load_average, per_scenario_differences  # noqa: E402

MIN_TRACKS, MAX_TRACKS = 2, 4  # scored tracks per scenario (focal included)


def _fixed(values: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), AV2_FUTURE_NUM_TIMESTEPS)


def build(db: Path, num: int, modes: int, runs: int) -> tuple[int, float]:
    """Writes the database; returns (scored tracks, seconds of the runs' write_run)."""
    rng = np.random.default_rng(0)
    con = connect(db)
    ids = [f"{i:08d}-bench" for i in range(num)]
    tracks_per = rng.integers(MIN_TRACKS, MAX_TRACKS + 1, num)
    total = int(tracks_per.sum())
    scenario_of = np.repeat(np.arange(num), tracks_per)
    track_index = np.concatenate([np.arange(k) for k in tracks_per])
    track_ids = np.where(track_index == 0, "focal", np.char.add("t", track_index.astype(str)))
    t = np.arange(1, AV2_FUTURE_NUM_TIMESTEPS + 1) / AV2_SAMPLING_HZ
    speed = rng.uniform(0, 20, total)
    heading = rng.uniform(-np.pi, np.pi, total)
    start_xy = rng.uniform(-50, 50, (total, XY))
    curvature = rng.normal(scale=0.05, size=total)
    angle = heading[:, None] + curvature[:, None] * speed[:, None] * t
    gt = start_xy[:, None] + np.cumsum(
        np.stack([np.cos(angle), np.sin(angle)], -1) * speed[:, None, None] / AV2_SAMPLING_HZ, axis=1)
    now = dt.datetime.now()
    scenarios = pa.table({
        "scenario_id": ids, "split": ["val"] * num, "city": [AV2_CITY_NAMES[i % 6] for i in range(num)],
        "focal_track_id": ["focal"] * num, "source": ["av2"] * num, "source_uri": ["bench"] * num,
        "num_timesteps": [AV2_SCENARIO_NUM_TIMESTEPS] * num, "num_tracks": tracks_per.tolist(),
        "num_lane_segments": [0] * num, "ingested_at": pa.array([now] * num, pa.timestamp("us")),
    })
    object_types = np.array(["vehicle", "pedestrian", "cyclist"])[rng.integers(0, 3, total)]
    focal = track_index == 0
    truth = pa.table({  # ground_truth: every track scored, the focal one also focal
        "scenario_id": np.array(ids, dtype=object)[scenario_of], "track_id": track_ids, "focal": focal,
        "scored": np.ones(total, dtype=bool), "object_type": object_types,
        "object_category": pa.array(np.where(focal, 3, 2).astype(np.int8)),
        "current_x": start_xy[:, 0], "current_y": start_xy[:, 1], "current_heading": heading,
        "current_velocity_x": speed * np.cos(heading), "current_velocity_y": speed * np.sin(heading),
        "final_heading": angle[:, -1], "x": _fixed(gt[..., 0]), "y": _fixed(gt[..., 1]),
    })
    for name, table in (("scenarios", scenarios), ("ground_truth", truth)):
        con.register("staged", table)
        con.execute(f"insert into {name} ({', '.join(table.column_names)}) select * from staged")
        con.unregister("staged")
    write_seconds = 0.0
    for r in range(runs):
        noise = rng.normal(scale=rng.uniform(0.2, 3.0, (total, modes, 1, 1)),
                           size=(total, modes, AV2_FUTURE_NUM_TIMESTEPS, XY)).cumsum(axis=2) * 0.2
        probabilities = rng.dirichlet(np.ones(modes), size=num)[scenario_of]  # one per world, on every track
        rows = predictions_table(np.array(ids, dtype=object)[scenario_of].tolist(), track_ids.tolist(),
                                 gt[:, None] + noise, probabilities)
        start = time.perf_counter()
        write_run(con, RunInfo(f"bench{r}", "submission", task=MULTI_AGENT), rows)
        write_seconds += time.perf_counter() - start
    con.close()
    return total, write_seconds


def reference_loop(db: Path, run: str) -> tuple[float, float, dict[str, float]]:
    start = time.perf_counter()
    con = connect(db, read_only=True)
    preds = con.sql("select scenario_id, track_id, mode, probability, x, y from joint_predictions "
                    "where run = $run order by scenario_id, track_id, mode", params={"run": run}).fetchnumpy()
    truth = con.sql("select scenario_id, track_id, x, y from scored_ground_truth order by scenario_id, track_id"
                    ).fetchnumpy()
    con.close()
    modes = int(preds["mode"].max()) + 1
    forecasts = np.stack([np.stack(preds["x"]), np.stack(preds["y"])], -1).reshape(-1, modes, AV2_FUTURE_NUM_TIMESTEPS, XY)
    probabilities = preds["probability"].reshape(-1, modes)
    gts = np.stack([np.stack(truth["x"]), np.stack(truth["y"])], -1)
    _, first, counts = np.unique(truth["scenario_id"], return_index=True, return_counts=True)
    fetched = time.perf_counter()
    totals = dict.fromkeys(["AvgMinADE6", "AvgMinFDE6", "AvgBrierMinFDE6"], 0.0)
    missed = actors = 0
    for begin, count in zip(first, counts):
        world, gt, p = forecasts[begin:begin + count], gts[begin:begin + count], probabilities[begin]
        fde = compute_world_fde(world, gt)
        best = int(np.argmin(fde))
        totals["AvgMinADE6"] += compute_world_ade(world, gt)[best]
        totals["AvgMinFDE6"] += fde[best]
        totals["AvgBrierMinFDE6"] += compute_world_brier_fde(world, gt, p)[best]
        missed += int(compute_world_misses(world, gt, miss_threshold_m=AV2_MISS_THRESHOLD_M)[:, best].sum())
        actors += int(count)
    done = time.perf_counter()
    result = {k: v / len(first) for k, v in totals.items()} | {"ActorMR6": missed / actors}
    return fetched - start, done - fetched, result


def best_of(fn, repeats: int = 3) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def time_mode_scores(db: Path, runs: list[str]) -> float:
    """Seconds of the per-mode scores of the runs alone (`score_modes`: joint_predictions.collides, as write_run
    runs it), in a transaction rolled back."""
    con = connect(db)
    try:
        con.execute("begin transaction")
        start = time.perf_counter()
        score_modes(con, TASKS[MULTI_AGENT], "list_contains($runs, run)", {"runs": runs})
        seconds = time.perf_counter() - start
        con.execute("rollback")
    finally:
        con.close()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=25_000)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--runs", type=int, default=1, help="runs scored together (run comparison)")
    parser.add_argument("--families", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the multi-agent families (--metrics calibration, collisions) per slice")
    parser.add_argument("--before", metavar="REV", default="",
                        help="also time the families' SQL of git revision REV (e.g. main), interleaved with the "
                             "current one on the same database, and check both give the same numbers")
    args = parser.parse_args()
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load average at start {load}")
    with tempfile.TemporaryDirectory(prefix="fmae-ma-metrics-bench-") as tmp:
        db = Path(tmp) / "bench.duckdb"
        actors, write_seconds = build(db, args.scenarios, args.modes, args.runs)
        print(f"{args.scenarios} scenarios, {actors} scored tracks ({actors / args.scenarios:.2f} per scenario) x "
              f"{args.modes} joint worlds x {AV2_FUTURE_NUM_TIMESTEPS} steps, {args.runs} run(s)")
        print(f"write_run of the run(s): {write_seconds:.3f} s")
        runs = [f"bench{r}" for r in range(args.runs)]
        scores_seconds = time_mode_scores(db, runs)
        print(f"per-mode scores alone (collides: score_modes, what write_run runs once per run): {scores_seconds:.2f} s, "
              f"{scores_seconds / args.scenarios / args.runs * 1000:.3f} ms per scenario")
        if args.before:
            old_s, new_s = interleaved_scores(db, TASKS[MULTI_AGENT], "list_contains($runs, run)", {"runs": runs},
                                              Before(args.before))
            per = args.scenarios * args.runs
            print(f"per-mode scores with {args.before}'s macros and now, interleaved: {old_s / per * 1000:.3f} and "
                  f"{new_s / per * 1000:.3f} ms per scenario (load {load_average()})")
        con = connect(db, read_only=True)
        sql_times = {}
        for slice_name in SLICES:
            sql_times[slice_name], _ = best_of(lambda s=slice_name: compute_metrics(con, runs, s, task=MULTI_AGENT))
        overall = compute_metrics(con, runs, task=MULTI_AGENT).to_pylist()[0]
        before = Before(args.before) if args.before else None
        if before is not None:
            before.define(con)
        if args.families:
            print(f"load average before the families: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
            for family in ("calibration", "collisions"):
                choice = MetricChoice(families=(family,))
                for slice_name in [s for s in SLICES if not SLICE_BY_NAME[s].per_actor]:  # per scenario
                    run = lambda s=slice_name, c=choice: compute_metrics(con, runs, s, task=MULTI_AGENT,  # noqa: E731
                                                                         choice=c)
                    if before is None:
                        seconds, _ = best_of(run, 2)
                        print(f"family {family:12s} --by {slice_name:15s} {seconds * 1000:7.1f} ms   "
                              f"(leaderboard {sql_times[slice_name] * 1000:6.1f} ms)")
                        continue
                    old_s, new_s, differ, largest = interleaved(run, before)
                    print(f"family {family:12s} --by {slice_name:15s} before {old_s * 1000:7.1f} ms  now "
                          f"{new_s * 1000:7.1f} ms  ({old_s / new_s:5.1f}x; leaderboard "
                          f"{sql_times[slice_name] * 1000:6.1f} ms; {differ} values differ, largest {largest:.3g}; "
                          f"load {load_average()})")
                if before is not None:
                    rows, differ = per_scenario_differences(con, TASKS[MULTI_AGENT], runs, choice, before)
                    print(f"family {family:12s} per-scenario rows before and now: {differ} values of {rows} rows "
                          "differ bitwise")
            print(f"load average after the families: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        con.close()
        fetch, loop, reference = min((reference_loop(db, runs[0]) for _ in range(2)), key=lambda r: r[0] + r[1])
        for name, value in reference.items():
            assert abs(overall[name] - value) < 1e-6, (name, overall[name], value)
        print(f"reference (run {runs[0]}): fetch arrays {fetch:.3f} s + av2 compute_world_* loop {loop:.3f} s "
              f"= {fetch + loop:.3f} s")
        for slice_name, seconds in sql_times.items():
            print(f"SQL multi-agent metrics --by {slice_name:15s} {seconds * 1000:7.1f} ms   "
                  f"{'under' if seconds < 1 else 'OVER'} 1 s; {(fetch + loop) * args.runs / seconds:6.1f}x faster "
                  "than fetch+loop")
        print("SQL and av2 agree to 1e-6 on AvgMinADE6, AvgMinFDE6, ActorMR6, AvgBrierMinFDE6")
        print(f"load average at the end: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
