-- Tracks per object type and category, with the object-state rows they contribute.
with tracks as (
    select
        scenario_id,
        track_id,
        any_value(object_type) as object_type,
        max(object_category) as object_category,
        count(*) as states
    from object_states
    group by scenario_id, track_id
)

select
    object_type,
    count(*) as tracks,
    count(*) filter (where object_category = 3) as focal,
    count(*) filter (where object_category = 2) as scored,
    count(*) filter (where object_category = 1) as unscored,
    count(*) filter (where object_category = 0) as fragments,
    cast(sum(states) as bigint) as object_states  -- sum() of integers is a HUGEINT: keep an integer
from tracks
group by object_type
order by tracks desc
