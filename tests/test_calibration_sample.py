"""The calibrate job on the bundled synthetic sample, as a newcomer runs it."""

from __future__ import annotations

import json
import shutil

import duckdb
import pytest

from pipeline import provenance
from pipeline.calibration import CONTRACT_TABLES, run_calibrate
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS
from pipeline.sample_data.bus import write_bus_sample


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sample")
    raw = root / "raw"
    write_bus_sample(raw)
    db = root / "wh.duckdb"
    reports = root / "reports"
    run_calibrate(raw, db, reports)
    return raw, db, reports


def test_every_contract_table_and_column_is_documented(sample_run):
    _, db, _ = sample_run
    con = duckdb.connect(str(db), read_only=True)
    for table in CONTRACT_TABLES:
        comment = con.execute("SELECT comment FROM duckdb_tables() WHERE schema_name = 'main' "
                              "AND table_name = ? UNION ALL SELECT comment FROM duckdb_views() "
                              "WHERE schema_name = 'main' AND view_name = ?",
                              [table, table]).fetchall()
        assert comment and comment[0][0], table
        undocumented = con.execute(
            "SELECT column_name FROM duckdb_columns() WHERE schema_name = 'main' AND "
            "table_name = ? AND (comment IS NULL OR comment = '')", [table]).fetchall()
        assert not undocumented, (table, undocumented)
        if table != "fuel_model_unfitted":  # (every scope of the sample is fitted)
            assert con.execute(f"SELECT count(*) FROM {table}").fetchall()[0][0] > 0, table
    # no internal build tables are left for analysts
    assert con.execute("SELECT count(*) FROM duckdb_tables() WHERE schema_name = 'build'"
                       ).fetchall()[0][0] == 0
    con.close()


def test_sample_fits_land_near_published_and_are_convex(sample_run):
    # study.md section 2 published convex coefficients; the sample's own engine model is
    # not VT-CPFM, so "near" means within 20 % for a0 and a1.
    _, db, _ = sample_run
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("SELECT scope_id, a0, a1, a2 FROM fuel_model WHERE scope = 'vehicle_type' "
                       "AND model = 'convex'").fetchall()
    metrics = dict(con.execute("SELECT scope_id, r2 FROM fuel_model_metrics WHERE scope = "
                               "'vehicle_type' AND model = 'convex' AND split = 'validation'"
                               ).fetchall())
    lags = dict(con.execute("SELECT bus_id, lag_s FROM fuel_lag_scan WHERE chosen").fetchall())
    con.close()
    assert {r[0] for r in rows} == {"diesel", "hybrid"}
    for vt, a0, a1, a2 in rows:
        pub = PUBLISHED_COEFFICIENTS[vt]
        assert a0 == pytest.approx(pub[0], rel=0.2), vt
        assert a1 == pytest.approx(pub[1], rel=0.2), vt
        assert a2 > 0
        assert metrics[vt] > 0.7, vt
    # the generator's true sensor dead times (SAMPLE_DATA.json) are recovered
    assert lags == {"1901": 2, "1902": 2, "6011": 1, "6012": 1}


def test_sample_report_and_manifest(sample_run):
    raw, _, reports = sample_run
    md = (reports / "calibration.md").read_text()
    assert "Synthetic sample data" in md
    html = (reports / "calibration.html").read_text()
    assert "data:image/png;base64," in html and 'src="figures/' not in html
    for fig in ("trip_time_series", "validation_trip", "measured_vs_estimated", "fuel_vs_power",
                "a2_sweep", "residuals"):
        assert (reports / "figures" / f"{fig}.png").stat().st_size > 5000, fig
    manifest = json.loads((reports / "manifest.json").read_text())["calibrate"]
    assert manifest["synthetic_sample"] is True
    assert set(manifest["inputs_sha256"]) >= {"vehicles.csv", "bus/6012.parquet"}
    rows = manifest["rows"]
    assert rows["raw_total"] == rows["clean_total"] + rows["rejected_total"]
    truth = json.loads((raw / "SAMPLE_DATA.json").read_text())
    assert rows["raw_total"] == truth["rows"]
    # a fleet has thousands of files: the report folds the bus files' hashes into one
    # digest (each file's stays in the manifest) and names the files with quarantined rows
    combined = provenance.combined_digest(manifest["inputs_sha256"], "bus/")
    assert manifest["bus_inputs_sha256"] == combined and combined["files"] > 1
    data, prov = md.split("## Data:")[1].split("## Provenance")
    assert f"`{combined['sha256']}`" in prov and "`vehicles.csv`" not in prov
    assert "| vehicles.csv |" in prov
    assert not any(f"| {name} |" in prov for name in manifest["inputs_sha256"]
                   if name.startswith("bus/"))
    for r in rows["per_file"]:
        assert (f"| {r['source_file']} |" in data) == (r["rejected_rows"] > 0), r
    assert any(r["rejected_rows"] > 0 for r in rows["per_file"])
    assert any(r["rejected_rows"] == 0 for r in rows["per_file"])


def _table_digests(db) -> dict[str, str]:
    """sha256 of every warehouse table's rows (all columns, fully ordered, as text), but
    the names of the store's batch files, which record where rows are kept."""
    import hashlib

    con = duckdb.connect(str(db), read_only=True)
    try:
        names = [r[0] for r in con.execute(
            "SELECT table_name FROM information_schema.tables "
            "WHERE table_schema = 'main' ORDER BY 1").fetchall()]
        return {t: hashlib.sha256(repr(con.execute(
            f'SELECT * EXCLUDE (clean_batch) FROM "{t}" ORDER BY ALL'
            if t == "calibration_component" else
            f'SELECT * FROM "{t}" ORDER BY ALL').fetchall()).encode()).hexdigest()
            for t in names}
    finally:
        con.close()


def test_a_build_in_steps_equals_a_fresh_build_bit_for_bit(sample_run, tmp_path):
    # README: the same inputs give byte-identical tables. A store filled in two runs
    # (three files added later) batches its components otherwise than a fresh build; the
    # fleet sums used to be pooled per batch, so fuel_model_metrics.total_fuel_error_pct
    # (a difference of sums, about 0 on the calibration split) and the figure bins'
    # means differed in their last bits (-1.52007534917e-10 against -1.52034881779e-10)
    raw = tmp_path / "raw"
    shutil.copytree(sample_run[0], raw)
    later = sorted((raw / "bus").glob("1902-*.csv"))[:3]
    held = tmp_path / "held"
    held.mkdir()
    for path in later:
        shutil.move(path, held / path.name)
    run_calibrate(raw, tmp_path / "steps" / "wh.duckdb", tmp_path / "steps" / "rep1")
    for path in later:
        shutil.move(held / path.name, raw / "bus" / path.name)
    run_calibrate(raw, tmp_path / "steps" / "wh.duckdb", tmp_path / "steps" / "rep")
    run_calibrate(raw, tmp_path / "fresh" / "wh.duckdb", tmp_path / "fresh" / "rep")
    assert _table_digests(tmp_path / "steps" / "wh.duckdb") == _table_digests(
        tmp_path / "fresh" / "wh.duckdb")
    for name in ("calibration.md", "calibration.html"):
        assert ((tmp_path / "steps" / "rep" / name).read_bytes()
                == (tmp_path / "fresh" / "rep" / name).read_bytes())


def test_per_trip_metrics_add_up_to_the_pooled_ones(sample_run):
    # fuel_model_trip_metrics: sum over trips of n * rmse^2 is the pooled SSE of
    # fuel_model_metrics (to 1e-9 relative), and trips match n_trips
    import numpy as np
    _, db, reports = sample_run
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("""
        SELECT m.scope, m.scope_id, m.model, m.split, m.rmse_mls, m.n, m.n_trips,
               sqrt(sum(t.n * t.rmse_mls * t.rmse_mls) / sum(t.n)) AS pooled, sum(t.n),
               count(*)
        FROM fuel_model_metrics AS m JOIN fuel_model_trip_metrics AS t
          USING (scope, scope_id, model, split) GROUP BY ALL""").fetchall()
    assert len(rows) == con.execute("SELECT count(*) FROM fuel_model_metrics").fetchall()[0][0]
    for r in rows:
        np.testing.assert_allclose(r[7], r[4], rtol=1e-9, err_msg=str(r[:4]))
        assert (r[8], r[9]) == (r[5], r[6]), r[:4]
    # the report's count of samples above the engine power, against the rows themselves
    over = con.execute("SELECT count(*) FROM bus_log_clean AS c JOIN vehicle AS v "
                       "USING (bus_id) WHERE c.bus_id = '6011' AND c.power_kw > v.max_power_kw"
                       ).fetchall()[0][0]
    con.close()
    line = next(ln for ln in (reports / "calibration.md").read_text().splitlines()
                if ln.startswith("| 6011 | 11051 |"))
    assert line.split(" | ")[3] == str(over) and over > 0


def test_bus_sample_counts_equal_the_clean_rows_counted_in_sql(sample_run):
    # calibration_bus_samples (counted in the evaluation pass, so the report no longer
    # scans bus_log_clean) against the same counts over the bus_log_clean view: exact
    _, db, _ = sample_run
    con = duckdb.connect(str(db), read_only=True)
    table = con.execute("SELECT * FROM calibration_bus_samples ORDER BY bus_id").fetchall()
    direct = con.execute("""
        SELECT c.bus_id, count(*), count(c.fuel_rate_aligned_lps),
               count(*) FILTER (WHERE c.power_kw > v.max_power_kw), max(c.power_kw)
        FROM bus_log_clean AS c JOIN vehicle AS v USING (bus_id)
        GROUP BY c.bus_id ORDER BY c.bus_id""").fetchall()
    used = dict(con.execute("SELECT scope_id, sum(n) FROM fuel_model_metrics WHERE scope = "
                            "'bus' AND model = 'convex' GROUP BY 1").fetchall())
    con.close()
    assert table == direct and len(table) == 4  # the sample's four buses
    assert all(0 < r[2] < r[1] for r in table)
    assert {r[0]: r[2] for r in table} == used  # what the fits and metrics used


def test_trip_operations_equal_the_clean_rows_summed_in_sql(sample_run):
    # trip_operations (summed per trip in the evaluation pass) against the same left
    # rectangles over the bus_log_clean view: each sample counts the time to the next
    # sample of its segment (lead(ts) within the segment), idle = operating mode 1
    import numpy as np
    _, db, reports = sample_run
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("""
        WITH r AS (
            SELECT bus_id, trip_id, segment, speed_kmh, fuel_rate_lps, opmode,
                   coalesce(epoch(lead(ts) OVER w) - epoch(ts), 0) AS dt
            FROM bus_log_clean
            WINDOW w AS (PARTITION BY bus_id, trip_id, segment ORDER BY ts)),
        entering AS (  -- a stop: a sample entering mode 1 from another within a segment
            SELECT bus_id, trip_id, count(*) FILTER (WHERE opmode = 1 AND previous <> 1) AS stops
            FROM (SELECT bus_id, trip_id, opmode, lag(opmode) OVER w AS previous
                  FROM bus_log_clean
                  WINDOW w AS (PARTITION BY bus_id, trip_id, segment ORDER BY ts))
            GROUP BY ALL),
        direct AS (
            SELECT bus_id, trip_id, count(*) AS n, sum(dt) AS t,
                   sum(speed_kmh * dt) / 3600 AS km_rectangles, sum(fuel_rate_lps * dt) AS fuel,
                   coalesce(sum(dt) FILTER (WHERE opmode = 1), 0) AS idle,
                   coalesce(sum(fuel_rate_lps * dt) FILTER (WHERE opmode = 1), 0) AS idle_fuel
            FROM r GROUP BY ALL),
        segments AS (  -- each segment's trapezoid distance from its start (distance_m)
            SELECT bus_id, trip_id, sum(m) / 1000 AS km_trapezoid FROM (
                SELECT bus_id, trip_id, segment, max(distance_m) AS m FROM bus_log_clean
                GROUP BY ALL) GROUP BY ALL)
        SELECT d.n, o.n_samples, d.t, o.time_s, g.km_trapezoid, o.distance_km, d.fuel, o.fuel_l,
               d.idle, o.idle_s, d.idle_fuel, o.idle_fuel_l, g.km_trapezoid, o.l_per_100km,
               o.idle_time_pct, o.vehicle_type, s.split, o.split, o.mpg_us, d.km_rectangles,
               e.stops, o.stops, o.stops_per_km
        FROM direct AS d JOIN trip_operations AS o USING (bus_id, trip_id)
        JOIN entering AS e USING (bus_id, trip_id)
        JOIN segments AS g USING (bus_id, trip_id)
        JOIN trip_split AS s USING (bus_id, trip_id)""").fetchall()
    n_trips = con.execute("SELECT count(*) FROM trip_split").fetchone()[0]
    con.close()
    assert len(rows) == n_trips == 24
    for r in rows:
        assert r[0] == r[1] and r[16] == r[17]
        np.testing.assert_allclose(r[2:12:2], r[3:12:2], rtol=1e-11, atol=1e-12)
        assert r[13] == pytest.approx(100 * r[7] / r[5], rel=1e-11)
        assert r[18] == pytest.approx(r[5] / 1.609344 / (r[7] / 3.785411784), rel=1e-11)
        assert r[4] == pytest.approx(r[19], rel=5e-3)  # rectangles of speed: close
        assert r[20] == r[21] > 0 and r[22] == pytest.approx(r[21] / r[5], rel=1e-11)
        assert r[14] == pytest.approx(100 * r[9] / r[3], rel=1e-11) and 0 < r[9] < r[3]
    # the report's per-type totals are the trips' sums
    text = (reports / "calibration.md").read_text()
    section = text.split("## Fleet operations as logged", 1)[1].split("\n## ", 1)[0]
    for vt in ("diesel", "hybrid"):
        km = sum(r[5] for r in rows if r[15] == vt)
        fuel = sum(r[7] for r in rows if r[15] == vt)
        line = next(ln for ln in section.splitlines() if ln.startswith(f"| {vt} | 12 |"))
        cells = [c.strip() for c in line.split("|")]
        assert cells[3] == f"{km:.1f}" and cells[6] == f"{100 * fuel / km:.1f}"


def test_the_idle_rate_beside_a0_is_the_calibration_trips_idle_samples(sample_run):
    # reference: the idle samples (speed below 1 mph, not braking at 2 mph/s or more) of the
    # calibration trips in the bus_log_clean view, their mean lag-aligned fuel rate
    from pipeline.report.calibration import _idle_section

    _, db, reports = sample_run
    con = duckdb.connect(str(db), read_only=True)
    direct = con.execute("""
        SELECT vehicle_type, count(fuel_rate_aligned_lps), avg(fuel_rate_aligned_lps) * 1000
        FROM bus_log_clean WHERE split = 'calibration' AND opmode = 1
        GROUP BY 1 ORDER BY 1""").fetchall()
    a0 = dict(con.execute("SELECT scope_id, a0 * 1000 FROM fuel_model WHERE scope = "
                          "'vehicle_type' AND model = 'convex'").fetchall())
    lines = _idle_section(con)
    con.close()
    text = (reports / "calibration.md").read_text()
    assert "\n".join(lines) in text
    for vt, n, idle in direct:
        assert f"| {vt} | {n} | {idle:.3f} | {a0[vt]:.3f} | {100 * (a0[vt] - idle) / idle:.1f} |" \
            in text
    # the sample's hybrid idles far below its a0 (the generator stops its engine at rest)
    idle = {r[0]: r[2] for r in direct}
    assert (a0["hybrid"] - idle["hybrid"]) / idle["hybrid"] > 0.5
    assert "For diesel and hybrid the convex a0 is more than 10 % above" in text


def test_no_idle_remark_where_a0_is_the_idle_rate():
    from pipeline.report.calibration import _idle_section

    con = duckdb.connect()
    con.execute("CREATE TABLE fuel_model_opmode AS SELECT 'vehicle_type' AS scope, "
                "'diesel' AS scope_id, 1 AS opmode, 50 AS n_calibration, 1.6e-3 AS fuel_rate_lps")
    con.execute("CREATE TABLE fuel_model AS SELECT 'vehicle_type' AS scope, 'diesel' AS "
                "scope_id, 'convex' AS model, 1.7e-3 AS a0")
    text = "\n".join(_idle_section(con))
    assert "| diesel | 50 | 1.600 | 1.700 | 6.2 |" in text and "more than 10 %" not in text
    con.execute("DELETE FROM fuel_model_opmode")
    assert _idle_section(con) == []


def test_a_fleet_with_many_faulty_files_lists_those_with_most_rejects(sample_run,
                                                                      monkeypatch):
    # the report listed every file with a quarantined row: thousands of lines for a fleet;
    # it lists REJECT_FILE_ROWS of them, most rejects first (the sample has 8 such files)
    from pipeline.report import calibration as rc

    _, db, reports = sample_run
    section = json.loads((reports / "manifest.json").read_text())["calibrate"]
    monkeypatch.setattr(rc, "REJECT_FILE_ROWS", 3)
    con = duckdb.connect(str(db), read_only=True)
    text = rc.build_markdown(con, section, dict.fromkeys(
        ("sweep", "series", "trip", "scatter", "power", "residuals"), "f.png"))
    con.close()
    assert "The 3 files with the most quarantined rows, of 8 with any:" in text
    rows = [ln.split(" | ")[0].lstrip("| ") for ln in text.splitlines()
            if ln.startswith("| bus/") and "sha256" not in ln]   # (not the inputs table)
    assert rows == ["bus/1901.csv", "bus/6012.parquet", "bus/6011.csv"]  # 8, 7, 5 rejects
