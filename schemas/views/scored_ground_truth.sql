-- The ground truth of the multi-agent metrics (fmae_eval/tasks.py): one row per scored track
-- (object_category 2 scored or 3 focal) of each scenario whose scored tracks all have their
-- current state (step 49) and all 60 future steps (50..109), the scored rows of ground_truth
-- (schemas/040_ground_truth.sql). A scenario with a scored track lacking its future has none and
-- is left out of the multi-agent metrics whole (schemas/026_scored_ground_truth.sql says why).
create or replace view scored_ground_truth as
select
    scenario_id,
    track_id,
    object_type,
    object_category,
    current_x,
    current_y,
    current_velocity_x,
    current_velocity_y,
    x,
    y
from ground_truth
where scored;
