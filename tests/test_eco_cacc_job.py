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
    assert "road grade 0 (level road" in text


def _eval_fuel(db) -> dict:
    con = duckdb.connect(str(db), read_only=True)
    try:
        # the summary's stop counts are those of the approaches it sums
        bad = con.execute("""
            SELECT count(*) FROM eco_cacc_summary AS m WHERE "case" = 'all' AND stopping_eco <> (
                SELECT count(*) FROM eco_cacc_saving AS s JOIN eco_cacc_eval AS e
                  ON e.vehicle_type = s.vehicle_type AND e.strategy = 'eco_cacc'
                 AND e.initial_speed_kmh = s.initial_speed_kmh
                 AND e.time_to_green_s = s.time_to_green_s AND e.d_up_m = s.d_up_m
                WHERE s.vehicle_type = m.vehicle_type AND s.versus = m.versus AND e.stops > 0)
            """).fetchall()[0][0]
        assert bad == 0
        return {r[:4]: (r[4], r[5]) for r in con.execute(
            "SELECT strategy, initial_speed_kmh, time_to_green_s, d_up_m, grade, fuel_ml "
            "FROM eco_cacc_eval WHERE feasible").fetchall()}
    finally:
        con.close()


def test_the_grade_parameter_sets_every_approachs_road(tmp_path):
    # the job evaluated a level road only, without saying so; an uphill grade costs fuel in
    # every strategy (equation 9: m g sin(theta) enters the resistance)
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=300)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    run_calibrate(raw, db, rep)
    # a fixed d_down: the default (reach the limit from rest at throttle 0.3) does not
    # exist on a climb the bus cannot take at that throttle
    zone = "d_down_m = 500.0\n"
    (tmp_path / "level.toml").write_text(SMALL_GRID + zone)
    (tmp_path / "uphill.toml").write_text(SMALL_GRID + zone + "grade = 0.01\n")
    run_eco_cacc(db, rep, tmp_path / "level.toml")
    level = _eval_fuel(db)
    run_eco_cacc(db, rep, tmp_path / "uphill.toml")
    uphill = _eval_fuel(db)
    assert level.keys() == uphill.keys() and len(level) == 18
    assert {g for g, _ in level.values()} == {0.0} and {g for g, _ in uphill.values()} == {0.01}
    assert all(uphill[k][1] > level[k][1] for k in level)
    text = (rep / "eco_cacc.md").read_text()
    assert "road grade 0.01, d_down 500 m." in text
    assert "(d_down: 500 m, the `d_down_m` parameter)" in text and "throttle 0.3)" not in text
    # too steep for the default d_down: every row infeasible with the reason, and the
    # report says there is nothing to draw (the job crashed on the empty profiles)
    (tmp_path / "steep.toml").write_text(SMALL_GRID + "grade = 0.08\n")
    run_eco_cacc(db, rep, tmp_path / "steep.toml")
    text = (rep / "eco_cacc.md").read_text()
    assert "No speed profiles: no approach they draw is feasible" in text
    assert "give d_down_m" in text
    # nothing is feasible, so nothing stops: the report does not say case 2 does
    assert "case 2 stops" not in text


def test_the_shipped_config_files_hold_the_defaults():
    # config/calibration.toml and config/eco_cacc.toml list every parameter at its default
    # (the README pointed at a calibration.toml that did not exist)
    from pipeline.config import CONFIG_DIR, CalibrationParams, load_params
    from pipeline.eco_cacc_job import EcoCaccParams
    assert load_params(CalibrationParams, CONFIG_DIR / "calibration.toml") == CalibrationParams()
    assert load_params(EcoCaccParams, CONFIG_DIR / "eco_cacc.toml") == EcoCaccParams()
    for cls, name in ((CalibrationParams, "calibration.toml"), (EcoCaccParams, "eco_cacc.toml")):
        text = (CONFIG_DIR / name).read_text()
        missing = [f for f in cls.__dataclass_fields__ if f"{f} =" not in text
                   and f"[{f}]" not in text]
        assert not missing, (name, missing)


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
