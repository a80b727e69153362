-- model: trip_operations
-- schema: main
-- description: Per trip, from the logs and no fuel model (every clean sample, the fuel rate as logged, not lag-aligned): time, distance, fuel, fuel economy and the time and fuel spent idling (operating mode 1: below 1 mph, not braking). From the evaluation pass's per-trip sums (pipeline/fit_pass.py) over the trip's segments: time and fuel as left rectangles (each sample stands for the time to the next sample of its segment, so idle and the rest add up to the whole), distance as each segment's distance_m (the trapezoid of the logged speed, not an odometer). Gaps between segments (longer than gap_s) count nothing: totals are of the logged time, which ratios such as L/100 km feel much less.
-- column bus_id: Bus.
-- column trip_id: Trip.
-- column vehicle_type: Vehicle type of the bus.
-- column split: calibration or validation (the trip's split; both are measured operations).
-- column start_ts: First clean sample of the trip (UTC).
-- column n_samples: Clean samples.
-- column time_s: Logged time within the trip's segments, s.
-- column distance_km: Distance, km: the segments' distance_m (trapezoid of speed), summed.
-- column fuel_l: Fuel used as logged, L.
-- column l_per_100km: Fuel economy, L/100 km (NULL under 0.1 km).
-- column mpg_us: The same in miles per US gallon: 235.2146 / l_per_100km (NULL under 0.1 km or without fuel).
-- column l_per_h: Fuel per hour of logged time, L/h.
-- column mean_speed_kmh: distance_km / time (NULL without time), km/h.
-- column idle_s: Time in operating mode 1 (below 1 mph, not braking; a hybrid's engine-off time at rest included), s.
-- column idle_time_pct: idle_s, % of time_s.
-- column idle_fuel_l: Fuel used in operating mode 1, L.
-- column idle_fuel_pct: idle_fuel_l, % of fuel_l.
-- column stops: Stops: samples entering operating mode 1 from another mode within a segment (a trip or segment starting at rest is no stop).
-- column stops_per_km: stops / distance_km (NULL under 0.1 km).
-- check: not_null(bus_id, trip_id, vehicle_type, split, n_samples, time_s, distance_km, fuel_l, idle_s, idle_fuel_l, stops)
-- check: unique(bus_id, trip_id)
-- check: accepted_values(split: 'calibration', 'validation')
with sums as (
    -- per trip from the evaluation pass
    select * from build.trip_operation_sums
),

trips as (
    select bus_id, trip_id, start_ts from main.trip_split
),

final as (
    select
        s.bus_id,
        s.trip_id,
        v.vehicle_type,
        s.split,
        t.start_ts,
        cast(s.n as bigint) as n_samples,
        round_sig(s.time_s, 12) as time_s,
        round_sig(s.distance_km, 12) as distance_km,
        round_sig(s.fuel_l, 12) as fuel_l,
        round_sig(case when s.distance_km >= 0.1 then 100.0 * s.fuel_l / s.distance_km end, 12)
            as l_per_100km,
        round_sig(case when s.distance_km >= 0.1 and s.fuel_l > 0
                       -- miles per US gallon: 1.609344 km a mile, 3.785411784 L a gallon
                       then (s.distance_km / 1.609344) / (s.fuel_l / 3.785411784)
                  end, 12) as mpg_us,
        round_sig(case when s.time_s > 0 then 3600.0 * s.fuel_l / s.time_s end, 12) as l_per_h,
        round_sig(case when s.time_s > 0 then 3600.0 * s.distance_km / s.time_s end, 12)
            as mean_speed_kmh,
        round_sig(s.idle_s, 12) as idle_s,
        round_sig(case when s.time_s > 0 then 100.0 * s.idle_s / s.time_s end, 12)
            as idle_time_pct,
        round_sig(s.idle_fuel_l, 12) as idle_fuel_l,
        round_sig(case when s.fuel_l > 0 then 100.0 * s.idle_fuel_l / s.fuel_l end, 12)
            as idle_fuel_pct,
        cast(s.stops as bigint) as stops,
        round_sig(case when s.distance_km >= 0.1 then s.stops / s.distance_km end, 12)
            as stops_per_km
    from sums as s
    join main.vehicle as v using (bus_id)
    left join trips as t using (bus_id, trip_id)
)

select * from final order by bus_id, trip_id
