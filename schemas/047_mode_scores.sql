-- Per forecast row, what the metric families beyond the leaderboard read of each mode, computed once as
-- the rows are written instead of from the x / y arrays on every query (the per-mode scores of
-- fmae_eval/database/mode_scores.py MODE_SCORES, each a write-time macro of schemas/macros/): written
-- with ade_m / fde_m by the run store, again when a re-ingest replaces the scenario, checked by
-- `fmae check` (mode_scores_current); the rows already stored are filled in by this migration's
-- backfill (fmae_eval/database/schema.py BACKFILLS). Null where the row has no ground truth.
--
-- predictions.overlaps_agents: the mode overlaps another agent's ground truth at some future step
-- (nominal disc footprints by object type: schemas/macros/mode_overlaps.sql), read for the most likely
-- mode by the overlap family (focal_overlaps).
alter table predictions add column if not exists overlaps_agents boolean;
-- predictions.map_matched: per horizon of the map family (3 s, 6 s: AV2_MAP_HORIZONS_S, in that order),
-- whether the mode is within WOMD's speed-scaled lateral / longitudinal thresholds of the ground truth
-- (schemas/macros/mode_map_matches.sql); an element is null where the focal track has no object_states
-- row at that step (not measured).
alter table predictions add column if not exists map_matched boolean[];
-- joint_predictions.collides: the scored track's forecast in this joint world comes closer than av2's
-- collision threshold (1.0 m) to another scored track's forecast of the same world at some future step
-- (schemas/macros/actor_collisions.sql), read at the best world by the collisions family (world_collisions).
alter table joint_predictions add column if not exists collides boolean;
