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

scan as (
    -- each row beside the one before it in a streaming scan (no sort)
    select
        *,
        coalesce(lag(source_file) over () = source_file
                 and lag(participant_id) over () = participant_id
                 and lag(scenario) over () = scenario
                 and lag(source_line) over () < source_line
                 and lag(time_s) over () < time_s, false) as after_its_predecessor
    from usable
),

in_order as (
    -- when every run has one row only that does not follow a row of its own run with an
    -- earlier line and an earlier time, each run is one block of the scan in line order
    -- with time strictly increasing: no row is out of time order, the window can be skipped
    select count(*) = count(distinct (source_file, participant_id, scenario)) as proven
    from scan
    where not after_its_predecessor
),

ordered as (
    select
        *,
        max(time_s) over (
            partition by source_file, participant_id, scenario order by source_line
            rows between unbounded preceding and 1 preceding
        ) as time_max_before
    from usable
    where not (select proven from in_order)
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
