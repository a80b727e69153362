"""Tests of pipeline.stats against certified / published answers.

Every test names its reference in a comment. External reference data lives in
``tests/reference`` (NIST StRD one-way ANOVA files, ``tukey_case.json``); small data
sets quoted from other test suites are reproduced inline with their source.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from decimal import Decimal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from pipeline import published as pub
from pipeline import stats as st

REFERENCE = Path(__file__).parent / "reference"


# ---------------------------------------------------------------------------
# NIST StRD one-way ANOVA files
# ---------------------------------------------------------------------------

_CERT_ROW = re.compile(
    r"^\s*(Between|Within)\s+\S+\s+(\d+)\s+(\S+)\s+(\S+)(?:\s+(\S+))?\s*$")


def read_nist_anova(name: str) -> dict:
    """Parse a NIST StRD ANOVA ``.dat`` file: certified values block + data block.

    The header states ``Data (lines a to b)`` and ``N Observations``; the certified
    block holds the Between / Within rows (df, SS, MS, F), the R-squared and the
    residual standard deviation.
    """
    lines = (REFERENCE / f"{name}.dat").read_text().splitlines()
    header = "\n".join(lines[:30])
    first, last = map(int, re.search(r"Data\s+\(lines\s+(\d+)\s+to\s+(\d+)\)", header).groups())
    n_obs = int(re.search(r"(\d+)\s+Observations", header).group(1))
    certified: dict[str, float] = {}
    for line in lines[:first - 1]:
        m = _CERT_ROW.match(line)
        if m:
            src = m.group(1).lower()
            certified[f"df_{src}"] = int(m.group(2))
            certified[f"ss_{src}"] = float(m.group(3))
            certified[f"ms_{src}"] = float(m.group(4))
            if m.group(5):
                certified["f"] = float(m.group(5))
        m = re.match(r"\s*Certified R-Squared\s+(\S+)", line)
        if m:
            certified["r_squared"] = float(m.group(1))
        m = re.match(r"\s*Standard Deviation\s+(\S+)\s*$", line)
        if m:
            certified["residual_sd"] = float(m.group(1))
    rows = [line.split() for line in lines[first - 1:last] if line.strip()]
    assert len(rows) == n_obs, f"{name}: parsed {len(rows)} rows, header says {n_obs}"
    assert len(certified) == 9, f"{name}: certified block incomplete: {sorted(certified)}"
    return {"groups": np.array([r[0] for r in rows]),
            "values": np.array([float(r[1]) for r in rows]),
            "certified": certified}


NIST_ANOVA = ["SiRstv", "SmLs01", "SmLs02", "SmLs03", "AtmWtAg"]


@pytest.mark.parametrize("name", NIST_ANOVA)
def test_one_way_anova_reproduces_nist_certified_values(name):
    # NIST StRD one-way ANOVA, certified df, SS, MS, F, R^2 and residual SD of each file.
    # AtmWtAg (7 constant leading digits) is the ill-conditioned one here: exact rational
    # arithmetic on the float64-parsed data itself only agrees with the certified SS to
    # ~10.2 digits (between) / ~10.9 (within), so rtol=1e-9 is about the limit of the
    # input, not of the algorithm. (The SmLs01-03 files are NIST's *lower* difficulty
    # SmLs problems, values 1.3..1.5; the 1000000000000.4 ones are SmLs07-09.)
    data = read_nist_anova(name)
    res = st.one_way_anova(data["values"], data["groups"])
    cert = data["certified"]
    assert res.df_between == cert["df_between"]
    assert res.df_within == cert["df_within"]
    got = {"ss_between": res.ss_between, "ss_within": res.ss_within,
           "ms_between": res.ms_between, "ms_within": res.ms_within, "f": res.f,
           "r_squared": res.eta_squared, "residual_sd": res.residual_sd}
    for key, value in got.items():
        assert value == pytest.approx(cert[key], rel=1e-9, abs=0), key


# ---------------------------------------------------------------------------
# Tukey HSD
# ---------------------------------------------------------------------------


def _tukey_case() -> dict:
    return json.loads((REFERENCE / "tukey_case.json").read_text())


def _long(data: dict) -> tuple[list[float], list[str]]:
    values, groups = [], []
    for label, vals in data.items():
        values += list(vals)
        groups += [label] * len(vals)
    return values, groups


def _half_unit_last_digit(x: float) -> float:
    """Half a unit in the last printed decimal of ``x`` (its shortest repr)."""
    exponent = Decimal(repr(x)).as_tuple().exponent
    return 0.5 * 10.0 ** exponent


def test_tukey_hsd_matches_matlab_primary_case():
    # tukey_case.json "primary": MATLAB multcompare(CType='hsd') p and CI (as asserted in
    # scipy's TestTukeyHSD, atol=1e-7), SE = sqrt(MSE (1/ni + 1/nj)) (SPSS Std. Error).
    # MATLAB's own q_crit is good to ~7e-8 in the CI, its p to ~4e-11 (per the json).
    case = _tukey_case()["primary"]
    values, groups = _long(case["data"])
    rows = st.tukey_hsd(values, groups)
    anova = st.one_way_anova(values, groups)
    assert anova.ms_within == pytest.approx(case["mse_within"], rel=1e-12)
    assert anova.df_within == case["df_within"]
    assert [g.n for g in anova.groups] == case["group_n"]
    assert len(rows) == len(case["comparisons_expected"])
    for row, exp in zip(rows, case["comparisons_expected"], strict=True):
        assert (row.group_i, row.group_j) == (exp["group_i"], exp["group_j"])
        assert row.mean_diff == pytest.approx(exp["mean_diff"], abs=1e-12)
        assert row.std_error == pytest.approx(exp["std_error_spss_derived"], rel=1e-12)
        assert row.p_adj == pytest.approx(exp["p_adj"], abs=1e-10)
        assert row.ci_low == pytest.approx(exp["ci95_low"], abs=1e-7)
        assert row.ci_high == pytest.approx(exp["ci95_high"], abs=1e-7)
        assert row.df == case["df_within"]
        # halfwidth = q_crit * SE / sqrt(2) (json note)
        assert (row.ci_high - row.ci_low) / 2 == pytest.approx(
            case["q_crit_0.95"] * row.std_error / math.sqrt(2), rel=1e-12)


def test_tukey_hsd_matches_sas_primary_case():
    # tukey_case.json "primary" sas_expected: SAS PROC ANOVA MEANS/TUKEY CLDIFF, 10 digits
    # (SAS prints pairs as 2-1 etc.; I-J reverses sign and swaps the limits).
    case = _tukey_case()["primary"]
    values, groups = _long(case["data"])
    rows = {(r.group_i, r.group_j): r for r in st.tukey_hsd(values, groups)}
    for exp in case["sas_expected"]:
        key = (exp["group_i"], exp["group_j"])
        sign = 1.0
        if key not in rows:
            key, sign = key[::-1], -1.0
        row = rows[key]
        low, high = sorted([sign * row.ci_low, sign * row.ci_high])
        assert sign * row.mean_diff == pytest.approx(exp["diff"], abs=1e-12)
        # SAS's limits are 1.1e-7 from ours. Ours use scipy's q_crit, which an independent
        # nested-quadrature evaluation of the studentized-range CDF confirms to ~1e-15 in
        # probability (cdf(3.6733776588970946; 3, 15) - 0.95 = -1.1e-15), so the gap is
        # SAS's (and MATLAB's, 7e-8) q_crit, not ours: allow 2e-7.
        assert low == pytest.approx(exp["lower"], abs=2e-7)
        assert high == pytest.approx(exp["upper"], abs=2e-7)


def test_tukey_hsd_matches_r_secondary_case_at_99_percent():
    # tukey_case.json "secondary": R stats::TukeyHSD(conf.level=0.99) values quoted in
    # statsmodels' test_pairwise.py (TestTuckeyHSD2s); R's pair "b-a" is our (a, b) with
    # the opposite sign. Tolerance: half a unit in R's last printed digit.
    case = _tukey_case()["secondary"]
    values, groups = case["data"]["y"], case["data"]["group"]
    rows = {(r.group_i, r.group_j): r for r in st.tukey_hsd(values, groups, confidence=0.99)}
    assert list(rows) == [("medical", "mental"), ("medical", "physical"),
                          ("mental", "physical")]
    for exp in case["comparisons_expected"]:
        later, earlier = exp["pair"].split("-")
        row = rows[(earlier, later)]
        assert -row.mean_diff == pytest.approx(exp["diff"], abs=1e-12)
        assert -row.ci_high == pytest.approx(exp["lwr99"], abs=_half_unit_last_digit(exp["lwr99"]))
        assert -row.ci_low == pytest.approx(exp["upr99"], abs=_half_unit_last_digit(exp["upr99"]))
        assert row.p_adj == pytest.approx(exp["p_adj"], abs=_half_unit_last_digit(exp["p_adj"]))
        assert row.confidence == 0.99


# Pain threshold by hair colour, McClave & Dietrich (1991); the data are pingouin's
# datasets/mcclave1991.csv ("anova") and JASP's "Pain Thresholds" library file.
HAIR = {
    "Light Blond": [62, 60, 71, 55, 48],
    "Dark Blond": [63, 57, 52, 41, 43],
    "Light Brunette": [42, 50, 41, 37],
    "Dark Brunette": [32, 39, 51, 30, 35],
}


def test_tukey_hsd_matches_jasp_on_hair_colour_data():
    # JASP Tukey p-values quoted in pingouin/tests/test_pairwise.py (test_pairwise_tukey):
    # [0.0741, 0.4356, 0.4147, 0.0037, 0.7893, 0.0366], pairs in sorted order, 4 decimals.
    values, groups = _long(HAIR)
    p = [r.p_adj for r in st.tukey_hsd(values, groups)]
    np.testing.assert_allclose(p, [0.0741, 0.4356, 0.4147, 0.0037, 0.7893, 0.0366],
                               rtol=0, atol=5e-5)


def test_tukey_from_summary_equals_raw_data_version():
    # Shared core: the summary-statistics path must reproduce the raw-data path
    # (tukey_case.json primary data).
    values, groups = _long(_tukey_case()["primary"]["data"])
    desc = st.describe_groups(values, groups)
    raw = st.tukey_hsd(values, groups)
    summ = st.tukey_from_summary([g.n for g in desc], [g.mean for g in desc],
                                 [g.sd for g in desc], labels=[g.label for g in desc])
    for a, b in zip(raw, summ, strict=True):
        assert (a.group_i, a.group_j) == (b.group_i, b.group_j)
        for name in ("mean_diff", "std_error", "p_adj", "ci_low", "ci_high"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-10, abs=1e-13)


# ---------------------------------------------------------------------------
# Games-Howell and Welch ANOVA
# ---------------------------------------------------------------------------


def test_games_howell_matches_jasp_and_userfriendlyscience_on_hair_colour_data():
    # pingouin/tests/test_pairwise.py (test_pairwise_gameshowell): |T| and df from R
    # package userfriendlyscience (2 decimals), p-values from JASP (4 decimals).
    values, groups = _long(HAIR)
    rows = st.games_howell(values, groups)
    np.testing.assert_allclose([abs(r.t) for r in rows], [2.47, 1.42, 1.75, 4.09, 1.11, 3.56],
                               rtol=0, atol=0.005 + 1e-12)
    np.testing.assert_allclose([r.df for r in rows], [7.91, 7.94, 6.56, 8.0, 6.82, 6.77],
                               rtol=0, atol=0.005 + 1e-12)
    np.testing.assert_allclose([r.p_adj for r in rows],
                               [0.1401, 0.5228, 0.3715, 0.0148, 0.6980, 0.0378],
                               rtol=0, atol=5e-5)
    # the CI contains 0 exactly when p_adj >= .05
    for r in rows:
        assert (r.ci_low <= 0 <= r.ci_high) == (r.p_adj >= 0.05)


def test_games_howell_with_two_groups_is_welch_t_test():
    # Identity: for k = 2 the studentized range is sqrt(2)|T|, so Games-Howell p equals
    # the two-sided Welch p (scipy.stats.ttest_ind(equal_var=False)).
    values, groups = _long({k: HAIR[k] for k in ("Light Blond", "Light Brunette")})
    (row,) = st.games_howell(values, groups)
    ref = sps.ttest_ind(HAIR["Light Blond"], HAIR["Light Brunette"], equal_var=False)
    assert row.t == pytest.approx(ref.statistic, rel=1e-12)
    assert row.df == pytest.approx(ref.df, rel=1e-12)
    assert row.p_adj == pytest.approx(ref.pvalue, rel=1e-7)
    ci = ref.confidence_interval(0.95)
    assert (row.ci_low, row.ci_high) == pytest.approx((ci.low, ci.high), rel=1e-7)


# R stats::oneway.test on the three samples of statsmodels/stats/tests/
# test_robust_compare.py (class TestTrimmedRAnova), results recorded there.
R_ONEWAY = [
    [452, 874, 554, 447, 356, 754, 558, 574, 664, 682, 547, 435, 245],
    [546, 547, 774, 465, 459, 665, 467, 365, 589, 534, 456, 651, 654, 665, 546, 537],
    [785, 458, 886, 536, 669, 857, 821, 772, 732, 689, 654, 597, 830, 827],
]


def test_games_howell_from_summary_equals_raw_data_version():
    # Shared core (first two R oneway.test samples above; two groups keep it fast).
    values = np.concatenate(R_ONEWAY[:2])
    groups = np.repeat([1, 2], [len(x) for x in R_ONEWAY[:2]])
    desc = st.describe_groups(values, groups)
    raw = st.games_howell(values, groups)
    summ = st.games_howell_from_summary([g.n for g in desc], [g.mean for g in desc],
                                        [g.sd for g in desc], labels=[g.label for g in desc])
    for a, b in zip(raw, summ, strict=True):
        assert a.p_adj == pytest.approx(b.p_adj, rel=1e-10)
        assert a.df == pytest.approx(b.df, rel=1e-12)
        assert a.ci_low == pytest.approx(b.ci_low, rel=1e-9)


def test_welch_anova_matches_r_oneway_test():
    # R oneway.test(y ~ g, var.equal = FALSE): F = 8.02355212103924,
    # df = (2, 24.272320628139), p = 0.00211423625518082.
    values = np.concatenate(R_ONEWAY)
    groups = np.repeat([1, 2, 3], [len(x) for x in R_ONEWAY])
    res = st.welch_anova(values, groups)
    assert res.f == pytest.approx(8.02355212103924, rel=1e-12)
    assert res.df1 == 2
    assert res.df2 == pytest.approx(24.272320628139, rel=1e-12)
    assert res.p == pytest.approx(0.00211423625518082, rel=1e-10)
    summ = st.welch_anova_from_summary([g.n for g in res.groups], [g.mean for g in res.groups],
                                       [g.sd for g in res.groups])
    assert summ.f == pytest.approx(res.f, rel=1e-12)


def test_one_way_anova_matches_r_oneway_test_equal_variances():
    # R oneway.test(y ~ g, var.equal = TRUE): F = 7.47403193349076, df = (2, 40),
    # p = 0.00174643304119871 (same source as above).
    values = np.concatenate(R_ONEWAY)
    groups = np.repeat([1, 2, 3], [len(x) for x in R_ONEWAY])
    res = st.one_way_anova(values, groups)
    assert (res.df_between, res.df_within) == (2, 40)
    assert res.f == pytest.approx(7.47403193349076, rel=1e-12)
    assert res.p == pytest.approx(0.00174643304119871, rel=1e-10)
    # effect sizes by their definitions
    assert res.eta_squared == pytest.approx(res.ss_between / res.ss_total, rel=1e-14)
    assert res.omega_squared == pytest.approx(
        (res.ss_between - 2 * res.ms_within) / (res.ss_total + res.ms_within), rel=1e-14)
    summ = st.anova_from_summary([g.n for g in res.groups], [g.mean for g in res.groups],
                                 [g.sd for g in res.groups])
    assert summ.f == pytest.approx(res.f, rel=1e-12)


# ---------------------------------------------------------------------------
# Two-sample, paired, multiplicity
# ---------------------------------------------------------------------------


def _two_samples():
    rng = np.random.default_rng(20240501)
    return rng.normal(0.70, 0.16, 206), rng.normal(0.80, 0.11, 207)


def test_independent_ttest_matches_scipy():
    # scipy.stats.ttest_ind(equal_var=True / False): t, df, p and the CI of the difference;
    # scipy.stats.levene(center='mean') for Levene (SPSS "based on mean").
    a, b = _two_samples()
    a_before, b_before = a.copy(), b.copy()
    res = st.independent_ttest(a, b)
    np.testing.assert_array_equal(a, a_before)  # inputs untouched
    np.testing.assert_array_equal(b, b_before)
    for row, equal_var in ((res.pooled, True), (res.welch, False)):
        ref = sps.ttest_ind(a, b, equal_var=equal_var)
        ci = ref.confidence_interval(0.95)
        assert row.t == pytest.approx(ref.statistic, rel=1e-11)
        assert row.df == pytest.approx(ref.df, rel=1e-11)
        assert row.p == pytest.approx(ref.pvalue, rel=1e-8)
        assert row.ci_low == pytest.approx(ci.low, rel=1e-10)
        assert row.ci_high == pytest.approx(ci.high, rel=1e-10)
    lev = sps.levene(a, b, center="mean")
    assert res.levene.f == pytest.approx(lev.statistic, rel=1e-10)
    assert res.levene.p == pytest.approx(lev.pvalue, rel=1e-10)
    assert (res.levene.df1, res.levene.df2) == (1, a.size + b.size - 2)
    assert res.group_a.n == 206 and res.group_b.n == 207
    assert res.group_a.sd == pytest.approx(np.std(a, ddof=1), rel=1e-13)


def test_levene_is_anova_of_absolute_deviations_from_group_means():
    # Levene (1960) / Brown-Forsythe (1974) definition: Levene's W is the one-way ANOVA F
    # of |y_ij - mean_i| (hair colour data).
    values, groups = _long(HAIR)
    y, g = np.array(values, float), np.array(groups)
    dev = np.empty_like(y)
    for label in np.unique(g):
        dev[g == label] = np.abs(y[g == label] - y[g == label].mean())
    ref = st.one_way_anova(dev, g)
    lev = st.levene_test(values, groups)
    assert lev.f == pytest.approx(ref.f, rel=1e-12)
    assert lev.p == pytest.approx(ref.p, rel=1e-10)
    assert (lev.df1, lev.df2) == (3, 15)


def test_cohens_d_and_hedges_g_hand_computed():
    # Hand computation: a = 1..5, b = 3..7: means 3 and 5, both variances 2.5, so the
    # pooled SD is sqrt(2.5) and d = -2 / sqrt(2.5). df = 8 and the exact correction
    # J(8) = Gamma(4) / (sqrt(4) Gamma(3.5)) = 6 / (2 * (15/8) sqrt(pi)) = 1.6 / sqrt(pi).
    res = st.independent_ttest([1, 2, 3, 4, 5], [3, 4, 5, 6, 7])
    d = -2 / math.sqrt(2.5)
    assert res.cohens_d == pytest.approx(d, rel=1e-14)
    assert res.hedges_g == pytest.approx(d * 1.6 / math.sqrt(math.pi), rel=1e-13)
    assert res.mean_diff == pytest.approx(-2.0, abs=1e-15)
    # t = -2 / sqrt(2.5 * 2 / 5) = -2 exactly; df 8
    assert res.pooled.t == pytest.approx(-2.0, rel=1e-14)
    assert res.pooled.df == 8


def test_ttest_from_summary_equals_raw_data_version():
    # Shared core: summary path reproduces the raw-data path on the same data.
    a, b = _two_samples()
    raw = st.independent_ttest(a, b)
    summ = st.ttest_from_summary(a.size, a.mean(), a.std(ddof=1), b.size, b.mean(),
                                 b.std(ddof=1))
    assert summ.levene is None
    for name in ("t", "df", "p", "ci_low", "ci_high"):
        assert getattr(summ.pooled, name) == pytest.approx(getattr(raw.pooled, name), rel=1e-9)
        assert getattr(summ.welch, name) == pytest.approx(getattr(raw.welch, name), rel=1e-9)
    assert summ.hedges_g == pytest.approx(raw.hedges_g, rel=1e-9)


def test_paired_ttest_matches_scipy():
    # scipy.stats.ttest_rel (t, df, p, CI); d_z = mean(diff) / sd(diff) by definition.
    rng = np.random.default_rng(7)
    a = rng.normal(0.7, 0.1, 60)
    b = a + rng.normal(0.03, 0.05, 60)
    res = st.paired_ttest(a, b)
    ref = sps.ttest_rel(a, b)
    ci = ref.confidence_interval(0.95)
    assert res.t == pytest.approx(ref.statistic, rel=1e-11)
    assert res.df == ref.df == 59
    assert res.p == pytest.approx(ref.pvalue, rel=1e-8)
    assert (res.ci_low, res.ci_high) == pytest.approx((ci.low, ci.high), rel=1e-10)
    d = a - b
    assert res.cohens_dz == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-12)


def test_paired_differences_that_vary_only_by_rounding_do_not_vary():
    # a = b + 0.1 in theory; the doubles' differences spread by ~1e-15 (b up to 100), and
    # t = 0.1 / 1e-16 "p < .001" would be an artefact of rounding, not a test result
    rng = np.random.default_rng(3)
    b = rng.uniform(10, 100, 40)
    a = b + 0.1
    res = st.paired_ttest(a, b)
    assert 0 < res.sd_diff < 1e-13 and abs(res.t) > 1e12          # what rounding gives
    assert not res.differences_vary
    assert st.paired_ttest(b + 0.1 * np.arange(40) * 1e-9, b).differences_vary  # 1e-9: real
    assert st.paired_ttest(a + rng.normal(0, 0.01, 40), b).differences_vary
    assert not st.paired_ttest(b, b).differences_vary              # SD exactly 0


# mtcars (R datasets): mpg by transmission, am = 0 (automatic) and 1 (manual)
MTCARS_MPG = [21.0, 21.0, 22.8, 21.4, 18.7, 18.1, 14.3, 24.4, 22.8, 19.2, 17.8, 16.4, 17.3,
              15.2, 10.4, 10.4, 14.7, 32.4, 30.4, 33.9, 21.5, 15.5, 15.2, 13.3, 19.2, 27.3,
              26.0, 30.4, 15.8, 19.7, 15.0, 21.4]
MTCARS_AM = [1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 1, 1,
             1, 1, 1, 1, 1]


def test_cohens_d_and_hedges_g_intervals_match_r_effectsize_on_mtcars():
    # R effectsize (Ben-Shachar et al. 2020), vignette "Standardized differences":
    # cohens_d(mpg ~ am, data = mtcars) = -1.48, 95% CI [-2.27, -0.67];
    # hedges_g(mpg ~ am, data = mtcars) = -1.44, 95% CI [-2.21, ...] (printed to 2 decimals)
    mpg, am = np.array(MTCARS_MPG), np.array(MTCARS_AM)
    r = st.independent_ttest(mpg[am == 0], mpg[am == 1])
    assert round(r.cohens_d, 2) == -1.48 and round(r.hedges_g, 2) == -1.44
    assert [round(x, 2) for x in r.cohens_d_ci] == [-2.27, -0.67]
    assert round(r.hedges_g_ci[0], 2) == -2.21
    j = r.hedges_g / r.cohens_d
    np.testing.assert_allclose(r.hedges_g_ci, np.array(r.cohens_d_ci) * j, rtol=1e-15)


def _nct_cdf_by_quadrature(t: float, df: float, nc: float) -> float:
    """P(T <= t) for noncentral t, from its definition T = (Z + nc) / sqrt(V / df):
    the integral of Phi(t sqrt(v / df) - nc) over the chi-square(df) density of V
    (independent of scipy.stats.nct's Boost code)."""
    from scipy.integrate import quad

    def integrand(v):
        return sps.norm.cdf(t * np.sqrt(v / df) - nc) * sps.chi2.pdf(v, df)
    lo, hi = sps.chi2.ppf([1e-15, 1 - 1e-15], df)
    return quad(integrand, lo, hi, epsabs=1e-14, epsrel=1e-13, limit=400)[0]


@pytest.mark.parametrize("t, df", [(-4.106127, 30), (2.1, 10), (0.3, 68), (-3.08, 68),
                                   (12.0, 68)])
def test_noncentral_t_limits_solve_their_definition(t, df):
    # Steiger & Fouladi (1997): P(T <= t | low) = 0.975 and P(T <= t | high) = 0.025,
    # checked on a quadrature of the noncentral t's definition to 1e-9
    low, high = st.noncentral_t_limits(t, df, 0.95)
    assert low < t < high
    assert _nct_cdf_by_quadrature(t, df, low) == pytest.approx(0.975, abs=1e-9)
    assert _nct_cdf_by_quadrature(t, df, high) == pytest.approx(0.025, abs=1e-9)


def test_paired_dz_interval_is_the_noncentral_t_interval_over_root_n():
    rng = np.random.default_rng(11)
    b = rng.normal(0.7, 0.1, 40)
    a = b + rng.normal(0.03, 0.05, 40)
    r = st.paired_ttest(a, b, confidence=0.9)
    low, high = st.noncentral_t_limits(r.t, 39, 0.9)
    assert r.cohens_dz_ci == pytest.approx((low / np.sqrt(40), high / np.sqrt(40)), rel=1e-15)
    assert r.cohens_dz_ci[0] < r.cohens_dz < r.cohens_dz_ci[1]


def _ncf_cdf_by_series(f: float, d1: float, d2: float, nc: float) -> float:
    """Noncentral F CDF as its Poisson mixture of regularised incomplete beta functions
    (Johnson, Kotz & Balakrishnan, Continuous Univariate Distributions 2, ch. 30)."""
    from scipy import special

    x = d1 * f / (d1 * f + d2)
    j = np.arange(0, 4000)
    logw = -nc / 2 + j * np.log(nc / 2) - special.gammaln(j + 1)
    return float(np.sum(np.exp(logw) * special.betainc(d1 / 2 + j, d2 / 2, x)))


@pytest.mark.parametrize("f, d1, d2", [(17.3, 2, 66), (15.71, 2, 824), (3.5, 8, 600),
                                       (150.0, 3, 100)])
def test_eta_squared_interval_solves_the_noncentral_f_definition(f, d1, d2):
    # Steiger (2004): lambda limits with P(F <= f | lambda) = 0.975 / 0.025, then
    # eta^2 = lambda / (lambda + N); checked on the Poisson-mixture series to 1e-10
    # (scipy's ncfdtrinc alone is off by up to 4e-4 in probability at (150, 3, 100))
    n = d1 + d2 + 1
    low, high = st.eta_squared_ci(f, d1, d2, 0.95)
    lam_low, lam_high = low * n / (1 - low), high * n / (1 - high)
    assert _ncf_cdf_by_series(f, d1, d2, lam_low) == pytest.approx(0.975, abs=1e-10)
    assert _ncf_cdf_by_series(f, d1, d2, lam_high) == pytest.approx(0.025, abs=1e-10)
    eta2 = d1 * f / (d1 * f + d2)
    assert low < eta2 < high


def test_eta_squared_interval_starts_at_zero_when_no_effect_is_inside():
    # p = .82 > alpha / 2: the lower lambda would be negative, so the interval reaches 0
    low, high = st.eta_squared_ci(0.2, 2, 30, 0.95)
    assert low == 0.0 and 0 < high < 1
    assert _ncf_cdf_by_series(0.2, 2, 30, high * 33 / (1 - high)) == pytest.approx(0.025,
                                                                                    abs=1e-10)
    assert all(np.isnan(st.eta_squared_ci(float("inf"), 2, 30)))


def test_holm_adjust_known_example():
    # Hand computation of Holm (1979): sorted p 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1
    # = 0.02, 0.03, 0.06, 0.04 -> running max 0.02, 0.03, 0.06, 0.06 (same as R
    # p.adjust(c(0.01, 0.04, 0.03, 0.005), "holm")).
    p = np.array([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(st.holm_adjust(p), [0.03, 0.06, 0.06, 0.02], rtol=1e-14)
    np.testing.assert_array_equal(p, [0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(st.holm_adjust([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    with pytest.raises(ValueError):
        st.holm_adjust([0.2, 1.5])


def test_holm_adjust_equals_statsmodels_bit_for_bit():
    # reference: statsmodels multipletests(method="holm"), whose arithmetic holm_adjust
    # writes out (without its gc.collect); ties, ones, zeros and random families
    from statsmodels.stats.multitest import multipletests

    rng = np.random.default_rng(12)
    families = [np.array([0.01, 0.01, 0.2, 0.2, 0.0, 1.0]), np.array([0.3]), np.array([])]
    families += [rng.uniform(0, 0.2, k) ** rng.uniform(0.5, 3) for k in (2, 5, 17, 200)]
    families += [np.round(rng.uniform(0, 1, 40), 2)]
    for p in families:
        want = multipletests(p, method="holm")[1] if p.size else p
        assert np.array_equal(st.holm_adjust(p), want), p


# ---------------------------------------------------------------------------
# Published Tables 5-9 (study.md section 5) from their printed N, mean and SD
# ---------------------------------------------------------------------------
# Tolerance policy: the printed inputs are rounded, so a statistic recomputed from them
# can differ from the published one (computed by SPSS from unrounded data) by up to the
# propagated input rounding plus the rounding of the published statistic itself. The
# propagated part is the first-order worst case sum_i |f(x + h_i e_i) - f(x - h_i e_i)| / 2
# with h_i half a unit of the last printed decimal of input i.


def _half(decimals: int) -> float:
    return 0.5 * 10.0 ** -decimals


def _propagated_rounding(fn, inputs, halfwidths):
    """First-order worst-case change of ``fn`` (scalar or array) over the rounding box."""
    x = np.asarray(inputs, dtype=float)
    spread = 0.0
    for i, h in enumerate(halfwidths):
        if h:
            up, down = x.copy(), x.copy()
            up[i] += h
            down[i] -= h
            spread = spread + np.abs(np.asarray(fn(up)) - np.asarray(fn(down))) / 2.0
    return spread


def _rounding_tolerance(fn, inputs, halfwidths, output_decimals):
    """Propagated input rounding + rounding of the published output."""
    return _propagated_rounding(fn, inputs, halfwidths) + _half(output_decimals)


def _assert_within(computed: float, published: float, tol: float, what: str):
    assert abs(computed - published) <= tol, (
        f"{what}: computed {computed:.6g} vs published {published} (tolerance {tol:.3g})")


def test_table5_t_tests_reproduce_from_summary():
    # study.md section 5 Table 5: t = -8.284 (equal variances), -8.276 (not assumed),
    # p = .000. Means printed to 4 decimals, SDs to 5: tolerance ~0.0082 in t (propagated
    # 0.0077 + .0005); computed -8.2815 / -8.2736, i.e. 0.0025 from the printed values.
    t5 = pub.TABLE5
    (g1, g2) = t5.groups
    x0 = [g1.mean, g1.sd, g2.mean, g2.sd]
    h = [_half(t5.mean_decimals), _half(t5.sd_decimals)] * 2

    def run(x):
        return st.ttest_from_summary(g1.n, x[0], x[1], g2.n, x[2], x[3])

    res = run(x0)
    for attr, published in (("pooled", t5.t_equal_var), ("welch", t5.t_unequal_var)):
        tol = _rounding_tolerance(lambda x, a=attr: getattr(run(x), a).t, x0, h,
                                  t5.stat_decimals)
        assert tol < 0.01
        _assert_within(getattr(res, attr).t, published, tol, f"Table 5 {attr} t")
        assert getattr(res, attr).p < _half(t5.p_decimals)  # printed .000
    assert res.pooled.df == g1.n + g2.n - 2 == 411


@pytest.mark.parametrize("table", [pub.TABLE6, pub.TABLE8], ids=["Table 6", "Table 8"])
def test_anova_tables_reproduce_from_summary(table):
    # study.md section 5 Table 6 (F = 18.788, p = .000) and Table 8 (F = 0.509,
    # p = .602). Table 6 prints means and SDs to 3 decimals only, which alone allows
    # |dF| ~ 0.55 (computed 18.970, off by 0.18); Table 8 (4-5 decimals) allows
    # |dF| ~ 0.0065 (computed 0.5045, off by 0.0045) and |dp| ~ 0.004 (0.6046 vs .602).
    # The tighter checks through the 5-decimal Tukey tables are further down.
    ns = [g.n for g in table.groups]
    x0 = [g.mean for g in table.groups] + [g.sd for g in table.groups]
    h = [_half(table.mean_decimals)] * 3 + [_half(table.sd_decimals)] * 3

    def run(x):
        return st.anova_from_summary(ns, x[:3], x[3:])

    res = run(x0)
    assert (res.df_between, res.df_within) == (2, sum(ns) - 3)
    _assert_within(res.f, table.f, _rounding_tolerance(lambda x: run(x).f, x0, h,
                                                       table.stat_decimals), f"{table.table} F")
    if table.p == 0.0:
        assert res.p < _half(table.p_decimals)
    else:
        _assert_within(res.p, table.p, _rounding_tolerance(lambda x: run(x).p, x0, h,
                                                           table.p_decimals), f"{table.table} p")
    # printed SE = SD / sqrt(N)
    for g, summary in zip(table.groups, res.groups, strict=True):
        _assert_within(summary.se, g.se, _half(table.se_decimals)
                       + _half(table.sd_decimals) / math.sqrt(g.n), f"{table.table} SE")


@pytest.mark.parametrize(("anova", "tukey"), [(pub.TABLE6, pub.TABLE7), (pub.TABLE8, pub.TABLE9)],
                         ids=["Table 7", "Table 9"])
def test_tukey_tables_reproduce_from_summary(anova, tukey):
    # study.md section 5 Tables 7 and 9 recomputed from the N/mean/SD of Tables 6 and 8.
    # Mean differences and SEs within the propagated rounding of those inputs; the SE
    # also within the 1e-4 asked for. p within propagated rounding (for Table 7's 2-3
    # pair that is ~0.03: a 3-decimal mean difference of 0.007 vs 0.00714 printed gives
    # p = .896 vs .892; Table 9's p tolerances are 0.0025-0.004).
    ns = [g.n for g in anova.groups]
    labels = [g.label for g in anova.groups]
    df = sum(ns) - 3
    x0 = [g.mean for g in anova.groups] + [g.sd for g in anova.groups]
    h = [_half(anova.mean_decimals)] * 3 + [_half(anova.sd_decimals)] * 3
    pairs = [(0, 1), (0, 2), (1, 2)]

    def diff_se(x):  # rows x (diff, SE); SE = sqrt(MSE (1/ni + 1/nj)), MSE pooled from SDs
        mse = st.anova_from_summary(ns, x[:3], x[3:]).ms_within
        return np.array([[x[i] - x[j], math.sqrt(mse * (1 / ns[i] + 1 / ns[j]))]
                         for i, j in pairs])

    rows = st.tukey_from_summary(ns, x0[:3], x0[3:], labels=labels)
    np.testing.assert_allclose([[r.mean_diff, r.std_error] for r in rows], diff_se(x0),
                               rtol=1e-12)
    spread = _propagated_rounding(diff_se, x0, h)  # rows x (diff, SE)
    for k, (row, exp) in enumerate(zip(rows, tukey.rows, strict=True)):
        assert (row.group_i, row.group_j) == (exp.group_i, exp.group_j)
        name = f"{tukey.table} {row.group_i}-{row.group_j}"
        _assert_within(row.mean_diff, exp.mean_diff,
                       spread[k, 0] + _half(tukey.diff_decimals), f"{name} diff")
        _assert_within(row.std_error, exp.se, spread[k, 1] + _half(tukey.se_decimals),
                       f"{name} SE")
        assert abs(row.std_error - exp.se) < 1e-4
        if exp.p == 0.0:
            assert row.p_adj < _half(tukey.p_decimals)
        else:  # p depends on the inputs only through (diff, SE): chain the two bounds
            tol = _rounding_tolerance(lambda d: st.studentized_range_p(d[0], d[1], 3, df),
                                      [row.mean_diff, row.std_error], spread[k],
                                      tukey.p_decimals)
            _assert_within(row.p_adj, exp.p, tol, f"{name} p")


@pytest.mark.parametrize("tukey", [pub.TABLE7, pub.TABLE9], ids=["Table 7", "Table 9"])
def test_tukey_p_from_published_difference_and_se(tukey):
    # study.md section 5 Tables 7 and 9 are internally consistent: the printed p follows
    # from the printed 5-decimal difference and SE with k = 3 means and N - 3 df
    # (SPSS: q = |diff| / (SE / sqrt 2)). Tolerance: p rounding (.0005) plus propagated
    # 5-decimal rounding of diff and SE (<= 0.0002 here).
    anova = pub.TABLE6 if tukey is pub.TABLE7 else pub.TABLE8
    df = sum(g.n for g in anova.groups) - 3
    for row in tukey.rows:
        x0 = [row.mean_diff, row.se]
        h = [_half(tukey.diff_decimals), _half(tukey.se_decimals)]

        def p_of(x):
            return st.studentized_range_p(x[0], x[1], 3, df)

        if row.p == 0.0:
            assert p_of(x0) < _half(tukey.p_decimals)
        else:
            _assert_within(p_of(x0), row.p, _rounding_tolerance(p_of, x0, h, tukey.p_decimals),
                           f"{tukey.table} {row.group_i}-{row.group_j} p")
    # the three differences are consistent: (1-3) - (1-2) = (2-3), up to 5-decimal rounding
    d12, d13, d23 = (r.mean_diff for r in tukey.rows)
    assert abs((d13 - d12) - d23) <= 3 * _half(tukey.diff_decimals) + 1e-12


def test_table6_f_reproduces_from_table7_precision():
    # study.md section 5: Table 6's F = 18.788 is reproduced (18.786) when the group
    # means are taken from Table 7's 5-decimal differences and the MSE from Table 7's
    # SE (MSE = SE^2 / (1/n1 + 1/n2)); the 3-decimal means of Table 6 give 18.970.
    # Tolerance: propagated 5-decimal rounding of d12, d13 and SE (~0.014) + .0005.
    ns = [g.n for g in pub.TABLE6.groups]
    r12, r13, _ = pub.TABLE7.rows

    def f_of(x):
        d12, d13, se12 = x
        mse = se12 ** 2 / (1 / ns[0] + 1 / ns[1])
        return st.anova_from_summary(ns, [0.0, -d12, -d13], [math.sqrt(mse)] * 3).f

    x0 = [r12.mean_diff, r13.mean_diff, r12.se]
    tol = _rounding_tolerance(f_of, x0, [_half(5)] * 3, pub.TABLE6.stat_decimals)
    assert tol < 0.05
    _assert_within(f_of(x0), pub.TABLE6.f, tol, "Table 6 F via Table 7")


def test_table8_f_reproduces_from_table9_differences():
    # study.md section 5: Table 8's F = 0.509 with means from Table 9's 5-decimal
    # differences and Table 8's SDs (computed 0.5088; printed means give 0.5045).
    ns = [g.n for g in pub.TABLE8.groups]
    r12, r13, _ = pub.TABLE9.rows

    def f_of(x):
        return st.anova_from_summary(ns, [0.0, -x[0], -x[1]], x[2:]).f

    x0 = [r12.mean_diff, r13.mean_diff] + [g.sd for g in pub.TABLE8.groups]
    tol = _rounding_tolerance(f_of, x0, [_half(5)] * 5, pub.TABLE8.stat_decimals)
    assert tol < 0.005
    _assert_within(f_of(x0), pub.TABLE8.f, tol, "Table 8 F via Table 9")


def test_table4_counts_sum_to_70():
    # study.md section 5, Table 4 demographics (n = 70; "4+" adults = 8).
    assert set(pub.TABLE4_COUNTS) == {"gender", "age_group", "ethnicity", "education",
                                      "employment", "license", "vehicle_type", "income",
                                      "adults", "children"}
    for variable, counts in pub.TABLE4_COUNTS.items():
        assert sum(counts.values()) == pub.N_PARTICIPANTS, variable
        assert all(isinstance(c, str) for c in counts), variable
    assert pub.TABLE4_COUNTS["adults"]["4+"] == 8
    assert round(100 * 8 / 70, 1) == 11.4  # the printed percentage


# ---------------------------------------------------------------------------
# Mixed model
# ---------------------------------------------------------------------------


def _simulated_repeated_measures(effects=(0.0, 0.4, -0.2), sd_subject=0.5, sd_resid=0.3,
                                 n_subjects=40, reps=4, seed=11) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_subjects):
        u = rng.normal(0.0, sd_subject)
        for level, effect in zip("ABC", effects, strict=True):
            for _ in range(reps):
                rows.append((f"S{s:02d}", level, 1.0 + effect + u + rng.normal(0.0, sd_resid)))
    return pd.DataFrame(rows, columns=["participant", "intersection", "follow"])


@pytest.fixture(scope="module")
def simulated_fit():
    frame = _simulated_repeated_measures()
    before = frame.copy()
    res = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant")
    pd.testing.assert_frame_equal(frame, before)  # input untouched
    return frame, res


def test_mixed_model_recovers_simulated_random_intercept(simulated_fit):
    # Simulation with known truth: intercept 1, effects B +0.4 and C -0.2, random-
    # intercept variance 0.25, residual variance 0.09 (ICC 0.735).
    frame, res = simulated_fit
    assert res.converged is True
    assert (res.n_obs, res.n_groups) == (480, 40)
    assert res.reference_level == "A"
    fe = {e.term: e for e in res.fixed_effects}
    assert list(fe) == ["Intercept", "intersection[T.B]", "intersection[T.C]"]
    for term, truth in (("intersection[T.B]", 0.4), ("intersection[T.C]", -0.2)):
        assert abs(fe[term].estimate - truth) < 4 * fe[term].std_error
        assert fe[term].ci_low < truth < fe[term].ci_high
    assert res.random_intercept_variance == pytest.approx(0.25, rel=0.5)
    assert res.residual_variance == pytest.approx(0.09, rel=0.25)
    assert res.icc == pytest.approx(0.25 / 0.34, abs=0.1)
    assert res.wald_df == 2
    assert res.wald_p < 1e-10
    # joint Wald test of one contrast equals that contrast's z^2
    one = frame[frame["intersection"] != "C"]
    res1 = st.mixed_model_random_intercept(one, "follow", "intersection", "participant")
    assert res1.wald_chi2 == pytest.approx(res1.fixed_effects[1].z ** 2, rel=1e-10)


def test_mixed_model_matches_statsmodels_formula_fit(simulated_fit):
    # statsmodels smf.mixedlm("follow ~ C(intersection)", groups=participant), REML: the
    # explicit treatment-coded design is the same model (estimates equal; SEs equal up to
    # the optimizer's tolerance, the formula default being bfgs).
    import statsmodels.formula.api as smf

    frame, res = simulated_fit
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = smf.mixedlm("follow ~ C(intersection)", frame,
                          groups=frame["participant"]).fit(reml=True)
    np.testing.assert_allclose([e.estimate for e in res.fixed_effects], ref.fe_params,
                               rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose([e.std_error for e in res.fixed_effects], ref.bse_fe, rtol=1e-4)
    assert res.random_intercept_variance == pytest.approx(float(ref.cov_re.iloc[0, 0]), rel=1e-4)


def test_mixed_model_with_a_covariate_matches_statsmodels_formula_fit():
    # statsmodels smf.mixedlm("follow ~ C(intersection) + C(scenario)", groups=participant),
    # REML, and its wald_test_terms: the explicit design (factor dummies, then the
    # covariate's) is the same model; the factor's Wald test is the adjusted one
    import statsmodels.formula.api as smf

    rng = np.random.default_rng(5)
    rows = []
    for s in range(30):
        u = rng.normal(0.0, 0.1)
        for scenario, shift in ((5, 0.0), (6, 0.03), (7, -0.02), (8, -0.06)):
            for level, effect in zip("ABC", (0.0, 0.05, 0.1), strict=True):
                rows.append((f"S{s:02d}", level, scenario,
                             0.6 + effect + shift + u + rng.normal(0.0, 0.1)))
    frame = pd.DataFrame(rows, columns=["participant", "intersection", "scenario", "follow"])
    res = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant",
                                          covariates=("scenario",))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = smf.mixedlm("follow ~ C(intersection) + C(scenario)", frame,
                          groups=frame["participant"]).fit(reml=True)
        terms = ref.wald_test_terms(scalar=True).table
    assert [e.term for e in res.fixed_effects] == [
        "Intercept", "intersection[T.B]", "intersection[T.C]", "scenario[T.6]",
        "scenario[T.7]", "scenario[T.8]"]
    np.testing.assert_allclose([e.estimate for e in res.fixed_effects], ref.fe_params,
                               rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose([e.std_error for e in res.fixed_effects], ref.bse_fe, rtol=1e-4)
    assert (res.wald_df, res.covariate_tests[0].term, res.covariate_tests[0].df) == (
        2, "scenario", 3)
    assert res.wald_chi2 == pytest.approx(terms.loc["C(intersection)", "statistic"], rel=1e-4)
    assert res.covariate_tests[0].chi2 == pytest.approx(terms.loc["C(scenario)", "statistic"],
                                                        rel=1e-4)
    assert res.covariate_tests[0].p == pytest.approx(
        float(terms.loc["C(scenario)", "pvalue"]), rel=1e-3)
    # without covariates: no covariate tests, and the factor's test is the unadjusted one
    plain = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant")
    assert plain.covariate_tests == () and plain.wald_chi2 != pytest.approx(res.wald_chi2)
    assert math.isfinite(res.lrt_chi2)  # the random intercept's test, unless asked not to
    quick = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant",
                                            covariates=("scenario",), lrt=False)
    assert math.isnan(quick.lrt_chi2) and quick.wald_chi2 == res.wald_chi2
    # a covariate confounded with the factor (the same groups) cannot be estimated
    with pytest.raises(ValueError, match="rank deficient"):
        st.mixed_model_random_intercept(frame.assign(twin=frame["intersection"]), "follow",
                                        "intersection", "participant", covariates=("twin",))
    with pytest.raises(ValueError, match="needs at least 2 levels"):
        st.mixed_model_random_intercept(frame.assign(one=1), "follow", "intersection",
                                        "participant", covariates=("one",))
    # no optimizer: NaN estimates, and still one (NaN) test per covariate
    none = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant",
                                           covariates=("scenario",), methods=("nonexistent",))
    assert not none.converged and math.isnan(none.wald_chi2)
    assert [(t.term, t.df) for t in none.covariate_tests] == [("scenario", 3)]
    assert math.isnan(none.covariate_tests[0].chi2)


def _two_factor_frame(interaction: float, seed: int = 9) -> pd.DataFrame:
    """Participants x scenario (2) x intersection (3) cells; the scenario effect is 0.1 at
    intersection A and 0.1 - interaction at B and C."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(40):
        u = rng.normal(0.0, 0.05)
        for scenario in (5, 9):
            for level in "ABC":
                effect = 0.1 - (interaction if level != "A" and scenario == 9 else 0.0)
                rows.append((f"S{s:02d}", scenario, level,
                             0.7 + (effect if scenario == 9 else 0.0) + u
                             + rng.normal(0.0, 0.08)))
    return pd.DataFrame(rows, columns=["participant", "scenario", "intersection", "follow"])


def test_interaction_lrt_matches_statsmodels_ml_fits_and_finds_a_built_in_interaction():
    # LR = 2 (l(y ~ C(s) * C(i)) - l(y ~ C(s) + C(i))), both ML, random intercept: the
    # statsmodels formula fits' likelihoods (where they converge), on (a - 1)(b - 1) df;
    # a built-in interaction is found, none is found where there is none
    import statsmodels.formula.api as smf

    for size, significant in ((0.09, True), (0.0, False)):
        frame = _two_factor_frame(size)
        res = st.mixed_model_interaction_lrt(frame, "follow", "scenario", "intersection",
                                             "participant")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits = [smf.mixedlm(f, frame, groups=frame["participant"]).fit(reml=False,
                                                                         method="bfgs")
                    for f in ("follow ~ C(scenario) + C(intersection)",
                              "follow ~ C(scenario) * C(intersection)")]
        assert all(f.converged for f in fits)
        assert (res.term, res.df) == ("scenario:intersection", 2)
        assert res.chi2 == pytest.approx(2 * (fits[1].llf - fits[0].llf), rel=1e-5, abs=1e-6)
        assert (res.p < 0.01) is significant
    # a cell no row holds: the interaction's df is the rank it adds
    frame = _two_factor_frame(0.09)
    gap = frame[~((frame.scenario == 9) & (frame.intersection == "C"))]
    assert st.mixed_model_interaction_lrt(gap, "follow", "scenario", "intersection",
                                          "participant").df == 1
    # ... also at the reference level (9, A): 5 cells against 4 additive parameters
    gap = frame[~((frame.scenario == 9) & (frame.intersection == "A"))]
    res = st.mixed_model_interaction_lrt(gap, "follow", "scenario", "intersection",
                                         "participant")
    assert res.df == 1 and math.isfinite(res.chi2)


def test_mixed_model_without_subject_variance_does_not_raise():
    # Degenerate case (no between-subject variance, truth ICC = 0): the function returns,
    # never raises. Null factor effect: the Wald test must not be significant here.
    # - seed 0: the REML maximum is at variance 0. The profile fit says so, and the fixed
    #   effects' covariance is then the linear model's: OLS's SEs (statsmodels OLS, whose
    #   sigma^2 = RSS / (N - p) is the REML scale at gamma = 0), to 1e-12 relative.
    # - seed 3: an interior maximum just above 0. statsmodels' optimizer (asked for alone)
    #   warns (boundary / singular covariance) and the warnings are recorded.
    import statsmodels.formula.api as smf

    frame = _simulated_repeated_measures(effects=(0.0, 0.0, 0.0), sd_subject=0.0, seed=0)
    res = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant")
    assert res.converged and res.method == "profile"
    assert res.random_intercept_variance == 0.0 and res.icc == 0.0
    assert res.warnings == (f"profile: {st.PROFILE_BOUNDARY_MESSAGE}",)
    assert "on the boundary" in st.PROFILE_BOUNDARY_MESSAGE  # (not by itself a failure)
    ols = smf.ols("follow ~ C(intersection)", frame).fit()
    np.testing.assert_allclose([e.estimate for e in res.fixed_effects], ols.params,
                               rtol=1e-12)
    np.testing.assert_allclose([e.std_error for e in res.fixed_effects], ols.bse, rtol=1e-12)
    assert res.residual_variance == pytest.approx(ols.scale, rel=1e-12)
    assert res.wald_p > 0.01 and res.lrt_p == 1.0
    frame = _simulated_repeated_measures(effects=(0.0, 0.0, 0.0), sd_subject=0.0, seed=3)
    res = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant",
                                          methods=("lbfgs",))
    assert isinstance(res.converged, bool) and res.method == "lbfgs"
    assert res.warnings
    assert res.random_intercept_variance < 0.01
    assert res.wald_p > 0.01
    assert math.isfinite(res.fixed_effects[0].estimate)


def test_mixed_model_validation():
    # Input contract: ValueError, never assert.
    frame = _simulated_repeated_measures(n_subjects=3, reps=1)
    with pytest.raises(ValueError):
        st.mixed_model_random_intercept(frame, "nope", "intersection", "participant")
    bad = frame.copy()
    bad.loc[0, "follow"] = np.nan
    with pytest.raises(ValueError):
        st.mixed_model_random_intercept(bad, "follow", "intersection", "participant")


# ---------------------------------------------------------------------------
# Formatting, frequencies, validation
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(("p", "text"), [
    (1e-20, "p < .001"), (0.0, "p < .001"), (0.0004, "p < .001"), (0.00099999, "p < .001"),
    (0.001, "p = .001"), (0.03449, "p = .034"), (0.5, "p = .500"), (0.602, "p = .602"),
    (0.9994, "p = .999"), (0.9996, "p > .999"), (0.9999, "p > .999"), (1.0, "p > .999"),
    # onto a conventional level: the digits that tell the side of it
    (0.05, "p = .050"), (0.04999, "p = .04999"), (0.0496, "p = .0496"),
    (0.0504, "p = .0504"), (0.00996, "p = .00996"), (0.0951, "p = .095"),
    (0.0499999999, "p < .050"), (0.0500000001, "p > .050"),
])
def test_format_p_apa(p, text):
    # APA 7th ed. (section 6.36): exact p to 2-3 decimals without leading zero, p < .001
    # below .001; never "p = .000" (nor "p = 1.000").
    assert st.format_p_apa(p) == text
    assert ".000" not in st.format_p_apa(p)


def test_format_p_apa_never_prints_zero_on_a_grid():
    # Exhaustive check of the rule above on a log grid down to 1e-300.
    for p in np.concatenate([np.logspace(-300, 0, 2000), np.linspace(0, 1, 2001)]):
        text = st.format_p_apa(float(p))
        assert text not in ("p = .000", "p = 1.000")


def test_apa_sentences():
    # APA style examples: t(df) = stat, p; F(df1, df2) = stat, p; Welch df two decimals.
    assert st.apa_t(-8.284, 411, 1.7e-15) == "t(411) = -8.28, p < .001"
    assert st.apa_t(-8.276, 358.4321, 2e-15) == "t(358.43) = -8.28, p < .001"
    assert st.apa_f(18.788, 2, 820, 1e-8) == "F(2, 820) = 18.79, p < .001"
    assert st.apa_f(0.509, 2, 204, 0.602) == "F(2, 204) = 0.51, p = .602"
    assert st.apa_chi2(12.3456, 2, 0.0021) == "χ²(2) = 12.35, p = .002"
    assert st.apa_t(-0.001, 10, 0.999) == "t(10) = 0.00, p = .999"
    for bad in (-0.1, 1.1, float("nan")):
        with pytest.raises(ValueError):
            st.format_p_apa(bad)


def test_frequency_table_table4_style():
    # Table 4 of study.md section 5: gender F 41 / M 29 -> 58.6 % / 41.4 %.
    s = pd.Series(["F"] * 41 + ["M"] * 29)
    tab = st.frequency_table(s)
    assert list(tab.columns) == ["category", "n", "percent"]
    assert tab["category"].tolist() == ["F", "M"]
    assert tab["n"].tolist() == [41, 29]
    np.testing.assert_allclose(tab["percent"], [100 * 41 / 70, 100 * 29 / 70])
    lic = pub.TABLE4_COUNTS["license"]
    s2 = pd.Series([c for c, n in lic.items() for _ in range(n)] + [None])
    tab2 = st.frequency_table(s2, categories=list(lic) + ["Unknown"])
    assert tab2["category"].tolist() == ["No license", "Learner", "Class C", "Class A", "Unknown",
                                         "Missing"]
    assert tab2["n"].tolist() == [2, 6, 59, 3, 0, 1]
    assert tab2["percent"].sum() == pytest.approx(100.0)
    with pytest.raises(ValueError):
        st.frequency_table(s, categories=["F"])


def test_describe_groups_and_validation():
    # describe_groups: n, mean, sd (ddof=1), se = sd/sqrt(n), sorted groups (hand values).
    desc = st.describe_groups([1.0, 2.0, 3.0, 10.0, 14.0], ["b", "b", "b", "a", "a"])
    assert [g.label for g in desc] == ["a", "b"]
    assert desc[0].mean == 12.0 and desc[0].sd == pytest.approx(math.sqrt(8.0), rel=1e-15)
    assert desc[1].se == pytest.approx(1.0 / math.sqrt(3.0), rel=1e-15)
    cat = pd.Series(pd.Categorical(["lo", "hi", "lo", "hi"], categories=["lo", "hi"]))
    assert [g.label for g in st.describe_groups([1, 2, 3, 4], cat)] == ["lo", "hi"]
    with pytest.raises(ValueError):
        st.one_way_anova([1.0, 2.0, np.nan], [1, 1, 2])
    with pytest.raises(ValueError):
        st.one_way_anova([1.0, 2.0, 3.0], [1, 1])
    with pytest.raises(ValueError):
        st.one_way_anova([1.0, 2.0, 3.0], [1, 1, 1])
    with pytest.raises(ValueError):
        st.ttest_from_summary(1, 0.5, 0.1, 10, 0.4, 0.1)
    with pytest.raises(ValueError):
        st.paired_ttest([1, 2, 3], [1, 2])
    with pytest.raises(ValueError):
        st.tukey_hsd([1, 2, 3, 4], [1, 1, 2, 2], confidence=1.5)


def test_results_frame():
    # Convenience: pairwise rows -> DataFrame, one column per field.
    values, groups = _long(HAIR)
    frame = st.results_frame(st.tukey_hsd(values, groups))
    assert len(frame) == 6
    assert {"group_i", "group_j", "mean_diff", "std_error", "p_adj"} <= set(frame.columns)


def test_mixed_model_small_icc_converges_first_try_at_the_powell_optimum():
    # Small between-subject variance (truth ICC 0.04) and many subjects, as in the fleet
    # benchmark's study: from statsmodels' default start (ratio 1) L-BFGS ends on the
    # singular boundary and only the Powell fallback converged. From the moment start
    # L-BFGS converges first, to the same REML optimum as Powell from its default start
    # (log-likelihood equal to 1e-9 relative, variances to Powell's own tolerance). The
    # default, exact profile fit reaches it too, never below L-BFGS's.
    from statsmodels.regression.mixed_linear_model import MixedLM

    frame = _simulated_repeated_measures(effects=(0.0, 0.05, 0.08), sd_subject=0.06,
                                         sd_resid=0.29, n_subjects=300, reps=1, seed=5)
    res = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant",
                                          methods=("lbfgs",))
    assert res.converged and res.method == "lbfgs"
    exact = st.mixed_model_random_intercept(frame, "follow", "intersection", "participant")
    assert exact.converged and exact.method == "profile" and exact.warnings == ()
    assert exact.log_likelihood >= res.log_likelihood
    assert exact.log_likelihood == pytest.approx(res.log_likelihood, rel=1e-9)
    codes, _ = pd.factorize(frame["intersection"], sort=True)
    groups, _ = pd.factorize(frame["participant"], sort=True)
    exog = np.column_stack([np.ones(len(frame)), codes == 1, codes == 2]).astype(float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = MixedLM(frame["follow"].to_numpy(), exog, groups=groups,
                      exog_re=np.ones((len(frame), 1))).fit(reml=True, method="powell")
    for fit in (res, exact):
        assert fit.log_likelihood == pytest.approx(float(ref.llf), rel=1e-9)
        assert fit.log_likelihood >= float(ref.llf) - 1e-9
        assert fit.random_intercept_variance == pytest.approx(float(ref.cov_re[0, 0]), rel=1e-3)
        assert fit.residual_variance == pytest.approx(float(ref.scale), rel=1e-6)


def _unbalanced_design(seed: int, n_groups: int, sd_u: float):
    """y, X (intercept, a dummy, a continuous and a group-level covariate) and groups of
    1 to 8 rows."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 9, n_groups)
    groups = np.repeat(np.arange(n_groups), sizes)
    n = groups.size
    x = np.column_stack([np.ones(n), rng.integers(0, 2, n), rng.normal(0, 1, n),
                         rng.integers(0, 2, n_groups)[groups]])
    y = (x @ [0.5, 0.2, -0.1, 0.3] + rng.normal(0, sd_u, n_groups)[groups]
         + rng.normal(0, 1.0, n))
    return y, x, groups


@pytest.mark.parametrize("reml", [True, False])
def test_random_intercept_fit_is_statsmodels_at_the_exact_maximum(reml):
    # statsmodels MixedLM at the same parameters (b, gamma): its Hessian
    # (MixedLM.hessian, the loop over the groups this fit writes in closed form) to
    # 1e-12 relative, its profile log-likelihood to 1e-12; its fit started there stays
    # there (llf, SEs from cov_params, scale, random-intercept variance to 1e-9); and
    # the exact maximum is never below statsmodels' own fit from the moment start.
    # Unbalanced groups of 1-8 rows, a group-level covariate, balanced and not.
    from statsmodels.regression.mixed_linear_model import MixedLM, MixedLMParams

    for seed, n_groups, sd_u in ((1, 15, 0.7), (2, 200, 0.3), (3, 7, 1.0), (4, 300, 0.1)):
        y, x, groups = _unbalanced_design(seed, n_groups, sd_u)
        fit = st.random_intercept_fit(y, x, groups, reml=reml)
        assert fit is not None and fit.gamma > 0
        params = MixedLMParams.from_components(fe_params=fit.fe_params,
                                               cov_re=np.array([[fit.gamma]]))
        model = MixedLM(y, x, groups=groups, exog_re=np.ones((y.size, 1)))
        model.reml, model.cov_pen, model.fe_pen = reml, None, None  # (as fit() sets them)
        hess, _ = model.hessian(params)
        np.testing.assert_allclose(fit.hessian, hess, rtol=1e-12, atol=1e-12 * np.abs(hess).max())
        assert fit.log_likelihood == pytest.approx(model.loglike(params, profile_fe=False),
                                                   rel=1e-12)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            there = model.fit(start_params=params, reml=reml, method="lbfgs")
            own = model.fit(start_params=st._moment_start(y, x, groups), reml=reml,
                            method="lbfgs")
        assert fit.log_likelihood == pytest.approx(float(there.llf), rel=1e-12)
        np.testing.assert_allclose(np.sqrt(np.diag(fit.cov_fe)), there.bse_fe, rtol=1e-9)
        assert fit.scale == pytest.approx(float(there.scale), rel=1e-9)
        assert fit.random_intercept_variance == pytest.approx(float(there.cov_re[0, 0]),
                                                              rel=1e-9)
        assert fit.log_likelihood >= float(own.llf) - 1e-9 * abs(float(own.llf))


def test_random_intercept_reml_is_the_dense_restricted_likelihood_maximised():
    # definition (Harville 1977; Searle et al. 1992, 6.6): the REML log-likelihood
    # -(N-p) log(2 pi s2) / 2 - log|V| / 2 - log|X'V^-1 X| / 2 - r'V^-1 r / (2 s2) with the
    # N x N V = I + gamma Z Z' written out, s2 = r'V^-1 r / (N - p) at the GLS b, maximised
    # over gamma by bounded Brent; the fit's maximum, gamma and b agree to 1e-10 / 1e-6
    from scipy.optimize import minimize_scalar

    y, x, groups = _unbalanced_design(11, 15, 0.7)
    n, p = x.shape
    z = (groups[:, None] == np.arange(groups.max() + 1)).astype(float)

    def dense(gamma: float):
        v = np.eye(n) + gamma * z @ z.T
        vi = np.linalg.inv(v)
        a = x.T @ vi @ x
        beta = np.linalg.solve(a, x.T @ vi @ y)
        r = y - x @ beta
        s2 = float(r @ vi @ r) / (n - p)
        llf = -0.5 * ((n - p) * np.log(2 * np.pi * s2) + np.linalg.slogdet(v)[1]
                      + np.linalg.slogdet(a)[1] + (n - p))
        return llf, beta

    ref = minimize_scalar(lambda t: -dense(10.0 ** t)[0], bounds=(-4, 2), method="bounded",
                          options={"xatol": 1e-12})
    fit = st.random_intercept_fit(y, x, groups, reml=True)
    assert fit.log_likelihood == pytest.approx(-ref.fun, rel=1e-10)
    assert fit.log_likelihood >= -ref.fun - 1e-10 * abs(ref.fun)
    assert fit.gamma == pytest.approx(10.0 ** ref.x, rel=1e-6)
    np.testing.assert_allclose(fit.fe_params, dense(fit.gamma)[1], rtol=1e-12)


def test_random_intercept_fit_edges_from_the_review():
    # helper-43's cases (session 17):
    # - no estimate exists (one row per group; REML with as many groups as group-level
    #   columns, where log|X'V^-1X| cancels the between-group information and the profile
    #   is flat): None, and the mixed model reports NaN without trying an optimizer
    #   (statsmodels stopped at an arbitrary variance, 0.77 in the flat case)
    # - the gamma = 0 decision does not depend on the units of y (it did with a tolerance
    #   relative to the log-likelihood: gamma 8.6e-6 at y * 0.3, 0 at y * 1 or 1e3)
    # - a model explaining all but 1e-12 of y's variance is still estimated (tau^2 =
    #   0.38052 as without the slope; the residual floor was 1e-12 of the total)
    rng = np.random.default_rng(0)
    n = 60
    f = rng.integers(0, 3, n)
    frame = pd.DataFrame({"y": 0.3 * f + rng.normal(size=n), "f": f, "s": np.arange(n)})
    x = np.column_stack([np.ones(n), f == 1, f == 2]).astype(float)
    assert st.random_intercept_fit(frame.y.to_numpy(), x, np.arange(n)) is None
    res = st.mixed_model_random_intercept(frame, "y", "f", "s")
    assert (res.method, res.converged) == ("profile", False)
    assert res.warnings == (f"profile: {st.PROFILE_NO_FIT_MESSAGE}",)
    assert math.isnan(res.random_intercept_variance) and math.isnan(res.wald_chi2)
    g = np.repeat([0, 1], 30)
    f = np.tile([0, 1, 2], 20)
    flat = pd.DataFrame({"y": 0.3 * f + 2.0 * g + rng.normal(size=60), "f": f, "s": g, "c": g})
    res = st.mixed_model_random_intercept(flat, "y", "f", "s", covariates=("c",))
    assert res.method == "profile" and math.isnan(res.random_intercept_variance)

    rng = np.random.default_rng(3)
    sizes = rng.integers(1, 6, 30)
    g = np.repeat(np.arange(30), sizes)
    n = g.size
    x = np.column_stack([np.ones(n), rng.integers(0, 2, n), rng.normal(size=n),
                         rng.normal(size=30)[g]])
    y0 = x @ [1, 0.5, 0.2, 0.3] + rng.normal(size=n)
    u = rng.normal(size=30)[g]

    def gain(t: float) -> float:
        sums = st._group_sums(y0 + t * u, x, g)
        return st._profile_maximum(sums, True)[0] - sums.llf(0.0, True)

    lo, hi = 0.2, 0.3  # no gain at 0.2, 0.03 at 0.3: the amplitude where it is 3e-9
    for _ in range(60):
        lo, hi = (lo, (lo + hi) / 2) if gain((lo + hi) / 2) > 3e-9 else ((lo + hi) / 2, hi)
    assert 3e-9 < gain(hi) < 1e-8
    y = y0 + hi * u
    fits = [st.random_intercept_fit(c * y, x, g) for c in (1e-3, 0.3, 1.0, 1e3)]
    assert all(f.gamma > 0 for f in fits)  # (a gain 30 times the tolerance, at any scale)
    for c, fit in zip((1e-3, 0.3, 1.0, 1e3), fits, strict=True):
        # (a profile this flat fixes gamma to a few digits only)
        assert fit.gamma == pytest.approx(fits[2].gamma, rel=1e-2)
        np.testing.assert_allclose(np.sqrt(np.diag(fit.cov_fe)) / c,
                                   np.sqrt(np.diag(fits[2].cov_fe)), rtol=1e-4)

    rng = np.random.default_rng(5)
    g = np.repeat(np.arange(40), 5)
    z = rng.normal(size=200)
    x = np.column_stack([np.ones(200), z, rng.normal(size=40)[g]])
    e = rng.normal(size=200) + 0.7 * rng.normal(size=40)[g]
    base = st.random_intercept_fit(e, x, g)
    steep = st.random_intercept_fit(1e6 * z + e, x, g)
    assert steep is not None
    assert steep.random_intercept_variance == pytest.approx(base.random_intercept_variance,
                                                            rel=1e-4)
    # helper-44: X fits y exactly, with a large mean (rounding in y - Xb is eps |y|, far
    # above 1e-20 of the centred total): no estimate, as at mean 0 (a "fit" with gamma
    # 7e-7 and scale 2e-18, and an LR test at p 1e-184, under the centred floor alone)
    x2 = np.column_stack([np.ones(200), z])
    for mean in (0.0, 1e6, 1e8):
        assert st.random_intercept_fit(mean + z, x2, g) is None
        assert all(math.isnan(v) for v in st.random_intercept_ml(mean + z, x2, g))
        assert all(math.isnan(v) for v in st.random_intercept_lrt(mean + z, x2, g))


def test_random_intercept_lrt_against_statsmodels_ml_fits(simulated_fit):
    # LR = 2 (llf of smf.mixedlm(..., reml=False) - llf of smf.ols), p = 0.5 chi2_1.sf(LR)
    # (Self & Liang 1987: the variance tested on its boundary); the truth has an ICC of
    # 0.735, so the test rejects. Checked to 1e-9 relative against a profile likelihood
    # maximised apart (646.92925499 here; 6.02930282 for a subject SD of 0.05)
    import statsmodels.formula.api as smf

    frame, res = simulated_fit
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ml = smf.mixedlm("follow ~ C(intersection)", frame,
                         groups=frame["participant"]).fit(reml=False)
    ols = smf.ols("follow ~ C(intersection)", frame).fit()
    lr = 2 * (ml.llf - ols.llf)
    assert res.lrt_chi2 == pytest.approx(lr, rel=1e-6)
    assert res.lrt_p == pytest.approx(0.5 * sps.chi2.sf(lr, 1), rel=1e-4)
    assert res.lrt_p < 1e-10
    # a subject effect near zero: against the profile likelihood maximised by scipy over
    # the variance ratio (statsmodels' default bfgs stops 0.0017 below the maximum here)
    flat = _simulated_repeated_measures(sd_subject=0.05, seed=3)
    res0 = st.mixed_model_random_intercept(flat, "follow", "intersection", "participant")
    lr0 = max(0.0, 2 * (_profile_ml_llf(flat) - smf.ols("follow ~ C(intersection)",
                                                         flat).fit().llf))
    assert res0.lrt_chi2 == pytest.approx(lr0, abs=1e-5)
    assert res0.lrt_p == pytest.approx(0.5 * sps.chi2.sf(lr0, 1) if lr0 > 0 else 1.0,
                                       abs=1e-5)


def test_random_intercept_ml_is_the_dense_likelihood_maximised():
    # definition: the log-likelihood of y ~ N(X b, s2 (I + gamma Z Z')) maximised over b,
    # s2 and gamma >= 0, with the N x N covariance written out (scipy's multivariate normal
    # logpdf at the GLS b and s2 = r'V^-1 r / N, maximised over gamma by bounded Brent);
    # unbalanced groups of 1 to 8 rows; also against statsmodels' ML fit
    from scipy.optimize import minimize_scalar
    from statsmodels.regression.mixed_linear_model import MixedLM

    rng = np.random.default_rng(11)
    sizes = rng.integers(1, 9, 15)
    groups = np.repeat(np.arange(15), sizes)
    n = groups.size
    x = np.column_stack([np.ones(n), rng.integers(0, 2, n), rng.normal(0, 1, n)])
    y = x @ [0.5, 0.2, -0.1] + rng.normal(0, 0.7, 15)[groups] + rng.normal(0, 1.0, n)
    z = (groups[:, None] == np.arange(15)).astype(float)

    def dense(gamma: float) -> float:
        v = np.eye(n) + gamma * z @ z.T
        vi = np.linalg.inv(v)
        b = np.linalg.solve(x.T @ vi @ x, x.T @ vi @ y)
        r = y - x @ b
        return float(sps.multivariate_normal(x @ b, (r @ vi @ r / n) * v).logpdf(y))

    best = minimize_scalar(lambda g: -dense(g), bounds=(0.0, 20.0), method="bounded",
                           options={"xatol": 1e-10})
    llf, gamma = st.random_intercept_ml(y, x, groups)
    assert llf == pytest.approx(-best.fun, rel=1e-10)
    assert gamma == pytest.approx(best.x, rel=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = MixedLM(y, x, groups=groups, exog_re=np.ones((n, 1))).fit(reml=False,
                                                                       method="bfgs")
    assert ref.converged and llf == pytest.approx(float(ref.llf), rel=1e-7)
    assert llf >= float(ref.llf) - 1e-9
    # no between-group variance: the maximum is on the boundary, the linear model's
    # likelihood (gamma = 0)
    flat = x @ [0.5, 0.2, -0.1] + rng.normal(0, 1.0, n)
    flat = flat - np.bincount(groups, flat)[groups] / sizes[groups] + flat.mean()
    llf0, gamma0 = st.random_intercept_ml(flat, x, groups)
    b, *_ = np.linalg.lstsq(x, flat, rcond=None)
    rss = float(np.sum((flat - x @ b) ** 2))
    assert gamma0 == 0.0
    assert llf0 == pytest.approx(-0.5 * n * (np.log(2 * np.pi * rss / n) + 1), rel=1e-12)
    # a singular design has no likelihood maximum to report
    assert math.isnan(st.random_intercept_ml(y, np.column_stack([x, x[:, 1]]), groups)[0])


def _group_loop_ml_profile(y: np.ndarray, x: np.ndarray, groups: np.ndarray):
    """The ML profile log-likelihood in gamma, group by group (V_i = I + gamma J written
    out per group; an independent reference for random_intercept_ml)."""
    members = [np.flatnonzero(groups == k) for k in np.unique(groups)]
    n = y.size

    def llf(gamma: float) -> float:
        a, b, logdet = np.zeros((x.shape[1],) * 2), np.zeros(x.shape[1]), 0.0
        vis = []
        for rows in members:
            vi = np.linalg.inv(np.eye(len(rows)) + gamma)
            vis.append(vi)
            a += x[rows].T @ vi @ x[rows]
            b += x[rows].T @ vi @ y[rows]
            logdet += np.log1p(gamma * len(rows))
        beta = np.linalg.solve(a, b)
        q = sum(float((y[r] - x[r] @ beta) @ vi @ (y[r] - x[r] @ beta))
                for r, vi in zip(members, vis, strict=True))
        return -0.5 * (n * np.log(2 * np.pi * q / n) + logdet + n)

    return llf


def test_random_intercept_ml_finds_the_higher_of_two_peaks_and_peaks_past_1e6():
    # Review: a covariate whose within- and between-group slopes differ gives the profile
    # two peaks (here log10 gamma -0.81 and 0.67, the second higher and narrow); the search
    # refined only the best grid point and returned the lower one (0.34 short). And a
    # tiny within-group variance puts the maximum past gamma = 1e6, where the grid ended.
    # Reference: the group-by-group profile, maximised by bounded Brent near each peak
    from scipy.optimize import minimize_scalar

    rng = np.random.default_rng(277)
    sizes = rng.integers(1, 9, 2000)
    groups = np.repeat(np.arange(2000), sizes)
    n = groups.size
    x_between, x_within = rng.normal(0, 3.0, 2000), rng.normal(0, 1.0, n)
    x = np.column_stack([np.ones(n), x_between[groups] + x_within])
    e = rng.normal(0, 1, n)
    y = 1.38 * x_within + 0.19717 * x_between[groups] + rng.normal(0, 0.01, 2000)[groups] + e
    profile = _group_loop_ml_profile(y, x, groups)
    peaks = [minimize_scalar(lambda t: -profile(10 ** t), bounds=(c - 0.1, c + 0.1),
                             method="bounded", options={"xatol": 1e-9}) for c in (-0.8, 0.7)]
    assert -peaks[1].fun > -peaks[0].fun + 0.3  # two peaks, the second the higher
    llf, gamma = st.random_intercept_ml(y, x, groups)
    assert llf == pytest.approx(-peaks[1].fun, rel=1e-10)
    assert np.log10(gamma) == pytest.approx(peaks[1].x, abs=1e-4)
    # the maximum near gamma = 1.4e8 (within-group SD 1e-4 against a subject SD of 1)
    rng = np.random.default_rng(3)
    sizes = rng.integers(2, 6, 40)
    groups = np.repeat(np.arange(40), sizes)
    x = np.column_stack([np.ones(groups.size), rng.integers(0, 2, groups.size)]).astype(float)
    u = rng.normal(0, 1, 40)[groups]
    y = x @ [1.0, 0.5] + u + rng.normal(0, 1e-4, groups.size)
    profile = _group_loop_ml_profile(y, x, groups)
    ref = minimize_scalar(lambda t: -profile(10 ** t), bounds=(6, 11), method="bounded",
                          options={"xatol": 1e-9})
    llf, gamma = st.random_intercept_ml(y, x, groups)
    assert np.log10(gamma) == pytest.approx(ref.x, abs=1e-4) and ref.x > 8
    # (the reference inverts I + gamma J, condition ~ gamma n_i: about 1e-9 of rounding)
    assert llf == pytest.approx(-ref.fun, rel=1e-8) and llf >= -ref.fun - 1e-6


def test_random_intercept_ml_says_when_there_is_no_maximum_or_no_variance_ratio():
    # Review: degenerate data gave a huge "significant" LR (statsmodels' fits had failed
    # with NaN): y constant within groups beyond X has no maximum (l grows without bound
    # as gamma grows), y fitted by X exactly has no residual; one row per group leaves
    # gamma unidentified (LR 0, p 1); a maximum on the boundary is p = 1 exactly, not
    # rounding's 0.4999999
    rng = np.random.default_rng(5)
    groups = np.repeat(np.arange(30), 4)
    x = np.column_stack([np.ones(120), np.tile([0.0, 1.0], 60)])
    u = rng.normal(0, 1, 30)[groups]
    assert all(math.isnan(v) for v in st.random_intercept_ml(x @ [1.0, 0.5] + u, x, groups))
    assert all(math.isnan(v) for v in st.random_intercept_lrt(x @ [1.0, 0.5] + u, x, groups))
    assert all(math.isnan(v) for v in st.random_intercept_ml(x @ [1.0, 0.5], x, groups))
    y = x @ [1.0, 0.5] + rng.normal(0, 1, 120)
    llf, gamma = st.random_intercept_ml(y, x, np.arange(120))
    assert math.isnan(gamma) and math.isfinite(llf)
    assert st.random_intercept_lrt(y, x, np.arange(120)) == (0.0, 1.0)
    boundary = 0
    for seed in range(40):  # no group variance: about half the maxima are at gamma = 0
        y = x @ [1.0, 0.5] + np.random.default_rng(seed).normal(0, 1, 120)
        lr, p = st.random_intercept_lrt(y, x, groups)
        if st.random_intercept_ml(y, x, groups)[1] == 0.0:
            boundary += 1
            assert (lr, p) == (0.0, 1.0)
        else:
            assert lr > 0 and p < 0.5
    assert 5 < boundary < 35


def _profile_ml_llf(frame: pd.DataFrame) -> float:
    """Maximum log-likelihood of follow ~ C(intersection) + (1 | participant), profiled
    over gamma = var_u / var_e in [0, 10] by bounded Brent on the group-by-group profile
    (:func:`_group_loop_ml_profile`); an independent reference for the ML fit."""
    from scipy.optimize import minimize_scalar

    y = frame["follow"].to_numpy()
    levels = sorted(frame["intersection"].unique())
    x = np.column_stack([np.ones(len(y))] + [(frame["intersection"] == lv).to_numpy(float)
                                             for lv in levels[1:]])
    llf = _group_loop_ml_profile(y, x, frame["participant"].to_numpy())
    best = minimize_scalar(lambda g: -llf(g), bounds=(0.0, 10.0), method="bounded",
                           options={"xatol": 1e-12})
    return max(-best.fun, llf(0.0))


# ---------------------------------------------------------------------------
# Rank-based tests
# ---------------------------------------------------------------------------

# Hollander & Wolfe (1973), p. 116, the example of R's kruskal.test: mucociliary efficiency
# of normal subjects, subjects with obstructive airway disease, subjects with asbestosis.
HW_KRUSKAL = ([2.9, 3.0, 2.5, 2.6, 3.2], [3.8, 2.7, 4.0, 2.4], [2.8, 3.4, 3.7, 2.2, 2.0])
# Hollander & Wolfe (1973), p. 29, the paired example of R's wilcox.test: Hamilton
# depression scale factor IV at the first (x) and second (y) visit.
HW_DEPRESSION = ([1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30],
                 [0.878, 0.647, 0.598, 2.05, 1.06, 1.29, 1.06, 3.14, 1.29])
# Hollander & Wolfe (1973), p. 69, the two-sample example of R's wilcox.test: permeability
# constants of the human chorioamnion at term (x) and at 12-26 weeks (y).
HW_PERMEABILITY = ([0.80, 0.83, 1.89, 1.04, 1.45, 1.38, 1.91, 1.64, 0.73, 1.46],
                   [1.15, 0.88, 0.90, 0.74, 1.21])


def _pairs_above(a, b) -> float:
    """Pairs (a_i, b_j) with a_i > b_j, ties counting one half: U by its definition."""
    a, b = np.asarray(a, float)[:, None], np.asarray(b, float)[None, :]
    return float(np.sum(a > b) + 0.5 * np.sum(a == b))


def test_brunner_munzel_pain_scores_and_by_hand():
    # Brunner & Munzel (2000, Biometrical Journal 42, 17-25), pain scores after surgery
    # (SciPy's brunnermunzel example: W = 3.1374674823029505, p = 0.0057862086661515377);
    # W and its Satterthwaite df also by the paper's formulas, written out here
    x1 = np.array([1, 2, 1, 1, 1, 1, 1, 1, 1, 1, 2, 4, 1, 1], float)
    x2 = np.array([3, 3, 4, 3, 1, 2, 3, 1, 1, 5, 4], float)
    r = st.brunner_munzel(x2, x1)  # oriented x2 - x1: positive, x2 tends higher
    assert r.statistic == pytest.approx(3.1374674823029505, rel=1e-12)
    assert r.p == pytest.approx(0.0057862086661515377, rel=1e-10)
    n1, n2 = x1.size, x2.size
    ranks = sps.rankdata(np.concatenate([x1, x2]))
    r1, r2 = ranks[:n1], ranks[n1:]
    s1 = np.sum((r1 - sps.rankdata(x1) - r1.mean() + (n1 + 1) / 2) ** 2) / (n1 - 1)
    s2 = np.sum((r2 - sps.rankdata(x2) - r2.mean() + (n2 + 1) / 2) ** 2) / (n2 - 1)
    w = n1 * n2 * (r2.mean() - r1.mean()) / ((n1 + n2) * math.sqrt(n1 * s1 + n2 * s2))
    df = (n1 * s1 + n2 * s2) ** 2 / ((n1 * s1) ** 2 / (n1 - 1) + (n2 * s2) ** 2 / (n2 - 1))
    assert r.statistic == pytest.approx(w, rel=1e-12)
    assert r.df == pytest.approx(df, rel=1e-12) and round(r.df, 2) == 17.68
    assert r.p == pytest.approx(2 * sps.t.sf(w, df), rel=1e-10)
    assert r.effect_size == pytest.approx(2 * _pairs_above(x2, x1) / (n1 * n2) - 1)
    assert st.brunner_munzel(x1, x2).statistic == pytest.approx(-w, rel=1e-12)
    # complete separation: the placements do not vary, W is undefined
    sep = st.brunner_munzel([1, 2, 3], [4, 5, 6])
    assert math.isnan(sep.p) and sep.method.startswith("not computable")


def test_kruskal_wallis_hollander_wolfe_by_hand():
    # Hollander & Wolfe p.116 / R kruskal.test: "Kruskal-Wallis chi-squared = 0.77143,
    # df = 2, p-value = 0.68". By hand: rank sums 36, 36, 33 of N = 14 (no ties), H =
    # 12 / (N (N + 1)) sum R_i^2 / n_i - 3 (N + 1); chi-square(2) sf is exp(-H / 2)
    h = 12 / (14 * 15) * (36 ** 2 / 5 + 36 ** 2 / 4 + 33 ** 2 / 5) - 3 * 15
    values = np.concatenate(HW_KRUSKAL)
    groups = np.repeat(["normal", "obstructive", "asbestosis"], [5, 4, 5])
    r = st.kruskal_wallis(values, groups)
    assert r.statistic == pytest.approx(h, rel=1e-13) and round(r.statistic, 5) == 0.77143
    assert r.p == pytest.approx(math.exp(-h / 2), rel=1e-12) and round(r.p, 2) == 0.68
    assert (r.df, r.n, r.effect_size_name) == (2.0, 14, "epsilon_squared")
    assert r.effect_size == pytest.approx(h / 13, rel=1e-13)  # H / (n - 1)
    # labels as a list work too, and the order of the groups does not matter
    assert st.kruskal_wallis(values[::-1], list(groups[::-1])).statistic == pytest.approx(h)


def test_wilcoxon_signed_rank_depression_exact():
    # Hollander & Wolfe p.29 / R wilcox.test(x, y, paired = TRUE, alternative = "greater"):
    # "V = 40, p-value = 0.01953" (= 10 / 512); two-sided twice that. Checked here against
    # the exact null distribution enumerated over all 2^9 sign patterns of ranks 1..9
    x, y = HW_DEPRESSION
    r = st.wilcoxon_signed_rank(x, y)
    signs = (np.arange(512)[:, None] >> np.arange(9)) & 1
    t_null = signs @ np.arange(1, 10)
    exact = min(1.0, 2 * min(np.mean(t_null >= 40), np.mean(t_null <= 40)))
    assert (r.statistic, r.method, r.n, r.n_zero) == (40.0, "exact", 9, 0)
    assert r.p == pytest.approx(exact, rel=1e-12) and r.p == pytest.approx(20 / 512)
    assert r.effect_size == pytest.approx((40 - 5) / 45)  # (T+ - T-) / (T+ + T-), T- = 5


def test_mann_whitney_permeability_exact():
    # Hollander & Wolfe p.69 / R wilcox.test(x, y, alternative = "greater"): "W = 35,
    # p-value = 0.1272". Checked against the exact null distribution of U over all
    # C(15, 5) = 3003 splits of the ranks (no ties)
    from itertools import combinations as comb

    x, y = HW_PERMEABILITY
    r = st.mann_whitney_u(x, y)
    assert r.statistic == _pairs_above(x, y) == 35.0
    u_null = np.array([sum(s) - 15 for s in comb(range(1, 16), 5)])  # U of y per split
    u_null = 50 - u_null  # U of x
    upper = np.mean(u_null >= 35)
    assert round(upper, 4) == 0.1272
    assert r.method == "exact" and r.z is None
    assert r.p == pytest.approx(min(1.0, 2 * min(upper, np.mean(u_null <= 35))), rel=1e-12)
    assert r.effect_size == pytest.approx(2 * 35 / 50 - 1)


def test_mann_whitney_with_ties_normal_approximation_by_hand():
    # tied values (a follow percentage's 0s and 1s): U by its pairwise definition, z by the
    # tie-corrected variance n_a n_b / 12 ((N + 1) - sum(t^3 - t) / (N (N - 1))) with the
    # continuity correction, p = 2 sf(|z|) (SciPy's asymptotic method gives the same)
    a = np.array([0, 0, 0.25, 0.5, 1, 1, 1, 1, 0.75, 1, 0.5, 1])
    b = np.array([0, 0, 0, 0.25, 0.25, 0.5, 1, 0.75, 0, 1, 0.5])
    r = st.mann_whitney_u(a, b)
    u = _pairs_above(a, b)
    both = np.concatenate([a, b])
    _, t = np.unique(both, return_counts=True)
    n = both.size
    var = a.size * b.size / 12 * ((n + 1) - np.sum(t ** 3 - t) / (n * (n - 1)))
    z = (abs(u - a.size * b.size / 2) - 0.5) / math.sqrt(var)
    assert r.statistic == u and r.method == "normal approximation"
    assert r.z == pytest.approx(z, rel=1e-12)
    assert r.p == pytest.approx(2 * sps.norm.sf(z), rel=1e-12)
    assert r.effect_size == pytest.approx(2 * u / (a.size * b.size) - 1, rel=1e-12)


def test_wilcoxon_signed_rank_with_ties_and_zeros_few_pairs_is_exact_over_sign_flips():
    # ties and a zero among 8 pairs: the zero is dropped (R / SPSS 'wilcox'), and p is the
    # exact conditional one, enumerated here over the 2^7 sign patterns of the tied ranks
    a = np.array([0.50, 0.75, 1.00, 0.25, 0.90, 0.40, 1.00, 0.60])
    b = np.array([0.25, 0.50, 1.00, 0.50, 0.40, 0.15, 0.50, 0.85])
    d = a - b
    nz = d[d != 0]
    ranks = sps.rankdata(np.abs(nz))
    t_plus = ranks[nz > 0].sum()
    signs = (np.arange(2 ** nz.size)[:, None] >> np.arange(nz.size)) & 1
    t_null = signs @ ranks
    centre = ranks.sum() / 2
    exact = np.mean(np.abs(t_null - centre) >= abs(t_plus - centre) - 1e-9)
    r = st.wilcoxon_signed_rank(a, b)
    assert (r.n, r.n_zero, r.statistic) == (8, 1, t_plus)
    assert r.method == "exact (all sign permutations)"
    assert r.p == pytest.approx(exact, rel=1e-12)


def test_wilcoxon_signed_rank_many_pairs_normal_approximation_by_hand():
    rng = np.random.default_rng(7)
    a = rng.integers(0, 5, 60) / 4  # many ties and zeros, as follow percentages have
    b = rng.integers(0, 5, 60) / 4
    r = st.wilcoxon_signed_rank(a, b)
    d = (a - b)[a != b]
    ranks = sps.rankdata(np.abs(d))
    _, t = np.unique(np.abs(d), return_counts=True)
    m = d.size
    var = m * (m + 1) * (2 * m + 1) / 24 - np.sum(t ** 3 - t) / 48
    excess = ranks[d > 0].sum() - m * (m + 1) / 4
    z = np.sign(excess) * (abs(excess) - 0.5) / math.sqrt(var)
    assert r.method == "normal approximation" and r.n_zero == int(np.sum(a == b))
    assert r.z == pytest.approx(z, rel=1e-12)
    assert r.p == pytest.approx(2 * sps.norm.sf(abs(z)), rel=1e-12)


def test_wilcoxon_signed_rank_rounding_differences_are_zeros():
    # the same cell means summed in another order differ in the last bit: that is a zero
    # difference and a tie, not a sign
    a = np.array([0.1 + 0.2, 0.7, 0.9, 0.4, 0.65])
    b = np.array([0.3, 0.2 + 0.5 + 1e-16, 0.4, 0.9, 0.15])
    assert np.count_nonzero(a - b) == 5  # as floats, no difference is zero
    r = st.wilcoxon_signed_rank(a, b)
    # left: +.5, -.5, +.5, all tied at rank 2: T+ = 4, r = (4 - 2) / 6, and every sign
    # pattern is at least as far from the centre 3 as the observed one: p = 1
    assert (r.n_zero, r.statistic, r.p) == (2, 4.0, 1.0)
    assert r.effect_size == pytest.approx(1 / 3)


def test_friedman_by_hand():
    # 4 blocks x 3 conditions, no ties: rank sums 5, 8, 11; chi2 = 12 / (n k (k + 1))
    # sum R_j^2 - 3 n (k + 1) = 4.5; Kendall's W = 12 S / (n^2 (k^3 - k)) with
    # S = sum (R_j - 8)^2 = 18, i.e. 0.5625 = chi2 / (n (k - 1)); chi-square(2) sf exp(-2.25)
    blocks = [[0.1, 0.2, 0.3], [0.1, 0.3, 0.2], [0.1, 0.2, 0.3], [0.2, 0.1, 0.3]]
    r = st.friedman_test(blocks)
    assert r.statistic == pytest.approx(4.5, rel=1e-13)
    assert r.effect_size == pytest.approx(12 * 18 / (16 * 24), rel=1e-13) == 0.5625
    assert r.p == pytest.approx(math.exp(-2.25), rel=1e-12) and (r.df, r.n) == (2.0, 4)


def test_signed_rank_with_one_or_two_nonzero_differences():
    # a study job stopped on this: two zeros and one nonzero difference went to SciPy's
    # permutation method, which needs two values. With the zeros dropped first, untied
    # differences have the plain exact distribution: one difference, T+ in {0, 1}, p = 1;
    # two tied ones, T+ in {0, 1.5, 3}, the observed 1.5 at the centre: p = 1
    one = st.wilcoxon_signed_rank([1, 2, 3], [1, 2, 2.5])
    assert (one.p, one.method, one.n_zero, one.statistic) == (1.0, "exact", 2, 1.0)
    two = st.wilcoxon_signed_rank([1, 2, 3, 4], [1, 2, 2.5, 4.5])
    assert (two.p, two.method, two.statistic) == (1.0, "exact (all sign permutations)", 1.5)
    # four untied nonzero differences among zeros, all positive: exact 2 / 2^4
    four = st.wilcoxon_signed_rank([1, 2, 3, 4, 5, 6], [1, 2, 2.9, 3.8, 4.7, 5.6])
    assert four.method == "exact" and four.p == pytest.approx(2 / 16, rel=1e-12)


def test_rank_tests_tie_values_that_differ_only_by_rounding():
    # 0.1 + 0.2 is 0.30000000000000004: the same value as 0.3 for a rank test
    assert st.mann_whitney_u([0.1 + 0.2], [0.3]).statistic == 0.5
    assert st.brunner_munzel([0.1 + 0.2, 0.5], [0.3, 0.7]).effect_size == pytest.approx(-0.25)
    kw = st.kruskal_wallis([0.1 + 0.2, 0.3, 0.3, 0.1 + 0.2], ["a", "a", "b", "b"])
    assert math.isnan(kw.p) and kw.method.startswith("not computable")
    # a block whose three means differ only in the last bits orders nothing (the review's
    # case: it gave chi-square 4.0, p = .135, W = .667 before the grid)
    blocks = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [0.5, 0.5, 0.5]])
    blocks[:, 1] = [0.30000000000000004 - 0.2, 0.1 + 0.2, 0.5]
    fr = st.friedman_test(blocks)
    assert math.isnan(fr.p) and fr.method == "not computable (no block varies)"


def test_kruskal_wallis_and_kendalls_w_tie_corrections_by_hand():
    # H with ties = H_untied(mid-ranks) / (1 - sum(t^3 - t) / (N^3 - N)) (Kruskal & Wallis
    # 1952); Kendall's W with ties = 12 S / (n^2 (k^3 - k) - n sum_blocks sum(t^3 - t))
    # (Kendall & Babington Smith 1939), with S over the column rank sums
    values = np.array([1, 2, 2, 3, 3, 3, 4, 5, 5, 6], float)
    groups = np.array(list("aaabbbbccc"))
    ranks = sps.rankdata(values)
    n = values.size
    h0 = 12 / (n * (n + 1)) * sum(ranks[groups == g].sum() ** 2 / np.sum(groups == g)
                                  for g in "abc") - 3 * (n + 1)
    _, t = np.unique(values, return_counts=True)
    h = h0 / (1 - np.sum(t ** 3 - t) / (n ** 3 - n))
    r = st.kruskal_wallis(values, groups)
    assert r.statistic == pytest.approx(h, rel=1e-12) and r.df == 2.0
    blocks = np.array([[1, 1, 2], [1, 2, 3], [2, 2, 2], [3, 1, 2], [1, 3, 3]], float)
    rk = np.apply_along_axis(sps.rankdata, 1, blocks)
    nb, k = blocks.shape
    big_s = np.sum((rk.sum(axis=0) - nb * (k + 1) / 2) ** 2)
    ties = sum(np.sum(c ** 3 - c) for c in
               (np.unique(row, return_counts=True)[1].astype(float) for row in blocks))
    w = 12 * big_s / (nb ** 2 * (k ** 3 - k) - nb * ties)
    fr = st.friedman_test(blocks)
    assert fr.effect_size == pytest.approx(w, rel=1e-12)
    assert fr.statistic == pytest.approx(w * nb * (k - 1), rel=1e-12)


def test_rank_tests_with_nothing_to_rank_say_so_and_bad_input_raises():
    for r in (st.mann_whitney_u([1, 1], [1, 1, 1]),
              st.kruskal_wallis([2, 2, 2, 2], ["a", "a", "b", "c"]),
              st.wilcoxon_signed_rank([1, 2, 3], [1, 2, 3]),
              st.friedman_test([[1, 1, 1], [2, 2, 2]])):
        assert math.isnan(r.p) and r.method.startswith("not computable"), r
    with pytest.raises(ValueError, match="same length"):
        st.wilcoxon_signed_rank([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="k >= 3"):
        st.friedman_test([[1, 2], [2, 1]])
    with pytest.raises(ValueError, match="at least 2 groups"):
        st.kruskal_wallis([1, 2, 3], ["a", "a", "a"])
    with pytest.raises(ValueError):
        st.mann_whitney_u([1, np.nan], [2, 3])


# ---------------------------------------------------------------------------
# Sensitivity (smallest detectable effect)
# ---------------------------------------------------------------------------


def test_sensitivity_reproduces_r_and_cohens_tables():
    # R stats::power.t.test(power = .90, delta = 1) -> n = 22.02110 per group (its help
    # page example); R solves with uniroot's default tolerance (~1e-4), so 1e-5 here
    assert st.ttest_sensitivity(22.02110, 22.02110, power=0.90) == pytest.approx(1.0, rel=1e-5)
    # R pwr::pwr.anova.test(f = .28, k = 4, power = .80) -> n = 35.75789 per group (Cohen
    # 1988, exercise 8.10)
    assert st.anova_sensitivity(4 * 35.75789, 4) == pytest.approx(0.28, rel=1e-5)
    # Cohen (1988) Table 2.4.1: d = .50 at power .80, two-sided alpha .05 needs n = 64 per
    # group: 64 detect d = .50, 63 do not
    assert st.ttest_sensitivity(64, 64) <= 0.5 < st.ttest_sensitivity(63, 63)
    # G*Power (exact noncentral F): f = .25, k = 3, power .80 needs N = 159, not 156
    assert st.anova_sensitivity(159, 3) <= 0.25 < st.anova_sensitivity(156, 3)


@pytest.mark.parametrize("n_a, n_b, alpha, power", [
    (206, 207, 0.05, 0.80), (10, 30, 0.01, 0.90), (2, 3, 0.05, 0.80), (500, 40, 0.10, 0.5)])
def test_the_smallest_effect_has_the_power_asked_for(n_a, n_b, alpha, power):
    # the root's defining property, checked with the power functions, and those against
    # statsmodels' TTestIndPower / FTestAnovaPower wherever statsmodels is finite
    from statsmodels.stats.power import FTestAnovaPower, TTestIndPower

    d = st.ttest_sensitivity(n_a, n_b, alpha=alpha, power=power)
    assert st.ttest_power(d, n_a, n_b, alpha) == pytest.approx(power, abs=1e-10)
    assert st.ttest_power(0.999 * d, n_a, n_b, alpha) < power
    f = st.anova_sensitivity(n_a + n_b, 3, alpha=alpha, power=power)
    assert st.anova_power(f, n_a + n_b, 3, alpha) == pytest.approx(power, abs=1e-10)
    for effect in (0.0, 0.3 * d, d, 2 * d):
        ours = st.ttest_power(effect, n_a, n_b, alpha)
        theirs = TTestIndPower().power(effect_size=effect, nobs1=n_a, ratio=n_b / n_a,
                                       alpha=alpha, alternative="two-sided")
        if np.isfinite(theirs):
            assert ours == pytest.approx(theirs, rel=1e-12)
        assert FTestAnovaPower().power(effect_size=effect, nobs=n_a + n_b, alpha=alpha,
                                       k_groups=3) == pytest.approx(
            st.anova_power(effect, n_a + n_b, 3, alpha), rel=1e-12)
    assert st.ttest_power(0.0, n_a, n_b, alpha) == pytest.approx(alpha, rel=1e-12)
    # no effect: the level (scipy 1.17's ncf.sf gives alpha - 1 at noncentrality 0)
    assert st.anova_power(0.0, n_a + n_b, 3, alpha) == pytest.approx(alpha, rel=1e-12)


def test_t_power_stays_finite_at_large_noncentrality():
    # scipy 1.17's nct.cdf(-c) is NaN at noncentrality ~10 with df 411 (and statsmodels'
    # two-sided power with it); the far tail taken as sf(c) at -nc is 0 there. Reference:
    # the near tail alone, P(T > c) = 1 - 2.6e-21 by the normal approximation, is 1 to
    # double precision (scipy's nct.sf gives 1 - 1.1e-16), and the far tail P(T < -c) < 1e-30
    assert st.ttest_power(1.0, 206, 207, 0.05) == pytest.approx(1.0, abs=2e-16)
    for d in (0.9, 1.5, 3.0):
        assert np.isfinite(st.ttest_power(d, 206, 207, 0.05))


def test_paired_sensitivity_reproduces_gpower_and_statsmodels():
    # G*Power, "difference from constant" (paired), d_z = .50, power .80, two-sided
    # alpha .05: 34 pairs (actual power 0.8078); 33 do not reach .80
    from statsmodels.stats.power import TTestPower

    assert st.paired_ttest_power(0.5, 34, 0.05) == pytest.approx(0.8078, abs=5e-5)
    assert st.paired_ttest_sensitivity(34) <= 0.5 < st.paired_ttest_sensitivity(33)
    for n, alpha, power in ((69, 0.05, 0.8), (5, 0.01, 0.9), (2, 0.05, 0.5)):
        dz = st.paired_ttest_sensitivity(n, alpha=alpha, power=power)
        assert st.paired_ttest_power(dz, n, alpha) == pytest.approx(power, abs=1e-10)
        for effect in (0.0, 0.5 * dz, dz):
            assert st.paired_ttest_power(effect, n, alpha) == pytest.approx(TTestPower().power(
                effect_size=effect, nobs=n, alpha=alpha, alternative="two-sided"), rel=1e-12)
    with pytest.raises(ValueError, match="at least 2 pairs"):
        st.paired_ttest_sensitivity(1)


def test_sensitivity_rejects_what_it_cannot_compute():
    with pytest.raises(ValueError, match="at least 2"):
        st.ttest_sensitivity(1, 20)
    with pytest.raises(ValueError, match="power must be in"):
        st.ttest_sensitivity(20, 20, alpha=0.05, power=0.05)
    with pytest.raises(ValueError, match="more observations than groups"):
        st.anova_sensitivity(3, 3)
    with pytest.raises(ValueError, match="alpha must be in"):
        st.anova_sensitivity(30, 3, alpha=0.0)


# ----------------------------------------------------------------- fractional logit


def _bounded_cells(seed: int = 7, n_subjects: int = 25, levels=("a", "b", "c")):
    """Proportions per subject and level (a subject effect, cells at 0 and 1 included)."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_subjects):
        u = rng.normal(0.0, 0.6)
        for j, lev in enumerate(levels):
            for _ in range(rng.integers(1, 4)):
                p = 1.0 / (1.0 + math.exp(-(0.4 + 0.5 * j + u + rng.normal(0, 0.8))))
                y = 1.0 if p > 0.9 else (0.0 if p < 0.25 else p)
                rows.append({"y": y, "level": lev, "subject": f"s{s:02d}"})
    return pd.DataFrame(rows)


def test_fractional_logit_is_the_level_means_log_odds_with_a_hand_sandwich():
    # hand-computed: with treatment dummies of one factor the quasi-likelihood is
    # saturated in the means (score equations X'(y - mu) = 0), so b0 = logit(mean_ref)
    # and b_j = logit(mean_j) - b0; the cluster-robust covariance is the sandwich
    # (X'WX)^-1 (sum_g s_g s_g') (X'WX)^-1, W = mu (1 - mu), s_g = X_g'(y_g - mu_g), times
    # CRV1's G/(G-1) (N-1)/(N-K) (Stata's; Cameron & Miller 2015, eq. 11)
    frame = _bounded_cells()
    before = frame.copy()
    res = st.fractional_logit(frame, "y", "level", "subject", confidence=0.9)
    pd.testing.assert_frame_equal(frame, before)
    y = frame.y.to_numpy()
    levels = sorted(frame.level.unique())
    means = np.array([y[frame.level == lv].mean() for lv in levels])
    logit = np.log(means / (1 - means))
    want = np.r_[logit[0], logit[1:] - logit[0]]
    got = np.array([e.log_odds for e in res.effects])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert [e.mean for e in res.effects] == pytest.approx(means, rel=1e-12)
    assert [e.level for e in res.effects] == levels and res.reference_level == "a"
    X = np.column_stack([np.ones(len(y))] + [(frame.level == lv).to_numpy(float)
                                             for lv in levels[1:]])
    mu = means[[levels.index(lv) for lv in frame.level]]
    bread = np.linalg.inv(X.T @ (X * (mu * (1 - mu))[:, None]))
    meat = np.zeros((3, 3))
    for _, idx in frame.groupby("subject").indices.items():
        s_g = X[idx].T @ (y[idx] - mu[idx])
        meat += np.outer(s_g, s_g)
    G, N, K = frame.subject.nunique(), len(y), 3
    cov = bread @ meat @ bread * G / (G - 1) * (N - 1) / (N - K)
    se = np.sqrt(np.diag(cov))
    np.testing.assert_allclose([e.std_error for e in res.effects], se, rtol=1e-8)
    wald = want[1:] @ np.linalg.solve(cov[1:, 1:], want[1:])
    assert res.wald_chi2 == pytest.approx(wald, rel=1e-7) and res.wald_df == 2
    assert res.wald_p == pytest.approx(sps.chi2.sf(wald, 2), rel=1e-6)
    assert res.f == pytest.approx(wald / 2, rel=1e-7) and res.f_df2 == G - 1
    assert res.f_p == pytest.approx(sps.f.sf(wald / 2, 2, G - 1), rel=1e-6)
    t90 = sps.t.ppf(0.95, G - 1)  # every test on the clusters' df, as the joint F
    e = res.effects[1]
    assert (e.ci_low, e.ci_high) == pytest.approx((want[1] - t90 * se[1], want[1] + t90 * se[1]),
                                                 rel=1e-8)
    assert e.t == pytest.approx(want[1] / se[1], rel=1e-8)
    assert e.p == pytest.approx(2 * sps.t.sf(abs(want[1] / se[1]), G - 1), rel=1e-6)
    assert res.n_at_0 == int((y == 0).sum()) > 0 and res.n_at_1 == int((y == 1).sum()) > 0
    assert res.converged and res.n_clusters == G and res.n_obs == N
    # the subjects' labels do not matter, only who shares a cluster
    relabelled = frame.assign(subject=frame.subject.map(lambda s: s[::-1] + "x"))
    again = st.fractional_logit(relabelled, "y", "level", "subject", confidence=0.9)
    assert again.wald_chi2 == pytest.approx(res.wald_chi2, rel=1e-10)


def _set_level(frame, level, value):
    return frame.assign(y=frame.y.where(frame.level != level, value))


@pytest.mark.parametrize(("change", "note"), [
    # every 'c' cell at 1: infinite log-odds
    (lambda f: _set_level(f, "c", 1.0), "mean is 0 or 1 (infinite log-odds): c (1)"),
    # the clusters' scores sum to 0 (X'(y - mu) = 0), so G clusters give a sandwich of rank
    # at most G - 1: with 3 parameters and 3 subjects the Wald statistic came out -1e15
    (lambda f: f[f.subject.isin(["s00", "s01", "s02"])], "3 clusters for 3 parameters"),
    # level 'c' in one subject: its residuals there sum to 0, so its own error was 0 and
    # its contrast's SE that of the intercept alone
    (lambda f: f[(f.level != "c") | (f.subject == "s00")], "level c is observed in 1 cluster"),
    # cells that do not vary: residuals 0, SE 0, chi-square 1e33
    (lambda f: _set_level(f, "b", 0.4), "level b: every cell is 0.4"),
])
def test_fractional_logit_without_an_error_to_estimate_is_not_estimated(change, note):
    res = st.fractional_logit(change(_bounded_cells()), "y", "level", "subject")
    assert not res.converged and note in res.note
    assert all(math.isnan(e.log_odds) and math.isnan(e.p) for e in res.effects)
    assert math.isnan(res.wald_chi2) and math.isnan(res.f_p)


@pytest.mark.parametrize(("change", "message"), [
    (lambda f: f.assign(y=f.y * 1.5), r"must lie in \[0, 1\]"),
    (lambda f: f.assign(y=f.y.where(f.index != 3)), "missing values"),
    (lambda f: f.assign(level="a"), "at least 2 levels"),
    (lambda f: f.assign(subject="one"), "at least 2 distinct"),
])
def test_fractional_logit_validation(change, message):
    with pytest.raises(ValueError, match=message):
        st.fractional_logit(change(_bounded_cells()), "y", "level", "subject")
