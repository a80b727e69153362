-- model: bus_log_clean
-- schema: main
-- materialized: view
-- description: One row per clean 1 Hz bus-log sample, in km/h, m/s^2, m, L/s and kW, with the calibration/validation split of its trip. A view over the clean rows stored as Parquet in data_clean/calibration_cache/ (cleaned per file by pipeline/clean.py); the lag-aligned fuel rate is computed on reading.
-- column bus_id: Bus identifier (vehicle catalog key).
-- column trip_id: Trip identifier (the trip_id column, else the file name stem).
-- column segment: Segment number within the trip; a new segment starts after a gap of more than gap_s seconds.
-- column ts: Sample time, UTC.
-- column speed_kmh: Speed u, km/h.
-- column accel_mps2: Acceleration a, m/s^2 (logged, else central differences within the segment).
-- column grade: Roadway grade G, rise/run: robust least-squares slope of median-filtered altitude over distance (or the median-filtered supplied grade), clipped to +/- max_abs_grade.
-- column distance_m: Distance travelled since the segment start (trapezoid of speed), m.
-- column fuel_rate_lps: Fuel rate as logged, converted to L/s.
-- column fuel_rate_aligned_lps: Fuel rate lag_s seconds later (sensor lag removed), L/s; NULL where that sample is missing. Fits and metrics use this column.
-- column power_kw: Engine power P from equations (3) and (9), kW (negative when braking).
-- column opmode: MOVES-style operating-mode bin (speed x scaled tractive power, kW/tonne).
-- column vehicle_type: Vehicle type of the bus.
-- column split: calibration or validation (of the whole trip).
-- column source_file: Raw file of the sample.
-- column source_line: Line (CSV, header = 1) or row (Parquet, from 1) of the sample in its file.
with stored as (
    __STORED_CLEAN_ROWS__
),

lagged as (
    select
        s.*,
        l.lag_s,
        case l.lag_s
            when 0 then s.fuel_rate_lps
            when 1 then case when lead(s.t_s, 1) over w - s.t_s = 1 then lead(s.fuel_rate_lps, 1) over w end
            when 2 then case when lead(s.t_s, 2) over w - s.t_s = 2 then lead(s.fuel_rate_lps, 2) over w end
            when 3 then case when lead(s.t_s, 3) over w - s.t_s = 3 then lead(s.fuel_rate_lps, 3) over w end
            when 4 then case when lead(s.t_s, 4) over w - s.t_s = 4 then lead(s.fuel_rate_lps, 4) over w end
            when 5 then case when lead(s.t_s, 5) over w - s.t_s = 5 then lead(s.fuel_rate_lps, 5) over w end
            when 6 then case when lead(s.t_s, 6) over w - s.t_s = 6 then lead(s.fuel_rate_lps, 6) over w end
            when 7 then case when lead(s.t_s, 7) over w - s.t_s = 7 then lead(s.fuel_rate_lps, 7) over w end
            when 8 then case when lead(s.t_s, 8) over w - s.t_s = 8 then lead(s.fuel_rate_lps, 8) over w end
            when 9 then case when lead(s.t_s, 9) over w - s.t_s = 9 then lead(s.fuel_rate_lps, 9) over w end
            when 10 then case when lead(s.t_s, 10) over w - s.t_s = 10 then lead(s.fuel_rate_lps, 10) over w end
        end as fuel_rate_aligned_lps
    from stored as s
    join main.fuel_lag_scan as l on l.bus_id = s.bus_id and l.chosen
    window w as (partition by s.bus_id, s.trip_id, s.segment order by s.t_s)
),

final as (
    select
        g.bus_id,
        g.trip_id,
        g.segment,
        make_timestamp(cast(round(g.t_s * 1000000) as bigint)) as ts,
        g.speed_kmh,
        g.accel_mps2,
        g.grade,
        g.distance_m,
        g.fuel_rate_lps,
        g.fuel_rate_aligned_lps,
        g.power_kw,
        cast(g.opmode as integer) as opmode,
        v.vehicle_type,
        s.split,
        g.source_file,
        g.source_line
    from lagged as g
    join main.vehicle as v on v.bus_id = g.bus_id
    join main.trip_split as s on s.bus_id = g.bus_id and s.trip_id = g.trip_id
)

select * from final
