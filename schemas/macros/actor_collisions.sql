-- Per multi-agent forecast row of `predictions_view` whose track is scored (has a row in `truth_view`):
-- whether the track collides in that joint world, av2's compute_world_collisions rule: at some future
-- step its forecast position is closer than `threshold_m` (av2's default 1.0 m, strictly less) to the
-- forecast position of another scored track of the same world at the same step (both tracks of such a
-- pair collide). The write-time score joint_predictions.collides (schemas/047_mode_scores.sql) that the
-- collisions family reads at the best world (world_collisions). Rows of unscored tracks get no row.
create or replace macro actor_collisions(predictions_view, truth_view, threshold_m) as table
with scored as materialized (
    select p.run, p.scenario_id, p.track_id, p.mode, p.x, p.y
    from query_table(predictions_view) p
    semi join query_table(truth_view) g on g.scenario_id = p.scenario_id and g.track_id = p.track_id
),

pairs as (  -- each pair of tracks of a world (once: a before b) that comes closer than threshold_m at a step
    select a.run, a.scenario_id, a.mode, a.track_id as first_track, b.track_id as second_track
    from scored a
    join scored b on b.run = a.run and b.scenario_id = a.scenario_id and b.mode = a.mode and a.track_id < b.track_id
    where list_bool_or(list_transform(
        list_zip(a.x::double[], a.y::double[], b.x::double[], b.y::double[]),
        lambda s: sqrt((s[1] - s[3]) ^ 2 + (s[2] - s[4]) ^ 2) < threshold_m
    ))
),

collided as (
    select run, scenario_id, mode, first_track as track_id from pairs
    union
    select run, scenario_id, mode, second_track from pairs
)

select s.run, s.scenario_id, s.track_id, s.mode, c.track_id is not null as collides
from scored s
left join collided c using (run, scenario_id, mode, track_id);
