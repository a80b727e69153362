-- model: stg_bus_log
-- schema: build
-- description: Every raw bus-log row of a batch of files being cleaned, units converted to km/h, L/s and m, with the row-level reason it cannot be used (NULL when usable). Streamed to the cleaning kernel, never stored; file_index names the row's file within the batch. (source_line is unique per file by construction: it is the row's position in its file.)
-- check: not_null(file_index, source_line)
-- check: expression(reject_reason IS NOT NULL OR (bus_id IS NOT NULL AND t_s IS NOT NULL AND speed_kmh IS NOT NULL AND fuel_rate_lps IS NOT NULL))
with source as (
    select * from build.bus_file_cache
),

converted as (
    select
        s.*,
        s.speed_value * case s.speed_unit
            when 'kmh' then 1.0 when 'mph' then 1.609344 when 'mps' then 3.6 end as speed_kmh,
        case s.fuel_unit
            when 'lph' then s.fuel_value / 3600.0
            when 'gph' then s.fuel_value * 3.785411784 / 3600.0
            when 'mls' then s.fuel_value / 1000.0
            when 'lps' then s.fuel_value
            when 'gps' then s.fuel_value / (v.fuel_density_kg_per_l * 1000.0)
        end as fuel_rate_lps,
        s.altitude_value * case s.altitude_unit when 'ft' then 0.3048 else 1.0 end as altitude_m,
        v.bus_id is not null as in_catalog
    from source as s
    left join main.vehicle as v on v.bus_id = s.bus_id
),

reasons as (
    select
        c.*,
        -- the common case first: a fine row needs no text built
        case when c.parse_reason is null
                  and c.speed_kmh >= 0 and c.speed_kmh <= getvariable('max_speed_kmh')
                  and c.fuel_rate_lps >= 0 and c.fuel_rate_lps <= getvariable('max_fuel_rate_lps')
                  and coalesce(abs(c.latitude) <= 90, true) and coalesce(abs(c.longitude) <= 180, true)
                  and c.t_s >= 631152000 and c.t_s < 4102444800
                  and coalesce(abs(c.acceleration_mps2) <= getvariable('max_abs_accel_mps2'), true)
                  and coalesce(c.altitude_m between -500 and 9000, true)
                  and coalesce(isfinite(c.road_grade), true)
            then null else
        nullif(concat_ws('; ',
            c.parse_reason,
            case when not isfinite(c.speed_kmh) or not isfinite(c.fuel_rate_lps) then 'non-finite value' end,
            case when c.speed_kmh < 0 then 'negative speed' end,
            case when c.speed_kmh > getvariable('max_speed_kmh') then 'impossible speed (> ' || getvariable('max_speed_kmh') || ' km/h)' end,
            case when c.fuel_rate_lps < 0 then 'negative fuel rate' end,
            case when c.fuel_rate_lps > getvariable('max_fuel_rate_lps') then 'impossible fuel rate (> ' || getvariable('max_fuel_rate_lps') || ' L/s)' end,
            case when abs(c.latitude) > 90 or abs(c.longitude) > 180 then 'impossible GPS position' end,
            -- 1990-01-01 to 2099-12-31 UTC: outside it a timestamp is a unit or export error
            -- (milliseconds read as seconds give the year 58000)
            case when c.t_s < 631152000 or c.t_s >= 4102444800 then 'timestamp out of range (1990-2099)' end,
            -- the optional columns: one wild value would swing power by megawatts
            case when not isfinite(c.acceleration_mps2) then 'non-finite acceleration'
                 when abs(c.acceleration_mps2) > getvariable('max_abs_accel_mps2')
                     then 'impossible acceleration (|a| > ' || getvariable('max_abs_accel_mps2') || ' m/s^2)' end,
            case when not isfinite(c.altitude_m) then 'non-finite altitude'
                 when c.altitude_m < -500 or c.altitude_m > 9000 then 'impossible altitude (outside -500..9000 m)' end,
            -- (a finite logged grade may be wild at standstill: the median and clip handle it)
            case when not isfinite(c.road_grade) then 'non-finite road grade' end
        ), '') end as reject_reason
    from converted as c
),

final as (
    select
        file_index,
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
