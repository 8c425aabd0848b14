-- Ingested scenarios per split and city.
select
    split,
    city,
    count(*) as scenarios,
    -- sum() of integers is a HUGEINT (a decimal outside DuckDB): counts stay integers
    cast(sum(num_tracks) as bigint) as tracks,
    cast(sum(num_lane_segments) as bigint) as lane_segments
from scenarios
group by split, city
order by split, city
