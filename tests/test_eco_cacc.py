"""Tests of the Eco-CACC advisor (pipeline/eco_cacc.py) with the study's bus parameters."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from pipeline import eco_cacc as ec
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS, QuadraticFuelModel, vt_cpfm_fuel_rate_lps
from pipeline.physics import Vehicle, dynamics_accel_mps2, vehicle_power_kw

BUS = Vehicle(mass_kg=12840.0, drag_coefficient=0.78, frontal_area_m2=7.4, cr0=1.25, cr1=0.0328,
              cr2=4.575, driveline_efficiency=0.94, max_power_kw=205.0)
DIESEL = QuadraticFuelModel(*PUBLISHED_COEFFICIENTS["diesel"])
HYBRID = QuadraticFuelModel(*PUBLISHED_COEFFICIENTS["hybrid"])
DT = ec.DEFAULT_SETTINGS.dt_s
U_F = 65.0

DIST_TOL_M = 1e-9          # every profile ends at d_up + d_down to this
FUEL_REL_TOL = 1e-9        # fuel recomputed from the profile vs reported
FINE_GRID_TOL_ML = 0.05    # a finer grid may not beat the reported optimum by more than this

APPROACHES = [
    ec.Approach(50.0, 20.0, 200.0),                       # case 2 (hand-worked below)
    ec.Approach(30.0, 25.0, 250.0),                       # case 1, accelerates to 36 km/h
    ec.Approach(60.0, 5.0, 300.0),                        # case 1, u_c = u_f
    ec.Approach(65.0, 45.0, 150.0),                       # case 2, long red
    ec.Approach(20.0, 40.0, 300.0),                       # case 2, slow bus
    ec.Approach(45.0, 0.0, 200.0),                        # green now
    ec.Approach(80.0, 10.0, 250.0),                       # above the limit
    ec.Approach(80.0, 30.0, 250.0),                       # above the limit, must slow more
    ec.Approach(40.0, 0.0, 250.0, green_remaining_s=5.0, red_duration_s=30.0),  # misses green
    ec.Approach(40.0, 0.0, 150.0, green_remaining_s=20.0, red_duration_s=30.0),  # makes it
    ec.Approach(0.0, 15.0, 200.0),                        # enters at rest
    ec.Approach(55.0, 12.0, 120.0, d_down_m=500.0),        # given d_down
    ec.Approach(45.0, 25.0, 200.0, grade=-0.02),           # downhill
]
CASES = [(a, s) for a in APPROACHES for s in ec.STRATEGIES]
PLAIN = [a for a in APPROACHES if a.green_remaining_s is None and a.d_down_m is None
         and a.grade == 0.0]
"""The approaches one vectorised call can take (level road, default zone, red at entry)."""


def _plain_frame(strategy: str, **options) -> pd.DataFrame:
    """:func:`optimise_approaches` of the diesel bus over :data:`PLAIN`."""
    return ec.optimise_approaches(BUS, DIESEL, [a.initial_speed_kmh for a in PLAIN],
                                  [a.time_to_green_s for a in PLAIN],
                                  [a.d_up_m for a in PLAIN], strategy=strategy, **options)


def _ids(item):
    approach, strategy = item
    return (f"{strategy}-{approach.initial_speed_kmh:g}kmh-{approach.time_to_green_s:g}s-"
            f"{approach.d_up_m:g}m-g{approach.green_remaining_s}")


@pytest.fixture(scope="module")
def results():
    return {(i, s): ec.evaluate_approach(BUS, DIESEL, a, s)
            for i, a in enumerate(APPROACHES) for s in ec.STRATEGIES}


def _result(results, approach, strategy):
    return results[(APPROACHES.index(approach), strategy)]


def _line_crossing_time(profile, d_up, beyond=1e-9):
    """First time the profile passes d_up + beyond, solving the constant-acceleration step."""
    s, t = profile.distance_m, profile.time_s
    v, a = profile.speed_kmh / 3.6, profile.accel_mps2
    goal = d_up + beyond
    j = int(np.argmax(s > goal)) - 1
    rem = goal - s[j]
    if abs(a[j]) < 1e-15:
        return t[j] + rem / v[j]
    disc = max(v[j] ** 2 + 2 * a[j] * rem, 0.0)
    return t[j] + 2 * rem / (v[j] + math.sqrt(disc))


# ----------------------------------------------------------------------------- invariants


@pytest.mark.parametrize("item", CASES, ids=_ids)
def test_profile_invariants(results, item):
    approach, strategy = item
    r = _result(results, approach, strategy)
    assert r.feasible, r.reason
    p = r.profile
    zone = approach.d_up_m + r.d_down_m
    # exactly the zone, forward in time and space, steps of at most dt
    assert p.distance_m[0] == 0.0 and p.time_s[0] == 0.0
    assert abs(p.distance_m[-1] - zone) <= DIST_TOL_M
    steps = np.diff(p.time_s)
    assert np.all(steps > 0.0) and steps.max() <= DT * (1 + 1e-9)
    assert np.all(np.diff(p.distance_m) >= -1e-12) and p.speed_kmh.min() >= 0.0
    # kinematics of each step: constant acceleration
    v = p.speed_kmh / 3.6
    np.testing.assert_allclose(np.diff(v), p.accel_mps2[:-1] * steps, atol=1e-12)
    np.testing.assert_allclose(np.diff(p.distance_m),
                               v[:-1] * steps + 0.5 * p.accel_mps2[:-1] * steps ** 2, atol=1e-9)
    # never faster than the dynamics model at the chosen throttle, never harder than 5.9
    up = p.accel_mps2 > 0
    allowed = dynamics_accel_mps2(BUS, p.speed_kmh[up], r.throttle, approach.grade)
    assert np.all(p.accel_mps2[up] <= allowed + 1e-12)
    assert p.accel_mps2.min() >= -ec.MAX_DECEL_MPS2 - 1e-12
    # speed limit respected once reached (a bus above it only slows down)
    over = p.speed_kmh > U_F + 1e-9
    if over.any():
        assert approach.initial_speed_kmh > U_F
        assert np.all(p.accel_mps2[over] < 0)
    # the fuel rate is equation (8) of equation (9) at each sample, the total its integral
    rate = vt_cpfm_fuel_rate_lps(vehicle_power_kw(BUS, p.speed_kmh, p.accel_mps2, approach.grade),
                                 DIESEL.a0, DIESEL.a1, DIESEL.a2)
    np.testing.assert_allclose(p.fuel_rate_lps, rate, rtol=1e-12)
    fuel_ml = 1000.0 * np.sum(p.fuel_rate_lps[:-1] * np.diff(p.time_s))
    assert abs(fuel_ml - r.fuel_ml) <= FUEL_REL_TOL * r.fuel_ml
    assert r.travel_time_s == p.time_s[-1]
    # the exit state: u_f at the end of the zone
    assert abs(p.speed_kmh[-1] - U_F) < 1e-9


@pytest.mark.parametrize("item", CASES, ids=_ids)
def test_never_crosses_on_red(results, item):
    approach, strategy = item
    r = _result(results, approach, strategy)
    p = r.profile
    crossing = _line_crossing_time(p, approach.d_up_m)
    assert abs(crossing - r.stop_line_time_s) < 1e-3      # 1e-9 m past it, from rest
    if r.case == "green_pass":
        assert approach.time_to_green_s == 0.0
        if approach.green_remaining_s is not None:
            assert crossing <= approach.green_remaining_s + 1e-9
        return
    green = approach.time_to_green_s
    if approach.time_to_green_s == 0.0:          # missed the green: the next one
        green = approach.green_remaining_s + approach.red_duration_s
    assert r.time_to_green_s == pytest.approx(green)
    assert crossing >= green - 1e-9
    assert np.all(p.distance_m[p.time_s < green - 1e-9] <= approach.d_up_m + 1e-9)


def test_vectorised_matches_single(results):
    for strategy in ec.STRATEGIES:
        frame = _plain_frame(strategy)
        assert list(frame.columns) == list(ec.EVAL_COLUMNS)
        for row, a in zip(frame.itertuples(index=False), PLAIN, strict=True):
            r = _result(results, a, strategy)
            assert row.feasible and row.case == r.case and row.stops == r.stops
            assert row.fuel_ml == pytest.approx(r.fuel_ml, rel=1e-12)
            assert row.travel_time_s == pytest.approx(r.travel_time_s, rel=1e-12)
            assert row.throttle == r.throttle
            assert (math.isnan(row.decel_mps2) and math.isnan(r.decel_mps2)) \
                or row.decel_mps2 == r.decel_mps2


def test_fuel_basis_is_the_profiles_time_and_power_sums(results):
    # hand-computed from each profile: per step, P = equation (9) at its start speed and
    # acceleration, dt its length; the basis is 1000 sum(dt (1, P+, P+^2)), the zone time
    # for a0; and any model's fuel is a . basis (equation 8 is linear in a)
    for strategy in ec.STRATEGIES:
        frame = _plain_frame(strategy, fuel_basis=True)
        assert list(frame.columns) == [*ec.EVAL_COLUMNS, *ec.FUEL_BASIS_COLUMNS, ec.REST_COLUMN]
        for row, a in zip(frame.itertuples(index=False), PLAIN, strict=True):
            p = _result(results, a, strategy).profile
            dt = np.diff(p.time_s)
            power = np.maximum(vehicle_power_kw(BUS, p.speed_kmh, p.accel_mps2, 0.0), 0.0)[:-1]
            want = 1000.0 * np.array([dt.sum(), (dt * power).sum(), (dt * power ** 2).sum()])
            got = np.array([row.fuel_ml_per_a0, row.fuel_ml_per_a1, row.fuel_ml_per_a2])
            np.testing.assert_allclose(got, want, rtol=1e-9)
            assert row.fuel_ml_per_a0 == pytest.approx(1000.0 * row.travel_time_s, rel=1e-12)
            # time at rest: the steps that start (nearly) at speed 0
            rest = dt[p.speed_kmh[:-1] < ec.REST_SPEED_KMH].sum()
            assert row.rest_s == pytest.approx(rest, abs=1e-9)
            coef = np.array([DIESEL.a0, DIESEL.a1, DIESEL.a2])
            assert coef @ got == pytest.approx(row.fuel_ml, rel=1e-12)


@pytest.mark.parametrize("grade", [-0.03, 0.0, 0.02])
def test_time_at_rest_counts_the_waits_at_the_line_of_every_strategy(grade):
    # a short zone and a long red: Eco-CACC's case 2 and GLOSA come to (a closed-form
    # cruise speed of about 1e-8 km/h, not exactly 0, at) the line and wait there, which
    # a test on P = 0 missed; the base driver stops and waits too
    limit = 40.0 if grade > 0 else 65.0
    approaches = [ec.Approach(20.0, 35.0, 50.0, d_down_m=400.0, speed_limit_kmh=limit,
                              grade=grade),
                  ec.Approach(55.0, 60.0, 50.0, d_down_m=400.0, speed_limit_kmh=limit,
                              grade=grade)]
    for strategy in ec.STRATEGIES:
        frame = ec.optimise_approaches(BUS, DIESEL, [a.initial_speed_kmh for a in approaches],
                                       [a.time_to_green_s for a in approaches],
                                       [a.d_up_m for a in approaches], 400.0, limit,
                                       strategy=strategy, grade=grade, fuel_basis=True)
        for row, a in zip(frame.itertuples(index=False), approaches, strict=True):
            assert row.feasible
            p = ec.evaluate_approach(BUS, DIESEL, a, strategy).profile
            dt = np.diff(p.time_s)
            assert row.rest_s == pytest.approx(dt[p.speed_kmh[:-1] < ec.REST_SPEED_KMH].sum(),
                                               abs=1e-9)
            # a plan that stops waits a good part of the red (over 10 s); one that does not,
            # never rests
            assert (row.rest_s > 10.0) == (row.stops > 0) and (row.rest_s == 0) == (row.stops == 0)
            if grade == 0.0 and strategy == "eco_cacc":
                assert row.case == "2" and row.stops == 1  # case 2 waits at the line


def test_fuel_basis_gives_any_models_fuel_for_the_same_plans():
    # plans decided under the hybrid model on a downhill grade: their fuel under the diesel
    # model (the basis) equals the plans rerun under it (base and GLOSA do not depend on
    # the model, so there it is also the diesel run's own fuel)
    speed, t_r, d_up = np.meshgrid([25.0, 50.0], [0.0, 15.0, 35.0], [150.0, 300.0])
    args = (speed.ravel(), t_r.ravel(), d_up.ravel())
    for strategy in ec.STRATEGIES:
        hyb = ec.optimise_approaches(BUS, HYBRID, *args, strategy=strategy, grade=-0.03,
                                     fuel_basis=True)
        assert hyb.feasible.all()
        basis = hyb[list(ec.FUEL_BASIS_COLUMNS)].to_numpy()
        np.testing.assert_allclose(basis @ [HYBRID.a0, HYBRID.a1, HYBRID.a2], hyb.fuel_ml,
                                   rtol=1e-12)
        if strategy != "eco_cacc":
            dsl = ec.optimise_approaches(BUS, DIESEL, *args, strategy=strategy, grade=-0.03)
            np.testing.assert_allclose(basis @ [DIESEL.a0, DIESEL.a1, DIESEL.a2], dsl.fuel_ml,
                                       rtol=1e-12)
    bad = ec.optimise_approaches(BUS, DIESEL, [50.0], [10.0], [1.0], fuel_basis=True)
    assert not bad.feasible.any() and bad[list(ec.FUEL_BASIS_COLUMNS)].isna().all().all()


def test_inputs_not_mutated():
    speed = np.array([50.0, 30.0, -1.0])
    t_r = np.array([20.0, 0.0, 10.0])
    d_up = np.array([200.0, 250.0, 200.0])
    copies = [x.copy() for x in (speed, t_r, d_up)]
    ec.optimise_approaches(BUS, DIESEL, speed, t_r, d_up)
    for x, y in zip((speed, t_r, d_up), copies, strict=True):
        np.testing.assert_array_equal(x, y)


# ----------------------------------------------------------------------------- cases


@pytest.mark.parametrize("speed,t_r,d_up", [(30.0, 25.0, 250.0), (60.0, 5.0, 300.0),
                                            (20.0, 45.0, 300.0), (36.0, 20.0, 200.0)])
def test_case1_cruise_speed(speed, t_r, d_up):
    r = ec.optimise_approach(BUS, DIESEL, ec.Approach(speed, t_r, d_up))
    assert r.case == "1"
    expected = min(d_up / t_r * 3.6, U_F)            # m / s -> m/s -> km/h
    assert r.cruise_speed_kmh == pytest.approx(expected, rel=1e-12)
    assert float(ec.case1_cruise_speed_kmh(t_r, d_up, U_F)) == pytest.approx(expected, rel=1e-12)
    before = r.profile.distance_m < d_up
    assert r.profile.speed_kmh[before].max() == pytest.approx(expected, rel=1e-12)
    assert r.throttle == ec.DEFAULT_SETTINGS.case1_throttle
    assert r.stops == 0


def test_green_now_and_over_limit():
    r = ec.optimise_approach(BUS, DIESEL, ec.Approach(45.0, 0.0, 200.0))
    assert r.case == "green_pass" and r.cruise_speed_kmh == U_F
    assert r.profile.accel_mps2[0] > 0                  # accelerates at once at throttle 0.6
    fast = ec.optimise_approach(BUS, DIESEL, ec.Approach(80.0, 10.0, 250.0))
    assert fast.case == "1" and fast.decel_mps2 == ec.DEFAULT_SETTINGS.comfort_decel_mps2
    assert fast.profile.accel_mps2[0] == -1.5
    assert fast.profile.speed_kmh[fast.profile.distance_m > 120.0].max() <= U_F + 1e-9


def test_missed_green_plans_for_next_one():
    a = ec.Approach(40.0, 0.0, 250.0, green_remaining_s=5.0, red_duration_s=30.0)
    for strategy in ec.STRATEGIES:
        r = ec.evaluate_approach(BUS, DIESEL, a, strategy)
        assert r.feasible and r.case in ("1", "2") and r.time_to_green_s == 35.0
        assert r.stop_line_time_s >= 35.0 - 1e-9
    made = ec.optimise_approach(BUS, DIESEL, ec.Approach(40.0, 0.0, 150.0, green_remaining_s=20.0))
    assert made.case == "green_pass" and made.stop_line_time_s <= 20.0


def test_base_driver_stops_and_glosa_does_not():
    a = ec.Approach(50.0, 30.0, 200.0)
    base = ec.evaluate_approach(BUS, DIESEL, a, "base")
    glosa = ec.evaluate_approach(BUS, DIESEL, a, "glosa")
    eco = ec.optimise_approach(BUS, DIESEL, a)
    assert base.stops == 1 and glosa.stops == 0 and eco.stops == 0
    p = base.profile
    stopped = p.speed_kmh == 0.0
    assert abs(p.distance_m[stopped].max() - 200.0) < 1e-9          # stopped at the line
    assert set(np.round(p.accel_mps2[p.accel_mps2 < 0], 12)) == {-1.5}
    assert glosa.decel_mps2 == 1.5 and glosa.throttle == 0.5


# ----------------------------------------------------------------------------- optimum


CASE2 = [(50.0, 20.0, 200.0), (65.0, 45.0, 150.0), (20.0, 40.0, 200.0), (35.0, 12.0, 100.0),
         (60.0, 30.0, 250.0), (40.0, 20.0, 200.0), (25.0, 45.0, 150.0), (55.0, 15.0, 180.0)]


def test_finer_grid_is_not_cheaper():
    speed, t_r, d_up = (np.array(x) for x in zip(*CASE2, strict=True))
    default = ec.optimise_approaches(BUS, DIESEL, speed, t_r, d_up)
    assert (default["case"] == "2").all()
    fine = ec.CandidateGrid.regular(0.005, 0.025, refine_rounds=0)
    finer = ec.optimise_approaches(BUS, DIESEL, speed, t_r, d_up, grid=fine)
    assert np.all(finer["fuel_ml"] >= default["fuel_ml"] - FINE_GRID_TOL_ML)
    # and the refinement is what makes the default grid good
    plain = ec.CandidateGrid.regular(refine_rounds=0, include_boundary=False)
    coarse = ec.optimise_approaches(BUS, DIESEL, speed, t_r, d_up, grid=plain)
    assert np.all(coarse["fuel_ml"] >= default["fuel_ml"] - 1e-9)


def test_reported_optimum_is_the_cheapest_grid_candidate():
    a = ec.Approach(50.0, 20.0, 200.0)
    best = ec.optimise_approach(BUS, DIESEL, a)
    for decel in (0.5, 1.0, 2.0, 5.9):
        for throttle in (0.4, 0.6, 0.8):
            one = ec.CandidateGrid((decel,), (throttle,), include_boundary=False,
                                   refine_rounds=0)
            r = ec.optimise_approach(BUS, DIESEL, a, grid=one)
            assert r.feasible and r.decel_mps2 == decel and r.throttle == throttle
            assert r.fuel_ml >= best.fuel_ml - 1e-9


def test_model_ordering_is_physical():
    linear_diesel = QuadraticFuelModel(DIESEL.a0, DIESEL.a1, 0.0)
    linear_hybrid = QuadraticFuelModel(HYBRID.a0, HYBRID.a1, 0.0)
    grid = dict(speeds_kmh=(25.0, 45.0, 65.0), times_to_green_s=(0.0, 10.0, 30.0),
                d_up_m=(150.0, 300.0))
    keys = ["initial_speed_kmh", "time_to_green_s", "d_up_m", "strategy"]
    frames = {name: ec.evaluation_grid(BUS, model, **grid).set_index(keys)
              for name, model in (("diesel", DIESEL), ("hybrid", HYBRID),
                                  ("lin_diesel", linear_diesel), ("lin_hybrid", linear_hybrid))}
    for frame in frames.values():
        assert frame["feasible"].all()
    # the hybrid coefficients are smaller: less fuel on every approach and strategy
    assert (frames["hybrid"]["fuel_ml"] < frames["diesel"]["fuel_ml"]).all()
    assert (frames["lin_hybrid"]["fuel_ml"] < frames["lin_diesel"]["fuel_ml"]).all()
    # a2 > 0 only adds fuel
    assert (frames["diesel"]["fuel_ml"] >= frames["lin_diesel"]["fuel_ml"]).all()
    for frame in frames.values():
        wide = frame["fuel_ml"].unstack("strategy")
        case = frame["case"].unstack("strategy")["eco_cacc"]
        must_slow = case == "2"
        assert must_slow.any()
        # where the bus must slow, Eco-CACC beats the base driver and GLOSA (whose plan,
        # a = 1.5 and f_p = 0.5, is one of the candidates)
        assert (wide["eco_cacc"][must_slow] <= wide["base"][must_slow]).all()
        assert (wide["eco_cacc"][must_slow] <= wide["glosa"][must_slow] + 1e-9).all()
    # a linear model scaled by k: same advice, k times the fuel
    scaled = QuadraticFuelModel(3 * DIESEL.a0, 3 * DIESEL.a1, 0.0)
    a = ec.Approach(50.0, 20.0, 200.0)
    r1 = ec.optimise_approach(BUS, linear_diesel, a)
    r3 = ec.optimise_approach(BUS, scaled, a)
    assert (r1.decel_mps2, r1.throttle) == (r3.decel_mps2, r3.throttle)
    assert r3.fuel_ml == pytest.approx(3 * r1.fuel_ml, rel=1e-12)


def test_strategy_savings_table():
    frame = ec.evaluation_grid(BUS, DIESEL, speeds_kmh=(30.0, 50.0), times_to_green_s=(0.0, 20.0),
                               d_up_m=(200.0,))
    assert len(frame) == 12 and set(frame["strategy"]) == set(ec.STRATEGIES)
    assert list(frame.columns) == list(ec.EVAL_COLUMNS)
    table = ec.strategy_savings(frame)
    total = table[(table["versus"] == "base") & (table["case"] == "all")].iloc[0]
    eco = frame[frame["strategy"] == "eco_cacc"]["fuel_ml"].sum()
    base = frame[frame["strategy"] == "base"]["fuel_ml"].sum()
    assert total["saving_pct"] == pytest.approx(100 * (base - eco) / base)


# ----------------------------------------------------------------------------- infeasible


@pytest.mark.parametrize("approach,fragment", [
    (ec.Approach(-5.0, 20.0, 200.0), "initial_speed_kmh is negative"),
    (ec.Approach(50.0, -1.0, 200.0), "time_to_green_s is negative"),
    (ec.Approach(50.0, 20.0, -10.0), "d_up_m must be > 0"),
    (ec.Approach(50.0, 20.0, 0.0), "d_up_m must be > 0"),
    (ec.Approach(50.0, 20.0, 200.0, d_down_m=-1.0), "d_down_m"),
    (ec.Approach(float("nan"), 20.0, 200.0), "not finite"),
    (ec.Approach(65.0, 20.0, 15.0), "5.9"),                  # cannot stop before the line
    (ec.Approach(40.0, 0.0, 250.0, green_remaining_s=5.0), "red_duration_s is not given"),
    (ec.Approach(40.0, 0.0, 250.0, green_remaining_s=-5.0), "green_remaining_s is negative"),
])
def test_infeasible_requests(approach, fragment):
    for strategy in ec.STRATEGIES:
        r = ec.evaluate_approach(BUS, DIESEL, approach, strategy)
        assert not r.feasible and fragment in r.reason
        assert r.case == "infeasible" and r.profile is None and math.isnan(r.fuel_ml)
    frame = ec.optimise_approaches(BUS, DIESEL, approach.initial_speed_kmh,
                                   approach.time_to_green_s, approach.d_up_m, approach.d_down_m,
                                   green_remaining_s=approach.green_remaining_s,
                                   red_duration_s=approach.red_duration_s)
    row = frame.iloc[0]
    assert not row["feasible"] and fragment in row["reason"] and math.isnan(row["fuel_ml"])


def test_exit_below_the_limit_is_infeasible():
    # 50 m after the line is too short to regain 65 km/h: no strategy may leave slower
    for strategy in ec.STRATEGIES:
        r = ec.evaluate_approach(BUS, DIESEL, ec.Approach(50.0, 20.0, 200.0, d_down_m=50.0),
                                 strategy)
        assert not r.feasible and "speed limit" in r.reason
    # 3 % uphill: throttle 0.5 cannot reach 65 km/h at all, Eco-CACC keeps the f_p that can
    uphill = ec.Approach(50.0, 20.0, 200.0, d_down_m=900.0, grade=0.03)
    assert not ec.evaluate_approach(BUS, DIESEL, uphill, "base").feasible
    eco = ec.optimise_approach(BUS, DIESEL, uphill)
    assert eco.feasible and eco.throttle > 0.5
    assert abs(eco.profile.speed_kmh[-1] - U_F) < 1e-9
    # no default d_down at throttle 0.3: the row says so (it used to raise for the batch)
    row = ec.optimise_approaches(BUS, DIESEL, 50.0, 20.0, 200.0, grade=0.03).iloc[0]
    assert not row.feasible and row.reason.startswith("no default d_down_m")


def test_short_d_up_but_already_late_is_feasible():
    # cannot stop within 15 m, but holding speed reaches the line after green anyway
    r = ec.evaluate_approach(BUS, DIESEL, ec.Approach(40.0, 1.0, 15.0), "base")
    assert r.feasible and r.stops == 0


@pytest.mark.parametrize("call", [
    lambda: ec.optimise_approaches(BUS, DIESEL, 50, 20, 200, speed_limit_kmh=0.0),
    lambda: ec.optimise_approaches(BUS, DIESEL, 50, 20, 200, strategy="fast"),
    lambda: ec.optimise_approaches(BUS, DIESEL, [50, 40], [20, 10, 5], 200),
    lambda: ec.optimise_approaches(BUS, object(), 50, 20, 200),
    lambda: ec.CandidateGrid((6.0,), (0.5,)),
    lambda: ec.CandidateGrid((1.0,), (0.9,)),
    lambda: ec.CandidateGrid((), (0.5,)),
    lambda: ec.CandidateGrid.regular(decel_step_mps2=0.0),
    lambda: ec.AdvisorSettings(dt_s=0.0),
    lambda: ec.AdvisorSettings(comfort_decel_mps2=7.0),
    lambda: ec.default_d_down_m(BUS, 65.0, throttle=0.001),
])
def test_invalid_parameters_raise(call):
    with pytest.raises(ValueError):
        call()


# ----------------------------------------------------------------------------- by hand


def test_hand_worked_case2():
    """u0 = 50 km/h, t_r = 20 s, d_up = 200 m, a = 1 m/s^2, f_p = 0.6, checked step by step."""
    u0_kmh, t_r, d_up, a, f_p = 50.0, 20.0, 200.0, 1.0, 0.6
    v0 = u0_kmh / 3.6                                   # 13.888... m/s
    # w = v0 - v_c solves w^2 - 2 a t_r w + 2 a (v0 t_r - d_up) = 0, smaller root
    c = 2 * a * (v0 * t_r - d_up)                        # 2 * (277.78 - 200) = 155.56
    w = a * t_r - math.sqrt((a * t_r) ** 2 - c)          # 20 - sqrt(244.44) = 4.3653
    v_c = v0 - w                                         # 9.5236 m/s = 34.285 km/h
    t_d = w / a                                          # 4.3653 s of braking
    d_d = (v0 ** 2 - v_c ** 2) / (2 * a)                 # 51.10 m
    t_cruise = t_r - t_d                                 # 15.635 s
    assert d_d + v_c * t_cruise == pytest.approx(d_up, abs=1e-12)
    assert v_c * 3.6 == pytest.approx(34.2850, abs=1e-4)

    plan = ec.case2_plan(u0_kmh, t_r, d_up, a)
    assert plan.feasible
    assert abs(plan.cruise_speed_kmh - v_c * 3.6) < 1e-9
    assert abs(plan.decel_time_s - t_d) < 1e-9
    assert abs(plan.decel_distance_m - d_d) < 1e-9
    assert abs(plan.cruise_time_s - t_cruise) < 1e-9

    one = ec.CandidateGrid((a,), (f_p,), include_boundary=False, refine_rounds=0)
    r = ec.optimise_approach(BUS, DIESEL, ec.Approach(u0_kmh, t_r, d_up), grid=one)
    assert r.case == "2" and r.decel_mps2 == a and r.throttle == f_p and r.stops == 0
    assert abs(r.cruise_speed_kmh - v_c * 3.6) < 1e-9
    p = r.profile
    t, s, v, acc, rate = p.time_s, p.distance_m, p.speed_kmh / 3.6, p.accel_mps2, p.fuel_rate_lps

    def fc(speed_mps, accel):
        return vt_cpfm_fuel_rate_lps(vehicle_power_kw(BUS, speed_mps * 3.6, accel, 0.0),
                                     DIESEL.a0, DIESEL.a1, DIESEL.a2)

    # braking: samples k * 0.1 s, v = v0 - a t, s = v0 t - a t^2 / 2, up to t_d
    n_brake = math.ceil(t_d / DT)                        # 44 samples, the last step 0.0653 s
    assert n_brake == 44
    k = np.arange(n_brake)
    np.testing.assert_allclose(t[:n_brake], k * DT, atol=1e-12)
    np.testing.assert_allclose(v[:n_brake], v0 - a * k * DT, atol=1e-12)
    np.testing.assert_allclose(s[:n_brake], v0 * k * DT - 0.5 * a * (k * DT) ** 2, atol=1e-9)
    assert np.all(acc[:n_brake] == -a)
    np.testing.assert_allclose(rate[:n_brake], fc(v0 - a * k * DT, -a), rtol=1e-13)
    # end of braking: (t_d, d_d, v_c)
    assert abs(t[n_brake] - t_d) < 1e-9 and abs(s[n_brake] - d_d) < 1e-9
    assert abs(v[n_brake] - v_c) < 1e-9
    # cruise at v_c until t_r, sampled every 0.1 s: 157 samples (15.635 s)
    n_cruise = math.ceil(t_cruise / DT)
    cruise = slice(n_brake, n_brake + n_cruise)
    np.testing.assert_allclose(t[cruise], t_d + np.arange(n_cruise) * DT, atol=1e-9)
    assert np.all(acc[cruise] == 0.0) and np.allclose(v[cruise], v_c, atol=1e-12)
    # at the stop line exactly at green
    line = n_brake + n_cruise
    assert abs(t[line] - t_r) < 1e-9 and abs(s[line] - d_up) < 1e-9
    # pull-away at f_p: every step is an Euler step of equation (1)
    pull = np.arange(line, len(t) - 1)
    pull = pull[acc[pull] > 0]
    np.testing.assert_allclose(acc[pull], dynamics_accel_mps2(BUS, v[pull] * 3.6, f_p, 0.0),
                               rtol=1e-13)
    assert pull[0] == line and np.all(np.diff(pull) == 1)
    h = t[pull + 1] - t[pull]
    np.testing.assert_allclose(v[pull + 1], v[pull] + acc[pull] * h, atol=1e-12)
    assert abs(v[pull[-1] + 1] - U_F / 3.6) < 1e-12            # reaches u_f exactly
    assert np.all(h <= DT + 1e-12) and np.sum(np.abs(h - DT) > 1e-9) <= 3
    # then cruise at u_f to the end of the zone
    tail = np.arange(pull[-1] + 1, len(t))
    assert np.allclose(v[tail], U_F / 3.6, atol=1e-12) and np.all(acc[tail] == 0.0)
    zone = d_up + ec.default_d_down_m(BUS, U_F)
    assert abs(s[-1] - zone) < 1e-9
    # the total, summed here sample by sample
    fuel_ml = 1000 * sum(fc(v[i], acc[i]) * (t[i + 1] - t[i]) for i in range(len(t) - 1))
    assert abs(fuel_ml - r.fuel_ml) < 1e-9 * r.fuel_ml


def test_acceleration_agrees_with_plain_euler_from_the_start_speed():
    """The shared-orbit steps vs an Euler grid started at v_c: same scheme, ~1e-4 apart."""
    one = ec.CandidateGrid((1.0,), (0.6,), include_boundary=False, refine_rounds=0)
    r = ec.optimise_approach(BUS, DIESEL, ec.Approach(50.0, 20.0, 200.0), grid=one)
    p = r.profile
    line = int(np.argmax(p.distance_m >= 200.0 - 1e-9))
    v, t, s, fuel = p.speed_kmh[line] / 3.6, p.time_s[line], p.distance_m[line], 0.0
    u_f = U_F / 3.6
    while v < u_f:
        acc = float(dynamics_accel_mps2(BUS, v * 3.6, 0.6, 0.0))
        h = min(DT, (u_f - v) / acc)
        fuel += float(DIESEL.fuel_rate_lps(vehicle_power_kw(BUS, v * 3.6, acc, 0.0))) * h
        s += v * h + 0.5 * acc * h * h
        t += h
        v += acc * h
    zone = p.distance_m[-1]
    cruise = (zone - s) / u_f
    fuel += float(DIESEL.fuel_rate_lps(vehicle_power_kw(BUS, U_F, 0.0, 0.0))) * cruise
    fuel_ml = 1000 * (fuel + np.sum(p.fuel_rate_lps[:line] * np.diff(p.time_s[:line + 1])))
    assert fuel_ml == pytest.approx(r.fuel_ml, rel=1e-4)
    assert t + cruise == pytest.approx(r.travel_time_s, rel=1e-4)


def test_default_d_down_is_plain_euler_from_rest():
    v, s = 0.0, 0.0
    while v < U_F / 3.6:
        acc = float(dynamics_accel_mps2(BUS, v * 3.6, 0.3, 0.0))
        h = min(DT, (U_F / 3.6 - v) / acc)
        s += v * h + 0.5 * acc * h * h
        v += acc * h
    assert ec.default_d_down_m(BUS, U_F) == pytest.approx(s, abs=1e-9)
    assert 700.0 < s < 900.0                               # ~61 s at throttle 0.3


def test_evaluation_grid_defaults_shape():
    frame = ec.evaluation_grid(BUS, HYBRID, speeds_kmh=(20.0, 65.0), times_to_green_s=(0.0, 45.0))
    assert len(frame) == 2 * 2 * 4 * 3
    assert isinstance(frame, pd.DataFrame) and frame["feasible"].all()
    assert set(frame["d_up_m"]) == {150.0, 200.0, 250.0, 300.0}
    assert frame["stops"].dtype == np.int64


def test_an_upgrade_without_a_default_zone_exit_fails_only_the_rows_that_need_it():
    # at +3 % the default exit throttle (0.3) cannot reach 65 km/h: that used to raise for
    # the whole batch; now a row with its own d_down_m is still evaluated
    out = ec.optimise_approaches(BUS, DIESEL, [50.0, 50.0], [10.0, 10.0], [250.0, 250.0],
                                 d_down_m=[np.nan, 3000.0], speed_limit_kmh=65.0, grade=0.03)
    assert out.feasible.tolist() == [False, True]
    assert out.reason.iloc[0].startswith("no default d_down_m (throttle 0.3 cannot reach")
    assert np.isfinite(out.fuel_ml.iloc[1])


# ------------------------------------------------------------------ a rate at rest

IDLE_GRID = [np.ravel(x) for x in np.meshgrid([25.0, 45.0, 60.0], [10.0, 35.0, 45.0],
                                              [150.0, 250.0], indexing="ij")]
"""Approaches with long reds on short zones (the ones whose plans wait at the line)."""


def test_a_rest_rate_charges_exactly_the_steps_at_rest():
    # hand-computed from the profile: each step's rate is equation 8 of equation 9's power
    # at its start, except the steps starting below REST_SPEED_KMH, which burn the rate at
    # rest (here an engine that stops: 0 L/s)
    model = ec.RestRateFuelModel(DIESEL, 0.0)
    approach = ec.Approach(20.0, 35.0, 50.0, d_down_m=400.0)  # short zone, long red
    for strategy in ec.STRATEGIES:
        r = ec.evaluate_approach(BUS, model, approach, strategy)
        p = r.profile
        rest = p.speed_kmh < ec.REST_SPEED_KMH
        want = np.where(rest, 0.0, DIESEL.fuel_rate_lps(
            vehicle_power_kw(BUS, p.speed_kmh, p.accel_mps2, 0.0)))
        np.testing.assert_allclose(p.fuel_rate_lps, want, rtol=1e-12, atol=0.0)
        # Eco-CACC and base wait for green at the line here, GLOSA creeps (~4.5 km/h)
        assert rest[:-1].any() == (strategy != "glosa")
        assert r.fuel_ml == pytest.approx(p.fuel_ml(), rel=FUEL_REL_TOL)


def test_a_rest_rate_of_a0_changes_nothing_but_the_tiny_power_at_rest():
    # equation 8 charges a0 + a1 P at rest, P being the ~1e-8 km/h cruise's power (about
    # 1e-8 kW): a rest rate of exactly a0 moves no plan and the fuel by < 1e-9 relative
    for strategy in ec.STRATEGIES:
        plain = ec.optimise_approaches(BUS, DIESEL, *IDLE_GRID, strategy=strategy)
        at_a0 = ec.optimise_approaches(BUS, ec.RestRateFuelModel(DIESEL, DIESEL.a0),
                                       *IDLE_GRID, strategy=strategy)
        pd.testing.assert_frame_equal(plain.drop(columns="fuel_ml"),
                                      at_a0.drop(columns="fuel_ml"))
        np.testing.assert_allclose(at_a0.fuel_ml, plain.fuel_ml, rtol=1e-9)


def test_plans_optimised_for_an_idle_rate_are_the_held_plans_priced_or_cheaper():
    # idle at half of a0: base and GLOSA keep their plans (they do not depend on the
    # model) and their fuel is the held plans' fuel_ml - 1000 (a0 - idle) rest_s; the
    # re-optimised Eco-CACC plan costs that way no more than the held one (the grid
    # refinement's precision, FINE_GRID_TOL_ML), and its own fuel is its basis priced so
    idle = 0.5 * HYBRID.a0
    model = ec.RestRateFuelModel(HYBRID, idle)
    coef = np.array([HYBRID.a0, HYBRID.a1, HYBRID.a2])
    changed = 0
    for strategy in ec.STRATEGIES:
        held = ec.optimise_approaches(BUS, HYBRID, *IDLE_GRID, strategy=strategy,
                                      fuel_basis=True)
        again = ec.optimise_approaches(BUS, model, *IDLE_GRID, strategy=strategy,
                                       fuel_basis=True)
        assert held.feasible.all() and again.feasible.all()
        priced = held.fuel_ml - 1000.0 * (HYBRID.a0 - idle) * held.rest_s
        basis = again[list(ec.FUEL_BASIS_COLUMNS)].to_numpy() @ coef
        np.testing.assert_allclose(again.fuel_ml,
                                   basis - 1000.0 * (HYBRID.a0 - idle) * again.rest_s,
                                   rtol=1e-9)
        if strategy == "eco_cacc":
            assert (again.fuel_ml <= priced + FINE_GRID_TOL_ML).all()
            from pipeline.eco_cacc_job import _plans_differ

            moved = _plans_differ(held, again)  # deceleration or throttle, NaN equal to NaN
            changed = int(moved.sum())
            # where it moved, the new plan is cheaper at the idle rate and waits longer
            assert (again.fuel_ml[moved] < priced[moved]).all()
            assert (again.rest_s[moved] > held.rest_s[moved]).all()
        else:
            pd.testing.assert_frame_equal(
                held.drop(columns=["fuel_ml"]), again.drop(columns=["fuel_ml"]))
            np.testing.assert_allclose(again.fuel_ml, priced, rtol=1e-9)
    assert changed >= 1  # on these approaches a cheaper wait changes some plans


@pytest.mark.parametrize("rest", [-1e-4, math.nan, math.inf, "0.001", True, np.True_])
def test_a_rest_rate_must_be_a_finite_rate(rest):
    with pytest.raises(ValueError, match="rest_lps"):
        ec.RestRateFuelModel(DIESEL, rest)
    with pytest.raises(ValueError, match="fuel_rate_lps"):
        ec.RestRateFuelModel(object(), 0.001)


def test_a_rest_rate_takes_any_real_number():
    for rate in (0, 1e-3, np.float32(1e-3), np.int64(0)):
        model = ec.RestRateFuelModel(DIESEL, rate)
        assert type(model.rest_lps) is float and model.rest_lps == float(rate)
