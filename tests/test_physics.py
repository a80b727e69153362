"""Equations (3) and (9) against hand-computed values, in Python and as the SQL macro."""

import duckdb
import numpy as np
import pytest

from pipeline.calibration import register_macros
from pipeline.physics import (
    GRAVITY_MPS2,
    dynamics_step_kmh,
    resistance_n,
    tractive_power_kw,
    vehicle_power_kw,
)
from tests.conftest import TEST_VEHICLE

# Hand computation, study.md eq. (3) and (9), u = 50 km/h, a = 0.5 m/s^2, G = 0.02,
# m = 12840 kg, Cd = 0.78, Ch = 1, Af = 7.4 m^2, cr0 = 1.25, cr1 = 0.0328, cr2 = 4.575,
# eta_d = 0.94, lambda = 0.1:
#   aero    = 1.2256/25.92 * 0.78 * 1 * 7.4 * 50^2          =   682.307407 N
#   rolling = 12840 * 9.8067 * 1.25/1000 * (0.0328*50 + 4.575) =   978.225681 N
#   grade   = 12840 * 9.8067 * 0.02                          =  2518.360560 N
#   R = 4178.893648 N; inertia = 1.1 * 12840 * 0.5 = 7062 N
#   P = (4178.893648 + 7062) / (3600 * 0.94) * 50            =   166.088854 kW
HAND_AERO_N = 1.2256 / 25.92 * 0.78 * 1.0 * 7.4 * 50.0 ** 2
HAND_ROLLING_N = 12840 * 9.8067 * 1.25 / 1000 * (0.0328 * 50 + 4.575)
HAND_GRADE_N = 12840 * 9.8067 * 0.02
HAND_POWER_KW = (HAND_AERO_N + HAND_ROLLING_N + HAND_GRADE_N + 1.1 * 12840 * 0.5) / (3600 * 0.94) * 50


def test_hand_values_are_what_the_comment_says():
    assert HAND_AERO_N == pytest.approx(682.307407, abs=1e-6)
    assert HAND_ROLLING_N == pytest.approx(978.225681, abs=1e-6)
    assert HAND_POWER_KW == pytest.approx(166.088854, abs=1e-6)


def test_resistance_and_power_match_hand_computation():
    v = TEST_VEHICLE
    r = resistance_n(50.0, 0.02, v.mass_kg, v.drag_coefficient, v.frontal_area_m2, v.cr0,
                     v.cr1, v.cr2)
    assert r == pytest.approx(HAND_AERO_N + HAND_ROLLING_N + HAND_GRADE_N, rel=1e-14)
    assert vehicle_power_kw(v, 50.0, 0.5, 0.02) == pytest.approx(HAND_POWER_KW, rel=1e-14)
    # standstill: no power whatever the grade or acceleration (P is proportional to u)
    assert vehicle_power_kw(v, 0.0, 1.0, 0.05) == 0.0


def test_sql_macro_equals_python_equation():
    con = duckdb.connect()
    register_macros(con)
    v = TEST_VEHICLE
    rng = np.random.default_rng(3)
    u, a, g = rng.uniform(0, 100, 50), rng.uniform(-2, 2, 50), rng.uniform(-0.08, 0.08, 50)
    got = [con.execute(
        "SELECT tractive_power_kw(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 1.0, 0.1)",
        [float(ui), float(ai), float(gi), v.mass_kg, v.drag_coefficient, v.frontal_area_m2,
         v.cr0, v.cr1, v.cr2, v.driveline_efficiency]).fetchall()[0][0]
        for ui, ai, gi in zip(u, a, g, strict=True)]
    want = tractive_power_kw(u, a, g, v.mass_kg, v.drag_coefficient, v.frontal_area_m2, v.cr0,
                             v.cr1, v.cr2, v.driveline_efficiency)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-12)


def test_dynamics_step_units():
    # Equation (1): (F - R)/m in m/s^2, times dt (s) times 3.6 -> km/h. On flat road at
    # u = 20 km/h and full throttle the adhesion limit governs: F = 0.6 m * g * mu.
    v = TEST_VEHICLE
    u0 = 20.0
    r = resistance_n(u0, 0.0, v.mass_kg, v.drag_coefficient, v.frontal_area_m2, v.cr0, v.cr1,
                     v.cr2)
    f_power = 3600 * 1.0 * 1.0 * v.driveline_efficiency * v.max_power_kw / u0
    f = min(f_power, 0.6 * v.mass_kg * GRAVITY_MPS2 * v.road_adhesion)
    expected = u0 + (f - r) / v.mass_kg * 0.1 * 3.6
    assert dynamics_step_kmh(v, u0, 1.0, 0.0, 0.1) == pytest.approx(expected, rel=1e-14)
