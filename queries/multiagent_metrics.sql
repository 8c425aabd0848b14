-- Argoverse 2 multi-agent leaderboard metrics of each multi-agent run, over one slice of the
-- scored scenarios (per scenario: the joint_scenario_metrics view). AvgMinADE6, AvgMinFDE6 and
-- AvgBrierMinFDE6 are means over scenarios; ActorMR6 is missed actors over actors, all the
-- slice's scored tracks counted together (as the leaderboard's actorMR). $runs, $slice,
-- $group_names, $group_cities as in metrics.sql; the slices are the single-agent ones (city,
-- city group, source, and the focal track's object type and trajectory type), except difficulty:
-- the tertile (easy, medium, hard), among the scenarios each run scored, of the multi-agent
-- constant-velocity baseline's average FDE over the scenario's scored tracks.
-- The `-- @generated` lines stand for SQL generated from fmae_eval/vocabulary.py as the query is
-- loaded, as in metrics.sql (here: one aggregate per multi-agent METRICS entry).
with groups as (
    select unnest($group_names) as city_group, unnest($group_cities) as cities
),

city_groups as (
    select city_group, list_position($group_names, city_group) as group_order, unnest(cities) as city
    from groups
),

cv as (
    select
        scenario_id,
        avg(sqrt(
            (current_x + future_s * current_velocity_x - x[av2_future_num_timesteps()]) ^ 2
            + (current_y + future_s * current_velocity_y - y[av2_future_num_timesteps()]) ^ 2
        )) as cv_avg_fde_m
    from scored_ground_truth, (select av2_future_num_timesteps() / av2_sampling_hz() as future_s)
    group by scenario_id
),

scored as (
    select
        m.*,
        s.city,
        s.source,
        v.* exclude (scenario_id, city, source),  -- the other slice columns (of the focal track)
        coalesce(g.city_group, 'other') as city_group,
        coalesce(g.group_order, 1000) as group_order,
        ntile(3) over (partition by m.run order by cv.cv_avg_fde_m, m.scenario_id) as cv_tertile
    from joint_scenario_metrics m
    join scenarios s using (scenario_id)
    join cv using (scenario_id)
    left join scenario_slices v using (scenario_id)
    left join city_groups g on g.city = s.city
    where list_contains($runs, m.run)
),

sliced as (
    select
        *,
        -- @generated slice
    from scored
)

select
    run,
    slice,
    count(*) as count,
    sum(num_tracks) as actors,
    -- @generated metric_aggregates multi-agent
from sliced
group by run, slice, slice_order
order by list_position($runs, run), slice_order, slice
