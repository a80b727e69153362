"""Vehicle dynamics of study.md section 1 (Rakha model) and the power equation (9).

Every equation here is written once. Functions that DuckDB also evaluates per row
(:func:`resistance_n`, :func:`tractive_power_kw`) use only ``+ - * /`` on their
arguments, so they accept floats, NumPy arrays, or :class:`SqlExpr` objects that turn
the same arithmetic into a SQL expression (see :func:`tractive_power_sql`).

Units follow the study: speed ``u`` in km/h, force in N, mass in kg, power in kW,
acceleration in m/s^2, grade as rise/run (unitless).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY_MPS2 = 9.8067
"""g, m/s^2 (study.md section 1)."""
AIR_DENSITY_KG_M3 = 1.2256
"""rho at sea level and 15 C, kg/m^3."""
KMH_PER_MPS = 3.6
"""1 m/s = 3.6 km/h."""


@dataclass(frozen=True)
class Vehicle:
    """Parameters of one vehicle, in the units of the vehicle catalog.

    Attributes
    ----------
    mass_kg : float
        Test mass m, kg.
    drag_coefficient : float
        C_d, unitless.
    frontal_area_m2 : float
        A_f, m^2.
    cr0, cr1, cr2 : float
        Rolling-resistance constants: c_r0 unitless, c_r1 h/km, c_r2 unitless.
    driveline_efficiency : float
        eta_d in (0, 1].
    altitude_factor : float
        C_h, unitless (1 at sea level).
    rotational_mass_factor : float
        lambda, unitless (0.1 for heavy-duty vehicles).
    max_power_kw : float
        P_max, kW (only the dynamics model uses it).
    tractive_axle_mass_kg : float
        m_ta, kg (only the dynamics model uses it).
    road_adhesion : float
        mu, unitless (only the dynamics model uses it).
    gear_reduction : float
        beta, unitless (1.0 as for light vehicles unless known).
    """

    mass_kg: float
    drag_coefficient: float
    frontal_area_m2: float
    cr0: float
    cr1: float
    cr2: float
    driveline_efficiency: float
    altitude_factor: float = 1.0
    rotational_mass_factor: float = 0.1
    max_power_kw: float = 205.0
    tractive_axle_mass_kg: float | None = None
    road_adhesion: float = 0.6
    gear_reduction: float = 1.0

    @property
    def tractive_mass_kg(self) -> float:
        """m_ta, kg; defaults to 60 % of the mass (rear drive axle of a bus)."""
        return self.tractive_axle_mass_kg if self.tractive_axle_mass_kg else 0.6 * self.mass_kg


def resistance_n(speed_kmh, grade, mass_kg, drag_coefficient, frontal_area_m2, cr0, cr1, cr2,
                 altitude_factor=1.0):
    """Total resistance force R, equation (3).

    Parameters
    ----------
    speed_kmh : float, array or SqlExpr
        Speed u, km/h.
    grade : float, array or SqlExpr
        Roadway grade G, rise/run.
    mass_kg, drag_coefficient, frontal_area_m2, cr0, cr1, cr2, altitude_factor
        Vehicle parameters (see :class:`Vehicle`).

    Returns
    -------
    Resistance in N: aerodynamic + rolling + grade.
    """
    aero = AIR_DENSITY_KG_M3 / 25.92 * drag_coefficient * altitude_factor * frontal_area_m2 \
        * speed_kmh * speed_kmh
    rolling = mass_kg * GRAVITY_MPS2 * cr0 / 1000.0 * (cr1 * speed_kmh + cr2)
    grade_force = mass_kg * GRAVITY_MPS2 * grade
    return aero + rolling + grade_force


def tractive_power_kw(speed_kmh, accel_mps2, grade, mass_kg, drag_coefficient, frontal_area_m2,
                      cr0, cr1, cr2, driveline_efficiency, altitude_factor=1.0,
                      rotational_mass_factor=0.1):
    """Engine power P, equation (9) with xi = 0 (no gear data).

    P = (R + (1 + lambda) * m * a) / (3600 * eta_d) * u

    Parameters
    ----------
    speed_kmh : Speed u, km/h.
    accel_mps2 : Acceleration a, m/s^2.
    grade : Grade G, rise/run.
    driveline_efficiency : eta_d.
    rotational_mass_factor : lambda.

    Returns
    -------
    Power in kW (negative when braking or coasting downhill).
    """
    resistance = resistance_n(speed_kmh, grade, mass_kg, drag_coefficient, frontal_area_m2,
                              cr0, cr1, cr2, altitude_factor)
    inertia = (1.0 + rotational_mass_factor) * mass_kg * accel_mps2
    return (resistance + inertia) / (3600.0 * driveline_efficiency) * speed_kmh


def vehicle_power_kw(vehicle: Vehicle, speed_kmh, accel_mps2, grade):
    """Equation (9) for a :class:`Vehicle` (kW)."""
    return tractive_power_kw(speed_kmh, accel_mps2, grade, vehicle.mass_kg,
                             vehicle.drag_coefficient, vehicle.frontal_area_m2, vehicle.cr0,
                             vehicle.cr1, vehicle.cr2, vehicle.driveline_efficiency,
                             vehicle.altitude_factor, vehicle.rotational_mass_factor)


def vehicle_resistance_n(vehicle: Vehicle, speed_kmh, grade):
    """Equation (3) for a :class:`Vehicle` (N)."""
    return resistance_n(speed_kmh, grade, vehicle.mass_kg, vehicle.drag_coefficient,
                        vehicle.frontal_area_m2, vehicle.cr0, vehicle.cr1, vehicle.cr2,
                        vehicle.altitude_factor)


def tractive_force_n(vehicle: Vehicle, speed_kmh, throttle):
    """Tractive force F, equation (2), N.

    F = min(3600 * f_p * beta * eta_d * P_max / u, m_ta * g * mu). At u -> 0 the power
    term grows without bound, so the adhesion limit governs.

    Parameters
    ----------
    vehicle : Vehicle parameters.
    speed_kmh : Speed u, km/h (array or float).
    throttle : Throttle input f_p in [0, 1].
    """
    u = np.maximum(np.asarray(speed_kmh, dtype=float), 1e-9)
    power_limited = 3600.0 * throttle * vehicle.gear_reduction * vehicle.driveline_efficiency \
        * vehicle.max_power_kw / u
    adhesion_limited = vehicle.tractive_mass_kg * GRAVITY_MPS2 * vehicle.road_adhesion
    return np.minimum(power_limited, adhesion_limited)


def dynamics_accel_mps2(vehicle: Vehicle, speed_kmh, throttle, grade):
    """Acceleration the dynamics model allows, (F - R) / m in m/s^2 (equation 1)."""
    return (tractive_force_n(vehicle, speed_kmh, throttle)
            - vehicle_resistance_n(vehicle, speed_kmh, grade)) / vehicle.mass_kg


def dynamics_step_kmh(vehicle: Vehicle, speed_kmh, throttle, grade, dt_s):
    """One step of equation (1): u(t + dt) in km/h.

    (F - R) / m is in m/s^2; times dt in s gives m/s, times 3.6 gives km/h.
    """
    return speed_kmh + dynamics_accel_mps2(vehicle, speed_kmh, throttle, grade) * dt_s \
        * KMH_PER_MPS


class SqlExpr:
    """A SQL expression that composes with ``+ - * /`` like a number.

    Used to render the equations above as DuckDB SQL, so that the per-row power of the
    warehouse and the Python power come from one definition.
    """

    __slots__ = ("sql",)

    def __init__(self, sql: str):
        self.sql = sql

    @staticmethod
    def _of(value) -> str:
        if isinstance(value, SqlExpr):
            return value.sql
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"cannot render {type(value).__name__} as SQL")
        return repr(float(value))

    def _bin(self, op: str, other, reflected: bool = False) -> SqlExpr:
        left, right = (self._of(other), self.sql) if reflected else (self.sql, self._of(other))
        return SqlExpr(f"({left} {op} {right})")

    def __add__(self, o): return self._bin("+", o)
    def __radd__(self, o): return self._bin("+", o, True)
    def __sub__(self, o): return self._bin("-", o)
    def __rsub__(self, o): return self._bin("-", o, True)
    def __mul__(self, o): return self._bin("*", o)
    def __rmul__(self, o): return self._bin("*", o, True)
    def __truediv__(self, o): return self._bin("/", o)
    def __rtruediv__(self, o): return self._bin("/", o, True)
    def __neg__(self): return SqlExpr(f"(-{self.sql})")

    def __str__(self) -> str:
        return self.sql


def tractive_power_sql(speed: str = "speed_kmh", accel: str = "accel_mps2",
                       grade: str = "grade", vehicle_prefix: str = "v.") -> str:
    """Equation (9) as a DuckDB SQL expression over columns.

    Parameters
    ----------
    speed, accel, grade : Column names holding u (km/h), a (m/s^2) and G.
    vehicle_prefix : Qualifier of the vehicle catalog columns (``mass_kg`` etc.).
    """
    col = lambda name: SqlExpr(f"{vehicle_prefix}{name}")  # noqa: E731
    expr = tractive_power_kw(SqlExpr(speed), SqlExpr(accel), SqlExpr(grade), col("mass_kg"),
                             col("drag_coefficient"), col("frontal_area_m2"), col("cr0"),
                             col("cr1"), col("cr2"), col("driveline_efficiency"),
                             col("altitude_factor"), col("rotational_mass_factor"))
    return expr.sql
