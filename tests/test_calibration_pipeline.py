"""End-to-end calibration on small hand-built datasets."""

from __future__ import annotations

import duckdb
import pytest

from pipeline.calibration import run_calibrate
from tests.conftest import write_vtcpfm_logs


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
