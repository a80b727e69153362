"""The calibrate job: ingest -> clean -> power -> split -> fit -> metrics -> report."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline import fuel_model as fm
from pipeline import ingest, physics, provenance
from pipeline.config import (
    CONFIG_DIR,
    DEFAULT_RAW_DIR,
    SAMPLE_DIR,
    SAMPLE_MARKER,
    SQL_DIR,
    CalibrationParams,
    load_params,
    params_as_dict,
)
from pipeline.progress import Progress
from pipeline.provenance import round_sig

if TYPE_CHECKING:
    import pandas as pd

from pipeline.warehouse import (
    PipelineError,
    atomic_build,
    first_row,
    parse_model,
    run_model,
    set_variables,
    write_frame,
)

JOB = "calibrate"
CONTRACT_TABLES = ("bus_log_clean", "bus_log_rejects", "vehicle", "trip_split", "fuel_lag_scan",
                   "fuel_model", "fuel_model_opmode", "fuel_model_metrics", "fuel_model_a2_sweep",
                   "calibration_file_counts", "calibration_run")
MODELS = ("convex", "unconstrained", "linear", "opmode")
CODE_SOURCES = ("pipeline/__init__.py", "pipeline/calibration.py", "pipeline/config.py",
                "pipeline/fuel_model.py", "pipeline/ingest.py", "pipeline/physics.py",
                "pipeline/provenance.py", "pipeline/warehouse.py", "pipeline/report/__init__.py",
                "pipeline/progress.py",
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
            from pipeline.sample_data.bus import write_bus_sample
            print(f"data_raw/bus/ is empty: generating the synthetic sample in {SAMPLE_DIR.name}/",
                  file=sys.stderr)
            write_bus_sample(SAMPLE_DIR)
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


def _run(con, relative: str) -> int:
    model = parse_model(SQL_DIR / relative)
    return run_model(con, model)


INGEST_CODE = ("pipeline/ingest.py", "sql/staging/02_stg_bus_file.sql")


def ingest_all(con, raw_dir: Path, paths: list[Path], hashes: dict[str, str], cache_root: Path
               ) -> list[ingest.IngestedFile]:
    """Ingest every raw file through the content-addressed cache (parsing only new ones)."""
    stage = parse_model(SQL_DIR / "staging/02_stg_bus_file.sql")
    code = provenance.code_hash(INGEST_CODE)
    cache_dir = cache_root / "ingest_cache"
    progress = Progress("ingest", len(paths))
    mapped = []
    for path in paths:
        bf = ingest.map_bus_file(con, path, _display(path, raw_dir))
        mapped.append((bf, ingest.ingest_cache_key(bf, hashes[str(path)], code)))
    out = ingest.ingest_files(con, mapped, cache_dir, lambda: run_model(con, stage),
                              on_file=lambda f: progress.advance(f.raw_rows))
    progress.close()
    ingest.prune_ingest_cache(cache_dir, {f.key for f in out})
    ingest.create_cached_bus_view(con, out)
    return out


def _check_catalog(con) -> None:
    row = first_row(con.execute("SELECT source_file, source_line, bus_id FROM build.stg_bus_log "
                      "WHERE bus_id IS NOT NULL AND NOT in_catalog "
                      "ORDER BY source_file, source_line LIMIT 1"))
    if row:
        raise ingest.InputError(f"{row[0]}: bus_id '{row[2]}' (line {row[1]}) is not in "
                                "vehicles.csv")


def file_counts(con, ingested: list[ingest.IngestedFile]) -> pd.DataFrame:
    """Raw, clean and quarantined rows per file; raises if they do not add up."""
    import pandas as pd

    raw = pd.DataFrame({"source_file": [f.bus_file.display for f in ingested],
                        "raw_rows": [f.raw_rows for f in ingested]})
    con.register("raw_counts_df", raw)
    counts = con.execute("""
        SELECT r.source_file, CAST(r.raw_rows AS BIGINT) AS raw_rows,
               coalesce(c.n, 0) AS clean_rows, coalesce(q.n, 0) AS rejected_rows
        FROM raw_counts_df AS r
        LEFT JOIN (SELECT source_file, count(*) AS n FROM main.bus_log_clean GROUP BY ALL) AS c
            USING (source_file)
        LEFT JOIN (SELECT source_file, count(*) AS n FROM main.bus_log_rejects GROUP BY ALL) AS q
            USING (source_file)
        ORDER BY r.source_file""").df()
    con.unregister("raw_counts_df")
    bad = counts[counts.raw_rows != counts.clean_rows + counts.rejected_rows]
    if len(bad):
        row = bad.iloc[0]
        raise PipelineError(f"{row.source_file}: {row.raw_rows} raw rows but {row.clean_rows} "
                            f"clean + {row.rejected_rows} rejected (rows lost: internal error)")
    return counts


# ---------------------------------------------------------------------------- fits --

def moment_groups(con, power_scale_kw: float) -> pd.DataFrame:
    """One pass over the clean rows: moments of (z, z^2, y) per bus, split and opmode.

    z = max(P, 0) / power_scale_kw, y = lag-aligned fuel rate (L/s).
    """
    z = f"(greatest(power_kw, 0.0) / {float(power_scale_kw)!r})"
    select = fm.moments_select_sql([z, f"({z} * {z})"], "fuel_rate_aligned_lps")
    return con.execute(f"""
        SELECT bus_id, vehicle_type, split, opmode, {select}
        FROM main.bus_log_clean
        WHERE fuel_rate_aligned_lps IS NOT NULL
        GROUP BY ALL ORDER BY bus_id, split, opmode""").df()


def _pool(groups: pd.DataFrame) -> fm.Moments | None:
    parts = [fm.moments_from_row(r, 3) for r in groups.to_dict("records")]
    return fm.combine_moments(parts) if parts else None


def fit_scopes(groups: pd.DataFrame, lags: dict[str, int], params: CalibrationParams
               ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Fit every model per bus and per vehicle type from the moment groups.

    Returns
    -------
    (fuel_model, fuel_model_a2_sweep, fuel_model_opmode) frames.
    """
    import pandas as pd

    scopes = [("bus", b, groups[groups.bus_id == b]) for b in sorted(groups.bus_id.unique())]
    scopes += [("vehicle_type", t, groups[groups.vehicle_type == t])
               for t in sorted(groups.vehicle_type.unique())]
    models, sweeps, opmodes = [], [], []
    scale = params.power_scale_kw
    for scope, scope_id, g in scopes:
        cal = _pool(g[g.split == "calibration"])
        val = _pool(g[g.split == "validation"])
        if cal is None:
            raise PipelineError(f"{scope} {scope_id}: no calibration samples to fit")
        lag = lags.get(scope_id) if scope == "bus" else None
        try:
            sweep = fm.convex_sweep(cal, val, params.a2_grid, scale, params.a2_rmse_tolerance)
            fitted = {"convex": next(p for p in sweep if p.chosen).model,
                      "unconstrained": fm.unconstrained_fit(cal, scale),
                      "linear": fm.linear_fit(cal, scale)}
        except ValueError as exc:
            raise PipelineError(f"{scope} {scope_id}: cannot fit the fuel model ({exc})") from exc
        for name in MODELS[:3]:
            m = fitted[name]
            models.append({"scope": scope, "scope_id": scope_id, "model": name,
                           "a0": round_sig(m.a0), "a1": round_sig(m.a1), "a2": round_sig(m.a2),
                           "n_calibration": cal.n, "lag_s": lag})
        models.append({"scope": scope, "scope_id": scope_id, "model": "opmode", "a0": None,
                       "a1": None, "a2": None, "n_calibration": cal.n, "lag_s": lag})
        for p in sweep:
            sweeps.append({"scope": scope, "scope_id": scope_id, "a2": p.a2,
                           "a0": round_sig(p.model.a0), "a1": round_sig(p.model.a1),
                           "calibration_r2": round_sig(p.calibration_r2),
                           "calibration_rmse_mls": round_sig(p.calibration_rmse_lps * 1000),
                           "r2": round_sig(p.validation_r2),
                           "rmse_mls": round_sig(p.validation_rmse_lps * 1000),
                           "chosen": p.chosen})
        cal_groups = g[g.split == "calibration"]
        for mode, mg in cal_groups.groupby("opmode", sort=True):
            n = int(mg.n.sum())
            mean = float((mg.n * mg.m2).sum() / n)
            opmodes.append({"scope": scope, "scope_id": scope_id, "opmode": int(mode),
                            "n_calibration": n, "fuel_rate_lps": round_sig(mean)})
        opmodes.append({"scope": scope, "scope_id": scope_id, "opmode": -1,
                        "n_calibration": cal.n, "fuel_rate_lps": round_sig(float(cal.mean[-1]))})
    return pd.DataFrame(models), pd.DataFrame(sweeps), pd.DataFrame(opmodes)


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
}
OPMODE_DOC = {
    "scope": "bus or vehicle_type.", "scope_id": "bus_id or vehicle_type.",
    "opmode": "MOVES-style operating mode (0 braking, 1 idle, 11-16 / 21-30 / 33-40 by speed "
              "band and STP bin); -1 = fallback for bins unseen in calibration (overall mean).",
    "n_calibration": "Calibration samples in the bin.",
    "fuel_rate_lps": "Mean lag-aligned fuel rate of the bin, L/s.",
}
COUNTS_DOC = {
    "source_file": "Raw bus log file.", "raw_rows": "Data rows in the file.",
    "clean_rows": "Rows in bus_log_clean.", "rejected_rows": "Rows in bus_log_rejects.",
}


def write_fit_tables(con, models: pd.DataFrame, sweep: pd.DataFrame, opmodes: pd.DataFrame
                     ) -> None:
    """Store the fits with explicit column types and documentation."""
    write_frame(con, "fuel_model", models,
                 "scope VARCHAR, scope_id VARCHAR, model VARCHAR, a0 DOUBLE, a1 DOUBLE, "
                 "a2 DOUBLE, n_calibration BIGINT, lag_s INTEGER",
                 "Fitted VT-CPFM fuel models FC = a0 + a1 P + a2 P^2 (P >= 0), a0 (P < 0); "
                 "L/s with P in kW; per bus and pooled per vehicle type.", FUEL_MODEL_DOC)
    write_frame(con, "fuel_model_a2_sweep", sweep,
                 "scope VARCHAR, scope_id VARCHAR, a2 DOUBLE, a0 DOUBLE, a1 DOUBLE, "
                 "calibration_r2 DOUBLE, calibration_rmse_mls DOUBLE, r2 DOUBLE, "
                 "rmse_mls DOUBLE, chosen BOOLEAN",
                 "The convex fit's sweep of a2 over orders of magnitude with a0, a1 refitted "
                 "and the errors of each; one row is chosen.", SWEEP_DOC)
    write_frame(con, "fuel_model_opmode", opmodes,
                 "scope VARCHAR, scope_id VARCHAR, opmode INTEGER, n_calibration BIGINT, "
                 "fuel_rate_lps DOUBLE",
                 "MOVES-style baseline: mean fuel rate per operating-mode bin on the "
                 "calibration trips.", OPMODE_DOC)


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
    if config_path is None and (CONFIG_DIR / "calibration.toml").exists():
        config_path = CONFIG_DIR / "calibration.toml"
    params = load_params(CalibrationParams, config_path)
    source = resolve_bus_source(raw_dir)
    paths = ingest.bus_files(source.raw_dir)
    vehicles_path = source.raw_dir / "vehicles.csv"
    hash_paths = paths + ([vehicles_path] if vehicles_path.exists() else [])
    hashes = ingest.cached_file_hashes(hash_paths, Path(db_path).parent / ".hash_cache.json")
    input_hashes = {_display(Path(p), source.raw_dir): h for p, h in hashes.items()}
    params_dict = params_as_dict(params)
    key = provenance.build_key(JOB, input_hashes, params_dict,
                               {"db": str(Path(db_path).resolve()),
                                "reports": str(Path(reports_dir).resolve())},
                               sources=CODE_SOURCES)
    stamp_path = Path(db_path).with_name(Path(db_path).name + f".{JOB}.stamp")
    stamp = provenance.up_to_date_stamp(stamp_path, key,
                                        [Path(db_path), Path(reports_dir) / "calibration.md"])
    if not force and stamp:
        print("calibrate: up to date (inputs, parameters and code unchanged)", file=sys.stderr)
        return stamp

    timings: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        return now

    with atomic_build(Path(db_path), params.duckdb) as build:
        con = build.con
        t = time.perf_counter()
        register_macros(con)
        set_variables(con, sql_variables(params))
        ingest.create_raw_vehicle_view(con, vehicles_path, "vehicles.csv")
        try:
            _run(con, "staging/01_stg_vehicle.sql")
        except PipelineError as exc:
            raise ingest.InputError(f"vehicles.csv: {exc}") from exc
        ingested = ingest_all(con, source.raw_dir, paths, hashes, Path(db_path).parent)
        stage_rows = {"staged": _run(con, "staging/03_stg_bus_log.sql")}
        # run state, not output: kept out of the (byte-reproducible) manifest
        timings["files_from_cache"] = sum(f.from_cache for f in ingested)
        timings["files_parsed"] = sum(not f.from_cache for f in ingested)
        _check_catalog(con)
        t = lap("ingest", t)
        for name in ("01_int_bus_log_deduped", "02_int_bus_log_rejects", "03_int_bus_log_derived"):
            stage_rows[name[3:]] = _run(con, f"intermediate/{name}.sql")
        t = lap("clean", t)
        stage_rows["power"] = _run(con, "intermediate/04_int_bus_log_power.sql")
        _run(con, "intermediate/05_fuel_lag_scan.sql")
        stage_rows["trips"] = _run(con, "intermediate/06_trip_split.sql")
        stage_rows["bus_log_clean"] = _run(con, "marts/01_bus_log_clean.sql")
        t = lap("power_split", t)
        counts = file_counts(con, ingested)
        write_frame(con, "calibration_file_counts", counts,
                     "source_file VARCHAR, raw_rows BIGINT, clean_rows BIGINT, "
                     "rejected_rows BIGINT",
                     "Rows per raw bus file: raw = clean + rejected.", COUNTS_DOC)
        lags = dict(con.execute("SELECT bus_id, lag_s FROM main.fuel_lag_scan WHERE chosen"
                                ).fetchall())
        groups = moment_groups(con, params.power_scale_kw)
        models, sweep, opmodes = fit_scopes(groups, lags, params)
        write_fit_tables(con, models, sweep, opmodes)
        t = lap("fit", t)
        _run(con, "marts/02_fuel_model_metrics.sql")
        t = lap("metrics", t)
        rejects_by_reason = con.execute(
            "SELECT regexp_replace(reason, ' \\(.*\\)', '') AS reason, count(*) AS n "
            "FROM main.bus_log_rejects GROUP BY 1 ORDER BY 1").fetchall()
        section = {
            "job": JOB,
            "synthetic_sample": source.synthetic,
            "raw_dir": str(source.raw_dir),
            "inputs_sha256": input_hashes,
            "parameters": params_dict,
            "config_file": str(config_path) if config_path else None,
            "rows": {
                "per_file": counts.to_dict("records"),
                "raw_total": int(counts.raw_rows.sum()),
                "clean_total": int(counts.clean_rows.sum()),
                "rejected_total": int(counts.rejected_rows.sum()),
                "rejected_by_reason": {r: int(n) for r, n in rejects_by_reason},
                "stages": {k: int(v) for k, v in stage_rows.items()},
            },
            "fuel_sensor_lag_s": {k: int(v) for k, v in sorted(lags.items())},
            "code_version": provenance.git_commit(),
            "code_sha256": provenance.code_hash(CODE_SOURCES),
            "packages": provenance.package_versions(),
            "python": sys.version.split()[0],
            "tables": list(CONTRACT_TABLES),
        }
        run_info = pd_frame({"synthetic_sample": [source.synthetic],
                             "raw_dir": [str(source.raw_dir)],
                             "code_version": [section["code_version"]],
                             "raw_rows": [section["rows"]["raw_total"]]})
        write_frame(con, "calibration_run", run_info,
                     "synthetic_sample BOOLEAN, raw_dir VARCHAR, code_version VARCHAR, "
                     "raw_rows BIGINT",
                     "The calibration run the fuel-model tables come from (one row).",
                     {"synthetic_sample": "True when the inputs are the synthetic sample.",
                      "raw_dir": "Raw directory read.", "code_version": "Git commit.",
                      "raw_rows": "Raw bus-log rows read."})
        _export_parquet(con, Path(db_path).parent)
    t = lap("warehouse_swap", t)
    from pipeline.report.calibration import write_calibration_report
    write_calibration_report(Path(db_path), Path(reports_dir), section)
    lap("report", t)
    timings["total"] = round(time.perf_counter() - started, 3)
    provenance.write_json(stamp_path, {"build_key": key, "timings_s": timings})
    provenance.write_json(Path(db_path).parent / f"{JOB}_timings.json", timings)
    return section


def pd_frame(data: dict):
    """A pandas DataFrame (pandas imported on use: the no-op path must stay fast)."""
    import pandas as pd

    return pd.DataFrame(data)


def _export_parquet(con, out_dir: Path) -> None:
    """Write the clean and rejected rows as Parquet beside the warehouse, ordered."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for table, order in (("bus_log_clean", "bus_id, trip_id, ts"),
                         ("bus_log_rejects", "source_file, source_line")):
        target = out_dir / f"{table}.parquet"
        tmp = out_dir / f".{table}.parquet.tmp"
        con.execute(f"COPY (SELECT * FROM main.{table} ORDER BY {order}) TO '{tmp}' "
                    "(FORMAT parquet, COMPRESSION zstd)")
        tmp.replace(target)
