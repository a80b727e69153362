-- model: stg_pre_survey
-- schema: build
-- description: surveys/pre_survey.csv, one row per non-blank line, answers as text, with the problem that makes the line unusable (NULL when fine). Any problem stops the run: the pre-survey is the roster of participants.
-- check: not_null(source_file, source_line)
with source as (
    -- blank lines carry no row: skipped here and counted in study_file_counts
    select * from build.raw_pre_survey where field_error is distinct from 'blank line'
),

problems as (
    select
        *,
        nullif(concat_ws('; ',
            field_error,
            case when field_error is null and participant_id is null then 'missing participant_id' end,
            case when participant_id is not null
                      and count(*) over (partition by participant_id) > 1
                then 'participant ''' || participant_id || ''' is listed more than once' end
        ), '') as problem
    from source
),

final as (
    select * from problems
)

select * from final order by source_line
