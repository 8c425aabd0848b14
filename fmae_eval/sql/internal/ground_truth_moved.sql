-- The rows of ground_truth from the two tables it replaced (schemas/040_ground_truth.sql):
-- focal_ground_truth (relation _fmae_focal_ground_truth) and scored_ground_truth (relation
-- _fmae_scored_ground_truth), one row per (scenario, track) of either, flagged by which of them
-- had it. What one of them lacks is read from object_states, from which ingest wrote both: the
-- category of a track only focal_ground_truth has, the step-49 and step-109 headings of one only
-- scored_ground_truth has. Migration 040 moves an older file's rows with it.
with moved as (
    select
        scenario_id,
        track_id,
        f.scenario_id is not null as focal,
        s.scenario_id is not null as scored,
        coalesce(f.object_type, s.object_type) as object_type,
        s.object_category,
        coalesce(f.current_x, s.current_x) as current_x,
        coalesce(f.current_y, s.current_y) as current_y,
        f.current_heading,
        coalesce(f.current_velocity_x, s.current_velocity_x) as current_velocity_x,
        coalesce(f.current_velocity_y, s.current_velocity_y) as current_velocity_y,
        f.final_heading,
        coalesce(f.x, s.x) as x,
        coalesce(f.y, s.y) as y
    from _fmae_focal_ground_truth f
    full join _fmae_scored_ground_truth s using (scenario_id, track_id)
),

states as (
    select scenario_id, track_id, timestep, object_category, heading
    from object_states
    where timestep in (av2_current_timestep(), av2_last_timestep())
)

select
    m.scenario_id,
    m.track_id,
    m.focal,
    m.scored,
    m.object_type,
    coalesce(m.object_category, c.object_category) as object_category,
    m.current_x,
    m.current_y,
    coalesce(m.current_heading, c.heading) as current_heading,
    m.current_velocity_x,
    m.current_velocity_y,
    coalesce(m.final_heading, l.heading) as final_heading,
    m.x,
    m.y
from moved m
left join states c on c.scenario_id = m.scenario_id and c.track_id = m.track_id
    and c.timestep = av2_current_timestep()
left join states l on l.scenario_id = m.scenario_id and l.track_id = m.track_id
    and l.timestep = av2_last_timestep()
