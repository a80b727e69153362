"""Paths and parameters: the one place that knows where things live.

Paths are resolved from the project root. Parameters of each job have defaults here and
may be overridden by a TOML file (``config/calibration.toml``, ``config/study.toml``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SQL_DIR = PROJECT_ROOT / "sql"
DEFAULT_RAW_DIR = PROJECT_ROOT / "data_raw"
SAMPLE_DIR = PROJECT_ROOT / "data_sample"
"""Where the bundled sample data is generated when ``data_raw/`` holds none."""
DEFAULT_DB = PROJECT_ROOT / "data_clean" / "warehouse.duckdb"
DEFAULT_REPORTS_DIR = PROJECT_ROOT / "reports"
CONFIG_DIR = PROJECT_ROOT / "config"
SAMPLE_MARKER = "SAMPLE_DATA.json"
"""A raw directory holding this file was written by the synthetic sample generator."""


class ConfigError(ValueError):
    """A configuration file or parameter is invalid."""


@dataclass(frozen=True)
class DuckDBSettings:
    """Resource limits for every DuckDB connection of a job."""

    memory_limit: str = "3GB"
    """DuckDB's own limit; the process peaks about 0.1 GB above it (3.08 GiB at 10M rows)."""
    threads: int = 2
    temp_directory: str = ""
    """Spill directory; empty means ``<db dir>/duckdb_tmp``."""


@dataclass(frozen=True)
class CalibrationParams:
    """Parameters of the calibrate job (units in the names)."""

    max_speed_kmh: float = 130.0
    """Speeds above this are quarantined as impossible."""
    max_fuel_rate_lps: float = 0.05
    """Fuel rates above this (180 L/h) are quarantined as impossible."""
    gap_s: float = 5.0
    """A trip is split into segments where consecutive samples are more than this apart."""
    gps_jump_m: float = 100.0
    """A fix further than this from both neighbours (beyond what speed explains) is a jump."""
    altitude_median_window: int = 5
    """Half-width (samples) of the running median applied to altitude or supplied grade."""
    grade_window_m: float = 40.0
    """Half-width (m of travel) of the least-squares altitude-vs-distance window for grade."""
    grade_min_span_m: float = 20.0
    """A grade window must span at least this many metres, else the grade is carried over."""
    max_abs_grade: float = 0.15
    """Grades are clipped to +/- this (rise/run)."""
    max_lag_s: int = 6
    """Largest fuel-sensor lag (s) searched when aligning fuel rate with power."""
    calibration_fraction: float = 2.0 / 3.0
    """Share of each bus's trips used for calibration; the rest validate."""
    split_salt: str = "vt-cpfm"
    """Salt of the deterministic trip hash that orders trips for the split."""
    a2_grid: tuple[float, ...] = (1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5)
    """Orders of magnitude of a2 swept by the convex fit (L/s/kW^2)."""
    a2_rmse_tolerance: float = 0.02
    """Convex rule: the largest a2 whose validation RMSE is within this fraction of the best."""
    power_scale_kw: float = 100.0
    """Power is divided by this before squaring in the regression (conditioning)."""
    default_fuel_density_kg_per_l: float = 0.84
    duckdb: DuckDBSettings = field(default_factory=DuckDBSettings)


def _coerce(cls, raw: dict, source: str):
    known = {f.name: f for f in fields(cls)}
    values = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(f"{source}: unknown parameter '{key}'")
        if key == "duckdb":
            values[key] = _coerce(DuckDBSettings, value, f"{source} [duckdb]")
        elif isinstance(value, list):
            values[key] = tuple(float(v) for v in value)
        else:
            values[key] = value
    return replace(cls(), **values)


def load_params(cls, path: Path | None):
    """Parameters of ``cls`` from a TOML file (defaults where absent).

    Parameters
    ----------
    cls : dataclass type of the job's parameters.
    path : TOML file; ``None`` or a missing default file gives the defaults.

    Raises
    ------
    ConfigError
        The file is unreadable, not TOML, or names an unknown parameter.
    """
    if path is None:
        return cls()
    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: config file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    return _coerce(cls, raw, str(path))


def params_as_dict(params) -> dict:
    """A JSON-ready dict of a parameters dataclass (for the manifest and report)."""
    out = {}
    for f in fields(params):
        value = getattr(params, f.name)
        if hasattr(value, "__dataclass_fields__"):
            value = params_as_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out
