-- model: stg_scenario
-- schema: build
-- description: scenarios.csv, one row per non-blank line, typed, with the problem that makes the line unusable (NULL when fine). Any problem stops the run: the catalog decides what every log row means.
-- check: not_null(source_file, source_line)
-- check: unique(source_file, source_line)
with source as (
    -- blank lines carry no row: skipped here and counted in study_file_counts
    select * from build.raw_scenario where field_error is distinct from 'blank line'
),

typed as (
    select
        source_file,
        source_line,
        field_error,
        scenario as scenario_text,
        case when regexp_full_match(scenario, '[+-]?[0-9]+(\.0*)?')
            then cast(cast(scenario as double) as integer) end as scenario,
        regexp_replace(lower(information), '[\s-]+', '_', 'g') as information,
        lower(traffic) as traffic,
        lower(road) as road,
        lanes as lanes_text,
        case when regexp_full_match(lanes, '[0-9]+(\.0*)?')
            then cast(cast(lanes as double) as integer) end as lanes,
        grade as grade_text,
        try_cast(grade as double) as grade
    from source
),

problems as (
    select
        *,
        nullif(concat_ws('; ',
            field_error,
            case when field_error is null and scenario_text is null then 'missing scenario' end,
            case when scenario_text is not null and scenario is null
                then 'scenario ''' || scenario_text || ''' is not an integer' end,
            case when field_error is null and information is null then 'missing information' end,
            case when information not in ('none', 'recommended_speed_voice', 'speed_change_voice')
                then 'information ''' || information || ''' is not one of none, '
                     || 'recommended_speed_voice, speed_change_voice' end,
            case when lanes_text is not null and lanes is null
                then 'lanes ''' || lanes_text || ''' is not a whole number' end,
            case when field_error is null and grade_text is null then 'missing grade' end,
            case when grade_text is not null and grade is null
                then 'grade ''' || grade_text || ''' is not a number' end,
            case when not isfinite(grade) or abs(grade) > 0.3
                then 'grade ' || grade || ' is not a rise/run between -0.3 and 0.3' end,
            case when scenario is not null and count(*) over (partition by scenario) > 1
                then 'scenario ' || scenario || ' is listed more than once' end
        ), '') as problem
    from typed
),

final as (
    select * from problems
)

select * from final order by source_line
