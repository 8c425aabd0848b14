-- Per single-agent forecast row of `predictions_view` with ground truth in `truth_view` (the focal
-- track's): at each horizon step of `horizon_steps`, whether the mode matches WOMD's definition
-- (within_miss_thresholds of its position at that step against the ground truth there, in the heading of
-- the focal track's object_states row at that step, with that horizon's `lateral_m` / `longitudinal_m`
-- thresholds scaled by the track's current speed: miss_threshold_scale with `speed_bounds_mps` and
-- `speed_scales`), one element per horizon in their order; an element is null where the track has no
-- object_states row at that step (the mode is not measured there). The write-time score
-- predictions.map_matched (schemas/047_mode_scores.sql) that the map family reads (family_map.sql).
-- Rows without ground truth get no row.
create or replace macro mode_map_matches(predictions_view, truth_view, horizon_steps, lateral_m, longitudinal_m,
                                         speed_bounds_mps, speed_scales) as table
with horizons as (
    select
        unnest(range(1, len(horizon_steps) + 1)) as horizon,
        unnest(horizon_steps)::integer as step,
        unnest(lateral_m) as lateral_m,
        unnest(longitudinal_m) as longitudinal_m
),

focal as materialized (
    select g.*
    from query_table(truth_view) g
    where g.scenario_id in (select distinct scenario_id from query_table(predictions_view))
),

truth as materialized (  -- per track and horizon: the ground truth there, its heading, the thresholds and scale
    select
        f.scenario_id, f.track_id, h.horizon, h.step, h.lateral_m, h.longitudinal_m,
        miss_threshold_scale(sqrt(f.current_velocity_x ^ 2 + f.current_velocity_y ^ 2), speed_bounds_mps,
                             speed_scales) as scale,
        f.x[h.step] as gx, f.y[h.step] as gy, o.heading
    from focal f
    cross join horizons h
    left join object_states o
        on o.scenario_id = f.scenario_id and o.track_id = f.track_id and o.timestep = av2_current_timestep() + h.step
)

select
    p.run, p.scenario_id, p.track_id, p.mode,
    list(within_miss_thresholds(p.x[t.step], p.y[t.step], t.gx, t.gy, t.heading, t.lateral_m, t.longitudinal_m,
                                t.scale) order by t.horizon) as matched
from query_table(predictions_view) p
join truth t on t.scenario_id = p.scenario_id and t.track_id = p.track_id
group by p.run, p.scenario_id, p.track_id, p.mode;
