"""The calibration report: reads only the warehouse (read-only) and the job's manifest."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from pipeline.config import DuckDBSettings
from pipeline.fuel_model import IDLE_OPMODE, PUBLISHED_COEFFICIENTS, vt_cpfm_fuel_rate_lps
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
from pipeline.stats import apa_t, format_p_apa
from pipeline.warehouse import connect

COLORS = {"diesel": "#1f77b4", "hybrid": "#2ca02c"}
REJECT_FILE_ROWS = 20
"""Most files the report lists with their quarantined rows (the most first)."""


def _records(con, sql: str, params=None) -> list[dict]:
    cur = con.execute(sql, params or [])
    names = [c[0] for c in cur.description]
    return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]


def _example_trips(con) -> list[dict]:
    """The trip plotted per vehicle type (chosen by the calibrate job)."""
    return _records(con, """
        SELECT DISTINCT e.vehicle_type, e.bus_id, e.trip_id, s.split
        FROM calibration_example_trip AS e JOIN trip_split AS s USING (bus_id, trip_id)
        ORDER BY e.vehicle_type""")


def _trip_series(con, bus_id: str, trip_id: str):
    return con.execute("""
        SELECT t_s - min(t_s) OVER () AS t, speed_kmh, fuel_rate_lps,
               fuel_rate_aligned_lps AS y, predicted_lps AS yhat, power_kw, grade
        FROM calibration_example_trip
        WHERE bus_id = ? AND trip_id = ? ORDER BY t_s""", [bus_id, trip_id]).df()


def figure_time_series(con, trips, fig_dir: Path) -> Path:
    fig, axes = plt.subplots(2 * len(trips), 1, figsize=(10, 3.2 * len(trips)), sharex=False)
    axes = np.atleast_1d(axes)
    for i, trip in enumerate(trips):
        d = _trip_series(con, trip["bus_id"], trip["trip_id"])
        ax_v, ax_f = axes[2 * i], axes[2 * i + 1]
        ax_v.plot(d.t, d.speed_kmh, color="k", lw=0.7)
        ax_v.set_ylabel("speed (km/h)")
        ax_v.set_title(f"{trip['vehicle_type']} bus {trip['bus_id']}, trip {trip['trip_id']}")
        ax_f.plot(d.t, d.fuel_rate_lps * 1000, color=COLORS.get(trip["vehicle_type"], "C0"),
                  lw=0.7)
        ax_f.set_ylabel("fuel rate (mL/s)")
        ax_f.set_xlabel("time since trip start (s)")
    fig.tight_layout()
    return save_figure(fig, fig_dir / "trip_time_series.png")


def figure_validation_trip(con, trips, fig_dir: Path) -> Path:
    fig, axes = plt.subplots(len(trips), 1, figsize=(10, 3 * len(trips)))
    axes = np.atleast_1d(axes)
    for ax, trip in zip(axes, trips, strict=True):
        d = _trip_series(con, trip["bus_id"], trip["trip_id"])
        window = d[(d.t >= 300) & (d.t < 900)]
        ax.plot(window.t, window.y * 1000, color="k", lw=0.8, label="measured (lag-aligned)")
        ax.plot(window.t, window.yhat * 1000, color=COLORS.get(trip["vehicle_type"], "C0"),
                lw=0.8, label="convex VT-CPFM")
        ax.set_ylabel("fuel rate (mL/s)")
        ax.set_title(f"{trip['split']} trip {trip['trip_id']} ({trip['vehicle_type']}), "
                     "10 minutes")
        ax.legend(loc="upper right")
    axes[-1].set_xlabel("time since trip start (s)")
    fig.tight_layout()
    return save_figure(fig, fig_dir / "validation_trip.png")


def _validation_sample(con, vehicle_type: str):
    # a deterministic thinning of the validation samples, chosen by the calibrate job
    return con.execute("""
        SELECT power_kw, fuel_rate_aligned_lps AS y, predicted_lps AS yhat
        FROM calibration_figure_sample WHERE vehicle_type = ?
        ORDER BY bus_id, trip_id, t_s""", [vehicle_type]).df()


def figure_scatter(con, types, fig_dir: Path) -> Path:
    fig, axes = plt.subplots(1, len(types), figsize=(5 * len(types), 4.5), squeeze=False)
    for ax, vt in zip(axes[0], types, strict=True):
        d = _validation_sample(con, vt)
        ax.scatter(d.yhat * 1000, d.y * 1000, s=3, alpha=0.3, color=COLORS.get(vt, "C0"))
        top = float(max(d.y.max(), d.yhat.max()) * 1000) if len(d) else 1.0
        ax.plot([0, top], [0, top], color="k", lw=1, label="1:1")
        ax.set_xlabel("estimated fuel rate, convex model (mL/s)")
        ax.set_ylabel("measured fuel rate (mL/s)")
        ax.set_title(f"{vt}: validation trips")
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, fig_dir / "measured_vs_estimated.png")


def figure_fuel_vs_power(con, types, fig_dir: Path) -> Path:
    fig, axes = plt.subplots(1, len(types), figsize=(5 * len(types), 4.5), squeeze=False)
    models = {(r["scope_id"], r["model"]): r for r in _records(
        con, "SELECT * FROM fuel_model WHERE scope = 'vehicle_type'")}
    for ax, vt in zip(axes[0], types, strict=True):
        bins = con.execute("""
            SELECT power_bin_kw AS p, fuel_mean_lps AS y, n FROM calibration_figure_bins
            WHERE vehicle_type = ? AND split = 'calibration' AND n >= 20
            ORDER BY 1""", [vt]).df()
        d = _validation_sample(con, vt)
        ax.scatter(d.power_kw, d.y * 1000, s=2, alpha=0.15, color="grey", label="validation samples")
        ax.plot(bins.p, bins.y * 1000, "o", ms=3, color="k", label="calibration bin means")
        p = np.linspace(min(-20.0, float(bins.p.min()) if len(bins) else -20.0),
                        float(bins.p.max()) if len(bins) else 200.0, 200)
        for name, style in (("convex", "-"), ("unconstrained", "--")):
            m = models.get((vt, name))
            if m:
                ax.plot(p, vt_cpfm_fuel_rate_lps(p, m["a0"], m["a1"], m["a2"]) * 1000, style,
                        color=COLORS.get(vt, "C0"), lw=1.5,
                        label=f"{name} (a2 = {m['a2']:.2e})")
        if vt in PUBLISHED_COEFFICIENTS:
            a = PUBLISHED_COEFFICIENTS[vt]
            ax.plot(p, vt_cpfm_fuel_rate_lps(p, *a) * 1000, ":", color="r", lw=1.2,
                    label="published")
        ax.set_xlabel("engine power P (kW)")
        ax.set_ylabel("fuel rate (mL/s)")
        ax.set_title(vt)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "fuel_vs_power.png")


def figure_sweep(sweep_rows, types, fig_dir: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for vt in types:
        rows = [r for r in sweep_rows if r["scope_id"] == vt]
        a2 = [r["a2"] for r in rows]
        ax.plot(a2, [r["calibration_rmse_mls"] for r in rows], "o--", color=COLORS.get(vt),
                label=f"{vt} calibration", alpha=0.6)
        ax.plot(a2, [r["rmse_mls"] for r in rows], "o-", color=COLORS.get(vt),
                label=f"{vt} validation")
        for r in rows:
            if r["chosen"]:
                ax.plot([r["a2"]], [r["rmse_mls"]], "*", ms=14, color=COLORS.get(vt),
                        markeredgecolor="k")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("a2 (L/s/kW², fixed)")
    ax.set_ylabel("RMSE (mL/s)")
    ax.set_title("Convexity vs accuracy (star = chosen)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, fig_dir / "a2_sweep.png")


def figure_residuals(con, types, fig_dir: Path) -> Path:
    fig, axes = plt.subplots(1, len(types), figsize=(5 * len(types), 4), squeeze=False)
    for ax, vt in zip(axes[0], types, strict=True):
        d = _validation_sample(con, vt)
        ax.scatter(d.power_kw, (d.y - d.yhat) * 1000, s=2, alpha=0.2, color=COLORS.get(vt, "C0"))
        binned = con.execute("""
            SELECT power_bin_kw AS p, residual_mean_lps AS r FROM calibration_figure_bins
            WHERE vehicle_type = ? AND split = 'validation' AND n >= 20
            ORDER BY 1""", [vt]).df()
        ax.plot(binned.p, binned.r * 1000, "k-o", ms=3, label="bin mean")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xlabel("engine power P (kW)")
        ax.set_ylabel("measured - convex estimate (mL/s)")
        ax.set_title(f"{vt}: validation residuals")
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, fig_dir / "residuals.png")


def figure_fuel_economy(con, types, fig_dir: Path) -> Path | None:
    """Each trip's fuel economy against its stops per km (``trip_operations``), per type."""
    d = con.execute("""SELECT vehicle_type, stops_per_km, l_per_100km FROM trip_operations
        WHERE l_per_100km IS NOT NULL ORDER BY bus_id, trip_id""").df()
    if d.empty:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for vt in types:
        mine = d[d.vehicle_type == vt]
        if len(mine):
            ax.scatter(mine.stops_per_km, mine.l_per_100km, s=8, alpha=0.6,
                       color=COLORS.get(vt, "C0"), label=vt)
    ax.set_xlabel("stops per km (entering idle, below 1 mph)")
    ax.set_ylabel("fuel economy (L/100 km, as logged)")
    ax.set_title("Trips: fuel economy against stops")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, fig_dir / "fuel_economy_stops.png")


def _pct(v) -> str:
    return fmt_num(v, 2, "f")


def _trip_spread_section(con) -> list[str]:
    """Markdown: how the convex vehicle-type models' validation errors vary across trips
    (the pooled figures above rest on a few held-back trips)."""
    spread = _records(con, """
        SELECT scope_id, count(*) AS trips,
               min(rmse_mls) AS rmse_min, median(rmse_mls) AS rmse_median,
               max(rmse_mls) AS rmse_max, min(fuel_error_pct) AS err_min,
               max(fuel_error_pct) AS err_max
        FROM fuel_model_trip_metrics
        WHERE scope = 'vehicle_type' AND model = 'convex' AND split = 'validation'
        GROUP BY scope_id ORDER BY scope_id""")
    if not spread:
        return []
    return ["Across validation trips (convex vehicle-type models; every trip and model in "
            "`fuel_model_trip_metrics`):", "",
            md_table(spread, [("scope_id", "vehicle type"), ("trips", "trips"),
                              ("rmse_min", "RMSE min"), ("rmse_median", "median"),
                              ("rmse_max", "max (mL/s)"), ("err_min", "trip fuel error % min"),
                              ("err_max", "max")],
                     {"scope_id": str, "rmse_min": lambda v: fmt_num(v, 3, "f"),
                      "rmse_median": lambda v: fmt_num(v, 3, "f"),
                      "rmse_max": lambda v: fmt_num(v, 3, "f"),
                      "err_min": lambda v: fmt_num(v, 2, "f"),
                      "err_max": lambda v: fmt_num(v, 2, "f")}), "",
            *_comparison_section(con)]


OPERATIONS_BUS_ROWS = 40
"""Up to this many buses the report lists every bus's operations; more, only the types."""


def _operations_section(con, figure: str | None = None) -> list[str]:
    """Markdown: what the fleet did as logged (``trip_operations``): distance, time, fuel,
    fuel economy, idling and stops per vehicle type and bus, and the trips' fuel economy
    against their stops (``figure``)."""
    if not _has_rows(con, "trip_operations"):
        return []
    def total(column: str) -> str:
        # in trip order (an ordered aggregate): the bits do not depend on thread order
        return f"sum({column} ORDER BY bus_id, trip_id)"

    km, hours, fuel = total("distance_km"), total("time_s") + " / 3600", total("fuel_l")
    sums = (f"count(*) AS trips, {km} AS km, {hours} AS hours, {fuel} AS fuel_l, "
            f"100 * {fuel} / nullif({km}, 0) AS l_100km, "
            f"({km} / 1.609344) / nullif({fuel} / 3.785411784, 0) AS mpg, "
            f"{fuel} / nullif({hours}, 0) AS l_h, "
            f"{km} / nullif({hours}, 0) AS kmh, "
            f"100 * {total('idle_s')} / nullif({total('time_s')}, 0) AS idle_pct, "
            f"100 * {total('idle_fuel_l')} / nullif({fuel}, 0) AS idle_fuel_pct, "
            f"sum(stops) / nullif({km}, 0) AS stops_km, "
            "min(l_per_100km) AS trip_min, median(l_per_100km) AS trip_median, "
            "max(l_per_100km) AS trip_max")
    by_type = _records(con, f"SELECT vehicle_type, {sums} FROM trip_operations "
                            "GROUP BY vehicle_type ORDER BY 1")
    by_bus = _records(con, f"SELECT bus_id, vehicle_type, {sums} FROM trip_operations "
                           "GROUP BY ALL ORDER BY 1")
    f1, f2 = (lambda v: fmt_num(v, 1, "f")), (lambda v: fmt_num(v, 2, "f"))
    cols = [("trips", "trips"), ("km", "km"), ("hours", "hours"), ("fuel_l", "fuel (L)"),
            ("l_100km", "L/100 km"), ("mpg", "mpg (US)"),
            ("trip_range", "trips' L/100 km min–median–max"),
            ("l_h", "L/h"), ("kmh", "mean km/h"), ("stops_km", "stops/km"),
            ("idle_pct", "idle time %"), ("idle_fuel_pct", "idle fuel %")]
    fmts = {"vehicle_type": str, "bus_id": str, "trip_range": str, "km": f1, "hours": f1,
            "fuel_l": f1, "l_100km": f1, "mpg": f2, "l_h": f2, "kmh": f1, "stops_km": f2,
            "idle_pct": f1,
            "idle_fuel_pct": f1}
    for r in (*by_type, *by_bus):
        r["trip_range"] = ("—" if r["trip_min"] is None else
                           f"{f1(r['trip_min'])}–{f1(r['trip_median'])}–{f1(r['trip_max'])}")
    out = ["## Fleet operations as logged", "",
           "From the logs, no fuel model: every clean sample, calibration and validation "
           "trips alike, with the fuel rate as logged (`trip_operations`, one row per "
           "trip). Time and fuel count each sample for the time to the next sample of its "
           "segment, so gaps between segments (logging dropouts longer than `gap_s`) count "
           "nothing and the totals are of the logged time (ratios such as L/100 km feel "
           "that much less); distance is the trapezoid of the logged speed (not an "
           "odometer). Idle is operating mode 1, below 1 mph and not braking: standing at "
           "signals, stops and layovers within trips alike, a hybrid's engine-off time at "
           "rest included; a stop is a sample entering it from another mode within a "
           "segment.", "",
           md_table(by_type, [("vehicle_type", "vehicle type"), *cols], fmts), ""]
    if len(by_bus) <= OPERATIONS_BUS_ROWS:
        out += [md_table(by_bus, [("bus_id", "bus"), ("vehicle_type", "type"), *cols], fmts),
                ""]
    else:
        out += [f"Per bus ({len(by_bus):,} buses) and per trip: `trip_operations`.", ""]
    if figure:
        out += [f"![trips' fuel economy against their stops per km]({figure})", ""]
    return out


IDLE_GAP = 0.10
"""An a0 this much above the measured idle rate (relative) is called out."""


def _idle_section(con) -> list[str]:
    """Markdown: each vehicle type's measured idle fuel rate beside its convex a0, which
    equation 8 predicts for every sample with P <= 0, a bus at rest included."""
    rows = _records(con, """
        SELECT o.scope_id, o.n_calibration, o.fuel_rate_lps * 1000 AS idle_mls,
               m.a0 * 1000 AS a0_mls, 100 * (m.a0 - o.fuel_rate_lps) / o.fuel_rate_lps AS gap
        FROM fuel_model_opmode AS o
        JOIN fuel_model AS m ON m.scope = o.scope AND m.scope_id = o.scope_id
                            AND m.model = 'convex'
        WHERE o.scope = 'vehicle_type' AND o.opmode = ? AND o.fuel_rate_lps > 0
        ORDER BY o.scope_id""", [IDLE_OPMODE])
    if not rows:
        return []
    high = [r["scope_id"] for r in rows if r["gap"] > 100 * IDLE_GAP]
    out = ["At rest, equation 8 predicts a0, as for every sample with P ≤ 0. The calibration "
           "trips' own idle samples (operating mode 1: below 1 mph, not braking; "
           "`fuel_model_opmode`) against the convex a0:", "",
           md_table(rows, [("scope_id", "vehicle type"), ("n_calibration", "idle samples"),
                           ("idle_mls", "measured idle (mL/s)"), ("a0_mls", "convex a0 (mL/s)"),
                           ("gap", "a0 above idle %")],
                    {"scope_id": str, "idle_mls": lambda v: fmt_num(v, 3, "f"),
                     "a0_mls": lambda v: fmt_num(v, 3, "f"),
                     "gap": lambda v: fmt_num(v, 1, "f")}), ""]
    if high:
        out += [f"For {_and_list(high)} the convex a0 is more than {100 * IDLE_GAP:.0f} % above "
                "the measured idle rate: a least-squares a0 also carries the low-power samples "
                "in motion, and a bus whose engine stops at rest (a hybrid: study.md section 2) "
                "idles below it. The eco-cacc job charges a0 for every second a plan stands "
                "still, and the base driver waits at red longest, so for these types part of "
                "Eco-CACC's saving against base comes from this gap, not from the driving.", ""]
    return out


def _comparison_section(con) -> list[str]:
    """Markdown: the convex vehicle-type models against the others on the same validation
    trips (paired t-test over the trips of their MSE differences)."""
    rows = _records(con, """
        SELECT * FROM fuel_model_comparison WHERE scope = 'vehicle_type'
        ORDER BY scope_id, versus""")
    trips = {r["scope_id"]: r["n"] for r in _records(con, """
        SELECT scope_id, count(*) AS n FROM fuel_model_trip_metrics
        WHERE scope = 'vehicle_type' AND model = 'convex' AND split = 'validation'
        GROUP BY 1 ORDER BY 1""")}
    out = []
    missing = sorted(set(trips) - {r["scope_id"] for r in rows})
    if missing:
        out += ["Too few validation trips to compare the models (two needed): "
                + ", ".join(f"{t} ({trips[t]})" for t in missing) + ".", ""]
    if not rows:
        return out
    for r in rows:
        r["test"] = apa_t(r["t"], r["df"], r["p"]) if r["p"] is not None else r["note"]
        r["interval"] = ("—" if r["ci_low"] is None else
                         f"[{fmt_num(r['ci_low'], 3, 'f')}, {fmt_num(r['ci_high'], 3, 'f')}]")
    f3 = lambda v: fmt_num(v, 3, "f")  # noqa: E731
    out += ["Is the convex model less accurate? Each type's convex model against its other "
            "models on the same validation trips (`fuel_model_comparison`, per bus too): per "
            "trip, the difference in mean squared error, convex minus the other (> 0: convex "
            "is the less accurate), and a paired t-test over the trips, so each trip is one "
            "observation whatever its length; p Holm-adjusted over a type's comparisons.", "",
            md_table(rows, [("scope_id", "vehicle type"), ("versus", "versus"),
                            ("rmse_mls", "RMSE convex (mL/s)"),
                            ("rmse_versus_mls", "RMSE other (mL/s)"),
                            ("mse_difference", "mean ΔMSE (mL/s)²"),
                            ("interval", "95 % interval"), ("test", "test"),
                            ("p_holm", "p (Holm)"), ("cohens_dz", "d_z")],
                     {"scope_id": str, "versus": str,
                      "rmse_mls": lambda v: fmt_num(v, 4, "f"),
                      "rmse_versus_mls": lambda v: fmt_num(v, 4, "f"), "mse_difference": f3,
                      "interval": str, "test": str, "cohens_dz": lambda v: fmt_num(v, 2, "f"),
                      "p_holm": lambda v: "—" if v is None else
                      format_p_apa(v).removeprefix("p ").removeprefix("= ")}),
            ""]
    def worse_label(r) -> str:
        # the test is on the mean per-trip difference; the pooled RMSE weights trips by
        # length and can point the other way
        gap = 100 * (r["rmse_mls"] / r["rmse_versus_mls"] - 1)
        return (f"{r['scope_id']} against {r['versus']} ("
                + (f"RMSE {fmt_num(gap, 1, 'f')} % higher" if gap > 0 else
                   f"mean ΔMSE {fmt_num(r['mse_difference'], 3, 'f')} (mL/s)², though the "
                   "pooled RMSE is not higher") + ")")

    worse = [worse_label(r) for r in rows
             if r["p_holm"] is not None and r["ci_low"] > 0 and r["p_holm"] < 0.05]
    out += [("The convex model is less accurate, beyond the trip-to-trip variation and after "
             "Holm: " + "; ".join(worse) + "." if worse else
             "No comparison shows the convex model less accurate beyond the trip-to-trip "
             "variation after Holm.")
            + " A comparison that is not significant is not evidence of equal accuracy."]
    fewest = min(r["n_trips"] for r in rows)
    if fewest < 10:
        out[-1] += (f" With {_plural(fewest, 'validation trip')} a type's test rests on "
                    f"{_plural(fewest - 1, 'degree')} of freedom and on the per-trip "
                    "differences being roughly normal: "
                    "hold back more trips to tell the models apart.")
    return out + [""]


FEW_CLUSTERS = 20
"""Below this many trips, cluster-robust errors are known to run small (Cameron and Miller
2015, J. Human Resources 50(2), section VI: 'few' is somewhere below 20 to 50)."""


def _has_rows(con, table: str) -> bool:
    return con.execute(f"SELECT count(*) > 0 FROM {table}").fetchone()[0]


def _plural(n: int, word: str) -> str:
    """'1 trip', '4 trips'."""
    return f"{n} {word}" + ("" if n == 1 else "s")


def _and_list(items) -> str:
    """'a', 'a and b', 'a, b and c'."""
    items = list(items)
    return " and ".join(items) if len(items) < 3 else ", ".join(items[:-1]) + " and " + items[-1]


def _span(values) -> str:
    """'4' or '4–8': the range of some counts."""
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}–{hi}"


def _coefficient_se_section(con) -> list[str]:
    """Markdown: standard errors and intervals of the vehicle-type coefficients, ordinary
    and trip-clustered, beside the published values; the per-bus spread in one line."""
    rows = _records(con, """
        SELECT * FROM fuel_model_coefficient_se
        ORDER BY scope DESC, scope_id, model, coefficient""")
    if not rows:
        return []
    chosen_a2 = {r["scope_id"]: r["estimate"] for r in rows
                 if r["scope"] == "vehicle_type" and r["model"] == "convex"
                 and r["coefficient"] == "a2"}
    shown = []
    for r in rows:
        if r["scope"] != "vehicle_type" or r["status"] == "fixed":
            continue
        pub = PUBLISHED_COEFFICIENTS.get(r["scope_id"])
        comparable = (pub is not None and r["model"] == "convex"
                      and chosen_a2.get(r["scope_id"]) == pub[2])
        value = pub[("a0", "a1", "a2").index(r["coefficient"])] if comparable else None
        inside = (None if value is None or r["ci_low"] is None
                  else r["ci_low"] <= value <= r["ci_high"])
        if r["status"] == "at_bound":
            r = {**r, "se_iid": "at bound 0", "se_trip": "at bound 0", "se_trip_cr2": "—"}
        shown.append({**r,
                      "ci": ("—" if r["ci_low"] is None else
                             f"[{fmt_num(r['ci_low'], 4, 'e')}, {fmt_num(r['ci_high'], 4, 'e')}]"),
                      "published": value, "inside": inside})
    e4 = lambda v: fmt_num(v, 4, "e")  # noqa: E731
    e3 = lambda v: fmt_num(v, 3, "e")  # noqa: E731
    by_bus = any(r["se_bus"] is not None for r in shown)
    columns = [("scope_id", "vehicle type"), ("model", "model"), ("coefficient", "coef."),
               ("estimate", "estimate"), ("se_iid", "SE iid"), ("se_trip", "SE CR1"),
               ("se_trip_cr2", "SE CR2"), ("df_bm", "df"),
               ("ci", "95 % interval"), ("n_trips", "trips"), ("published", "published"),
               ("inside", "published inside")]
    out = ["### Coefficient uncertainty", "",
           "Standard errors of the estimated coefficients (`fuel_model_coefficient_se`, every "
           "bus too). The ordinary least-squares error (iid) treats every 1 Hz sample as "
           "independent, and samples a second apart in one trip are not. The trip-clustered "
           "errors (calibration trips as clusters) allow any correlation within a trip: CR1, "
           "the Liang-Zeger sandwich as Stata and statsmodels compute it, and CR2, its "
           "bias-reduced form (Bell & McCaffrey 2002), with Bell-McCaffrey degrees of freedom "
           "(df, usually below trips − 1, lower for trips unequal in length or leverage). "
           "The 95 % "
           "interval is the estimate ± t(df) times the CR2 error, which keeps near its level "
           "with few trips where CR1 on trips − 1 df runs narrow (Imbens & Kolesár 2016; "
           "Pustejovsky & Tipton 2018). The linear "
           "model's a2 is 0 by definition. The convex model's a2 is chosen by the sweep from "
           "the same calibration trips, and its a0 and a1 errors are conditional on that "
           "choice: they leave out the uncertainty of the choice itself"
           + ((" (see its stability, and intervals that count it, under the sweep below)."
               if _convex_bootstrap_rows(con) else
               " (see its stability under the sweep below).")
              if _has_rows(con, "fuel_model_a2_bootstrap") else "."), "",
           md_table(shown, columns,
                    {"scope_id": str, "model": str, "coefficient": str, "estimate": e4,
                     "se_iid": e3, "se_trip": e3, "se_trip_cr2": e3,
                     "df_bm": lambda v: fmt_num(v, 1, "f"), "ci": str, "n_trips": str,
                     "published": e3}), ""]
    buses = [r["n_buses"] for r in rows if r["scope"] == "vehicle_type"]
    if by_bus:
        out += _bus_clustered_part([r for r in shown if r["se_bus"] is not None])
    elif buses:
        out += ["With a type's buses as the clusters instead (how much the pooled "
                "coefficients would move with other buses, not only other trips), an error "
                f"needs more buses than coefficients; these types have {_span(buses)} buses "
                "each.", ""]
    ratios = [r["se_trip"] / r["se_iid"] for r in rows
              if r["se_trip"] is not None and r["se_iid"]]
    if ratios:
        out += [f"Over every scope (buses too), model and coefficient, the CR1 error is "
                f"{min(ratios):.2f}–{max(ratios):.2f} times the ordinary one, larger "
                f"for {sum(x > 1 for x in ratios)} of {len(ratios)} coefficients.", ""]
    concave = [r["scope_id"] for r in rows
               if r["scope"] == "vehicle_type" and r["model"] == "unconstrained"
               and r["coefficient"] == "a2" and r["ci_high"] is not None and r["ci_high"] < 0]
    if concave:
        out += ["The unconstrained a2 is negative with its 95 % interval below 0 ("
                + ", ".join(concave) + "): as in the study (section 2), the best-fitting model "
                "is concave, and the convex model's a2 > 0 is a physical constraint, not what "
                "these data estimate.", ""]
    type_trips = [r["n_trips"] for r in rows if r["scope"] == "vehicle_type"]
    bus_trips = [r["n_trips"] for r in rows if r["scope"] == "bus"]
    trips = type_trips + bus_trips
    if min(trips) < FEW_CLUSTERS:
        counts = [f"vehicle types {_span(type_trips)}"] if type_trips else []
        counts += [f"buses {_span(bus_trips)}"] if bus_trips else []
        out += [f"Calibration trips per scope: {', '.join(counts)}. With fewer than "
                f"about {FEW_CLUSTERS} clusters, CR1 errors tend to be too small (Cameron & "
                "Miller 2015); CR2 with its degrees of freedom is built to correct that "
                "(Imbens & Kolesár 2016), and more trips, not more seconds per trip, narrow "
                "the intervals.", ""]
    missing = [r for r in rows if r["status"] == "estimated" and r["ci_low"] is None]
    if missing:
        where = sorted({f"{r['scope']} {r['scope_id']}" for r in missing})
        out += [f"{len(missing)} estimated coefficients have no trip-clustered interval (too "
                "few trips or samples, or a trip of leverage 1; `note` says which): "
                + ", ".join(where[:20])
                + (f" and {len(where) - 20} more" if len(where) > 20 else "") + ".", ""]
    bound = sorted({f"{r['scope']} {r['scope_id']} {r['model']}" for r in rows
                    if r["status"] == "at_bound"})
    if bound:
        out += [f"{_plural(len(bound), 'fit')} with a0 or a1 at its bound 0, where "
                "least-squares errors "
                "do not apply: " + ", ".join(bound[:20])
                + (f" and {len(bound) - 20} more" if len(bound) > 20 else "") + ".", ""]
    return out


def _bus_clustered_part(rows: list[dict]) -> list[str]:
    """Markdown: the vehicle-type coefficients' errors and intervals with the buses as
    clusters (``rows``: those with a bus-clustered error)."""
    e3 = lambda v: fmt_num(v, 3, "e")  # noqa: E731
    shown = [{**r, "ci_bus": ("—" if r["ci_bus_low"] is None else
                              f"[{fmt_num(r['ci_bus_low'], 4, 'e')}, "
                              f"{fmt_num(r['ci_bus_high'], 4, 'e')}]")} for r in rows]
    buses = [r["n_buses"] for r in rows]
    out = ["With a type's buses as the clusters instead of its trips: how much the pooled "
           "coefficients would move with other buses of the type, not only with other trips "
           "of these buses. The trip-clustered interval above holds the logged buses fixed; "
           "this one counts the variation between them, so it is the one to read when a "
           "type's model is to serve buses that were not logged (an interval for the type's "
           "coefficients, not for one bus's own). It is the estimate ± t(df) "
           "times the CR2 error with the buses as clusters, with Bell-McCaffrey degrees of "
           "freedom (usually below buses − 1).", "",
           md_table(shown, [("scope_id", "vehicle type"), ("model", "model"),
                            ("coefficient", "coef."), ("estimate", "estimate"),
                            ("se_bus", "SE CR1 by bus"), ("se_bus_cr2", "SE CR2 by bus"),
                            ("df_bm_bus", "df"), ("ci_bus", "95 % interval by bus"),
                            ("n_buses", "buses")],
                    {"scope_id": str, "model": str, "coefficient": str,
                     "estimate": lambda v: fmt_num(v, 4, "e"), "se_bus": e3,
                     "se_bus_cr2": e3, "df_bm_bus": lambda v: fmt_num(v, 1, "f"),
                     "ci_bus": str, "n_buses": str}), ""]
    if min(buses) < FEW_CLUSTERS:
        out += [f"These types have {_span(buses)} buses each. With fewer than about "
                f"{FEW_CLUSTERS} clusters the CR1 error runs small (Cameron & Miller 2015); "
                "CR2 with its degrees of freedom is built to correct that (Imbens & Kolesár "
                "2016), and only more buses narrow this interval.", ""]
    if any(r["ci_bus_low"] is None for r in rows):
        out += ["A coefficient with no interval by bus has a bus of leverage 1 (one bus "
                "alone fixes it) or no Bell-McCaffrey degrees of freedom.", ""]
    return out


STABLE_CHOICE = 0.95
"""A choice made in fewer resamples than this share is called unstable."""
MIN_RESAMPLED_TRIPS = 5
"""Below this many trips, resamples are too few and too alike to judge a choice's
stability (2 trips give 3 distinct resamples)."""


def _a2_bootstrap_section(con) -> list[str]:
    """Markdown: how often the rule chose each a2 on resamples of each type's trips."""
    rows = _records(con, "SELECT * FROM fuel_model_a2_bootstrap ORDER BY scope_id, "
                         "n_chosen DESC, source, a2_min")
    if not rows:
        return []

    def label(r) -> str:
        if r["source"] == "grid":
            return f"a2 = {fmt_num(r['a2_min'], 4, 'g')}"
        if r["source"] == "least_squares":
            return (f"its own least-squares a2 ({fmt_num(r['a2_min'], 2, 'e')}–"
                    f"{fmt_num(r['a2_max'], 2, 'e')})")
        return "no fit"

    parts, unstable, few = [], [], []
    for vt in sorted({r["scope_id"] for r in rows}):
        mine = [r for r in rows if r["scope_id"] == vt]
        if mine[0]["n_trips"] < MIN_RESAMPLED_TRIPS:
            few.append(f"{vt} ({_plural(mine[0]['n_trips'], 'calibration trip')})")
            continue
        parts.append(f"{vt} ({_plural(mine[0]['n_trips'], 'trip')}): " + ", ".join(
            f"{label(r)} in {100 * r['share']:.1f} %" + (" (the fit's choice)"
                                                          if r["fit_choice"] else "")
            for r in mine))
        own = sum(r["share"] for r in mine if r["fit_choice"])
        if own < STABLE_CHOICE:
            unstable.append(f"{vt} ({100 * own:.1f} %)")
    n = rows[0]["n_replicates"]
    if not parts:
        return [f"Stability of the choice: too few calibration trips to judge it by resampling "
                f"(fewer than {MIN_RESAMPLED_TRIPS}): " + ", ".join(few) + ".", ""]
    out = [f"Stability of the choice: the rule rerun on {n} resamples of each type's calibration "
           "trips (drawn with replacement, whole trips; `fuel_model_a2_bootstrap`) chose "
           + "; ".join(parts) + "."]
    if few:
        out[-1] += (f" Too few calibration trips to judge it by resampling (fewer than "
                    f"{MIN_RESAMPLED_TRIPS}): " + ", ".join(few) + ".")
    if unstable:
        out[-1] += (" The fit's choice is not stable for " + ", ".join(unstable) + ": another "
                    "set of trips could well have given another a2, so read the convex "
                    "coefficients with the sweep's neighbouring rows.")
    elif n >= 30 and all(r["share"] == 1.0 for r in rows if r["fit_choice"]):
        out[-1] += (f" With {n} resamples, a share of 100 % means at least "
                    f"{100 * (1 - 3 / n):.1f} % at 95 % confidence (rule of three).")
    return out + [""]


CAMERON_GELBACH_MILLER = ("Cameron, Gelbach & Miller 2008, Review of Economics and "
                          "Statistics 90(3), 414-427")
"""With few clusters the pairs cluster bootstrap's standard errors and percentile intervals
run small; their remedy is the wild cluster bootstrap-t."""


def _convex_bootstrap_rows(con) -> list[dict]:
    """``fuel_model_convex_bootstrap`` rows of the types with enough trips to resample
    (:data:`MIN_RESAMPLED_TRIPS`), each with its conditional CR2 error and interval."""
    if not _has_rows(con, "fuel_model_convex_bootstrap"):
        return []
    return _records(con, """
        SELECT b.*, s.se_trip_cr2, s.ci_low AS cr2_low, s.ci_high AS cr2_high
        FROM fuel_model_convex_bootstrap AS b
        LEFT JOIN fuel_model_coefficient_se AS s
          ON s.scope = b.scope AND s.scope_id = b.scope_id AND s.model = b.model
         AND s.coefficient = b.coefficient
        WHERE b.n_trips >= ? ORDER BY b.scope_id, b.coefficient""", [MIN_RESAMPLED_TRIPS])


def _convex_bootstrap_section(con) -> list[str]:
    """Markdown: the convex coefficients' trip-bootstrap errors and percentile intervals,
    the a2 choice included, beside the conditional CR2 ones."""
    rows = _convex_bootstrap_rows(con)
    if not rows:
        return []
    level = f"{rows[0]['confidence'] * 100:g} %"
    lo_q, hi_q = (f"{(1 - rows[0]['confidence']) * 50:g} %",
                  f"{(1 + rows[0]['confidence']) * 50:g} %")

    def interval(low, high) -> str:
        return ("—" if low is None else
                f"[{fmt_num(low, 4, 'e')}, {fmt_num(high, 4, 'e')}]")

    def percentile(r) -> str:
        if r["same_in_every"]:
            return f"— ({fmt_num(r['boot_mean'], 4, 'g')} in every fitted resample)"
        return interval(r["ci_low"], r["ci_high"])

    shown = [{**r, "conditional": interval(r["cr2_low"], r["cr2_high"]),
              "percentile": percentile(r)} for r in rows]
    n = rows[0]["n_replicates"]
    e3 = lambda v: fmt_num(v, 3, "e")  # noqa: E731
    out = [f"Intervals that count the a2 choice (`fuel_model_convex_bootstrap`): the whole "
           f"convex fit, the choice of a2 included, rerun on the same {n} resamples of "
           "each type's calibration trips. The bootstrap standard error is the fitted "
           f"resamples' standard deviation, the interval their {lo_q} and {hi_q} "
           "quantiles; beside them, the trip-clustered CR2 error and interval, which hold a2 "
           "at the fit's own choice.", "",
           md_table(shown, [("scope_id", "vehicle type"), ("coefficient", "coef."),
                            ("estimate", "estimate"), ("se_trip_cr2", "SE CR2 (a2 fixed)"),
                            ("conditional", f"{level} interval (a2 fixed)"),
                            ("boot_se", "SE bootstrap"),
                            ("percentile", f"{level} percentile interval"),
                            ("n_fitted", "resamples fitted")],
                    {"scope_id": str, "coefficient": str,
                     "estimate": lambda v: fmt_num(v, 4, "e"), "se_trip_cr2": e3,
                     "conditional": str, "boot_se": e3, "percentile": str,
                     "n_fitted": str}), ""]
    a2 = {r["scope_id"]: r for r in rows if r["coefficient"] == "a2"}
    fixed = sorted(vt for vt, r in a2.items() if r["same_in_every"])
    other = [vt for vt in fixed if a2[vt]["boot_mean"] != a2[vt]["estimate"]]
    varies = sorted(vt for vt, r in a2.items() if r["same_in_every"] is False)
    g = _span([r["n_trips"] for r in a2.values()])
    shrink = min(r["n_trips"] for r in a2.values())
    notes = []
    if fixed:
        notes.append("Every fitted resample chose the same a2 for " + _and_list(fixed)
                     + (", the fit's own" if not other else "")
                     + ", so there the choice adds no spread: the bootstrap errors are those "
                     "of a0 and a1 at that a2"
                     + ("" if not other else
                        " (for " + _and_list(other) + " not the fit's own a2, so the CR2 "
                        "errors beside them hold another a2)")
                     + ". A trip bootstrap estimates about the CR0 "
                     f"variance, so its errors run about √((G − 1)/G) below the CR1 and CR2 "
                     "errors "
                     f"({math.sqrt((shrink - 1) / shrink):.2f} at G = {shrink} trips), and "
                     f"with {n} resamples a standard deviation carries about "
                     f"{100 / math.sqrt(2 * (n - 1)):.0f} % resampling error.")
    ratios = [r["boot_se"] / r["se_trip_cr2"] for r in rows
              if r["scope_id"] in varies and r["coefficient"] != "a2"
              and r["boot_se"] is not None and r["se_trip_cr2"]]
    if varies:
        notes.append("The a2 choice varies over the resamples for " + _and_list(varies)
                     + ("; there the bootstrap errors of a0 and a1 are "
                        f"{min(ratios):.2f}–{max(ratios):.2f} times the conditional CR2 "
                        "ones, a ratio that mixes what the choice adds with the bootstrap's "
                        "(G − 1)/G shrinkage and its resampling noise." if ratios else "."))
    if shrink < FEW_CLUSTERS:
        notes.append(f"With {g} trips (fewer than about {FEW_CLUSTERS}), a pairs trip "
                     "bootstrap's errors and percentile intervals run small "
                     f"({CAMERON_GELBACH_MILLER}; their remedy is the wild cluster "
                     "bootstrap-t)"
                     + ("; where the choice varies, the conditional interval leaves out its "
                        "spread and the percentile interval runs narrow, so neither holds "
                        f"its {level}: more calibration trips are the remedy." if varies else
                        ": the t(df) × CR2 interval above is the one to quote."))
    if n < 1000 and any(r["same_in_every"] is False for r in rows):
        notes.append(f"{n} resamples leave about {n * (1 - rows[0]['confidence']) / 2:.0f} "
                     "beyond each end of a percentile interval, so its ends move with the "
                     "seed; raise `a2_bootstrap_replicates` for steadier ends.")
    notes += [f"{r['scope_id']}: {r['note']}." for r in rows
              if r["note"] and r["coefficient"] == "a0"]
    return out + [" ".join(notes), ""]


def _sample_use_section(con) -> list[str]:
    """Markdown: per bus, the clean samples the fits and metrics use (those with a
    lag-aligned fuel rate) and the samples whose power exceeds the catalog's engine power."""
    rows = _records(con, """
        SELECT s.bus_id, s.n_clean, s.n_aligned_fuel AS n_used, s.n_above_max_power AS n_over,
               s.power_max_kw AS p_max, v.max_power_kw AS rated,
               100.0 * s.n_above_max_power / s.n_clean AS pct_over
        FROM calibration_bus_samples AS s JOIN vehicle AS v USING (bus_id)
        ORDER BY s.bus_id""")
    if not rows:
        return []
    out = ["Samples used per bus. A sample enters the fits and metrics only with a lag-aligned "
           "fuel rate (the last lag seconds of each segment have none). Power above the "
           "catalog's engine power (`max_power_kw`) cannot be delivered: such samples are "
           "kept and fitted, but they point at noise in the logged speed or acceleration, "
           "or at a catalog value set too low.", "",
           md_table(rows, [("bus_id", "bus"), ("n_clean", "clean"),
                           ("n_used", "with aligned fuel"), ("n_over", "above max power"),
                           ("pct_over", "%"), ("p_max", "highest P (kW)"),
                           ("rated", "max_power_kw")],
                    {"bus_id": str, "n_used": str, "n_over": str,
                     "pct_over": lambda v: fmt_num(v, 2, "f"),
                     "p_max": lambda v: fmt_num(v, 1, "f"),
                     "rated": lambda v: fmt_num(v, 1, "f")}), ""]
    return out


def build_markdown(con, section: dict, figures: dict[str, str]) -> str:
    types = [r["vehicle_type"] for r in _records(
        con, "SELECT DISTINCT vehicle_type FROM vehicle ORDER BY 1")]
    metrics = _records(con, "SELECT * FROM fuel_model_metrics ORDER BY scope DESC, scope_id, "
                            "split DESC, model")
    models = _records(con, "SELECT * FROM fuel_model ORDER BY scope DESC, scope_id, model")
    sweep = _records(con, "SELECT * FROM fuel_model_a2_sweep ORDER BY scope DESC, scope_id, a2")
    lags = _records(con, "SELECT * FROM fuel_lag_scan WHERE chosen ORDER BY bus_id")
    counts = section["rows"]
    out = ["# Calibration of convex VT-CPFM fuel models for transit buses", ""]
    if section.get("synthetic_sample"):
        out += [SYNTHETIC_BANNER, ""]
    out += ["Fuel model (study.md eq. 8): FC = a0 + a1·P + a2·P² for P ≥ 0, FC = a0 for P < 0; "
            "FC in L/s, P in kW from equations (3) and (9). The unconstrained and linear models "
            "minimise the squared error of equation (8) over every calibration sample (P < 0 "
            "samples inform a0); the convex model fixes a2 by the sweep's rule (below) and "
            "minimises it over a0, a1 ≥ 0; the operating-mode model is a table of bin means. "
            "Trips, not samples, are split into calibration and validation.", ""]
    shares = _records(con, """
        SELECT bus_id, count(*) AS trips,
               sum(n_samples) FILTER (WHERE split = 'calibration') / sum(n_samples) AS share
        FROM trip_split GROUP BY bus_id ORDER BY bus_id""")
    if shares:
        lo, hi = min(r["share"] for r in shares), max(r["share"] for r in shares)
        outside = [r for r in shares if not 0.6 <= r["share"] <= 0.7]
        out += [f"Calibration share of each bus's clean samples: {lo * 100:.1f}–{hi * 100:.1f} % "
                "(the study used 60–70 %)."
                + (" Outside that range (a bus with few trips cannot be split finer): "
                   + ", ".join(f"{r['bus_id']} {r['share'] * 100:.1f} % of {r['trips']} trip"
                               + ("s" if r["trips"] != 1 else "") for r in outside) + "."
                   if outside else ""), ""]
    out += _operations_section(con, figures.get("economy"))
    # model comparison (Table 1 role)
    out += ["## Model comparison (validation trips, pooled per vehicle type)", ""]
    cols = [("scope_id", "vehicle type"), ("model", "model"), ("n", "n"), ("r2", "R²"),
            ("rmse_mls", "RMSE (mL/s)"), ("mae_mls", "MAE (mL/s)"), ("slope", "slope"),
            ("total_fuel_error_pct", "total fuel error %"),
            ("trip_fuel_mape_pct", "trip fuel MAPE %"), ("n_trips", "trips"),
            ("is_convex", "convex")]
    fmts = {"r2": lambda v: fmt_num(v, 4, "f"), "rmse_mls": lambda v: fmt_num(v, 4, "f"),
            "mae_mls": lambda v: fmt_num(v, 4, "f"), "slope": lambda v: fmt_num(v, 3, "f"),
            "total_fuel_error_pct": _pct, "trip_fuel_mape_pct": _pct, "model": str,
            "scope_id": str}
    val_type = [m for m in metrics if m["scope"] == "vehicle_type" and m["split"] == "validation"]
    out += [md_table(val_type, cols, fmts), ""]
    out += ["Calibration-trip metrics of the same models (in-sample):", ""]
    cal_type = [m for m in metrics if m["scope"] == "vehicle_type" and m["split"] == "calibration"]
    out += [md_table(cal_type, cols, fmts), ""]
    out += _idle_section(con)
    # coefficients beside published
    out += ["## Fitted coefficients beside the published ones", "",
            "Published values: study.md section 2 (diesel series 19XX, hybrid series 601X). The "
            "convex model's a2 is chosen by the sweep's rule among its candidates: orders of "
            "magnitude as in the study, plus the least-squares a2 when that is positive (then "
            "estimated). An a2 of 1e-08 equal to the published one agrees by the grid's "
            "construction; a0 and a1 are the fitted values to compare.", ""]
    rows = []
    for m in models:
        if m["model"] == "opmode":
            continue
        pub = PUBLISHED_COEFFICIENTS.get(m["scope_id"]) if m["scope"] == "vehicle_type" else None
        rows.append({**m, "scope_label": f"{m['scope']} {m['scope_id']}",
                     "pub": "{:.3e} / {:.3e} / {:.2e}".format(*pub) if pub and
                     m["model"] == "convex" else ""})
    out += [md_table(rows, [("scope_label", "scope"), ("model", "model"), ("a0", "a0 (L/s)"),
                            ("a1", "a1 (L/s/kW)"), ("a2", "a2 (L/s/kW²)"),
                            ("n_calibration", "n"), ("lag_s", "lag (s)"),
                            ("pub", "published a0 / a1 / a2")],
                     {"scope_label": str, "model": str, "pub": str,
                      "a0": lambda v: fmt_num(v, 4, "e"), "a1": lambda v: fmt_num(v, 4, "e"),
                      "a2": lambda v: fmt_num(v, 3, "e"),
                      "lag_s": lambda v: "—" if v is None else str(int(v))}), ""]
    unfitted = _records(con, "SELECT * FROM fuel_model_unfitted ORDER BY scope DESC, scope_id")
    if unfitted:
        out += ["**Not fitted** (`fuel_model_unfitted`; their rows still count in the pooled "
                "scopes that were fitted):", ""]
        out += [md_table(unfitted, [("scope", "scope"), ("scope_id", "id"),
                                    ("n_calibration", "n"), ("reason", "reason")],
                         {"scope": str, "scope_id": str, "reason": str}), ""]
    out += _coefficient_se_section(con)
    out += ["Per-bus validation metrics of the convex model:", ""]
    bus_val = [m for m in metrics if m["scope"] == "bus" and m["split"] == "validation"
               and m["model"] == "convex"]
    out += [md_table(bus_val, [("scope_id", "bus")] + cols[1:], fmts), ""]
    out += _trip_spread_section(con)
    # sweep
    out += ["## Convexity: the a2 sweep", "",
            "a2 is fixed at each order of magnitude (and, where the unconstrained least-squares "
            "a2 is positive, at that value too: the data's own convex optimum, source "
            "least_squares) and a0, a1 ≥ 0 are refitted. Rule: choose the "
            "largest a2 whose calibration RMSE is within "
            f"{section['parameters']['a2_rmse_tolerance'] * 100:g}% of the best calibration RMSE "
            "of the sweep (validation trips take no part in the choice).", ""]
    sweep_types = [{**r, "a2_label": fmt_num(r["a2"], 0, "e") if r["source"] == "grid"
                    else f"{fmt_num(r['a2'], 3, 'e')} (least squares)"}
                   for r in sweep if r["scope"] == "vehicle_type"]
    out += [md_table(sweep_types, [("scope_id", "vehicle type"), ("a2_label", "a2"), ("a0", "a0"),
                                   ("a1", "a1"), ("calibration_rmse_mls", "cal. RMSE (mL/s)"),
                                   ("rmse_mls", "val. RMSE (mL/s)"), ("r2", "val. R²"),
                                   ("chosen", "chosen")],
                     {"scope_id": str, "a2_label": str,
                      "a0": lambda v: fmt_num(v, 4, "e"), "a1": lambda v: fmt_num(v, 4, "e"),
                      "calibration_rmse_mls": lambda v: fmt_num(v, 4, "f"),
                      "rmse_mls": lambda v: fmt_num(v, 4, "f"),
                      "r2": lambda v: fmt_num(v, 4, "f")}), ""]
    out += _a2_bootstrap_section(con)
    out += _convex_bootstrap_section(con)
    out += [f"![a2 sweep]({figures['sweep']})", ""]
    # figures
    out += ["## Figures", "",
            f"![speed and fuel rate of a validation trip per vehicle type]({figures['series']})",
            "", f"![measured vs estimated over a validation trip]({figures['trip']})", "",
            f"![measured vs estimated scatter]({figures['scatter']})", "",
            f"![fuel rate vs power with the fitted curves]({figures['power']})", "",
            f"![validation residuals]({figures['residuals']})", ""]
    # data quality
    out += ["## Data: rows, quarantine and sensor lag", "",
            f"Raw rows {counts['raw_total']:,} = clean {counts['clean_total']:,} + quarantined "
            f"{counts['rejected_total']:,}.", ""]
    # a fleet has thousands of files: the report names those with quarantined rows, the
    # REJECT_FILE_ROWS with most of them when there are more
    with_rejects = [r for r in counts["per_file"] if r["rejected_rows"] > 0]
    n_files = len(counts["per_file"])
    shown = sorted(with_rejects, key=lambda r: (-r["rejected_rows"], r["source_file"])
                   )[:REJECT_FILE_ROWS] if len(with_rejects) > REJECT_FILE_ROWS else with_rejects
    out += [f"Bus log files: {n_files:,}; entirely clean: {n_files - len(with_rejects):,} "
            "(every file's counts are in `calibration_file_counts`)"
            + ((f". The {len(shown)} files with the most quarantined rows, of "
                f"{len(with_rejects):,} with any:" if len(shown) < len(with_rejects)
                else ". Files with quarantined rows:") if with_rejects else "."), ""]
    if with_rejects:
        out += [md_table(shown, [("source_file", "file"), ("raw_rows", "raw"),
                                 ("clean_rows", "clean"), ("rejected_rows", "rejected")],
                         {"source_file": str}), ""]
    reasons = [{"reason": k, "n": v} for k, v in counts["rejected_by_reason"].items()]
    out += [md_table(reasons, [("reason", "quarantine reason"), ("n", "rows")], {"reason": str}),
            ""]
    out += ["Fuel-sensor lag (the lag maximising the correlation of fuel rate with positive "
            "power; fuel is shifted by it before fitting):", ""]
    out += [md_table(lags, [("bus_id", "bus"), ("lag_s", "lag (s)"),
                            ("correlation", "correlation"), ("n", "pairs")],
                     {"bus_id": str, "correlation": lambda v: fmt_num(v, 4, "f")}), ""]
    out += _sample_use_section(con)
    out += [provenance_section(folded_inputs(section, "bus/", "bus_inputs_sha256", "bus/*"))]
    out += ["Tables in the warehouse: " + ", ".join(f"`{t}`" for t in section["tables"]) + ".",
            ""]
    del types
    return "\n".join(out)


def write_calibration_report(db_path: Path, reports_dir: Path, section: dict) -> None:
    """Write calibration.md/.html, figures and the manifest from the warehouse."""
    con = connect(db_path, DuckDBSettings(threads=1, memory_limit="1GB"), read_only=True)
    try:
        fig_dir = reports_dir / "figures"
        types = [r[0] for r in con.execute(
            "SELECT DISTINCT vehicle_type FROM vehicle ORDER BY 1").fetchall()]
        trips = _example_trips(con)
        figures = {
            "series": figure_time_series(con, trips, fig_dir),
            "trip": figure_validation_trip(con, trips, fig_dir),
            "scatter": figure_scatter(con, types, fig_dir),
            "power": figure_fuel_vs_power(con, types, fig_dir),
            "sweep": figure_sweep(_records(con, "SELECT * FROM fuel_model_a2_sweep WHERE scope = "
                                                "'vehicle_type' ORDER BY scope_id, a2"),
                                  types, fig_dir),
            "residuals": figure_residuals(con, types, fig_dir),
            "economy": figure_fuel_economy(con, types, fig_dir),
        }
        figures = {k: str(v.relative_to(reports_dir)) if v else None
                   for k, v in figures.items()}
        text = build_markdown(con, section, figures)
    finally:
        con.close()
    write_report(text, reports_dir, "calibration", "Bus VT-CPFM calibration")
    update_manifest(reports_dir / "manifest.json", "calibrate", section)
