-- model: sim_log_rejects
-- schema: main
-- description: Quarantined simulator-log lines: every data line of a simulator file that is not in sim_log_clean is here, with the reason.
-- column source_file: Raw file the line came from (relative to the raw directory).
-- column source_line: Line number in the file (header = line 1).
-- column reason: Why the line cannot be used (several reasons joined by '; ').
-- column raw_line: The line as written in the file (NULL for a blank line).
-- check: not_null(source_file, source_line, reason)
-- check: unique(source_file, source_line)
with staged as (
    select source_file, source_line, reject_reason as reason
    from build.stg_sim_log
    where reject_reason is not null
),

duplicates as (
    select source_file, source_line, 'duplicate time_s in the run (first line kept)' as reason
    from build.int_sim_log_ordered
    where is_duplicate
),

unioned as (
    select * from staged
    union all
    select * from duplicates
),

lines as (
    -- the lines of the files read line by line, and of the typed-read files with a reject
    select source_file, source_line, raw_line from build.raw_lines
    union all
    select source_file, source_line, raw_line from build.reject_lines
),

final as (
    select u.source_file, u.source_line, u.reason, l.raw_line
    from unioned as u
    left join lines as l using (source_file, source_line)
)

select * from final order by source_file, source_line
