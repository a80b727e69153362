"""Standard errors of the fitted coefficients from moments and per-trip cross-products:
ordinary errors against NIST StRD certified standard deviations, cluster-robust (CR1)
errors against statsmodels, and the calibration's table against statsmodels run on the
sample warehouse's own rows."""

from __future__ import annotations

import duckdb
import numpy as np
import pandas as pd
import pytest
import statsmodels.api as sm

from pipeline import calibration
from pipeline import fuel_model as fm
from pipeline.config import CalibrationParams
from pipeline.sample_data.bus import write_bus_sample
from tests.nist_regression import read_regression_dataset

SCALE = CalibrationParams().power_scale_kw


def _moments(columns: list[np.ndarray]) -> fm.Moments:
    _, n, mean, com = fm.grouped_moment_arrays(np.zeros(len(columns[0]), dtype=np.int64),
                                               columns)
    return fm.Moments(n=int(n[0]), mean=mean[0], comoment=com[0])


def _digits(estimate: float, certified: float) -> float:
    return 16.0 if estimate == certified else -np.log10(abs(estimate / certified - 1.0))


def _iid_se(columns: list[np.ndarray], y: np.ndarray) -> np.ndarray:
    """Ordinary errors the production way: the fit, its SSE and the inverse cross-product
    all from the moments (``sse_from_moments``, as ``vt_cpfm_covariance`` takes them)."""
    m = _moments([*columns, y])
    fit = fm.ols_from_moments(m)
    cov = fm.coefficient_covariance(fm.inverse_cross_product(m), fit.sse, m.n,
                                    np.zeros((0, len(columns) + 1)))
    return np.sqrt(np.diag(cov.iid))


def test_pontius_certified_standard_deviations():
    # NIST StRD Pontius (quadratic): certified SD of B0 0.107938612033077E-03,
    # B1 0.157817399981659E-09, B2 0.486652849992036E-16; fitted in z = x / 1e6. The SSE
    # from moments loses digits as R^2 -> 1 (here 1 - R^2 = 1e-7): 8.7 digits measured
    ds = read_regression_dataset("Pontius")
    x, y, cert = ds["x"], ds["y"], ds["certified"]
    z = x / 1e6
    se_x = _iid_se([z, z * z], y) / np.array([1.0, 1e6, 1e12])
    for k in range(3):
        assert _digits(se_x[k], cert[f"SD_B{k}"]) >= 8, (k, se_x[k], cert[f"SD_B{k}"])


def test_longley_certified_standard_deviations():
    # NIST StRD Longley (6 predictors, condition number about 5e9 on the raw columns):
    # certified SD of B0..B6 (12.8 digits or more measured)
    ds = read_regression_dataset("Longley")
    X, y, cert = ds["X"], ds["y"], ds["certified"]
    se = _iid_se(list(X.T), y)
    for k in range(7):
        assert _digits(se[k], cert[f"SD_B{k}"]) >= 12, (k, se[k], cert[f"SD_B{k}"])


def _clustered_rows(n_trips: int, seed: int) -> pd.DataFrame:
    """1 Hz-like trips: P+ (kW) and a fuel rate with a smooth (autocorrelated) error and a
    per-trip offset, so clustered and ordinary errors differ."""
    rng = np.random.default_rng(seed)
    parts = []
    for g in range(n_trips):
        n = int(rng.integers(150, 500))
        p = np.maximum(rng.normal(40.0, 70.0, n), 0.0)
        smooth = np.convolve(rng.normal(0.0, 2e-3, n + 29), np.ones(30) / 30, "valid")
        y = 1.7e-3 + 8e-5 * p + 1e-8 * p * p + smooth + rng.normal(0.0, 4e-4)
        parts.append(pd.DataFrame({"trip": g, "p": p, "y": y}))
    return pd.concat(parts, ignore_index=True)


def _trip_cross(rows: pd.DataFrame) -> np.ndarray:
    sums = rows.assign(p2=rows.p ** 2, p3=rows.p ** 3, p4=rows.p ** 4, yp=rows.y * rows.p,
                       yp2=rows.y * rows.p ** 2, yy=rows.y ** 2).groupby("trip")
    agg = sums.agg(n=("p", "size"), sp=("p", "sum"), sp2=("p2", "sum"), sp3=("p3", "sum"),
                   sp4=("p4", "sum"), sy=("y", "sum"), syp=("yp", "sum"),
                   syp2=("yp2", "sum"), syy=("yy", "sum"))
    return fm.vt_cpfm_cross_products(*(agg[c].to_numpy() for c in agg.columns), SCALE)


def _statsmodels(rows: pd.DataFrame, a2_fixed: float | None):
    """(ordinary, clustered) statsmodels OLS results of the same fit (reference)."""
    p = rows.p.to_numpy()
    if a2_fixed is None:
        X, y = sm.add_constant(np.column_stack([p, p * p])), rows.y.to_numpy()
    else:
        X, y = sm.add_constant(p), rows.y.to_numpy() - a2_fixed * p * p
    return (sm.OLS(y, X).fit(),
            sm.OLS(y, X).fit(cov_type="cluster", cov_kwds={"groups": rows.trip.to_numpy()},
                             use_t=True))


@pytest.mark.parametrize("a2_fixed", [None, 1e-8, 0.0])
def test_clustered_errors_equal_statsmodels_cluster_covariance(a2_fixed):
    # reference: statsmodels OLS cov_type="cluster" (CR1, factor G/(G-1) (n-1)/(n-k)) on
    # the rows; here from moments and per-trip cross-products alone
    rows = _clustered_rows(12, seed=5)
    z = rows.p.to_numpy() / SCALE
    m = _moments([z, z * z, rows.y.to_numpy()])
    model = (fm.unconstrained_fit(m, SCALE) if a2_fixed is None
             else fm.fixed_a2_fit(m, a2_fixed, SCALE))
    cov = fm.vt_cpfm_covariance(m, _trip_cross(rows), model, a2_fixed is not None, SCALE)
    iid, clustered = _statsmodels(rows, a2_fixed)
    k = 3 if a2_fixed is None else 2
    np.testing.assert_allclose([model.a0, model.a1, model.a2][:k], clustered.params,
                               rtol=1e-10)
    np.testing.assert_allclose(np.sqrt(np.diag(cov.clustered)), clustered.bse, rtol=1e-9)
    np.testing.assert_allclose(cov.clustered, clustered.cov_params(), rtol=1e-9,
                               atol=1e-9 * np.abs(clustered.cov_params()).max())
    np.testing.assert_allclose(np.sqrt(np.diag(cov.iid)), iid.bse, rtol=1e-9)
    assert cov.df_clustered == 11 == clustered.df_resid_inference
    # the fixture's per-trip offsets are real: a0's clustered error is far the larger
    assert np.sqrt(cov.clustered[0, 0]) > 3 * np.sqrt(cov.iid[0, 0])


def test_one_row_clusters_are_white_hc1():
    # with every row its own cluster, CR1's factor n/(n-1) (n-1)/(n-k) is HC1's n/(n-k):
    # reference statsmodels cov_type="HC1"
    rows = _clustered_rows(3, seed=6)
    rows = rows.assign(trip=np.arange(len(rows)))
    z = rows.p.to_numpy() / SCALE
    m = _moments([z, z * z, rows.y.to_numpy()])
    model = fm.unconstrained_fit(m, SCALE)
    cov = fm.vt_cpfm_covariance(m, _trip_cross(rows), model, False, SCALE)
    p = rows.p.to_numpy()
    hc1 = sm.OLS(rows.y.to_numpy(), sm.add_constant(np.column_stack([p, p * p]))).fit(
        cov_type="HC1")
    np.testing.assert_allclose(np.sqrt(np.diag(cov.clustered)), hc1.bse, rtol=1e-8)


def test_the_clusters_order_does_not_change_a_bit():
    # CR1 and CR2 sum over clusters exactly; the Bell-McCaffrey df to rounding
    rows = _clustered_rows(9, seed=7)
    z = rows.p.to_numpy() / SCALE
    m = _moments([z, z * z, rows.y.to_numpy()])
    model = fm.unconstrained_fit(m, SCALE)
    cross = _trip_cross(rows)
    first = fm.vt_cpfm_covariance(m, cross, model, False, SCALE)
    for order in (np.arange(9)[::-1], [3, 8, 0, 5, 1, 7, 2, 6, 4]):
        again = fm.vt_cpfm_covariance(m, cross[order], model, False, SCALE)
        assert np.array_equal(first.clustered, again.clustered)
        assert np.array_equal(first.cr2, again.cr2)
        np.testing.assert_allclose(first.df_bm, again.df_bm, rtol=1e-12)


def test_too_few_clusters_give_no_clustered_error():
    # three parameters need four trips: the meat of G clusters has rank G - 1 at most
    rows = _clustered_rows(3, seed=8)
    z = rows.p.to_numpy() / SCALE
    m = _moments([z, z * z, rows.y.to_numpy()])
    cov = fm.vt_cpfm_covariance(m, _trip_cross(rows), fm.unconstrained_fit(m, SCALE), False,
                                SCALE)
    assert cov.clustered is None and np.all(np.diag(cov.iid) > 0)


def _group(bus: str, split: str, rows: pd.DataFrame) -> dict:
    z = rows.p.to_numpy() / SCALE
    return {"bus_id": bus, "vehicle_type": "diesel", "split": split, "opmode": 1,
            "moments": _moments([z, z * z, rows.y.to_numpy()])}


def _trip_records(bus: str, split: str, rows: pd.DataFrame) -> list[dict]:
    cross = _trip_cross(rows)
    return [{"bus_id": bus, "trip_id": f"{bus}-{i}", "split": split, "n": c[0, 0],
             "sum_p": c[0, 1] * SCALE, "sum_p2": c[0, 2] * SCALE ** 2,
             "sum_p3": c[1, 2] * SCALE ** 3, "sum_p4": c[2, 2] * SCALE ** 4, "sum_y": c[0, 3],
             "sum_yp": c[1, 3] * SCALE, "sum_yp2": c[2, 3] * SCALE ** 2, "sum_yy": c[3, 3]}
            for i, c in enumerate(cross)]


def test_the_table_says_why_an_error_is_missing():
    # bus B1: 3 calibration trips (too few for the unconstrained model's 3 parameters,
    # enough for the fixed-a2 models' 2); bus B2: fuel falls with power, so the fixed-a2
    # fits put a1 at its bound 0
    params = CalibrationParams()
    b1 = _clustered_rows(3, seed=9)
    b2 = _clustered_rows(6, seed=10).assign(y=lambda d: 5e-3 - 1e-5 * d.p
                                            + np.random.default_rng(1).normal(0, 1e-4, len(d)))
    groups = [_group("B1", "calibration", b1), _group("B2", "calibration", b2)]
    models, *_ = calibration.fit_scopes(groups, {"B1": 0, "B2": 0}, params)
    trips = _trip_records("B1", "calibration", b1) + _trip_records("B2", "calibration", b2)
    table = calibration.coefficient_uncertainty(groups, trips, models, params)
    got = {(r.scope_id, r.model, r.coefficient): r for r in table.itertuples()}
    assert pd.isna(got[("B1", "unconstrained", "a2")].se_trip)
    assert "4 or more calibration trips" in got[("B1", "unconstrained", "a2")].note
    assert got[("B1", "unconstrained", "a2")].se_iid > 0
    assert got[("B1", "convex", "a1")].se_trip > 0 and got[("B1", "convex", "a1")].n_trips == 3
    assert got[("B1", "convex", "a2")].status == "fixed"
    b2_convex = models[(models.scope_id == "B2") & (models.model == "convex")].iloc[0]
    assert b2_convex.a1 == 0.0
    assert got[("B2", "convex", "a0")].status == "at_bound"
    assert pd.isna(got[("B2", "convex", "a0")].se_iid)
    assert got[("B2", "unconstrained", "a1")].status == "estimated"
    assert got[("diesel", "unconstrained", "a1")].n_trips == 9
    assert set(table.status) <= {"estimated", "fixed", "at_bound"}


@pytest.fixture(scope="module")
def sample_warehouse(tmp_path_factory):
    root = tmp_path_factory.mktemp("se")
    write_bus_sample(root / "raw")
    calibration.run_calibrate(root / "raw", root / "wh.duckdb", root / "reports")
    return root / "wh.duckdb"


def test_sample_table_equals_statsmodels_on_the_warehouse_rows(sample_warehouse):
    # reference: statsmodels OLS (ordinary and cluster by trip, t with G - 1 df) on the
    # calibration rows of bus_log_clean that have an aligned fuel rate, per scope and model
    from scipy import stats as sps

    con = duckdb.connect(str(sample_warehouse), read_only=True)
    rows = con.execute("""
        SELECT bus_id, vehicle_type, bus_id || '/' || trip_id AS trip,
               greatest(power_kw, 0) AS p, fuel_rate_aligned_lps AS y
        FROM bus_log_clean
        WHERE split = 'calibration' AND fuel_rate_aligned_lps IS NOT NULL""").df()
    table = con.execute("SELECT * FROM fuel_model_coefficient_se").df()
    models = con.execute("SELECT * FROM fuel_model WHERE model <> 'opmode'").df()
    checked = 0
    for m in models.itertuples():
        mine = rows[rows.bus_id == m.scope_id] if m.scope == "bus" else \
            rows[rows.vehicle_type == m.scope_id]
        a2_fixed = None if m.model == "unconstrained" else m.a2
        iid, clustered = _statsmodels(mine, a2_fixed)
        want_ci = clustered.conf_int(alpha=0.05)
        for k, coef in enumerate(["a0", "a1", "a2"][:len(clustered.params)]):
            r = table[(table.scope == m.scope) & (table.scope_id == m.scope_id)
                      & (table.model == m.model) & (table.coefficient == coef)].iloc[0]
            assert r.status == "estimated" and r.n_trips == mine.trip.nunique()
            assert r.se_iid == pytest.approx(iid.bse[k], rel=1e-8)
            assert r.se_trip == pytest.approx(clustered.bse[k], rel=1e-8)
            # the interval is CR2's with Bell-McCaffrey df (CR2 itself: the brute-force and
            # HC2 tests below); CR1's on G - 1 df is statsmodels' conf_int
            half = sps.t.ppf(0.975, r.df_bm) * r.se_trip_cr2
            assert (r.ci_low, r.ci_high) == (pytest.approx(r.estimate - half, rel=1e-9),
                                             pytest.approx(r.estimate + half, rel=1e-9))
            assert 1.0 <= r.df_bm <= r.n_trips
            assert want_ci[k][0] < r.estimate < want_ci[k][1]
            checked += 1
    assert checked == 6 * 7  # 6 scopes: 3 + 2 + 2 estimated coefficients
    assert (table.status == "fixed").sum() == 6 * 2


def test_sample_report_states_the_table(sample_warehouse):
    # the report's uncertainty section against the table it reads (hand-derived lines)
    con = duckdb.connect(str(sample_warehouse), read_only=True)
    t = con.execute("SELECT * FROM fuel_model_coefficient_se").df()
    text = (sample_warehouse.parent / "reports" / "calibration.md").read_text()
    section = text.split("### Coefficient uncertainty")[1].split("Per-bus validation")[0]
    est = t[t.status == "estimated"]
    ratio = est.se_trip / est.se_iid
    assert (f"the CR1 error is {ratio.min():.2f}–{ratio.max():.2f} times the "
            "ordinary one") in section
    concave = t[(t.scope == "vehicle_type") & (t.model == "unconstrained")
                & (t.coefficient == "a2") & (t.ci_high < 0)].scope_id.tolist()
    assert concave == ["diesel", "hybrid"]
    assert "interval below 0 (diesel, hybrid)" in section
    assert "Calibration trips per scope: vehicle types 8, buses 4." in section
    # one table row per estimated vehicle-type coefficient, with its interval
    diesel_a1 = est[(est.scope_id == "diesel") & (est.model == "convex")
                    & (est.coefficient == "a1")].iloc[0]
    assert (f"| diesel | convex | a1 | {diesel_a1.estimate:.4e} | {diesel_a1.se_iid:.3e} | "
            f"{diesel_a1.se_trip:.3e} | {diesel_a1.se_trip_cr2:.3e} | "
            f"{diesel_a1.df_bm:.1f} |") in section
    assert f"[{diesel_a1.ci_low:.4e}, {diesel_a1.ci_high:.4e}]" in section
    assert section.count("\n| diesel |") + section.count("\n| hybrid |") == 14


# ----------------------------------------------------------------- model comparison --

def test_sample_comparison_equals_a_paired_t_test_on_the_warehouse_rows(sample_warehouse):
    # reference: per validation trip of a vehicle type, each model's MSE from its own
    # predictions of the rows (polynomials from fuel_model, opmode from its bin means),
    # then scipy.stats.ttest_rel over the trips; Holm by statsmodels' multipletests
    from scipy import stats as sps
    from statsmodels.stats.multitest import multipletests

    con = duckdb.connect(str(sample_warehouse), read_only=True)
    per_trip = con.execute("""
        SELECT c.vehicle_type AS scope_id, c.bus_id, c.trip_id, m.model,
               avg(power(c.fuel_rate_aligned_lps - coalesce(
                   m.a0 + m.a1 * greatest(c.power_kw, 0) + m.a2 * greatest(c.power_kw, 0) ^ 2,
                   o.fuel_rate_lps, f.fuel_rate_lps), 2)) * 1e6 AS mse,
               sum(power(c.fuel_rate_aligned_lps - coalesce(
                   m.a0 + m.a1 * greatest(c.power_kw, 0) + m.a2 * greatest(c.power_kw, 0) ^ 2,
                   o.fuel_rate_lps, f.fuel_rate_lps), 2)) AS sse, count(*) AS n
        FROM bus_log_clean AS c
        JOIN fuel_model AS m ON m.scope = 'vehicle_type' AND m.scope_id = c.vehicle_type
        LEFT JOIN fuel_model_opmode AS o ON m.model = 'opmode' AND o.scope = m.scope
             AND o.scope_id = m.scope_id AND o.opmode = c.opmode
        LEFT JOIN fuel_model_opmode AS f ON m.model = 'opmode' AND f.scope = m.scope
             AND f.scope_id = m.scope_id AND f.opmode = -1
        WHERE c.split = 'validation' AND c.fuel_rate_aligned_lps IS NOT NULL
        GROUP BY ALL ORDER BY c.bus_id, c.trip_id""").df()
    table = con.execute("SELECT * FROM fuel_model_comparison WHERE scope = 'vehicle_type'").df()
    assert len(table) == 6 and table.note.isna().all()
    for r in table.itertuples():
        mine = per_trip[per_trip.scope_id == r.scope_id]
        base = mine[mine.model == "convex"].reset_index(drop=True)
        other = mine[mine.model == r.versus].reset_index(drop=True)
        assert (base.trip_id == other.trip_id).all()
        ref = sps.ttest_rel(base.mse, other.mse)
        low, high = ref.confidence_interval(0.95)
        assert r.n_trips == len(base) == r.df + 1 and r.n == base.n.sum()
        assert r.mse_difference == pytest.approx((base.mse - other.mse).mean(), rel=1e-8)
        assert r.t == pytest.approx(ref.statistic, rel=1e-7)
        assert r.p == pytest.approx(ref.pvalue, rel=1e-7)
        assert (r.ci_low, r.ci_high) == (pytest.approx(low, rel=1e-7),
                                         pytest.approx(high, rel=1e-7))
        assert r.rmse_mls == pytest.approx(1000 * np.sqrt(base.sse.sum() / base.n.sum()),
                                           rel=1e-9)
    for _, g in table.groupby("scope_id"):
        np.testing.assert_allclose(g.p_holm, multipletests(g.p, method="holm")[1], rtol=1e-9)


def _trip_sums(records: list[tuple]) -> dict:
    """Evaluation-pass trip sums from (scope_id, model, trip_id, n, sse) records (bus
    scope, validation split)."""
    cols = {k: [] for k in ("scope", "scope_id", "model", "split", "bus_id", "trip_id", "n",
                            "sse")}
    for scope_id, model, trip, n, sse in records:
        for k, v in zip(cols, ("bus", scope_id, model, "validation", scope_id, trip, n, sse),
                        strict=True):
            cols[k].append(v)
    return {k: np.array(v, dtype=object if k not in ("n", "sse") else float)
            for k, v in cols.items()}


def _models(rows: list[tuple]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["scope", "scope_id", "model", "a0", "a1", "a2"])


def test_comparison_leaves_out_one_trip_and_the_same_model_and_refuses_mismatched_rows():
    rng = np.random.default_rng(14)
    records = []
    for trip in ("t1", "t2", "t3", "t4"):
        n = int(rng.integers(300, 900))
        base = float(n * rng.uniform(2e-6, 3e-6))
        records += [("B1", "convex", trip, n, base),
                    # the unconstrained fit is the convex one by another route: its SSE
                    # differs in the last digits only
                    ("B1", "unconstrained", trip, n, base * (1 + 3e-12)),
                    ("B1", "linear", trip, n, base * rng.uniform(0.97, 1.02)),
                    # a model worse by the same amount on every trip, to rounding
                    ("B1", "opmode", trip, n, base + n * 1e-7)]
    records += [("B2", "convex", "u1", 500, 1e-3), ("B2", "linear", "u1", 500, 1.1e-3)]
    models = _models([("bus", "B1", "convex", 1.5e-3, 8e-5, 3e-8),
                      ("bus", "B1", "unconstrained", 1.5e-3 * (1 + 1e-12), 8e-5, 3e-8),
                      ("bus", "B1", "linear", 1.6e-3, 8.2e-5, 0.0),
                      ("bus", "B1", "opmode", None, None, None)])
    table = calibration.model_comparison(_trip_sums(records), models)
    got = {r.versus: r for r in table.itertuples()}
    assert set(table.scope_id) == {"B1"}  # B2 has one validation trip: no test
    assert got["unconstrained"].note.startswith("the same model")
    assert pd.isna(got["unconstrained"].p) and pd.isna(got["unconstrained"].p_holm)
    assert got["opmode"].note.startswith("per-trip differences constant to rounding")
    assert got["opmode"].mse_difference == pytest.approx(-0.1, rel=1e-9)
    assert pd.isna(got["opmode"].t)
    # the one tested pair is its own Holm family
    assert pd.isna(got["linear"].note) and got["linear"].p_holm == got["linear"].p
    bad = records[:-2] + [("B1", "linear", "t9", 100, 1e-4)]
    with pytest.raises(calibration.PipelineError, match="evaluated on different validation"):
        calibration.model_comparison(_trip_sums(bad), models)


def test_a_fit_on_as_many_samples_as_coefficients_has_no_error_and_no_crash():
    # min_fit_samples = 0 lets a bus with 3 samples be fitted: its unconstrained model
    # has no residual degree of freedom
    from dataclasses import replace

    params = replace(CalibrationParams(), min_fit_samples=0)
    rows = pd.DataFrame({"trip": [0, 1, 2], "p": [10.0, 60.0, 150.0],
                         "y": [2.5e-3, 6.5e-3, 1.5e-2]})
    groups = [_group("B1", "calibration", rows)]
    models, *_ = calibration.fit_scopes(groups, {"B1": 0}, params)
    table = calibration.coefficient_uncertainty(
        groups, _trip_records("B1", "calibration", rows), models, params)
    unc = table[(table.scope == "bus") & (table.model == "unconstrained")]
    assert unc.note.str.contains("3 observations cannot fit 3 parameters").all()
    assert unc.se_iid.isna().all()


def test_sample_report_names_the_comparisons_beyond_noise(sample_warehouse):
    con = duckdb.connect(str(sample_warehouse), read_only=True)
    t = con.execute("SELECT * FROM fuel_model_comparison WHERE scope = 'vehicle_type' "
                    "ORDER BY scope_id, versus").df()
    text = (sample_warehouse.parent / "reports" / "calibration.md").read_text()
    line = next(x for x in text.splitlines() if "beyond the trip-to-trip variation" in x)
    named = [f"{r.scope_id} against {r.versus}" for r in t.itertuples()
             if r.ci_low > 0 and r.p_holm < 0.05]
    # on the sample: convex is worse than linear and unconstrained (diesel) and opmode
    # (hybrid); hybrid against linear has p = .033 but Holm .066
    assert named == ["diesel against linear", "diesel against unconstrained",
                     "hybrid against opmode"]
    for name in named:
        assert name in line
    assert "hybrid against linear" not in line
    assert "rests on 3 degrees of freedom" in line
    assert "| diesel | unconstrained | 1.6769 | 1.5721 |" in text


def test_a_vehicle_types_buses_as_clusters_equal_statsmodels():
    # five diesel buses with a bus-level offset in fuel rate: se_bus of the pooled fit is
    # statsmodels' cluster covariance with the bus as group; a bus's own rows have none
    params = CalibrationParams()
    rng = np.random.default_rng(13)
    parts, groups, trips = [], [], []
    for b in range(5):
        rows = _clustered_rows(4, seed=20 + b)
        rows = rows.assign(y=rows.y + rng.normal(0, 3e-4))
        bus = f"B{b}"
        parts.append(rows.assign(bus=bus, trip=rows.trip + 10 * b))
        groups.append(_group(bus, "calibration", rows))
        trips += _trip_records(bus, "calibration", rows)
    models, *_ = calibration.fit_scopes(groups, {f"B{b}": 0 for b in range(5)}, params)
    table = calibration.coefficient_uncertainty(groups, trips, models, params)
    allrows = pd.concat(parts, ignore_index=True)
    for name, a2_fixed in (("unconstrained", None), ("convex", "chosen")):
        m = models[(models.scope == "vehicle_type") & (models.model == name)].iloc[0]
        fixed = None if a2_fixed is None else m.a2
        _, by_trip = _statsmodels(allrows, fixed)
        _, by_bus = _statsmodels(allrows.assign(trip=allrows.bus.map(lambda s: int(s[1:]))),
                                 fixed)
        got = table[(table.scope == "vehicle_type") & (table.model == name)
                    & (table.status == "estimated")].sort_values("coefficient")
        np.testing.assert_allclose(got.se_bus, by_bus.bse, rtol=1e-8)
        np.testing.assert_allclose(got.se_trip, by_trip.bse, rtol=1e-8)
        assert (got.n_buses == 5).all() and (got.n_trips == 20).all()
    assert table[table.scope == "bus"].se_bus.isna().all()
    assert (table[table.scope == "bus"].n_buses == 1).all()


def _five_bus_fit() -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Five diesel buses of three short trips each, with a bus-level offset in fuel rate:
    (their rows with ``bus`` 0-4, the fitted models, the coefficient-SE table)."""
    params = CalibrationParams()
    rng = np.random.default_rng(17)
    parts, groups, trips = [], [], []
    for b in range(5):
        rows = _clustered_rows(3, seed=40 + b).iloc[::5]
        rows = rows.assign(y=rows.y + rng.normal(0, 3e-4))
        bus = f"B{b}"
        parts.append(rows.assign(bus=b))
        groups.append(_group(bus, "calibration", rows))
        trips += _trip_records(bus, "calibration", rows)
    models, *_ = calibration.fit_scopes(groups, {f"B{b}": 0 for b in range(5)}, params)
    table = calibration.coefficient_uncertainty(groups, trips, models, params)
    return pd.concat(parts, ignore_index=True), models, table


def test_a_vehicle_types_bus_clusters_cr2_equals_the_textbook_formulas():
    # five diesel buses, a bus-level offset: the pooled fit's CR2 error, Bell-McCaffrey df
    # and interval with the buses as clusters equal the hat-matrix formulas on the rows
    # (_cr2_by_hand: Bell & McCaffrey 2002; Imbens & Kolesar 2016, eq. 9)
    import scipy.stats as sps

    rows, models, table = _five_bus_fit()
    p, g = rows.p.to_numpy(), rows.bus.to_numpy()
    for name in ("unconstrained", "convex"):
        m = models[(models.scope == "vehicle_type") & (models.model == name)].iloc[0]
        if name == "unconstrained":
            X, y = np.column_stack([np.ones_like(p), p, p * p]), rows.y.to_numpy()
        else:
            X, y = np.column_stack([np.ones_like(p), p]), rows.y.to_numpy() - m.a2 * p * p
        cov, df, _ = _cr2_by_hand(X, y, g)
        got = table[(table.scope == "vehicle_type") & (table.model == name)
                    & (table.status == "estimated")].sort_values("coefficient")
        assert len(got) == X.shape[1]
        np.testing.assert_allclose(got.se_bus_cr2, np.sqrt(np.diag(cov)), rtol=1e-8)
        np.testing.assert_allclose(got.df_bm_bus, df, rtol=1e-8)
        assert (got.df_bm_bus < 5 - 1).all()
        half = sps.t.ppf(0.975, df) * np.sqrt(np.diag(cov))
        np.testing.assert_allclose(got.ci_bus_low, got.estimate - half, rtol=1e-9)
        np.testing.assert_allclose(got.ci_bus_high, got.estimate + half, rtol=1e-9)
    assert table[table.scope == "bus"][["se_bus_cr2", "df_bm_bus", "ci_bus_low"]
                                       ].isna().all().all()


def test_the_report_shows_the_bus_clustered_intervals_in_their_own_table():
    from pipeline.report.calibration import _coefficient_se_section

    _, _, table = _five_bus_fit()
    con = duckdb.connect()
    con.register("se_df", table)
    con.execute("CREATE TABLE fuel_model_coefficient_se AS SELECT * FROM se_df")
    for name in ("fuel_model_a2_bootstrap", "fuel_model_convex_bootstrap"):
        con.execute(f"CREATE TABLE {name} (scope VARCHAR)")
    text = "\n".join(_coefficient_se_section(con))
    a1 = table[(table.scope == "vehicle_type") & (table.model == "unconstrained")
               & (table.coefficient == "a1")].iloc[0]
    row = (f"| diesel | unconstrained | a1 | {a1.estimate:.4e} | {a1.se_bus:.3e} | "
           f"{a1.se_bus_cr2:.3e} | {a1.df_bm_bus:.1f} | "
           f"[{a1.ci_bus_low:.4e}, {a1.ci_bus_high:.4e}] | 5 |")
    assert row in text, text
    assert "the one to read when a type's model is to serve buses that were not logged" in text
    assert "These types have 5 buses each." in text
    # the trip-clustered table no longer carries a by-bus column
    assert "| SE CR2 | df | 95 % interval | trips |" in text


# ----------------------------------------------------------------- a2 choice bootstrap --

def _one_bus_fit(rows: pd.DataFrame, params: CalibrationParams):
    """Bus B1's calibration trips fitted as the calibration does: (groups, fuel_model
    frame, a2 sweep frame, per-trip records)."""
    groups = [_group("B1", "calibration", rows)]
    models, sweep, *_ = calibration.fit_scopes(groups, {"B1": 0}, params)
    return groups, models, sweep, _trip_records("B1", "calibration", rows)


def _a2_choice_bootstrap(groups, trip_moments, sweep, params) -> pd.DataFrame:
    """The ``fuel_model_a2_bootstrap`` frame as the job builds it."""
    resamples = calibration.convex_rule_resamples(
        groups, trip_moments, calibration._convex_scope_ids(sweep), params)
    return calibration.a2_choice_table(resamples, sweep, int(params.a2_bootstrap_replicates))


def _borderline_trips(seed: int = 1) -> pd.DataFrame:
    """Eight trips whose curvature differs (a2 near 0 or 8e-8): the rule's choice
    depends on which trips are drawn."""
    rng = np.random.default_rng(seed)
    parts = []
    for g in range(8):
        p = np.maximum(rng.normal(60, 70, 400), 0)
        a2 = [0.0, 8e-8][g % 2] + rng.normal(0, 2e-8)
        y = 1.7e-3 + 8e-5 * p + a2 * p * p + rng.normal(0, 1.5e-3, len(p))
        parts.append(pd.DataFrame({"trip": g, "p": p, "y": y}))
    return pd.concat(parts, ignore_index=True)


def test_each_resample_chooses_as_a_fit_on_its_drawn_rows():
    # reference: for every resample, the rows of the drawn trips materialised (a trip
    # drawn twice appears twice) and fitted the calibration's way (moments, unconstrained
    # fit, sweep); the table's tallies must be those of these 200 refits
    params = CalibrationParams()
    rows = _borderline_trips()
    groups, models, sweep, trips = _one_bus_fit(rows, params)
    table = _a2_choice_bootstrap(groups, trips, sweep, params)
    counts = calibration.trip_resample_counts(params.a2_bootstrap_seed, "diesel", 8,
                                              params.a2_bootstrap_replicates)
    tally: dict[tuple, int] = {}
    refits = []
    for draw in counts:
        picked = pd.concat([rows[rows.trip == g] for g in range(8) for _ in range(draw[g])])
        z = picked.p.to_numpy() / SCALE
        m = _moments([z, z * z, picked.y.to_numpy()])
        points = fm.convex_sweep(m, None, params.a2_grid, SCALE, params.a2_rmse_tolerance,
                                 least_squares_a2=fm.unconstrained_fit(m, SCALE).a2)
        pick = next(p for p in points if p.chosen)
        key = (pick.source, pick.a2 if pick.source == "grid" else None)
        tally[key] = tally.get(key, 0) + 1
        refits.append((pick.model.a0, pick.model.a1, pick.model.a2))
    got = {(r.source, r.a2_min if r.source == "grid" else None): r.n_chosen
           for r in table.itertuples()}
    assert got == tally
    # the intervals that count the choice: the same refits' standard deviations and
    # 2.5 % / 97.5 % quantiles (numpy's linear interpolation), to the table's 12 digits
    resamples = calibration.convex_rule_resamples(
        groups, _trip_records("B1", "calibration", rows), ["diesel"], params)
    boot = calibration.convex_bootstrap_intervals(resamples, models).set_index("coefficient")
    refits = np.array(refits)
    convex = models[(models.scope == "vehicle_type") & (models.model == "convex")].iloc[0]
    for k, coef in enumerate(("a0", "a1", "a2")):
        row = boot.loc[coef]
        assert row.estimate == convex[coef] and row.n_fitted == 200 and row.note is None
        assert row.boot_se == pytest.approx(refits[:, k].std(ddof=1), rel=1e-9)
        assert row.boot_mean == pytest.approx(refits[:, k].mean(), rel=1e-9)
        assert [row.ci_low, row.ci_high] == pytest.approx(
            np.quantile(refits[:, k], [0.025, 0.975]), rel=1e-9)
    # a2 varies with the choice, so its spread is not 0; a0, a1 move with it
    assert boot.loc["a2", "boot_se"] > 0 and boot.loc["a2", "ci_low"] < boot.loc["a2", "ci_high"]
    assert not boot.same_in_every.any() and (boot.confidence == 0.95).all()
    assert len(got) == 3 and table.share.sum() == pytest.approx(1.0)
    # the fit on all trips chose its own least-squares a2: that row is marked
    fit = sweep[(sweep.scope == "vehicle_type") & sweep.chosen].iloc[0]
    assert fit.source == "least_squares"
    assert table[table.fit_choice].source.tolist() == ["least_squares"]
    ls = table[table.source == "least_squares"].iloc[0]
    assert ls.a2_min <= fit.a2 <= ls.a2_max
    # the same seed, the same table
    again = _a2_choice_bootstrap(groups, trips, sweep, params)
    pd.testing.assert_frame_equal(table, again)


def test_an_unstable_choice_is_called_so_and_none_is_drawn_without_replicates():
    from dataclasses import replace

    from pipeline.report.calibration import _a2_bootstrap_section

    params = CalibrationParams()
    rows = _borderline_trips()
    groups, _, sweep, trips = _one_bus_fit(rows, params)
    table = _a2_choice_bootstrap(groups, trips, sweep, params)
    con = duckdb.connect()
    con.register("t", table)
    con.execute("CREATE TABLE fuel_model_a2_bootstrap AS SELECT * FROM t")
    text = " ".join(_a2_bootstrap_section(con))
    own = table[table.fit_choice].share.iloc[0]
    assert own < 0.95
    assert f"The fit's choice is not stable for diesel ({100 * own:.1f} %)" in text
    assert "rule of three" not in text
    none = _a2_choice_bootstrap(groups, trips, sweep,
                                replace(params, a2_bootstrap_replicates=0))
    assert none.empty and list(none.columns) == list(table.columns)


def _bootstrap_tables(rows: pd.DataFrame, params: CalibrationParams) -> tuple[list, dict]:
    """One bus's trips fitted and resampled as the calibration does: (its resamples, the
    a2-choice, convex-bootstrap and coefficient-SE frames by table name)."""
    groups, models, sweep, trips = _one_bus_fit(rows, params)
    resamples = calibration.convex_rule_resamples(groups, trips, ["diesel"], params)
    return resamples, {
        "fuel_model_a2_bootstrap": calibration.a2_choice_table(
            resamples, sweep, params.a2_bootstrap_replicates),
        "fuel_model_convex_bootstrap": calibration.convex_bootstrap_intervals(resamples,
                                                                              models),
        "fuel_model_coefficient_se": calibration.coefficient_uncertainty(groups, trips,
                                                                         models, params)}


def test_the_intervals_wording_where_the_choice_varies_and_with_unfitted_resamples():
    from dataclasses import replace

    from pipeline.report.calibration import _convex_bootstrap_section

    params = CalibrationParams()
    rows = _borderline_trips()
    groups, models, sweep, trips = _one_bus_fit(rows, params)
    _, tables = _bootstrap_tables(rows, params)
    text = " ".join(_convex_bootstrap_section(_report_con(tables)))
    boot = tables["fuel_model_convex_bootstrap"].set_index("coefficient")
    se = tables["fuel_model_coefficient_se"]
    se = se[(se.scope == "vehicle_type") & (se.model == "convex")].set_index("coefficient")
    ratios = [boot.loc[c, "boot_se"] / se.loc[c, "se_trip_cr2"] for c in ("a0", "a1")]
    assert (f"The a2 choice varies over the resamples for diesel; there the bootstrap errors "
            f"of a0 and a1 are {min(ratios):.2f}–{max(ratios):.2f} times the conditional CR2 "
            "ones, a ratio that mixes what the choice adds") in text
    assert "Every fitted resample chose" not in text
    assert "200 resamples leave about 5 beyond each end" in text
    assert "a pairs trip bootstrap's errors and percentile intervals run small" in text  # 8 trips
    assert "so neither holds its 95 %" in text and "the one to quote" not in text
    # resamples below min_fit_samples are not fitted: left out of the intervals, and said
    small = replace(params, min_fit_samples=3300)  # 8 trips of 400: every resample 3200
    unfit = calibration.convex_rule_resamples(groups, trips, ["diesel"], small)
    none = calibration.convex_bootstrap_intervals(unfit, models)
    assert (none.n_fitted == 0).all() and none.boot_se.isna().all()
    assert (none.note == "fewer than 2 fitted resamples: no interval").all()
    assert calibration.a2_choice_table(unfit, sweep, 200).source.tolist() == ["not_fitted"]
    assert calibration.convex_bootstrap_intervals([], models).empty


def _unequal_trips(seed: int = 1) -> pd.DataFrame:
    """Six short trips and two long ones, curvature about 0 (a2 ~ N(0, 2e-8) per trip):
    a resample that draws few long trips has few samples."""
    rng = np.random.default_rng(seed)
    parts = []
    for g, n in enumerate([100] * 6 + [2000] * 2):
        p = np.maximum(rng.normal(60, 70, n), 0)
        a2 = rng.normal(0, 2e-8)
        y = 1.7e-3 + 8e-5 * p + a2 * p * p + rng.normal(0, 1.5e-3, n)
        parts.append(pd.DataFrame({"trip": g, "p": p, "y": y}))
    return pd.concat(parts, ignore_index=True)


def test_unfitted_resamples_are_left_out_and_a_stable_choice_still_reads_stable():
    # review case: resamples below min_fit_samples are not fitted; every fitted one keeps
    # the fit's grid a2, so the report must say the choice adds no spread, and how many
    # resamples it left out
    from dataclasses import replace

    from pipeline.report.calibration import _convex_bootstrap_section

    params = replace(CalibrationParams(), min_fit_samples=1500)
    resamples, tables = _bootstrap_tables(_unequal_trips(), params)
    unfitted = sum(c == ("not_fitted", None) for c in resamples[0].choices)
    assert 0 < unfitted < 200
    choice = tables["fuel_model_a2_bootstrap"]
    assert set(choice.source) == {"grid", "not_fitted"} and choice.a2_min.dropna().nunique() == 1
    boot = tables["fuel_model_convex_bootstrap"]
    assert (boot.n_fitted == 200 - unfitted).all()
    assert (boot.note == f"{unfitted} of 200 resamples could not be fitted and are left out"
            ).all()
    a2 = boot.set_index("coefficient").loc["a2"]
    assert a2.same_in_every and a2.boot_se == 0 and np.isnan(a2.ci_low)
    text = " ".join(_convex_bootstrap_section(_report_con(tables)))
    assert "Every fitted resample chose the same a2 for diesel, the fit's own" in text
    assert "varies" not in text
    assert f"diesel: {unfitted} of 200 resamples could not be fitted and are left out." in text
    assert "in every fitted resample)" in text  # a2's "interval"


def test_types_with_too_few_trips_to_resample_get_no_intervals():
    from pipeline.report.calibration import _convex_bootstrap_rows, _convex_bootstrap_section

    con = _report_con(_bootstrap_tables(_clustered_rows(4, seed=5), CalibrationParams())[1])
    assert con.execute("SELECT min(n_trips) FROM fuel_model_convex_bootstrap").fetchone() == (4,)
    assert _convex_bootstrap_rows(con) == [] and _convex_bootstrap_section(con) == []


def test_sample_a2_choice_is_stable_and_the_report_says_so(sample_warehouse):
    con = duckdb.connect(str(sample_warehouse), read_only=True)
    t = con.execute("SELECT * FROM fuel_model_a2_bootstrap ORDER BY scope_id").df()
    # on the sample, 1e-7 costs 8 % of calibration RMSE against 1e-8's 0.7 %: every one
    # of the 200 resamples of 8 trips keeps 1e-8
    assert t[["scope_id", "source", "a2_min", "n_chosen", "fit_choice"]].values.tolist() == [
        ["diesel", "grid", 1e-8, 200, True], ["hybrid", "grid", 1e-8, 200, True]]
    text = (sample_warehouse.parent / "reports" / "calibration.md").read_text()
    assert ("diesel (8 trips): a2 = 1e-08 in 100.0 % (the fit's choice); hybrid (8 trips): "
            "a2 = 1e-08 in 100.0 % (the fit's choice).") in text
    assert "at least 98.5 % at 95 % confidence (rule of three)" in text
    # the a2 choice never varies, so the bootstrap a2 is the fit's and a0, a1's bootstrap
    # errors estimate the same (conditional) error as CR2 does: near it, not equal
    boot = con.execute("""
        SELECT b.scope_id, b.coefficient, b.boot_se, b.boot_mean, b.ci_low, b.ci_high,
               b.same_in_every, s.se_trip_cr2
        FROM fuel_model_convex_bootstrap AS b JOIN fuel_model_coefficient_se AS s
        USING (scope, scope_id, model, coefficient) ORDER BY 1, 2""").df()
    a2 = boot[boot.coefficient == "a2"]
    assert a2.same_in_every.all() and (a2.boot_se == 0).all() and (a2.boot_mean == 1e-8).all()
    assert a2.ci_low.isna().all() and a2.ci_high.isna().all()
    # a pairs bootstrap estimates about CR0 (CR1 times (G - 1)/G in variance: 0.94 in SE
    # at 8 trips), and 200 resamples carry about 5 % noise in an SD
    ab = boot[boot.coefficient != "a2"]
    assert ((ab.boot_se / ab.se_trip_cr2).between(0.75, 1.1)).all(), ab
    assert not ab.same_in_every.any()
    assert ("Every fitted resample chose the same a2 for diesel and hybrid, the fit's own, "
            "so there the choice adds no spread") in text
    assert "(0.94 at G = 8 trips)" in text
    assert "the t(df) × CR2 interval above is the one to quote." in text
    assert "intervals that count it, under the sweep below" in text



# ----------------------------------------------------------------------------- CR2 --

def _cr2_by_hand(X: np.ndarray, y: np.ndarray, g: np.ndarray):
    """CR2 and Bell-McCaffrey df from the textbook formulas on the rows: the hat matrix,
    (I - H_gg)^(-1/2) per cluster, G = (I - H)_{.g} A_g X_g B c, df = tr(G'G)^2 /
    tr((G'G)^2) (Bell and McCaffrey 2002; Imbens and Kolesar 2016, eq. 9)."""
    B = np.linalg.inv(X.T @ X)
    e = y - X @ (B @ X.T @ y)
    H = X @ B @ X.T
    n, k = X.shape
    adjust, meat = {}, np.zeros((k, k))
    for h in np.unique(g):
        idx = np.flatnonzero(g == h)
        w, v = np.linalg.eigh(np.eye(len(idx)) - H[np.ix_(idx, idx)])
        adjust[h] = v @ np.diag(w ** -0.5) @ v.T
        u = X[idx].T @ adjust[h] @ e[idx]
        meat += np.outer(u, u)
    dfs = []
    for j in range(k):
        cols = []
        for h in np.unique(g):
            idx = np.flatnonzero(g == h)
            col = np.zeros(n)
            col[idx] = adjust[h] @ X[idx] @ B[:, j]
            cols.append(col - H @ col)
        big_g = np.array(cols).T
        omega = big_g.T @ big_g
        dfs.append(np.trace(omega) ** 2 / np.trace(omega @ omega))
    return B @ meat @ B, np.array(dfs), e


def _cr2_inputs(X, e, g):
    groups = np.unique(g)
    xtx = np.array([X[g == h].T @ X[g == h] for h in groups])
    scores = np.array([X[g == h].T @ e[g == h] for h in groups])
    return np.linalg.inv(X.T @ X), xtx, scores


def test_cr2_equals_the_textbook_formulas_on_the_rows():
    # six clusters of 3 to 22 rows, a quadratic design, a cluster effect: the per-cluster
    # k x k route equals the n_g x n_g hat-matrix route
    rng = np.random.default_rng(15)
    sizes = [5, 9, 14, 3, 22, 7]
    g = np.repeat(np.arange(len(sizes)), sizes)
    x = rng.normal(size=len(g)) + 0.3 * g
    X = np.column_stack([np.ones(len(g)), x, x * x])
    y = 1 + 0.5 * x + 0.1 * x * x + rng.normal(size=len(g)) + rng.normal(size=6)[g]
    want_cov, want_df, e = _cr2_by_hand(X, y, g)
    cov, df = fm.cr2_covariance(*_cr2_inputs(X, e, g))
    np.testing.assert_allclose(cov, want_cov, rtol=1e-10)
    np.testing.assert_allclose(df, want_df, rtol=1e-10)
    assert np.all(df < len(sizes) - 1)  # unequal clusters: fewer than G - 1


def test_cr2_of_one_row_clusters_is_hc2_and_of_equal_clusters_the_t_on_their_means():
    # references: statsmodels cov_type="HC2" (MacKinnon-White) for one-row clusters; for
    # the mean of G equal clusters, CR2 is the one-sample t on the cluster means with
    # G - 1 df exactly (Bell and McCaffrey 2002)
    rng = np.random.default_rng(16)
    x = rng.normal(size=40)
    X = np.column_stack([np.ones(40), x, x * x])
    y = 1 + x + rng.normal(size=40) * (1 + np.abs(x))
    fit = sm.OLS(y, X).fit(cov_type="HC2")
    cov, _ = fm.cr2_covariance(*_cr2_inputs(X, y - X @ fit.params, np.arange(40)))
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), fit.bse, rtol=1e-12)
    g = np.repeat(np.arange(7), 6)
    y = rng.normal(size=42) + rng.normal(size=7)[g]
    ones = np.ones((42, 1))
    cov, df = fm.cr2_covariance(*_cr2_inputs(ones, y - y.mean(), g))
    means = np.array([y[g == h].mean() for h in range(7)])
    assert df[0] == pytest.approx(6.0, rel=1e-12)
    assert np.sqrt(cov[0, 0]) == pytest.approx(means.std(ddof=1) / np.sqrt(7), rel=1e-12)


def test_a_cluster_of_leverage_one_has_no_cr2_but_keeps_cr1():
    # one trip alone has power above 0: it alone determines the slope
    rows = _clustered_rows(5, seed=17)
    rows = rows.assign(p=np.where(rows.trip == 0, rows.p, 0.0))
    z = rows.p.to_numpy() / SCALE
    m = _moments([z, z * z, rows.y.to_numpy()])
    model = fm.fixed_a2_fit(m, 0.0, SCALE)
    assert model.a0 > 0 and model.a1 > 0
    cov = fm.vt_cpfm_covariance(m, _trip_cross(rows), model, True, SCALE)
    assert cov.clustered is not None and cov.cr2 is None and cov.df_bm is None
    with pytest.raises(ValueError, match="leverage 1"):
        z_rows = np.column_stack([np.ones(len(rows)), z])
        e = rows.y.to_numpy() - z_rows @ np.array([model.a0, model.a1 * SCALE])
        fm.cr2_covariance(*_cr2_inputs(z_rows, e, rows.trip.to_numpy()))


def test_the_tables_cr2_and_df_equal_the_textbook_formulas_near_leverage_one():
    # the wiring (design transform, units) against _cr2_by_hand on the rows, with one trip
    # of leverage 1 - 2.2e-6 (the others' power scaled by 1e-3); at 1 - 2.2e-8 the table
    # gives no CR2 and says why
    params = CalibrationParams()
    for amp, expect_cr2 in ((1.0, True), (1e-3, True), (1e-4, False)):
        rows = _clustered_rows(5, seed=17)
        rows = rows.assign(p=np.where(rows.trip == 0, rows.p, rows.p * amp))
        groups = [_group("B1", "calibration", rows)]
        models, *_ = calibration.fit_scopes(groups, {"B1": 0}, params)
        table = calibration.coefficient_uncertainty(
            groups, _trip_records("B1", "calibration", rows), models, params)
        got = table[(table.scope == "bus") & (table.model == "linear")].set_index("coefficient")
        linear = models[(models.scope == "bus") & (models.model == "linear")].iloc[0]
        assert linear.a0 > 0 and linear.a1 > 0
        z = rows.p.to_numpy() / SCALE
        X = np.column_stack([np.ones(len(z)), z])
        cov, df, _ = _cr2_by_hand(X, rows.y.to_numpy(), rows.trip.to_numpy())
        if expect_cr2:
            assert got.loc["a0", "se_trip_cr2"] == pytest.approx(np.sqrt(cov[0, 0]), rel=1e-8)
            assert got.loc["a1", "se_trip_cr2"] == pytest.approx(np.sqrt(cov[1, 1]) / SCALE,
                                                                 rel=1e-8)
            np.testing.assert_allclose(got.df_bm[["a0", "a1"]], df, rtol=1e-8)
        else:
            assert got[["se_trip_cr2", "df_bm", "ci_low"]].loc[["a0", "a1"]].isna().all().all()
            assert got.loc["a1", "note"].startswith("a trip has leverage (near) 1")
            assert got.loc["a1", "se_trip"] > 0


def test_the_fits_own_grid_choice_is_found_whatever_its_digits():
    # a grid value with 15 significant digits: the sweep table stores 12, the resamples
    # pick the unrounded value; both must name the same row
    from dataclasses import replace

    params = replace(CalibrationParams(), a2_grid=tuple(1.23456789012345 * 10.0 ** e
                                                        for e in range(-11, -5)))
    rows = _clustered_rows(8, seed=19)
    groups, _, sweep, trips = _one_bus_fit(rows, params)
    table = _a2_choice_bootstrap(groups, trips, sweep, params)
    fit = sweep[(sweep.scope == "vehicle_type") & sweep.chosen].iloc[0]
    assert fit.source == "grid"
    marked = table[table.fit_choice]
    assert len(marked) == 1 and marked.a2_min.iloc[0] == fit.a2
    assert marked.n_chosen.iloc[0] > 0


def _report_con(tables: dict[str, pd.DataFrame]):
    con = duckdb.connect()
    for name, frame in tables.items():
        con.register("frame_df", frame)
        con.execute(f"CREATE TABLE {name} AS SELECT * FROM frame_df")
        con.unregister("frame_df")
    return con


def test_the_stability_wording_with_few_trips_or_few_resamples():
    from pipeline.report.calibration import _a2_bootstrap_section

    def rows(n_trips, n_replicates):
        return pd.DataFrame([{"scope": "vehicle_type", "scope_id": "diesel", "source": "grid",
                              "a2_min": 1e-8, "a2_max": 1e-8, "n_chosen": n_replicates,
                              "share": 1.0, "n_replicates": n_replicates,
                              "n_trips": n_trips, "fit_choice": True}])

    one = " ".join(_a2_bootstrap_section(_report_con({"fuel_model_a2_bootstrap": rows(1, 200)})))
    assert "too few calibration trips to judge it" in one and "diesel (1 calibration trip)" in one
    assert "100.0 %" not in one
    few = " ".join(_a2_bootstrap_section(_report_con({"fuel_model_a2_bootstrap": rows(8, 2)})))
    assert "in 100.0 %" in few and "rule of three" not in few


def test_a_significant_comparison_whose_pooled_rmse_is_lower_says_so():
    # one long trip where convex is better, many short ones where it is worse: the test
    # (mean per-trip difference) and the pooled RMSE point different ways
    from pipeline.report.calibration import _comparison_section

    row = {"scope": "vehicle_type", "scope_id": "diesel", "split": "validation",
           "model": "convex", "versus": "linear", "n": 9000, "n_trips": 12,
           "rmse_mls": 1.60, "rmse_versus_mls": 1.70, "mse_difference": 0.05, "se": 0.01,
           "ci_low": 0.03, "ci_high": 0.07, "t": 5.0, "df": 11, "p": 0.0004,
           "p_holm": 0.0004, "cohens_dz": 1.4, "note": None}
    trips = pd.DataFrame({"scope": "vehicle_type", "scope_id": "diesel", "model": "convex",
                          "split": "validation", "trip_id": [f"t{i}" for i in range(12)]})
    text = " ".join(_comparison_section(_report_con({
        "fuel_model_comparison": pd.DataFrame([row]), "fuel_model_trip_metrics": trips})))
    assert ("diesel against linear (mean ΔMSE 0.050 (mL/s)², though the pooled RMSE is not "
            "higher)") in text
    assert "% higher" not in text
