-- model: int_bus_log_deduped
-- schema: build
-- description: Usable staged rows, sorted per bus and trip, with duplicate timestamps and GPS jumps flagged (the first row of a duplicated timestamp is kept).
-- check: not_null(bus_id, trip_id, t_s, speed_kmh, fuel_rate_lps)
with usable as (
    select * from build.stg_bus_log where reject_reason is null
),

ranked as (
    select
        *,
        row_number() over (
            partition by bus_id, trip_id, t_s order by source_file, source_line
        ) as duplicate_rank
    from usable
),

first_of_timestamp as (
    select * from ranked where duplicate_rank = 1
),

neighbours as (
    select
        *,
        lag(t_s) over w as t_prev,
        lead(t_s) over w as t_next,
        lag(speed_kmh) over w as speed_prev,
        lead(speed_kmh) over w as speed_next,
        haversine_m(lag(latitude) over w, lag(longitude) over w, latitude, longitude) as d_prev_m,
        haversine_m(latitude, longitude, lead(latitude) over w, lead(longitude) over w) as d_next_m
    from first_of_timestamp
    window w as (partition by bus_id, trip_id order by t_s)
),

flagged as (
    select
        *,
        -- distance a fix moved beyond what the logged speed explains, to either neighbour
        d_prev_m - greatest(speed_prev, speed_kmh) / 3.6 * (t_s - t_prev) as excess_prev_m,
        d_next_m - greatest(speed_next, speed_kmh) / 3.6 * (t_next - t_s) as excess_next_m
    from neighbours
),

final as (
    select
        source_file,
        source_line,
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
        case
            when excess_prev_m > getvariable('gps_jump_m') and excess_next_m > getvariable('gps_jump_m')
                then 'GPS jump (' || round(least(excess_prev_m, excess_next_m)) || ' m beyond speed)'
        end as gps_reason
    from flagged
)

select * from final
