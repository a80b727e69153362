"""Benchmark (not a test): one cleaning batch of each job, step by step, against a count
scan of the same files.

Usage::

    .venv/bin/python bench/batch_costs.py [--rows 100M] [--work-dir .bench]
        [--fleet TREE] [--study TREE] [--files 64] [--start 0] [--rounds 5]
        [--against CHECKOUT] [--report reports/batch_costs.md]

Whole-job timings on this shared 2-CPU machine move by 20% and more between identical
runs (four runs of the same 100M-row calibration took 92.5 to 111.3 s on 2026-12-13), so a
change worth a few percent cannot be seen in them. This script times one batch the way a
cleaning worker runs it (one process, one DuckDB thread, the job's own batch functions and
their per-step seconds), round by round, interleaved with the same files' count scan: the
floor's query (``bench_fleet.count_scan_sql``) over the batch's files only, on one thread.
The count scan is the minimum over the rounds; the steps are those of the round
whose whole batch was fastest. The ratios say how far above reading the bytes
each step of the batch is, which is what a job's ratio to its floor is made of (plus the
job's fixed stages: see bench/README.md, "Where the time goes").

With ``--against CHECKOUT`` (another working tree of the project, e.g. ``git worktree add
/tmp/base main``) it compares the two code versions side by side: each round runs one batch
of each version, each in a fresh process (the order alternating from round to round), and
the table gives both versions' steps and their ratio. Both run in this environment. Run
it against a checkout of the same commit first: that spread (2% in a calm hour, up to 12%
in a busy one on 2026-12-13) is what a ratio has to beat.

The data is the fleet and study that ``bench_fleet.py`` generates and caches (``--rows``
picks the size; run ``bench_fleet.py --rows N --generate-only`` first), or any raw trees
given with ``--fleet`` (a calibration raw dir: ``bus/``, ``vehicles.csv``) and ``--study``
(a study raw dir: ``simulator/``, ``scenarios.csv``, ``surveys/``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_fleet as bf  # noqa: E402  (the floor's query and the cached data's names)

# the pipeline under test: this checkout's, or (a comparison's worker) ``--code DIR``'s;
# bench_fleet put ROOT first and imports no pipeline module at import time
if "--code" in sys.argv[1:-1]:
    sys.path.insert(0, str(Path(sys.argv[sys.argv.index("--code") + 1]).resolve()))

CAL_STEPS = ("read", "stage", "clean", "write")
STUDY_STEPS = ("read", "stage", "clean", "write")


def cached_tree(work: Path, kind: str, rows: int) -> Path | None:
    """The generated tree of ``kind`` ('fleet' or 'study') and size ``rows`` in ``work``
    (of several, e.g. other seeds, the one generated last; the report names it), or None."""
    label = bf.human_rows(rows)
    pattern = f"fleet-{label}-*" if kind == "fleet" else f"study-{label}-*"
    found = []
    for d in work.glob(pattern):
        tree = d / "csv" if kind == "fleet" else d
        if (d / "DONE.json").exists() and (tree / ("bus" if kind == "fleet" else "simulator")
                                           ).is_dir():
            found.append(((d / "DONE.json").stat().st_mtime_ns, str(d), tree))
    return max(found)[2] if found else None


def fastest(samples: list[dict]) -> dict:
    """The steps of the round whose whole batch was fastest (one round's steps, so they
    add up to its batch)."""
    return min(samples, key=lambda s: s["batch"])


# ------------------------------------------------------------------------ calibration --

def calibration_batch(tree: Path, start: int, n_files: int):
    """(a function cleaning the batch into a fresh store and returning its seconds, the
    count-scan queries of its files, its number of raw rows)."""
    from pipeline import calibration as cal
    from pipeline import ingest, ingest_clean
    from pipeline.config import CalibrationParams, DuckDBSettings, load_params
    from pipeline.warehouse import connect, path_literal

    params = load_params(CalibrationParams, None)
    paths = ingest.bus_files(tree)[start:start + n_files]
    if not paths:
        raise SystemExit(f"{tree}/bus: no bus files from index {start}")
    con = connect(":memory:", DuckDBSettings(threads=1, memory_limit="1GB"))
    cal.prepare_connection(con, params, tree / "vehicles.csv")
    hashes, stats = ingest.cached_file_facts(paths, None)
    digest = cal.clean_digest(params)
    files = []
    for p in paths:
        display = str(p.relative_to(tree))
        files.append((ingest.map_bus_file(con, p, display),
                      ingest_clean.file_key(hashes[str(p)], display, digest)))
    # a new file is cleaned as a component of its own first (ingest_clean.ingest_and_clean)
    batch = [[f] for f in files]
    settings = cal.clean_settings(params)
    catalog = ingest_clean.catalog_digests(con)
    rows = sum(stats[str(p)].data_lines for p in paths)
    # the count scan of each layout among the files (as the floor reads the bench fleet:
    # the numbers the pipeline reads as DOUBLE, every other column as text)
    layouts: dict[tuple, list[Path]] = {}
    for bus_file, _ in files:
        if bus_file.fmt != "csv":
            raise SystemExit(f"{bus_file.display}: batch_costs times CSV batches only")
        numeric = {bus_file.mapping[c] for c in ingest.VALUE_COLUMNS if c in bus_file.mapping}
        types = tuple((h, "DOUBLE" if h in numeric else "VARCHAR") for h in bus_file.header)
        layouts.setdefault(types, []).append(bus_file.path)
    scan = [bf.count_scan_sql(bf.csv_source("[" + ", ".join(path_literal(p) for p in group)
                                            + "]", dict(types)), dict(types))
            for types, group in layouts.items()]

    def run() -> dict:
        with tempfile.TemporaryDirectory(prefix="batch-costs-") as store:
            t0 = time.perf_counter()
            out = ingest_clean.clean_batch(con, batch, stats, settings, Path(store), catalog)
            whole = time.perf_counter() - t0
        # (a version before the batches recorded their steps gives the whole batch only)
        return {**getattr(out, "seconds", {}), "batch": whole}

    return run, scan, rows


# ------------------------------------------------------------------------------ study --

def _study_subset(tree: Path, dest: Path, start: int, n_files: int) -> list[Path]:
    """Hard links of the study's catalogs and of ``n_files`` simulator files in ``dest``."""
    from pipeline import study

    sims = study.simulator_files(tree)[start:start + n_files]
    if not sims:
        raise SystemExit(f"{tree}/simulator: no simulator files from index {start}")
    for rel in ["scenarios.csv", *(str(p.relative_to(tree)) for p in
                                   sorted((tree / "surveys").glob("*.csv")))]:
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        _link(tree / rel, dest / rel)
    (dest / "simulator").mkdir()
    for p in sims:
        _link(p, dest / "simulator" / p.name)
    return sims


def _link(src: Path, dst: Path) -> None:
    """A hard link (the same inode: the same page cache), a copy across file systems."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def study_batch(tree: Path, start: int, n_files: int, scratch: Path):
    """As :func:`calibration_batch`, for ``n_files`` simulator files (one batch of the
    study job: ``study_ingest.BATCH_MAX_FILES`` files at most)."""
    from pipeline import ingest, study, study_ingest
    from pipeline.calibration import register_macros
    from pipeline.config import DuckDBSettings
    from pipeline.warehouse import connect, path_literal

    if n_files > study_ingest.BATCH_MAX_FILES:
        raise SystemExit(f"--files {n_files}: a study batch has at most "
                         f"{study_ingest.BATCH_MAX_FILES} files")
    subset = scratch / "study"
    sims = _study_subset(tree, subset, start, n_files)
    params = study.load_study_params(None)
    rows = sum(ingest.cached_file_facts(sims, None)[1][str(p)].data_lines for p in sims)
    listing = "[" + ", ".join(path_literal(p) for p in sims) + "]"
    scan = [bf.count_scan_sql(bf.csv_source(listing, bf.SIM_COLUMNS), bf.SIM_COLUMNS)]

    def run() -> dict:
        # the job's own staging of the catalogs and one batch (no pool: cleaned in this
        # process, on a one-thread connection of its own, as in a worker)
        con = connect(":memory:", DuckDBSettings(threads=1, memory_limit="1GB"))
        register_macros(con)
        timings: dict = {}
        with tempfile.TemporaryDirectory(prefix="batch-costs-") as store:
            study.stage_and_clean(con, study.StudySource(subset, False), params,
                                  store_dir=Path(store), timings=timings)
        con.close()
        steps = {s: timings[f"batches_{s}_s"] for s in STUDY_STEPS
                 if f"batches_{s}_s" in timings}
        return {**steps, "batch": sum(steps.values()) if steps else timings["ingest_clean"]}

    return run, scan, rows


# ----------------------------------------------------------------------------- report --

def scan_seconds(queries: list[str]) -> float:
    """Seconds of the count-scan queries (one per file layout) on one DuckDB thread."""
    import duckdb

    con = duckdb.connect(":memory:", config={"threads": 1, "memory_limit": "1GB"})
    t0 = time.perf_counter()
    for sql in queries:
        try:
            con.execute(sql).fetchall()
        except duckdb.Error as exc:
            first = str(exc).strip().splitlines()[0]
            raise SystemExit(f"batch_costs: the count scan failed ({first}): the floor is "
                             "defined on files DuckDB reads as they are, like the bench "
                             "data") from exc
    out = time.perf_counter() - t0
    con.close()
    return out


def render(job: str, rows: int, scan: float, steps: dict, order: tuple) -> list[str]:
    lines = []
    for step in ("count scan", *(k for k in order if k in steps), "batch"):
        s = scan if step == "count scan" else steps[step]
        lines.append(f"| {job} | {step} | {s:.3f} | {s / scan:.2f} | {rows / s / 1e6:.2f} |")
    rest = steps["batch"] - sum(steps[k] for k in order if k in steps)
    if rest > 0.0005:
        lines.insert(-1, f"| {job} | (between the steps) | {rest:.3f} | {rest / scan:.2f} | – |")
    return lines


def render_pair(job: str, scan: float, this: dict, other: dict, order: tuple) -> list[str]:
    """Rows of the comparison table: each step of both versions, other / this."""
    lines = []
    for step in ("count scan", *order, "batch"):
        a = scan if step == "count scan" else this.get(step)
        b = scan if step == "count scan" else other.get(step)
        cell = lambda x: "–" if x is None else f"{x:.3f}"  # noqa: E731
        ratio = "–" if a is None or b is None else f"{b / a:.3f}"
        lines.append(f"| {job} | {step} | {cell(a)} | {cell(b)} | {ratio} |")
    return lines


def measure(fleet: Path | None, study_tree: Path | None, files: int, start: int,
            rounds: int) -> dict:
    """Per job: its rows, the count scan's seconds and the steps' seconds per round (after
    one untimed warm-up round: the first batch of a process also pays for first use)."""
    with tempfile.TemporaryDirectory(prefix="batch-costs-") as tmp:
        jobs = []
        if fleet is not None:
            jobs.append(("calibration", *calibration_batch(fleet, start, files)))
        if study_tree is not None:
            jobs.append(("study", *study_batch(study_tree, start, files, Path(tmp))))
        out = {name: {"rows": rows, "scan": [], "steps": []} for name, _, _, rows in jobs}
        for r in range(rounds + 1):
            for name, run, scan, _ in jobs:
                seconds, steps = scan_seconds(scan), run()
                if r:
                    out[name]["scan"].append(seconds)
                    out[name]["steps"].append(steps)
    return out


def compare(args, fleet: Path | None, study_tree: Path | None) -> tuple[dict, dict]:
    """Both versions measured round by round, each batch in a fresh process of its own
    version, the order alternating: (this checkout's, the other's)."""
    import json
    import subprocess

    versions = {"this": ROOT, "other": args.against.resolve()}
    got = {v: {} for v in versions}
    with tempfile.TemporaryDirectory(prefix="batch-costs-") as tmp:
        for r in range(args.rounds):
            for v in (("this", "other") if r % 2 == 0 else ("other", "this")):
                out = Path(tmp) / f"{v}-{r}.json"
                cmd = [sys.executable, str(Path(__file__).resolve()), "--code",
                       str(versions[v]), "--rounds", "1", "--files", str(args.files),
                       "--start", str(args.start), "--json", str(out)]
                cmd += ["--fleet", str(fleet)] if fleet else ["--no-fleet"]
                cmd += ["--study", str(study_tree)] if study_tree else ["--no-study"]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
                    raise SystemExit(f"batch_costs: the {v} version ({versions[v]}) failed: "
                                     f"{tail}")
                for job, res in json.loads(out.read_text()).items():
                    acc = got[v].setdefault(job, {"rows": res["rows"], "scan": [],
                                                  "steps": []})
                    acc["scan"] += res["scan"]
                    acc["steps"] += res["steps"]
            bf.log(f"  round {r + 1}/{args.rounds} done")
    return got["this"], got["other"]


def git_version(root: Path) -> str:
    import subprocess

    def git(*a):
        return subprocess.run(["git", "-C", str(root), *a], capture_output=True,
                              text=True).stdout.strip()

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    return commit + ("-dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=bf.parse_rows, default=bf.parse_rows("100M"),
                    help="size of the cached bench data to use (default 100M)")
    ap.add_argument("--work-dir", type=Path, default=ROOT / ".bench")
    ap.add_argument("--fleet", type=Path, help="calibration raw dir (instead of the cache)")
    ap.add_argument("--study", type=Path, help="study raw dir (instead of the cache)")
    ap.add_argument("--no-fleet", action="store_true", help="leave the calibration out")
    ap.add_argument("--no-study", action="store_true", help="leave the study out")
    ap.add_argument("--files", type=int, default=64, help="files per batch (default 64)")
    ap.add_argument("--start", type=int, default=0, help="index of the batch's first file")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--against", type=Path, help="another checkout to compare with")
    ap.add_argument("--report", type=Path, default=ROOT / "reports" / "batch_costs.md")
    ap.add_argument("--code", type=Path, help=argparse.SUPPRESS)  # set before any import
    ap.add_argument("--json", type=Path, help=argparse.SUPPRESS)  # a comparison's worker
    args = ap.parse_args(argv)
    fleet = None if args.no_fleet else (args.fleet or cached_tree(args.work_dir, "fleet",
                                                                  args.rows))
    study_tree = None if args.no_study else (args.study or cached_tree(args.work_dir, "study",
                                                                       args.rows))
    if fleet is None and study_tree is None:
        print(f"batch_costs: no generated data of {bf.human_rows(args.rows)} rows in "
              f"{args.work_dir} (run bench/bench_fleet.py --rows {bf.human_rows(args.rows)} "
              "--generate-only, or give --fleet / --study)", file=sys.stderr)
        return 2
    if args.json:
        import json

        args.json.write_text(json.dumps(measure(fleet, study_tree, args.files, args.start,
                                                args.rounds)))
        return 0
    if args.against is not None and not (args.against / "pipeline").is_dir():
        print(f"batch_costs: --against {args.against}: not a checkout of this project "
              "(no pipeline/)", file=sys.stderr)
        return 2
    this = other = None
    if args.against is None:
        this = measure(fleet, study_tree, args.files, args.start, args.rounds)
    else:
        this, other = compare(args, fleet, study_tree)
    order = {"calibration": CAL_STEPS, "study": STUDY_STEPS}
    if other is None:
        lines = ["| job | step | s | × count scan | M rows/s |", "|---|---|---:|---:|---:|"]
        for name, res in this.items():
            lines += render(name, res["rows"], min(res["scan"]), fastest(res["steps"]),
                            order[name])
        how = (f"{args.rounds} interleaved rounds after a warm-up, one process, one DuckDB "
               "thread: the count scan's minimum, and the steps of the fastest batch")
    else:
        lines = [f"| job | step | this s ({git_version(ROOT)}) | other s "
                 f"({git_version(args.against)}) | other / this |", "|---|---|---:|---:|---:|"]
        for name, res in this.items():
            scan = min(res["scan"] + other[name]["scan"])
            lines += render_pair(name, scan, fastest(res["steps"]),
                                 fastest(other[name]["steps"]), order[name])
        how = (f"{args.rounds} rounds, each a batch of each version in a fresh process of its "
               f"own (order alternating) after a warm-up batch; this = {ROOT}, other = "
               f"{args.against.resolve()}; per version the steps of its fastest batch, the "
               "count scan's minimum over both")
    table = "\n".join(lines)
    machine = bf.machine_info()
    sources = "; ".join(f"{name}: {args.files} files from index {args.start} of "
                        f"{fleet if name == 'calibration' else study_tree} "
                        f"({res['rows']:,} rows)" for name, res in this.items())
    text = (f"# Batch costs (bench/batch_costs.py)\n\nSynthetic bench data. {sources}. "
            f"{how}. Steps: read = the typed scan of the files (and any line-by-line "
            "fallback), stage = units and row-level reasons, clean = the cleaning kernel and "
            "the arrays around it, write = the batch's Parquet files and store entries; "
            "batch = the whole batch function (for the study, the sum of its steps).\n\n"
            f"{table}\n\nMachine: {machine['cpu']}, {machine['nproc']} CPUs, "
            f"{machine['mem_total_gib']} GiB, load average {machine['load_avg_1_5_15']}; "
            f"Python {machine['python']}, DuckDB {machine['duckdb']}, pyarrow "
            f"{machine['pyarrow']}, NumPy {machine['numpy']}; git {git_version(ROOT)}; "
            f"{machine['date']}.\n")
    print(table)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(text)
    bf.log(f"written {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
