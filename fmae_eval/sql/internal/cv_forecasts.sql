-- Constant-velocity baseline: the focal track's position at the task's current step ($current_step)
-- moved on at its current velocity for the task's future steps ($future_steps); one mode with
-- probability 1. Reads the relation selected_scenarios(scenario_id).
select
    s.scenario_id,
    s.focal_track_id as track_id,
    0::tinyint as mode,
    1.0::double as probability,
    list_transform(range(1, $future_steps + 1),
                   lambda i: o.position_x + o.velocity_x * i / av2_sampling_hz()) as x,
    list_transform(range(1, $future_steps + 1),
                   lambda i: o.position_y + o.velocity_y * i / av2_sampling_hz()) as y
from selected_scenarios sel
join scenarios s on s.scenario_id = sel.scenario_id
join object_states o
    on o.scenario_id = s.scenario_id and o.track_id = s.focal_track_id and o.timestep = $current_step
order by s.scenario_id
