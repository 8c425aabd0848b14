-- Per run and scenario: the Argoverse 2 leaderboard metrics of the focal track's forecast.
-- K=6: the best mode has the smallest FDE (ties: lowest mode); K=1: the most probable mode
-- (ties: lowest mode). arg_min over a struct key compares field by field, which gives both
-- tie rules in one pass. A run with fewer modes is scored on the modes it has. A miss is a
-- final error over av2_miss_threshold_m() (2.0 m; the SQL constants are macros fmae defines).
create or replace view scenario_metrics as
with per_scenario as (
    select
        run,
        scenario_id,
        count(*) as num_modes,
        arg_min(
            {'ade': ade_m, 'fde': fde_m, 'probability': probability}, {'fde': fde_m, 'mode': mode}
        ) as best,
        arg_min({'ade': ade_m, 'fde': fde_m}, {'negative_probability': -probability, 'mode': mode}) as top
    from predictions
    where fde_m is not null
    group by run, scenario_id
)

select
    run,
    scenario_id,
    num_modes,
    top.ade as minADE1,
    top.fde as minFDE1,
    (top.fde > av2_miss_threshold_m())::integer as MR1,
    best.ade as minADE6,
    best.fde as minFDE6,
    (best.fde > av2_miss_threshold_m())::integer as MR6,
    best.fde + (1.0 - best.probability) ^ 2 as brier_minFDE6
from per_scenario;
