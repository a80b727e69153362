"""The calibrate job: ingest -> clean -> power -> split -> fit -> metrics -> report."""

from __future__ import annotations

import math
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline import clean_store, ingest, physics, provenance
from pipeline import fuel_model as fm
from pipeline.config import (
    CONFIG_DIR,
    DEFAULT_RAW_DIR,
    SAMPLE_DIR,
    SAMPLE_MARKER,
    SQL_DIR,
    CalibrationParams,
    DuckDBSettings,
    load_params,
    params_as_dict,
)
from pipeline.progress import Progress
from pipeline.provenance import round_sig

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

    from pipeline import fit_pass, ingest_clean

from pipeline.warehouse import (
    PipelineError,
    atomic_build,
    parse_model,
    path_literal,
    run_model,
    set_variables,
    warehouse_file,
    write_frame,
)

JOB = "calibrate"
CONTRACT_TABLES = ("bus_log_clean", "bus_log_rejects", "vehicle", "trip_split", "fuel_lag_scan",
                   "fuel_model", "fuel_model_opmode", "fuel_model_metrics", "fuel_model_a2_sweep",
                   "calibration_file_counts", "calibration_component", "calibration_run",
                   "calibration_figure_bins", "calibration_figure_sample",
                   "calibration_example_trip", "calibration_bus_samples", "fuel_model_unfitted",
                   "fuel_model_trip_metrics", "fuel_model_coefficient_se",
                   "fuel_model_comparison", "fuel_model_a2_bootstrap",
                   "fuel_model_convex_bootstrap", "fuel_model_convex_resamples",
                   "calibration_trip_moments", "trip_operations")
MODELS = ("convex", "unconstrained", "linear", "opmode")
CODE_SOURCES = ("pipeline/__init__.py", "pipeline/calibration.py", "pipeline/config.py",
                "pipeline/fuel_model.py", "pipeline/ingest.py", "pipeline/physics.py",
                "pipeline/provenance.py", "pipeline/warehouse.py", "pipeline/report/__init__.py",
                "pipeline/clean.py", "pipeline/clean_store.py", "pipeline/ingest_clean.py",
                "pipeline/fit_pass.py",
                "pipeline/progress.py", "pipeline/stats.py",
                "pipeline/report/calibration.py", "pipeline/sample_data/bus.py",
                "sql/macros.sql", "sql/staging", "sql/intermediate", "sql/marts")
"""The code that decides the calibration's outputs (its build key and manifest hash)."""


@dataclass(frozen=True)
class RawSource:
    """Where the job reads from and whether that is the synthetic sample."""

    raw_dir: Path
    synthetic: bool


def resolve_bus_source(raw_dir: Path | None) -> RawSource:
    """The raw directory to calibrate from; the bundled sample when none is given and
    ``data_raw/bus/`` is empty (generated on first use).

    Raises
    ------
    PipelineError
        A user-given raw directory has no bus log files.
    """
    if raw_dir is None:
        if ingest.bus_files(DEFAULT_RAW_DIR):
            return RawSource(DEFAULT_RAW_DIR, (DEFAULT_RAW_DIR / SAMPLE_MARKER).exists())
        if not (SAMPLE_DIR / SAMPLE_MARKER).exists():
            from pipeline.sample_data import ensure_bundled_sample
            ensure_bundled_sample(SAMPLE_DIR, "bus")
        return RawSource(SAMPLE_DIR, True)
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise PipelineError(f"{raw_dir}: raw directory not found")
    if not ingest.bus_files(raw_dir):
        raise PipelineError(f"{raw_dir / 'bus'}: no bus log files (*.csv, *.parquet)")
    return RawSource(raw_dir, (raw_dir / SAMPLE_MARKER).exists())


def _display(path: Path, raw_dir: Path) -> str:
    return str(path.relative_to(raw_dir))


def sql_variables(params: CalibrationParams) -> dict:
    """The parameters the SQL models read with ``getvariable``."""
    return {"max_speed_kmh": params.max_speed_kmh, "max_fuel_rate_lps": params.max_fuel_rate_lps,
            "max_abs_accel_mps2": params.max_abs_accel_mps2,
            "gap_s": params.gap_s, "gps_jump_m": params.gps_jump_m,
            "altitude_median_window": params.altitude_median_window,
            "grade_window_m": params.grade_window_m, "grade_min_span_m": params.grade_min_span_m,
            "max_abs_grade": params.max_abs_grade, "max_lag_s": params.max_lag_s,
            "calibration_fraction": params.calibration_fraction, "split_salt": params.split_salt,
            "default_fuel_density_kg_per_l": params.default_fuel_density_kg_per_l}


def register_macros(con) -> None:
    """Create the SQL macros: shared ones from sql/macros.sql, equations from Python."""
    con.execute((SQL_DIR / "macros.sql").read_text())
    args = ("speed_kmh, accel_mps2, grade, mass_kg, drag_coefficient, frontal_area_m2, cr0, "
            "cr1, cr2, driveline_efficiency, altitude_factor, rotational_mass_factor")
    con.execute(f"CREATE OR REPLACE MACRO tractive_power_kw({args}) AS "
                f"{physics.tractive_power_sql(vehicle_prefix='')}")
    con.execute(fm.opmode_macro_sql())
    con.execute(fm.vt_cpfm_macro_sql())


def prepare_connection(con, params: CalibrationParams, vehicles_path: Path) -> None:
    """Macros, parameters and the vehicle catalog on a connection (the build's, or a
    cleaning worker's).

    Raises
    ------
    ingest.InputError
        The vehicle catalog is missing or invalid.
    """
    register_macros(con)
    set_variables(con, sql_variables(params))
    ingest.create_raw_vehicle_view(con, vehicles_path, "vehicles.csv")
    ingest.check_vehicle_numbers(con, "vehicles.csv")
    try:
        _run(con, "staging/01_stg_vehicle.sql")
    except PipelineError as exc:
        raise ingest.InputError(f"vehicles.csv: {exc}") from exc


_WORKER: dict = {}
"""Per worker process: its DuckDB connection (set by :func:`start_worker`)."""


def start_worker(duckdb: DuckDBSettings, temp_dir: str, prepare=None,
                 prepare_args: tuple = ()) -> None:
    """Initialise a worker process: one single-threaded in-memory DuckDB with its share of
    the memory limit, prepared by ``prepare(con, *prepare_args)``."""
    import os

    from pipeline.warehouse import connect

    workers = max(1, int(duckdb.threads))
    # a spill directory per worker: DuckDB instances must not share temporary files
    share = DuckDBSettings(memory_limit=_share_of(duckdb.memory_limit, workers), threads=1,
                           temp_directory=str(Path(temp_dir) / f"worker-{os.getpid()}"))
    con = connect(":memory:", share)
    if prepare is not None:
        prepare(con, *prepare_args)
    _WORKER["con"] = con


@contextmanager
def worker_pool(duckdb: DuckDBSettings, temp_dir: str, raw_bytes: int, prepare=None,
                prepare_args: tuple = ()):
    """A pool of ``duckdb.threads`` worker processes (spawned: no DuckDB state is forked;
    started on first use; each runs :func:`start_worker`), or None when one process is
    enough (one thread, or less than ``PARALLEL_MIN_BYTES`` of raw files)."""
    from pipeline.ingest_clean import PARALLEL_MIN_BYTES

    workers = max(1, int(duckdb.threads))
    if workers == 1 or raw_bytes < PARALLEL_MIN_BYTES:
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=workers,
                               mp_context=multiprocessing.get_context("spawn"),
                               initializer=start_worker,
                               initargs=(duckdb, temp_dir, prepare, prepare_args))
    try:
        yield pool
    finally:
        pool.shutdown(cancel_futures=True)


def worker_connection():
    """The worker's connection (see :func:`start_worker`)."""
    return _WORKER["con"]


def _share_of(limit: str, parts: int) -> str:
    """A DuckDB memory limit ('3GB', '80%', ...; see ``config.memory_limit_mib``) divided by
    ``parts``, in MiB (at least 64)."""
    from pipeline.config import memory_limit_mib

    return f"{max(64, int(memory_limit_mib(limit) / parts))}MiB"


def _run(con, relative: str) -> int:
    model = parse_model(SQL_DIR / relative)
    return run_model(con, model)


CLEAN_CODE = ("pipeline/ingest.py", "pipeline/ingest_clean.py", "pipeline/clean.py",
              "pipeline/clean_store.py", "pipeline/physics.py", "pipeline/fuel_model.py",
              "pipeline/warehouse.py", "sql/macros.sql", "sql/staging")
"""The code that decides a file's clean rows (part of its store key)."""
CLEAN_PARAMS = ("max_speed_kmh", "max_fuel_rate_lps", "max_abs_accel_mps2", "gap_s",
                "gps_jump_m", "altitude_median_window", "grade_window_m", "grade_min_span_m",
                "max_abs_grade", "max_lag_s", "default_fuel_density_kg_per_l")
"""Every parameter the cleaning reads (its SQL variables included): part of the store key.
A test checks that each variable the staging SQL reads is listed."""


def clean_digest(params: CalibrationParams) -> str:
    """What, besides a file's own content and name and its buses' catalog rows, decides its
    clean rows: the cleaning code and the cleaning parameters."""
    import hashlib
    import json

    text = json.dumps({"code": provenance.code_hash(CLEAN_CODE),
                       "params": {k: getattr(params, k) for k in CLEAN_PARAMS}}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def clean_settings(params: CalibrationParams) -> ingest_clean.CleanSettings:
    """The cleaning parameters of a run."""
    from pipeline import ingest_clean

    return ingest_clean.CleanSettings(
        gap_s=params.gap_s, gps_jump_m=params.gps_jump_m,
        altitude_median_window=params.altitude_median_window,
        grade_window_m=params.grade_window_m, grade_min_span_m=params.grade_min_span_m,
        max_abs_grade=params.max_abs_grade, max_lag_s=params.max_lag_s)


LAG_SCAN_DOC = {
    "bus_id": "Bus identifier.",
    "lag_s": "Candidate lag of the fuel sensor behind power, s.",
    "correlation": "Pearson correlation of fuel rate at t + lag_s with max(P(t), 0).",
    "n": "Number of sample pairs (calibration trips only).",
    "chosen": "True for the lag used for this bus.",
}


def lag_scan(entries: list[clean_store.ComponentEntry], max_lag_s: int,
             calibration_trips: set[tuple[str, str]]) -> pd.DataFrame:
    """Fuel-sensor lag scan per bus from the components' per-trip moments, on the
    calibration trips alone (the lag is a fitted parameter: validation trips take no part
    in choosing it). The lag with the highest correlation (rounded to 12 digits; the
    smallest lag on a tie) is chosen.

    Parameters
    ----------
    calibration_trips : (bus_id, trip_id) of the calibration trips (``trip_split``).
    """
    import numpy as np
    import pandas as pd

    from pipeline import clean

    pooled: dict[str, list[np.ndarray]] = {}
    for e in entries:
        for bus, per_trip in e.lag_moments.items():
            pooled.setdefault(bus, []).extend(
                table[:max_lag_s + 1] for trip, table in per_trip.items()
                if (bus, trip) in calibration_trips)
    rows = []
    for bus in sorted(pooled):
        # (trips, lags, clean.LAG_MOMENT_FIELDS): [n, mean_p, mean_f, c_pp, c_pf, c_ff]
        tables = (np.stack(pooled[bus]) if pooled[bus]
                  else np.full((0, max_lag_s + 1, len(clean.LAG_MOMENT_FIELDS)), np.nan))
        scan = []
        for lag in range(max_lag_s + 1):
            a = tables[:, lag, :]
            a = a[~np.isnan(a[:, 0])]
            m = None
            if len(a):
                # every trip's pairs at this lag, pooled at once
                com = np.stack([a[:, 3], a[:, 4], a[:, 4], a[:, 5]], axis=1).reshape(-1, 2, 2)
                m = fm.pool_moments(a[:, 0], a[:, 1:3], com)
            corr = None
            if m is not None and m.comoment[0, 0] > 0 and m.comoment[1, 1] > 0:
                corr = round_sig(float(m.comoment[0, 1]
                                       / (m.comoment[0, 0] * m.comoment[1, 1]) ** 0.5))
            scan.append((lag, corr, m.n if m else 0))
        finite = [(c, -lag) for lag, c, _ in scan if c is not None]
        best = -max(finite)[1] if finite else 0
        rows += [{"bus_id": bus, "lag_s": lag, "correlation": c, "n": n, "chosen": lag == best}
                 for lag, c, n in scan]
    return pd.DataFrame(rows)


def trip_summary(entries: list[clean_store.ComponentEntry]) -> pd.DataFrame:
    """Clean samples and first/last time of every trip (the input of the split)."""
    import pandas as pd

    rows = [t for e in entries for t in e.trips]
    return pd.DataFrame(rows, columns=["bus_id", "trip_id", "n_samples", "t0", "t1"])


def check_trips_disjoint(entries: list[clean_store.ComponentEntry]) -> None:
    """A bus drives one trip at a time: its trips' time spans must not overlap.

    Raises
    ------
    ingest.InputError
        Two trips of a bus overlap (typically a log file copied under another name, whose
        rows would otherwise count twice and could land on both sides of the split).
    """
    files_of: dict[tuple, list[str]] = {}
    for e in entries:
        for f in e.files:
            for bus, trip in f["trip_keys"]:
                files_of.setdefault((bus, trip), []).append(f["source_file"])
    by_bus: dict[str, list[tuple]] = {}
    for e in entries:
        for bus, trip, _, t0, t1 in e.trips:
            by_bus.setdefault(bus, []).append((t0, t1, trip))
    for bus, spans in sorted(by_bus.items()):
        spans.sort()
        for (_, a1, ta), (b0, _, tb) in zip(spans, spans[1:], strict=False):
            if b0 < a1:
                fa = ", ".join(sorted(set(files_of.get((bus, ta), ["?"]))))
                fb = ", ".join(sorted(set(files_of.get((bus, tb), ["?"]))))
                when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(b0))
                raise ingest.InputError(
                    f"bus {bus}: trips '{ta}' ({fa}) and '{tb}' ({fb}) overlap in time "
                    f"(from {when}); a bus drives one trip at a time (a file copied under "
                    "another name?)")


def file_counts(entries: list[clean_store.ComponentEntry]) -> pd.DataFrame:
    """Raw, clean and quarantined rows per raw file (checked to add up)."""
    import pandas as pd

    from pipeline import ingest_clean

    ingest_clean.check_counts(entries)
    rows = [{k: f[k] for k in ("source_file", "raw_rows", "clean_rows", "rejected_rows")}
            for e in entries for f in e.files]
    return pd.DataFrame(rows).sort_values("source_file", ignore_index=True)


def _parquet_list(paths: list[Path]) -> str:
    return "[" + ", ".join(path_literal(p) for p in paths) + "]"


def stored_rows_sql(con, cache_dir: Path, entries: list[clean_store.ComponentEntry],
                    kind: str) -> str:
    """SELECT of the live stored rows (``kind`` clean or rejects): batch files whose every
    component is live are read whole, others filtered by main.calibration_component."""
    import pyarrow.parquet as pq

    attr = "clean_batch" if kind == "clean" else "rejects_batch"
    live = {}
    for e in entries:
        live.setdefault(getattr(e, attr), set()).add(e.key)
    whole, partial = [], []
    for name, keys in sorted(live.items()):
        table = pq.read_table(cache_dir / name, columns=["component"])
        stored = set(table.column("component").unique().to_pylist())
        (whole if stored <= keys else partial).append((cache_dir / name).resolve())
    parts = []
    if whole:
        parts.append(f"SELECT * FROM read_parquet({_parquet_list(whole)})")
    if partial:
        parts.append(f"SELECT * FROM read_parquet({_parquet_list(partial)}) SEMI JOIN "
                     "main.calibration_component USING (component)")
    return "\n    UNION ALL\n    ".join(parts)


COMPONENT_DOC = {
    "component": "Key of a set of raw files cleaned together (files sharing a trip).",
    "n_files": "Raw files in the component.",
    "clean_batch": "Parquet file of data_clean/calibration_cache/ holding its clean rows.",
}


def _calibration_trips(trip_moments: list[dict]) -> pd.DataFrame:
    """The evaluation pass's per-trip sums of the calibration trips, as a frame."""
    import pandas as pd

    from pipeline import fit_pass

    trips = pd.DataFrame(trip_moments, columns=list(fit_pass.TRIP_MOMENT_COLUMNS))
    return trips[trips["split"] == "calibration"]


def _scope_trip_cross(trips: pd.DataFrame, scope: str, scope_id: str,
                      vehicle_type: dict[str, str], power_scale_kw: float):
    """A scope's calibration trips (frame rows, sorted by bus and trip) and their raw
    cross-products of (1, z, z^2, y), (G, 4, 4)."""
    mine = trips[trips["bus_id"] == scope_id] if scope == "bus" else \
        trips[trips["bus_id"].map(vehicle_type) == scope_id]
    cross = fm.vt_cpfm_cross_products(
        *(mine[c].to_numpy() for c in ("n", "sum_p", "sum_p2", "sum_p3", "sum_p4", "sum_y",
                                       "sum_yp", "sum_yp2", "sum_yy")), power_scale_kw)
    return mine, cross


def fit_scope_groups(groups: list[dict]) -> list[tuple[str, str, list[dict]]]:
    """(scope, scope_id, its moment groups) for every bus, then every vehicle type."""
    scopes = [("bus", b, [g for g in groups if g["bus_id"] == b])
              for b in sorted({g["bus_id"] for g in groups})]
    return scopes + [("vehicle_type", t, [g for g in groups if g["vehicle_type"] == t])
                     for t in sorted({g["vehicle_type"] for g in groups})]


def _pool(records: list[dict]) -> fm.Moments | None:
    parts = [r["moments"] for r in records]
    return fm.combine_moments(parts) if parts else None


def fit_scopes(groups: list[dict], lags: dict[str, int], params: CalibrationParams
               ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Fit every model per bus and per vehicle type from the moment groups.

    Parameters
    ----------
    groups : records of :func:`pipeline.fit_pass.fit_moment_groups` (bus_id, vehicle_type,
        split, opmode, moments of (z, z^2, y)).

    Returns
    -------
    (fuel_model, fuel_model_a2_sweep, fuel_model_opmode, fuel_model_unfitted) frames. A
    scope with fewer than ``params.min_fit_samples`` calibration samples, or whose fit is
    not identifiable (all power one value, P+ on two values only), is not fitted: it is a
    row of ``fuel_model_unfitted`` with the reason, and every other scope is fitted as
    usual (one idle-only bus does not stop a fleet's calibration).

    Raises
    ------
    PipelineError
        No scope at all could be fitted.
    """
    import pandas as pd

    models, sweeps, opmodes, unfitted = [], [], [], []
    scale = params.power_scale_kw
    for scope, scope_id, g in fit_scope_groups(groups):
        cal_groups = [r for r in g if r["split"] == "calibration"]
        cal = _pool(cal_groups)
        val = _pool([r for r in g if r["split"] == "validation"])
        n_cal = cal.n if cal is not None else 0
        lag = lags.get(scope_id) if scope == "bus" else None
        try:
            if n_cal < params.min_fit_samples:
                raise ValueError(f"{n_cal} calibration samples with aligned fuel, fewer than "
                                 f"min_fit_samples = {params.min_fit_samples}")
            unconstrained = fm.unconstrained_fit(cal, scale)
            sweep = fm.convex_sweep(cal, val, params.a2_grid, scale, params.a2_rmse_tolerance,
                                    least_squares_a2=unconstrained.a2)
            fitted = {"convex": next(p for p in sweep if p.chosen).model,
                      "unconstrained": unconstrained, "linear": fm.linear_fit(cal, scale)}
        except ValueError as exc:
            unfitted.append({"scope": scope, "scope_id": scope_id, "n_calibration": n_cal,
                             "lag_s": lag, "reason": str(exc)})
            continue
        for name in MODELS[:3]:
            m = fitted[name]
            models.append({"scope": scope, "scope_id": scope_id, "model": name,
                           "a0": round_sig(m.a0), "a1": round_sig(m.a1), "a2": round_sig(m.a2),
                           "n_calibration": cal.n, "lag_s": lag})
        models.append({"scope": scope, "scope_id": scope_id, "model": "opmode", "a0": None,
                       "a1": None, "a2": None, "n_calibration": cal.n, "lag_s": lag})
        for p in sweep:
            sweeps.append({"scope": scope, "scope_id": scope_id, "a2": round_sig(p.a2),
                           "a0": round_sig(p.model.a0), "a1": round_sig(p.model.a1),
                           "calibration_r2": round_sig(p.calibration_r2),
                           "calibration_rmse_mls": round_sig(p.calibration_rmse_lps * 1000),
                           "r2": round_sig(p.validation_r2),
                           "rmse_mls": round_sig(p.validation_rmse_lps * 1000),
                           "chosen": p.chosen, "source": p.source})
        for mode in sorted({r["opmode"] for r in cal_groups}):
            pooled = _pool([r for r in cal_groups if r["opmode"] == mode])
            opmodes.append({"scope": scope, "scope_id": scope_id, "opmode": int(mode),
                            "n_calibration": pooled.n,
                            "fuel_rate_lps": round_sig(float(pooled.mean[-1]))})
        opmodes.append({"scope": scope, "scope_id": scope_id, "opmode": -1,
                        "n_calibration": cal.n, "fuel_rate_lps": round_sig(float(cal.mean[-1]))})
    if not models:
        first = unfitted[0] if unfitted else None
        raise PipelineError("no bus or vehicle type could be fitted" + (
            f" ({first['scope']} {first['scope_id']}: {first['reason']})" if first else ""))
    return (pd.DataFrame(models), pd.DataFrame(sweeps), pd.DataFrame(opmodes),
            pd.DataFrame(unfitted, columns=list(UNFITTED_DOC)))


COEFFICIENT_SE_CONFIDENCE = 0.95


def coefficient_uncertainty(groups: list[dict], trip_moments: list[dict], models: pd.DataFrame,
                            params: CalibrationParams) -> pd.DataFrame:
    """Standard errors and confidence intervals of every fitted polynomial coefficient.

    Per estimated coefficient: the ordinary least-squares error (rows independent); the
    cluster-robust ones with the calibration trips as clusters, which allow any
    correlation among one trip's 1 Hz samples: CR1 (as Stata and statsmodels compute it)
    and CR2 with Bell-McCaffrey degrees of freedom (:func:`fuel_model.cr2_covariance`);
    for a vehicle type, CR1 and CR2 with its buses as clusters. The interval is estimate +/-
    t(df_BM) times the CR2 error. A coefficient fixed before the fit (the convex model's
    a2, chosen by the sweep; the linear model's a2 = 0) has no error, and the others' are
    conditional on it. A fixed-a2 fit whose a0 or a1 sits at its bound 0 has none either
    (the least-squares errors do not apply at a bound).

    Parameters
    ----------
    groups : the fit's moment groups (:func:`pipeline.fit_pass.fit_moment_groups`).
    trip_moments : per-trip sums of the evaluation pass (``fit_pass.TRIP_MOMENT_COLUMNS``).
    models : the ``fuel_model`` frame (:func:`fit_scopes`).
    params : calibration parameters (``power_scale_kw``).

    Returns
    -------
    The ``fuel_model_coefficient_se`` frame (columns of :data:`COEFFICIENT_SE_DOC`).
    """
    import numpy as np
    import pandas as pd

    scale = params.power_scale_kw
    vehicle_type = {g["bus_id"]: g["vehicle_type"] for g in groups}
    trips = _calibration_trips(trip_moments)
    fitted = {(r.scope, r.scope_id, r.model): r for r in models.itertuples()}
    rows = []
    for scope, scope_id, g in fit_scope_groups(groups):
        if (scope, scope_id, "convex") not in fitted:
            continue
        cal = _pool([r for r in g if r["split"] == "calibration"])
        mine, cross = _scope_trip_cross(trips, scope, scope_id, vehicle_type, scale)
        # a pooled scope's buses as clusters too (trip records come sorted by bus)
        bus = mine["bus_id"].to_numpy()
        firsts = np.flatnonzero(np.append(True, bus[1:] != bus[:-1])) if len(bus) else bus
        bus_cross = (np.add.reduceat(cross, firsts, axis=0) if scope != "bus" and len(bus)
                     else None)
        for name in ("convex", "unconstrained", "linear"):
            r = fitted[(scope, scope_id, name)]
            model = fm.QuadraticFuelModel(float(r.a0), float(r.a1), float(r.a2))
            a2_fixed = name != "unconstrained"
            at_bound = a2_fixed and (model.a0 <= 0.0 or model.a1 <= 0.0)
            cov = by_bus = problem = None
            if not at_bound:
                try:
                    cov = fm.vt_cpfm_covariance(cal, cross, model, a2_fixed, scale)
                    if bus_cross is not None:
                        by_bus = fm.vt_cpfm_covariance(cal, bus_cross, model, a2_fixed, scale)
                except ValueError as exc:  # as many samples as coefficients (min_fit_samples 0)
                    problem = f"no standard error: {exc}"
            for k, coef in enumerate(("a0", "a1", "a2")):
                row = {"scope": scope, "scope_id": scope_id, "model": name,
                       "coefficient": coef, "estimate": getattr(r, coef),
                       "n_calibration": int(cal.n), "n_trips": len(mine),
                       "n_buses": len(firsts), "se_iid": None, "se_trip": None,
                       "se_trip_cr2": None, "df_bm": None, "se_bus": None, "ci_low": None,
                       "ci_high": None, "se_bus_cr2": None, "df_bm_bus": None,
                       "ci_bus_low": None, "ci_bus_high": None}
                if a2_fixed and coef == "a2":
                    row["status"] = "fixed"
                    row["note"] = ("fixed at 0" if name == "linear"
                                   else "fixed by the a2 sweep; a0, a1 are conditional on it")
                elif at_bound:
                    row["status"] = "at_bound"
                    row["note"] = ("a0 or a1 is at its bound 0: least-squares standard errors "
                                   "do not apply")
                elif problem is not None:
                    row["status"] = "estimated"
                    row["note"] = problem
                else:
                    row["status"] = "estimated"
                    row["se_iid"] = round_sig(float(np.sqrt(cov.iid[k, k])))
                    if by_bus is not None and by_bus.clustered is not None:
                        row["se_bus"] = round_sig(float(np.sqrt(by_bus.clustered[k, k])))
                        row.update(_cr2_interval(by_bus, k, float(getattr(r, coef)),
                                                 ("se_bus_cr2", "df_bm_bus", "ci_bus_low",
                                                  "ci_bus_high")))
                    if cov.clustered is None:
                        row["note"] = (f"{len(cov.iid) + 1} or more calibration trips needed "
                                       "for trip-clustered errors")
                    else:
                        row["se_trip"] = round_sig(float(np.sqrt(cov.clustered[k, k])))
                        row["note"] = None
                    interval = _cr2_interval(cov, k, float(getattr(r, coef)),
                                             ("se_trip_cr2", "df_bm", "ci_low", "ci_high"))
                    if interval:
                        row.update(interval)
                    elif cov.clustered is not None and cov.cr2 is None:
                        row["note"] = ("a trip has leverage (near) 1: it alone fixes a "
                                       "coefficient, so no CR2 error or interval")
                    elif cov.clustered is not None:
                        row["note"] = ("no Bell-McCaffrey degrees of freedom: no interval")
                rows.append(row)
    return pd.DataFrame(rows, columns=list(COEFFICIENT_SE_DOC))


def _cr2_interval(cov: fm.CoefficientCovariance, k: int, estimate: float,
                  names: tuple[str, str, str, str]) -> dict[str, float]:
    """Coefficient ``k``'s CR2 standard error, Bell-McCaffrey df and 95 % interval
    (estimate +/- t(df) CR2), rounded, under ``names`` (se, df, low, high); empty when
    ``cov`` has no CR2 (a cluster of leverage 1) or no positive finite df."""
    import numpy as np
    from scipy import special  # t quantile; scipy.stats would cost ~1 s of import

    if cov.cr2 is None or not (np.isfinite(cov.df_bm[k]) and cov.df_bm[k] > 0):
        return {}
    se, df = float(np.sqrt(cov.cr2[k, k])), float(cov.df_bm[k])
    half = float(special.stdtrit(df, 0.5 + COEFFICIENT_SE_CONFIDENCE / 2)) * se
    return dict(zip(names, (round_sig(se), round_sig(df), round_sig(estimate - half),
                            round_sig(estimate + half)), strict=True))


def trip_resample_counts(seed: int, scope_id: str, n_trips: int, replicates: int):
    """(replicates, n_trips) array: how often each trip is drawn in each resample of
    ``n_trips`` trips with replacement. One random stream per scope (the seed and the
    scope's name), so adding a vehicle type leaves the others' resamples as they were."""
    import numpy as np

    rng = np.random.default_rng([int(seed), *scope_id.encode()])
    return rng.multinomial(n_trips, np.full(n_trips, 1.0 / n_trips), size=replicates)


@dataclass(frozen=True, eq=False)
class ConvexResamples:
    """The convex rule rerun on resamples of one vehicle type's calibration trips
    (:func:`convex_rule_resamples`). Compared by identity (it holds an array)."""

    scope_id: str
    n_trips: int
    """Calibration trips resampled (each resample draws this many)."""
    choices: tuple[tuple[str, float | None], ...]
    """Per resample: (``grid``, the chosen a2 rounded as the sweep table stores it),
    (``least_squares``, None) or (``not_fitted``, None)."""
    coefficients: np.ndarray
    """(replicates, 3): the chosen convex model's a0 (L/s), a1 (L/(s kW)) and a2
    (L/(s kW^2)) per resample, unrounded; NaN for a resample that could not be fitted."""


def convex_rule_resamples(groups: list[dict], trip_moments: list[dict],
                          scope_ids: list[str], params: CalibrationParams
                          ) -> list[ConvexResamples]:
    """The convex fit, a2 choice included, rerun on resamples of each vehicle type's
    calibration trips.

    Each of ``params.a2_bootstrap_replicates`` resamples draws the type's G calibration
    trips G times with replacement (seeded: the same inputs give the same resamples),
    pools their raw cross-products, fits the unconstrained model (its a2 is a candidate
    when positive) and applies the sweep's rule over ``a2_grid`` exactly as the fit does.
    Trips, not samples, are resampled, so a trip's correlated samples stay together.

    Parameters
    ----------
    groups : the fit's moment groups (:func:`pipeline.fit_pass.fit_moment_groups`; they
        give each bus's vehicle type).
    trip_moments : per-trip sums of the evaluation pass (``fit_pass.TRIP_MOMENT_COLUMNS``).
    scope_ids : the vehicle types to resample (those with a convex model).
    params : calibration parameters (replicates, seed, ``a2_grid``, tolerance,
        ``min_fit_samples``, ``power_scale_kw``).

    Returns
    -------
    One :class:`ConvexResamples` per vehicle type, sorted by type; none when
    ``a2_bootstrap_replicates`` is 0.
    """
    import numpy as np

    replicates = int(params.a2_bootstrap_replicates)
    if replicates == 0:
        return []
    scale = params.power_scale_kw
    vehicle_type = {g["bus_id"]: g["vehicle_type"] for g in groups}
    trips = _calibration_trips(trip_moments)
    out = []
    for scope_id in sorted(scope_ids):
        mine, cross = _scope_trip_cross(trips, "vehicle_type", scope_id, vehicle_type, scale)
        g = len(mine)
        counts = trip_resample_counts(params.a2_bootstrap_seed, scope_id, g, replicates)
        choices: list[tuple[str, float | None]] = []
        coefficients = np.full((replicates, 3), np.nan)
        draws = (a for block in range(0, replicates, 100)
                 for a in np.einsum("bg,gij->bij", counts[block:block + 100].astype(float),
                                    cross))
        for b, a in enumerate(draws):
            m = fm.moments_from_cross_products(a)
            if m.n < params.min_fit_samples:  # as the fit refuses such a scope
                choices.append(("not_fitted", None))
                continue
            try:
                least_squares = fm.unconstrained_fit(m, scale).a2
                points = fm.convex_sweep(m, None, params.a2_grid, scale,
                                         params.a2_rmse_tolerance,
                                         least_squares_a2=least_squares)
            except ValueError:  # a resample of too few distinct trips to fit
                choices.append(("not_fitted", None))
                continue
            pick = next(p for p in points if p.chosen)
            # rounded as the sweep table stores it, so a grid value matches the fit's own
            choices.append((pick.source, round_sig(pick.a2) if pick.source == "grid"
                            else None))
            coefficients[b] = (pick.model.a0, pick.model.a1, pick.model.a2)
        out.append(ConvexResamples(scope_id, g, tuple(choices), coefficients))
    return out


def _convex_scope_ids(sweep: pd.DataFrame) -> list[str]:
    """The vehicle types whose sweep chose an a2 (they have a convex model)."""
    return sorted({r.scope_id for r in sweep.itertuples()
                   if r.scope == "vehicle_type" and r.chosen})


def a2_choice_table(resamples: list[ConvexResamples], sweep: pd.DataFrame,
                    replicates: int) -> pd.DataFrame:
    """How often the convex rule chose each a2 on the resamples.

    Parameters
    ----------
    resamples : :func:`convex_rule_resamples` of the types.
    sweep : the fit's ``fuel_model_a2_sweep`` frame, whose chosen row is the choice on
        all trips.
    replicates : resamples per type (``a2_bootstrap_replicates``).

    Returns
    -------
    The ``fuel_model_a2_bootstrap`` frame (columns of :data:`A2_BOOTSTRAP_DOC`): per
    vehicle type and chosen a2 (grid values each; least-squares choices, which vary from
    resample to resample, as one row with their range), how often it was chosen.
    """
    import pandas as pd

    fit_choice = {r.scope_id: (r.source, float(r.a2) if r.source == "grid" else None)
                  for r in sweep.itertuples() if r.scope == "vehicle_type" and r.chosen}
    rows = []
    for res in resamples:
        outcomes: dict[tuple[str, float | None], list[float]] = {}
        for key, a2 in zip(res.choices, res.coefficients[:, 2], strict=True):
            outcomes.setdefault(key, []).append(float(a2))
        for (source, a2), picks in sorted(outcomes.items(),
                                          key=lambda kv: (kv[0][0], kv[0][1] or 0.0)):
            finite = [x for x in picks if x == x]
            rows.append({"scope": "vehicle_type", "scope_id": res.scope_id, "source": source,
                         "a2_min": round_sig(min(finite)) if finite else None,
                         "a2_max": round_sig(max(finite)) if finite else None,
                         "n_chosen": len(picks), "share": len(picks) / replicates,
                         "n_replicates": replicates, "n_trips": res.n_trips,
                         "fit_choice": (source, a2) == fit_choice[res.scope_id]})
    return pd.DataFrame(rows, columns=list(A2_BOOTSTRAP_DOC))


def convex_bootstrap_intervals(resamples: list[ConvexResamples], models: pd.DataFrame,
                               confidence: float = COEFFICIENT_SE_CONFIDENCE) -> pd.DataFrame:
    """Trip-bootstrap errors and intervals of each vehicle type's convex coefficients that
    count the a2 choice: the whole fit (least squares, sweep, choice, refit of a0 and a1)
    is rerun on every resample, so the spread includes the resamples where another a2 is
    chosen. The trip-clustered intervals of ``fuel_model_coefficient_se`` are conditional
    on the fit's own a2.

    Per coefficient, over the fitted resamples (those that could not be fitted are left
    out, and the note says how many): the standard deviation (ddof 1) and the percentile
    interval, the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles (linear
    interpolation between order statistics, numpy's default). A coefficient with the same
    value in every fitted resample (a grid a2 chosen every time) gets ``same_in_every``
    true, standard deviation 0 and no interval: a choice among grid values has no
    percentile interval to speak of.

    Parameters
    ----------
    resamples : :func:`convex_rule_resamples` of the types.
    models : the ``fuel_model`` frame (:func:`fit_scopes`), for the fit's own estimates.
    confidence : level of the percentile intervals.

    Returns
    -------
    The ``fuel_model_convex_bootstrap`` frame (columns of :data:`CONVEX_BOOTSTRAP_DOC`).
    """
    import numpy as np
    import pandas as pd

    fitted = {r.scope_id: r for r in models.itertuples()
              if r.scope == "vehicle_type" and r.model == "convex"}
    rows = []
    tail = (1.0 - confidence) / 2.0
    for res in resamples:
        ok = res.coefficients[np.isfinite(res.coefficients).all(axis=1)]
        n_fitted = len(ok)
        left_out = len(res.choices) - n_fitted
        note = (f"{left_out} of {len(res.choices)} resamples could not be fitted and are left "
                "out" if left_out else None)
        for k, coef in enumerate(("a0", "a1", "a2")):
            row = {"scope": "vehicle_type", "scope_id": res.scope_id, "model": "convex",
                   "coefficient": coef, "estimate": getattr(fitted[res.scope_id], coef),
                   "boot_mean": None, "boot_se": None, "ci_low": None, "ci_high": None,
                   "same_in_every": None, "confidence": confidence, "n_fitted": n_fitted,
                   "n_replicates": len(res.choices), "n_trips": res.n_trips, "note": note}
            if n_fitted >= 2:
                values = ok[:, k]
                same = bool(values.min() == values.max())
                row.update(boot_mean=round_sig(float(values[0] if same else values.mean())),
                           boot_se=0.0 if same else round_sig(float(values.std(ddof=1))),
                           same_in_every=same)
                if not same:
                    low, high = np.quantile(values, [tail, 1.0 - tail])
                    row.update(ci_low=round_sig(float(low)), ci_high=round_sig(float(high)))
            else:
                row["note"] = "fewer than 2 fitted resamples: no interval"
            rows.append(row)
    return pd.DataFrame(rows, columns=list(CONVEX_BOOTSTRAP_DOC))


CONVEX_BOOTSTRAP_DOC = {
    "scope": "vehicle_type.", "scope_id": "Vehicle type.", "model": "convex.",
    "coefficient": "a0 (L/s), a1 (L/(s kW)) or a2 (L/(s kW^2)).",
    "estimate": "The fit's coefficient on all calibration trips (as in fuel_model), in the "
                "coefficient's units.",
    "boot_mean": "Mean of the coefficient over the fitted resamples (its units).",
    "boot_se": "Standard deviation (ddof 1) of the coefficient over the fitted resamples, "
               "its units: its bootstrap standard error, the a2 choice included (0 when "
               "same_in_every).",
    "ci_low": "Lower end of the percentile interval over the fitted resamples (its units; "
              "NULL when same_in_every).",
    "ci_high": "Upper end of the percentile interval.",
    "same_in_every": "Every fitted resample gave this coefficient the same value (a grid a2 "
                     "chosen every time).",
    "confidence": "Level of the percentile interval.",
    "n_fitted": "Resamples fitted (those that could not be are left out).",
    "n_replicates": "Resamples of the type's calibration trips (a2_bootstrap_replicates).",
    "n_trips": "Calibration trips resampled (each resample draws this many).",
    "note": "Why a value is missing, or how many resamples were left out.",
}
CONVEX_BOOTSTRAP_DDL = ("scope VARCHAR, scope_id VARCHAR, model VARCHAR, coefficient VARCHAR, "
                        "estimate DOUBLE, boot_mean DOUBLE, boot_se DOUBLE, ci_low DOUBLE, "
                        "ci_high DOUBLE, same_in_every BOOLEAN, confidence DOUBLE, "
                        "n_fitted BIGINT, n_replicates BIGINT, n_trips BIGINT, note VARCHAR")


CONVEX_RESAMPLES_DOC = {
    "scope": "vehicle_type.", "scope_id": "Vehicle type.",
    "replicate": "Resample number, 1 to a2_bootstrap_replicates (the seeded draws of "
                 "fuel_model_a2_bootstrap and fuel_model_convex_bootstrap).",
    "source": "grid, least_squares or not_fitted, as in fuel_model_a2_bootstrap.",
    "a0": "The resample's convex a0, L/s (NULL when not fitted).",
    "a1": "Its a1, L/(s kW).",
    "a2": "Its chosen a2, L/(s kW^2).",
}
CONVEX_RESAMPLES_DDL = ("scope VARCHAR, scope_id VARCHAR, replicate INTEGER, source VARCHAR, "
                        "a0 DOUBLE, a1 DOUBLE, a2 DOUBLE")


def convex_resample_table(resamples: list[ConvexResamples]) -> pd.DataFrame:
    """Every resample's convex model, one row each (what the eco-cacc job propagates into
    its savings), coefficients rounded as stored results are."""
    import pandas as pd

    rows = [{"scope": "vehicle_type", "scope_id": res.scope_id, "replicate": b + 1,
             "source": source,
             **{name: (None if math.isnan(value) else round_sig(float(value)))
                for name, value in zip(("a0", "a1", "a2"), coefficients, strict=True)}}
            for res in resamples
            for b, ((source, _), coefficients) in enumerate(zip(res.choices, res.coefficients,
                                                               strict=True))]
    return pd.DataFrame(rows, columns=list(CONVEX_RESAMPLES_DOC))


A2_BOOTSTRAP_DOC = {
    "scope": "vehicle_type.", "scope_id": "Vehicle type.",
    "source": "grid (an order of magnitude of a2_grid), least_squares (the resample's own "
              "convex least-squares a2) or not_fitted (a resample that could not be fitted).",
    "a2_min": "Smallest a2 chosen in these resamples, L/(s kW^2) (grid: the value).",
    "a2_max": "Largest a2 chosen in these resamples, L/(s kW^2).",
    "n_chosen": "Resamples whose rule chose this a2.",
    "share": "n_chosen / n_replicates.",
    "n_replicates": "Resamples of the type's calibration trips (a2_bootstrap_replicates).",
    "n_trips": "Calibration trips resampled (each resample draws this many).",
    "fit_choice": "This row holds the a2 the fit on all trips chose.",
}
A2_BOOTSTRAP_DDL = ("scope VARCHAR, scope_id VARCHAR, source VARCHAR, a2_min DOUBLE, "
                    "a2_max DOUBLE, n_chosen BIGINT, share DOUBLE, n_replicates BIGINT, "
                    "n_trips BIGINT, fit_choice BOOLEAN")


COMPARED_MODEL = "convex"
"""The model every other is compared with, trip by trip (the study's choice)."""


SAME_MODEL_RTOL = 1e-9
"""Two fitted models whose coefficients agree to this relative tolerance are one model
reached by two routes (the convex model is the least-squares fit when that is convex):
they differ only by rounding, and no test compares them."""


def model_comparison(trip_sums: dict, models: pd.DataFrame, split: str = "validation"
                     ) -> pd.DataFrame:
    """Each scope's convex model against its other models on the same trips of ``split``.

    Per trip, each model's mean squared error; per pair of models, a paired t-test over
    the trips of the difference, convex minus the other (> 0: the convex model is the
    less accurate there). Each trip is one observation whatever its length, so one long
    trip's correlated samples do not count as many pieces of evidence, and the test keeps
    its level with few trips of unequal length (a sample-weighted mean with a
    cluster-robust error does not: 13-27 % false positives at 5 % with 4-8 trips of
    300-4000 samples, simulated in review). p is two-sided and Holm-adjusted over the scope's
    comparisons.

    Parameters
    ----------
    trip_sums : the evaluation pass's per-trip sums (``fit_pass.TRIP_SUM_COLUMNS``).
    models : the ``fuel_model`` frame (to tell a model that is another one by a second
        route, :data:`SAME_MODEL_RTOL`).
    split : which trips to compare on.

    Returns
    -------
    The ``fuel_model_comparison`` frame (columns of :data:`COMPARISON_DOC`); a scope with
    fewer than two trips in ``split`` has no row. A pair with no test (the same model, or
    per-trip differences constant to rounding) has NULL t, p, interval and a ``note``.

    Raises
    ------
    PipelineError
        A scope's models were evaluated on different trips or rows.
    """
    import numpy as np
    import pandas as pd

    from pipeline import stats

    keep = np.asarray(trip_sums["split"]) == split
    keys = ("scope", "scope_id", "model", "bus_id", "trip_id")
    codes, names = {}, {}
    for k in keys:
        codes[k], names[k] = pd.factorize(np.asarray(trip_sums[k])[keep], sort=True)
    # one sort of the per-trip sums by scope, model and trip; each scope's models are then
    # slices of it
    order = np.lexsort([codes[k] for k in reversed(keys)])
    code = {k: v[order] for k, v in codes.items()}
    trip = code["bus_id"].astype(np.int64) * (len(names["trip_id"]) + 1) + code["trip_id"]
    n_all = np.asarray(trip_sums["n"], dtype=float)[keep][order]
    sse_all = np.asarray(trip_sums["sse"], dtype=float)[keep][order]
    owner = code["scope"].astype(np.int64) * (len(names["scope_id"]) + 1) + code["scope_id"]
    coefficients = {(r.scope, r.scope_id, r.model): np.array([r.a0, r.a1, r.a2], dtype=float)
                    for r in models.itertuples() if r.model != "opmode"}
    cuts = np.flatnonzero(np.diff(owner)) + 1
    rows = []
    for lo, hi in zip(np.append(0, cuts), np.append(cuts, len(owner)), strict=True):
        if lo == hi:
            continue
        scope, scope_id = names["scope"][code["scope"][lo]], names["scope_id"][code["scope_id"][lo]]
        model_cuts = np.flatnonzero(np.diff(code["model"][lo:hi])) + 1 + lo
        blocks = {names["model"][code["model"][a]]: slice(a, b) for a, b in
                  zip(np.append(lo, model_cuts), np.append(model_cuts, hi), strict=True)}
        if COMPARED_MODEL not in blocks:
            continue
        mine = blocks[COMPARED_MODEL]
        for other, theirs in blocks.items():
            if not (np.array_equal(trip[theirs], trip[mine])
                    and np.array_equal(n_all[theirs], n_all[mine])):
                raise PipelineError(f"{scope} {scope_id}: models {COMPARED_MODEL} and {other} "
                                    f"were evaluated on different {split} rows")
        if mine.stop - mine.start < 2:
            continue
        n = n_all[mine]
        base = sse_all[mine]
        found = []
        for other in sorted(set(blocks) - {COMPARED_MODEL}):
            theirs = sse_all[blocks[other]]
            test = stats.paired_ttest(base / n * 1e6, theirs / n * 1e6)
            mine_coef = coefficients.get((scope, scope_id, COMPARED_MODEL))
            their_coef = coefficients.get((scope, scope_id, other))
            same = (mine_coef is not None and their_coef is not None
                    and np.allclose(mine_coef, their_coef, rtol=SAME_MODEL_RTOL, atol=0.0))
            note = ("the same model: the least-squares fit is already convex" if same else
                    None if test.differences_vary else
                    "per-trip differences constant to rounding: no test")
            tested = note is None
            found.append({
                "scope": scope, "scope_id": scope_id, "split": split, "model": COMPARED_MODEL,
                "versus": other, "n": int(n.sum()), "n_trips": test.n,
                "rmse_mls": round_sig(1000 * (math.fsum(base) / n.sum()) ** 0.5),
                "rmse_versus_mls": round_sig(1000 * (math.fsum(theirs) / n.sum()) ** 0.5),
                "mse_difference": round_sig(test.mean_diff),
                "se": round_sig(test.se_diff) if tested else None,
                "ci_low": round_sig(test.ci_low) if tested else None,
                "ci_high": round_sig(test.ci_high) if tested else None,
                "t": round_sig(test.t) if tested else None, "df": test.df,
                "p": round_sig(test.p) if tested else None,
                "cohens_dz": round_sig(test.cohens_dz) if tested else None, "note": note})
        tested = [r for r in found if r["p"] is not None]
        adjusted = stats.holm_adjust([r["p"] for r in tested])
        for r, a in zip(tested, adjusted, strict=True):
            r["p_holm"] = round_sig(float(a))
        rows += found
    return pd.DataFrame(rows, columns=list(COMPARISON_DOC))


COMPARISON_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "split": "The trips compared on (validation: held back from every fit).",
    "model": "The model compared (convex).",
    "versus": "The model it is compared with (unconstrained, linear, opmode).",
    "n": "Samples compared (the same for both models).",
    "n_trips": "Trips compared: the paired observations.",
    "rmse_mls": "RMSE of the convex model over these samples, mL/s.",
    "rmse_versus_mls": "RMSE of the other model over them, mL/s.",
    "mse_difference": "Mean over the trips of each trip's MSE(convex) - MSE(other), "
                      "(mL/s)^2; > 0 means convex is the less accurate.",
    "se": "Its standard error (SD of the per-trip differences / sqrt(n_trips)), (mL/s)^2.",
    "ci_low": "Lower end of its 95 % interval (t on n_trips - 1 df), (mL/s)^2.",
    "ci_high": "Upper end of its 95 % interval, (mL/s)^2.",
    "t": "Paired t: mse_difference / se.", "df": "n_trips - 1.",
    "p": "Two-sided p of no difference (NULL: no test, see note).",
    "p_holm": "p Holm-adjusted over the scope's tested comparisons.",
    "cohens_dz": "Effect size d_z: mse_difference / SD of the per-trip differences.",
    "note": "Why a pair has no test (the same model; differences constant to rounding).",
}
COMPARISON_DDL = ("scope VARCHAR, scope_id VARCHAR, split VARCHAR, model VARCHAR, "
                  "versus VARCHAR, n BIGINT, n_trips BIGINT, rmse_mls DOUBLE, "
                  "rmse_versus_mls DOUBLE, mse_difference DOUBLE, se DOUBLE, ci_low DOUBLE, "
                  "ci_high DOUBLE, t DOUBLE, df INTEGER, p DOUBLE, p_holm DOUBLE, "
                  "cohens_dz DOUBLE, note VARCHAR")


COEFFICIENT_SE_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "model": "convex, unconstrained or linear (the polynomial models of fuel_model).",
    "coefficient": "a0 (L/s), a1 (L/(s kW)) or a2 (L/(s kW^2)).",
    "estimate": "The fitted value (as in fuel_model).",
    "status": "estimated; fixed (a2 of the convex model, chosen by the sweep, or of the "
              "linear model, 0: the other coefficients' errors are conditional on it); "
              "at_bound (a fixed-a2 fit with a0 or a1 at 0: no least-squares error).",
    "se_iid": "Ordinary least-squares standard error (independent samples), coefficient "
              "units. It ignores that 1 Hz samples of one trip are correlated.",
    "se_trip": "Cluster-robust standard error with the calibration trips as clusters (CR1: "
               "factor G/(G-1) (n-1)/(n-k)), coefficient units; NULL with too few trips.",
    "se_trip_cr2": "Bias-reduced cluster-robust (CR2, Bell-McCaffrey) standard error, trips "
                   "as clusters, coefficient units: closer to the truth than se_trip with few "
                   "or unequal trips.",
    "df_bm": "Bell-McCaffrey degrees of freedom of se_trip_cr2 (usually below n_trips - 1; "
             "lower when trips differ in length or leverage).",
    "se_bus": "Cluster-robust standard error with the buses as clusters (pooled scopes: "
              "what a further bus of the type would vary by), coefficient units; NULL for a "
              "bus, or with no more buses than parameters.",
    "ci_low": "Lower end of the 95 % interval: estimate - t(df_bm) se_trip_cr2.",
    "ci_high": "Upper end of the 95 % interval: estimate + t(df_bm) se_trip_cr2.",
    "se_bus_cr2": "CR2 (Bell-McCaffrey) standard error with the buses as clusters, "
                  "coefficient units: se_bus bias-reduced, for the few buses a type has; NULL "
                  "where se_bus is, when one bus alone fixes a coefficient (leverage 1), or "
                  "with no positive Bell-McCaffrey df.",
    "df_bm_bus": "Bell-McCaffrey degrees of freedom of se_bus_cr2 (usually below n_buses - 1).",
    "ci_bus_low": "Lower end of the 95 % interval with the buses as clusters: estimate - "
                  "t(df_bm_bus) se_bus_cr2. It counts the variation between the type's buses, "
                  "which the trip-clustered interval (the buses held fixed) does not.",
    "ci_bus_high": "Upper end of that interval: estimate + t(df_bm_bus) se_bus_cr2.",
    "n_calibration": "Calibration samples the fit used.",
    "n_trips": "Calibration trips (the clusters) of the scope.",
    "n_buses": "Buses with calibration trips in the scope (the clusters of se_bus).",
    "note": "Why an error is missing, or what it is conditional on.",
}
COEFFICIENT_SE_DDL = ("scope VARCHAR, scope_id VARCHAR, model VARCHAR, coefficient VARCHAR, "
                      "estimate DOUBLE, status VARCHAR, se_iid DOUBLE, se_trip DOUBLE, "
                      "se_trip_cr2 DOUBLE, df_bm DOUBLE, se_bus DOUBLE, ci_low DOUBLE, "
                      "ci_high DOUBLE, se_bus_cr2 DOUBLE, df_bm_bus DOUBLE, "
                      "ci_bus_low DOUBLE, ci_bus_high DOUBLE, n_calibration BIGINT, "
                      "n_trips BIGINT, n_buses BIGINT, note VARCHAR")


FUEL_MODEL_DOC = {
    "scope": "bus (one bus) or vehicle_type (pooled over the buses of a type).",
    "scope_id": "bus_id or vehicle_type.",
    "model": "convex (a2 from the sweep, a0, a1 >= 0), unconstrained (least squares, may be "
             "concave), linear (a2 = 0), opmode (bin means in fuel_model_opmode).",
    "a0": "Idle fuel rate, L/s (also the prediction for P < 0).",
    "a1": "Linear coefficient, L/(s kW).",
    "a2": "Quadratic coefficient, L/(s kW^2); > 0 means convex.",
    "n_calibration": "Calibration samples the fit used.",
    "lag_s": "Fuel-sensor lag removed before fitting, s (per bus; NULL for pooled scopes).",
}
SWEEP_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "a2": "Fixed quadratic coefficient of this sweep point, L/(s kW^2).",
    "a0": "a0 refitted for this a2 (>= 0), L/s.", "a1": "a1 refitted for this a2 (>= 0), L/(s kW).",
    "calibration_r2": "R^2 on the calibration trips.",
    "calibration_rmse_mls": "RMSE on the calibration trips, mL/s (the choice uses this).",
    "r2": "R^2 on the validation trips.", "rmse_mls": "RMSE on the validation trips, mL/s.",
    "chosen": "The a2 the rule chose: the largest whose calibration RMSE is within "
              "a2_rmse_tolerance of the sweep's best.",
    "source": "grid (an order of magnitude of a2_grid) or least_squares (the unconstrained "
              "fit's a2, swept too when it is positive).",
}
OPMODE_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "opmode": "MOVES-style operating mode (0 braking, 1 idle, 11-16 / 21-30 / 33-40 by speed "
              "band and STP bin); -1 = fallback for bins unseen in calibration (overall mean).",
    "n_calibration": "Calibration samples in the bin.",
    "fuel_rate_lps": "Mean lag-aligned fuel rate of the bin, L/s.",
}
UNFITTED_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "n_calibration": "Calibration samples with aligned fuel the scope had.",
    "lag_s": "Fuel-sensor lag of the bus, s (NULL for pooled scopes).",
    "reason": "Why no model was fitted (too few samples, constant or collinear power).",
}
COUNTS_DOC = {
    "source_file": "Raw bus log file.", "raw_rows": "Data rows in the file.",
    "clean_rows": "Rows in bus_log_clean.", "rejected_rows": "Rows in bus_log_rejects.",
}


def write_fit_tables(con, models: pd.DataFrame, sweep: pd.DataFrame, opmodes: pd.DataFrame,
                     unfitted: pd.DataFrame) -> None:
    """Store the fits with explicit column types and documentation."""
    write_frame(con, "fuel_model", models,
                 "scope VARCHAR, scope_id VARCHAR, model VARCHAR, a0 DOUBLE, a1 DOUBLE, "
                 "a2 DOUBLE, n_calibration BIGINT, lag_s INTEGER",
                 "Fitted VT-CPFM fuel models FC = a0 + a1 P + a2 P^2 (P >= 0), a0 (P < 0); "
                 "L/s with P in kW; per bus and pooled per vehicle type.", FUEL_MODEL_DOC)
    write_frame(con, "fuel_model_a2_sweep", sweep,
                 "scope VARCHAR, scope_id VARCHAR, a2 DOUBLE, a0 DOUBLE, a1 DOUBLE, "
                 "calibration_r2 DOUBLE, calibration_rmse_mls DOUBLE, r2 DOUBLE, "
                 "rmse_mls DOUBLE, chosen BOOLEAN, source VARCHAR",
                 "The convex fit's sweep of a2 over orders of magnitude (and the least-squares "
                 "a2 when it is convex) with a0, a1 refitted and the errors of each; one row "
                 "is chosen.", SWEEP_DOC)
    write_frame(con, "fuel_model_opmode", opmodes,
                 "scope VARCHAR, scope_id VARCHAR, opmode INTEGER, n_calibration BIGINT, "
                 "fuel_rate_lps DOUBLE",
                 "MOVES-style baseline: mean fuel rate per operating-mode bin on the "
                 "calibration trips.", OPMODE_DOC)
    write_frame(con, "fuel_model_unfitted", unfitted,
                 "scope VARCHAR, scope_id VARCHAR, n_calibration BIGINT, lag_s INTEGER, "
                 "reason VARCHAR",
                 "Scopes (buses, vehicle types) with no fitted model and why; their rows still "
                 "count in the pooled scopes that could be fitted.", UNFITTED_DOC)


# ----------------------------------------------------------------------------- job --

def run_calibrate(raw_dir: Path | None, db_path: Path, reports_dir: Path,
                  config_path: Path | None = None, force: bool = False) -> dict:
    """Run the calibrate job; return its manifest section (or the stamp when up to date).

    Raises
    ------
    PipelineError
        Bad input or a failed check (the previous warehouse stays in place).
    """
    started = time.perf_counter()
    db_path = warehouse_file(db_path)
    if config_path is None and (CONFIG_DIR / "calibration.toml").exists():
        config_path = CONFIG_DIR / "calibration.toml"
    params = load_params(CalibrationParams, config_path)
    from pipeline.report import check_output_dirs
    check_output_dirs(db_path, reports_dir)  # before the build: a bad --db swaps nothing
    source = resolve_bus_source(raw_dir)
    paths = ingest.bus_files(source.raw_dir)
    ingest.warn_of_ignored_entries("calibrate", source.raw_dir / "bus", ingest.BUS_FILE_SUFFIXES)
    vehicles_path = source.raw_dir / "vehicles.csv"
    temp_dir = params.duckdb.temp_directory or str(Path(db_path).parent / "duckdb_tmp")
    # workers start on first use: a run that turns out to be up to date spawns none
    raw_bytes = sum(p.stat().st_size for p in paths)
    with worker_pool(params.duckdb, temp_dir, raw_bytes, prepare_connection,
                     (params, vehicles_path)) as pool:
        return _calibrate(source, paths, vehicles_path, params, config_path, Path(db_path),
                          Path(reports_dir), force, pool, started)


def _calibrate(source: RawSource, paths: list[Path], vehicles_path: Path,
               params: CalibrationParams, config_path: Path | None, db_path: Path,
               reports_dir: Path, force: bool, pool, started: float) -> dict:
    """:func:`run_calibrate` once the inputs are resolved (``pool``: worker processes or
    None)."""
    from functools import partial

    map_fn = partial(pool.map, chunksize=8) if pool is not None else map
    hash_paths = paths + ([vehicles_path] if vehicles_path.exists() else [])
    hashes, line_stats = ingest.cached_file_facts(hash_paths,
                                                  Path(db_path).parent / ".hash_cache.json",
                                                  map_fn)
    input_hashes = {_display(Path(p), source.raw_dir): h for p, h in hashes.items()}
    ingest.check_line_endings(line_stats, lambda p: _display(Path(p), source.raw_dir))
    params_dict = params_as_dict(params)
    key = provenance.build_key(JOB, input_hashes, params_dict,
                               {"db": str(Path(db_path).resolve()),
                                "reports": str(Path(reports_dir).resolve()),
                                "synthetic": source.synthetic},
                               sources=CODE_SOURCES)
    stamp_path = Path(db_path).with_name(Path(db_path).name + f".{JOB}.stamp")
    stamp = provenance.up_to_date_stamp(stamp_path, key,
                                        [Path(db_path), Path(reports_dir) / "calibration.md"],
                                        Path(reports_dir) / "manifest.json", JOB)
    # the warehouse's bus_log_clean reads the store: a store gone or pruned is a rebuild
    if not force and stamp and store_present(db_path):
        print("calibrate: up to date (inputs, parameters and code unchanged)", file=sys.stderr)
        return stamp
    # no stamp while rebuilding: a run that fails after the swap (pruning, the report) must
    # not leave a stamp that calls the new warehouse the old inputs' build
    stamp_path.unlink(missing_ok=True)

    from pipeline import fit_pass, ingest_clean

    timings: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        return now

    with clean_store.store_lock(store_dir_of(db_path)):  # taken before atomic_build's lock
        with atomic_build(Path(db_path), params.duckdb) as build:
            con = build.con
            t = time.perf_counter()
            prepare_connection(con, params, vehicles_path)
            cache_dir = store_dir_of(db_path)
            digest = clean_digest(params)
            files = [(p, _display(p, source.raw_dir),
                      ingest_clean.file_key(hashes[str(p)], _display(p, source.raw_dir), digest))
                     for p in paths]
            progress = Progress("ingest + clean", len(files))
            outcome = ingest_clean.ingest_and_clean(con, files, line_stats, cache_dir,
                                                    clean_settings(params), progress, pool,
                                                    max(1, int(params.duckdb.threads)))
            progress.close()
            entries = outcome.entries
            # run state, not output: kept out of the (byte-reproducible) manifest
            timings["files_from_cache"] = outcome.files_from_cache
            timings["files_parsed"] = outcome.files_parsed
            t = lap("ingest_clean", t)
            check_trips_disjoint(entries)
            timings.update({f"batches_{k}_s": round(v, 3) for k, v in outcome.seconds.items()})
            counts = file_counts(entries)
            write_frame(con, "calibration_file_counts", counts,
                        "source_file VARCHAR, raw_rows BIGINT, clean_rows BIGINT, "
                        "rejected_rows BIGINT",
                        "Rows per raw bus file: raw = clean + rejected.", COUNTS_DOC)
            write_frame(con, "calibration_component",
                        pd_frame({"component": [e.key for e in entries],
                                  "n_files": [len(e.files) for e in entries],
                                  "clean_batch": [e.clean_batch for e in entries]}),
                        "component VARCHAR, n_files INTEGER, clean_batch VARCHAR",
                        "The cleaned components (sets of raw files sharing trips) this build "
                        "reads from the store.", COMPONENT_DOC)
            con.register("trip_summary_df", trip_summary(entries))
            con.execute("CREATE OR REPLACE TABLE build.trip_summary AS SELECT bus_id, trip_id, "
                        "CAST(n_samples AS BIGINT) AS n_samples, t0, t1 FROM trip_summary_df")
            con.unregister("trip_summary_df")
            stage_rows = {"trips": _run(con, "intermediate/01_trip_split.sql")}
            calibration_trips = set(con.execute(
                "SELECT bus_id, trip_id FROM main.trip_split "
                "WHERE split = 'calibration'").fetchall())
            scan = lag_scan(entries, params.max_lag_s, calibration_trips)
            write_frame(con, "fuel_lag_scan", scan,
                        "bus_id VARCHAR, lag_s INTEGER, correlation DOUBLE, n BIGINT, "
                        "chosen BOOLEAN",
                        "Fuel-sensor lag scan per bus on its calibration trips: correlation of "
                        "the fuel rate lag_s seconds later with positive engine power; the lag "
                        "with the highest correlation is chosen and used to align fuel with "
                        "power.", LAG_SCAN_DOC)
            lags = {r.bus_id: int(r.lag_s) for r in scan.itertuples() if r.chosen}
            for bus in sorted(set(scan.bus_id) - set(scan.bus_id[scan.correlation.notna()])):
                print(f"calibrate: warning: bus {bus}: no fuel-sensor lag can be estimated on "
                      "its calibration trips (power or fuel does not vary); lag 0 is used",
                      file=sys.stderr)
            con.execute("CREATE OR REPLACE VIEW build.stored_rejects AS "
                        + stored_rows_sql(con, cache_dir, entries, "rejects"))
            stage_rows["bus_log_rejects"] = _run(con, "marts/03_bus_log_rejects.sql")
            view = parse_model(SQL_DIR / "marts/01_bus_log_clean.sql")
            run_model(con, replace(view, body=view.body.replace(
                "__STORED_CLEAN_ROWS__", stored_rows_sql(con, cache_dir, entries, "clean"))))
            ctx = fleet_context(con, lags)
            t = lap("lags_split", t)
            groups = fit_pass.fit_moment_groups(cache_dir, entries, ctx, params.power_scale_kw,
                                                map_fn, stats=timings)
            models, sweep, opmodes, unfitted = fit_scopes(groups, lags, params)
            write_fit_tables(con, models, sweep, opmodes, unfitted)
            for r in unfitted.itertuples():
                print(f"calibrate: warning: {r.scope} {r.scope_id} not fitted ({r.reason})",
                      file=sys.stderr)
            t = lap("fit", t)
            evaluation = fit_pass.evaluate(cache_dir, entries, ctx, predictors(models, opmodes),
                                           example_trips(con), sample_every(con), map_fn)
            write_evaluation(con, evaluation)
            write_frame(con, "fuel_model_coefficient_se",
                        coefficient_uncertainty(groups, evaluation["trip_moments"], models,
                                                params),
                        COEFFICIENT_SE_DDL,
                        "Standard errors and 95 % intervals of the polynomial models' "
                        "coefficients: ordinary least squares and cluster-robust with the "
                        "calibration trips as clusters.", COEFFICIENT_SE_DOC)
            resamples = convex_rule_resamples(groups, evaluation["trip_moments"],
                                              _convex_scope_ids(sweep), params)
            write_frame(con, "fuel_model_a2_bootstrap",
                        a2_choice_table(resamples, sweep, int(params.a2_bootstrap_replicates)),
                        A2_BOOTSTRAP_DDL,
                        "How often the convex rule chose each a2 when rerun on resamples "
                        "(with replacement) of each vehicle type's calibration trips.",
                        A2_BOOTSTRAP_DOC)
            write_frame(con, "fuel_model_convex_bootstrap",
                        convex_bootstrap_intervals(resamples, models, COEFFICIENT_SE_CONFIDENCE),
                        CONVEX_BOOTSTRAP_DDL,
                        "Trip-bootstrap standard errors and 95 % percentile intervals of each "
                        "vehicle type's convex coefficients, the a2 choice included.",
                        CONVEX_BOOTSTRAP_DOC)
            write_frame(con, "fuel_model_convex_resamples", convex_resample_table(resamples),
                        CONVEX_RESAMPLES_DDL,
                        "Each resample's convex model per vehicle type (the resamples of "
                        "fuel_model_a2_bootstrap): the calibration's uncertainty as models "
                        "that later steps can propagate.", CONVEX_RESAMPLES_DOC)
            write_frame(con, "fuel_model_comparison",
                        model_comparison(evaluation["trip_sums"], models), COMPARISON_DDL,
                        "Each scope's convex model against its other models on the same "
                        "validation trips: paired t-test over the trips of each trip's "
                        "difference in mean squared error.", COMPARISON_DOC)
            _run(con, "marts/02_fuel_model_metrics.sql")
            _run(con, "marts/04_fuel_model_trip_metrics.sql")
            _run(con, "marts/05_trip_operations.sql")
            t = lap("metrics", t)
            rejects_by_reason = con.execute(
                "SELECT regexp_replace(reason, ' \\(.*\\)', '') AS reason, count(*) AS n "
                "FROM main.bus_log_rejects GROUP BY 1 ORDER BY 1").fetchall()
            section = {
                "job": JOB,
                "synthetic_sample": source.synthetic,
                "raw_dir": provenance.display_path(source.raw_dir),
                "inputs_sha256": input_hashes,
                "bus_inputs_sha256": provenance.combined_digest(input_hashes, "bus/"),
                "parameters": params_dict,
                "config_file": provenance.display_path(config_path),
                "rows": {
                    "per_file": counts.to_dict("records"),
                    "raw_total": int(counts.raw_rows.sum()),
                    "clean_total": int(counts.clean_rows.sum()),
                    "rejected_total": int(counts.rejected_rows.sum()),
                    "rejected_by_reason": {r: int(n) for r, n in rejects_by_reason},
                    "stages": {k: int(v) for k, v in stage_rows.items()},
                },
                "fuel_sensor_lag_s": {k: int(v) for k, v in sorted(lags.items())},
                "unfitted_scopes": [f"{r.scope} {r.scope_id}: {r.reason}"
                                    for r in unfitted.itertuples()],
                "code_version": provenance.git_commit(),
                "code_sha256": provenance.code_hash(CODE_SOURCES),
                "packages": provenance.package_versions(),
                "python": sys.version.split()[0],
                "tables": list(CONTRACT_TABLES),
            }
            run_info = pd_frame({"synthetic_sample": [source.synthetic],
                                 "raw_dir": [section["raw_dir"]],
                                 "code_version": [section["code_version"]],
                                 "raw_rows": [section["rows"]["raw_total"]]})
            write_frame(con, "calibration_run", run_info,
                         "synthetic_sample BOOLEAN, raw_dir VARCHAR, code_version VARCHAR, "
                         "raw_rows BIGINT",
                         "The calibration run the fuel-model tables come from (one row).",
                         {"synthetic_sample": "True when the inputs are the synthetic sample.",
                          "raw_dir": "Raw directory read.", "code_version": "Git commit.",
                          "raw_rows": "Raw bus-log rows read."})
            _export_rejects(con, Path(db_path).parent)
        t = lap("warehouse_swap", t)
        clean_store.prune(cache_dir, entries, previous_batches(db_path, entries))
    from pipeline.report import staged_reports
    from pipeline.report.calibration import write_calibration_report
    with staged_reports(Path(reports_dir)) as staged:
        write_calibration_report(Path(db_path), staged.path, section)
    lap("report", t)
    timings["total"] = round(time.perf_counter() - started, 3)
    provenance.write_json(stamp_path, {"build_key": key, "timings_s": timings,
                                       "outputs": [str(p) for p in staged.written]})
    provenance.write_json(Path(db_path).parent / f"{JOB}_timings.json", timings)
    return section


def pd_frame(data: dict):
    """A pandas DataFrame (pandas imported on use: the no-op path must stay fast)."""
    import pandas as pd

    return pd.DataFrame(data)


def _export_rejects(con, out_dir: Path) -> None:
    """Write the quarantined rows as Parquet beside the warehouse, ordered (the clean rows
    are already Parquet: the store's batch files the view bus_log_clean reads)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / "bus_log_rejects.parquet"
    tmp = out_dir / ".bus_log_rejects.parquet.tmp"
    con.execute(f"COPY (SELECT * FROM main.bus_log_rejects ORDER BY source_file, source_line) "
                f"TO '{tmp}' (FORMAT parquet, COMPRESSION zstd)")
    tmp.replace(target)


def store_dir_of(db_path: Path) -> Path:
    """The clean store of the warehouse ``db_path`` (shared by warehouses in its folder)."""
    return Path(db_path).parent / clean_store.CACHE_DIRNAME


def previous_batches(db_path: Path, entries: list[clean_store.ComponentEntry]) -> set[str]:
    """The batch files the store keeps after this build of ``db_path`` (see
    :func:`clean_store.keep_previous_build`)."""
    return clean_store.keep_previous_build(
        store_dir_of(db_path), db_path,
        {b for e in entries for b in (e.clean_batch, e.rejects_batch)})


def store_present(db_path: Path) -> bool:
    """Whether every batch file the last build of ``db_path`` reads (its view
    ``bus_log_clean``) is still in the store."""
    return clean_store.last_build_present(store_dir_of(db_path), db_path)


def fleet_context(con, lags: dict[str, int]) -> fit_pass.FleetContext:
    """Lags, trip splits, vehicle types and engine powers as the passes look them up."""
    from pipeline import fit_pass

    split = {(b, t): s for b, t, s in con.execute(
        "SELECT bus_id, trip_id, split FROM main.trip_split").fetchall()}
    catalog = con.execute("SELECT bus_id, vehicle_type, max_power_kw FROM main.vehicle"
                          ).fetchall()
    return fit_pass.FleetContext(lag_s=lags, split=split,
                                 vehicle_type={b: t for b, t, _ in catalog},
                                 max_power_kw={b: float(p) for b, _, p in catalog
                                               if p is not None})


def predictors(models: pd.DataFrame, opmodes: pd.DataFrame) -> list[fit_pass.Predictor]:
    """Every fitted (scope, model) as the evaluation pass applies it."""
    from pipeline import fit_pass

    out = []
    for r in models.itertuples():
        if r.model == "opmode":
            mine = opmodes[(opmodes.scope == r.scope) & (opmodes.scope_id == r.scope_id)]
            means = {int(m): float(v) for m, v in zip(mine.opmode, mine.fuel_rate_lps,
                                                      strict=True)}
            out.append(fit_pass.Predictor(r.scope, r.scope_id, r.model, None, means))
        else:
            out.append(fit_pass.Predictor(r.scope, r.scope_id, r.model,
                                          (float(r.a0), float(r.a1), float(r.a2)), None))
    return out


def example_trips(con) -> dict[str, tuple[str, str]]:
    """The trip the report plots per vehicle type: its longest validation trip (else its
    longest calibration trip)."""
    rows = con.execute("""
        SELECT vehicle_type, bus_id, trip_id FROM (
            SELECT v.vehicle_type, s.bus_id, s.trip_id,
                   row_number() OVER (PARTITION BY v.vehicle_type
                                      ORDER BY s.split = 'validation' DESC, s.n_samples DESC,
                                               s.bus_id, s.trip_id) AS r
            FROM main.trip_split AS s JOIN main.vehicle AS v USING (bus_id))
        WHERE r = 1 ORDER BY vehicle_type""").fetchall()
    return {vt: (b, t) for vt, b, t in rows}


def sample_every(con) -> dict[str, int]:
    """Per vehicle type, k such that validation rows with source_line % k = 0 give about
    fit_pass.FIGURE_SAMPLE_POINTS points (at least every 5th row)."""
    from pipeline import fit_pass

    rows = con.execute("""
        SELECT v.vehicle_type, sum(s.n_samples) FROM main.trip_split AS s
        JOIN main.vehicle AS v USING (bus_id) WHERE s.split = 'validation'
        GROUP BY 1""").fetchall()
    return {vt: max(5, -(-int(n) // fit_pass.FIGURE_SAMPLE_POINTS)) for vt, n in rows}


TRIP_SUMS_DDL = ("scope VARCHAR, scope_id VARCHAR, model VARCHAR, split VARCHAR, "
                 "bus_id VARCHAR, trip_id VARCHAR, n BIGINT, sy DOUBLE, sh DOUBLE, syy DOUBLE, "
                 "shh DOUBLE, syh DOUBLE, sse DOUBLE, sae DOUBLE")
TRIP_OPERATIONS_DDL = ("bus_id VARCHAR, trip_id VARCHAR, split VARCHAR, n BIGINT, "
                       "time_s DOUBLE, distance_km DOUBLE, fuel_l DOUBLE, idle_s DOUBLE, "
                       "idle_fuel_l DOUBLE, stops BIGINT")
"""The evaluation pass's per-trip operation sums (``fit_pass.TRIP_OPERATION_COLUMNS``)."""
EVALUATION_TABLES = {
    "calibration_figure_bins": (
        "bins", "vehicle_type VARCHAR, split VARCHAR, power_bin_kw DOUBLE, n BIGINT, "
                "fuel_mean_lps DOUBLE, residual_mean_lps DOUBLE",
        "Report figure data: lag-aligned fuel rate and convex-model residual per 10 kW power "
        "bin, per vehicle type and split.",
        {"vehicle_type": "Vehicle type.", "split": "calibration or validation.",
         "power_bin_kw": "Centre of the 10 kW bin of engine power P, kW.",
         "n": "Samples in the bin.", "fuel_mean_lps": "Mean lag-aligned fuel rate, L/s.",
         "residual_mean_lps": "Mean of measured - convex (vehicle-type) estimate, L/s."}),
    "calibration_figure_sample": (
        "sample", "vehicle_type VARCHAR, bus_id VARCHAR, trip_id VARCHAR, t_s DOUBLE, "
                  "power_kw DOUBLE, fuel_rate_aligned_lps DOUBLE, predicted_lps DOUBLE",
        "Report figure data: a deterministic thinning of the validation samples (rows whose "
        "source_line is a multiple of k, k chosen for about 20,000 points per type).",
        {"vehicle_type": "Vehicle type.", "bus_id": "Bus.", "trip_id": "Trip.",
         "t_s": "Sample time, s since the epoch.", "power_kw": "Engine power P, kW.",
         "fuel_rate_aligned_lps": "Lag-aligned fuel rate, L/s.",
         "predicted_lps": "Convex vehicle-type model estimate, L/s."}),
    "calibration_example_trip": (
        "example", "vehicle_type VARCHAR, bus_id VARCHAR, trip_id VARCHAR, t_s DOUBLE, "
                   "speed_kmh DOUBLE, fuel_rate_lps DOUBLE, fuel_rate_aligned_lps DOUBLE, "
                   "predicted_lps DOUBLE, power_kw DOUBLE, grade DOUBLE",
        "Report figure data: every clean sample of the trip plotted per vehicle type (its "
        "longest validation trip).",
        {"vehicle_type": "Vehicle type.", "bus_id": "Bus.", "trip_id": "Trip.",
         "t_s": "Sample time, s since the epoch.", "speed_kmh": "Speed, km/h.",
         "fuel_rate_lps": "Fuel rate as logged, L/s.",
         "fuel_rate_aligned_lps": "Lag-aligned fuel rate, L/s.",
         "predicted_lps": "Convex vehicle-type model estimate, L/s.",
         "power_kw": "Engine power P, kW.", "grade": "Grade, rise/run."}),
    "calibration_bus_samples": (
        "bus_samples", "bus_id VARCHAR, n_clean BIGINT, n_aligned_fuel BIGINT, "
                       "n_above_max_power BIGINT, power_max_kw DOUBLE",
        "Per bus, the clean samples, those the fits and metrics can use (with a lag-aligned "
        "fuel rate) and those whose engine power exceeds the catalog's max_power_kw (counted "
        "in the evaluation pass).",
        {"bus_id": "Bus.", "n_clean": "Clean samples.",
         "n_aligned_fuel": "Clean samples with a lag-aligned fuel rate (the last lag_s "
                           "seconds of each segment have none).",
         "n_above_max_power": "Clean samples with power_kw above the bus's max_power_kw.",
         "power_max_kw": "Highest engine power P of the bus's clean samples, kW."}),
    "calibration_trip_moments": (
        "trip_moments", "bus_id VARCHAR, trip_id VARCHAR, split VARCHAR, n BIGINT, "
                        "sum_p DOUBLE, sum_p2 DOUBLE, sum_p3 DOUBLE, sum_p4 DOUBLE, "
                        "sum_y DOUBLE, sum_yp DOUBLE, sum_yp2 DOUBLE, sum_yy DOUBLE",
        "Per trip, the sums over its samples with a lag-aligned fuel rate that make up the "
        "raw cross-products of (1, P+, P+^2, y), P+ = max(P, 0) in kW and y the aligned fuel "
        "rate in L/s: enough to refit the polynomial models on any set of trips, and the "
        "clusters of fuel_model_coefficient_se.",
        {"bus_id": "Bus.", "trip_id": "Trip.", "split": "calibration or validation.",
         "n": "Samples with a lag-aligned fuel rate.", "sum_p": "Sum of P+, kW.",
         "sum_p2": "Sum of P+^2, kW^2.", "sum_p3": "Sum of P+^3, kW^3.",
         "sum_p4": "Sum of P+^4, kW^4.", "sum_y": "Sum of y, L/s.",
         "sum_yp": "Sum of y P+, L/s kW.", "sum_yp2": "Sum of y P+^2, L/s kW^2.",
         "sum_yy": "Sum of y^2, (L/s)^2."}),
}


def write_evaluation(con, evaluation: dict[str, list[dict]]) -> None:
    """Store the evaluation pass: per-trip sums (build) and the report's figure data."""
    import pandas as pd

    def build_table(name: str, ddl: str, data) -> None:
        # typed by ddl, in the build schema the marts read
        cols = [c.split()[0] for c in ddl.split(", ")]
        con.register(f"{name}_df", pd.DataFrame(data, columns=cols) if isinstance(data, list)
                     else pd.DataFrame({c: data[c] for c in cols}))
        con.execute(f"CREATE OR REPLACE TABLE build.{name} ({ddl})")
        con.execute(f"INSERT INTO build.{name} SELECT * FROM {name}_df")
        con.unregister(f"{name}_df")

    build_table("metric_trip_sums", TRIP_SUMS_DDL, evaluation["trip_sums"])
    build_table("trip_operation_sums", TRIP_OPERATIONS_DDL, evaluation["trip_operations"])
    for table, (key, ddl, description, docs) in EVALUATION_TABLES.items():
        frame = pd.DataFrame(evaluation[key], columns=[c.split()[0] for c in ddl.split(", ")])
        write_frame(con, table, frame, ddl, description, docs)
