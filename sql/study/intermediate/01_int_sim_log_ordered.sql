-- model: int_sim_log_ordered
-- schema: build
-- description: The usable staged simulator rows whose time stamp does not increase within their run (participant x scenario within a file) in file order: time running backwards (time_problem: stops the run) or a repeated time stamp (is_duplicate: the first line is kept, later ones are quarantined). Every usable row not listed here comes later in time than all earlier lines of its run.
-- check: not_null(participant_id, scenario, time_s, source_file, source_line)
with usable as (
    -- windows run over narrow rows: the payload of a sort is what it costs
    select source_file, source_line, participant_id, scenario, time_s
    from build.stg_sim_log
    where reject_reason is null and file_problem is null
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
        time_s = time_max_before as is_duplicate
    from ordered
    where time_s <= time_max_before
)

select * from final
