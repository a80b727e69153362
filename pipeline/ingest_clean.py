"""Ingest and clean raw bus files through the store, parsing and cleaning only what is new.

For each batch of components to (re)build: the files are staged by DuckDB (the fast typed
path, else line by line: :mod:`pipeline.ingest`), typed and converted by
``sql/staging/03_stg_bus_log.sql``, cleaned per component by :mod:`pipeline.clean`, and
written to the store (:mod:`pipeline.clean_store`) as one clean and one rejects Parquet file
per batch plus one entry per component.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import clean, ingest
from pipeline import clean_store as store
from pipeline.config import SQL_DIR
from pipeline.warehouse import PipelineError, parse_model, run_model

STAGED_VALUES = ("speed_kmh", "fuel_rate_lps", "altitude_m", "latitude", "longitude",
                 "road_grade", "acceleration_mps2")
NAME = pa.dictionary(pa.int32(), pa.string())
CLEAN_SCHEMA = pa.schema([
    ("component", NAME), ("bus_id", NAME), ("trip_id", NAME),
    ("segment", pa.int32()), ("t_s", pa.float64()), ("speed_kmh", pa.float64()),
    ("accel_mps2", pa.float64()), ("grade", pa.float64()), ("distance_m", pa.float64()),
    ("fuel_rate_lps", pa.float64()), ("power_kw", pa.float64()), ("opmode", pa.int16()),
    ("source_file", NAME), ("source_line", pa.int64()),
])
"""Columns of the store's clean batch files (what the view ``bus_log_clean`` reads)."""
BATCH_MAX_FILES = 64
BATCH_MIN_FILES = 8
PARALLEL_MIN_BYTES = 64 << 20
"""Below this much raw data one process cleans faster than starting workers."""
BATCH_MAX_BYTES = 96 << 20


@dataclass(frozen=True)
class CleanSettings:
    """The calibration parameters the cleaning uses (see :func:`clean.clean_component`)."""

    gap_s: float
    gps_jump_m: float
    altitude_median_window: int
    grade_window_m: float
    grade_min_span_m: float
    max_abs_grade: float
    max_lag_s: int


def batches(components: list[list[tuple]], sizes: dict[str, int], workers: int = 1
            ) -> list[list[list[tuple]]]:
    """Group components into batches of at most BATCH_MAX_FILES files / BATCH_MAX_BYTES,
    and small enough that ``workers`` processes get about four batches each."""
    n_files = sum(len(c) for c in components)
    max_files = max(BATCH_MIN_FILES, min(BATCH_MAX_FILES, -(-n_files // (4 * workers))))
    out, current, files, size = [], [], 0, 0
    for comp in components:
        comp_size = sum(sizes[str(bf.path)] for bf, _ in comp)
        if current and (files + len(comp) > max_files or size + comp_size > BATCH_MAX_BYTES):
            out.append(current)
            current, files, size = [], 0, 0
        current.append(comp)
        files += len(comp)
        size += comp_size
    if current:
        out.append(current)
    return out


def stage_files(con, files: list[tuple], stats: dict[str, ingest.LineStats]
                ) -> list[pa.Table]:
    """The staged rows (``stg_bus_file`` columns, with ``file_index`` = position in
    ``files`` instead of the names) of raw files: fast path where it holds, line by line
    for the rest. One table per scan."""
    index_of = {key: i for i, (_, key) in enumerate(files)}
    plans: dict[tuple, list[tuple]] = {}
    slow: list[tuple] = []
    for bf, key in files:
        plan = ingest.fast_plan(bf, con)
        if plan is None:
            slow.append((bf, key))
        else:
            plans.setdefault(plan, []).append((bf, key))
    tables = []
    for plan, group in plans.items():
        table, fallback = ingest.fast_group(con, group, plan, stats, index_of)
        if table is not None and table.num_rows:
            tables.append(table)
        slow.extend(fallback)
    if slow:
        stage = parse_model(SQL_DIR / "staging/02_stg_bus_file.sql")
        con.execute(f"CREATE OR REPLACE VIEW build.raw_bus_file AS\n"
                    f"{ingest.batch_select(con, slow)}")
        run_model(con, stage)
        keys = ", ".join(f"({ingest.quote_literal(k)}, {index_of[k]})" for _, k in slow)
        tables.append(con.sql(
            "SELECT CAST(m.file_index AS INTEGER) AS file_index, s.* EXCLUDE (cache_key, "
            f"source_file) FROM build.stg_bus_file AS s JOIN (VALUES {keys}) AS m(cache_key, "
            "file_index) USING (cache_key)").to_arrow_table())
        con.execute("DROP TABLE build.stg_bus_file")
        con.execute("DROP VIEW build.raw_bus_file")
        for (table,) in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = "
                                    "'build' AND table_name LIKE 'raw_lines_%'").fetchall():
            con.execute(f"DROP TABLE build.{table}")
    return tables


def typed_rows(con, staged: list[pa.Table], files: list[tuple]) -> pa.Table:
    """Units converted and row-level reasons added (``sql/staging/03_stg_bus_log.sql``,
    streamed straight to Arrow: the batch is never stored as a DuckDB table).

    Raises
    ------
    ingest.InputError
        A row names a bus that is not in the vehicle catalog.
    PipelineError
        A usable row lacks a required value (the model's declared check).
    """
    model = parse_model(SQL_DIR / "staging/03_stg_bus_log.sql")
    names = [f"staged_part_{i}" for i in range(len(staged))]
    for name, table in zip(names, staged, strict=True):
        con.register(name, table)
    try:
        con.execute("CREATE OR REPLACE VIEW build.bus_file_cache AS "
                    + " UNION ALL BY NAME ".join(f"SELECT * FROM {n}" for n in names))
        typed = con.sql(model.body).to_arrow_table()
    finally:
        con.execute("DROP VIEW IF EXISTS build.bus_file_cache")
        for name in names:
            con.unregister(name)
    unknown = pc.and_(pc.is_valid(typed.column("bus_id")), pc.invert(typed.column("in_catalog")))
    if pc.any(unknown).as_py():
        bad = typed.filter(unknown)
        where = sorted((files[i][0].display, line, bus) for i, line, bus in zip(
            bad.column("file_index").to_pylist(), bad.column("source_line").to_pylist(),
            bad.column("bus_id").to_pylist(), strict=True))[0]
        raise ingest.InputError(f"{where[0]}: bus_id '{where[2]}' (line {where[1]}) is not in "
                                "vehicles.csv")
    usable = pc.is_null(typed.column("reject_reason"))
    required = pc.and_(pc.and_(pc.is_valid(typed.column("bus_id")),
                               pc.is_valid(typed.column("t_s"))),
                       pc.and_(pc.is_valid(typed.column("speed_kmh")),
                               pc.is_valid(typed.column("fuel_rate_lps"))))
    if pc.any(pc.and_(usable, pc.invert(required))).as_py():
        raise PipelineError(f"check failed on {model.relation} ({model.path.name}): a usable "
                            "row lacks bus_id, t_s, speed or fuel rate (internal error)")
    return typed


def _dict_array(codes: np.ndarray, names: list) -> pa.DictionaryArray:
    """A dictionary-encoded string column (cheap to build, small in Parquet)."""
    return pa.DictionaryArray.from_arrays(pa.array(codes.astype(np.int32)),
                                          pa.array(names, pa.string()))


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(float)


def vehicle_arrays(con, bus_ids: list) -> dict[str, np.ndarray]:
    """Catalog columns as arrays indexed like ``bus_ids`` (NaN for a bus not in it)."""
    rows = {r[0]: r[1:] for r in con.execute(
        f"SELECT bus_id, {', '.join(clean.VEHICLE_FIELDS)} FROM main.vehicle").fetchall()}
    out = {}
    for j, name in enumerate(clean.VEHICLE_FIELDS):
        out[name] = np.array([float(rows[b][j]) if b in rows else np.nan for b in bus_ids])
    return out


def catalog_digests(con) -> dict[str, str]:
    """bus_id -> digest of what the cleaning uses of its catalog row."""
    import hashlib

    cols = ", ".join(clean.VEHICLE_FIELDS + ("fuel_density_kg_per_l",))
    return {r[0]: hashlib.sha256(repr(r[1:]).encode()).hexdigest()[:16]
            for r in con.execute(f"SELECT bus_id, {cols} FROM main.vehicle").fetchall()}


@dataclass(frozen=True)
class BatchOutcome:
    """What cleaning one batch gives back."""

    entries: list[store.ComponentEntry]
    seconds: dict[str, float]
    """Where the batch's time went, s: ``read`` (the typed scan and the line-by-line
    fallback, :func:`stage_files`), ``stage`` (units and row-level reasons,
    :func:`typed_rows`), ``clean`` (the per-component kernel and the arrays around it),
    ``write`` (the rejects table's query, the batch's Parquet files and entries)."""


def clean_batch(con, batch: list[list[tuple]], stats: dict[str, ingest.LineStats],
                settings: CleanSettings, cache_dir: Path, catalog: dict[str, str]
                ) -> BatchOutcome:
    """Stage, clean and store one batch of components; return their entries."""
    started = time.perf_counter()
    files = [f for comp in batch for f in comp]
    staged = stage_files(con, files, stats)
    read = time.perf_counter()
    typed = typed_rows(con, staged, files)
    del staged
    typed_at = time.perf_counter()
    file_code = typed.column("file_index").to_numpy().astype(np.int64)
    file_keys = [key for _, key in files]
    bus_code, bus_ids = store.name_codes(typed.column("bus_id").fill_null(""))
    trip_code, trip_ids = store.name_codes(typed.column("trip_id").fill_null(""))
    usable = typed.column("reject_reason").is_null().to_numpy(zero_copy_only=False)
    lines = typed.column("source_line").to_numpy(zero_copy_only=False).astype(np.int64)
    t_s = _floats(typed, "t_s")
    values = {name: _floats(typed, name) for name in STAGED_VALUES}
    vehicles = vehicle_arrays(con, bus_ids)
    key_index = {k: i for i, k in enumerate(file_keys)}
    by_file_order = np.argsort(file_code, kind="stable")
    by_file_bounds = np.searchsorted(file_code[by_file_order], np.arange(len(file_keys) + 1))
    n_trip_ids = len(trip_ids) + 1
    bus_names = np.array(bus_ids, dtype=object)
    trip_names = np.array(trip_ids, dtype=object)

    clean_parts, reject_parts, entries = [], [], []
    for comp in batch:
        ckey = store.component_key([key for _, key in comp])
        by_display = sorted(comp, key=lambda f: f[0].display)
        # batch file code -> position in the component's name-sorted file list
        local = np.full(len(file_keys), -1, dtype=np.int64)
        for i, (_, key) in enumerate(by_display):
            if key in key_index:
                local[key_index[key]] = i
        idx_all = np.concatenate([by_file_order[by_file_bounds[key_index[key]]:
                                                by_file_bounds[key_index[key] + 1]]
                                  for _, key in comp])
        idx_all.sort()
        file_all = local[file_code[idx_all]]
        ok_all = usable[idx_all]
        idx = idx_all[ok_all]
        pairs, trip_local = clean.dense_codes(bus_code[idx] * n_trip_ids + trip_code[idx])
        rows = clean.StagedRows(file=file_all[ok_all], line=lines[idx], bus=bus_code[idx],
                                trip=trip_local.astype(np.int64).ravel(), t_s=t_s[idx],
                                **{name: values[name][idx] for name in STAGED_VALUES})
        result = clean.clean_component(rows, vehicles, **vars(settings))
        c = result.rows
        displays = [bf.display for bf, _ in by_display]
        trip_code_clean = pairs[c.trip] % n_trip_ids
        clean_parts.append(pa.table({
            "component": _dict_array(np.zeros(len(c), np.int32), [ckey]),
            "bus_id": _dict_array(c.bus, bus_ids),
            "trip_id": _dict_array(trip_code_clean, trip_ids),
            "segment": pa.array(result.segment, pa.int32()),
            "t_s": c.t_s, "speed_kmh": c.speed_kmh, "accel_mps2": result.accel_mps2,
            "grade": result.grade, "distance_m": result.distance_m,
            "fuel_rate_lps": c.fuel_rate_lps, "power_kw": result.power_kw,
            "opmode": pa.array(result.opmode, pa.int16()),
            "source_file": _dict_array(c.file, displays),
            "source_line": c.line}, schema=CLEAN_SCHEMA))
        staged_rejects = idx_all[~ok_all]
        reject_parts.append((ckey, np.concatenate([staged_rejects, idx[result.rejected]]),
                             [None] * len(staged_rejects) + result.reasons))
        rejected_local = np.concatenate([file_all[~ok_all], rows.file[result.rejected]])
        raw_per_file = np.bincount(file_all, minlength=len(by_display))
        file_rows = []
        for i, (bf, key) in enumerate(by_display):
            mine = (pairs[np.flatnonzero(np.bincount(trip_local[rows.file == i],
                                                     minlength=len(pairs)))]
                    if len(idx) else pairs[:0])
            trips = sorted((bus_ids[p // n_trip_ids], trip_ids[p % n_trip_ids]) for p in mine)
            file_rows.append({"key": key, "source_file": bf.display,
                              "raw_rows": int(raw_per_file[i]),
                              "clean_rows": int(np.sum(c.file == i)),
                              "rejected_rows": int(np.sum(rejected_local == i)),
                              "trip_keys": [list(t) for t in trips]})
        starts = np.flatnonzero(clean.run_starts(c.bus, c.trip))
        ends = np.append(starts[1:], len(c)).astype(np.int64)[:len(starts)]
        trips = tuple((str(bus_names[c.bus[s]]), str(trip_names[trip_code_clean[s]]), int(e - s),
                       float(c.t_s[s]), float(c.t_s[e - 1])) for s, e in zip(starts, ends,
                                                                           strict=True))
        lag: dict[str, dict[str, np.ndarray]] = {}
        for code, table in sorted(result.lag_moments.items()):
            pair = int(pairs[code])
            lag.setdefault(str(bus_names[pair // n_trip_ids]), {})[
                str(trip_names[pair % n_trip_ids])] = table
        buses = sorted({bus_ids[b] for b in np.flatnonzero(np.bincount(
            bus_code[idx_all], minlength=len(bus_ids)))} - {""})
        entries.append(store.ComponentEntry(key=ckey, files=tuple(file_rows), clean_batch="",
                                            rejects_batch="", trips=trips, lag_moments=lag,
                                            catalog={b: catalog.get(b) for b in buses}))
    # the name covers the catalog rows the batch was cleaned with too (a file's key does
    # not): warehouses sharing the store with other catalogs never overwrite each other
    names = [e.key for e in entries] + [f"{b}={d}" for e in entries
                                        for b, d in sorted(e.catalog.items())]
    clean_name = store.batch_name("clean", names)
    rejects_name = store.batch_name("rejects", names)
    cleaned = time.perf_counter()
    _write_parquet(pa.concat_tables(clean_parts), cache_dir / clean_name)
    _write_parquet(_rejects_table(con, typed, reject_parts, [bf.display for bf, _ in files]),
                   cache_dir / rejects_name)
    out = []
    for e in entries:
        entry = store.ComponentEntry(key=e.key, files=e.files, clean_batch=clean_name,
                                     rejects_batch=rejects_name, trips=e.trips,
                                     lag_moments=e.lag_moments, catalog=e.catalog)
        store.write_entry(cache_dir, entry)
        out.append(entry)
    done = time.perf_counter()
    return BatchOutcome(entries=out, seconds={"read": read - started, "stage": typed_at - read,
                                              "clean": cleaned - typed_at,
                                              "write": done - cleaned})


def _rejects_table(con, typed: pa.Table, parts: list[tuple], displays: list[str]
                   ) -> pa.Table:
    """Quarantined rows with their reasons and raw (or parsed) values.

    ``parts``: (component key, batch row indices, kernel reason or None per row);
    ``displays``: the name of each ``file_index``.
    """
    comp = [k for k, rows, _ in parts for _ in range(len(rows))]
    rows = np.concatenate([r for _, r, _ in parts]).astype(np.int64)
    reasons = [x for _, _, part in parts for x in part]
    picked = typed.take(pa.array(rows, pa.int64()))
    picked = picked.append_column("component", pa.array(comp, pa.string()))
    picked = picked.append_column("kernel_reason", pa.array(reasons, pa.string()))
    picked = picked.append_column("source_file", pa.array(
        [displays[i] for i in picked.column("file_index").to_pylist()], pa.string()))
    con.register("reject_batch", picked)
    try:
        return con.sql("""
            SELECT component, source_file, source_line,
                   coalesce(reject_reason, kernel_reason) AS reason,
                   coalesce(raw_values, parsed_values(bus_id, trip_id, t_s, speed_kmh,
                            fuel_rate_lps, latitude, longitude, altitude_m)) AS raw_values
            FROM reject_batch ORDER BY source_file, source_line""").to_arrow_table()
    finally:
        con.unregister("reject_batch")


def _write_parquet(table: pa.Table, path: Path) -> None:
    # about 25 B per clean row: the 10M-row bench fleet's store is 250 MB against 790 MB
    # of raw CSV, and the passes that read it again read only the columns they need
    names = [f.name for f in table.schema if pa.types.is_dictionary(f.type)
             or pa.types.is_string(f.type)]
    store.write_batch_file(table, path, names, ["component", "bus_id", "trip_id", "t_s",
                                                "source_file", "source_line"])


def check_counts(entries: list[store.ComponentEntry]) -> None:
    """Every raw row of every file is clean or rejected.

    Raises
    ------
    PipelineError
        The counts of a file do not add up (internal error).
    """
    for e in entries:
        for f in e.files:
            if f["raw_rows"] != f["clean_rows"] + f["rejected_rows"]:
                raise PipelineError(
                    f"{f['source_file']}: {f['raw_rows']} raw rows but {f['clean_rows']} clean "
                    f"+ {f['rejected_rows']} rejected (rows lost: internal error)")



def file_key(content_sha256: str, display: str, digest: str) -> str:
    """Store key of a raw file: its content, its name (lineage) and the code + parameters
    ``digest`` that decide how it is cleaned (the catalog rows of its buses are checked
    per entry, so adding a bus to the catalog re-cleans nothing)."""
    import hashlib

    return hashlib.sha256(f"{content_sha256}|{display}|{digest}".encode()).hexdigest()[:40]


@dataclass(frozen=True)
class IngestOutcome:
    """The live components and how many files had to be parsed."""

    entries: list[store.ComponentEntry]
    files_parsed: int
    files_from_cache: int
    seconds: dict[str, float] = field(default_factory=dict)
    """The batches' :attr:`BatchOutcome.seconds`, summed over the batches (when they ran
    in the worker pool, their total over the stage's wall time is how many cores the
    cleaning kept busy; a single batch runs on the job's own multi-threaded connection)."""


def ingest_and_clean(con, files: list[tuple[Path, str, str]],
                     stats: dict[str, ingest.LineStats], cache_dir: Path,
                     settings: CleanSettings, progress=None, pool=None, workers: int = 1
                     ) -> IngestOutcome:
    """Bring the store up to date with the raw files and return the live components.

    Parameters
    ----------
    files : (path, display name, file key) of every raw bus file.
    stats : line statistics of the CSV files (by str(path)).
    cache_dir : the store.
    progress : optional :class:`pipeline.progress.Progress` (advanced per file).
    pool : optional process pool whose workers have a connection
        (``pipeline.calibration.start_worker``): batches are then cleaned in parallel;
        without one, or for a single batch, they are cleaned here on ``con``.
    workers : the pool's number of processes (sizes the batches).

    Raises
    ------
    ingest.InputError
        A new file cannot be used (unreadable, missing columns, unknown bus, ...).
    """
    cache_dir.mkdir(parents=True, exist_ok=True)
    catalog = catalog_digests(con)
    entries = store.load_entries(cache_dir, catalog, settings.max_lag_s + 1)
    known: dict[str, list] = {}
    for e in entries.values():
        for f in e.files:
            known.setdefault(f["key"], f["trip_keys"])
    by_key = {key: (path, display) for path, display, key in files}
    sizes = {str(path): path.stat().st_size for path, _, _ in files}
    mapped: dict[str, ingest.BusFile] = {}

    def bus_file(key: str) -> ingest.BusFile:
        if key not in mapped:
            path, display = by_key[key]
            mapped[key] = ingest.map_bus_file(con, path, display)
        return mapped[key]

    parsed: set[str] = set()
    spent: dict[str, float] = {}

    def run(components: list[list[str]]) -> list[store.ComponentEntry]:
        out = []
        comps = [[(bus_file(k), k) for k in comp] for comp in components]
        jobs = batches(comps, sizes, workers if pool is not None else 1)
        if pool is not None and len(jobs) > 1:
            args = [(batch, {str(bf.path): stats[str(bf.path)] for c in batch for bf, _ in c
                             if str(bf.path) in stats}, settings, cache_dir, catalog)
                    for batch in jobs]
            results = pool.map(_clean_batch_in_worker, args)
        else:
            results = (clean_batch(con, batch, stats, settings, cache_dir, catalog)
                       for batch in jobs)
        for batch, made in zip(jobs, results, strict=True):
            for k, v in made.seconds.items():
                spent[k] = spent.get(k, 0.0) + v
            for comp in batch:
                for bf, key in comp:
                    parsed.add(key)
                    if progress:
                        progress.advance(stats[str(bf.path)].data_lines
                                         if str(bf.path) in stats else 0)
            out.extend(made.entries)
        return out

    unknown = [key for _, _, key in files if key not in known]
    for e in run([[k] for k in unknown]):
        entries[e.key] = e
        for f in e.files:
            known[f["key"]] = f["trip_keys"]
    live, todo = [], []
    for comp in store.components_of({key: known[key] for _, _, key in files}):
        ckey = store.component_key(comp)
        if ckey in entries:
            live.append(entries[ckey])
        else:
            todo.append(comp)
    live.extend(run(todo))
    if progress:
        for _ in range(len(files) - len(parsed)):
            progress.advance(0)
    live.sort(key=lambda e: e.key)
    return IngestOutcome(entries=live, files_parsed=len(parsed),
                         files_from_cache=len(files) - len(parsed), seconds=spent)


def _clean_batch_in_worker(args: tuple) -> BatchOutcome:
    """:func:`clean_batch` in a worker process, on the worker's own connection."""
    from pipeline.calibration import worker_connection

    return clean_batch(worker_connection(), *args)
