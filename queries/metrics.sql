-- Argoverse 2 leaderboard metrics of each run, over one slice of the scored scenarios.
-- $runs: run names; $slice: overall, city, city_group, object_type, trajectory_type,
-- difficulty or source (av2 / mcap); $group_names / $group_cities: the city groups (one name and one city list each;
-- cities in no group count as 'other'). Difficulty is the tertile (easy, medium, hard) of
-- the constant-velocity baseline's FDE among the scenarios each run scored.
-- The `-- @generated` lines stand for SQL generated from fmae_eval/vocabulary.py as the query is
-- loaded (`fmae sql --query metrics` too): the slice's value and order per SLICES entry, and one
-- aggregate per single-agent METRICS entry (fmae_eval/sql/generated.py).
with groups as (
    select unnest($group_names) as city_group, unnest($group_cities) as cities
),

city_groups as (
    select city_group, list_position($group_names, city_group) as group_order, unnest(cities) as city
    from groups
),

scored as (
    select
        m.*,
        v.* exclude (scenario_id),  -- every slice column
        coalesce(g.city_group, 'other') as city_group,
        coalesce(g.group_order, 1000) as group_order,
        ntile(3) over (partition by m.run order by v.cv_fde_m, m.scenario_id) as cv_tertile
    from scenario_metrics m
    join scenario_slices v using (scenario_id)
    left join city_groups g on g.city = v.city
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
    -- @generated metric_aggregates single-agent
from sliced
group by run, slice, slice_order
order by list_position($runs, run), slice_order, slice
