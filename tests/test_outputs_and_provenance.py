"""What a run leaves behind: reports written whole or not at all, stamps that notice
missing outputs, keys that see the synthetic marker, paths stated the same in any clone,
parameter checks, and the code version (review of reproducibility and provenance)."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
from pathlib import Path

import duckdb
import pytest

from pipeline import provenance
from pipeline.calibration import run_calibrate
from pipeline.eco_cacc_job import run_eco_cacc
from pipeline.warehouse import atomic_build
from tests.conftest import assert_one_line_error, run_cli, write_vtcpfm_logs
from tests.test_eco_cacc_job import SMALL_GRID


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _calibrated(tmp_path) -> tuple[Path, Path, Path]:
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    run_calibrate(raw, db, rep)
    return raw, db, rep


def test_a_report_failing_half_way_leaves_the_previous_reports_whole(tmp_path, monkeypatch):
    # the reports were written in place after the swap: a run killed or failing while
    # rendering left a 0-byte figure and a report of the previous run beside new figures
    import pipeline.report.calibration as report

    raw, db, rep = _calibrated(tmp_path)
    before = _tree_digest(rep)

    def half_then_fail(db_path, reports_dir, section):
        (reports_dir / "figures").mkdir(parents=True, exist_ok=True)
        (reports_dir / "figures" / "validation_trip.png").write_bytes(b"")
        (reports_dir / "calibration.md").write_text("half")
        raise RuntimeError("killed while rendering")

    monkeypatch.setattr(report, "write_calibration_report", half_then_fail)
    with pytest.raises(RuntimeError):
        run_calibrate(raw, db, rep, force=True)
    assert _tree_digest(rep) == before
    assert not list(rep.glob(".staging-*"))


def test_a_reports_directory_that_cannot_be_written_fails_before_the_swap(tmp_path):
    raw, db, rep = _calibrated(tmp_path)
    before = hashlib.sha256(db.read_bytes()).hexdigest()
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(db), "--reports-dir",
                   str(not_a_dir), "--force")
    assert_one_line_error(proc, str(not_a_dir), "reports directory cannot be written")
    assert hashlib.sha256(db.read_bytes()).hexdigest() == before


def test_a_warehouse_directory_that_cannot_be_written_is_a_one_line_error(tmp_path):
    # was exit 3 "internal error (OSError: Read-only file system: .../.hash_cache.json)"
    from pipeline.eco_cacc_job import run_eco_cacc
    from pipeline.study import run_study
    from pipeline.warehouse import PipelineError

    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    db = not_a_dir / "w.duckdb"
    proc = run_cli("calibrate", "--raw-dir", str(tmp_path / "none"), "--db", str(db),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, str(not_a_dir), "warehouse directory cannot be written")
    for job in (lambda: run_study(None, db, tmp_path / "rep"),
                lambda: run_eco_cacc(db, tmp_path / "rep")):
        with pytest.raises(PipelineError, match="warehouse directory cannot be written"):
            job()
    assert not (tmp_path / "rep").exists() or not any((tmp_path / "rep").iterdir())


@pytest.mark.parametrize("kind", ["directory", "text", "empty"])
def test_a_db_path_holding_something_else_is_a_one_line_error(tmp_path, kind):
    # were exit 3 "internal error (IsADirectoryError ...)" / "(IOException: ... not a valid
    # DuckDB database file)", the latter only once the build had copied the file
    from pipeline.eco_cacc_job import run_eco_cacc
    from pipeline.study import run_study
    from pipeline.warehouse import PipelineError

    db = tmp_path / "w.duckdb"
    if kind == "directory":
        db.mkdir()
    else:
        db.write_text("" if kind == "empty" else "id,value\n1,2\n")
    expect = ("not a warehouse file" if kind == "directory" else "not a DuckDB database file")
    proc = run_cli("calibrate", "--raw-dir", str(tmp_path / "none"), "--db", str(db),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, str(db), expect)
    for job in (lambda: run_study(None, db, tmp_path / "rep"),
                lambda: run_eco_cacc(db, tmp_path / "rep")):
        with pytest.raises(PipelineError, match=expect):
            job()
    if kind == "text":
        assert db.read_text() == "id,value\n1,2\n"  # left as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.duckdb"]


def test_a_symlinked_warehouse_stays_a_link_to_the_rebuilt_file(tmp_path, capsys):
    # the swap os.replace'd the link itself: data_clean/warehouse.duckdb pointing to a
    # larger disk became a regular file in data_clean/, and the target went stale
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    (tmp_path / "disk").mkdir()
    (tmp_path / "dc").mkdir()
    link, target = tmp_path / "dc" / "wh.duckdb", tmp_path / "disk" / "wh.duckdb"
    # relative, dangling at first, and through a second link (a chain)
    (tmp_path / "disk" / "current.duckdb").symlink_to("wh.duckdb")
    link.symlink_to(Path("..") / "disk" / "current.duckdb")
    cfg = tmp_path / "grid.toml"
    cfg.write_text(SMALL_GRID)
    run_calibrate(raw, link, tmp_path / "rep", force=True)
    run_eco_cacc(link, tmp_path / "rep", cfg, force=True)
    assert link.is_symlink() and os.readlink(link) == str(Path("..") / "disk" / "current.duckdb")
    assert (tmp_path / "disk" / "current.duckdb").is_symlink()
    assert target.is_file() and not target.is_symlink()
    with duckdb.connect(str(link), read_only=True) as con:  # read through the link
        assert con.execute("SELECT count(*) FROM fuel_model").fetchone()[0] > 0
        assert con.execute("SELECT count(*) FROM eco_cacc_summary").fetchone()[0] > 0
    # stamps, locks and the clean store live beside the file, not beside the link
    assert sorted(p.name for p in (tmp_path / "dc").iterdir()) == ["wh.duckdb"]
    assert (target.parent / (target.name + ".calibrate.stamp")).exists()
    capsys.readouterr()
    run_calibrate(raw, link, tmp_path / "rep")
    run_calibrate(raw, target, tmp_path / "rep")  # the same warehouse by either name
    assert capsys.readouterr().err.count("up to date") == 2


@pytest.mark.parametrize("kind", ["loop", "directory", "missing_directory"])
def test_a_symlinked_db_that_cannot_hold_a_warehouse_is_a_one_line_error(tmp_path, kind):
    # a link into a directory that does not exist (a disk not mounted) was followed and
    # the directory created; a loop was an internal error
    from pipeline.study import run_study
    from pipeline.warehouse import PipelineError

    link = tmp_path / "wh.duckdb"
    if kind == "loop":
        (tmp_path / "other.duckdb").symlink_to(link)
        link.symlink_to(tmp_path / "other.duckdb")
        expect = "symbolic link cannot be followed"
    elif kind == "directory":
        (tmp_path / "adir").mkdir()
        link.symlink_to(tmp_path / "adir")
        expect = "which is not a warehouse file"
    else:
        link.symlink_to(tmp_path / "unmounted" / "deep" / "wh.duckdb")
        expect = "whose directory does not exist (is its disk mounted?)"
    before = sorted(p.name for p in tmp_path.iterdir())
    proc = run_cli("calibrate", "--raw-dir", str(tmp_path / "none"), "--db", str(link),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, str(link), expect)
    for job in (lambda: run_study(None, link, tmp_path / "rep"),
                lambda: run_eco_cacc(link, tmp_path / "rep")):
        with pytest.raises(PipelineError, match=re.escape(expect)):
            job()
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_deleted_report_file_is_a_rerun_not_up_to_date(tmp_path, capsys, monkeypatch):
    raw, db, _ = _calibrated(tmp_path)
    # a reports directory given relative to the working directory: the stamp lists its
    # files resolved, so a run from another working directory sees the same files
    monkeypatch.chdir(tmp_path)
    rep = Path("rep")
    run_calibrate(raw, db, rep, force=True)
    listed = provenance.read_stamp(db.with_name(db.name + ".calibrate.stamp"))["outputs"]
    assert listed and all(Path(p).is_absolute() for p in listed)
    for deleted in ("calibration.html", "manifest.json", "figures/validation_trip.png"):
        (rep / deleted).unlink()
        capsys.readouterr()
        run_calibrate(raw, db, rep)
        assert "up to date" not in capsys.readouterr().err, deleted
        assert (rep / deleted).exists()
    run_calibrate(raw, db, rep)
    assert "up to date" in capsys.readouterr().err


def test_the_synthetic_marker_is_part_of_the_calibration_key(tmp_path):
    # a marker added to a raw directory left the run "up to date", its report without the
    # synthetic banner and calibration_run.synthetic_sample false
    raw, db, rep = _calibrated(tmp_path)
    (raw / "SAMPLE_DATA.json").write_text("{}")
    run_calibrate(raw, db, rep)
    con = duckdb.connect(str(db), read_only=True)
    assert con.execute("SELECT synthetic_sample FROM calibration_run").fetchall() == [(True,)]
    con.close()
    assert "Synthetic sample data" in (rep / "calibration.md").read_text()


def test_eco_cacc_drops_its_stamp_before_it_rebuilds(tmp_path, monkeypatch):
    # a run failing (or killed) after the swap kept the old grid's stamp: the next run said
    # "up to date" over the other grid's tables
    import pipeline.report.eco_cacc as report

    raw, db, rep = _calibrated(tmp_path)
    small, other = tmp_path / "small.toml", tmp_path / "other.toml"
    small.write_text(SMALL_GRID)
    other.write_text(SMALL_GRID.replace("[30.0, 50.0]", "[30.0, 40.0, 50.0]"))
    run_eco_cacc(db, rep, small)
    monkeypatch.setattr(report, "write_eco_cacc_report",
                        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("killed")))
    with pytest.raises(RuntimeError):
        run_eco_cacc(db, rep, other)
    monkeypatch.undo()
    run_eco_cacc(db, rep, small)  # rebuilt, not "up to date" over the 3-speed tables
    con = duckdb.connect(str(db), read_only=True)
    speeds = con.execute("SELECT count(DISTINCT initial_speed_kmh) FROM eco_cacc_eval")
    assert speeds.fetchall() == [(2,)]
    con.close()


def test_paths_inside_the_project_are_stated_relative_to_it():
    # absolute paths made the same inputs give different reports in two clones
    root = provenance.PROJECT_ROOT
    assert provenance.display_path(root / "data_sample") == "data_sample"
    assert provenance.display_path(root / "config" / "study.toml") == "config/study.toml"
    assert provenance.display_path(Path("/elsewhere/raw")) == "/elsewhere/raw"
    assert provenance.display_path(None) is None


@pytest.mark.parametrize("job, text, expect", [
    ("calibrate", '[duckdb]\nmemory_limit = "lots"\n', "[duckdb]: memory_limit must be"),
    ("calibrate", "[duckdb]\nthreads = 0\n", "[duckdb]: threads must be an integer >= 1"),
    ("study-report", "[duckdb]\nthreads = 0\n", "[duckdb]: threads must be an integer >= 1"),
    ("study-report", '[vehicle_defaults]\nmass_kg = "heavy"\n',
     "'vehicle_defaults.mass_kg' must be a number"),
    ("eco-cacc", "speeds_kmh = []\n", "speeds_kmh must be a non-empty list of numbers >= 0"),
    ("eco-cacc", "speeds_kmh = [-10.0]\n", "speeds_kmh must be a non-empty list"),
    ("eco-cacc", "heatmap_d_up_m = 75.0\n", "heatmap_d_up_m (75) must be one of d_up_m"),
])
def test_invalid_parameters_are_one_line_errors(tmp_path, job, text, expect):
    # were exit 3 'internal error' tracebacks of DuckDB or the optimiser
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    proc = run_cli(job, "--db", str(tmp_path / "w.duckdb"), "--reports-dir",
                   str(tmp_path / "rep"), "--config", str(cfg))
    assert_one_line_error(proc, str(cfg), expect)


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout.strip()


def _repo(path: Path) -> Path:
    path.mkdir(parents=True)
    _git(path, "init", "-q")
    _git(path, "config", "user.email", "t@example.invalid")
    _git(path, "config", "user.name", "t")
    (path / "pipeline").mkdir()
    (path / "pipeline" / "a.py").write_text("x = 1\n")
    _git(path, "add", "-A")
    _git(path, "commit", "-q", "-m", "c")
    return path


def test_the_code_version_is_this_projects_commit_and_sees_untracked_code(tmp_path,
                                                                          monkeypatch):
    repo = _repo(tmp_path / "project")
    head = _git(repo, "rev-parse", "HEAD")
    monkeypatch.setattr(provenance, "PROJECT_ROOT", repo)
    assert provenance.git_commit() == head
    (repo / "pipeline" / "new_module.py").write_text("y = 2\n")   # untracked code
    assert provenance.git_commit() == head + "-dirty"
    # this code exported into another project's repository: that commit says nothing
    vendored = repo / "vendor" / "busecocacc"
    vendored.mkdir(parents=True)
    monkeypatch.setattr(provenance, "PROJECT_ROOT", vendored)
    assert provenance.git_commit() == "unknown"


def test_a_killed_builds_temporary_warehouse_is_removed_by_the_next_build(tmp_path):
    from pipeline.config import DuckDBSettings

    db = tmp_path / "wh.duckdb"
    orphan = tmp_path / ".wh.duckdb.building-999999"
    orphan.write_bytes(b"a killed build's copy")
    (tmp_path / ".wh.duckdb.building-999999.wal").write_bytes(b"")
    with atomic_build(db, DuckDBSettings(threads=1, memory_limit="500MB")) as build:
        build.con.execute("CREATE TABLE t AS SELECT 1 AS x")
    assert db.exists() and not list(tmp_path.glob(".wh.duckdb.building-*"))


def test_a_job_rendering_meanwhile_keeps_its_manifest_section(tmp_path):
    # each job renders into its own staging copy of manifest.json: the copy moved into
    # place last would drop a section another job wrote in the meantime
    from pipeline.provenance import read_stamp, update_manifest, write_json
    from pipeline.report import staged_reports

    rep = tmp_path / "rep"
    write_json(rep / "manifest.json", {"calibrate": {"v": 1}, "study-report": {"v": 1}})
    with staged_reports(rep) as staged:
        update_manifest(staged.path / "manifest.json", "calibrate", {"v": 2})
        update_manifest(rep / "manifest.json", "study-report", {"v": 2})  # the other job
    assert read_stamp(rep / "manifest.json") == {"calibrate": {"v": 2},
                                                 "study-report": {"v": 2}}
    assert rep / "manifest.json" in staged.written


def test_a_killed_runs_staging_directory_and_write_probe_are_removed(tmp_path):
    # liveness is the staging directory's lock, not a pid (a pid in another PID namespace,
    # e.g. a container sharing the reports directory, looks dead and its live staging was
    # removed: that job then exited 0 having written nothing)
    import fcntl

    from pipeline.report import PROBE_PREFIX, STAGING_LOCK, staged_reports

    rep = tmp_path / "rep"
    (rep / ".staging-1-killed" / "figures").mkdir(parents=True)
    probe = rep / f"{PROBE_PREFIX}old"
    probe.write_text("")
    os.utime(probe, (0, 0))
    live = rep / ".staging-1-live"
    live.mkdir()
    with open(live / STAGING_LOCK, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with staged_reports(rep) as staged:
            (staged.path / "a.md").write_text("a")
    assert sorted(p.name for p in rep.iterdir()) == [live.name, "a.md"]


def test_a_staging_directory_removed_under_a_running_job_fails_it(tmp_path):
    import shutil

    from pipeline.report import staged_reports
    from pipeline.warehouse import PipelineError

    rep = tmp_path / "rep"
    with pytest.raises(PipelineError, match="removed by another process"):
        with staged_reports(rep) as staged:
            (staged.path / "a.md").write_text("a")
            shutil.rmtree(staged.path)
    assert not (rep / "a.md").exists()


def test_a_manifest_rewritten_without_a_jobs_section_reruns_that_job(tmp_path, capsys):
    # manifest.json deleted: the first job to rerun rewrote it with its own section only,
    # and every other job then said "up to date" with its section missing for good
    raw, db, rep = _calibrated(tmp_path)
    cfg = tmp_path / "eco.toml"
    cfg.write_text(SMALL_GRID)
    run_eco_cacc(db, rep, cfg)
    (rep / "manifest.json").unlink()
    run_eco_cacc(db, rep, cfg)
    assert set(provenance.read_stamp(rep / "manifest.json")) == {"eco-cacc"}
    capsys.readouterr()
    run_calibrate(raw, db, rep)
    assert "up to date" not in capsys.readouterr().err
    assert set(provenance.read_stamp(rep / "manifest.json")) == {"eco-cacc", "calibrate"}


def test_untracked_files_that_are_not_code_leave_the_version_clean(tmp_path, monkeypatch):
    repo = _repo(tmp_path / "project")
    monkeypatch.setattr(provenance, "PROJECT_ROOT", repo)
    (repo / "pipeline" / "notes.txt").write_text("not code")
    assert not provenance.git_commit().endswith("-dirty")
    # nor do edits to tracked files outside the code (README, a config the report states);
    # they made every report say -dirty
    (repo / "README.md").write_text("a\n")
    _git(repo, "add", "README.md")
    _git(repo, "commit", "-q", "-m", "readme")
    (repo / "README.md").write_text("b\n")
    assert not provenance.git_commit().endswith("-dirty")
    (repo / "pipeline" / "a.py").write_text("x = 2\n")                # tracked code edited
    assert provenance.git_commit().endswith("-dirty")


def test_the_outputs_state_the_raw_directory_relative_to_the_project(tmp_path, monkeypatch):
    # the report, the manifest and calibration_run stated it absolute: two clones gave
    # different reports for the same inputs
    monkeypatch.setattr(provenance, "PROJECT_ROOT", tmp_path)
    raw, db, rep = _calibrated(tmp_path)
    assert provenance.read_stamp(rep / "manifest.json")["calibrate"]["raw_dir"] == "raw"
    con = duckdb.connect(str(db), read_only=True)
    assert con.execute("SELECT raw_dir FROM calibration_run").fetchall() == [("raw",)]
    con.close()
    assert "- Raw directory: `raw`" in (rep / "calibration.md").read_text()


LOADED_MODULES = """
import sys
from pathlib import Path
job, raw, db, rep, cfg = sys.argv[1:]
if job == "calibrate":
    from pipeline.calibration import run_calibrate
    run_calibrate(Path(raw), Path(db), Path(rep), force=True)
else:
    from pipeline.eco_cacc_job import run_eco_cacc
    run_eco_cacc(Path(db), Path(rep), Path(cfg), force=True)
root = Path.cwd()
print("\\n".join(sorted(str(Path(m.__file__).resolve().relative_to(root))
                       for n, m in list(sys.modules.items())
                       if n.startswith("pipeline") and getattr(m, "__file__", None))))
"""


def test_every_module_a_job_runs_is_in_its_build_key(tmp_path):
    # a module missing from CODE_SOURCES could change a job's outputs while its stamp still
    # says "up to date"; each job runs in a fresh process, which then lists what it loaded
    from pipeline import calibration, eco_cacc_job
    from tests.conftest import ROOT

    raw, db, rep = _calibrated(tmp_path)
    cfg = tmp_path / "grid.toml"
    cfg.write_text(SMALL_GRID)
    for job, sources in (("calibrate", calibration.CODE_SOURCES),
                         ("eco-cacc", eco_cacc_job.CODE_SOURCES)):
        proc = subprocess.run([os.sys.executable, "-c", LOADED_MODULES, job, str(raw),
                               str(db), str(rep), str(cfg)], cwd=ROOT, capture_output=True,
                              text=True, check=True)
        loaded = set(proc.stdout.split())
        assert f"pipeline/{'calibration' if job == 'calibrate' else 'eco_cacc_job'}.py" in loaded
        missing = sorted(m for m in loaded - {"pipeline/__init__.py"}
                         if not any(m == s or m.startswith(s + "/") for s in sources))
        assert missing == [], (job, missing)
