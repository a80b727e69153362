"""Deterministic synthetic 1 Hz bus logs for the Eco-CACC calibration pipeline.

Everything here is SYNTHETIC. It imitates the field data of study.md section 2 (per-second
speed, fuel rate, latitude, longitude and altitude of Blacksburg Transit buses driving US 460
and local streets around Blacksburg, VA) closely enough to exercise ingest, cleaning, power
derivation and the VT-CPFM fit, while the true answers stay known.

How a trip is made
------------------
1. Route: a fixed 15.2 km loop (downtown Blacksburg -> campus -> N Main St (US 460
   Business) -> US 460 at 65 mph -> S Main St -> residential streets -> downtown), a
   polyline of lat/lon vertices with speed limits 25/35/45/65 mph per leg, 24 bus stops,
   9 signals and a smooth periodic elevation profile (601-651 m, grades up to +-6 %).
   The route does not depend on the seed; even trips run it counter-clockwise, odd ones
   clockwise.
2. Driver: a 1 Hz kinematic driver model (piecewise-constant acceleration within each
   second) that follows the speed limit times a personal factor plus Ornstein-Uhlenbeck
   speed noise, anticipates limit drops and slow traffic, stops at served bus stops
   (dwell 10-40 s) and red signals (5-60 s), rarely brakes hard for a late amber
   (2.6-3.2 m/s^2). Acceleration is capped by a driver comfort curve (1.1-1.5 m/s^2 from
   rest, falling with speed), a jerk limit and the engine: equation (9) power may not
   exceed throttle_max * P_max.
3. Truth: speed u (km/h), the centred acceleration a(t) = (v(t+1) - v(t-1)) / 2 of the true
   speed (m/s^2), the true grade at the true position, and the power
   ``physics.vehicle_power_kw(vehicle, u, a, G)`` (study.md equation 9).
4. Fuel: :data:`TRUE_ENGINE`, an engine model of its own (NOT the VT-CPFM quadratic):
   Willans-type, fuel power = (brake power + friction(engine speed) + accessories) /
   indicated efficiency(load). Diesel: gear / torque-converter estimate of engine speed,
   gearbox losses, idle ~5.8 L/h, fuel cut-off under hard braking. Hybrid: battery with
   regenerative braking, partial electric assist, engine charging, electric accessories;
   the engine always runs while moving and stops at standstill (after a delay, not while
   warming up or when the battery is low), so its fuel is zero only at a standstill.
5. Sensors: fuel dead time (:attr:`BusSpec.fuel_dead_time_s`, 2 s diesel, 1 s hybrid) then
   a short first-order lag, gaussian noise, 0.05 L/h quantisation, never negative; speed
   noise; GPS noise (~3 m, correlated); altitude noise (a few m plus slow drift); a logger
   grade signal (file 1901.csv only) with realistic spikes at low speed (saturating at
   +-2.7).
6. Files in varied but valid formats and units, with a low, counted rate of faults
   (dropouts of 6-30 s, duplicated rows, GPS spikes of 300-800 m, garbled CSV lines,
   250 km/h speeds, fuel -1):

   =========================== ========================================================
   ``bus/1901.csv``            6 trips, trip_id; speed_mph, fuel_rate_gph (US gal/h),
                               altitude_ft, road_grade; ISO 8601 with -05:00 offset;
                               one truncated line
   ``bus/1902-<date>-<n>.csv`` one trip per file, no trip_id (trip = file stem);
                               mixed-case Bus_ID, Speed_MPH, Fuel_Rate_GPH, Altitude_M
   ``bus/6011.csv``            6 trips, trip_id first; speed_kmh, fuel_rate_lph,
                               altitude_m; Unix epoch seconds; one "ERR" fuel field
   ``bus/6012.parquet``        6 trips; speed_mps, fuel_rate_mls (mL/s), altitude_ft;
                               naive local ISO 8601 strings
   =========================== ========================================================

Public API
----------
- :func:`write_bus_sample` writes ``out_dir/bus/*``, ``out_dir/vehicles.csv`` and
  ``out_dir/SAMPLE_DATA.json`` and returns the summary dict (same content as the JSON).
- :func:`simulate_trip` returns one trip in memory (SI / km/h units, truth and measured).
- :func:`trip_rng` the generator used for trip ``k`` of bus ``i`` by :func:`write_bus_sample`.
- :data:`BUSES`, :class:`BusSpec`, :data:`TRUE_ENGINE`, :data:`ROUTE`.

``python -m pipeline.sample_data.bus OUT_DIR [--seed N]`` does the same from a shell.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import physics
from pipeline.config import SAMPLE_MARKER
from pipeline.sample_data import atomic_path

DEFAULT_SEED = 20261213
GENERATOR = "pipeline.sample_data.bus"

KMH_PER_MPH = 1.609344
LITRES_PER_US_GALLON = 3.785411784
M_PER_FT = 0.3048
DIESEL_LHV_KJ_PER_KG = 42_800.0
"""Lower heating value of diesel fuel, kJ/kg."""
LOCAL_TZ = timezone(timedelta(hours=-5), "EST")
"""Blacksburg local time in early March 2026 (before the DST change of 8 March)."""
FUEL_QUANTUM_LPH = 0.05
"""Resolution of the fuel-rate signal (J1939 SPN 183 style), L/h."""
GRADE_LOGGER_LIMIT = 2.7
"""The logger's grade channel saturates at +-2.7 (rise/run)."""


# --------------------------------------------------------------------------------------
# Buses
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusSpec:
    """One synthetic bus: catalog parameters plus its fuel-sensor characteristics."""

    bus_id: str
    vehicle_type: str  # "diesel" or "hybrid"
    vehicle: physics.Vehicle
    fuel_density_kg_per_l: float = 0.84
    description: str = ""
    fuel_dead_time_s: int = 2
    """True dead time of the logged fuel rate behind the engine's fuel rate, s."""
    fuel_time_constant_s: float = 0.4
    """First-order time constant of the fuel sensor after the dead time, s."""
    schedule_offset_min: int = 0
    """Minutes added to the trip start times (buses do not all leave together)."""


def _vehicle(mass_kg, frontal_area_m2, max_power_kw, tractive_axle_mass_kg) -> physics.Vehicle:
    return physics.Vehicle(
        mass_kg=mass_kg, drag_coefficient=0.78, frontal_area_m2=frontal_area_m2, cr0=1.25,
        cr1=0.0328, cr2=4.575, driveline_efficiency=0.94,
        # C_h = 1 - 0.085 * H(km) at Blacksburg's ~635 m.
        altitude_factor=0.946, rotational_mass_factor=0.1, max_power_kw=max_power_kw,
        tractive_axle_mass_kg=tractive_axle_mass_kg, road_adhesion=0.6)


_DIESEL = _vehicle(12_840.0, 7.4, 209.0, 8_350.0)
_HYBRID = _vehicle(14_125.0, 7.0, 250.0, 9_180.0)

BUSES: tuple[BusSpec, ...] = (
    BusSpec("1901", "diesel", _DIESEL, description="New Flyer 40-ft diesel (series 19XX)",
            fuel_dead_time_s=2, fuel_time_constant_s=0.4, schedule_offset_min=0),
    BusSpec("1902", "diesel", _DIESEL, description="New Flyer 40-ft diesel (series 19XX)",
            fuel_dead_time_s=2, fuel_time_constant_s=0.4, schedule_offset_min=23),
    BusSpec("6011", "hybrid", _HYBRID,
            description="New Flyer 40-ft diesel-electric hybrid (series 601X)",
            fuel_dead_time_s=1, fuel_time_constant_s=0.3, schedule_offset_min=41),
    BusSpec("6012", "hybrid", _HYBRID,
            description="New Flyer 40-ft diesel-electric hybrid (series 601X)",
            fuel_dead_time_s=1, fuel_time_constant_s=0.3, schedule_offset_min=67),
)
TRIPS_PER_BUS = 6


# --------------------------------------------------------------------------------------
# The true engine models (used only here)
# --------------------------------------------------------------------------------------
def _friction_kw(rpm, displacement_l):
    """Engine friction power, kW, from a friction mean effective pressure rising with speed."""
    krpm = np.asarray(rpm, dtype=float) / 1000.0
    fmep_pa = (0.95 + 0.20 * krpm + 0.06 * krpm * krpm) * 1e5
    return fmep_pa * displacement_l * 1e-3 * krpm * 1000.0 / 120.0 / 1000.0


def _indicated_efficiency(brake_kw, eta_peak, p_rated_kw, low_load_penalty, low_load_kw,
                          high_load_penalty):
    """Indicated efficiency: poorer at light load, falling slightly towards full load."""
    pb = np.maximum(np.asarray(brake_kw, dtype=float), 0.0)
    return eta_peak * (1.0 - low_load_penalty * np.exp(-pb / low_load_kw)) \
        * (1.0 - high_load_penalty * (pb / p_rated_kw) ** 2)


@dataclass(frozen=True)
class DieselEngineModel:
    """Diesel bus: 8.9 L engine behind a 6-speed automatic with torque converter.

    Engine speed from vehicle speed, gear (load-dependent shift schedule) and converter
    slip in first gear; brake power = P / (eta_converter * eta_gearbox) for P >= 0;
    fuel power = (P_brake + P_friction(rpm) + P_accessories) / eta_indicated(P_brake), with
    the indicated efficiency poorer at light load; fuel cut-off under hard braking
    (P < ``cutoff_power_kw`` above ``cutoff_speed_mps``), else idle-governor fuel. Idle at
    standstill is about 5.8 L/h (accessories drawn per trip from ``accessories_kw``).
    """

    displacement_l: float = 8.9
    idle_rpm: float = 700.0
    gear_ratios: tuple[float, ...] = (3.49, 1.86, 1.41, 1.00, 0.75, 0.65)
    final_drive: float = 4.63
    wheel_radius_m: float = 0.498
    downshift_rpm: float = 1000.0
    downshift_rpm_per_load: float = 450.0
    eta_peak: float = 0.42
    low_load_penalty: float = 0.16
    low_load_kw: float = 30.0
    high_load_penalty: float = 0.04
    p_rated_kw: float = 209.0
    gearbox_efficiency: float = 0.82
    """Automatic gearbox (pump, spin and gear losses) between engine and driveline."""
    standstill_drag_kw: float = 3.0
    """Converter drag and pump load when idling in drive at standstill, kW."""
    accessories_kw: tuple[float, float] = (11.0, 13.0)
    """Range of the mechanical accessory load (fan, compressors, alternator, HVAC), kW."""
    cutoff_power_kw: float = -120.0
    cutoff_speed_mps: float = 3.0

    def evaluate(self, power_kw, speed_mps, accessories_kw, fuel_density_kg_per_l):
        """Fuel rate (L/s), engine speed (rpm) and gear (0 = standstill) per sample."""
        p = np.asarray(power_kw, dtype=float)
        v = np.asarray(speed_mps, dtype=float)
        load = np.clip(p / self.p_rated_kw, 0.0, 1.0)
        wheel_rpm = v / self.wheel_radius_m * 60.0 / (2.0 * math.pi)
        ratios = np.asarray(self.gear_ratios) * self.final_drive
        geared = wheel_rpm[:, None] * ratios[None, :]
        ok = geared >= (self.downshift_rpm + self.downshift_rpm_per_load * load)[:, None]
        idx = np.arange(len(ratios))[None, :]
        gear_idx = np.where(ok, idx, 0).max(axis=1)
        rpm_geared = geared[np.arange(len(v)), gear_idx]
        first = gear_idx == 0
        converter_rpm = self.idle_rpm + 650.0 * load ** 0.7
        rpm = np.where(first, np.maximum(rpm_geared, converter_rpm), rpm_geared)
        rpm = np.maximum(rpm, self.idle_rpm)
        speed_ratio = np.clip(rpm_geared / rpm, 0.0, 1.0)
        eta_tc = np.where(first, 0.80 + 0.18 * speed_ratio, 1.0)
        moving = v > 0.0
        rpm = np.where(moving, rpm, self.idle_rpm)
        gear = np.where(moving, gear_idx + 1, 0)
        brake = np.maximum(p, 0.0) / (eta_tc * self.gearbox_efficiency)
        # idling in drive at standstill: converter drag and pump load
        brake = np.where(moving, brake, self.standstill_drag_kw)
        eta_i = _indicated_efficiency(brake, self.eta_peak, self.p_rated_kw,
                                      self.low_load_penalty, self.low_load_kw,
                                      self.high_load_penalty)
        fuel_kw = (brake + _friction_kw(rpm, self.displacement_l) + accessories_kw) / eta_i
        cut = (p < self.cutoff_power_kw) & (v > self.cutoff_speed_mps)
        fuel_kw = np.where(cut, 0.0, fuel_kw)
        return fuel_kw / (DIESEL_LHV_KJ_PER_KG * fuel_density_kg_per_l), rpm, gear


@dataclass(frozen=True)
class HybridPowertrainModel:
    """Hybrid bus: 6.7 L engine, two-mode electric transmission, small battery.

    While moving the engine always runs (fuel never zero): braking power is partly
    regenerated; positive power is shared with the motors by a state-of-charge dependent
    fraction; low charge adds an engine charging load. The engine stops
    ``engine_off_delay_s`` after the bus comes to a complete stop (fuel exactly zero) --
    except during the warm-up idle at the start of a trip and when the battery, which feeds
    the electric accessories at standstill, falls below ``soc_restart`` (then the engine
    idles and charges until ``soc_stop`` or until the bus moves). Engine speed follows an
    operating line of engine power. Fuel power as for the diesel model.
    """

    displacement_l: float = 6.7
    idle_rpm: float = 800.0
    eta_peak: float = 0.42
    low_load_penalty: float = 0.16
    low_load_kw: float = 30.0
    high_load_penalty: float = 0.04
    p_rated_kw: float = 209.0
    battery_kwh: float = 2.4
    """Usable energy window of the battery, kWh (state of charge 0..1 of that window)."""
    motor_max_kw: float = 100.0
    regen_max_kw: float = 110.0
    regen_efficiency: float = 0.68
    assist_efficiency: float = 0.88
    charge_efficiency: float = 0.90
    assist_fraction: float = 0.70
    soc_target: float = 0.6
    charge_gain_kw: float = 120.0
    charge_max_kw: float = 22.0
    standstill_charge_kw: float = 8.0
    soc_restart: float = 0.40
    soc_stop: float = 0.55
    engine_off_delay_s: int = 8
    electric_accessories_kw: float = 5.0
    mechanical_accessories_kw: float = 9.0
    """Mechanical load while the engine runs (air compressor, fan, power steering), kW."""

    def evaluate(self, power_kw, speed_mps, soc0=0.6, accessories_scale=1.0, warmup_s=0):
        """Fuel rate (L/s), engine speed (rpm, 0 when off), engine power and SOC per sample."""
        p = np.asarray(power_kw, dtype=float)
        v = np.asarray(speed_mps, dtype=float)
        n = len(p)
        engine_kw = np.zeros(n)
        on = np.zeros(n, dtype=bool)
        soc_out = np.empty(n)
        soc = float(soc0)
        cap_kj = self.battery_kwh * 3600.0
        e_acc = self.electric_accessories_kw * accessories_scale
        stopped_for = 0
        idling_to_charge = False
        for i in range(n):
            pi = float(p[i])
            batt_kw = -e_acc  # + charges the battery
            if v[i] > 0.0:
                stopped_for = 0
                idling_to_charge = False
                running = True
                if pi < 0.0:
                    regen = 0.0 if soc >= 0.95 else min(-pi * self.regen_efficiency,
                                                         self.regen_max_kw)
                    batt_kw += regen
                    pe = 0.0
                else:
                    frac = self.assist_fraction * min(max((soc - 0.2) / 0.3, 0.0), 1.0)
                    assist = min(frac * pi, self.motor_max_kw)
                    batt_kw -= assist / self.assist_efficiency
                    pe = pi - assist
            else:
                stopped_for += 1
                if soc < self.soc_restart:
                    idling_to_charge = True
                elif soc >= self.soc_stop:
                    idling_to_charge = False
                running = (i < warmup_s or stopped_for <= self.engine_off_delay_s
                           or idling_to_charge)
                pe = 0.0
            if running:
                # the engine charges the battery when regeneration does not (P >= 0)
                charge = 0.0 if pi < 0.0 else min(
                    max(self.charge_gain_kw * (self.soc_target - soc), 0.0),
                    self.charge_max_kw if v[i] > 0.0 else self.standstill_charge_kw)
                pe += charge
                batt_kw += charge * self.charge_efficiency
                engine_kw[i] = pe
                on[i] = True
            soc = min(max(soc + batt_kw / cap_kj, 0.0), 1.0)
            soc_out[i] = soc
        rpm = np.where(on, self.idle_rpm + 1300.0 * np.clip(engine_kw / self.p_rated_kw, 0, 1)
                       ** 0.8, 0.0)
        eta_i = _indicated_efficiency(engine_kw, self.eta_peak, self.p_rated_kw,
                                      self.low_load_penalty, self.low_load_kw,
                                      self.high_load_penalty)
        fuel_kw = (engine_kw + _friction_kw(rpm, self.displacement_l)
                   + self.mechanical_accessories_kw) / eta_i
        fuel_kw = np.where(on, fuel_kw, 0.0)
        return fuel_kw / (DIESEL_LHV_KJ_PER_KG * 0.84), rpm, engine_kw, soc_out


TRUE_ENGINE = {"diesel": DieselEngineModel(), "hybrid": HybridPowertrainModel()}
"""The engine models that make the true fuel rate, by vehicle type (synthetic truth)."""


# --------------------------------------------------------------------------------------
# Route
# --------------------------------------------------------------------------------------
_WAYPOINTS = (
    # (lat, lon, speed limit in mph of the leg that starts here)
    (37.22960, -80.41390, 25),  # 0 downtown Blacksburg, Main St at College Ave
    (37.23050, -80.41900, 25),  # 1 College Ave westbound
    (37.23250, -80.42350, 25),  # 2 campus
    (37.23600, -80.42500, 35),  # 3
    (37.23900, -80.42200, 35),  # 4 Toms Creek Rd
    (37.24150, -80.41900, 45),  # 5 N Main St (US 460 Business)
    (37.24600, -80.42150, 45),  # 6
    (37.25000, -80.42500, 45),  # 7
    (37.25100, -80.43100, 65),  # 8 ramp onto US 460
    (37.24800, -80.43700, 65),  # 9
    (37.24200, -80.44200, 65),  # 10
    (37.23500, -80.44500, 65),  # 11
    (37.22700, -80.44600, 65),  # 12
    (37.21900, -80.44300, 65),  # 13
    (37.21100, -80.43800, 65),  # 14
    (37.20500, -80.43100, 45),  # 15 exit towards S Main St
    (37.20150, -80.42400, 35),  # 16
    (37.19900, -80.41800, 35),  # 17 Tech Center Dr
    (37.20150, -80.41200, 25),  # 18
    (37.20600, -80.40900, 25),  # 19 residential streets
    (37.21100, -80.40800, 25),  # 20
    (37.21500, -80.41100, 35),  # 21
    (37.21700, -80.41500, 35),  # 22 S Main St northbound
    (37.22400, -80.41600, 25),  # 23
    (37.22960, -80.41390, 25),  # 24 back downtown
)
_SIGNAL_VERTICES = (1, 2, 4, 5, 7, 16, 18, 22, 23)
_ELEVATION_COMPONENTS = (
    # (cycles per loop, amplitude m, phase rad) -- periodic so the loop closes
    (1, 6.5, 0.4), (3, 6.0, 2.1), (7, 3.0, 4.0), (15, 1.3, 1.1), (31, 0.45, 5.2),
)
_ELEVATION_BASE_M = 626.0
_MAX_GRADE = 0.06
M_PER_DEG_LAT = 111_320.0


@dataclass(frozen=True)
class Route:
    """The fixed loop: geometry, limits, stops, signals and elevation (route coordinates)."""

    lat: np.ndarray = field(repr=False)
    lon: np.ndarray = field(repr=False)
    leg_limit_kmh: np.ndarray = field(repr=False)

    @cached_property
    def _xy(self):
        lat0 = float(self.lat[0])
        x = (self.lon - self.lon[0]) * M_PER_DEG_LAT * math.cos(math.radians(lat0))
        y = (self.lat - self.lat[0]) * M_PER_DEG_LAT
        return x, y

    @cached_property
    def vertex_distance_m(self) -> np.ndarray:
        x, y = self._xy
        return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])

    @property
    def length_m(self) -> float:
        return float(self.vertex_distance_m[-1])

    @cached_property
    def _elevation_scale(self) -> float:
        s = np.linspace(0.0, self.length_m, 20_001)
        raw = self._raw_grade(s)
        return _MAX_GRADE / float(np.max(np.abs(raw)))

    def _raw_grade(self, s):
        s = np.asarray(s, dtype=float)
        g = np.zeros_like(s)
        for k, amp, phase in _ELEVATION_COMPONENTS:
            w = 2.0 * math.pi * k / self.length_m
            g = g + amp * w * np.cos(w * s + phase)
        return g

    def elevation_m(self, s):
        """Road elevation (m) at route distance s (m)."""
        s = np.asarray(s, dtype=float)
        z = np.zeros_like(s)
        for k, amp, phase in _ELEVATION_COMPONENTS:
            w = 2.0 * math.pi * k / self.length_m
            z = z + amp * np.sin(w * s + phase)
        return _ELEVATION_BASE_M + self._elevation_scale * z

    def grade(self, s):
        """Road grade (rise/run) in the route direction at route distance s (m)."""
        return self._elevation_scale * self._raw_grade(s)

    def position(self, s):
        """(lat, lon) in degrees at route distance s (m), linear along the polyline."""
        d = self.vertex_distance_m
        s = np.asarray(s, dtype=float)
        return np.interp(s, d, self.lat), np.interp(s, d, self.lon)

    def limit_kmh(self, s):
        """Posted speed limit (km/h) at route distance s (m)."""
        d = self.vertex_distance_m
        idx = np.clip(np.searchsorted(d, np.asarray(s, dtype=float), side="right") - 1,
                      0, len(self.leg_limit_kmh) - 1)
        return self.leg_limit_kmh[idx]

    @cached_property
    def signals_m(self) -> np.ndarray:
        """Signalised intersections (route distance of the junction centre, m)."""
        return np.asarray([self.vertex_distance_m[i] for i in _SIGNAL_VERTICES])

    @cached_property
    def stops_m(self) -> np.ndarray:
        """Bus stops (route distance, m): every ~380 m on legs below 65 mph, clear of signals."""
        out = []
        s = 150.0
        while s < self.length_m - 150.0:
            local = self.limit_kmh(s) < 100.0
            clear = np.min(np.abs(self.signals_m - s)) > 70.0
            if local and clear:
                out.append(s)
                s += 380.0
            else:
                s += 25.0
        return np.asarray(out)


def _make_route() -> Route:
    wp = np.asarray(_WAYPOINTS, dtype=float)
    return Route(lat=wp[:, 0].copy(), lon=wp[:, 1].copy(),
                 leg_limit_kmh=wp[:-1, 2] * KMH_PER_MPH)


ROUTE = _make_route()


# --------------------------------------------------------------------------------------
# One trip
# --------------------------------------------------------------------------------------
def trip_rng(seed: int, bus_index: int, trip_index: int) -> np.random.Generator:
    """Random generator of trip ``trip_index`` of ``BUSES[bus_index]`` (independent streams)."""
    return np.random.default_rng([int(seed), int(bus_index), int(trip_index)])


def trip_start(bus: BusSpec, trip_index: int) -> datetime:
    """Scheduled start (local time, EST) of trip ``trip_index``: two trips a day from 2 March."""
    day = datetime(2026, 3, 2, tzinfo=LOCAL_TZ) + timedelta(days=trip_index // 2)
    hour = 8 if trip_index % 2 == 0 else 13
    return day + timedelta(hours=hour, minutes=bus.schedule_offset_min + 7 * (trip_index % 3))


@dataclass
class _Plan:
    length_m: float
    direction: int  # +1 route direction, -1 reverse
    ev_pos: np.ndarray
    ev_dwell: np.ndarray
    ev_brake: np.ndarray
    v_des: np.ndarray  # per metre of trip distance, m/s
    v_env: np.ndarray  # braking envelope of v_des, m/s
    grade: np.ndarray  # per metre of trip distance, travel direction
    idle_start_s: int


def _route_s(plan: _Plan, s_trip):
    s_trip = np.asarray(s_trip, dtype=float)
    return s_trip if plan.direction > 0 else plan.length_m - s_trip


def _plan_trip(trip_index: int, rng: np.random.Generator) -> _Plan:
    route = ROUTE
    length = route.length_m
    direction = 1 if trip_index % 2 == 0 else -1

    def to_trip(pos):
        pos = np.asarray(pos, dtype=float)
        return pos if direction > 0 else length - pos

    events = []  # (pos, dwell, brake decel that triggers braking)
    for p in to_trip(route.stops_m):
        if rng.random() < 0.62:
            events.append((float(p), int(rng.integers(10, 41)), float(rng.uniform(0.9, 1.6))))
    for p in to_trip(route.signals_m) - 10.0:  # stop line 10 m before the junction
        r = rng.random()
        if r < 0.04:  # late amber: hard stop
            events.append((float(p), int(rng.integers(20, 61)), float(rng.uniform(2.6, 3.2))))
        elif r < 0.50:  # red: stop behind a queue
            queue = float(rng.choice([0.0, 0.0, 9.0, 18.0, 27.0]))
            events.append((float(p) - queue, int(rng.integers(5, 61)),
                           float(rng.uniform(1.0, 1.9))))
    events.sort()
    # terminal at the end of the loop
    events.append((length - 2.0, int(rng.integers(20, 61)), float(rng.uniform(1.0, 1.5))))
    ev = np.asarray(events)

    grid = np.arange(0.0, length + 200.0, 1.0)
    s_route = grid if direction > 0 else length - grid
    s_route = np.clip(s_route, 0.0, length)
    factor = rng.uniform(0.93, 1.02)
    v_des = route.limit_kmh(s_route) / 3.6 * factor
    # occasional slow traffic on local legs
    for _ in range(int(rng.integers(0, 3))):
        start = rng.uniform(300.0, length - 800.0)
        span = rng.uniform(150.0, 400.0)
        sel = (grid >= start) & (grid < start + span)
        v_des[sel] *= rng.uniform(0.5, 0.8)
    b_env = 0.6
    # v_env(s)^2 = min_{s' >= s} v_des(s')^2 + 2 b (s' - s)
    q = v_des * v_des + 2.0 * b_env * grid
    v_env = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2.0 * b_env * grid, 0.0))
    grade = route.grade(s_route) * direction
    return _Plan(length_m=length, direction=direction, ev_pos=ev[:, 0], ev_dwell=ev[:, 1],
                 ev_brake=ev[:, 2], v_des=v_des, v_env=v_env, grade=grade,
                 idle_start_s=int(rng.integers(40, 121)))


def _drive(bus: BusSpec, plan: _Plan, rng: np.random.Generator):
    """Run the driver model at 1 Hz; return true distance (m) and speed (m/s) per second."""
    veh = bus.vehicle
    a0_driver = rng.uniform(1.1, 1.5)
    throttle_max = rng.uniform(0.82, 0.95)
    p_cap = throttle_max * veh.max_power_kw
    kp = rng.uniform(0.3, 0.45)
    jerk_up, jerk_down = 0.6, 1.2
    tau_ou, sig_ou = 15.0, 0.45
    n_grid = len(plan.v_des)
    ev_pos, ev_dwell, ev_brake = plan.ev_pos, plan.ev_dwell, plan.ev_brake
    n_ev = len(ev_pos)
    # pre-drawn noise (fast, deterministic)
    max_steps = 7200
    ou_noise = rng.standard_normal(max_steps) * sig_ou * math.sqrt(2.0 / tau_ou)
    jitter = rng.standard_normal(max_steps) * 0.04

    s, v, a_prev, ou = 0.0, 0.0, 0.0, 0.0
    out_s, out_v = [], []
    for _ in range(plan.idle_start_s):
        out_s.append(s)
        out_v.append(0.0)
    k, wait, braking, step = 0, 0, False, 0
    while step < max_steps - 1:
        step += 1
        if wait > 0:
            wait -= 1
            out_s.append(s)
            out_v.append(0.0)
            if wait == 0 and k >= n_ev:
                break
            continue
        i = min(int(s), n_grid - 1)
        ou += -ou / tau_ou + ou_noise[step]
        v_des = max(0.5, min(plan.v_env[i], plan.v_des[i] + ou))
        a = kp * (v_des - v)
        a_cap = a0_driver * max(0.35, 1.0 - 0.025 * v)
        # engine limit: equation (9) power <= throttle_max * P_max, checked at the speed
        # reached at the end of the second (power is linear in the acceleration)
        # (at the start speed too when the engine cannot even hold the speed)
        u_end = (v + a_cap) * 3.6
        p0 = physics.vehicle_power_kw(veh, u_end, 0.0, plan.grade[i])
        p1 = physics.vehicle_power_kw(veh, u_end, 1.0, plan.grade[i])
        a_cap = min(a_cap, (p_cap - p0) / (p1 - p0))
        if a_cap < 0.0 and v > 0.0:
            p0 = physics.vehicle_power_kw(veh, v * 3.6, 0.0, plan.grade[i])
            p1 = physics.vehicle_power_kw(veh, v * 3.6, 1.0, plan.grade[i])
            a_cap = min(a_cap, (p_cap - p0) / (p1 - p0))
        a = min(max(a + jitter[step], -1.2), a_cap)
        a = min(a, a_prev + jerk_up)
        if not braking:
            a = max(a, a_prev - jerk_down)
        d = ev_pos[k] - s
        a_req = v * v / (2.0 * max(d, 0.05))
        # brake now if waiting one more second would need more than the driver's decel
        a_next = v * v / (2.0 * max(d - v, 0.05))
        if braking or a_next >= ev_brake[k]:
            braking = True
            a = min(a, -a_req)
        v_new = v + a
        s_new = s + v + 0.5 * a
        if braking and (v_new <= 0.05 or s_new >= ev_pos[k] - 0.05 or d < 0.2):
            v_new, s_new = 0.0, max(ev_pos[k], s)
            wait = int(ev_dwell[k])
            k += 1
            braking = False
            a = 0.0
        elif v_new < 0.0:
            v_new, s_new = 0.0, s
        s, v, a_prev = s_new, v_new, a
        out_s.append(s)
        out_v.append(v)
    return np.asarray(out_s), np.asarray(out_v)


def _ou(rng, n, sigma, tau):
    """Stationary Ornstein-Uhlenbeck series (1 s steps)."""
    phi = math.exp(-1.0 / tau)
    e = rng.standard_normal(n) * sigma * math.sqrt(1.0 - phi * phi)
    out = np.empty(n)
    x = rng.standard_normal() * sigma
    for i in range(n):
        x = phi * x + e[i]
        out[i] = x
    return out


def _fuel_sensor(true_lps, dead_time_s, tau_s, rng):
    """Logged fuel rate (L/s): dead time, first-order lag, noise, quantisation, >= 0."""
    n = len(true_lps)
    delayed = np.concatenate([np.full(dead_time_s, true_lps[0]), true_lps[:n - dead_time_s]])
    alpha = 1.0 - math.exp(-1.0 / tau_s)
    lagged = np.empty(n)
    y = float(delayed[0])
    for i in range(n):
        y += alpha * (float(delayed[i]) - y)
        lagged[i] = y
    lph = lagged * 3600.0
    noisy = lph + rng.standard_normal(n) * (0.20 + 0.015 * lph)
    noisy = np.where(delayed > 0.0, noisy, 0.0)
    q = np.round(np.maximum(noisy, 0.0) / FUEL_QUANTUM_LPH) * FUEL_QUANTUM_LPH
    return q / 3600.0


def simulate_trip(bus: BusSpec, trip_index: int, rng: np.random.Generator,
                  start: datetime | None = None) -> pd.DataFrame:
    """Simulate one trip of ``bus``; one row per second.

    Parameters
    ----------
    bus : the bus (see :data:`BUSES`).
    trip_index : 0-based; even trips run the loop in route direction, odd ones reversed.
    rng : the random generator (see :func:`trip_rng`).
    start : start time (aware); default :func:`trip_start`.

    Returns
    -------
    DataFrame with identification ``bus_id, vehicle_type, trip_id, time_s, timestamp``;
    the measured log ``speed_kmh, fuel_rate_lps, latitude, longitude, altitude_m,
    road_grade`` (sensor effects applied, no file faults); and the truth
    ``true_distance_m, true_speed_kmh, true_accel_mps2, true_grade, true_elevation_m,
    true_latitude, true_longitude, true_power_kw`` (equation 9),
    ``true_fuel_rate_lps`` (engine fuel, no sensor lag or noise), ``engine_speed_rpm``,
    ``gear`` (diesel, 0 at standstill; hybrid 0) and ``battery_soc`` (hybrid; NaN diesel).
    """
    start = start or trip_start(bus, trip_index)
    plan = _plan_trip(trip_index, rng)
    s, v = _drive(bus, plan, rng)
    n = len(v)
    a_int = np.diff(v)
    accel = 0.5 * (np.concatenate([[0.0], a_int]) + np.concatenate([a_int, [0.0]]))
    s_route = np.clip(_route_s(plan, s), 0.0, plan.length_m)
    grade = ROUTE.grade(s_route) * plan.direction
    elevation = ROUTE.elevation_m(s_route)
    lat, lon = ROUTE.position(s_route)
    speed_kmh = v * 3.6
    power = physics.vehicle_power_kw(bus.vehicle, speed_kmh, accel, grade)

    engine = TRUE_ENGINE[bus.vehicle_type]
    if bus.vehicle_type == "diesel":
        acc_lo, acc_hi = engine.accessories_kw
        fuel, rpm, gear = engine.evaluate(power, v, rng.uniform(acc_lo, acc_hi),
                                          bus.fuel_density_kg_per_l)
        soc = np.full(n, np.nan)
    else:
        fuel, rpm, _, soc = engine.evaluate(power, v, soc0=rng.uniform(0.45, 0.65),
                                            accessories_scale=rng.uniform(0.8, 1.2),
                                            warmup_s=plan.idle_start_s)
        gear = np.zeros(n, dtype=int)

    # --- sensors -------------------------------------------------------------------
    fuel_meas = _fuel_sensor(fuel, bus.fuel_dead_time_s, bus.fuel_time_constant_s, rng)
    speed_meas = np.where(v > 0.0, np.maximum(speed_kmh + rng.standard_normal(n) * 0.15, 0.0),
                          0.0)
    coslat = math.cos(math.radians(float(lat[0])))
    east = _ou(rng, n, 2.4, 20.0) + rng.standard_normal(n) * 1.0
    north = _ou(rng, n, 2.4, 20.0) + rng.standard_normal(n) * 1.0
    lat_meas = lat + north / M_PER_DEG_LAT
    lon_meas = lon + east / (M_PER_DEG_LAT * coslat)
    drift = np.cumsum(rng.standard_normal(n) * 0.05) + rng.uniform(-3.0, 3.0)
    alt_meas = elevation + _ou(rng, n, 2.5, 60.0) + drift + rng.standard_normal(n) * 0.6
    # logger grade: altitude change over the distance of a 5 s window (0 below 0.5 m),
    # saturating at +-2.7: spikes where the bus creeps and the altitude noise dominates
    w = 5
    dz = np.concatenate([np.zeros(w), alt_meas[w:] - alt_meas[:-w]])
    ds = np.concatenate([np.zeros(w), s[w:] - s[:-w]])
    road_grade = np.where(ds > 0.5, dz / np.maximum(ds, 0.5), 0.0)
    road_grade = np.clip(road_grade, -GRADE_LOGGER_LIMIT, GRADE_LOGGER_LIMIT)

    t = np.arange(n)
    stamps = pd.date_range(start=pd.Timestamp(start), periods=n, freq="s")
    trip_id = f"{bus.bus_id}-{start:%Y%m%d}-{trip_index % 2 + 1}"
    return pd.DataFrame({
        "bus_id": bus.bus_id,
        "vehicle_type": bus.vehicle_type,
        "trip_id": trip_id,
        "time_s": t,
        "timestamp": stamps,
        "speed_kmh": speed_meas,
        "fuel_rate_lps": fuel_meas,
        "latitude": lat_meas,
        "longitude": lon_meas,
        "altitude_m": alt_meas,
        "road_grade": road_grade,
        "true_distance_m": s,
        "true_speed_kmh": speed_kmh,
        "true_accel_mps2": accel,
        "true_grade": grade,
        "true_elevation_m": elevation,
        "true_latitude": lat,
        "true_longitude": lon,
        "true_power_kw": power,
        "true_fuel_rate_lps": fuel,
        "engine_speed_rpm": rpm,
        "gear": gear.astype(int),
        "battery_soc": soc,
    })


def simulate_bus(bus_index: int, seed: int = DEFAULT_SEED,
                 trips: int = TRIPS_PER_BUS) -> list[pd.DataFrame]:
    """All trips of ``BUSES[bus_index]`` exactly as :func:`write_bus_sample` makes them."""
    bus = BUSES[bus_index]
    return [simulate_trip(bus, k, trip_rng(seed, bus_index, k)) for k in range(trips)]


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Column:
    name: str  # as written in the file
    source: str  # measured column of simulate_trip, or "bus_id" / "trip_id" / "timestamp"
    scale: float = 1.0  # file value = SI value * scale
    decimals: int = 2
    unit: str = ""


@dataclass(frozen=True)
class _FileLayout:
    bus_id: str
    kind: str  # "csv" or "parquet"
    per_trip: bool  # one file per trip, named after the trip, no trip_id column
    timestamp: str  # "iso_offset", "epoch", "iso_naive"
    columns: tuple[_Column, ...]
    garble: str | None = None  # "truncate" or "text"


_MPH = 1.0 / KMH_PER_MPH
_GPH = 3600.0 / LITRES_PER_US_GALLON
_FT = 1.0 / M_PER_FT
_LAYOUTS = (
    _FileLayout("1901", "csv", False, "iso_offset", (
        _Column("bus_id", "bus_id"), _Column("trip_id", "trip_id"),
        _Column("timestamp", "timestamp", unit="ISO 8601 local time with UTC offset"),
        _Column("speed_mph", "speed_kmh", _MPH, 2, "mph"),
        _Column("fuel_rate_gph", "fuel_rate_lps", _GPH, 4, "US gal/h"),
        _Column("latitude", "latitude", 1.0, 6, "deg"),
        _Column("longitude", "longitude", 1.0, 6, "deg"),
        _Column("altitude_ft", "altitude_m", _FT, 1, "ft"),
        _Column("road_grade", "road_grade", 1.0, 4, "rise/run (logger estimate)"),
    ), garble="truncate"),
    _FileLayout("1902", "csv", True, "iso_offset", (
        _Column("Bus_ID", "bus_id"),
        _Column("Timestamp", "timestamp", unit="ISO 8601 local time with UTC offset"),
        _Column("Speed_MPH", "speed_kmh", _MPH, 2, "mph"),
        _Column("Fuel_Rate_GPH", "fuel_rate_lps", _GPH, 4, "US gal/h"),
        _Column("Latitude", "latitude", 1.0, 6, "deg"),
        _Column("Longitude", "longitude", 1.0, 6, "deg"),
        _Column("Altitude_M", "altitude_m", 1.0, 1, "m"),
    )),
    _FileLayout("6011", "csv", False, "epoch", (
        _Column("trip_id", "trip_id"), _Column("bus_id", "bus_id"),
        _Column("timestamp", "timestamp", unit="Unix epoch seconds (UTC)"),
        _Column("speed_kmh", "speed_kmh", 1.0, 2, "km/h"),
        _Column("fuel_rate_lph", "fuel_rate_lps", 3600.0, 2, "L/h"),
        _Column("latitude", "latitude", 1.0, 6, "deg"),
        _Column("longitude", "longitude", 1.0, 6, "deg"),
        _Column("altitude_m", "altitude_m", 1.0, 1, "m"),
    ), garble="text"),
    _FileLayout("6012", "parquet", False, "iso_naive", (
        _Column("bus_id", "bus_id"), _Column("trip_id", "trip_id"),
        _Column("timestamp", "timestamp",
                unit="ISO 8601 local time without offset (America/New_York, EST)"),
        _Column("speed_mps", "speed_kmh", 1.0 / 3.6, 3, "m/s"),
        _Column("fuel_rate_mls", "fuel_rate_lps", 1000.0, 4, "mL/s"),
        _Column("latitude", "latitude", 1.0, 6, "deg"),
        _Column("longitude", "longitude", 1.0, 6, "deg"),
        _Column("altitude_ft", "altitude_m", _FT, 1, "ft"),
    )),
)
ABSURD_SPEED_KMH = 250.0
NEGATIVE_FUEL_VALUE = -1.0
"""A negative fuel reading, in the file's own fuel unit."""
_NUMERIC_SOURCES = ("speed_kmh", "fuel_rate_lps", "latitude", "longitude", "altitude_m",
                    "road_grade")


def _layout(bus_id: str) -> _FileLayout:
    return next(lay for lay in _LAYOUTS if lay.bus_id == bus_id)


def _format_timestamps(stamps: pd.Series, style: str) -> np.ndarray:
    """Timestamps as text: ISO with -05:00 offset, naive local ISO, or Unix epoch seconds."""
    if style == "epoch":
        utc = stamps.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy().astype("datetime64[s]")
        return utc.astype("int64").astype(str)
    local = stamps.dt.tz_localize(None).to_numpy().astype("datetime64[s]")
    text = np.datetime_as_string(local, unit="s")
    return np.char.add(text, "-05:00") if style == "iso_offset" else text


@dataclass
class _FileFrame:
    """A bus's rows in file columns and units, with the faults applied."""

    columns: dict[str, np.ndarray]  # file column -> values (str or float), original rows
    order: np.ndarray  # original row index of each output row (dropouts out, duplicates twice)
    garble: dict[int, str]  # original row index -> "truncate" / "text"
    trip_ids: np.ndarray  # per original row
    faults: list[dict]


def _pick_sites(rng, bounds, count, taken, margin=45, spacing=90, tail=35):
    """Row indices (of the bus frame) for ``count`` faults, clear of trip ends and others."""
    out = []
    while len(out) < count:
        lo, hi = bounds[int(rng.integers(len(bounds)))]
        r = int(rng.integers(lo + margin, hi - margin - tail))
        if all(abs(r - x) >= spacing for x in taken):
            out.append(r)
            taken.append(r)
    return out


def _bus_file_frame(trips: list[pd.DataFrame], layout: _FileLayout, rng) -> _FileFrame:
    """Concatenate a bus's trips into file columns and units, and inject the faults."""
    frame = pd.concat(trips, ignore_index=True)
    bounds, start = [], 0
    for t in trips:
        bounds.append((start, start + len(t)))
        start += len(t)
    n = len(frame)
    numeric = {src: frame[src].to_numpy(dtype=float).copy() for src in _NUMERIC_SOURCES}
    stamps = _format_timestamps(frame["timestamp"], layout.timestamp)
    trip_ids = frame["trip_id"].to_numpy().astype(str)
    faults: list[dict] = []
    taken: list[int] = []

    def record(kind, r, **extra):
        faults.append({"kind": kind, "trip_id": str(trip_ids[r]), "timestamp": str(stamps[r]),
                       **extra})

    # value faults (in SI here; converted with the rest)
    for r in _pick_sites(rng, bounds, int(rng.integers(1, 4)), taken):
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        jump = rng.uniform(300.0, 800.0)
        lat0 = numeric["latitude"][r]
        numeric["latitude"][r] += jump * math.cos(bearing) / M_PER_DEG_LAT
        numeric["longitude"][r] += jump * math.sin(bearing) / (
            M_PER_DEG_LAT * math.cos(math.radians(lat0)))
        record("gps_spike", r, jump_m=round(jump, 1))
    for r in _pick_sites(rng, bounds, 1, taken):
        numeric["speed_kmh"][r] = ABSURD_SPEED_KMH
        record("absurd_speed", r, speed_kmh=ABSURD_SPEED_KMH)
    negative_rows = _pick_sites(rng, bounds, 1, taken)
    for r in negative_rows:
        record("negative_fuel", r, value=NEGATIVE_FUEL_VALUE)
    duplicate_rows = _pick_sites(rng, bounds, int(rng.integers(1, 4)), taken)
    for r in duplicate_rows:
        record("duplicate_row", r)
    garble = {}
    if layout.garble:
        for r in _pick_sites(rng, bounds, 1, taken):
            garble[r] = layout.garble
            record("garbled_line", r, how=layout.garble)
    removed = np.zeros(n, dtype=bool)
    for r in _pick_sites(rng, bounds, int(rng.integers(2, 4)), taken):
        missing = int(rng.integers(5, 30))
        removed[r:r + missing] = True
        record("dropout", r, missing_rows=missing, gap_s=missing + 1)

    columns = {}
    for col in layout.columns:
        if col.source in ("bus_id", "trip_id"):
            columns[col.name] = frame[col.source].to_numpy().astype(str)
        elif col.source == "timestamp":
            columns[col.name] = stamps
        else:
            vals = np.round(numeric[col.source] * col.scale, col.decimals) + 0.0
            if col.source == "fuel_rate_lps":
                vals[negative_rows] = NEGATIVE_FUEL_VALUE
            columns[col.name] = vals
    repeat = np.where(removed, 0, 1)
    repeat[duplicate_rows] += 1
    order = np.repeat(np.arange(n), repeat)
    faults.sort(key=lambda f: (f["trip_id"], f["timestamp"], f["kind"]))
    return _FileFrame(columns, order, garble, trip_ids, faults)


def _file_columns(layout: _FileLayout) -> list[_Column]:
    return [c for c in layout.columns if not (layout.per_trip and c.source == "trip_id")]


def _render_csv(ff: _FileFrame, order: np.ndarray, layout: _FileLayout) -> bytes:
    """CSV text of the rows ``order`` (fixed decimals per column, LF line ends)."""
    cols = _file_columns(layout)
    texts = []
    for col in cols:
        vals = ff.columns[col.name][order]
        if vals.dtype.kind == "f":
            spec = f".{col.decimals}f"
            texts.append([format(x, spec) for x in vals.tolist()])
        else:
            texts.append(vals.tolist())
    lines = [",".join(c.name for c in cols)]
    lines.extend(",".join(fields) for fields in zip(*texts, strict=True))
    fuel_at = next(i for i, c in enumerate(cols) if c.source == "fuel_rate_lps")
    for r, how in ff.garble.items():
        hits = np.flatnonzero(order == r)
        for h in hits:
            fields = lines[h + 1].split(",")
            if how == "truncate":  # the logger stopped mid-line
                lines[h + 1] = ",".join(fields[:4]) + "," + fields[4][: max(1, len(fields[4]) // 2)]
            else:  # text in a numeric field
                fields[fuel_at] = "ERR"
                lines[h + 1] = ",".join(fields)
    return ("\n".join(lines) + "\n").encode("utf-8")


def _write_parquet(ff: _FileFrame, order: np.ndarray, layout: _FileLayout, path: Path) -> None:
    """Parquet without varying metadata (no pandas schema blob, no timestamps of writing)."""
    arrays = {}
    for col in _file_columns(layout):
        vals = ff.columns[col.name][order]
        if vals.dtype.kind == "f":
            arrays[col.name] = pa.array(vals, type=pa.float64())
        else:
            arrays[col.name] = pa.array(vals.tolist(), type=pa.string())
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(arrays), tmp, compression="snappy", version="2.6")


def _fmt_number(x) -> str:
    if isinstance(x, str):
        return x
    return format(float(x), ".10g")


def write_vehicles_csv(path: Path, buses: tuple[BusSpec, ...] = BUSES) -> None:
    """Write the vehicle catalog (one row per bus) to ``path``."""
    cols = ("bus_id", "vehicle_type", "mass_kg", "drag_coefficient", "frontal_area_m2", "cr0",
            "cr1", "cr2", "driveline_efficiency", "altitude_factor", "rotational_mass_factor",
            "max_power_kw", "tractive_axle_mass_kg", "road_adhesion", "fuel_density_kg_per_l",
            "description")
    lines = [",".join(cols)]
    for b in buses:
        v = b.vehicle
        vals = (b.bus_id, b.vehicle_type, v.mass_kg, v.drag_coefficient, v.frontal_area_m2,
                v.cr0, v.cr1, v.cr2, v.driveline_efficiency, v.altitude_factor,
                v.rotational_mass_factor, v.max_power_kw, v.tractive_mass_kg, v.road_adhesion,
                b.fuel_density_kg_per_l, b.description)
        lines.append(",".join(_fmt_number(x) for x in vals))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_bus_sample(out_dir: Path, seed: int = DEFAULT_SEED) -> dict:
    """Write out_dir/bus/<files>, out_dir/vehicles.csv and out_dir/SAMPLE_DATA.json.

    Deterministic: the same seed gives byte-identical files. Returns the summary dict that
    is also written to SAMPLE_DATA.json (files, trips, true fuel-sensor lags, fault counts
    and a log of every injected fault).
    """
    out_dir = Path(out_dir)
    bus_dir = out_dir / "bus"
    bus_dir.mkdir(parents=True, exist_ok=True)
    write_vehicles_csv(out_dir / "vehicles.csv")

    files: dict[str, dict] = {}
    buses: list[dict] = []
    fault_log: list[dict] = []
    road_grade: dict[str, dict] = {}
    for bus_index, bus in enumerate(BUSES):
        layout = _layout(bus.bus_id)
        trips = simulate_bus(bus_index, seed)
        ff = _bus_file_frame(trips, layout, np.random.default_rng([int(seed), bus_index, 1000]))
        trip_of_row = ff.trip_ids[ff.order]
        if layout.per_trip:  # one file per trip, named after it
            groups = {str(t["trip_id"].iloc[0]): ff.order[trip_of_row == t["trip_id"].iloc[0]]
                      for t in trips}
        else:
            groups = {bus.bus_id: ff.order}
        bus_files = []
        cols = _file_columns(layout)
        for stem, order in groups.items():
            rel = f"bus/{stem}.{layout.kind}"
            if layout.kind == "csv":
                with atomic_path(out_dir / rel) as tmp:
                    tmp.write_bytes(_render_csv(ff, order, layout))
            else:
                _write_parquet(ff, order, layout, out_dir / rel)
            trip_list = sorted(set(ff.trip_ids[order].tolist()))
            files[rel] = {
                "bus_id": bus.bus_id,
                "format": layout.kind,
                "columns": [c.name for c in cols],
                "units": {c.name: c.unit for c in cols if c.unit},
                "timestamp_format": layout.timestamp,
                "trip_id": "column" if not layout.per_trip else "file stem",
                "trips": trip_list,
                "rows": int(len(order)),
            }
            bus_files.append(rel)
            fault_log.extend({"file": rel, **f} for f in ff.faults if f["trip_id"] in trip_list)
            if any(c.source == "road_grade" for c in cols):
                g = ff.columns["road_grade"][order]
                road_grade[rel] = {
                    "column": "road_grade",
                    "implausible_abs_gt_0_15": int(np.sum(np.abs(g) > 0.15)),
                    "saturated_at_2_7": int(np.sum(np.abs(g) >= GRADE_LOGGER_LIMIT)),
                }
        buses.append({
            "bus_id": bus.bus_id,
            "vehicle_type": bus.vehicle_type,
            "description": bus.description,
            "files": bus_files,
            "trips": [{"trip_id": str(t["trip_id"].iloc[0]),
                       "start": t["timestamp"].iloc[0].isoformat(),
                       "seconds": len(t),
                       "direction": "counter-clockwise" if k % 2 == 0 else "clockwise"}
                      for k, t in enumerate(trips)],
            "rows": sum(files[f]["rows"] for f in bus_files),
        })

    kinds = ("dropout", "duplicate_row", "gps_spike", "garbled_line", "absurd_speed",
             "negative_fuel")
    counts = {k: sum(1 for f in fault_log if f["kind"] == k) for k in kinds}
    total_rows = sum(f["rows"] for f in files.values())
    fault_counts = {
        "dropouts": counts["dropout"],
        "dropout_rows_removed": sum(f["missing_rows"] for f in fault_log
                                    if f["kind"] == "dropout"),
        "duplicate_rows": counts["duplicate_row"],
        "gps_spikes": counts["gps_spike"],
        "garbled_lines": counts["garbled_line"],
        "absurd_speed": counts["absurd_speed"],
        "negative_fuel": counts["negative_fuel"],
    }
    route_s = np.linspace(0.0, ROUTE.length_m, 5001)
    elev = ROUTE.elevation_m(route_s)
    summary = {
        "synthetic": True,
        "generator": GENERATOR,
        "seed": int(seed),
        "note": ("Synthetic 1 Hz bus logs imitating study.md section 2 field data; fuel from "
                 "an engine model of the generator's own (not VT-CPFM)."),
        "timezone": "America/New_York, EST (UTC-05:00): all trips are before the DST change",
        "buses": buses,
        "files": files,
        "vehicles": "vehicles.csv",
        "true_lag_s": {b.bus_id: b.fuel_dead_time_s for b in BUSES},
        "fuel_sensor": {b.bus_id: {"dead_time_s": b.fuel_dead_time_s,
                                   "first_order_time_constant_s": b.fuel_time_constant_s,
                                   "quantum_lph": FUEL_QUANTUM_LPH}
                        for b in BUSES},
        "faults": fault_counts,
        "fault_values": {"absurd_speed_kmh": ABSURD_SPEED_KMH,
                         "negative_fuel": f"{NEGATIVE_FUEL_VALUE} in the file's fuel unit",
                         "gps_spike_m": [300, 800], "dropout_gap_s": [6, 30]},
        "fault_log": fault_log,
        "road_grade": road_grade,
        "route": {"length_m": round(ROUTE.length_m, 1),
                  "elevation_m": [round(float(elev.min()), 1), round(float(elev.max()), 1)],
                  "max_abs_grade": _MAX_GRADE,
                  "bus_stops": len(ROUTE.stops_m), "signals": len(ROUTE.signals_m)},
        "rows": total_rows,
    }
    text = json.dumps(summary, indent=2, sort_keys=True) + "\n"
    with atomic_path(out_dir / SAMPLE_MARKER) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.sample_data.bus OUT_DIR [--seed N]``."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    summary = write_bus_sample(args.out_dir, args.seed)
    print(json.dumps({"out_dir": str(args.out_dir), "rows": summary["rows"],
                      "files": sorted(summary["files"]), "faults": summary["faults"],
                      "true_lag_s": summary["true_lag_s"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
