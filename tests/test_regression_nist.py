"""The regression core (moments in DuckDB, solve in NumPy) against NIST StRD certified values."""

import duckdb
import numpy as np
import pytest

from pipeline.fuel_model import (
    Moments,
    combine_moments,
    moments_from_row,
    moments_select_sql,
    ols_from_moments,
    polynomial_in_x,
    r2_from_sse,
)
from tests.nist_regression import read_regression_dataset


def _fit_in_duckdb(x, y, degree: int, shift: float, scale: float, chunks: int = 1):
    """Fit a polynomial through the same path the calibration uses: DuckDB aggregates."""
    con = duckdb.connect()
    con.execute("CREATE TABLE d (x DOUBLE, y DOUBLE, g INTEGER)")
    groups = np.arange(len(x)) % chunks
    con.executemany("INSERT INTO d VALUES (?, ?, ?)",
                    [(float(a), float(b), int(c)) for a, b, c in zip(x, y, groups, strict=True)])
    z = f"((x - {shift!r}) / {scale!r})"
    feats = [z] if degree == 1 else [z, f"({z} * {z})"]
    cur = con.execute(f"SELECT g, {moments_select_sql(feats, 'y')} FROM d GROUP BY g ORDER BY g")
    names = [c[0] for c in cur.description]
    parts = [moments_from_row(dict(zip(names, r, strict=True)), degree + 1) for r in cur.fetchall()]
    m = combine_moments(parts)
    fit = ols_from_moments(m)
    return polynomial_in_x(fit.intercept, fit.slopes, shift, scale), fit, m


def _residual_pass_sse(x, y, coef) -> float:
    con = duckdb.connect()
    con.execute("CREATE TABLE d AS SELECT * FROM (SELECT unnest(?) AS x, unnest(?) AS y)",
                [list(map(float, x)), list(map(float, y))])
    terms = " + ".join(f"{float(c)!r} * pow(x, {k})" for k, c in enumerate(coef))
    return float(con.execute(f"SELECT sum(pow(y - ({terms}), 2)) FROM d").fetchone()[0])


def _sig_digits(estimate: float, certified: float) -> float:
    if estimate == certified:
        return 16.0
    return -np.log10(abs(estimate - certified) / abs(certified))


@pytest.mark.parametrize("chunks", [1, 3])
def test_pontius_certified(chunks):
    # NIST StRD Pontius (quadratic, observed data): certified B0, B1, B2, residual SD, R^2
    ds = read_regression_dataset("Pontius")
    x, y, cert = ds["x"], ds["y"], ds["certified"]
    coef, fit, m = _fit_in_duckdb(x, y, 2, shift=0.0, scale=1e6, chunks=chunks)
    for k, name in enumerate(["B0", "B1", "B2"]):
        assert _sig_digits(coef[k], cert[name]) >= 9, (name, coef[k], cert[name])
    # residuals from a second pass over the rows, as the metrics mart computes them
    sse = _residual_pass_sse(x, y, coef)
    assert _sig_digits(np.sqrt(sse / (len(x) - 3)), cert["residual_sd"]) >= 9
    assert _sig_digits(r2_from_sse(m, sse), cert["r2"]) >= 9
    # the SSE identity on moments alone loses digits as R^2 -> 1 (here 1 - R^2 = 1e-7)
    assert _sig_digits(np.sqrt(fit.sse / (fit.n - 3)), cert["residual_sd"]) >= 6


@pytest.mark.parametrize("chunks", [1, 4])
def test_norris_certified(chunks):
    # NIST StRD Norris (linear): certified B0, B1, residual SD, R^2
    ds = read_regression_dataset("Norris")
    x, y, cert = ds["x"], ds["y"], ds["certified"]
    coef, fit, m = _fit_in_duckdb(x, y, 1, shift=0.0, scale=1.0, chunks=chunks)
    assert _sig_digits(coef[0], cert["B0"]) >= 9
    assert _sig_digits(coef[1], cert["B1"]) >= 9
    assert _sig_digits(np.sqrt(fit.sse / (fit.n - 2)), cert["residual_sd"]) >= 9
    assert _sig_digits(r2_from_sse(m, fit.sse), cert["r2"]) >= 9


def test_combine_moments_matches_single_group():
    # Chan et al. pooling must equal the moments of the concatenated data (hand check)
    rng = np.random.default_rng(1)
    data = rng.normal(size=(50, 2)) * [3.0, 0.5] + [100.0, -2.0]

    def moments(block):
        mean = block.mean(axis=0)
        c = block - mean
        return Moments(n=len(block), mean=mean, comoment=c.T @ c)

    pooled = combine_moments([moments(data[:7]), moments(data[7:30]), moments(data[30:])])
    whole = moments(data)
    np.testing.assert_allclose(pooled.mean, whole.mean, rtol=1e-14)
    np.testing.assert_allclose(pooled.comoment, whole.comoment, rtol=1e-12)
