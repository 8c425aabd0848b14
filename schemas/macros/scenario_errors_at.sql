-- Per run, scenario, K and horizon: the single-agent best-of-K errors at a horizon of the future,
-- the rows of `fmae metrics --metrics horizons,brier` (fmae_eval/sql/families.py pivots them into
-- one column per metric: minADE3@3s, MR6@1s, brier_minADE6, ...). `horizon_steps`: the horizons
-- as future steps (10 = 1 s at 10 Hz; av2_future_num_timesteps() = 6 s, the stored ade_m / fde_m);
-- `ks`: the K values. At a horizon of h steps a mode's FDE is its displacement at step h and its
-- ADE the mean over steps 1..h, as av2's compute_fde / compute_ade on the arrays truncated to h
-- steps (read from the stored per-step displacements; `truth_view` is no longer read). Best of K, av2's rule: of the K most probable modes (by stored probability, ties to the
-- lower mode: the first in stored order), the one with the lowest FDE at the horizon (ties to the
-- lower mode); a run with fewer modes than K is scored on those it has. brier_ade / brier_fde
-- add (1 - p)^2 of that mode (av2's compute_brier_ade / compute_brier_fde). missed: its FDE is
-- over `miss_threshold_m` (av2's compute_is_missed_prediction). Only the rows the leaderboard
-- scores (fde_m not null) of `runs`, and of `scenarios` when given.
create or replace macro scenario_errors_at(predictions_view, truth_view, runs, ks, horizon_steps, miss_threshold_m,
                                           scenarios := NULL) as table
with shorter as (  -- the longest horizon under the full future: the steps whose displacements are computed
    select coalesce(list_max(list_filter(horizon_steps, lambda h: h < av2_future_num_timesteps())), 0) as steps
),

full_future as (  -- each mode's stored errors, for the horizon of the full future
    select p.run, p.scenario_id, p.mode, p.probability, h.step, p.ade_m as ade, p.fde_m as fde
    from query_table(predictions_view) p
    join (select unnest(horizon_steps) as step) h on h.step = av2_future_num_timesteps()
    where p.fde_m is not null
        and list_contains(runs, p.run)
        and (scenarios is null or p.scenario_id in (select unnest(scenarios)))
),

displacements as (  -- the shorter horizons: each mode's displacement (m) at steps 1..s.steps, stored
    -- with the row (predictions.displacement_m, schemas/046_step_displacements.sql)
    select p.run, p.scenario_id, p.mode, p.probability, p.displacement_m[1:s.steps] as displacement_m
    from query_table(predictions_view) p
    cross join shorter s
    where s.steps > 0
        and p.fde_m is not null
        and list_contains(runs, p.run)
        and (scenarios is null or p.scenario_id in (select unnest(scenarios)))
),

errors as (
    select * from full_future
    union all
    select run, scenario_id, mode, probability, h.step, list_avg(displacement_m[1:h.step]) as ade,
        displacement_m[h.step] as fde
    from displacements
    join (select unnest(horizon_steps) as step) h on h.step < av2_future_num_timesteps()
),

ranked as (
    select
        run,
        scenario_id,
        step,
        -- the modes, most probable first (ties: the lower mode); list_min of a prefix compares the
        -- structs field by field: the lowest FDE, ties to the lower mode
        list({'fde': fde, 'mode': mode, 'ade': ade, 'probability': probability} order by probability desc, mode)
            as ranked
    from errors
    group by run, scenario_id, step
),

best as (
    select run, scenario_id, c.k, step, list_min(ranked[1:c.k]) as best
    from ranked
    cross join (select unnest(ks) as k) c
)

select
    run,
    scenario_id,
    k,
    step,
    best.ade as ade,
    best.fde as fde,
    (best.fde > miss_threshold_m)::integer as missed,
    best.ade + (1.0 - best.probability) ^ 2 as brier_ade,
    best.fde + (1.0 - best.probability) ^ 2 as brier_fde
from best;
