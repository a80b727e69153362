-- model: vehicle
-- schema: main
-- description: The vehicle catalog as used by the calibration: one row per bus, typed, optional parameters filled with their defaults.
-- column bus_id: Bus identifier (key of the bus logs).
-- column vehicle_type: Vehicle type the bus is pooled into (e.g. diesel, hybrid).
-- column mass_kg: Test mass m, kg.
-- column drag_coefficient: Aerodynamic drag coefficient C_d (unitless).
-- column frontal_area_m2: Frontal area A_f, m^2.
-- column cr0: Rolling-resistance constant c_r0 (unitless).
-- column cr1: Rolling-resistance constant c_r1, h/km.
-- column cr2: Rolling-resistance constant c_r2 (unitless).
-- column driveline_efficiency: Driveline efficiency eta_d (0-1].
-- column altitude_factor: Altitude correction factor C_h (default 1).
-- column rotational_mass_factor: Mass factor lambda for rotating masses (default 0.1).
-- column max_power_kw: Engine power P_max, kW (NULL when not given; only the dynamics model uses it).
-- column tractive_axle_mass_kg: Mass on the tractive axle m_ta, kg (NULL when not given).
-- column road_adhesion: Road adhesion coefficient mu (NULL when not given).
-- column fuel_density_kg_per_l: Fuel density used to convert g/s logs, kg/L (default 0.84, diesel).
-- check: unique(bus_id)
-- check: not_null(bus_id, vehicle_type, mass_kg, drag_coefficient, frontal_area_m2, cr0, cr1, cr2, driveline_efficiency)
-- check: expression(mass_kg > 0 AND frontal_area_m2 > 0 AND drag_coefficient > 0)
-- check: expression(driveline_efficiency > 0 AND driveline_efficiency <= 1)
-- check: expression(fuel_density_kg_per_l > 0)
with source as (
    select * from build.raw_vehicle
),

typed as (
    select
        bus_id,
        lower(vehicle_type) as vehicle_type,
        try_cast(mass_kg as double) as mass_kg,
        try_cast(drag_coefficient as double) as drag_coefficient,
        try_cast(frontal_area_m2 as double) as frontal_area_m2,
        try_cast(cr0 as double) as cr0,
        try_cast(cr1 as double) as cr1,
        try_cast(cr2 as double) as cr2,
        try_cast(driveline_efficiency as double) as driveline_efficiency,
        coalesce(try_cast(altitude_factor as double), 1.0) as altitude_factor,
        coalesce(try_cast(rotational_mass_factor as double), 0.1) as rotational_mass_factor,
        try_cast(max_power_kw as double) as max_power_kw,
        try_cast(tractive_axle_mass_kg as double) as tractive_axle_mass_kg,
        try_cast(road_adhesion as double) as road_adhesion,
        coalesce(try_cast(fuel_density_kg_per_l as double),
                 getvariable('default_fuel_density_kg_per_l')) as fuel_density_kg_per_l
    from source
),

final as (
    select * from typed
)

select * from final order by bus_id
