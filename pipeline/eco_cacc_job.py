"""The eco-cacc job: evaluate the Eco-CACC advisor on the calibrated convex bus models.

Reads ``vehicle`` and ``fuel_model`` from the warehouse (running the calibration first
when the warehouse has no convex models), evaluates a grid of approaches for every vehicle
type against a base driver and a plain green-light speed advisory (GLOSA), and writes
``eco_cacc_eval``, ``eco_cacc_saving``, ``eco_cacc_summary`` and ``eco_cacc_profile``, the
saving's sensitivity to the fuel model (``eco_cacc_saving_uncertainty``) and to the idle
rate (``eco_cacc_idle_sensitivity``, ``eco_cacc_eval_idle``), the grade sweep on the
simulator study's roads (``eco_cacc_eval_grade``, ``eco_cacc_grade_summary``), and the
report.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline import provenance
from pipeline.config import (
    CONFIG_DIR,
    SQL_DIR,
    ConfigError,
    DuckDBSettings,
    load_params,
    params_as_dict,
)
from pipeline.warehouse import (
    PipelineError,
    atomic_build,
    comment_table,
    connect,
    warehouse_file,
    write_frame,
)

JOB = "eco-cacc"
CODE_SOURCES = ("pipeline/eco_cacc.py", "pipeline/eco_cacc_job.py", "pipeline/physics.py",
                "pipeline/fuel_model.py", "pipeline/warehouse.py", "pipeline/provenance.py",
                "pipeline/config.py", "pipeline/report/__init__.py", "pipeline/report/eco_cacc.py",
                "sql/macros.sql")
OUTPUT_TABLES = ("eco_cacc_eval", "eco_cacc_saving", "eco_cacc_summary", "eco_cacc_profile",
                 "eco_cacc_saving_uncertainty", "eco_cacc_idle_sensitivity",
                 "eco_cacc_eval_idle", "eco_cacc_eval_grade", "eco_cacc_grade_summary")
"""What a build writes: a stamp is only trusted while the warehouse still holds them."""


def _check_numbers(params, name: str, lowest: float, strict: bool) -> None:
    """ConfigError unless ``params.name`` is a finite number (or a non-empty tuple of them)
    above ``lowest`` (``strict``) or at least it."""
    value = getattr(params, name)
    values = value if isinstance(value, tuple) else (value,)
    if not values or not all(math.isfinite(v) and (v > lowest if strict else v >= lowest)
                             for v in values):
        what = "a non-empty list of numbers" if isinstance(value, tuple) else "a number"
        raise ConfigError(f"{name} must be {what} {'>' if strict else '>='} {lowest:g} "
                          f"(got {list(values) if isinstance(value, tuple) else value!r})")


def _check_unique(params, name: str) -> None:
    """ConfigError when the tuple ``params.name`` repeats a value (a repeated approach
    would be paired with itself twice over)."""
    values = getattr(params, name)
    repeated = sorted({v for v in values if values.count(v) > 1})
    if repeated:
        raise ConfigError(f"{name} lists {', '.join(f'{v:g}' for v in repeated)} more than once")


def _check_grade(name: str, grade) -> None:
    """ConfigError unless ``grade`` is a number within +/- MAX_GRADE (the calibration's
    grade clip)."""
    if not (isinstance(grade, (int, float)) and math.isfinite(grade)
            and abs(grade) <= MAX_GRADE):
        raise ConfigError(f"{name} must be a number within +/- {MAX_GRADE:g} (got {grade!r})")


MAX_GRADE = 0.15
"""Largest road grade (rise/run) an approach may have: the calibration's grade clip."""
STUDY_SPEED_KMH = 30.0 * 1.609344
"""The driving-simulator study's instructed speed, 30 mph (study.md section 5), km/h."""


@dataclass(frozen=True)
class GradeSweepParams:
    """Eco-CACC on the driving-simulator study's roads: its grades at its speed.

    The simulator scenarios climb or descend 3 % (study.md section 5, table of scenarios)
    with drivers asked to hold 30 mph, and log 200 m before to 200 m after each signal.
    The sweep evaluates every strategy on ``speeds_kmh`` x the job's ``times_to_green_s``
    x ``d_up_m`` at each of ``grades``, with the limit ``speed_limit_kmh`` and one zone
    exit for every vehicle type and grade (:func:`sweep_d_down_m`), so grades and types
    are compared over the same zone.
    """

    grades: tuple[float, ...] = (-0.03, 0.0, 0.03)
    """Road grades, rise/run (each within +/- 0.15; empty: no sweep)."""
    speed_limit_kmh: float = STUDY_SPEED_KMH
    """u_f of the sweep, km/h: 30 mph, the simulator study's instructed speed."""
    speeds_kmh: tuple[float, ...] = (20.0, 25.0, 30.0, 35.0, 40.0, 45.0, STUDY_SPEED_KMH)
    """Arrival speeds, km/h (up to the instructed 30 mph)."""
    d_up_m: tuple[float, ...] = (200.0,)
    """Zone entry to stop line, m: the study logs from 200 m before each signal."""
    d_down_m: float = 0.0
    """Stop line to zone exit, m (one for every type and grade); 0: the longest, over the
    vehicle types, of the job's rule on a level road (from rest to the limit at throttle
    0.3) and the distance the base driver (throttle 0.5 from rest) needs to regain the
    limit on each of ``grades`` where that throttle can (:func:`sweep_d_down_m`)."""

    def __post_init__(self) -> None:
        _check_numbers(self, "speeds_kmh", 0.0, strict=False)
        for name in ("speed_limit_kmh", "d_up_m"):
            _check_numbers(self, name, 0.0, strict=True)
        _check_numbers(self, "d_down_m", 0.0, strict=False)
        for name in ("grades", "speeds_kmh", "d_up_m"):
            _check_unique(self, name)
        for grade in self.grades:
            _check_grade("grades", grade)


@dataclass(frozen=True)
class EcoCaccParams:
    """The evaluation grid and the documented profile subset."""

    speeds_kmh: tuple[float, ...] = tuple(float(v) for v in range(20, 66, 5))
    times_to_green_s: tuple[float, ...] = tuple(float(t) for t in range(0, 46, 5))
    d_up_m: tuple[float, ...] = (150.0, 200.0, 250.0, 300.0)
    speed_limit_kmh: float = 65.0
    grade: float = 0.0
    """Constant road grade of every approach, rise/run (0: level; within +/- 0.15, the
    calibration's grade clip)."""
    d_down_m: float = 0.0
    """Stop line to zone exit, m; 0: the distance to reach the limit from rest at throttle
    0.3 (which a steep uphill grade may not allow: give one then)."""
    heatmap_d_up_m: float = 250.0
    """The d_up of the saving heatmaps in the report."""
    profile_speed_kmh: float = 50.0
    """Profiles stored for this arrival speed ..."""
    profile_times_to_green_s: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)
    """... these times to green ..."""
    profile_d_up_m: float = 250.0
    """... and this d_up, for every vehicle type and strategy (0.1 s steps)."""
    max_decel_mps2: float = 5.9
    """Largest deceleration any strategy may use, m/s^2: the study's 5.9 (its upper bound
    of a), at least the base driver's and GLOSA's 1.5. Eco-CACC's case 2 searches up to it;
    an approach that needs more is infeasible (with that reason). A comfort bound for
    standing passengers is far lower."""
    grade_sweep: GradeSweepParams = GradeSweepParams()
    """Eco-CACC on the simulator study's grades and speed (``eco_cacc_eval_grade``,
    ``eco_cacc_grade_summary``)."""
    duckdb: DuckDBSettings = DuckDBSettings()

    def __post_init__(self) -> None:
        for name in ("speeds_kmh", "times_to_green_s", "profile_speed_kmh",
                     "profile_times_to_green_s"):
            _check_numbers(self, name, 0.0, strict=False)
        for name in ("d_up_m", "speed_limit_kmh", "heatmap_d_up_m", "profile_d_up_m"):
            _check_numbers(self, name, 0.0, strict=True)
        _check_numbers(self, "d_down_m", 0.0, strict=False)
        _check_numbers(self, "max_decel_mps2", 0.0, strict=True)
        for name in ("speeds_kmh", "times_to_green_s", "d_up_m", "profile_times_to_green_s"):
            _check_unique(self, name)
        try:
            self.advisor_settings()
        except ValueError as exc:
            raise ConfigError(f"max_decel_mps2 ({self.max_decel_mps2:g}): {exc}") from exc
        _check_grade("grade", self.grade)
        if self.heatmap_d_up_m not in self.d_up_m:
            raise ConfigError(f"heatmap_d_up_m ({self.heatmap_d_up_m:g}) must be one of d_up_m")

    def advisor_settings(self):
        """The advisor's fixed parameters with this job's deceleration bound
        (:class:`pipeline.eco_cacc.AdvisorSettings`; ValueError outside its range)."""
        from pipeline.eco_cacc import AdvisorSettings

        return AdvisorSettings(max_decel_mps2=float(self.max_decel_mps2))


EVAL_DOC = {
    "vehicle_type": "Vehicle type whose convex fuel model and mean catalog parameters are used.",
    "initial_speed_kmh": "Speed at the zone entry, km/h.",
    "time_to_green_s": "Time until the signal turns green at zone entry, s (0 = green now).",
    "d_up_m": "Zone entry to stop line, m.",
    "d_down_m": "Stop line to zone exit, m (distance to reach the limit from 0 at throttle 0.3).",
    "grade": "Road grade of the approach, rise/run (the job's grade parameter).",
    "strategy": "eco_cacc (optimised), base (holds speed, stops on red) or glosa (plain "
                "green-light speed advisory).",
    "case": "green_pass, 1 (cruise at min(d_up/t_r, u_f)), 2 (decelerate, cruise, "
            "accelerate) or infeasible.",
    "decel_mps2": "Deceleration used, m/s^2 (NULL if none or infeasible).",
    "throttle": "Throttle of the dynamics-model phases (NULL if infeasible).",
    "fuel_ml": "Fuel over the whole zone (d_up + d_down), mL.",
    "travel_time_s": "Time to cover the zone, s.",
    "stops": "Number of stops.",
    "feasible": "False when no valid profile exists; see reason.",
    "reason": "Why the approach is infeasible ('' when feasible).",
    "fuel_ml_per_a0": "The plan's fuel per unit a0, mL per L/s: its zone time in s, times "
                      "1000 (NULL if infeasible). The plan's fuel under any model (a0, a1, "
                      "a2) is a0 fuel_ml_per_a0 + a1 fuel_ml_per_a1 + a2 fuel_ml_per_a2 "
                      "(equation 8 is linear in them and the trajectory does not depend on "
                      "them).",
    "fuel_ml_per_a1": "The plan's fuel per unit a1, mL per L/(s kW): 1000 sum(P+ dt), kW s.",
    "fuel_ml_per_a2": "The plan's fuel per unit a2, mL per L/(s kW^2): 1000 sum(P+^2 dt), "
                      "kW^2 s.",
    "rest_s": "The plan's time at rest, s: its steps starting below 0.001 km/h (a wait at "
              "the line holds about 1e-8 km/h), charged a0 in fuel_ml (NULL if infeasible): "
              "fuel_ml - 1000 (a0 - r) rest_s prices it with a rate r at rest instead.",
}
EVAL_DDL = ("vehicle_type VARCHAR, initial_speed_kmh DOUBLE, time_to_green_s DOUBLE, "
            "d_up_m DOUBLE, d_down_m DOUBLE, grade DOUBLE, strategy VARCHAR, \"case\" VARCHAR, "
            "decel_mps2 DOUBLE, throttle DOUBLE, fuel_ml DOUBLE, travel_time_s DOUBLE, "
            "stops INTEGER, feasible BOOLEAN, reason VARCHAR, fuel_ml_per_a0 DOUBLE, "
            "fuel_ml_per_a1 DOUBLE, fuel_ml_per_a2 DOUBLE, rest_s DOUBLE")
EVAL_GRADE_DOC = {**EVAL_DOC,
                  "grade": "Road grade of the approach, rise/run (one of grade_sweep grades).",
                  "d_down_m": "Stop line to zone exit, m, the same on every row: "
                              "grade_sweep d_down_m, or the longest over the vehicle types "
                              "of the level-road rule (rest to the limit at throttle 0.3) "
                              "and the base driver's distance from rest to the limit at "
                              "throttle 0.5 on each grade where that throttle reaches it "
                              "(NULL: no such distance)."}
EVAL_IDLE_DOC = {
    **EVAL_DOC,
    "strategy": "eco_cacc (base and GLOSA do not depend on the fuel model: their plans are "
                "eco_cacc_eval's).",
    "decel_mps2": "Deceleration the re-optimised plan uses, m/s^2 (NULL if none or "
                  "infeasible).",
    "fuel_ml": "Fuel over the zone with the idle rate at rest, mL: fuel_ml_per_a0 a0 + "
               "fuel_ml_per_a1 a1 + fuel_ml_per_a2 a2 - 1000 (a0 - idle_lps) rest_s.",
    "rest_s": "The re-optimised plan's time at rest, s (steps starting below 0.001 km/h), "
              "charged idle_lps in fuel_ml.",
    "idle_lps": "The measured idle rate charged at rest, L/s (as in "
                "eco_cacc_idle_sensitivity).",
}
IDLE_DOC = {
    "vehicle_type": "Vehicle type.", "versus": "base or glosa.",
    "case": "Eco-CACC case of the approaches summed ('all' = every case), as in "
            "eco_cacc_summary.",
    "approaches": "Approaches feasible for both strategies (those of eco_cacc_summary).",
    "rest_s_eco": "Eco-CACC's summed time at rest over them, s.",
    "rest_s_other": "The other strategy's summed time at rest, s.",
    "a0_lps": "The convex model's a0, L/s: what fuel_ml charges at rest.",
    "idle_lps": "The measured idle rate, L/s: the type's mean fuel rate in operating mode 1 "
                "(below 1 mph) over its calibration trips (fuel_model_opmode).",
    "saving_pct": "The saving of eco_cacc_summary (rest charged a0), %.",
    "saving_pct_idle": "The same saving with the time at rest charged the measured idle rate, "
                       "%: the plans held as optimised for a0 at rest.",
    "fuel_ml_eco_idle": "Eco-CACC's summed fuel with its held plans' time at rest charged the "
                        "idle rate, mL.",
    "fuel_ml_other_idle": "The other strategy's, likewise, mL (its plans do not depend on the "
                          "fuel model).",
    "fuel_ml_eco_reoptimised": "Eco-CACC's summed fuel with its plans re-optimised for the "
                               "idle rate at rest (eco_cacc_eval_idle), mL; NULL unless every "
                               "approach summed has a feasible re-optimised plan.",
    "plans_changed": "Approaches whose re-optimised Eco-CACC plan has another deceleration "
                     "or throttle than the held one.",
    "rest_s_eco_reoptimised": "The re-optimised plans' summed time at rest, s.",
    "stopping_eco_reoptimised": "Approaches whose re-optimised plan comes to a full stop "
                                "(eco_cacc_summary's stopping_eco for the held plans).",
    "mean_time_cost_s_reoptimised": "Mean re-optimised Eco-CACC travel time minus the other "
                                    "strategy's, s (eco_cacc_summary's mean_time_cost_s for "
                                    "the held plans).",
    "saving_pct_idle_reoptimised": "The saving with the idle rate at rest and Eco-CACC "
                                   "re-optimised for it, %.",
}
IDLE_DDL = ('vehicle_type VARCHAR, versus VARCHAR, "case" VARCHAR, approaches BIGINT, '
            "rest_s_eco DOUBLE, rest_s_other DOUBLE, a0_lps DOUBLE, idle_lps DOUBLE, "
            "saving_pct DOUBLE, saving_pct_idle DOUBLE, fuel_ml_eco_idle DOUBLE, "
            "fuel_ml_other_idle DOUBLE, fuel_ml_eco_reoptimised DOUBLE, plans_changed BIGINT, "
            "rest_s_eco_reoptimised DOUBLE, stopping_eco_reoptimised BIGINT, "
            "mean_time_cost_s_reoptimised DOUBLE, saving_pct_idle_reoptimised DOUBLE")

UNCERTAINTY_DOC = {
    "vehicle_type": "Vehicle type.", "versus": "base or glosa.",
    "case": "Eco-CACC case of the approaches summed ('all' = every case), as in "
            "eco_cacc_summary.",
    "approaches": "Approaches feasible for both strategies (those of eco_cacc_summary).",
    "boot_mean": "Mean saving %, 100 (other - eco) / other on the sums, over the resampled "
                 "models.",
    "boot_se": "Standard deviation of the saving % over the resampled models.",
    "ci_low": "Lower end of the percentile interval of the saving % over the resampled "
              "models (numpy's linear quantiles).",
    "ci_high": "Upper end of that interval.",
    "confidence": "Level of the interval.",
    "n_resamples": "Resampled convex models used (the fitted ones of "
                   "fuel_model_convex_resamples).",
    "note": "What the interval holds fixed, or why it is missing.",
}
UNCERTAINTY_DDL = ('vehicle_type VARCHAR, versus VARCHAR, "case" VARCHAR, approaches BIGINT, '
                   "boot_mean DOUBLE, boot_se DOUBLE, ci_low DOUBLE, ci_high DOUBLE, "
                   "confidence DOUBLE, n_resamples BIGINT, note VARCHAR")
SAVING_CONFIDENCE = 0.95
HELD_PLANS_NOTE = ("plans held as optimised for the fitted model; re-optimised per resample, "
                   "Eco-CACC would use no more fuel (up to the grid refinement)")
SAVING_DOC = {
    "vehicle_type": "Vehicle type.", "initial_speed_kmh": "Arrival speed, km/h.",
    "time_to_green_s": "Time to green, s.", "d_up_m": "Zone entry to stop line, m.",
    "versus": "The strategy Eco-CACC is compared with (base or glosa).",
    "fuel_ml_eco": "Eco-CACC fuel over the zone, mL.",
    "fuel_ml_other": "The other strategy's fuel over the same zone, mL.",
    "saving_pct": "100 * (other - eco) / other.",
    "time_cost_s": "Eco-CACC travel time minus the other strategy's, s.",
}
PROFILE_DOC = {
    "vehicle_type": "Vehicle type.", "strategy": "Strategy.",
    "initial_speed_kmh": "Arrival speed, km/h.", "time_to_green_s": "Time to green, s.",
    "d_up_m": "Zone entry to stop line, m.", "case": "Case of the chosen plan.",
    "step": "Sample index (0.1 s steps; a phase's last step is cut to end it exactly, so "
            "shorter steps occur at every phase boundary).",
    "time_s": "Time since zone entry, s.", "distance_m": "Distance from the zone entry, m.",
    "speed_kmh": "Speed, km/h.", "accel_mps2": "Acceleration of the step, m/s^2.",
    "fuel_rate_lps": "Fuel rate of the step (equation 8), L/s.",
}


def _holds_outputs(db_path: Path, settings: DuckDBSettings) -> bool:
    """Whether the warehouse holds every table this job writes."""
    con = connect(db_path, settings, read_only=True)
    try:
        tables = {r[0] for r in con.execute(
            "SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()}
    finally:
        con.close()
    return set(OUTPUT_TABLES) <= tables


def _vehicles_and_models(db_path: Path, settings: DuckDBSettings):
    """Mean catalog parameters and the convex model of every vehicle type."""
    from pipeline.fuel_model import QuadraticFuelModel
    from pipeline.physics import Vehicle

    if not Path(db_path).exists():
        return {}
    con = connect(db_path, settings, read_only=True)
    try:
        tables = {r[0] for r in con.execute(
            "SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()}
        if not {"vehicle", "fuel_model"} <= tables:
            return {}
        rows = con.execute("""
            SELECT v.vehicle_type, avg(mass_kg), avg(drag_coefficient), avg(frontal_area_m2),
                   avg(cr0), avg(cr1), avg(cr2), avg(driveline_efficiency),
                   avg(altitude_factor), avg(rotational_mass_factor), avg(max_power_kw),
                   avg(tractive_axle_mass_kg), avg(road_adhesion), any_value(m.a0),
                   any_value(m.a1), any_value(m.a2)
            FROM vehicle AS v
            JOIN fuel_model AS m ON m.scope = 'vehicle_type' AND m.scope_id = v.vehicle_type
                                AND m.model = 'convex'
            GROUP BY v.vehicle_type ORDER BY v.vehicle_type""").fetchall()
    finally:
        con.close()
    out = {}
    for r in rows:
        optional = {k: v for k, v in (("max_power_kw", r[10]), ("tractive_axle_mass_kg", r[11]),
                                      ("road_adhesion", r[12])) if v is not None}
        vehicle = Vehicle(mass_kg=r[1], drag_coefficient=r[2], frontal_area_m2=r[3], cr0=r[4],
                          cr1=r[5], cr2=r[6], driveline_efficiency=r[7], altitude_factor=r[8],
                          rotational_mass_factor=r[9], **optional)
        out[r[0]] = (vehicle, QuadraticFuelModel(r[13], r[14], r[15]))
    return out


PAIR_KEYS = ("vehicle_type", "initial_speed_kmh", "time_to_green_s", "d_up_m")
"""What identifies an approach across strategies."""


def eval_table_columns() -> list[str]:
    """The columns of ``eco_cacc_eval`` (and ``eco_cacc_eval_idle`` before its
    ``idle_lps``), in order: the vehicle type, the advisor's evaluation columns with the
    grade after d_down, the fuel basis and the time at rest."""
    from pipeline import eco_cacc

    columns = [*eco_cacc.EVAL_COLUMNS, *eco_cacc.FUEL_BASIS_COLUMNS, eco_cacc.REST_COLUMN]
    columns.insert(columns.index("d_down_m") + 1, "grade")
    return ["vehicle_type", *columns]


def paired_plans(evaluation, versus: str, columns, eco_columns=()):
    """The approaches where Eco-CACC and ``versus`` are both feasible (those
    ``eco_cacc_saving`` and ``eco_cacc_summary`` count), in Eco-CACC's row order, with
    ``columns`` of both plans (suffixes ``_eco``, ``_other``) and ``eco_columns`` of
    Eco-CACC's alone."""
    keys = list(PAIR_KEYS)
    ok = evaluation[evaluation.feasible]
    eco = ok[ok.strategy == "eco_cacc"][[*keys, *eco_columns, *columns]]
    other = ok[ok.strategy == versus][[*keys, *columns]]
    return eco.merge(other, on=keys, suffixes=("_eco", "_other"))


def saving_frame(evaluation):
    """Eco-CACC against each other strategy per approach (feasible pairs only)."""
    import pandas as pd

    parts = []
    for other in ("base", "glosa"):
        both = paired_plans(evaluation, other, ["fuel_ml", "travel_time_s"])
        parts.append(pd.DataFrame({
            **{k: both[k] for k in PAIR_KEYS}, "versus": other,
            "fuel_ml_eco": both.fuel_ml_eco, "fuel_ml_other": both.fuel_ml_other,
            "saving_pct": 100.0 * (both.fuel_ml_other - both.fuel_ml_eco) / both.fuel_ml_other,
            "time_cost_s": both.travel_time_s_eco - both.travel_time_s_other}))
    return pd.concat(parts, ignore_index=True)


def _calibration_rows(db_path: Path, settings: DuckDBSettings, table: str, sql: str,
                      params: list | None = None) -> list[tuple]:
    """Rows of ``sql`` over a calibration table of the warehouse (read-only); none when the
    warehouse has no ``table`` (an older calibration)."""
    con = connect(db_path, settings, read_only=True)
    try:
        return con.execute(sql, params or []).fetchall() if _has_table(con, table) else []
    finally:
        con.close()


def _convex_resamples(db_path: Path, settings: DuckDBSettings) -> dict:
    """Per vehicle type, the fitted resampled convex models of the calibration
    (``fuel_model_convex_resamples``: rows (a0, a1, a2) in replicate order), or {} for a
    warehouse without them (an older calibration, or a2_bootstrap_replicates = 0)."""
    import numpy as np

    rows = _calibration_rows(db_path, settings, "fuel_model_convex_resamples", """
        SELECT scope_id, a0, a1, a2 FROM fuel_model_convex_resamples
        WHERE scope = 'vehicle_type' AND source <> 'not_fitted'
        ORDER BY scope_id, replicate""")
    out: dict[str, list] = {}
    for vt, *coefficients in rows:
        out.setdefault(vt, []).append(coefficients)
    return {vt: np.array(v, dtype=float) for vt, v in out.items()}


def _idle_rates(db_path: Path, settings: DuckDBSettings) -> dict[str, float]:
    """Per vehicle type, the measured idle fuel rate (L/s): ``fuel_model_opmode``'s mean of
    operating mode 1 over the type's calibration trips; {} without that table."""
    from pipeline.fuel_model import IDLE_OPMODE

    return dict(_calibration_rows(
        db_path, settings, "fuel_model_opmode",
        "SELECT scope_id, fuel_rate_lps FROM fuel_model_opmode WHERE scope = "
        "'vehicle_type' AND opmode = ? ORDER BY scope_id", [IDLE_OPMODE]))


def summary_parts(evaluation, vehicle_types, columns, eco_columns=()):
    """The approaches ``eco_cacc_summary`` sums, in its groups: (vehicle type, versus,
    case, rows) for each of ``vehicle_types`` that has any, versus base then GLOSA, case
    'all' then each Eco-CACC case; the rows are :func:`paired_plans` rows with ``columns``
    of both plans and Eco-CACC's case and ``eco_columns``."""
    paired = {versus: paired_plans(evaluation, versus, columns, ["case", *eco_columns])
              for versus in ("base", "glosa")}
    for vt in vehicle_types:
        for versus, every in paired.items():
            pairs = every[every.vehicle_type == vt]
            if pairs.empty:
                continue
            yield vt, versus, "all", pairs
            for case in sorted(pairs.case.unique()):
                yield vt, versus, case, pairs[pairs.case == case]


def _grid(params: EcoCaccParams, vehicle, fuel_model, strategies=None, *,
          speeds_kmh=None, d_up_m=None, speed_limit_kmh=None, d_down_m=None, grade=None):
    """The job's evaluation grid (``params``) of ``strategies`` (all by default) for one
    vehicle and fuel model, with the fuel basis and the time at rest.

    ``speeds_kmh``, ``d_up_m``, ``speed_limit_kmh``, ``d_down_m`` (0: the default exit)
    and ``grade``, when not None, replace the job's (the grade sweep's road)."""
    from pipeline import eco_cacc

    def given(value, name):
        return getattr(params, name) if value is None else value

    road_grade = float(given(grade, "grade"))
    return eco_cacc.evaluation_grid(vehicle, fuel_model, given(speeds_kmh, "speeds_kmh"),
                                    params.times_to_green_s, given(d_up_m, "d_up_m"),
                                    given(speed_limit_kmh, "speed_limit_kmh"),
                                    given(d_down_m, "d_down_m") or None,
                                    strategies=strategies or eco_cacc.STRATEGIES,
                                    grade=road_grade, settings=params.advisor_settings(),
                                    fuel_basis=True).assign(grade=road_grade)


def sweep_d_down_m(vehicles, sweep: GradeSweepParams, settings) -> float | None:
    """The grade sweep's zone exit, m: one for every vehicle and grade, so all its rows
    cover the same zone.

    ``sweep.d_down_m`` when given; else the longest, over ``vehicles``, of the job's
    level-road rule (from rest to ``sweep.speed_limit_kmh`` at ``settings.d_down_throttle``,
    0.3) and, on each of the sweep's ``grades``, the distance from rest to the limit at the
    base driver's and GLOSA's pull-away throttle (``settings.typical_throttle``, 0.5; the
    lowest any strategy must leave the line with: case 2 takes an f_p below it only where
    that is feasible): the
    shortest exit in which the base driver, stopped at the line, regains the limit on every
    grade where that throttle can. On a grade where it cannot, base's and GLOSA's plans
    are infeasible, with the reason. None when no vehicle has any of these distances.
    """
    from pipeline.eco_cacc import default_d_down_m

    if sweep.d_down_m:
        return float(sweep.d_down_m)
    rules = [(settings.d_down_throttle, 0.0),
             *((settings.typical_throttle, grade) for grade in sweep.grades)]
    lengths = []
    for vehicle in vehicles:
        for throttle, grade in rules:
            try:
                lengths.append(default_d_down_m(vehicle, sweep.speed_limit_kmh, throttle, grade,
                                                settings.dt_s))
            except ValueError:
                continue  # that throttle cannot reach the limit there
    return max(lengths) if lengths else None


NO_SWEEP_EXIT = ("no zone exit for the grade sweep (neither throttle 0.3 on a level road "
                 "nor 0.5 on any of its grades reaches its limit): give grade_sweep.d_down_m")


def grade_sweep_evaluation(models: dict, params: EcoCaccParams):
    """Every strategy on the grade sweep's grid (``params.grade_sweep``), per vehicle type
    and grade, over one zone (:func:`sweep_d_down_m`).

    Parameters
    ----------
    models : dict
        Vehicle type -> (vehicle, convex model) (:func:`_vehicles_and_models`).
    params : EcoCaccParams
        The job's parameters: the sweep's grades, limit, arrival speeds and d_up, the job's
        times to green and deceleration bound.

    Returns
    -------
    pandas.DataFrame
        The ``eco_cacc_eval_grade`` rows (``eco_cacc_eval``'s columns), grades in the
        sweep's order within each vehicle type; no rows when the sweep has no grades.
    """
    import pandas as pd

    sweep = params.grade_sweep
    settings = params.advisor_settings()
    d_down = sweep_d_down_m([v for v, _ in models.values()], sweep, settings)
    frames = [_grid(params, vehicle, model, speeds_kmh=sweep.speeds_kmh, d_up_m=sweep.d_up_m,
                    speed_limit_kmh=sweep.speed_limit_kmh, d_down_m=d_down or 0.0,
                    grade=grade).assign(vehicle_type=vt)
              for vt, (vehicle, model) in sorted(models.items()) for grade in sweep.grades]
    if not frames:
        return empty_frame(eval_table_columns(), ("vehicle_type", "strategy", "case", "reason"))
    out = pd.concat(frames, ignore_index=True)[eval_table_columns()]
    if d_down is None:
        # with no exit, _grid's per-grade default (throttle 0.3) fails on every grade too,
        # since 0.5 does (a higher throttle reaches whatever a lower one does): every row
        # is already infeasible; its reason names the sweep's own parameter
        if out.feasible.any():
            raise PipelineError("grade sweep: a plan was feasible without a zone exit")
        out = out.assign(reason=NO_SWEEP_EXIT)
    return out


def reoptimised_at_idle(models: dict, idle: dict[str, float], params: EcoCaccParams):
    """Eco-CACC re-optimised with the measured idle rate at rest, per vehicle type with one.

    Each type's convex model is wrapped in :class:`pipeline.eco_cacc.RestRateFuelModel`
    (equation 8 in motion, the idle rate for the steps at rest) and the job's grid
    optimised again: case 2 may choose another deceleration and throttle when waiting at
    the line costs less. Base and GLOSA do not depend on the fuel model, so their plans
    are the job's (priced in :func:`idle_sensitivity`).

    Returns
    -------
    pandas.DataFrame
        The ``eco_cacc_eval_idle`` rows: ``eco_cacc_eval``'s columns, Eco-CACC only,
        ``fuel_ml`` with the idle rate at rest, plus ``idle_lps``.
    """
    import pandas as pd

    from pipeline import eco_cacc

    frames = [_grid(params, models[vt][0], eco_cacc.RestRateFuelModel(models[vt][1], idle[vt]),
                    ("eco_cacc",)).assign(vehicle_type=vt, idle_lps=float(idle[vt]))
              for vt in sorted(set(models) & set(idle))]
    columns = [*eval_table_columns(), "idle_lps"]
    if not frames:
        return empty_frame(columns, ("vehicle_type", "strategy", "case", "reason"))
    return pd.concat(frames, ignore_index=True)[columns]


def empty_frame(columns, text_columns=()):
    """A frame with no rows and ``columns``: ``text_columns`` of dtype object, the others
    float (written with their table's DDL all the same)."""
    import pandas as pd

    return pd.DataFrame({c: pd.Series(dtype=object if c in text_columns else float)
                         for c in columns})


def _plans_differ(held, other):
    """Per row, whether two plans' deceleration or throttle differ (NaN equal to NaN): a
    boolean numpy array."""
    import numpy as np

    def differ(a, b):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return ~((a == b) | (np.isnan(a) & np.isnan(b)))

    return differ(held.decel_mps2, other.decel_mps2) | differ(held.throttle, other.throttle)


def idle_sensitivity(evaluation, models: dict, idle: dict[str, float], reoptimised=None):
    """Eco-CACC's saving with the time at rest charged the measured idle rate instead of
    a0, per vehicle type with an idle rate, versus and case ('all' first).

    Each plan's fuel becomes fuel_ml - 1000 (a0 - idle) rest_s; both strategies are summed
    over the approaches of ``eco_cacc_summary`` and the saving taken on the sums. With
    ``reoptimised``, Eco-CACC's plans re-optimised for that idle rate are summed over the
    same approaches (grouped by the held plan's case, as the summary) against the other
    strategy's priced plans.

    Parameters
    ----------
    evaluation : pandas.DataFrame
        ``eco_cacc_eval`` rows with ``rest_s``.
    models : dict
        Vehicle type -> (vehicle, convex model) (:func:`_vehicles_and_models`).
    idle : dict of str to float
        Vehicle type -> measured idle rate, L/s (:func:`_idle_rates`).
    reoptimised : pandas.DataFrame or None
        ``eco_cacc_eval_idle`` rows (:func:`reoptimised_at_idle`); None: the re-optimised
        columns are NULL.

    Returns
    -------
    pandas.DataFrame
        The ``eco_cacc_idle_sensitivity`` frame (columns of :data:`IDLE_DOC`).
    """
    import numpy as np
    import pandas as pd

    from pipeline.eco_cacc import REST_COLUMN

    rnd = provenance.round_sig
    keys = list(PAIR_KEYS)
    rows = []
    both, plan = ["fuel_ml", REST_COLUMN], []
    if reoptimised is not None:
        both, plan = [*both, "travel_time_s"], ["decel_mps2", "throttle"]
        if reoptimised.duplicated(keys).any():
            raise ValueError("reoptimised holds an approach more than once")
    for vt, versus, case, part in summary_parts(evaluation, sorted(set(models) & set(idle)),
                                                both, plan):
        a0 = float(models[vt][1].a0)
        sums = part[["fuel_ml_eco", "fuel_ml_other", f"{REST_COLUMN}_eco",
                     f"{REST_COLUMN}_other"]].to_numpy().sum(axis=0)
        fuel_eco, fuel_other, rest_eco, rest_other = (float(x) for x in sums)
        shift = 1000.0 * (a0 - idle[vt])
        eco_idle, other_idle = fuel_eco - shift * rest_eco, fuel_other - shift * rest_other
        row = {"vehicle_type": vt, "versus": versus, "case": case,
               "approaches": int(len(part)), "rest_s_eco": rnd(rest_eco),
               "rest_s_other": rnd(rest_other), "a0_lps": rnd(a0),
               "idle_lps": rnd(float(idle[vt])),
               "saving_pct": rnd(100.0 * (fuel_other - fuel_eco) / fuel_other),
               "saving_pct_idle": rnd(100.0 * (other_idle - eco_idle) / other_idle),
               "fuel_ml_eco_idle": rnd(eco_idle), "fuel_ml_other_idle": rnd(other_idle),
               "fuel_ml_eco_reoptimised": None, "plans_changed": None,
               "rest_s_eco_reoptimised": None, "stopping_eco_reoptimised": None,
               "mean_time_cost_s_reoptimised": None, "saving_pct_idle_reoptimised": None}
        if reoptimised is not None:
            again = part[keys].merge(
                reoptimised[reoptimised.feasible][[*keys, "fuel_ml", "decel_mps2", "throttle",
                                                   REST_COLUMN, "stops", "travel_time_s"]],
                on=keys, how="left")
            if len(again) == len(part) and again.fuel_ml.notna().all():
                eco_again = float(again.fuel_ml.to_numpy().sum())
                row.update({"fuel_ml_eco_reoptimised": rnd(eco_again),
                            "plans_changed": int(_plans_differ(part, again).sum()),
                            "rest_s_eco_reoptimised": rnd(float(again[REST_COLUMN].sum())),
                            "stopping_eco_reoptimised": int((again.stops > 0).sum()),
                            "mean_time_cost_s_reoptimised": rnd(float(np.mean(
                                again.travel_time_s.to_numpy()
                                - part.travel_time_s_other.to_numpy()))),
                            "saving_pct_idle_reoptimised":
                                rnd(100.0 * (other_idle - eco_again) / other_idle)})
        rows.append(row)
    return pd.DataFrame(rows, columns=list(IDLE_DOC))


def resampled_savings_pct(pairs, coefficients):
    """Saving % of Eco-CACC, 100 (other - eco) / other on the sums over ``pairs``
    (:func:`paired_plans` rows with the fuel basis), under each model of ``coefficients`` ((R, 3):
    a0 L/s, a1 L/(s kW), a2 L/(s kW^2)); (R,) array."""
    from pipeline.eco_cacc import FUEL_BASIS_COLUMNS

    sums = {side: pairs[[f"{c}_{side}" for c in FUEL_BASIS_COLUMNS]].to_numpy().sum(axis=0)
            for side in ("eco", "other")}
    fuel_eco, fuel_other = coefficients @ sums["eco"], coefficients @ sums["other"]
    return 100.0 * (fuel_other - fuel_eco) / fuel_other


def _interval_row(saving, confidence: float) -> dict:
    """Mean, SD (ddof 1) and percentile interval of resampled savings, rounded; no SD or
    interval from fewer than 2."""
    import numpy as np

    rnd = provenance.round_sig
    if len(saving) < 2:
        return {"boot_mean": rnd(float(saving.mean())) if len(saving) else None,
                "boot_se": None, "ci_low": None, "ci_high": None,
                "note": "fewer than 2 fitted resamples: no interval"}
    low, high = np.quantile(saving, [(1.0 - confidence) / 2, (1.0 + confidence) / 2])
    return {"boot_mean": rnd(float(saving.mean())), "boot_se": rnd(float(saving.std(ddof=1))),
            "ci_low": rnd(float(low)), "ci_high": rnd(float(high)), "note": HELD_PLANS_NOTE}


def saving_uncertainty(evaluation, resamples: dict, confidence: float = SAVING_CONFIDENCE):
    """The fuel saving of Eco-CACC on the summary's sums, under every resampled model.

    Each approach's plans stay as optimised for the fitted model; their fuel under a
    resampled model (a0, a1, a2) is (a0, a1, a2) . (fuel_ml_per_a0, _a1, _a2) (see
    :func:`pipeline.eco_cacc.plan_fuel_basis_ml`). Base and GLOSA do not depend on the
    model; a plan re-optimised for a resample would use no more Eco-CACC fuel (up to the
    grid refinement around that model's best deceleration), so each resample's saving here
    is at most, to that precision, the re-optimised one.

    Parameters
    ----------
    evaluation : pandas.DataFrame
        ``eco_cacc_eval`` rows with the fuel-basis columns.
    resamples : dict of str to numpy.ndarray
        Vehicle type -> (R, 3) resampled (a0, a1, a2) in L/s, L/(s kW), L/(s kW^2)
        (:func:`_convex_resamples`).
    confidence : float
        Level of the percentile interval.

    Returns
    -------
    pandas.DataFrame
        The ``eco_cacc_saving_uncertainty`` frame (columns of :data:`UNCERTAINTY_DOC`), one
        row per vehicle type with resamples, versus and case ('all' first), as
        eco_cacc_summary.
    """
    import pandas as pd

    from pipeline.eco_cacc import FUEL_BASIS_COLUMNS

    rows = []
    for vt, versus, case, part in summary_parts(evaluation, sorted(resamples),
                                                FUEL_BASIS_COLUMNS):
        saving = resampled_savings_pct(part, resamples[vt])
        rows.append({"vehicle_type": vt, "versus": versus, "case": case,
                     "approaches": int(len(part)), "confidence": confidence,
                     "n_resamples": int(len(saving)), **_interval_row(saving, confidence)})
    return pd.DataFrame(rows, columns=list(UNCERTAINTY_DOC))


def _round_frame(frame, digits: int = 12):
    out = frame.copy()
    for col in out.columns:
        if out[col].dtype.kind == "f":
            out[col] = [provenance.round_sig(float(x), digits) for x in out[col]]
    return out


def run_eco_cacc(db_path: Path, reports_dir: Path, config_path: Path | None = None,
                 force: bool = False) -> dict:
    """Run the eco-cacc job (calibrating first when the warehouse has no convex model)."""
    import pandas as pd

    from pipeline import eco_cacc

    started = time.perf_counter()
    db_path = warehouse_file(db_path)
    if config_path is None and (CONFIG_DIR / "eco_cacc.toml").exists():
        config_path = CONFIG_DIR / "eco_cacc.toml"
    params = load_params(EcoCaccParams, config_path)
    from pipeline.report import check_output_dirs
    check_output_dirs(db_path, reports_dir)  # before the build: a bad --db swaps nothing
    models = _vehicles_and_models(db_path, params.duckdb)
    calibrated_now = False
    if not models:
        from pipeline.calibration import run_calibrate
        print("eco-cacc: no calibrated convex models in the warehouse; running calibrate",
              file=sys.stderr)
        run_calibrate(None, Path(db_path), Path(reports_dir))
        calibrated_now = True
        models = _vehicles_and_models(db_path, params.duckdb)
    if not models:
        raise PipelineError(f"{db_path}: no convex fuel model per vehicle type to evaluate")
    inputs = {vt: repr((v, m)) for vt, (v, m) in sorted(models.items())}
    resamples = {vt: r for vt, r in _convex_resamples(db_path, params.duckdb).items()
                 if vt in models}
    derived_inputs = {f"convex resamples: {vt}": repr(r.tolist())
                       for vt, r in sorted(resamples.items())}
    idle = {vt: r for vt, r in _idle_rates(db_path, params.duckdb).items() if vt in models}
    derived_inputs.update({f"idle rate: {vt}": repr(r) for vt, r in sorted(idle.items())})
    key = provenance.build_key(JOB, {**inputs, **derived_inputs}, params_as_dict(params),
                               {"db": str(Path(db_path).resolve()),
                                "reports": str(Path(reports_dir).resolve())},
                               sources=CODE_SOURCES)
    stamp_path = Path(db_path).with_name(Path(db_path).name + f".{JOB}.stamp")
    stamp = provenance.up_to_date_stamp(stamp_path, key, [Path(reports_dir) / "eco_cacc.md"],
                                        Path(reports_dir) / "manifest.json", JOB)
    # a warehouse rebuilt (or replaced) since the stamp no longer holds this job's tables
    if not force and stamp and not calibrated_now and _holds_outputs(db_path, params.duckdb):
        print("eco-cacc: up to date (models, resamples, idle rates, parameters and code "
              "unchanged)", file=sys.stderr)
        return stamp
    # no stamp while rebuilding (as calibrate): a run killed after the swap is a rebuild,
    # never "up to date" over the tables of a different grid
    stamp_path.unlink(missing_ok=True)

    frames, profiles = [], []
    timings = {}
    for vt, (vehicle, model) in sorted(models.items()):
        t0 = time.perf_counter()
        grid = _grid(params, vehicle, model)
        timings[f"grid_{vt}_s"] = round(time.perf_counter() - t0, 3)
        timings[f"grid_{vt}_approaches"] = int(len(grid))
        frames.append(grid.assign(vehicle_type=vt))
        for ttg in params.profile_times_to_green_s:
            for strategy in eco_cacc.STRATEGIES:
                approach = eco_cacc.Approach(params.profile_speed_kmh, ttg, params.profile_d_up_m,
                                             d_down_m=params.d_down_m or None,
                                             speed_limit_kmh=params.speed_limit_kmh,
                                             grade=params.grade)
                res = eco_cacc.evaluate_approach(vehicle, model, approach, strategy,
                                                 settings=params.advisor_settings())
                if not res.feasible:
                    continue
                prof = res.profile.to_frame()
                prof.insert(0, "step", range(len(prof)))
                profiles.append(prof.assign(vehicle_type=vt, strategy=strategy,
                                            initial_speed_kmh=params.profile_speed_kmh,
                                            time_to_green_s=ttg, d_up_m=params.profile_d_up_m,
                                            case=res.case))
    evaluation = pd.concat(frames, ignore_index=True)
    evaluation = evaluation[eval_table_columns()]
    t0 = time.perf_counter()
    at_idle = reoptimised_at_idle(models, idle, params)
    timings["reoptimised_at_idle_s"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    by_grade = grade_sweep_evaluation(models, params)
    timings["grade_sweep_s"] = round(time.perf_counter() - t0, 3)
    savings = saving_frame(evaluation)
    # (none when every profile approach is infeasible, e.g. a grade the exit cannot climb)
    profile = (pd.concat(profiles, ignore_index=True)[list(PROFILE_DOC)] if profiles
               else empty_frame(PROFILE_DOC, ("vehicle_type", "strategy", "case")))
    with atomic_build(Path(db_path), params.duckdb, keep_existing=True) as build:
        con = build.con
        con.execute((SQL_DIR / "macros.sql").read_text())
        write_frame(con, "eco_cacc_eval", _round_frame(evaluation), EVAL_DDL,
               "Eco-CACC, base driver and GLOSA over a grid of approaches per vehicle type; "
               "every strategy covers the same zone d_up + d_down.", EVAL_DOC)
        write_frame(con, "eco_cacc_eval_idle", _round_frame(at_idle),
                    EVAL_DDL + ", idle_lps DOUBLE",
                    "Eco-CACC re-optimised on eco_cacc_eval's grid with each type's measured "
                    "idle rate charged at rest instead of a0 (equation 8 in motion).",
                    EVAL_IDLE_DOC)
        write_frame(con, "eco_cacc_saving", _round_frame(savings),
               "vehicle_type VARCHAR, initial_speed_kmh DOUBLE, time_to_green_s DOUBLE, "
               "d_up_m DOUBLE, versus VARCHAR, fuel_ml_eco DOUBLE, fuel_ml_other DOUBLE, "
               "saving_pct DOUBLE, time_cost_s DOUBLE",
               "Fuel saving and time cost of Eco-CACC against base and GLOSA per approach.",
               SAVING_DOC)
        write_frame(con, "eco_cacc_profile", _round_frame(profile),
               "vehicle_type VARCHAR, strategy VARCHAR, initial_speed_kmh DOUBLE, "
               "time_to_green_s DOUBLE, d_up_m DOUBLE, \"case\" VARCHAR, step INTEGER, "
               "time_s DOUBLE, distance_m DOUBLE, speed_kmh DOUBLE, accel_mps2 DOUBLE, "
               "fuel_rate_lps DOUBLE",
               f"Speed profiles (0.1 s steps) of arrival speed {params.profile_speed_kmh:g} km/h, "
               f"d_up {params.profile_d_up_m:g} m and times to green "
               f"{', '.join(f'{t:g}' for t in params.profile_times_to_green_s)} s, every "
               "strategy and vehicle type.", PROFILE_DOC)
        con.execute(summary_sql("eco_cacc_summary", "eco_cacc_eval"))
        comment_table(con, "main.eco_cacc_summary",
                      "Summed fuel of Eco-CACC against base and GLOSA per vehicle type, overall "
                      "and per Eco-CACC case, over the approaches of eco_cacc_eval feasible for "
                      "both (those of eco_cacc_saving).",
                      SUMMARY_DOC)
        sweep = params.grade_sweep
        write_frame(con, "eco_cacc_eval_grade", _round_frame(by_grade), EVAL_DDL,
                    "Every strategy on the simulator study's roads: grades "
                    f"{', '.join(f'{g:g}' for g in sweep.grades) or '(none)'} at a "
                    f"{sweep.speed_limit_kmh:g} km/h limit (the grade_sweep parameters), one "
                    "zone for every vehicle type and grade.", EVAL_GRADE_DOC)
        con.execute(summary_sql("eco_cacc_grade_summary", "eco_cacc_eval_grade", by_grade=True))
        comment_table(con, "main.eco_cacc_grade_summary",
                      "eco_cacc_summary of the grade sweep (eco_cacc_eval_grade), per vehicle "
                      "type and grade.", GRADE_SUMMARY_DOC)
        write_frame(con, "eco_cacc_saving_uncertainty",
                    saving_uncertainty(evaluation, resamples), UNCERTAINTY_DDL,
                    "The saving of eco_cacc_summary under each resampled convex model of the "
                    "calibration (fuel_model_convex_resamples), the plans held: how much the "
                    "fuel model's uncertainty moves it.", UNCERTAINTY_DOC)
        write_frame(con, "eco_cacc_idle_sensitivity",
                    idle_sensitivity(evaluation, models, idle, at_idle), IDLE_DDL,
                    "The saving of eco_cacc_summary with each plan's time at rest charged the "
                    "measured idle rate instead of the model's a0.", IDLE_DOC)
        synthetic = con.execute("SELECT any_value(synthetic_sample) FROM calibration_run"
                                ).fetchall()[0][0] if _has_table(con, "calibration_run") else None
    section = {"job": JOB, "synthetic_sample": bool(synthetic), "models": inputs,
               "inputs_sha256": {**{f"fuel model and vehicle: {vt}":
                                    provenance.text_sha256(text) for vt, text in inputs.items()},
                                 **{name: provenance.text_sha256(text)
                                    for name, text in derived_inputs.items()}},
               "parameters": params_as_dict(params),
               "code_version": provenance.git_commit(),
               "code_sha256": provenance.code_hash(CODE_SOURCES),
               "packages": provenance.package_versions(), "python": sys.version.split()[0],
               "rows": {"eco_cacc_eval": int(len(evaluation)),
                        "eco_cacc_profile": int(len(profile))}}
    from pipeline.report import staged_reports
    from pipeline.report.eco_cacc import write_eco_cacc_report
    with staged_reports(Path(reports_dir)) as staged:
        write_eco_cacc_report(Path(db_path), staged.path, section)
    timings["total_s"] = round(time.perf_counter() - started, 3)
    provenance.write_json(stamp_path, {"build_key": key, "timings": timings,
                                       "outputs": [str(p) for p in staged.written]})
    provenance.write_json(Path(db_path).parent / "eco_cacc_timings.json", timings)
    return section


def summary_sql(table: str, source: str, by_grade: bool = False) -> str:
    """SQL creating ``main.table``: the summed fuel of Eco-CACC against base and GLOSA over
    the approaches of the evaluation table ``main.source`` feasible for both, per vehicle
    type (and grade, ``by_grade``) and versus, overall ('all') and per Eco-CACC case."""
    grade = "grade, " if by_grade else ""
    same_grade = "\n     AND o.grade = e.grade" if by_grade else ""
    return f"""
CREATE OR REPLACE TABLE main.{table} AS
WITH plans AS (
    SELECT * FROM main.{source} WHERE feasible
),
paired AS (
    SELECT e.vehicle_type, {'e.grade, ' if by_grade else ''}o.strategy AS versus, e."case",
           e.fuel_ml AS fuel_ml_eco, o.fuel_ml AS fuel_ml_other,
           e.travel_time_s - o.travel_time_s AS time_cost_s,
           e.stops AS stops_eco, o.stops AS stops_other
    FROM plans AS e
    JOIN plans AS o
      ON o.vehicle_type = e.vehicle_type AND o.strategy IN ('base', 'glosa')
     AND o.initial_speed_kmh = e.initial_speed_kmh AND o.time_to_green_s = e.time_to_green_s
     AND o.d_up_m = e.d_up_m AND o.d_down_m = e.d_down_m{same_grade}
    WHERE e.strategy = 'eco_cacc'
),
final AS (
    SELECT vehicle_type, {grade}versus,
           CASE WHEN GROUPING("case") = 1 THEN 'all' ELSE "case" END AS "case",
           count(*) AS approaches,
           round_sig(sum(fuel_ml_eco), 12) AS fuel_ml_eco,
           round_sig(sum(fuel_ml_other), 12) AS fuel_ml_other,
           round_sig(100.0 * (sum(fuel_ml_other) - sum(fuel_ml_eco)) / sum(fuel_ml_other), 12)
               AS saving_pct,
           round_sig(avg(time_cost_s), 12) AS mean_time_cost_s,
           count(*) FILTER (WHERE stops_eco > 0) AS stopping_eco,
           count(*) FILTER (WHERE stops_other > 0) AS stopping_other
    FROM paired
    GROUP BY GROUPING SETS ((vehicle_type, {grade}versus, "case"), (vehicle_type, {grade}versus))
)
SELECT * FROM final ORDER BY vehicle_type, {grade}versus, "case" = 'all' DESC, "case"
"""


SUMMARY_DOC = {
    "vehicle_type": "Vehicle type.", "versus": "base or glosa.",
    '"case"': "Eco-CACC case of the approaches summed ('all' = every case).",
    "approaches": "Approaches feasible for both strategies.",
    "fuel_ml_eco": "Summed Eco-CACC fuel, mL.", "fuel_ml_other": "Summed fuel of the other, mL.",
    "saving_pct": "100 * (other - eco) / other on the sums.",
    "mean_time_cost_s": "Mean Eco-CACC travel time minus the other's, s.",
    "stopping_eco": "Approaches whose Eco-CACC plan comes to a full stop (case 2 may "
                    "choose a stop when it costs least fuel).",
    "stopping_other": "Approaches where the other strategy stops.",
}

GRADE_SUMMARY_DOC = {"vehicle_type": SUMMARY_DOC["vehicle_type"],
                     "grade": "Road grade of the approaches, rise/run (grade_sweep grades).",
                     **SUMMARY_DOC}


def _has_table(con, name: str) -> bool:
    return bool(con.execute("SELECT count(*) FROM duckdb_tables() WHERE schema_name = 'main' "
                            "AND table_name = ?", [name]).fetchall()[0][0])
