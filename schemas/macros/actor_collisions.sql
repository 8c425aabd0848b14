-- Per multi-agent forecast row of `predictions_view` whose track is scored (has a row in `truth_view`) in the
-- best world of its run and scenario: whether the track collides in that world, av2's
-- compute_world_collisions rule: at some future step its forecast position is closer than `threshold_m`
-- (av2's default 1.0 m, strictly less) to the forecast position of another scored track of the same world
-- at the same step (both tracks of such a pair collide); no row for the other worlds. The best world is
-- joint_scenario_metrics' best_mode, by the same rule on the rows' stored fde_m: the lowest average FDE
-- over the scored tracks, ties to the lowest mode. The write-time score joint_predictions.collides
-- (schemas/047_mode_scores.sql), set on the best world's rows (null on the others: the collisions family
-- reads that world alone, world_collisions), so a run costs one world's pairs a scenario, not K.
-- `predictions_view` must hold every world of the scenarios it holds, with their fde_m. Rows of unscored
-- tracks get no row.
create or replace macro actor_collisions(predictions_view, truth_view, threshold_m) as table
with scored as materialized (
    select p.run, p.scenario_id, p.track_id, p.mode, p.fde_m, p.x, p.y
    from query_table(predictions_view) p
    semi join query_table(truth_view) g on g.scenario_id = p.scenario_id and g.track_id = p.track_id
),

worlds as (  -- each world's FDE, the average over its scored tracks (av2's compute_world_fde)
    select run, scenario_id, mode, avg(fde_m) as fde
    from scored
    where fde_m is not null
    group by run, scenario_id, mode
),

best as materialized (  -- the scored tracks' rows of the best world
    select s.*
    from scored s
    semi join (
        select run, scenario_id, arg_min(mode, {'fde': fde, 'mode': mode}) as mode
        from worlds
        group by run, scenario_id
    ) b on b.run = s.run and b.scenario_id = s.scenario_id and b.mode = s.mode
),

pairs as (  -- each pair of tracks of a world (once: a before b) that comes closer than threshold_m at a step
    select a.run, a.scenario_id, a.mode, a.track_id as first_track, b.track_id as second_track
    from best a
    join best b on b.run = a.run and b.scenario_id = a.scenario_id and b.mode = a.mode and a.track_id < b.track_id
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
from best s
left join collided c using (run, scenario_id, mode, track_id);
