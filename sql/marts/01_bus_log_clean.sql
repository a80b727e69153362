-- model: bus_log_clean
-- schema: main
-- description: One row per clean 1 Hz bus-log sample, in km/h, m/s^2, m, L/s and kW, with the calibration/validation split of its trip.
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
-- check: not_null(bus_id, trip_id, segment, ts, speed_kmh, accel_mps2, grade, distance_m, fuel_rate_lps, power_kw, split, source_file, source_line)
-- check: unique(bus_id, trip_id, ts)
-- check: unique(source_file, source_line)
-- check: accepted_values(split: 'calibration', 'validation')
-- check: expression(speed_kmh >= 0 AND fuel_rate_lps >= 0)
with powered as (
    select * from build.int_bus_log_power
),

lags as (
    select bus_id, lag_s from main.fuel_lag_scan where chosen
),

final as (
    select
        p.bus_id,
        p.trip_id,
        p.segment,
        make_timestamp(cast(round(p.t_s * 1000000) as bigint)) as ts,
        p.speed_kmh,
        p.accel_mps2,
        p.grade,
        p.distance_m,
        p.fuel_rate_lps,
        case l.lag_s
            when 0 then p.f0 when 1 then p.f1 when 2 then p.f2 when 3 then p.f3
            when 4 then p.f4 when 5 then p.f5 when 6 then p.f6 when 7 then p.f7
            when 8 then p.f8 when 9 then p.f9 when 10 then p.f10
        end as fuel_rate_aligned_lps,
        p.power_kw,
        p.opmode,
        p.vehicle_type,
        s.split,
        p.source_file,
        p.source_line
    from powered as p
    join lags as l using (bus_id)
    join main.trip_split as s using (bus_id, trip_id)
)

select * from final order by bus_id, trip_id, ts
