-- model: stg_bus_log
-- schema: build
-- description: One row per raw bus-log line: typed, units converted to km/h, L/s and m, with the row-level reason it cannot be used (NULL when usable).
-- check: not_null(source_file, source_line)
-- check: unique(source_file, source_line)
-- check: expression(reject_reason IS NOT NULL OR (bus_id IS NOT NULL AND t_s IS NOT NULL AND speed_kmh IS NOT NULL AND fuel_rate_lps IS NOT NULL))
with source as (
    select * from build.raw_bus_log
),

typed as (
    select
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

converted as (
    select
        t.*,
        t.speed_value * case t.speed_unit
            when 'kmh' then 1.0 when 'mph' then 1.609344 when 'mps' then 3.6 end as speed_kmh,
        case t.fuel_unit
            when 'lph' then t.fuel_value / 3600.0
            when 'gph' then t.fuel_value * 3.785411784 / 3600.0
            when 'mls' then t.fuel_value / 1000.0
            when 'lps' then t.fuel_value
            when 'gps' then t.fuel_value / (v.fuel_density_kg_per_l * 1000.0)
        end as fuel_rate_lps,
        t.altitude_value * case t.altitude_unit when 'ft' then 0.3048 else 1.0 end as altitude_m,
        v.bus_id is not null as in_catalog
    from typed as t
    left join main.vehicle as v on v.bus_id = t.bus_id
),

reasons as (
    select
        c.*,
        nullif(concat_ws('; ',
            c.field_error,
            case when c.field_error is null and c.bus_id is null then 'missing bus_id' end,
            case when c.field_error is null and c.timestamp_raw is null then 'missing timestamp' end,
            case when c.timestamp_raw is not null and c.t_s is null then 'unparseable timestamp' end,
            case when c.field_error is null and c.speed_text is null then 'missing speed' end,
            case when c.speed_text is not null and c.speed_value is null then 'unparseable speed' end,
            case when c.field_error is null and c.fuel_text is null then 'missing fuel rate' end,
            case when c.fuel_text is not null and c.fuel_value is null then 'unparseable fuel rate' end,
            case when c.altitude_text is not null and c.altitude_value is null then 'unparseable altitude' end,
            case when c.latitude_text is not null and c.latitude is null then 'unparseable latitude' end,
            case when c.longitude_text is not null and c.longitude is null then 'unparseable longitude' end,
            case when c.grade_text is not null and c.road_grade is null then 'unparseable road_grade' end,
            case when c.accel_text is not null and c.acceleration_mps2 is null then 'unparseable acceleration' end,
            case when not isfinite(c.speed_kmh) or not isfinite(c.fuel_rate_lps) then 'non-finite value' end,
            case when c.speed_kmh < 0 then 'negative speed' end,
            case when c.speed_kmh > getvariable('max_speed_kmh') then 'impossible speed (> ' || getvariable('max_speed_kmh') || ' km/h)' end,
            case when c.fuel_rate_lps < 0 then 'negative fuel rate' end,
            case when c.fuel_rate_lps > getvariable('max_fuel_rate_lps') then 'impossible fuel rate (> ' || getvariable('max_fuel_rate_lps') || ' L/s)' end,
            case when abs(c.latitude) > 90 or abs(c.longitude) > 180 then 'impossible GPS position' end
        ), '') as reject_reason
    from converted as c
),

final as (
    select
        source_file,
        source_line,
        raw_values,
        bus_id,
        trip_id,
        t_s,
        speed_kmh,
        fuel_rate_lps,
        altitude_m,
        latitude,
        longitude,
        road_grade,
        acceleration_mps2,
        in_catalog,
        reject_reason
    from reasons
)

select * from final
