"""The eco-cacc job: reads the calibrated models, writes documented tables and a report."""

from __future__ import annotations

import duckdb

from pipeline.calibration import run_calibrate
from pipeline.eco_cacc_job import run_eco_cacc
from tests.conftest import write_vtcpfm_logs

SMALL_GRID = """
speeds_kmh = [30.0, 50.0]
times_to_green_s = [0.0, 10.0, 25.0]
d_up_m = [250.0]
profile_times_to_green_s = [0.0, 25.0]
"""


def test_eco_cacc_job_writes_tables_and_report(tmp_path):
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=300)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    run_calibrate(raw, db, rep)
    cfg = tmp_path / "eco.toml"
    cfg.write_text(SMALL_GRID)
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    n_eval = con.execute("SELECT count(*) FROM eco_cacc_eval").fetchall()[0][0]
    assert n_eval == 2 * 3 * 1 * 3  # speeds x times x d_up x strategies, one vehicle type
    # the calibration's tables survive the eco-cacc build
    assert con.execute("SELECT count(*) FROM fuel_model").fetchall()[0][0] > 0
    # every eco-cacc column is documented
    undocumented = con.execute(
        "SELECT table_name, column_name FROM duckdb_columns() WHERE schema_name = 'main' "
        "AND table_name LIKE 'eco_cacc%' AND (comment IS NULL OR comment = '')").fetchall()
    assert not undocumented
    # Eco-CACC never uses more fuel than GLOSA where it must slow (case 2 contains GLOSA's plan)
    worse = con.execute("""SELECT count(*) FROM eco_cacc_saving AS s JOIN eco_cacc_eval AS e
        ON e.vehicle_type = s.vehicle_type AND e.strategy = 'eco_cacc'
        AND e.initial_speed_kmh = s.initial_speed_kmh AND e.time_to_green_s = s.time_to_green_s
        AND e.d_up_m = s.d_up_m WHERE e."case" = '2' AND s.versus = 'glosa'
        AND s.fuel_ml_eco > s.fuel_ml_other + 1e-6""").fetchall()[0][0]
    assert worse == 0
    profiles = con.execute("SELECT count(DISTINCT (strategy, time_to_green_s)) FROM "
                           "eco_cacc_profile").fetchall()[0][0]
    assert profiles == 6
    con.close()
    text = (rep / "eco_cacc.md").read_text()
    assert "saving %" in text and (rep / "figures" / "eco_cacc_profiles.png").exists()


def test_a_rebuilt_warehouse_is_never_taken_as_up_to_date(tmp_path):
    # the warehouse deleted after a run and calibrated again: the same models (same key),
    # and the job used to stop at "up to date" with none of its tables written
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=300)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    cfg = tmp_path / "eco.toml"
    cfg.write_text(SMALL_GRID)
    run_calibrate(raw, db, rep)
    run_eco_cacc(db, rep, cfg)
    db.unlink()
    run_calibrate(raw, db, rep)  # a new warehouse file: no eco_cacc tables
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    tables = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables()").fetchall()}
    con.close()
    assert {"eco_cacc_eval", "eco_cacc_saving", "eco_cacc_summary", "eco_cacc_profile"} <= tables
