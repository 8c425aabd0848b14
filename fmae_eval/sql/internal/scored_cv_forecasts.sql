-- Constant-velocity baseline of a task that forecasts every scored track (object_category 2 or 3:
-- AV2's multi-agent task, WOMD's tracks to predict): each such track with a state at the task's
-- current step ($current_step) moved on from its current position at its current velocity for the
-- task's future steps ($future_steps); one mode with probability 1 (a joint world for a joint task).
-- Reads the relation selected_scenarios(scenario_id).
select
    o.scenario_id,
    o.track_id,
    0::tinyint as mode,
    1.0::double as probability,
    list_transform(range(1, $future_steps + 1),
                   lambda i: o.position_x + o.velocity_x * i / av2_sampling_hz()) as x,
    list_transform(range(1, $future_steps + 1),
                   lambda i: o.position_y + o.velocity_y * i / av2_sampling_hz()) as y
from selected_scenarios sel
join object_states o
    on o.scenario_id = sel.scenario_id and o.timestep = $current_step and o.object_category in (2, 3)
order by o.scenario_id, o.track_id
