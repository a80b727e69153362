"""The study-report job end to end: tables and comments, reproducibility, bad input, energy."""

from __future__ import annotations

import hashlib
import math
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pytest

from pipeline import study, study_ingest
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS, vt_cpfm_fuel_rate_lps
from pipeline.physics import Vehicle, vehicle_power_kw
from tests.conftest import assert_one_line_error, run_cli
from tests.test_study_follow import stage, write_catalogs, write_run

STOP_BARS_M = (210.0, 630.0, 1050.0)


def write_tiny_study(raw: Path, n_participants: int = 6, seed: int = 3) -> list[str]:
    """A small, deterministic study: every participant drives all nine scenarios through
    three intersections at irregular 0.3-0.7 s sampling; voice scenarios carry a
    recommended speed (5-8) or speed-change advice (9) inside the area. One extra
    participant is surveyed but never drove. Returns the participants with logs."""
    rng = np.random.default_rng(seed)
    pids = [f"P{i:02d}" for i in range(1, n_participants + 1)]
    write_catalogs(raw, pids + ["P99"])
    for k, pid in enumerate(pids):
        for scen in range(1, 10):
            t, x, rows = 0.0, 0.0, []
            cruise = 27.0 + k * 0.8 + rng.normal(0, 0.5)
            while x < STOP_BARS_M[-1] + 210.0:
                idx = int(np.clip(np.floor((x - STOP_BARS_M[0]) / 420.0 + 0.5), 0, 2))
                d = STOP_BARS_M[idx] - x
                v = max(0.0, cruise + 4.0 * np.sin(t / (6.0 + k)) + 3.0 * np.sin(t / 2.3 + scen)
                        - (cruise - 1.0) * np.exp(-((d - 15.0) / 25.0) ** 2) * (scen % 3 == 0)
                        + rng.normal(0, 0.4))
                in_zone = abs(d) <= 200
                rec = (int(round(cruise + 2 * np.sin(d / 40.0))) if 5 <= scen <= 8 and in_zone
                       else None)
                advice = (["increase", "decrease", "no change"][int(t / 3.0) % 3]
                          if scen == 9 and in_zone else None)
                colour = "red" if (scen % 3 == 0 and 0 < d < 60) else "green"
                rows.append((pid, scen, f"{t:.3f}", idx + 1, f"{d:.2f}", f"{v:.3f}", colour,
                             rec, advice))
                dt = float(rng.uniform(0.3, 0.7))
                t += dt
                x += max(v, 0.5) * 0.44704 * dt
            write_run(raw, f"{pid}_S{scen}.csv", rows)
    return pids


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _snapshot(db: Path, rep: Path) -> tuple[dict, dict]:
    files = {str(p.relative_to(rep)): _sha(p) for p in sorted(rep.rglob("*")) if p.is_file()}
    con = duckdb.connect(str(db), read_only=True)
    tables = {}
    for (t,) in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main' "
                            "ORDER BY 1").fetchall():
        csv = con.execute(f"SELECT * FROM {t} ORDER BY ALL").df().to_csv(index=False)
        tables[t] = hashlib.sha256(csv.encode()).hexdigest()
    con.close()
    return files, tables


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One good run on the tiny study (shared by the end-to-end and bad-input tests)."""
    root = tmp_path_factory.mktemp("study")
    raw = root / "raw"
    pids = write_tiny_study(raw)
    db, rep = root / "wh.duckdb", root / "rep"
    section = study.run_study(raw, db, rep)
    return {"root": root, "raw": raw, "db": db, "rep": rep, "pids": pids, "section": section}


def test_tables_exist_with_comments(built):
    con = duckdb.connect(str(built["db"]), read_only=True)
    try:
        # sim_log_clean is a view over the study store
        comments = dict(con.execute("SELECT table_name, comment FROM duckdb_tables() WHERE "
                                    "schema_name = 'main' UNION ALL SELECT view_name, comment "
                                    "FROM duckdb_views() WHERE schema_name = 'main'").fetchall())
        assert con.execute("SELECT count(*) FROM duckdb_views() WHERE view_name = "
                           "'sim_log_clean'").fetchall()[0][0] == 1
        for table in study.CONTRACT_TABLES:
            assert comments.get(table), f"{table} has no COMMENT"
            cols = con.execute("SELECT column_name, comment FROM duckdb_columns() WHERE "
                               "schema_name = 'main' AND table_name = ?", [table]).fetchall()
            missing = [c for c, m in cols if not m]
            assert not missing, f"{table}: columns without COMMENT {missing}"
        # the unit of analysis and the counts
        n_follow = con.execute("SELECT count(*) FROM follow_pct").fetchall()[0][0]
        assert n_follow == len(built["pids"]) * 5 * 3
        counts = con.execute("SELECT sum(raw_rows), sum(clean_rows) + sum(rejected_rows) FROM "
                             "study_file_counts WHERE kind = 'simulator'").fetchall()[0]
        assert counts[0] == counts[1] > 0
        no_logs = con.execute("SELECT participant_id FROM participant WHERE NOT has_logs"
                              ).fetchall()
        assert no_logs == [("P99",)]
        assert con.execute("SELECT count(*) FROM ttest_result").fetchall()[0][0] == 1
        assert con.execute("SELECT count(*) FROM anova_result").fetchall()[0][0] == 2
        assert con.execute("SELECT count(*) FROM tukey_result").fetchall()[0][0] == 6
        assert con.execute("SELECT count(*) FROM paper_reproduction WHERE table_name = "
                           "'Table 5' AND statistic = 't'").fetchall()[0][0] == 2
        source = con.execute("SELECT fuel_source, vehicle_source FROM energy_model"
                             ).fetchall()[0]
        assert source[0].startswith("published") and source[1].startswith("documented")
    finally:
        con.close()
    text = (built["rep"] / "study.md").read_text()
    assert "p = .000" not in text
    assert "P99" in text  # surveyed without logs: named
    for fig in ("study_follow_by_guidance", "study_follow_by_intersection",
                "study_participant_change", "study_speed_profile", "study_pass_metrics"):
        assert (built["rep"] / "figures" / f"{fig}.png").exists()
    html = (built["rep"] / "study.html").read_text()
    assert "data:image/png;base64" in html and 'src="figures/' not in html
    manifest = (built["rep"] / "manifest.json").read_text()
    assert '"study-report"' in manifest


def test_rerun_is_a_noop_and_a_forced_rebuild_is_identical(built):
    raw, db, rep = built["raw"], built["db"], built["rep"]
    first = _snapshot(db, rep)
    mtime = db.stat().st_mtime_ns
    proc = run_cli("study-report", "--raw-dir", str(raw), "--db", str(db), "--reports-dir",
                   str(rep))
    assert proc.returncode == 0 and "up to date" in proc.stderr, proc.stderr
    assert db.stat().st_mtime_ns == mtime
    study.run_study(raw, db, rep, force=True)
    assert _snapshot(db, rep) == first


def test_study_through_a_symlinked_warehouse_keeps_the_link(tmp_path, built):
    # the swap replaced the link by a regular file (see the calibration's twin test)
    target = tmp_path / "disk" / "wh.duckdb"
    target.parent.mkdir()
    link = tmp_path / "wh.duckdb"
    link.symlink_to(target)
    study.run_study(built["raw"], link, tmp_path / "rep")
    assert link.is_symlink() and link.resolve() == target.resolve() and target.is_file()
    with duckdb.connect(str(link), read_only=True) as con:
        assert con.execute("SELECT count(*) FROM follow_participant_mean").fetchone()[0] > 0
    assert (target.parent / study_ingest.CACHE_DIRNAME).is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disk", "rep", "wh.duckdb"]


def test_study_keeps_the_calibration_tables(tmp_path, built):
    db = tmp_path / "wh.duckdb"
    con = duckdb.connect(str(db))
    con.execute("CREATE TABLE fuel_model AS SELECT 'vehicle_type' AS scope, 'diesel' AS "
                "scope_id, 'convex' AS model, 1.5e-3 AS a0, 8e-5 AS a1, 1e-8 AS a2")
    con.execute("CREATE TABLE vehicle AS SELECT 'B7' AS bus_id, 'diesel' AS vehicle_type, "
                "13000.0 AS mass_kg, 0.7 AS drag_coefficient, 7.0 AS frontal_area_m2, "
                "1.25 AS cr0, 0.0328 AS cr1, 4.575 AS cr2, 0.93 AS driveline_efficiency, "
                "1.0 AS altitude_factor, 0.1 AS rotational_mass_factor")
    con.close()
    study.run_study(built["raw"], db, tmp_path / "rep")
    con = duckdb.connect(str(db), read_only=True)
    try:
        assert con.execute("SELECT count(*) FROM fuel_model").fetchall()[0][0] == 1
        em = con.execute("SELECT fuel_source, a0, vehicle_source, bus_id, mass_kg FROM "
                         "energy_model").fetchall()[0]
    finally:
        con.close()
    assert em[0].startswith("calibrated") and em[1] == pytest.approx(1.5e-3)
    assert "B7" in em[2] and em[3] == "B7" and em[4] == 13000.0


def test_pass_energy_matches_the_python_equations(tmp_path):
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    t = np.array([0.0, 0.4, 1.1, 1.5, 2.6, 3.0])
    v = np.array([20.0, 21.0, 23.0, 22.5, 10.0, 1.5])
    a = np.array([0.5, 0.6, 0.2, -0.4, -1.2, -0.8])
    d = np.array([180.0, 176.0, 169.0, 165.0, 150.0, 148.0])
    rows = [("P1", 1, f"{ti:.1f}", 1, di, vi, "green", None, None)
            for ti, di, vi in zip(t, d, v, strict=True)]
    path = write_run(raw, "P1_S1.csv", rows)
    text = path.read_text().splitlines()
    text[0] += ",acceleration_mps2"
    text[1:] = [line + f",{ai}" for line, ai in zip(text[1:], a, strict=True)]
    path.write_text("\n".join(text) + "\n")
    con = stage(raw)
    got = con.execute("SELECT fuel_ml, positive_energy_kwh, stops, min_speed_mph, duration_s "
                      "FROM pass_energy").fetchall()
    con.close()
    dt = np.append(np.diff(t), np.median(np.diff(t)))
    bus = Vehicle(mass_kg=12840.0, drag_coefficient=0.78, frontal_area_m2=7.4, cr0=1.25,
                  cr1=0.0328, cr2=4.575, driveline_efficiency=0.94)
    power = vehicle_power_kw(bus, v * 1.609344, a, 0.03)
    fuel = vt_cpfm_fuel_rate_lps(power, *PUBLISHED_COEFFICIENTS["diesel"])
    assert got[0][0] == pytest.approx(float(np.sum(fuel * dt) * 1000), rel=1e-10)
    assert got[0][1] == pytest.approx(float(np.sum(np.maximum(power, 0) * dt) / 3600), rel=1e-10)
    assert got[0][2] == 1 and got[0][3] == 1.5  # one stop (speed < 2 mph)
    assert got[0][4] == pytest.approx(float(dt.sum()), rel=1e-12)


def test_view_derives_acceleration_and_speed_change_from_the_stored_columns(tmp_path):
    # the store keeps a derived acceleration only where none was logged, and no dv_mph:
    # sim_log_clean's accel_mps2 and dv_mph must still be the logged value / the central
    # difference, and speed - speed 1 s earlier (NULL with it); reference: hand formulas
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    t = np.array([0.0, 0.4, 1.1, 1.5, 2.6, 3.0, 3.7])
    v = np.array([20.0, 21.0, 23.0, 22.5, 10.0, 1.5, 4.0])
    logged = [None, 0.6, None, -0.4, None, -0.8, None]  # first, middle and last missing
    rows = [("P1", 1, f"{ti:.1f}", 1, 180.0 - 4 * i, vi, "green", None, None)
            for i, (ti, vi) in enumerate(zip(t, v, strict=True))]
    path = write_run(raw, "P1_S1.csv", rows)
    text = path.read_text().splitlines()
    text[0] += ",acceleration_mps2"
    text[1:] = [line + ("," if a is None else f",{a}") for line, a in zip(text[1:], logged,
                                                                            strict=True)]
    path.write_text("\n".join(text) + "\n")
    con = stage(raw)
    got = con.execute("SELECT acceleration_mps2, accel_mps2, speed_mph, speed_before_mph, "
                      "dv_mph FROM sim_log_clean ORDER BY time_s").fetchall()
    con.close()
    mps = 0.44704
    central = {0: (v[1] - v[0]) * mps / (t[1] - t[0]),
               2: (v[3] - v[1]) * mps / (t[3] - t[1]),
               4: (v[5] - v[3]) * mps / (t[5] - t[3]),
               6: (v[6] - v[5]) * mps / (t[6] - t[5])}
    for i, (a_logged, a_used, speed, before, dv) in enumerate(got):
        if logged[i] is None:
            assert a_logged is None
            assert a_used == pytest.approx(central[i], rel=1e-12)
        else:
            assert a_logged == logged[i] and a_used == logged[i]  # exactly the logged value
        assert (before is None) == (dv is None)
        if before is not None:
            assert dv == speed - before  # bit for bit: the same subtraction
    assert got[0][3] is None and got[2][3] is not None  # no sample 1 s before t = 0


def test_summary_cell_counts_match_their_definitions(tmp_path):
    # the summary counts its cells from the store's per-run and per-pass tables;
    # reference: each count's definition as its own query on sim_log_clean. One voice run loses its recommended
    # speeds, so its three cells have samples in the area but no eligible one.
    raw = tmp_path / "raw"
    write_tiny_study(raw, n_participants=3, seed=4)
    path = raw / "simulator" / "P01_S5.csv"
    lines = path.read_text().splitlines()
    at = lines[0].split(",").index("recommended_speed_mph")
    lines[1:] = [",".join("" if i == at else f for i, f in enumerate(line.split(",")))
                 for line in lines[1:]]
    path.write_text("\n".join(lines) + "\n")
    db = tmp_path / "wh.duckdb"
    study.run_study(raw, db, tmp_path / "rep")
    con = duckdb.connect(str(db), read_only=True)
    summary = dict(con.execute("SELECT item, value FROM study_summary").fetchall())
    cells = ("SELECT DISTINCT participant_id, scenario, intersection FROM sim_log_clean "
             "WHERE in_zone AND information <> 'none'")
    want = {
        "clean_samples": "SELECT count(*) FROM sim_log_clean",
        "runs": "SELECT count(*) FROM (SELECT DISTINCT participant_id, scenario "
                "FROM sim_log_clean)",
        "voice_cells_in_zone": f"SELECT count(*) FROM ({cells})",
        "voice_cells_without_eligible": f"SELECT count(*) FROM ({cells}) AS c ANTI JOIN "
                                        "follow_pct USING (participant_id, scenario, "
                                        "intersection)"}
    got = {k: summary[k] for k in want}
    want = {k: con.execute(q).fetchall()[0][0] for k, q in want.items()}
    con.close()
    assert got == want
    assert want["runs"] == 27 and want["voice_cells_without_eligible"] == 3


@pytest.mark.parametrize("odd_lines", [True, False])
def test_unparseable_speed_is_quarantined_and_counted(tmp_path, odd_lines):
    # without the short and blank lines the file is read typed (the fast path): the bad
    # values must be found there too (regression: a typed count that converted no column
    # kept the file on the fast path, and the row with 'ERR' was then lost)
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    rows = [("P1", 9, f"{0.5 * i:.1f}", 1, 150 - 5 * i, "25", "green", None, "increase")
            for i in range(6)]
    rows[2] = ("P1", 9, "1.0", 1, 140, "ERR", "green", None, "increase")
    rows[3] = ("P1", 9, "1.5", 1, 135, "NaN", "green", None, "increase")
    path = write_run(raw, "P1_S9.csv", rows)
    if odd_lines:
        path.write_text(path.read_text() + "P1,9,9.9\n\n")  # a short line and a blank line
    con = stage(raw)
    rejects = con.execute("SELECT source_line, reason FROM sim_log_rejects ORDER BY 1").fetchall()
    counts = study.file_counts(con)
    n_clean = con.execute("SELECT count(*) FROM sim_log_clean").fetchall()[0][0]
    con.close()
    odd = [(8, "malformed line: expected 9 fields, found 3"), (9, "blank line")]
    assert rejects == [(4, "unparseable speed"), (5, "non-finite speed")] + (
        odd if odd_lines else [])
    sim = counts[counts.kind == "simulator"].iloc[0]
    assert (sim.raw_rows, sim.clean_rows, sim.rejected_rows, n_clean) == (
        (8, 4, 4, 4) if odd_lines else (6, 4, 2, 4))


@pytest.mark.parametrize(("odd_lines", "with_inf"), [(True, True), (False, True),
                                                     (False, False)])
def test_impossible_logged_acceleration_is_quarantined(tmp_path, odd_lines, with_inf):
    # one acceleration of 1e6 m/s^2 made a pass's bus energy 4e10 mL; both read paths
    # (typed fast path and line by line) must quarantine it and keep a braking-scale 9.5.
    # (An inf alone already sends the file line by line: without it and without odd lines
    # only the fast path's own range check can catch the 1e6.)
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    rows = [("P1", 9, f"{0.5 * i:.1f}", 1, 150 - 5 * i, "25", "green", None, "increase")
            for i in range(6)]
    path = write_run(raw, "P1_S9.csv", rows)
    lines = path.read_text().splitlines()
    accel = ["0.1", "0.2", "1e6", "-9.5", "inf" if with_inf else "0.3", "0.0"]
    lines = [lines[0] + ",acceleration_mps2"] + [f"{ln},{a}" for ln, a in zip(lines[1:], accel,
                                                                           strict=True)]
    path.write_text("\n".join(lines) + "\n" + ("P1,9,9.9\n" if odd_lines else ""))
    con = stage(raw)
    rejects = con.execute("SELECT source_line, reason FROM sim_log_rejects ORDER BY 1").fetchall()
    kept = con.execute("SELECT acceleration_mps2 FROM sim_log_clean ORDER BY time_s").fetchall()
    con.close()
    expect = [(4, "impossible acceleration (|a| > 10.0 m/s^2)")]
    expect += [(6, "non-finite acceleration")] if with_inf else []
    assert rejects[:len(expect)] == expect
    assert len(rejects) == len(expect) + odd_lines
    assert [k[0] for k in kept] == [0.1, 0.2, -9.5] + ([] if with_inf else [0.3]) + [0.0]


def test_cr_only_files_read_as_their_lf_twins(built, tmp_path):
    # CR-only (classic Mac) simulator files used to stop the run, since their lines were
    # counted by LF ('0 raw rows but 952 clean', then a refusal): they are now counted by
    # their CR, so they read as the LF files do, a bad line named with its own number
    raw = tmp_path / "raw"
    shutil.copytree(built["raw"], raw)
    files = sorted((raw / "simulator").glob("*.csv"))
    for path in files[::2]:
        path.write_bytes(path.read_bytes().replace(b"\n", b"\r"))
    bad = files[2]
    lines = bad.read_bytes().split(b"\r")
    header = lines[0].decode().split(",")
    fields = lines[11].decode().split(",")  # line 12 of the file
    fields[header.index("speed_mph")] = "fast"
    lines[11] = ",".join(fields).encode()
    bad.write_bytes(b"\r".join(lines))
    db = tmp_path / "wh.duckdb"
    study.run_study(raw, db, tmp_path / "rep")
    query = "SELECT * FROM sim_log_clean ORDER BY source_file, source_line"
    with duckdb.connect(str(built["db"]), read_only=True) as con:
        expected = con.execute(query).fetchall()
        cols = [c[0] for c in con.execute(f"DESCRIBE ({query})").fetchall()]
    with duckdb.connect(str(db), read_only=True) as con:
        got = con.execute(query).fetchall()
        rejects = con.execute("SELECT source_file, source_line, reason FROM sim_log_rejects"
                              ).fetchall()
    file_at = cols.index("source_file")
    name = f"simulator/{bad.name}"
    assert rejects == [(name, 12, "unparseable speed")]
    # every other file's rows exactly; the bad file's logged values but for line 12 (its
    # neighbours' steps, dt and acceleration, span the gap it leaves)
    assert [r for r in got if r[file_at] != name] == [r for r in expected if r[file_at] != name]
    logged = [cols.index(c) for c in ("participant_id", "scenario", "intersection", "time_s",
                                      "distance_to_stopbar_m", "speed_mph", "signal_color",
                                      "throttle", "advice", "source_line")]

    def values(rows):
        return [tuple(r[i] for i in logged) for r in rows if r[file_at] == name]
    assert values(got) == [v for v in values(expected) if v[-1] != 12]
    assert len(got) == len(expected) - 1


# ------------------------------------------------------------------------ bad input --

def _edit(path: Path, line_no: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line_no - 1].split(",")
    fields[header.index(column)] = value
    lines[line_no - 1] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("case", ["unknown_scenario", "missing_column", "unknown_participant",
                                  "time_backwards", "bad_advice", "duplicated_run",
                                  "cr_lines_and_a_late_lf", "late_non_utf8"])
def test_bad_input_fails_cleanly_and_keeps_previous_warehouse(built, tmp_path, case):
    raw = tmp_path / "raw"
    shutil.copytree(built["raw"], raw)
    db = tmp_path / "wh.duckdb"
    shutil.copyfile(built["db"], db)
    before = _sha(db)
    sim = raw / "simulator"
    if case == "unknown_scenario":
        _edit(sim / "P01_S1.csv", 5, "scenario", "12")
        expect = ("simulator/P01_S1.csv", "line 5", "unknown scenario 12")
    elif case == "missing_column":
        lines = (sim / "P02_S3.csv").read_text().splitlines()
        cut = [",".join(f for j, f in enumerate(ln.split(",")) if j != 5) for ln in lines]
        (sim / "P02_S3.csv").write_text("\n".join(cut) + "\n")
        expect = ("simulator/P02_S3.csv", "missing required column 'speed_mph'")
    elif case == "unknown_participant":
        text = (sim / "P03_S2.csv").read_text().replace("P03,", "P77,")
        (sim / "P77_S2.csv").write_text(text)
        (sim / "P03_S2.csv").unlink()
        expect = ("simulator/P77_S2.csv", "participant 'P77' is not in surveys/pre_survey.csv")
    elif case == "time_backwards":
        _edit(sim / "P04_S4.csv", 10, "time_s", "0.100")
        expect = ("simulator/P04_S4.csv", "line 10", "time must increase")
    elif case == "bad_advice":
        lines = (sim / "P05_S9.csv").read_text().splitlines()
        k = next(i for i, ln in enumerate(lines) if ln.endswith(",increase"))
        lines[k] = lines[k][: -len("increase")] + "speed up"
        (sim / "P05_S9.csv").write_text("\n".join(lines) + "\n")
        expect = ("simulator/P05_S9.csv", f"line {k + 1}",
                  "advice 'speed up' is not one of increase, decrease, no change")
    elif case == "cr_lines_and_a_late_lf":
        # CR-only lines read, but one LF late in the file made DuckDB's strict read fail
        # (exit 3, 'CSV Parser state machine reached an invalid state': review)
        path = sorted(sim.glob("*.csv"))[0]
        data = path.read_bytes().replace(b"\n", b"\r")
        cut = len(data) * 3 // 4
        path.write_bytes(data[:cut] + data[cut:].replace(b"\r", b"\n", 1))
        expect = (f"simulator/{path.name}", "mixed line endings", "CR alone")
    elif case == "late_non_utf8":
        # past what the header check decodes: DuckDB's reader finds it (was exit 3)
        path = max(sim.glob("*.csv"), key=lambda p: (p.stat().st_size, p.name))
        lines = path.read_bytes().split(b"\n")
        lines[-2] = lines[-2].replace(b",", b"\xe9,", 1)
        path.write_bytes(b"\n".join(lines))
        expect = (f"simulator/{path.name}", f"line {len(lines) - 1}",
                  "not a UTF-8 text CSV file")
    else:
        shutil.copyfile(sim / "P06_S7.csv", sim / "P06_S7_again.csv")
        expect = ("simulator/P06_S7.csv", "duplicated run", "scenario 7",
                  "simulator/P06_S7_again.csv")
    proc = run_cli("study-report", "--raw-dir", str(raw), "--db", str(db), "--reports-dir",
                   str(tmp_path / "rep"))
    assert_one_line_error(proc, *expect)
    assert _sha(db) == before
    assert not (tmp_path / "rep" / "study.md").exists()


def test_config_errors_are_one_line(tmp_path, built):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("zone_upstream_m = -5\n")
    proc = run_cli("study-report", "--raw-dir", str(built["raw"]), "--db",
                   str(tmp_path / "w.duckdb"), "--reports-dir", str(tmp_path / "rep"),
                   "--config", str(cfg))
    assert_one_line_error(proc, "bad.toml", "zone_upstream_m")
    cfg.write_text('[[analysis]]\nname = "x"\nkind = "ttest"\nfactor = "scenario"\n'
                   'groups = [5]\npair_on = ["participant_id"]\n')
    proc = run_cli("study-report", "--raw-dir", str(built["raw"]), "--db",
                   str(tmp_path / "w.duckdb"), "--reports-dir", str(tmp_path / "rep"),
                   "--config", str(cfg))
    assert_one_line_error(proc, "bad.toml", "exactly two groups")


def test_sensitivity_rows_recompute_from_the_tests_and_the_report_reads_them(built):
    # each t-test / ANOVA's smallest detectable effect recomputed from its own table's group
    # sizes (stats.ttest_sensitivity / anova_sensitivity, checked in test_stats against R
    # and Cohen 1988), the observed effect from its d or eta^2, the p the report reads
    from pipeline import stats as st

    params = study.load_study_params(None)
    con = duckdb.connect(str(built["db"]), read_only=True)
    sens = {r["analysis"]: r for r in con.execute(
        "SELECT * FROM sensitivity_result").df().to_dict("records")}
    tt = con.execute("SELECT * FROM ttest_result").df().to_dict("records")
    an = con.execute("SELECT * FROM anova_result").df().to_dict("records")
    con.close()
    assert set(sens) == {r["analysis"] for r in tt + an}
    text = (built["rep"] / "study.md").read_text()
    for r in tt:
        row = sens[r["analysis"]]
        assert (row["test"], row["n_a"], row["n_b"], row["k"]) == ("ttest", r["n_a"], r["n_b"], 2)
        # (tables store 12 significant digits)
        assert row["min_effect"] == pytest.approx(st.ttest_sensitivity(
            r["n_a"], r["n_b"], alpha=0.05, power=0.80), rel=1e-11)
        assert row["observed_effect"] == pytest.approx(abs(r["cohens_d"]), rel=1e-11)
        assert row["p"] == (r["p_welch"] if r["variances_differ"] else r["p_pooled"])
    for r in an:
        row = sens[r["analysis"]]
        assert (row["test"], row["n_total"], row["k"]) == ("anova", r["n_total"], r["k"])
        f = st.anova_sensitivity(r["n_total"], r["k"], alpha=0.05, power=0.80)
        assert row["min_effect"] == pytest.approx(f, rel=1e-11)
        assert row["min_eta2"] == pytest.approx(f * f / (1 + f * f), rel=1e-11)
        assert row["observed_effect"] == pytest.approx(
            math.sqrt(r["eta2"] / (1 - r["eta2"])), rel=1e-11)
    con = duckdb.connect(str(built["db"]), read_only=True)
    # the paired tests: at alpha, and at alpha / m for their Holm family of m tests (the
    # within-subject family: paired tests and mixed-model Wald tests; the guidance family)
    m_within = con.execute("SELECT (SELECT count(p) FROM paired_test_result) + "
                           "(SELECT count(wald_p) FROM mixed_model_result)").fetchone()[0]
    for table, m in (("paired_test_result", m_within), ("guidance_effect", None)):
        rows = con.execute(f"SELECT analysis, n_pairs, dz_detectable, dz_detectable_holm, p "
                           f"FROM {table}").fetchall()
        assert rows, table
        for analysis, n, dz, dz_holm, _ in rows:
            if n < 2:
                assert dz is None and dz_holm is None
                continue
            family = m or sum(r[4] is not None for r in rows if r[0] == analysis)
            assert dz == pytest.approx(st.paired_ttest_sensitivity(n), rel=1e-11), table
            assert dz_holm == pytest.approx(st.paired_ttest_sensitivity(
                n, alpha=0.05 / family), rel=1e-11), table
            assert dz_holm > dz
    con.close()
    assert text.count("d_z detectable (80 %): α – Holm") == 2
    assert text.count("so the effect it detects with that power lies between the two") == 2
    quiet = [r for r in sens.values() if r["p"] >= params.alpha]
    assert text.count("Not significant is not evidence of no effect") == len(quiet)
    for r in quiet:
        measure = "|d|" if r["test"] == "ttest" else "f"
        assert f"only for effects of {measure} ≥ {r['min_effect']:.2f}" in text
    assert "### Sensitivity of the between-groups tests" in text


def test_the_paired_sensitivity_takes_the_configured_alpha_and_power():
    from dataclasses import replace

    from pipeline import stats as st

    params = replace(study.StudyParams(), alpha=0.01, power=0.9)
    r = st.paired_ttest(np.array([0.1, 0.4, 0.3, 0.8, 0.5]), np.array([0.2, 0.1, 0.1, 0.3, 0.6]))
    row = study._paired_inference(r, params)
    assert row["dz_detectable"] == st.paired_ttest_sensitivity(5, alpha=0.01, power=0.9)
    family = [({"n_pairs": 5, **row, "p": r.p}, "p", "p_holm"),
              ({"n_pairs": 1, "p": None}, "p", "p_holm"),  # fewer than 2 pairs: no test
              ({"wald_p": 0.2}, "wald_p", "wald_p_holm")]  # a mixed model: no d_z
    study._holm_sensitivity(family, params)
    assert family[0][0]["dz_detectable_holm"] == st.paired_ttest_sensitivity(
        5, alpha=0.01 / 2, power=0.9)
    assert "dz_detectable_holm" not in family[1][0] and "dz_detectable_holm" not in family[2][0]


def test_power_must_be_a_probability_above_alpha(tmp_path):
    from pipeline.config import ConfigError

    cfg = tmp_path / "p.toml"
    for text, message in (("power = 0.04\n", r"power \(0.04\) must exceed alpha \(0.05\)"),
                          ("power = 1.0\n", "power must be a number in")):
        cfg.write_text(text)
        with pytest.raises(ConfigError, match=message):
            study.load_study_params(cfg)
    cfg.write_text("power = 0.9\n")
    assert study.load_study_params(cfg).power == 0.9


def test_defaults_in_code_match_config_file():
    from pipeline.config import CONFIG_DIR
    assert study.load_study_params(CONFIG_DIR / "study.toml") == study.load_study_params(None)


def test_line_reads_keep_control_bytes_and_refuse_the_delimiter(tmp_path):
    # the study's line-by-line read (ingest.lines_scan) keeps a stray \x01 in its line (it
    # was cut there) and names the line holding ingest.LINE_DELIMITER
    from pipeline import ingest
    path = tmp_path / "post_survey.csv"
    path.write_text("participant_id,comment\nP1,ok\x01 fine\n\nP2,x\n")
    inp = study.map_csv(path, "surveys/post_survey.csv", "post_survey", ("participant_id",),
                        None)
    con = duckdb.connect()
    study.create_line_tables(con, [inp])
    assert con.sql("SELECT source_line, raw_line FROM build.raw_lines ORDER BY 1").fetchall() == [
        (1, "participant_id,comment"), (2, "P1,ok\x01 fine"), (3, None), (4, "P2,x")]
    path.write_text("participant_id,comment\nP1,ok\nP2,x" + ingest.LINE_DELIMITER.decode() + "\n")
    with pytest.raises(ingest.InputError,
                       match=r"^surveys/post_survey\.csv line 3: holds the bytes 01 02 03 04"):
        study.create_line_tables(con, [inp])


def test_the_fractional_logits_use_the_tests_cells_and_the_report_reads_them(built):
    # the saturated fractional logit's level means and counts are those the t-test and the
    # ANOVAs report for the same cells (their own tables); the odds ratios are exp(log
    # odds); the agreement flag compares with the mixed model's Wald p at alpha
    con = duckdb.connect(str(built["db"]), read_only=True)
    levels = {(r["analysis"], r["level"]): r for r in con.execute(
        "SELECT * FROM fractional_logit_effect").df().to_dict("records")}
    fits = con.execute("SELECT f.*, m.wald_p AS mixed_p, m.n_groups FROM "
                       "fractional_logit_result AS f JOIN mixed_model_result AS m "
                       "USING (analysis)").df().to_dict("records")
    groups = con.execute("SELECT analysis, grp, n, mean FROM anova_group").fetchall()
    tt = con.execute("SELECT analysis, group_a, n_a, mean_a, group_b, n_b, mean_b "
                     "FROM ttest_result").fetchall()
    con.close()
    cells = list(groups)
    cells += [x for a, ga, na, ma, gb, nb, mb in tt for x in ((a, ga, na, ma), (a, gb, nb, mb))]
    assert len(cells) == len(levels) == 8  # one t-test (2 levels), two ANOVAs (3 each)
    for analysis, grp, n, mean in cells:
        row = levels[(analysis, grp)]
        assert row["n"] == n and row["mean"] == pytest.approx(mean, rel=1e-11)
        if row["log_odds"] is not None:
            assert row["odds_ratio"] == pytest.approx(math.exp(row["log_odds"]), rel=1e-11)
            assert row["or_ci_low"] < row["odds_ratio"] < row["or_ci_high"]
    assert len(fits) == 3
    for f in fits:
        assert f["n_clusters"] == f["n_groups"] and f["f_df2"] == f["n_clusters"] - 1
        assert f["n_obs"] == sum(r["n"] for k, r in levels.items() if k[0] == f["analysis"])
        if f["converged"]:
            assert f["agrees_with_mixed"] == ((f["f_p"] < 0.05) == (f["mixed_p"] < 0.05))
            assert f["f"] == pytest.approx(f["wald_chi2"] / f["wald_df"], rel=1e-11)
    text = (built["rep"] / "study.md").read_text()
    section = text.split("## Bounded outcome: fractional logit", 1)[1].split("\n## ", 1)[0]
    for f in fits:
        test = (f"F({f['f_df1']}, {f['f_df2']}) = {f['f']:.2f}" if f["converged"]
                else "F not computable")  # the F reading, not the chi-square
        assert (f"| {f['analysis']} | {f['n_obs']} | {f['n_at_0']} | {f['n_at_1']} | "
                f"{f['n_clusters']} | {test}") in section
    assert "the fractional logit (Bounded outcome)" in text  # the normality verdicts


def test_pooled_analyses_are_refitted_with_the_other_design_factor(built):
    # an analysis pooling scenarios (factor intersection) or intersections (factor
    # scenario) gets its mixed model again with that factor as a fixed covariate; the
    # table holds the stats function's result on the analysis's own cells, and the report
    # shows it
    from pipeline import stats as st

    with duckdb.connect(str(built["db"]), read_only=True) as con:
        rows = {r[0]: r for r in con.execute(
            "SELECT analysis, factor, covariate, n_obs, wald_chi2, wald_df, covariate_wald_chi2,"
            " covariate_wald_df, unadjusted_wald_p, covariate_wald_p, interaction_chi2, "
            "interaction_df, agrees_with_unadjusted, wald_p FROM mixed_model_adjusted_result"
            ).fetchall()}
        unadjusted = dict(con.execute(
            "SELECT analysis, wald_p FROM mixed_model_result").fetchall())
        follow = con.execute("SELECT participant_id, scenario, intersection, follow_pct "
                             "FROM follow_pct WHERE follow_pct IS NOT NULL").df()
        n_effects = con.execute("SELECT count(*) FROM mixed_model_adjusted_effect WHERE "
                                "analysis = 'follow_by_intersection_recommended_speed'"
                                ).fetchone()[0]
    # scenario 9 alone has one scenario: nothing to adjust for
    assert set(rows) == {"follow_by_guidance", "follow_by_intersection_recommended_speed"}
    cells = {"follow_by_guidance": follow[follow.scenario.isin([5, 9])],
             "follow_by_intersection_recommended_speed": follow[follow.scenario.isin([5, 6, 7, 8])]}
    for name, (_, factor, covariate, n, chi2, df, cov_chi2, cov_df, raw_p, cov_p, ia_chi2,
               ia_df, agrees, p) in rows.items():
        assert (factor, covariate) == {"follow_by_guidance": ("scenario", "intersection")}.get(
            name, ("intersection", "scenario"))
        res = st.mixed_model_random_intercept(cells[name].reset_index(drop=True), "follow_pct",
                                              factor, "participant_id",
                                              covariates=(covariate,), lrt=False)
        assert n == res.n_obs == len(cells[name])
        assert chi2 == pytest.approx(res.wald_chi2, rel=1e-9) and df == res.wald_df
        assert cov_chi2 == pytest.approx(res.covariate_tests[0].chi2, rel=1e-9)
        assert cov_df == res.covariate_tests[0].df == cells[name][covariate].nunique() - 1
        assert cov_p == pytest.approx(res.covariate_tests[0].p, rel=1e-9) and cov_p != p
        assert raw_p == unadjusted[name] and agrees == ((p < 0.05) == (raw_p < 0.05))
        inter = st.mixed_model_interaction_lrt(cells[name].reset_index(drop=True), "follow_pct",
                                               factor, covariate, "participant_id")
        assert ia_chi2 == pytest.approx(inter.chi2, rel=1e-9)
        assert ia_df == (cells[name][factor].nunique() - 1) * cov_df
    assert n_effects == 1 + 2 + 3  # intercept, two intersections, three scenarios
    text = (built["rep"] / "study.md").read_text()
    assert "Adjusted for the other design factor (`mixed_model_adjusted_result`" in text
    assert "Not refitted (`follow_by_intersection_speed_change`)" in text
    rec = rows["follow_by_intersection_recommended_speed"]
    assert (f"| follow_by_intersection_recommended_speed | scenario | {rec[3]} | {rec[4]:.2f} | "
            f"2 | ") in text
    assert f"| {rec[6]:.2f} | 3 | " in text and f"| {rec[10]:.2f} | 6 | " in text


def test_a_covariate_the_model_cannot_separate_is_a_note_not_a_stop():
    # a design where scenario 5 is seen only at intersection 1 and 9 only at 2 and 3: the
    # additive model cannot separate them (rank deficient); the optional check says so
    # instead of stopping the run (review)
    rows = [(f"P{p}", 5, 1, 0.5 + 0.01 * p) for p in range(6)]
    rows += [(f"P{p}", 9, i, 0.6 + 0.01 * p + 0.02 * i) for p in range(6) for i in (2, 3)]
    data = pd.DataFrame(rows, columns=["participant_id", "scenario", "intersection",
                                       "follow_pct"])
    a = study.Analysis(name="x", kind="ttest", factor="scenario", groups=(5, 9))
    model, effects = study._mixed_adjusted(a, data, study.StudyParams(), 0.01)
    assert effects == [] and model["converged"] is False and model["covariate"] == "intersection"
    assert model["note"].startswith("not estimated: the design of 'scenario' with "
                                    "'intersection' is rank deficient")
