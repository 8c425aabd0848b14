-- Per row of joint_predictions: that track's average and final displacement errors (metres) in
-- that joint mode against its scored_ground_truth row (fmae_eval/sql/internal/
-- joint_prediction_errors.sql, run when the run is written and again when a re-ingest replaces
-- the ground truth), as predictions.ade_m / fde_m are for the focal track: the multi-agent
-- metrics read them instead of recomputing 60 steps per row on every query. Null where the
-- track has no ground truth. Rows written before this migration get theirs as it is applied
-- (fmae_eval/database/db.py BACKFILLS).
alter table joint_predictions add column ade_m double;
alter table joint_predictions add column fde_m double;
