-- Per single-agent run of `runs` and scenario it scored: whether the most likely forecast (the mode of
-- the highest probability, ties to the first in stored order) overlaps another agent's ground truth,
-- the rows of `fmae metrics --metrics overlap` (OverlapRate1, Waymo's overlap rate with nominal
-- footprints, docs/calibration-collisions.md). Footprints are discs by object type; at future step s
-- (1..60) the forecast position and the footprint of the focal track's type overlap another track's
-- when that track has a row in object_states at timestep av2_current_timestep() + s and the two centres
-- are closer than the sum of the radii (strictly); overlapped is 1 when any step overlaps any other
-- track. The most likely mode's result is computed as its row is written (predictions.overlaps_agents,
-- null on the other modes' rows, by the mode_overlaps macro with fmae_eval/vocabulary.py FOOTPRINT_RADII_M: fmae_eval/database/mode_scores.py)
-- and read here; `types`, `radii_m` and `default_radius_m` are those footprints, kept in the signature
-- for the callers (the stored flags are the vocabulary's). Only the modes with errors (fde_m not null)
-- of `runs`, of `scenarios` when given.
create or replace macro focal_overlaps(predictions_view, truth_view, runs, types, radii_m, default_radius_m,
                                       scenarios := NULL) as table
select run, scenario_id, arg_max_null(overlaps_agents, {'p': probability, 'm': -mode})::integer as overlapped
from query_table(predictions_view)
where fde_m is not null
    and list_contains(runs, run)
    and (scenarios is null or scenario_id in (select unnest(scenarios)))
group by run, scenario_id;
