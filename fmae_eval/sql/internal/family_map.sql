-- The map family's per-scenario columns (`fmae metrics --metrics map`, docs/av2-map.md), one row per
-- run of $runs and scenario it scored: map_bucket, the mAP bucket (map_bucket of the
-- womd_trajectory_type macro, schemas/macros/average_precision.sql) of the focal track's ground truth
-- from its current state (step 49) to its last (step 109, its speed there from object_states; NULL
-- without that state), and map_samples, one struct per scored mode and horizon step of
-- $map_horizon_steps: step, mode, probability and matched, the mode's stored match at that horizon
-- (predictions.map_matched, element i for the i-th of $map_horizon_steps, computed as the row is written
-- by the mode_map_matches macro, schemas/macros/mode_map_matches.sql, at WOMD's speed-scaled thresholds
-- of each horizon: fmae_eval/database/mode_scores.py; NULL where the focal track has no object_states
-- row at that step: not measured). The scored modes: the $map_top_k most
-- probable (ties: the lower mode), as the leaderboard's K = 6. The slice's average precision is computed
-- from these rows by family_map_sliced.sql. The table names are filled in as the fragment is loaded
-- (fmae_eval.sql.families).
with horizons as (
    select
        unnest(range(1, len($map_horizon_steps) + 1)) as horizon,
        unnest($map_horizon_steps)::integer as step
),

focal as materialized (  -- what is read of the focal tracks' ground truth: the current state and the last step
    select
        g.scenario_id, g.track_id, g.current_x, g.current_y, g.current_heading, g.current_velocity_x,
        g.current_velocity_y, g.x[av2_future_num_timesteps()] as last_x, g.y[av2_future_num_timesteps()] as last_y
    from GROUND_TRUTH g
    where $scenarios is null or g.scenario_id in (select unnest($scenarios))
),

states as (  -- the focal tracks' object_states rows at the last step (their speed and heading there)
    select o.scenario_id, o.track_id, o.timestep, o.heading, o.velocity_x, o.velocity_y
    from object_states o
    semi join focal f on f.scenario_id = o.scenario_id and f.track_id = o.track_id
    where o.timestep = av2_last_timestep()
),

bucketed as (
    select
        f.scenario_id,
        f.track_id,
        map_bucket(womd_trajectory_type(
            greatest(sqrt(f.current_velocity_x ^ 2 + f.current_velocity_y ^ 2),
                     sqrt(o.velocity_x ^ 2 + o.velocity_y ^ 2)),
            f.last_x - f.current_x,
            f.last_y - f.current_y,
            f.current_heading,
            atan2(sin(o.heading - f.current_heading), cos(o.heading - f.current_heading)))) as bucket
    from focal f
    left join states o
        on o.scenario_id = f.scenario_id and o.track_id = f.track_id and o.timestep = av2_last_timestep()
),

ranked as materialized (
    select
        p.run, p.scenario_id, p.track_id, p.mode, p.probability, p.map_matched,
        row_number() over (partition by p.run, p.scenario_id order by p.probability desc, p.mode) as rank
    from PREDICTIONS_TABLE p
    where p.fde_m is not null
        and list_contains($runs, p.run)
        and ($scenarios is null or p.scenario_id in (select unnest($scenarios)))
)

select
    r.run,
    r.scenario_id,
    any_value(b.bucket) as map_bucket,
    list({'step': h.step, 'mode': r.mode, 'probability': r.probability, 'matched': r.map_matched[h.horizon]})
        as map_samples
from ranked r
join bucketed b on b.scenario_id = r.scenario_id and b.track_id = r.track_id
cross join horizons h
where r.rank <= $map_top_k
group by r.run, r.scenario_id
