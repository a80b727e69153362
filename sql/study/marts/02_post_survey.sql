-- model: post_survey
-- schema: main
-- description: One row per participant of the post-survey: the answers as given (text; the survey's own column names). Empty when the raw directory has no surveys/post_survey.csv.
-- column participant_id: Participant identifier (in the pre-survey roster).
-- check: unique(participant_id)
-- check: not_null(participant_id)
with answers as (
    select * from build.stg_post_survey where problem is null
),

final as (
    select
        participant_id,
        * exclude (source_file, source_line, field_error, raw_line, participant_id, problem)
    from answers
)

select * from final order by participant_id
