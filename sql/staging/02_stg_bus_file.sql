-- model: stg_bus_file
-- schema: build
-- description: A batch of raw bus-log files, typed by explicit casts, with the reasons a line cannot be parsed. Written once per file content to the ingest cache (Parquet), so unchanged files are never parsed again.
-- check: not_null(source_file, source_line)
-- check: unique(source_file, source_line)
-- check: expression(parse_reason IS NOT NULL OR (bus_id IS NOT NULL AND t_s IS NOT NULL AND speed_value IS NOT NULL AND fuel_value IS NOT NULL))
with source as (
    select * from build.raw_bus_file
),

typed as (
    select
        s.cache_key,
        s.source_file,
        s.source_line,
        s.field_error,
        s.raw_values,
        s.bus_id,
        s.trip_id,
        s.timestamp as timestamp_raw,
        case
            when regexp_full_match(s.timestamp, '[+-]?[0-9]+(\.[0-9]*)?')
                then try_cast(s.timestamp as double)
            else epoch(try_cast(s.timestamp as timestamptz))
        end as t_s,
        try_cast(s.speed_value as double) as speed_value,
        s.speed_unit,
        try_cast(s.fuel_value as double) as fuel_value,
        s.fuel_unit,
        try_cast(s.altitude_value as double) as altitude_value,
        s.altitude_unit,
        try_cast(s.latitude as double) as latitude,
        try_cast(s.longitude as double) as longitude,
        try_cast(s.road_grade as double) as road_grade,
        try_cast(s.acceleration_mps2 as double) as acceleration_mps2,
        s.speed_value as speed_text,
        s.fuel_value as fuel_text,
        s.altitude_value as altitude_text,
        s.latitude as latitude_text,
        s.longitude as longitude_text,
        s.road_grade as grade_text,
        s.acceleration_mps2 as accel_text
    from source as s
),

reasons as (
    select
        t.*,
        case when t.field_error is null and t.bus_id is not null and t.t_s is not null
                  and t.speed_value is not null and t.fuel_value is not null
                  and (t.altitude_text is null or t.altitude_value is not null)
                  and (t.latitude_text is null or t.latitude is not null)
                  and (t.longitude_text is null or t.longitude is not null)
                  and (t.grade_text is null or t.road_grade is not null)
                  and (t.accel_text is null or t.acceleration_mps2 is not null)
             then null
             else
            nullif(concat_ws('; ',
                t.field_error,
                case when t.field_error is null and t.bus_id is null then 'missing bus_id' end,
                case when t.field_error is null and t.timestamp_raw is null then 'missing timestamp' end,
                case when t.timestamp_raw is not null and t.t_s is null then 'unparseable timestamp' end,
                case when t.field_error is null and t.speed_text is null then 'missing speed' end,
                case when t.speed_text is not null and t.speed_value is null then 'unparseable speed' end,
                case when t.field_error is null and t.fuel_text is null then 'missing fuel rate' end,
                case when t.fuel_text is not null and t.fuel_value is null then 'unparseable fuel rate' end,
                case when t.altitude_text is not null and t.altitude_value is null then 'unparseable altitude' end,
                case when t.latitude_text is not null and t.latitude is null then 'unparseable latitude' end,
                case when t.longitude_text is not null and t.longitude is null then 'unparseable longitude' end,
                case when t.grade_text is not null and t.road_grade is null then 'unparseable road_grade' end,
                case when t.accel_text is not null and t.acceleration_mps2 is null then 'unparseable acceleration' end
            ), '')
        end as parse_reason
    from typed as t
),

final as (
    select
        cache_key,
        source_file,
        source_line,
        -- the raw line is kept only where it cannot be parsed (costly to store for all)
        case when parse_reason is not null then raw_values end as raw_values,
        bus_id,
        trip_id,
        t_s,
        speed_value,
        speed_unit,
        fuel_value,
        fuel_unit,
        altitude_value,
        altitude_unit,
        latitude,
        longitude,
        road_grade,
        acceleration_mps2,
        parse_reason
    from reasons
)

select * from final
