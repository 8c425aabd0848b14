"""Hand-made ground truth for the metrics tests: rows inserted into the real tables."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np

CITIES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")


def add_scenario(con, scenario_id: str, gt: np.ndarray | None, city: str = "austin", focal: str = "focal",
                 object_type: str = "vehicle", current=(0.0, 0.0, 0.0, 1.0, 0.0), final_heading: float = 0.0) -> None:
    """A scenarios row and, when gt (60, 2) is given, its focal_ground_truth row (a focal row of
    ground_truth; the scenario has no multi-agent ground truth)."""
    con.execute(
        "insert into scenarios (scenario_id, split, city, focal_track_id, source, source_uri, num_timesteps, "
        "num_tracks, num_lane_segments, ingested_at) values (?, 'val', ?, ?, 'av2', 'test', 110, 1, 0, ?)",
        [scenario_id, city, focal, dt.datetime.now()],
    )
    if gt is not None:
        cx, cy, heading, vx, vy = current
        con.execute(
            "insert into ground_truth (scenario_id, track_id, focal, scored, object_type, object_category, current_x, "
            "current_y, current_heading, current_velocity_x, current_velocity_y, final_heading, x, y) "
            "values (?, ?, true, false, ?, 3, ?, ?, ?, ?, ?, ?, ?, ?)",
            [scenario_id, focal, object_type, cx, cy, heading, vx, vy, final_heading,
             [float(v) for v in gt[:, 0]], [float(v) for v in gt[:, 1]]],
        )


def db_with_ground_truth(db: Path, num: int) -> tuple[Path, np.ndarray]:
    """A new database with `num` scenarios sc0.. (focal tracks f0..) and random-walk (60, 2) ground truths."""
    from fmae_eval.database.db import connect

    con = connect(db)
    gts = np.random.default_rng(0).normal(size=(num, 60, 2)).cumsum(axis=1)
    for i in range(num):
        add_scenario(con, f"sc{i}", gts[i], focal=f"f{i}")
    con.close()
    return db, gts
