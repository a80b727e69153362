-- model: bus_log_rejects
-- schema: main
-- description: Quarantined raw bus-log rows: every raw row that is not in bus_log_clean is here, with the reason.
-- column source_file: Raw file the row came from (relative to the raw directory).
-- column source_line: Line number in the CSV file (header = line 1) or 1-based row number in a Parquet file.
-- column reason: Why the row cannot be used (several reasons joined by '; ').
-- column raw_values: For a row that could not be parsed, the raw line (CSV) or its values joined by commas (Parquet); for a row rejected after parsing, its parsed values as name=value pairs (km/h, L/s, m).
-- check: not_null(source_file, source_line, reason)
-- check: unique(source_file, source_line)
with stored as (
    select * from build.stored_rejects
),

final as (
    select source_file, source_line, reason, raw_values
    from stored
)

select * from final order by source_file, source_line
