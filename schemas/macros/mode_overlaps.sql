-- Per single-agent forecast row of `predictions_view` with ground truth in `truth_view` (the focal track's):
-- for the most likely mode of its run, scenario and track (the highest probability, ties to the first
-- mode in stored order: the lowest), whether it overlaps another agent's ground truth at some future
-- step; no row for the other modes. The write-time score predictions.overlaps_agents
-- (schemas/047_mode_scores.sql), set on the most likely mode's row (null on the others: the overlap family
-- reads that mode alone, focal_overlaps), so a run costs one mode's comparisons a scenario, not K.
-- `predictions_view` must hold every mode of the scenarios it holds. Footprints are discs by object type:
-- `types` and `radii_m` (one radius each, metres; `default_radius_m` for another type). At future step s
-- (1..60) the forecast position and the footprint of the focal track's type overlap another track's
-- when that track has a row in object_states at timestep av2_current_timestep() + s (its ground truth;
-- AV2's `observed` flag is false for every future state, so it is not read) and the two centres are
-- closer than the sum of the radii (strictly). Rows without ground truth get no row.
create or replace macro mode_overlaps(predictions_view, truth_view, types, radii_m, default_radius_m) as table
with modes as materialized (
    select
        p.run, p.scenario_id, p.track_id, p.mode, p.x, p.y,
        coalesce(radii_m[list_position(types, g.object_type)], default_radius_m) as radius_m
    from query_table(predictions_view) p
    join query_table(truth_view) g on g.scenario_id = p.scenario_id and g.track_id = p.track_id
    qualify row_number() over (partition by p.run, p.scenario_id, p.track_id order by p.probability desc, p.mode) = 1
),

others as materialized (  -- the other tracks' future states of these scenarios, with their footprints
    select
        o.scenario_id, o.track_id, o.timestep, o.position_x, o.position_y,
        coalesce(radii_m[list_position(types, o.object_type)], default_radius_m) as radius_m
    from object_states o
    where o.timestep > av2_current_timestep()
        and o.scenario_id in (select distinct scenario_id from modes)
),

positions as (
    select
        run, scenario_id, track_id, mode, radius_m,
        unnest(range(1, av2_future_num_timesteps() + 1)) as step,
        unnest(x::double[]) as x,
        unnest(y::double[]) as y
    from modes
),

hits as (
    select distinct l.run, l.scenario_id, l.track_id, l.mode
    from positions l
    join others o
        on o.scenario_id = l.scenario_id
        and o.timestep = av2_current_timestep() + l.step
        and o.track_id <> l.track_id
    where sqrt((o.position_x - l.x) ^ 2 + (o.position_y - l.y) ^ 2) < l.radius_m + o.radius_m
)

select m.run, m.scenario_id, m.track_id, m.mode, h.run is not null as overlaps
from modes m
left join hits h using (run, scenario_id, track_id, mode);
