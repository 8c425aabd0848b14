-- The rows of ground_truth (schemas/040_ground_truth.sql) of a batch of scenarios, from its own
-- object_states (relations _fmae_scenarios and _fmae_object_states): the focal track's current
-- state and whole future when it has every future step (focal), and every scored track's
-- (object_category 2 or 3) when all the scenario's scored tracks have the current step and every
-- future step (scored); one row per track, with both flags when it is both.
with focal_states as (
    select o.*
    from _fmae_object_states o
    join _fmae_scenarios s on o.scenario_id = s.scenario_id and o.track_id = s.focal_track_id
),

focal_future as (
    select
        scenario_id,
        list(position_x order by timestep) as x,
        list(position_y order by timestep) as y,
        arg_max(heading, timestep) as final_heading
    from focal_states
    where timestep > av2_current_timestep() and timestep <= av2_last_timestep()
    group by scenario_id
    having count(*) = av2_future_num_timesteps()
),

focal as (
    select c.*, f.final_heading, f.x, f.y
    from focal_future f
    join focal_states c on c.scenario_id = f.scenario_id and c.timestep = av2_current_timestep()
),

scored_states as (
    select *
    from _fmae_object_states
    where object_category in (2, 3)
),

scored_tracks as (
    select
        scenario_id,
        track_id,
        count(*) filter (where timestep = av2_current_timestep()) as current_steps,
        count(*) filter (where timestep > av2_current_timestep() and timestep <= av2_last_timestep())
            as future_steps,
        list(position_x order by timestep) filter (
            where timestep > av2_current_timestep() and timestep <= av2_last_timestep()
        ) as x,
        list(position_y order by timestep) filter (
            where timestep > av2_current_timestep() and timestep <= av2_last_timestep()
        ) as y,
        arg_max(heading, timestep) filter (
            where timestep > av2_current_timestep() and timestep <= av2_last_timestep()
        ) as final_heading
    from scored_states
    group by scenario_id, track_id
),

complete as (
    select scenario_id
    from scored_tracks
    group by scenario_id
    having bool_and(current_steps = 1 and future_steps = av2_future_num_timesteps())
),

scored as (
    select c.*, t.final_heading, t.x, t.y
    from scored_tracks t
    join complete using (scenario_id)
    join scored_states c on c.scenario_id = t.scenario_id and c.track_id = t.track_id
        and c.timestep = av2_current_timestep()
)

select
    scenario_id,
    track_id,
    f.scenario_id is not null as focal,
    s.scenario_id is not null as scored,
    coalesce(f.object_type, s.object_type) as object_type,
    coalesce(f.object_category, s.object_category) as object_category,
    coalesce(f.position_x, s.position_x) as current_x,
    coalesce(f.position_y, s.position_y) as current_y,
    coalesce(f.heading, s.heading) as current_heading,
    coalesce(f.velocity_x, s.velocity_x) as current_velocity_x,
    coalesce(f.velocity_y, s.velocity_y) as current_velocity_y,
    coalesce(f.final_heading, s.final_heading) as final_heading,
    coalesce(f.x, s.x) as x,
    coalesce(f.y, s.y) as y
from focal f
full join scored s using (scenario_id, track_id)
