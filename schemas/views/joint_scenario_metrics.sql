-- Per multi-agent run and scenario: the Argoverse 2 multi-agent leaderboard metrics of its joint
-- forecast. A joint mode ("world") is scored by the average over the scenario's scored tracks of
-- their final displacement errors; the best world has the smallest (ties: lowest mode), as
-- av2's compute_world_fde and an argmin over it. At the best world: AvgMinADE6 is the average
-- over the scored tracks of their ADE, AvgMinFDE6 of their FDE, missed_actors counts the tracks
-- whose FDE is over av2_miss_threshold_m() (ActorMR6 = missed actors / actors, summed over
-- scenarios), AvgBrierMinFDE6 = AvgMinFDE6 + (1 - p)^2 with p the world's probability (av2's
-- compute_world_brier_fde at the best world). Each row's errors against scored_ground_truth are
-- stored with it (joint_predictions.ade_m / fde_m; null without ground truth, so not scored).
-- A scenario is scored only when every world has every scored track; forecasts of other tracks
-- are ignored. A run with fewer worlds is scored on those it has.
create or replace view joint_scenario_metrics as
with tracks as (
    select scenario_id, count(*) as num_tracks
    from ground_truth
    where scored  -- the rows of scored_ground_truth (a view created after this one)
    group by scenario_id
),

errors as (
    select p.run, p.scenario_id, p.mode, p.probability, p.ade_m, p.fde_m
    from joint_predictions p
    where p.fde_m is not null
),

worlds as (
    select
        run,
        scenario_id,
        mode,
        any_value(probability) as probability,
        count(*) as tracks,
        avg(ade_m) as ade,
        avg(fde_m) as fde,
        count(*) filter (where fde_m > av2_miss_threshold_m()) as misses
    from errors
    group by run, scenario_id, mode
),

per_scenario as (
    select
        w.run,
        w.scenario_id,
        any_value(t.num_tracks) as num_tracks,
        count(*) as num_modes,
        bool_and(w.tracks = t.num_tracks) as complete,
        arg_min(
            {'mode': w.mode, 'ade': w.ade, 'fde': w.fde, 'misses': w.misses, 'probability': w.probability},
            {'fde': w.fde, 'mode': w.mode}
        ) as best
    from worlds w
    join tracks t using (scenario_id)
    group by w.run, w.scenario_id
)

select
    run,
    scenario_id,
    num_tracks,
    num_modes,
    best.mode as best_mode,
    best.ade as AvgMinADE6,
    best.fde as AvgMinFDE6,
    best.misses as missed_actors,
    best.fde + (1.0 - best.probability) ^ 2 as AvgBrierMinFDE6
from per_scenario
where complete;
