"""The DuckDB warehouse: connections, SQL models with their checks and docs, atomic swap.

A SQL model is one file under ``sql/``. Its header comments declare what the runner
needs; the body is a single SELECT (CTEs ending in a ``final`` select)::

    -- model: stg_bus_log            (table name; default: the file stem)
    -- materialized: table           (table | view; default table)
    -- schema: build                 (build = internal, dropped at the end; main = contract)
    -- description: One row per raw sample, typed, in SI/km/h units.
    -- column bus_id: Bus identifier as in the vehicle catalog.
    -- check: not_null(bus_id)
    -- check: unique(bus_id, trip_id, ts)
    -- check: accepted_values(split: 'calibration', 'validation')
    -- check: expression(speed_kmh >= 0)

Checks run right after the model is built and fail the stage (``CheckFailed``) naming
the model, the check and a few offending rows. Parameters reach SQL as DuckDB variables
(``getvariable('gap_s')``).
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import duckdb

from pipeline.config import SQL_DIR, DuckDBSettings


class PipelineError(Exception):
    """An error the user can act on; the CLI prints it as one line."""


class CheckFailed(PipelineError):
    """A declared data check of a SQL model failed."""


class ResourceError(PipelineError):
    """The machine ran out of something (disk space, memory): not the input's fault
    (the CLI exits 3, as for an internal error)."""


@dataclass(frozen=True)
class Check:
    """One declared check of a model."""

    kind: str
    args: str

    def failing_rows_sql(self, relation: str) -> str:
        """A query returning the rows that violate the check (empty when it passes)."""
        if self.kind == "not_null":
            cols = _split_cols(self.args)
            cond = " OR ".join(f"{c} IS NULL" for c in cols)
            return f"SELECT {', '.join(cols)} FROM {relation} WHERE {cond}"
        if self.kind == "unique":
            cols = ", ".join(_split_cols(self.args))
            return (f"SELECT {cols}, count(*) AS n FROM {relation} "
                    f"GROUP BY ALL HAVING count(*) > 1")
        if self.kind == "accepted_values":
            col, _, values = self.args.partition(":")
            col = col.strip()
            return (f"SELECT DISTINCT {col} FROM {relation} "
                    f"WHERE {col} IS NOT NULL AND {col} NOT IN ({values.strip()})")
        if self.kind == "expression":
            return f"SELECT * FROM {relation} WHERE NOT coalesce(({self.args}), false)"
        raise ValueError(f"unknown check kind '{self.kind}'")

    def __str__(self) -> str:
        return f"{self.kind}({self.args})"


DUCKDB_MAGIC = b"DUCK"
"""A DuckDB database file holds these bytes at offset 8 (after its header checksum)."""


def warehouse_file(db_path: Path | str) -> Path:
    """The file a ``--db`` names: its target when ``db_path`` is a symbolic link (followed
    to the end of a chain, dangling or not), else ``db_path`` itself.

    A job builds, locks, stamps and stores beside this file and swaps the new warehouse
    into its place, so a symlinked warehouse (``data_clean/warehouse.duckdb`` pointing to
    a larger disk) stays a link to the rebuilt file instead of being replaced by it.

    Raises
    ------
    PipelineError
        The link loops, points to a directory or special file, or into a directory that
        does not exist (the job would create it, on whatever disk is mounted there).
    """
    db_path = Path(db_path)
    if not db_path.is_symlink():
        return db_path
    try:
        target = db_path.resolve(strict=False)
    except (RuntimeError, OSError) as exc:  # a loop of links
        raise PipelineError(f"{db_path}: symbolic link cannot be followed ({exc})") from exc
    if target.exists() and not target.is_file():
        raise PipelineError(f"{db_path}: a symbolic link to {target}, which is not a "
                            "warehouse file (a directory or special file)")
    if not target.parent.is_dir():
        # building there would create it, e.g. on the root disk under an unmounted one
        raise PipelineError(f"{db_path}: a symbolic link to {target}, whose directory does "
                            "not exist (is its disk mounted?)")
    return target


def check_warehouse_path(db_path: Path) -> None:
    """Check that ``db_path`` is free or holds a DuckDB database, before a job builds
    over it: a directory or another kind of file there is bad ``--db`` input, named in
    one line (DuckDB's own error would come only once the build copies it).

    Raises
    ------
    PipelineError
        ``db_path`` is a directory, cannot be read, or is not a DuckDB database file.
    """
    db_path = Path(db_path)
    if not db_path.exists():
        return
    if not db_path.is_file():
        raise PipelineError(f"{db_path}: not a warehouse file (a directory or special file)")
    try:
        with open(db_path, "rb") as fh:
            head = fh.read(12)
    except OSError as exc:
        raise PipelineError(f"{db_path}: warehouse file cannot be read "
                            f"({exc.strerror or exc})") from exc
    if head[8:12] != DUCKDB_MAGIC:
        raise PipelineError(f"{db_path}: not a DuckDB database file; move it away or give "
                            "another --db")


def _split_cols(args: str) -> list[str]:
    return [c.strip() for c in args.split(",") if c.strip()]


@dataclass(frozen=True)
class SqlModel:
    """A parsed SQL model file."""

    path: Path
    name: str
    schema: str
    materialized: str
    description: str
    columns: Mapping[str, str]
    checks: tuple[Check, ...]
    body: str

    @property
    def relation(self) -> str:
        return f"{self.schema}.{self.name}"


_HEADER = re.compile(r"^--\s*(model|materialized|schema|description|column\s+\w+|check)\s*:\s*(.*)$")
_CHECK = re.compile(r"^(\w+)\((.*)\)\s*$")


def parse_model(path: Path) -> SqlModel:
    """Parse a SQL model file's header declarations and body.

    Raises
    ------
    ValueError
        A malformed check declaration or materialization.
    """
    meta: dict[str, str] = {}
    columns: dict[str, str] = {}
    checks: list[Check] = []
    body_lines: list[str] = []
    for line in path.read_text().splitlines():
        m = _HEADER.match(line.strip())
        if not m:
            body_lines.append(line)
            continue
        key, value = m.group(1), m.group(2).strip()
        if key.startswith("column"):
            columns[key.split()[1]] = value
        elif key == "check":
            cm = _CHECK.match(value)
            if not cm:
                raise ValueError(f"{path.name}: malformed check '{value}'")
            checks.append(Check(cm.group(1), cm.group(2)))
        elif key == "description" and "description" in meta:
            meta[key] += " " + value
        else:
            meta[key] = value
    materialized = meta.get("materialized", "table")
    if materialized not in {"table", "view"}:
        raise ValueError(f"{path.name}: materialized must be table or view")
    return SqlModel(path=path, name=meta.get("model", path.stem), schema=meta.get("schema", "main"),
                    materialized=materialized, description=meta.get("description", ""),
                    columns=columns, checks=tuple(checks), body="\n".join(body_lines).strip())


def connect(db_path: Path | str, settings: DuckDBSettings, read_only: bool = False):
    """A DuckDB connection with the job's resource limits and UTC time zone.

    Parameters
    ----------
    db_path : database file (``:memory:`` for tests).
    settings : memory_limit, threads and temp_directory to apply.
    read_only : open the file read-only (report stage, analysts).
    """
    con = duckdb.connect(str(db_path), read_only=read_only)
    temp_dir = settings.temp_directory or (
        str(Path(db_path).parent / "duckdb_tmp") if str(db_path) != ":memory:" else "")
    con.execute(f"SET memory_limit = '{settings.memory_limit}'")
    con.execute(f"SET threads = {int(settings.threads)}")
    if temp_dir:
        con.execute(f"SET temp_directory = '{temp_dir}'")
    con.execute("SET TimeZone = 'UTC'")
    con.execute("SET preserve_insertion_order = true")
    con.execute("SET enable_progress_bar = false")  # the jobs show their own progress
    return con


def set_variables(con, variables: Mapping[str, object]) -> None:
    """Expose parameters to SQL as ``getvariable('name')``."""
    for name, value in variables.items():
        if isinstance(value, str):
            con.execute(f"SET VARIABLE {name} = ?", [value])
        else:
            con.execute(f"SET VARIABLE {name} = {float(value)!r}")


def quote_literal(text: str) -> str:
    """A SQL string literal."""
    return "'" + str(text).replace("'", "''") + "'"


GLOB_CHARACTERS = "[*?"
"""Characters DuckDB's file readers take as a glob pattern in a path."""


def path_literal(path) -> str:
    """A file path as a SQL literal for DuckDB's readers (``read_csv``, ``read_parquet``):
    glob characters escaped as one-character classes (``[`` -> ``[[]``), so the path names
    exactly that file, however it is spelled (``filename`` still reports the real path)."""
    text = "".join(f"[{c}]" if c in GLOB_CHARACTERS else c for c in str(path))
    return quote_literal(text)


def _drop_other_kind(con, model: SqlModel, kind: str) -> None:
    """Drop a relation named like ``model`` but of the other kind (a table where the model
    is a view, or the reverse): ``CREATE OR REPLACE`` cannot turn one into the other, so a
    warehouse built by a version that materialised the model differently would otherwise
    fail every later build."""
    row = con.execute("SELECT table_type FROM information_schema.tables WHERE table_catalog "
                      "= current_database() AND table_schema = ? AND table_name = ?",
                      [model.schema, model.name]).fetchone()
    if row is None:
        return
    existing = "VIEW" if row[0] == "VIEW" else "TABLE"
    if existing != kind:
        con.execute(f"DROP {existing} {model.relation}")


def run_model(con, model: SqlModel) -> int:
    """Build one model, run its checks and attach its comments; return its row count.

    Raises
    ------
    CheckFailed
        A declared check found violating rows.
    PipelineError
        The SQL failed (message names the model file).
    """
    con.execute(f"CREATE SCHEMA IF NOT EXISTS {model.schema}")
    kind = "VIEW" if model.materialized == "view" else "TABLE"
    _drop_other_kind(con, model, kind)
    try:
        con.execute(f"CREATE OR REPLACE {kind} {model.relation} AS\n{model.body}")
    except duckdb.Error as exc:
        first = str(exc).strip().splitlines()[0]
        kind = ResourceError if out_of_resources(exc) else PipelineError
        raise kind(f"{_model_file(model)}: {first}") from exc
    for check in model.checks:
        if (check.kind == "unique" and model.materialized == "table"
                and _unique_in_scan_order(con, model.relation, check.args)):
            continue
        sql = check.failing_rows_sql(model.relation)
        bad = con.execute(f"SELECT * FROM ({sql}) LIMIT 3").fetchall()
        if bad:
            raise CheckFailed(f"check {check} failed on {model.relation} "
                              f"({_model_file(model)}); e.g. {bad[0]}")
    comment_model(con, model)
    if model.materialized == "view":
        return -1
    return con.execute(f"SELECT count(*) FROM {model.relation}").fetchall()[0][0]


def unreadable_input(exc: BaseException) -> str | None:
    """The one-line bad-input message for DuckDB's CSV reader meeting a byte that is not
    UTF-8 past the part of the file the header check decodes (only inputs are read as
    CSV), or None for any other error. (An input without read permission is found when
    every input is hashed first, :func:`pipeline.ingest.digest_and_lines`.)"""
    import re

    text = str(exc)
    if isinstance(exc, duckdb.InvalidInputException) and "Invalid unicode" in text:
        file = re.search(r"^\s*file = (.+)$", text, re.MULTILINE)
        line = re.search(r"CSV Error on Line: (\d+)", text)
        if file:
            return (f"{file.group(1).strip()}: "
                    + (f"line {line.group(1)}: " if line else "")
                    + "not a UTF-8 text CSV file (a byte sequence that is not UTF-8)")
    return None


def out_of_resources(exc: BaseException) -> bool:
    """Whether an error (DuckDB's, or an OS write's) says the machine ran out of memory
    or disk space."""
    import errno

    text = str(exc)
    return isinstance(exc, (duckdb.OutOfMemoryException, MemoryError)) or (
        isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)) or (
        isinstance(exc, duckdb.IOException)
        and any(s in text for s in ("No space left on device", "Disk quota exceeded")))


def _unique_in_scan_order(con, relation: str, args: str) -> bool:
    """True when the rows of ``relation`` strictly increase in the ``unique`` check's columns
    in the order a scan returns them: then no two rows share them (a streaming pass; a
    model ending in ORDER BY of its key passes this way without grouping every row).

    False says nothing: the check then runs as declared.
    """
    key = f"row({', '.join(_split_cols(args))})"
    cur = con.execute(f"SELECT count(*) FROM (SELECT {key} AS k, lag({key}) OVER () AS p "
                      f"FROM {relation}) WHERE p IS NOT NULL AND NOT coalesce(k > p, false)")
    return cur.fetchall()[0][0] == 0


def _model_file(model: SqlModel) -> str:
    try:
        return f"sql/{model.path.relative_to(SQL_DIR)}"
    except ValueError:
        return str(model.path)


def comment_model(con, model: SqlModel) -> None:
    """``COMMENT ON`` the model's table and its documented columns."""
    kind = "VIEW" if model.materialized == "view" else "TABLE"
    if model.description:
        con.execute(f"COMMENT ON {kind} {model.relation} IS {quote_literal(model.description)}")
    for column, text in model.columns.items():
        con.execute(f"COMMENT ON COLUMN {model.relation}.{column} IS {quote_literal(text)}")


def quote_ident(name: str) -> str:
    """A SQL identifier, double-quoted (so reserved words such as ``case`` work)."""
    return name if name.startswith('"') else '"' + name.replace('"', '""') + '"'


def comment_table(con, table: str, description: str, columns: Mapping[str, str]) -> None:
    """``COMMENT ON`` a table written from Python and its columns."""
    con.execute(f"COMMENT ON TABLE {table} IS {quote_literal(description)}")
    for column, text in columns.items():
        con.execute(f"COMMENT ON COLUMN {table}.{quote_ident(column)} IS {quote_literal(text)}")


def write_frame(con, name: str, frame, ddl: str, description: str,
                docs: Mapping[str, str]) -> None:
    """Create ``main.<name>`` with the explicit column types ``ddl``, insert ``frame``
    (a pandas DataFrame, by column name) and document table and columns."""
    con.execute(f"CREATE OR REPLACE TABLE main.{name} ({ddl})")
    if len(frame):
        con.register("frame_df", frame)
        cols = ", ".join(quote_ident(str(c)) for c in frame.columns)
        con.execute(f"INSERT INTO main.{name} ({cols}) SELECT {cols} FROM frame_df")
        con.unregister("frame_df")
    comment_table(con, f"main.{name}", description, docs)


@dataclass
class Build:
    """A warehouse under construction in a temporary file."""

    final_path: Path
    temp_path: Path
    con: object = field(repr=False)


@contextmanager
def atomic_build(db_path: Path, settings: DuckDBSettings, keep_existing: bool = True
                 ) -> Iterator[Build]:
    """Build the warehouse in a temporary file; swap it into place only on success.

    Builds of one warehouse are serialised by an exclusive lock on ``<db>.lock``. The
    temporary file starts as a copy of the current warehouse when ``keep_existing``
    (so one job's tables survive another job's run). On any exception the temporary file
    is removed and the previous warehouse is left untouched. ``os.replace`` makes the
    swap atomic: a reader sees either the old or the new file, never a half-built one.
    """
    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    with open(db_path.with_name(db_path.name + ".lock"), "w") as lock:
        # one build at a time: a second job waits, then builds on the first one's result
        fcntl.flock(lock, fcntl.LOCK_EX)
        with _atomic_build_locked(db_path, settings, keep_existing) as build:
            yield build


@contextmanager
def _atomic_build_locked(db_path: Path, settings: DuckDBSettings, keep_existing: bool
                         ) -> Iterator[Build]:
    temp_path = db_path.with_name(f".{db_path.name}.building-{os.getpid()}")
    # under the lock no other build of this warehouse runs: any temporary file is a killed
    # build's (a full copy of the warehouse, left behind by SIGKILL or a power cut)
    import glob

    for orphan in db_path.parent.glob(f".{glob.escape(db_path.name)}.building-*"):
        orphan.unlink(missing_ok=True)
    if keep_existing and db_path.exists():
        shutil.copyfile(db_path, temp_path)
    con = connect(temp_path, settings)
    build = Build(final_path=db_path, temp_path=temp_path, con=con)
    try:
        yield build
        con.execute("DROP SCHEMA IF EXISTS build CASCADE")
        con.execute("CHECKPOINT")
        con.close()
        os.replace(temp_path, db_path)
    except BaseException:
        try:
            con.close()
        finally:
            _remove_db_files(temp_path)
        raise


def _remove_db_files(path: Path) -> None:
    for p in (path, path.with_name(path.name + ".wal")):
        p.unlink(missing_ok=True)


def first_row(cursor):
    """The first row of a result (or None), consuming the whole result."""
    rows = cursor.fetchall()
    return rows[0] if rows else None
