"""Passes over the stored clean rows that need whole-fleet results (lags, splits, fits).

Each pass streams the store's clean batch files one at a time (bounded memory) and
returns small results: moments per group for the fits, sums per trip for the metrics, and
the few thousand points the report's figures draw.

Fleet sums never depend on how components were grouped into batches (which changes with
the order files arrived in and with the worker count): partial results are taken per
component, which one batch always holds whole, and pooled in component-key order or added
exactly (``math.fsum``). A store built in steps thus gives a fresh build's bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline import clean
from pipeline import clean_store as store
from pipeline import fuel_model as fm

SPLITS = ("calibration", "validation")
TRIP_SUM_COLUMNS = ("scope", "scope_id", "model", "split", "bus_id", "trip_id", "n", "sy", "sh",
                    "syy", "shh", "syh", "sse", "sae")
FIGURE_SAMPLE_POINTS = 20_000
"""Target number of validation samples per vehicle type drawn in the scatter figures."""
POWER_BIN_KW = 10.0


@dataclass(frozen=True)
class FleetContext:
    """Fleet-wide results the passes need, as lookups."""

    lag_s: dict[str, int]
    """bus_id -> chosen fuel-sensor lag, s."""
    split: dict[tuple[str, str], str]
    """(bus_id, trip_id) -> calibration / validation."""
    vehicle_type: dict[str, str]
    """bus_id -> vehicle type."""
    max_power_kw: dict[str, float] = field(default_factory=dict)
    """bus_id -> the catalog's engine power, kW (the evaluation pass counts the samples
    above it)."""


@dataclass(frozen=True)
class Batch:
    """Clean rows of one stored batch (live components only), as arrays."""

    bus: np.ndarray
    bus_ids: list
    trip: np.ndarray
    """Code of (bus, trip) within the batch."""
    trip_keys: list
    """(bus_id, trip_id) per trip code."""
    t_s: np.ndarray
    fuel_lps: np.ndarray
    aligned_lps: np.ndarray
    """Fuel rate lag_s later (NaN where that sample is missing)."""
    power_kw: np.ndarray
    opmode: np.ndarray
    source_line: np.ndarray | None
    """None unless read (see :func:`read_batch`)."""
    split_code: np.ndarray
    """0 calibration, 1 validation, per row."""
    trip_split: np.ndarray
    """0 calibration, 1 validation, per trip code."""
    component: np.ndarray
    """Code of the component per row."""
    component_keys: list
    """Store key per component code."""
    segment_km: np.ndarray | None = None
    """Per row, its segment's distance (``distance_m``, the trapezoid of speed from the
    segment start) on the segment's last row, km, and 0 elsewhere; None unless read (see
    :func:`read_batch`)."""
    dt_s: np.ndarray | None = None
    """Per row, the time to the next sample of its segment (0 for a segment's last), s;
    None unless the distances are read."""
    segment_first: np.ndarray | None = None
    """Per row, whether it starts its segment; None unless the distances are read."""


COLUMNS = ("component", "bus_id", "trip_id", "segment", "t_s", "fuel_rate_lps", "power_kw",
           "opmode")
"""What every pass reads of the stored clean rows."""


def live_batches(cache_dir: Path, entries: list[store.ComponentEntry]
                 ) -> list[tuple[Path, frozenset]]:
    """The store's clean batch files the live components are in, with their keys, sorted."""
    by_batch: dict[str, set[str]] = {}
    for e in entries:
        by_batch.setdefault(e.clean_batch, set()).add(e.key)
    return [(cache_dir / name, frozenset(keys)) for name, keys in sorted(by_batch.items())]


def live_rows(path: Path, live: frozenset, columns: list[str]):
    """``columns`` (and ``component``) of the rows of live components in a stored batch
    file, as an Arrow table, with the components' dense codes and their keys."""
    import pyarrow as pa

    table = pq.read_table(path, columns=list(dict.fromkeys(["component", *columns])))
    comp_code, comp_keys = store.name_codes(table.column("component"))
    keep = np.array([k in live for k in comp_keys], dtype=bool)
    if not keep.all():
        table = table.filter(pa.array(keep[comp_code]))
        comp_code, comp_keys = store.name_codes(table.column("component"))
    return table, comp_code, comp_keys


def read_batch(path: Path, live: frozenset, ctx: FleetContext, with_lines: bool = False,
               with_distance: bool = False) -> Batch:
    """The live clean rows of one stored batch file, with lag-aligned fuel
    (``source_line`` too when ``with_lines``; each segment's distance and each row's step
    to the next sample of its segment when ``with_distance``)."""
    extra = (["source_line"] if with_lines else []) + (["distance_m"] if with_distance else [])
    table, comp_code, comp_keys = live_rows(path, live, list(COLUMNS) + extra)
    bus, bus_ids = store.name_codes(table.column("bus_id"))
    trip_name, trip_ids = store.name_codes(table.column("trip_id"))
    # rows are stored by component, bus, trip and time: a trip is one run of rows
    trip_start = clean.run_starts(comp_code, bus, trip_name)
    trip = np.cumsum(trip_start) - 1
    firsts = np.flatnonzero(trip_start)
    trip_keys = [(bus_ids[bus[i]], trip_ids[trip_name[i]]) for i in firsts]
    segment = table.column("segment").to_numpy()
    t_s = table.column("t_s").to_numpy()
    fuel = table.column("fuel_rate_lps").to_numpy()
    start = trip_start.copy()
    start[1:] |= segment[1:] != segment[:-1]
    starts = np.flatnonzero(start)
    ends = np.append(starts[1:], len(start))[:len(starts)]
    seg_last = np.repeat(ends - 1, ends - starts)
    lag = np.array([ctx.lag_s[b] for b in bus_ids], dtype=np.int64)[bus]
    split_of_trip = np.array([SPLITS.index(ctx.split[k]) for k in trip_keys], dtype=np.int8)
    segment_km = dt = segment_first = None
    if with_distance:
        segment_first = start
        last = ends - 1  # each segment's last row
        segment_km = np.zeros(len(t_s))
        segment_km[last] = table.column("distance_m").to_numpy()[last] / 1000.0
        dt = np.zeros(len(t_s))
        dt[:-1] = np.diff(t_s)
        dt[last] = 0.0
    return Batch(bus=bus, bus_ids=bus_ids, trip=trip, trip_keys=trip_keys, t_s=t_s,
                 fuel_lps=fuel, aligned_lps=clean.lead_values(fuel, t_s, seg_last, lag),
                 power_kw=table.column("power_kw").to_numpy(),
                 opmode=table.column("opmode").to_numpy().astype(np.int64),
                 source_line=(table.column("source_line").to_numpy() if with_lines else None),
                 split_code=split_of_trip[trip], trip_split=split_of_trip,
                 component=comp_code, component_keys=list(comp_keys), segment_km=segment_km,
                 dt_s=dt, segment_first=segment_first)


def batch_fit_moments(path: Path, live: frozenset, ctx: FleetContext, power_scale_kw: float
                      ) -> dict:
    """Moments of (z, z^2, y) per (bus, split, opmode, component) in one stored batch file
    (per component: a component's moments do not depend on the batch holding it), as
    arrays: ``keys`` (bus_id, split, opmode, component key) and ``n``, ``mean``,
    ``comoment`` (see :func:`fuel_model.grouped_moment_arrays`)."""
    b = read_batch(path, live, ctx)
    ok = ~np.isnan(b.aligned_lps)
    z = np.maximum(b.power_kw[ok], 0.0) / power_scale_kw
    pair, owner = clean.dense_codes(b.component[ok] * len(b.bus_ids) + b.bus[ok])
    group = (owner * 2 + b.split_code[ok]) * 100 + b.opmode[ok]
    codes, n, mean, com = fm.grouped_moment_arrays(group, [z, z * z, b.aligned_lps[ok]])
    comp, bus = np.divmod(pair[codes // 200], len(b.bus_ids))
    keys = [(b.bus_ids[bu], SPLITS[sp], int(mo), b.component_keys[co]) for bu, sp, mo, co in
            zip(bus.tolist(), ((codes // 100) % 2).tolist(), (codes % 100).tolist(),
                comp.tolist(), strict=True)]
    return {"keys": keys, "n": n, "mean": mean, "comoment": com}


FIT_CACHE_PREFIX = "fitmoments-"
"""Store files holding one batch file's fit moments (:func:`batch_fit_moments`), named by
:func:`fit_cache_key`."""
FIT_CODE = ("pipeline/fit_pass.py", "pipeline/fuel_model.py", "pipeline/clean.py",
            "pipeline/clean_store.py")
"""The code :func:`batch_fit_moments` runs (part of every fit cache key)."""


def fit_cache_key(batch_name: str, entries: list[store.ComponentEntry], ctx: FleetContext,
                  power_scale_kw: float, code: str) -> str:
    """Digest of everything :func:`batch_fit_moments` of one batch file depends on: the
    file (its name is a digest of its content), the live components read from it, the lag
    of each of their buses, the split of each of their trips, the power scale, the code
    and NumPy's version (its sums' rounding). A cached result is used only under the same
    key, so it is the one a fresh pass would compute, bit for bit."""
    import json

    from pipeline.provenance import text_sha256

    trips = sorted({(t[0], t[1]) for e in entries for t in e.trips})
    buses = sorted({bus for bus, _ in trips})
    return text_sha256(json.dumps({
        "batch": batch_name, "live": sorted(e.key for e in entries),
        "lags": [[b, int(ctx.lag_s[b])] for b in buses],
        "splits": [[b, t, ctx.split[(b, t)]] for b, t in trips],
        "power_scale_kw": float(power_scale_kw).hex(), "code": code,
        "numpy": np.__version__}))[:32]


def save_fit_moments(path: Path, part: dict) -> None:
    """Write a batch's fit moments (:func:`batch_fit_moments`) to ``path`` atomically."""
    bus, split, mode, comp = (zip(*part["keys"], strict=True) if part["keys"]
                              else ((), (), (), ()))
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, bus=np.array(bus, dtype=str), split=np.array(split, dtype=str),
                 mode=np.array(mode, dtype=np.int64), comp=np.array(comp, dtype=str),
                 n=part["n"], mean=part["mean"], comoment=part["comoment"])
    tmp.replace(path)


def load_fit_moments(path: Path) -> dict | None:
    """A batch's fit moments saved by :func:`save_fit_moments`, or None when the file is
    missing or unreadable (the batch is then read again)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(zip(z["bus"].tolist(), z["split"].tolist(), z["mode"].tolist(),
                            z["comp"].tolist(), strict=True))
            part = {"keys": keys, "n": z["n"], "mean": z["mean"], "comoment": z["comoment"]}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    k = len(keys)
    if (part["n"].shape != (k,) or part["mean"].shape != (k, 3)
            or part["comoment"].shape != (k, 3, 3)):
        return None
    return part


def batch_fit_moments_saved(path: Path, live: frozenset, ctx: FleetContext,
                            power_scale_kw: float, cache_file: Path) -> dict:
    """:func:`batch_fit_moments`, saved to ``cache_file`` for the next run."""
    part = batch_fit_moments(path, live, ctx, power_scale_kw)
    save_fit_moments(cache_file, part)
    return part


def fit_moment_groups(cache_dir: Path, entries: list[store.ComponentEntry], ctx: FleetContext,
                      power_scale_kw: float, map_fn=map, stats: dict | None = None
                      ) -> list[dict]:
    """Moments of (z, z^2, y) per bus, split and operating mode, pooled over the fleet.

    z = max(P, 0) / power_scale_kw; y = lag-aligned fuel rate (L/s), rows where it exists.
    ``map_fn`` maps over the batch files (a process pool's ``map`` runs them in parallel);
    each group's per-component moments are pooled in component-key order, so neither the
    batching nor the order batches finish in changes a bit.

    Each batch file's moments are kept in the store (``fitmoments-<key>.npz``,
    :func:`fit_cache_key`) and reused while the batch, its live components, their buses'
    lags and their trips' splits are unchanged: a run that adds a day of logs reads only
    the new batches and those whose trips it moved across the split (or whose bus's lag it
    changed). Files of other keys are removed (under the store lock the job holds: a
    warehouse sharing the store loses its cache hits, never its results). ``stats``, when
    given, gets ``fit_batches_read`` and ``fit_batches_cached``.

    Returns
    -------
    Records with bus_id, vehicle_type, split, opmode and ``moments``, sorted.
    """
    from pipeline import provenance

    code = provenance.code_hash(FIT_CODE)
    by_batch: dict[str, list[store.ComponentEntry]] = {}
    for e in entries:
        by_batch.setdefault(e.clean_batch, []).append(e)
    jobs = live_batches(cache_dir, entries)
    files = [cache_dir / (FIT_CACHE_PREFIX + fit_cache_key(path.name, by_batch[path.name], ctx,
                                                           power_scale_kw, code) + ".npz")
             for path, _ in jobs]
    batch_parts = [load_fit_moments(f) for f in files]
    todo = [i for i, part in enumerate(batch_parts) if part is None]
    computed = map_fn(batch_fit_moments_saved, [jobs[i][0] for i in todo],
                      [jobs[i][1] for i in todo], [ctx] * len(todo),
                      [power_scale_kw] * len(todo), [files[i] for i in todo])
    for i, part in zip(todo, computed, strict=True):
        batch_parts[i] = part
    keep = {f.name for f in files}
    for stale in cache_dir.glob(f"{FIT_CACHE_PREFIX}*.npz"):
        if stale.name not in keep:
            stale.unlink(missing_ok=True)
    for leftover in cache_dir.glob(f".{FIT_CACHE_PREFIX}*.tmp"):  # a killed run's
        leftover.unlink(missing_ok=True)
    if stats is not None:
        stats["fit_batches_read"] = len(todo)
        stats["fit_batches_cached"] = len(jobs) - len(todo)
    pooled: dict[tuple, list[tuple]] = {}
    for part in batch_parts:
        for i, (bus, split, mode, comp) in enumerate(part["keys"]):
            pooled.setdefault((bus, split, mode), []).append(
                (comp, part["n"][i], part["mean"][i], part["comoment"][i]))
    return [{"bus_id": bus, "vehicle_type": ctx.vehicle_type[bus], "split": split,
             "opmode": mode, "moments": _pool_in_key_order(parts)}
            for (bus, split, mode), parts in sorted(pooled.items())]


def _pool_in_key_order(parts: list[tuple]) -> fm.Moments:
    """The moments of (key, n, mean, comoment) parts pooled in key order (one part:
    itself)."""
    ordered = sorted(parts, key=lambda part: part[0])
    if len(ordered) == 1:
        _, n, mean, com = ordered[0]
        return fm.Moments(n=int(n), mean=mean.copy(), comoment=com.copy())
    return fm.pool_moments(np.array([p[1] for p in ordered]), np.stack([p[2] for p in ordered]),
                           np.stack([p[3] for p in ordered]))


@dataclass(frozen=True)
class Predictor:
    """One fitted model of one scope, as the evaluation pass applies it."""

    scope: str
    scope_id: str
    model: str
    coefficients: tuple[float, float, float] | None
    opmode_means: dict[int, float] | None
    """Operating mode -> mean fuel rate (L/s), key -1 the fallback; None for polynomials."""

    def predict(self, power_kw: np.ndarray, opmode: np.ndarray) -> np.ndarray:
        """Predicted fuel rate, L/s."""
        if self.coefficients is not None:
            return fm.vt_cpfm_fuel_rate_lps(power_kw, *self.coefficients)
        return self.opmode_table()[opmode]

    def opmode_table(self) -> np.ndarray:
        """Mean fuel rate (L/s) indexed by operating mode 0..99 (the fallback where the
        mode had no calibration sample)."""
        table = np.full(100, self.opmode_means[-1])
        for mode, value in self.opmode_means.items():
            if mode >= 0:
                table[mode] = value
        return table


def evaluate(cache_dir: Path, entries: list[store.ComponentEntry], ctx: FleetContext,
             predictors: list[Predictor], example_trips: dict[str, tuple[str, str]],
             sample_every: dict[str, int], map_fn=map) -> dict[str, list[dict]]:
    """One pass: per-trip error sums of every predictor, and the report's figure data.

    Parameters
    ----------
    predictors : every (scope, model) to evaluate.
    example_trips : vehicle type -> (bus_id, trip_id) whose rows the report plots.
    sample_every : vehicle type -> keep validation rows with source_line % k == 0 for the
        scatter figures.
    map_fn : maps over the batch files (see :func:`fit_moment_groups`).

    Returns
    -------
    ``trip_sums`` (columns: per scope, model, split and trip, n and sums of y, yhat, y^2,
    yhat^2, y yhat, squared and absolute errors), ``bins`` (per vehicle type, split and 10 kW
    power bin: n, mean y and mean y - convex yhat, from per-component sums added exactly),
    ``sample`` and ``example`` rows, ``bus_samples`` (per bus: clean samples, those
    with aligned fuel, those with power above ``ctx.max_power_kw``, the highest power),
    ``trip_moments`` and ``trip_operations`` (per trip; :func:`trip_operation_records`).
    """
    jobs = live_batches(cache_dir, entries)
    n = len(jobs)
    trip_sums: list[dict] = []
    bins, sample, example, per_bus, trip_moments, operations = {}, [], [], {}, [], []
    for part in map_fn(batch_evaluation, [p for p, _ in jobs], [k for _, k in jobs],
                       [ctx] * n, [predictors] * n, [example_trips] * n, [sample_every] * n):
        trip_sums.append(part["trip_sums"])
        sample.extend(part["sample"])
        example.extend(part["example"])
        trip_moments.extend(part["trip_moments"])
        operations.extend(part["trip_operations"])
        for key, per_component in part["bins"].items():
            bins.setdefault(key, []).extend(per_component)
        for bus, counts in part["bus_samples"].items():
            per_bus.setdefault(bus, []).append(counts)
    # math.fsum: the correctly rounded sum of the per-component sums, whatever their order
    bin_rows = [{"vehicle_type": vt, "split": split, "power_bin_kw": k,
                 "n": sum(c[0] for c in v),
                 "fuel_mean_lps": math.fsum(c[1] for c in v) / sum(c[0] for c in v),
                 "residual_mean_lps": math.fsum(c[2] for c in v) / sum(c[0] for c in v)}
                for (vt, split, k), v in sorted(bins.items())]
    sums = {k: np.concatenate([t[k] for t in trip_sums]) if trip_sums else np.array([])
            for k in TRIP_SUM_COLUMNS}
    bus_rows = [{"bus_id": bus, "n_clean": sum(c[0] for c in v),
                 "n_aligned_fuel": sum(c[1] for c in v),
                 "n_above_max_power": sum(c[2] for c in v),
                 "power_max_kw": max(c[3] for c in v)} for bus, v in sorted(per_bus.items())]
    return {"trip_sums": sums, "bins": bin_rows, "sample": sample, "example": example,
            "bus_samples": bus_rows,
            "trip_moments": sorted(trip_moments, key=lambda r: (r["bus_id"], r["trip_id"])),
            "trip_operations": sorted(operations, key=lambda r: (r["bus_id"], r["trip_id"]))}


def bus_sample_counts(b: Batch, ok: np.ndarray, max_power_kw: dict[str, float]
                      ) -> dict[str, tuple[int, int, int, float]]:
    """Per bus of a batch: (clean samples, those with aligned fuel (``ok``), those whose
    power exceeds the bus's ``max_power_kw``, the highest power in kW)."""
    k = len(b.bus_ids)
    rated = np.array([max_power_kw.get(x, np.inf) for x in b.bus_ids], dtype=float)
    n = np.bincount(b.bus, minlength=k)
    aligned = np.bincount(b.bus, weights=ok, minlength=k)
    over = np.bincount(b.bus, weights=b.power_kw > rated[b.bus], minlength=k)
    top = np.full(k, -np.inf)
    if len(b.bus):
        # rows come in runs of one bus (stored by component, bus, trip, time)
        runs = np.flatnonzero(np.append(True, b.bus[1:] != b.bus[:-1]))
        np.maximum.at(top, b.bus[runs], np.maximum.reduceat(b.power_kw, runs))
    return {bus: (int(n[i]), int(aligned[i]), int(over[i]), float(top[i]))
            for i, bus in enumerate(b.bus_ids) if n[i] > 0}


def batch_evaluation(path: Path, live: frozenset, ctx: FleetContext,
                     predictors: list[Predictor], example_trips: dict[str, tuple[str, str]],
                     sample_every: dict[str, int]) -> dict:
    """:func:`evaluate`'s work on one stored batch file (``bins``: (vehicle type, split,
    bin) -> [(n, sum y, sum y - yhat)] per component)."""
    by_scope: dict[tuple[str, str], list[Predictor]] = {}
    for p in predictors:
        by_scope.setdefault((p.scope, p.scope_id), []).append(p)
    convex_type = {p.scope_id: p for p in predictors
                   if p.scope == "vehicle_type" and p.model == "convex"}
    bins, sample, example = {}, [], []
    b = read_batch(path, live, ctx, with_lines=True, with_distance=True)
    ok = ~np.isnan(b.aligned_lps)
    type_of_bus = [ctx.vehicle_type[x] for x in b.bus_ids]
    power_sums = trip_power_sums(b, ok)
    trip_sums = trip_error_sums(b, ok, by_scope, type_of_bus, power_sums)
    types = sorted(set(type_of_bus))
    row_type = np.array([types.index(t) for t in type_of_bus], dtype=np.int64)[b.bus] \
        if types else b.bus
    bus_names = np.array(b.bus_ids, dtype=object)
    trip_names = np.array([k[1] for k in b.trip_keys], dtype=object)
    for vt, p in convex_type.items():
        if vt not in types:
            continue
        mine = np.flatnonzero(ok & (row_type == types.index(vt)))
        yhat = p.predict(b.power_kw[mine], b.opmode[mine])
        ibin = np.floor(b.power_kw[mine] / POWER_BIN_KW).astype(np.int64)
        low = int(ibin.min()) if len(ibin) else 0
        width = int(ibin.max()) - low + 1 if len(ibin) else 1
        for split_code, split in enumerate(SPLITS):
            sel = b.split_code[mine] == split_code
            # per (component, bin): bincount adds each group's rows in row order, so a
            # component's sums are those of any batch holding it
            used, inv = clean.dense_codes(b.component[mine][sel] * width + ibin[sel] - low)
            n = np.bincount(inv, minlength=len(used))
            sy = np.bincount(inv, weights=b.aligned_lps[mine][sel], minlength=len(used))
            sr = np.bincount(inv, weights=(b.aligned_lps[mine] - yhat)[sel],
                             minlength=len(used))
            for code, nn, a, r in zip(used, n, sy, sr, strict=True):
                k = (int(code) % width + low) * POWER_BIN_KW + POWER_BIN_KW / 2
                bins.setdefault((vt, split, float(k)), []).append((int(nn), float(a), float(r)))
        keep = mine[(b.split_code[mine] == 1)
                    & (b.source_line[mine] % sample_every.get(vt, 5) == 0)]
        yk = p.predict(b.power_kw[keep], b.opmode[keep])
        sample.extend({"vehicle_type": vt, "bus_id": bus, "trip_id": trip, "t_s": t,
                       "power_kw": pw, "fuel_rate_aligned_lps": y, "predicted_lps": h}
                      for bus, trip, t, pw, y, h in zip(
                          bus_names[b.bus[keep]], trip_names[b.trip[keep]],
                          b.t_s[keep].tolist(), b.power_kw[keep].tolist(),
                          b.aligned_lps[keep].tolist(), yk.tolist(), strict=True))
    wanted = {vt: key for vt, key in example_trips.items()
              if key in b.trip_keys and vt in convex_type}
    if wanted:
        # the example trips' own columns, read only for the batch holding them
        extra = live_rows(path, live, ["speed_kmh", "grade"])[0]
        speed = extra.column("speed_kmh").to_numpy()
        grade = extra.column("grade").to_numpy()
    for vt, key in wanted.items():
        rows = np.flatnonzero(b.trip == b.trip_keys.index(key))
        yhat = convex_type[vt].predict(b.power_kw[rows], b.opmode[rows])
        for i, j in enumerate(rows):
            y = b.aligned_lps[j]
            example.append({"vehicle_type": vt, "bus_id": key[0], "trip_id": key[1],
                            "t_s": float(b.t_s[j]), "speed_kmh": float(speed[j]),
                            "fuel_rate_lps": float(b.fuel_lps[j]),
                            "fuel_rate_aligned_lps": None if np.isnan(y) else float(y),
                            "predicted_lps": float(yhat[i]),
                            "power_kw": float(b.power_kw[j]), "grade": float(grade[j])})
    return {"trip_sums": trip_sums, "bins": bins, "sample": sample, "example": example,
            "bus_samples": bus_sample_counts(b, ok, ctx.max_power_kw),
            "trip_moments": trip_moment_records(b, power_sums),
            "trip_operations": trip_operation_records(b)}


@dataclass(frozen=True)
class TripPowerSums:
    """Per trip of a batch, over its rows with aligned fuel: n and the sums of powers of
    P+ = max(P, 0) (kW) and of y (aligned fuel rate, L/s) that make up the trip's raw
    cross-products of (1, P+, P+^2, y). Each trip's sums run over its rows in stored order,
    so they do not depend on the batch holding the trip. ``p``, ``p2``: P+ and P+^2 per
    row with aligned fuel, which the error sums reuse."""

    p: np.ndarray
    p2: np.ndarray
    starts: np.ndarray
    """Position of each trip's first row among the rows with aligned fuel."""
    trip_code: np.ndarray
    """The batch's trip code of each trip."""
    n: np.ndarray
    sp: np.ndarray
    sp2: np.ndarray
    sp3: np.ndarray
    sp4: np.ndarray
    sy: np.ndarray
    syy: np.ndarray
    syp: np.ndarray
    syp2: np.ndarray


def trip_power_sums(b: Batch, ok: np.ndarray) -> TripPowerSums:
    """:class:`TripPowerSums` of the rows ``ok`` (with aligned fuel) of a batch."""
    rows = np.flatnonzero(ok)
    if len(rows) == 0:
        empty = np.zeros(0)
        return TripPowerSums(empty, empty, np.zeros(0, dtype=np.int64),
                             np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                             *([empty] * 8))
    y = b.aligned_lps[rows]
    trip = b.trip[rows]
    # rows are stored trip by trip: per-trip sums are sums over contiguous runs
    starts = np.flatnonzero(np.append(True, trip[1:] != trip[:-1]))
    p = np.maximum(b.power_kw[rows], 0.0)
    p2 = p * p
    yp = y * p
    return TripPowerSums(
        p=p, p2=p2, starts=starts, trip_code=trip[starts], n=np.diff(np.append(starts, len(rows))),
        sp=np.add.reduceat(p, starts), sp2=np.add.reduceat(p2, starts),
        sp3=np.add.reduceat(p2 * p, starts), sp4=np.add.reduceat(p2 * p2, starts),
        sy=np.add.reduceat(y, starts), syy=np.add.reduceat(y * y, starts),
        syp=np.add.reduceat(yp, starts), syp2=np.add.reduceat(yp * p, starts))


TRIP_OPERATION_COLUMNS = ("bus_id", "trip_id", "split", "n", "time_s", "distance_km",
                          "fuel_l", "idle_s", "idle_fuel_l", "stops")


def trip_operation_records(b: Batch) -> list[dict]:
    """Per trip of a batch, what it did as logged (every clean row, the fuel rate as
    logged): samples, time, distance, fuel, and the time and fuel in the idle operating mode
    (:data:`pipeline.fuel_model.IDLE_OPMODE`: below 1 mph, not braking).

    Time and fuel: left rectangles over each segment, a sample standing for the time to
    the next sample of its segment (``Batch.dt_s``; a segment's last sample, and the gaps
    between segments, count nothing), so time and fuel split exactly into idle and the
    rest. Distance: each segment's ``distance_m`` (the trapezoid of speed the clean rows
    carry), summed, over the same span. Stops: the samples that enter the idle mode from
    another one within a segment (a trip or segment that starts at rest is no stop). Sums
    run over each trip's own contiguous rows in stored order (np.add.reduceat), so they do
    not depend on the batch holding it.
    """
    if b.segment_km is None or b.dt_s is None or b.segment_first is None:
        raise ValueError("trip_operation_records needs a batch read with_distance")
    if len(b.trip) == 0:
        return []
    # trip codes run 0, 1, ... in row order, one run each (rows are stored trip by trip)
    starts = np.flatnonzero(np.append(True, b.trip[1:] != b.trip[:-1]))
    idle = b.opmode == fm.IDLE_OPMODE
    fuel_dt = b.fuel_lps * b.dt_s
    stops = idle & ~b.segment_first
    stops[1:] &= ~idle[:-1]

    def per_trip(values):
        return np.add.reduceat(values, starts).tolist()

    columns = (np.diff(np.append(starts, len(b.trip))).tolist(), per_trip(b.dt_s),
               per_trip(b.segment_km), per_trip(fuel_dt),
               per_trip(np.where(idle, b.dt_s, 0.0)), per_trip(np.where(idle, fuel_dt, 0.0)),
               np.add.reduceat(stops.astype(np.int64), starts).tolist())
    return [dict(zip(TRIP_OPERATION_COLUMNS,
                     (*b.trip_keys[code], SPLITS[int(b.trip_split[code])],
                      *(c[code] for c in columns)), strict=True))
            for code in range(len(starts))]


TRIP_MOMENT_COLUMNS = ("bus_id", "trip_id", "split", "n", "sum_p", "sum_p2", "sum_p3",
                       "sum_p4", "sum_y", "sum_yp", "sum_yp2", "sum_yy")


def trip_moment_records(b: Batch, sums: TripPowerSums) -> list[dict]:
    """One record per trip of the batch: its :class:`TripPowerSums` by name
    (:data:`TRIP_MOMENT_COLUMNS`)."""
    values = zip(sums.trip_code.tolist(), sums.n.tolist(), sums.sp.tolist(), sums.sp2.tolist(),
                 sums.sp3.tolist(), sums.sp4.tolist(), sums.sy.tolist(), sums.syp.tolist(),
                 sums.syp2.tolist(), sums.syy.tolist(), strict=True)
    return [dict(zip(TRIP_MOMENT_COLUMNS, (*b.trip_keys[code], SPLITS[int(b.trip_split[code])],
                                          *rest), strict=True))
            for code, *rest in values]


def trip_error_sums(b: Batch, ok: np.ndarray, by_scope: dict, type_of_bus: list[str],
                    sums: TripPowerSums) -> dict[str, np.ndarray]:
    """Per trip and model (every scope), n and the sums of y, yhat, y^2, yhat^2, y yhat,
    squared and absolute errors over rows with aligned fuel; as columns.

    ``type_of_bus``: the vehicle type of each bus code. For the polynomials, the sums of
    yhat, yhat^2 and y yhat follow exactly from per-trip sums of powers of P+ = max(P, 0)
    (``sums``, shared by every polynomial model); the errors are summed per row, each model
    applied with its own scalar coefficients to each run of rows of one bus. Operating-mode
    models look their means up per row.
    """
    rows = np.flatnonzero(ok)
    if len(rows) == 0:
        return {k: np.array([]) for k in TRIP_SUM_COLUMNS}
    y = b.aligned_lps[rows]
    bus_row = b.bus[rows]
    starts, has = sums.starts, sums.trip_code
    n, s1, s2, s3, s4 = sums.n, sums.sp, sums.sp2, sums.sp3, sums.sp4
    sy, syy, t1, t2 = sums.sy, sums.syy, sums.syp, sums.syp2
    p, p2 = sums.p, sums.p2
    bus_runs = np.flatnonzero(np.append(True, bus_row[1:] != bus_row[:-1]))
    run_ends = np.append(bus_runs[1:], len(rows))
    bus_of_trip = np.array([k[0] for k in b.trip_keys], dtype=object)[has]
    trip_of_trip = np.array([k[1] for k in b.trip_keys], dtype=object)[has]
    split_of_trip = np.array(SPLITS, dtype=object)[b.trip_split[has].astype(int)]
    bus_code_of_trip = b.bus[rows[starts]]
    mode = b.opmode[rows]
    k = len(has)
    h = np.empty_like(y)
    e = np.empty_like(y)
    out: dict[str, list] = {name: [] for name in TRIP_SUM_COLUMNS}
    for scope in ("bus", "vehicle_type"):
        owner = list(b.bus_ids) if scope == "bus" else type_of_bus
        for model in ("convex", "unconstrained", "linear", "opmode"):
            preds = [next((p for p in by_scope.get((scope, o), []) if p.model == model), None)
                     for o in owner]
            # a scope the calibration could not fit (fuel_model_unfitted) has no predictor:
            # its rows are predicted NaN and its trips left out
            fitted = np.array([p is not None for p in preds], dtype=bool)
            if not fitted.any():
                continue
            keep = fitted[bus_code_of_trip]
            if model == "opmode":
                width = next(p for p in preds if p is not None).opmode_table().shape
                table = np.vstack([p.opmode_table() if p is not None else np.full(width, np.nan)
                                   for p in preds])
                np.take(table.ravel(), bus_row * table.shape[1] + mode, out=h)
                np.subtract(y, h, out=e)
                sh = np.add.reduceat(h, starts)
                shh = np.add.reduceat(h * h, starts)
                syh = np.add.reduceat(y * h, starts)
            else:
                coef = np.array([p.coefficients if p is not None else (np.nan,) * 3
                                 for p in preds], dtype=float)
                for s, t in zip(bus_runs, run_ends, strict=True):
                    c0, c1, c2 = coef[bus_row[s]]
                    np.multiply(p2[s:t], c2, out=h[s:t])
                    h[s:t] += c0
                    np.subtract(y[s:t], h[s:t], out=e[s:t])
                    np.multiply(p[s:t], c1, out=h[s:t])
                    e[s:t] -= h[s:t]
                c0, c1, c2 = (coef[bus_code_of_trip, j] for j in range(3))
                sh = c0 * n + c1 * s1 + c2 * s2
                shh = (c0 * c0 * n + 2 * c0 * c1 * s1 + (c1 * c1 + 2 * c0 * c2) * s2
                       + 2 * c1 * c2 * s3 + c2 * c2 * s4)
                syh = c0 * sy + c1 * t1 + c2 * t2
            np.multiply(e, e, out=h)
            sse = np.add.reduceat(h, starts)
            np.abs(e, out=h)
            sae = np.add.reduceat(h, starts)
            for name, value in (
                    ("scope", np.full(k, scope, dtype=object)),
                    ("scope_id", np.array(owner, dtype=object)[bus_code_of_trip]),
                    ("model", np.full(k, model, dtype=object)), ("split", split_of_trip),
                    ("bus_id", bus_of_trip), ("trip_id", trip_of_trip), ("n", n),
                    ("sy", sy), ("sh", sh), ("syy", syy), ("shh", shh),
                    ("syh", syh), ("sse", sse), ("sae", sae)):
                out[name].append(value[keep])
    return {k: (np.concatenate(v) if v else np.array([])) for k, v in out.items()}
