"""Simulator logs, batch by batch, into the study store (``data_clean/study_cache/``).

A run (participant x scenario) lives in one file, so files are independent: each batch of
files is read, staged, checked and cleaned on its own (in a worker process when the job
has several), and its results are kept once per content:

- ``clean-<batch>.parquet``: the ``sim_log_clean`` rows of the batch's files;
- ``rejects-<batch>.parquet``: their quarantined lines (``sim_log_rejects`` rows);
- ``pass-<batch>.parquet``: per intersection pass, the follow-percentage sums and the
  travel and energy figures (``follow_pct`` and ``pass_energy`` aggregate these);
- ``bin-<batch>.parquet``: per pass and distance bin, the mean speeds (``speed_profile``);
- ``entries-<batch>.json``: per raw file of the batch, its key, rows and runs.

Reading: a typed ``read_csv`` of the batch (every column converted, each unreadable line
recorded by ``store_rejects``). A file stays on this fast path only when that read kept
one row per data line, its integers are written plainly, and no row would be quarantined
or stop the run (checked in NumPy: values missing, non-finite or out of range, unknown
scenario or participant, other spellings of colour and advice, time not increasing).
Every other file is staged line by line by the SQL models (``05_stg_sim_log``,
``01_int_sim_log_ordered``, ``02_sim_log_rejects``), which give the reasons and the
problems; their usable rows join the same NumPy kernel (:mod:`pipeline.study_clean`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import study_clean as sc
from pipeline.clean_store import name_codes, write_batch_file
from pipeline.config import SQL_DIR
from pipeline.warehouse import PipelineError, parse_model, run_model, set_variables

CACHE_DIRNAME = "study_cache"
KINDS = ("clean", "rejects", "pass", "bin")
BATCH_MAX_FILES = 64
COLORS = ("green", "yellow", "red")
TEXT = pa.dictionary(pa.int32(), pa.string())
"""Few-valued text columns are kept dictionary-encoded from the read to the store."""

CLEAN_COLUMNS = (
    ("participant_id", TEXT), ("scenario", pa.int32()), ("information", TEXT),
    ("intersection", pa.int32()), ("time_s", pa.float64()), ("dt_s", pa.float64()),
    ("gap_weight_s", pa.float64()),
    ("distance_to_stopbar_m", pa.float64()), ("in_zone", pa.bool_()),
    ("speed_mph", pa.float64()), ("signal_color", TEXT),
    ("signal_phase", pa.string()), ("throttle", pa.float64()),
    ("acceleration_mps2", pa.float64()), ("accel_derived_mps2", pa.float64()),
    ("recommended_speed_mph", pa.float64()), ("advice", TEXT),
    ("speed_before_mph", pa.float64()), ("eligible", pa.bool_()),
    ("follows", pa.bool_()), ("source_file", TEXT), ("source_line", pa.int64()))
"""Columns of the store's clean files, in order. ``sim_log_clean`` (the view) derives two
more from them: ``accel_mps2 = coalesce(accel_derived_mps2, acceleration_mps2)`` and
``dv_mph = speed_mph - speed_before_mph``, so the store does not hold them twice (the
acceleration used is the logged value wherever one was logged; ``accel_derived_mps2`` is
NULL there, and the central difference elsewhere). ``gap_weight_s`` is NULL except before
a logging gap (an interval longer than ``max_dt_s``), where it holds the sample's observed
time; the view exposes ``weight_s = coalesce(gap_weight_s, dt_s)`` and ``gap_after``."""

STAGED_COLUMNS = ("source_file", "source_line", "participant_id", "scenario", "time_s",
                  "intersection", "distance_to_stopbar_m", "speed_mph", "signal_color",
                  "signal_phase", "throttle", "acceleration_mps2", "recommended_speed_mph",
                  "advice")
REJECT_SCHEMA = pa.schema([("source_file", pa.string()), ("source_line", pa.int64()),
                           ("reason", pa.string()), ("raw_line", pa.string())])


@dataclass(frozen=True)
class SimFile:
    """A simulator file of a batch: its header mapping, store key and line facts."""

    csv: object
    """``study.CsvInput``."""
    key: str
    data_lines: int
    has_blank_line: bool


@dataclass(frozen=True)
class StudyContext:
    """What cleaning a batch needs besides its files (picklable, sent to the workers)."""

    scenarios: tuple[dict, ...]
    """Rows of ``main.scenario`` (scenario, information, grade, ...)."""
    roster: tuple[str, ...]
    """Participants of the pre-survey without a problem."""
    variables: dict
    """SQL variables of the staging models (parameters and energy model)."""
    rules: sc.FollowRules
    bus: sc.BusModel
    max_speed_mph: float
    max_abs_accel_mps2: float
    n_intersections: int


@dataclass(frozen=True)
class Problem:
    """A value that stops the run: the first such line of a batch and how many."""

    kind: str
    """``file`` (a wrong export or catalog), ``step`` (a run logged slower than
    max_dt_s; ``count`` is then runs) or ``time`` (time running backwards)."""
    source_file: str
    source_line: int
    message: str
    count: int


@dataclass
class BatchResult:
    """What cleaning a batch gives back: the per-file entries, or the problems."""

    entries: list[dict] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    staged_runs: dict = field(default_factory=dict)
    """source_file -> sorted [participant_id, scenario] pairs of every staged row with both
    (quarantined rows included), also when the batch stopped on a problem: the check for
    a run split across files uses these."""
    seconds: dict = field(default_factory=dict)
    """Where the batch's time went (read, stage, clean, write), s."""


# ---------------------------------------------------------------------------- reading --

FAST_SIM_TYPES = {"participant_id": "VARCHAR", "scenario": "VARCHAR", "time_s": "DOUBLE",
                  "intersection": "VARCHAR", "distance_to_stopbar_m": "DOUBLE",
                  "speed_mph": "DOUBLE", "signal_color": "VARCHAR", "signal_phase": "VARCHAR",
                  "throttle": "DOUBLE", "acceleration_mps2": "DOUBLE",
                  "recommended_speed_mph": "DOUBLE", "advice": "VARCHAR"}
"""Types of the typed read (the fast path); the few-valued columns are read as text and
coded against their accepted spellings (:func:`accepted_codes`). signal_phase stays text,
as in the line-by-line path."""
FAST_SIM_OPTIONS = ("header = true, delim = ',', quote = '', escape = '', auto_detect = false, "
                    "strict_mode = true, null_padding = false, store_rejects = true")
"""``read_csv`` options of the fast path: no quoting (fields split on every comma, as the
line-by-line path does) and every unreadable line recorded instead of raising."""
INTEGER_COLUMNS = ("scenario", "intersection")


def accepted_values(ctx: StudyContext) -> dict[str, list[str]]:
    """Per few-valued column, the spellings the fast path accepts: the roster, the colours
    and advice in lower case, the scenarios and intersections written plainly ('5', not
    '5.0' or ' 5'). A file with any other value goes line by line, where the SQL decides
    it (:func:`typed_read`)."""
    return {"participant_id": sorted(ctx.roster),
            "signal_color": list(COLORS), "advice": list(sc.ADVICE),
            "scenario": [str(int(r["scenario"])) for r in ctx.scenarios],
            "intersection": [str(i) for i in range(1, ctx.n_intersections + 1)]}


def group_select(group: list, ids: list[int], scan: str) -> str:
    """Typed SELECT of the data rows of simulator files with one layout (``study.CsvInput``);
    ``ids[k]`` is the ``file_id`` of ``group[k]``. Every typed column is selected, so every
    value is converted (an unconvertible line lands in the scan's rejects)."""
    from pipeline.warehouse import path_literal

    by_index = {idx: name for name, idx in group[0].columns.items()}
    columns = {by_index.get(i, f"extra_{i}"): FAST_SIM_TYPES.get(by_index.get(i), "VARCHAR")
               for i in range(1, group[0].n_fields + 1)}
    spec = "{" + ", ".join(f"'{c}': '{t}'" for c, t in columns.items()) + "}"
    listing = "[" + ", ".join(path_literal(i.path) for i in group) + "]"
    exprs = [c if c in columns else f"CAST(NULL AS {t}) AS {c}"
             for c, t in FAST_SIM_TYPES.items()]
    if ids == list(range(ids[0], ids[0] + len(ids))):
        file_id = f"CAST(file_index AS INTEGER) + {ids[0]}"
    else:
        file_id = f"CAST(list_extract({ids!r}, CAST(file_index AS BIGINT) + 1) AS INTEGER)"
    return (f"SELECT {file_id} AS file_id, row_number() OVER () AS rn, {', '.join(exprs)}\n"
            f"FROM read_csv({listing}, columns = {spec}, {FAST_SIM_OPTIONS}, "
            f"rejects_scan = '{scan}_scan', rejects_table = '{scan}_errors')")


def _rejected_paths(con, scans: list[str]) -> set[str]:
    """Files with a line the typed reads ``scans`` (their ``store_rejects`` tables) rejected."""
    paths: set[str] = set()
    for scan in scans:
        paths.update(r[0] for r in con.execute(
            f"SELECT DISTINCT s.file_path FROM {scan}_errors AS e "
            f"JOIN {scan}_scan AS s USING (scan_id, file_id)").fetchall())
    return paths


def accepted_codes(column: pa.ChunkedArray, values: list[str]) -> tuple[pa.Array, np.ndarray]:
    """Codes of a text column into ``values`` (int32; NULL for NULL) and the rows holding
    a value not among them.

    (Read as text and coded here: with DuckDB's CSV reader converting to ENUMs, the typed
    read of a 64-file batch took 0.41-0.46 s against 0.32-0.37 s, interleaved runs.)
    """
    codes = pc.index_in(column, value_set=pa.array(values, pa.string())).combine_chunks()
    outside = (pc.is_valid(column).to_numpy(zero_copy_only=False)
               & pc.is_null(codes).to_numpy(zero_copy_only=False))
    return codes.cast(pa.int32()), outside


def _untrimmed(column: pa.ChunkedArray) -> np.ndarray:
    """Rows whose text the line-by-line path would change (surrounding blanks or quotes)."""
    out = np.zeros(len(column), dtype=bool)
    for c in (" ", '"'):
        for f in (pc.starts_with, pc.ends_with):
            out |= pc.fill_null(f(column, c), False).to_numpy(zero_copy_only=False)
    return out


def typed_read(con, files: list[SimFile], ctx: StudyContext) -> tuple[pa.Table, set[str]]:
    """Every row of ``files`` read typed: (table of :data:`FAST_SIM_TYPES` columns, the
    integers as int32 and the other few-valued columns dictionary-encoded, plus
    ``file_id`` (position in ``files``) and ``rn`` (row number of the scan); the paths
    with a line the read rejected or a few-valued column's value outside
    :func:`accepted_values`)."""
    accepted = accepted_values(ctx)
    groups: dict[tuple, list[int]] = {}
    for k, f in enumerate(files):
        groups.setdefault((f.csv.n_fields, tuple(sorted(f.csv.columns.items()))), []).append(k)
    tables, scans = [], []
    for g, members in enumerate(groups.values()):
        scan = f"study_batch_{g}"
        scans.append(scan)
        tables.append(con.sql(group_select([files[k].csv for k in members], members,
                                           scan)).to_arrow_table())
    rejected = _rejected_paths(con, scans)
    for i, t in enumerate(tables):
        outside = np.zeros(t.num_rows, dtype=bool)
        for name, values in accepted.items():
            codes, bad = accepted_codes(t.column(name), values)
            outside |= bad
            if name in INTEGER_COLUMNS:
                column = pa.array([int(v) for v in values], pa.int32()).take(codes)
            else:
                column = pa.DictionaryArray.from_arrays(codes, pa.array(values, pa.string()))
            t = t.set_column(t.schema.get_field_index(name), name, column)
        if outside.any():
            fid = t.column("file_id").to_numpy()
            rejected.update(str(files[k].csv.path) for k in np.unique(fid[outside]).tolist())
        tables[i] = t
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    return table, rejected


def _valid(column: pa.ChunkedArray) -> np.ndarray:
    return pc.is_valid(column).to_numpy(zero_copy_only=False)


def _floats(column: pa.ChunkedArray) -> np.ndarray:
    """A numeric column as float64, NaN for NULL."""
    return pc.cast(column, pa.float64()).to_numpy(zero_copy_only=False)


def suspicious_rows(table: pa.Table, ctx: StudyContext) -> np.ndarray:
    """Rows of a typed read that the staging would quarantine or stop on (or that might
    be spelled otherwise than the fast path assumes): their files go line by line. (A
    few-valued column's other spellings are already caught by :func:`typed_read`, which
    codes them NULL and counts their files as rejected.)"""
    bad = np.zeros(table.num_rows, dtype=bool)
    for name in ("participant_id", "signal_color", "scenario", "intersection"):
        bad |= ~_valid(table.column(name))
    bad |= _untrimmed(table.column("signal_phase"))
    t, d, v = (_floats(table.column(n)) for n in ("time_s", "distance_to_stopbar_m",
                                                   "speed_mph"))
    bad |= ~np.isfinite(t) | ~np.isfinite(d) | ~np.isfinite(v)
    with np.errstate(invalid="ignore"):
        bad |= (t < 0) | (v < 0) | (v > ctx.max_speed_mph)
    for name in ("throttle", "acceleration_mps2", "recommended_speed_mph"):
        col = table.column(name)
        values = _floats(col)
        bad |= _valid(col) & ~np.isfinite(values)
        with np.errstate(invalid="ignore"):
            if name == "recommended_speed_mph":
                bad |= (values < 0) | (values > ctx.max_speed_mph)
            elif name == "acceleration_mps2":
                bad |= np.abs(values) > ctx.max_abs_accel_mps2
    return bad


def out_of_order_files(file_id: np.ndarray, participant: np.ndarray, scenario: np.ndarray,
                       time_s: np.ndarray) -> set[int]:
    """Files (ids) where a run's time does not strictly increase in line order (rows in
    line order per file), or whose runs are interleaved (checked line by line then)."""
    n = len(file_id)
    if n < 2:
        return set()
    same = ((file_id[1:] == file_id[:-1]) & (participant[1:] == participant[:-1])
            & (scenario[1:] == scenario[:-1]))
    bad = set(np.unique(file_id[1:][same & ~(time_s[1:] > time_s[:-1])]).tolist())
    starts = np.flatnonzero(np.r_[True, ~same])
    blocks = np.stack([file_id[starts], participant[starts], scenario[starts]], axis=1)
    _, first, counts = np.unique(blocks, axis=0, return_index=True, return_counts=True)
    bad |= set(blocks[first[counts > 1], 0].tolist())
    return bad


# ------------------------------------------------------------------- line-by-line path --

def _scenario_table(con, ctx: StudyContext) -> None:
    import pandas as pd

    con.execute("CREATE SCHEMA IF NOT EXISTS build")
    frame = pd.DataFrame(list(ctx.scenarios))
    con.register("study_scenario_df", frame)
    con.execute("CREATE OR REPLACE TABLE main.scenario AS SELECT * REPLACE "
                "(CAST(scenario AS INTEGER) AS scenario) FROM study_scenario_df")
    con.unregister("study_scenario_df")
    roster = pd.DataFrame({"participant_id": pd.Series(list(ctx.roster), dtype=object)})
    con.register("study_roster_df", roster)
    con.execute("CREATE OR REPLACE TABLE build.stg_pre_survey AS SELECT participant_id, "
                "CAST(NULL AS VARCHAR) AS problem FROM study_roster_df")
    con.unregister("study_roster_df")


def _first_problem(con, relation: str, column: str, kind: str) -> list[Problem]:
    row = con.execute(
        f"SELECT source_file, source_line, {column}, count(*) OVER () FROM {relation} "
        f"WHERE {column} IS NOT NULL ORDER BY source_file, source_line LIMIT 1").fetchone()
    return [Problem(kind, row[0], int(row[1]), row[2], int(row[3]))] if row else []


def stage_line_by_line(con, files: list[SimFile], ctx: StudyContext
                       ) -> tuple[pa.Table | None, pa.Table | None, list[Problem], dict]:
    """The staging SQL on ``files`` read line by line: (usable rows as
    :data:`STAGED_COLUMNS`, quarantined lines, problems, the staged runs per file (see
    :attr:`BatchResult.staged_runs`)); rows are None on a problem."""
    from pipeline import study

    # (the staging models' variables and catalogs: only this path runs SQL on the rows,
    # so a batch of well-formed files does not build them: 18 ms of a 64-file batch)
    set_variables(con, ctx.variables)
    _scenario_table(con, ctx)
    csvs = [f.csv for f in files]
    study.create_line_tables(con, csvs)
    study.create_raw_table(con, "raw_sim_log", csvs, [*study.SIM_REQUIRED, *study.SIM_OPTIONAL])
    con.execute("CREATE OR REPLACE TABLE build.fast_sim_log (source_file VARCHAR, "
                "source_line BIGINT, participant_id VARCHAR, scenario INTEGER, time_s DOUBLE, "
                "intersection INTEGER, distance_to_stopbar_m DOUBLE, speed_mph DOUBLE, "
                "signal_color VARCHAR, signal_phase VARCHAR, throttle DOUBLE, "
                "acceleration_mps2 DOUBLE, recommended_speed_mph DOUBLE, advice VARCHAR)")
    con.execute("CREATE OR REPLACE TABLE build.reject_lines AS SELECT source_file, "
                "source_line, raw_line FROM build.raw_lines WHERE false")
    run_model(con, parse_model(SQL_DIR / "study/staging/05_stg_sim_log.sql"))
    runs: dict[str, list] = {}
    for f, pid, scenario in con.execute(
            "SELECT DISTINCT source_file, participant_id, scenario FROM build.stg_sim_log "
            "WHERE participant_id IS NOT NULL AND scenario IS NOT NULL ORDER BY ALL"
            ).fetchall():
        runs.setdefault(f, []).append([pid, int(scenario)])
    problems = _first_problem(con, "build.stg_sim_log", "file_problem", "file")
    if problems:
        return None, None, problems, runs
    run_model(con, parse_model(SQL_DIR / "study/intermediate/01_int_sim_log_ordered.sql"))
    problems = _first_problem(con, "build.int_sim_log_ordered", "time_problem", "time")
    if problems:
        return None, None, problems, runs
    run_model(con, parse_model(SQL_DIR / "study/intermediate/02_sim_log_rejects.sql"))
    reject_rows = con.sql("SELECT * FROM main.sim_log_rejects").to_arrow_table()
    cols = ", ".join(STAGED_COLUMNS)
    usable = con.sql(f"""
        SELECT {cols} FROM build.stg_sim_log
        ANTI JOIN (SELECT source_file, source_line FROM build.int_sim_log_ordered
                   WHERE is_duplicate) USING (source_file, source_line)
        WHERE reject_reason IS NULL AND file_problem IS NULL
        ORDER BY source_file, source_line""").to_arrow_table()
    return usable, reject_rows, [], runs


# ------------------------------------------------------------------------ the batch --

def _fast_rows(table: pa.Table, files: list[SimFile], keep: np.ndarray, first_rn: np.ndarray
               ) -> pa.Table:
    """The typed rows of the fast files as :data:`STAGED_COLUMNS`."""
    fid = table.column("file_id").to_numpy()
    if keep.all():
        part = table
    else:
        sel = np.flatnonzero(keep[fid])
        part = table.take(pa.array(sel))
        fid = fid[sel]
    rn = part.column("rn").to_numpy()
    names = pa.array([f.csv.display for f in files])
    cols = {"source_file": pa.DictionaryArray.from_arrays(pa.array(fid, pa.int32()), names),
            "source_line": pa.array(rn - first_rn[fid] + 2, pa.int64())}
    for c in STAGED_COLUMNS[2:]:
        cols[c] = part.column(c)
    return pa.table(cols)


def _staged_schema() -> pa.Schema:
    types = {"source_file": TEXT, "source_line": pa.int64(), "participant_id": TEXT,
             "scenario": pa.int32(), "intersection": pa.int32(), "signal_color": TEXT,
             "signal_phase": pa.string(), "advice": TEXT}
    return pa.schema([(c, types.get(c, pa.float64())) for c in STAGED_COLUMNS])


def _codes(column: pa.ChunkedArray, values: tuple) -> np.ndarray:
    """Codes of a text column into ``values`` (-1 for NULL or another value)."""
    idx = pc.index_in(column, value_set=pa.array(list(values)))
    return pc.fill_null(idx, -1).to_numpy(zero_copy_only=False).astype(np.int64)


def clean_table(staged: pa.Table, ctx: StudyContext
                ) -> tuple[pa.Table | None, pa.Table | None, pa.Table | None, list[Problem]]:
    """(clean rows, passes, bins, problems) of usable staged rows (runs in time order per
    file); the problems are the runs logged slower than ``max_dt_s`` (see
    :func:`slow_log_problems`), and the tables are None then."""
    scen = {int(s["scenario"]): s for s in ctx.scenarios}
    p_codes, p_names = name_codes(staged.column("participant_id"))
    scenario = staged.column("scenario").to_numpy(zero_copy_only=False).astype(np.int64)
    # scenario numbers are any integers (negative, sparse): looked up by position among
    # the sorted numbers (every staged row's scenario is in the catalog)
    numbers = np.array(sorted(scen), dtype=np.int64)
    info_by = np.array([sc.INFORMATION.index(scen[k]["information"]) for k in numbers],
                       dtype=np.int64)
    grade_by = np.array([float(scen[k]["grade"]) for k in numbers])
    at = np.searchsorted(numbers, scenario) if len(numbers) else np.zeros(0, np.int64)
    information = info_by[at] if len(scenario) else np.zeros(0, np.int64)
    grade_at = grade_by[at] if len(scenario) else np.zeros(0)
    t = _floats(staged.column("time_s"))
    d = _floats(staged.column("distance_to_stopbar_m"))
    v = _floats(staged.column("speed_mph"))
    rec = _floats(staged.column("recommended_speed_mph"))
    advice = _codes(staged.column("advice"), sc.ADVICE)
    logged_accel = _floats(staged.column("acceleration_mps2"))
    s = sc.clean_samples(p_codes, scenario, t, d, v, logged_accel, rec, advice, information,
                         ctx.rules)
    rows = staged if s.order is None else staged.take(pa.array(s.order))
    problems = slow_log_problems(rows, s, ctx.rules.max_dt_s)
    if problems:  # the run stops: no table is built
        return None, None, None, problems

    def arranged(a: np.ndarray) -> np.ndarray:
        return a if s.order is None else a[s.order]

    p, scen_a, t, d, v, rec, logged_accel = (arranged(a) for a in (p_codes, scenario, t, d, v,
                                                                     rec, logged_accel))
    info_a, grade_a = arranged(information), arranged(grade_at)
    inter = rows.column("intersection").to_numpy(zero_copy_only=False).astype(np.int64)
    info_names = pa.DictionaryArray.from_arrays(pa.array(info_a, pa.int32()),
                                                pa.array(list(sc.INFORMATION)))

    def nullable(a: np.ndarray) -> pa.Array:
        return pa.array(a, mask=np.isnan(a))

    clean = pa.table({
        "participant_id": rows.column("participant_id"), "scenario": rows.column("scenario"),
        "information": info_names, "intersection": rows.column("intersection"),
        "time_s": rows.column("time_s"), "dt_s": pa.array(s.dt_s),
        "gap_weight_s": pa.array(s.weight_s, mask=~s.gap),
        "distance_to_stopbar_m": rows.column("distance_to_stopbar_m"),
        "in_zone": pa.array(s.in_zone), "speed_mph": rows.column("speed_mph"),
        "signal_color": rows.column("signal_color"), "signal_phase": rows.column("signal_phase"),
        "throttle": rows.column("throttle"), "acceleration_mps2": rows.column("acceleration_mps2"),
        "accel_derived_mps2": pa.array(s.accel_mps2, mask=~np.isnan(logged_accel)),
        "recommended_speed_mph": rows.column("recommended_speed_mph"),
        "advice": rows.column("advice"), "speed_before_mph": nullable(s.speed_before_mph),
        "eligible": pa.array(s.eligible),
        "follows": pa.array(s.follows, mask=~s.eligible),
        "source_file": rows.column("source_file"), "source_line": rows.column("source_line"),
    }).cast(pa.schema(list(CLEAN_COLUMNS)))
    # one dictionary per text column (the fast and line-by-line parts came with their own):
    # Arrow's group-by and the Parquet writer want them unified
    clean = clean.unify_dictionaries()
    check_clean(clean, s)
    zone = np.flatnonzero(s.in_zone)
    names = np.array(p_names, dtype=object)
    files = rows.column("source_file").take(pa.array(zone))
    gid, first = sc.group_index(p[zone], scen_a[zone], inter[zone])
    _, v_next = sc.neighbours(v, s.starts)
    _, a_next = sc.neighbours(s.accel_mps2, s.starts)
    stats = sc.pass_stats(gid, len(first), s.dt_s[zone], d[zone], v[zone], s.accel_mps2[zone],
                          grade_a[zone], s.eligible[zone], s.follows[zone], ctx.rules,
                          ctx.bus, weight_s=s.weight_s[zone], gap=s.gap[zone],
                          next_speed_mph=v_next[zone], next_accel=a_next[zone])
    passes = pa.table({"participant_id": pa.array(names[p[zone][first]].tolist(), pa.string()),
                       "scenario": pa.array(scen_a[zone][first], pa.int32()),
                       "intersection": pa.array(inter[zone][first], pa.int32()),
                       **{k: pa.array(val) for k, val in stats.items()},
                       "source_file": files.take(pa.array(first))})
    centre = sc.bin_centre_m(d[zone], ctx.rules.speed_profile_bin_m)
    bgid, bfirst = sc.group_index(p[zone], scen_a[zone], inter[zone], centre)
    bins = sc.bin_stats(bgid, len(bfirst), s.weight_s[zone], v[zone], rec[zone])
    bins_t = pa.table({"participant_id": pa.array(names[p[zone][bfirst]].tolist(), pa.string()),
                       "scenario": pa.array(scen_a[zone][bfirst], pa.int32()),
                       "intersection": pa.array(inter[zone][bfirst], pa.int32()),
                       "distance_bin_m": pa.array(centre[bfirst]),
                       "speed_mph": pa.array(bins["speed_mph"]),
                       "recommended_speed_mph": nullable(bins["recommended_speed_mph"]),
                       "source_file": files.take(pa.array(bfirst))})
    return clean, passes, bins_t, problems


def slow_log_problems(rows: pa.Table, s: sc.Samples, max_dt_s: float) -> list[Problem]:
    """The runs whose median step exceeds ``max_dt_s``, as one problem (the first such run's
    first row; ``count`` = how many runs): most intervals of theirs would count as logging
    gaps, which changes follow percentages without a word (a step equal to ``max_dt_s`` is
    no gap: a gap is longer). ``rows``: the staged rows in run order (``s``'s)."""
    slow = np.flatnonzero(np.isfinite(s.median_step_s) & (s.median_step_s > max_dt_s))
    if not len(slow):
        return []
    first = int(s.starts[slow[0]])
    row = rows.slice(first, 1).to_pylist()[0]
    return [Problem("step", row["source_file"], int(row["source_line"]),
                    f"participant '{row['participant_id']}' scenario {row['scenario']} is "
                    f"logged every {s.median_step_s[slow[0]]:.3g} s (median step), slower "
                    f"than max_dt_s = {max_dt_s:g} s: most intervals would count as logging "
                    "gaps; set max_dt_s above the log's step", len(slow))]


def check_clean(clean: pa.Table, s: sc.Samples) -> None:
    """The invariants of ``sim_log_clean`` (the checks its SQL model declared).

    Raises
    ------
    PipelineError
        A row breaks one (an internal error: staging guarantees them).
    """
    problems = []
    if not (np.all(s.dt_s >= 0) and np.all(np.isfinite(s.dt_s))):
        problems.append("dt_s >= 0")
    if not np.all(np.isfinite(s.accel_mps2)):
        problems.append("accel_mps2 not null")
    if clean.column("speed_mph").null_count or pc.min(clean.column("speed_mph")).as_py() < 0:
        problems.append("speed_mph >= 0")
    if problems:
        raise PipelineError(f"sim_log_clean: check {', '.join(problems)} failed (internal error)")


def file_key(content_sha256: str, display: str, digest: str) -> str:
    """Store key of a simulator file: its content, name and the cleaning's code and
    parameters (``digest``)."""
    return hashlib.sha256(f"{content_sha256}|{display}|{digest}".encode()).hexdigest()[:40]


def batch_name(keys: list[str]) -> str:
    return hashlib.sha256("|".join(keys).encode()).hexdigest()[:24]


def _write_parquet(table: pa.Table, path: Path) -> None:
    # dictionaries for the few-valued text columns only (signal_phase and the numbers
    # would make them large and the write slow)
    write_batch_file(table, path, ["participant_id", "information", "signal_color", "advice",
                                   "source_file", "reason"],
                     ["participant_id", "scenario", "source_file", "source_line"])


def clean_batch(con, files: list[SimFile], ctx: StudyContext, store_dir: Path) -> BatchResult:
    """Read, stage and clean one batch of simulator files into the store.

    Returns the files' entries (also written to the store), or the problems that stop
    the run (nothing is stored then).
    """
    import time

    t0 = time.perf_counter()
    seconds = {}
    table, rejected = typed_read(con, files, ctx)
    seconds["read"] = time.perf_counter() - t0
    fid = table.column("file_id").to_numpy().astype(np.int64)
    rn = table.column("rn").to_numpy().astype(np.int64)
    n_files = len(files)
    count = np.bincount(fid, minlength=n_files)
    first_rn = np.full(n_files, np.iinfo(np.int64).max)
    np.minimum.at(first_rn, fid, rn)
    last_rn = np.full(n_files, -1)
    np.maximum.at(last_rn, fid, rn)
    bad = np.bincount(fid, weights=suspicious_rows(table, ctx), minlength=n_files) > 0
    p_codes, p_names = name_codes(table.column("participant_id").fill_null(""))
    scen = pc.fill_null(table.column("scenario"), -1).to_numpy(zero_copy_only=False)
    late = out_of_order_files(fid, p_codes, scen, _floats(table.column("time_s")))
    fast = np.array([count[k] == f.data_lines and count[k] > 0
                     and last_rn[k] - first_rn[k] + 1 == count[k] and not bad[k]
                     and not f.has_blank_line and k not in late
                     and str(f.csv.path) not in rejected for k, f in enumerate(files)])
    staged_runs = fast_runs(fid, p_codes, p_names, scen.astype(np.int64), files, fast)
    parts = [_fast_rows(table, files, fast, first_rn)] if fast.any() else []
    del table
    rejects = REJECT_SCHEMA.empty_table()
    slow = [f for k, f in enumerate(files) if not fast[k]]
    if slow:
        usable, rejects, problems, slow_runs = stage_line_by_line(con, slow, ctx)
        staged_runs.update(slow_runs)
        if problems:
            return BatchResult(problems=problems, staged_runs=staged_runs)
        parts.append(usable)
        rejects = rejects.cast(REJECT_SCHEMA)
    staged = pa.concat_tables([t.select(list(STAGED_COLUMNS)).cast(_staged_schema())
                               for t in parts]) if parts else _staged_schema().empty_table()
    seconds["stage"] = time.perf_counter() - t0 - seconds["read"]
    clean, passes, bins, problems = clean_table(staged, ctx)
    if problems:
        return BatchResult(problems=problems, staged_runs=staged_runs)
    seconds["clean"] = time.perf_counter() - t0 - seconds["read"] - seconds["stage"]
    name = batch_name([f.key for f in files])
    store_dir.mkdir(parents=True, exist_ok=True)
    for kind, t in zip(KINDS, (clean, rejects, passes, bins), strict=True):
        _write_parquet(t, store_dir / f"{kind}-{name}.parquet")
    entries = file_entries(files, clean, rejects, name, staged_runs)
    write_entries(store_dir, name, entries)
    seconds["write"] = (time.perf_counter() - t0 - seconds["read"] - seconds["stage"]
                        - seconds["clean"])
    return BatchResult(entries=entries, seconds=seconds, staged_runs=staged_runs)


def fast_runs(fid: np.ndarray, participant: np.ndarray, names: list, scenario: np.ndarray,
              files: list[SimFile], fast: np.ndarray) -> dict[str, list]:
    """The [participant_id, scenario] pairs of the typed rows of the fast files
    (``participant``: codes into ``names``)."""
    keep = fast[fid]
    if not keep.any():
        return {}
    f, pa_, sc_ = fid[keep], participant[keep], scenario[keep]
    # one row per block of equal (file, participant, scenario), then distinct blocks
    edge = np.r_[True, (f[1:] != f[:-1]) | (pa_[1:] != pa_[:-1]) | (sc_[1:] != sc_[:-1])]
    triples = np.unique(np.stack([f[edge], pa_[edge], sc_[edge]], axis=1), axis=0)
    out: dict[str, list] = {}
    for f, pid, scen in triples.tolist():
        out.setdefault(files[f].csv.display, []).append([names[pid], int(scen)])
    return {k: sorted(v) for k, v in out.items()}


def file_entries(files: list[SimFile], clean: pa.Table, rejects: pa.Table, batch: str,
                 staged_runs: dict[str, list]) -> list[dict]:
    """Per file: rows (raw = clean + rejected is checked), runs and batch.

    Raises
    ------
    PipelineError
        A file's rows do not add up (internal error).
    """
    clean_n = _counts(clean.column("source_file"))
    reject_n = _counts(rejects.column("source_file"))
    runs: dict[str, list] = {}
    if clean.num_rows:
        grouped = clean.group_by(["source_file", "participant_id", "scenario"],
                                 use_threads=False).aggregate([("time_s", "count")])
        for f, p, s, n in zip(*(grouped.column(c).to_pylist() for c in (
                "source_file", "participant_id", "scenario", "time_s_count")), strict=True):
            runs.setdefault(f, []).append([p, int(s), int(n)])
    out = []
    for f in files:
        name = f.csv.display
        entry = {"key": f.key, "source_file": name, "raw_rows": int(f.data_lines),
                 "clean_rows": clean_n.get(name, 0), "rejected_rows": reject_n.get(name, 0),
                 "runs": sorted(runs.get(name, [])), "batch": batch,
                 "batch_files": len(files), "staged_runs": staged_runs.get(name, [])}
        if entry["raw_rows"] != entry["clean_rows"] + entry["rejected_rows"]:
            raise PipelineError(f"{name}: {entry['raw_rows']} raw rows but {entry['clean_rows']}"
                                f" clean + {entry['rejected_rows']} rejected (rows lost: "
                                "internal error)")
        out.append(entry)
    return out


def _counts(column: pa.ChunkedArray) -> dict[str, int]:
    if len(column) == 0:
        return {}
    vc = pc.value_counts(column)
    return {v.as_py(): c.as_py() for v, c in zip(vc.field("values"), vc.field("counts"),
                                                 strict=True)}


# ---------------------------------------------------------------------------- the store --

def write_entries(store_dir: Path, batch: str, entries: list[dict]) -> None:
    """Store a batch's file entries (one JSON file, written to a temporary name, then
    renamed: written last, after the batch's Parquet files)."""
    tmp = store_dir / f".entries-{batch}.json.tmp"
    tmp.write_text(json.dumps(entries, sort_keys=True))
    tmp.replace(store_dir / f"entries-{batch}.json")


def load_entries(store_dir: Path) -> dict[str, dict]:
    """Every readable file entry whose batch files exist, by file key."""
    out = {}
    if not store_dir.is_dir():
        return out
    for path in sorted(store_dir.glob("entries-*.json")):
        batch = path.stem.split("-", 1)[1]
        if not all((store_dir / f"{k}-{batch}.parquet").exists() for k in KINDS):
            continue
        try:
            entries = json.loads(path.read_text())
            for entry in entries:
                _ = (entry["key"], entry["source_file"], entry["runs"], entry["raw_rows"],
                     entry["batch_files"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out.update({e["key"]: e for e in entries if e.get("batch") == batch})
    return out


def prune(store_dir: Path, keep_batches: set[str]) -> int:
    """Delete the batches not in ``keep_batches`` (this build's and those
    :func:`pipeline.clean_store.keep_previous_build` keeps for other readers); return how
    many."""
    if not store_dir.is_dir():
        return 0
    dead = set()
    for kind, suffix in [(k, "parquet") for k in KINDS] + [("entries", "json")]:
        for path in store_dir.glob(f"{kind}-*.{suffix}"):
            batch = path.stem.split("-", 1)[1]
            if batch not in keep_batches:  # also a crashed build's batch without its entries
                path.unlink(missing_ok=True)
                dead.add(batch)
    return len(dead)


def last_build_present(store_dir: Path, db_path: Path) -> bool:
    """Whether every batch file the last build of ``db_path`` reads (its view
    ``sim_log_clean``) is still in the store."""
    from pipeline import clean_store

    return clean_store.last_build_present(
        store_dir, db_path, lambda batch: [f"{k}-{batch}.parquet" for k in KINDS])


def batches(files: list[SimFile], workers: int) -> list[list[SimFile]]:
    """Consecutive files in batches of at most ``BATCH_MAX_FILES``, at least two per
    worker when there are enough files (so the workers share the work)."""
    if not files:
        return []
    n_batches = max(-(-len(files) // BATCH_MAX_FILES), min(len(files), 2 * workers)
                    if workers > 1 else 1)
    size = -(-len(files) // n_batches)
    return [files[i:i + size] for i in range(0, len(files), size)]


def clean_batch_in_worker(args: tuple) -> BatchResult:
    """:func:`clean_batch` on the worker's connection."""
    from pipeline.calibration import worker_connection

    return clean_batch(worker_connection(), *args)


def stored_sql(store_dir: Path, entries: list[dict], kind: str) -> str:
    """SELECT of the live rows of one kind: batch files whose every file is live are read
    whole, the others filtered on their live files."""
    from pipeline.warehouse import path_literal, quote_literal

    live: dict[str, set[str]] = {}
    size: dict[str, int] = {}
    for e in entries:
        live.setdefault(e["batch"], set()).add(e["source_file"])
        size[e["batch"]] = e["batch_files"]
    whole, parts = [], []
    for batch, names in sorted(live.items()):
        path = (store_dir / f"{kind}-{batch}.parquet").resolve()
        if len(names) == size[batch]:  # every file of the batch is live
            whole.append(path)
        else:
            wanted = ", ".join(quote_literal(n) for n in sorted(names))
            parts.append(f"SELECT * FROM read_parquet({path_literal(path)}) "
                         f"WHERE source_file IN ({wanted})")
    if whole:
        listing = "[" + ", ".join(path_literal(p) for p in whole) + "]"
        parts.insert(0, f"SELECT * FROM read_parquet({listing})")
    return "\n    UNION ALL\n    ".join(parts)
