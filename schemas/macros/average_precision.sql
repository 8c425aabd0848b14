-- The mean average precision core of WOMD's motion metrics, written for any task's forecasts
-- (inputs: per-mode predicted positions, probabilities, ground truth and thresholds at a horizon),
-- after waymo-open-dataset src/waymo_open_dataset/metrics/motion_metrics.cc (SpeedScaleFactor,
-- IsTruePositive, ComputeMeanAveragePrecision, ComputePrCurve, ComputeMapMetric); docs/womd-task.md.

-- The scale of the miss thresholds at an object's current speed (m/s): scales[1] below bounds[1],
-- scales[2] above bounds[2], linear between (WOMD: 0.5 below 1.4 m/s, 1 above 11 m/s).
create or replace macro miss_threshold_scale(speed_mps, bounds, scales) as
    case
        when speed_mps < bounds[1] then scales[1]
        when speed_mps > bounds[2] then scales[2]
        else scales[1] + (scales[2] - scales[1]) * (speed_mps - bounds[1]) / (bounds[2] - bounds[1])
    end;

-- Whether a forecast position (px, py) matches the ground truth (gx, gy, heading gheading) at one
-- step: the displacement rotated into the ground truth's frame at that step, divided by `scale`, is
-- within lateral_m across and longitudinal_m along it. NULL where the ground truth is NULL (unseen).
create or replace macro within_miss_thresholds(px, py, gx, gy, gheading, lateral_m, longitudinal_m, scale) as
    abs(-(px - gx) * sin(gheading) + (py - gy) * cos(gheading)) / scale <= lateral_m
    and abs((px - gx) * cos(gheading) + (py - gy) * sin(gheading)) / scale <= longitudinal_m;

-- WOMD's ClassifyTrack (waymo-open-dataset src/waymo_open_dataset/metrics/motion_metrics_utils.cc)
-- from a track's current state to its last valid future state: max_speed_mps the larger of both
-- speeds, (dx, dy) the displacement between them in the city frame, heading the current heading and
-- heading_change the change to the last heading wrapped to [-pi, pi]. Stationary when max_speed_mps is
-- under 2.0 m/s and the displacement under 3.0 m; else straight (left/right when the lateral
-- displacement in the current heading's frame is 2.5 m or more) when the heading changed by less than
-- pi/6; else a right (lateral displacement < 0) or left turn, a U-turn when the longitudinal
-- displacement is < 0. NULL when any input is. Read by the WOMD ingest (sql/internal/womd_ground_truth.sql)
-- and AV2's mAP (sql/internal/family_map.sql).
create or replace macro womd_trajectory_type(max_speed_mps, dx, dy, heading, heading_change) as
    case
        when max_speed_mps is null or dx is null or dy is null or heading is null or heading_change is null
            then null
        when max_speed_mps < 2.0 and sqrt(dx ^ 2 + dy ^ 2) < 3.0 then 'stationary'
        when abs(heading_change) < pi() / 6 then
            case
                when abs(-dx * sin(heading) + dy * cos(heading)) < 2.5 then 'straight'
                when -dx * sin(heading) + dy * cos(heading) < 0 then 'straight_right'
                else 'straight_left'
            end
        when -dx * sin(heading) + dy * cos(heading) < 0 then
            case when dx * cos(heading) + dy * sin(heading) < 0 then 'right_u_turn' else 'right_turn' end
        when dx * cos(heading) + dy * sin(heading) < 0 then 'left_u_turn'
        else 'left_turn'
    end;

-- WOMD's trajectory-type bucket of mAP: a right U-turn counts as a right turn.
create or replace macro map_bucket(trajectory_type) as
    case when trajectory_type = 'right_u_turn' then 'right_turn' else trajectory_type end;

-- The average precision of each group and bucket of `samples`, a relation with one row per forecast
-- mode: grp (the group scored together: any value, e.g. a struct of run, slice and horizon), bucket
-- (the object's trajectory-type bucket), object (the forecast object: any value unique in its
-- group), mode, probability (the mode's confidence), matched (within the miss thresholds; NULL:
-- no measurement, the ground truth unseen at the horizon: the row is left out, and an object with
-- no measured row is not counted).
-- ap: the objects' most confident matched mode is a true positive, every other mode a false positive
-- (one true positive per object); soft_ap: the same, the other matched modes of an object left out
-- instead of counted as false positives. Each: the samples sorted by probability, most confident
-- first (at equal probability the false positives first), precision_i = true positives among the
-- first i / i, and AP = (1 / objects) * the sum over the true positives of the largest precision at
-- or after them: the area under the precision-recall curve with precision interpolated as the
-- largest at any higher recall (ComputeMeanAveragePrecision's loop, written as a window).
-- An object's modes of equal probability are taken in mode order. Both variants are read off one sort of
-- each group's samples (soft_ap's rows keep their order in it), partitioned by a number per group and
-- bucket.
create or replace macro average_precision(samples) as table
with measured as materialized (
    select grp, bucket, object, mode, probability, matched
    from query_table(samples)
    where matched is not null and bucket is not null
),

groups as materialized (  -- each group and bucket once, numbered: the windows below partition by the number
    select grp, bucket, row_number() over () as gid
    from (select distinct grp, bucket from measured)
),

keyed as materialized (
    select g.gid, m.object, m.mode, m.probability, m.matched
    from measured m
    join groups g on g.grp is not distinct from m.grp and g.bucket is not distinct from m.bucket
),

objects as materialized (  -- per object: its first matched mode (the most confident, ties to the lower mode)
    select gid, object, arg_min(mode, {'p': -probability, 'm': mode}) filter (where matched) as first_mode
    from keyed
    group by gid, object
),

ranked as (
    select k.gid, k.probability, k.matched, coalesce(k.matched and k.mode = o.first_mode, false) as tp
    from keyed k
    join objects o on o.gid = k.gid and o.object = k.object
),

curve as (  -- one sort for both variants: soft_ap's rows (first matches and unmatched) keep their order
    select
        gid,
        tp,
        row_number() over w as position,
        sum(tp::integer) over w / row_number() over w as precision,
        sum(tp::integer) over w / sum((tp or not matched)::integer) over w as soft_precision
    from ranked
    window w as (partition by gid order by probability desc, tp asc rows between unbounded preceding and current row)
),

envelope as (  -- the largest precision at or after each true positive: reached at a true positive (a false
    -- positive's is below the last true positive's before it), so only they are compared
    select
        gid,
        max(precision) over v as interpolated,
        max(soft_precision) over v as soft_interpolated
    from curve
    where tp
    window v as (partition by gid order by position desc rows between unbounded preceding and current row)
),

sums as (
    select
        gid,
        sum(interpolated) as ap,
        sum(soft_interpolated) as soft_ap
    from envelope
    group by gid
)

select g.grp, g.bucket, coalesce(s.ap, 0) / o.objects as ap, coalesce(s.soft_ap, 0) / o.objects as soft_ap
from (select gid, count(*) as objects from objects group by gid) o
join groups g using (gid)
left join sums s using (gid);
