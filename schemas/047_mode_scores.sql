-- Per forecast row, what the metric families beyond the leaderboard read of each mode, computed once as
-- the rows are written instead of from the x / y arrays on every query (the per-mode scores of
-- fmae_eval/database/mode_scores.py MODE_SCORES, each a write-time macro of schemas/macros/): written
-- with ade_m / fde_m by the run store, again when a re-ingest replaces the scenario, checked by
-- `fmae check` (mode_scores_current); the rows already stored are filled in by this migration's
-- backfill (fmae_eval/database/schema.py BACKFILLS). Null where the row has no ground truth. A score the
-- family reads at one mode alone is stored on that mode's row only (null on the other modes' rows): one
-- mode's work a scenario as a run is written, not K.
--
-- predictions.overlaps_agents: on the most likely mode's row (the highest probability, ties to the first
-- in stored order; null on the others), whether it overlaps another agent's ground truth at some future
-- step (nominal disc footprints by object type: schemas/macros/mode_overlaps.sql), what the overlap
-- family reads (focal_overlaps).
alter table predictions add column if not exists overlaps_agents boolean;
-- predictions.map_matched: per horizon of the map family (3 s, 6 s: AV2_MAP_HORIZONS_S, in that order),
-- whether the mode is within WOMD's speed-scaled lateral / longitudinal thresholds of the ground truth
-- (schemas/macros/mode_map_matches.sql); an element is null where the focal track has no object_states
-- row at that step (not measured).
alter table predictions add column if not exists map_matched boolean[];
-- joint_predictions.collides: on the rows of the best joint world (joint_scenario_metrics.best_mode's rule
-- on the stored fde_m; null on the other worlds' rows), whether the scored track's forecast comes closer
-- than av2's collision threshold (1.0 m) to another scored track's forecast of that world at some future
-- step (schemas/macros/actor_collisions.sql), what the collisions family reads (world_collisions).
alter table joint_predictions add column if not exists collides boolean;
