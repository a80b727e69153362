-- model: stg_sim_log
-- schema: build
-- description: One row per raw simulator-log line (header excluded; the line itself stays in build.raw_lines), typed by explicit casts (files with an odd line are read line by line and cast here; the others are read with a typed read_csv, see study.create_fast_sim_table), with the row-level reason it is quarantined (reject_reason) and the problem that stops the run (file_problem: a value that signals a wrong export or catalog, not a garbled row). NULL when fine.
-- check: not_null(source_file, source_line)
-- check: unique(source_file, source_line)
-- check: expression(reject_reason IS NOT NULL OR (participant_id IS NOT NULL AND scenario IS NOT NULL AND time_s IS NOT NULL AND intersection IS NOT NULL AND distance_to_stopbar_m IS NOT NULL AND speed_mph IS NOT NULL AND signal_color IS NOT NULL))
with source as (
    -- files read line by line (an odd line somewhere in the file): values as text
    select * from build.raw_sim_log
),

typed as (
    select
        s.source_file,
        s.source_line,
        s.field_error,
        s.participant_id,
        case when regexp_full_match(s.scenario, '[+-]?[0-9]+(\.0*)?')
            then cast(cast(s.scenario as double) as integer) end as scenario,
        s.scenario is null as scenario_missing,
        try_cast(s.time_s as double) as time_s,
        s.time_s is null as time_missing,
        case when regexp_full_match(s.intersection, '[+-]?[0-9]+(\.0*)?')
            then cast(cast(s.intersection as double) as integer) end as intersection,
        s.intersection is null as intersection_missing,
        try_cast(s.distance_to_stopbar_m as double) as distance_to_stopbar_m,
        s.distance_to_stopbar_m is null as distance_missing,
        try_cast(s.speed_mph as double) as speed_mph,
        s.speed_mph is null as speed_missing,
        lower(s.signal_color) as signal_color,
        cast(s.signal_phase as varchar) as signal_phase,
        try_cast(s.throttle as double) as throttle,
        s.throttle is null as throttle_missing,
        try_cast(s.acceleration_mps2 as double) as acceleration_mps2,
        s.acceleration_mps2 is null as accel_missing,
        try_cast(s.recommended_speed_mph as double) as recommended_speed_mph,
        s.recommended_speed_mph is null as recommended_missing,
        regexp_replace(lower(s.advice), '\s+', ' ', 'g') as advice
    from source as s
),

fast as (
    -- files read typed (every line read, integers written plainly): a value is missing
    -- exactly when it is NULL, and none is unparseable
    select
        source_file,
        source_line,
        cast(null as varchar) as field_error,
        participant_id,
        scenario,
        scenario is null as scenario_missing,
        time_s,
        time_s is null as time_missing,
        intersection,
        intersection is null as intersection_missing,
        distance_to_stopbar_m,
        distance_to_stopbar_m is null as distance_missing,
        speed_mph,
        speed_mph is null as speed_missing,
        lower(signal_color) as signal_color,
        signal_phase,
        throttle,
        throttle is null as throttle_missing,
        acceleration_mps2,
        acceleration_mps2 is null as accel_missing,
        recommended_speed_mph,
        recommended_speed_mph is null as recommended_missing,
        regexp_replace(lower(advice), '\s+', ' ', 'g') as advice
    from build.fast_sim_log
),

all_typed as (
    select * from typed
    union all
    select * from fast
),

reasons as (
    select
        t.*,
        nullif(concat_ws('; ',
            t.field_error,
            case when t.field_error is null and t.participant_id is null then 'missing participant_id' end,
            case when t.field_error is null and t.scenario_missing then 'missing scenario' end,
            case when not t.scenario_missing and t.scenario is null then 'unparseable scenario' end,
            case when t.field_error is null and t.time_missing then 'missing time_s' end,
            case when not t.time_missing and t.time_s is null then 'unparseable time_s' end,
            case when not isfinite(t.time_s) then 'non-finite time_s' end,
            case when t.time_s < 0 then 'negative time_s' end,
            case when t.field_error is null and t.intersection_missing then 'missing intersection' end,
            case when not t.intersection_missing and t.intersection is null then 'unparseable intersection' end,
            case when t.field_error is null and t.distance_missing then 'missing distance_to_stopbar_m' end,
            case when not t.distance_missing and t.distance_to_stopbar_m is null then 'unparseable distance_to_stopbar_m' end,
            case when not isfinite(t.distance_to_stopbar_m) then 'non-finite distance_to_stopbar_m' end,
            case when t.field_error is null and t.speed_missing then 'missing speed' end,
            case when not t.speed_missing and t.speed_mph is null then 'unparseable speed' end,
            case when not isfinite(t.speed_mph) then 'non-finite speed' end,
            case when t.speed_mph < 0 then 'negative speed' end,
            case when isfinite(t.speed_mph) and t.speed_mph > getvariable('max_speed_mph')
                then 'impossible speed (> ' || getvariable('max_speed_mph') || ' mph)' end,
            case when t.field_error is null and t.signal_color is null then 'missing signal_color' end,
            case when not t.throttle_missing and t.throttle is null then 'unparseable throttle' end,
            case when not isfinite(t.throttle) then 'non-finite throttle' end,
            case when not t.accel_missing and t.acceleration_mps2 is null then 'unparseable acceleration' end,
            case when not isfinite(t.acceleration_mps2) then 'non-finite acceleration'
                 when abs(t.acceleration_mps2) > getvariable('max_abs_accel_mps2')
                     then 'impossible acceleration (|a| > ' || getvariable('max_abs_accel_mps2') || ' m/s^2)' end,
            case when not t.recommended_missing and t.recommended_speed_mph is null
                then 'unparseable recommended speed' end,
            case when not isfinite(t.recommended_speed_mph) then 'non-finite recommended speed' end,
            case when isfinite(t.recommended_speed_mph) and (t.recommended_speed_mph < 0
                      or t.recommended_speed_mph > getvariable('max_speed_mph'))
                then 'impossible recommended speed' end
        ), '') as reject_reason
    from all_typed as t
),

problems as (
    select
        r.*,
        case when r.field_error is null then nullif(concat_ws('; ',
            case when r.scenario is not null and s.scenario is null
                then 'unknown scenario ' || r.scenario || ' (not in scenarios.csv)' end,
            case when r.intersection is not null
                      and (r.intersection < 1 or r.intersection > getvariable('n_intersections'))
                then 'intersection ' || r.intersection || ' is outside 1-'
                     || cast(getvariable('n_intersections') as integer) end,
            case when r.signal_color not in ('green', 'yellow', 'red')
                then 'signal_color ''' || r.signal_color || ''' is not green, yellow or red' end,
            case when r.advice not in ('increase', 'decrease', 'no change')
                then 'advice ''' || r.advice || ''' is not one of increase, decrease, no change' end,
            case when r.participant_id is not null and p.participant_id is null
                then 'participant ''' || r.participant_id
                     || ''' is not in surveys/pre_survey.csv' end
        ), '') end as file_problem
    from reasons as r
    left join main.scenario as s on s.scenario = r.scenario
    left join (select participant_id from build.stg_pre_survey where problem is null) as p
        on p.participant_id = r.participant_id
),

final as (
    select
        -- a key for the joins of the build (cheaper than file and line)
        row_number() over () as row_id,
        source_file,
        source_line,
        participant_id,
        scenario,
        time_s,
        intersection,
        distance_to_stopbar_m,
        speed_mph,
        signal_color,
        signal_phase,
        throttle,
        acceleration_mps2,
        recommended_speed_mph,
        advice,
        reject_reason,
        file_problem
    from problems
)

select * from final
