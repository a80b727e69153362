"""The content-addressed store of cleaned components (``data_clean/calibration_cache/``).

Each raw file is parsed and cleaned once per content: the result of a *component* (the
files whose trips overlap, nearly always one file) is kept under a key made of its files'
keys, which are made of their content hashes, their names, the code and the parameters.

Layout:

- ``clean-<hash>.parquet``: the clean rows of the components cleaned together in one
  batch (column ``component`` says whose), ordered by component, bus, trip, time;
- ``rejects-<hash>.parquet``: their quarantined rows;
- ``<component key>.json``: the component's files (rows, trips), its trips' extents and
  its lag-scan moments, and which batch files hold its rows.

- ``build-<hash of a warehouse's path>.json``: the batches the last two builds of that
  warehouse read (:func:`keep_previous_build`; the study store has the same records).
- ``fitmoments-<key>.npz``: a batch file's fit moments under the lags and splits of the
  last build (:func:`pipeline.fit_pass.fit_moment_groups`, which also removes those of
  other keys).

Readers take a component's rows by its key, so rows of a changed file are simply never
read again; :func:`prune` removes the batch files (and their entries) that no build a
warehouse may still be reading uses.
"""

from __future__ import annotations

import base64
import fcntl
import hashlib
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import clean

CACHE_DIRNAME = "calibration_cache"


@dataclass(frozen=True)
class ComponentEntry:
    """What the store keeps of one cleaned component (all but the rows themselves)."""

    key: str
    files: tuple[dict, ...]
    """Per raw file: ``key``, ``source_file``, ``raw_rows``, ``clean_rows``,
    ``rejected_rows``, ``trip_keys`` ([bus_id, trip_id] of its usable rows)."""
    clean_batch: str
    rejects_batch: str
    trips: tuple[tuple, ...]
    """(bus_id, trip_id, n_samples, t0_s, t1_s) per trip."""
    lag_moments: dict
    """bus_id -> trip_id -> array (max_lag + 1, 6): per lag 0..max_lag, the moments of
    :func:`pipeline.clean.lag_scan_moments` (NaN where the trip has no pair at the lag; per
    trip, so the lag scan can use the calibration trips alone)."""
    catalog: dict
    """bus_id -> digest of the catalog row the cleaning used (the entry is stale when the
    catalog row of one of its buses changes)."""


def component_key(file_keys: list[str]) -> str:
    """Key of a component from its files' keys (order-free)."""
    return hashlib.sha256("|".join(sorted(file_keys)).encode()).hexdigest()[:40]


def batch_name(prefix: str, parts: list[str]) -> str:
    """File name of a batch: a digest of what decides its content (its components' keys and
    the catalog rows they were cleaned with)."""
    digest = hashlib.sha256("|".join(parts).encode()).hexdigest()[:24]
    return f"{prefix}-{digest}.parquet"


def encode_moments(table: np.ndarray) -> str:
    """JSON form of a trip's lag moments: base64 of the float64 values, little-endian (exact;
    decimal floats made reading a 100M-row fleet's entries take seconds)."""
    return base64.b64encode(np.ascontiguousarray(table, dtype="<f8").tobytes()).decode("ascii")


def decode_moments(text: str) -> np.ndarray:
    """Inverse of :func:`encode_moments` (the lag moments, one row per lag)."""
    values = np.frombuffer(base64.b64decode(text, validate=True), dtype="<f8")
    return values.reshape(-1, len(clean.LAG_MOMENT_FIELDS)).astype(float)


def write_entry(cache_dir: Path, entry: ComponentEntry) -> None:
    """Store an entry (written to a temporary name, then renamed)."""
    payload = {"key": entry.key, "files": list(entry.files), "clean_batch": entry.clean_batch,
               "rejects_batch": entry.rejects_batch, "trips": [list(t) for t in entry.trips],
               "lag_moments": {bus: {trip: encode_moments(m) for trip, m in per_trip.items()}
                               for bus, per_trip in entry.lag_moments.items()},
               "catalog": entry.catalog}
    tmp = cache_dir / f".{entry.key}.json.tmp"
    tmp.write_text(json.dumps(payload, sort_keys=True))
    tmp.replace(cache_dir / f"{entry.key}.json")


def read_entry(path: Path, lag_rows: int | None = None) -> ComponentEntry | None:
    """The entry stored at ``path``, or None when it cannot be read, is not the entry of
    its file name, one of its batch files is gone, or its trips' lag moments do not all
    have ``lag_rows`` rows (given; else one common number of rows, at least one): a damaged
    entry makes its files be cleaned again, never a wrong or failing lag scan."""
    try:
        raw = json.loads(path.read_text())
        entry = ComponentEntry(key=raw["key"], files=tuple(raw["files"]),
                               clean_batch=raw["clean_batch"],
                               rejects_batch=raw["rejects_batch"],
                               trips=tuple(tuple(t) for t in raw["trips"]),
                               lag_moments={bus: {trip: decode_moments(m)
                                                  for trip, m in per_trip.items()}
                                            for bus, per_trip in raw["lag_moments"].items()},
                               catalog=dict(raw["catalog"]))
        shapes = {m.shape for per_trip in entry.lag_moments.values() for m in per_trip.values()}
        if (entry.key != path.stem or not entry.clean_batch.startswith("clean-")
                or not entry.rejects_batch.startswith("rejects-")
                or (lag_rows is not None and shapes - {(lag_rows, len(clean.LAG_MOMENT_FIELDS))})
                or len(shapes) > 1 or any(rows < 1 for rows, _ in shapes)
                or not ((path.parent / entry.clean_batch).exists()
                        and (path.parent / entry.rejects_batch).exists())):
            return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return entry


def entry_paths(cache_dir: Path) -> list[Path]:
    """The store's entry files (``<component key>.json``; not the build records)."""
    return [p for p in cache_dir.glob("*.json") if not p.name.startswith("build-")]


def load_entries(cache_dir: Path, catalog: dict[str, str] | None = None,
                 lag_rows: int | None = None) -> dict[str, ComponentEntry]:
    """Every readable entry whose batch files exist (and, given ``catalog`` (bus_id ->
    row digest), whose buses' catalog rows are unchanged; given ``lag_rows``, whose lag
    moments have that many rows: see :func:`read_entry`), by component key."""
    out = {}
    if not cache_dir.is_dir():
        return out
    for path in entry_paths(cache_dir):
        entry = read_entry(path, lag_rows)
        if entry is None:
            continue
        if catalog is not None and any(catalog.get(b) != d for b, d in entry.catalog.items()):
            continue
        out[entry.key] = entry
    return out


LEGACY_RECORD = "previous_build.list"
"""The single record of earlier versions (one per store, shared by every warehouse)."""


def build_record(store_dir: Path, db_path: Path) -> Path:
    """Where the warehouse ``db_path`` records the batches its builds read: one record per
    warehouse, so that warehouses sharing a store (one directory) never prune each other's
    batches."""
    digest = hashlib.sha256(str(Path(db_path).resolve()).encode()).hexdigest()[:16]
    return store_dir / f"build-{digest}.json"


def _read_record(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def last_build_batches(store_dir: Path, db_path: Path) -> list[str] | None:
    """The batches the last build of ``db_path`` read (None when it recorded none)."""
    batches = _read_record(build_record(store_dir, db_path)).get("batches")
    return list(batches) if isinstance(batches, list) else None


def last_build_present(store_dir: Path, db_path: Path, files_of=lambda batch: (batch,)
                       ) -> bool:
    """Whether every file of every batch the last build of ``db_path`` read (its view over
    the store) is still in the store; ``files_of`` names a batch's files."""
    names = last_build_batches(store_dir, db_path)
    return names is not None and all((store_dir / f).exists() for b in names
                                     for f in files_of(b))


def keep_previous_build(store_dir: Path, db_path: Path, batches: set[str]) -> set[str]:
    """Record ``batches``, the build of ``db_path`` just made, and return every batch the
    store must keep.

    That is this build's batches, the warehouse's previous build's (read-only readers may
    still be on the previous warehouse: kept one more build), and the last two builds' of
    every other warehouse recorded in the store whose file still exists. Records of
    warehouses that are gone are dropped, so their batches go at this prune.
    """
    record = build_record(store_dir, db_path)
    mine = _read_record(record)
    keep = set(batches) | set(mine.get("batches", []))
    legacy = store_dir / LEGACY_RECORD
    if legacy.exists():  # an earlier version's shared record: honoured once, then dropped
        try:
            keep |= set(json.loads(legacy.read_text()))
        except (OSError, ValueError):
            pass
        legacy.unlink(missing_ok=True)
    for other in sorted(store_dir.glob("build-*.json")):
        if other == record:
            continue
        data = _read_record(other)
        if not data or not Path(str(data.get("warehouse", ""))).exists():
            other.unlink(missing_ok=True)
            continue
        keep |= set(data.get("batches", [])) | set(data.get("previous", []))
    store_dir.mkdir(parents=True, exist_ok=True)
    tmp = record.with_name(f".{record.name}.tmp")
    tmp.write_text(json.dumps({"warehouse": str(Path(db_path).resolve()),
                               "batches": sorted(batches),
                               "previous": sorted(mine.get("batches", []))}))
    tmp.replace(record)
    return keep


def store_lock_path(store_dir: Path) -> Path:
    """The file :func:`store_lock` locks: ``.<store name>.lock`` beside the store."""
    store_dir = Path(store_dir)
    return store_dir.with_name(f".{store_dir.name}.lock")


@contextmanager
def store_lock(store_dir: Path) -> Iterator[None]:
    """Hold a store (calibration or study) exclusively, from a job's first batch written to
    its prune; another job on the same store waits here.

    Warehouses in one folder share the store: without the lock, one's prune could delete
    batches another's running build had written but not yet recorded. Jobs take it
    before their warehouse's own lock (:func:`pipeline.warehouse.atomic_build`) and each
    takes one store only, so no two jobs wait on each other in a cycle. The lock file,
    ``.<store>.lock``, lies beside the store, not in it: deleting the store during a run
    must not hand a second job a fresh, unheld lock.
    """
    path = store_lock_path(store_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def prune(cache_dir: Path, keep: list[ComponentEntry],
          keep_batches: set[str] = frozenset()) -> int:
    """Delete the batch files neither the entries ``keep`` (the build's, already in
    memory) nor ``keep_batches`` (see :func:`keep_previous_build`) use, and the other
    entries whose batch files go (only those are read: at fleet scale reading every entry
    again took seconds).

    Returns the number of batch files removed.
    """
    if not cache_dir.is_dir():
        return 0
    kept = {e.key for e in keep}
    live = set(keep_batches)
    live.update(b for e in keep for b in (e.clean_batch, e.rejects_batch))
    for meta in entry_paths(cache_dir):
        if meta.stem in kept:
            continue
        entry = read_entry(meta)
        if entry is None or entry.clean_batch not in live or entry.rejects_batch not in live:
            meta.unlink(missing_ok=True)
    removed = 0
    for batch in list(cache_dir.glob("clean-*.parquet")) + list(cache_dir.glob("rejects-*.parquet")):
        if batch.name not in live:
            batch.unlink(missing_ok=True)
            removed += 1
    return removed


def components_of(file_trips: dict[str, list]) -> list[list[str]]:
    """Group files whose usable rows share a (bus_id, trip_id): connected components.

    Parameters
    ----------
    file_trips : file key -> list of [bus_id, trip_id].

    Returns
    -------
    Sorted lists of file keys, in a deterministic order.
    """
    parent = {k: k for k in file_trips}

    def find(k: str) -> str:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    owner: dict[tuple, str] = {}
    for key in sorted(file_trips):
        for trip in file_trips[key]:
            t = tuple(trip)
            if t in owner:
                a, b = find(owner[t]), find(key)
                if a != b:
                    parent[max(a, b)] = min(a, b)
            else:
                owner[t] = key
    groups: dict[str, list[str]] = {}
    for key in sorted(file_trips):
        groups.setdefault(find(key), []).append(key)
    return sorted(groups.values())


def name_codes(column) -> tuple[np.ndarray, list]:
    """Dense codes of a (dictionary-encoded or plain) string column and the values they
    stand for (only values that occur)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from pipeline import clean

    if not pa.types.is_dictionary(column.type):
        column = pc.dictionary_encode(column)
    arr = (column.unify_dictionaries().combine_chunks() if isinstance(column, pa.ChunkedArray)
           else column)
    idx = arr.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    names = arr.dictionary.to_pylist()
    used, inv = clean.dense_codes(idx)
    # codes in the order of the names (dictionary order is write order, not sorted)
    order = sorted(range(len(used)), key=lambda i: names[used[i]])
    rank = np.empty(len(used), dtype=np.int64)
    rank[order] = np.arange(len(used))
    return rank[inv], [names[used[i]] for i in order]


def write_batch_file(table, path: Path, dictionary_columns: list[str],
                     statistics_columns: list[str]) -> None:
    """Write a store batch (an Arrow table) as Parquet at ``path``, atomically.

    One dictionary per dictionary column (chunks with different dictionaries make the
    writer fall back to plain strings: 40+ bytes a row); dictionary encoding only for
    ``dictionary_columns`` (few-valued text: on numbers it makes the write slow and the
    file no smaller); lz4; row groups of 2^20 rows; statistics only on
    ``statistics_columns`` (row-group pruning for analysts' filters); ``source_line``
    delta-encoded (consecutive line numbers: 13% off the calibration store and 8% off the
    study store of the 10M-row bench data, the same write time on one batch).
    """
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    table = table.unify_dictionaries()
    names = set(table.schema.names)
    encoding = {"source_line": "DELTA_BINARY_PACKED"} if "source_line" in names else None
    pq.write_table(table, tmp, compression="lz4", row_group_size=1 << 20,
                   use_dictionary=[c for c in dictionary_columns if c in names],
                   write_statistics=[c for c in statistics_columns if c in names],
                   column_encoding=encoding)
    tmp.replace(path)
