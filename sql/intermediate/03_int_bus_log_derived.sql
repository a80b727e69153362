-- model: int_bus_log_derived
-- schema: build
-- description: Clean rows split into segments at gaps, with acceleration (central differences), distance from speed, and robust grade.
-- check: not_null(bus_id, trip_id, segment, t_s, accel_mps2, distance_m, grade)
-- check: unique(bus_id, trip_id, t_s)
-- check: expression(abs(grade) <= getvariable('max_abs_grade') + 1e-12)
with clean as (
    select * from build.int_bus_log_deduped where gps_reason is null
),

gaps as (
    select
        *,
        t_s - lag(t_s) over (partition by bus_id, trip_id order by t_s) as dt_prev_s
    from clean
),

segmented as (
    select
        *,
        cast(sum(case when dt_prev_s > getvariable('gap_s') then 1 else 0 end) over (
            partition by bus_id, trip_id order by t_s rows unbounded preceding
        ) as integer) as segment
    from gaps
),

kinematics as (
    select
        *,
        lag(t_s) over w as t_prev,
        lead(t_s) over w as t_next,
        lag(speed_kmh) over w as v_prev,
        lead(speed_kmh) over w as v_next
    from segmented
    window w as (partition by bus_id, trip_id, segment order by t_s)
),

derived as (
    select
        *,
        -- central difference where both neighbours exist, one-sided at segment ends (m/s^2)
        coalesce(
            acceleration_mps2,
            (coalesce(v_next, speed_kmh) - coalesce(v_prev, speed_kmh))
                / nullif(coalesce(t_next, t_s) - coalesce(t_prev, t_s), 0) / 3.6,
            0.0
        ) as accel_derived_mps2,
        -- trapezoid distance from the previous sample (m)
        coalesce((speed_kmh + v_prev) / 2.0 / 3.6 * (t_s - t_prev), 0.0) as step_m
    from kinematics
),

distance as (
    select
        *,
        sum(step_m) over (
            partition by bus_id, trip_id, segment order by t_s rows unbounded preceding
        ) as distance_m,
        median(altitude_m) over (
            partition by bus_id, trip_id, segment order by t_s
            rows between cast(getvariable('altitude_median_window') as integer) preceding
                and cast(getvariable('altitude_median_window') as integer) following
        ) as altitude_smooth_m,
        median(road_grade) over (
            partition by bus_id, trip_id, segment order by t_s
            rows between cast(getvariable('altitude_median_window') as integer) preceding
                and cast(getvariable('altitude_median_window') as integer) following
        ) as supplied_grade_smooth
    from derived
),

grade_window as (
    select
        *,
        regr_slope(altitude_smooth_m, distance_m) over g as altitude_slope,
        max(distance_m) over g - min(distance_m) over g as window_span_m
    from distance
    window g as (
        partition by bus_id, trip_id, segment order by distance_m
        range between getvariable('grade_window_m') preceding
            and getvariable('grade_window_m') following
    )
),

grade_raw as (
    select
        *,
        coalesce(
            supplied_grade_smooth,
            case when window_span_m >= getvariable('grade_min_span_m') then altitude_slope end
        ) as grade_estimate
    from grade_window
),

grade_filled as (
    select
        *,
        coalesce(
            grade_estimate,
            last_value(grade_estimate ignore nulls) over (
                partition by bus_id, trip_id, segment order by t_s rows unbounded preceding),
            first_value(grade_estimate ignore nulls) over (
                partition by bus_id, trip_id, segment order by t_s
                rows between current row and unbounded following),
            0.0
        ) as grade_unclipped
    from grade_raw
),

final as (
    select
        source_file,
        source_line,
        bus_id,
        trip_id,
        segment,
        t_s,
        speed_kmh,
        accel_derived_mps2 as accel_mps2,
        greatest(least(grade_unclipped, getvariable('max_abs_grade')),
                 -getvariable('max_abs_grade')) as grade,
        distance_m,
        altitude_m,
        latitude,
        longitude,
        fuel_rate_lps
    from grade_filled
)

select * from final
