"""The rank-based twins of the study's tests: recomputed from the cells and the matched
participant means with SciPy directly, their Holm families, their agreement with the
parametric tests, and what the report says when they disagree."""

from __future__ import annotations

import duckdb
import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests

from pipeline import study
from pipeline.calibration import register_macros
from pipeline.report import study as rep
from tests.test_study_report_text import uphill_guidance_passes

PIDS = [f"P{i:02d}" for i in range(12)]


def _run(follow: pd.DataFrame, analyses: tuple) -> dict:
    """The analyses' result rows as run_analyses builds them (t-tests and ANOVAs)."""
    params = study.StudyParams(analyses=analyses)
    out = {name: [] for name in study.TABLES}
    for a in analyses:
        (study.run_ttest if a.kind == "ttest" else study.run_anova)(a, follow, params, out)
    study.holm_within(out, params)
    study.within_comparisons(params, out)
    study.rank_twins(params, out)
    return out


def _intersection_study() -> tuple[pd.DataFrame, study.Analysis]:
    """12 participants x scenarios 6, 7 x intersections 1-3 (values on a 0.1 grid: ties),
    P03 without intersection 3 in scenario 7 (an aborted run)."""
    rng = np.random.default_rng(11)
    rows = [{"participant_id": p, "scenario": s, "intersection": i,
             "follow_pct": round(float(rng.uniform(0.2, 0.8)) * 10) / 10 + 0.05 * i}
            for p in PIDS for s in (6, 7) for i in (1, 2, 3)
            if not (p == "P03" and s == 7 and i == 3)]
    a = study.Analysis("by_int", "anova", "by intersection", factor="intersection",
                       scenarios=(6, 7), pair_on=("participant_id",))
    return pd.DataFrame(rows), a


def test_rank_twins_recompute_from_the_cells_and_the_matched_means():
    follow, a = _intersection_study()
    out = _run(follow, (a,))
    rows = {(r["design"], r["comparison"]): r for r in out["rank_test_result"]}
    assert len(rows) == 8  # per design: omnibus + 3 pairs
    # between subjects: SciPy's Kruskal-Wallis and Mann-Whitney (ties: asymptotic) on the
    # cells, the pairs Holm-adjusted among themselves. The cells are values on a 0.1 grid
    # plus 0.05 i, so some differ only in the last bits (0.25 + 0.1 against 0.3 + 0.05):
    # on the 1e-12 grid they tie, which moves H from 14.835 (unsnapped) to 14.001
    raw = {i: follow.loc[follow.intersection == i, "follow_pct"].to_numpy() for i in (1, 2, 3)}
    cells = {i: np.round(x, 12) for i, x in raw.items()}
    kw = sps.kruskal(*cells.values())
    assert sps.kruskal(*raw.values()).statistic != pytest.approx(kw.statistic)
    assert rows[("between", "omnibus")]["statistic"] == pytest.approx(kw.statistic, rel=1e-12)
    assert rows[("between", "omnibus")]["p"] == pytest.approx(kw.pvalue, rel=1e-12)
    pairs = [("1 vs 2", 1, 2), ("1 vs 3", 1, 3), ("2 vs 3", 2, 3)]
    assert not out["anova_result"][0]["variances_differ"]  # so: Mann-Whitney
    raw = [sps.mannwhitneyu(cells[i], cells[j], method="asymptotic") for _, i, j in pairs]
    holm = multipletests([r.pvalue for r in raw], method="holm")[1]
    for (name, _, _), r, h in zip(pairs, raw, holm, strict=True):
        row = rows[("between", name)]
        assert (row["statistic"], row["test"]) == (r.statistic, "mann_whitney_u")
        assert row["p"] == pytest.approx(r.pvalue, rel=1e-12)
        assert row["p_adj"] == pytest.approx(h, rel=1e-12)
    # within subjects, by hand: a participant's mean per intersection over the scenarios
    # it has at every intersection compared (P03: scenario 6 only whenever 3 is compared)
    def means(levels):
        out_rows = []
        for p in PIDS:
            mine = follow[follow.participant_id == p]
            keep = [s for s in (6, 7)
                    if set(levels) <= set(mine.loc[mine.scenario == s, "intersection"])]
            sel = mine[mine.scenario.isin(keep)]
            out_rows.append([sel.loc[sel.intersection == i, "follow_pct"].mean()
                             for i in levels])
        return np.array(out_rows)

    # means of values on a 0.05 grid differ by rounding: on the 1e-12 grid they tie (this
    # fixture has such a near-tie: unsnapped, Friedman's chi-square would be 5.391)
    blocks = means((1, 2, 3))
    fr = sps.friedmanchisquare(*np.round(blocks, 12).T)
    assert sps.friedmanchisquare(*blocks.T).statistic != pytest.approx(fr.statistic)
    assert rows[("within", "omnibus")]["statistic"] == pytest.approx(fr.statistic, rel=1e-12)
    within_p = [rows[("within", "omnibus")]["p"]]
    assert within_p[0] == pytest.approx(fr.pvalue, rel=1e-12)
    for name, i, j in pairs:
        m = means((i, j))
        # means of values on a 0.05 grid differ by rounding (0.1 vs 0.09999999999999998):
        # on the 1e-12 grid they tie, as they should
        d = np.round(m[:, 0] - m[:, 1], 12)
        w = sps.wilcoxon(d, correction=True)  # zeros dropped ('wilcox')
        row = rows[("within", name)]
        assert row["p"] == pytest.approx(w.pvalue, rel=1e-12)
        d = d[d != 0]  # participants with equal means at both intersections
        assert row["n_zero"] == 12 - d.size
        assert row["statistic"] == pytest.approx(sps.rankdata(np.abs(d))[d > 0].sum())
        within_p.append(row["p"])
    # the within-subject rank family is Holm-adjusted together
    adjusted = multipletests(within_p, method="holm")[1]
    got = [rows[("within", "omnibus")]["p_adj"]] + [rows[("within", n)]["p_adj"]
                                                     for n, _, _ in pairs]
    np.testing.assert_allclose(got, adjusted, rtol=1e-12)
    # each row names the twin whose p it is compared with
    paired = {f"{r['group_a']} vs {r['group_b']}": r for r in out["paired_test_result"]}
    assert rows[("within", "1 vs 3")]["parametric_p"] == paired["1 vs 3"]["p_holm"]
    assert rows[("within", "omnibus")]["parametric_p"] == \
        out["mixed_model_result"][0]["wald_p_holm"]
    assert rows[("between", "omnibus")]["parametric_test"] in ("one-way ANOVA F",
                                                               "Welch ANOVA (variances differ)")


@pytest.mark.parametrize("p_rank, effect, p_twin, diff, expected", [
    (0.01, 0.3, 0.02, 0.1, True),      # both significant, same direction
    (0.01, 0.3, 0.02, -0.1, False),    # both significant, opposite directions
    (0.20, 0.1, 0.01, 0.1, False),     # only the parametric test
    (0.01, 0.4, 0.30, 0.1, False),     # only the rank test
    (0.30, -0.1, 0.40, 0.1, True),     # neither (direction then does not matter)
    (0.01, 0.2, 0.001, None, True),    # omnibus: no direction
    (None, 0.2, 0.01, 0.1, None),      # a p missing: not compared
])
def test_same_conclusion(p_rank, effect, p_twin, diff, expected):
    assert study._same_conclusion(p_rank, effect, p_twin, diff, 0.05) is expected


def test_a_rank_test_that_disagrees_is_named_in_the_report():
    # scenario 9: everyone near 0.80; scenario 5: most near 0.85 but a quarter of the cells
    # at 0 (runs where the advice was ignored). The means differ the other way from most
    # values: the t-test and the Mann-Whitney test cannot agree
    rng = np.random.default_rng(2)
    rows = []
    for k, p in enumerate(PIDS * 3):
        rows.append({"participant_id": p, "scenario": 9, "intersection": k // 12 + 1,
                     "follow_pct": float(0.80 + rng.normal(0, 0.01))})
        rows.append({"participant_id": p, "scenario": 5, "intersection": k // 12 + 1,
                     "follow_pct": 0.0 if k % 4 == 0 else float(0.85 + rng.normal(0, 0.01))})
    t = study.Analysis("guid", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    out = _run(pd.DataFrame(rows), (t,))
    between = next(r for r in out["rank_test_result"] if r["design"] == "between")
    # the zeros spread scenario 5: Levene says the variances differ, the t-test reads Welch
    # and the rank twin is Brunner-Munzel (SciPy's, oriented 5 - 9)
    assert out["ttest_result"][0]["variances_differ"]
    x5 = [r["follow_pct"] for r in rows if r["scenario"] == 5]
    x9 = [r["follow_pct"] for r in rows if r["scenario"] == 9]
    bm = sps.brunnermunzel(x9, x5)
    assert between["test"] == "brunner_munzel" and between["p_adj"] == between["p"]
    assert between["statistic"] == pytest.approx(bm.statistic, rel=1e-12)
    assert between["p"] == pytest.approx(bm.pvalue, rel=1e-12)
    assert between["agree"] is False and between["effect_size"] > 0  # 5 tends higher
    assert out["ttest_result"][0]["mean_diff"] < 0  # ... while its mean is lower
    con = duckdb.connect()
    register_macros(con)
    for name in ("rank_test_result", "assumption_check"):
        study.write_table(con, study.TABLES[name], out[name])
    section = {"parameters": {"analyses": [{"name": "guid", "kind": "ttest",
                                            "title": "guidance", "factor": "scenario"}]}}
    # within subjects the two agree: P00, P04 and P08 have all three scenario-5 cells at 0
    # (differences -0.8), the other nine +0.05: neither the paired t-test nor the
    # signed-rank test (T+ = 45 of 78) is significant
    within = next(r for r in out["rank_test_result"] if r["design"] == "within")
    assert within["agree"] is True and within["statistic"] == 45.0
    text = "\n".join(rep.section_ranks(con, 0.05, section))
    assert "## Rank-based checks (no normality assumed)" in text
    assert "**1 of 2 rank tests reach another conclusion**" in text
    assert "*guidance*, 5 vs 9 (between subjects): Brunner-Munzel: W_BM(" in text
    assert f"against the {between['parametric_test']}, p" in text


def test_guidance_effect_rank_twins_use_its_matched_pass_means_and_its_own_family():
    # stop counts (0, 1, 2: ties and zero differences) and fuel per pass, voice minus
    # none; P03 has a partial pass at scenario 9, intersection 2 (dropped with its
    # scenario-1 counterpart in 1 vs 9). Reference: scipy.stats.wilcoxon on the matched
    # means built by hand, Holm over the guidance rank rows only
    rng = np.random.default_rng(5)
    rows = []
    for k, p in enumerate(PIDS):
        for s in (1, 5, 9):
            for inter in (1, 2, 3):
                rows.append({"participant_id": p, "scenario": s, "intersection": inter,
                             "complete": not (k == 3 and s == 9 and inter == 2),
                             "stops": int(rng.integers(0, 3)) - (s != 1) * int(k % 2 == 0),
                             "fuel_ml": 200 + 10 * (s != 1) + k + rng.normal(0, 4)})
    passes, scenarios = uphill_guidance_passes(rows)
    a = study.Analysis("ge", "guidance_effect", "guidance", pairs=((1, 5), (1, 9)),
                       metrics=("stops", "fuel_ml"), pair_on=("participant_id",))
    params = study.StudyParams(analyses=(a,))
    out = {name: [] for name in study.TABLES}
    study.run_guidance_effect(a, passes, scenarios, params, out)
    study.holm_within(out, params)  # must leave the guidance family alone
    study.rank_twins(params, out)
    ranks = {(r["comparison"], r["metric"]): r for r in out["rank_test_result"]}
    assert len(ranks) == 6 and all(r["design"] == "within" for r in ranks.values())
    done = passes[passes.complete].set_index(["participant_id", "scenario", "intersection"])
    raw_p = {}
    for metric in ("stops", "fuel_ml"):
        cells = done[metric].unstack("scenario")
        pair_means = {(n, v): cells[[n, v]].dropna().groupby(level="participant_id").mean()
                      for n, v in ((1, 5), (1, 9))}
        diffs = {f"{n} vs {v}": m[v] - m[n] for (n, v), m in pair_means.items()}
        diffs["pooled"] = sum(diffs.values()) / 2  # each participant's mean over the pairs
        for label, d in diffs.items():
            d = np.round(d.to_numpy(float), 9)
            r = ranks[(label, metric)]
            ref = sps.wilcoxon(d, correction=True)  # zero differences dropped ('wilcox')
            assert r["p"] == pytest.approx(ref.pvalue, rel=1e-12), (label, metric)
            assert r["n_zero"] == int(np.sum(d == 0)) and r["n"] == d.size
            raw_p[(label, metric)] = r["p"]
            twin = next(g for g in out["guidance_effect"]
                        if (g["comparison"], g["metric"]) == (label, metric))
            assert r["parametric_p"] == twin["p_holm"]
            assert r["group_a"] == twin["scenarios_voice"]
    assert any(r["n_zero"] > 0 for r in ranks.values())  # the stop counts tie
    keys = list(raw_p)
    adjusted = multipletests([raw_p[k] for k in keys], method="holm")[1]
    np.testing.assert_allclose([ranks[k]["p_adj"] for k in keys], adjusted, rtol=1e-12)


def test_brunner_munzel_undefined_for_separated_samples_falls_back_to_mann_whitney():
    # scenario 5's cells all below scenario 9's, with unequal spread (Levene rejects):
    # Brunner-Munzel's placement variance is 0, so the pair is ranked by Mann-Whitney
    rows = [{"participant_id": p, "scenario": s, "intersection": 1,
             "follow_pct": (0.1 + 0.04 * k) if s == 5 else (0.9 + 0.001 * k)}
            for k, p in enumerate(PIDS) for s in (5, 9)]
    t = study.Analysis("sep", "ttest", "separated", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    out = _run(pd.DataFrame(rows), (t,))
    assert out["ttest_result"][0]["variances_differ"]
    between = next(r for r in out["rank_test_result"] if r["design"] == "between")
    ref = sps.mannwhitneyu([r["follow_pct"] for r in rows if r["scenario"] == 5],
                           [r["follow_pct"] for r in rows if r["scenario"] == 9],
                           method="exact" if len(PIDS) <= 8 else "asymptotic")
    assert between["test"] == "mann_whitney_u" and between["statistic"] == 0.0
    assert between["p"] == pytest.approx(ref.pvalue, rel=1e-12) and between["p"] < 0.001
    assert between["effect_size"] == -1.0 and between["agree"] is True


def test_rank_section_when_nothing_can_be_compared_or_checked():
    # every twin missing and no Shapiro-Wilk check: the section says so instead of
    # "All 0 rank tests ... reach its conclusion" and "no evidence against normality"
    con = duckdb.connect()
    register_macros(con)
    row = {"analysis": "x", "design": "between", "test": "mann_whitney_u",
           "comparison": "5 vs 9", "group_a": "5", "group_b": "9", "n": 4, "statistic": 2.0,
           "p": 0.5, "p_adj": 0.5, "effect_size_name": "rank_biserial", "effect_size": 0.0,
           "method": "exact", "parametric_test": None, "parametric_p": None, "agree": None}
    study.write_table(con, study.TABLES["rank_test_result"], [row])
    study.write_table(con, study.TABLES["assumption_check"], [])
    text = "\n".join(rep.section_ranks(con, 0.05, {"parameters": {"analyses": []}}))
    assert "Shapiro-Wilk could not be computed" in text
    assert "No rank test could be compared with its parametric twin" in text
    assert "| — | — | — |" in text and "None" not in text  # twin, its p, agree
