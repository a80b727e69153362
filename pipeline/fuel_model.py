"""VT-CPFM fuel model (study.md equation 8): evaluation and fits from sufficient statistics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PUBLISHED_COEFFICIENTS = {
    # study.md section 2: (a0 L/s, a1 L/(s kW), a2 L/(s kW^2))
    "diesel": (1.66e-03, 8.68e-05, 1.00e-08),
    "hybrid": (1.00e-03, 5.18e-05, 1.00e-08),
}


@dataclass(frozen=True)
class QuadraticFuelModel:
    """FC = a0 + a1*P + a2*P^2 for P >= 0 and a0 for P < 0 (L/s, P in kW)."""

    a0: float
    a1: float
    a2: float

    def fuel_rate_lps(self, power_kw):
        """Fuel rate in L/s for power in kW (equation 8)."""
        return vt_cpfm_fuel_rate_lps(power_kw, self.a0, self.a1, self.a2)


def vt_cpfm_fuel_rate_lps(power_kw, a0: float, a1: float, a2: float):
    """Equation (8): fuel rate (L/s) from engine power (kW).

    Parameters
    ----------
    power_kw : float or array
        Engine power P(t), kW.
    a0, a1, a2 : float
        Coefficients in L/s, L/(s kW) and L/(s kW^2).

    Returns
    -------
    Fuel rate, L/s: a0 + a1 P + a2 P^2 where P >= 0, else a0.
    """
    p = np.maximum(np.asarray(power_kw, dtype=float), 0.0)
    return _vt_cpfm_of_positive_power(p, a0, a1, a2)


def _vt_cpfm_of_positive_power(p_pos, a0, a1, a2):
    """a0 + a1 P + a2 P^2 for P >= 0; arithmetic only, so it also renders as SQL."""
    return a0 + a1 * p_pos + a2 * p_pos * p_pos


def vt_cpfm_macro_sql() -> str:
    """DuckDB macro ``vt_cpfm_fuel_rate_lps(power_kw, a0, a1, a2)``: equation (8) rendered
    from :func:`vt_cpfm_fuel_rate_lps`'s own arithmetic (L/s, P in kW)."""
    from pipeline.physics import SqlExpr

    body = _vt_cpfm_of_positive_power(SqlExpr("greatest(power_kw, 0.0)"), SqlExpr("a0"),
                                      SqlExpr("a1"), SqlExpr("a2"))
    return f"CREATE OR REPLACE MACRO vt_cpfm_fuel_rate_lps(power_kw, a0, a1, a2) AS {body.sql}"


# --------------------------------------------------------------------------------------
# Sufficient statistics: means and centred co-moments per group, combined exactly.
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Moments:
    """Count, means and centred co-moments of variables (features..., response).

    ``comoment[j, k] = sum_i (v_ij - mean_j) (v_ik - mean_k)``. The response is the last
    variable. Combining groups with :func:`combine_moments` is exact (Chan et al.), so
    per-group statistics from one pass can be pooled into any coarser scope.
    """

    n: int
    mean: np.ndarray
    comoment: np.ndarray

    @property
    def n_features(self) -> int:
        return len(self.mean) - 1


def combine_moments(parts: list[Moments]) -> Moments:
    """Pool moments of disjoint groups (pairwise update of Chan, Golub and LeVeque).

    Raises
    ------
    ValueError
        No parts, or parts with different variables.
    """
    parts = [p for p in parts if p.n > 0]
    if not parts:
        raise ValueError("no non-empty groups to combine")
    n, mean, com = parts[0].n, parts[0].mean.copy(), parts[0].comoment.copy()
    for p in parts[1:]:
        if p.mean.shape != mean.shape:
            raise ValueError("cannot combine moments of different variables")
        total = n + p.n
        delta = p.mean - mean
        mean = mean + delta * (p.n / total)
        com = com + p.comoment + np.outer(delta, delta) * (n * p.n / total)
        n = total
    return Moments(n=n, mean=mean, comoment=com)


def pool_moments(n: np.ndarray, mean: np.ndarray, comoment: np.ndarray) -> Moments:
    """Moments of the union of k disjoint groups at once (vectorised; the same pooling as
    :func:`combine_moments`, up to rounding): N = sum n_i, mean = sum n_i m_i / N,
    C = sum C_i + sum n_i (m_i - mean)(m_i - mean)^T.

    Parameters
    ----------
    n : (k,) counts (each > 0); mean : (k, p) means; comoment : (k, p, p) co-moments.
    """
    n = np.asarray(n, dtype=float)
    total = float(n.sum())
    pooled_mean = (n[:, None] * mean).sum(axis=0) / total
    delta = mean - pooled_mean
    com = comoment.sum(axis=0) + np.einsum("k,ki,kj->ij", n, delta, delta)
    return Moments(n=int(total), mean=pooled_mean, comoment=com)


def grouped_moment_arrays(group: np.ndarray, columns: list[np.ndarray]
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Count, means and centred co-moments of ``columns`` per value of ``group`` (small
    non-negative integers; two passes: means, then sums of centred products), as arrays:
    (group values present, counts (k,), means (k, p), co-moments (k, p, p)); compact to
    send between processes when groups are many (see :class:`Moments` for one group)."""
    p = len(columns)
    if len(group) == 0:
        return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, p)),
                np.zeros((0, p, p)))
    count = np.bincount(group)
    keys = np.flatnonzero(count)
    dense = np.full(len(count), -1, dtype=np.int64)
    dense[keys] = np.arange(len(keys))
    inv = dense[group]
    n = count[keys]
    means = [np.bincount(inv, weights=c) / n for c in columns]
    centred = [c - m[inv] for c, m in zip(columns, means, strict=True)]
    k = len(columns)
    com = np.zeros((len(keys), k, k))
    for a in range(k):
        for b in range(a, k):
            com[:, a, b] = com[:, b, a] = np.bincount(inv, weights=centred[a] * centred[b],
                                                      minlength=len(keys))
    return keys, n, np.stack(means, axis=1), com


@dataclass(frozen=True)
class LinearFit:
    """Least-squares coefficients on the features the moments were taken of."""

    intercept: float
    slopes: np.ndarray
    sse: float
    n: int


MAX_CONDITION = 1e12
"""Largest condition number of the features' correlation matrix :func:`ols_from_moments`
solves (about 4 of 16 digits left; NIST Longley's is about 1.2e4 after the scaling, a
VT-CPFM fit's 10 to 1e3)."""


def ols_from_moments(m: Moments) -> LinearFit:
    """Ordinary least squares of the response on all features, from moments.

    Solves the centred normal equations after scaling them to a correlation matrix
    (unit diagonal), which keeps the solve well conditioned whatever the units.

    Raises
    ------
    ValueError
        Fewer observations than parameters, a constant feature, or features so nearly
        collinear (condition number of their correlation matrix above
        :data:`MAX_CONDITION`) that the coefficients are not identifiable; for the
        VT-CPFM this happens when max(P, 0) takes only two distinct values, making z^2 a
        linear function of z.
    """
    p = m.n_features
    corr, scale = _feature_correlation(m)
    slopes = np.linalg.solve(corr, m.comoment[:p, p] / scale) / scale
    intercept = m.mean[p] - slopes @ m.mean[:p]
    return LinearFit(intercept=float(intercept), slopes=slopes,
                     sse=sse_from_moments(m, float(intercept), slopes), n=m.n)


def _feature_correlation(m: Moments) -> tuple[np.ndarray, np.ndarray]:
    """The features' correlation matrix and their root sums of squares about the mean
    (``corr``, ``scale``: co-moments = corr * outer(scale, scale)), checked as
    :func:`ols_from_moments` documents (raises ValueError)."""
    p = m.n_features
    if m.n <= p:
        raise ValueError(f"{m.n} observations cannot fit {p + 1} parameters")
    scale = np.sqrt(np.diag(m.comoment[:p, :p]))
    if np.any(scale <= 0):
        raise ValueError("a feature is constant: its coefficient is not identifiable")
    corr = m.comoment[:p, :p] / np.outer(scale, scale)
    condition = np.linalg.cond(corr)
    if not condition <= MAX_CONDITION:
        raise ValueError(f"the features are collinear (condition number {condition:.1e}): "
                         "their coefficients are not identifiable")
    return corr, scale


def sse_from_moments(m: Moments, intercept: float, slopes: np.ndarray) -> float:
    """Sum of squared residuals of ``intercept + slopes . features`` from moments.

    Uses centred co-moments: SSE = w' C w + n (mean residual)^2 with w = (-slopes, 1).
    """
    s = np.asarray(slopes, dtype=float)
    w = np.empty(len(s) + 1)
    np.negative(s, out=w[:-1])
    w[-1] = 1.0
    spread = float(w @ m.comoment @ w)
    bias = float(m.mean[-1] - intercept - s @ m.mean[:-1])
    return max(spread, 0.0) + m.n * bias * bias


def polynomial_in_x(intercept: float, slopes: np.ndarray, shift: float, scale: float
                    ) -> np.ndarray:
    """Coefficients (c0, c1, ...) in x of a polynomial fitted in z = (x - shift) / scale."""
    coef_z = np.concatenate([[intercept], np.asarray(slopes, dtype=float)])
    out = np.zeros_like(coef_z)
    # sum_k b_k ((x - c)/s)^k expanded by the binomial theorem
    from math import comb
    for k, bk in enumerate(coef_z):
        for j in range(k + 1):
            out[j] += bk * comb(k, j) * (-shift) ** (k - j) / scale ** k
    return out


# --------------------------------------------------------------------------------------
# Coefficient uncertainty: ordinary (iid) and cluster-robust covariances of a least-squares
# fit, from its moments and per-cluster cross-products (no second pass over the rows).
# --------------------------------------------------------------------------------------

def inverse_cross_product(m: Moments) -> np.ndarray:
    """(X'X)^-1 for X = [1, features] of the rows ``m`` describes, (p+1, p+1).

    From the centred moments by the partitioned inverse: with C the features' co-moments
    and x their means, (X'X)^-1 = [[1/n + x' C^-1 x, -(C^-1 x)'], [-C^-1 x, C^-1]]; C^-1
    comes from the correlation-scaled matrix, as :func:`ols_from_moments` solves it.

    Raises
    ------
    ValueError
        As :func:`ols_from_moments` (too few rows, a constant feature, collinearity).
    """
    corr, scale = _feature_correlation(m)
    p = m.n_features
    inv_c = np.linalg.inv(corr) / np.outer(scale, scale)
    inv_c = (inv_c + inv_c.T) / 2.0
    g = inv_c @ m.mean[:p]
    out = np.empty((p + 1, p + 1))
    out[0, 0] = 1.0 / m.n + float(m.mean[:p] @ g)
    out[0, 1:] = out[1:, 0] = -g
    out[1:, 1:] = inv_c
    return out


def cluster_scores(cross: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Each cluster's score X_g'(r_g - X_g b) from its raw cross-products.

    Parameters
    ----------
    cross : (G, k+1, k+1) array
        Per cluster, the sum over its rows of w w' with w = (x_1, ..., x_k, r): the
        regressors (x_1 = 1 for an intercept) and the response.
    coef : (k,) array
        Coefficients b.

    Returns
    -------
    (G, k) array: the sum over the cluster's rows of x (r - x'b).
    """
    k = len(coef)
    return cross[:, :k, k] - np.einsum("gij,j->gi", cross[:, :k, :k], np.asarray(coef))


@dataclass(frozen=True)
class CoefficientCovariance:
    """Covariance matrices of least-squares coefficients (their units squared)."""

    iid: np.ndarray
    """s^2 (X'X)^-1 with s^2 = SSE / (n - k): rows independent, one error variance."""
    clustered: np.ndarray | None
    """Cluster-robust CR1 (Liang-Zeger sandwich with Stata's and statsmodels' small-sample
    factor G/(G-1) (n-1)/(n-k)); None with fewer than k + 1 clusters."""
    n: int
    n_clusters: int
    cr2: np.ndarray | None = None
    """Bias-reduced cluster-robust CR2 (:func:`cr2_covariance`); None where CR1 is, or
    where a cluster has leverage 1."""
    df_bm: np.ndarray | None = None
    """Bell-McCaffrey degrees of freedom per coefficient, for t intervals with CR2."""

    @property
    def df_clustered(self) -> int:
        """Degrees of freedom of the t reference for the clustered errors, G - 1."""
        return self.n_clusters - 1


def coefficient_covariance(bread: np.ndarray, sse: float, n: int, scores: np.ndarray,
                           cluster_xtx: np.ndarray | None = None) -> CoefficientCovariance:
    """Ordinary and cluster-robust covariances of k least-squares coefficients.

    Parameters
    ----------
    bread : (k, k) array, (X'X)^-1.
    sse : sum of squared residuals.
    n : rows fitted.
    scores : (G, k) array, each cluster's X_g' e_g (:func:`cluster_scores`).
    cluster_xtx : (G, k, k) array, each cluster's X_g'X_g; given, CR2 and its
        Bell-McCaffrey degrees of freedom are computed too (:func:`cr2_covariance`).

    Returns
    -------
    :class:`CoefficientCovariance`. The meat sum_g s_g s_g' is added exactly
    (``math.fsum``), so the clusters' order does not change a bit.
    """
    k = bread.shape[0]
    if n <= k:
        raise ValueError(f"{n} observations cannot fit {k} parameters")
    iid = bread * (max(sse, 0.0) / (n - k))
    g = len(scores)
    clustered = None
    if g > k:
        meat = np.array([[math.fsum(scores[:, i] * scores[:, j]) for j in range(k)]
                         for i in range(k)])
        factor = g / (g - 1.0) * (n - 1.0) / (n - k)
        clustered = factor * (bread @ meat @ bread)
        clustered = (clustered + clustered.T) / 2.0
    cr2 = df_bm = None
    if clustered is not None and cluster_xtx is not None:
        try:
            cr2, df_bm = cr2_covariance(bread, cluster_xtx, scores)
        except ValueError:  # a cluster with leverage 1: CR1 only
            cr2 = df_bm = None
    return CoefficientCovariance(iid=iid, clustered=clustered, n=int(n), n_clusters=g,
                                 cr2=cr2, df_bm=df_bm)


MAX_CLUSTER_LEVERAGE = 1.0 - 1e-6
"""A cluster whose leverage (largest eigenvalue of its block of the hat matrix) reaches
this (near) alone determines some combination of the coefficients: CR2 is undefined, or
rests on (1 - leverage)^(-1/2) factors the computed eigenvalues cannot give reliably."""


def cr2_covariance(bread: np.ndarray, cluster_xtx: np.ndarray, scores: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Bias-reduced cluster-robust covariance (CR2, Bell and McCaffrey 2002) and the
    Bell-McCaffrey degrees of freedom of each coefficient, from per-cluster X_g'X_g.

    CR2 replaces each cluster's residuals e_g by (I - H_gg)^(-1/2) e_g, H_gg its block of
    the hat matrix. With B = (X'X)^-1 = R^2 (R symmetric) and T_g = R X_g'X_g R
    (eigenvalues: the cluster's leverages), the adjusted score is
    R^-1 (I - T_g)^(-1/2) R s_g, so no n_g x n_g matrix is formed. The degrees of freedom
    of coefficient j are tr(O)^2 / tr(O^2) with O_gh = delta_gh c'L_g c - (K_g c)'(K_h c),
    c = R e_j, K_g = T_g (I - T_g)^(-1/2), L_g = T_g (I - T_g)^-1 (Satterthwaite under
    independent errors of one variance; Imbens and Kolesar 2016, Pustejovsky and Tipton
    2018), which with few or unequal clusters keeps t intervals near their level where
    CR1 with G - 1 df does not. Both traces are taken without cancellation: O_gg =
    c'T_g c, so tr(O) = c'c (the T_g add up to I), and tr(O^2) = sum_g (c'T_g c)^2 +
    sum_g (K_g c)' S_-g (K_g c) with S_-g the sum of (K_h c)(K_h c)' over h != g, from
    prefix and suffix sums (a difference of large terms lost every digit near leverage 1).

    Parameters
    ----------
    bread : (k, k) array, (X'X)^-1.
    cluster_xtx : (G, k, k) array, each cluster's X_g'X_g.
    scores : (G, k) array, each cluster's X_g' e_g.

    Returns
    -------
    (covariance (k, k), degrees of freedom (k,)). The covariance's sums over clusters
    are exact (``math.fsum``): the clusters' order does not change a bit of it. The
    degrees of freedom are order-free to rounding (about 1e-14).

    Raises
    ------
    ValueError
        A cluster with leverage 1 (:data:`MAX_CLUSTER_LEVERAGE`).
    """
    vals, vecs = np.linalg.eigh((bread + bread.T) / 2.0)
    root = (vecs * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
    t = root @ cluster_xtx @ root
    lev, w = np.linalg.eigh((t + np.swapaxes(t, 1, 2)) / 2.0)
    if lev.size and lev.max() >= MAX_CLUSTER_LEVERAGE:
        raise ValueError("a cluster has leverage 1: the CR2 adjustment is undefined")
    lev = np.clip(lev, 0.0, None)

    def spectral(f):
        return (w * f[:, None, :]) @ np.swapaxes(w, 1, 2)

    adjusted = (spectral(1.0 / np.sqrt(1.0 - lev)) @ (scores @ root)[:, :, None])[:, :, 0]
    k = bread.shape[0]
    meat = np.array([[math.fsum(adjusted[:, i] * adjusted[:, j]) for j in range(k)]
                     for i in range(k)])
    cov = root @ meat @ root
    big_k = spectral(lev / np.sqrt(1.0 - lev))
    df = np.empty(k)
    for j in range(k):
        c = root[:, j]
        kc = big_k @ c                                     # (G, k)
        diag = (t @ c) @ c                                 # O_gg = c'T_g c
        outer = kc[:, :, None] * kc[:, None, :]
        others = np.zeros_like(outer)                      # sum over h != g, by adding
        others[1:] = np.cumsum(outer[:-1], axis=0)         # those before g
        others[:-1] += np.cumsum(outer[:0:-1], axis=0)[::-1]  # and those after g
        cross = ((others @ kc[:, :, None])[:, :, 0] * kc).sum(axis=1)
        trace = float(c @ c)
        trace_sq = math.fsum(diag * diag) + math.fsum(cross)
        df[j] = trace * trace / trace_sq if trace_sq > 0 else math.nan
    return (cov + cov.T) / 2.0, df


def vt_cpfm_cross_products(n, sum_p, sum_p2, sum_p3, sum_p4, sum_y, sum_yp, sum_yp2, sum_yy,
                           power_scale_kw: float) -> np.ndarray:
    """Per cluster (trip), the raw cross-products of u = (1, z, z^2, y), (G, 4, 4).

    Parameters
    ----------
    n, sum_p ... sum_yy : (G,) arrays
        Rows and the sums of P+, P+^2, P+^3, P+^4 (P+ = max(P, 0) in kW), y (fuel rate,
        L/s), y P+, y P+^2 and y^2 over each cluster's rows.
    power_scale_kw : z = P+ / power_scale_kw, as the fits use.
    """
    s = float(power_scale_kw)
    z = [np.asarray(n, dtype=float), np.asarray(sum_p) / s, np.asarray(sum_p2) / s ** 2,
         np.asarray(sum_p3) / s ** 3, np.asarray(sum_p4) / s ** 4]
    yz = [np.asarray(sum_y, dtype=float), np.asarray(sum_yp) / s, np.asarray(sum_yp2) / s ** 2]
    out = np.empty((len(z[0]), 4, 4))
    for i in range(3):
        for j in range(3):
            out[:, i, j] = z[i + j]
        out[:, i, 3] = out[:, 3, i] = yz[i]
    out[:, 3, 3] = np.asarray(sum_yy, dtype=float)
    return out


def moments_from_cross_products(cross: np.ndarray) -> Moments:
    """Moments of (v_1, ..., v_p) from the raw cross-products of (1, v_1, ..., v_p), a
    (p+1, p+1) array of sums (its [0, 0] the count): mean = sums / n, co-moments =
    sum v v' - n mean mean'. Loses the digits the centring would keep when a variable's
    mean dwarfs its spread (not so for z and fuel rates)."""
    n = float(cross[0, 0])
    mean = cross[0, 1:] / n
    com = cross[1:, 1:] - n * np.outer(mean, mean)
    com = (com + com.T) / 2.0
    # a constant variable's sum of squares may come out a rounding error below 0
    np.fill_diagonal(com, np.maximum(np.diag(com), 0.0))
    return Moments(n=int(round(n)), mean=mean, comoment=com)


def vt_cpfm_covariance(calibration: Moments, trip_cross: np.ndarray, model: QuadraticFuelModel,
                       a2_fixed: bool, power_scale_kw: float, with_cr2: bool = True
                       ) -> CoefficientCovariance:
    """Covariances of a fitted VT-CPFM model's estimated coefficients, in the model's units.

    Parameters
    ----------
    calibration : moments of (z, z^2, y) over the calibration rows the model was fitted on.
    trip_cross : (G, 4, 4) raw cross-products of (1, z, z^2, y) per calibration trip of the
        same rows (:func:`vt_cpfm_cross_products`); the trips are the clusters.
    model : the fitted coefficients.
    a2_fixed : True for a model whose a2 was fixed before fitting (convex: by the sweep;
        linear: 0). Its covariance is that of (a0, a1) conditional on a2, valid while
        neither a0 nor a1 sits at its bound 0; otherwise (a0, a1, a2) are all estimated.
    power_scale_kw : the fits' z = P+ / power_scale_kw.
    with_cr2 : compute CR2 and its degrees of freedom too.

    Returns
    -------
    :class:`CoefficientCovariance` of (a0, a1) or (a0, a1, a2): L/s, L/(s kW), L/(s kW^2).
    """
    s = float(power_scale_kw)
    if a2_fixed:
        a2_z = model.a2 * s * s
        moments = _moments_without_quadratic(calibration, a2_z)
        transform = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                              [0.0, 0.0, -a2_z, 1.0]])
        coef_z = np.array([model.a0, model.a1 * s])
        units = np.array([1.0, 1.0 / s])
    else:
        moments = calibration
        transform = np.eye(4)
        coef_z = np.array([model.a0, model.a1 * s, model.a2 * s * s])
        units = np.array([1.0, 1.0 / s, 1.0 / s ** 2])
    cross = transform @ trip_cross @ transform.T
    sse = sse_from_moments(moments, float(coef_z[0]), coef_z[1:])
    k = len(coef_z)
    cov = coefficient_covariance(inverse_cross_product(moments), sse, moments.n,
                                 cluster_scores(cross, coef_z),
                                 cross[:, :k, :k] if with_cr2 else None)
    d = np.outer(units, units)
    return CoefficientCovariance(iid=cov.iid * d,
                                 clustered=None if cov.clustered is None else cov.clustered * d,
                                 n=cov.n, n_clusters=cov.n_clusters,
                                 cr2=None if cov.cr2 is None else cov.cr2 * d,
                                 df_bm=cov.df_bm)


# --------------------------------------------------------------------------------------
# VT-CPFM fits. Features are z = max(P, 0) / scale and z^2; response y = fuel rate (L/s).
# Fitting over all rows with max(P, 0) is exactly the least-squares fit of equation (8),
# whose prediction for P < 0 is a0.
# --------------------------------------------------------------------------------------

def unconstrained_fit(m: Moments, power_scale_kw: float) -> QuadraticFuelModel:
    """Least-squares (a0, a1, a2) of equation (8); a2 may come out negative (concave)."""
    fit = ols_from_moments(m)
    a0, a1, a2 = polynomial_in_x(fit.intercept, fit.slopes, 0.0, power_scale_kw)
    return QuadraticFuelModel(float(a0), float(a1), float(a2))


def linear_fit(m: Moments, power_scale_kw: float) -> QuadraticFuelModel:
    """Least-squares (a0, a1) with a2 = 0 and a0, a1 >= 0."""
    return fixed_a2_fit(m, 0.0, power_scale_kw)


def _moments_without_quadratic(m: Moments, a2_z: float) -> Moments:
    """Moments of (z, y - a2_z z^2) from moments of (z, z^2, y)."""
    t = np.array([[1.0, 0.0, 0.0], [0.0, -a2_z, 1.0]])
    return Moments(n=m.n, mean=t @ m.mean, comoment=t @ m.comoment @ t.T)


def fixed_a2_fit(m: Moments, a2: float, power_scale_kw: float) -> QuadraticFuelModel:
    """Best (a0, a1) with a0 >= 0 and a1 >= 0 for a fixed a2 (non-negative least squares).

    Enumerates the active sets of the two bound constraints (closed form for each) and
    keeps the feasible candidate with the least SSE, which is the exact NNLS solution.
    """
    a2_z = a2 * power_scale_kw ** 2
    r = _moments_without_quadratic(m, a2_z)
    z_mean, y_mean = r.mean
    szz, szy = r.comoment[0, 0], r.comoment[0, 1]
    candidates = []
    if szz > 0:
        b1 = szy / szz
        candidates.append((y_mean - b1 * z_mean, b1))
        through_origin = (szy + r.n * z_mean * y_mean) / (szz + r.n * z_mean * z_mean)
        candidates.append((0.0, max(through_origin, 0.0)))
    candidates.append((max(y_mean, 0.0), 0.0))
    candidates.append((0.0, 0.0))
    best = None
    for b0, b1 in candidates:
        if b0 < 0 or b1 < 0:
            continue
        sse = sse_from_moments(r, b0, np.array([b1]))
        if best is None or sse < best[0] - 1e-300:
            best = (sse, b0, b1)
    _, b0, b1 = best
    return QuadraticFuelModel(float(b0), float(b1 / power_scale_kw), float(a2))


def model_sse(m: Moments, model: QuadraticFuelModel, power_scale_kw: float) -> float:
    """SSE of a VT-CPFM model on the rows the moments describe (L/s)^2."""
    slopes = np.array([model.a1 * power_scale_kw, model.a2 * power_scale_kw ** 2])
    return sse_from_moments(m, model.a0, slopes)


def r2_from_sse(m: Moments, sse: float) -> float:
    """Coefficient of determination 1 - SSE/SST (SST about the response mean)."""
    sst = m.comoment[-1, -1]
    return float("nan") if sst <= 0 else 1.0 - sse / sst


@dataclass(frozen=True)
class SweepPoint:
    """One a2 of the convex sweep with its refitted a0, a1 and errors."""

    a2: float
    model: QuadraticFuelModel
    calibration_rmse_lps: float
    calibration_r2: float
    validation_rmse_lps: float
    validation_r2: float
    chosen: bool
    source: str = "grid"
    """``grid`` (an order of magnitude of ``a2_grid``) or ``least_squares`` (the
    unconstrained fit's a2, swept too when it is convex)."""


def convex_sweep(calibration: Moments, validation: Moments | None, a2_grid: tuple[float, ...],
                 power_scale_kw: float, rmse_tolerance: float,
                 least_squares_a2: float | None = None) -> list[SweepPoint]:
    """Sweep a2 over ``a2_grid`` (and the least-squares a2 when it is convex), refit
    a0, a1 >= 0 for each, and choose one a2.

    Rule (documented in the README): among the swept values, choose the LARGEST a2 (the
    most convex model) whose calibration RMSE is within ``rmse_tolerance`` (a fraction)
    of the smallest calibration RMSE of the sweep. The validation trips play no part in
    the choice, so validation metrics of the chosen model stay out-of-sample.

    Parameters
    ----------
    least_squares_a2 : the unconstrained fit's a2, L/(s kW^2). When it is positive the
        data themselves are convex and that a2 is a candidate too: the orders of
        magnitude alone could miss it by up to a factor of ten (for example 3e-7 between
        1e-7 and 1e-6) and cost far more accuracy than the tolerance allows.
    """
    candidates = {float(a2): "grid" for a2 in a2_grid}
    if (least_squares_a2 is not None and np.isfinite(least_squares_a2)
            and least_squares_a2 > 0 and float(least_squares_a2) not in candidates):
        candidates[float(least_squares_a2)] = "least_squares"
    rows = []
    for a2 in sorted(candidates):
        model = fixed_a2_fit(calibration, a2, power_scale_kw)
        sse_c = model_sse(calibration, model, power_scale_kw)
        if validation is not None and validation.n > 0:
            sse_v = model_sse(validation, model, power_scale_kw)
            v_rmse, v_r2 = np.sqrt(sse_v / validation.n), r2_from_sse(validation, sse_v)
        else:
            v_rmse = v_r2 = float("nan")
        rows.append((a2, model, np.sqrt(sse_c / calibration.n), r2_from_sse(calibration, sse_c),
                     v_rmse, v_r2))
    best = min(r[2] for r in rows)
    chosen_a2 = max(r[0] for r in rows if r[2] <= best * (1.0 + rmse_tolerance))
    return [SweepPoint(a2, model, float(rc), float(r2c), float(rv), float(r2v), a2 == chosen_a2,
                       candidates[a2])
            for a2, model, rc, r2c, rv, r2v in rows]


# --------------------------------------------------------------------------------------
# MOVES-style operating-mode bins (baseline model): mean fuel rate per bin.
# --------------------------------------------------------------------------------------

MPH_TO_KMH = 1.609344
OPMODE_BRAKING_MPS2 = -2.0 * MPH_TO_KMH / 3.6
"""Braking: deceleration of 2 mph/s or more (MOVES operating mode 0)."""
OPMODE_IDLE_KMH = 1.0 * MPH_TO_KMH
"""Idle: speed below 1 mph (operating mode 1)."""
IDLE_OPMODE = 1
"""The idle operating mode (below :data:`OPMODE_IDLE_KMH`, not braking): its mean fuel rate
in ``fuel_model_opmode`` is a type's measured idle rate."""
OPMODE_SPEED_BANDS = (
    # (upper speed km/h, [(upper STP kW/t, opmode), ...]) as in MOVES (bands 1-25, 25-50, 50+ mph)
    (25 * MPH_TO_KMH, [(0, 11), (3, 12), (6, 13), (9, 14), (12, 15), (None, 16)]),
    (50 * MPH_TO_KMH, [(0, 21), (3, 22), (6, 23), (9, 24), (12, 25), (18, 27), (24, 28),
                       (30, 29), (None, 30)]),
    (None, [(6, 33), (12, 35), (18, 37), (24, 38), (30, 39), (None, 40)]),
)


def opmode_macro_sql() -> str:
    """DuckDB macro ``moves_opmode(speed_kmh, accel_mps2, stp_kw_per_t)`` from the bin table.

    STP here is engine power per tonne of the bus's mass (kW/t).
    """
    bands = []
    for upper_speed, bins in OPMODE_SPEED_BANDS:
        inner = " ".join(f"WHEN stp_kw_per_t < {hi} THEN {mode}" for hi, mode in bins
                         if hi is not None)
        inner = f"CASE {inner} ELSE {bins[-1][1]} END"
        cond = f"WHEN speed_kmh < {upper_speed!r}" if upper_speed else "ELSE"
        bands.append(f"{cond} THEN {inner}" if upper_speed else f"ELSE {inner}")
    return ("CREATE OR REPLACE MACRO moves_opmode(speed_kmh, accel_mps2, stp_kw_per_t) AS "
            f"CASE WHEN accel_mps2 <= {OPMODE_BRAKING_MPS2!r} THEN 0 "
            f"WHEN speed_kmh < {OPMODE_IDLE_KMH!r} THEN 1 " + " ".join(bands) + " END")


def opmode_codes(speed_kmh, accel_mps2, stp_kw_per_t) -> np.ndarray:
    """Operating-mode bin per sample from the same bin table as :func:`opmode_macro_sql`.

    Parameters
    ----------
    speed_kmh : array, km/h.
    accel_mps2 : array, m/s^2.
    stp_kw_per_t : array, engine power per tonne of the bus's mass, kW/t.

    Returns
    -------
    int16 array of MOVES-style operating modes (0 braking, 1 idle, 11-40 by speed band and
    power bin).
    """
    v = np.asarray(speed_kmh, dtype=float)
    a = np.asarray(accel_mps2, dtype=float)
    stp = np.asarray(stp_kw_per_t, dtype=float)
    out = np.zeros(v.shape, dtype=np.int16)
    assigned = np.zeros(v.shape, dtype=bool)

    def assign(mask, code):
        new = mask & ~assigned
        out[new] = code
        assigned[:] |= new

    assign(a <= OPMODE_BRAKING_MPS2, 0)
    assign(v < OPMODE_IDLE_KMH, 1)
    for upper_speed, bins in OPMODE_SPEED_BANDS:
        band = np.ones(v.shape, dtype=bool) if upper_speed is None else v < upper_speed
        for hi, code in bins:
            assign(band & (np.ones(v.shape, dtype=bool) if hi is None else stp < hi), code)
    return out
