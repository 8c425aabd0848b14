-- Per multi-agent run of `runs` and scenario it scored (`metrics_view`: Task.scenario_metrics, one row
-- per scored scenario with its best_mode): the scored actors (`truth_view`: Task.ground_truth) whose
-- forecasts (`predictions_view`: Task.predictions_table) collide in the best world, the rows of `fmae metrics --task multi-agent --metrics
-- collisions` (ActorCR6 = collided actors / actors). The rule is av2's compute_world_collisions: an
-- actor collides in a world when, at any future step, its forecast position is closer than
-- `threshold_m` (av2's default: 1.0 m, strictly less) to the forecast position of any other scored
-- actor of the same world at the same step. Only the scored tracks' forecasts (the ones the world is
-- scored on); `scenarios`: only these scenario ids when given. The best world's flags are computed as
-- its rows are written (joint_predictions.collides, null at the other worlds, by the actor_collisions macro at
-- fmae_eval/vocabulary.py AV2_COLLISION_THRESHOLD_M: fmae_eval/database/mode_scores.py) and read here at
-- the best world; `threshold_m` is that threshold, kept in the signature for the callers.
create or replace macro world_collisions(metrics_view, predictions_view, truth_view, runs, threshold_m,
                                         scenarios := NULL) as table
select m.run, m.scenario_id, count(*) filter (where p.collides) as collided_actors
from query_table(metrics_view) m
join query_table(predictions_view) p on p.run = m.run and p.scenario_id = m.scenario_id and p.mode = m.best_mode
semi join query_table(truth_view) g on g.scenario_id = p.scenario_id and g.track_id = p.track_id
where list_contains(runs, m.run)
    and (scenarios is null or m.scenario_id in (select unnest(scenarios)))
group by m.run, m.scenario_id;
