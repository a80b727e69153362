"""End-to-end calibration on small hand-built datasets."""

from __future__ import annotations

import duckdb
import pytest

from pipeline.calibration import run_calibrate
from tests.conftest import vehicle_row, write_vtcpfm_logs


def _models(db):
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("SELECT scope, scope_id, model, a0, a1, a2 FROM fuel_model").fetchall()
    con.close()
    return {(r[0], r[1], r[2]): r[3:] for r in rows}


def test_recovers_known_vtcpfm_coefficients(tmp_path):
    # Known answer: fuel generated from VT-CPFM (a0, a1, a2) = published diesel values plus
    # white noise; the unconstrained and convex fits must recover a0 and a1 within 2 %.
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, coefficients=(1.66e-3, 8.68e-5, 1.0e-8))
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "reports")
    models = _models(db)
    for model in ("unconstrained", "convex"):
        a0, a1, a2 = models[("bus", "B1", model)]
        assert a0 == pytest.approx(1.66e-3, rel=0.02), model
        assert a1 == pytest.approx(8.68e-5, rel=0.02), model
    assert models[("bus", "B1", "convex")][2] > 0


def test_an_idle_only_bus_is_listed_unfitted_and_the_fleet_still_calibrates(tmp_path):
    # a bus that only idled (speed 0: P+ constant) has no identifiable fit; it must not
    # stop the other buses' calibration, and the warehouse and report must say so
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=400)
    with (raw / "vehicles.csv").open("a") as f:
        f.write(vehicle_row("B2"))
    lines = ["bus_id,trip_id,timestamp,speed_kmh,fuel_rate_lps,road_grade"]
    lines += [f"B2,I0,{1_772_500_000 + i},0.0,{0.0016 + 1e-5 * (i % 7):.6f},0.0"
              for i in range(600)]
    (raw / "bus" / "B2.csv").write_text("\n".join(lines) + "\n")
    db = tmp_path / "wh.duckdb"
    section = run_calibrate(raw, db, tmp_path / "reports")
    con = duckdb.connect(str(db), read_only=True)
    unfitted = con.execute("SELECT scope, scope_id, n_calibration, reason "
                           "FROM fuel_model_unfitted").fetchall()
    scopes = set(con.execute("SELECT DISTINCT scope, scope_id FROM fuel_model").fetchall())
    metric_buses = {r[0] for r in con.execute(
        "SELECT DISTINCT scope_id FROM fuel_model_metrics WHERE scope = 'bus'").fetchall()}
    con.close()
    assert [(s, i) for s, i, _, _ in unfitted] == [("bus", "B2")]
    assert "constant" in unfitted[0][3]
    assert scopes == {("bus", "B1"), ("vehicle_type", "diesel")}
    assert metric_buses == {"B1"}
    assert section["unfitted_scopes"] == [f"bus B2: {unfitted[0][3]}"]
    report = (tmp_path / "reports" / "calibration.md").read_text()
    assert "**Not fitted**" in report and "| bus | B2 |" in report
