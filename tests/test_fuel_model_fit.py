"""The fits of the calibration from moments: the convex sweep's candidates, scopes that
cannot be fitted, the lag scan's rows, and the parameter checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from pipeline import calibration, clean, clean_store
from pipeline import fuel_model as fm
from pipeline.config import CalibrationParams, ConfigError, load_params
from pipeline.warehouse import PipelineError

RNG = np.random.default_rng(20261213)
SCALE = CalibrationParams().power_scale_kw


def _rows(a2_true: float, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """P (kW, some negative) and a fuel rate (L/s) = VT-CPFM(P) + noise."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-50, 250, n)
    pp = np.maximum(p, 0.0)
    return p, 1.5e-3 + 6e-5 * pp + a2_true * pp ** 2 + rng.normal(0, 1.5e-3, n)


def _moments(p: np.ndarray, y: np.ndarray) -> fm.Moments:
    z = np.maximum(p, 0.0) / SCALE
    _, n, mean, com = fm.grouped_moment_arrays(np.zeros(len(z), dtype=np.int64), [z, z * z, y])
    return fm.Moments(n=int(n[0]), mean=mean[0], comoment=com[0])


def _group(bus: str, split: str, p: np.ndarray, y: np.ndarray, vehicle_type: str = "diesel"
           ) -> dict:
    return {"bus_id": bus, "vehicle_type": vehicle_type, "split": split, "opmode": 1,
            "moments": _moments(p, y)}


def _sse(p, y, model: fm.QuadraticFuelModel) -> float:
    e = y - model.fuel_rate_lps(p)
    return float(e @ e)


def test_convex_model_is_the_least_squares_fit_when_that_is_already_convex():
    # reference: scipy.optimize.lsq_linear (bounded-variable least squares) on the rows,
    # a0, a1, a2 >= 0: with convex data its optimum is interior (the least-squares fit),
    # which lies between two orders of magnitude (3e-7) that alone would cost 19 % RMSE
    p, y = _rows(3e-7, 14_000)
    pp = np.maximum(p, 0.0)
    ref = lsq_linear(np.column_stack([np.ones_like(pp), pp, pp * pp]), y,
                     bounds=(0, np.inf), method="bvls", tol=1e-15).x
    m = _moments(p, y)
    ls = fm.unconstrained_fit(m, SCALE)
    sweep = fm.convex_sweep(m, None, CalibrationParams().a2_grid, SCALE, 0.02,
                            least_squares_a2=ls.a2)
    chosen = next(s for s in sweep if s.chosen)
    assert chosen.source == "least_squares"
    assert [s.source for s in sweep].count("least_squares") == 1
    for got, want in zip((chosen.model.a0, chosen.model.a1, chosen.model.a2), ref, strict=True):
        assert got == pytest.approx(want, rel=1e-8)
    grid_best = min((s for s in sweep if s.source == "grid"),
                    key=lambda s: s.calibration_rmse_lps)
    assert _sse(p, y, chosen.model) < 0.8 * _sse(p, y, grid_best.model)


def test_concave_data_sweep_the_orders_of_magnitude_only():
    # least squares gives a2 < 0 (the study's case): no least-squares candidate, a grid a2
    p, y = _rows(-1.5e-7, 8_000, seed=2)
    m = _moments(p, y)
    ls = fm.unconstrained_fit(m, SCALE)
    assert ls.a2 < 0
    sweep = fm.convex_sweep(m, None, CalibrationParams().a2_grid, SCALE, 0.02,
                            least_squares_a2=ls.a2)
    assert {s.source for s in sweep} == {"grid"}
    assert sum(s.chosen for s in sweep) == 1


def test_power_on_two_values_is_collinear_not_a_fit():
    # z^2 = 0.4 z exactly when z takes the values 0 and 0.4: a1, a2 are not identifiable
    p = np.where(np.arange(500) % 3 == 0, 40.0, 0.0)
    y = 1e-3 + 5e-5 * p + RNG.normal(0, 1e-4, len(p))
    with pytest.raises(ValueError, match="collinear"):
        fm.unconstrained_fit(_moments(p, y), SCALE)


def test_a_scope_that_cannot_be_fitted_is_listed_and_the_rest_are_fitted():
    p, y = _rows(1e-8, 3_000, seed=3)
    idle = np.full(600, -5.0)  # idling only: max(P, 0) is constant
    groups = [_group("B1", "calibration", p[:2000], y[:2000]),
              _group("B1", "validation", p[2000:], y[2000:]),
              _group("B2", "calibration", idle, 1.6e-3 + RNG.normal(0, 1e-4, 600)),
              _group("B3", "calibration", p[:40], y[:40], vehicle_type="hybrid")]
    models, sweep, opmodes, unfitted = calibration.fit_scopes(
        groups, {"B1": 2, "B2": 0, "B3": 1}, CalibrationParams())
    assert sorted(set(zip(models.scope, models.scope_id, strict=True))) == [
        ("bus", "B1"), ("vehicle_type", "diesel")]
    got = {(r.scope, r.scope_id): r for r in unfitted.itertuples()}
    assert set(got) == {("bus", "B2"), ("bus", "B3"), ("vehicle_type", "hybrid")}
    assert "constant" in got[("bus", "B2")].reason
    assert got[("bus", "B2")].n_calibration == 600 and got[("bus", "B2")].lag_s == 0
    assert "min_fit_samples = 100" in got[("bus", "B3")].reason
    # the idle bus's rows still count in its vehicle type's pooled fit
    assert models[(models.scope_id == "diesel")].n_calibration.iloc[0] == 2600
    assert set(sweep.scope_id) == {"B1", "diesel"} and set(opmodes.scope_id) == {"B1", "diesel"}


def test_no_scope_fitted_is_an_error():
    idle = np.full(300, -5.0)
    with pytest.raises(PipelineError, match="no bus or vehicle type could be fitted"):
        calibration.fit_scopes([_group("B2", "calibration", idle, np.full(300, 1.6e-3))],
                               {"B2": 0}, CalibrationParams())


def _trip_series(lag: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """P+ and a fuel rate that follows it ``lag`` s later (1 Hz)."""
    rng = np.random.default_rng(seed)
    power = np.maximum(rng.normal(40, 40, n + lag), 0.0)
    fuel = np.empty(n + lag)
    fuel[lag:] = 1e-3 + 5e-5 * power[:n]
    fuel[:lag] = 1e-3
    return power[:n], fuel[:n] + rng.normal(0, 1e-5, n)


def test_the_lag_is_chosen_on_the_calibration_trips_alone():
    # two calibration trips whose fuel lags power by 1 s and a longer validation trip
    # lagging by 3 s: pooled over all trips 3 s would win; the scan must pick 1 s and
    # count the calibration pairs only
    parts = [_trip_series(1, 400, 1), _trip_series(1, 400, 2), _trip_series(3, 1500, 3)]
    power = np.concatenate([p for p, _ in parts])
    fuel = np.concatenate([f for _, f in parts])
    trip = np.repeat([0, 1, 2], [400, 400, 1500])
    t = np.concatenate([np.arange(400.0), 10_000 + np.arange(400.0), 20_000 + np.arange(1500.0)])
    _, last = clean.run_bounds(np.append(True, trip[1:] != trip[:-1]))
    per_trip = clean.lag_scan_moments(trip, power, fuel, t, last, 6)
    names = {0: "T0", 1: "T1", 2: "T2"}
    entry = clean_store.ComponentEntry(
        key="c", files=(), clean_batch="", rejects_batch="", trips=(), catalog={},
        lag_moments={"B1": {names[k]: v for k, v in per_trip.items()}})
    scan = calibration.lag_scan([entry], 6, {("B1", "T0"), ("B1", "T1")})
    chosen = scan[scan.chosen]
    assert chosen.lag_s.tolist() == [1]
    assert chosen.n.tolist() == [2 * (400 - 1)]
    everything = calibration.lag_scan([entry], 6, {("B1", n) for n in names.values()})
    assert everything[everything.chosen].lag_s.tolist() == [3]


@pytest.mark.parametrize(("text", "fragment"), [
    ("a2_grid = [1e-8, -1e-7]", "a2_grid must list a2 values > 0"),
    ("a2_grid = []", "a2_grid must list a2 values > 0"),
    ("power_scale_kw = 0", "power_scale_kw must be > 0"),
    ("max_lag_s = 11", "max_lag_s must be <= 10"),
    ("calibration_fraction = 1.5", "calibration_fraction must be in (0, 1]"),
    ('max_lag_s = "6"', "parameter 'max_lag_s' must be an integer"),
    ("gap_s = true", "parameter 'gap_s' must be a number"),
    ("duckdb = 3", "[duckdb] must be a table"),
])
def test_bad_parameters_name_the_file_and_the_parameter(tmp_path, text, fragment):
    path = tmp_path / "calibration.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError) as info:
        load_params(CalibrationParams, path)
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_good_parameters_load_with_their_types(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_text("gap_s = 4\na2_grid = [1e-9, 1e-8]\n[duckdb]\nthreads = 1\n")
    params = load_params(CalibrationParams, path)
    assert params.gap_s == 4.0 and isinstance(params.gap_s, float)
    assert params.a2_grid == (1e-9, 1e-8) and params.duckdb.threads == 1


def test_every_parameter_the_cleaning_reads_is_in_its_store_key():
    # a cleaning parameter left out of CLEAN_PARAMS lets a changed value reuse stale
    # stored rows (max_abs_accel_mps2 once was); the staging SQL's variables and the
    # kernel's settings are what the cleaning reads
    import re

    from pipeline.config import SQL_DIR

    read = set()
    for path in sorted((SQL_DIR / "staging").glob("*.sql")):
        read |= set(re.findall(r"getvariable\('([a-z_0-9]+)'\)", path.read_text()))
    read |= set(vars(calibration.clean_settings(CalibrationParams())))
    assert read <= set(calibration.CLEAN_PARAMS), sorted(read - set(calibration.CLEAN_PARAMS))
    assert "max_abs_accel_mps2" in read
