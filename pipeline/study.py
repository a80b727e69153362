"""The study-report job: simulator logs -> follow percentages -> analyses -> report.

Stages (study.md section 5):

1. **Ingest** the catalogs (``sql/study/staging``: scenarios, surveys) line by line, each
   line keeping its file and line number; values are cast explicitly. Whole-file or
   wrong-export problems stop the run with one line naming the file, line and problem.
2. **Clean and derive** the simulator logs batch by batch (:mod:`pipeline.study_ingest`,
   in worker processes on large inputs): a typed read where it is safe, the SQL staging
   line by line otherwise (a garbled row is quarantined with a reason,
   ``sim_log_rejects``), then the NumPy kernel (:mod:`pipeline.study_clean`): runs in
   time order, duplicate time stamps dropped (first kept), dt per sample, acceleration,
   the speed 1 s earlier by linear interpolation, the follow rules and per-pass sums.
   The results are kept per content in the study store (``data_clean/study_cache/``).
3. **Marts** (``sql/study/marts``): ``sim_log_clean`` (a view over the store),
   ``follow_pct`` per participant x scenario x intersection, descriptives, speed
   profiles and per-pass bus energy, from the per-pass tables.
4. **Analyses** (Python on the per-cell aggregates only): the analyses declared in
   ``config/study.toml`` with :mod:`pipeline.stats`, the within-subject re-analysis,
   the guidance effect and the reproduction of the published tables.
5. **Report** (:mod:`pipeline.report.study`): reads only the warehouse, read-only.
"""

from __future__ import annotations

import math
import re
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache
from itertools import combinations
from pathlib import Path
from stat import S_ISREG

import numpy as np
import pandas as pd
from scipy import stats as sps

from pipeline import ingest, provenance, published, study_ingest
from pipeline import stats as st
from pipeline import study_clean as sc
from pipeline.calibration import register_macros
from pipeline.clean_store import keep_previous_build, store_lock
from pipeline.config import (
    CONFIG_DIR,
    DEFAULT_RAW_DIR,
    SAMPLE_DIR,
    SAMPLE_MARKER,
    SIMULATOR_MARKER,
    SQL_DIR,
    ConfigError,
    DuckDBSettings,
)
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS
from pipeline.physics import Vehicle
from pipeline.warehouse import (
    PipelineError,
    atomic_build,
    comment_model,
    comment_table,
    connect,
    first_row,
    parse_model,
    quote_literal,
    run_model,
    set_variables,
    warehouse_file,
)

JOB = "study-report"

# ------------------------------------------------------------------------- parameters --

ANALYSIS_KINDS = ("frequencies", "ttest", "anova", "guidance_effect")
FOLLOW_FACTORS = ("scenario", "intersection")
PAIR_COLUMNS = ("participant_id", "scenario", "intersection")
PASS_METRICS = ("stops", "min_speed_mph", "fuel_ml", "mean_speed_mph", "duration_s",
                "stopped_s", "positive_energy_kwh")


@dataclass(frozen=True)
class VehicleDefaults:
    """The diesel bus used for energy when the warehouse holds no ``vehicle`` table."""

    mass_kg: float = 12840.0
    drag_coefficient: float = 0.78
    frontal_area_m2: float = 7.4
    cr0: float = 1.25
    cr1: float = 0.0328
    """h/km."""
    cr2: float = 4.575
    driveline_efficiency: float = 0.94
    altitude_factor: float = 1.0
    rotational_mass_factor: float = 0.1


@dataclass(frozen=True)
class Analysis:
    """One analysis declared in the study config (``[[analysis]]``).

    Attributes
    ----------
    name : unique name (the ``analysis`` column of the result tables).
    kind : frequencies, ttest, anova or guidance_effect.
    title : heading in the report.
    survey : frequencies only: ``pre`` or ``post``.
    factor : ttest/anova: ``scenario`` or ``intersection`` (the grouping of follow_pct).
    groups : ttest: the two levels compared (a, b); anova: optional subset of levels.
    scenarios : scenarios whose follow percentages enter (empty = all with one).
    pair_on : columns matching observations for the within-subject paired tests.
    published : the paper's table reproduced (``Table 4``, ``Table 5``, ``Table 6`` ...).
    published_posthoc : anova: the paper's Tukey table (``Table 7``, ``Table 9``).
    pairs : guidance_effect: (no-information scenario, voice scenario) pairs.
    metrics : guidance_effect: pass_energy columns compared.
    """

    name: str
    kind: str
    title: str = ""
    survey: str = "pre"
    factor: str = ""
    groups: tuple = ()
    scenarios: tuple = ()
    pair_on: tuple = ()
    published: str = ""
    published_posthoc: str = ""
    pairs: tuple = ()
    metrics: tuple = ()


DEFAULT_ANALYSES = (
    Analysis("demographics", "frequencies", "Pre-survey demographics", survey="pre",
             published="Table 4"),
    Analysis("post_survey", "frequencies", "Post-survey answers", survey="post"),
    Analysis("follow_by_guidance", "ttest",
             "Follow percentage by guidance type (uphill, no traffic, one lane)",
             factor="scenario", groups=(5, 9), pair_on=("participant_id",),
             published="Table 5"),
    Analysis("follow_by_intersection_recommended_speed", "anova",
             "Follow percentage by intersection, recommended-speed voice",
             factor="intersection", scenarios=(5, 6, 7, 8), pair_on=("participant_id",),
             published="Table 6", published_posthoc="Table 7"),
    Analysis("follow_by_intersection_speed_change", "anova",
             "Follow percentage by intersection, speed-change voice",
             factor="intersection", scenarios=(9,), pair_on=("participant_id",),
             published="Table 8", published_posthoc="Table 9"),
    Analysis("guidance_effect", "guidance_effect",
             "Guidance effect per intersection pass (no information vs voice, same road "
             "and traffic)", pairs=((1, 5), (2, 6), (3, 7), (4, 8), (1, 9)),
             metrics=("stops", "min_speed_mph", "fuel_ml"),
             pair_on=("participant_id",)),
)


@dataclass(frozen=True)
class StudyParams:
    """Parameters of the study-report job (units in the names); see config/study.toml."""

    zone_upstream_m: float = 200.0
    """Eco-Speed-Control area starts this far before the stop bar."""
    zone_downstream_m: float = 200.0
    """... and ends this far after it."""
    recommended_speed_tolerance_mph: float = 3.0
    """A sample follows a recommended speed when |speed - recommended| <= this."""
    speed_change_window_s: float = 1.0
    """dv is the speed change over this window (speed interpolated at t - window)."""
    speed_change_threshold_mph: float = 0.5
    """increase: dv >= +this; decrease: dv <= -this; no change: |dv| < this."""
    max_speed_mph: float = 100.0
    """Speeds above this are quarantined as impossible."""
    max_abs_accel_mps2: float = 10.0
    """A logged acceleration beyond +/- this (about 1 g) is quarantined as impossible (one
    wild value would dominate a pass's bus energy)."""
    n_intersections: int = 3
    """Intersection numbers outside 1..n stop the run."""
    stop_speed_mph: float = 2.0
    """A stop is a run of consecutive samples below this speed."""
    pass_complete_tolerance_m: float = 10.0
    """A pass is complete when it reaches within this of both ends of the area."""
    speed_profile_bin_m: float = 10.0
    """Distance bins of the speed profiles."""
    max_dt_s: float = 1.0
    """An interval between consecutive samples of a run longer than this is a logging gap
    (s): ten steps of the 10 Hz log (0.1 s, jitter 0.08-0.12 s) and the speed-change
    window, so jitter, a few lost rows and irregular sampling up to 1 s are ordinary
    sampling, while a longer interval hides a whole window of driving."""
    alpha: float = 0.05
    """Significance level of conclusions and assumption checks."""
    confidence: float = 0.95
    """Level of the confidence intervals."""
    power: float = 0.80
    """Power of the sensitivity analyses: the smallest effect each between-groups test
    (t-test, ANOVA) detects with this probability at ``alpha`` (table
    ``sensitivity_result``)."""
    vehicle_defaults: VehicleDefaults = field(default_factory=VehicleDefaults)
    duckdb: DuckDBSettings = field(default_factory=DuckDBSettings)
    analyses: tuple[Analysis, ...] = DEFAULT_ANALYSES


_TUPLE_FIELDS = ("groups", "scenarios", "pair_on", "pairs", "metrics")


def _analysis_from_toml(raw: dict, where: str) -> Analysis:
    known = {f.name for f in fields(Analysis)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown analysis key '{unknown[0]}'")
    for key in ("name", "kind"):
        if key not in raw:
            raise ConfigError(f"{where}: an analysis needs '{key}'")
    values = dict(raw)
    for key in _TUPLE_FIELDS:
        if key in values:
            if not isinstance(values[key], list):
                raise ConfigError(f"{where}: analysis '{raw['name']}': {key} must be a list")
            values[key] = tuple(tuple(v) if isinstance(v, list) else v for v in values[key])
    return Analysis(**values)


def _validate(params: StudyParams, source: str) -> StudyParams:
    def bad(msg: str) -> ConfigError:
        return ConfigError(f"{source}: {msg}")

    for name in ("zone_upstream_m", "zone_downstream_m", "recommended_speed_tolerance_mph",
                 "speed_change_window_s", "speed_change_threshold_mph", "max_speed_mph",
                 "max_abs_accel_mps2", "stop_speed_mph", "speed_profile_bin_m", "max_dt_s"):
        value = getattr(params, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise bad(f"{name} must be a positive number, got {value!r}")
    if not isinstance(params.n_intersections, int) or params.n_intersections < 1:
        raise bad("n_intersections must be a positive integer")
    tol = params.pass_complete_tolerance_m
    if isinstance(tol, bool) or not isinstance(tol, int | float) or tol < 0:
        raise bad("pass_complete_tolerance_m must be a number >= 0")
    for name in ("alpha", "confidence", "power"):
        value = getattr(params, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
            raise bad(f"{name} must be a number in (0, 1)")
    if not params.power > params.alpha:
        raise bad(f"power ({params.power:g}) must exceed alpha ({params.alpha:g})")
    names = [a.name for a in params.analyses]
    if len(set(names)) != len(names):
        raise bad("analysis names must be unique")
    for a in params.analyses:
        where = f"analysis '{a.name}'"
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", a.name):
            raise bad(f"{where}: name must be an identifier")
        if a.kind not in ANALYSIS_KINDS:
            raise bad(f"{where}: kind must be one of {', '.join(ANALYSIS_KINDS)}")
        if a.kind == "frequencies":
            if a.survey not in ("pre", "post"):
                raise bad(f"{where}: survey must be 'pre' or 'post'")
            if a.published and a.published != "Table 4":
                raise bad(f"{where}: only 'Table 4' is a published frequency table")
            continue
        if a.kind in ("ttest", "anova"):
            if a.factor not in FOLLOW_FACTORS:
                raise bad(f"{where}: factor must be one of {', '.join(FOLLOW_FACTORS)}")
            if a.kind == "ttest" and len(a.groups) != 2:
                raise bad(f"{where}: a ttest needs exactly two groups")
            if a.kind == "anova" and a.groups and len(a.groups) < 2:
                raise bad(f"{where}: an anova needs at least two groups")
            if a.factor in a.pair_on:
                raise bad(f"{where}: pair_on cannot include the factor '{a.factor}'")
            tables = published.PUBLISHED_TESTS if a.kind == "ttest" else published.PUBLISHED_ANOVAS
            if a.published and a.published not in tables:
                raise bad(f"{where}: '{a.published}' is not a published {a.kind} table "
                          f"({', '.join(tables)})")
            if a.published_posthoc and a.published_posthoc not in published.PUBLISHED_TUKEY:
                raise bad(f"{where}: '{a.published_posthoc}' is not a published Tukey table")
        if a.kind == "guidance_effect":
            if not a.pairs or any(len(p) != 2 for p in a.pairs):
                raise bad(f"{where}: pairs must be a list of [none, voice] scenario pairs")
            unknown = [m for m in a.metrics if m not in PASS_METRICS]
            if not a.metrics or unknown:
                raise bad(f"{where}: metrics must be among {', '.join(PASS_METRICS)}")
        if "participant_id" not in a.pair_on or any(c not in PAIR_COLUMNS for c in a.pair_on):
            raise bad(f"{where}: pair_on must include participant_id and only use "
                      f"{', '.join(PAIR_COLUMNS)}")
    return params


def load_study_params(path: Path | None) -> StudyParams:
    """Parameters of the study job from a TOML file (defaults where absent).

    Raises
    ------
    ConfigError
        Unreadable or invalid TOML, an unknown key, or an invalid value.
    """
    if path is None:
        return _validate(StudyParams(), "defaults")
    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: config file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    known = {f.name for f in fields(StudyParams)} - {"analyses"} | {"analysis"}
    values: dict = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(f"{path}: unknown parameter '{key}'")
        if key == "analysis":
            if not isinstance(value, list):
                raise ConfigError(f"{path}: 'analysis' must be an array of tables [[analysis]]")
            values["analyses"] = tuple(_analysis_from_toml(a, str(path)) for a in value)
        elif key in ("duckdb", "vehicle_defaults"):
            cls = DuckDBSettings if key == "duckdb" else VehicleDefaults
            sub = {f.name for f in fields(cls)}
            if not isinstance(value, dict) or set(value) - sub:
                extra = sorted(set(value) - sub) if isinstance(value, dict) else [key]
                raise ConfigError(f"{path}: unknown parameter '{key}.{extra[0]}'")
            if key == "vehicle_defaults":
                bad_value = next((k for k, v in value.items()
                                  if isinstance(v, bool) or not isinstance(v, int | float)), None)
                if bad_value:
                    raise ConfigError(f"{path}: parameter 'vehicle_defaults.{bad_value}' must "
                                      f"be a number (got {value[bad_value]!r})")
                value = {k: float(v) for k, v in value.items()}
            try:
                values[key] = replace(cls(), **value)
            except ConfigError as exc:
                raise ConfigError(f"{path} [{key}]: {exc}") from exc
        else:
            values[key] = value
    try:
        params = replace(StudyParams(), **values)
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return _validate(params, str(path))


def study_params_dict(params: StudyParams) -> dict:
    """A JSON-ready dict of the parameters (manifest, report, build key)."""
    out = asdict(params)
    out["analyses"] = [{k: v for k, v in a.items() if v not in ("", ())}
                       for a in out["analyses"]]

    def lists(value):
        if isinstance(value, tuple | list):
            return [lists(v) for v in value]
        if isinstance(value, dict):
            return {k: lists(v) for k, v in value.items()}
        return value
    return lists(out)


def sql_variables(params: StudyParams) -> dict:
    """The parameters the SQL models read with ``getvariable``."""
    names = ("zone_upstream_m", "zone_downstream_m", "recommended_speed_tolerance_mph",
             "speed_change_window_s", "speed_change_threshold_mph", "max_speed_mph",
             "max_abs_accel_mps2", "n_intersections", "stop_speed_mph", "pass_complete_tolerance_m",
             "speed_profile_bin_m")
    return {n: getattr(params, n) for n in names}


# ----------------------------------------------------------------------------- inputs --

SIM_REQUIRED = ("participant_id", "scenario", "time_s", "intersection",
                "distance_to_stopbar_m", "speed_mph", "signal_color")
SIM_OPTIONAL = ("signal_phase", "throttle", "acceleration_mps2", "recommended_speed_mph",
                "advice")
SCENARIO_REQUIRED = ("scenario", "information", "grade")
SCENARIO_OPTIONAL = ("traffic", "road", "lanes")
RESERVED_SURVEY_COLUMNS = ("source_file", "source_line", "field_error", "raw_line", "problem",
                           "has_logs", "n_runs", "n_samples")


@dataclass(frozen=True)
class StudySource:
    """Where the job reads from and whether that is the synthetic sample."""

    raw_dir: Path
    synthetic: bool


SIMULATOR_SUFFIXES = (".csv",)


def simulator_files(raw_dir: Path) -> list[Path]:
    """The simulator log files ``raw_dir/simulator/*.csv`` in a stable order."""
    return ingest.data_files(Path(raw_dir) / "simulator", SIMULATOR_SUFFIXES)


def _is_synthetic(raw_dir: Path) -> bool:
    return (raw_dir / SIMULATOR_MARKER).exists() or (raw_dir / SAMPLE_MARKER).exists()


def resolve_study_source(raw_dir: Path | None) -> StudySource:
    """The raw directory to analyse; the bundled sample (``data_sample/``, generated on
    first use) when none is given and ``data_raw/simulator/`` holds no logs.

    Raises
    ------
    PipelineError
        A user-given raw directory is missing or has no simulator logs.
    """
    if raw_dir is None:
        if simulator_files(DEFAULT_RAW_DIR):
            return StudySource(DEFAULT_RAW_DIR, _is_synthetic(DEFAULT_RAW_DIR))
        if not (SAMPLE_DIR / SIMULATOR_MARKER).exists():
            from pipeline.sample_data import ensure_bundled_sample
            ensure_bundled_sample(SAMPLE_DIR, "simulator")
        return StudySource(SAMPLE_DIR, True)
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise PipelineError(f"{raw_dir}: raw directory not found")
    if not simulator_files(raw_dir):
        raise PipelineError(f"{raw_dir / 'simulator'}: no simulator log files (*.csv)")
    return StudySource(raw_dir, _is_synthetic(raw_dir))


@dataclass(frozen=True)
class CsvInput:
    """A raw CSV file and where the contract's columns sit in its lines."""

    path: Path
    display: str
    kind: str
    header_line: str
    n_fields: int
    columns: dict
    """canonical column name -> 1-based field index."""


@lru_cache(maxsize=4096)
def _canonical(name: str) -> str:
    """A column name as matched (cached: every simulator file repeats the same header)."""
    return re.sub(r"[^0-9a-z]+", "_", name.strip().lower()).strip("_")


def map_csv(path: Path, display: str, kind: str, required: tuple[str, ...],
            optional: tuple[str, ...] | None) -> CsvInput:
    """Read a CSV header and map it onto the contract (``optional=None``: keep every column,
    as for the surveys, whose answers are whatever the questionnaire asked).

    Raises
    ------
    ingest.InputError
        Empty or unreadable file, no data rows, duplicate or missing required column.
    """
    try:
        info = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        info = None
    except OSError as exc:
        raise ingest.InputError(f"{display}: cannot read file ({exc.strerror})") from exc
    if info is None or not S_ISREG(info.st_mode):
        raise ingest.InputError(f"{display}: file not found")
    if info.st_size == 0:
        raise ingest.InputError(f"{display}: empty file")
    # (one open for the header and the first data line: three opens and two stats per
    # file took 2.1 s of the 100M-row study's 15,456 files)
    names, header_line, has_data = ingest.csv_head(path, display)
    header = list(names)
    if header:
        header[0] = header[0].lstrip("\ufeff")
    header_line = header_line.lstrip("\ufeff")
    if not has_data:
        raise ingest.InputError(f"{display}: no data rows (header only)")
    columns = ingest.named_columns(header, display, key=_canonical, unnamed_ok=False)
    for name in required:
        if name not in columns:
            raise ingest.InputError(f"{display}: missing required column '{name}'")
    if optional is None:
        reserved = [c for c in columns if c in RESERVED_SURVEY_COLUMNS]
        if reserved:
            raise ingest.InputError(f"{display}: column name '{reserved[0]}' is reserved")
        keep = dict(columns)
    else:
        keep = {c: columns[c] for c in (*required, *optional) if c in columns}
    return CsvInput(path=path, display=display, kind=kind, header_line=header_line,
                    n_fields=len(header), columns=keep)


def _lines_select(inputs: list[CsvInput], canon: list[str]) -> str:
    """SELECT of every data line of ``inputs`` (same layout) as canonical VARCHAR columns."""
    first = inputs[0]
    n = first.n_fields
    files = "[" + ", ".join(quote_literal(str(i.path)) for i in inputs) + "]"
    field_error = ingest.line_problem_sql("raw_line", "f", n)
    cols = []
    for c in canon:
        idx = first.columns.get(c)
        cols.append(f"CAST(nullif(f[{idx}], '') AS VARCHAR) AS \"{c}\""
                    if idx else f"CAST(NULL AS VARCHAR) AS \"{c}\"")
    return (f"SELECT source_file, source_line, raw_line, {field_error} AS field_error, "
            + ", ".join(cols) +
            f"\nFROM (SELECT source_file, source_line, raw_line, csv_fields(raw_line) AS f"
            f"\n      FROM build.raw_lines WHERE source_line > 1 AND path IN (SELECT unnest("
            f"{files})))")


def create_line_tables(con, inputs: list[CsvInput], table: str = "raw_lines") -> None:
    """``build.<table>``: every line of every input with its file and line number.

    Lines are numbered in file order (header = 1) by reading each file whole with
    ``ingest.lines_scan``; the first line of each file is checked against the header
    Python read, which guards the numbering. An empty ``inputs`` gives an empty table.
    """
    con.execute("CREATE SCHEMA IF NOT EXISTS build")
    if not inputs:
        con.execute(f"CREATE OR REPLACE TABLE build.{table} (path VARCHAR, source_file VARCHAR, "
                    "source_line BIGINT, raw_line VARCHAR)")
        return
    files = pd.DataFrame({"path": [str(i.path) for i in inputs],
                          "source_file": [i.display for i in inputs],
                          "header_line": [i.header_line for i in inputs]})
    con.register("study_input_df", files)
    con.execute(f"CREATE OR REPLACE TABLE build.{table}_file AS SELECT * FROM study_input_df")
    con.unregister("study_input_df")
    scan = ingest.lines_scan([(i.path, i.display) for i in inputs])
    con.execute(f"""
        CREATE OR REPLACE TABLE build.{table} AS
        SELECT m.path, m.source_file,
               CAST(r.rn - min(r.rn) OVER (PARTITION BY r.filename) + 1 AS BIGINT) AS source_line,
               rtrim(r.line, chr(13)) AS raw_line
        FROM (SELECT filename, line, row_number() OVER () AS rn
              FROM {scan}) AS r
        JOIN build.{table}_file AS m ON m.path = r.filename""")
    bad = first_row(con.execute(f"""
        SELECT m.source_file FROM build.{table}_file AS m
        LEFT JOIN build.{table} AS l ON l.path = m.path AND l.source_line = 1
        WHERE l.raw_line IS NULL
           OR ltrim(l.raw_line, chr(65279)) <> m.header_line
        ORDER BY 1 LIMIT 1"""))
    if bad:
        raise PipelineError(f"{bad[0]}: lines could not be numbered reliably (internal error)")


def create_raw_table(con, name: str, inputs: list[CsvInput], canon: list[str]) -> None:
    """``build.<name>``: the data lines of ``inputs`` as canonical VARCHAR columns."""
    if not inputs:
        cols = ", ".join(f'"{c}" VARCHAR' for c in canon)
        con.execute(f"CREATE OR REPLACE TABLE build.{name} (source_file VARCHAR, source_line "
                    f"BIGINT, raw_line VARCHAR, field_error VARCHAR, {cols})")
        return
    groups: dict[tuple, list[CsvInput]] = {}
    for i in inputs:
        key = (i.n_fields, tuple(i.columns.get(c) for c in canon))
        groups.setdefault(key, []).append(i)
    union = "\nUNION ALL\n".join(_lines_select(g, canon) for g in groups.values())
    con.execute(f"CREATE OR REPLACE TABLE build.{name} AS {union}")


# ------------------------------------------------------------------------ SQL stages --

def _run(con, relative: str) -> int:
    return run_model(con, parse_model(SQL_DIR / "study" / relative))


def _raise_first(con, relation: str, column: str) -> None:
    row = first_row(con.execute(
        f"SELECT source_file, source_line, {column}, count(*) OVER () FROM {relation} "
        f"WHERE {column} IS NOT NULL ORDER BY source_file, source_line LIMIT 1"))
    if row:
        more = f" (and {row[3] - 1} more line{'s' if row[3] > 2 else ''})" if row[3] > 1 else ""
        raise ingest.InputError(f"{row[0]}: line {row[1]}: {row[2]}{more}")


def _raise_problems(problems: list, staged_runs: dict[str, list]) -> None:
    """Stop on the first problem of the batches, in the order the staging checks them:
    a wrong export or catalog value, a run logged slower than max_dt_s, then a run in
    two files (``staged_runs``: per file, the [participant, scenario] pairs of its staged
    rows, quarantined ones included), then time running backwards.

    Raises
    ------
    ingest.InputError
        One line naming file, line and problem.
    """
    def raise_first(kind: str, unit: str = "line") -> None:
        found = sorted((p for p in problems if p.kind == kind),
                       key=lambda p: (p.source_file, p.source_line))
        if found:
            first, total = found[0], sum(p.count for p in found)
            more = (f" (and {total - 1} more {unit}{'s' if total > 2 else ''})"
                    if total > 1 else "")
            raise ingest.InputError(f"{first.source_file}: line {first.source_line}: "
                                    f"{first.message}{more}")

    raise_first("file")
    raise_first("step", "run")
    files: dict[tuple, set[str]] = {}
    for source_file, runs in staged_runs.items():
        for pid, scenario in runs:
            files.setdefault((pid, scenario), set()).add(source_file)
    for (pid, scenario), names in sorted(files.items()):
        if len(names) > 1:
            first, second = sorted(names)[:2]
            raise ingest.InputError(f"{first}: duplicated run: participant '{pid}' scenario "
                                    f"{scenario} is also in {second}")
    raise_first("time")


def study_context(con, params: StudyParams, energy: EnergyModel) -> study_ingest.StudyContext:
    """What the cleaning of a batch needs: the scenario catalog, the roster, the
    parameters and the energy model (after the catalogs are staged on ``con``)."""
    scenarios = tuple(con.execute("SELECT * FROM main.scenario ORDER BY scenario").df()
                      .to_dict("records"))
    scenarios = tuple({k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()}
                      for r in scenarios)
    roster = tuple(r[0] for r in con.execute(
        "SELECT participant_id FROM build.stg_pre_survey WHERE problem IS NULL "
        "ORDER BY 1").fetchall())
    rules = sc.FollowRules(**{f.name: float(getattr(params, f.name))
                              for f in fields(sc.FollowRules)})
    vehicle = Vehicle(**{k: float(v) for k, v in energy.vehicle.items()})
    bus = sc.BusModel(vehicle, a0=energy.a0, a1=energy.a1, a2=energy.a2)
    variables = {**sql_variables(params), **energy_variables(energy)}
    return study_ingest.StudyContext(scenarios=scenarios, roster=roster, variables=variables,
                                     rules=rules, bus=bus, max_speed_mph=params.max_speed_mph,
                                     max_abs_accel_mps2=params.max_abs_accel_mps2,
                                     n_intersections=int(params.n_intersections))


CLEAN_CODE = ("pipeline/study.py", "pipeline/study_ingest.py", "pipeline/study_clean.py",
              "pipeline/clean_store.py", "pipeline/physics.py", "pipeline/fuel_model.py",
              "pipeline/warehouse.py", "sql/macros.sql", "sql/study/staging",
              "sql/study/intermediate")
"""The code that decides a simulator file's stored rows (part of its store key)."""


def clean_digest(ctx) -> str:
    """Digest of the cleaning code and of everything a batch reads besides its files."""
    import hashlib
    import json

    payload = json.dumps(asdict(ctx), sort_keys=True, default=str)
    return hashlib.sha256(f"{provenance.code_hash(CLEAN_CODE)}|{payload}".encode()).hexdigest()


def clean_simulator_files(con, sims: list[CsvInput], ctx, store_dir: Path,
                          facts: tuple[dict, dict] | None = None, pool=None, workers: int = 1,
                          progress=None, memory_limit: str = "1GB", timings: dict | None = None
                          ) -> tuple[list[dict], int]:
    """Bring the store up to date with the simulator files; return the live entries (in
    file order) and how many files were cleaned now.

    Raises
    ------
    ingest.InputError
        A value stops the run (see :func:`_raise_problems`).
    """
    hashes, stats = facts or ingest.cached_file_facts([i.path for i in sims], None)
    digest = clean_digest(ctx)
    known = study_ingest.load_entries(store_dir)
    files = [study_ingest.SimFile(i, study_ingest.file_key(hashes[str(i.path)], i.display,
                                                             digest),
                                  stats[str(i.path)].data_lines,
                                  stats[str(i.path)].has_blank_line) for i in sims]
    todo = [f for f in files if f.key not in known]
    jobs = study_ingest.batches(todo, workers if pool is not None else 1)
    if pool is not None and len(jobs) > 1:
        results = pool.map(study_ingest.clean_batch_in_worker,
                           [(batch, ctx, store_dir) for batch in jobs])
    else:
        # a connection of its own, as a worker has (the batch's tables stay off the build)
        scratch = connect(":memory:", DuckDBSettings(threads=1, memory_limit=memory_limit))
        register_macros(scratch)
        results = [study_ingest.clean_batch(scratch, batch, ctx, store_dir) for batch in jobs]
        scratch.close()
    problems = []
    spent: dict[str, float] = {}
    live_keys = {f.key for f in files}
    staged_runs = {e["source_file"]: e["staged_runs"] for e in known.values()
                   if e["key"] in live_keys}
    for batch, result in zip(jobs, results, strict=True):
        problems.extend(result.problems)
        staged_runs.update(result.staged_runs)
        for k, v in result.seconds.items():
            spent[k] = spent.get(k, 0.0) + v
        for e in result.entries:
            known[e["key"]] = e
        if progress:
            for f in batch:
                progress.advance(f.data_lines)
    entries = [known[f.key] for f in files if f.key in known]
    _raise_problems(problems, staged_runs)
    if timings is not None:
        timings.update({f"batches_{k}_s": round(v, 3) for k, v in spent.items()})
    return entries, len(todo)


def create_store_tables(con, store_dir: Path, entries: list[dict], persistent: bool) -> None:
    """The build tables and views over the store: ``build.sim_file_rows`` (per file),
    ``build.sim_run``, ``build.sim_pass``, ``build.sim_pass_bin``, ``main.sim_log_rejects``
    and ``main.sim_log_clean`` (a view over the store when ``persistent``, else a table)."""
    rows = pd.DataFrame([{k: e[k] for k in ("source_file", "raw_rows", "clean_rows",
                                            "rejected_rows")} for e in entries])
    con.register("study_entries_df", rows)
    con.execute("CREATE OR REPLACE TABLE build.sim_file_rows AS SELECT source_file, "
                "CAST(raw_rows AS BIGINT) AS raw_rows, CAST(clean_rows AS BIGINT) AS clean_rows, "
                "CAST(rejected_rows AS BIGINT) AS rejected_rows FROM study_entries_df")
    con.unregister("study_entries_df")
    runs = pd.DataFrame([{"participant_id": p, "scenario": s, "n_samples": n,
                          "source_file": e["source_file"]}
                         for e in entries for p, s, n in e["runs"]],
                        columns=["participant_id", "scenario", "n_samples", "source_file"])
    con.register("study_runs_df", runs)
    con.execute("CREATE OR REPLACE TABLE build.sim_run AS SELECT CAST(participant_id AS VARCHAR) "
                "AS participant_id, CAST(scenario AS INTEGER) AS scenario, CAST(n_samples AS "
                "BIGINT) AS n_samples, CAST(source_file AS VARCHAR) AS source_file "
                "FROM study_runs_df ORDER BY participant_id, scenario")
    con.unregister("study_runs_df")
    for table, kind in (("sim_pass", "pass"), ("sim_pass_bin", "bin")):
        con.execute(f"CREATE OR REPLACE TABLE build.{table} AS SELECT * EXCLUDE (source_file) "
                    f"FROM ({study_ingest.stored_sql(store_dir, entries, kind)})")
    rejects = parse_model(SQL_DIR / "study" / "intermediate" / "02_sim_log_rejects.sql")
    con.execute("CREATE OR REPLACE TABLE main.sim_log_rejects AS SELECT * FROM ("
                f"{study_ingest.stored_sql(store_dir, entries, 'rejects')}) "
                "ORDER BY source_file, source_line")
    comment_model(con, rejects)
    view = parse_model(SQL_DIR / "study" / "marts" / "03_sim_log_clean.sql")
    view = replace(view, body=view.body.replace(
        "__STORED_CLEAN_ROWS__", study_ingest.stored_sql(store_dir, entries, "clean")))
    if not persistent:
        view = replace(view, materialized="table")
    run_model(con, view)


@dataclass(frozen=True)
class StoreOutcome:
    """The simulator files' store entries this build reads, and how many were cleaned now
    (the others came from the store)."""

    entries: list[dict]
    files_cleaned: int


def stage_and_clean(con, source: StudySource, params: StudyParams,
                    energy: EnergyModel | None = None, store_dir: Path | None = None,
                    facts: tuple[dict, dict] | None = None, pool=None, workers: int = 1,
                    progress=None, timings: dict | None = None,
                    sim_paths: list[Path] | None = None
                    ) -> tuple[list[CsvInput], dict, StoreOutcome]:
    """Ingest every raw file and build the SQL tables up to the marts.

    The connection must have the macros (``calibration.register_macros``). ``energy``
    defaults to :func:`resolve_energy_model` on the connection. ``store_dir`` is the
    study store (``None``: a temporary one, and ``sim_log_clean`` becomes a table);
    ``facts`` the simulator files' (hashes, line stats) when already known; ``sim_paths``
    the simulator files (:func:`simulator_files` of the raw directory) when already
    listed; ``pool`` a process
    pool of ``workers`` prepared by ``calibration.start_worker``; ``timings`` gets the
    seconds of its stages.

    Returns
    -------
    (inputs, stage row counts, the store's entries of the simulator files)

    Raises
    ------
    ingest.InputError
        A whole-file or wrong-export problem (one line naming file, line and problem).
    """
    import tempfile

    raw = source.raw_dir
    energy = energy or resolve_energy_model(con, params)
    set_variables(con, sql_variables(params))
    set_variables(con, energy_variables(energy))
    # (the caller's listing when it has one: one listing of 15,453 files is 0.2-0.3 s)
    sims = [map_csv(p, str(p.relative_to(raw)), "simulator", SIM_REQUIRED, SIM_OPTIONAL)
            for p in (sim_paths if sim_paths is not None else simulator_files(raw))]
    if not sims:
        raise ingest.InputError("simulator: no simulator log files (*.csv)")
    scen = map_csv(raw / "scenarios.csv", "scenarios.csv", "scenarios", SCENARIO_REQUIRED,
                   SCENARIO_OPTIONAL)
    pre = map_csv(raw / "surveys" / "pre_survey.csv", "surveys/pre_survey.csv", "pre_survey",
                  ("participant_id",), None)
    post_path = raw / "surveys" / "post_survey.csv"
    post = (map_csv(post_path, "surveys/post_survey.csv", "post_survey", ("participant_id",),
                    None) if post_path.exists() else None)
    catalogs = [scen, pre] + ([post] if post else [])
    inputs = catalogs + sims
    create_line_tables(con, catalogs)
    create_raw_table(con, "raw_scenario", [scen], [*SCENARIO_REQUIRED, *SCENARIO_OPTIONAL])
    create_raw_table(con, "raw_pre_survey", [pre], list(pre.columns))
    if post:
        create_raw_table(con, "raw_post_survey", [post], list(post.columns))
    else:
        con.execute("CREATE OR REPLACE TABLE build.raw_post_survey (source_file VARCHAR, "
                    "source_line BIGINT, raw_line VARCHAR, field_error VARCHAR, "
                    "participant_id VARCHAR)")
    rows: dict[str, int] = {}
    rows["scenarios"] = _run(con, "staging/01_stg_scenario.sql")
    _raise_first(con, "build.stg_scenario", "problem")
    _run(con, "staging/02_scenario.sql")
    rows["pre_survey"] = _run(con, "staging/03_stg_pre_survey.sql")
    _raise_first(con, "build.stg_pre_survey", "problem")
    rows["post_survey"] = _run(con, "staging/04_stg_post_survey.sql")
    _raise_first(con, "build.stg_post_survey", "problem")
    ctx = study_context(con, params, energy)
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="study-store-") as tmp:
        store = Path(store_dir) if store_dir is not None else Path(tmp)
        entries, cleaned = clean_simulator_files(con, sims, ctx, store, facts, pool, workers,
                                           progress, params.duckdb.memory_limit, timings)
        rows["staged"] = sum(e["raw_rows"] for e in entries)
        rows["kinematics"] = sum(e["clean_rows"] for e in entries)
        if rows["kinematics"] == 0:
            raise ingest.InputError("simulator: no usable samples (every line was quarantined; "
                                    "see sim_log_rejects)")
        timings["ingest_clean"] = round(time.perf_counter() - t0, 3)
        t0 = time.perf_counter()
        create_store_tables(con, store, entries, persistent=store_dir is not None)
        timings["store_tables"] = round(time.perf_counter() - t0, 3)
        t0 = time.perf_counter()
    create_file_rows(con)
    rows["sim_log_rejects"] = int(con.execute(
        "SELECT count(*) FROM main.sim_log_rejects").fetchall()[0][0])
    rows["sim_log_clean"] = rows["kinematics"]
    for name in ("01_participant", "02_post_survey", "04_follow_pct", "05_descriptives",
                 "06_speed_profile", "07_pass_energy", "08_run_coverage"):
        rows[name[3:]] = _run(con, f"marts/{name}.sql")
    _comment_survey_columns(con, "participant", pre)
    _comment_survey_columns(con, "post_survey", post)
    timings["marts"] = round(time.perf_counter() - t0, 3)
    return inputs, rows, StoreOutcome(entries, cleaned)


def create_file_rows(con) -> None:
    """``build.file_rows``: data lines and blank lines of every input file (the catalogs
    from ``build.raw_lines``, the simulator files from the store's entries)."""
    con.execute("""
        CREATE OR REPLACE TABLE build.file_rows AS
        SELECT source_file, count(*) FILTER (WHERE source_line > 1) AS raw_rows,
               count(*) FILTER (WHERE source_line > 1 AND (raw_line IS NULL
                                OR trim(raw_line) = '')) AS blank_rows
        FROM build.raw_lines GROUP BY source_file
        UNION ALL
        SELECT source_file, raw_rows, 0 FROM build.sim_file_rows""")


def _comment_survey_columns(con, table: str, survey: CsvInput | None) -> None:
    if survey is None:
        return
    for column in survey.columns:
        if column != "participant_id":
            con.execute(f"COMMENT ON COLUMN main.{table}.\"{column}\" IS "
                        f"{quote_literal(f'Answer to {column!r} in {survey.display}, as given (text).')}")


def file_counts(con) -> pd.DataFrame:
    """Rows per input file; for simulator files raw = clean + rejected is checked."""
    counts = con.execute("""
        WITH raw AS (SELECT source_file, raw_rows, blank_rows FROM build.file_rows),
        clean AS (SELECT source_file, count(*) AS n FROM main.sim_log_clean GROUP BY ALL),
        rejects AS (SELECT source_file, count(*) AS n FROM main.sim_log_rejects GROUP BY ALL)
        SELECT r.source_file,
               CASE WHEN r.source_file LIKE 'simulator/%' THEN 'simulator'
                    WHEN r.source_file = 'scenarios.csv' THEN 'scenarios'
                    ELSE replace(replace(r.source_file, 'surveys/', ''), '.csv', '') END AS kind,
               r.raw_rows,
               CASE WHEN r.source_file LIKE 'simulator/%' THEN coalesce(c.n, 0)
                    ELSE r.raw_rows - r.blank_rows END AS clean_rows,
               CASE WHEN r.source_file LIKE 'simulator/%' THEN coalesce(q.n, 0)
                    ELSE r.blank_rows END AS rejected_rows
        FROM raw AS r
        LEFT JOIN clean AS c USING (source_file)
        LEFT JOIN rejects AS q USING (source_file)
        ORDER BY kind <> 'scenarios', kind <> 'pre_survey', kind <> 'post_survey',
                 r.source_file""").df()
    bad = counts[counts.raw_rows != counts.clean_rows + counts.rejected_rows]
    if len(bad):
        row = bad.iloc[0]
        raise PipelineError(f"{row.source_file}: {row.raw_rows} raw rows but {row.clean_rows} "
                            f"clean + {row.rejected_rows} rejected (rows lost: internal error)")
    return counts


# ---------------------------------------------------------------------- energy model --

@dataclass(frozen=True)
class EnergyModel:
    """The bus model applied to the simulator speed traces."""

    fuel_source: str
    a0: float
    a1: float
    a2: float
    vehicle_source: str
    bus_id: str | None
    vehicle: dict


def _has_table(con, name: str) -> bool:
    return bool(con.execute("SELECT count(*) FROM duckdb_tables() WHERE schema_name = 'main' "
                            "AND table_name = ?", [name]).fetchall()[0][0])


def resolve_energy_model(con, params: StudyParams) -> EnergyModel:
    """The calibrated convex diesel model and diesel bus of the warehouse when present,
    else the published diesel coefficients and ``params.vehicle_defaults``."""
    coeffs = None
    if con is not None and _has_table(con, "fuel_model"):
        coeffs = first_row(con.execute(
            "SELECT a0, a1, a2 FROM main.fuel_model WHERE scope = 'vehicle_type' "
            "AND scope_id = 'diesel' AND model = 'convex'"))
    if coeffs and all(c is not None for c in coeffs):
        fuel_source = "calibrated (warehouse fuel_model: vehicle_type diesel, convex)"
        a0, a1, a2 = (float(c) for c in coeffs)
    else:
        fuel_source = "published diesel coefficients (study.md section 2; no calibrated model)"
        a0, a1, a2 = PUBLISHED_COEFFICIENTS["diesel"]
    names = [f.name for f in fields(VehicleDefaults)]
    row = None
    if con is not None and _has_table(con, "vehicle"):
        cur = con.execute(f"SELECT bus_id, {', '.join(names)} FROM main.vehicle "
                          "WHERE vehicle_type = 'diesel' ORDER BY bus_id LIMIT 1")
        row = first_row(cur)
    if row:
        vehicle = {n: float(v) for n, v in zip(names, row[1:], strict=True)}
        return EnergyModel(fuel_source, a0, a1, a2,
                           f"warehouse vehicle table (diesel bus {row[0]})", str(row[0]),
                           vehicle)
    return EnergyModel(fuel_source, a0, a1, a2,
                       "documented defaults (config vehicle_defaults; no calibrated vehicle)",
                       None, asdict(params.vehicle_defaults))


def energy_variables(model: EnergyModel) -> dict:
    """SQL variables of the energy model (``getvariable('bus_mass_kg')`` etc.)."""
    out = {f"bus_{k}": v for k, v in model.vehicle.items()}
    out.update({"fuel_a0": model.a0, "fuel_a1": model.a1, "fuel_a2": model.a2})
    return out


def _energy_for_key(db_path: Path, params: StudyParams) -> dict:
    """The energy model the job would use, read from the current warehouse (build key)."""
    if not Path(db_path).exists():
        return asdict(resolve_energy_model(None, params))
    try:
        con = connect(db_path, params.duckdb, read_only=True)
    except Exception:  # locked or unreadable: never up to date
        return {"unreadable": time.time()}
    try:
        return asdict(resolve_energy_model(con, params))
    finally:
        con.close()


# ------------------------------------------------------------------- result tables --

@dataclass(frozen=True)
class TableSpec:
    """A table written from Python: name, description and (column, type, doc) triples."""

    name: str
    description: str
    columns: tuple


def _spec(name: str, description: str, *columns: tuple[str, str, str]) -> TableSpec:
    return TableSpec(name, description, tuple(columns))


D, N, V, B = "DOUBLE", "BIGINT", "VARCHAR", "BOOLEAN"
AN = ("analysis", V, "Analysis name (config/study.toml).")
PAIRED_SENSITIVITY_COLUMNS = (
    ("dz_detectable", D, "Smallest |d_z| this test detects with probability `power` at "
                         "`alpha`, given n_pairs (before Holm's adjustment)."),
    ("dz_detectable_holm", D, "... at alpha / m, m the tests of its Holm family: the smallest "
                              "|d_z| Holm's procedure detects with that power lies between "
                              "dz_detectable and this."))

TABLES = {t.name: t for t in (
    _spec("study_file_counts",
          "Rows per raw input file. Simulator files: raw = clean (sim_log_clean) + rejected "
          "(sim_log_rejects). Scenario and survey files: rejected = blank lines skipped.",
          ("source_file", V, "Raw file, relative to the raw directory."),
          ("kind", V, "simulator, scenarios, pre_survey or post_survey."),
          ("raw_rows", N, "Data lines (after the header)."),
          ("clean_rows", N, "Rows used."),
          ("rejected_rows", N, "Rows quarantined (simulator) or blank lines skipped.")),
    _spec("study_summary", "Counts the report cites: participants, runs, cells, passes.",
          ("item", V, "What is counted."), ("value", N, "The count."),
          ("description", V, "Definition of the count.")),
    _spec("study_parameter", "Every parameter the study job used (config/study.toml).",
          ("name", V, "Parameter name (analyses: analysis.<name>)."),
          ("value", V, "Value as JSON text."), ("description", V, "What it controls.")),
    _spec("energy_model",
          "The bus model applied to the simulator speed traces for pass_energy: which fuel "
          "coefficients and vehicle parameters were used, and where they came from.",
          ("fuel_source", V, "calibrated (warehouse fuel_model) or published coefficients."),
          ("a0", D, "Idle fuel rate, L/s."), ("a1", D, "L/(s kW)."), ("a2", D, "L/(s kW^2)."),
          ("vehicle_source", V, "warehouse vehicle table (which bus) or documented defaults."),
          ("bus_id", V, "Bus whose parameters were used (NULL for the defaults)."),
          ("mass_kg", D, "Mass, kg."), ("drag_coefficient", D, "C_d."),
          ("frontal_area_m2", D, "A_f, m^2."), ("cr0", D, "c_r0."), ("cr1", D, "c_r1, h/km."),
          ("cr2", D, "c_r2."), ("driveline_efficiency", D, "eta_d."),
          ("altitude_factor", D, "C_h."), ("rotational_mass_factor", D, "lambda.")),
    _spec("survey_frequency",
          "Frequencies and percentages of every survey variable (Table 4 for the pre-survey), "
          "with the published counts where the paper printed them.",
          ("analysis", V, "Analysis name."), ("survey", V, "pre or post."),
          ("variable", V, "Survey column."), ("category", V, "Answer ('Missing' = no answer)."),
          ("sort_order", N, "Display order within the variable (published order first)."),
          ("n", N, "Respondents."), ("percent", D, "Percent of the survey's respondents."),
          ("published_n", N, "Count printed in the paper (NULL when not printed)."),
          ("published_percent", D, "published_n as a percent of the paper's n."),
          ("difference_n", N, "n - published_n.")),
    _spec("ttest_result",
          "Independent-samples t-tests, SPSS style: group statistics, Levene's test "
          "(mean-centred), pooled and Welch rows, mean difference with its confidence "
          "interval, Cohen's d and Hedges' g. mean_diff = mean_a - mean_b.",
          AN, ("factor", V, "Grouping column of follow_pct."),
          ("group_a", V, "First level."), ("group_b", V, "Second level."),
          ("n_a", N, "N of group a."), ("n_b", N, "N of group b."),
          ("mean_a", D, "Mean of a."), ("mean_b", D, "Mean of b."),
          ("sd_a", D, "SD of a (n - 1)."), ("sd_b", D, "SD of b (n - 1)."),
          ("se_a", D, "Standard error of the mean of a."),
          ("se_b", D, "Standard error of the mean of b."),
          ("levene_f", D, "Levene statistic (based on the mean)."),
          ("levene_df1", N, "Levene df1."), ("levene_df2", N, "Levene df2."),
          ("levene_p", D, "Levene p."),
          ("t_pooled", D, "t, equal variances assumed."), ("df_pooled", D, "n_a + n_b - 2."),
          ("p_pooled", D, "Two-sided p, equal variances assumed."),
          ("se_diff_pooled", D, "Standard error of the difference, pooled."),
          ("t_welch", D, "t, equal variances not assumed (Welch)."),
          ("df_welch", D, "Welch-Satterthwaite df."), ("p_welch", D, "Two-sided Welch p."),
          ("se_diff_welch", D, "Standard error of the difference, Welch."),
          ("mean_diff", D, "mean_a - mean_b."),
          ("ci_low", D, "Lower confidence limit of the difference (pooled)."),
          ("ci_high", D, "Upper confidence limit of the difference (pooled)."),
          ("ci_low_welch", D, "Lower confidence limit (Welch)."),
          ("ci_high_welch", D, "Upper confidence limit (Welch)."),
          ("cohens_d", D, "mean_diff / pooled SD."),
          ("hedges_g", D, "Cohen's d times the exact small-sample correction J(df)."),
          ("cohens_d_ci_low", D, "Lower confidence limit of Cohen's d (noncentral t)."),
          ("cohens_d_ci_high", D, "Upper confidence limit of Cohen's d."),
          ("hedges_g_ci_low", D, "Lower confidence limit of Hedges' g (d's limits times "
                                 "J(df))."),
          ("hedges_g_ci_high", D, "Upper confidence limit of Hedges' g."),
          ("confidence", D, "Confidence level of the intervals."),
          ("variances_differ", B, "Levene p < alpha: read the Welch row (false when "
                                  "Levene's test cannot be computed).")),
    _spec("anova_result",
          "One-way ANOVAs (classical F with eta^2 and omega^2; Welch's F for unequal "
          "variances; Levene's test).",
          AN, ("factor", V, "Grouping column of follow_pct."),
          ("scenarios", V, "Scenarios pooled (comma-separated; empty = all)."),
          ("n_total", N, "Observations."), ("k", N, "Groups."),
          ("ss_between", D, "Between-groups sum of squares."),
          ("ss_within", D, "Within-groups sum of squares."),
          ("ms_between", D, "Between-groups mean square."),
          ("ms_within", D, "Within-groups mean square (MSE)."),
          ("f", D, "F statistic."), ("df_between", N, "k - 1."), ("df_within", N, "N - k."),
          ("p", D, "p of F."), ("eta2", D, "eta squared = SS_between / SS_total."),
          ("eta2_ci_low", D, "Lower confidence limit of eta squared (noncentral F, Steiger "
                             "2004; 0 when the interval reaches no effect)."),
          ("eta2_ci_high", D, "Upper confidence limit of eta squared."),
          ("confidence", D, "Confidence level of the eta squared interval."),
          ("omega2", D, "omega squared."), ("welch_f", D, "Welch's F (NULL if not computable)."),
          ("welch_df1", D, "Welch df1."), ("welch_df2", D, "Welch df2."),
          ("welch_p", D, "Welch p."),
          ("levene_f", D, "Levene statistic (based on the mean)."),
          ("levene_df1", N, "Levene df1."), ("levene_df2", N, "Levene df2."),
          ("levene_p", D, "Levene p."),
          ("variances_differ", B, "Levene p < alpha: read Welch and Games-Howell (false "
                                  "when Levene's test cannot be computed).")),
    _spec("anova_group", "Descriptives of the groups of each ANOVA.",
          AN, ("grp", V, "Group (level of the factor)."), ("n", N, "N."), ("mean", D, "Mean."),
          ("sd", D, "SD (n - 1)."), ("se", D, "Standard error of the mean."),
          ("min", D, "Smallest value."), ("max", D, "Largest value.")),
    _spec("tukey_result",
          "Tukey HSD (Tukey-Kramer) pairwise comparisons, SPSS convention: mean_diff = "
          "mean_i - mean_j, se = sqrt(MSE (1/n_i + 1/n_j)), p from the studentized range.",
          AN, ("group_i", V, "Group I."), ("group_j", V, "Group J."),
          ("mean_diff", D, "mean_i - mean_j."), ("se", D, "Standard error (SPSS)."),
          ("q", D, "Studentized range statistic."), ("df", D, "Error df (N - k)."),
          ("p_adj", D, "Family-wise adjusted p."),
          ("ci_low", D, "Lower simultaneous confidence limit."),
          ("ci_high", D, "Upper simultaneous confidence limit.")),
    _spec("games_howell_result",
          "Games-Howell pairwise comparisons (unequal variances), SPSS convention.",
          AN, ("group_i", V, "Group I."), ("group_j", V, "Group J."),
          ("mean_diff", D, "mean_i - mean_j."),
          ("se", D, "sqrt(s_i^2/n_i + s_j^2/n_j)."), ("q", D, "Studentized range statistic."),
          ("df", D, "Welch df of the pair."), ("p_adj", D, "Adjusted p."),
          ("ci_low", D, "Lower simultaneous confidence limit."),
          ("ci_high", D, "Upper simultaneous confidence limit.")),
    _spec("assumption_check",
          "Assumption checks of every t-test and ANOVA: Levene (equal variances) and "
          "Shapiro-Wilk on the residuals (value - group mean).",
          AN, ("check_name", V, "levene or shapiro_residuals."),
          ("statistic", D, "F (Levene) or W (Shapiro-Wilk)."),
          ("df1", N, "Levene df1 (NULL for Shapiro-Wilk)."),
          ("df2", N, "Levene df2 (NULL for Shapiro-Wilk)."),
          ("n", N, "Observations."), ("p", D, "p-value."),
          ("holds", B, "p >= alpha (no evidence against the assumption); NULL when the test "
                       "cannot be computed.")),
    _spec("sensitivity_result",
          "Sensitivity of every between-groups test (t-test, ANOVA): the smallest effect it "
          "detects with probability `power` at `alpha`, given its group sizes (Student t, "
          "classical F: independent cells, equal variances), beside the observed effect.",
          AN, ("test", V, "ttest (Student, two-sided) or anova (one-way F)."),
          ("n_total", N, "Observations."), ("k", N, "Groups."),
          ("n_a", N, "t-test: group a's N (NULL for an ANOVA)."),
          ("n_b", N, "t-test: group b's N (NULL for an ANOVA)."),
          ("alpha", D, "Significance level."), ("power", D, "Power asked for."),
          ("effect_measure", V, "d (Cohen's d, t-test) or f (Cohen's f, ANOVA)."),
          ("min_effect", D, "Smallest |d| or f detected with that power."),
          ("min_eta2", D, "ANOVA: that f as eta^2 = f^2 / (1 + f^2) (NULL for a t-test)."),
          ("observed_effect", D, "The data's |d| (pooled SD) or f = sqrt(eta^2 / "
                                 "(1 - eta^2))."),
          ("p", D, "p of the test the report reads (Welch's when Levene's test says the "
                   "variances differ).")),
    _spec("mixed_model_result",
          "Within-subject re-analysis: random-intercept linear mixed model follow_pct ~ "
          "C(factor) + (1 | participant) per analysis (REML: the exact profile fit, "
          "stats.random_intercept_fit, or a statsmodels MixedLM optimizer where its Hessian "
          "is not negative definite; NaN when the model has no estimate), with the joint "
          "Wald test of the factor and its Holm-adjusted p over the within-subject family.",
          AN, ("outcome", V, "Outcome column."), ("factor", V, "Fixed factor."),
          ("subject", V, "Random-intercept grouping."),
          ("reference_level", V, "Level absorbed in the intercept."),
          ("n_obs", N, "Observations."), ("n_groups", N, "Participants."),
          ("random_intercept_variance", D, "Between-participant variance."),
          ("residual_variance", D, "Within-participant variance."),
          ("icc", D, "Intra-class correlation."), ("log_likelihood", D, "REML log-likelihood."),
          ("wald_chi2", D, "Joint Wald chi-square of the factor."),
          ("wald_df", N, "Its df."), ("wald_p", D, "Its p."),
          ("wald_p_holm", D, "Holm-adjusted over the within-subject family."),
          ("lrt_chi2", D, "Likelihood-ratio statistic of the random intercept (ML fits "
                          "with and without it, same fixed effects; the mixed one by the "
                          "exact profile likelihood, stats.random_intercept_ml: 0 when its "
                          "maximum is on the boundary)."),
          ("lrt_p", D, "Its p from the 50:50 mixture of chi-square(0) and chi-square(1) "
                       "(the variance tested on its boundary; Self & Liang 1987)."),
          ("converged", B, "The REML fit converged cleanly (a negative-definite Hessian "
                           "diagonal; for a statsmodels optimizer also no convergence "
                           "warning)."),
          ("method", V, "How the REML fit was made: 'profile' (the exact profile "
                        "likelihood) or the statsmodels optimizer."),
          ("warnings", V, "The REML fit's warnings, '; '-joined (NULL when none).")),
    _spec("mixed_model_effect", "Fixed effects of the mixed models (Wald z tests).",
          AN, ("term", V, "Intercept or factor[T.level] (treatment coding)."),
          ("estimate", D, "Estimate."), ("std_error", D, "Standard error."),
          ("z", D, "estimate / std_error."), ("p", D, "Two-sided normal p."),
          ("ci_low", D, "Lower Wald confidence limit."),
          ("ci_high", D, "Upper Wald confidence limit.")),
    _spec("mixed_model_adjusted_result",
          "The mixed models with the other design factor as a fixed covariate: "
          "follow_pct ~ C(factor) + C(covariate) + (1 | participant) (REML), where an "
          "analysis's cells span several scenarios (factor intersection) or intersections "
          "(factor scenario): the factor's Wald test adjusted for it, the covariate's own, "
          "and the likelihood-ratio test of their interaction. A check beside "
          "mixed_model_result, not in its Holm family.",
          AN, ("factor", V, "Fixed factor."),
          ("covariate", V, "The other design factor (scenario or intersection)."),
          ("n_obs", N, "Observations."), ("n_groups", N, "Participants."),
          ("random_intercept_variance", D, "Between-participant variance."),
          ("residual_variance", D, "Within-participant variance."),
          ("icc", D, "Intra-class correlation."),
          ("wald_chi2", D, "Joint Wald chi-square of the factor, adjusted for the covariate."),
          ("wald_df", N, "Its df."), ("wald_p", D, "Its p."),
          ("covariate_wald_chi2", D, "Joint Wald chi-square of the covariate, adjusted for "
                                     "the factor."),
          ("covariate_wald_df", N, "Its df."), ("covariate_wald_p", D, "Its p."),
          ("interaction_chi2", D, "Likelihood-ratio chi-square of the factor x covariate "
                                  "interaction (ML fits of the models with and without it)."),
          ("interaction_df", N, "Its df (the rank the interaction adds)."),
          ("interaction_p", D, "Its p: small when the factor's effect differs between the "
                               "covariate's levels."),
          ("unadjusted_wald_p", D, "The factor's Wald p without the covariate "
                                   "(mixed_model_result.wald_p, not Holm-adjusted)."),
          ("agrees_with_unadjusted", B, "wald_p and unadjusted_wald_p are on the same side "
                                        "of alpha."),
          ("converged", B, "The REML fit converged cleanly (as in mixed_model_result)."),
          ("method", V, "How the REML fit was made (as in mixed_model_result)."),
          ("warnings", V, "The REML fit's warnings, '; '-joined (NULL when none)."),
          ("note", V, "Why the model was not estimated (NULL when it was).")),
    _spec("mixed_model_adjusted_effect",
          "Fixed effects of the covariate-adjusted mixed models (Wald z tests).",
          AN, ("term", V, "Intercept, factor[T.level] or covariate[T.level] (treatment "
                          "coding)."),
          ("estimate", D, "Estimate."), ("std_error", D, "Standard error."),
          ("z", D, "estimate / std_error."), ("p", D, "Two-sided normal p."),
          ("ci_low", D, "Lower Wald confidence limit."),
          ("ci_high", D, "Upper Wald confidence limit.")),
    _spec("fractional_logit_result",
          "Bounded-outcome check: fractional logit of follow_pct (a proportion, cells at 0 "
          "and 1 included) on C(factor) per analysis, Bernoulli quasi-likelihood with the "
          "logit link (Papke & Wooldridge 1996; statsmodels GLM), errors clustered by "
          "participant (CRV1), with the joint Wald test of the factor.",
          AN, ("outcome", V, "Outcome column."), ("factor", V, "Factor."),
          ("subject", V, "Cluster column."),
          ("reference_level", V, "Level absorbed in the intercept."),
          ("n_obs", N, "Cells."), ("n_clusters", N, "Participants (clusters)."),
          ("n_at_0", N, "Cells with follow_pct exactly 0."),
          ("n_at_1", N, "Cells with follow_pct exactly 1."),
          ("wald_chi2", D, "Joint cluster-robust Wald chi-square of the factor's contrasts."),
          ("wald_df", N, "Its df (levels - 1)."), ("wald_p", D, "Its p."),
          ("f", D, "wald_chi2 / wald_df, read on (wald_df, n_clusters - 1) df."),
          ("f_df1", N, "wald_df."), ("f_df2", N, "n_clusters - 1."),
          ("f_p", D, "Its p: the small-cluster reading the report uses."),
          ("agrees_with_mixed", B, "f_p and the linear mixed model's (unadjusted) Wald p are "
                                   "on the same side of alpha."),
          ("converged", B, "Estimated and IRLS converged (false, estimates NULL, when the "
                           "errors cannot be estimated: see note)."),
          ("note", V, "Why estimates are missing, or the fit's warnings (NULL when none).")),
    _spec("fractional_logit_effect",
          "Levels of the fractional logits: the reference level's log-odds (intercept) and "
          "every other level's log odds ratio against it, cluster-robust t tests.",
          AN, ("term", V, "Intercept or factor[T.level] (treatment coding)."),
          ("level", V, "Level."), ("n", N, "Its cells."),
          ("mean", D, "Its mean follow_pct (the saturated model's fitted mean)."),
          ("log_odds", D, "Intercept: logit(mean of the reference); else log odds ratio "
                          "against the reference."),
          ("std_error", D, "Cluster-robust standard error."),
          ("t", D, "log_odds / std_error, on n_clusters - 1 df."),
          ("p", D, "Two-sided p on n_clusters - 1 df."),
          ("ci_low", D, "Lower confidence limit of log_odds (t on n_clusters - 1 df)."),
          ("ci_high", D, "Upper confidence limit."),
          ("odds_ratio", D, "exp(log_odds) (for the intercept: the reference level's odds)."),
          ("or_ci_low", D, "exp(ci_low)."), ("or_ci_high", D, "exp(ci_high).")),
    _spec("paired_test_result",
          "Within-subject paired t-tests: observations matched on pair_on (values sharing a "
          "key and level are averaged first, over the cells the key has at both levels); "
          "mean_diff = mean_a - mean_b.",
          AN, ("factor", V, "Factor compared."), ("group_a", V, "Level a."),
          ("group_b", V, "Level b."), ("pair_on", V, "Matching columns."),
          ("n_pairs", N, "Complete pairs."),
          ("n_unpaired", N, "Keys with only one of the two levels (left out of the test)."),
          ("n_matched_cells", N, "Cells averaged into the pairs: a key's cells (other "
                                 "scenarios or intersections) present at both levels; a cell "
                                 "missing at one level drops its counterpart too."),
          ("mean_a", D, "Mean of a over pairs."), ("mean_b", D, "Mean of b over pairs."),
          ("mean_diff", D, "Mean of a - b."), ("sd_diff", D, "SD of a - b."),
          ("se_diff", D, "Standard error of the mean difference."),
          ("t", D, "t (NULL, with p, CI and d_z, when the differences do not vary beyond "
                   "rounding: SD under 1e-12 of the largest value)."),
          ("df", N, "n_pairs - 1."), ("p", D, "Two-sided p."),
          ("p_holm", D, "Holm-adjusted over the within-subject family."),
          ("ci_low", D, "Lower confidence limit of the mean difference."),
          ("ci_high", D, "Upper confidence limit."), ("cohens_dz", D, "mean_diff / sd_diff."),
          ("cohens_dz_ci_low", D, "Lower confidence limit of d_z (noncentral t)."),
          ("cohens_dz_ci_high", D, "Upper confidence limit of d_z."),
          *PAIRED_SENSITIVITY_COLUMNS),
    _spec("within_subject_comparison",
          "Does accounting for repeated measures change the conclusion? Per comparison: the "
          "between-subjects test the paper used (Welch/Games-Howell when variances differ) "
          "beside the paired test and the mixed model (Holm-adjusted).",
          AN, ("comparison", V, "e.g. '5 vs 9', 'omnibus', '1 vs 2'."),
          ("between_method", V, "Between-subjects test."),
          ("between_diff", D, "Its mean difference (NULL for an omnibus test)."),
          ("between_p", D, "Its p."), ("between_significant", B, "between_p < alpha."),
          ("paired_diff", D, "Mean paired difference (NULL for an omnibus test)."),
          ("paired_p_holm", D, "Holm-adjusted paired p (NULL when not applicable)."),
          ("paired_significant", B, "paired_p_holm < alpha."),
          ("mixed_p_holm", D, "Holm-adjusted mixed-model Wald p (omnibus and two-level "
                              "comparisons)."),
          ("mixed_significant", B, "mixed_p_holm < alpha."),
          ("same_direction", B, "between_diff and paired_diff have the same sign."),
          ("agree", B, "Every available test reaches the same conclusion at alpha.")),
    _spec("rank_test_result",
          "Rank-based twins of the tests (no normality assumed): between subjects, on the "
          "same cells as the t-tests and ANOVAs, Mann-Whitney U (Brunner-Munzel when "
          "Levene's test says the variances differ) and Kruskal-Wallis with the pairwise "
          "tests (Holm within the analysis); within subjects, on the same "
          "matched participant means as the paired t-tests, Wilcoxon signed-rank and, for "
          "three or more levels, Friedman (Holm over every within-subject rank test); for "
          "the guidance effect, Wilcoxon signed-rank on its paired tests' matched pass means "
          "(voice minus no information; Holm over those). Each row names its parametric "
          "twin and whether both reach the same conclusion.",
          AN, ("design", V, "between (cells) or within (matched participant means)."),
          ("test", V, "mann_whitney_u, brunner_munzel, kruskal_wallis, wilcoxon_signed_rank "
                      "or friedman."),
          ("comparison", V, "'a vs b' or 'omnibus' (guidance_effect: its comparison, "
                            "'none vs voice' or 'pooled')."),
          ("metric", V, "guidance_effect: the pass metric compared; NULL for the follow "
                        "comparisons."),
          ("group_a", V, "Level a (NULL for an omnibus test; guidance_effect: the voice "
                         "scenarios)."),
          ("group_b", V, "Level b (NULL for an omnibus test; guidance_effect: the "
                         "no-information scenarios)."),
          ("n", N, "Cells (between), pairs or complete participants (within)."),
          ("n_zero", N, "Signed-rank: pairs with a zero difference, left out of the ranks."),
          ("statistic", D, "U of a (pairs a > b, ties 1/2); Brunner-Munzel W (positive "
                           "when a tends higher); H; T+ (sum of the ranks of the positive "
                           "differences a - b); Friedman chi-square."),
          ("df", D, "Chi-square df (Kruskal-Wallis, Friedman) or Brunner-Munzel's "
                    "Satterthwaite df (t approximation)."),
          ("z", D, "Standard normal deviate of the normal approximation (tie- and "
                   "continuity-corrected; NULL for the exact and chi-square methods)."),
          ("p", D, "Two-sided p."),
          ("p_adj", D, "Holm-adjusted p (the pairwise tests of an ANOVA: within the analysis; "
                       "within subjects: over the within-subject rank family); p itself for "
                       "a single between-subjects test or an omnibus Kruskal-Wallis."),
          ("effect_size_name", V, "rank_biserial, epsilon_squared or kendalls_w."),
          ("effect_size", D, "Rank-biserial r (positive: a tends higher), epsilon^2 = H / "
                             "(n - 1), or Kendall's W."),
          ("method", V, "How p was computed (exact, all sign permutations, or the normal, "
                        "chi-square or t approximation)."),
          ("parametric_test", V, "The twin whose conclusion is compared."),
          ("parametric_p", D, "Its p (as in within_subject_comparison and "
                              "paired_test_result: adjusted where those are)."),
          ("agree", B, "Both significant at alpha in the same direction, or neither (NULL "
                       "when either p is missing).")),
    _spec("follow_participant_mean",
          "Per participant and level of an analysis factor: the mean follow percentage over "
          "every cell the participant has at that level (the spaghetti figure draws these; "
          "the paired tests average only the cells present at both levels compared, see "
          "paired_test_result.n_matched_cells, so a participant with a missing pass differs "
          "there).",
          AN, ("participant_id", V, "Participant."), ("grp", V, "Level of the factor."),
          ("follow_pct_mean", D, "Mean follow percentage."), ("n_cells", N, "Cells averaged.")),
    _spec("figure_distribution",
          "Box-plot statistics of the distributions drawn in the report (quartiles by linear "
          "interpolation; whiskers = most extreme values within 1.5 IQR of the box).",
          ("figure", V, "Figure."), ("panel", V, "Panel (analysis or metric)."),
          ("grp", V, "Group."), ("n", N, "Values."), ("mean", D, "Mean."),
          ("q1", D, "First quartile."), ("median", D, "Median."), ("q3", D, "Third quartile."),
          ("whisker_low", D, "Lower whisker."), ("whisker_high", D, "Upper whisker.")),
    _spec("guidance_effect",
          "Guidance effect per intersection pass: voice minus no-information scenario with "
          "the same road and traffic, paired on pair_on (complete passes; a unit's passes "
          "averaged first, over the intersections with a complete pass in both scenarios); "
          "'pooled' has one observation per unit, its mean over the "
          "pairs; Holm-adjusted over all comparisons x metrics.",
          AN, ("comparison", V, "e.g. '1 vs 5' or 'pooled'."),
          ("pair_on", V, "Matching columns (one pair per distinct value)."),
          ("scenarios_none", V, "No-information scenario(s)."),
          ("scenarios_voice", V, "Voice scenario(s)."),
          ("information", V, "Voice information of the voice scenario(s)."),
          ("road", V, "Road of the pair."), ("traffic", V, "Traffic of the pair."),
          ("metric", V, "pass_energy column compared."), ("n_pairs", N, "Complete pairs (units of pair_on)."),
          ("n_unpaired", N, "Units without a complete counterpart (left out)."),
          ("n_matched_passes", N, "Pairs of passes averaged into the pairs: a unit's complete "
                                  "passes at the intersections it has in both scenarios (a "
                                  "missing or partial pass drops its counterpart too)."),
          ("mean_none", D, "Mean without information."), ("mean_voice", D, "Mean with voice."),
          ("mean_diff", D, "Mean of voice - none."), ("sd_diff", D, "SD of the differences."),
          ("t", D, "Paired t (NULL when the differences do not vary beyond rounding)."),
          ("df", N, "n_pairs - 1."), ("p", D, "Two-sided p."),
          ("p_holm", D, "Holm-adjusted over the guidance family."),
          ("ci_low", D, "Lower confidence limit of the mean difference."),
          ("ci_high", D, "Upper confidence limit."), ("cohens_dz", D, "mean_diff / sd_diff."),
          ("cohens_dz_ci_low", D, "Lower confidence limit of d_z (noncentral t)."),
          ("cohens_dz_ci_high", D, "Upper confidence limit of d_z."),
          *PAIRED_SENSITIVITY_COLUMNS),
    _spec("paper_comparison",
          "This data's results beside the paper's (Tables 5-9): published value, ours and "
          "ours - published.",
          ("table_name", V, "Published table."), ("item", V, "Row of the table."),
          ("statistic", V, "Column of the table."), ("sort_order", N, "Display order."),
          ("published", D, "Printed value (NULL when the paper did not print it)."),
          ("ours", D, "This data's value."), ("difference", D, "ours - published.")),
    _spec("paper_reproduction",
          "Tables 5-9 recomputed from the published summary statistics (N, mean, SD) with "
          "pipeline.stats, beside the printed values: how far the printed test statistics "
          "follow from the printed descriptives.",
          ("table_name", V, "Published table."), ("item", V, "Row of the table."),
          ("statistic", V, "Column of the table."), ("sort_order", N, "Display order."),
          ("published", D, "Printed value (NULL when the paper did not print it)."),
          ("reproduced", D, "Recomputed from the printed N, mean and SD."),
          ("difference", D, "reproduced - published.")),
)}

CONTRACT_TABLES = ("sim_log_clean", "sim_log_rejects", "scenario", "participant", "post_survey",
                   "follow_pct", "descriptives", "speed_profile", "pass_energy", "run_coverage",
                   *TABLES)


def _column_values(rows: list[dict], name: str, typ: str):
    values = [r.get(name) for r in rows]
    if typ == D:
        return pd.array([np.nan if v is None else float(v) for v in values], dtype="float64")
    if typ == N:
        return pd.array([None if v is None or (isinstance(v, float) and np.isnan(v))
                         else int(v) for v in values], dtype="Int64")
    if typ == B:
        return pd.array([None if v is None else bool(v) for v in values], dtype="boolean")
    return pd.array([None if v is None else str(v) for v in values], dtype=object)


def write_table(con, spec: TableSpec, rows: list[dict]) -> int:
    """Create ``main.<spec.name>`` with explicit types, insert ``rows`` and comment it.

    Doubles are stored rounded to 12 significant digits (``round_sig``), non-finite
    values as NULL.
    """
    names = [c[0] for c in spec.columns]
    for r in rows:
        extra = set(r) - set(names)
        if extra:
            raise ValueError(f"{spec.name}: unknown columns {sorted(extra)}")
    con.execute(f"CREATE OR REPLACE TABLE main.{spec.name} ("
                + ", ".join(f"{n} {t}" for n, t, _ in spec.columns) + ")")
    if rows:
        frame = pd.DataFrame({n: _column_values(rows, n, t) for n, t, _ in spec.columns})
        con.register("study_frame_df", frame)
        select = ", ".join(
            f"round_sig(CASE WHEN isfinite({n}) THEN {n} END, 12)" if t == D
            else f"CAST({n} AS {t})" for n, t, _ in spec.columns)
        con.execute(f"INSERT INTO main.{spec.name} SELECT {select} FROM study_frame_df")
        con.unregister("study_frame_df")
    comment_table(con, f"main.{spec.name}", spec.description,
                  {n: doc for n, _, doc in spec.columns})
    return len(rows)


# ------------------------------------------------------------------------- analyses --

def _label(value) -> str:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    return str(value)


def _finite(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def _box_rows(base: dict, values: np.ndarray) -> list[dict]:
    """``[base + box-plot statistics]`` of the finite ``values`` (n, mean, quartiles and
    Tukey whiskers), or [] when none is finite (a metric a pass could not measure is NaN:
    one NaN made every quartile NaN and the whiskers fail)."""
    x = np.sort(np.asarray(values, dtype=float))
    x = x[np.isfinite(x)]
    if x.size == 0:
        return []
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    iqr = q3 - q1
    inside = x[(x >= q1 - 1.5 * iqr) & (x <= q3 + 1.5 * iqr)]
    return [{**base, "n": int(x.size), "mean": float(x.mean()), "q1": float(q1),
             "median": float(med), "q3": float(q3), "whisker_low": float(inside.min()),
             "whisker_high": float(inside.max())}]


def _analysis_data(a: Analysis, follow: pd.DataFrame) -> pd.DataFrame:
    data = follow
    if a.scenarios:
        data = data[data.scenario.isin(list(a.scenarios))]
    if a.groups:
        data = data[data[a.factor].isin(list(a.groups))]
    return data


def _require_levels(a: Analysis, data: pd.DataFrame, levels: list, min_n: int = 2) -> None:
    for level in levels:
        n = int((data[a.factor] == level).sum())
        if n < min_n:
            raise PipelineError(f"analysis '{a.name}': {a.factor} {_label(level)} has {n} "
                                f"follow percentage(s); at least {min_n} are needed")


def _residual_checks(a: Analysis, data: pd.DataFrame, levene: st.LeveneResult,
                     params: StudyParams) -> list[dict]:
    resid = (data.follow_pct - data.groupby(a.factor).follow_pct.transform("mean")).to_numpy()
    rows = [{"analysis": a.name, "check_name": "levene", "statistic": levene.f,
             "df1": levene.df1, "df2": levene.df2, "n": len(data), "p": levene.p,
             "holds": None if _finite(levene.p) is None else bool(levene.p >= params.alpha)}]
    if resid.size >= 3 and np.ptp(resid) > 0:
        import warnings

        with warnings.catch_warnings():
            # SciPy warns that p is approximate for N > 5000; the report says so instead
            warnings.filterwarnings("ignore", message=".*computed p-value may not be accurate",
                                    category=UserWarning)
            w, p = sps.shapiro(resid)
        rows.append({"analysis": a.name, "check_name": "shapiro_residuals", "statistic": w,
                     "n": int(resid.size), "p": p, "holds": bool(p >= params.alpha)})
    return rows


def _mixed(a: Analysis, data: pd.DataFrame, params: StudyParams) -> tuple[dict, list[dict]]:
    frame = data[["follow_pct", a.factor, "participant_id"]].reset_index(drop=True)
    res = st.mixed_model_random_intercept(frame, "follow_pct", a.factor, "participant_id",
                                          confidence=params.confidence)
    model = {"analysis": a.name, "outcome": res.outcome, "factor": res.factor,
             "subject": res.subject, "reference_level": _label(res.reference_level),
             "n_obs": res.n_obs, "n_groups": res.n_groups,
             "random_intercept_variance": res.random_intercept_variance,
             "residual_variance": res.residual_variance, "icc": res.icc,
             "log_likelihood": res.log_likelihood, "wald_chi2": res.wald_chi2,
             "wald_df": res.wald_df, "wald_p": res.wald_p, "lrt_chi2": res.lrt_chi2,
             "lrt_p": res.lrt_p, "converged": res.converged,
             "method": res.method,
             "warnings": "; ".join(sorted(set(res.warnings))) or None}
    effects = [{"analysis": a.name, "term": e.term, "estimate": e.estimate,
                "std_error": e.std_error, "z": e.z, "p": e.p, "ci_low": e.ci_low,
                "ci_high": e.ci_high} for e in res.fixed_effects]
    return model, effects


def matched_means(data: pd.DataFrame, keys: list[str], match: list[str], factor: str,
                  value: str, levels: tuple) -> tuple[pd.DataFrame, int, int]:
    """Per unit of ``keys``, the mean of ``value`` at each of ``levels`` (two or more) of
    ``factor`` over the ``match`` cells the unit has at every one of them (matched
    available-case).

    A unit missing a cell at one level (an aborted run's intersection) is compared on the
    cells it has at both, so its difference is never a mean over other intersections (or
    scenarios) on one side than on the other; it stays in the test.

    Returns
    -------
    (means indexed by ``keys`` with one column per level, units with a value at any of
    the levels, matched cells averaged).
    """
    empty = pd.DataFrame(columns=list(levels))
    data = data.dropna(subset=[value])
    if data.empty:
        return empty, 0, 0
    wide = data.pivot_table(index=[*keys, *match], columns=factor, values=value,
                            aggfunc="mean")
    cols = [c for c in levels if c in wide.columns]
    present = (int(wide[cols].notna().any(axis=1).groupby(level=keys).any().sum())
               if cols else 0)
    if len(cols) < len(levels):
        return empty, present, 0
    cells = wide[list(levels)].dropna()
    return cells.groupby(level=keys).mean(), present, len(cells)


def _match_columns(factor: str, pair_on: tuple) -> list[str]:
    """The cell columns a paired comparison matches on besides its units: the other
    design factors (scenario, intersection) not in ``pair_on``."""
    return [c for c in ("scenario", "intersection") if c != factor and c not in pair_on]


def matched_pairs(a: Analysis, data: pd.DataFrame, levels: list
                  ) -> list[tuple[object, object, pd.DataFrame, int, int]]:
    """Per pair of ``levels`` (la, lb): :func:`matched_means` of the follow percentages on
    the analysis's ``pair_on`` units (the frame, units present, matched cells), built once
    for the paired t-tests and their rank twins."""
    match = _match_columns(a.factor, a.pair_on)
    return [(la, lb, *matched_means(data, list(a.pair_on), match, a.factor, "follow_pct",
                                    (la, lb)))
            for la, lb in combinations(levels, 2)]


def _paired(a: Analysis, pairs: list, params: StudyParams) -> list[dict]:
    """Paired t-test rows of the :func:`matched_pairs` ``pairs``."""
    rows = []
    for la, lb, both, present, n_cells in pairs:
        row = {"analysis": a.name, "factor": a.factor, "group_a": _label(la),
               "group_b": _label(lb), "pair_on": ", ".join(a.pair_on), "n_pairs": len(both),
               "n_unpaired": int(present - len(both)), "n_matched_cells": n_cells}
        if len(both) >= 2:
            r = st.paired_ttest(both[la].to_numpy(), both[lb].to_numpy(),
                                confidence=params.confidence)
            row.update({"mean_a": r.mean_a, "mean_b": r.mean_b, "se_diff": r.se_diff,
                        **_paired_inference(r, params)})
        rows.append(row)
    return rows


def _paired_inference(r, params: StudyParams) -> dict:
    """The inference columns of a paired t-test result: mean and SD of the differences,
    df, and t, p, CI and Cohen's d_z with its CI, these last NULL when the differences do
    not vary beyond rounding (t = d / 0, or d / 1e-17, is no test result; see
    ``stats.PairedTTestResult.differences_vary``); and the smallest |d_z| the test detects
    with ``params.power`` at ``params.alpha``."""
    varies = r.differences_vary
    return {"mean_diff": r.mean_diff, "sd_diff": r.sd_diff, "df": r.df,
            **{k: getattr(r, k) if varies else None
               for k in ("t", "p", "ci_low", "ci_high", "cohens_dz")},
            "cohens_dz_ci_low": r.cohens_dz_ci[0] if varies else None,
            "cohens_dz_ci_high": r.cohens_dz_ci[1] if varies else None,
            "dz_detectable": st.paired_ttest_sensitivity(r.n, alpha=params.alpha,
                                                         power=params.power)}


def _pair_rows(a: Analysis, comparisons) -> list[dict]:
    return [{"analysis": a.name, "group_i": _label(c.group_i), "group_j": _label(c.group_j),
             "mean_diff": c.mean_diff, "se": c.std_error, "q": c.q, "df": c.df,
             "p_adj": c.p_adj, "ci_low": c.ci_low, "ci_high": c.ci_high} for c in comparisons]


def _rank_row(a: Analysis, design: str, r: st.RankTestResult, levels: tuple = (),
              comparison: str | None = None, metric: str | None = None) -> dict:
    """A ``rank_test_result`` row (``levels``: the pair compared, () for an omnibus test;
    ``comparison``: its label when not 'a vs b'; ``metric``: a guidance_effect metric)."""
    la, lb = levels if levels else (None, None)
    if comparison is None:
        comparison = f"{_label(la)} vs {_label(lb)}" if levels else "omnibus"
    return {"analysis": a.name, "design": design, "test": r.test,
            "comparison": comparison, "metric": metric,
            "group_a": None if la is None else _label(la),
            "group_b": None if lb is None else _label(lb), "n": r.n,
            "n_zero": r.n_zero if r.test == "wilcoxon_signed_rank" else None,
            "statistic": _finite(r.statistic), "df": r.df,
            "z": None if r.z is None else _finite(r.z), "p": _finite(r.p),
            "p_adj": _finite(r.p) if design == "between" else None,
            "effect_size_name": r.effect_size_name, "effect_size": _finite(r.effect_size),
            "method": r.method}


def _between_rank_rows(a: Analysis, data: pd.DataFrame, levels: list,
                       variances_differ: bool) -> list[dict]:
    """The rank test of two levels, or Kruskal-Wallis and the pairwise rank tests (Holm
    within the analysis) of more, on the cells the t-test or ANOVA uses. A pair is
    compared by Mann-Whitney U, or, when Levene's test says the variances differ (where
    the t-test reads Welch), by Brunner-Munzel, which does not assume equal spread (but
    is undefined when the two samples do not overlap at all: Mann-Whitney then)."""
    cells = {lv: data.loc[data[a.factor] == lv, "follow_pct"].to_numpy() for lv in levels}

    def pair_test(x: np.ndarray, y: np.ndarray) -> st.RankTestResult:
        if variances_differ and min(x.size, y.size) >= 2:
            bm = st.brunner_munzel(x, y)
            if math.isfinite(bm.p):
                return bm
            # complete separation: Brunner-Munzel's variance is 0, Mann-Whitney still ranks
        return st.mann_whitney_u(x, y)

    pairs = [_rank_row(a, "between", pair_test(cells[la], cells[lb]), (la, lb))
             for la, lb in combinations(levels, 2)]
    if len(levels) < 3:
        return pairs
    _holm([(r, "p", "p_adj") for r in pairs])
    omnibus = st.kruskal_wallis(data.follow_pct.to_numpy(), data[a.factor].to_numpy())
    return [_rank_row(a, "between", omnibus), *pairs]


def _within_rank_rows(a: Analysis, data: pd.DataFrame, levels: list, pairs: list
                      ) -> list[dict]:
    """Wilcoxon signed-rank per pair of levels on the paired t-tests' matched participant
    means (``pairs``: :func:`matched_pairs`), and, for three or more levels, Friedman on
    the participants matched at all."""
    rows = []
    if len(levels) >= 3:
        blocks = matched_means(data, list(a.pair_on), _match_columns(a.factor, a.pair_on),
                               a.factor, "follow_pct", tuple(levels))[0]
        if len(blocks) >= 2:
            rows.append(_rank_row(a, "within", st.friedman_test(blocks.to_numpy(float))))
    for la, lb, both, _, _ in pairs:
        if len(both) >= 2:
            rows.append(_rank_row(a, "within", st.wilcoxon_signed_rank(
                both[la].to_numpy(float), both[lb].to_numpy(float)), (la, lb)))
    return rows


def run_ttest(a: Analysis, follow: pd.DataFrame, params: StudyParams, out: dict) -> None:
    """Independent-samples t-test of an analysis, its checks and within-subject twins."""
    data = _analysis_data(a, follow)
    la, lb = a.groups
    _require_levels(a, data, [la, lb])
    xa = data.loc[data[a.factor] == la, "follow_pct"].to_numpy()
    xb = data.loc[data[a.factor] == lb, "follow_pct"].to_numpy()
    r = st.independent_ttest(xa, xb, confidence=params.confidence, labels=(la, lb))
    out["ttest_result"].append({
        "analysis": a.name, "factor": a.factor, "group_a": _label(la), "group_b": _label(lb),
        "n_a": r.group_a.n, "n_b": r.group_b.n, "mean_a": r.group_a.mean,
        "mean_b": r.group_b.mean, "sd_a": r.group_a.sd, "sd_b": r.group_b.sd,
        "se_a": r.group_a.se, "se_b": r.group_b.se, "levene_f": r.levene.f,
        "levene_df1": r.levene.df1, "levene_df2": r.levene.df2, "levene_p": r.levene.p,
        "t_pooled": r.pooled.t, "df_pooled": r.pooled.df, "p_pooled": r.pooled.p,
        "se_diff_pooled": r.pooled.se_diff, "t_welch": r.welch.t, "df_welch": r.welch.df,
        "p_welch": r.welch.p, "se_diff_welch": r.welch.se_diff, "mean_diff": r.mean_diff,
        "ci_low": r.pooled.ci_low, "ci_high": r.pooled.ci_high,
        "ci_low_welch": r.welch.ci_low, "ci_high_welch": r.welch.ci_high,
        "cohens_d": r.cohens_d, "hedges_g": r.hedges_g,
        "cohens_d_ci_low": r.cohens_d_ci[0], "cohens_d_ci_high": r.cohens_d_ci[1],
        "hedges_g_ci_low": r.hedges_g_ci[0], "hedges_g_ci_high": r.hedges_g_ci[1],
        "confidence": params.confidence,
        "variances_differ": bool(_finite(r.levene.p) is not None and r.levene.p < params.alpha)})
    out["assumption_check"] += _residual_checks(a, data, r.levene, params)
    t_row = out["ttest_result"][-1]
    out["sensitivity_result"].append(_sensitivity_row(
        a, "ttest", (r.group_a.n, r.group_b.n), abs(r.cohens_d),
        t_row["p_welch"] if t_row["variances_differ"] and _finite(t_row["p_welch"]) is not None
        else t_row["p_pooled"], params))
    out["rank_test_result"] += _between_rank_rows(
        a, data, [la, lb], out["ttest_result"][-1]["variances_differ"])
    for lvl, x in ((la, xa), (lb, xb)):
        out["figure_distribution"] += _box_rows({"figure": "follow_by_guidance",
                                                 "panel": a.name, "grp": _label(lvl)}, x)
    _within(a, data, [la, lb], params, out)


def run_anova(a: Analysis, follow: pd.DataFrame, params: StudyParams, out: dict) -> None:
    """One-way ANOVA of an analysis with Welch, Tukey, Games-Howell and checks."""
    data = _analysis_data(a, follow)
    levels = sorted(data[a.factor].unique().tolist())
    if len(levels) < 2:
        raise PipelineError(f"analysis '{a.name}': fewer than two {a.factor} levels have "
                            "follow percentages")
    _require_levels(a, data, levels)
    values, groups = data.follow_pct.to_numpy(), data[a.factor].to_numpy()
    res = st.one_way_anova(values, groups)
    lev = st.levene_test(values, groups)
    try:
        welch = st.welch_anova(values, groups)
    except ValueError:
        welch = None
    out["anova_result"].append({
        "analysis": a.name, "factor": a.factor,
        "scenarios": ",".join(str(s) for s in a.scenarios), "n_total": int(values.size),
        "k": len(levels), "ss_between": res.ss_between, "ss_within": res.ss_within,
        "ms_between": res.ms_between, "ms_within": res.ms_within, "f": res.f,
        "df_between": res.df_between, "df_within": res.df_within, "p": res.p,
        "eta2": res.eta_squared, "omega2": res.omega_squared,
        **dict(zip(("eta2_ci_low", "eta2_ci_high"),
                   st.eta_squared_ci(res.f, res.df_between, res.df_within, params.confidence),
                   strict=True)),
        "confidence": params.confidence,
        "welch_f": welch.f if welch else None, "welch_df1": welch.df1 if welch else None,
        "welch_df2": welch.df2 if welch else None, "welch_p": welch.p if welch else None,
        "levene_f": lev.f, "levene_df1": lev.df1, "levene_df2": lev.df2, "levene_p": lev.p,
        "variances_differ": bool(_finite(lev.p) is not None and lev.p < params.alpha)})
    for g in res.groups:
        x = data.loc[data[a.factor] == g.label, "follow_pct"]
        out["anova_group"].append({"analysis": a.name, "grp": _label(g.label), "n": g.n,
                                   "mean": g.mean, "sd": g.sd, "se": g.se,
                                   "min": float(x.min()), "max": float(x.max())})
        out["figure_distribution"] += _box_rows({"figure": "follow_by_intersection",
                                                 "panel": a.name, "grp": _label(g.label)},
                                                x.to_numpy())
    out["tukey_result"] += _pair_rows(a, st.tukey_hsd(values, groups,
                                                      confidence=params.confidence))
    try:
        out["games_howell_result"] += _pair_rows(a, st.games_howell(
            values, groups, confidence=params.confidence))
    except ValueError:
        pass
    out["assumption_check"] += _residual_checks(a, data, lev, params)
    a_row = out["anova_result"][-1]
    eta2 = _finite(res.eta_squared)
    out["sensitivity_result"].append(_sensitivity_row(
        a, "anova", tuple(g.n for g in res.groups),
        None if eta2 is None or eta2 >= 1 else math.sqrt(eta2 / (1.0 - eta2)),
        a_row["welch_p"] if a_row["variances_differ"] and a_row["welch_p"] is not None
        else a_row["p"], params))
    out["rank_test_result"] += _between_rank_rows(
        a, data, levels, out["anova_result"][-1]["variances_differ"])
    _within(a, data, levels, params, out)


def _sensitivity_row(a: Analysis, test: str, ns: tuple[int, ...], observed: float | None,
                     p: float | None, params: StudyParams) -> dict:
    """A ``sensitivity_result`` row: the smallest effect (d for a t-test, f for an ANOVA)
    that the test on groups of ``ns`` detects with ``params.power`` at ``params.alpha``;
    NULL when a group is too small for the power calculation."""
    n_total = int(sum(ns))
    row = {"analysis": a.name, "test": test, "n_total": n_total, "k": len(ns),
           "n_a": int(ns[0]) if test == "ttest" else None,
           "n_b": int(ns[1]) if test == "ttest" else None,
           "alpha": params.alpha, "power": params.power,
           "effect_measure": "d" if test == "ttest" else "f", "min_effect": None,
           "min_eta2": None, "observed_effect": _finite(observed), "p": _finite(p)}
    try:
        if test == "ttest":
            row["min_effect"] = st.ttest_sensitivity(ns[0], ns[1], alpha=params.alpha,
                                                     power=params.power)
        else:
            f = st.anova_sensitivity(n_total, len(ns), alpha=params.alpha, power=params.power)
            row.update(min_effect=f, min_eta2=f * f / (1.0 + f * f))
    except ValueError:  # a group of 1, or no more observations than groups
        pass
    return row


def _fractional(a: Analysis, data: pd.DataFrame, params: StudyParams,
                mixed_wald_p: float | None) -> tuple[dict, list[dict]]:
    """The ``fractional_logit_result`` row and ``fractional_logit_effect`` rows of an
    analysis (:func:`pipeline.stats.fractional_logit`, participants as clusters)."""
    frame = data[["follow_pct", a.factor, "participant_id"]].reset_index(drop=True)
    res = st.fractional_logit(frame, "follow_pct", a.factor, "participant_id",
                              confidence=params.confidence)
    f_p = _finite(res.f_p)
    model = {"analysis": a.name, "outcome": res.outcome, "factor": res.factor,
             "subject": res.subject, "reference_level": _label(res.reference_level),
             "n_obs": res.n_obs, "n_clusters": res.n_clusters, "n_at_0": res.n_at_0,
             "n_at_1": res.n_at_1, "wald_chi2": _finite(res.wald_chi2),
             "wald_df": res.wald_df, "wald_p": _finite(res.wald_p), "f": _finite(res.f),
             "f_df1": res.wald_df, "f_df2": res.f_df2, "f_p": f_p,
             "agrees_with_mixed": _same_conclusion(f_p, None, mixed_wald_p, None,
                                                   params.alpha),
             "converged": res.converged, "note": res.note}
    effects = []
    for e in res.effects:
        effects.append({"analysis": a.name, "term": e.term, "level": _label(e.level),
                        "n": e.n, "mean": e.mean, "log_odds": _finite(e.log_odds),
                        "std_error": _finite(e.std_error), "t": _finite(e.t),
                        "p": _finite(e.p), "ci_low": _finite(e.ci_low),
                        "ci_high": _finite(e.ci_high),
                        **{k: _finite(np.exp(v))
                           for k, v in (("odds_ratio", e.log_odds), ("or_ci_low", e.ci_low),
                                        ("or_ci_high", e.ci_high))}})
    return model, effects


def _adjusting_covariate(a: Analysis, data: pd.DataFrame) -> str | None:
    """The other design factor (scenario or intersection, not the analysis's factor) when
    the analysis's cells span more than one of its levels, else None."""
    others = [c for c in ("scenario", "intersection") if c != a.factor
              and data[c].nunique() > 1]
    return others[0] if len(others) == 1 else None


def _mixed_adjusted(a: Analysis, data: pd.DataFrame, params: StudyParams,
                    unadjusted_wald_p: float | None) -> tuple[dict | None, list[dict]]:
    """The ``mixed_model_adjusted_result`` row and ``mixed_model_adjusted_effect`` rows of
    an analysis: its mixed model with the other design factor as a fixed covariate
    (:func:`_adjusting_covariate`; none when its cells hold one level of it)."""
    covariate = _adjusting_covariate(a, data)
    if covariate is None:
        return None, []
    frame = data[["follow_pct", a.factor, covariate, "participant_id"]].reset_index(drop=True)
    try:
        res = st.mixed_model_random_intercept(frame, "follow_pct", a.factor, "participant_id",
                                              confidence=params.confidence,
                                              covariates=(covariate,), lrt=False)
        interaction = st.mixed_model_interaction_lrt(frame, "follow_pct", a.factor, covariate,
                                                     "participant_id")
    except ValueError as exc:  # e.g. the covariate confounded with the factor: a check,
        # not a reason to stop the run
        return {"analysis": a.name, "factor": a.factor, "covariate": covariate,
                "n_obs": len(frame), "n_groups": int(frame.participant_id.nunique()),
                "unadjusted_wald_p": unadjusted_wald_p, "converged": False,
                "note": f"not estimated: {exc}"}, []
    (test,) = res.covariate_tests
    wald_p = _finite(res.wald_p)
    model = {"analysis": a.name, "factor": res.factor, "covariate": covariate,
             "n_obs": res.n_obs, "n_groups": res.n_groups,
             "random_intercept_variance": _finite(res.random_intercept_variance),
             "residual_variance": _finite(res.residual_variance), "icc": _finite(res.icc),
             "wald_chi2": _finite(res.wald_chi2), "wald_df": res.wald_df, "wald_p": wald_p,
             "covariate_wald_chi2": _finite(test.chi2), "covariate_wald_df": test.df,
             "covariate_wald_p": _finite(test.p),
             "interaction_chi2": _finite(interaction.chi2), "interaction_df": interaction.df,
             "interaction_p": _finite(interaction.p), "unadjusted_wald_p": unadjusted_wald_p,
             "agrees_with_unadjusted": _same_conclusion(wald_p, None, unadjusted_wald_p, None,
                                                        params.alpha),
             "converged": res.converged, "method": res.method,
             "warnings": "; ".join(sorted(set(res.warnings))) or None,
             "note": None if math.isfinite(res.log_likelihood) else
             "not estimated: " + "; ".join(sorted(set(res.warnings)))}
    effects = [{"analysis": a.name, "term": e.term, "estimate": _finite(e.estimate),
                "std_error": _finite(e.std_error), "z": _finite(e.z), "p": _finite(e.p),
                "ci_low": _finite(e.ci_low), "ci_high": _finite(e.ci_high)}
               for e in res.fixed_effects]
    return model, effects


def _within(a: Analysis, data: pd.DataFrame, levels: list, params: StudyParams,
            out: dict) -> None:
    model, effects = _mixed(a, data, params)
    out["mixed_model_result"].append(model)
    out["mixed_model_effect"] += effects
    adjusted, adjusted_effects = _mixed_adjusted(a, data, params, model["wald_p"])
    if adjusted is not None:
        out["mixed_model_adjusted_result"].append(adjusted)
        out["mixed_model_adjusted_effect"] += adjusted_effects
    bounded, level_rows = _fractional(a, data, params, model["wald_p"])
    out["fractional_logit_result"].append(bounded)
    out["fractional_logit_effect"] += level_rows
    pairs = matched_pairs(a, data, levels)
    out["paired_test_result"] += _paired(a, pairs, params)
    out["rank_test_result"] += _within_rank_rows(a, data, levels, pairs)
    means = data.groupby(["participant_id", a.factor], sort=True).follow_pct.agg(
        ["mean", "count"]).reset_index()
    out["follow_participant_mean"] += [
        {"analysis": a.name, "participant_id": r["participant_id"], "grp": _label(r[a.factor]),
         "follow_pct_mean": r["mean"], "n_cells": int(r["count"])}
        for r in means.to_dict("records")]


def holm_within(out: dict, params: StudyParams) -> None:
    """Holm-adjust the within-subject family (every paired test and mixed-model Wald test),
    and apart from it the within-subject rank tests."""
    family = [(r, "p", "p_holm") for r in out["paired_test_result"]]
    family += [(r, "wald_p", "wald_p_holm") for r in out["mixed_model_result"]]
    _holm(family)
    _holm_sensitivity(family, params)
    # the rank twins of that family, adjusted among themselves. They have no twin of a
    # two-level analysis's mixed-model Wald test (Friedman needs three levels), so their
    # family is one test smaller per such analysis. The guidance effect's are adjusted with
    # their own family, in run_guidance_effect.
    _holm([(r, "p", "p_adj") for r in out["rank_test_result"]
           if r["design"] == "within" and r["metric"] is None])


def _holm_sensitivity(family: list[tuple[dict, str, str]], params: StudyParams) -> None:
    """``dz_detectable_holm`` of each paired t-test row of a Holm family of m tests: the
    smallest |d_z| it detects with ``params.power`` at alpha / m. Holm's first step tests
    at alpha / m and later steps at larger levels, so the effect Holm detects with that
    power lies between this and ``dz_detectable`` (at alpha)."""
    m = sum(_finite(r.get(src)) is not None for r, src, _ in family)
    for r, _, _ in family:
        if "n_pairs" in r and r.get("dz_detectable") is not None and m >= 1:
            r["dz_detectable_holm"] = st.paired_ttest_sensitivity(
                r["n_pairs"], alpha=params.alpha / m, power=params.power)


def _holm(family: list[tuple[dict, str, str]]) -> None:
    usable = [(r, src, dst) for r, src, dst in family if _finite(r.get(src)) is not None]
    if not usable:
        return
    adjusted = st.holm_adjust([r[src] for r, src, _ in usable])
    for (r, _, dst), p in zip(usable, adjusted, strict=True):
        r[dst] = float(p)


def within_comparisons(params: StudyParams, out: dict) -> None:
    """Per comparison: between-subjects conclusion beside the within-subject ones."""
    alpha = params.alpha

    def sig(p):
        return None if _finite(p) is None else bool(p < alpha)

    mixed = {r["analysis"]: r for r in out["mixed_model_result"]}
    paired = {(r["analysis"], r["group_a"], r["group_b"]): r for r in out["paired_test_result"]}
    rows = []

    def add(analysis, comparison, method, diff, p, pair=None, mixed_p=None):
        row = {"analysis": analysis, "comparison": comparison, "between_method": method,
               "between_diff": diff, "between_p": p, "between_significant": sig(p)}
        if pair is not None:
            row.update({"paired_diff": pair.get("mean_diff"),
                        "paired_p_holm": pair.get("p_holm"),
                        "paired_significant": sig(pair.get("p_holm"))})
        if mixed_p is not None:
            row.update({"mixed_p_holm": mixed_p, "mixed_significant": sig(mixed_p)})
        if diff is not None and _finite(row.get("paired_diff")) is not None:
            row["same_direction"] = bool(np.sign(diff) == np.sign(row["paired_diff"]))
        flags = [row.get(k) for k in ("between_significant", "paired_significant",
                                      "mixed_significant")]
        flags = [f for f in flags if f is not None]
        row["agree"] = (len(set(flags)) <= 1) and row.get("same_direction", True) is not False
        rows.append(row)

    for t in out["ttest_result"]:
        welch = t["variances_differ"]
        add(t["analysis"], f"{t['group_a']} vs {t['group_b']}",
            "independent t-test, " + ("Welch (variances differ)" if welch
                                      else "equal variances assumed"),
            t["mean_diff"], t["p_welch"] if welch else t["p_pooled"],
            paired.get((t["analysis"], t["group_a"], t["group_b"]), {}),
            mixed.get(t["analysis"], {}).get("wald_p_holm"))
    for r in out["anova_result"]:
        welch = r["variances_differ"] and r["welch_p"] is not None
        add(r["analysis"], "omnibus",
            "Welch ANOVA (variances differ)" if welch else "one-way ANOVA F",
            None, r["welch_p"] if welch else r["p"], None,
            mixed.get(r["analysis"], {}).get("wald_p_holm"))
        post = [x for x in (out["games_howell_result"] if welch else out["tukey_result"])
                if x["analysis"] == r["analysis"]]
        for c in post:
            add(r["analysis"], f"{c['group_i']} vs {c['group_j']}",
                "Games-Howell (variances differ)" if welch else "Tukey HSD",
                c["mean_diff"], c["p_adj"],
                paired.get((r["analysis"], c["group_i"], c["group_j"]), {}))
    out["within_subject_comparison"] = rows


def _same_conclusion(p_rank, effect, p_twin, diff, alpha: float) -> bool | None:
    """Whether a rank test (adjusted p, effect size) and its parametric twin (p, mean
    difference; None for an omnibus test) reach the same conclusion at ``alpha``: both
    significant in the same direction, or neither."""
    if _finite(p_rank) is None or _finite(p_twin) is None:
        return None
    if (p_rank < alpha) != (p_twin < alpha):
        return False
    if p_rank < alpha and diff is not None and _finite(effect) is not None:
        return bool(np.sign(effect) == np.sign(diff))
    return True


def rank_twins(params: StudyParams, out: dict) -> None:
    """Name each rank test's parametric twin and whether they agree: between subjects,
    the test ``within_subject_comparison`` reports; within, the paired t-test or (omnibus)
    the mixed model's Wald test, Holm-adjusted; for a guidance_effect metric, its paired
    t-test (Holm)."""
    between = {(r["analysis"], r["comparison"]): r for r in out["within_subject_comparison"]}
    paired = {(r["analysis"], f"{r['group_a']} vs {r['group_b']}"): r
              for r in out["paired_test_result"]}
    mixed = {r["analysis"]: r for r in out["mixed_model_result"]}
    guidance = {(r["analysis"], r["comparison"], r["metric"]): r for r in out["guidance_effect"]}
    for r in out["rank_test_result"]:
        key = (r["analysis"], r["comparison"])
        if r["metric"] is not None:
            twin = guidance.get((*key, r["metric"]), {})
            test, p, diff = "paired t-test (Holm)", twin.get("p_holm"), twin.get("mean_diff")
        elif r["design"] == "between":
            twin = between.get(key, {})
            test, p, diff = (twin.get("between_method"), twin.get("between_p"),
                             twin.get("between_diff"))
        elif r["comparison"] == "omnibus":
            test, p, diff = ("mixed model Wald test (Holm)",
                             mixed.get(r["analysis"], {}).get("wald_p_holm"), None)
        else:
            twin = paired.get(key, {})
            test, p, diff = "paired t-test (Holm)", twin.get("p_holm"), twin.get("mean_diff")
        r.update({"parametric_test": test, "parametric_p": p,
                  "agree": _same_conclusion(r["p_adj"], r["effect_size"], p, diff,
                                            params.alpha)})


def run_guidance_effect(a: Analysis, passes: pd.DataFrame, scenarios: pd.DataFrame,
                        params: StudyParams, out: dict) -> None:
    """Paired comparison of pass metrics, voice minus no information (complete passes).

    One comparison per scenario pair, observations matched on ``pair_on`` (a unit's
    passes averaged first, over the intersections it has a complete pass at in both
    scenarios: :func:`matched_means`), and, with several pairs, a ``pooled`` comparison with one
    observation per unit of ``pair_on``: each unit's mean over the pairs of its matched
    none and voice values. (Pooling the pairs' rows instead would count a control scenario
    shared by two pairs, such as scenario 1 in 1 vs 5 and 1 vs 9, twice, and take a
    participant's several differences for independent ones.)
    """
    info = scenarios.set_index("scenario")
    for none, voice in a.pairs:
        for s in (none, voice):
            if s not in info.index:
                raise PipelineError(f"analysis '{a.name}': scenario {s} is not in scenarios.csv")
    complete = passes[passes.complete]
    keys = list(a.pair_on)
    comparisons = [(f"{n} vs {v}", [(n, v)]) for n, v in a.pairs]
    if len(a.pairs) > 1:
        comparisons.append(("pooled", list(a.pairs)))
    family, ranks = [], []
    for label, pairs in comparisons:
        frames = []
        for k, (n, v) in enumerate(pairs):
            for role, s in (("none", n), ("voice", v)):
                f = complete[complete.scenario == s].assign(role=role, pair_index=k)
                frames.append(f)
        data = pd.concat(frames, ignore_index=True)
        key = [*keys, "pair_index"]
        match = [] if "intersection" in keys else ["intersection"]
        voice_scen = [v for _, v in pairs]
        rows_info = info.loc[voice_scen]
        for metric in a.metrics:
            # a unit's none and voice passes at the same intersections (matched)
            both, present, n_passes = matched_means(data, key, match, "role", metric,
                                                    ("none", "voice"))
            n_unpaired = int(present - len(both))
            if len(pairs) > 1:
                # one observation per unit: its mean over the pairs (each pair once)
                units = both.groupby(level=keys).mean() if len(both) else both
                n_unpaired = int(data.dropna(subset=[metric]).groupby(keys).ngroups
                                 - len(units))
                both = units
            row = {"analysis": a.name, "comparison": label, "pair_on": ", ".join(keys),
                   "scenarios_none": ",".join(str(n) for n, _ in pairs),
                   "scenarios_voice": ",".join(str(v) for v in voice_scen),
                   "information": ",".join(sorted(set(rows_info.information))),
                   "road": ",".join(sorted(set(rows_info.road.dropna()))) or None,
                   "traffic": ",".join(sorted(set(rows_info.traffic.dropna()))) or None,
                   "metric": metric, "n_pairs": len(both),
                   "n_unpaired": n_unpaired, "n_matched_passes": n_passes}
            if len(both) >= 2:
                r = st.paired_ttest(both["voice"].to_numpy(), both["none"].to_numpy(),
                                    confidence=params.confidence)
                row.update({"mean_none": r.mean_b, "mean_voice": r.mean_a,
                            **_paired_inference(r, params)})
                ranks.append(_rank_row(a, "within", st.wilcoxon_signed_rank(
                    both["voice"].to_numpy(float), both["none"].to_numpy(float)),
                    (row["scenarios_voice"], row["scenarios_none"]), label, metric))
            out["guidance_effect"].append(row)
            family.append((row, "p", "p_holm"))
    _holm(family)
    _holm_sensitivity(family, params)
    _holm([(r, "p", "p_adj") for r in ranks])  # the rank twins of that family, apart
    out["rank_test_result"] += ranks
    for metric in a.metrics:
        for information, g in passes[passes.complete].groupby("information", sort=True):
            out["figure_distribution"] += _box_rows({"figure": "pass_metrics",
                                                     "panel": metric, "grp": information},
                                                    g[metric].to_numpy())


def run_frequencies(a: Analysis, con, out: dict) -> None:
    """Frequencies of every variable of a survey (Table 4 for the pre-survey)."""
    table = "participant" if a.survey == "pre" else "post_survey"
    frame = con.execute(f"SELECT * FROM main.{table} ORDER BY participant_id").df()
    skip = {"participant_id", "has_logs", "n_runs", "n_samples"}
    pub = published.TABLE4_COUNTS if a.published == "Table 4" else {}
    for variable in [c for c in frame.columns if c not in skip]:
        series = frame[variable].astype(object).where(frame[variable].notna(), None)
        present = sorted({str(v) for v in series if v is not None})
        pub_counts = pub.get(variable, {})
        # the paper's categories in its order (absent ones with n = 0), then any others
        categories = list(pub_counts) + [c for c in present if c not in pub_counts]
        freq = st.frequency_table(pd.Series(series, dtype=object), categories=categories)
        pub_total = sum(pub_counts.values())
        for order, r in enumerate(freq.itertuples(index=False)):
            pn = pub_counts.get(r.category)
            out["survey_frequency"].append({
                "analysis": a.name, "survey": a.survey, "variable": variable,
                "category": r.category, "sort_order": order, "n": int(r.n),
                "percent": r.percent, "published_n": pn,
                "published_percent": 100.0 * pn / pub_total if pn is not None else None,
                "difference_n": int(r.n) - pn if pn is not None else None})


# ------------------------------------------------------------ paper tables (5-9) --

def _cmp(table: str, item: str, stat: str, order: int, pub, value, key: str) -> dict:
    pub = _finite(pub)
    value = _finite(value)
    return {"table_name": table, "item": item, "statistic": stat, "sort_order": order,
            "published": pub, key: value,
            "difference": None if pub is None or value is None else value - pub}


def _ttest_items(t_pub: published.PublishedTTest, res, key: str, labels) -> list[dict]:
    """Rows of a Table 5 layout from a TwoSampleTTestResult-like set of numbers."""
    rows, o = [], 0
    groups = (res["a"], res["b"])
    for lab, g, pg in zip(labels, groups, t_pub.groups, strict=True):
        for stat, pv in (("N", pg.n), ("Mean", pg.mean), ("SD", pg.sd), ("SE", pg.se)):
            rows.append(_cmp(t_pub.table, lab, stat, o, pv, g[stat], key))
            o += 1
    for item, row, pt in (("equal variances assumed", res["pooled"], t_pub.t_equal_var),
                          ("equal variances not assumed", res["welch"], t_pub.t_unequal_var)):
        for stat, pv in (("Levene F", None), ("Levene p", None), ("t", pt), ("df", None),
                         ("p (2-tailed)", t_pub.p_two_tailed), ("Mean difference", None),
                         ("SE difference", None), ("CI lower", None), ("CI upper", None)):
            if stat.startswith("Levene") and item != "equal variances assumed":
                continue
            rows.append(_cmp(t_pub.table, item, stat, o, pv, row.get(stat), key))
            o += 1
    return rows


def _anova_items(a_pub: published.PublishedAnova, groups: list[dict], omnibus: dict, key: str
                 ) -> list[dict]:
    rows, o = [], 0
    for g, pg in zip(groups, a_pub.groups, strict=True):
        for stat, pv in (("N", pg.n), ("Mean", pg.mean), ("SD", pg.sd), ("SE", pg.se)):
            rows.append(_cmp(a_pub.table, f"intersection {pg.label}", stat, o, pv, g[stat], key))
            o += 1
    for stat, pv in (("F", a_pub.f), ("df between", None), ("df within", None),
                     ("p", a_pub.p), ("eta squared", None), ("omega squared", None)):
        rows.append(_cmp(a_pub.table, "between groups", stat, o, pv, omnibus.get(stat), key))
        o += 1
    return rows


def _tukey_items(t_pub: published.PublishedTukey, pairs: dict, key: str) -> list[dict]:
    rows, o = [], 0
    for pr in t_pub.rows:
        mine = pairs.get((pr.group_i, pr.group_j), {})
        for stat, pv in (("Mean difference", pr.mean_diff), ("SE", pr.se), ("p", pr.p)):
            rows.append(_cmp(t_pub.table, f"{pr.group_i} - {pr.group_j}", stat, o, pv,
                             mine.get(stat), key))
            o += 1
    return rows


def _ttest_numbers(r: st.TwoSampleTTestResult) -> dict:
    def row(m: st.MeanDifferenceTest) -> dict:
        return {"t": m.t, "df": m.df, "p (2-tailed)": m.p, "Mean difference": m.mean_diff,
                "SE difference": m.se_diff, "CI lower": m.ci_low, "CI upper": m.ci_high,
                "Levene F": r.levene.f if r.levene else None,
                "Levene p": r.levene.p if r.levene else None}

    def grp(g: st.GroupSummary) -> dict:
        return {"N": g.n, "Mean": g.mean, "SD": g.sd, "SE": g.se}
    return {"a": grp(r.group_a), "b": grp(r.group_b), "pooled": row(r.pooled),
            "welch": row(r.welch)}


def _anova_numbers(res: st.AnovaResult) -> tuple[list[dict], dict]:
    groups = [{"N": g.n, "Mean": g.mean, "SD": g.sd, "SE": g.se} for g in res.groups]
    omnibus = {"F": res.f, "df between": res.df_between, "df within": res.df_within,
               "p": res.p, "eta squared": res.eta_squared, "omega squared": res.omega_squared}
    return groups, omnibus


def _tukey_numbers(comparisons) -> dict:
    return {(_label(c.group_i), _label(c.group_j)): {"Mean difference": c.mean_diff,
                                                     "SE": c.std_error, "p": c.p_adj}
            for c in comparisons}


def paper_tables(analyses: tuple[Analysis, ...], follow: pd.DataFrame, params: StudyParams,
                 out: dict) -> None:
    """Tables 5-9: ours beside published (paper_comparison) and the published summary
    statistics recomputed (paper_reproduction)."""
    conf = params.confidence
    for a in analyses:
        if a.kind == "ttest" and a.published:
            tp = published.PUBLISHED_TESTS[a.published]
            data = _analysis_data(a, follow)
            la, lb = a.groups
            r = st.independent_ttest(data.loc[data[a.factor] == la, "follow_pct"],
                                     data.loc[data[a.factor] == lb, "follow_pct"],
                                     confidence=conf)
            labels = [f"{a.factor} {_label(la)} ({tp.groups[0].label})",
                      f"{a.factor} {_label(lb)} ({tp.groups[1].label})"]
            out["paper_comparison"] += _ttest_items(tp, _ttest_numbers(r), "ours", labels)
            g1, g2 = tp.groups
            rep = st.ttest_from_summary(g1.n, g1.mean, g1.sd, g2.n, g2.mean, g2.sd,
                                        confidence=conf)
            out["paper_reproduction"] += _ttest_items(tp, _ttest_numbers(rep), "reproduced",
                                                      labels)
        if a.kind == "anova" and a.published:
            ap = published.PUBLISHED_ANOVAS[a.published]
            data = _analysis_data(a, follow)
            values, groups = data.follow_pct.to_numpy(), data[a.factor].to_numpy()
            g, om = _anova_numbers(st.one_way_anova(values, groups))
            if len(g) == len(ap.groups):
                out["paper_comparison"] += _anova_items(ap, g, om, "ours")
            ns = [x.n for x in ap.groups]
            ms = [x.mean for x in ap.groups]
            sds = [x.sd for x in ap.groups]
            labels = [x.label for x in ap.groups]
            g, om = _anova_numbers(st.anova_from_summary(ns, ms, sds, labels))
            out["paper_reproduction"] += _anova_items(ap, g, om, "reproduced")
            if a.published_posthoc:
                tk = published.PUBLISHED_TUKEY[a.published_posthoc]
                if len(set(groups.tolist())) == len(ap.groups):
                    ours = {(r["group_i"], r["group_j"]): {"Mean difference": r["mean_diff"],
                                                           "SE": r["se"], "p": r["p_adj"]}
                            for r in out["tukey_result"] if r["analysis"] == a.name}
                    out["paper_comparison"] += _tukey_items(tk, ours, "ours")
                out["paper_reproduction"] += _tukey_items(
                    tk, _tukey_numbers(st.tukey_from_summary(ns, ms, sds, labels,
                                                             confidence=conf)), "reproduced")


# ----------------------------------------------------------------------------- job --

PARAM_TEXT = {
    "zone_upstream_m": "Eco-Speed-Control area starts this far before the stop bar (m).",
    "zone_downstream_m": "... and ends this far after it (m).",
    "recommended_speed_tolerance_mph": "Follows a recommended speed when |speed - "
                                       "recommended| <= this (mph).",
    "speed_change_window_s": "dv = speed now - speed this long before (s, interpolated).",
    "speed_change_threshold_mph": "increase: dv >= +this; decrease: dv <= -this; no change: "
                                  "|dv| < this (mph).",
    "max_speed_mph": "Speeds above this are quarantined (mph).",
    "max_abs_accel_mps2": "Logged accelerations beyond +/- this are quarantined (m/s^2).",
    "n_intersections": "Intersections outside 1..n stop the run.",
    "stop_speed_mph": "A stop: consecutive samples below this speed (mph).",
    "pass_complete_tolerance_m": "A complete pass reaches within this of both area ends (m).",
    "speed_profile_bin_m": "Distance bins of the speed profiles (m).",
    "max_dt_s": "An interval between consecutive samples longer than this is a logging gap "
                "(s): no observed time in follow percentages, bridged linearly in pass "
                "integrals.",
    "alpha": "Significance level of conclusions and assumption checks.",
    "confidence": "Level of every confidence interval.",
    "power": "Power of the sensitivity analyses (smallest effect each between-groups test "
             "detects with this probability at alpha).",
    "vehicle_defaults": "Diesel bus used when the warehouse has no vehicle table.",
    "duckdb": "DuckDB resource limits.",
    "analyses": "Analyses declared in the config.",
}


def summary_rows(con) -> list[dict]:
    """Counts cited by the report, from the warehouse."""
    # the per-cell counts from the store's per-run and per-pass tables, not from a scan of
    # the clean rows (the 100M bench's warehouse_swap stage, where this runs: 1.50-1.76 s
    # with the scan, 0.20-0.35 s without): a run's clean rows are counted in its entry, and
    # every cell with samples in the area is one pass (test_study_pipeline checks both
    # against sim_log_clean)
    con.execute("CREATE OR REPLACE TEMP TABLE summary_voice_cells AS SELECT DISTINCT "
                "p.participant_id, p.scenario, p.intersection FROM build.sim_pass AS p "
                "JOIN main.scenario AS s USING (scenario) WHERE s.information <> 'none'")
    queries = (
        ("participants_surveyed", "SELECT count(*) FROM main.participant",
         "Participants in the pre-survey (the roster)."),
        ("participants_with_logs", "SELECT count(*) FROM main.participant WHERE has_logs",
         "Participants with clean simulator samples."),
        ("participants_without_logs", "SELECT count(*) FROM main.participant WHERE NOT has_logs",
         "Participants surveyed but without logs (named in the report)."),
        ("post_survey_respondents", "SELECT count(*) FROM main.post_survey",
         "Participants in the post-survey."),
        ("simulator_files", "SELECT count(DISTINCT source_file) FROM build.file_rows "
                            "WHERE source_file LIKE 'simulator/%'", "Simulator log files."),
        ("runs", "SELECT count(*) FROM (SELECT DISTINCT participant_id, scenario "
                 "FROM build.sim_run)", "Runs (participant x scenario) with clean samples."),
        ("clean_samples", "SELECT coalesce(sum(n_samples), 0) FROM build.sim_run",
         "Clean samples."),
        ("rejected_lines", "SELECT count(*) FROM main.sim_log_rejects", "Quarantined lines."),
        ("voice_cells_in_zone",
         "SELECT count(*) FROM summary_voice_cells",
         "Participant x scenario x intersection cells of voice scenarios with samples in the "
         "area."),
        ("follow_cells", "SELECT count(*) FROM main.follow_pct",
         "Cells with a follow percentage."),
        ("voice_cells_without_eligible",
         "SELECT count(*) FROM summary_voice_cells AS c ANTI JOIN "
         "main.follow_pct AS f USING (participant_id, scenario, intersection)",
         "Voice cells with samples in the area but no eligible sample (no follow percentage)."),
        ("simulator_raw_lines", "SELECT coalesce(sum(raw_rows), 0) FROM build.file_rows "
                                "WHERE source_file LIKE 'simulator/%'",
         "Data lines of the simulator files (= clean_samples + rejected_lines)."),
        ("simulator_files_all_clean",
         "SELECT count(DISTINCT source_file) FROM build.file_rows WHERE source_file LIKE "
         "'simulator/%' AND source_file NOT IN (SELECT source_file FROM main.sim_log_rejects)",
         "Simulator files without a quarantined line."),
        ("passes", "SELECT count(*) FROM main.pass_energy", "Intersection passes."),
        ("expected_passes", "SELECT coalesce(sum(expected_passes), 0) FROM main.run_coverage",
         "Passes expected: participants with logs x scenarios x n_intersections."),
        ("missing_passes", "SELECT coalesce(sum(n_missing), 0) FROM main.run_coverage",
         "Expected passes with no sample in the area (aborted or short runs)."),
        ("partial_passes", "SELECT count(*) FROM main.pass_energy WHERE NOT complete",
         "Passes that do not cover the whole area."),
        ("incomplete_passes", "SELECT (SELECT count(*) FROM main.pass_energy WHERE NOT "
                              "complete) + (SELECT coalesce(sum(n_missing), 0) FROM "
                              "main.run_coverage)",
         "Partial passes + missing passes (none of them enters the guidance effect)."),
        ("runs_with_missing_passes", "SELECT count(*) FROM main.run_coverage WHERE n_missing > 0",
         "Expected runs with at least one missing pass (listed in run_coverage)."),
        ("missing_runs", "SELECT count(*) FROM main.run_coverage WHERE NOT has_run",
         "Expected runs without any clean sample."),
        ("logging_gaps", "SELECT coalesce(sum(n_gaps), 0) FROM main.run_coverage",
         "Intervals between consecutive samples longer than max_dt_s."),
        ("runs_with_gaps", "SELECT count(*) FROM main.run_coverage WHERE n_gaps > 0",
         "Runs with a logging gap (listed in run_coverage)."),
        ("passes_with_gaps", "SELECT count(*) FROM main.pass_energy WHERE n_gaps > 0",
         "Passes with a logging gap inside the area."),
    )
    rows = [{"item": item, "value": int(con.execute(sql).fetchall()[0][0]), "description": d}
            for item, sql, d in queries]
    rows += [{"item": f"rejected: {reason}", "value": int(n),
              "description": "Quarantined simulator lines with this reason."}
             for reason, n in con.execute("SELECT reason, count(*) FROM main.sim_log_rejects "
                                          "GROUP BY reason ORDER BY reason").fetchall()]
    con.execute("DROP TABLE summary_voice_cells")
    return rows


def run_analyses(con, params: StudyParams) -> dict[str, list[dict]]:
    """Every analysis of the config on the per-cell aggregates; rows per result table."""
    job_tables = ("study_file_counts", "study_summary", "study_parameter", "energy_model")
    out: dict[str, list[dict]] = {name: [] for name in TABLES if name not in job_tables}
    follow = con.execute("""
        SELECT f.participant_id, f.scenario, f.intersection, f.follow_pct, s.information
        FROM main.follow_pct AS f JOIN main.scenario AS s USING (scenario)
        ORDER BY f.participant_id, f.scenario, f.intersection""").df()
    passes = con.execute("SELECT * FROM main.pass_energy ORDER BY participant_id, scenario, "
                         "intersection").df()
    scenarios = con.execute("SELECT * FROM main.scenario ORDER BY scenario").df()
    known = set(scenarios.scenario.tolist())
    for a in params.analyses:
        missing = [s for s in (*a.scenarios, *(a.groups if a.factor == "scenario" else ()))
                   if s not in known]
        if missing:
            raise PipelineError(f"analysis '{a.name}': scenario {missing[0]} is not in "
                                "scenarios.csv")
        try:
            if a.kind == "frequencies":
                run_frequencies(a, con, out)
            elif a.kind == "ttest":
                run_ttest(a, follow, params, out)
            elif a.kind == "anova":
                run_anova(a, follow, params, out)
            else:
                run_guidance_effect(a, passes, scenarios, params, out)
        except ValueError as exc:
            raise PipelineError(f"analysis '{a.name}': {exc}") from exc
    holm_within(out, params)
    within_comparisons(params, out)
    rank_twins(params, out)
    paper_tables(params.analyses, follow, params, out)
    return out


def parameter_rows(params: StudyParams) -> list[dict]:
    import json
    d = study_params_dict(params)
    rows = []
    for key, value in d.items():
        if key == "analyses":
            for a in value:
                rows.append({"name": f"analysis.{a['name']}",
                             "value": json.dumps(a, sort_keys=True),
                             "description": "Analysis declared in the config."})
        elif isinstance(value, dict):
            for k, v in value.items():
                rows.append({"name": f"{key}.{k}", "value": json.dumps(v),
                             "description": PARAM_TEXT.get(key, "")})
        else:
            rows.append({"name": key, "value": json.dumps(value),
                         "description": PARAM_TEXT.get(key, "")})
    return rows


def run_study(raw_dir: Path | None, db_path: Path, reports_dir: Path,
              config_path: Path | None = None, force: bool = False) -> dict:
    """Run the study-report job; return its manifest section (or the stamp when up to date).

    Raises
    ------
    PipelineError
        Bad input or a failed check (the previous warehouse stays in place).
    """
    started = time.perf_counter()
    db_path, reports_dir = warehouse_file(db_path), Path(reports_dir)
    if config_path is None and (CONFIG_DIR / "study.toml").exists():
        config_path = CONFIG_DIR / "study.toml"
    params = load_study_params(config_path)
    from pipeline.report import check_output_dirs
    check_output_dirs(db_path, reports_dir)  # before the build: a bad --db swaps nothing
    source = resolve_study_source(raw_dir)
    raw = source.raw_dir
    paths = simulator_files(raw) + [p for p in (raw / "scenarios.csv",
                                                raw / "surveys" / "pre_survey.csv",
                                                raw / "surveys" / "post_survey.csv")
                                    if p.exists()]
    ingest.warn_of_ignored_entries("study-report", raw / "simulator", SIMULATOR_SUFFIXES)
    from pipeline.calibration import worker_pool

    temp_dir = params.duckdb.temp_directory or str(db_path.parent / "duckdb_tmp")
    raw_bytes = sum(p.stat().st_size for p in paths)
    # workers start on first use: a run that turns out to be up to date spawns none
    with worker_pool(params.duckdb, temp_dir, raw_bytes, register_macros) as pool:
        return _run_study(source, paths, params, config_path, db_path, reports_dir, force,
                          pool, started)


def _run_study(source: StudySource, paths: list[Path], params: StudyParams,
               config_path: Path | None, db_path: Path, reports_dir: Path, force: bool, pool,
               started: float) -> dict:
    """:func:`run_study` once the inputs are resolved (``pool``: worker processes or None)."""
    from functools import partial

    from pipeline.progress import Progress

    raw = source.raw_dir
    map_fn = partial(pool.map, chunksize=16) if pool is not None else map
    hashes, line_stats = ingest.cached_file_facts(
        paths, db_path.parent / ".hash_cache_study.json", map_fn)
    hashed = time.perf_counter()
    input_hashes = {str(Path(p).relative_to(raw)): h for p, h in hashes.items()}
    ingest.check_line_endings(line_stats, lambda p: str(Path(p).relative_to(raw)))
    params_dict = study_params_dict(params)
    key = provenance.build_key(JOB, input_hashes, params_dict,
                               {"db": str(db_path.resolve()), "reports": str(reports_dir.resolve()),
                                "energy_model": _energy_for_key(db_path, params),
                                "synthetic": source.synthetic})
    stamp_path = db_path.with_name(db_path.name + f".{JOB}.stamp")
    stamp = provenance.up_to_date_stamp(stamp_path, key, [db_path, reports_dir / "study.md"],
                                        reports_dir / "manifest.json", JOB)
    # the warehouse's sim_log_clean reads the store: a store gone or pruned is a rebuild
    store_ok = study_ingest.last_build_present(db_path.parent / study_ingest.CACHE_DIRNAME,
                                               db_path)
    if not force and stamp and store_ok:
        print("study-report: up to date (inputs, parameters and code unchanged)", file=sys.stderr)
        return stamp
    # no stamp while rebuilding (see calibration): a failure after the swap means a rebuild
    stamp_path.unlink(missing_ok=True)

    timings: dict[str, float] = {"hash": round(hashed - started, 3)}

    def lap(name: str, t0: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        return now

    with store_lock(db_path.parent / study_ingest.CACHE_DIRNAME):  # before atomic_build's lock
        with atomic_build(db_path, params.duckdb, keep_existing=True) as build:
            con = build.con
            t = time.perf_counter()
            register_macros(con)
            energy = resolve_energy_model(con, params)
            store_dir = db_path.parent / study_ingest.CACHE_DIRNAME
            sims = [p for p in paths if p.parent == raw / "simulator"]  # (listed once)
            progress = Progress("ingest + clean", len(sims))
            _, stage_rows, outcome = stage_and_clean(
                con, source, params, energy, store_dir,
                ({str(p): hashes[str(p)] for p in sims},
                 {str(p): line_stats[str(p)] for p in sims}),
                pool, max(1, int(params.duckdb.threads)), progress, timings, sims)
            progress.close()
            entries = outcome.entries
            # run state, not output: kept out of the (byte-reproducible) manifest
            timings["files_cleaned"] = outcome.files_cleaned
            timings["files_from_store"] = len(entries) - outcome.files_cleaned
            t = lap("sql", t)
            counts = file_counts(con)
            write_table(con, TABLES["study_file_counts"], counts.to_dict("records"))
            write_table(con, TABLES["energy_model"], [{
                "fuel_source": energy.fuel_source, "a0": energy.a0, "a1": energy.a1,
                "a2": energy.a2, "vehicle_source": energy.vehicle_source, "bus_id": energy.bus_id,
                **energy.vehicle}])
            write_table(con, TABLES["study_parameter"], parameter_rows(params))
            results = run_analyses(con, params)
            for name, rows in results.items():
                write_table(con, TABLES[name], rows)
            t = lap("analyses", t)
            summary = summary_rows(con)
            write_table(con, TABLES["study_summary"], summary)
            rejects_by_reason = con.execute(
                "SELECT reason, count(*) FROM main.sim_log_rejects GROUP BY 1 ORDER BY 1"
            ).fetchall()
            sim_counts = counts[counts.kind == "simulator"]
            section = {
                "job": JOB,
                "synthetic_sample": source.synthetic,
                "raw_dir": provenance.display_path(raw),
                "inputs_sha256": input_hashes,
                "simulator_inputs_sha256": provenance.combined_digest(input_hashes,
                                                                      "simulator/"),
                "parameters": params_dict,
                "config_file": provenance.display_path(config_path),
                "energy_model": asdict(energy),
                "rows": {
                    "per_file": counts.to_dict("records"),
                    "simulator_raw_total": int(sim_counts.raw_rows.sum()),
                    "simulator_clean_total": int(sim_counts.clean_rows.sum()),
                    "simulator_rejected_total": int(sim_counts.rejected_rows.sum()),
                    "rejected_by_reason": {r: int(n) for r, n in rejects_by_reason},
                    "stages": {k: int(v) for k, v in stage_rows.items()},
                    "summary": {r["item"]: r["value"] for r in summary},
                },
                "code_version": provenance.git_commit(),
                "code_sha256": provenance.code_hash(),
                "packages": provenance.package_versions(),
                "python": sys.version.split()[0],
                "tables": list(CONTRACT_TABLES),
            }
            _export_rejects(con, db_path.parent)
        t = lap("warehouse_swap", t)
        # the previous build's batches stay one more build (readers of its warehouse)
        kept = keep_previous_build(store_dir, db_path, {e["batch"] for e in entries})
        study_ingest.prune(store_dir, kept)
    from pipeline.report import staged_reports
    from pipeline.report.study import write_study_report
    with staged_reports(reports_dir) as staged:
        write_study_report(db_path, staged.path, section)
    lap("report", t)
    timings["total"] = round(time.perf_counter() - started, 3)
    provenance.write_json(stamp_path, {"build_key": key, "timings_s": timings,
                                       "outputs": [str(p) for p in staged.written]})
    provenance.write_json(db_path.parent / f"{JOB}_timings.json", timings)
    return section


def _export_rejects(con, out_dir: Path) -> None:
    """Write the quarantined simulator lines as Parquet beside the warehouse (the clean
    rows are already Parquet: the store's files the view sim_log_clean reads)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / "sim_log_rejects.parquet"
    tmp = out_dir / ".sim_log_rejects.parquet.tmp"
    con.execute(f"COPY (SELECT * FROM main.sim_log_rejects) TO '{tmp}' "
                "(FORMAT parquet, COMPRESSION zstd)")
    tmp.replace(target)
