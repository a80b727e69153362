-- model: int_bus_log_power
-- schema: build
-- description: Clean rows with engine power from equations (3) and (9) and the fuel rate 0..10 s later (f0..f10, NULL when that sample is missing or in another segment), for the lag scan.
-- check: not_null(power_kw, vehicle_type)
with derived as (
    select * from build.int_bus_log_derived
),

powered as (
    select
        d.*,
        v.vehicle_type,
        tractive_power_kw(d.speed_kmh, d.accel_mps2, d.grade, v.mass_kg, v.drag_coefficient,
                          v.frontal_area_m2, v.cr0, v.cr1, v.cr2, v.driveline_efficiency,
                          v.altitude_factor, v.rotational_mass_factor) as power_kw,
        moves_opmode(d.speed_kmh, d.accel_mps2,
            tractive_power_kw(d.speed_kmh, d.accel_mps2, d.grade, v.mass_kg, v.drag_coefficient,
                              v.frontal_area_m2, v.cr0, v.cr1, v.cr2, v.driveline_efficiency,
                              v.altitude_factor, v.rotational_mass_factor)
                / (v.mass_kg / 1000.0)) as opmode
    from derived as d
    join main.vehicle as v on v.bus_id = d.bus_id
),

shifted as (
    select
        *,
        fuel_rate_lps as f0,
        case when lead(t_s, 1) over w - t_s = 1 then lead(fuel_rate_lps, 1) over w end as f1,
        case when lead(t_s, 2) over w - t_s = 2 then lead(fuel_rate_lps, 2) over w end as f2,
        case when lead(t_s, 3) over w - t_s = 3 then lead(fuel_rate_lps, 3) over w end as f3,
        case when lead(t_s, 4) over w - t_s = 4 then lead(fuel_rate_lps, 4) over w end as f4,
        case when lead(t_s, 5) over w - t_s = 5 then lead(fuel_rate_lps, 5) over w end as f5,
        case when lead(t_s, 6) over w - t_s = 6 then lead(fuel_rate_lps, 6) over w end as f6,
        case when lead(t_s, 7) over w - t_s = 7 then lead(fuel_rate_lps, 7) over w end as f7,
        case when lead(t_s, 8) over w - t_s = 8 then lead(fuel_rate_lps, 8) over w end as f8,
        case when lead(t_s, 9) over w - t_s = 9 then lead(fuel_rate_lps, 9) over w end as f9,
        case when lead(t_s, 10) over w - t_s = 10 then lead(fuel_rate_lps, 10) over w end as f10
    from powered
    window w as (partition by bus_id, trip_id, segment order by t_s)
),

final as (
    select * from shifted
)

select * from final
