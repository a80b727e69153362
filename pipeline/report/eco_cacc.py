"""The Eco-CACC report: profiles (study Figures 1-2 style), saving heatmaps, time cost."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from pipeline.config import DuckDBSettings
from pipeline.provenance import update_manifest
from pipeline.report import (
    SYNTHETIC_BANNER,
    fmt_num,
    md_table,
    provenance_section,
    save_figure,
    write_report,
)
from pipeline.warehouse import connect

STYLE = {"eco_cacc": ("-", "#d62728"), "base": ("--", "k"), "glosa": (":", "#1f77b4")}


def _records(con, sql, params=None):
    cur = con.execute(sql, params or [])
    names = [c[0] for c in cur.description]
    return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]


def figure_profiles(con, fig_dir: Path) -> Path | None:
    """The stored speed profiles; None when there is none (every profile approach
    infeasible, e.g. on a grade the zone exit cannot climb)."""
    types = [r[0] for r in con.execute(
        "SELECT DISTINCT vehicle_type FROM eco_cacc_profile ORDER BY 1").fetchall()]
    ttgs = [r[0] for r in con.execute(
        "SELECT DISTINCT time_to_green_s FROM eco_cacc_profile ORDER BY 1").fetchall()]
    if not types:
        return None
    fig, axes = plt.subplots(len(types), len(ttgs), figsize=(3.6 * len(ttgs), 3.2 * len(types)),
                             squeeze=False, sharey=True)
    for i, vt in enumerate(types):
        for j, ttg in enumerate(ttgs):
            ax = axes[i][j]
            for strategy, (ls, color) in STYLE.items():
                d = con.execute("SELECT time_s, speed_kmh, \"case\" FROM eco_cacc_profile "
                                "WHERE vehicle_type = ? AND time_to_green_s = ? AND strategy = ? "
                                "ORDER BY step", [vt, ttg, strategy]).df()
                if len(d):
                    ax.plot(d.time_s, d.speed_kmh, ls, color=color, lw=1.3,
                            label=f"{strategy} (case {d['case'].iloc[0]})")
            if ttg > 0:
                ax.axvline(ttg, color="g", lw=0.8, alpha=0.6)
            ax.set_title(f"{vt}, green in {ttg:g} s", fontsize=9)
            ax.set_xlabel("time since zone entry (s)")
            if j == 0:
                ax.set_ylabel("speed (km/h)")
            ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "eco_cacc_profiles.png")


def figure_heatmaps(con, d_up: float, fig_dir: Path) -> Path | None:
    """Saving heatmaps at ``d_up``; None when no approach is feasible for two strategies."""
    types = [r[0] for r in con.execute(
        "SELECT DISTINCT vehicle_type FROM eco_cacc_saving ORDER BY 1").fetchall()]
    if not types:
        return None
    fig, axes = plt.subplots(len(types), 2, figsize=(10, 3.8 * len(types)), squeeze=False)
    for i, vt in enumerate(types):
        for j, versus in enumerate(("base", "glosa")):
            d = con.execute("SELECT initial_speed_kmh, time_to_green_s, saving_pct FROM "
                            "eco_cacc_saving WHERE vehicle_type = ? AND versus = ? AND d_up_m = ? "
                            "ORDER BY 1, 2", [vt, versus, d_up]).df()
            ax = axes[i][j]
            if not len(d):
                ax.set_axis_off()
                continue
            grid = d.pivot(index="time_to_green_s", columns="initial_speed_kmh",
                           values="saving_pct")
            lim = float(np.nanmax(np.abs(grid.values))) or 1.0
            im = ax.imshow(grid.values, origin="lower", aspect="auto", cmap="RdBu",
                           vmin=-lim, vmax=lim,
                           extent=[grid.columns.min() - 2.5, grid.columns.max() + 2.5,
                                   grid.index.min() - 2.5, grid.index.max() + 2.5])
            fig.colorbar(im, ax=ax, label="fuel saving (%)")
            ax.set_xlabel("arrival speed (km/h)")
            ax.set_ylabel("time to green (s)")
            ax.set_title(f"{vt}: Eco-CACC vs {versus} (d_up = {d_up:g} m)", fontsize=9)
            ax.grid(False)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "eco_cacc_saving_heatmaps.png")


def _stop_note(summary: list[dict]) -> str:
    """What the stop counts of ``summary`` (eco_cacc_summary rows) show, said only when they
    show it: Eco-CACC's case 2 stopping, and GLOSA never stopping."""
    eco = sum(r["stopping_eco"] for r in summary if r["case"] == "2" and r["versus"] == "glosa")
    glosa = sum(r["stopping_other"] for r in summary
                if r["case"] == "all" and r["versus"] == "glosa")
    if not eco:
        return ""
    return (" Eco-CACC's case 2 stops in " + f"{eco} approach{'es' if eco != 1 else ''} "
            "(summed over vehicle types) when green is far off for the zone's length (long "
            "time to green, short d_up): its chosen deceleration brings the bus to rest at "
            "the line to wait for green"
            + (", where GLOSA slows to arrive on green without stopping." if not glosa
               else f"; GLOSA stops in {glosa}."))


def _bound_note(at_bound: list[dict], bound: float) -> str:
    """How many of Eco-CACC's feasible case-2 plans brake at the deceleration bound."""
    counts = ", ".join(f"{r['n_bound']} of {r['n']} ({r['vehicle_type']})" for r in at_bound)
    return (f"Eco-CACC's case 2 brakes at the bound, a = {bound:g} m/s², in {counts} feasible "
            "case-2 plans: there the fuel optimum lies at the edge of the deceleration grid "
            "(brake as hard as allowed, then cruise to the line), a deceleration standing "
            "passengers feel. A lower `max_decel_mps2` (a comfort bound, applied to every "
            "strategy) moves these plans.")


def _uncertainty_note(summary: list[dict]) -> str:
    """What the saving's interval (``eco_cacc_saving_uncertainty``) holds and leaves out."""
    n = sorted({r["n_resamples"] for r in summary if r["ci_low"] is not None})
    counts = str(n[0]) if len(n) == 1 else f"{n[0]}–{n[-1]}"
    return ("The interval (fuel model) is the 95 % percentile interval of the saving over "
            f"the calibration's {counts} resampled convex models per vehicle type "
            "(`fuel_model_convex_resamples`: the fit, a2 choice included, rerun on resamples "
            "of the type's calibration trips), so it shows how far the fuel model's "
            "uncertainty moves the saving. Each approach's plans are held as optimised for "
            "the fitted model. Base and GLOSA do not depend on the model, and re-optimising "
            "Eco-CACC for a resampled model would find a plan using no more fuel than the "
            "held one (up to the grid refinement around each model's best deceleration), "
            "so under each resample the saving shown is at most, to that precision, the "
            "re-optimised one. It leaves out what "
            "the model's form cannot capture (equation 8's fuel rate a0 for every P < 0, "
            "the vehicle parameters, the driver), the variation between buses (the resamples "
            "redraw a type's trips, so the logged buses are held fixed), and the trip "
            "bootstrap's own limits with few trips (see the calibration report). Every plan's fuel per unit "
            "coefficient is in `eco_cacc_eval` (`fuel_ml_per_a0`, `_a1`, `_a2`), to evaluate "
            "the plans under any other model.")


def _idle_note(summary: list[dict]) -> str:
    """What the idle-at-rest column (``eco_cacc_idle_sensitivity``) changes."""
    rates = {r["vehicle_type"]: (r["idle_lps"], r["a0_lps"]) for r in summary
             if r["idle_lps"] is not None}
    said = "; ".join(f"against {r['versus']}, {r['vehicle_type']} "
                     f"{fmt_num(r['saving_pct'], 2, 'f')} % → "
                     f"{fmt_num(r['saving_pct_idle'], 2, 'f')} %"
                     for r in sorted(summary, key=lambda r: (r["versus"], r["vehicle_type"]))
                     if r["case"] == "all" and r["saving_pct_idle"] is not None)
    return ("Saving % (idle at rest) prices each plan's time at rest (`rest_s` in "
            "`eco_cacc_eval`) at the type's measured idle rate instead of the model's a0 ("
            + ", ".join(f"{vt}: {fmt_num(1000 * i, 3, 'f')} against {fmt_num(1000 * a, 3, 'f')} "
                        "mL/s" for vt, (i, a) in sorted(rates.items()))
            + "; see the calibration report), all else equal: equation 8 charges a0 at rest, "
            "and a bus that idles below it (a hybrid whose engine stops: study.md section 2) "
            "burns less while waiting at red (base waits longest; Eco-CACC's case 2 waits "
            "where green is far off for a short zone)."
            + (f" All approaches: {said}." if said else ""))


def _reoptimised_note(summary: list[dict]) -> str:
    """What re-optimising Eco-CACC for the idle rate at rest changes
    (``eco_cacc_eval_idle``, ``eco_cacc_idle_sensitivity``)."""
    every = sorted((r for r in summary if r["case"] == "all"
                    and r["saving_pct_idle_reoptimised"] is not None),
                   key=lambda r: (r["versus"], r["vehicle_type"]))
    said = "; ".join(f"against {r['versus']}, {r['vehicle_type']} "
                     f"{fmt_num(r['saving_pct_idle'], 2, 'f')} % → "
                     f"{fmt_num(r['saving_pct_idle_reoptimised'], 2, 'f')} %" for r in every)
    plans = "; ".join(f"{r['vehicle_type']}: {r['plans_changed']} of {r['approaches']} "
                      f"plans changed, {r['stopping_eco']} → {r['stopping_eco_reoptimised']} "
                      "stopping, mean time cost against base "
                      f"{fmt_num(r['mean_time_cost_s'], 2, 'f')} → "
                      f"{fmt_num(r['mean_time_cost_s_reoptimised'], 2, 'f')} s"
                      for r in every if r["versus"] == "base")
    return ("Saving % (idle at rest, re-optimised) also lets Eco-CACC plan with that idle "
            "rate (`eco_cacc_eval_idle`: equation 8 in motion, the idle rate for every step "
            "at rest), against the other strategy priced as in the previous column (its "
            "plans do not depend on the fuel model; the other columns describe the plans "
            "optimised for a0). Where waiting costs less than rolling slowly to the line, "
            "case 2 may choose to decelerate to a stop at the line (a = v0²/(2 d_up)) and "
            "wait for green; a re-optimised plan uses no more fuel than the held one priced "
            "the same way (up to the grid refinement around each model's best "
            "deceleration), and may stop more often and take longer"
            + (f" ({plans})" if plans else "") + "."
            + (f" All approaches: {said}." if said else ""))


def _grade_label(grade: float) -> str:
    return f"{grade:+g}" if grade else "0"


def _grade_section(con, p: dict) -> list[str]:
    """The grade sweep (``eco_cacc_grade_summary``, ``eco_cacc_eval_grade``): Eco-CACC on
    the simulator study's roads; nothing when the sweep has no grades."""
    sweep = p["grade_sweep"]
    if not sweep["grades"]:
        return []
    # every (type, grade, versus) of the sweep, those with no approach feasible for both too
    rows = _records(con, """
        WITH cells AS (
            SELECT DISTINCT vehicle_type, grade, versus
            FROM eco_cacc_eval_grade, (VALUES ('base'), ('glosa')) AS v(versus)
        )
        SELECT c.vehicle_type, c.grade, c.versus, coalesce(s.approaches, 0) AS approaches,
               s.fuel_ml_eco, s.fuel_ml_other, s.saving_pct, s.mean_time_cost_s,
               s.stopping_eco, s.stopping_other
        FROM cells AS c
        LEFT JOIN eco_cacc_grade_summary AS s
          ON s.vehicle_type = c.vehicle_type AND s.grade = c.grade AND s.versus = c.versus
         AND s."case" = 'all'
        ORDER BY c.vehicle_type, c.versus, c.grade""")
    # one exit for every row (grade_sweep_evaluation), or NULL on every row
    (exit_m,) = con.execute("SELECT any_value(d_down_m) FROM eco_cacc_eval_grade").fetchone()
    infeasible = _records(con, """SELECT vehicle_type, grade, strategy, reason, count(*) AS n
        FROM eco_cacc_eval_grade WHERE NOT feasible GROUP BY ALL ORDER BY ALL""")
    grid = len(sweep["speeds_kmh"]) * len(p["times_to_green_s"]) * len(sweep["d_up_m"])
    for r in rows:
        r["paired"] = f"{r['approaches']} of {grid}"
    zone = "none" if exit_m is None else f"{fmt_num(exit_m, 1, 'f')} m"
    how = ("the `grade_sweep.d_down_m` parameter" if sweep["d_down_m"] else
           "the longest, over the vehicle types, of the level-road rule (rest to the limit at "
           "throttle 0.3) and the base driver's distance from rest to the limit at throttle "
           "0.5 on each grade, so that a base bus stopped at the line on red regains the "
           "limit by the zone's end wherever that throttle can")
    grades = ", ".join(_grade_label(g) for g in sweep["grades"])
    out = ["## Eco-CACC on the simulator study's roads (grade sweep)", "",
           "The driving-simulator scenarios climb or descend 3 % and ask drivers to hold "
           "30 mph, logging from 200 m before each signal (study.md section 5). The same "
           f"three strategies on grades {grades} (`eco_cacc_eval_grade`, "
           "`eco_cacc_grade_summary`; the `[grade_sweep]` parameters): arrival speeds "
           f"{', '.join(fmt_num(v, 2, 'f').rstrip('0').rstrip('.') for v in sweep['speeds_kmh'])}"
           f" km/h, the times to green above, d_up {', '.join(f'{d:g}' for d in sweep['d_up_m'])}"
           f" m, limit {fmt_num(sweep['speed_limit_kmh'], 2, 'f')} km/h, and a zone exit "
           f"d_down of {zone}: {how}. Every type and grade covers this one zone, so the "
           "rows differ by the vehicle, the grade and which approaches are "
           "feasible; the saving depends on the zone's length (a shorter exit, such as the "
           "200 m the study logs after a signal, leaves plans that have not regained the "
           "limit, which are then infeasible). These are the calibrated bus models' "
           "predictions for the advisor's plans, not what the simulator's drivers did (see "
           "the study report).", ""]
    if any(r["approaches"] for r in rows):
        out += [md_table(rows, [("vehicle_type", "vehicle type"), ("grade", "grade"),
                                ("versus", "versus"), ("paired", "approaches"),
                                ("fuel_ml_eco", "Eco-CACC fuel (mL)"),
                                ("fuel_ml_other", "other (mL)"), ("saving_pct", "saving %"),
                                ("mean_time_cost_s", "mean time cost (s)"),
                                ("stopping_eco", "Eco-CACC stops"),
                                ("stopping_other", "other stops")],
                         {"vehicle_type": str, "versus": str, "paired": str,
                          "grade": _grade_label,
                          "fuel_ml_eco": lambda v: fmt_num(v, 1, "f"),
                          "fuel_ml_other": lambda v: fmt_num(v, 1, "f"),
                          "saving_pct": lambda v: fmt_num(v, 2, "f"),
                          "mean_time_cost_s": lambda v: fmt_num(v, 2, "f")}), "",
                "Approaches counts those feasible for both strategies, of the grid's "
                f"{grid} per grade; the per-case sums are in `eco_cacc_grade_summary`."]
    else:
        out += ["No approach of the sweep is feasible for Eco-CACC and another strategy "
                "(reasons below)."]
    if infeasible:
        out += ["", "Infeasible on the sweep's roads:", "",
                md_table(infeasible, [("vehicle_type", "vehicle type"), ("grade", "grade"),
                                      ("strategy", "strategy"), ("reason", "reason"),
                                      ("n", "approaches")],
                         {"vehicle_type": str, "strategy": str, "reason": str,
                          "grade": _grade_label})]
    return [*out, ""]


def build_markdown(con, section: dict, figures: dict) -> str:
    summary = _records(con, """
        SELECT s.*, u.ci_low, u.ci_high, u.n_resamples, i.saving_pct_idle, i.idle_lps, i.a0_lps,
               i.saving_pct_idle_reoptimised, i.plans_changed, i.stopping_eco_reoptimised,
               i.mean_time_cost_s_reoptimised
        FROM eco_cacc_summary AS s
        LEFT JOIN eco_cacc_saving_uncertainty AS u USING (vehicle_type, versus, "case")
        LEFT JOIN eco_cacc_idle_sensitivity AS i USING (vehicle_type, versus, "case")
        ORDER BY s.vehicle_type, s.versus, s."case" = 'all' DESC, s."case"
        """)
    with_ci = any(r["ci_low"] is not None for r in summary)
    with_idle = any(r["saving_pct_idle"] is not None for r in summary)
    with_reopt = any(r["saving_pct_idle_reoptimised"] is not None for r in summary)
    for r in summary:
        r["ci"] = ("—" if r["ci_low"] is None else
                   f"[{fmt_num(r['ci_low'], 2, 'f')}, {fmt_num(r['ci_high'], 2, 'f')}]")
    infeasible = _records(con, """SELECT vehicle_type, strategy, reason, count(*) AS n
        FROM eco_cacc_eval WHERE NOT feasible GROUP BY ALL ORDER BY ALL""")
    p = section["parameters"]
    at_bound = _records(con, """SELECT vehicle_type, count(*) AS n,
            count(*) FILTER (WHERE decel_mps2 >= ? - 1e-9) AS n_bound
        FROM eco_cacc_eval WHERE strategy = 'eco_cacc' AND "case" = '2' AND feasible
        GROUP BY ALL ORDER BY ALL""", [p["max_decel_mps2"]])
    out = ["# Eco-CACC speed advice for buses", "",
           *([SYNTHETIC_BANNER, ""] if section.get("synthetic_sample") else []),
           "Computed from the convex VT-CPFM models in the warehouse (`fuel_model`, scope "
           "vehicle_type) and the mean catalog parameters of each type.", "",
           "Strategies, every one over the same zone d_up + d_down (d_down: "
           + (f"{p['d_down_m']:g} m, the `d_down_m` parameter" if p["d_down_m"] else
              "the distance to reach the limit from rest at throttle 0.3") + "):",
           "- **eco_cacc**: case 1 cruises at u_c = min(d_up/t_r, u_f) reached at throttle "
           "0.6; case 2 decelerates at a, cruises to reach the line exactly at green, then "
           "accelerates at throttle f_p; (a, f_p) minimise the zone's fuel over a grid "
           f"(a ≤ {p['max_decel_mps2']:g} m/s², the `max_decel_mps2` parameter, f_p 0.4–0.8) "
           "refined around the best a.",
           "- **base**: holds speed, brakes at 1.5 m/s² to stop at the line on red, pulls "
           "away at throttle 0.5.",
           "- **glosa**: matches arrival to green at 1.5 m/s² deceleration, no fuel "
           "optimisation, throttle 0.5.", "",
           f"Grid: arrival speeds {', '.join(f'{v:g}' for v in p['speeds_kmh'])} km/h, "
           f"time to green {', '.join(f'{t:g}' for t in p['times_to_green_s'])} s, "
           f"d_up {', '.join(f'{d:g}' for d in p['d_up_m'])} m, limit "
           f"{p['speed_limit_kmh']:g} km/h, road grade {p['grade']:g}"
           + (" (level road: the `grade` parameter sets another)" if p["grade"] == 0 else "")
           + (f", d_down {p['d_down_m']:g} m" if p["d_down_m"] else "") + ".", "",
           "## Fuel saving of Eco-CACC and its travel-time cost", "",
           md_table(summary, [("vehicle_type", "vehicle type"), ("versus", "versus"),
                              ("case", "Eco-CACC case"), ("approaches", "approaches"),
                              ("fuel_ml_eco", "Eco-CACC fuel (mL)"),
                              ("fuel_ml_other", "other (mL)"), ("saving_pct", "saving %"),
                              *([("ci", "95 % interval (fuel model)")] if with_ci else []),
                              *([("saving_pct_idle", "saving % (idle at rest)")]
                                if with_idle else []),
                              *([("saving_pct_idle_reoptimised",
                                  "saving % (idle at rest, re-optimised)")]
                                if with_reopt else []),
                              ("mean_time_cost_s", "mean time cost (s)"),
                              ("stopping_eco", "Eco-CACC stops"),
                              ("stopping_other", "other stops")],
                    {"vehicle_type": str, "versus": str, "case": str,
                     "fuel_ml_eco": lambda v: fmt_num(v, 1, "f"),
                     "fuel_ml_other": lambda v: fmt_num(v, 1, "f"),
                     "saving_pct": lambda v: fmt_num(v, 2, "f"),
                     "mean_time_cost_s": lambda v: fmt_num(v, 2, "f"), "ci": str,
                     "saving_pct_idle": lambda v: fmt_num(v, 2, "f"),
                     "saving_pct_idle_reoptimised": lambda v: fmt_num(v, 2, "f")}), "",
           "A negative time cost means Eco-CACC covers the zone faster. The stop columns "
           "count approaches whose plan comes to a full stop." + _stop_note(summary), "",
           *([_bound_note(at_bound, p["max_decel_mps2"]), ""]
             if any(r["n_bound"] for r in at_bound) else []),
           *([_uncertainty_note(summary), ""] if with_ci else []),
           *([_idle_note(summary), ""] if with_idle else []),
           *([_reoptimised_note(summary), ""] if with_reopt else []),
           *(line for key, alt in (("profiles", "speed profiles"),
                                   ("heatmaps", "saving heatmaps"))
             for line in (f"![{alt}]({figures[key]})" if figures[key] else
                          f"No {alt}: no approach they draw is feasible (see below).", ""))]
    if infeasible:
        out += ["## Infeasible approaches", "",
                md_table(infeasible, [("vehicle_type", "vehicle type"), ("strategy", "strategy"),
                                      ("reason", "reason"), ("n", "approaches")],
                         {"vehicle_type": str, "strategy": str, "reason": str}), ""]
    out += _grade_section(con, p)
    out += [provenance_section(section),
            "Models used (the inputs above: sha256 of these texts): " + "; ".join(
                f"{k}: `{v}`" for k, v in section["models"].items()), ""]
    return "\n".join(out)


def write_eco_cacc_report(db_path: Path, reports_dir: Path, section: dict) -> None:
    con = connect(db_path, DuckDBSettings(threads=1, memory_limit="1GB"), read_only=True)
    try:
        fig_dir = reports_dir / "figures"
        figures = {"profiles": figure_profiles(con, fig_dir),
                   "heatmaps": figure_heatmaps(con, section["parameters"]["heatmap_d_up_m"],
                                               fig_dir)}
        figures = {k: str(v.relative_to(reports_dir)) if v else None
                   for k, v in figures.items()}
        text = build_markdown(con, section, figures)
    finally:
        con.close()
    write_report(text, reports_dir, "eco_cacc", "Eco-CACC for buses")
    update_manifest(reports_dir / "manifest.json", "eco-cacc", section)
