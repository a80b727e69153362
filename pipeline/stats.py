"""Statistics of the driving-simulator study (study.md section 5), SPSS conventions; the
calibration's comparison of fuel models uses the paired t-test and Holm too.

Pure functions over NumPy arrays and pandas objects: no I/O, no printing, inputs are
never modified. Invalid input raises :class:`ValueError`. Results are frozen
dataclasses whose field names say what they hold.

Conventions
-----------
* Groups are analysed in sorted label order (category order for a pandas
  ``Categorical``); pairwise comparisons are every pair ``i < j`` in that order and
  a mean difference is always ``mean_i - mean_j`` (SPSS "I - J").
* Standard deviations use ``ddof=1``.
* Sums of squares are computed from centred data in two passes (with the
  Chan-Golub-LeVeque correction term) after subtracting a common shift, so data
  with many constant leading digits (NIST StRD ``AtmWtAg``) keep their precision.
* The t-test, ANOVA, Welch ANOVA, Tukey HSD and Games-Howell each have a
  summary-statistics twin (``*_from_summary``, from N / mean / SD alone, used to
  reproduce published tables); both call the same private core, so each formula is
  written once.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache
from itertools import combinations

import numpy as np
import pandas as pd
from scipy import special
from scipy import stats as sps

__all__ = [
    "GroupSummary",
    "LeveneResult",
    "MeanDifferenceTest",
    "TwoSampleTTestResult",
    "AnovaResult",
    "WelchAnovaResult",
    "PairwiseComparison",
    "PairedTTestResult",
    "FixedEffect",
    "MixedModelResult",
    "RankTestResult",
    "describe_groups",
    "levene_test",
    "independent_ttest",
    "ttest_from_summary",
    "one_way_anova",
    "anova_from_summary",
    "welch_anova",
    "welch_anova_from_summary",
    "tukey_hsd",
    "tukey_from_summary",
    "studentized_range_p",
    "games_howell",
    "games_howell_from_summary",
    "paired_ttest",
    "holm_adjust",
    "ttest_power",
    "paired_ttest_power",
    "anova_power",
    "ttest_sensitivity",
    "paired_ttest_sensitivity",
    "anova_sensitivity",
    "mann_whitney_u",
    "brunner_munzel",
    "kruskal_wallis",
    "wilcoxon_signed_rank",
    "friedman_test",
    "mixed_model_random_intercept",
    "FractionalLogitEffect",
    "FractionalLogitResult",
    "fractional_logit",
    "format_p_apa",
    "strip_leading_zero",
    "apa_t",
    "apa_f",
    "apa_chi2",
    "frequency_table",
    "results_frame",
]


# ---------------------------------------------------------------------------
# Result types
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class GroupSummary:
    """Descriptive statistics of one group.

    Attributes
    ----------
    label : Hashable
        Group label.
    n : int
        Number of observations.
    mean : float
        Arithmetic mean.
    sd : float
        Standard deviation, ``ddof=1`` (NaN when ``n == 1``).
    se : float
        Standard error of the mean, ``sd / sqrt(n)``.
    """

    label: Hashable
    n: int
    mean: float
    sd: float
    se: float


@dataclass(frozen=True)
class LeveneResult:
    """Levene's test of equal variances, based on the mean (SPSS "Based on Mean").

    Attributes
    ----------
    f : float
        Levene statistic (an F statistic).
    df1, df2 : int
        Numerator ``k - 1`` and denominator ``N - k`` degrees of freedom.
    p : float
        Upper-tail p-value of ``f`` on ``F(df1, df2)``.
    """

    f: float
    df1: int
    df2: int
    p: float


@dataclass(frozen=True)
class MeanDifferenceTest:
    """One row of the SPSS independent-samples test table.

    Attributes
    ----------
    t : float
        t statistic, ``mean_diff / se_diff``.
    df : float
        Degrees of freedom (``n1 + n2 - 2`` pooled, Welch-Satterthwaite otherwise).
    p : float
        Two-sided p-value.
    mean_diff : float
        ``mean_a - mean_b``.
    se_diff : float
        Standard error of the difference.
    ci_low, ci_high : float
        Confidence interval of the difference at ``confidence``.
    confidence : float
        Confidence level of the interval.
    """

    t: float
    df: float
    p: float
    mean_diff: float
    se_diff: float
    ci_low: float
    ci_high: float
    confidence: float


@dataclass(frozen=True)
class TwoSampleTTestResult:
    """Independent-samples t-test, both SPSS rows plus effect sizes.

    Attributes
    ----------
    group_a, group_b : GroupSummary
        Descriptives of the two samples.
    mean_diff : float
        ``mean_a - mean_b``.
    pooled : MeanDifferenceTest
        "Equal variances assumed" (Student) row.
    welch : MeanDifferenceTest
        "Equal variances not assumed" (Welch) row.
    levene : LeveneResult or None
        Levene's test based on the mean; ``None`` when computed from summary
        statistics (it needs the raw data).
    cohens_d : float
        ``mean_diff / pooled SD`` (pooled SD with ``n1 + n2 - 2`` df).
    hedges_g : float
        ``cohens_d * J(df)`` with the exact small-sample correction
        ``J(df) = Gamma(df/2) / (sqrt(df/2) * Gamma((df-1)/2))``, ``df = n1 + n2 - 2``
        (Hedges 1981), not the approximation ``1 - 3/(4 df - 1)``.
    cohens_d_ci, hedges_g_ci : tuple of float
        Confidence limits at the result's confidence level: the noncentral-t limits of
        the pooled t (:func:`noncentral_t_limits`) times ``sqrt(1/n1 + 1/n2)``, and those
        times ``J(df)`` (Cumming & Finch 2001; as R's effectsize). NaN when ``t`` is not
        finite.
    """

    group_a: GroupSummary
    group_b: GroupSummary
    mean_diff: float
    pooled: MeanDifferenceTest
    welch: MeanDifferenceTest
    levene: LeveneResult | None
    cohens_d: float
    hedges_g: float
    cohens_d_ci: tuple[float, float]
    hedges_g_ci: tuple[float, float]


@dataclass(frozen=True)
class AnovaResult:
    """Classical one-way ANOVA table.

    Attributes
    ----------
    groups : tuple of GroupSummary
        Descriptives per group, in analysis order.
    ss_between, ss_within, ss_total : float
        Sums of squares; ``ss_total = ss_between + ss_within``.
    df_between, df_within, df_total : int
        ``k - 1``, ``N - k``, ``N - 1``.
    ms_between, ms_within : float
        Mean squares; ``ms_within`` is the pooled error variance (MSE).
    f : float
        ``ms_between / ms_within``.
    p : float
        Upper-tail p-value on ``F(df_between, df_within)``.
    eta_squared : float
        ``ss_between / ss_total`` (equals the R-squared of the one-way model).
    omega_squared : float
        ``(ss_between - df_between * ms_within) / (ss_total + ms_within)``.
    residual_sd : float
        ``sqrt(ms_within)``.
    """

    groups: tuple[GroupSummary, ...]
    ss_between: float
    ss_within: float
    ss_total: float
    df_between: int
    df_within: int
    df_total: int
    ms_between: float
    ms_within: float
    f: float
    p: float
    eta_squared: float
    omega_squared: float
    residual_sd: float


@dataclass(frozen=True)
class WelchAnovaResult:
    """Welch's heteroscedastic one-way ANOVA (Welch 1951; SPSS "Robust Tests").

    Attributes
    ----------
    groups : tuple of GroupSummary
        Descriptives per group.
    f : float
        Welch's F statistic.
    df1 : int
        ``k - 1``.
    df2 : float
        Welch's denominator degrees of freedom.
    p : float
        Upper-tail p-value on ``F(df1, df2)``.
    """

    groups: tuple[GroupSummary, ...]
    f: float
    df1: int
    df2: float
    p: float


@dataclass(frozen=True)
class PairwiseComparison:
    """One row of an SPSS multiple-comparisons table (Tukey HSD or Games-Howell).

    Attributes
    ----------
    group_i, group_j : Hashable
        Labels; ``group_i`` precedes ``group_j`` in analysis order.
    mean_diff : float
        ``mean_i - mean_j``.
    std_error : float
        SPSS "Std. Error" of the difference: ``sqrt(MSE (1/n_i + 1/n_j))`` for Tukey,
        ``sqrt(s_i^2/n_i + s_j^2/n_j)`` for Games-Howell.
    t : float
        ``mean_diff / std_error``.
    q : float
        Studentized-range statistic ``|t| * sqrt(2)``.
    df : float
        Error df: ``N - k`` for Tukey, Welch-Satterthwaite df of the pair for
        Games-Howell.
    p_adj : float
        ``P(Q_{k, df} >= q)``, the family-wise adjusted p-value.
    ci_low, ci_high : float
        Simultaneous interval ``mean_diff -/+ q_crit * std_error / sqrt(2)``.
    confidence : float
        Confidence level of the interval.
    """

    group_i: Hashable
    group_j: Hashable
    mean_diff: float
    std_error: float
    t: float
    q: float
    df: float
    p_adj: float
    ci_low: float
    ci_high: float
    confidence: float


@dataclass(frozen=True)
class PairedTTestResult:
    """Paired-samples t-test on ``a - b``.

    Attributes
    ----------
    n : int
        Number of pairs.
    mean_a, mean_b : float
        Means of the two measurements.
    mean_diff : float
        Mean of ``a - b``.
    sd_diff : float
        SD of ``a - b`` (``ddof=1``).
    se_diff : float
        ``sd_diff / sqrt(n)``.
    t : float
        ``mean_diff / se_diff``.
    df : int
        ``n - 1``.
    p : float
        Two-sided p-value.
    ci_low, ci_high : float
        Confidence interval of the mean difference.
    confidence : float
        Confidence level.
    cohens_dz : float
        ``mean_diff / sd_diff``.
    cohens_dz_ci : tuple of float
        Confidence limits of ``d_z``: the noncentral-t limits of ``t``
        (:func:`noncentral_t_limits`) divided by ``sqrt(n)``.
    differences_vary : bool
        Whether ``sd_diff`` exceeds rounding: ``DIFFERENCE_RESOLUTION`` times the largest
        ``|a|`` or ``|b|``. When it does not, the differences are in fact constant and
        ``t``, ``p``, the CI and ``d_z`` are artefacts of rounding (a computed ``a - b`` that
        is 0.1 in theory spreads by about 1e-17), not test results.
    """

    n: int
    mean_a: float
    mean_b: float
    mean_diff: float
    sd_diff: float
    se_diff: float
    t: float
    df: int
    p: float
    ci_low: float
    ci_high: float
    confidence: float
    cohens_dz: float
    cohens_dz_ci: tuple[float, float]
    differences_vary: bool


@dataclass(frozen=True)
class FixedEffect:
    """One fixed-effect coefficient of a mixed model (Wald inference).

    Attributes
    ----------
    term : str
        ``"Intercept"`` or ``"<factor>[T.<level>]"`` (treatment coding).
    estimate, std_error, z, p : float
        Estimate, standard error, ``estimate / std_error`` and its two-sided normal
        p-value.
    ci_low, ci_high : float
        Normal-theory confidence interval at ``confidence``.
    """

    term: str
    estimate: float
    std_error: float
    z: float
    p: float
    ci_low: float
    ci_high: float


@dataclass(frozen=True)
class MixedModelResult:
    """Random-intercept linear mixed model ``outcome ~ C(factor) + (1 | subject)``.

    Attributes
    ----------
    outcome, factor, subject : str
        Column names used.
    reference_level : Hashable
        Level of ``factor`` absorbed in the intercept (first in sorted order).
    fixed_effects : tuple of FixedEffect
        Intercept first, then one treatment contrast per other level.
    random_intercept_variance : float
        Between-subject variance of the intercept.
    residual_variance : float
        Within-subject (residual) variance.
    icc : float
        ``random_intercept_variance / (random_intercept_variance + residual_variance)``.
    n_obs, n_groups : int
        Observations and subjects used.
    converged : bool
        True when an optimizer converged with a positive-definite Hessian.
    method : str
        Optimizer whose fit is reported.
    reml : bool
        Whether the criterion was REML.
    log_likelihood : float
        (Restricted) log-likelihood at the estimate.
    wald_chi2 : float
        Joint Wald chi-square of all non-intercept terms (omnibus test of the factor).
    wald_df : int
        Number of non-intercept terms.
    wald_p : float
        Upper-tail p-value of ``wald_chi2``.
    warnings : tuple of str
        ``"<method>: <message>"`` for every warning or error of every optimizer tried
        (earlier failed attempts included).
    lrt_chi2, lrt_p : float
        Likelihood-ratio test of the random intercept (:func:`random_intercept_lrt`); NaN
        when not computed.
    covariate_tests : tuple of ChiSquareTest
        With covariates (``outcome ~ C(factor) + C(covariate) ...``), the joint Wald test
        of each covariate's contrasts; ``wald_chi2`` is then the factor's, adjusted for
        them. Empty without covariates.
    """

    outcome: str
    factor: str
    subject: str
    reference_level: Hashable
    fixed_effects: tuple[FixedEffect, ...]
    random_intercept_variance: float
    residual_variance: float
    icc: float
    n_obs: int
    n_groups: int
    converged: bool
    method: str
    reml: bool
    log_likelihood: float
    wald_chi2: float
    wald_df: int
    wald_p: float
    warnings: tuple[str, ...]
    lrt_chi2: float = math.nan
    lrt_p: float = math.nan
    covariate_tests: tuple[ChiSquareTest, ...] = ()


@dataclass(frozen=True)
class ChiSquareTest:
    """A chi-square test of one term: a mixed model's covariate (joint Wald test of its
    contrasts) or an interaction (likelihood ratio, :func:`mixed_model_interaction_lrt`).

    Attributes
    ----------
    term : str
        Column name of the covariate, or ``"factor:covariate"``.
    chi2 : float
        The statistic: ``b' V^-1 b`` over the covariate's treatment contrasts, or the
        likelihood ratio (NaN when it cannot be computed).
    df : int
        Its df.
    p : float
        Upper-tail chi-square p.
    """

    term: str
    chi2: float
    df: int
    p: float


@dataclass(frozen=True)
class FractionalLogitEffect:
    """One level of a fractional logit (:func:`fractional_logit`).

    Attributes
    ----------
    term : str
        ``"Intercept"`` (the reference level) or ``"<factor>[T.<level>]"``.
    level : Hashable
        The level.
    n : int
        Its observations.
    mean : float
        Its observed mean proportion (the saturated model's fitted mean).
    log_odds : float
        The intercept's logit(mean) for the reference, else the level's log odds ratio
        against the reference.
    std_error, t, p : float
        Cluster-robust standard error, ``log_odds / std_error`` and its two-sided p on
        G - 1 df (the clusters, as the joint F test).
    ci_low, ci_high : float
        Interval of ``log_odds`` on t(G - 1) (exponentiate for odds ratios).
    """

    term: str
    level: Hashable
    n: int
    mean: float
    log_odds: float
    std_error: float
    t: float
    p: float
    ci_low: float
    ci_high: float


@dataclass(frozen=True)
class FractionalLogitResult:
    """Fractional logit of a proportion on one factor, errors clustered by subject.

    Attributes
    ----------
    outcome, factor, subject : str
        Columns used.
    reference_level : Hashable
        First level in sorted order.
    n_obs, n_clusters : int
        Observations and clusters (subjects).
    n_at_0, n_at_1 : int
        Observations exactly at the bounds (a linear model's normal errors cannot
        produce them; the fractional logit takes them as they are).
    wald_df, f_df2 : int
        k - 1, and G - 1 for the F form.
    effects : tuple of FractionalLogitEffect
        The reference level (intercept) first, then one contrast per other level.
    wald_chi2, wald_p : float
        Joint cluster-robust Wald chi-square of the contrasts and its p.
    f, f_p : float
        ``wald_chi2 / wald_df`` on (wald_df, G - 1) df, the small-cluster reading (as
        Stata's cluster-robust tests).
    converged : bool
        IRLS converged (False, with estimates NaN, when a level's mean is 0 or 1).
    confidence : float
        Level of the intervals.
    note : str or None
        Why the estimates are missing, or the fit's warnings.
    """

    outcome: str
    factor: str
    subject: str
    reference_level: Hashable
    n_obs: int
    n_clusters: int
    n_at_0: int
    n_at_1: int
    wald_df: int
    f_df2: int
    effects: tuple[FractionalLogitEffect, ...]
    wald_chi2: float
    wald_p: float
    f: float
    f_p: float
    converged: bool
    confidence: float
    note: str | None


@dataclass(frozen=True)
class RankTestResult:
    """A rank-based test (no normality assumed): Mann-Whitney U, Brunner-Munzel,
    Kruskal-Wallis H, Wilcoxon signed-rank or Friedman.

    Every one ranks its values on a grid of ``DIFFERENCE_RESOLUTION`` times their largest
    |value| (:func:`_on_rank_grid`): values that differ only in their last bits tie.

    Attributes
    ----------
    test : str
        ``mann_whitney_u``, ``brunner_munzel``, ``kruskal_wallis``,
        ``wilcoxon_signed_rank`` or ``friedman``.
    n : int
        Observations (Mann-Whitney, Kruskal-Wallis), pairs (signed-rank, zero differences
        included) or complete blocks (Friedman).
    statistic : float
        U of the first sample (pairs first > second, ties counting one half); the
        Brunner-Munzel W (positive when the first tends higher); H;
        T+ (sum of the ranks of the positive differences, R's V); or Friedman's
        chi-square. NaN when not computable.
    df : float or None
        Degrees of freedom of the chi-square approximation (H, Friedman) or of the t
        approximation (Brunner-Munzel); None otherwise.
    z : float or None
        Standardised statistic of a normal approximation (tie- and continuity-corrected);
        None for the exact and chi-square methods.
    p : float
        Two-sided p-value (NaN when not computable).
    effect_size_name : str
        ``rank_biserial`` (Mann-Whitney: P(first > second) - P(first < second); signed-
        rank: (T+ - T-) / (T+ + T-), Kerby 2014), ``epsilon_squared`` (Kruskal-Wallis:
        H / (n - 1), Tomczak & Tomczak 2014) or ``kendalls_w`` (Friedman: chi2 /
        (n (k - 1))).
    effect_size : float
        Its value (NaN when not computable).
    method : str
        How p was computed: ``exact``, ``exact (all sign permutations)`` (signed-rank with
        tied differences, few pairs), ``normal approximation`` or ``chi-square
        approximation`` (both tie-corrected), or why none applies.
    n_zero : int
        Signed-rank: pairs with a zero difference, left out of the ranking (the
        ``wilcox`` convention of R and SPSS); 0 for the other tests.
    """

    test: str
    n: int
    statistic: float
    df: float | None
    z: float | None
    p: float
    effect_size_name: str
    effect_size: float
    method: str
    n_zero: int = 0


def results_frame(rows: Sequence[object]) -> pd.DataFrame:
    """Turn a sequence of result dataclasses (e.g. pairwise comparisons) into a frame.

    Parameters
    ----------
    rows : sequence of dataclass instances
        All of the same type.

    Returns
    -------
    pandas.DataFrame
        One row per element, one column per (non-nested) field.
    """
    rows = list(rows)
    if not rows:
        return pd.DataFrame()
    names = [f.name for f in fields(rows[0])]
    return pd.DataFrame([[getattr(r, n) for n in names] for r in rows], columns=names)


# ---------------------------------------------------------------------------
# Input handling and numerically careful moments
# ---------------------------------------------------------------------------


def _finite_vector(values, name: str) -> np.ndarray:
    """Copy ``values`` to a 1-D float64 array, rejecting non-finite entries."""
    try:
        arr = np.array(values, dtype=np.float64)  # np.array copies: inputs stay untouched
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _check_confidence(confidence: float) -> float:
    confidence = float(confidence)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return confidence


def _grouped_values(values, groups) -> tuple[np.ndarray, np.ndarray, list[Hashable]]:
    """``values`` as a finite float vector, each one's group code and the labels in
    sorted order (category order for a pandas ``Categorical``)."""
    y = _finite_vector(values, "values")
    if isinstance(groups, pd.Series):
        g = groups.array  # keeps a Categorical's category order
    elif isinstance(groups, (pd.Index, pd.Categorical, np.ndarray)):
        g = groups
    else:
        g = np.asarray(groups)
    if np.ndim(g) != 1 or len(g) != y.size:
        raise ValueError(f"groups must be 1-D with one label per value ({y.size})")
    if y.size == 0:
        raise ValueError("no observations")
    if np.asarray(pd.isna(g)).any():
        raise ValueError("groups contains missing labels")
    try:
        codes, uniques = pd.factorize(g, sort=True)
    except TypeError as exc:
        raise ValueError("group labels cannot be sorted") from exc
    return y, codes, list(uniques.tolist() if hasattr(uniques, "tolist") else uniques)


def _split_groups(values, groups) -> tuple[list[Hashable], list[np.ndarray], float]:
    """Split ``values`` by ``groups``.

    Returns the labels in sorted order, the per-group arrays *shifted by a common
    constant* ``c`` (the median) and ``c`` itself. For data sharing leading digits
    the subtraction is exact (Sterbenz lemma) and removes those digits before any
    sum is formed; all cores use only differences of means, which the shift leaves
    unchanged.
    """
    y, codes, labels = _grouped_values(values, groups)
    shift = float(np.median(y))
    shifted = y - shift
    parts = [shifted[codes == i] for i in range(len(labels))]
    return labels, parts, shift


def _centred_moments(x: np.ndarray) -> tuple[int, float, float]:
    """``n``, mean and sum of squared deviations by the corrected two-pass algorithm."""
    n = x.size
    mean = float(np.mean(x))
    dev = x - mean
    correction = float(np.sum(dev))
    ss = float(np.dot(dev, dev)) - correction * correction / n
    return n, mean + correction / n, max(ss, 0.0)


def _group_moments(parts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ns, means, ss = zip(*(_centred_moments(p) for p in parts), strict=True)
    return np.array(ns, dtype=np.int64), np.array(means), np.array(ss)


def _summaries(labels, ns, means, variances) -> tuple[GroupSummary, ...]:
    out = []
    for label, n, m, v in zip(labels, ns, means, variances, strict=True):
        sd = math.sqrt(v) if n > 1 else math.nan
        out.append(GroupSummary(label=label, n=int(n), mean=float(m), sd=sd,
                                se=sd / math.sqrt(n)))
    return tuple(out)


def _raw_groups(values, groups, min_groups: int = 2, min_n: int = 1):
    """Labels, descriptives and shifted moments of raw grouped data."""
    labels, parts, shift = _split_groups(values, groups)
    if len(labels) < min_groups:
        raise ValueError(f"need at least {min_groups} groups, got {len(labels)}")
    ns, means, ss = _group_moments(parts)
    if np.any(ns < min_n):
        raise ValueError(f"every group needs at least {min_n} observations")
    with np.errstate(invalid="ignore", divide="ignore"):
        variances = np.where(ns > 1, ss / np.maximum(ns - 1, 1), np.nan)
    return labels, ns, means, ss, variances, shift


def _summary_inputs(ns, means, sds, min_groups: int = 2, min_n: int = 2):
    """Validate summary-statistic inputs and return float arrays."""
    ns_f = _finite_vector(ns, "ns")
    means = _finite_vector(means, "means")
    sds = _finite_vector(sds, "sds")
    if not (ns_f.size == means.size == sds.size):
        raise ValueError("ns, means and sds must have the same length")
    if ns_f.size < min_groups:
        raise ValueError(f"need at least {min_groups} groups, got {ns_f.size}")
    if np.any(ns_f != np.round(ns_f)) or np.any(ns_f < min_n):
        raise ValueError(f"every n must be an integer >= {min_n}")
    if np.any(sds < 0):
        raise ValueError("standard deviations must be non-negative")
    return ns_f.astype(np.int64), means, sds


def _default_labels(labels, k: int) -> list[Hashable]:
    if labels is None:
        return list(range(1, k + 1))
    labels = list(labels)
    if len(labels) != k:
        raise ValueError(f"expected {k} labels, got {len(labels)}")
    return labels


def describe_groups(values, groups) -> tuple[GroupSummary, ...]:
    """Per-group n, mean, SD (``ddof=1``) and standard error.

    Parameters
    ----------
    values : array_like of float
        Observations (finite).
    groups : array_like
        Group label of each observation, same length as ``values``.

    Returns
    -------
    tuple of GroupSummary
        In sorted label order (category order for a pandas Categorical).
    """
    labels, ns, means, _, variances, shift = _raw_groups(values, groups, min_groups=1)
    return _summaries(labels, ns, means + shift, variances)


# ---------------------------------------------------------------------------
# Two independent samples
# ---------------------------------------------------------------------------


def _student_row(diff: float, se: float, df: float, confidence: float) -> MeanDifferenceTest:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float(np.divide(diff, se))  # +-inf for se == 0 < |diff|, NaN for 0 / 0
    p = float(2.0 * sps.t.sf(abs(t), df))
    half = float(sps.t.ppf(0.5 + confidence / 2.0, df)) * se
    return MeanDifferenceTest(t=t, df=float(df), p=p, mean_diff=diff, se_diff=se,
                              ci_low=diff - half, ci_high=diff + half, confidence=confidence)


def _hedges_correction(df: float) -> float:
    """Exact J(df) = Gamma(df/2) / (sqrt(df/2) Gamma((df-1)/2)) via log-gamma."""
    if df <= 1:
        return math.nan
    return math.exp(special.gammaln(df / 2.0) - special.gammaln((df - 1.0) / 2.0)
                    - 0.5 * math.log(df / 2.0))


def _decreasing_root(fn, target: float, start: float, floor: float = -math.inf) -> float:
    """The x >= ``floor`` with ``fn(x) = target`` for ``fn`` decreasing in x, bracketed
    outward from ``start`` and solved by Brent's method to 1e-12 relative; ``floor`` when
    ``fn(floor) < target``; NaN when ``fn`` gives NaN or no bracket is found (a statistic
    so extreme that the distribution's CDF cannot be evaluated)."""
    from scipy.optimize import brentq

    def below(x: float) -> bool | None:
        value = fn(x)
        return None if math.isnan(value) else value < target

    step = max(1.0, abs(start) * 0.05)
    lo, hi = max(start - step, floor), start + step
    for _ in range(200):
        state = below(lo)
        if state is None:
            return math.nan
        if not state:
            break
        if lo == floor:
            return floor
        step *= 2.0
        lo = max(lo - step, floor)
    else:
        return math.nan
    for _ in range(200):
        state = below(hi)
        if state is None:
            return math.nan
        if state:
            break
        step *= 2.0
        hi += step
    else:
        return math.nan
    try:
        return float(brentq(lambda x: fn(x) - target, lo, hi, xtol=1e-14, rtol=1e-12))
    except ValueError:  # NaN inside the bracket
        return math.nan


def _noncentrality_limits(cdf, start, confidence: float, fallback: float,
                          floor: float = -math.inf) -> tuple[float, float]:
    """The two-sided ``confidence`` limits of a noncentrality parameter: the values where
    ``cdf`` (of the observed statistic, decreasing in the parameter) is ``1 - alpha/2``
    and ``alpha/2``, each solved from cdflib's inverse ``start(target)`` (``fallback``
    when that is not finite), not below ``floor``."""
    q = (1.0 - confidence) / 2.0
    out = []
    for target in (1.0 - q, q):
        guess = float(start(target))
        out.append(_decreasing_root(cdf, target, guess if math.isfinite(guess) else fallback,
                                    floor))
    return (out[0], out[1])


def noncentral_t_limits(t: float, df: float, confidence: float) -> tuple[float, float]:
    """Confidence limits of the noncentrality parameter of an observed t (Steiger &
    Fouladi 1997): ``delta_low`` with ``P(T <= t | delta_low) = 1 - alpha/2`` and
    ``delta_high`` with ``P(T <= t | delta_high) = alpha/2``, ``alpha = 1 - confidence``.

    scipy's ``nctdtrinc`` (cdflib) gives the starting point; the limits are then solved on
    the noncentral t CDF of ``scipy.stats.nct`` (Boost) to 1e-12 relative. Returns NaNs
    when ``t`` or ``df`` is not finite.
    """
    confidence = _check_confidence(confidence)
    if not (math.isfinite(t) and math.isfinite(df) and df > 0):
        return (math.nan, math.nan)
    return _noncentrality_limits(lambda nc: float(sps.nct.cdf(t, df, nc)),
                                 lambda target: special.nctdtrinc(df, target, t),
                                 confidence, fallback=t)


def eta_squared_ci(f: float, df_between: int, df_within: int,
                   confidence: float = 0.95) -> tuple[float, float]:
    """Confidence limits of a one-way ANOVA's population eta squared (Steiger 2004).

    The limits of the noncentrality ``lambda`` of the observed F are found as in
    :func:`noncentral_t_limits`, on the noncentral F CDF; a limit whose ``lambda`` would
    be negative is 0 (the interval then includes no effect). Each is turned into
    ``eta^2 = lambda / (lambda + N)``, ``N = df_between + df_within + 1``.

    scipy's ``ncfdtrinc`` alone (and so statsmodels' ``confint_noncentrality``) misses
    the target probability by up to 4e-4 (measured: 0.97536 for 0.975 at F = 150 on 3 and
    100 df); the limits are solved again on ``scipy.stats.ncf``, whose CDF agrees with the
    Poisson-mixture series to 1e-15.

    Parameters
    ----------
    f : float
        Observed F.
    df_between, df_within : int
        Its degrees of freedom.
    confidence : float
        Two-sided level.

    Returns
    -------
    tuple of float
        (low, high) in [0, 1]; NaNs when ``f`` is not finite.
    """
    confidence = _check_confidence(confidence)
    if not math.isfinite(f) or f < 0:
        return (math.nan, math.nan)
    n_total = df_between + df_within + 1
    lams = _noncentrality_limits(
        lambda nc: float(sps.ncf.cdf(f, df_between, df_within, nc)) if nc > 0
        else float(sps.f.cdf(f, df_between, df_within)),
        lambda target: special.ncfdtrinc(df_between, df_within, target, f),
        confidence, fallback=0.0, floor=0.0)
    return (lams[0] / (lams[0] + n_total), lams[1] / (lams[1] + n_total))


def _two_sample_core(group_a: GroupSummary, group_b: GroupSummary, diff: float,
                     levene: LeveneResult | None, confidence: float) -> TwoSampleTTestResult:
    n1, n2 = group_a.n, group_b.n
    v1, v2 = group_a.sd ** 2, group_b.sd ** 2
    df_pooled = n1 + n2 - 2
    var_pooled = ((n1 - 1) * v1 + (n2 - 1) * v2) / df_pooled
    se_pooled = math.sqrt(var_pooled * (1.0 / n1 + 1.0 / n2))
    pooled = _student_row(diff, se_pooled, df_pooled, confidence)

    w1, w2 = v1 / n1, v2 / n2
    se_welch = math.sqrt(w1 + w2)
    denom = w1 * w1 / (n1 - 1) + w2 * w2 / (n2 - 1)
    df_welch = (w1 + w2) ** 2 / denom if denom > 0 else math.nan
    welch = _student_row(diff, se_welch, df_welch, confidence)

    sd_pooled = math.sqrt(var_pooled)
    d = diff / sd_pooled if sd_pooled > 0 else math.nan
    j = _hedges_correction(df_pooled)
    scale = math.sqrt(1.0 / n1 + 1.0 / n2)
    d_ci = tuple(x * scale for x in noncentral_t_limits(pooled.t, df_pooled, confidence))
    return TwoSampleTTestResult(group_a=group_a, group_b=group_b, mean_diff=diff,
                                pooled=pooled, welch=welch, levene=levene, cohens_d=d,
                                hedges_g=d * j, cohens_d_ci=d_ci,
                                hedges_g_ci=(d_ci[0] * j, d_ci[1] * j))


def levene_test(values, groups) -> LeveneResult:
    """Levene's test of homogeneity of variance centred on the group means (SPSS).

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group labels.

    Returns
    -------
    LeveneResult
        Computed with ``scipy.stats.levene(center='mean')``.
    """
    labels, parts, _ = _split_groups(values, groups)
    if len(labels) < 2:
        raise ValueError("Levene's test needs at least 2 groups")
    n_total = sum(p.size for p in parts)
    if n_total - len(labels) < 1:
        raise ValueError("Levene's test needs more observations than groups")
    with np.errstate(invalid="ignore", divide="ignore"):
        res = sps.levene(*parts, center="mean")
    return LeveneResult(f=float(res.statistic), df1=len(labels) - 1,
                        df2=n_total - len(labels), p=float(res.pvalue))


def independent_ttest(a, b, *, confidence: float = 0.95,
                      labels: tuple[Hashable, Hashable] = ("a", "b")) -> TwoSampleTTestResult:
    """SPSS-style independent-samples t-test of ``a`` against ``b``.

    Parameters
    ----------
    a, b : array_like of float
        The two samples (each at least 2 finite values).
    confidence : float, default 0.95
        Level of the confidence intervals of the difference.
    labels : tuple of two labels, default ("a", "b")
        Labels stored in the group summaries.

    Returns
    -------
    TwoSampleTTestResult
        Descriptives, Levene's test (mean-centred), the pooled and Welch rows, and
        Cohen's d / Hedges' g (exact gamma-function correction).
    """
    confidence = _check_confidence(confidence)
    a = _finite_vector(a, "a")
    b = _finite_vector(b, "b")
    if a.size < 2 or b.size < 2:
        raise ValueError("each sample needs at least 2 observations")
    values = np.concatenate([a, b])
    codes = np.repeat([0, 1], [a.size, b.size])
    _, ns, means, _, variances, shift = _raw_groups(values, codes, min_n=2)
    summaries = _summaries(list(labels), ns, means + shift, variances)
    levene = levene_test(values, codes)
    return _two_sample_core(summaries[0], summaries[1], float(means[0] - means[1]), levene,
                            confidence)


def ttest_from_summary(n1: int, m1: float, s1: float, n2: int, m2: float, s2: float, *,
                       confidence: float = 0.95,
                       labels: tuple[Hashable, Hashable] = ("a", "b")) -> TwoSampleTTestResult:
    """Independent-samples t-test (pooled and Welch) from N, mean and SD alone.

    Parameters
    ----------
    n1, m1, s1 : int, float, float
        Size, mean and SD (``ddof=1``) of the first group.
    n2, m2, s2 : int, float, float
        The same for the second group.
    confidence : float, default 0.95
        Level of the confidence intervals.
    labels : tuple of two labels, default ("a", "b")
        Labels stored in the group summaries.

    Returns
    -------
    TwoSampleTTestResult
        As :func:`independent_ttest` with ``levene=None``.
    """
    confidence = _check_confidence(confidence)
    ns, means, sds = _summary_inputs([n1, n2], [m1, m2], [s1, s2])
    summaries = _summaries(list(labels), ns, means, sds ** 2)
    return _two_sample_core(summaries[0], summaries[1], float(means[0] - means[1]), None,
                            confidence)


# ---------------------------------------------------------------------------
# One-way ANOVA
# ---------------------------------------------------------------------------


def _weighted_centre(ns: np.ndarray, means: np.ndarray) -> float:
    """Grand mean ``sum(n m) / N`` with one refinement pass."""
    total = float(ns.sum())
    centre = float(np.dot(ns, means)) / total
    return centre + float(np.dot(ns, means - centre)) / total


def _anova_core(groups: tuple[GroupSummary, ...], ns: np.ndarray, means: np.ndarray,
                ss_within: float) -> AnovaResult:
    """ANOVA table from group sizes, (possibly shifted) means and the within SS."""
    k = ns.size
    n_total = int(ns.sum())
    df_between, df_within = k - 1, n_total - k
    if df_within < 1:
        raise ValueError("one-way ANOVA needs more observations than groups")
    centre = _weighted_centre(ns, means)
    ss_between = float(np.dot(ns, (means - centre) ** 2))
    ss_total = ss_between + ss_within
    ms_between = ss_between / df_between
    ms_within = ss_within / df_within
    with np.errstate(divide="ignore", invalid="ignore"):
        f = float(np.divide(ms_between, ms_within))
        eta2 = float(np.divide(ss_between, ss_total))
        omega2 = float(np.divide(ss_between - df_between * ms_within, ss_total + ms_within))
    p = float(sps.f.sf(f, df_between, df_within)) if math.isfinite(f) else math.nan
    return AnovaResult(groups=groups, ss_between=ss_between, ss_within=ss_within,
                       ss_total=ss_total, df_between=df_between, df_within=df_within,
                       df_total=n_total - 1, ms_between=ms_between, ms_within=ms_within,
                       f=f, p=p, eta_squared=eta2, omega_squared=omega2,
                       residual_sd=math.sqrt(ms_within))


def one_way_anova(values, groups) -> AnovaResult:
    """Classical one-way ANOVA of ``values`` by ``groups``.

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group labels (at least 2 distinct).

    Returns
    -------
    AnovaResult
        Sums of squares from shifted, centred data (two-pass), so the NIST StRD
        one-way ANOVA problems are reproduced to 10+ significant digits.
    """
    labels, ns, means, ss, variances, shift = _raw_groups(values, groups)
    groups_out = _summaries(labels, ns, means + shift, variances)
    return _anova_core(groups_out, ns, means, float(ss.sum()))


def anova_from_summary(ns, means, sds, labels: Sequence[Hashable] | None = None) -> AnovaResult:
    """One-way ANOVA from group sizes, means and SDs.

    Parameters
    ----------
    ns : array_like of int
        Group sizes (each >= 2).
    means, sds : array_like of float
        Group means and SDs (``ddof=1``).
    labels : sequence, optional
        Group labels; default ``1..k``.

    Returns
    -------
    AnovaResult
        ``ss_within = sum((n_i - 1) s_i^2)``, ``ss_between = sum(n_i (m_i - m)^2)``.
    """
    ns, means, sds = _summary_inputs(ns, means, sds)
    groups = _summaries(_default_labels(labels, ns.size), ns, means, sds ** 2)
    return _anova_core(groups, ns, means, float(np.dot(ns - 1, sds ** 2)))


def _welch_core(groups, ns: np.ndarray, means: np.ndarray,
                variances: np.ndarray) -> WelchAnovaResult:
    k = ns.size
    if np.any(variances <= 0):
        raise ValueError("Welch's ANOVA needs a positive variance in every group")
    w = ns / variances
    w_sum = float(w.sum())
    centre = float(np.dot(w, means)) / w_sum
    centre += float(np.dot(w, means - centre)) / w_sum
    a = float(np.dot(w, (means - centre) ** 2)) / (k - 1)
    lam = float(np.sum((1.0 - w / w_sum) ** 2 / (ns - 1)))
    b = 1.0 + 2.0 * (k - 2) / (k * k - 1.0) * lam
    f = a / b
    df2 = (k * k - 1.0) / (3.0 * lam)
    return WelchAnovaResult(groups=groups, f=f, df1=k - 1, df2=df2,
                            p=float(sps.f.sf(f, k - 1, df2)))


def welch_anova(values, groups) -> WelchAnovaResult:
    """Welch's one-way ANOVA for unequal variances (R ``oneway.test(var.equal=FALSE)``).

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group labels; every group needs >= 2 observations and positive variance.

    Returns
    -------
    WelchAnovaResult
    """
    labels, ns, means, _, variances, shift = _raw_groups(values, groups, min_n=2)
    return _welch_core(_summaries(labels, ns, means + shift, variances), ns, means, variances)


def welch_anova_from_summary(ns, means, sds,
                             labels: Sequence[Hashable] | None = None) -> WelchAnovaResult:
    """Welch's one-way ANOVA from group sizes, means and SDs.

    Parameters
    ----------
    ns : array_like of int
        Group sizes (each >= 2).
    means, sds : array_like of float
        Group means and SDs (``ddof=1``, positive).
    labels : sequence, optional
        Group labels; default ``1..k``.

    Returns
    -------
    WelchAnovaResult
    """
    ns, means, sds = _summary_inputs(ns, means, sds)
    groups = _summaries(_default_labels(labels, ns.size), ns, means, sds ** 2)
    return _welch_core(groups, ns, means, sds ** 2)


# ---------------------------------------------------------------------------
# Post-hoc comparisons
# ---------------------------------------------------------------------------


def studentized_range_p(mean_diff: float, std_error: float, n_groups: int, df: float) -> float:
    """Tukey / Games-Howell adjusted p-value of one pairwise difference.

    Parameters
    ----------
    mean_diff : float
        Difference of the two means.
    std_error : float
        SPSS "Std. Error" of the difference (NOT divided by sqrt(2)).
    n_groups : int
        Number of means in the family, ``k >= 2``.
    df : float
        Error degrees of freedom.

    Returns
    -------
    float
        ``P(Q >= |mean_diff| * sqrt(2) / std_error)`` for the studentized range
        ``Q`` with ``k`` means and ``df`` degrees of freedom.
    """
    if n_groups < 2:
        raise ValueError("n_groups must be at least 2")
    if not std_error > 0 or not df > 0:
        raise ValueError("std_error and df must be positive")
    q = abs(mean_diff) * math.sqrt(2.0) / std_error
    return float(sps.studentized_range.sf(q, n_groups, df))


@lru_cache(maxsize=512)
def _studentized_range_quantile(confidence: float, n_groups: int, df: float) -> float:
    """``q_crit`` of the studentized range (cached: the root-finding is slow)."""
    return float(sps.studentized_range.ppf(confidence, n_groups, df))


def _pair_row(label_i, label_j, diff: float, se: float, k: int, df: float, q_crit: float,
              confidence: float) -> PairwiseComparison:
    half = q_crit * se / math.sqrt(2.0)
    t = diff / se
    return PairwiseComparison(group_i=label_i, group_j=label_j, mean_diff=diff, std_error=se,
                              t=t, q=abs(t) * math.sqrt(2.0), df=float(df),
                              p_adj=studentized_range_p(diff, se, k, df),
                              ci_low=diff - half, ci_high=diff + half, confidence=confidence)


def _tukey_core(labels, ns: np.ndarray, means: np.ndarray, mse: float, df_within: int,
                confidence: float) -> tuple[PairwiseComparison, ...]:
    k = ns.size
    if not mse > 0:
        raise ValueError("Tukey HSD needs a positive error mean square")
    q_crit = _studentized_range_quantile(confidence, k, df_within)
    rows = []
    for i, j in combinations(range(k), 2):
        se = math.sqrt(mse * (1.0 / ns[i] + 1.0 / ns[j]))
        rows.append(_pair_row(labels[i], labels[j], float(means[i] - means[j]), se, k,
                              df_within, q_crit, confidence))
    return tuple(rows)


def tukey_hsd(values, groups, *, confidence: float = 0.95) -> tuple[PairwiseComparison, ...]:
    """Tukey HSD (Tukey-Kramer for unequal n) in SPSS convention.

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group labels (at least 2).
    confidence : float, default 0.95
        Simultaneous confidence level.

    Returns
    -------
    tuple of PairwiseComparison
        Every pair ``i < j`` in sorted order; ``std_error = sqrt(MSE (1/n_i + 1/n_j))``
        (the SPSS "Std. Error"), ``q = |diff| / (std_error / sqrt(2))`` referred to the
        studentized range with ``k`` means and ``N - k`` df.
    """
    confidence = _check_confidence(confidence)
    labels, ns, means, ss, _, _ = _raw_groups(values, groups)
    df_within = int(ns.sum()) - ns.size
    if df_within < 1:
        raise ValueError("Tukey HSD needs more observations than groups")
    return _tukey_core(labels, ns, means, float(ss.sum()) / df_within, df_within, confidence)


def tukey_from_summary(ns, means, sds, labels: Sequence[Hashable] | None = None, *,
                       confidence: float = 0.95) -> tuple[PairwiseComparison, ...]:
    """Tukey HSD from group sizes, means and SDs (MSE pooled from the SDs).

    Parameters
    ----------
    ns : array_like of int
        Group sizes (each >= 2).
    means, sds : array_like of float
        Group means and SDs (``ddof=1``).
    labels : sequence, optional
        Group labels in the order given (no sorting); default ``1..k``.
    confidence : float, default 0.95
        Simultaneous confidence level.

    Returns
    -------
    tuple of PairwiseComparison
        As :func:`tukey_hsd`.
    """
    confidence = _check_confidence(confidence)
    ns, means, sds = _summary_inputs(ns, means, sds)
    df_within = int(ns.sum()) - ns.size
    mse = float(np.dot(ns - 1, sds ** 2)) / df_within
    return _tukey_core(_default_labels(labels, ns.size), ns, means, mse, df_within, confidence)


def _games_howell_core(labels, ns: np.ndarray, means: np.ndarray, variances: np.ndarray,
                       confidence: float) -> tuple[PairwiseComparison, ...]:
    k = ns.size
    if np.any(variances <= 0):
        raise ValueError("Games-Howell needs a positive variance in every group")
    rows = []
    for i, j in combinations(range(k), 2):
        wi, wj = variances[i] / ns[i], variances[j] / ns[j]
        se = math.sqrt(wi + wj)
        df = (wi + wj) ** 2 / (wi * wi / (ns[i] - 1) + wj * wj / (ns[j] - 1))
        q_crit = _studentized_range_quantile(confidence, k, float(df))
        rows.append(_pair_row(labels[i], labels[j], float(means[i] - means[j]), se, k, df,
                              q_crit, confidence))
    return tuple(rows)


def games_howell(values, groups, *, confidence: float = 0.95) -> tuple[PairwiseComparison, ...]:
    """Games-Howell pairwise comparisons (unequal variances), SPSS convention.

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group labels; each group needs >= 2 observations and positive variance.
    confidence : float, default 0.95
        Simultaneous confidence level.

    Returns
    -------
    tuple of PairwiseComparison
        ``std_error = sqrt(s_i^2/n_i + s_j^2/n_j)``, Welch df per pair, p-value from
        the studentized range with ``k`` means and that df.
    """
    confidence = _check_confidence(confidence)
    labels, ns, means, _, variances, _ = _raw_groups(values, groups, min_n=2)
    return _games_howell_core(labels, ns, means, variances, confidence)


def games_howell_from_summary(ns, means, sds, labels: Sequence[Hashable] | None = None, *,
                              confidence: float = 0.95) -> tuple[PairwiseComparison, ...]:
    """Games-Howell comparisons from group sizes, means and SDs.

    Parameters
    ----------
    ns : array_like of int
        Group sizes (each >= 2).
    means, sds : array_like of float
        Group means and SDs (``ddof=1``, positive).
    labels : sequence, optional
        Group labels in the order given; default ``1..k``.
    confidence : float, default 0.95
        Simultaneous confidence level.

    Returns
    -------
    tuple of PairwiseComparison
    """
    confidence = _check_confidence(confidence)
    ns, means, sds = _summary_inputs(ns, means, sds)
    return _games_howell_core(_default_labels(labels, ns.size), ns, means, sds ** 2,
                              confidence)


# ---------------------------------------------------------------------------
# Paired samples and multiplicity
# ---------------------------------------------------------------------------


DIFFERENCE_RESOLUTION = 1e-12
"""Paired differences whose SD is below this fraction of the data's magnitude (largest
``|a|`` or ``|b|``) do not vary: double-precision rounding is about 1e-16 relative per
operation and stays below 1e-12 over sums of many thousands of terms, while no measured
quantity is resolved to 12 significant digits."""


def paired_ttest(a, b, *, confidence: float = 0.95) -> PairedTTestResult:
    """Paired-samples t-test of ``a - b``.

    Parameters
    ----------
    a, b : array_like of float
        Paired measurements, same length (>= 2).
    confidence : float, default 0.95
        Level of the confidence interval of the mean difference.

    Returns
    -------
    PairedTTestResult
        Includes Cohen's ``d_z = mean_diff / sd_diff``.
    """
    confidence = _check_confidence(confidence)
    a = _finite_vector(a, "a")
    b = _finite_vector(b, "b")
    if a.size != b.size:
        raise ValueError(f"a ({a.size}) and b ({b.size}) must have the same length")
    if a.size < 2:
        raise ValueError("a paired t-test needs at least 2 pairs")
    n, mean_diff, ss = _centred_moments(a - b)
    sd = math.sqrt(ss / (n - 1))
    row = _student_row(mean_diff, sd / math.sqrt(n), n - 1, confidence)
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))))
    return PairedTTestResult(n=n, mean_a=_centred_moments(a)[1], mean_b=_centred_moments(b)[1],
                             mean_diff=mean_diff, sd_diff=sd, se_diff=row.se_diff, t=row.t,
                             df=n - 1, p=row.p, ci_low=row.ci_low, ci_high=row.ci_high,
                             confidence=confidence,
                             cohens_dz=mean_diff / sd if sd > 0 else math.nan,
                             cohens_dz_ci=tuple(x / math.sqrt(n) for x in
                                                noncentral_t_limits(row.t, n - 1, confidence)),
                             differences_vary=bool(sd > DIFFERENCE_RESOLUTION * scale))


def holm_adjust(pvalues) -> np.ndarray:
    """Holm (1979) step-down adjusted p-values.

    Parameters
    ----------
    pvalues : array_like of float
        Raw p-values in [0, 1], 1-D.

    Returns
    -------
    numpy.ndarray
        Adjusted p-values in the input order (a new array): with p sorted ascending,
        min(1, max_{j <= i} (m - j + 1) p_(j)).

    Notes
    -----
    The arithmetic of statsmodels' ``multipletests(method="holm")`` (the tests' reference),
    written out because that function calls ``gc.collect()`` on every Holm call
    (statsmodels 0.15.0; upstream pull request #8671): a full garbage collection, 0.26 s
    per call in a process holding a fleet's per-trip records (measured), and the jobs call
    it once per family.
    """
    p = _finite_vector(pvalues, "pvalues")
    if np.any((p < 0) | (p > 1)):
        raise ValueError("p-values must lie in [0, 1]")
    if p.size == 0:
        return p
    order = np.argsort(p)
    stepped = np.maximum.accumulate(p[order] * np.arange(p.size, 0, -1))
    out = np.empty_like(p)
    out[order] = np.minimum(stepped, 1.0)
    return out


# ---------------------------------------------------------------------------
# Rank-based tests
# ---------------------------------------------------------------------------

EXACT_MANN_WHITNEY_MAX_N = 8
"""Mann-Whitney p is exact when the smaller sample has at most this many values and
nothing is tied (SciPy's rule); otherwise the tie-corrected normal approximation."""
EXACT_SIGNED_RANK_MAX_N = 50
"""Signed-rank p is exact up to this many nonzero differences without ties."""
PERMUTATION_SIGNED_RANK_MAX_N = 13
"""With tied differences, up to this many nonzero ones are tested on all 2^n sign
permutations (exact for the tied ranks); above, the tie-corrected normal approximation."""


def _on_rank_grid(*samples: np.ndarray) -> list[np.ndarray]:
    """``samples`` rounded to multiples of ``DIFFERENCE_RESOLUTION`` times their largest
    |value|: values that differ only by rounding (a mean summed in another order:
    0.1 + 0.2 against 0.3) tie, as they do in exact arithmetic, instead of being ranked
    apart by their last bits."""
    scale = max((float(np.max(np.abs(x))) for x in samples if x.size), default=0.0)
    step = DIFFERENCE_RESOLUTION * scale
    if not step > 0:
        return [np.asarray(x, dtype=np.float64) for x in samples]
    return [np.round(x / step) * step for x in samples]


def _tie_term(values: np.ndarray) -> float:
    """Sum over tied groups of ``t^3 - t``."""
    _, counts = np.unique(values, return_counts=True)
    counts = counts[counts > 1].astype(np.float64)
    return float(np.sum(counts ** 3 - counts))


def _continuity_z(excess: float, sd: float) -> float:
    """``(excess -+ 0.5) / sd``: the continuity-corrected standard normal deviate of a
    statistic ``excess`` above its null mean (0 when within one half of it)."""
    if not sd > 0:
        return math.nan
    return math.copysign(max(abs(excess) - 0.5, 0.0), excess) / sd


@dataclass(frozen=True)
class _TwoSampleRanks:
    a: np.ndarray
    b: np.ndarray
    ranks: np.ndarray
    """Mid-ranks of a then b, pooled."""
    u: float
    """U of a: pairs a > b, ties counting one half."""
    rank_biserial: float
    """2 U / (n_a n_b) - 1."""


def _two_sample_ranks(a, b, test: str, min_n: int) -> _TwoSampleRanks:
    """The samples validated (at least ``min_n`` finite values each) and put on the rank
    grid, their pooled mid-ranks, U of ``a`` and the rank-biserial correlation."""
    a = _finite_vector(a, "a")
    b = _finite_vector(b, "b")
    if a.size < min_n or b.size < min_n:
        raise ValueError(f"{test} needs at least {min_n} value{'s' if min_n > 1 else ''} in "
                         "each sample")
    a, b = _on_rank_grid(a, b)
    ranks = sps.rankdata(np.concatenate([a, b]))
    u = float(np.sum(ranks[:a.size]) - a.size * (a.size + 1) / 2.0)
    return _TwoSampleRanks(a, b, ranks, u, 2.0 * u / (a.size * b.size) - 1.0)


def mann_whitney_u(a, b) -> RankTestResult:
    """Mann-Whitney U (Wilcoxon rank-sum) test of two independent samples, two-sided.

    Parameters
    ----------
    a, b : array_like of float
        The samples (each at least 1 value, finite).

    Returns
    -------
    RankTestResult
        ``statistic`` = U of ``a`` (pairs with a > b, ties counting 1/2); p from SciPy
        (:func:`scipy.stats.mannwhitneyu`): exact without ties when the smaller sample has
        at most :data:`EXACT_MANN_WHITNEY_MAX_N` values, otherwise the normal
        approximation with tie and continuity corrections (``z`` reported); effect size
        the rank-biserial correlation ``2 U / (n_a n_b) - 1``.
    """
    t = _two_sample_ranks(a, b, "Mann-Whitney U", 1)
    a, b, u, r = t.a, t.b, t.u, t.rank_biserial
    n = a.size + b.size
    ties = _tie_term(np.concatenate([a, b]))
    if ties == float(n ** 3 - n):  # every value equal: no ordering to test
        return RankTestResult("mann_whitney_u", n, u, None, None, math.nan, "rank_biserial",
                              r, "not computable (all values equal)")
    exact = min(a.size, b.size) <= EXACT_MANN_WHITNEY_MAX_N and ties == 0.0
    p = float(sps.mannwhitneyu(a, b, alternative="two-sided",
                               method="exact" if exact else "asymptotic").pvalue)
    z = None
    if not exact:
        var = a.size * b.size / 12.0 * ((n + 1) - ties / (n * (n - 1)))
        z = _continuity_z(u - a.size * b.size / 2.0, math.sqrt(var))
    return RankTestResult("mann_whitney_u", n, u, None, z, p, "rank_biserial", r,
                          "exact" if exact else "normal approximation")


def brunner_munzel(a, b) -> RankTestResult:
    """Brunner-Munzel test of two independent samples, two-sided: the rank test that, like
    Welch's t-test, does not assume equal spread (H0: P(a > b) + P(a = b) / 2 = 1/2).

    Parameters
    ----------
    a, b : array_like of float
        The samples (each at least 2 values, finite).

    Returns
    -------
    RankTestResult
        ``statistic`` = the Brunner-Munzel W oriented as ``a - b`` (positive when a tends
        higher; SciPy's :func:`scipy.stats.brunnermunzel` of ``(b, a)``, which gives p),
        ``df`` its Satterthwaite degrees of freedom (t approximation), effect size the
        rank-biserial correlation ``2 P(a > b) + P(a = b) - 1``. Not computable when
        neither sample's placements vary (complete separation, or all values equal).
    """
    t = _two_sample_ranks(a, b, "Brunner-Munzel", 2)
    a, b, ranks, r = t.a, t.b, t.ranks, t.rank_biserial
    n = a.size + b.size
    # placement variances (Brunner & Munzel 2000, eq. 4.5): the overall rank of each value
    # minus its rank within its own sample
    va = _placement_variance(ranks[:a.size], sps.rankdata(a))
    vb = _placement_variance(ranks[a.size:], sps.rankdata(b))
    spread = a.size * va + b.size * vb
    if not spread > 0:
        return RankTestResult("brunner_munzel", n, math.nan, None, None, math.nan,
                              "rank_biserial", r, "not computable (placements do not vary)")
    df = spread ** 2 / ((a.size * va) ** 2 / (a.size - 1) + (b.size * vb) ** 2 / (b.size - 1))
    res = sps.brunnermunzel(b, a, alternative="two-sided", distribution="t")
    return RankTestResult("brunner_munzel", n, float(res.statistic), float(df), None,
                          float(res.pvalue), "rank_biserial", r, "t approximation")


def _placement_variance(overall: np.ndarray, within: np.ndarray) -> float:
    """Brunner-Munzel's S^2 of one sample: the variance (ddof 1) of its placements,
    overall rank minus within-sample rank."""
    placement = overall - within
    return float(np.sum((placement - placement.mean()) ** 2) / (placement.size - 1))


def kruskal_wallis(values, groups) -> RankTestResult:
    """Kruskal-Wallis H test of k independent groups (tie-corrected, chi-square with
    k - 1 df; :func:`scipy.stats.kruskal`).

    Parameters
    ----------
    values : array_like of float
        Observations.
    groups : array_like
        Group label of each observation (at least 2 groups).

    Returns
    -------
    RankTestResult
        ``statistic`` = H, effect size epsilon squared ``H / (n - 1)``.
    """
    y, codes, labels = _grouped_values(values, groups)
    if len(labels) < 2:
        raise ValueError("Kruskal-Wallis needs at least 2 groups")
    y = _on_rank_grid(y)[0]
    parts = [y[codes == i] for i in range(len(labels))]
    n = int(sum(x.size for x in parts))
    df = float(len(parts) - 1)
    both = np.concatenate(parts)
    if np.all(both == both[0]):
        return RankTestResult("kruskal_wallis", n, math.nan, df, None, math.nan,
                              "epsilon_squared", math.nan,
                              "not computable (all values equal)")
    res = sps.kruskal(*parts)
    h = float(res.statistic)
    return RankTestResult("kruskal_wallis", n, h, df, None, float(res.pvalue),
                          "epsilon_squared", h / (n - 1), "chi-square approximation")


def wilcoxon_signed_rank(a, b) -> RankTestResult:
    """Wilcoxon signed-rank test of paired samples, ``d = a - b``, two-sided.

    Differences within ``DIFFERENCE_RESOLUTION`` of the largest |value| of a zero (or of
    each other) are rounding, not data: they are snapped to that grid before zeros and
    ties are found. Zero differences are left out (the ``wilcox`` convention of R's
    ``wilcox.test`` and SPSS) and counted in ``n_zero``; the method is then chosen on the
    nonzero differences (SciPy's ``method='auto'`` counts the zeros too, so with 14-17
    pairs and a few zeros it would take the normal approximation where this is exact).

    Parameters
    ----------
    a, b : array_like of float
        Paired measurements, same length (>= 1).

    Returns
    -------
    RankTestResult
        ``statistic`` = T+; p from :func:`scipy.stats.wilcoxon` on the nonzero
        differences: exact without ties up to :data:`EXACT_SIGNED_RANK_MAX_N` of them,
        over all sign permutations with ties up to :data:`PERMUTATION_SIGNED_RANK_MAX_N`,
        otherwise
        the normal approximation with tie and continuity corrections (``z`` reported);
        effect size the matched-pairs rank-biserial ``(T+ - T-) / (T+ + T-)``.
    """
    a = _finite_vector(a, "a")
    b = _finite_vector(b, "b")
    if a.size != b.size:
        raise ValueError(f"a ({a.size}) and b ({b.size}) must have the same length")
    if a.size < 1:
        raise ValueError("a signed-rank test needs at least 1 pair")
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))))
    step = DIFFERENCE_RESOLUTION * scale
    d = a - b
    if step > 0:  # the grid of the values compared, not of their differences
        d = np.round(d / step) * step
    nonzero = d[d != 0]
    m, n_zero = int(nonzero.size), int(a.size - nonzero.size)
    if m == 0:
        return RankTestResult("wilcoxon_signed_rank", int(a.size), 0.0, None, None,
                              math.nan, "rank_biserial", math.nan,
                              "not computable (no nonzero difference)", n_zero)
    ranks = sps.rankdata(np.abs(nonzero))
    t_plus = float(np.sum(ranks[nonzero > 0]))
    total = m * (m + 1) / 2.0
    r = (2.0 * t_plus - total) / total
    ties = _tie_term(np.abs(nonzero))
    # the zeros are dropped before ranking, so without ties among the rest the null
    # distribution is the plain signed-rank one of m values: exact (m = 1 included)
    if ties == 0.0 and m <= EXACT_SIGNED_RANK_MAX_N:
        method, how = "exact", "exact"
    elif m <= PERMUTATION_SIGNED_RANK_MAX_N:
        method, how = sps.PermutationMethod(n_resamples=np.inf), "exact (all sign permutations)"
    else:
        method, how = "asymptotic", "normal approximation"
    p = float(sps.wilcoxon(nonzero, zero_method="wilcox", correction=True,
                           alternative="two-sided", method=method).pvalue)
    z = None
    if how == "normal approximation":
        var = m * (m + 1) * (2 * m + 1) / 24.0 - ties / 48.0
        z = _continuity_z(t_plus - total / 2.0, math.sqrt(var))
    return RankTestResult("wilcoxon_signed_rank", int(a.size), t_plus, None, z, min(p, 1.0),
                          "rank_biserial", r, how, n_zero)


def friedman_test(blocks) -> RankTestResult:
    """Friedman test of k related samples (tie-corrected chi-square with k - 1 df;
    :func:`scipy.stats.friedmanchisquare`).

    Parameters
    ----------
    blocks : array_like of float, shape (n, k)
        One row per block (participant), one column per condition; n >= 2, k >= 3.

    Returns
    -------
    RankTestResult
        ``statistic`` = Friedman's chi-square, effect size Kendall's W
        ``chi2 / (n (k - 1))``.
    """
    x = np.asarray(blocks, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 3 or x.shape[0] < 2:
        raise ValueError("Friedman needs an (n, k) array with n >= 2 blocks and k >= 3 "
                         "conditions")
    if not np.all(np.isfinite(x)):
        raise ValueError("blocks must be finite")
    n, k = x.shape
    df = float(k - 1)
    x = _on_rank_grid(x)[0]
    if np.all(x == x[:, :1]):  # no block orders its conditions
        return RankTestResult("friedman", n, math.nan, df, None, math.nan, "kendalls_w",
                              math.nan, "not computable (no block varies)")
    res = sps.friedmanchisquare(*x.T)
    chi2 = float(res.statistic)
    return RankTestResult("friedman", n, chi2, df, None, float(res.pvalue), "kendalls_w",
                          chi2 / (n * (k - 1)), "chi-square approximation")


# ---------------------------------------------------------------------------
# Linear mixed model
# ---------------------------------------------------------------------------

def _moment_start(y: np.ndarray, exog: np.ndarray, groups: np.ndarray):
    """Start values of a random-intercept fit: the OLS fixed effects and the moment
    (one-way ANOVA, unbalanced n0) estimate of the ratio random-intercept variance /
    residual variance of the OLS residuals, floored at 1e-4 (the optimizer may still
    go to the boundary; it starts inside).

    Returns
    -------
    statsmodels ``MixedLMParams``.
    """
    from statsmodels.regression.mixed_linear_model import MixedLMParams

    beta = np.linalg.lstsq(exog, y, rcond=None)[0]
    resid = y - exog @ beta
    n_i = np.bincount(groups).astype(np.float64)
    n, g = float(resid.size), n_i.size
    mean_i = np.bincount(groups, weights=resid) / n_i
    ss_between = float(np.sum(n_i * (mean_i - resid.mean()) ** 2))
    ss_within = float(np.sum((resid - mean_i[groups]) ** 2))
    df_within = n - g - exog.shape[1] + 1
    ratio = 1.0
    if g > 1 and df_within > 0 and ss_within > 0:
        ms_within = ss_within / df_within
        n0 = (n - float(np.sum(n_i ** 2)) / n) / (g - 1)
        ratio = max((ss_between / (g - 1) - ms_within) / n0 / ms_within, 1e-4)
    return MixedLMParams.from_components(fe_params=beta, cov_re=np.array([[ratio]]))


_BOUNDARY_MESSAGE = "on the boundary"
_RETRY_MESSAGE = "Retrying MixedLM"


@dataclass(frozen=True)
class _FactorDesign:
    """The long data of a one-factor model with a subject (cluster) column."""

    y: np.ndarray
    exog: np.ndarray
    """Intercept plus treatment dummies against the first sorted level (the factor's,
    then each covariate's)."""
    codes: np.ndarray
    levels: list
    terms: list[str]
    subject_codes: np.ndarray
    subjects: list
    covariate_columns: dict = field(default_factory=dict)
    """Covariate -> the ``exog`` column indices of its contrasts."""


def _sorted_levels(values: pd.Series) -> tuple[np.ndarray, list]:
    codes, levels = pd.factorize(values, sort=True)
    return np.asarray(codes), list(levels.tolist() if hasattr(levels, "tolist") else levels)


def _factor_design(frame: pd.DataFrame, outcome: str, factor: str, subject: str,
                   covariates: Sequence[str] = ()) -> _FactorDesign:
    """``outcome ~ C(factor) + C(covariate) + ...``'s design (treatment coding, levels
    sorted) with the subjects; ValueError for a missing column or value, fewer than 2
    levels or 2 subjects, a covariate with one level, or a rank-deficient design (a
    covariate confounded with the factor)."""
    if not isinstance(frame, pd.DataFrame):
        raise ValueError("frame must be a pandas DataFrame")
    covariates = list(covariates)
    columns = [outcome, factor, subject, *covariates]
    for col in columns:
        if col not in frame.columns:
            raise ValueError(f"column {col!r} not in frame")
    if len(set(columns)) != len(columns):
        raise ValueError("outcome, factor, subject and covariates must be different columns")
    data = frame[columns]
    if data.isna().to_numpy().any():
        raise ValueError(f"{', '.join(columns)} must not contain missing values")
    y = _finite_vector(data[outcome].to_numpy(), outcome)
    codes, levels = _sorted_levels(data[factor])
    if len(levels) < 2:
        raise ValueError(f"factor {factor!r} needs at least 2 levels")
    subj_codes, subjects = _sorted_levels(data[subject])
    if len(subjects) < 2:
        raise ValueError(f"subject {subject!r} needs at least 2 distinct values")
    blocks = [np.ones((y.size, 1))]
    terms = ["Intercept"]
    covariate_columns = {}
    for name, (cc, cl) in [(factor, (codes, levels)),
                           *((c, _sorted_levels(data[c])) for c in covariates)]:
        if len(cl) < 2:  # (the factor's own levels were checked above)
            raise ValueError(f"covariate {name!r} needs at least 2 levels")
        start = sum(b.shape[1] for b in blocks)
        blocks.append((cc[:, None] == np.arange(1, len(cl))[None, :]).astype(float))
        terms += [f"{name}[T.{lev}]" for lev in cl[1:]]
        if name != factor:
            covariate_columns[name] = list(range(start, start + len(cl) - 1))
    exog = np.hstack(blocks)
    if covariates and np.linalg.matrix_rank(exog) < exog.shape[1]:
        raise ValueError(f"the design of {factor!r} with {', '.join(map(repr, covariates))} "
                         "is rank deficient (a covariate's levels confounded with the "
                         "factor's or each other's)")
    return _FactorDesign(y, exog, codes, levels, terms, subj_codes, list(subjects),
                         covariate_columns)


RANDOM_INTERCEPT_GAIN_TOL = 1e-12
"""Gain in log-likelihood per observation below which the random-intercept fits
(:func:`random_intercept_ml`, :func:`random_intercept_fit`) keep the boundary gamma = 0,
the linear model: rounding, not a random intercept (a gain, unlike the log-likelihood
itself, does not depend on the units of y; the tolerance is at least 1e-10 in all)."""

RESIDUAL_FLOOR = 1e-20
"""A residual quadratic form below this fraction of y's total sum of squares, or below
(100 eps)^2 y'y, is rounding: X (or X and the groups) fit y exactly. (Rounding leaves
about eps^2 cond(X)^2 of the total, and eps^2 |y|^2 per row when y has a large mean; a
model that explains all but 1e-12 of y's variance is still a model.)"""


@dataclass(frozen=True)
class _GroupSums:
    """One pass over the rows of a random-intercept model: per-group sizes and means, the
    within-group scatter (no cancellation), the within-group residual sum of squares,
    and the inputs again."""

    y: np.ndarray
    x: np.ndarray
    g: np.ndarray
    n_i: np.ndarray
    x_bar: np.ndarray
    y_bar: np.ndarray
    w_xx: np.ndarray
    w_xy: np.ndarray
    within_rss: float
    """The gamma -> infinity limit of r'V^-1 r (y and X centred within groups)."""
    between_rank: int
    """Columns of X that vary between groups only: p - rank(W_xx)."""
    floor: float
    """Below this, a residual quadratic form is rounding (:data:`RESIDUAL_FLOOR`)."""

    def gls(self, gamma: float):
        """(X'V^-1 X, b, the group means of r = y - X b, r'V^-1 r) at ``gamma``; None when
        X'V^-1 X is singular."""
        c = self.n_i / (1.0 + gamma * self.n_i)
        a = self.w_xx + (self.x_bar * c[:, None]).T @ self.x_bar
        b = self.w_xy + (self.x_bar * c[:, None]).T @ self.y_bar
        try:
            beta = np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            return None
        r = self.y - self.x @ beta
        r_bar = np.bincount(self.g, weights=r) / self.n_i
        q = float(np.sum((r - r_bar[self.g]) ** 2) + np.sum(c * r_bar ** 2))
        return a, beta, r_bar, q

    def llf(self, gamma: float, reml: bool) -> float:
        """The profile log-likelihood (ML or REML) at ``gamma``; NaN where it is not
        defined (a singular X'V^-1 X, or a residual form that is rounding)."""
        fit = self.gls(gamma)
        if fit is None or not fit[3] > self.floor:
            return math.nan
        a, _, _, q = fit
        n, p = self.y.size, self.x.shape[1]
        dof = n - p if reml else n
        out = dof * math.log(2.0 * math.pi * q / dof) + float(np.sum(np.log1p(gamma * self.n_i)))
        if reml:
            sign, logdet = np.linalg.slogdet(a)
            if not sign > 0:
                return math.nan
            out += logdet
        return -0.5 * (out + dof)


def _group_sums(y: np.ndarray, exog: np.ndarray, groups: np.ndarray) -> _GroupSums | None:
    """:class:`_GroupSums` of the data; None when the data are not finite or X has not
    full column rank."""
    y = np.asarray(y, dtype=np.float64)
    x = np.asarray(exog, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] != y.size:
        raise ValueError("exog must be a 2-D array with one row per observation")
    if (y.size == 0 or not (np.all(np.isfinite(y)) and np.all(np.isfinite(x)))
            or np.linalg.matrix_rank(x) < x.shape[1]):
        return None
    _, g = np.unique(np.asarray(groups).ravel(), return_inverse=True)
    g = np.asarray(g).ravel()
    n_i = np.bincount(g).astype(np.float64)
    x_bar = np.stack([np.bincount(g, weights=c) for c in x.T], axis=1) / n_i[:, None]
    y_bar = np.bincount(g, weights=y) / n_i
    xc, yc = x - x_bar[g], y - y_bar[g]
    within = yc - xc @ np.linalg.lstsq(xc, yc, rcond=None)[0]
    w_xx = xc.T @ xc
    total = float(np.sum((y - y.mean()) ** 2))
    floor = max(RESIDUAL_FLOOR * total, (100.0 * np.finfo(float).eps) ** 2 * float(y @ y))
    return _GroupSums(y, x, g, n_i, x_bar, y_bar, w_xx, xc.T @ yc, float(within @ within),
                      x.shape[1] - int(np.linalg.matrix_rank(w_xx)), floor)


def _profile_maximum(sums: _GroupSums, reml: bool) -> tuple[float, float]:
    """(maximum of the profile log-likelihood, gamma at it) by the search
    :func:`random_intercept_ml` describes; NaN (both) when there is none, gamma NaN when
    gamma is not identified."""
    from scipy.optimize import minimize_scalar

    nan = (math.nan, math.nan)

    def llf(gamma: float) -> float:
        return sums.llf(gamma, reml)

    at_zero = llf(0.0)
    if not math.isfinite(at_zero):
        return nan
    n_i = sums.n_i
    # REML spends one between-group degree of freedom per column that varies between
    # groups only: with no group left over, its profile is flat (gamma not identified)
    if (np.all(n_i == 1) or n_i.size == 1
            or (reml and n_i.size - sums.between_rank <= 0)):
        return at_zero, math.nan
    if not sums.within_rss > sums.floor:
        return nan  # y constant within groups beyond X: l grows as gamma -> infinity
    log_grid = list(np.round(np.arange(-100, 61) / 10.0, 1))
    values = [llf(10.0 ** t) for t in log_grid]
    while log_grid[-1] < 16.0 and math.isfinite(values[-1]) and values[-1] >= values[-2]:
        log_grid.append(round(log_grid[-1] + 0.1, 1))
        values.append(llf(10.0 ** log_grid[-1]))
    v = np.array(values)
    finite = np.isfinite(v)
    last = len(v) - 1
    peaks = [k for k in np.flatnonzero(finite)
             if (k == 0 or not finite[k - 1] or v[k] >= v[k - 1])
             and (k == last or not finite[k + 1] or v[k] >= v[k + 1])]
    best = (at_zero, 0.0)
    for k in peaks:
        candidates = [(float(v[k]), 10.0 ** log_grid[k])]
        fit = minimize_scalar(lambda t: -llf(10.0 ** t),
                              bounds=(log_grid[max(k - 1, 0)], log_grid[min(k + 1, last)]),
                              method="bounded", options={"xatol": 1e-10})
        if np.isfinite(fit.fun):
            candidates.append((-float(fit.fun), 10.0 ** float(fit.x)))
        best = max([best, *candidates])
    if best[0] - at_zero <= RANDOM_INTERCEPT_GAIN_TOL * max(sums.y.size, 100):
        return at_zero, 0.0
    return best


def random_intercept_ml(y: np.ndarray, exog: np.ndarray, groups: np.ndarray
                        ) -> tuple[float, float]:
    """Maximum-likelihood fit of the random-intercept model ``y = X b + u_group + e``
    (u ~ N(0, tau^2), e ~ N(0, sigma^2)) by its exact profile likelihood in the variance
    ratio gamma = tau^2 / sigma^2 >= 0; returns (maximum log-likelihood, gamma at it).

    For each gamma, b and sigma^2 have closed forms: with V_i = I + gamma J per group of
    n_i rows, V_i^-1 = I - gamma / (1 + gamma n_i) J and log det V_i = log(1 + gamma n_i),
    so X'V^-1 X = W_xx + sum_i n_i / (1 + gamma n_i) xbar_i xbar_i' (W the within-group
    scatter: no cancellation), b = (X'V^-1 X)^-1 X'V^-1 y, sigma^2 = r'V^-1 r / N and
    l(gamma) = -(N log(2 pi sigma^2) + sum_i log(1 + gamma n_i) + N) / 2, the
    likelihood statsmodels' ``MixedLM(reml=False)`` maximises (the same constants). l is
    evaluated at 0 (the OLS log-likelihood) and on a grid of log10 gamma from -10 in steps
    of 0.1, to 6 and on while l still rises (to 16 at most), and bounded Brent refines
    every local maximum of the grid (the profile can have two peaks, e.g. a covariate
    whose within- and between-group slopes differ); the best is kept, and gamma = 0 unless
    it gains more than :data:`RANDOM_INTERCEPT_GAIN_TOL` per observation. A deterministic
    search with no start values (statsmodels' optimizers stop short of the maximum on some
    of the study's cells). Each evaluation costs O(N p) after one pass over the rows,
    against statsmodels' loop over the groups per iteration.

    Returns
    -------
    (log-likelihood, gamma). NaN (both) when the data are not finite, X has not full column
    rank (X'V^-1 X is then singular), X fits y exactly, or the likelihood has no maximum:
    y is constant within groups beyond X (the within-group residuals vanish, l grows
    without bound as gamma -> infinity). gamma NaN, with the OLS likelihood, when every
    group has one row or there is one group (gamma is not identified).

    References
    ----------
    Searle, Casella & McCulloch (1992), *Variance Components*, ch. 3 and 6 (the balanced
    and unbalanced one-way model); Bates et al. (2015), *J. Stat. Softw.* 67(1) (the
    profiled likelihood).
    """
    sums = _group_sums(y, exog, groups)
    return (math.nan, math.nan) if sums is None else _profile_maximum(sums, reml=False)


@dataclass(frozen=True)
class RandomInterceptFit:
    """An exact profile fit of the random-intercept model (:func:`random_intercept_fit`).

    Attributes
    ----------
    log_likelihood : float
        The maximised (restricted) log-likelihood.
    gamma : float
        Variance ratio tau^2 / sigma^2 at the maximum (0 on the boundary).
    fe_params : numpy.ndarray
        GLS fixed effects at gamma.
    scale : float
        sigma^2 = r'V^-1 r / (N - p) (REML) or / N (ML).
    cov_fe : numpy.ndarray
        Covariance of the fixed effects. Inside (gamma > 0): their block of the inverse of
        minus the Hessian of the profile log-likelihood in (b, gamma), as statsmodels'
        ``MixedLMResults.cov_params()`` (its observed b-gamma cross terms included). On the
        boundary (gamma = 0, held there, not estimated): the inverse of minus the b block
        alone, sigma^2 (X'X)^-1, the linear model's. (So the SEs jump by the cross terms
        as gamma leaves 0.)
    hessian : numpy.ndarray
        That Hessian, (p + 1) x (p + 1), gamma last.
    """

    log_likelihood: float
    gamma: float
    fe_params: np.ndarray
    scale: float
    cov_fe: np.ndarray
    hessian: np.ndarray

    @property
    def random_intercept_variance(self) -> float:
        """tau^2 = gamma sigma^2."""
        return self.gamma * self.scale


def _profile_hessian(sums: _GroupSums, gamma: float, reml: bool, xtvix: np.ndarray,
                     r_bar: np.ndarray, rvir: float) -> np.ndarray:
    """Hessian of the profile log-likelihood (sigma^2 profiled out) in (b, gamma) at the
    GLS b for ``gamma`` (``xtvix`` = X'V^-1 X, ``r_bar`` the group means of the residuals,
    ``rvir`` = r'V^-1 r there: :meth:`_GroupSums.gls`): statsmodels' ``MixedLM.hessian``
    for a random intercept (one random effect, no variance components) in closed form.
    With V_i^-1 1 = s_i 1, s_i = 1 / (1 + gamma n_i), and the group sums S_x,i = X_i'1,
    S_r,i = r_i'1, every term of its loop over the groups is a sum over the groups of
    powers of s_i times these."""
    n_i = sums.n_i
    n, p = sums.x.shape
    s = 1.0 / (1.0 + gamma * n_i)
    s_x = sums.x_bar * n_i[:, None]
    s_r = r_bar * n_i
    fac = n - p if reml else n
    hess_fe = -fac * xtvix / rvir
    hess_fere = -fac * ((s ** 2 * s_r) @ s_x) / rvir
    b = float(np.sum((s * s_r) ** 2))
    d = float(np.sum(2.0 * n_i * s ** 3 * s_r ** 2))
    hess_re = float(np.sum((s * n_i) ** 2)) / 2.0 - 0.5 * fac * (d / rvir - b * b / rvir ** 2)
    if reml:
        xtax = (s_x * (s ** 2)[:, None]).T @ s_x
        f = 2.0 * (s_x * (n_i * s ** 3)[:, None]).T @ s_x
        ql = np.linalg.solve(xtvix, xtax)
        hess_re += 0.5 * (float(np.sum(ql.T * ql)) - float(np.trace(np.linalg.solve(xtvix, f))))
    hess = np.empty((p + 1, p + 1))
    hess[:p, :p] = hess_fe
    hess[:p, p] = hess_fere
    hess[p, :p] = hess_fere
    hess[p, p] = hess_re
    return hess


def random_intercept_fit(y: np.ndarray, exog: np.ndarray, groups: np.ndarray, *,
                         reml: bool = True) -> RandomInterceptFit | None:
    """Exact (REML or ML) fit of the random-intercept model ``y = X b + u_group + e``.

    gamma maximises the profile likelihood by the deterministic search of
    :func:`random_intercept_ml` (REML adds ``log det X'V^-1 X`` and uses N - p for N, the
    restricted likelihood statsmodels' ``MixedLM(reml=True)`` reports); b, sigma^2 and
    tau^2 = gamma sigma^2 follow in closed form, and the fixed effects' covariance is
    statsmodels' (the inverse of minus the Hessian in (b, gamma), :func:`_profile_hessian`;
    see :class:`RandomInterceptFit` for the boundary), so the estimates are statsmodels' at
    the exact maximum instead of at an optimizer's stopping point, at O(N p) per
    evaluation instead of a Python loop over the groups.

    Returns
    -------
    RandomInterceptFit (``cov_fe`` NaN when the Hessian is singular), or None when the
    model has no estimate to give: the data are not finite, X is rank deficient, X (with
    the groups) fits y exactly, the likelihood has no maximum (y constant within groups
    beyond X), or gamma is not identified (one row per group, one group, or, for REML, no
    more groups than columns varying between groups only).
    """
    sums = _group_sums(y, exog, groups)
    if sums is None:
        return None
    llf, gamma = _profile_maximum(sums, reml)
    if not (math.isfinite(llf) and math.isfinite(gamma)):
        return None
    xtvix, beta, r_bar, q = sums.gls(gamma)  # (solved at this gamma in the search)
    n, p = sums.x.shape
    hess = _profile_hessian(sums, gamma, reml, xtvix, r_bar, q)
    try:
        # on the boundary gamma is held at 0, not estimated: b's block alone
        cov = np.linalg.inv(-hess)[:p, :p] if gamma > 0 else np.linalg.inv(-hess[:p, :p])
    except np.linalg.LinAlgError:  # an estimate without SEs: not a clean fit
        cov = np.full((p, p), math.nan)
    return RandomInterceptFit(log_likelihood=llf, gamma=gamma, fe_params=beta,
                              scale=q / (n - p if reml else n), cov_fe=cov, hessian=hess)


def mixed_model_interaction_lrt(frame: pd.DataFrame, outcome: str, factor: str,
                                covariate: str, subject: str) -> ChiSquareTest:
    """Likelihood-ratio test of the factor x covariate interaction in the random-intercept
    model: ``outcome ~ C(factor) * C(covariate)`` against ``outcome ~ C(factor) +
    C(covariate)``, both ``+ (1 | subject)`` and fitted by maximum likelihood
    (:func:`random_intercept_ml`; REML likelihoods of models with different fixed effects
    are not comparable).

    The model with the interaction has one mean per (factor, covariate) cell the rows
    hold; its df is the number of those cells minus the additive model's parameters. A small
    p says the factor's effect differs between the covariate's levels, so the additive
    model's factor test averages effects that differ.

    Returns
    -------
    ChiSquareTest
        ``term`` = ``"factor:covariate"``, ``chi2`` = 2 (l_full - l_additive) (clipped at
        0), ``df``, ``p`` (upper-tail chi-square); chi2 and p NaN when a likelihood has no
        maximum (:func:`random_intercept_ml`), the full maximum ends clearly below the
        additive one (rounding in a nearly singular design), or df is 0 (no cell adds
        information).

    Raises
    ------
    ValueError
        As :func:`mixed_model_random_intercept` with ``covariates=(covariate,)``.
    """
    design = _factor_design(frame, outcome, factor, subject, (covariate,))
    # with the interaction the model holds one mean per observed (factor, covariate) cell:
    # cell-mean dummies span it (rows of the additive design are equal within a cell)
    _, cell = np.unique(design.exog, axis=0, return_inverse=True)
    cell = np.asarray(cell).ravel()
    full = np.eye(int(cell.max()) + 1)[cell]
    df = full.shape[1] - design.exog.shape[1]  # (the additive design has full rank)
    term = f"{factor}:{covariate}"
    if df == 0:
        return ChiSquareTest(term, math.nan, 0, math.nan)
    additive, _ = random_intercept_ml(design.y, design.exog, design.subject_codes)
    interacting, _ = random_intercept_ml(design.y, full, design.subject_codes)
    lr = 2.0 * (interacting - additive)
    # the additive model is the full one with the interaction at 0: a full maximum clearly
    # below it is a failure (a tiny negative LR is rounding)
    if not math.isfinite(lr) or lr < -1e-6 * max(1.0, abs(additive)):
        return ChiSquareTest(term, math.nan, df, math.nan)
    chi2 = max(0.0, lr)
    return ChiSquareTest(term, chi2, df, float(sps.chi2.sf(chi2, df)))


def _wald_chi2(beta: np.ndarray, cov: np.ndarray, columns: Sequence[int]) -> float:
    """``b' V^-1 b`` over ``columns`` of ``beta`` (NaN for a singular ``V``)."""
    idx = list(columns)
    try:
        return float(beta[idx] @ np.linalg.solve(cov[np.ix_(idx, idx)], beta[idx]))
    except np.linalg.LinAlgError:
        return math.nan


@dataclass(frozen=True)
class _MixedEstimates:
    """What a random-intercept fit reports, whichever method made it."""

    fe_params: np.ndarray
    cov_fe: np.ndarray
    random_intercept_variance: float
    scale: float
    log_likelihood: float


PROFILE_BOUNDARY_MESSAGE = ("the random-intercept variance is estimated at 0, on the boundary "
                            "of the parameter space: the fixed effects' covariance is the "
                            "linear model's")
PROFILE_NO_FIT_MESSAGE = ("the model has no estimate: the variance ratio is not identified, "
                          "the likelihood has no maximum, or X fits y exactly "
                          "(stats.random_intercept_fit)")
HESSIAN_MESSAGE = ("The Hessian matrix at the estimated parameter values is not positive "
                   "definite.")


def _mixed_fit(method: str, y: np.ndarray, exog: np.ndarray, groups: np.ndarray, reml: bool
               ) -> tuple[str, _MixedEstimates | None, tuple[str, ...], bool]:
    """One method's random-intercept fit: (method, estimates or None, messages, clean)."""
    n_fe = exog.shape[1]
    if method == "profile":
        fit = random_intercept_fit(y, exog, groups, reml=reml)
        if fit is None:
            return method, None, (PROFILE_NO_FIT_MESSAGE,), False
        messages = [PROFILE_BOUNDARY_MESSAGE] if fit.gamma == 0 else []
        # (gamma held at 0: its own second derivative is not a maximum's, and not asked)
        diag = np.diag(fit.hessian)[:n_fe if fit.gamma == 0 else None]
        if np.any(diag >= 0):
            messages.append(HESSIAN_MESSAGE)
        if not np.all(np.isfinite(fit.cov_fe)):
            messages.append("the Hessian is singular: no standard errors")
        est = _MixedEstimates(fit.fe_params, fit.cov_fe, fit.random_intercept_variance,
                              fit.scale, fit.log_likelihood)
        clean = not np.any(diag >= 0) and bool(np.all(np.diag(fit.cov_fe) > 0))
        return method, est, tuple(messages), clean
    from statsmodels.regression.mixed_linear_model import MixedLM
    from statsmodels.tools.sm_exceptions import ConvergenceWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = MixedLM(y, exog, groups=groups, exog_re=np.ones((y.size, 1)))
            res = model.fit(start_params=_moment_start(y, exog, groups), reml=reml,
                            method=method)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            return method, None, (f"{type(exc).__name__}: {exc}",), False
    messages = tuple(str(w.message) for w in caught)
    bad = [str(w.message) for w in caught
           if issubclass(w.category, ConvergenceWarning)
           and _BOUNDARY_MESSAGE not in str(w.message)
           and _RETRY_MESSAGE not in str(w.message)]
    clean = bool(res.converged) and not bad and bool(np.all(np.isfinite(res.bse_fe)))
    est = _MixedEstimates(np.asarray(res.fe_params, dtype=np.float64),
                          np.asarray(res.cov_params(), dtype=np.float64)[:n_fe, :n_fe],
                          float(np.asarray(res.cov_re)[0, 0]), float(res.scale), float(res.llf))
    return method, est, messages, clean


def mixed_model_random_intercept(frame: pd.DataFrame, outcome: str, factor: str, subject: str,
                                 *, reml: bool = True, confidence: float = 0.95,
                                 methods: Sequence[str] = ("profile", "lbfgs", "powell", "nm",
                                                           "bfgs"),
                                 covariates: Sequence[str] = (), lrt: bool = True,
                                 ) -> MixedModelResult:
    """Random-intercept model ``outcome ~ C(factor) + (1 | subject)`` (REML by default),
    or with ``covariates`` ``outcome ~ C(factor) + C(covariate) + ... + (1 | subject)``.

    The design is built explicitly (intercept plus treatment dummies against the first
    sorted level of the factor, then of each covariate), which is the model of that
    formula. With covariates the factor's Wald test is adjusted for them (its contrasts
    compare levels within a covariate level, under the additive model), and each
    covariate gets its own joint Wald test (``covariate_tests``).

    The fit is deterministic. Each method in ``methods`` is tried in turn until one
    converges with a negative-definite Hessian diagonal:

    - ``"profile"`` (first by default): :func:`random_intercept_fit`, the exact maximum of
      the profile likelihood, with statsmodels' estimates and covariance in closed form
      (they agree with ``MixedLM``'s at the same parameters to rounding). At the boundary
      (variance 0) the fixed effects' covariance is the linear model's, sigma^2 (X'X)^-1
      (gamma is held there, not estimated), and a message says so. When the model has no
      estimate (the variance ratio not identified, no maximum, an exact fit: see
      :func:`random_intercept_fit`) no other method is tried (an optimizer would stop
      somewhere arbitrary, statsmodels' even with ``converged`` set) and the estimates
      are NaN. When its Hessian is not negative definite on the diagonal, the next
      method is tried.
    - statsmodels ``MixedLM.fit(method=...)`` optimizers, started from the OLS fixed effects
      and the one-way ANOVA (moment) estimate of the variance ratio
      (:func:`_moment_start`; statsmodels' default start, a ratio of 1, sends L-BFGS to the
      singular boundary when the ICC is small). Their warnings are captured, never
      raised; the "MLE may be on the boundary" warning (statsmodels emits it for any
      variance below 0.01) is reported but does not by itself mean non-convergence.

    Parameters
    ----------
    frame : pandas.DataFrame
        Long data, one row per observation; the three columns must have no missing
        values (drop them beforehand, explicitly).
    outcome, factor, subject : str
        Column names of the response, the fixed factor and the subject identifier.
    covariates : sequence of str
        Further fixed factors (treatment-coded), no missing values either.
    lrt : bool, default True
        Also test the random intercept (:func:`random_intercept_lrt`, an ML profile fit);
        False leaves ``lrt_chi2`` and ``lrt_p`` NaN.
    reml : bool, default True
        Restricted maximum likelihood (True) or ML.
    confidence : float, default 0.95
        Level of the Wald confidence intervals.
    methods : sequence of str
        ``"profile"`` and optimizers passed to ``MixedLM.fit(method=...)``, tried in order.

    Returns
    -------
    MixedModelResult
        Fixed effects with Wald z tests, variance components, ICC, and the joint
        Wald chi-square of the factor. If no method produced a clean fit, the
        first successful fit is returned with ``converged=False``; if the profile fit
        found that the model has no estimate (no optimizer is then tried) or every
        optimizer raised, estimates are NaN and ``converged=False``.
    """
    confidence = _check_confidence(confidence)
    design = _factor_design(frame, outcome, factor, subject, covariates)
    if not methods:
        raise ValueError("methods must name at least one method")
    y, exog, levels, terms = design.y, design.exog, design.levels, design.terms
    subj_codes, subjects = design.subject_codes, design.subjects
    factor_columns = range(1, len(levels))

    fits = []
    for method in methods:
        fits.append(_mixed_fit(method, y, exog, subj_codes, reml))
        if fits[-1][3]:  # converged cleanly
            break
        if method == "profile" and fits[-1][1] is None:
            break  # no estimate exists: an optimizer would only stop somewhere arbitrary

    chosen = next((f for f in fits if f[3]), None) or next((f for f in fits if f[1] is not None),
                                                          None)
    level_ref = levels[0]
    n_obs, n_groups = int(y.size), len(subjects)
    if chosen is None:
        nan = math.nan
        effects = tuple(FixedEffect(t, nan, nan, nan, nan, nan, nan) for t in terms)
        all_msgs = tuple(f"{m}: {msg}" for m, _, msgs, _ in fits for msg in msgs)
        return MixedModelResult(outcome=outcome, factor=factor, subject=subject,
                                reference_level=level_ref, fixed_effects=effects,
                                random_intercept_variance=nan, residual_variance=nan, icc=nan,
                                n_obs=n_obs, n_groups=n_groups, converged=False,
                                method=",".join(m for m, *_ in fits), reml=reml,
                                log_likelihood=nan,
                                wald_chi2=nan, wald_df=len(levels) - 1, wald_p=nan,
                                warnings=all_msgs, covariate_tests=tuple(
                                    ChiSquareTest(c, nan, len(cols), nan)
                                    for c, cols in design.covariate_columns.items()))

    method, res, _, clean = chosen
    messages = tuple(f"{m}: {msg}" for m, _, msgs, _ in fits for msg in msgs)
    beta, cov = res.fe_params, res.cov_fe
    se = np.sqrt(np.diag(cov))
    z_crit = float(sps.norm.ppf(0.5 + confidence / 2.0))
    effects = []
    for term, b, s in zip(terms, beta, se, strict=True):
        z = b / s
        effects.append(FixedEffect(term=term, estimate=float(b), std_error=float(s),
                                   z=float(z), p=float(2.0 * sps.norm.sf(abs(z))),
                                   ci_low=float(b - z_crit * s), ci_high=float(b + z_crit * s)))
    wald = _wald_chi2(beta, cov, factor_columns)
    wald_df = len(levels) - 1
    covariate_tests = []
    for name, cols in design.covariate_columns.items():
        chi2 = _wald_chi2(beta, cov, cols)
        covariate_tests.append(ChiSquareTest(name, chi2, len(cols), float(sps.chi2.sf(chi2, len(cols)))
                                        if math.isfinite(chi2) else math.nan))
    var_re, scale = res.random_intercept_variance, res.scale
    lrt_chi2, lrt_p = (random_intercept_lrt(y, exog, subj_codes) if lrt
                       else (math.nan, math.nan))
    return MixedModelResult(outcome=outcome, factor=factor, subject=subject,
                            reference_level=level_ref, fixed_effects=tuple(effects),
                            random_intercept_variance=var_re, residual_variance=scale,
                            icc=var_re / (var_re + scale), n_obs=n_obs, n_groups=n_groups,
                            converged=clean, method=method, reml=reml,
                            log_likelihood=res.log_likelihood, wald_chi2=wald, wald_df=wald_df,
                            wald_p=float(sps.chi2.sf(wald, wald_df)) if math.isfinite(wald)
                            else math.nan,
                            warnings=messages, lrt_chi2=lrt_chi2, lrt_p=lrt_p,
                            covariate_tests=tuple(covariate_tests))


def random_intercept_lrt(y: np.ndarray, exog: np.ndarray, groups: np.ndarray
                         ) -> tuple[float, float]:
    """Likelihood-ratio test of a random intercept: the mixed model ``y = X b + u_group +
    e`` against the linear model ``y = X b + e`` (same fixed effects), both by maximum
    likelihood (the mixed one by :func:`random_intercept_ml`).

    LR = 2 (l_mixed - l_OLS), clipped at 0. Under H0 the variance sits on the boundary of
    its space, so LR follows the 50:50 mixture of chi-square(0) and chi-square(1) (Self &
    Liang, 1987, JASA 82, 605-610; Stram & Lee, 1994, Biometrics 50, 1171-1177): p =
    0.5 P(chi2_1 > LR), and 1 when LR = 0.

    Returns
    -------
    (LR, p): (0, 1) when the maximum is on the boundary gamma = 0 or gamma is not identified
    (one row per group); NaN when the mixed model's likelihood has no maximum or cannot be
    computed (see :func:`random_intercept_ml`) or, by rounding in a nearly singular design,
    ends clearly below the linear model's (which it contains at variance 0).
    """
    y = np.asarray(y, dtype=float)
    beta, *_ = np.linalg.lstsq(exog, y, rcond=None)
    rss = float(np.sum((y - exog @ beta) ** 2))
    n = y.size
    llf_ols = -0.5 * n * (math.log(2.0 * math.pi * rss / n) + 1.0)
    llf, gamma = random_intercept_ml(y, exog, groups)
    if not math.isfinite(llf):
        return math.nan, math.nan
    if not gamma > 0:  # the boundary (or gamma not identified): the linear model itself
        return 0.0, 1.0
    lr = 2.0 * (llf - llf_ols)
    # the linear model is the mixed one at variance 0 (among the profile's candidates): a
    # value clearly below it is a failure (a tiny negative LR is rounding)
    if lr < -1e-6 * max(1.0, abs(llf_ols)):
        return math.nan, math.nan
    lr = max(0.0, lr)
    return lr, (0.5 * float(sps.chi2.sf(lr, 1)) if lr > 0 else 1.0)


# ---------------------------------------------------------------------------
# Fractional logit (a bounded outcome)
# ---------------------------------------------------------------------------


def fractional_logit(frame: pd.DataFrame, outcome: str, factor: str, subject: str, *,
                     confidence: float = 0.95) -> FractionalLogitResult:
    """Fractional logit ``E[outcome | factor] = expit(b0 + b_level)`` with errors clustered
    by ``subject`` (Papke & Wooldridge 1996, J. Appl. Econometrics 11, 619-632).

    A Bernoulli quasi-likelihood GLM with the logit link (statsmodels ``GLM``, family
    ``Binomial``) for an outcome in [0, 1], cells at exactly 0 or 1 included: its mean
    stays inside the bounds, and the estimates are consistent whenever the mean model is
    right, whatever the distribution (its variance mu (1 - mu) is a working one; the
    cluster-robust errors do not rely on it), given independent subjects and enough of
    them. With treatment dummies of one factor the model is saturated in the means: each
    level's fitted mean is its observed mean, so b0 = logit(mean of the reference level)
    and b_level = logit(mean of the level) - b0. The covariance is the cluster-robust
    sandwich over subjects (CRV1: statsmodels' ``cov_type="cluster"`` with its default
    small-sample factor G/(G-1) (N-1)/(N-K)), so a subject's correlated cells count as
    one cluster; every test and interval is read on G - 1 df.

    Parameters
    ----------
    frame : pandas.DataFrame
        Long data, one row per observation; the three columns without missing values.
    outcome, factor, subject : str
        The proportion (0 to 1), the factor and the cluster (subject) columns.
    confidence : float
        Level of the Wald intervals.

    Returns
    -------
    FractionalLogitResult
        Per level its n, observed mean and log-odds contrast with the reference (robust
        SE, t and p on G - 1 df, interval); the joint Wald test of the factor as
        chi-square (k - 1 df) and as F on (k - 1, G - 1) df. Estimates NaN, with a note
        and ``converged`` False, when the errors cannot be estimated: no more clusters
        than parameters, a level's mean at 0 or 1 (infinite log-odds), a level in one
        cluster or with cells that do not vary (:func:`_fractional_logit_problem`); the
        test NaN, with a note, when the covariance comes out singular.

    Raises
    ------
    ValueError
        Bad columns or values (outcome outside [0, 1]), fewer than 2 levels or subjects.
    """
    import statsmodels.api as sm

    confidence = _check_confidence(confidence)
    d = _factor_design(frame, outcome, factor, subject)
    if np.any((d.y < 0.0) | (d.y > 1.0)):
        raise ValueError(f"{outcome} must lie in [0, 1] for a fractional logit")
    k, n, n_clusters = len(d.levels), int(d.y.size), len(d.subjects)
    ns = np.bincount(d.codes, minlength=k)
    means = np.bincount(d.codes, weights=d.y, minlength=k) / ns
    nan = math.nan
    base = {"outcome": outcome, "factor": factor, "subject": subject,
            "reference_level": d.levels[0], "n_obs": n, "n_clusters": n_clusters,
            "n_at_0": int(np.sum(d.y == 0.0)), "n_at_1": int(np.sum(d.y == 1.0)),
            "wald_df": k - 1, "f_df2": n_clusters - 1}

    def result(beta, se, wald, converged, note):
        df = n_clusters - 1
        t_crit = float(sps.t.ppf(0.5 + confidence / 2.0, df))
        rows = []
        for j, (term, b, s) in enumerate(zip(d.terms, beta, se, strict=True)):
            t = b / s if s > 0 else nan
            rows.append(FractionalLogitEffect(
                term=term, level=d.levels[j], n=int(ns[j]), mean=float(means[j]),
                log_odds=float(b), std_error=float(s), t=float(t),
                p=float(2.0 * sps.t.sf(abs(t), df)) if math.isfinite(t) else nan,
                ci_low=float(b - t_crit * s), ci_high=float(b + t_crit * s)))
        f = wald / (k - 1)
        return FractionalLogitResult(
            **base, effects=tuple(rows), wald_chi2=float(wald),
            wald_p=float(sps.chi2.sf(wald, k - 1)) if math.isfinite(wald) else nan,
            f=float(f), f_p=float(sps.f.sf(f, k - 1, df)) if math.isfinite(f) else nan,
            converged=converged, confidence=confidence, note=note)

    problem = _fractional_logit_problem(d, means, n_clusters)
    if problem:
        return result([nan] * k, [nan] * k, nan, False, problem)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = sm.GLM(d.y, d.exog, family=sm.families.Binomial()).fit(
            cov_type="cluster", cov_kwds={"groups": d.subject_codes})
    beta = np.asarray(res.params, dtype=float)
    cov = np.asarray(res.cov_params(), dtype=float)
    messages = sorted({str(w.message) for w in caught})
    wald = nan
    if np.all(np.isfinite(cov)) and np.linalg.matrix_rank(cov) == k:
        contrast = beta[1:]
        wald = float(contrast @ np.linalg.solve(cov[1:, 1:], contrast))
    else:
        messages.append("the cluster-robust covariance is singular: no test")
    if not res.converged:
        messages.append("IRLS did not converge")
    return result(beta, np.sqrt(np.diag(cov)), wald, bool(res.converged),
                  "; ".join(messages) or None)


def _fractional_logit_problem(d: _FactorDesign, means: np.ndarray, n_clusters: int
                              ) -> str | None:
    """Why a one-factor fractional logit cannot be estimated with cluster-robust errors,
    or None: too few clusters for the parameters (the clusters' scores sum to 0, so the
    sandwich's rank is at most G - 1), a level mean at a bound (infinite log-odds), or a
    level whose own error has nothing to come from (one cluster, or cells that do not
    vary: its residuals sum, or are, 0 there)."""
    k = len(d.levels)
    if n_clusters <= k:
        return (f"{n_clusters} clusters for {k} parameters: the cluster-robust covariance "
                "needs more clusters than parameters")
    at_bound = [f"{lev} ({m:g})" for lev, m in zip(d.levels, means, strict=True)
                if m <= 0.0 or m >= 1.0]
    if at_bound:
        return f"a level's mean is 0 or 1 (infinite log-odds): {', '.join(at_bound)}"
    for j, lev in enumerate(d.levels):
        cells = d.y[d.codes == j]
        clusters = np.unique(d.subject_codes[d.codes == j]).size
        if clusters < 2:
            return (f"level {lev} is observed in {clusters} cluster: its error cannot be "
                    "estimated from the clusters")
        if np.ptp(cells) == 0.0:
            return (f"level {lev}: every cell is {cells[0]:g}, so its residuals are 0 and "
                    "its error cannot be estimated")
    return None


# ---------------------------------------------------------------------------
# Sensitivity (the smallest effect a test detects)
# ---------------------------------------------------------------------------


def _check_power(alpha: float, power: float) -> None:
    if not (isinstance(alpha, int | float) and 0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if not (isinstance(power, int | float) and alpha < power < 1.0):
        raise ValueError(f"power must be in (alpha, 1) = ({alpha:g}, 1), got {power!r}")


def _smallest_effect(power_of, power: float) -> float:
    """The effect size >= 0 at which ``power_of`` (increasing from ``alpha`` at 0 towards
    1) reaches ``power``: Brent's method on a bracket doubled until it holds the root."""
    from scipy.optimize import brentq

    high = 1.0
    while power_of(high) < power:
        high *= 2.0
        if high > 1e8:
            raise ValueError("no effect size reaches that power")
    return float(brentq(lambda e: power_of(e) - power, 0.0, high, xtol=1e-14, rtol=1e-13,
                        maxiter=500))


def ttest_power(d: float, n_a: float, n_b: float, alpha: float) -> float:
    """Power of the two-sided Student independent-samples t-test at level ``alpha`` on
    groups of ``n_a`` and ``n_b`` when the true standardised difference is ``d``:
    ``P(T > c) + P(T < -c)``, T noncentral t with df ``n_a + n_b - 2`` and noncentrality
    ``d sqrt(n_a n_b / (n_a + n_b))``, ``c`` the t quantile ``1 - alpha / 2``.

    The same definition as statsmodels' ``TTestIndPower.power(alternative="two-sided")``,
    but the far tail is taken as ``sf(c)`` at noncentrality ``-nc``: scipy 1.17's
    ``nct.cdf(-c)`` returns NaN there once the noncentrality passes about 10 (df 411),
    and statsmodels' power with it.
    """
    nc = float(d) * math.sqrt(float(n_a) * float(n_b) / (float(n_a) + float(n_b)))
    return _two_sided_t_power(nc, float(n_a) + float(n_b) - 2.0, alpha)


def _two_sided_t_power(nc: float, df: float, alpha: float) -> float:
    """``P(|T| > c)`` for T noncentral t (df, nc), c the central t quantile
    ``1 - alpha / 2``; the far tail as ``sf(c)`` at ``-nc`` (see :func:`ttest_power`)."""
    c = float(sps.t.isf(alpha / 2.0, df))
    return float(sps.nct.sf(c, df, nc)) + float(sps.nct.sf(c, df, -nc))


def paired_ttest_power(dz: float, n_pairs: float, alpha: float) -> float:
    """Power of the two-sided paired t-test (a one-sample t-test of the differences) on
    ``n_pairs`` pairs at level ``alpha`` when the true standardised mean difference is
    Cohen's ``dz`` (mean / SD of the differences): noncentral t with df ``n - 1`` and
    noncentrality ``dz sqrt(n)``, as statsmodels' ``TTestPower`` defines it."""
    return _two_sided_t_power(float(dz) * math.sqrt(float(n_pairs)), float(n_pairs) - 1.0,
                              alpha)


def anova_power(f: float, n_total: float, k: int, alpha: float) -> float:
    """Power of the one-way ANOVA F test at level ``alpha`` (``n_total`` observations,
    ``k`` groups) when the true effect is Cohen's ``f``: noncentral F with df ``k - 1``,
    ``N - k`` and noncentrality ``f^2 N`` beyond the central F quantile ``1 - alpha``, as
    statsmodels' ``FTestAnovaPower`` and R's ``pwr.anova.test`` define it (with unequal
    groups f is defined from the n-weighted group means, so ``f^2 N`` still holds)."""
    d1, d2 = float(k) - 1.0, float(n_total) - float(k)
    crit = float(sps.f.isf(alpha, d1, d2))
    nc = float(f) ** 2 * float(n_total)
    if nc == 0.0:  # scipy 1.17's ncf.sf is wrong at noncentrality 0 (1 - alpha below 0)
        return float(sps.f.sf(crit, d1, d2))
    return float(sps.ncf.sf(crit, d1, d2, nc))


def ttest_sensitivity(n_a: float, n_b: float, *, alpha: float = 0.05,
                      power: float = 0.80) -> float:
    """The smallest standardised difference (Cohen's d, absolute) that a two-sided
    Student independent-samples t-test on groups of ``n_a`` and ``n_b`` detects with
    probability ``power`` at level ``alpha``: a sensitivity analysis (G*Power's
    "sensitivity" mode; Cohen 1988, chapter 2). Power is :func:`ttest_power`; the root
    is found to about 13 digits. It assumes independent observations and equal
    variances, as the Student test does.

    Raises
    ------
    ValueError
        A group smaller than 2, or ``alpha``/``power`` outside ``0 < alpha < power < 1``.
    """
    if not (n_a >= 2 and n_b >= 2):
        raise ValueError(f"each group needs at least 2 observations, got {n_a} and {n_b}")
    _check_power(alpha, power)
    return _smallest_effect(lambda d: ttest_power(d, n_a, n_b, alpha), power)


def paired_ttest_sensitivity(n_pairs: float, *, alpha: float = 0.05,
                             power: float = 0.80) -> float:
    """The smallest |d_z| the two-sided paired t-test on ``n_pairs`` pairs detects with
    probability ``power`` at level ``alpha`` (:func:`paired_ttest_power`; G*Power's
    "difference from constant" sensitivity).

    Raises
    ------
    ValueError
        Fewer than 2 pairs, or ``alpha``/``power`` outside ``0 < alpha < power < 1``.
    """
    if not n_pairs >= 2:
        raise ValueError(f"a paired t-test needs at least 2 pairs, got {n_pairs}")
    _check_power(alpha, power)
    return _smallest_effect(lambda dz: paired_ttest_power(dz, n_pairs, alpha), power)


def anova_sensitivity(n_total: float, k: int, *, alpha: float = 0.05,
                      power: float = 0.80) -> float:
    """The smallest effect (Cohen's f) that the one-way ANOVA F test on ``n_total``
    observations in ``k`` groups detects with probability ``power`` at level ``alpha``
    (sensitivity analysis; Cohen 1988, chapter 8); ``eta^2 = f^2 / (1 + f^2)``. Power is
    :func:`anova_power`.

    Raises
    ------
    ValueError
        Fewer than 2 groups, ``n_total <= k``, or ``alpha``/``power`` outside
        ``0 < alpha < power < 1``.
    """
    if not (isinstance(k, int | np.integer) and k >= 2 and n_total > k):
        raise ValueError(f"an ANOVA needs k >= 2 groups and more observations than groups, "
                         f"got N = {n_total}, k = {k}")
    _check_power(alpha, power)
    return _smallest_effect(lambda f: anova_power(f, n_total, int(k), alpha), power)


# ---------------------------------------------------------------------------
# APA formatting
# ---------------------------------------------------------------------------


def _check_p(p: float) -> float:
    p = float(p)
    if not 0.0 <= p <= 1.0:  # also rejects NaN
        raise ValueError(f"p must lie in [0, 1], got {p}")
    return p


def strip_leading_zero(text: str) -> str:
    """APA: no leading zero for values that cannot exceed 1 ('0.034' -> '.034')."""
    return text.replace("0.", ".", 1) if text.startswith(("0.", "-0.")) else text


P_THRESHOLDS = (0.01, 0.05, 0.10)
"""Conventional significance levels: a p-value that rounds onto one of them is printed
with the digits that show which side it lies on."""


def format_p_apa(p: float) -> str:
    """Format a p-value the APA way.

    Parameters
    ----------
    p : float
        p-value in [0, 1].

    Returns
    -------
    str
        ``'p < .001'`` below .001, ``'p > .999'`` when three decimals would print
        1.000 (p >= .9995), otherwise ``'p = .034'`` (three decimals, no leading
        zero). Never ``'p = .000'`` nor ``'p = 1.000'``. A p-value that three decimals
        would round onto a conventional level (:data:`P_THRESHOLDS`) without equalling
        it gets the fewest further decimals (up to six) that tell the side: 0.04999
        prints ``'p = .04999'``, not ``'p = .050'`` beside "significant" (closer still:
        ``'p < .050'``).
    """
    p = _check_p(p)
    if p < 0.001:
        return "p < .001"
    text = f"{p:.3f}"
    if text == "1.000":  # p >= .9995 would print as 1.000
        return "p > .999"
    for level in P_THRESHOLDS:
        if float(text) == level and p != level:
            for decimals in range(4, 7):
                finer = f"{p:.{decimals}f}"
                if float(finer) != level:
                    return f"p = {strip_leading_zero(finer)}"
            return f"p {'<' if p < level else '>'} {strip_leading_zero(text)}"
    return f"p = {strip_leading_zero(text)}"


def _format_df(df: float) -> str:
    df = float(df)
    if not math.isfinite(df) or df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    return str(int(round(df))) if abs(df - round(df)) < 1e-9 else f"{df:.2f}"


def _format_stat(value: float, decimals: int) -> str:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"statistic must be finite, got {value}")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if float(text) == 0 else text  # no '-0.00'


def apa_t(t: float, df: float, p: float, decimals: int = 2) -> str:
    """APA t-test sentence fragment, e.g. ``'t(411) = -8.28, p < .001'``.

    Parameters
    ----------
    t : float
        t statistic.
    df : float
        Degrees of freedom; non-integer (Welch) df are printed with two decimals.
    p : float
        p-value.
    decimals : int, default 2
        Decimals of the statistic.

    Returns
    -------
    str
    """
    return f"t({_format_df(df)}) = {_format_stat(t, decimals)}, {format_p_apa(p)}"


def apa_f(f: float, df1: float, df2: float, p: float, decimals: int = 2) -> str:
    """APA F-test fragment, e.g. ``'F(2, 820) = 18.79, p < .001'``.

    Parameters
    ----------
    f : float
        F statistic.
    df1, df2 : float
        Numerator and denominator degrees of freedom.
    p : float
        p-value.
    decimals : int, default 2
        Decimals of the statistic.

    Returns
    -------
    str
    """
    return (f"F({_format_df(df1)}, {_format_df(df2)}) = {_format_stat(f, decimals)}, "
            f"{format_p_apa(p)}")


def apa_chi2(chi2: float, df: float, p: float, decimals: int = 2) -> str:
    """APA chi-square fragment, e.g. ``'χ²(2) = 12.34, p = .002'``.

    Parameters
    ----------
    chi2 : float
        Chi-square statistic.
    df : float
        Degrees of freedom.
    p : float
        p-value.
    decimals : int, default 2
        Decimals of the statistic.

    Returns
    -------
    str
    """
    return f"χ²({_format_df(df)}) = {_format_stat(chi2, decimals)}, {format_p_apa(p)}"


# ---------------------------------------------------------------------------
# Frequencies
# ---------------------------------------------------------------------------


def frequency_table(series, categories: Sequence[Hashable] | None = None) -> pd.DataFrame:
    """Counts and percentages of a categorical variable (Table 4 style).

    Parameters
    ----------
    series : pandas.Series or array_like
        One value per respondent.
    categories : sequence, optional
        Categories in display order; categories with no respondents get a 0 row and a
        value outside ``categories`` raises ValueError. Default: the categories of a
        pandas Categorical, else the sorted distinct values.

    Returns
    -------
    pandas.DataFrame
        Columns ``category``, ``n``, ``percent`` (of all rows, so percentages sum to
        100). Missing values, if any, form a last row with category ``"Missing"``.
    """
    s = series if isinstance(series, pd.Series) else pd.Series(list(series), dtype=object)
    missing = int(s.isna().sum())
    present = s[s.notna()]
    if categories is None:
        if isinstance(s.dtype, pd.CategoricalDtype):
            cats = list(s.cat.categories)
        else:
            distinct = list(pd.unique(present))
            try:
                cats = sorted(distinct)
            except TypeError:
                cats = distinct
    else:
        cats = list(categories)
        if len(set(cats)) != len(cats):
            raise ValueError("categories contains duplicates")
        unknown = set(pd.unique(present)) - set(cats)
        if unknown:
            raise ValueError(f"values not in categories: {sorted(map(str, unknown))}")
    counts = present.value_counts(sort=False)
    n = [int(counts.get(c, 0)) for c in cats]
    labels: list[Hashable] = list(cats)
    if missing:
        labels.append("Missing")
        n.append(missing)
    total = len(s)
    percent = [100.0 * k / total if total else math.nan for k in n]
    return pd.DataFrame({"category": pd.Series(labels, dtype=object), "n": n,
                         "percent": percent})
