-- The ground truth of the multi-agent metrics: one row per scored track (object_states category
-- 2 scored or 3 focal) of each scenario whose scored tracks all have their current state (step
-- 49) and all 60 future steps (50..109); written by ingest with the scenario's object_states,
-- from them (fmae_eval/sql/internal/scored_ground_truth.sql). The Argoverse 2 leaderboard scores
-- every scored track of every scenario (the dataset gives each one its whole 11 s), so a
-- scenario with a scored track lacking its future cannot be scored as the leaderboard does: it
-- gets no rows here and is left out of the multi-agent metrics whole, never scored on a subset
-- of its tracks (that would choose its best joint world over other actors). On a database
-- ingested before this migration it is filled from object_states as it is applied
-- (fmae_eval/database/db.py BACKFILLS).
create table if not exists scored_ground_truth (
    scenario_id          varchar not null,
    track_id             varchar not null,
    object_type          varchar not null,  -- at step 49
    object_category      tinyint not null,  -- 2 scored, 3 focal (at step 49)
    current_x            double not null,   -- step 49, metres, city frame
    current_y            double not null,
    current_velocity_x   double not null,   -- metres per second
    current_velocity_y   double not null,
    x                    double[60] not null,  -- steps 50..109
    y                    double[60] not null
);
