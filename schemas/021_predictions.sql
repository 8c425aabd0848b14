-- One row per forecast mode: positions for the 60 future steps (50..109) in the world (city) frame.
-- ade_m / fde_m are that mode's average and final displacement errors against the focal track's
-- ground truth (fmae_eval/sql/internal/prediction_errors.sql, run when the predictions are
-- written and again when a re-ingest replaces the ground truth); null where the scenario has
-- no ground truth.
create table if not exists predictions (
    run           varchar not null,
    scenario_id   varchar not null,
    track_id      varchar not null,
    mode          tinyint not null,     -- 0-based, in the order the model or file gave
    probability   double not null,
    x             double[60] not null,  -- metres, city frame, steps 50..109
    y             double[60] not null,
    ade_m         double,
    fde_m         double
);
