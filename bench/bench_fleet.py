"""Benchmark (not a test): the calibrate and study-report jobs at fleet scale, against floors.

Usage::

    .venv/bin/python bench/bench_fleet.py [--rows 10M] [--work-dir .bench]
        [--formats csv,parquet] [--skip-pandas] [--skip-incremental] [--skip-study]
        [--study-participants N] [--study-hz 60] [--time-budget 600] [--seed N]

``make bench ROWS=10M`` runs it. It generates (once, cached in the work dir) a synthetic bus
fleet of about ``--rows`` 1 Hz samples, written as the same data twice: a CSV-only and a
Parquet-only raw tree, one file per bus and day; and a driving-simulator study of about as
many rows. Then, in one run and each in its own subprocess (so the peak RSS is that
stage's), it times:

- ``floor``: a raw DuckDB scan of the same files (count and sums over every column the
  pipeline reads) with the DuckDB threads / memory limit the pipeline uses;
- ``calibrate``: ``python -m pipeline calibrate --force`` end to end, per format;
- ``pandas+statsmodels``: what a user would write by hand (``read_csv`` of every file,
  per-row power with ``pipeline.physics.vehicle_power_kw``, statsmodels OLS of the
  quadratic per vehicle type and per bus), when the data fits in memory;
- incremental reruns of calibrate (no ``--force``): unchanged, one new day file added,
  one existing file modified;
- the study: a raw scan of the simulator logs and ``python -m pipeline study-report --force``.

It prints a table (stage, rows, wall s, rows/s, peak RSS MiB, ratio to the floor of the
same files, CPU used by the stage and by the rest of the machine) and the jobs' own
per-stage timings, and writes both with the machine description and parameters to
``reports/bench.md``. Everything reported is measured in the run. Stages that no longer fit
in ``--time-budget`` (default 600 s, ``$BENCH_TIME_BUDGET``; 0 = none) are listed as
skipped. See bench/README.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GEN_VERSION = 1
"""Bump when the generated data changes (it is part of the cache key)."""
TRIPS_PER_DAY = 8
POOL_TRIPS = 24
"""Physics-simulated trips per vehicle type; fleet trips are drawn from this pool."""
MAX_BUSES = 50
ROWS_PER_BUS = 200_000
STUDY_NATIVE_HZ = 10
STUDY_BATCH = 50
"""Participants simulated together (the simulator is vectorised over runs)."""
PANDAS_MAX_ROWS = 30_000_000
PANDAS_PROBE_ROWS = 2_000_000
PANDAS_PRIOR_S_PER_ROW = 6e-6
STUDY_PRIOR_S_PER_ROW = 2e-5
"""Rough rates (s per row on a 2-core machine) used only to decide what fits in
``--time-budget`` before a stage has run; never reported as measurements."""
DEFAULT_TIME_BUDGET_S = 600.0
BUS_COLUMNS = {"bus_id": "VARCHAR", "trip_id": "VARCHAR", "timestamp": "VARCHAR",
               "speed_kmh": "DOUBLE", "fuel_rate_lph": "DOUBLE", "latitude": "DOUBLE",
               "longitude": "DOUBLE", "altitude_m": "DOUBLE"}
"""The fleet's file layout (every column is one the pipeline reads)."""


# ------------------------------------------------------------------------------ utils --

def parse_rows(text: str) -> int:
    """'10M', '2m', '500k', '1e6', '1_000_000' -> int."""
    t = str(text).strip().lower().replace("_", "")
    mult = {"k": 1_000, "m": 1_000_000, "g": 1_000_000_000}.get(t[-1:], 1)
    if t[-1:] in "kmg":
        t = t[:-1]
    value = int(float(t) * mult)
    if value < 10_000:
        raise argparse.ArgumentTypeError(f"--rows {text}: need at least 10k rows")
    return value


def human_rows(n: int) -> str:
    if n >= 1_000_000:
        return f"{n / 1e6:.2f}M"
    if n >= 1_000:
        return f"{n / 1e3:.0f}k"
    return str(n)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _key(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:10]


def _tree_bytes(paths) -> int:
    return sum(Path(p).stat().st_size for p in paths)


def machine_info() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            name, _, rest = line.partition(":")
            if name in ("MemTotal", "MemAvailable"):
                mem[name] = int(rest.split()[0]) * 1024
    except OSError:
        pass
    from importlib import metadata

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "not installed"
    try:
        from pipeline.provenance import git_commit
        commit = git_commit()
    except Exception:  # provenance is optional for the bench
        commit = "unknown"
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "host": platform.node(),
        "os": f"{platform.system()} {platform.release()}",
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "cpu": cpu,
        "mem_total_gib": round(mem.get("MemTotal", 0) / 2**30, 1),
        "mem_available_gib": round(mem.get("MemAvailable", 0) / 2**30, 1),
        "load_avg_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        **{name: version(name) for name in ("duckdb", "pyarrow", "pandas", "numpy",
                                            "statsmodels")},
        "git_commit": commit,
    }


def duckdb_settings(job: str) -> dict:
    """threads / memory_limit the job's DuckDB connections use (defaults + config file)."""
    from pipeline.config import CONFIG_DIR, DuckDBSettings
    base = DuckDBSettings()
    out = {"threads": base.threads, "memory_limit": base.memory_limit}
    path = CONFIG_DIR / ("calibration.toml" if job == "calibrate" else "study.toml")
    if path.exists():
        try:
            raw = tomllib.loads(path.read_text()).get("duckdb", {})
        except (OSError, tomllib.TOMLDecodeError):
            raw = {}
        out.update({k: raw[k] for k in ("threads", "memory_limit") if k in raw})
    return out


# ------------------------------------------------------------------- fleet generator --

def _pool(seed: int) -> dict:
    """Trips simulated with the sample generator's physics, per vehicle type."""
    from pipeline.sample_data.bus import BUSES, LOCAL_TZ, simulate_trip, trip_rng
    base = {"diesel": BUSES[0], "hybrid": BUSES[2]}
    start = dt.datetime(2026, 3, 2, 8, tzinfo=LOCAL_TZ)
    pool = {}
    for ti, (vtype, bus) in enumerate(base.items()):
        trips = []
        for k in range(POOL_TRIPS):
            df = simulate_trip(bus, k, trip_rng(seed, 100 + ti, k), start=start)
            trips.append({c: df[c].to_numpy(dtype=float) for c in
                          ("speed_kmh", "fuel_rate_lps", "latitude", "longitude", "altitude_m")})
        pool[vtype] = trips
    return pool


def fleet_buses(n: int):
    """n BusSpecs: alternately the sample's diesel and hybrid bus, new ids."""
    from dataclasses import replace

    from pipeline.sample_data.bus import BUSES
    out = []
    for i in range(n):
        diesel = i % 2 == 0
        base = BUSES[0] if diesel else BUSES[2]
        out.append(replace(base, bus_id=f"{'D' if diesel else 'H'}{i + 1:03d}",
                           description=f"bench fleet bus {i + 1} ({base.vehicle_type})",
                           schedule_offset_min=(7 * i) % 60))
    return out


def _day0_epoch() -> int:
    from pipeline.sample_data.bus import LOCAL_TZ
    return int(dt.datetime(2026, 3, 2, tzinfo=LOCAL_TZ).timestamp())


def bus_day_table(pool: dict, bus, bus_index: int, day: int, seed: int, revision: int = 0):
    """One bus's trips of one day as an Arrow table in the fleet layout."""
    import numpy as np
    import pyarrow as pa

    rng = np.random.default_rng([seed, bus_index, day, revision, 7])
    trips = pool[bus.vehicle_type]
    t = _day0_epoch() + day * 86400 + int(5.5 * 3600) + 60 * bus.schedule_offset_min
    date = (dt.datetime(2026, 3, 2) + dt.timedelta(days=day)).strftime("%Y%m%d")
    parts = {c: [] for c in ("epoch", "speed", "fuel", "lat", "lon", "alt")}
    trip_ids, lengths = [], []
    for k in range(TRIPS_PER_DAY):
        p = trips[int(rng.integers(len(trips)))]
        n = len(p["speed_kmh"])
        parts["epoch"].append(t + np.arange(n, dtype=np.int64))
        t += n + int(rng.integers(300, 1200))
        factor = rng.normal(1.0, 0.02)
        lph = np.round(np.maximum(p["fuel_rate_lps"] * 3600.0 * factor, 0.0) / 0.05) * 0.05
        parts["speed"].append(p["speed_kmh"])
        parts["fuel"].append(lph)
        parts["lat"].append(p["latitude"])
        parts["lon"].append(p["longitude"])
        parts["alt"].append(p["altitude_m"])
        trip_ids.append(f"{bus.bus_id}-{date}-{k + 1}")
        lengths.append(n)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    local = (cat["epoch"] - 5 * 3600).astype("datetime64[s]")
    stamps = np.char.add(np.datetime_as_string(local, unit="s"), "-05:00")
    n = len(local)
    return pa.table({
        "bus_id": pa.array(np.full(n, bus.bus_id)),
        "trip_id": pa.array(np.repeat(np.array(trip_ids), lengths)),
        "timestamp": pa.array(stamps),
        "speed_kmh": pa.array(np.round(cat["speed"], 2) + 0.0),
        "fuel_rate_lph": pa.array(np.round(cat["fuel"], 2) + 0.0),
        "latitude": pa.array(np.round(cat["lat"], 6)),
        "longitude": pa.array(np.round(cat["lon"], 6)),
        "altitude_m": pa.array(np.round(cat["alt"], 1) + 0.0),
    })


def write_table(table, path: Path, fmt: str) -> None:
    """CSV via pyarrow (unquoted, LF) or Parquet (snappy), through a temporary file."""
    import pyarrow.csv as pa_csv
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    if fmt == "csv":
        with open(tmp, "wb") as fh:
            fh.write((",".join(table.column_names) + "\n").encode())
            pa_csv.write_csv(table, fh, pa_csv.WriteOptions(include_header=False,
                                                           quoting_style="none"))
    else:
        pq.write_table(table, tmp, compression="snappy")
    os.replace(tmp, path)


def _marker(path: Path, what: dict) -> None:
    path.write_text(json.dumps({"synthetic": True, "generator": "bench/bench_fleet.py",
                                **what}, indent=2, sort_keys=True) + "\n")


def generate_fleet(work: Path, rows: int, formats: list[str], seed: int) -> dict:
    """The fleet trees (cached): ``<dir>/<fmt>/bus/*``, ``vehicles.csv``, and the
    incremental-stage files ``<dir>/extra/<fmt>/``; returns the DONE.json summary."""
    n_buses = int(min(MAX_BUSES, max(4, rows // ROWS_PER_BUS)))
    params = {"kind": "fleet", "rows": rows, "seed": seed, "version": GEN_VERSION,
              "formats": sorted(formats), "buses": n_buses, "trips_per_day": TRIPS_PER_DAY,
              "pool_trips": POOL_TRIPS}
    out = work / f"fleet-{human_rows(rows)}-{_key(params)}"
    done = out / "DONE.json"
    if done.exists():
        summary = {**json.loads(done.read_text()), "dir": str(out), "cached": True}
        log(f"fleet data: cached in {out} ({summary['rows']:,} rows, {summary['files']} files "
            "per format)")
        return summary
    if out.exists():
        shutil.rmtree(out)
    from pipeline.sample_data.bus import write_vehicles_csv
    t0 = time.perf_counter()
    log(f"fleet data: generating ~{rows:,} rows for {n_buses} buses into {out} ...")
    pool = _pool(seed)
    t_pool = time.perf_counter() - t0
    buses = fleet_buses(n_buses)
    for fmt in formats:
        (out / fmt / "bus").mkdir(parents=True, exist_ok=True)
        write_vehicles_csv(out / fmt / "vehicles.csv", tuple(buses))
    total, files, day = 0, [], 0
    while total < rows:
        for i, bus in enumerate(buses):
            table = bus_day_table(pool, bus, i, day, seed)
            stem = f"{bus.bus_id}-{(dt.date(2026, 3, 2) + dt.timedelta(days=day)):%Y%m%d}"
            for fmt in formats:
                write_table(table, out / fmt / "bus" / f"{stem}.{fmt}", fmt)
            files.append({"stem": stem, "bus_index": i, "day": day, "rows": table.num_rows})
            total += table.num_rows
            if total >= rows:
                break
        day += 1
    # incremental stage: a new day (the next one) of three buses in one file, and a
    # modified version of the first file (same rows, fuel re-drawn)
    import pyarrow as pa
    extra_day = day
    extra = pa.concat_tables([bus_day_table(pool, buses[i], i, extra_day, seed)
                              for i in range(min(3, n_buses))])
    first = files[0]
    modified = bus_day_table(pool, buses[first["bus_index"]], first["bus_index"], first["day"],
                             seed, revision=1)
    extra_stem = f"extra-{(dt.date(2026, 3, 2) + dt.timedelta(days=extra_day)):%Y%m%d}"
    for fmt in formats:
        (out / "extra" / fmt).mkdir(parents=True, exist_ok=True)
        write_table(extra, out / "extra" / fmt / f"{extra_stem}.{fmt}", fmt)
        write_table(modified, out / "extra" / fmt / f"{first['stem']}.{fmt}", fmt)
        _marker(out / fmt / "SAMPLE_DATA.json", {"note": "benchmark fleet", **params})
    sizes = {fmt: _tree_bytes((out / fmt / "bus").iterdir()) for fmt in formats}
    summary = {**params, "rows": total, "files": len(files), "days": day,
               "bytes": sizes, "extra_file": extra_stem, "extra_rows": extra.num_rows,
               "modified_file": first["stem"], "modified_rows": modified.num_rows,
               "pool_seconds": round(t_pool, 2),
               "generate_seconds": round(time.perf_counter() - t0, 2)}
    done.write_text(json.dumps(summary, indent=2) + "\n")
    log(f"fleet data: {total:,} rows, {len(files)} files per format in "
        f"{summary['generate_seconds']:.1f} s (physics pool {t_pool:.1f} s)")
    return {**summary, "dir": str(out)}


# ------------------------------------------------------------------- study generator --

def _resample(log, hz: float):
    """Resample the simulator's ~10 Hz irregular samples of each run to a regular ``hz``.

    Speed, throttle and acceleration are interpolated linearly; distance is carried from
    the previous sample with its speed; the signal phase advances with time (colour
    recomputed from it); intersection, advice and recommended speed are held.
    """
    import numpy as np

    from pipeline.sample_data import simulator as sim
    run = log["run"].to_numpy()
    t = log["t"].to_numpy()
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    ends = np.r_[starts[1:], len(run)]
    span = 1e4  # > any run's duration (MAX_STEPS * 0.12 s)
    key = run * span + t
    n_new = np.floor(t[ends - 1] * hz).astype(int) + 1
    grid_t = np.concatenate([np.arange(k) / hz for k in n_new])
    grid_run = np.repeat(run[starts], n_new)
    j = np.searchsorted(key, grid_run * span + grid_t, side="right") - 1
    last = np.repeat(ends - 1, n_new)
    nxt = np.minimum(j + 1, last)
    gap = t[nxt] - t[j]
    w = np.where(gap > 0, (grid_t - t[j]) / np.where(gap > 0, gap, 1.0), 0.0)
    since = grid_t - t[j]

    def lin(name):
        x = log[name].to_numpy()
        return x[j] + w * (x[nxt] - x[j])

    idx = log["idx"].to_numpy()[j]
    cycle = sim.SIGNAL_CYCLE_S[idx - 1]
    phase = np.mod(log["phase"].to_numpy()[j] + since, cycle)
    green = sim.SIGNAL_GREEN_S[idx - 1]
    color = np.where(phase < green, 0, np.where(phase < green + sim.SIGNAL_YELLOW_S[idx - 1],
                                                1, 2))
    import pandas as pd
    return pd.DataFrame({
        "run": grid_run, "t": grid_t, "idx": idx,
        "d": log["d"].to_numpy()[j] - log["v"].to_numpy()[j] * since,
        "v": lin("v"), "color": color, "phase": phase, "thr": lin("thr"), "acc": lin("acc"),
        "rec": log["rec"].to_numpy()[j], "adv": log["adv"].to_numpy()[j]})


def generate_study(work: Path, target_rows: int | None, participants: int | None, hz: float,
                   seed: int) -> dict:
    """A simulator study (cached): ``simulator/*.csv`` (one file per participant x
    scenario), ``scenarios.csv``, ``surveys/*.csv``; until ``target_rows`` rows or for
    ``participants`` participants."""
    import numpy as np
    import pandas as pd
    import pyarrow as pa
    import pyarrow.csv as pa_csv

    from pipeline.sample_data import simulator as sim
    params = {"kind": "study", "rows": None if participants else target_rows,
              "participants": participants, "hz": hz, "seed": seed, "version": GEN_VERSION,
              "batch": STUDY_BATCH}
    label = f"{participants}p" if participants else human_rows(target_rows)
    out = work / f"study-{label}-{hz:g}hz-{_key(params)}"
    done = out / "DONE.json"
    if done.exists():
        summary = {**json.loads(done.read_text()), "dir": str(out), "cached": True}
        log(f"study data: cached in {out} ({summary['rows']:,} rows, "
            f"{summary['participants']} participants)")
        return summary
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    log(f"study data: generating into {out} ...")
    sim_dir = out / "simulator"
    sim_dir.mkdir(parents=True)
    (out / "surveys").mkdir()
    p = sim.BehaviourParams()
    header = (",".join(sim.LOG_COLUMNS) + "\n").encode()
    options = pa_csv.WriteOptions(include_header=False, quoting_style="none")
    total, n_done, files, batch_no = 0, 0, 0, 0
    while (participants and n_done < participants) or (not participants and total < target_rows):
        if participants:
            size = min(STUDY_BATCH, participants - n_done)
        elif total == 0:  # a small first batch measures the rows per participant
            size = 4
        else:  # then batches sized to end near the target
            size = max(1, min(STUDY_BATCH, math.ceil((target_rows - total) * n_done / total)))
        rng = np.random.default_rng([seed, 11, batch_no])
        drivers = sim._drivers(rng, size, p)
        runs = pd.DataFrame([(i, s) for i in range(size) for s in range(1, 10)],
                            columns=["driver", "scenario"])
        log_df = sim._simulate(rng, runs, drivers, p)
        if hz != STUDY_NATIVE_HZ:
            log_df = _resample(log_df, hz)
        run_of = log_df["run"].to_numpy()
        rec = log_df["rec"].to_numpy()
        pid_of_run = np.array([f"P{n_done + d + 1:04d}" for d in runs["driver"]])
        body = pa.table({
            "participant_id": pid_of_run[run_of],
            "scenario": runs["scenario"].to_numpy()[run_of],
            "time_s": sim._fixed3(log_df["t"].to_numpy()),
            "intersection": log_df["idx"].to_numpy(),
            "distance_to_stopbar_m": sim._fixed3(log_df["d"].to_numpy()),
            "speed_mph": sim._fixed3(log_df["v"].to_numpy() / sim.MPS_PER_MPH),
            "signal_color": sim.COLOR_LABELS[log_df["color"].to_numpy()].astype(str),
            "signal_phase": sim._fixed3(log_df["phase"].to_numpy()),
            "throttle": sim._fixed3(log_df["thr"].to_numpy()),
            "acceleration_mps2": sim._fixed3(log_df["acc"].to_numpy()),
            "recommended_speed_mph": pa.array(np.nan_to_num(rec).astype(np.int64),
                                              mask=np.isnan(rec)),
            "advice": sim.ADVICE_LABELS[log_df["adv"].to_numpy()].astype(str),
        })
        bounds = np.searchsorted(run_of, np.arange(len(runs) + 1))
        for r, (drv, scen) in enumerate(runs.itertuples(index=False)):
            name = f"P{n_done + drv + 1:04d}_S{scen}.csv"
            with open(sim_dir / name, "wb") as fh:
                fh.write(header)
                pa_csv.write_csv(body.slice(bounds[r], bounds[r + 1] - bounds[r]), fh, options)
            files += 1
        total += body.num_rows
        n_done += size
        batch_no += 1
        log(f"  study: {n_done} participants, {total:,} rows")
    rng = np.random.default_rng([seed, 12])
    pids = [f"P{i + 1:04d}" for i in range(n_done)]
    pre = {"participant_id": pids}
    for var, counts in sim.DEMOGRAPHICS.items():
        labels = list(counts)
        prob = np.array(list(counts.values()), dtype=float)
        pre[var] = rng.choice(labels, size=n_done, p=prob / prob.sum()).tolist()
    post = {"participant_id": pids,
            "usefulness_exact_speed": rng.integers(1, 6, n_done),
            "usefulness_speed_change": rng.integers(1, 6, n_done),
            "preferred_guidance": rng.choice(["speed_change_voice", "recommended_speed_voice",
                                              "no_preference"], n_done).tolist(),
            "distraction": rng.integers(1, 6, n_done)}
    for name, table in (("surveys/pre_survey.csv", pa.table(pre)),
                        ("surveys/post_survey.csv", pa.table(post)),
                        ("scenarios.csv", pa.Table.from_pandas(sim.SCENARIOS,
                                                               preserve_index=False))):
        write_table(table, out / name, "csv")
    summary = {**params, "rows": total, "participants": n_done, "files": files,
               "bytes": _tree_bytes(sim_dir.iterdir()),
               "generate_seconds": round(time.perf_counter() - t0, 2)}
    _marker(out / "SIMULATOR_SAMPLE.json", {"note": "benchmark study", **summary})
    done.write_text(json.dumps(summary, indent=2) + "\n")
    log(f"study data: {total:,} rows, {n_done} participants, {files} files in "
        f"{summary['generate_seconds']:.1f} s")
    return {**summary, "dir": str(out)}


# ---------------------------------------------------------------------------- workers --
# Each runs in its own subprocess (``--worker NAME --spec JSON``) and prints one JSON line.

def _duck(spec: dict):
    import duckdb
    return duckdb.connect(":memory:", config={"threads": int(spec["threads"]),
                                              "memory_limit": str(spec["memory_limit"])})


SIM_COLUMNS = {"participant_id": "VARCHAR", "scenario": "BIGINT", "time_s": "DOUBLE",
               "intersection": "BIGINT", "distance_to_stopbar_m": "DOUBLE",
               "speed_mph": "DOUBLE", "signal_color": "VARCHAR", "signal_phase": "DOUBLE",
               "throttle": "DOUBLE", "acceleration_mps2": "DOUBLE",
               "recommended_speed_mph": "BIGINT", "advice": "VARCHAR"}
"""The simulator logs' layout, as the study floor reads it."""


def csv_source(listing: str, types: dict[str, str]) -> str:
    """``read_csv`` of ``listing`` (a DuckDB file pattern or list literal) with the columns
    and types given, no sniffing."""
    from pipeline.warehouse import quote_literal

    cols = "{" + ", ".join(f"{quote_literal(k)}: '{v}'" for k, v in types.items()) + "}"
    return (f"read_csv({listing}, header = true, delim = ',', columns = {cols}, "
            "auto_detect = false)")


def count_scan_sql(source: str, types: dict[str, str]) -> str:
    """The floor's query over ``source``: count, the sum of each numeric column and the
    max of each text column of ``types``."""
    def ident(name: str) -> str:
        return '"' + name.replace('"', '""') + '"'

    aggs = [f"sum({ident(c)})" for c, t in types.items() if t != "VARCHAR"]
    aggs += [f"max({ident(c)})" for c, t in types.items() if t == "VARCHAR"]
    return f"SELECT {', '.join(['count(*)', *aggs])} FROM {source}"


def worker_floor_bus(spec: dict) -> dict:
    from pipeline.warehouse import quote_literal
    pattern = quote_literal(str(Path(spec["tree"]) / "bus" / f"*.{spec['fmt']}"))
    source = (csv_source(pattern, BUS_COLUMNS) if spec["fmt"] == "csv"
              else f"read_parquet({pattern})")
    con = _duck(spec)
    t0 = time.perf_counter()
    row = con.execute(count_scan_sql(source, BUS_COLUMNS)).fetchone()
    return {"rows": int(row[0]), "query_s": round(time.perf_counter() - t0, 3)}


def worker_floor_study(spec: dict) -> dict:
    from pipeline.warehouse import quote_literal
    pattern = quote_literal(str(Path(spec["tree"]) / "simulator" / "*.csv"))
    con = _duck(spec)
    t0 = time.perf_counter()
    row = con.execute(count_scan_sql(csv_source(pattern, SIM_COLUMNS), SIM_COLUMNS)).fetchone()
    return {"rows": int(row[0]), "query_s": round(time.perf_counter() - t0, 3)}


def worker_pandas(spec: dict) -> dict:
    """The by-hand approach: pandas + numpy + statsmodels, everything in memory."""
    import numpy as np
    import pandas as pd
    import statsmodels.api as sm

    from pipeline.physics import Vehicle, vehicle_power_kw
    tree = Path(spec["tree"])
    files = sorted((tree / "bus").glob("*.csv"))
    if spec.get("max_rows"):  # a probe on the first files only
        keep, n = [], 0
        for f in files:
            keep.append(f)
            n += sum(1 for _ in open(f, "rb")) - 1
            if n >= spec["max_rows"]:
                break
        files = keep
    t0 = time.perf_counter()
    df = pd.concat([pd.read_csv(f) for f in files], ignore_index=True)
    df["t"] = pd.to_datetime(df["timestamp"], format="ISO8601", utc=True)
    df = df.sort_values(["bus_id", "trip_id", "t"], ignore_index=True)
    t_read = time.perf_counter() - t0
    secs = (df["t"] - pd.Timestamp("1970-01-01", tz="UTC")).dt.total_seconds().to_numpy()
    v = df["speed_kmh"].to_numpy() / 3.6
    same = np.r_[False, (df["trip_id"].to_numpy()[1:] == df["trip_id"].to_numpy()[:-1])]
    dts = np.where(same, np.r_[np.nan, np.diff(secs)], np.nan)
    accel = np.nan_to_num(np.where(same, np.r_[0.0, np.diff(v)], 0.0) / dts)
    ds = np.where(same, v * np.nan_to_num(dts), 0.0)
    dz = np.where(same, np.r_[0.0, np.diff(df["altitude_m"].to_numpy())], 0.0)
    grade = np.clip(np.where(ds > 1.0, dz / np.where(ds > 1.0, ds, 1.0), 0.0), -0.15, 0.15)
    vehicles = pd.read_csv(tree / "vehicles.csv")
    fields = ("mass_kg", "drag_coefficient", "frontal_area_m2", "cr0", "cr1", "cr2",
              "driveline_efficiency", "altitude_factor", "rotational_mass_factor")
    power = np.empty(len(df))
    codes, uniques = pd.factorize(df["bus_id"])
    for k, bus_id in enumerate(uniques):
        row = vehicles[vehicles["bus_id"] == bus_id].iloc[0]
        veh = Vehicle(**{f: float(row[f]) for f in fields})
        sel = codes == k
        power[sel] = vehicle_power_kw(veh, df["speed_kmh"].to_numpy()[sel], accel[sel],
                                      grade[sel])
    z = np.maximum(power, 0.0)
    fuel = df["fuel_rate_lph"].to_numpy() / 3600.0
    vtype = df["bus_id"].map(dict(zip(vehicles["bus_id"], vehicles["vehicle_type"],
                                      strict=True))).to_numpy()
    fits = {}
    for scope, labels in (("vehicle_type", vtype), ("bus", df["bus_id"].to_numpy())):
        for label in np.unique(labels):
            sel = labels == label
            x = np.column_stack([np.ones(sel.sum()), z[sel], z[sel] ** 2])
            res = sm.OLS(fuel[sel], x).fit()
            fits[f"{scope}:{label}"] = [float(c) for c in res.params]
    return {"rows": int(len(df)), "read_sort_s": round(t_read, 3),
            "total_s": round(time.perf_counter() - t0, 3), "fits": len(fits),
            "a2_by_type": {k: v[2] for k, v in fits.items() if k.startswith("vehicle_type")}}


def worker_generate_fleet(spec: dict) -> dict:
    return generate_fleet(Path(spec["work"]), spec["rows"], spec["formats"], spec["seed"])


def worker_generate_study(spec: dict) -> dict:
    return generate_study(Path(spec["work"]), spec["rows"], spec["participants"], spec["hz"],
                          spec["seed"])


def worker_accuracy(spec: dict) -> dict:
    """The fleet fit against an exact fit on the same rows: for the bus with the fewest
    calibration samples, numpy least squares (QR) on its rows of the view bus_log_clean
    vs the warehouse's per-bus coefficients; and the fuel_model tables of other
    warehouses (the same fleet in another format) compared with this one."""
    import duckdb
    import numpy as np

    con = duckdb.connect(spec["db"], read_only=True)
    bus = con.execute("SELECT bus_id FROM trip_split WHERE split = 'calibration' GROUP BY 1 "
                      "ORDER BY sum(n_samples), bus_id LIMIT 1").fetchall()[0][0]
    rows = con.execute("SELECT power_kw, fuel_rate_aligned_lps FROM bus_log_clean WHERE "
                       "bus_id = ? AND split = 'calibration' AND fuel_rate_aligned_lps IS NOT "
                       "NULL", [bus]).fetchnumpy()
    p = np.maximum(rows["power_kw"], 0.0)
    y = rows["fuel_rate_aligned_lps"]
    design = np.column_stack([np.ones_like(p), p, p * p])
    exact = np.linalg.lstsq(design, y, rcond=None)[0]
    models = {m: np.array(c, dtype=float) for m, *c in con.execute(
        "SELECT model, a0, a1, a2 FROM fuel_model WHERE scope = 'bus' AND scope_id = ? AND "
        "model IN ('unconstrained', 'convex')", [bus]).fetchall()}
    a2 = models["convex"][2]
    exact_convex = np.linalg.lstsq(design[:, :2], y - a2 * p * p, rcond=None)[0]
    rel_unc = float(np.max(np.abs(models["unconstrained"] - exact) / np.abs(exact)))
    rel_cvx = float(np.max(np.abs(models["convex"][:2] - exact_convex) / np.abs(exact_convex)))
    sql = ("SELECT scope, scope_id, model, a0, a1, a2 FROM fuel_model WHERE model <> 'opmode' "
           "ORDER BY scope, scope_id, model")
    table = [list(r) for r in con.execute(sql).fetchall()]
    con.close()
    Path(spec["snapshot_out"]).write_text(json.dumps(table))
    compare = None
    if spec.get("compare_to") and Path(spec["compare_to"]).exists():
        other = json.loads(Path(spec["compare_to"]).read_text())
        if [r[:3] for r in other] == [r[:3] for r in table]:
            rel = [abs(x - y) / abs(y) for r, q in zip(table, other, strict=True)
                   for x, y in zip(r[3:], q[3:], strict=True) if y]
            compare = max(rel) if rel else 0.0
    return {"rows": int(len(y)), "bus": bus, "rel_unconstrained": rel_unc,
            "rel_convex": rel_cvx, "vs_other_format": compare}


WORKERS = {"floor-bus": worker_floor_bus, "floor-study": worker_floor_study,
           "pandas": worker_pandas, "generate-fleet": worker_generate_fleet,
           "generate-study": worker_generate_study, "accuracy": worker_accuracy}


# ---------------------------------------------------------------------------- stages --

@dataclass
class Result:
    stage: str
    rows: int | None
    wall_s: float | None = None
    rss_mib: float | None = None
    floor: str | None = None
    """Key of the floor this stage is compared with."""
    note: str = ""
    ok: bool = True
    timings: dict | None = None
    cores: float | None = None
    """CPU time of the stage's process (and its children) / wall: cores it kept busy."""
    others: float | None = None
    """CPU time the rest of the machine used meanwhile / wall (other jobs' load)."""

    def __post_init__(self):
        if self.wall_s is not None:  # measured just now: take that process's CPU figures
            self.cores, self.others = _LAST_CPU.get("own"), _LAST_CPU.get("other")


_LAST_CPU: dict = {}


def _busy_ticks() -> int | None:
    """Busy CPU time of the whole machine so far, in clock ticks (/proc/stat)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    values = [int(x) for x in fields]
    return sum(values) - values[3] - (values[4] if len(values) > 4 else 0)  # minus idle, iowait


def _last_error(text: str) -> str:
    lines = [ln.strip() for chunk in text.splitlines() for ln in chunk.split("\r")]
    lines = [ln for ln in lines if ln]
    errors = [ln for ln in lines if ln.startswith("error:")]
    return (errors or lines or ["(no output)"])[-1][:300]


def _tree_rss_bytes(root: int) -> int:
    """Resident memory of a process and all its descendants now (/proc), bytes."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            rss[int(entry)] = int(Path(f"/proc/{entry}/statm").read_text().split()[1]) * page
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo.extend(children.get(pid, []))
    return total


def run_proc(cmd: list[str], log_dir: Path, name: str) -> tuple[int, float, float, str, str]:
    """Run ``cmd`` from the project root; (exit code, wall s, peak RSS MiB, stdout, stderr).

    The peak RSS is that of the child's whole process tree (the job and the worker
    processes it starts), summed over the processes and sampled every 0.1 s; it is never
    less than the largest single process's ``ru_maxrss`` (``os.wait4``), which is also
    taken.
    """
    import threading

    out_path, err_path = log_dir / f"{name}.out", log_dir / f"{name}.err"
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        busy0 = _busy_ticks()
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err)
        peak = [0]
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.1):
                peak[0] = max(peak[0], _tree_rss_bytes(proc.pid))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        done.set()
        sampler.join()
        wall = time.perf_counter() - t0
        busy1 = _busy_ticks()
    proc.returncode = os.waitstatus_to_exitcode(status)
    own = usage.ru_utime + usage.ru_stime
    _LAST_CPU.clear()
    _LAST_CPU["own"] = own / wall if wall > 0 else None
    if busy0 is not None and busy1 is not None and wall > 0:
        machine = (busy1 - busy0) / os.sysconf("SC_CLK_TCK")
        _LAST_CPU["other"] = max(machine - own, 0.0) / wall
    rss_mib = max(usage.ru_maxrss / 1024.0, peak[0] / 2 ** 20)
    return (proc.returncode, wall, rss_mib,
            out_path.read_text(errors="replace"), err_path.read_text(errors="replace"))


def run_worker(name: str, spec: dict, log_dir: Path, tag: str):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name,
           "--spec", json.dumps(spec)]
    rc, wall, rss, out, err = run_proc(cmd, log_dir, tag)
    info = {}
    if rc == 0:
        try:
            info = json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            rc = -1
    return rc, wall, rss, info, _last_error(err)


def run_job(args: list[str], timings_path: Path, log_dir: Path, tag: str):
    """``python -m pipeline ARGS``; its per-stage timings when it wrote new ones."""
    before = timings_path.stat().st_mtime_ns if timings_path.exists() else None
    rc, wall, rss, _, err = run_proc([sys.executable, "-m", "pipeline", *args], log_dir, tag)
    timings = None
    if timings_path.exists() and timings_path.stat().st_mtime_ns != before:
        try:
            timings = json.loads(timings_path.read_text())
        except ValueError:
            timings = None
    return rc, wall, rss, timings, _last_error(err)


def stage_study(results: list, name: str, tree: Path, db_dir: Path, rows: int, log_dir: Path,
                force: bool = False) -> Result:
    """``study-report`` on ``tree`` into ``db_dir`` (the store persists there between
    runs), timed; ``rows`` are the rows the run has to clean."""
    log(f"  {name} ...")
    rc, wall, rss, timings, err = run_job(
        ["study-report", "--raw-dir", str(tree), "--db", str(db_dir / "warehouse.duckdb"),
         "--reports-dir", str(db_dir / "reports")] + (["--force"] if force else []),
        db_dir / "study-report_timings.json", log_dir, name.split(",")[0].replace(" ", "-"))
    res = Result(name, rows, wall, rss, "study", timings=timings, ok=rc == 0,
                 note="" if rc == 0 else f"FAILED (exit {rc}): {err}")
    results.append(res)
    log(f"    {wall:.1f} s, {rss:.0f} MiB{'; ' + res.note if res.note else ''}")
    return res


def link_tree(src: Path, dst: Path) -> None:
    """A copy of a raw tree made of hard links (fast); modified files are replaced, never
    written in place, so the cached originals stay intact."""
    for path in sorted(src.rglob("*")):
        target = dst / path.relative_to(src)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, target)
        except OSError:
            shutil.copy2(path, target)


def warm_page_cache(paths) -> tuple[int, float]:
    t0 = time.perf_counter()
    total = 0
    for p in paths:
        with open(p, "rb") as fh:
            while chunk := fh.read(1 << 23):
                total += len(chunk)
    return total, time.perf_counter() - t0


def stage_calibrate(results: list[Result], name: str, tree: Path, db_dir: Path, rows: int,
                    floor: str, log_dir: Path, force: bool) -> Result:
    db = db_dir / "warehouse.duckdb"
    args = ["calibrate", "--raw-dir", str(tree), "--db", str(db), "--reports-dir",
            str(db_dir / "reports")] + (["--force"] if force else [])
    log(f"  {name} ...")
    rc, wall, rss, timings, err = run_job(args, db_dir / "calibrate_timings.json", log_dir,
                                          name.replace(" ", "_").replace("/", "-"))
    res = Result(name, rows, wall, rss, floor, timings=timings, ok=rc == 0)
    if rc != 0:
        res.note = f"FAILED (exit {rc}): {err}"
    elif timings is None:
        res.note = "no new calibrate_timings.json (no-op run)"
    log(f"    {wall:.1f} s, {rss:.0f} MiB{'; ' + res.note if res.note else ''}")
    results.append(res)
    return res


def stage_accuracy(results: list[Result], run: Path, fmt: str, other_fmt: str | None,
                   log_dir: Path) -> None:
    """The fleet fit vs an exact fit on the same rows (and vs the other format's full run,
    same rows in another file format)."""
    spec = {"db": str(run / f"calib-{fmt}" / "warehouse.duckdb"),
            "snapshot_out": str(run / f"fuel_model-{fmt}.json"),
            "compare_to": str(run / f"fuel_model-{other_fmt}.json") if other_fmt else None}
    rc, wall, rss, info, err = run_worker("accuracy", spec, log_dir, f"accuracy-{fmt}")
    if rc == 0:
        note = (f"bus {info['bus']}: max rel. diff. unconstrained "
                f"{info['rel_unconstrained']:.1e}, convex {info['rel_convex']:.1e} "
                "(target <= 1e-9)")
        if info.get("vs_other_format") is not None:
            note += (f"; every fuel_model coefficient vs the {other_fmt} run: max rel. diff. "
                     f"{info['vs_other_format']:.1e}")
    else:
        note = f"FAILED: {err}"
    results.append(Result(f"accuracy ({fmt}): fleet fit vs exact lstsq on the same rows",
                          info.get("rows", 0) if rc == 0 else 0, wall, rss, None, note, rc == 0))
    log(f"  accuracy {fmt}: {note}")


# ------------------------------------------------------------------------------ table --

def _fmt(x, spec: str, dash: str = "–") -> str:
    return dash if x is None else format(x, spec)


def render_table(results: list[Result]) -> str:
    floors = {r.floor: r for r in results if r.stage.startswith("floor") and r.ok and r.wall_s}
    lines = ["| stage | rows | wall s | rows/s | peak RSS MiB | × floor | cores used | "
             "others' cores | notes |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        rate = r.rows / r.wall_s if (r.ok and r.wall_s and r.rows) else None
        base = floors.get(r.floor)
        ratio = r.wall_s / base.wall_s if (r.ok and r.wall_s and base) else None
        lines.append(f"| {r.stage} | {_fmt(r.rows, ',')} | "
                     f"{_fmt(r.wall_s if r.ok else None, '.2f')} | {_fmt(rate, ',.0f')} | "
                     f"{_fmt(r.rss_mib if r.ok else None, ',.0f')} | {_fmt(ratio, '.1f')} | "
                     f"{_fmt(r.cores if r.ok else None, '.2f')} | "
                     f"{_fmt(r.others if r.ok else None, '.2f')} | {r.note.replace('|', '/')} |")
    return "\n".join(lines)


def _is_count(key: str, value) -> bool:
    """Timings files also hold counts (e.g. files_parsed): integers, not seconds."""
    return isinstance(value, int) and not isinstance(value, bool)


def render_timings(results: list[Result]) -> str:
    rows = [r for r in results if r.timings]
    if not rows:
        return "(no job wrote per-stage timings)"
    keys: list[str] = []
    for r in rows:
        for k, v in r.timings.items():
            if k not in keys and k != "total" and not _is_count(k, v):
                keys.append(k)
    known = ["ingest_clean", "lags_split", "fit", "metrics", "warehouse_swap", "sql",
             "analyses", "report"]
    keys = [k for k in known if k in keys] + sorted(k for k in keys if k not in known)
    lines = ["| run | " + " | ".join(keys) + " | total | counts |",
             "|---|" + "---:|" * (len(keys) + 1) + "---|"]
    for r in rows:
        total = r.timings.get("total")

        # the batches' steps are summed over the workers (core-seconds): their share is of
        # the batches' own total, not of the job's wall time
        batch_total = sum(v for k, v in r.timings.items()
                          if k.startswith("batches_") and isinstance(v, int | float))

        def cell(k, total=total, r=r, batch_total=batch_total):
            v = r.timings.get(k)
            if not isinstance(v, int | float):
                return "–" if v is None else str(v)
            whole = batch_total if k.startswith("batches_") else total
            pct = f" ({100 * v / whole:.0f}%)" if isinstance(whole, int | float) and whole else ""
            return f"{v:.2f}{pct}"
        counts = ", ".join(f"{k} {v}" for k, v in r.timings.items() if _is_count(k, v))
        lines.append(f"| {r.stage} | " + " | ".join(cell(k) for k in keys)
                     + f" | {_fmt(total, '.2f')} | {counts} |")
    return "\n".join(lines)


def write_report(path: Path, machine: dict, params: dict, fleet: dict | None,
                 study: dict | None, results: list[Result], wall_total: float) -> None:
    lines = ["# Fleet benchmark (`bench/bench_fleet.py`)", "",
             f"Run {machine['date']}, {wall_total:.0f} s in all. Synthetic data (see "
             "bench/README.md); every figure below was measured in this run.", "",
             "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in machine.items()]
    lines += ["", "## Parameters", ""]
    lines += [f"- {k}: {v}" for k, v in params.items()]
    if fleet:
        lines += [f"- fleet: {fleet['rows']:,} rows, {fleet['buses']} buses, "
                  f"{fleet['files']} files per format ({fleet['days']} days x buses, "
                  f"{TRIPS_PER_DAY} trips/day), bytes {fleet['bytes']}; new-day file "
                  f"{fleet['extra_file']} ({fleet['extra_rows']:,} rows), modified file "
                  f"{fleet['modified_file']} ({fleet['modified_rows']:,} rows)"]
    if study:
        lines += [f"- study: {study['rows']:,} rows, {study['participants']} participants x "
                  f"9 scenarios at {study['hz']:g} Hz, {study['files']} files, "
                  f"{study['bytes']:,} bytes"]
    lines += ["", "## Results", "", "Each stage ran in its own subprocess; wall time includes "
              "interpreter start-up; peak RSS is that of the stage's process tree (the job and its "
              "worker processes, summed, sampled every 0.1 s). × floor = wall / wall of the "
              "raw DuckDB scan of the same files. cores used = the stage's CPU time / wall; "
              "others' cores = CPU time used by everything else on the machine meanwhile / "
              "wall (other jobs competing for the "
              f"{machine['nproc']} CPUs).", "", render_table(results), "",
              "## Where the jobs' time goes (their own timings files, s and % of total)", "",
              render_timings(results), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------- main --

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=parse_rows, default=parse_rows("10M"),
                        help="fleet size in 1 Hz rows (10M, 2M, 500k ...)")
    parser.add_argument("--work-dir", type=Path, default=ROOT / ".bench",
                        help="generated data (cached) and run files (default .bench/)")
    parser.add_argument("--formats", default="csv,parquet", help="csv,parquet or one of them")
    parser.add_argument("--skip-pandas", action="store_true")
    parser.add_argument("--skip-incremental", action="store_true")
    parser.add_argument("--skip-study", action="store_true")
    parser.add_argument("--study-participants", type=int, default=None,
                        help="participants of the study data (default: as many as make "
                             "about --rows rows)")
    parser.add_argument("--study-hz", type=float, default=60.0,
                        help="sample rate of the simulator logs (the simulator's own is "
                             "~10 Hz; other rates are resampled)")
    parser.add_argument("--seed", type=int, default=20261213)
    parser.add_argument("--report", type=Path, default=ROOT / "reports" / "bench.md")
    parser.add_argument("--time-budget", type=float,
                        default=float(os.environ.get("BENCH_TIME_BUDGET",
                                                     DEFAULT_TIME_BUDGET_S)),
                        help="seconds; stages whose estimate no longer fits are skipped and "
                             "listed as such (0: run every stage; default 600 or "
                             "$BENCH_TIME_BUDGET)")
    parser.add_argument("--generate-only", action="store_true",
                        help="generate (or find cached) data and stop")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--spec", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(WORKERS[args.worker](json.loads(args.spec))))
        return 0
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    if not formats or any(f not in ("csv", "parquet") for f in formats):
        parser.error("--formats: csv, parquet or csv,parquet")
    if args.study_participants is not None and args.study_participants < 1:
        parser.error("--study-participants must be >= 1")
    if args.study_hz <= 0:
        parser.error("--study-hz must be > 0")

    started = time.perf_counter()
    work = args.work_dir.resolve()
    work.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    calib_db = duckdb_settings("calibrate")
    study_db = duckdb_settings("study")
    params = {"rows": f"{args.rows:,}", "formats": ",".join(formats), "seed": args.seed,
              "work_dir": str(work), "duckdb (calibrate)": calib_db,
              "duckdb (study)": study_db, "skip_pandas": args.skip_pandas,
              "skip_incremental": args.skip_incremental, "skip_study": args.skip_study,
              "study_participants": args.study_participants or "auto (~rows)",
              "study_hz": args.study_hz,
              "time_budget_s": args.time_budget or "none"}
    log(f"machine: {machine['nproc']} CPUs ({machine['cpu']}), {machine['mem_total_gib']} GiB, "
        f"load {machine['load_avg_1_5_15']}")

    run = work / "run"
    if run.exists():
        shutil.rmtree(run)
    log_dir = run / "logs"
    log_dir.mkdir(parents=True)
    # generation runs in subprocesses: this process stays small, and a child's peak RSS
    # starts from its parent's at fork (Linux keeps the high-water mark across exec)
    results: list[Result] = []
    fleet = _generate(results, "generate-fleet", {"work": str(work), "rows": args.rows,
                                                  "formats": formats, "seed": args.seed},
                      log_dir)
    study = None if args.skip_study else _generate(
        results, "generate-study", {"work": str(work), "rows": args.rows,
                                    "participants": args.study_participants,
                                    "hz": args.study_hz, "seed": args.seed}, log_dir)
    if args.generate_only:
        return 0
    fleet_dir = Path(fleet["dir"])
    study_dir = Path(study["dir"]) if study else None

    inc_fmt = formats[0]
    trees = {fmt: fleet_dir / fmt for fmt in formats}
    if not args.skip_incremental:  # the incremental reruns change files: a linked copy
        link_tree(fleet_dir / inc_fmt, run / f"tree-{inc_fmt}")
        trees[inc_fmt] = run / f"tree-{inc_fmt}"
    all_files = [p for fmt in formats for p in (trees[fmt] / "bus").iterdir()]
    if study_dir:
        all_files += list((study_dir / "simulator").iterdir())
    nbytes, secs = warm_page_cache(all_files)
    log(f"warm-up: read {nbytes / 2**20:,.0f} MiB of inputs in {secs:.2f} s (untimed)")

    rows = fleet["rows"]
    budget = float(args.time_budget)

    def over_budget(name: str, stage_rows: int, estimate: float | None, basis: str) -> bool:
        """Record a skip when the stage's estimate exceeds the time left (budget > 0)."""
        left = budget - (time.perf_counter() - started)
        if not budget or estimate is None or estimate <= left:
            return False
        results.append(Result(name, stage_rows, ok=False, note=(
            f"skipped: time budget (~{estimate:.0f} s estimated from {basis}; "
            f"{max(left, 0):.0f} s of {budget:.0f} s left; --time-budget 0 runs every stage)")))
        log(f"  {name}: skipped (time budget)")
        return True

    log("stages:")
    for fmt in formats:  # a. floors
        rc, wall, rss, info, err = run_worker(
            "floor-bus", {"tree": str(trees[fmt]), "fmt": fmt, **calib_db}, log_dir,
            f"floor-{fmt}")
        ok = rc == 0 and info.get("rows") == rows
        note = (f"query {info['query_s']:.2f} s" if ok else
                f"FAILED: {err}" if rc else f"row count {info.get('rows')} != {rows}")
        results.append(Result(f"floor: DuckDB scan, {fmt}", rows, wall, rss, fmt, note, ok))
        log(f"  floor {fmt}: {wall:.2f} s")

    # b. the full run on the first format
    cold = stage_calibrate(results, f"calibrate --force, {inc_fmt}", trees[inc_fmt],
                           run / f"calib-{inc_fmt}", rows, inc_fmt, log_dir, force=True)
    if cold.ok:
        stage_accuracy(results, run, inc_fmt, None, log_dir)

    # b. the full run on the other format(s), right after the first: the machine's speed
    # drifts over minutes, and this pair is the one compared in seconds
    for fmt in formats[1:]:
        name = f"calibrate --force, {fmt}"
        basis = f"the {inc_fmt} run"
        if not over_budget(name, rows, cold.wall_s if cold.ok else None, basis):
            r = stage_calibrate(results, name, trees[fmt], run / f"calib-{fmt}", rows, fmt,
                                log_dir, force=True)
            if r.ok:
                stage_accuracy(results, run, fmt, inc_fmt if cold.ok else None, log_dir)

    # d. incremental reruns on the same warehouse (the new file first, the edit later)
    inc_db = run / f"calib-{inc_fmt}"
    rows_added = rows + fleet["extra_rows"]
    added = None
    if not args.skip_incremental and not cold.ok:
        results.append(Result(f"calibrate reruns ({inc_fmt})", rows, ok=False,
                              note="skipped: the full run failed"))
    elif not args.skip_incremental:
        stage_calibrate(results, f"calibrate rerun, unchanged ({inc_fmt})", trees[inc_fmt],
                        inc_db, rows, inc_fmt, log_dir, force=False)
        ingest_s = (cold.timings or {}).get("ingest_clean")
        parsed = (cold.timings or {}).get("files_parsed") or fleet["files"]
        estimate = (cold.wall_s - ingest_s * (1 - 1 / parsed)) if ingest_s else cold.wall_s
        name = f"calibrate rerun, +1 new file ({inc_fmt})"
        if not over_budget(name, rows_added, estimate, "the full run minus its parsing"):
            extra_src = fleet_dir / "extra" / inc_fmt / f"{fleet['extra_file']}.{inc_fmt}"
            shutil.copy2(extra_src, trees[inc_fmt] / "bus" / extra_src.name)
            added = stage_calibrate(results, name, trees[inc_fmt], inc_db, rows_added, inc_fmt,
                                    log_dir, force=False)
            added.note = (f"+{fleet['extra_rows']:,} rows in {extra_src.name}; "
                          + added.note).rstrip("; ")

    # c. the by-hand approach
    if not args.skip_pandas:
        name = "pandas+statsmodels, csv"
        if "csv" not in formats:
            results.append(Result(name, rows, ok=False,
                                  note="skipped: needs the csv tree (--formats)"))
        elif rows > PANDAS_MAX_ROWS:
            rc, wall, rss, info, err = run_worker(
                "pandas", {"tree": str(fleet_dir / "csv"), "max_rows": PANDAS_PROBE_ROWS},
                log_dir, "pandas-probe")
            if rc == 0:
                need = rss * rows / info["rows"] / 1024
                note = (f"skipped: would need ~{need:.0f} GiB (peak RSS {rss:,.0f} MiB on "
                        f"a {info['rows']:,}-row probe in this run, scaled by rows)")
                results.append(Result("pandas+statsmodels probe, csv", info["rows"], wall, rss,
                                      None, "probe for the estimate below"))
            else:
                note = f"skipped (probe failed: {err})"
            results.append(Result(name, rows, note=note, ok=False))
        elif not over_budget(name, rows, rows * PANDAS_PRIOR_S_PER_ROW, "a built-in prior rate"):
            log(f"  {name} ...")
            rc, wall, rss, info, err = run_worker("pandas", {"tree": str(fleet_dir / "csv")},
                                                  log_dir, "pandas")
            ok = rc == 0
            note = (f"read+parse+sort {info['read_sort_s']:.1f} s, {info['fits']} OLS fits"
                    if ok else f"FAILED (exit {rc}): {err}")
            results.append(Result(name, rows, wall, rss, "csv", note, ok))
            log(f"    {wall:.1f} s, {rss:.0f} MiB")

    # e. the study
    if study:
        srows = study["rows"]
        rc, wall, rss, info, err = run_worker("floor-study", {"tree": str(study_dir),
                                                              **study_db}, log_dir,
                                              "floor-study")
        ok = rc == 0 and info.get("rows") == srows
        note = (f"query {info['query_s']:.2f} s" if ok else
                f"FAILED: {err}" if rc else f"row count {info.get('rows')} != {srows}")
        results.append(Result("floor: DuckDB scan, simulator csv", srows, wall, rss, "study",
                              note, ok))
        log(f"  floor study: {wall:.2f} s")
        name = "study-report --force"
        if not over_budget(name, srows, srows * STUDY_PRIOR_S_PER_ROW, "a built-in prior rate"):
            db_dir = run / "study"
            # a linked copy without its last participant's files (added back below)
            tree = run / "study-tree"
            link_tree(study_dir, tree)
            sims = sorted((tree / "simulator").iterdir())
            last = sims[-1].name.split("_")[0]
            held = [p for p in sims if p.name.startswith(last + "_")]
            (run / "study-held").mkdir()
            for p in held:
                p.rename(run / "study-held" / p.name)
            held_rows = sum(sum(1 for _ in open(run / "study-held" / p.name, "rb")) - 1
                            for p in held)
            res = stage_study(results, name, tree, db_dir, srows - held_rows, log_dir,
                              force=True)
            if res.ok:
                res.note = (f"all but participant {last} ({len(held)} files, added next); "
                            "store empty").rstrip("; ")
            if not args.skip_incremental and res.ok:
                for p in held:
                    (run / "study-held" / p.name).rename(tree / "simulator" / p.name)
                stage_study(results, f"study-report rerun, +1 participant ({len(held)} files, "
                            f"{held_rows:,} rows)", tree, db_dir, held_rows, log_dir)
                target = sorted((tree / "simulator").iterdir())[len(sims) // 2]
                lines = target.read_bytes().splitlines(keepends=True)
                tmp = target.with_name(f".{target.name}.tmp")
                tmp.write_bytes(b"".join(lines[:-1]))  # its last sample dropped
                os.replace(tmp, target)  # a new inode: the cached original stays intact
                stage_study(results, f"study-report rerun, 1 file modified ({target.name})",
                            tree, db_dir, len(lines) - 2, log_dir)

    # d. an existing file modified
    if not args.skip_incremental and cold.ok:
        name = f"calibrate rerun, 1 file modified ({inc_fmt})"
        estimate = added.wall_s if added and added.ok else cold.wall_s
        if not over_budget(name, rows_added if added else rows, estimate,
                           "the +1-file rerun" if added and added.ok else "the full run"):
            mod_src = fleet_dir / "extra" / inc_fmt / f"{fleet['modified_file']}.{inc_fmt}"
            target = trees[inc_fmt] / "bus" / mod_src.name
            tmp = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(mod_src, tmp)
            os.replace(tmp, target)  # a new inode: the cached original stays intact
            r = stage_calibrate(results, name, trees[inc_fmt], inc_db,
                                rows_added if added else rows, inc_fmt, log_dir, force=False)
            r.note = (f"{mod_src.name} rewritten ({fleet['modified_rows']:,} rows); "
                      + r.note).rstrip("; ")

    wall_total = time.perf_counter() - started
    table, timings = render_table(results), render_timings(results)
    print(f"\nfleet {fleet['rows']:,} rows ({fleet['files']} files per format)"
          + (f"; study {study['rows']:,} rows ({study['participants']} participants, "
             f"{study['hz']:g} Hz)" if study else "")
          + f"; {machine['nproc']} CPUs, {machine['mem_total_gib']} GiB; total {wall_total:.0f} s")
    print(table)
    print("\nper-stage timings of the jobs (s, % of the job's total):")
    print(timings)
    write_report(args.report, machine, params, fleet, study, results, wall_total)
    print(f"\nwritten: {args.report}   logs: {log_dir}")
    return 0


def _generate(results: list[Result], worker: str, spec: dict, log_dir: Path) -> dict:
    """Generate (or find cached) data in a subprocess; a table row when it generated."""
    what = worker.split("-")[1]
    log(f"{what} data ...")
    rc, wall, rss, info, err = run_worker(worker, spec, log_dir, worker)
    if rc != 0:
        raise SystemExit(f"error: generating the {what} data failed: {err} "
                         f"(log: {log_dir / worker}.err)")
    if info.get("cached"):
        log(f"  cached: {info['dir']}")
    else:
        log(f"  generated {info['rows']:,} rows in {wall:.1f} s: {info['dir']}")
        results.append(Result(f"generate {what} data",
                              info["rows"], wall, rss, None, "once; cached for reruns"))
    return info


if __name__ == "__main__":
    sys.exit(main())
