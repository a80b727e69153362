-- model: stg_post_survey
-- schema: build
-- description: surveys/post_survey.csv, one row per non-blank line, answers as text, with the problem that makes the line unusable (NULL when fine). Any problem stops the run.
-- check: not_null(source_file, source_line)
with source as (
    -- blank lines carry no row: skipped here and counted in study_file_counts
    select * from build.raw_post_survey where field_error is distinct from 'blank line'
),

roster as (
    select participant_id from build.stg_pre_survey where problem is null
),

problems as (
    select
        s.*,
        nullif(concat_ws('; ',
            s.field_error,
            case when s.field_error is null and s.participant_id is null
                then 'missing participant_id' end,
            case when s.participant_id is not null
                      and count(*) over (partition by s.participant_id) > 1
                then 'participant ''' || s.participant_id || ''' is listed more than once' end,
            case when s.participant_id is not null and r.participant_id is null
                then 'participant ''' || s.participant_id || ''' is not in surveys/pre_survey.csv' end
        ), '') as problem
    from source as s
    left join roster as r on r.participant_id = s.participant_id
),

final as (
    select * from problems
)

select * from final order by source_line
