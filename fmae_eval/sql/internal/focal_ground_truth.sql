-- The focal track's current state and its whole future, from a batch's own object_states
-- (relations _fmae_scenarios and _fmae_object_states); scenarios without every future step
-- get no row.
insert into focal_ground_truth (
    scenario_id, track_id, object_type, current_x, current_y, current_heading, current_velocity_x,
    current_velocity_y, final_heading, x, y
)
with focal as (
    select o.*
    from _fmae_object_states o
    join _fmae_scenarios s on o.scenario_id = s.scenario_id and o.track_id = s.focal_track_id
),

future as (
    select
        scenario_id,
        list(position_x order by timestep) as x,
        list(position_y order by timestep) as y,
        arg_max(heading, timestep) as final_heading
    from focal
    where timestep > av2_current_timestep() and timestep <= av2_last_timestep()
    group by scenario_id
    having count(*) = av2_future_num_timesteps()
)

select
    f.scenario_id, c.track_id, c.object_type, c.position_x, c.position_y, c.heading, c.velocity_x, c.velocity_y,
    f.final_heading, f.x, f.y
from future f
join focal c on c.scenario_id = f.scenario_id and c.timestep = av2_current_timestep()
