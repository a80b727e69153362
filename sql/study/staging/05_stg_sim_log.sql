-- model: stg_sim_log
-- schema: build
-- description: One row per raw simulator-log line (header excluded), typed by explicit casts, with the row-level reason it is quarantined (reject_reason) and the problem that stops the run (file_problem: a value that signals a wrong export or catalog, not a garbled row). NULL when fine.
-- check: not_null(source_file, source_line)
-- check: unique(source_file, source_line)
-- check: expression(reject_reason IS NOT NULL OR (participant_id IS NOT NULL AND scenario IS NOT NULL AND time_s IS NOT NULL AND intersection IS NOT NULL AND distance_to_stopbar_m IS NOT NULL AND speed_mph IS NOT NULL AND signal_color IS NOT NULL))
with source as (
    select * from build.raw_sim_log
),

typed as (
    select
        source_file,
        source_line,
        field_error,
        raw_line,
        participant_id,
        scenario as scenario_text,
        case when regexp_full_match(scenario, '[+-]?[0-9]+(\.0*)?')
            then cast(cast(scenario as double) as integer) end as scenario,
        time_s as time_text,
        try_cast(time_s as double) as time_s,
        intersection as intersection_text,
        case when regexp_full_match(intersection, '[+-]?[0-9]+(\.0*)?')
            then cast(cast(intersection as double) as integer) end as intersection,
        distance_to_stopbar_m as distance_text,
        try_cast(distance_to_stopbar_m as double) as distance_to_stopbar_m,
        speed_mph as speed_text,
        try_cast(speed_mph as double) as speed_mph,
        lower(signal_color) as signal_color,
        cast(signal_phase as varchar) as signal_phase,
        throttle as throttle_text,
        try_cast(throttle as double) as throttle,
        acceleration_mps2 as accel_text,
        try_cast(acceleration_mps2 as double) as acceleration_mps2,
        recommended_speed_mph as recommended_text,
        try_cast(recommended_speed_mph as double) as recommended_speed_mph,
        regexp_replace(lower(advice), '\s+', ' ', 'g') as advice
    from source
),

reasons as (
    select
        t.*,
        nullif(concat_ws('; ',
            t.field_error,
            case when t.field_error is null and t.participant_id is null then 'missing participant_id' end,
            case when t.field_error is null and t.scenario_text is null then 'missing scenario' end,
            case when t.scenario_text is not null and t.scenario is null then 'unparseable scenario' end,
            case when t.field_error is null and t.time_text is null then 'missing time_s' end,
            case when t.time_text is not null and t.time_s is null then 'unparseable time_s' end,
            case when not isfinite(t.time_s) then 'non-finite time_s' end,
            case when t.time_s < 0 then 'negative time_s' end,
            case when t.field_error is null and t.intersection_text is null then 'missing intersection' end,
            case when t.intersection_text is not null and t.intersection is null then 'unparseable intersection' end,
            case when t.field_error is null and t.distance_text is null then 'missing distance_to_stopbar_m' end,
            case when t.distance_text is not null and t.distance_to_stopbar_m is null then 'unparseable distance_to_stopbar_m' end,
            case when not isfinite(t.distance_to_stopbar_m) then 'non-finite distance_to_stopbar_m' end,
            case when t.field_error is null and t.speed_text is null then 'missing speed' end,
            case when t.speed_text is not null and t.speed_mph is null then 'unparseable speed' end,
            case when not isfinite(t.speed_mph) then 'non-finite speed' end,
            case when t.speed_mph < 0 then 'negative speed' end,
            case when isfinite(t.speed_mph) and t.speed_mph > getvariable('max_speed_mph')
                then 'impossible speed (> ' || getvariable('max_speed_mph') || ' mph)' end,
            case when t.field_error is null and t.signal_color is null then 'missing signal_color' end,
            case when t.throttle_text is not null and t.throttle is null then 'unparseable throttle' end,
            case when not isfinite(t.throttle) then 'non-finite throttle' end,
            case when t.accel_text is not null and t.acceleration_mps2 is null then 'unparseable acceleration' end,
            case when not isfinite(t.acceleration_mps2) then 'non-finite acceleration' end,
            case when t.recommended_text is not null and t.recommended_speed_mph is null
                then 'unparseable recommended speed' end,
            case when not isfinite(t.recommended_speed_mph) then 'non-finite recommended speed' end,
            case when isfinite(t.recommended_speed_mph) and (t.recommended_speed_mph < 0
                      or t.recommended_speed_mph > getvariable('max_speed_mph'))
                then 'impossible recommended speed' end
        ), '') as reject_reason
    from typed as t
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
        source_file,
        source_line,
        raw_line,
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
