-- The ground truth of the single-agent metrics (fmae_eval/tasks.py): one row per scenario whose
-- focal track has its current state (step 49) and all 60 future steps (50..109), the focal rows of
-- ground_truth (schemas/040_ground_truth.sql). Scenarios without it (the test split, logs without
-- a future) are excluded from metrics.
create or replace view focal_ground_truth as
select
    scenario_id,
    track_id,
    object_type,
    current_x,
    current_y,
    current_heading,
    current_velocity_x,
    current_velocity_y,
    final_heading,
    x,
    y
from ground_truth
where focal;
