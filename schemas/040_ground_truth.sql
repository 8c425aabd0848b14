-- The one ground-truth table of every task: one row per (scenario, track) that some task scores,
-- with the track's current state (step 49) and its whole future (steps 50..109), written by ingest
-- with the scenario's object_states, from them (fmae_eval/sql/internal/ground_truth.sql). Two flags
-- say which task scores the row, and two views of schemas/views/ keep the relations the tasks
-- (fmae_eval/tasks.py Task.ground_truth) and users read, with their columns and rows unchanged:
--   focal    the scenario's focal track (scenarios.focal_track_id) with its current step and all
--            60 future steps: the single-agent ground truth, the view focal_ground_truth;
--   scored   a scored track (object_category 2 or 3) of a scenario whose scored tracks all have
--            their current step and all 60 future steps: the multi-agent ground truth, the view
--            scored_ground_truth (a scenario with a scored track lacking its future gets no scored
--            row, schemas/026_scored_ground_truth.sql says why).
-- The focal track of an Argoverse 2 scenario is also scored (category 3), so it is one row with
-- both flags; ingest writes no row without a flag. A third task that scores other tracks adds
-- its flag (a migration adding the column), its rows to the ingest fragment and its view.
-- This replaces the tables focal_ground_truth (022) and scored_ground_truth (026): as this
-- migration is applied, their rows are moved here and the two tables dropped
-- (fmae_eval/database/schema.py BACKFILLS, fmae_eval/sql/internal/ground_truth_moved.sql), so an
-- older file keeps its ground truth, and its metrics, without a re-ingest.
create table ground_truth (
    scenario_id          varchar not null,
    track_id             varchar not null,
    focal                boolean not null,  -- a row of focal_ground_truth
    scored               boolean not null,  -- a row of scored_ground_truth
    object_type          varchar not null,  -- at step 49
    object_category      tinyint not null,  -- at step 49
    current_x            double not null,   -- step 49, metres, city frame
    current_y            double not null,
    current_heading      double not null,   -- radians
    current_velocity_x   double not null,   -- metres per second
    current_velocity_y   double not null,
    final_heading        double not null,   -- step 109
    x                    double[60] not null,  -- steps 50..109
    y                    double[60] not null
);
