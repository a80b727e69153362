-- model: int_sim_log_ordered
-- schema: build
-- description: Usable staged simulator rows in file order per run (participant x scenario within a file), with time running backwards flagged (time_problem: stops the run) and repeated time stamps flagged as duplicates (the first line is kept).
-- check: not_null(participant_id, scenario, time_s, source_file, source_line)
with usable as (
    select * from build.stg_sim_log where reject_reason is null and file_problem is null
),

ordered as (
    select
        *,
        max(time_s) over (
            partition by source_file, participant_id, scenario order by source_line
            rows between unbounded preceding and 1 preceding
        ) as time_max_before
    from usable
),

final as (
    select
        *,
        case when time_s < time_max_before
            then 'time_s ' || time_s || ' is earlier than a previous line of run '
                 || participant_id || ' scenario ' || scenario || ' (' || time_max_before
                 || ' s): time must increase within a run' end as time_problem,
        coalesce(time_s = time_max_before, false) as is_duplicate
    from ordered
)

select * from final
