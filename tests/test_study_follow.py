"""Follow-percentage rules on small hand-made simulator runs (irregular sampling).

Every expected number below is worked out by hand in the comments. The helpers that
write raw study directories are shared with tests/test_study_pipeline.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline import study
from pipeline.calibration import register_macros
from pipeline.config import DuckDBSettings
from pipeline.warehouse import connect

SCENARIOS_CSV = (
    "scenario,information,traffic,road,lanes,grade\n"
    "1,none,none,uphill,1,0.03\n2,none,none,downhill,1,-0.03\n"
    "3,none,mild,uphill,3,0.03\n4,none,mild,downhill,3,-0.03\n"
    "5,recommended_speed_voice,none,uphill,1,0.03\n"
    "6,recommended_speed_voice,none,downhill,1,-0.03\n"
    "7,recommended_speed_voice,mild,uphill,3,0.03\n"
    "8,recommended_speed_voice,mild,downhill,3,-0.03\n"
    "9,speed_change_voice,none,uphill,1,0.03\n")
SIM_HEADER = ("participant_id,scenario,time_s,intersection,distance_to_stopbar_m,speed_mph,"
              "signal_color,recommended_speed_mph,advice")


def write_catalogs(raw: Path, participants: list[str]) -> None:
    """scenarios.csv (the paper's nine) and both surveys for ``participants``."""
    (raw / "simulator").mkdir(parents=True, exist_ok=True)
    (raw / "surveys").mkdir(parents=True, exist_ok=True)
    (raw / "scenarios.csv").write_text(SCENARIOS_CSV)
    genders = ["F", "M"]
    ages = ["18-25", "26-35", "36-45"]
    pre = ["participant_id,gender,age_group"] + [
        f"{p},{genders[i % 2]},{ages[i % 3]}" for i, p in enumerate(participants)]
    (raw / "surveys" / "pre_survey.csv").write_text("\n".join(pre) + "\n")
    post = ["participant_id,preferred_guidance"] + [
        f"{p},{'speed_change_voice' if i % 2 else 'recommended_speed_voice'}"
        for i, p in enumerate(participants)]
    (raw / "surveys" / "post_survey.csv").write_text("\n".join(post) + "\n")


def write_run(raw: Path, name: str, rows: list[tuple]) -> Path:
    """A simulator file; rows are (pid, scenario, t, intersection, d, v, colour, rec, advice)."""
    path = raw / "simulator" / name
    lines = [SIM_HEADER] + [",".join("" if v is None else str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


SPARSE = study.StudyParams(max_dt_s=2.0)
"""Parameters for the hand-made runs, whose irregular steps reach 1.2 s (no gap below 2 s)."""


def stage(raw: Path, params: study.StudyParams | None = None):
    """Run ingest and the SQL models on an in-memory warehouse; return the connection."""
    params = params or study.load_study_params(None)
    con = connect(":memory:", DuckDBSettings(threads=2, memory_limit="1GB"))
    register_macros(con)
    study.stage_and_clean(con, study.StudySource(raw, False), params)
    return con


# --------------------------------------------------------------------- hand-made runs --

def _recommended_run(pid: str = "P1") -> list[tuple]:
    # scenario 5; dt = 0.5, 1.0, 0.3, 1.2, 0.2, 0.8, 1.0, 0.4 and the last sample gets the
    # run's median dt: sorted (0.2 0.3 0.4 0.5 0.8 1.0 1.0 1.2) -> (0.5 + 0.8) / 2 = 0.65
    return [
        (pid, 5, "0.0", 1, 250, 30, "green", 28, None),   # outside the area (d > 200)
        (pid, 5, "0.5", 1, 200, 30, "green", 28, None),   # d = 200 is inside; |2| <= 3: follows
        (pid, 5, "1.5", 1, 190, 32, "green", 28, None),   # |4| > 3: does not follow
        (pid, 5, "1.8", 1, 180, 31, "green", 28, None),   # |3| <= 3: follows (boundary)
        (pid, 5, "3.0", 1, 170, 25, "yellow", 28, None),  # |3|: follows
        (pid, 5, "3.2", 1, -201, 20, "red", 28, None),    # outside (d < -200)
        (pid, 5, "4.0", 1, -210, 20, "red", None, None),
        (pid, 5, "5.0", 2, 100, 30, "green", None, None),  # in the area, no recommendation
        (pid, 5, "5.4", 2, 90, 30, "green", None, None),   # last sample of the run
    ]


def _speed_change_run(pid: str = "P1") -> list[tuple]:
    # scenario 9; dt = 0.4 0.6 0.3 0.9 0.7 0.6 0.5 1.0, last = median 0.6
    return [
        (pid, 9, "0.0", 1, 150, "20.0", "green", None, "increase"),  # no sample 1 s earlier
        (pid, 9, "0.4", 1, 145, "21.0", "green", None, "increase"),  # idem
        # t - 1 = 0.0 is a sample: v_before = 20.0, dv = +0.5 -> increase follows (boundary)
        (pid, 9, "1.0", 1, 140, "20.5", "green", None, "increase"),
        # t - 1 = 0.3 between 0.0 (20) and 0.4 (21): 20.75, dv = 2.25 -> follows
        (pid, 9, "1.3", 1, 135, "23.0", "green", None, "increase"),
        # t - 1 = 1.2 between 1.0 (20.5) and 1.3 (23): 22.1667, dv = -2.1667 -> decrease follows
        (pid, 9, "2.2", 1, 130, "20.0", "green", None, "decrease"),
        # t - 1 = 1.9 between 1.3 (23) and 2.2 (20): 21.0, dv = 0.5 -> 'no change' fails
        (pid, 9, "2.9", 1, 125, "21.5", "green", None, "no change"),
        # t - 1 = 2.5 between 2.2 (20) and 2.9 (21.5): 20.642857, dv = 0.957 -> fails
        (pid, 9, "3.5", 1, 120, "21.6", "green", None, "no change"),
        (pid, 9, "4.0", 1, 115, "21.0", "green", None, None),        # no advice: not eligible
        # t - 1 = 4.0 is a sample (21.0): dv = -0.5 -> decrease follows (boundary)
        (pid, 9, "5.0", 1, 110, "20.5", "green", None, "decrease"),
    ]


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    raw = tmp_path_factory.mktemp("follow") / "raw"
    write_catalogs(raw, ["P1", "P2"])
    write_run(raw, "P1_S5.csv", _recommended_run())
    write_run(raw, "P1_S9.csv", _speed_change_run())
    write_run(raw, "P1_S1.csv", [("P1", 1, f"{0.5 * i:.1f}", 1, 150 - 5 * i, 25, "green",
                                  None, None) for i in range(6)])
    # P2, scenario 9: 0.1 s steps written as decimals (binary rounding), v = 20 + t
    write_run(raw, "P2_S9.csv", [("P2", 9, f"{0.1 * i:.1f}", 1, 150 - i, f"{20 + 0.1 * i:.3f}",
                                  "green", None, "increase") for i in range(16)])
    # the hand-made runs step up to 1.2 s on purpose: max_dt_s = 2 keeps them gap-free
    # (the gap rule is tested in test_study_gaps.py)
    con = stage(raw, SPARSE)
    yield con
    con.close()


def _clean(con, pid: str, scenario: int):
    return con.execute("SELECT time_s, dt_s, in_zone, eligible, follows, speed_before_mph, "
                       "dv_mph FROM sim_log_clean WHERE participant_id = ? AND scenario = ? "
                       "ORDER BY time_s", [pid, scenario]).df()


def test_sample_weights_are_time_to_next_sample_and_median_for_the_last(staged):
    d = _clean(staged, "P1", 5)
    np.testing.assert_allclose(d.dt_s, [0.5, 1.0, 0.3, 1.2, 0.2, 0.8, 1.0, 0.4, 0.65],
                               atol=1e-12)
    d9 = _clean(staged, "P1", 9)
    assert d9.dt_s.iloc[-1] == pytest.approx(0.6, abs=1e-12)


def test_recommended_speed_rule_and_area(staged):
    d = _clean(staged, "P1", 5)
    assert d.in_zone.tolist() == [False, True, True, True, True, False, False, True, True]
    assert d.eligible.tolist() == [False, True, True, True, True, False, False, False, False]
    assert d.follows.tolist()[1:5] == [True, False, True, True]
    assert d.follows.iloc[[0, 5, 6, 7, 8]].isna().all()
    row = staged.execute("SELECT follow_pct, eligible_s, n_samples FROM follow_pct WHERE "
                         "participant_id = 'P1' AND scenario = 5 AND intersection = 1"
                         ).fetchall()[0]
    # following 1.0 + 1.2 + 0.2 = 2.4 s of eligible 1.0 + 0.3 + 1.2 + 0.2 = 2.7 s
    assert row[0] == pytest.approx(2.4 / 2.7, abs=1e-11)
    assert row[1] == pytest.approx(2.7, abs=1e-11)
    assert row[2] == 4


def test_speed_change_interpolates_speed_one_second_earlier(staged):
    d = _clean(staged, "P1", 9)
    expected_before = [20.0, 20.75, 20.5 + 2.5 * 0.2 / 0.3, 23.0 - 3.0 * 0.6 / 0.9,
                       20.0 + 1.5 * 0.3 / 0.7]
    assert d.speed_before_mph.isna().tolist()[:2] == [True, True]
    np.testing.assert_allclose(d.speed_before_mph.iloc[2:7], expected_before, atol=1e-9)
    assert d.speed_before_mph.iloc[8] == pytest.approx(21.0, abs=1e-9)
    assert d.eligible.tolist() == [False, False, True, True, True, True, True, False, True]
    assert d.follows.iloc[[2, 3, 4, 5, 6, 8]].tolist() == [True, True, True, False, False, True]
    pct = staged.execute("SELECT follow_pct, eligible_s FROM follow_pct WHERE participant_id = "
                         "'P1' AND scenario = 9 AND intersection = 1").fetchall()[0]
    # following 0.3 + 0.9 + 0.7 + 0.6 = 2.5 s of eligible 2.5 + 0.6 + 0.5 = 3.6 s
    assert pct[0] == pytest.approx(2.5 / 3.6, abs=1e-11)
    assert pct[1] == pytest.approx(3.6, abs=1e-11)


def test_interpolation_survives_decimal_time_stamps(staged):
    d = _clean(staged, "P2", 9)
    # samples from t = 1.0 on have one exactly 1 s earlier: v_before = 19 + t, dv = 1.0
    eligible = d[d.eligible]
    assert eligible.time_s.round(6).tolist() == [round(1.0 + 0.1 * i, 6) for i in range(6)]
    np.testing.assert_allclose(eligible.speed_before_mph, 19.0 + eligible.time_s, atol=1e-9)
    np.testing.assert_allclose(eligible.dv_mph, 1.0, atol=1e-9)
    assert eligible.follows.all()


def test_cells_without_eligible_samples_have_no_follow_percentage(staged):
    cells = staged.execute("SELECT participant_id, scenario, intersection FROM follow_pct "
                           "ORDER BY ALL").fetchall()
    # P1 scenario 5 intersection 2 is in the area but had no recommendation: absent, not 0;
    # scenario 1 (no information) never has one
    assert cells == [("P1", 5, 1), ("P1", 9, 1), ("P2", 9, 1)]
    passes = staged.execute("SELECT participant_id, scenario, intersection, has_follow_pct "
                            "FROM pass_energy ORDER BY ALL").fetchall()
    assert ("P1", 5, 2, False) in passes and ("P1", 1, 1, False) in passes


def test_thresholds_come_from_the_parameters(tmp_path):
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    write_run(raw, "P1_S5.csv", _recommended_run())
    # a 1 mph tolerance: |2|, |4|, |3|, |3| all exceed it, so the cell is eligible and its
    # follow percentage is a true zero; a 195 m area leaves out the sample at d = 200
    from dataclasses import replace
    con = stage(raw, replace(SPARSE, recommended_speed_tolerance_mph=1.0,
                             zone_upstream_m=195.0))
    row = con.execute("SELECT follow_pct, eligible_s FROM follow_pct").fetchall()
    con.close()
    # eligible 0.3 + 1.2 + 0.2 = 1.7 s, none follows
    assert row == [(0.0, pytest.approx(1.7, abs=1e-11))]
