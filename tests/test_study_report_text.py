"""What the study report says when a test's assumptions or results are degenerate, and the
pooled guidance comparison's unit of analysis."""

from __future__ import annotations

import duckdb
import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from pipeline import study
from pipeline.calibration import register_macros
from pipeline.report import study as rep

INFO = {5: {"information": "recommended_speed_voice"}, 9: {"information": "speed_change_voice"}}
PIDS = [f"P{i:02d}" for i in range(8)]


def _report(follow: pd.DataFrame, analyses: tuple) -> tuple[dict, str]:
    """Run the analyses as the job does and render their t-test and ANOVA sections."""
    params = study.StudyParams(analyses=analyses)
    out = {name: [] for name in study.TABLES}
    for a in analyses:
        (study.run_ttest if a.kind == "ttest" else study.run_anova)(a, follow, params, out)
    study.holm_within(out, params)
    study.within_comparisons(params, out)
    con = duckdb.connect()
    register_macros(con)
    for name in ("ttest_result", "anova_result", "anova_group", "tukey_result",
                 "games_howell_result", "assumption_check", "paper_comparison",
                 "sensitivity_result"):
        study.write_table(con, study.TABLES[name], out[name])
    section = {"parameters": {"analyses": [
        {"name": a.name, "kind": a.kind, "title": a.title, "factor": a.factor,
         "pair_on": list(a.pair_on)} for a in analyses]}}
    text = "\n".join(rep.section_ttests(con, section, INFO, 0.05)
                     + rep.section_anovas(con, section, 0.05))
    return out, text


def test_anova_with_a_zero_variance_group_does_not_cite_a_welch_test_that_does_not_exist():
    # everyone followed 100 % at intersection 3: Welch's ANOVA and Games-Howell are
    # undefined; the classical F (17.32, p < .001 on these data) is what the text reports
    rng = np.random.default_rng(3)
    rows = []
    for p in PIDS:
        rows += [{"participant_id": p, "scenario": 9, "intersection": 1,
                  "follow_pct": float(rng.uniform(0.2, 1.0))},
                 {"participant_id": p, "scenario": 9, "intersection": 2,
                  "follow_pct": float(rng.uniform(0.6, 1.0))},
                 {"participant_id": p, "scenario": 9, "intersection": 3, "follow_pct": 1.0}]
    a = study.Analysis("sc", "anova", "by intersection", factor="intersection", scenarios=(9,),
                       pair_on=("participant_id",))
    out, text = _report(pd.DataFrame(rows), (a,))
    r = out["anova_result"][0]
    assert r["variances_differ"] and r["welch_p"] is None
    assert "Welch ANOVA" not in text and "read the Welch" not in text
    assert "A one-way ANOVA found a statistically significant effect" in text
    assert f"F(2, 21) = {r['f']:.2f}, p < .001" in text
    assert "the Welch results are not computable" in text
    assert "Tukey HSD comparisons:" in text


def test_a_fractional_logit_that_cannot_be_estimated_says_why():
    # intersection 3 at 100 % for everyone: its log-odds are infinite. The tables hold
    # NULL estimates and the note; the report says "not estimated" with the reason and
    # still gives the other analysis its F test
    rng = np.random.default_rng(3)
    rows = []
    for p in PIDS:
        rows += [{"participant_id": p, "scenario": 9, "intersection": i,
                  "follow_pct": 1.0 if i == 3 else float(rng.uniform(0.2, 0.95))}
                 for i in (1, 2, 3)]
        rows += [{"participant_id": p, "scenario": 5, "intersection": i,
                  "follow_pct": float(rng.uniform(0.2, 0.95))} for i in (1, 2, 3)]
    capped = study.Analysis("capped", "anova", "capped", factor="intersection",
                            scenarios=(9,), pair_on=("participant_id",))
    fine = study.Analysis("fine", "anova", "fine", factor="intersection", scenarios=(5,),
                          pair_on=("participant_id",))
    params = study.StudyParams(analyses=(capped, fine))
    out = {name: [] for name in study.TABLES}
    for a in (capped, fine):
        study.run_anova(a, pd.DataFrame(rows), params, out)
    bad = next(r for r in out["fractional_logit_result"] if r["analysis"] == "capped")
    assert not bad["converged"] and "mean is 0 or 1" in bad["note"] and bad["f_p"] is None
    assert all(r["log_odds"] is None for r in out["fractional_logit_effect"]
               if r["analysis"] == "capped")
    con = duckdb.connect()
    register_macros(con)
    for name in ("fractional_logit_result", "fractional_logit_effect", "mixed_model_result"):
        study.write_table(con, study.TABLES[name], out[name])
    con.execute("CREATE TABLE study_parameter AS SELECT 'confidence' AS name, '0.95' AS value")
    section = {"parameters": {"analyses": [{"name": a.name, "title": a.title}
                                           for a in (capped, fine)]}}
    text = "\n".join(rep.section_bounded(con, 0.05, section))
    assert "*capped*: not estimated (a level's mean is 0 or 1 (infinite log-odds): 3 (1))" \
        in text
    good = next(r for r in out["fractional_logit_result"] if r["analysis"] == "fine")
    assert f"*fine*: F(2, {len(PIDS) - 1}) = {good['f']:.2f}" in text


def test_levene_not_computable_is_said_so_not_called_a_difference():
    # the absolute deviations from the group means are all 0.3 in both groups: Levene's
    # F is 0/0; the text must not say the variances differ while assuming they do not
    rows = []
    for i, p in enumerate(PIDS):
        rows += [{"participant_id": p, "scenario": 5, "intersection": 1,
                  "follow_pct": 0.2 if i % 2 else 0.8},
                 {"participant_id": p, "scenario": 9, "intersection": 1,
                  "follow_pct": 0.3 if i % 2 else 0.9}]
    t = study.Analysis("g", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    out, text = _report(pd.DataFrame(rows), (t,))
    levene = next(c for c in out["assumption_check"] if c["check_name"] == "levene")
    assert levene["holds"] is None and not out["ttest_result"][0]["variances_differ"]
    assert "Levene's test (mean-centred) is not computable" in text
    assert "variances differ" not in text
    assert "(equal variances assumed)" in text


def test_small_groups_do_not_lean_on_the_central_limit_theorem():
    rng = np.random.default_rng(5)
    rows = [{"participant_id": p, "scenario": s, "intersection": 1,
             "follow_pct": float(v)}
            for s in (5, 9) for p, v in zip(PIDS, rng.choice([0.0, 1.0], 8), strict=True)]
    t = study.Analysis("g", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    _, text = _report(pd.DataFrame(rows), (t,))
    assert "**normality fails** and the smallest group has n = 8, too few" in text
    assert "central limit theorem), and" not in text


def uphill_guidance_passes(rows: list[dict]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Pass rows of scenarios 1 (no information), 5 and 9 (voice) on the uphill road
    without traffic, with their ``information``; and that scenario catalog."""
    scenarios = pd.DataFrame({"scenario": [1, 5, 9],
                              "information": ["none", "recommended_speed_voice",
                                              "speed_change_voice"],
                              "road": ["uphill"] * 3, "traffic": ["none"] * 3})
    passes = pd.DataFrame(rows).merge(scenarios[["scenario", "information"]], on="scenario")
    return passes, scenarios


def test_pooled_guidance_effect_has_one_observation_per_participant():
    # reference: scipy.stats.ttest_rel on each participant's mean over the pairs of
    # (none, voice), each participant's passes of a pair averaged first over the
    # intersections it has complete in both scenarios (matched); scenario 1 is
    # the control of two pairs and must not make a participant count twice
    rng = np.random.default_rng(11)
    rows = []
    for k, p in enumerate(PIDS + ["P08", "P09"]):
        for s in (1, 5, 9):
            for inter in (1, 2, 3):
                rows.append({"participant_id": p, "scenario": s, "intersection": inter,
                             "complete": not (k == 3 and s == 9 and inter == 2),
                             "fuel_ml": 200 + 10 * (s != 1) + k + rng.normal(0, 4)})
    passes, scenarios = uphill_guidance_passes(rows)
    a = study.Analysis("ge", "guidance_effect", "guidance", pairs=((1, 5), (1, 9)),
                       metrics=("fuel_ml",), pair_on=("participant_id",))
    out = {name: [] for name in study.TABLES}
    study.run_guidance_effect(a, passes, scenarios, study.StudyParams(analyses=(a,)), out)
    pooled = next(r for r in out["guidance_effect"] if r["comparison"] == "pooled")
    # each pair on the intersections with a complete pass in both of its scenarios (P03's
    # partial pass at scenario 9, intersection 2 drops its scenario-1 counterpart in 1 vs 9)
    done = passes[passes.complete].set_index(["participant_id", "scenario", "intersection"])
    cells = done.fuel_ml.unstack("scenario")
    pair_means = [cells[[n, v]].dropna().groupby(level="participant_id").mean()
                  for n, v in ((1, 5), (1, 9))]
    none = ((pair_means[0][1] + pair_means[1][1]) / 2).to_numpy()
    voice = ((pair_means[0][5] + pair_means[1][9]) / 2).to_numpy()  # the pairs, averaged
    ref = sps.ttest_rel(voice, none)
    assert pooled["n_pairs"] == 10 and pooled["df"] == 9
    assert pooled["pair_on"] == "participant_id"
    assert pooled["mean_diff"] == pytest.approx(float(np.mean(voice - none)), rel=1e-12)
    assert pooled["t"] == pytest.approx(ref.statistic, rel=1e-10)
    assert pooled["p"] == pytest.approx(ref.pvalue, rel=1e-9)
    single = next(r for r in out["guidance_effect"] if r["comparison"] == "1 vs 5")
    assert single["n_pairs"] == 10


@pytest.mark.parametrize("offset", [0.125, 0.3])
def test_paired_differences_that_do_not_vary_leave_t_undefined(offset):
    # every participant the same amount higher with scenario 9: t = d / 0 is not a test
    # result (it printed "p < .001, significant"); t, p, CI and d_z are NULL, as in the
    # guidance comparison. 0.125 is exact in binary (SD 0); 0.3 is not, and these computed
    # differences spread by 5e-17 (t ~ 1e16 before rounding-level spreads counted as none)
    rng = np.random.default_rng(9)
    base = rng.uniform(0.1, 0.65, len(PIDS))  # + 0.3 stays a proportion
    rows = [{"participant_id": p, "scenario": s, "intersection": 1,
             "follow_pct": float(b + (offset if s == 9 else 0.0))}
            for s in (5, 9) for p, b in zip(PIDS, base, strict=True)]
    t = study.Analysis("g", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    out, _ = _report(pd.DataFrame(rows), (t,))
    paired = out["paired_test_result"][0]
    assert paired["n_pairs"] == 8 and paired["mean_diff"] == pytest.approx(-offset)
    assert paired["t"] is None and paired["p"] is None and paired["cohens_dz"] is None
    assert paired["cohens_dz_ci_low"] is None and paired["cohens_dz_ci_high"] is None


def test_effect_sizes_are_reported_with_their_confidence_intervals():
    # APA 7th ed. (2020) section 6.6: an effect size with its confidence interval. The
    # tables hold stats' noncentral intervals; the text prints them
    from pipeline import stats as st

    rng = np.random.default_rng(4)
    rows = [{"participant_id": p, "scenario": s, "intersection": i,
             "follow_pct": float(rng.uniform(0.3, 1.0) if s == 5 else rng.uniform(0.5, 1.0))}
            for s in (5, 9) for p in PIDS for i in (1, 2, 3)]
    t = study.Analysis("g", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    a = study.Analysis("i", "anova", "by intersection", factor="intersection",
                       scenarios=(5,), pair_on=("participant_id",))
    out, text = _report(pd.DataFrame(rows), (t, a))
    tt, an, paired = out["ttest_result"][0], out["anova_result"][0], out["paired_test_result"][0]
    d_ci = np.array(st.noncentral_t_limits(tt["t_pooled"], tt["df_pooled"], 0.95)) * np.sqrt(
        1 / tt["n_a"] + 1 / tt["n_b"])
    assert (tt["cohens_d_ci_low"], tt["cohens_d_ci_high"]) == pytest.approx(tuple(d_ci))
    assert tt["cohens_d_ci_low"] < tt["cohens_d"] < tt["cohens_d_ci_high"]
    assert (an["eta2_ci_low"], an["eta2_ci_high"]) == pytest.approx(
        st.eta_squared_ci(an["f"], an["df_between"], an["df_within"], 0.95))
    assert paired["cohens_dz_ci_low"] < paired["cohens_dz"] < paired["cohens_dz_ci_high"]
    assert (f"Cohen's d = {tt['cohens_d']:.2f} (95 % CI [{tt['cohens_d_ci_low']:.2f}, "
            f"{tt['cohens_d_ci_high']:.2f}])") in text
    lo, hi = (st.strip_leading_zero(f"{an[k]:.3f}") for k in ("eta2_ci_low", "eta2_ci_high"))
    assert f"95 % CI [{lo}, {hi}]" in text


def test_effect_size_intervals_beside_a_welch_test_say_they_assume_equal_variances():
    # review: "Welch, equal variances not assumed ... Cohen's d = 0.34 (95 % CI [-0.57,
    # 1.26])" beside a significant Welch test, with no word that d's interval pools the SDs
    rng = np.random.default_rng(5)
    pids = [f"P{i:02d}" for i in range(30)]
    rows = [{"participant_id": p, "scenario": s, "intersection": i,
             "follow_pct": float(0.8 + rng.normal(0, 0.005) if (s == 5 and i == 3)
                                 else rng.uniform(0.1, 1.0))}
            for s in (5, 9) for p in pids for i in (1, 2, 3)]
    t = study.Analysis("g", "ttest", "guidance", factor="scenario", groups=(5, 9),
                       pair_on=("participant_id",))
    a = study.Analysis("i", "anova", "by intersection", factor="intersection",
                       scenarios=(5,), pair_on=("participant_id",))
    frame = pd.DataFrame(rows)
    frame.loc[frame.scenario == 9, "follow_pct"] = 0.8 + rng.normal(0, 0.005, 90)
    out, text = _report(frame, (t, a))
    assert out["ttest_result"][0]["variances_differ"]
    assert "(Welch, equal variances not assumed)" in text
    assert "their intervals use the pooled SD and assume equal variances" in text
    assert out["anova_result"][0]["variances_differ"] and "A one-way Welch ANOVA" in text
    assert "(from the classical F, which assumes equal variances)" in text


def test_a_guidance_effect_is_reported_with_its_direction_interval_and_effect_size():
    # APA 7th ed. section 6.6: the text said "fuel ... in 1 vs 5 by 19.491", with no
    # direction, interval or effect size; now each change names its sign, the CI of the
    # mean difference and d_z with its CI, as the table holds them
    rng = np.random.default_rng(5)
    rows = [{"participant_id": p, "scenario": s, "intersection": i, "complete": True,
             "fuel_ml": 200 + 15 * (s == 5) + k + rng.normal(0, 4)}
            for k, p in enumerate(PIDS) for s in (1, 5) for i in (1, 2, 3)]
    scenarios = pd.DataFrame({"scenario": [1, 5], "information": ["none", "voice"],
                              "road": ["uphill"] * 2, "traffic": ["none"] * 2})
    passes = pd.DataFrame(rows).merge(scenarios[["scenario", "information"]], on="scenario")
    a = study.Analysis("ge", "guidance_effect", "guidance", pairs=((1, 5),),
                       metrics=("fuel_ml",), pair_on=("participant_id",))
    out = {name: [] for name in study.TABLES}
    study.run_guidance_effect(a, passes, scenarios, study.StudyParams(analyses=(a,)), out)
    con = duckdb.connect()
    register_macros(con)
    study.write_table(con, study.TABLES["guidance_effect"], out["guidance_effect"])
    con.execute("CREATE TABLE study_parameter AS SELECT * FROM (VALUES ('alpha', '0.05'), "
                "('confidence', '0.95'), ('power', '0.8')) AS t(name, value)")
    con.execute("CREATE TABLE energy_model AS SELECT 'test' AS fuel_source, 1e-3 AS a0, "
                "1e-4 AS a1, 1e-8 AS a2, 'test' AS vehicle_source, 12840.0 AS mass_kg, "
                "0.78 AS drag_coefficient, 7.4 AS frontal_area_m2, 1.25 AS cr0, "
                "0.0328 AS cr1, 4.575 AS cr2, 0.94 AS driveline_efficiency, "
                "0.1 AS rotational_mass_factor")
    section = {"parameters": {"analyses": [{"name": "ge", "kind": "guidance_effect",
                                            "pair_on": ["participant_id"]}]}}
    text = "\n".join(rep.section_guidance(con, section, 0.05, None))
    r = out["guidance_effect"][0]
    assert r["mean_diff"] > 0 and r["p_holm"] < 0.05
    assert (f"higher with voice in 1 vs 5: voice − none = {r['mean_diff']:.3f}, 95 % CI "
            f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}]") in text
    assert (f"d_z = {r['cohens_dz']:.2f}, 95 % CI [{r['cohens_dz_ci_low']:.2f}, "
            f"{r['cohens_dz_ci_high']:.2f}]") in text
    # the column of detectable effects is explained under the guidance table itself
    assert "d_z detectable (80 %): α – Holm" in text
    assert "A non-significant comparison is no evidence against effects smaller" in text


def test_a_negative_omega_squared_is_said_to_be_read_as_zero():
    # omega^2 = (SS_b - df_b MS_w) / (SS_t + MS_w) < 0 when F < 1; printed bare (-.0033 on
    # the sample), it is conventionally reported as 0
    base = np.linspace(0.4, 0.9, len(PIDS))
    rows = [{"participant_id": p, "scenario": 5, "intersection": i,
             "follow_pct": float(base[(k + i) % len(PIDS)])}   # the same values per level
            for k, p in enumerate(PIDS) for i in (1, 2, 3)]
    a = study.Analysis("i", "anova", "by intersection", factor="intersection",
                       scenarios=(5,), pair_on=("participant_id",))
    out, text = _report(pd.DataFrame(rows), (a,))
    assert out["anova_result"][0]["omega2"] < 0
    assert "(below zero: no effect beyond chance; conventionally reported as 0)" in text


def test_the_expected_cells_of_a_comparison_count_voice_scenarios_only():
    # an analysis without a scenario filter: follow percentages exist only in voice
    # scenarios, and the note counted the no-information runs too (621 cells expected for
    # intersection 1 on the sample, against 345 that can have one)
    con = duckdb.connect()
    con.execute("CREATE TABLE scenario AS SELECT * FROM (VALUES (1, 'none'), "
                "(5, 'recommended_speed_voice')) AS t(scenario, information)")
    con.execute("CREATE TABLE run_coverage AS SELECT * FROM (VALUES ('P1', 1, 3, NULL), "
                "('P1', 5, 3, NULL), ('P2', 1, 3, NULL), ('P2', 5, 3, NULL)) "
                "AS t(participant_id, scenario, expected_passes, missing_intersections)")
    note = rep._n_note(con, "intersection", ["1", "2"], None)
    assert "cells expected: 2 for intersection 1, 2 for intersection 2." in note


def _two_groups(spread_b: float, shift: float, seed: int, n_a: int = 8, n_b: int = 20):
    """A t-test's cells: n_a participants in scenario 5 (SD 0.05), n_b in 9 (SD spread_b)."""
    rng = np.random.default_rng(seed)
    pids = [f"P{i:02d}" for i in range(max(n_a, n_b))]
    rows = [{"participant_id": p, "scenario": 5, "intersection": 1,
             "follow_pct": float(np.clip(0.6 + rng.normal(0, 0.05), 0, 1))} for p in pids[:n_a]]
    rows += [{"participant_id": p, "scenario": 9, "intersection": 1,
              "follow_pct": float(np.clip(0.6 + shift + rng.normal(0, spread_b), 0, 1))}
             for p in pids[:n_b]]
    return pd.DataFrame(rows), study.Analysis("g", "ttest", "guidance", factor="scenario",
                                              groups=(5, 9), pair_on=("participant_id",))


def test_a_non_significant_t_test_says_what_effect_it_could_have_detected():
    # reference: stats.ttest_sensitivity (checked against R and Cohen 1988 in test_stats)
    from pipeline import stats as st

    follow, t = _two_groups(0.05, 0.0, seed=11)
    out, text = _report(follow, (t,))
    r = out["ttest_result"][0]
    assert not r["variances_differ"] and r["p_pooled"] >= 0.05
    d = st.ttest_sensitivity(8, 20)
    assert (f"Not significant is not evidence of no effect: with these group sizes the test "
            f"had 80 % power at α = .05 only for effects of |d| ≥ {d:.2f} "
            "(`sensitivity_result`). The calculation treats the cells as independent") in text
    assert "The 95 % confidence interval of d above shows" in text
    # Welch read (variances differ): the Student power is said to be a Student test's
    follow, t = _two_groups(0.3, 0.0, seed=12)
    out, text = _report(follow, (t,))
    r = out["ttest_result"][0]
    assert r["variances_differ"] and r["p_welch"] >= 0.05
    assert out["sensitivity_result"][0]["p"] == r["p_welch"]
    assert ("a Student t-test of these group sizes would have had 80 % power at α = .05 "
            f"only for effects of |d| ≥ {d:.2f} (`sensitivity_result`), and Welch's test, "
            "read here for unequal variances, has less.") in text
    # a significant test gets no such sentence
    follow, t = _two_groups(0.05, 0.3, seed=13)
    _, text = _report(follow, (t,))
    assert "Not significant is not evidence" not in text


def test_an_anova_read_as_welch_gives_its_sensitivity_the_welch_p():
    rng = np.random.default_rng(21)
    rows = [{"participant_id": p, "scenario": 9, "intersection": k,
             "follow_pct": float(np.clip(0.7 + rng.normal(0, sd), 0, 1))}
            for k, sd in ((1, 0.02), (2, 0.2), (3, 0.02)) for p in PIDS]
    a = study.Analysis("sc", "anova", "by intersection", factor="intersection", scenarios=(9,),
                       pair_on=("participant_id",))
    out, _ = _report(pd.DataFrame(rows), (a,))
    r = out["anova_result"][0]
    assert r["variances_differ"] and r["welch_p"] is not None and r["welch_p"] != r["p"]
    assert out["sensitivity_result"][0]["p"] == r["welch_p"]


def test_the_interval_clause_needs_the_interval_to_match_alpha():
    # with alpha .001 a 95 % interval can exclude 0 beside "not significant": no clause
    follow, t = _two_groups(0.05, 0.0, seed=11)
    con = duckdb.connect()
    register_macros(con)
    params = study.StudyParams(analyses=(t,))
    out = {name: [] for name in study.TABLES}
    study.run_ttest(t, follow, params, out)
    study.write_table(con, study.TABLES["sensitivity_result"], out["sensitivity_result"])
    assert "confidence interval of d" in rep._sensitivity_text(con, "g", 0.05, False, 0.95)
    assert "confidence interval" not in rep._sensitivity_text(con, "g", 0.001, False, 0.95)


def test_a_pipe_in_a_table_cell_is_escaped_not_a_column():
    from pipeline.report import md_table

    table = md_table([{"a": "|d| ≥ 0.3", "b": 1.0}], [("a", "x|y"), ("b", "b")], {"a": str})
    head, rule, row = table.splitlines()
    assert row == "| \\|d\\| ≥ 0.3 | 1 |" and head == "| x\\|y | b |"
