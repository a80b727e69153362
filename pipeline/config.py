"""Paths and parameters: the one place that knows where things live.

Paths are resolved from the project root. Parameters of each job have defaults here and
may be overridden by a TOML file (``config/calibration.toml``, ``config/study.toml``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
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
SIMULATOR_MARKER = "SIMULATOR_SAMPLE.json"
"""A raw directory holding this file was written by the synthetic simulator sample generator."""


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

    def __post_init__(self) -> None:
        if not isinstance(self.memory_limit, str):
            raise ConfigError(f"memory_limit must be text such as '3GB' (got {self.memory_limit!r})")
        if memory_limit_mib(self.memory_limit) < 64:
            raise ConfigError(f"memory_limit must be at least 64MiB (got {self.memory_limit!r})")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) \
                or self.threads < 1:
            raise ConfigError(f"threads must be an integer >= 1 (got {self.threads!r})")


_MEMORY_UNITS = {"B": 1, "BYTES": 1, "KB": 1e3, "MB": 1e6, "GB": 1e9, "TB": 1e12,
                 "KIB": 2 ** 10, "MIB": 2 ** 20, "GIB": 2 ** 30, "TIB": 2 ** 40,
                 "PIB": 2 ** 50}


@lru_cache(maxsize=64)
def memory_limit_mib(limit: str) -> float:
    """A DuckDB ``memory_limit`` in MiB: exact for a number and a unit ('3GB', '2048MiB');
    any other form DuckDB reads ('3G', '80%', '3 gigabytes') as DuckDB reads it.

    Raises
    ------
    ConfigError
        DuckDB does not read it as a size.
    """
    import re

    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]+)?)\s*([KMGT]?I?B)\s*", limit, re.IGNORECASE)
    if m:
        return float(m.group(1)) * _MEMORY_UNITS[m.group(2).upper()] / 2 ** 20
    import duckdb

    con = duckdb.connect(":memory:")
    try:
        con.execute("SET memory_limit = " + "'" + limit.replace("'", "''") + "'")
        number, unit = con.execute("SELECT current_setting('memory_limit')").fetchone()[0].split()
    except (duckdb.Error, ValueError) as exc:
        raise ConfigError(f"memory_limit must be a size DuckDB reads, such as '3GB', "
                          f"'2048MiB' or '80%' (got {limit!r})") from exc
    finally:
        con.close()
    return float(number) * _MEMORY_UNITS[unit.upper()] / 2 ** 20


@dataclass(frozen=True)
class CalibrationParams:
    """Parameters of the calibrate job (units in the names)."""

    max_speed_kmh: float = 130.0
    """Speeds above this are quarantined as impossible."""
    max_fuel_rate_lps: float = 0.05
    """Fuel rates above this (180 L/h) are quarantined as impossible."""
    max_abs_accel_mps2: float = 10.0
    """A logged acceleration beyond +/- this (about 1 g; a bus's traction gives about 2 and
    emergency braking about 7 m/s^2) is quarantined as impossible."""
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
    """Orders of magnitude of a2 swept by the convex fit (L/s/kW^2); each > 0."""
    a2_rmse_tolerance: float = 0.02
    """Convex rule: the largest a2 whose calibration RMSE is within this fraction of the
    sweep's best."""
    power_scale_kw: float = 100.0
    """Power is divided by this before squaring in the regression (conditioning)."""
    min_fit_samples: int = 100
    """A bus or vehicle type with fewer calibration samples (with aligned fuel) is not
    fitted (listed in ``fuel_model_unfitted``)."""
    default_fuel_density_kg_per_l: float = 0.84
    a2_bootstrap_replicates: int = 200
    """Resamples (with replacement) of each vehicle type's calibration trips on which the
    convex rule is rerun, to show how stable its choice of a2 is (0: none)."""
    a2_bootstrap_seed: int = 20260302
    """Seed of those resamples (the same seed gives the same table)."""
    duckdb: DuckDBSettings = field(default_factory=DuckDBSettings)

    def __post_init__(self) -> None:
        positive = ("max_speed_kmh", "max_fuel_rate_lps", "max_abs_accel_mps2", "gap_s",
                    "gps_jump_m",
                    "grade_window_m", "power_scale_kw", "default_fuel_density_kg_per_l")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0 (got {getattr(self, name)!r})")
        for name in ("altitude_median_window", "max_lag_s", "grade_min_span_m",
                     "a2_rmse_tolerance", "min_fit_samples", "a2_bootstrap_replicates",
                     "a2_bootstrap_seed"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0 (got {getattr(self, name)!r})")
        if not self.a2_bootstrap_replicates <= 10_000:
            raise ConfigError("a2_bootstrap_replicates must be <= 10000 "
                              f"(got {self.a2_bootstrap_replicates!r})")
        if not self.max_lag_s <= 10:
            # bus_log_clean's view aligns fuel for lags up to 10 s
            raise ConfigError(f"max_lag_s must be <= 10 (got {self.max_lag_s!r})")
        if not 0 < self.max_abs_grade < 1:
            raise ConfigError(f"max_abs_grade must be in (0, 1) (got {self.max_abs_grade!r})")
        if not 0 < self.calibration_fraction <= 1:
            raise ConfigError("calibration_fraction must be in (0, 1] "
                              f"(got {self.calibration_fraction!r})")
        if not self.a2_grid or not all(0 < a < float("inf") for a in self.a2_grid):
            # a zero or negative a2 would let a linear or concave model be called convex
            raise ConfigError(f"a2_grid must list a2 values > 0 (got {list(self.a2_grid)!r})")


def _typed(value, default, key: str, source: str):
    """``value`` of a TOML file as the type of the parameter's default.

    Raises
    ------
    ConfigError
        The value is of another type (a number for a number, text for text, a list of
        numbers for a tuple).
    """
    def wrong(expected: str) -> ConfigError:
        return ConfigError(f"{source}: parameter '{key}' must be {expected} (got {value!r})")

    if default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise wrong("true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong("an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise wrong("a number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise wrong("text")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int | float)
                                              for v in value):
            raise wrong("a list of numbers")
        return tuple(float(v) for v in value)
    return value


def _coerce(cls, raw: dict, source: str):
    known = {f.name: f for f in fields(cls)}
    defaults = cls()
    values = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(f"{source}: unknown parameter '{key}'")
        default = getattr(defaults, key)
        if hasattr(default, "__dataclass_fields__"):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{key}] must be a table")
            values[key] = _coerce(type(default), value, f"{source} [{key}]")
        else:
            values[key] = _typed(value, default, key, source)
    try:
        return replace(defaults, **values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from exc


def load_params(cls, path: Path | None):
    """Parameters of ``cls`` from a TOML file (defaults where absent).

    Parameters
    ----------
    cls : dataclass type of the job's parameters.
    path : TOML file; ``None`` or a missing default file gives the defaults.

    Raises
    ------
    ConfigError
        The file is unreadable, not TOML, names an unknown parameter, gives one a value of
        the wrong type or out of its range.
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
