-- model: participant
-- schema: main
-- description: One row per participant of the pre-survey (the roster): the answers as given (text; the survey's own column names) and whether the participant has simulator logs. A participant surveyed but without logs is normal and counted in the report.
-- column participant_id: Participant identifier (key of the simulator logs and the post-survey).
-- column has_logs: True when at least one clean simulator sample of the participant exists.
-- column n_runs: Runs (scenarios) with clean samples.
-- column n_samples: Clean simulator samples.
-- check: unique(participant_id)
-- check: not_null(participant_id, has_logs, n_runs, n_samples)
with roster as (
    select * from build.stg_pre_survey where problem is null
),

logs as (
    -- one row per run with clean samples (from the store's file entries)
    select participant_id, count(distinct scenario) as n_runs, cast(sum(n_samples) as bigint) as n_samples
    from build.sim_run
    group by participant_id
),

final as (
    select
        r.participant_id,
        r.* exclude (source_file, source_line, field_error, raw_line, participant_id, problem),
        l.participant_id is not null as has_logs,
        coalesce(l.n_runs, 0) as n_runs,
        coalesce(l.n_samples, 0) as n_samples
    from roster as r
    left join logs as l using (participant_id)
)

select * from final order by participant_id
