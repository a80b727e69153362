"""Ingest: find raw files, map their columns onto the raw contract, expose them to SQL.

Two ways in. The fast typed path (end of this module) reads well-formed files many at a
time with explicit column types. The line-by-line path turns every raw file into rows of
the same VARCHAR columns (``build.raw_bus_file``), with lineage (``source_file``,
``source_line``), its key and the unit each value was logged in, typed by
``sql/staging/02_stg_bus_file.sql`` — nothing here trusts a sniffed type.

CSV files are read line by line (every line numbered as in the file; the header is line
1) and split on the delimiter, so a garbled line is kept and quarantined with its line
number instead of vanishing. Fields may be wrapped in double quotes, as RFC 4180 has it
(a quoted field may hold commas, and "" stands for one quote; a quote inside plain text is
text, as in DuckDB's reader); a line with a quoted field that does not close is
quarantined. Parquet rows are numbered from 1 in file order.
"""

from __future__ import annotations

import csv
import hashlib
import json
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

import duckdb

from pipeline.warehouse import PipelineError, path_literal, quote_literal

BUS_FILE_SUFFIXES = (".csv", ".parquet")

SPEED_UNITS = {"speed_kmh": "kmh", "speed_mph": "mph", "speed_mps": "mps"}
FUEL_UNITS = {"fuel_rate_lph": "lph", "fuel_rate_gph": "gph", "fuel_rate_mls": "mls",
              "fuel_rate_lps": "lps", "fuel_rate_gps": "gps"}
ALTITUDE_UNITS = {"altitude_m": "m", "altitude_ft": "ft"}
OPTIONAL_PLAIN = ("trip_id", "latitude", "longitude", "road_grade", "acceleration_mps2")

VEHICLE_REQUIRED = ("bus_id", "vehicle_type", "mass_kg", "drag_coefficient", "frontal_area_m2",
                    "cr0", "cr1", "cr2", "driveline_efficiency")
VEHICLE_OPTIONAL = ("altitude_factor", "rotational_mass_factor", "max_power_kw",
                    "tractive_axle_mass_kg", "road_adhesion", "fuel_density_kg_per_l")

RAW_COLUMNS = ("cache_key", "source_file", "source_line", "field_error", "raw_values", "bus_id", "trip_id",
               "timestamp", "speed_value", "speed_unit", "fuel_value", "fuel_unit",
               "altitude_value", "altitude_unit", "latitude", "longitude", "road_grade",
               "acceleration_mps2")


LINE_DELIMITER = b"\x01\x02\x03\x04"
"""The delimiter of the line-by-line read: bytes no text file holds (with a delimiter that
occurs, DuckDB cuts the line there and drops the rest; a stray \\x01 used to do that)."""

CSV_LINE_OPTIONS = ("columns = {'line': 'VARCHAR'}, header = false, "
                    f"delim = '{LINE_DELIMITER.decode()}', quote = '', escape = '', "
                    "auto_detect = false, strict_mode = false, null_padding = false")
"""``read_csv`` options returning every line of a file whole, as text (the line-by-line read:
no delimiter, quote or type sniffing; a blank line comes back as NULL). Read through
:func:`lines_scan`, which checks the delimiter is absent."""


def lines_scan(files: list[tuple[Path, str]]) -> str:
    """SQL: a ``read_csv`` of every line of ``files`` ((path, display name) pairs) whole, with
    ``filename`` (:data:`CSV_LINE_OPTIONS`).

    Raises
    ------
    InputError
        A file holds :data:`LINE_DELIMITER` (its line would be cut there), named with the
        line.
    """
    import mmap

    for path, display in files:
        if path.stat().st_size == 0:  # (mmap refuses an empty file; it holds nothing)
            continue
        with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
            at = m.find(LINE_DELIMITER)
            if at >= 0:
                prefix = m[:at]
                # lines end in LF (or CRLF), or in CR alone (classic Mac, read by the calibration)
                newlines = prefix.count(b"\n") or prefix.count(b"\r")
                line = newlines + 1
                raise InputError(f"{display} line {line}: holds the bytes 01 02 03 04, which "
                                 "the line-by-line read reserves (a corrupted file?)")
    listing = "[" + ", ".join(path_literal(p) for p, _ in files) + "]"
    return f"read_csv({listing}, {CSV_LINE_OPTIONS}, filename = true)"


class InputError(PipelineError):
    """A raw input file cannot be used as a whole."""


@dataclass(frozen=True)
class BusFile:
    """A raw bus log file and how its columns map onto the contract."""

    path: Path
    display: str
    fmt: str
    header: tuple[str, ...]
    mapping: dict
    """canonical name -> original column name (or index for CSV)."""
    speed_unit: str
    fuel_unit: str
    altitude_unit: str | None
    header_line: str = ""
    """The CSV header exactly as in the file (guards the line numbering); '' for Parquet."""


def cached_file_facts(paths: list[Path], cache_path: Path | None, map_fn=map
                      ) -> tuple[dict[str, str], dict[str, LineStats]]:
    """SHA-256 per file and, for CSV files, their :class:`LineStats`, reusing a cache keyed
    on (path, size, mtime_ns); every file is read at most once.

    Parameters
    ----------
    paths : files to hash.
    cache_path : JSON cache file (created or refreshed); ``None`` disables caching.
    map_fn : maps :func:`digest_and_lines` over the files not in the cache (a process
        pool's ``map`` hashes them in parallel).
    """
    cache = {}
    if cache_path and cache_path.exists():
        try:
            cache = json.loads(cache_path.read_text())
        except (OSError, ValueError):
            cache = {}
    hashes, stats, fresh = {}, {}, {}
    keys = {}
    folders: dict[Path, Path] = {}
    for path in paths:
        st = path.lstat()
        if stat.S_ISLNK(st.st_mode):  # the target's real path and facts
            real, st = path.resolve(), path.stat()
        else:  # (each folder resolved once: Path.resolve of every file, one lstat per
            # path component, took 0.72-0.74 s for the 100M-row study's 15,453 files; the
            # whole call with every file cached now takes 0.34-0.49 s)
            parent = path.parent
            if parent not in folders:
                folders[parent] = parent.resolve()
            real = folders[parent] / path.name
        keys[path] = f"{real}|{st.st_size}|{st.st_mtime_ns}"
    # (an entry without "cr_only" predates counting CR-only lines: its count may be 0)
    missing = [p for p in paths if not isinstance(cache.get(keys[p]), dict)
               or "cr_only" not in cache[keys[p]]]
    for path, (digest, lines) in zip(missing, map_fn(digest_and_lines, missing), strict=True):
        cache[keys[path]] = {"sha256": digest, "data_lines": lines.data_lines,
                             "blank": lines.has_blank_line,
                             "mixed": lines.mixed_line_endings,
                             "cr_only": lines.cr_only}
    for path in paths:
        key = keys[path]
        entry = cache[key]
        fresh[key] = entry
        hashes[str(path)] = entry["sha256"]
        stats[str(path)] = LineStats(int(entry["data_lines"]), bool(entry["blank"]),
                                     bool(entry["mixed"]), bool(entry["cr_only"]))
    if cache_path:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        cache_path.write_text(json.dumps(fresh, sort_keys=True))
    return hashes, stats


def cached_file_hashes(paths: list[Path], cache_path: Path | None) -> dict[str, str]:
    """SHA-256 per file (see :func:`cached_file_facts`)."""
    return cached_file_facts(paths, cache_path)[0]


def data_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """The data files of ``folder`` (those whose suffix, in any case, is one of
    ``suffixes``) in a stable order; [] when ``folder`` is not a directory.

    Raises
    ------
    InputError
        An entry named like a data file is not a regular file (a directory, a broken
        symbolic link, a device): it would otherwise be passed over without a word.
    """
    if not folder.is_dir():
        return []
    out = []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in suffixes:
            continue
        if not path.is_file():
            what = ("a broken symbolic link" if path.is_symlink() and not path.exists()
                    else "a directory" if path.is_dir() else "not a regular file")
            # named relative to the raw directory, as every other input error
            raise InputError(f"{folder.name}/{path.name}: {what}, not a data file "
                             f"(move it out of {folder.name}/)")
        out.append(path)
    return out


def other_entries(folder: Path, suffixes: tuple[str, ...]) -> list[str]:
    """Names of the entries of ``folder`` that :func:`data_files` passes over (not hidden,
    suffix not one of ``suffixes``), sorted; [] when ``folder`` is not a directory."""
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir()
                  if not p.name.startswith(".") and p.suffix.lower() not in suffixes)


def warn_of_ignored_entries(job: str, folder: Path, suffixes: tuple[str, ...]) -> None:
    """Print one warning line on stderr naming what :func:`data_files` passes over in
    ``folder`` (nothing when it passes over nothing), so that a compressed log or a
    subdirectory of logs is not skipped silently."""
    names = other_entries(folder, suffixes)
    if not names:
        return
    shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
    kinds = " or ".join(f"*{s}" for s in suffixes)
    print(f"{job}: warning: {folder}: {len(names)} entr{'y' if len(names) == 1 else 'ies'} "
          f"not read (only {kinds} files directly in it are): {shown}", file=sys.stderr)


def bus_files(raw_dir: Path) -> list[Path]:
    """The raw bus log files of ``raw_dir/bus`` in a stable order (see :func:`data_files`)."""
    return data_files(raw_dir / "bus", BUS_FILE_SUFFIXES)


def named_columns(header: tuple[str, ...] | list[str], display: str, key=str.lower,
                  unnamed_ok: bool = True) -> dict[str, int]:
    """``key(name)`` -> 1-based position of each named column of ``header``.

    Parameters
    ----------
    header : column names in file order.
    display : the file's name in messages.
    key : the name as matched (lower-cased by default: names are case-insensitive).
    unnamed_ok : pass over columns whose key is empty (spreadsheets add them after the
        last column); else they are an error.

    Raises
    ------
    InputError
        Two columns with the same key, or (``unnamed_ok=False``) a column without a name.
    """
    out: dict[str, int] = {}
    for i, name in enumerate(header, start=1):
        k = key(name)
        if not k:
            if unnamed_ok:
                continue
            raise InputError(f"{display}: column {i} has no name")
        if k in out:
            raise InputError(f"{display}: column '{name}' appears twice (names are "
                             "case-insensitive)")
        out[k] = i
    return out


def _csv_header(path: Path, display: str) -> tuple[str, ...]:
    return csv_head(path, display, data=False)[0]


def csv_head(path: Path, display: str, data: bool = True
             ) -> tuple[tuple[str, ...], str, bool]:
    """A CSV file's column names (RFC 4180, as the rows are read: a quoted name may hold a
    comma), its first line as DuckDB's reader returns it (no byte-order mark, no newline)
    and whether a non-blank line follows (``data``; else False), from one open.

    Raises
    ------
    InputError
        The file cannot be read, its start is not UTF-8, or its first line is blank.
    """
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            first = fh.readline()
            has_data = False
            if data:
                try:
                    has_data = any(line.strip() for line in fh)
                except UnicodeDecodeError:  # a byte that reads as U+FFFD: not blank
                    has_data = True
    except UnicodeDecodeError as exc:
        raise InputError(f"{display}: not a UTF-8 text CSV file") from exc
    except OSError as exc:
        raise InputError(f"{display}: cannot read file ({exc.strerror})") from exc
    first = first.removeprefix("\ufeff")  # a UTF-8 byte-order mark (DuckDB skips it too)
    if not first.strip():
        raise InputError(f"{display}: empty file (no header line)")
    names = next(csv.reader([first.rstrip("\r\n")], skipinitialspace=True), [])
    return tuple(c.strip() for c in names), first.rstrip("\r\n"), has_data


def _parquet_header(path: Path, display: str) -> tuple[tuple[str, ...], int]:
    """Column names and row count of a Parquet file, from its footer."""
    import pyarrow.parquet as pq

    try:
        meta = pq.ParquetFile(path).metadata
        names = tuple(meta.schema.to_arrow_schema().names)
    except Exception as exc:  # pyarrow raises several types for unreadable files
        first = str(exc).strip().splitlines()[0]
        raise InputError(f"{display}: unreadable Parquet file ({first})") from exc
    return names, int(meta.num_rows)


def _pick_one(names: dict[str, str], options: dict[str, str], display: str, what: str,
              required: bool) -> tuple[str | None, str | None]:
    found = [k for k in options if k in names]
    if len(found) > 1:
        raise InputError(f"{display}: more than one {what} column ({', '.join(found)}); keep one")
    if not found:
        if required:
            raise InputError(f"{display}: no {what} column with a recognisable unit "
                             f"(expected one of {', '.join(options)})")
        return None, None
    return names[found[0]], options[found[0]]


def map_bus_file(con, path: Path, display: str) -> BusFile:
    """Read a bus file's header and map it onto the raw contract.

    Raises
    ------
    InputError
        Empty/unreadable file, missing required column, no recognisable unit.
    """
    fmt = "parquet" if path.suffix.lower() == ".parquet" else "csv"
    if path.stat().st_size == 0:
        raise InputError(f"{display}: empty file")
    header_line = ""
    if fmt == "csv":
        header, header_line, has_data = csv_head(path, display)
        if not has_data:
            raise InputError(f"{display}: no data rows (header only)")
    else:
        header, n_rows = _parquet_header(path, display)
        if n_rows == 0:
            raise InputError(f"{display}: no data rows")
    lowered = {k: header[i - 1] for k, i in named_columns(header, display).items()}
    for required in ("bus_id", "timestamp"):
        if required not in lowered:
            raise InputError(f"{display}: missing required column '{required}'")
    speed_col, speed_unit = _pick_one(lowered, SPEED_UNITS, display, "speed", True)
    fuel_col, fuel_unit = _pick_one(lowered, FUEL_UNITS, display, "fuel rate", True)
    alt_col, alt_unit = _pick_one(lowered, ALTITUDE_UNITS, display, "altitude", False)
    if alt_col is None and "road_grade" not in lowered:
        raise InputError(f"{display}: needs terrain: an altitude_m/altitude_ft or a road_grade "
                         "column")
    mapping = {"bus_id": lowered["bus_id"], "timestamp": lowered["timestamp"],
               "speed_value": speed_col, "fuel_value": fuel_col}
    if alt_col:
        mapping["altitude_value"] = alt_col
    for name in OPTIONAL_PLAIN:
        if name in lowered:
            mapping[name] = lowered[name]
    return BusFile(path=path, display=display, fmt=fmt, header=header, mapping=mapping,
                   speed_unit=speed_unit, fuel_unit=fuel_unit, altitude_unit=alt_unit,
                   header_line=header_line)


def _csv_fields(bf: BusFile) -> tuple[dict[str, str], str]:
    index = {name: i + 1 for i, name in enumerate(bf.header)}
    n_fields = len(bf.header)

    def field_expr(col: str) -> str:
        return f"nullif(f[{index[col]}], '')"

    cols = {canon: field_expr(orig) for canon, orig in bf.mapping.items()}
    error = line_problem_sql("line", "f", n_fields)
    return cols, error


def line_problem_sql(line: str, fields: str, n_fields: int) -> str:
    """SQL: why a data line read whole as ``line`` and split by ``csv_fields`` into
    ``fields`` cannot be parsed: 'blank line' (empty or only spaces: the line reader gives
    NULL for an empty one), a malformed-line reason, or NULL when it has the header's
    ``n_fields`` fields, or more whose extra ones are all empty (trailing commas, which
    DuckDB's typed reader ignores too)."""
    return (f"CASE WHEN {line} IS NULL OR trim({line}) = '' THEN 'blank line' "
            f"WHEN len({fields}) = 0 THEN 'malformed line: a quoted field does not "
            "close or has text after its closing quote' "
            f"WHEN len({fields}) > {n_fields} AND len(list_filter(list_slice({fields}, "
            f"{n_fields + 1}, len({fields})), lambda x: x <> '')) = 0 THEN NULL "
            f"WHEN len({fields}) <> {n_fields} THEN 'malformed line: expected {n_fields} "
            f"fields, found ' || len({fields}) END")


def _values(rows: list[tuple]) -> str:
    return ", ".join("(" + ", ".join(quote_literal(v) for v in r) + ")" for r in rows)


def csv_group_select(con, group: list[tuple[BusFile, str]], table: str) -> str:
    """One SELECT over CSV files sharing a header, read by ONE multi-file scan.

    Lines are numbered by a streaming ``row_number() OVER ()`` over the scan (DuckDB keeps
    file and line order with ``preserve_insertion_order``) minus each file's first number;
    every file's line 1 is then checked against the header Python read, which guards the
    numbering (a mismatch is an internal error, never a silent shift of lineage).
    """
    scan = lines_scan([(bf.path, bf.display) for bf, _ in group])
    con.execute(f"CREATE OR REPLACE TABLE {table} AS SELECT filename, line, "
                "CAST(rn - min(rn) OVER (PARTITION BY filename) + 1 AS BIGINT) AS ln "
                f"FROM (SELECT filename, line, row_number() OVER () AS rn FROM {scan})")
    expected = _values([(str(bf.path), bf.header_line, bf.display) for bf, _ in group])
    bad = con.execute(f"SELECT m.display FROM (VALUES {expected}) AS m(p, h, display) "
                      f"LEFT JOIN {table} AS l ON l.filename = m.p AND l.ln = 1 "
                      "WHERE l.line IS NULL OR rtrim(l.line, chr(13)) <> m.h LIMIT 1").fetchall()
    if bad:
        raise PipelineError(f"{bad[0][0]}: lines could not be numbered reliably "
                            "(internal error)")
    mapping = _values([(str(bf.path), key, bf.display, bf.path.stem) for bf, key in group])
    cols, error = _csv_fields(group[0][0])
    ident = {"cache_key": "src.cache_key", "source_file": "src.source_file",
             "trip_default": "src.trip_default"}
    # csv_fields (sql/macros.sql): quoted commas kept, blanks and enclosing quotes removed;
    # an empty list when a quoted field does not close. A blank line (NULL from the line
    # reader) is kept as '', its raw text, not shown as the parsed values it lacks.
    source = ("(SELECT coalesce(l.line, '') AS line, l.ln, csv_fields(l.line) AS f, m.cache_key, "
              f"m.source_file, m.trip_default FROM {table} AS l JOIN (VALUES {mapping}) "
              "AS m(filename, cache_key, source_file, trip_default) USING (filename) "
              "WHERE l.ln > 1) AS src")
    return _select_list(group[0][0], ident, cols, "line", error, source, "ln")


def _parquet_select(bf: BusFile, key: str) -> str:
    cols = {canon: f"nullif(trim(CAST(\"{orig}\" AS VARCHAR)), '')"
            for canon, orig in bf.mapping.items()}
    raw = " || ',' || ".join(f"coalesce(CAST(\"{c}\" AS VARCHAR), '')" for c in bf.header)
    return _select_list(bf, _literal_ident(bf, key), cols, raw, "NULL",
                        source=f"read_parquet({path_literal(bf.path)}, "
                               "file_row_number = true) AS src",
                        line_expr="file_row_number + 1")


def _literal_ident(bf: BusFile, key: str) -> dict[str, str]:
    return {"cache_key": quote_literal(key), "source_file": quote_literal(bf.display),
            "trip_default": quote_literal(bf.path.stem)}


def _select_list(bf: BusFile, ident: dict[str, str], cols: dict[str, str], raw_expr: str,
                 field_error: str, source: str, line_expr: str) -> str:
    trip_default = ident["trip_default"]
    values = {
        "cache_key": ident["cache_key"],
        "source_file": ident["source_file"],
        "source_line": f"CAST({line_expr} AS BIGINT)",
        "field_error": field_error,
        "raw_values": raw_expr,
        "bus_id": cols["bus_id"],
        "trip_id": f"coalesce({cols['trip_id']}, {trip_default})" if "trip_id" in cols
        else trip_default,
        "timestamp": cols["timestamp"],
        "speed_value": cols["speed_value"],
        "speed_unit": quote_literal(bf.speed_unit),
        "fuel_value": cols["fuel_value"],
        "fuel_unit": quote_literal(bf.fuel_unit),
        "altitude_value": cols.get("altitude_value", "NULL"),
        "altitude_unit": quote_literal(bf.altitude_unit) if bf.altitude_unit else "NULL",
        "latitude": cols.get("latitude", "NULL"),
        "longitude": cols.get("longitude", "NULL"),
        "road_grade": cols.get("road_grade", "NULL"),
        "acceleration_mps2": cols.get("acceleration_mps2", "NULL"),
    }
    select = ",\n  ".join(f"CAST({values[c]} AS VARCHAR) AS {c}" if c != "source_line"
                          else f"{values[c]} AS {c}" for c in RAW_COLUMNS)
    return f"SELECT\n  {select}\nFROM {source}"


def batch_select(con, batch: list[tuple[BusFile, str]]) -> str:
    """One SELECT over a batch of raw files: one multi-file scan per CSV header, plus one
    SELECT per Parquet file (which numbers its own rows)."""
    groups: dict[tuple[str, ...], list[tuple[BusFile, str]]] = {}
    parts = []
    for bf, key in batch:
        if bf.fmt == "csv":
            groups.setdefault(bf.header, []).append((bf, key))
        else:
            parts.append(_parquet_select(bf, key))
    for i, group in enumerate(groups.values()):
        parts.append(csv_group_select(con, group, f"build.raw_lines_{i}"))
    return "\nUNION ALL\n".join(parts)


def create_raw_vehicle_view(con, path: Path, display: str) -> None:
    """Create ``build.raw_vehicle``: the catalog as VARCHAR columns, names lower-cased.

    Raises
    ------
    InputError
        Missing file, empty file or a missing required column.
    """
    if not path.is_file():
        raise InputError(f"{display}: vehicle catalog not found")
    header = _csv_header(path, display)
    lowered = {k: header[i - 1] for k, i in named_columns(header, display).items()}
    missing = [c for c in VEHICLE_REQUIRED if c not in lowered]
    if missing:
        raise InputError(f"{display}: missing required column '{missing[0]}'")
    cols = [f"nullif(trim(\"{lowered[c]}\"), '') AS {c}" for c in VEHICLE_REQUIRED]
    cols += [f"nullif(trim(\"{lowered[c]}\"), '') AS {c}" if c in lowered else f"NULL AS {c}"
             for c in VEHICLE_OPTIONAL]
    check_row_lengths(path, display, len(header))
    con.execute("CREATE SCHEMA IF NOT EXISTS build")
    try:
        _create_raw_vehicle_table(con, path, cols)
    except duckdb.Error as exc:
        first = str(exc).strip().splitlines()[0]
        raise InputError(f"{display}: unreadable vehicle catalog ({first})") from exc


def check_row_lengths(path: Path, display: str, n_fields: int) -> None:
    """Every non-blank data line of a small CSV file (a catalog) has the header's
    ``n_fields`` fields (RFC 4180 quoting), or every one has the same number with the extra
    ones empty (trailing commas, which DuckDB's reader takes), so that a short or long row
    is named by its line instead of failing DuckDB's dialect detection for the whole file.

    Raises
    ------
    InputError
        The first line with another number of fields.
    """
    with open(path, encoding="utf-8-sig", newline="") as fh:
        reader = csv.reader(fh, skipinitialspace=True)
        rows = []
        try:
            for fields in reader:
                if reader.line_num > 1 and fields and any(f.strip() for f in fields):
                    rows.append((reader.line_num, fields))
        except UnicodeDecodeError as exc:
            raise InputError(f"{display}: line {reader.line_num + 1}: not UTF-8 text") from exc
        except csv.Error as exc:
            raise InputError(f"{display}: line {reader.line_num}: {exc}") from exc
    lengths = {len(f) for _, f in rows}
    if len(lengths) == 1 and all(not x.strip() for _, f in rows for x in f[n_fields:]):
        return  # every row n fields, or the same count with empty extras (trailing commas)
    for line, fields in rows:
        if len(fields) != n_fields:
            raise InputError(f"{display}: line {line}: expected {n_fields} fields, found "
                             f"{len(fields)}")


VEHICLE_NUMBERS = tuple(c for c in VEHICLE_REQUIRED + VEHICLE_OPTIONAL
                        if c not in ("bus_id", "vehicle_type"))


def check_vehicle_numbers(con, display: str) -> None:
    """Every numeric catalog value given is a finite number (the model's range checks
    cannot see NaN, which compares above every number, nor text they cast to NULL).

    Raises
    ------
    InputError
        The first bad value, naming the bus and the column.
    """
    for column in VEHICLE_NUMBERS:
        row = con.execute(
            f"SELECT bus_id, {column} FROM build.raw_vehicle WHERE {column} IS NOT NULL AND "
            f"NOT coalesce(isfinite(try_cast({column} AS DOUBLE)), false) "
            "ORDER BY bus_id LIMIT 1").fetchone()
        if row:
            raise InputError(f"{display}: bus {row[0]}: {column} '{row[1]}' is not a finite "
                             "number")


def _create_raw_vehicle_table(con, path: Path, cols: list[str]) -> None:
    con.execute(
        "CREATE OR REPLACE TABLE build.raw_vehicle AS SELECT "
        "'vehicles.csv' AS source_file, " + ", ".join(cols) +
        f" FROM read_csv({path_literal(path)}, all_varchar = true, header = true, "
        "delim = ',')")


# ------------------------------------------------------------------- fast typed path --
#
# Most files are well formed: every line parses. Those are read by DuckDB's typed CSV
# reader (or straight from Parquet), many files per scan, without going through text. A
# file is trusted on the fast path only if the scan rejected none of its lines and gave
# exactly as many rows as the file has data lines (and it has no blank line, which the
# reader would skip); any other file is read again line by line (above), so its bad lines
# are quarantined with their reasons and line numbers.

NUMERIC_TIMESTAMP = r"[+-]?[0-9]+(\.[0-9]*)?"
"""A timestamp written as seconds since the epoch (else it is parsed as ISO 8601)."""


@dataclass(frozen=True)
class LineStats:
    """Bytes-level facts about a CSV file, gathered while hashing it."""

    data_lines: int
    """Lines after the header (a last line without a newline counts)."""
    has_blank_line: bool
    mixed_line_endings: bool = False
    """Some lines end in CRLF and others in LF alone, or a file with LFs has a CR that no
    LF follows: DuckDB's readers take the first ending they see for the whole file (and
    end a line at any bare CR), so the others would split or join lines."""
    cr_only: bool = False
    """No LF, and lines end in CR alone (classic Mac text): counted by their CR."""


def digest_and_lines(path: Path, chunk_bytes: int = 1 << 23) -> tuple[str, LineStats]:
    """SHA-256 of a file and its :class:`LineStats`, in one read.

    Newlines are counted and blank lines (``\\n\\n`` or ``\\n\\r\\n``) found with NumPy
    boolean masks on each chunk and the two bytes before it (masks, counts and ``any``
    run at SIMD speed: the hash is the slower half; positions from ``flatnonzero``
    made the whole read 0.67 GB/s against 1.46 for the hash alone, and ``bytes.count``
    with ``in`` ran at 0.4 GB/s). DuckDB's readers also end a line at a CR that no LF
    follows (a bare CR): a file with no LF whose lines end in CR alone (classic Mac
    text) has its lines counted by their CR (``\\r\\r`` its blank line); a bare CR in a
    file with LFs makes its line endings mixed (its lines would not be the ones counted).
    """
    import numpy as np

    digest = hashlib.sha256()
    newlines, crlf, blank, tail, last = 0, 0, False, b"", b""
    bare_cr, blank_cr = 0, False
    try:
        fh = open(path, "rb")
    except OSError as exc:  # every input is hashed first: an unreadable one is bad input
        raise InputError(f"{path}: cannot read file ({exc.strerror})") from exc
    with fh:
        for chunk in iter(lambda: fh.read(chunk_bytes), b""):
            digest.update(chunk)
            both = np.frombuffer(tail + chunk, dtype=np.uint8)
            lf = both == 10
            newlines += int(np.count_nonzero(lf)) - tail.count(b"\n")
            has_cr = b"\r" in chunk or tail.endswith(b"\r")  # (memchr: LF-only files skip)
            cr = both == 13 if has_cr else None
            if has_cr:
                # a CR is judged once, when the byte after it is read: from the previous
                # chunk's last byte to this chunk's last but one; a CRLF is counted by
                # its LF, which is this chunk's when the CR is judged here
                s = max(len(tail) - 1, 0)
                cr_then_lf = cr[s:-1] & lf[s + 1:]
                crlf += int(np.count_nonzero(cr_then_lf))
                bare_cr += int(np.count_nonzero(cr[s:-1])) - int(np.count_nonzero(cr_then_lf))
                if not newlines and not blank_cr:  # (only a file with no LF needs it)
                    blank_cr = bool(np.any(cr[1:] & cr[:-1]))
            if not blank and len(both) > 1:
                blank = bool(np.any(lf[1:] & lf[:-1])) or (
                    has_cr and len(both) > 2 and bool(np.any(lf[:-2] & cr[1:-1] & lf[2:])))
            tail, last = (tail + chunk[-2:])[-2:], chunk[-1:]  # (not a copy of the chunk)
    bare_cr += 1 if last == b"\r" else 0  # the file's last byte: no LF follows it
    if not newlines and bare_cr:  # lines end in CR alone
        lines = bare_cr + (1 if last != b"\r" else 0)
        return digest.hexdigest(), LineStats(data_lines=max(lines - 1, 0),
                                             has_blank_line=blank_cr, cr_only=True)
    lines = newlines + (1 if last not in (b"\n", b"") else 0)
    # bare LFs, not counting one that only ends the file with an empty line ("\r\n\n"),
    # which DuckDB's readers take as a blank last line whatever the file's ending
    bare = newlines - crlf - (1 if tail == b"\n\n" else 0)
    return digest.hexdigest(), LineStats(data_lines=max(lines - 1, 0), has_blank_line=blank,
                                         mixed_line_endings=(crlf > 0 and bare > 0)
                                         or bare_cr > 0)


def check_line_endings(stats: dict[str, LineStats], display) -> None:
    """Raise when a CSV input (``*.csv`` of ``stats``; the bytes of a Parquet file mean
    nothing here) mixes line endings (see :attr:`LineStats.mixed_line_endings`);
    ``display`` maps a path to its name.

    Raises
    ------
    InputError
        The first such file, by name.
    """
    for path in sorted(stats):
        if Path(path).suffix.lower() == ".csv" and stats[path].mixed_line_endings:
            raise InputError(f"{display(path)}: mixed line endings (lines end in more than "
                             "one of LF, CRLF and CR alone): save it with one kind")


def _first_data_value(bf: BusFile, column: str) -> str:
    with open(bf.path, encoding="utf-8", errors="replace", newline="") as fh:
        fh.readline()
        for line in fh:
            if line.strip():
                fields = next(csv.reader([line.rstrip("\r\n")], skipinitialspace=True), [])
                i = bf.header.index(column)
                return fields[i].strip() if i < len(fields) else ""
    return ""


def timestamp_kind(bf: BusFile, con=None) -> str:
    """'epoch' when the first row's timestamp is a number of seconds, else 'iso'."""
    import re

    col = bf.mapping["timestamp"]
    if bf.fmt == "csv":
        value = _first_data_value(bf, col)
    else:
        row = con.execute(f"SELECT CAST(\"{col}\" AS VARCHAR) FROM read_parquet("
                          f"{path_literal(bf.path)}) LIMIT 1").fetchall()
        value = (row[0][0] or "").strip() if row else ""
    return "epoch" if re.fullmatch(NUMERIC_TIMESTAMP, value) else "iso"


VALUE_COLUMNS = ("speed_value", "fuel_value", "altitude_value", "latitude", "longitude",
                 "road_grade", "acceleration_mps2")


def _fast_values(bf: BusFile, expr) -> dict[str, str]:
    """canonical column -> SQL expression over the scan, for the fast path."""
    out = {"bus_id": f"nullif(trim(CAST({expr('bus_id')} AS VARCHAR)), '')",
           "trip_id": (f"coalesce(nullif(trim(CAST({expr('trip_id')} AS VARCHAR)), ''), "
                       "trip_default)" if "trip_id" in bf.mapping else "trip_default")}
    for name in VALUE_COLUMNS:
        out[name] = (f"CAST({expr(name)} AS DOUBLE)" if name in bf.mapping
                     else "CAST(NULL AS DOUBLE)")
    return out


def _fast_select(values: dict[str, str], t_expr: str, source: str, line_expr: str,
                 ts_expr: str) -> str:
    """The fast path's SELECT: numbers typed by the reader, no per-row text but the ids.

    The inner select converts each value once (ids trimmed, time to epoch seconds); the
    outer one builds the reason from those. ``file_no`` is the reader's ``file_index``: the
    file's position in the scan's list.
    """
    inner = {"file_no": "src.file_index", "source_line": f"CAST({line_expr} AS BIGINT)",
             "bus_id": values["bus_id"], "trip_id": values["trip_id"], "t_s": t_expr}
    inner.update({name: values[name] for name in VALUE_COLUMNS})
    # whether the raw timestamp was there: a present one that gave no finite t_s is a
    # conversion failure (checked in NumPy, so the conversion is not evaluated twice)
    inner["ts_missing"] = f"{ts_expr} IS NULL"
    complete = ("bus_id IS NOT NULL AND t_s IS NOT NULL AND speed_value IS NOT NULL AND "
                "fuel_value IS NOT NULL")
    reason = (f"CASE WHEN {complete} THEN NULL ELSE nullif(concat_ws('; ', "
              "CASE WHEN bus_id IS NULL THEN 'missing bus_id' END, "
              "CASE WHEN t_s IS NULL THEN 'missing timestamp' END, "
              "CASE WHEN speed_value IS NULL THEN 'missing speed' END, "
              "CASE WHEN fuel_value IS NULL THEN 'missing fuel rate' END), '') END")
    outer = ["file_no", "source_line", "bus_id", "trip_id", "t_s", *VALUE_COLUMNS,
             f"{reason} AS parse_reason", "ts_missing"]
    return (f"SELECT {', '.join(outer)} FROM (SELECT "
            + ", ".join(f"{v} AS {k}" for k, v in inner.items()) + f" FROM {source})")


PARQUET_NUMERIC = ("double", "float", "int8", "int16", "int32", "int64", "uint8", "uint16",
                   "uint32", "uint64", "halffloat")


def parquet_types(path: Path) -> dict[str, str]:
    """Column name -> Arrow type name of a Parquet file (from its footer)."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    return {f.name: str(f.type) for f in schema}


def fast_plan(bf: BusFile, con) -> tuple | None:
    """What the fast typed path needs to know of a file (files sharing it are scanned
    together), or None when the file must go the text way."""
    kind = timestamp_kind(bf, con)
    if bf.fmt == "csv":
        return ("csv", bf.header, kind)
    types = parquet_types(bf.path)
    for canon in VALUE_COLUMNS:
        if canon in bf.mapping:
            typ = types[bf.mapping[canon]]
            if not (typ in PARQUET_NUMERIC or typ.startswith("decimal")):
                return None
    ts = types[bf.mapping["timestamp"]]
    if ts in PARQUET_NUMERIC or ts.startswith("decimal"):
        ts_kind = "number"
    elif ts.startswith("timestamp"):
        ts_kind = "timestamp"
    elif ts in ("string", "large_string"):
        ts_kind = kind
    else:
        return None
    return ("parquet", tuple(sorted(types.items())), ts_kind)


def fast_group(con, group: list[tuple[BusFile, str]], plan: tuple,
               stats: dict[str, LineStats], index_of: dict[str, int]):
    """Typed multi-file scan of files sharing a :func:`fast_plan`.

    Returns
    -------
    (arrow table of the staged columns of the files read correctly (or None), list of the
    (BusFile, key) pairs that must go the line-by-line way). ``index_of`` maps a file's key
    to its ``file_index`` in the batch.
    """
    import numpy as np
    import pyarrow as pa

    fmt, _, kind = plan
    bf0 = group[0][0]
    index = dict(bf0.mapping)
    paths = "[" + ", ".join(path_literal(bf.path) for bf, _ in group) + "]"

    def expr(canon: str) -> str:
        return f'src."{index[canon]}"'

    ts = expr("timestamp")
    if fmt == "csv":
        types = {}
        for name in bf0.header:
            canon = next((c for c, o in index.items() if o == name), None)
            if canon in VALUE_COLUMNS or (canon == "timestamp" and kind == "epoch"):
                types[name] = "DOUBLE"
            elif canon == "timestamp":
                types[name] = "TIMESTAMPTZ"
            else:
                types[name] = "VARCHAR"
        columns = "{" + ", ".join(f"{quote_literal(k)}: '{v}'" for k, v in types.items()) + "}"
        con.execute("DROP TABLE IF EXISTS fast_rejects")
        con.execute("DROP TABLE IF EXISTS fast_reject_scans")
        source = (f"read_csv({paths}, columns = {columns}, header = true, auto_detect = false, "
                  "delim = ',', quote = '\"', escape = '\"', store_rejects = true, "
                  "rejects_table = 'fast_rejects', rejects_scan = 'fast_reject_scans', "
                  "filename = true) AS src")
        t_expr = ts if kind == "epoch" else f"epoch({ts})"
        line_expr = "0"
    else:
        source = f"read_parquet({paths}, filename = true, file_row_number = true) AS src"
        t_expr = {"number": f"CAST({ts} AS DOUBLE)",
                  "timestamp": f"epoch(CAST({ts} AS TIMESTAMPTZ))",
                  "epoch": f"try_cast(trim({ts}) AS DOUBLE)",
                  "iso": f"epoch(try_cast(trim({ts}) AS TIMESTAMPTZ))"}[kind]
        line_expr = "src.file_row_number + 1"
    values = dict(_fast_values(bf0, expr))
    values["trip_id"] = values["trip_id"].replace("trip_default",
                                                  "parse_filename(src.filename, true)")
    # a projection of the scan only: DuckDB keeps file and row order (insertion order);
    # file_index is the position in the listing (each path escaped: one file per entry)
    sql = _fast_select(values, t_expr, source, line_expr, ts)
    name_of = dict(enumerate(str(bf.path) for bf, _ in group))
    try:
        table = con.sql(sql).to_arrow_table()
    except duckdb.Error:
        return None, list(group)
    bad_paths = set()
    if fmt == "csv":
        bad_paths = {r[0] for r in con.execute(
            "SELECT DISTINCT s.file_path FROM fast_rejects AS e JOIN fast_reject_scans AS s "
            "USING (scan_id, file_id)").fetchall()}
    file_no = table.column("file_no").to_numpy()
    t_values = table.column("t_s").to_numpy(zero_copy_only=False).astype(float)
    bad_time = ~table.column("ts_missing").to_numpy(zero_copy_only=False) & ~np.isfinite(
        t_values)
    n = len(file_no)
    bounds = np.flatnonzero(np.append(True, file_no[1:] != file_no[:-1])) if n else \
        np.array([], int)
    ends = np.append(bounds[1:], n) if n else np.array([], int)
    spans: dict[str, list[tuple[int, int]]] = {}
    for s, e in zip(bounds, ends, strict=True):
        spans.setdefault(name_of.get(int(file_no[s]), ""), []).append((int(s), int(e)))
    keep = np.zeros(n, dtype=bool)
    lines = (table.column("source_line").to_numpy().astype(np.int64)
             if fmt == "parquet" else np.zeros(n, dtype=np.int64))
    file_index = np.full(n, -1, dtype=np.int32)
    slow = []
    for bf, key in group:
        found = spans.get(str(bf.path), [])
        ok = str(bf.path) not in bad_paths and len(found) == 1
        if ok:
            s, e = found[0]
            ok = not bool(bad_time[s:e].any())
            if fmt == "csv":
                stat = stats[str(bf.path)]
                ok = ok and not stat.has_blank_line and e - s == stat.data_lines
        if not ok:
            slow.append((bf, key))
            continue
        keep[s:e] = True
        if fmt == "csv":
            lines[s:e] = np.arange(2, 2 + e - s)
        file_index[s:e] = index_of[key]
    n_keep = int(keep.sum())

    def const(value: str | None) -> pa.Array:
        if value is None:
            return pa.nulls(n_keep, pa.string())
        return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n_keep, np.int32)),
                                              pa.array([value]))

    mask = pa.array(keep)
    out = {"file_index": pa.array(file_index[keep]), "source_line": pa.array(lines[keep]),
           "raw_values": pa.nulls(n_keep, pa.string())}
    for name in ("bus_id", "trip_id", "t_s"):
        out[name] = table.column(name).filter(mask)
    out["speed_value"] = table.column("speed_value").filter(mask)
    out["speed_unit"] = const(bf0.speed_unit)
    out["fuel_value"] = table.column("fuel_value").filter(mask)
    out["fuel_unit"] = const(bf0.fuel_unit)
    out["altitude_value"] = table.column("altitude_value").filter(mask)
    out["altitude_unit"] = const(bf0.altitude_unit)
    for name in ("latitude", "longitude", "road_grade", "acceleration_mps2", "parse_reason"):
        out[name] = table.column(name).filter(mask)
    return pa.table(out), slow
