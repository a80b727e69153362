"""The study report: reads only the warehouse (read-only) and the job's manifest section.

Every number shown is read from a warehouse table; this module only formats them, draws
figures from stored rows and box-plot statistics, and chooses words from stored flags.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection

from pipeline import stats as st
from pipeline.config import DuckDBSettings
from pipeline.provenance import update_manifest
from pipeline.report import (
    SYNTHETIC_BANNER,
    fmt_num,
    folded_inputs,
    md_table,
    provenance_section,
    save_figure,
    write_report,
)
from pipeline.warehouse import connect

INFO_LABEL = {"none": "no information", "recommended_speed_voice": "recommended-speed voice",
              "speed_change_voice": "speed-change voice"}
INFO_COLOR = {"none": "#7f7f7f", "recommended_speed_voice": "#1f77b4",
              "speed_change_voice": "#d62728"}
METRIC_LABEL = {"stops": "stops per pass", "min_speed_mph": "minimum speed (mph)",
                "fuel_ml": "bus fuel per pass (mL)", "mean_speed_mph": "mean speed (mph)",
                "duration_s": "travel time (s)", "stopped_s": "time stopped (s)",
                "positive_energy_kwh": "positive tractive energy (kWh)"}


def _records(con, sql: str, params=None) -> list[dict]:
    cur = con.execute(sql, params or [])
    names = [c[0] for c in cur.description]
    return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]


def _finite(x) -> bool:
    return x is not None and isinstance(x, int | float) and math.isfinite(x)


def fmt_p(p) -> str:
    """A p-value for a table, as the text prints it (:func:`pipeline.stats.format_p_apa`
    without the 'p'): '< .001', '.034', '> .999', '.04999' next to a conventional level."""
    if not _finite(p) or not 0 <= p <= 1:
        return "—"
    text = st.format_p_apa(p)[2:]
    return text[2:] if text.startswith("= ") else text


def _f(d: int):
    return lambda v: fmt_num(v, d, "f")


def _apa_p(p) -> str:
    return st.format_p_apa(p) if _finite(p) and 0 <= p <= 1 else "p not computable"


def _apa_t(t, df, p) -> str:
    if _finite(t) and _finite(df) and df > 0 and _finite(p):
        return st.apa_t(t, df, p)
    return "t not computable"


def _apa_f(f, df1, df2, p) -> str:
    if all(_finite(x) for x in (f, df1, df2, p)) and df1 > 0 and df2 > 0:
        return st.apa_f(f, df1, df2, p)
    return "F not computable"


def _df(v) -> str:
    """Degrees of freedom: whole numbers as such, Welch df with two decimals."""
    if not _finite(v):
        return "—"
    return str(int(round(v))) if abs(v - round(v)) < 1e-9 else f"{v:.2f}"


def _m(x, d: int = 2) -> str:
    return fmt_num(x, d, "f")


def _interval(lo, hi, fmt=_m) -> str:
    """A confidence interval as [lo, hi] (each limit formatted by ``fmt``), or — when a
    limit is missing."""
    return f"[{fmt(lo)}, {fmt(hi)}]" if _finite(lo) and _finite(hi) else "—"


def _level(alpha: float) -> str:
    """A significance level the APA way (.05)."""
    return st.strip_leading_zero(f"{alpha:g}")


def _bounded(x, d: int = 2) -> str:
    """A statistic that cannot exceed 1 in magnitude (η², ω², W, a proportion) the APA
    way: no leading zero (.037, -.012)."""
    return st.strip_leading_zero(_m(x, d))


def _analyses(section: dict) -> list[dict]:
    return section.get("parameters", {}).get("analyses", [])


def _title(a: dict) -> str:
    return a.get("title") or a["name"]


def _scenario_info(con) -> dict[int, dict]:
    return {r["scenario"]: r for r in _records(con, "SELECT * FROM scenario ORDER BY 1")}


# ---------------------------------------------------------------------------- figures --

def _jitter(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.18, 0.18, n)


def _boxes(ax, stats_rows: list[dict], positions, colors) -> None:
    boxes = [{"med": r["median"], "q1": r["q1"], "q3": r["q3"], "whislo": r["whisker_low"],
              "whishi": r["whisker_high"], "mean": r["mean"], "fliers": []}
             for r in stats_rows]
    art = ax.bxp(boxes, positions=positions, widths=0.5, showmeans=True, showfliers=False,
                 patch_artist=True, meanprops={"marker": "D", "markerfacecolor": "white",
                                               "markeredgecolor": "k", "markersize": 5})
    for patch, color in zip(art["boxes"], colors, strict=True):
        patch.set_facecolor(color)
        patch.set_alpha(0.35)


def _follow_points(con, a: dict, level) -> np.ndarray:
    where = [f"{a['factor']} = ?"]
    params = [int(level)]
    if a.get("scenarios"):
        where.append("scenario IN (" + ", ".join(str(int(s)) for s in a["scenarios"]) + ")")
    rows = con.execute("SELECT follow_pct FROM follow_pct WHERE " + " AND ".join(where)
                       + " ORDER BY participant_id, scenario, intersection", params).fetchall()
    return np.array([r[0] for r in rows], dtype=float)


def figure_follow_by_guidance(con, section, info, fig_dir: Path) -> Path | None:
    tests = [a for a in _analyses(section) if a["kind"] == "ttest"]
    if not tests:
        return None
    fig, axes = plt.subplots(1, len(tests), figsize=(4.8 * len(tests), 4.2), squeeze=False)
    for ax, a in zip(axes[0], tests, strict=True):
        dist = _records(con, "SELECT * FROM figure_distribution WHERE figure = "
                             "'follow_by_guidance' AND panel = ? ORDER BY grp", [a["name"]])
        order = [str(g) for g in a["groups"]]
        dist = sorted(dist, key=lambda r: order.index(r["grp"]))
        colors = [INFO_COLOR.get(info.get(int(r["grp"]), {}).get("information"), "C0")
                  if a["factor"] == "scenario" else "C0" for r in dist]
        _boxes(ax, dist, range(len(dist)), colors)
        for i, r in enumerate(dist):
            y = _follow_points(con, a, r["grp"])
            ax.scatter(i + _jitter(y.size, 11 + i), y, s=6, alpha=0.45, color=colors[i],
                       edgecolor="none")
        labels = []
        for r in dist:
            if a["factor"] == "scenario":
                inf = info.get(int(r["grp"]), {}).get("information", "")
                labels.append(f"scenario {r['grp']}\n{INFO_LABEL.get(inf, inf)}\n(n = {r['n']})")
            else:
                labels.append(f"{a['factor']} {r['grp']}\n(n = {r['n']})")
        ax.set_xticks(range(len(dist)), labels)
        ax.set_ylabel("follow percentage (proportion of eligible time)")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(_title(a), fontsize=8)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "study_follow_by_guidance.png")


def figure_follow_by_intersection(con, section, fig_dir: Path) -> Path | None:
    anovas = [a for a in _analyses(section) if a["kind"] == "anova"]
    if not anovas:
        return None
    fig, axes = plt.subplots(1, len(anovas), figsize=(4.8 * len(anovas), 4.2), squeeze=False,
                             sharey=True)
    for k, (ax, a) in enumerate(zip(axes[0], anovas, strict=True)):
        dist = _records(con, "SELECT * FROM figure_distribution WHERE figure = "
                             "'follow_by_intersection' AND panel = ? ORDER BY grp", [a["name"]])
        colors = [f"C{k}"] * len(dist)
        _boxes(ax, dist, range(len(dist)), colors)
        for i, r in enumerate(dist):
            y = _follow_points(con, a, r["grp"])
            ax.scatter(i + _jitter(y.size, 31 + i), y, s=5, alpha=0.35, color=f"C{k}",
                       edgecolor="none")
        ax.set_xticks(range(len(dist)), [f"{a['factor']} {r['grp']}\n(n = {r['n']})"
                                         for r in dist])
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(_title(a), fontsize=8)
    axes[0][0].set_ylabel("follow percentage (proportion of eligible time)")
    fig.tight_layout()
    return save_figure(fig, fig_dir / "study_follow_by_intersection.png")


def figure_spaghetti(con, section, fig_dir: Path) -> Path | None:
    anovas = [a for a in _analyses(section) if a["kind"] == "anova"]
    if not anovas:
        return None
    fig, axes = plt.subplots(1, len(anovas), figsize=(4.8 * len(anovas), 4.2), squeeze=False,
                             sharey=True)
    for k, (ax, a) in enumerate(zip(axes[0], anovas, strict=True)):
        rows = _records(con, "SELECT participant_id, grp, follow_pct_mean FROM "
                             "follow_participant_mean WHERE analysis = ? "
                             "ORDER BY participant_id, grp", [a["name"]])
        by_pid: dict[str, list] = {}
        for r in rows:
            by_pid.setdefault(r["participant_id"], []).append((int(r["grp"]),
                                                                r["follow_pct_mean"]))
        # one artist for all participants' lines and one for their points (thousands of
        # participants: one plot call each made this figure the slowest part of the job)
        ax.add_collection(LineCollection(list(by_pid.values()), colors="grey",
                                         linewidths=0.6, alpha=0.45))
        points = [xy for series in by_pid.values() for xy in series]
        if points:
            ax.plot([x for x, _ in points], [y for _, y in points], linestyle="none",
                    color="grey", alpha=0.45, marker="o", ms=2)
        groups = _records(con, "SELECT grp, mean, se FROM anova_group WHERE analysis = ? "
                               "ORDER BY grp", [a["name"]])
        ax.errorbar([int(g["grp"]) for g in groups], [g["mean"] for g in groups],
                    yerr=[g["se"] for g in groups], color=f"C{k}", lw=2.2, marker="s",
                    capsize=4, label="mean ± SE (all cells)")
        ax.set_xticks([int(g["grp"]) for g in groups])
        ax.set_xlabel(a["factor"])
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(f"{_title(a)}\n(one line per participant: mean over its cells)",
                     fontsize=8)
        ax.legend(fontsize=7, loc="lower right")
    axes[0][0].set_ylabel("follow percentage")
    fig.tight_layout()
    return save_figure(fig, fig_dir / "study_participant_change.png")


def figure_speed_profile(con, info, fig_dir: Path) -> Path | None:
    scenarios = sorted(info)
    if not scenarios:
        return None
    ncol = 3
    nrow = math.ceil(len(scenarios) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 3.0 * nrow), squeeze=False, sharex=True,
                             sharey=True)
    for ax, s in zip(axes.flat, scenarios, strict=False):
        d = con.execute("SELECT distance_bin_m, mean_speed_mph, sd_speed_mph, "
                        "mean_recommended_speed_mph FROM speed_profile WHERE scenario = ? "
                        "ORDER BY distance_bin_m", [s]).df()
        inf = info[s]["information"]
        color = INFO_COLOR.get(inf, "C0")
        if len(d):
            ax.plot(d.distance_bin_m, d.mean_speed_mph, color=color, lw=1.5, label="mean speed")
            sd = d.sd_speed_mph.fillna(0.0)
            ax.fill_between(d.distance_bin_m, d.mean_speed_mph - sd, d.mean_speed_mph + sd,
                            color=color, alpha=0.15, lw=0, label="± 1 SD over passes")
            if d.mean_recommended_speed_mph.notna().any():
                ax.plot(d.distance_bin_m, d.mean_recommended_speed_mph, "--", color="k",
                        lw=1.0, label="mean recommended speed")
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"scenario {s}: {INFO_LABEL.get(inf, inf)}, {info[s]['road']}, "
                     f"traffic {info[s]['traffic']}", fontsize=8)
        ax.legend(fontsize=6, loc="lower left")
    for ax in axes.flat[len(scenarios):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("distance to the stop bar (m; + before, − after)")
    axes[0][0].invert_xaxis()  # shared x: driving direction left to right
    for row in axes:
        row[0].set_ylabel("speed (mph)")
    fig.tight_layout()
    return save_figure(fig, fig_dir / "study_speed_profile.png")


def figure_pass_metrics(con, section, fig_dir: Path) -> Path | None:
    effects = [a for a in _analyses(section) if a["kind"] == "guidance_effect"]
    if not effects:
        return None
    metrics = effects[0]["metrics"]
    order = ["none", "recommended_speed_voice", "speed_change_voice"]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.3 * len(metrics), 4.0), squeeze=False)
    for k, (ax, metric) in enumerate(zip(axes[0], metrics, strict=True)):
        dist = _records(con, "SELECT * FROM figure_distribution WHERE figure = 'pass_metrics' "
                             "AND panel = ?", [metric])
        dist = sorted(dist, key=lambda r: order.index(r["grp"]) if r["grp"] in order else 9)
        colors = [INFO_COLOR.get(r["grp"], "C0") for r in dist]
        _boxes(ax, dist, range(len(dist)), colors)
        for i, r in enumerate(dist):
            y = np.array([v[0] for v in con.execute(
                f"SELECT {metric} FROM pass_energy WHERE complete AND information = ? "
                "ORDER BY participant_id, scenario, intersection", [r["grp"]]).fetchall()],
                dtype=float)
            ax.scatter(i + _jitter(y.size, 51 + 7 * k + i), y, s=4, alpha=0.25,
                       color=colors[i], edgecolor="none")
        ax.set_xticks(range(len(dist)), [f"{INFO_LABEL.get(r['grp'], r['grp'])}\n(n = {r['n']})"
                                         for r in dist], fontsize=7)
        ax.set_ylabel(METRIC_LABEL.get(metric, metric))
    fig.suptitle("Per intersection pass (complete passes), by information type", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "study_pass_metrics.png")


# --------------------------------------------------------------------------- sections --

def _summary(con) -> dict[str, int]:
    return {r["item"]: r["value"] for r in _records(con, "SELECT item, value FROM study_summary")}


def _params(con) -> dict[str, object]:
    return {r["name"]: json.loads(r["value"]) for r in _records(
        con, "SELECT name, value FROM study_parameter")}


def section_data(con, summary: dict) -> list[str]:
    out = ["## Data", ""]
    missing = [r["participant_id"] for r in _records(
        con, "SELECT participant_id FROM participant WHERE NOT has_logs ORDER BY 1")]
    out += [f"- Participants in the pre-survey: {summary['participants_surveyed']}; with "
            f"simulator logs: {summary['participants_with_logs']}; surveyed but without logs: "
            f"{summary['participants_without_logs']}"
            + (f" ({', '.join(missing)})" if missing else "") + ". A participant without logs "
            "is normal (counted in Table 4, absent from the follow analyses).",
            f"- Post-survey respondents: {summary['post_survey_respondents']}.",
            f"- Simulator files: {summary['simulator_files']}; data lines "
            f"{summary['simulator_raw_lines']:,} = clean samples {summary['clean_samples']:,} + "
            f"quarantined {summary['rejected_lines']:,} (checked per file).",
            f"- Runs (participant × scenario): {summary['runs']}; intersection passes with "
            f"samples in the Eco-Speed-Control area: {summary['passes']} of "
            f"{summary['expected_passes']} expected (every participant with logs × every "
            f"scenario of the catalog × its intersections; incomplete: "
            f"{summary['incomplete_passes']} = {summary['partial_passes']} partial + "
            f"{summary['missing_passes']} missing entirely).",
            f"- Voice-scenario cells (participant × scenario × intersection) with samples in "
            f"the area: {summary['voice_cells_in_zone']}; with a follow percentage: "
            f"{summary['follow_cells']}; without any eligible sample (no follow percentage, "
            f"not zero): {summary['voice_cells_without_eligible']}.", ""]
    files = _records(con, "SELECT * FROM study_file_counts WHERE kind <> 'simulator' OR "
                          "rejected_rows > 0 ORDER BY kind <> 'scenarios', kind <> 'pre_survey',"
                          " kind <> 'post_survey', source_file")
    out += ["Input files (all non-simulator files, and simulator files with quarantined lines; "
            f"the other {summary['simulator_files_all_clean']} simulator files are entirely "
            "clean — every file's counts are in `study_file_counts`):", ""]
    out += [md_table(files, [("source_file", "file"), ("kind", "kind"), ("raw_rows", "raw"),
                             ("clean_rows", "clean"), ("rejected_rows", "rejected / skipped")],
                     {"source_file": str, "kind": str}), ""]
    reasons = _records(con, "SELECT substr(item, 11) AS reason, value FROM study_summary "
                            "WHERE item LIKE 'rejected: %' ORDER BY item")
    if reasons:
        out += ["Quarantined simulator lines by reason (table `sim_log_rejects`):", "",
                md_table(reasons, [("reason", "reason"), ("value", "lines")],
                         {"reason": str}), ""]
    out += ["Whole-file problems stop the run instead (unknown scenario, intersection out of "
            "range, unknown signal colour or advice word, participant not in the pre-survey, "
            "time running backwards within a run, a run split over two files).", ""]
    return out + section_coverage(con, summary)


COVERAGE_ROWS = 20
"""Most runs the report lists per coverage table (the largest first)."""


def _more_runs(total: int, shown: int) -> list[str]:
    """A line naming the runs a capped table leaves out ([] when it shows them all)."""
    if total <= shown:
        return []
    return [f"The {shown} largest of {total} runs are shown; `run_coverage` lists every run.",
            ""]


def section_coverage(con, summary: dict) -> list[str]:
    """Runs with missing passes and logging gaps (table ``run_coverage``), and how the
    analyses treat them."""
    params = _params(con)
    out = ["### Missing passes and logging gaps (table `run_coverage`)", ""]
    # a study of a thousand participants may have hundreds of such runs: the report lists
    # the COVERAGE_ROWS largest, run_coverage holds them all
    missing = _records(con, "SELECT * FROM run_coverage WHERE n_missing > 0 ORDER BY "
                            f"n_missing DESC, participant_id, scenario LIMIT {COVERAGE_ROWS}")
    if missing:
        for r in missing:
            r["run"] = "yes" if r["has_run"] else "no (no clean sample)"
        out += [f"Runs with missing passes: {summary['runs_with_missing_passes']}, "
                f"passes missing: {summary['missing_passes']} (a run ending before an "
                "intersection's area, or a missing run):", "",
                md_table(missing, [("participant_id", "participant"), ("scenario", "scenario"),
                                   ("run", "run logged"), ("n_passes", "passes"),
                                   ("expected_passes", "expected"),
                                   ("missing_intersections", "intersections missing")],
                         {"participant_id": str, "run": str, "missing_intersections": str}),
                "", *_more_runs(summary["runs_with_missing_passes"], len(missing)),
                "How the analyses treat them: the independent-groups tests of the paper "
                "(Tables 5–9, descriptives) use every cell present, so a missing pass lowers "
                "its group's N (stated with each test below). The paired tests and the "
                "guidance effect compare, within a participant, only the cells present at "
                "both levels — the same intersections (or scenarios) on both sides (matched "
                "available-case): the participant stays in the test, and its difference is "
                "never a mean over different intersections on the two sides, which would mix "
                "the guidance effect with the intersections' different signal timing; "
                "`n_matched_cells` (paired_test_result) and `n_matched_passes` "
                "(guidance_effect) count the cells used. The mixed models use every cell "
                "present (likelihood-based, valid when a pass is missing for reasons "
                "unrelated to the driving in it).", ""]
    else:
        out += [f"Every run has all its passes ({summary['expected_passes']} expected, "
                f"{summary['passes']} present).", ""]
    gaps = _records(con, "SELECT r.*, (SELECT count(*) FROM pass_energy AS p WHERE "
                         "p.participant_id = r.participant_id AND p.scenario = r.scenario "
                         "AND p.n_gaps > 0) AS gap_passes FROM run_coverage AS r "
                         "WHERE n_gaps > 0 ORDER BY gap_s DESC, participant_id, scenario "
                         f"LIMIT {COVERAGE_ROWS}")
    rule = (f"an interval between consecutive samples longer than max_dt_s = "
            f"{params['max_dt_s']:g} s is a logging gap (rows lost): the sample before it "
            "counts for its run's median step in follow percentages and speed profiles (the "
            "rest of the interval is unobserved, neither eligible nor following), and the "
            "pass's fuel, positive energy, mean speed and stopped time bridge it linearly "
            "(trapezoid between the samples on either side; duration keeps the elapsed "
            "time); a stop entirely inside a gap cannot be seen.")
    if gaps:
        out += [f"Logging gaps: {summary['logging_gaps']} in {summary['runs_with_gaps']} "
                f"run(s), {summary['passes_with_gaps']} inside a pass; " + rule, "",
                md_table(gaps, [("participant_id", "participant"), ("scenario", "scenario"),
                                ("n_gaps", "gaps"), ("gap_s", "total (s)"),
                                ("max_gap_s", "longest (s)"),
                                ("gap_passes", "passes with a gap")],
                         {"participant_id": str, "gap_s": _f(3), "max_gap_s": _f(3)}), "",
                *_more_runs(summary["runs_with_gaps"], len(gaps)),
                "Per pass: `pass_energy.n_gaps` and `gap_s`; per sample: "
                "`sim_log_clean.gap_after` and `weight_s`.", ""]
    else:
        out += ["No logging gap: " + rule, ""]
    return out


def _n_note(con, factor: str, levels: list, scenarios: list | None) -> str:
    """What the N of each group of a follow comparison is out of: cells expected (runs x
    intersections of ``run_coverage``) and the missing passes that lower it ('' without
    that table)."""
    if not _records(con, "SELECT 1 FROM duckdb_tables() WHERE table_name = 'run_coverage'"):
        return ""
    # only voice scenarios have follow percentages (no information: nothing to follow)
    scen = (" AND scenario IN (SELECT scenario FROM scenario WHERE information <> 'none')"
            if not scenarios else
            " AND scenario IN (" + ", ".join(str(int(s)) for s in scenarios) + ")")
    parts, notes = [], []
    for level in levels:
        if factor == "scenario":
            where = f"scenario = {int(level)}"
            exp = _records(con, f"SELECT coalesce(sum(expected_passes), 0) AS n FROM "
                                f"run_coverage WHERE {where}")[0]["n"]
            miss = _records(con, f"SELECT participant_id, missing_intersections AS m FROM "
                                 f"run_coverage WHERE {where} AND n_missing > 0 "
                                 f"ORDER BY participant_id")
            text = [f"{r['participant_id']} intersection {r['m']}" for r in miss]
        else:
            i = int(level)
            exp = _records(con, f"SELECT count(*) AS n FROM run_coverage WHERE "
                                f"expected_passes >= {i}{scen}")[0]["n"]
            miss = _records(con, f"SELECT participant_id, scenario FROM run_coverage WHERE "
                                 f"list_contains(string_split(coalesce(missing_intersections, "
                                 f"''), ','), '{i}'){scen} ORDER BY participant_id, scenario")
            text = [f"{r['participant_id']} scenario {r['scenario']}" for r in miss]
        parts.append(f"{exp} for {factor} {level}")
        if text:
            notes.append(f"{factor} {level}: no pass for " + ", ".join(text))
    out = ("N counts participant × scenario × intersection cells with a follow percentage; "
           "cells expected: " + ", ".join(parts) + ".")
    if notes:
        out += (" Missing passes lower it (" + "; ".join(notes) + "); the paired tests "
                "compare matched cells only (see Missing passes above).")
    return out


def section_definition(params: dict) -> list[str]:
    p = params
    return [
        "## Follow percentage: definition used", "",
        "The paper does not define it operationally; this is the project's definition "
        "(every threshold is a parameter of `config/study.toml`; values used here):", "",
        f"- **Eco-Speed-Control area**: −{p['zone_downstream_m']:g} m ≤ distance to the stop "
        f"bar ≤ {p['zone_upstream_m']:g} m.",
        "- **Weight**: each sample counts for dt = the time to the next sample of the same run "
        "(participant × scenario); the last sample of a run gets the run's median dt. "
        "follow % = Σ dt (following) / Σ dt (eligible), per participant × scenario × "
        f"intersection. An interval longer than max_dt_s = {p['max_dt_s']:g} s is a logging "
        "gap, not observed time: the sample before it counts for the run's median dt.",
        "- **Recommended-speed scenarios**: eligible where a recommended speed is present; "
        f"follows when |speed − recommended| ≤ {p['recommended_speed_tolerance_mph']:g} mph.",
        "- **Speed-change scenario**: eligible where advice is present and the run has a "
        f"sample at least {p['speed_change_window_s']:g} s earlier; dv = speed now − speed "
        f"{p['speed_change_window_s']:g} s earlier (linear interpolation in time); follows "
        f"when *increase* and dv ≥ +{p['speed_change_threshold_mph']:g} mph, *decrease* and "
        f"dv ≤ −{p['speed_change_threshold_mph']:g} mph, *no change* and |dv| < "
        f"{p['speed_change_threshold_mph']:g} mph.",
        "- Cells with no eligible sample get no follow percentage (not zero). Values are "
        "proportions 0–1, as in the paper's tables.",
        f"- Conclusions use α = {p['alpha']:g}; intervals are {p['confidence'] * 100:g} %.", ""]


def section_descriptives(con) -> list[str]:
    rows = _records(con, "SELECT * FROM descriptives ORDER BY scenario, intersection NULLS LAST")
    for r in rows:
        r["intersection"] = "all" if r["intersection"] is None else str(r["intersection"])
        r["information"] = INFO_LABEL.get(r["information"], r["information"])
    return ["### Follow percentage per scenario and intersection (table `descriptives`)", "",
            md_table(rows, [("scenario", "scenario"), ("information", "information"),
                            ("intersection", "intersection"), ("n", "N"), ("mean", "mean"),
                            ("sd", "SD"), ("se", "SE"), ("median", "median"), ("q1", "Q1"),
                            ("q3", "Q3")],
                     {"information": str, "intersection": str, "mean": _f(4), "sd": _f(4),
                      "se": _f(4), "median": _f(4), "q1": _f(4), "q3": _f(4)}), ""]


def section_frequencies(con, section) -> list[str]:
    out = []
    for a in [a for a in _analyses(section) if a["kind"] == "frequencies"]:
        rows = _records(con, "SELECT * FROM survey_frequency WHERE analysis = ? "
                             "ORDER BY variable, sort_order", [a["name"]])
        pub = a.get("published")
        out += [f"## {pub + ' — ' if pub else ''}{_title(a)}", ""]
        if not rows:
            out += ["No answers (no survey file or no variables).", ""]
            continue
        last = None
        for r in rows:
            r["var_label"] = r["variable"] if r["variable"] != last else ""
            last = r["variable"]
        cols = [("var_label", "variable"), ("category", "category"), ("n", "n"),
                ("percent", "%")]
        if pub:
            cols += [("published_n", "published n"), ("published_percent", "published %"),
                     ("difference_n", "n − published")]
            out += ["Frequencies over everyone in the pre-survey, beside the paper's counts "
                    "(published percentages are of the paper's n). A category spelled "
                    "differently from the paper's has no published count.", ""]
        out += [md_table(rows, cols, {"var_label": str, "category": str, "percent": _f(1),
                                      "published_percent": _f(1)}), ""]
    return out


def _paper_rows(con, table: str) -> list[dict]:
    return _records(con, "SELECT * FROM paper_comparison WHERE table_name = ? "
                         "ORDER BY sort_order", [table])


def _paper_layout(rows: list[dict], stats_order: list[str], item_label=str) -> str:
    """Rows 'this data' / 'published' / 'difference' per item, a column per statistic."""
    items: dict[str, dict] = {}
    for r in rows:
        items.setdefault(r["item"], {})[r["statistic"]] = r
    stats_order = [s for s in stats_order if any(s in v for v in items.values())]
    out = []
    for item, cells in items.items():
        for source, key in (("this data", "ours"), ("published", "published"),
                            ("difference", "difference")):
            if key != "ours" and all(cells.get(s, {}).get("published") is None
                                     for s in stats_order):
                continue
            row = {"item": item_label(item) if key == "ours" else "", "source": source}
            for stat in stats_order:
                value = cells.get(stat, {}).get(key)
                row[stat] = (value, key == "difference")
            out.append(row)

    def cell(fmt):
        def show(pair):
            value, is_difference = pair
            return _f(5)(value) if is_difference and fmt is fmt_p else fmt(value)
        return show
    fmts = {"item": str, "source": str}
    for stat in stats_order:
        if stat.startswith("p") or stat == "Levene p":
            fmts[stat] = cell(fmt_p)
        elif stat in ("N", "df between", "df within"):
            fmts[stat] = cell(lambda v: fmt_num(v, 0, "f"))
        elif stat == "df":
            fmts[stat] = cell(_df)
        else:
            fmts[stat] = cell(_f(5))
    return md_table(out, [("item", ""), ("source", ""), *[(s, s) for s in stats_order]], fmts)


CLT_MIN_GROUP_N = 30
"""Smallest group size at which the report leans on the central limit theorem when the
residuals are not normal (a common rule of thumb; below it the report warns instead)."""


def _checks_text(con, analysis: str, alpha: float, min_group_n: int | None,
                 welch_available: bool = True) -> str:
    """The assumption checks in words. ``min_group_n``: the smallest group's size;
    ``welch_available``: whether the Welch results exist (they do not when a group has
    zero variance)."""
    checks = {r["check_name"]: r for r in _records(
        con, "SELECT * FROM assumption_check WHERE analysis = ?", [analysis])}
    parts = []
    lev = checks.get("levene")
    if lev:
        if lev["holds"] is None:
            verdict = None
        elif lev["holds"]:
            verdict = " — no evidence that the variances differ."
        elif welch_available:
            verdict = (f" — **variances differ** (p < {_level(alpha)}): read the Welch / "
                       "Games-Howell results.")
        else:
            verdict = (f" — **variances differ** (p < {_level(alpha)}), but the Welch results are "
                       "not computable (a group's values do not vary), so the classical test "
                       "is reported; read it with caution.")
        parts.append("Levene's test (mean-centred) is not computable here (the absolute "
                     "deviations do not vary within the groups), so equal variances are "
                     "assumed without a test." if verdict is None else
                     "Levene's test (mean-centred): "
                     f"{_apa_f(lev['statistic'], lev['df1'], lev['df2'], lev['p'])}{verdict}")
    sw = checks.get("shapiro_residuals")
    if sw:
        if sw["holds"]:
            tail = " — no evidence against normality."
        elif min_group_n is not None and min_group_n >= CLT_MIN_GROUP_N:
            tail = (" — **normality fails**; with groups this large (smallest n = "
                    f"{min_group_n}) the t and F tests are robust to it (central limit "
                    "theorem), and the mixed model and paired tests below are a check, but "
                    "bounded proportions (many cells at 0 or 1) mean p-values are approximate; "
                    "the rank-based twins (Rank-based checks) assume no normality, and the "
                    "fractional logit (Bounded outcome) models the bounds.")
        else:
            tail = (" — **normality fails** and the smallest group has n = "
                    f"{min_group_n if min_group_n is not None else '?'}, too few to rely on the "
                    "central limit theorem: treat the t and F p-values as approximate and "
                    "check them against the within-subject re-analysis, the rank-based "
                    "twins (Rank-based checks) and the fractional logit (Bounded outcome) "
                    "below.")
        parts.append(f"Shapiro-Wilk on the residuals: W = {_bounded(sw['statistic'], 3)}, "
                     f"{_apa_p(sw['p'])}, n = {sw['n']}"
                     + (" (SciPy's p-value is an approximation above n = 5,000)"
                        if sw["n"] > 5000 else "") + tail)
    return " ".join(parts)


def section_ttests(con, section, info, alpha: float) -> list[str]:
    out = []
    for a in [a for a in _analyses(section) if a["kind"] == "ttest"]:
        t = _records(con, "SELECT * FROM ttest_result WHERE analysis = ?", [a["name"]])
        if not t:
            continue
        t = t[0]
        pub = a.get("published")
        out += [f"## {pub + ' — ' if pub else ''}{_title(a)}", ""]

        def lab(level, factor=a["factor"]):
            if factor == "scenario":
                inf = info.get(int(level), {}).get("information", "")
                return f"scenario {level} ({INFO_LABEL.get(inf, inf)})"
            return f"{factor} {level}"
        if pub:
            rows = _paper_rows(con, pub)
            out += ["Group statistics (this data beside the paper):", "",
                    _paper_layout([r for r in rows if r["statistic"] in ("N", "Mean", "SD", "SE")],
                                  ["N", "Mean", "SD", "SE"]), "",
                    "Independent samples test:", "",
                    _paper_layout([r for r in rows if r["statistic"] not in
                                   ("N", "Mean", "SD", "SE")],
                                  ["Levene F", "Levene p", "t", "df", "p (2-tailed)",
                                   "Mean difference", "SE difference", "CI lower",
                                   "CI upper"]), ""]
        else:
            out += [md_table([t], [("n_a", "N a"), ("mean_a", "mean a"), ("sd_a", "SD a"),
                                   ("n_b", "N b"), ("mean_b", "mean b"), ("sd_b", "SD b"),
                                   ("t_pooled", "t"), ("df_pooled", "df"),
                                   ("p_pooled", "p"), ("t_welch", "t Welch"),
                                   ("df_welch", "df Welch"), ("p_welch", "p Welch")],
                            {"p_pooled": fmt_p, "p_welch": fmt_p}), ""]
        welch_available = _finite(t["p_welch"])
        welch = t["variances_differ"] and welch_available
        tt, df, p = ((t["t_welch"], t["df_welch"], t["p_welch"]) if welch
                     else (t["t_pooled"], t["df_pooled"], t["p_pooled"]))
        lo, hi = ((t["ci_low_welch"], t["ci_high_welch"]) if welch else (t["ci_low"], t["ci_high"]))
        if not _finite(t["mean_diff"]):
            comparative = "were compared with those"
        elif t["mean_diff"] == 0:
            comparative = "were the same on average as those"
        else:
            comparative = f"were {'lower' if t['mean_diff'] < 0 else 'higher'} than those"
        sig = _finite(p) and p < alpha
        out += [f"Follow percentages with {lab(t['group_a'])} (M = {_bounded(t['mean_a'])}, "
                f"SD = {_bounded(t['sd_a'])}, n = {t['n_a']}) {comparative} with "
                f"{lab(t['group_b'])} (M = {_bounded(t['mean_b'])}, SD = {_bounded(t['sd_b'])}, "
                f"n = {t['n_b']}); the difference of {_bounded(t['mean_diff'], 3)} "
                f"({t['confidence'] * 100:g} % CI [{_bounded(lo, 3)}, {_bounded(hi, 3)}]) is "
                f"{'statistically significant' if sig else 'not statistically significant'}, "
                f"{_apa_t(tt, df, p)} ({'Welch, equal variances not assumed' if welch else 'equal variances assumed'}); "
                f"Cohen's d = {_m(t['cohens_d'])} ({t['confidence'] * 100:g} % CI "
                f"{_interval(t['cohens_d_ci_low'], t['cohens_d_ci_high'])}), Hedges' g = "
                f"{_m(t['hedges_g'])} (CI {_interval(t['hedges_g_ci_low'], t['hedges_g_ci_high'])})"
                + ("; d, g and their intervals use the pooled SD and assume equal variances, "
                   "which Levene's test rejects" if welch else "") + "."
                + ("" if sig or not _finite(p) else _sensitivity_text(
                    con, a["name"], alpha, welch, t["confidence"])),
                "",
                *([note, ""] if (note := _n_note(con, a["factor"], [t["group_a"], t["group_b"]],
                                                 a.get("scenarios") or None)) else []),
                "Assumptions: " + _checks_text(con, a["name"], alpha,
                                               _min_n(t["n_a"], t["n_b"]), welch_available),
                ""]
    return out


def _sensitivity_text(con, analysis: str, alpha: float, welch: bool,
                      confidence: float) -> str:
    """' Not significant is not evidence of no effect: ...' for a between-groups test
    that did not reach ``alpha`` (table ``sensitivity_result``; ``welch``: the report
    reads Welch's test, whose power the Student / classical calculation overstates);
    '' when there is none."""
    rows = _records(con, "SELECT * FROM sensitivity_result WHERE analysis = ?", [analysis])
    if not rows or not _finite(rows[0]["min_effect"]):
        return ""
    r = rows[0]
    if r["test"] == "ttest":
        effect, test, interval = f"|d| ≥ {r['min_effect']:.2f}", "Student t-test", "d"
    else:
        eta2 = st.strip_leading_zero(f"{r['min_eta2']:.3f}")
        effect, test, interval = (f"f ≥ {r['min_effect']:.2f} (η² ≥ {eta2}",
                                  "classical F test", "η²")
    effect += "; " if r["test"] != "ttest" else " ("
    who = f"a {test} of these group sizes would have had" if welch else \
        "with these group sizes the test had"
    text = (f" Not significant is not evidence of no effect: {who} "
            f"{r['power'] * 100:g} % power at α = {_level(alpha)} only for effects of "
            f"{effect}`sensitivity_result`)"
            + (", and Welch's test, read here for unequal variances, has less" if welch
               else "")
            + ". The calculation treats the cells as independent, which they are not (a "
            "participant contributes several, often to every group), so the true power "
            "differs from it in a direction set by how the cells pair and cluster; the "
            "within-subject tests below model that.")
    if abs(confidence - (1.0 - alpha)) < 1e-9:
        text += (f" The {confidence * 100:g} % confidence interval of {interval} above shows "
                 "the effects these data leave plausible.")
    return text


def _detectable(r: dict) -> str:
    """'0.34–0.48': the smallest |d_z| a paired test detects at alpha and at alpha / m."""
    lo, hi = r.get("dz_detectable"), r.get("dz_detectable_holm")
    if not _finite(lo):
        return "—"
    return f"{lo:.2f}" + (f"–{hi:.2f}" if _finite(hi) else "")


def _detectable_note(power: str, alpha: float, what: str) -> str:
    """The sentence under a table with a 'd_z detectable' column."""
    return (f"d_z detectable: the smallest |d_z| each {what} detects with {power} power "
            f"given its pairs, at α = {_level(alpha)} and at α / m for its Holm family of m "
            "tests (`dz_detectable`, `dz_detectable_holm`): Holm's first step tests at α / m "
            "and later steps at larger levels, so the effect it detects with that power lies "
            f"between the two. A non-significant {what} is no evidence against effects "
            "smaller than that.")


def _min_n(*ns) -> int | None:
    known = [int(n) for n in ns if _finite(n)]
    return min(known) if known else None


def section_anovas(con, section, alpha: float) -> list[str]:
    out = []
    for a in [a for a in _analyses(section) if a["kind"] == "anova"]:
        res = _records(con, "SELECT * FROM anova_result WHERE analysis = ?", [a["name"]])
        if not res:
            continue
        r = res[0]
        pub, post = a.get("published"), a.get("published_posthoc")
        heading = " and ".join(x for x in (pub, post) if x)
        out += [f"## {heading + ' — ' if heading else ''}{_title(a)}", ""]
        out += [f"Scenarios pooled: {r['scenarios'] or 'all'}; one follow percentage per "
                f"participant × scenario × {a['factor']}.", ""]
        levels = [g["grp"] for g in _records(con, "SELECT grp FROM anova_group WHERE "
                                                  "analysis = ? ORDER BY grp", [a["name"]])]
        note = _n_note(con, a["factor"], levels, a.get("scenarios") or None)
        out += [note, ""] if note else []
        groups = _records(con, "SELECT * FROM anova_group WHERE analysis = ? ORDER BY grp",
                          [a["name"]])
        if pub:
            rows = _paper_rows(con, pub)
            out += ["Descriptives (this data beside the paper):", "",
                    _paper_layout([x for x in rows if x["item"] != "between groups"],
                                  ["N", "Mean", "SD", "SE"]), ""]
        else:
            out += [md_table(groups, [("grp", a["factor"]), ("n", "N"), ("mean", "mean"),
                                      ("sd", "SD"), ("se", "SE")],
                             {"grp": str, "mean": _f(4), "sd": _f(4), "se": _f(4)}), ""]
        anova_rows = [
            {"source": "between groups", "ss": r["ss_between"], "df": r["df_between"],
             "ms": r["ms_between"], "f": r["f"], "p": r["p"]},
            {"source": "within groups", "ss": r["ss_within"], "df": r["df_within"],
             "ms": r["ms_within"]},
            {"source": "Welch (robust)", "df": r["welch_df2"], "f": r["welch_f"],
             "p": r["welch_p"]}]
        out += ["ANOVA:", "", md_table(anova_rows, [("source", ""), ("ss", "sum of squares"),
                                                    ("df", "df"), ("ms", "mean square"),
                                                    ("f", "F"), ("p", "p")],
                                       {"source": str, "ss": _f(4), "ms": _f(5), "f": _f(3),
                                        "p": fmt_p, "df": _df}), "",
                f"η² = {_bounded(r['eta2'], 4)} ({r['confidence'] * 100:g} % CI "
                f"{_interval(r['eta2_ci_low'], r['eta2_ci_high'], lambda v: _bounded(v, 4))}), "
                f"ω² = {_bounded(r['omega2'], 4)}"
                + (" (below zero: no effect beyond chance; conventionally reported as 0)"
                   if _finite(r["omega2"]) and r["omega2"] < 0 else "")
                + f". (Welch row: df1 = {fmt_num(r['welch_df1'], 0, 'f')}, df2 shown.)", ""]
        if pub:
            out += ["Omnibus test beside the paper:", "",
                    _paper_layout([x for x in _paper_rows(con, pub)
                                   if x["item"] == "between groups"],
                                  ["F", "df between", "df within", "p", "eta squared",
                                   "omega squared"]), ""]
        if post:
            out += [f"{post} — Tukey HSD (SPSS convention, mean difference = I − J):", "",
                    _paper_layout(_paper_rows(con, post), ["Mean difference", "SE", "p"],
                                  lambda item: item.replace(" - ", " − ")), ""]
        tukey = _records(con, "SELECT * FROM tukey_result WHERE analysis = ? "
                              "ORDER BY group_i, group_j", [a["name"]])
        gh = _records(con, "SELECT * FROM games_howell_result WHERE analysis = ? "
                           "ORDER BY group_i, group_j", [a["name"]])
        pair_cols = [("group_i", "I"), ("group_j", "J"), ("mean_diff", "mean diff (I − J)"),
                     ("se", "SE"), ("df", "df"), ("p_adj", "p"), ("ci_low", "CI lower"),
                     ("ci_high", "CI upper")]
        pair_fmt = {"group_i": str, "group_j": str, "mean_diff": _f(5), "se": _f(5),
                    "df": _df, "p_adj": fmt_p, "ci_low": _f(5), "ci_high": _f(5)}
        out += ["Tukey HSD with simultaneous confidence intervals:", "",
                md_table(tukey, pair_cols, pair_fmt), ""]
        if gh:
            out += [("Games-Howell (variances differ, so these are the comparisons to read):"
                     if r["variances_differ"] and _finite(r["welch_p"]) else
                     "Games-Howell (for reference; variances do not differ):"), "",
                    md_table(gh, pair_cols, pair_fmt), ""]
        # Welch's ANOVA and Games-Howell do not exist when a group has zero variance
        welch_available = _finite(r["welch_p"])
        welch = r["variances_differ"] and welch_available
        ff, d1, d2, p = ((r["welch_f"], r["welch_df1"], r["welch_df2"], r["welch_p"]) if welch
                         else (r["f"], r["df_between"], r["df_within"], r["p"]))
        sig = _finite(p) and p < alpha
        means = ", ".join(f"{a['factor']} {g['grp']}: M = {_bounded(g['mean'])}, SD = {_bounded(g['sd'])}"
                          for g in groups)
        posts = gh if welch else tukey
        sig_pairs = [f"{x['group_i']} vs {x['group_j']} ({_apa_p(x['p_adj'])})" for x in posts
                     if _finite(x["p_adj"]) and x["p_adj"] < alpha]
        out += [f"A one-way {'Welch ' if welch else ''}ANOVA "
                f"{'found' if sig else 'did not find'} a statistically significant effect of "
                f"{a['factor']} on the follow percentage, {_apa_f(ff, d1, d2, p)}, "
                f"η² = {_bounded(r['eta2'], 3)}, {r['confidence'] * 100:g} % CI "
                f"{_interval(r['eta2_ci_low'], r['eta2_ci_high'], lambda v: _bounded(v, 3))}"
                + (" (from the classical F, which assumes equal variances)" if welch else "")
                + f" ({means}). "
                + (f"{'Games-Howell' if welch else 'Tukey HSD'} comparisons: "
                   + ("; ".join(sig_pairs) + " differ" if sig_pairs else "no pair differs")
                   + f" at α = {_level(alpha)}." if posts else "")
                + ("" if sig or not _finite(p) else _sensitivity_text(
                    con, a["name"], alpha, welch, r["confidence"])), "",
                "Assumptions: " + _checks_text(con, a["name"], alpha,
                                               _min_n(*(g["n"] for g in groups)),
                                               welch_available), ""]
    return out


def _adjusted_lines(con, mixed: list[dict], alpha: float) -> list[str]:
    """The covariate-adjusted mixed models (``mixed_model_adjusted_result``)."""
    rows = _records(con, "SELECT * FROM mixed_model_adjusted_result ORDER BY analysis")
    fitted = [r for r in rows if r["note"] is None]
    failed = [r for r in rows if r["note"] is not None]
    done = {r["analysis"] for r in rows}
    alone = [m["analysis"] for m in mixed if m["analysis"] not in done]
    if not rows:
        return ["No analysis pools several scenarios or intersections, so no model is "
                "refitted with the other design factor as a covariate.", ""]
    for r in fitted:
        r["same"] = {True: "yes", False: "no", None: "—"}[r["agrees_with_unadjusted"]]
    out = ["Adjusted for the other design factor (`mixed_model_adjusted_result`, "
           "`mixed_model_adjusted_effect`): an analysis whose cells span several scenarios "
           "(factor intersection) or intersections (factor scenario) pools them, so its "
           "model is refitted with that factor as a fixed covariate, follow_pct ~ C(factor) "
           "+ C(covariate) + (1 | participant). This additive model's factor test is the "
           "factor's effect averaged over the covariate's levels, and the covariate's test "
           "is its effect adjusted for the factor (a scenario carries its road, traffic and "
           "lanes together, traffic and lanes confounded in the design). Where nearly every "
           "participant has every cell, adjusting moves the estimates little and buys "
           "precision (the covariate's variance leaves the residual), not protection from "
           "confounding. The interaction test (likelihood ratio of maximum-likelihood fits "
           "with and without factor × covariate) asks whether the factor's effect differs "
           "between the covariate's levels, which the additive model assumes it does not. "
           "Neither model has a participant × scenario effect (a drive's intersections "
           "share it). A check, not in the Holm family: the unadjusted p beside it is "
           "`mixed_model_result`'s raw Wald p, and \"same conclusion\" compares the two raw "
           f"p at α = {alpha:g}, not the Holm-adjusted verdicts above.", ""]
    if fitted:
        out += [md_table(fitted, [("analysis", "analysis"), ("covariate", "covariate"),
                                  ("n_obs", "obs"), ("wald_chi2", "factor Wald χ²"),
                                  ("wald_df", "df"), ("wald_p", "p"),
                                  ("covariate_wald_chi2", "covariate Wald χ²"),
                                  ("covariate_wald_df", "df"), ("covariate_wald_p", "p"),
                                  ("interaction_chi2", "interaction LR χ²"),
                                  ("interaction_df", "df"), ("interaction_p", "p"),
                                  ("unadjusted_wald_p", "unadjusted p"),
                                  ("same", "same conclusion"), ("converged", "converged")],
                         {"analysis": str, "covariate": str, "same": str, "wald_chi2": _f(2),
                          "wald_p": fmt_p, "covariate_wald_chi2": _f(2),
                          "covariate_wald_p": fmt_p, "interaction_chi2": _f(2),
                          "interaction_p": fmt_p, "unadjusted_wald_p": fmt_p}), ""]
    differs = [r for r in fitted if r["interaction_p"] is not None
               and r["interaction_p"] < alpha]
    if differs:
        out += ["The interaction is significant for " + "; ".join(
            f"`{r['analysis']}` (χ²({r['interaction_df']}) = {r['interaction_chi2']:.2f}, "
            f"{_apa_p(r['interaction_p'])}): its {r['factor']} effect differs "
            f"between {r['covariate']}s, so its additive test averages effects that differ"
            for r in differs) + " (the cell means are in `descriptives`).", ""]
    out += [f"- `{r['analysis']}`: {r['note']}" for r in failed]
    if failed:
        out += [""]
    if alone:
        out += [f"Not refitted ({', '.join(f'`{a}`' for a in alone)}): the cells hold one "
                "level of the other design factor.", ""]
    return out


def section_within(con, alpha: float, section) -> list[str]:
    titles = {a["name"]: _title(a) for a in _analyses(section)}
    mixed = _records(con, "SELECT * FROM mixed_model_result ORDER BY analysis")
    if not mixed:
        return []
    out = ["## Within-subject re-analysis", "",
           "Each participant contributes several follow percentages (three intersections, "
           "several scenarios), so the independent-groups tests of the paper treat correlated "
           "observations as independent. Re-analysis: a linear mixed model with a random "
           "intercept per participant for each comparison, paired t-tests where observations "
           "pair (one pair per participant: a participant's values of a level — over "
           "intersections or scenarios — averaged first; `pair_on` below), and Holm's "
           "adjustment over the whole within-subject family (every paired test and "
           "mixed-model Wald test).", ""]
    out += [md_table(mixed, [("analysis", "analysis"), ("n_obs", "obs"),
                             ("n_groups", "participants"),
                             ("random_intercept_variance", "participant variance"),
                             ("residual_variance", "residual variance"), ("icc", "ICC"),
                             ("wald_chi2", "Wald χ²"), ("wald_df", "df"), ("wald_p", "p"),
                             ("wald_p_holm", "Holm p"), ("lrt_chi2", "LRT χ²"),
                             ("lrt_p", "LRT p"), ("converged", "converged")],
                     {"analysis": str, "random_intercept_variance": _f(5),
                      "residual_variance": _f(5), "icc": _f(3), "wald_chi2": _f(2),
                      "wald_p": fmt_p, "wald_p_holm": fmt_p, "lrt_chi2": _f(2),
                      "lrt_p": fmt_p}), "",
            "LRT: likelihood-ratio test of the participant random intercept (maximum-"
            "likelihood fits with and without it, the same fixed effects; p from the 50:50 "
            "mixture of χ²(0) and χ²(1), as the variance is tested on its boundary: Self & "
            "Liang, 1987). A small p says participants differ beyond the residual noise, so "
            "the independent-groups tests above treat correlated observations as "
            "independent.", ""]
    warn = [m for m in mixed if m["warnings"] or not m["converged"]]
    for m in warn:
        notes = (m["warnings"] or "").split("; ")
        own = sorted({n.split(": ", 1)[1] for n in notes if n.startswith(f"{m['method']}: ")})
        failed = sorted({n.split(": ", 1)[0] for n in notes if ": " in n
                         and not n.startswith(f"{m['method']}: ")})
        llf = m["log_likelihood"]
        if llf is None or math.isnan(llf):  # the model has no estimate
            out += [f"- `{m['analysis']}`: **not estimated**: {'; '.join(sorted(set(notes)))}"
                    " (all messages in `mixed_model_result.warnings`)."]
            continue
        how = ("the exact profile likelihood" if m["method"] == "profile"
               else f"the {m['method']} optimizer")
        out += [f"- `{m['analysis']}`: fit by {how}"
                + (" (converged)" if m["converged"] else " — **did not converge cleanly**")
                + (f"; earlier methods that failed: {', '.join(failed)}" if failed else "")
                + (f"; its warnings: {' '.join(own)}" if own else "")
                + " (all messages in `mixed_model_result.warnings`)."]
    if warn:
        out.append("")
    if any("MLE may be on the boundary" in (m["warnings"] or "") for m in warn):
        out += ["statsmodels warns \"MLE may be on the boundary\" whenever a "
                "random-effect variance is below 0.01 in the outcome's squared units (a fixed "
                "threshold in its MixedLM). Follow percentages are proportions, so a "
                "participant variance below 0.01 is common and the warning alone is no "
                "diagnosis: whether the participant effect is there is the LRT's question, "
                "its size the ICC's. The fixed effects are estimated either way.", ""]
    effects = _records(con, "SELECT * FROM mixed_model_effect ORDER BY analysis, term")
    out += ["Fixed effects (treatment coding against the first level):", "",
            md_table(effects, [("analysis", "analysis"), ("term", "term"),
                               ("estimate", "estimate"), ("std_error", "SE"), ("z", "z"),
                               ("p", "p"), ("ci_low", "CI lower"), ("ci_high", "CI upper")],
                     {"analysis": str, "term": str, "estimate": _f(4), "std_error": _f(4),
                      "z": _f(2), "p": fmt_p, "ci_low": _f(4), "ci_high": _f(4)}), ""]
    out += _adjusted_lines(con, mixed, alpha)
    paired = _records(con, "SELECT * FROM paired_test_result ORDER BY analysis, group_a, group_b")
    power = f"{float(_params(con)['power']) * 100:g} %"
    for r in paired:
        r["dz_ci"] = _interval(r["cohens_dz_ci_low"], r["cohens_dz_ci_high"])
        r["detectable"] = _detectable(r)
    out += ["Paired t-tests (mean difference = a − b):", "",
            md_table(paired, [("analysis", "analysis"), ("group_a", "a"), ("group_b", "b"),
                              ("pair_on", "paired on"), ("n_pairs", "pairs"),
                              ("n_unpaired", "unpaired"), ("mean_diff", "mean diff"),
                              ("sd_diff", "SD diff"), ("t", "t"), ("df", "df"), ("p", "p"),
                              ("p_holm", "Holm p"), ("cohens_dz", "d_z"), ("dz_ci", "d_z CI"),
                              ("detectable", f"d_z detectable ({power}): α – Holm")],
                     {"analysis": str, "group_a": str, "group_b": str, "pair_on": str,
                      "dz_ci": str, "detectable": str,
                      "mean_diff": _f(4), "sd_diff": _f(4), "t": _f(2), "p": fmt_p,
                      "p_holm": fmt_p, "cohens_dz": _f(2)}), "",
            _detectable_note(power, alpha, "paired test"), ""]
    comp = _records(con, "SELECT * FROM within_subject_comparison ORDER BY analysis, "
                         "comparison = 'omnibus' DESC, comparison")

    def sig(flag) -> str:
        return "—" if flag is None else ("significant" if flag else "not significant")
    table = [{**c, "b": sig(c["between_significant"]), "pw": sig(c["paired_significant"]),
              "mx": sig(c["mixed_significant"])} for c in comp]
    out += [f"Conclusions at α = {_level(alpha)}:", "",
            md_table(table, [("analysis", "analysis"), ("comparison", "comparison"),
                             ("between_method", "between-subjects test"), ("between_p", "p"),
                             ("b", "conclusion"), ("paired_p_holm", "paired Holm p"),
                             ("pw", "paired"), ("mixed_p_holm", "mixed Holm p"),
                             ("mx", "mixed model"), ("agree", "agree")],
                     {"analysis": str, "comparison": str, "between_method": str,
                      "between_p": fmt_p, "b": str, "paired_p_holm": fmt_p, "pw": str,
                      "mixed_p_holm": fmt_p, "mx": str}), ""]
    words = []
    for c in comp:
        name = titles.get(c["analysis"], c["analysis"])
        what = "the omnibus test" if c["comparison"] == "omnibus" else c["comparison"]
        within = [x for x in (c["paired_significant"], c["mixed_significant"]) if x is not None]
        if c["agree"]:
            verdict = ("a difference" if c["between_significant"] else "no difference")
            words.append(f"*{name}*, {what}: the conclusion holds — both the "
                         f"between-subjects test ({_apa_p(c['between_p'])}) and the "
                         f"within-subject analysis find {verdict}.")
        else:
            b = "a difference" if c["between_significant"] else "no difference"
            w = ("a difference" if any(within) else "no difference") if within else "—"
            extra = "" if c["same_direction"] is not False else " (and the direction flips)"
            words.append(f"*{name}*, {what}: **the conclusion changes** — the "
                         f"between-subjects test finds {b} ({_apa_p(c['between_p'])}), the "
                         f"within-subject analysis finds {w}{extra}.")
    out += ["In plain words: " + " ".join(words), ""]
    return out


RANK_TESTS = {"mann_whitney_u": "Mann-Whitney U", "brunner_munzel": "Brunner-Munzel",
              "kruskal_wallis": "Kruskal-Wallis H",
              "wilcoxon_signed_rank": "Wilcoxon signed-rank", "friedman": "Friedman"}
RANK_STATISTIC = {"mann_whitney_u": "U", "brunner_munzel": "W_BM", "kruskal_wallis": "H",
                  "wilcoxon_signed_rank": "T+", "friedman": "χ²"}
RANK_EFFECTS = {"rank_biserial": "r", "epsilon_squared": "ε²", "kendalls_w": "W"}


def _rank_effect(r: dict) -> str:
    name = RANK_EFFECTS.get(r["effect_size_name"], r["effect_size_name"])
    return f"{name} = {_bounded(r['effect_size'])}" if _finite(r["effect_size"]) else "—"


def _rank_in_words(r: dict, adjusted: bool) -> str:
    """One rank test the APA way: 'Mann-Whitney U: U = 20029.50, z = -1.07, p = .285,
    r = -.06' ('(Holm)' after the p of a test in a Holm family: ``adjusted``)."""
    stat = RANK_STATISTIC.get(r["test"], "statistic")
    df = f"({_df(r['df'])})" if _finite(r["df"]) else ""
    parts = [f"{RANK_TESTS.get(r['test'], r['test'])}: {stat}{df} = {_m(r['statistic'])}"
             if _finite(r["statistic"]) else f"{RANK_TESTS.get(r['test'], r['test'])}"]
    if _finite(r["z"]):
        parts.append(f"z = {_m(r['z'])}")
    parts.append(_apa_p(r["p_adj"]) + (" (Holm)" if adjusted else ""))
    parts.append(_rank_effect(r))
    return ", ".join(parts)


def section_ranks(con, alpha: float, section) -> list[str]:
    """Rank-based twins of the between- and within-subject tests, and where their
    conclusion differs."""
    rows = _records(con, "SELECT * FROM rank_test_result ORDER BY analysis, design, "
                         "comparison = 'omnibus' DESC, comparison, metric")
    for r in rows:
        r["compared"] = (f"{r['comparison']}, {r['metric']}" if r["metric"] is not None
                         else r["comparison"])
    if not rows:
        return []
    titles = {a["name"]: _title(a) for a in _analyses(section)}
    checks = _records(con, "SELECT holds FROM assumption_check "
                           "WHERE check_name = 'shapiro_residuals'")
    failed = sum(1 for c in checks if c["holds"] is False)
    if failed:
        why = (f"Shapiro-Wilk rejects normal residuals in {failed} of {len(checks)} analyses "
               "(see Assumption checks), and follow percentages are bounded, with many cells "
               "at 0 or 1.")
    elif checks:
        why = ("Shapiro-Wilk finds no evidence against normal residuals (see Assumption "
               "checks), but follow percentages are bounded, so the rank tests are a check "
               "all the same.")
    else:
        why = ("Shapiro-Wilk could not be computed (too few or constant residuals), and "
               "follow percentages are bounded.")
    out = ["## Rank-based checks (no normality assumed)", "",
           why + " Each test is repeated on ranks, which assume no normality. "
           "Between subjects, on the same cells: Mann-Whitney U, or Brunner-Munzel where "
           "Levene's test says the variances differ (like Welch's test, it assumes no equal "
           "spread); for the ANOVAs, Kruskal-Wallis (which has no unequal-spread version here) "
           "and these pairwise tests, Holm-adjusted within the analysis. Within subjects, on "
           "the same matched participant means as the paired t-tests: Wilcoxon signed-rank "
           "and, for three or more levels, Friedman, Holm-adjusted over these rank tests. "
           "For the guidance effect, Wilcoxon signed-rank on the same matched pass means as "
           "its paired t-tests (voice minus no information), Holm-adjusted over those: stop "
           "counts, above all, are far from normal. Rank tests ask whether one condition's "
           "values tend to be higher, not whether the means differ: where the two disagree, "
           "part of the distribution (a tail, or cells piled at 0 or 1) moves the mean "
           "without most values following, or the reverse. The between-subjects rank tests, "
           "like the paper's, treat a participant's cells as independent.", "",
           md_table([{**r, "test_name": RANK_TESTS.get(r["test"], r["test"]),
                      "effect": _rank_effect(r)} for r in rows],
                    [("analysis", "analysis"), ("design", "design"), ("test_name", "test"),
                     ("compared", "comparison"), ("n", "n"), ("n_zero", "zero diffs"),
                     ("statistic", "statistic"), ("df", "df"), ("z", "z"), ("p", "p"),
                     ("p_adj", "adj. p"), ("effect", "effect size"), ("method", "p from"),
                     ("parametric_test", "parametric twin"), ("parametric_p", "twin p"),
                     ("agree", "agree")],
                    {"analysis": str, "design": str, "test_name": str, "compared": str,
                     "n_zero": lambda v: "—" if v is None else str(int(v)),
                     "statistic": _f(2), "df": _df, "z": _f(2), "p": fmt_p, "p_adj": fmt_p,
                     "effect": str, "method": str,
                     "parametric_test": lambda v: v or "—", "parametric_p": fmt_p}), ""]
    differ = [r for r in rows if r["agree"] is False]
    unknown = sum(1 for r in rows if r["agree"] is None)
    compared = len(rows) - unknown
    skipped = f" ({unknown} could not be compared: a p-value missing)" if unknown else ""
    if not compared:
        out += ["No rank test could be compared with its parametric twin (a p-value is "
                "missing on one side or the other).", ""]
        return out
    if not differ:
        out += [f"All {compared} rank tests compared with their parametric twin reach its "
                f"conclusion at α = {_level(alpha)}{skipped}.", ""]
        return out
    kinds = {a["name"]: a["kind"] for a in _analyses(section)}

    def adjusted(r: dict) -> bool:
        # Holm families: within subjects, and the pairwise tests of an ANOVA
        return r["design"] == "within" or (r["comparison"] != "omnibus"
                                           and kinds.get(r["analysis"]) == "anova")

    words = [f"*{titles.get(r['analysis'], r['analysis'])}*, {r['compared']} ({r['design']} "
             f"subjects): {_rank_in_words(r, adjusted(r))}, against the "
             f"{r['parametric_test']}, {_apa_p(r['parametric_p'])}." for r in differ]
    out += [f"**{len(differ)} of {compared} rank tests reach another conclusion** "
            f"than their parametric twin at α = {_level(alpha)}{skipped}: " + " ".join(words)
            + " Read those comparisons with the distributions (figures above) in view.", ""]
    return out


def _guidance_change(r: dict, level: str) -> str:
    """One significant guidance_effect row as APA text: direction, mean difference with its
    CI, the test, and d_z with its CI (``level``: the intervals' level, e.g. '95 %')."""
    where = ("pooled over the scenario pairs" if r["comparison"] == "pooled"
             else f"in {r['comparison']}")
    way = "higher" if r["mean_diff"] > 0 else "lower"
    ci = _interval(r["ci_low"], r["ci_high"], lambda v: _m(v, 3))
    return (f"{r['metric']} {way} with voice {where}: voice − none = {_m(r['mean_diff'], 3)}, "
            f"{level} CI {ci} ({_apa_t(r['t'], r['df'], r['p'])}, Holm {_apa_p(r['p_holm'])}; "
            f"d_z = {_m(r['cohens_dz'])}, {level} CI {r['dz_ci']})")


def section_guidance(con, section, alpha: float, figure: str | None) -> list[str]:
    effects = [a for a in _analyses(section) if a["kind"] == "guidance_effect"]
    if not effects:
        return []
    em = _records(con, "SELECT * FROM energy_model")[0]
    out = ["## Guidance effect: stops, minimum speed and bus energy per intersection pass", "",
           "Per pass through the Eco-Speed-Control area of an intersection: stops (runs of "
           "samples below the stop speed), minimum speed, and the fuel a diesel bus would burn "
           "on the driven speed trace — power from equations (3) and (9) with the scenario "
           "grade (acceleration as logged), fuel from the convex VT-CPFM model, integrated "
           "over dt. Each voice scenario is compared with the no-information scenario of the "
           "same road and traffic, paired on "
           + " × ".join(effects[0]["pair_on"]).replace("participant_id", "participant")
           + " (complete passes only, a unit's passes averaged first over the intersections "
           "with a complete pass in both scenarios — matched, so a missing pass drops its "
           "counterpart too (column passes); mean difference = voice − none; Holm over all "
           "rows). The pooled row has one difference per unit, its mean "
           "over the scenario pairs, so a control shared by two pairs (scenario 1) is not "
           "counted as two independent observations.", "",
           f"Energy model used: **{em['fuel_source']}**: a0 = {fmt_num(em['a0'], 4, 'e')} L/s, "
           f"a1 = {fmt_num(em['a1'], 4, 'e')} L/(s·kW), a2 = {fmt_num(em['a2'], 3, 'e')} "
           f"L/(s·kW²). Vehicle: **{em['vehicle_source']}**: mass {fmt_num(em['mass_kg'], 6, 'g')} kg, "
           f"C_d {fmt_num(em['drag_coefficient'], 4, 'g')}, A_f {fmt_num(em['frontal_area_m2'], 4, 'g')} m², "
           f"c_r0 {fmt_num(em['cr0'], 4, 'g')}, c_r1 {fmt_num(em['cr1'], 4, 'g')}, "
           f"c_r2 {fmt_num(em['cr2'], 4, 'g')}, η_d {fmt_num(em['driveline_efficiency'], 4, 'g')}, "
           f"λ {fmt_num(em['rotational_mass_factor'], 3, 'g')}. The simulator vehicle is a "
           "car; the bus energy is what the same speed trace would cost a bus.", ""]
    for a in effects:
        rows = _records(con, "SELECT * FROM guidance_effect WHERE analysis = ? ORDER BY "
                             "comparison = 'pooled', comparison, metric", [a["name"]])
        for r in rows:
            r["metric"] = METRIC_LABEL.get(r["metric"], r["metric"])
            r["pair"] = f"{r['scenarios_none']} → {r['scenarios_voice']}"
            r["dz_ci"] = _interval(r["cohens_dz_ci_low"], r["cohens_dz_ci_high"])
            r["detectable"] = _detectable(r)
        power = f"{float(_params(con)['power']) * 100:g} %"
        out += [md_table(rows, [("comparison", "comparison"), ("road", "road"),
                                ("traffic", "traffic"), ("metric", "metric"),
                                ("n_pairs", "pairs"), ("n_unpaired", "unpaired"),
                                ("n_matched_passes", "passes"), ("mean_none", "none"), ("mean_voice", "voice"),
                                ("mean_diff", "voice − none"), ("ci_low", "CI lower"),
                                ("ci_high", "CI upper"), ("t", "t"), ("p", "p"),
                                ("p_holm", "Holm p"), ("cohens_dz", "d_z"),
                                ("dz_ci", "d_z CI"),
                                ("detectable", f"d_z detectable ({power}): α – Holm")],
                        {"comparison": str, "road": str, "traffic": str, "metric": str,
                         "cohens_dz": _f(2), "dz_ci": str, "detectable": str,
                         "mean_none": _f(3), "mean_voice": _f(3), "mean_diff": _f(3),
                         "ci_low": _f(3), "ci_high": _f(3), "t": _f(2), "p": fmt_p,
                         "p_holm": fmt_p}), ""]
        out += [_detectable_note(power, alpha, "comparison"), ""]
        sig = [r for r in rows if _finite(r["p_holm"]) and r["p_holm"] < alpha]
        level = f"{float(_params(con)['confidence']) * 100:g} %"
        out += [("After Holm's adjustment, voice guidance changed: " + "; ".join(
            _guidance_change(r, level) for r in sig) + "." if sig else
                 f"After Holm's adjustment no comparison differs at α = {_level(alpha)}."), ""]
    if figure:
        out += [f"![stops and energy per pass by information type]({figure})", ""]
    return out


def section_bounded(con, alpha: float, section) -> list[str]:
    """The fractional logits (``fractional_logit_result``, ``fractional_logit_effect``)."""
    titles = {a["name"]: _title(a) for a in _analyses(section)}
    fits = _records(con, """SELECT f.*, m.wald_p AS mixed_p FROM fractional_logit_result AS f
        LEFT JOIN mixed_model_result AS m USING (analysis) ORDER BY analysis""")
    if not fits:
        return []
    levels = _records(con, "SELECT * FROM fractional_logit_effect ORDER BY analysis, "
                           "term <> 'Intercept', term")
    for f in fits:
        f["test"] = _apa_f(f["f"], f["f_df1"], f["f_df2"], f["f_p"])
        f["agree"] = "—" if f["agrees_with_mixed"] is None else (
            "yes" if f["agrees_with_mixed"] else "**no**")
    for r in levels:
        r["contrast"] = ("reference" if r["term"] == "Intercept" else
                         f"{_m(r['odds_ratio'])} {_interval(r['or_ci_low'], r['or_ci_high'])}")
        r["p_shown"] = "—" if r["term"] == "Intercept" else fmt_p(r["p"])
    at_bounds = sum(f["n_at_0"] + f["n_at_1"] for f in fits)
    cells = sum(f["n_obs"] for f in fits)
    level_pct = f"{float(_params(con)['confidence']) * 100:g} %"
    out = ["## Bounded outcome: fractional logit", "",
           "A follow percentage is a proportion: it cannot leave [0, 1], its spread shrinks "
           f"near the bounds, and {at_bounds} of the {cells} cells these analyses use sit "
           "exactly on one (a cell two analyses use counted twice), which the normal errors of "
           "the t-tests, ANOVAs and the linear mixed model cannot produce. The fractional "
           "logit (Papke & Wooldridge, 1996) models the mean on the logit scale with a "
           "Bernoulli quasi-likelihood and takes the cells at 0 and 1 as they are: its "
           "estimates are consistent whenever the mean model is right, whatever the "
           "distribution (its variance μ(1 − μ) is a working one, which the cluster-robust "
           "errors do not rely on), given independent participants and enough of them. Its "
           "errors are clustered by participant (CRV1), so a participant's correlated cells "
           "count as one cluster, and its tests are read on participants − 1 df: the joint "
           "Wald test of the factor as F(levels − 1, participants − 1), each odds ratio's "
           "as t. With one factor the model is saturated: each level's "
           "fitted mean is its observed mean, so the check changes the error model and the "
           "scale of the comparison (odds ratios), not the means. A check like the rank "
           "twins, it is not Holm-adjusted.", "",
           md_table(fits, [("analysis", "analysis"), ("n_obs", "cells"),
                           ("n_at_0", "at 0"), ("n_at_1", "at 1"),
                           ("n_clusters", "participants"), ("test", "fractional logit"),
                           ("mixed_p", "mixed model p (unadjusted)"),
                           ("agree", "same conclusion")],
                    {"analysis": str, "test": str, "mixed_p": fmt_p, "agree": str}), "",
           f"Odds ratios against each analysis's reference level, with {level_pct} "
           "cluster-robust intervals (the intercept row's mean is the reference level's):", "",
           md_table(levels, [("analysis", "analysis"), ("level", "level"), ("n", "n"),
                             ("mean", "mean"), ("contrast", "odds ratio [CI]"),
                             ("p_shown", "p")],
                    {"analysis": str, "level": str, "mean": _bounded, "contrast": str,
                     "p_shown": str}), ""]
    estimated = {r["analysis"] for r in levels if _finite(r["log_odds"])}
    words = []
    for f in fits:
        name = titles.get(f["analysis"], f["analysis"])
        if f["analysis"] not in estimated:
            words.append(f"*{name}*: not estimated ({f['note']}).")
        elif f["agrees_with_mixed"] is None:
            words.append(f"*{name}*: {f['test']}.")
        else:
            finds = "a difference" if f["f_p"] < alpha else "no difference"
            words.append(f"*{name}*: {f['test']}, {finds} at α = {_level(alpha)}, "
                         + ("as the linear mixed model's unadjusted Wald test does."
                            if f["agrees_with_mixed"] else
                            "**where the linear mixed model's unadjusted Wald test finds the "
                            f"opposite** ({_apa_p(f['mixed_p'])})."))
    notes = [f for f in fits if f["note"] and f["analysis"] in estimated]
    out += ["In plain words: " + " ".join(words), ""]
    if notes:
        out += ["Fit notes (read these fits with caution): " + "; ".join(
            f"`{f['analysis']}`: {f['note']}" for f in notes) + ".", ""]
    return out


def section_reproduction(con) -> list[str]:
    rows = _records(con, "SELECT * FROM paper_reproduction ORDER BY table_name, sort_order")
    if not rows:
        return []
    # N, mean and SD are the inputs (reproduced exactly); show what is derived from them
    rows = [r for r in rows if r["statistic"] not in ("N", "Mean", "SD")]
    rows = [r for r in rows if r["published"] is not None or r["statistic"] in
            ("df", "df between", "df within", "eta squared", "omega squared",
             "Mean difference", "SE difference")]
    for r in rows:
        r["item"] = r["item"].replace(" - ", " − ")
    fmts = {"table_name": str, "item": str, "statistic": str,
            "published": lambda v: fmt_num(v, 6, "g"), "reproduced": lambda v: fmt_num(v, 6, "g"),
            "difference": lambda v: fmt_num(v, 3, "e") if _finite(v) and v != 0 else
            fmt_num(v, 1, "f")}
    return ["## Reproduction of Tables 5–9 from the published summary statistics", "",
            "The printed N, mean and SD of each group, fed to the summary-statistics twins of "
            "the tests (`ttest_from_summary`, `anova_from_summary`, `tukey_from_summary`), "
            "beside the printed statistics. Differences of the order of the printed rounding "
            "mean the published tests follow from the published descriptives; SPSS's "
            "'.000' is stored as 0 (the reproduced p is below .0005 in those rows).", "",
            md_table(rows, [("table_name", "table"), ("item", "row"), ("statistic", "statistic"),
                            ("published", "published"), ("reproduced", "reproduced"),
                            ("difference", "reproduced − published")], fmts), ""]


def section_checks(con) -> list[str]:
    rows = _records(con, "SELECT * FROM assumption_check ORDER BY analysis, check_name")
    return ["## Assumption checks (all analyses)", "",
            md_table(rows, [("analysis", "analysis"), ("check_name", "check"),
                            ("statistic", "statistic"), ("df1", "df1"), ("df2", "df2"),
                            ("n", "n"), ("p", "p"), ("holds", "holds")],
                     {"analysis": str, "check_name": str, "statistic": _f(4), "p": fmt_p}),
            ""] + _sensitivity_table(con)


def _sensitivity_table(con) -> list[str]:
    """Markdown: the smallest effect each between-groups test detects (``sensitivity_result``)."""
    rows = _records(con, "SELECT * FROM sensitivity_result ORDER BY analysis")
    if not rows:
        return []
    r0 = rows[0]
    label = {"d": "|d|", "f": "f"}
    shown = [{**r, "detects": ("—" if not _finite(r["min_effect"]) else
                               f"{label[r['effect_measure']]} ≥ {r['min_effect']:.3f}"
                               + (f" (η² ≥ {st.strip_leading_zero(f'{r_eta:.4f}')})"
                                  if _finite(r_eta := r["min_eta2"]) else ""))}
             for r in rows]
    return ["### Sensitivity of the between-groups tests", "",
            f"The smallest effect each t-test or ANOVA detects with {r0['power'] * 100:g} % "
            f"power at α = {_level(r0['alpha'])}, given its group sizes (table "
            "`sensitivity_result`, which also holds the observed effects): Student t and "
            "classical F power, treating the cells as independent. A participant's cells are "
            "not, so the true power differs in a direction set by how they pair and cluster "
            "(the within-subject tests model it), and where the report reads Welch's test its "
            "power is lower. Compare an effect's confidence interval with these values, not "
            "its point estimate: an observed effect is no argument about power.", "",
            md_table(shown, [("analysis", "analysis"), ("test", "test"), ("n_total", "N"),
                             ("k", "groups"),
                             ("detects", f"detects with {r0['power'] * 100:g} % power"),
                             ("p", "p (of the test the report reads)")],
                     {"analysis": str, "test": str, "detects": str, "p": fmt_p}), ""]


def _provenance_view(section: dict) -> dict:
    """The section with the simulator files' hashes folded into one combined digest, and
    the analyses (listed in their own section) left out of the parameters."""
    view = folded_inputs(section, "simulator/", "simulator_inputs_sha256", "simulator/*.csv")
    view["parameters"] = {k: v for k, v in section.get("parameters", {}).items()
                          if k != "analyses"}
    return view


def build_markdown(con, section: dict, figures: dict[str, str | None]) -> str:
    params = _params(con)
    alpha = float(params["alpha"])
    info = _scenario_info(con)
    summary = _summary(con)
    out = ["# Driving-simulator study: following of voice speed advice"
           + (" (synthetic sample data)" if section.get("synthetic_sample") else ""), ""]
    if section.get("synthetic_sample"):
        out += [SYNTHETIC_BANNER, ""]
    out += ["Analysis of the manual Eco-CACC simulator study (study.md section 5): drivers "
            "approached three signalised intersections in nine scenarios, with no information, "
            "an exact recommended speed by voice, or speed-change advice by voice. Tables are "
            "laid out like the paper's, with this data's numbers beside the published ones.",
            "", "Scenarios (table `scenario`):", "",
            md_table(list(info.values()), [("scenario", "scenario"),
                                           ("information", "information"),
                                           ("traffic", "traffic"), ("road", "road"),
                                           ("lanes", "lanes"), ("grade", "grade")],
                     {"information": str, "traffic": str, "road": str,
                      "grade": lambda v: fmt_num(v, 3, "g")}), ""]
    out += section_data(con, summary)
    out += section_definition(params)
    out += section_descriptives(con)
    if figures.get("speed"):
        out += [f"![mean speed against distance to the stop bar per scenario]({figures['speed']})",
                ""]
    out += section_frequencies(con, section)
    out += section_ttests(con, section, info, alpha)
    if figures.get("guidance"):
        out += [f"![follow percentage by guidance type]({figures['guidance']})", ""]
    out += section_anovas(con, section, alpha)
    if figures.get("intersection"):
        out += [f"![follow percentage by intersection]({figures['intersection']})", ""]
    out += section_within(con, alpha, section)
    if figures.get("spaghetti"):
        out += [f"![per-participant change across intersections]({figures['spaghetti']})", ""]
    out += section_guidance(con, section, alpha, figures.get("passes"))
    out += section_ranks(con, alpha, section)
    out += section_bounded(con, alpha, section)
    out += section_reproduction(con)
    out += section_checks(con)
    out += [provenance_section(_provenance_view(section))]
    out += ["Tables in the warehouse (each with `COMMENT ON` documentation): "
            + ", ".join(f"`{t}`" for t in section["tables"]) + ".", ""]
    return "\n".join(out)


def write_study_report(db_path: Path, reports_dir: Path, section: dict) -> None:
    """Write study.md/.html, the study_* figures and the manifest section from the warehouse."""
    con = connect(db_path, DuckDBSettings(threads=1, memory_limit="1GB"), read_only=True)
    try:
        fig_dir = reports_dir / "figures"
        info = _scenario_info(con)
        figures = {
            "guidance": figure_follow_by_guidance(con, section, info, fig_dir),
            "intersection": figure_follow_by_intersection(con, section, fig_dir),
            "spaghetti": figure_spaghetti(con, section, fig_dir),
            "speed": figure_speed_profile(con, info, fig_dir),
            "passes": figure_pass_metrics(con, section, fig_dir),
        }
        figures = {k: str(v.relative_to(reports_dir)) if v else None for k, v in figures.items()}
        text = build_markdown(con, section, figures)
    finally:
        con.close()
    write_report(text, reports_dir, "study", "Driving-simulator study")
    update_manifest(reports_dir / "manifest.json", "study-report", section)
