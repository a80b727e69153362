"""The regression core against NIST StRD certified values, through the calibration's own
path: per-group moments of each stored batch (``fuel_model.grouped_moment_arrays``, as
``fit_pass.batch_fit_moments`` takes them), each group's parts pooled in key order
(``fit_pass._pool_in_key_order``, as ``fit_moment_groups`` pools a group's components),
the groups combined (``combine_moments``, as ``calibration.fit_scopes`` does) and solved
(``ols_from_moments``)."""

import numpy as np
import pytest

from pipeline.fit_pass import _pool_in_key_order
from pipeline.fuel_model import (
    Moments,
    combine_moments,
    grouped_moment_arrays,
    ols_from_moments,
    polynomial_in_x,
    r2_from_sse,
)
from tests.nist_regression import read_regression_dataset


def _pooled_moments(features: list[np.ndarray], y: np.ndarray, chunks: int) -> Moments:
    """Moments of (features, y) as the calibration pools them: rows cut into ``chunks``
    consecutive batches, each batch's rows in two groups (like its bus/split/opmode
    groups), each group's batch parts pooled in key order, the groups combined."""
    n = len(y)
    parts: dict[int, list[tuple]] = {}
    for chunk, rows in enumerate(np.array_split(np.arange(n), chunks)):
        group = (rows % 2).astype(np.int64)
        keys, counts, means, coms = grouped_moment_arrays(
            group, [f[rows] for f in features] + [y[rows]])
        for i, key in enumerate(keys):
            parts.setdefault(int(key), []).append((f"c{chunk:03d}", counts[i], means[i],
                                                   coms[i]))
    return combine_moments([_pool_in_key_order(v) for _, v in sorted(parts.items())])


def _fit_polynomial(x, y, degree: int, shift: float, scale: float, chunks: int = 1):
    """Polynomial coefficients in x fitted in z = (x - shift) / scale, as the calibration
    fits z = P+ / power_scale_kw and z^2."""
    z = (x - shift) / scale
    m = _pooled_moments([z] if degree == 1 else [z, z * z], y, chunks)
    fit = ols_from_moments(m)
    return polynomial_in_x(fit.intercept, fit.slopes, shift, scale), fit, m


def _residual_pass_sse(x, y, coef) -> float:
    """Sum of squared residuals from a second pass over the rows, term by term as
    ``fit_pass.trip_error_sums`` forms them (y - (c2 x^2 + c0) - c1 x)."""
    e = y - (coef[2] * x * x + coef[0]) - coef[1] * x if len(coef) == 3 else \
        y - coef[0] - coef[1] * x
    return float(np.sum(e * e))


def _sig_digits(estimate: float, certified: float) -> float:
    if estimate == certified:
        return 16.0
    return -np.log10(abs(estimate - certified) / abs(certified))


@pytest.mark.parametrize("chunks", [1, 3])
def test_pontius_certified(chunks):
    # NIST StRD Pontius (quadratic, observed data): certified B0, B1, B2, residual SD, R^2
    ds = read_regression_dataset("Pontius")
    x, y, cert = ds["x"], ds["y"], ds["certified"]
    coef, fit, m = _fit_polynomial(x, y, 2, shift=0.0, scale=1e6, chunks=chunks)
    for k, name in enumerate(["B0", "B1", "B2"]):
        assert _sig_digits(coef[k], cert[name]) >= 9, (name, coef[k], cert[name])
    # residuals from a second pass over the rows, as the metrics pass computes them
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
    coef, fit, m = _fit_polynomial(x, y, 1, shift=0.0, scale=1.0, chunks=chunks)
    assert _sig_digits(coef[0], cert["B0"]) >= 9
    assert _sig_digits(coef[1], cert["B1"]) >= 9
    assert _sig_digits(np.sqrt(fit.sse / (fit.n - 2)), cert["residual_sd"]) >= 9
    assert _sig_digits(r2_from_sse(m, fit.sse), cert["r2"]) >= 9


@pytest.mark.parametrize("chunks", [1, 5])
def test_longley_certified(chunks):
    # NIST StRD Longley (6 predictors, higher difficulty: condition number about 5e9 on
    # the raw columns): certified B0..B6, residual SD, R^2
    ds = read_regression_dataset("Longley")
    X, y, cert = ds["X"], ds["y"], ds["certified"]
    m = _pooled_moments(list(X.T), y, chunks)
    fit = ols_from_moments(m)
    coef = np.concatenate([[fit.intercept], fit.slopes])
    for k in range(7):
        assert _sig_digits(coef[k], cert[f"B{k}"]) >= 9, (k, coef[k], cert[f"B{k}"])
    e = y - coef[0] - X @ coef[1:]
    sse = float(e @ e)
    assert _sig_digits(np.sqrt(sse / (len(y) - 7)), cert["residual_sd"]) >= 9
    assert _sig_digits(r2_from_sse(m, sse), cert["r2"]) >= 9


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


def test_pool_moments_matches_the_pairwise_pooling_and_the_whole():
    # the vectorised pooling (N, weighted mean, sum C_i + sum n_i d_i d_i^T) must equal
    # the moments of the concatenated data, as the pairwise Chan update does
    from pipeline.fuel_model import pool_moments

    rng = np.random.default_rng(2)
    data = rng.normal(size=(300, 2)) * [40.0, 0.001] + [35.0, 0.004]
    cuts = [0, 11, 12, 90, 200, 300]
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        block = data[a:b]
        mean = block.mean(axis=0)
        c = block - mean
        parts.append(Moments(n=len(block), mean=mean, comoment=c.T @ c))
    pooled = pool_moments(np.array([p.n for p in parts]), np.stack([p.mean for p in parts]),
                          np.stack([p.comoment for p in parts]))
    whole_c = data - data.mean(axis=0)
    assert pooled.n == 300
    np.testing.assert_allclose(pooled.mean, data.mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(pooled.comoment, whole_c.T @ whole_c, rtol=1e-12)
    pairwise = combine_moments(parts)
    np.testing.assert_allclose(pooled.comoment, pairwise.comoment, rtol=1e-12)
