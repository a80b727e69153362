-- model: bus_log_rejects
-- schema: main
-- description: Quarantined raw bus-log rows: every raw row that is not in bus_log_clean is here, with the reason.
-- column source_file: Raw file the row came from (relative to the raw directory).
-- column source_line: Line number in the CSV file (header = line 1) or 1-based row number in a Parquet file.
-- column reason: Why the row cannot be used (several reasons joined by '; ').
-- column raw_values: For a row that could not be parsed, the raw line (CSV) or its values joined by commas (Parquet); for a row rejected after parsing, its parsed values as name=value pairs (km/h, L/s, m).
-- check: not_null(source_file, source_line, reason)
-- check: unique(source_file, source_line)
with staged as (
    select source_file, source_line, reject_reason as reason,
           coalesce(raw_values, parsed_values(bus_id, trip_id, t_s, speed_kmh, fuel_rate_lps,
                                              latitude, longitude, altitude_m)) as raw_values
    from build.stg_bus_log
    where reject_reason is not null
),

duplicates as (
    select s.source_file, s.source_line, 'duplicate timestamp' as reason,
           parsed_values(s.bus_id, s.trip_id, s.t_s, s.speed_kmh, s.fuel_rate_lps,
                         s.latitude, s.longitude, s.altitude_m) as raw_values
    from build.stg_bus_log as s
    anti join build.int_bus_log_deduped as d
        on d.source_file = s.source_file and d.source_line = s.source_line
    where s.reject_reason is null
),

gps as (
    select source_file, source_line, gps_reason as reason,
           parsed_values(bus_id, trip_id, t_s, speed_kmh, fuel_rate_lps, latitude, longitude,
                         altitude_m) as raw_values
    from build.int_bus_log_deduped
    where gps_reason is not null
),

final as (
    select * from staged
    union all
    select * from duplicates
    union all
    select * from gps
)

select * from final order by source_file, source_line
