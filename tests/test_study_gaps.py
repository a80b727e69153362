"""Logging gaps and missing passes: the max_dt_s rule and run_coverage, on hand-made runs
whose every expected number is worked out in the comments (the two faults the synthetic
sample plants: P047's 15 lost rows, P048's run ending before intersection 3)."""

from __future__ import annotations

import duckdb
import numpy as np
import pandas as pd
import pytest

from pipeline import ingest, study
from pipeline import study_clean as sc
from pipeline.config import ConfigError
from pipeline.physics import Vehicle
from tests.test_study_follow import stage, write_catalogs, write_run

BUS = sc.BusModel(Vehicle(12840.0, 0.78, 7.4, 1.25, 0.0328, 4.575, 0.94), 1e-3, 1e-4, 1e-8)


def _gap_run(pid: str = "P1", scenario: int = 5) -> list[tuple]:
    # 0.1 s steps from t = 0 to 1.0 (d 150 -> 140), then 15 rows lost: next sample at
    # t = 2.6 (a 1.6 s interval), then 0.1 s steps to 3.0. Every sample is in the area
    # with a recommendation of 28 mph; speed 28 (follows) except the sample before the gap
    # (t = 1.0, 40 mph: does not follow) -> 16 samples, 15 steps of 0.1 s and one of 1.6 s
    rows = []
    times = [round(0.1 * i, 1) for i in range(11)] + [round(2.6 + 0.1 * i, 1) for i in range(5)]
    for k, t in enumerate(times):
        v = 40 if t == 1.0 else 28
        rows.append((pid, scenario, f"{t:.1f}", 1, f"{150 - k:.1f}", v, "green", 28, None))
    return rows


def test_gap_weights_give_the_run_median_step_to_the_sample_before_a_gap():
    dt = np.array([0.1, 0.1, 1.6, 0.1, 0.1])
    weight, gap = sc.gap_weights_s(dt, np.array([0.1]), np.array([0]), 1.0)
    assert gap.tolist() == [False, False, True, False, False]
    assert weight.tolist() == [0.1, 0.1, 0.1, 0.1, 0.1]
    # no gap below the threshold: the weights are dt itself
    weight, gap = sc.gap_weights_s(dt, np.array([0.1]), np.array([0]), 2.0)
    assert not gap.any() and weight.tolist() == dt.tolist()


def test_below_fraction_of_a_linear_speed():
    # 0 -> 4 mph below 2 mph for half the interval; 1 -> 1.5 all of it; 3 -> 5 none
    got = sc.below_fraction(np.array([0.0, 1.0, 3.0, 4.0]), np.array([4.0, 1.5, 5.0, 0.0]), 2.0)
    assert got.tolist() == [0.5, 1.0, 0.0, 0.5]


def test_pass_fuel_bridges_a_gap_with_the_trapezoid():
    # one pass of three samples, dt 0.1, 2.0 (a gap), 0.1; flat road, no acceleration
    v = np.array([20.0, 20.0, 30.0])
    dt = np.array([0.1, 2.0, 0.1])
    rules = sc.FollowRules(200.0, 200.0, 3.0, 1.0, 0.5, 2.0, 10.0, 10.0, max_dt_s=1.0)
    zeros = np.zeros(3)
    gap = np.array([False, True, False])
    out = sc.pass_stats(np.zeros(3, np.int64), 1, dt, np.array([10.0, 9.0, 8.0]), v, zeros,
                        zeros, np.ones(3, bool), np.ones(3, bool), rules, BUS,
                        weight_s=np.array([0.1, 0.1, 0.1]), gap=gap,
                        next_speed_mph=np.array([20.0, 30.0, np.nan]),
                        next_accel=np.array([0.0, 0.0, np.nan]))
    from pipeline.fuel_model import vt_cpfm_fuel_rate_lps
    from pipeline.physics import vehicle_power_kw
    fc = vt_cpfm_fuel_rate_lps(vehicle_power_kw(BUS.vehicle, v * sc.MPH_TO_KMH, zeros, zeros),
                               BUS.a0, BUS.a1, BUS.a2)
    # left sums except across the gap: (FC(20) + FC(30)) / 2 * 2.0 s
    expected = fc[0] * 0.1 + (fc[1] + fc[2]) / 2 * 2.0 + fc[2] * 0.1
    assert out["fuel_ml"][0] == pytest.approx(expected * 1000.0, rel=1e-12)
    # mean speed over the elapsed 2.2 s: 20*0.1 + 25*2.0 + 30*0.1 = 55 mph s
    assert out["mean_speed_mph"][0] == pytest.approx(55.0 / 2.2, rel=1e-12)
    assert out["duration_s"][0] == pytest.approx(2.2)
    assert out["eligible_s"][0] == pytest.approx(0.3)
    assert out["n_gaps"].tolist() == [1] and out["gap_s"][0] == pytest.approx(2.0)


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    """P1: scenario 5 with a 1.6 s gap (intersection 1 only, so also missing passes 2-3);
    P2: scenario 5 at intersections 1-2 only (an aborted run); P3 has all three."""
    raw = tmp_path_factory.mktemp("gaps") / "raw"
    write_catalogs(raw, ["P1", "P2", "P3"])
    write_run(raw, "P1_S5.csv", _gap_run())
    for pid, inters in (("P2", (1, 2)), ("P3", (1, 2, 3))):
        rows = []
        for i in inters:
            rows += [(pid, 5, f"{0.1 * (len(rows) + k):.1f}", i, f"{150 - k}", 28, "green",
                      28, None) for k in range(5)]  # 0.1 s steps throughout: no gap
        write_run(raw, f"{pid}_S5.csv", rows)
    con = stage(raw)
    yield con
    con.close()


def test_gap_is_not_observed_time_in_the_follow_percentage(faulty):
    # with the rule: 16 samples of weight 0.1 each (the last and the one before the gap
    # get the run's median step, 0.1), 15 follow -> 15/16 = 0.9375;
    # without the rule the 40 mph sample would weigh 1.6 s: 1.5 / 3.1 = 0.4839
    pct, eligible_s = faulty.execute(
        "SELECT follow_pct, eligible_s FROM follow_pct WHERE participant_id = 'P1'").fetchall()[0]
    assert pct == pytest.approx(15 / 16, abs=1e-9)
    assert eligible_s == pytest.approx(1.6, abs=1e-9)
    row = faulty.execute("SELECT dt_s, weight_s, gap_after FROM sim_log_clean WHERE "
                         "participant_id = 'P1' AND time_s = 1.0").fetchall()[0]
    assert row[0] == pytest.approx(1.6) and row[1] == pytest.approx(0.1) and row[2]
    gaps = faulty.execute("SELECT n_gaps, gap_s, duration_s FROM pass_energy WHERE "
                          "participant_id = 'P1'").fetchall()[0]
    # the pass keeps its elapsed time: 14 steps of 0.1 + 1.6 + the last sample's median 0.1
    assert gaps[0] == 1 and gaps[1] == pytest.approx(1.6) and gaps[2] == pytest.approx(3.1)


def test_without_the_gap_rule_the_sample_before_the_gap_weighs_its_interval(tmp_path):
    # the check that the rule is what changes the number: max_dt_s = 2 s sees no gap
    raw = tmp_path / "raw"
    write_catalogs(raw, ["P1"])
    write_run(raw, "P1_S5.csv", _gap_run())
    con = stage(raw, study.StudyParams(max_dt_s=2.0))
    pct = con.execute("SELECT follow_pct FROM follow_pct").fetchall()[0][0]
    con.close()
    # following 15 x 0.1 = 1.5 s of eligible 1.5 + 1.6 = 3.1 s
    assert pct == pytest.approx(1.5 / 3.1, abs=1e-9)


def test_run_coverage_lists_missing_passes_and_gaps(faulty):
    rows = faulty.execute("SELECT participant_id, scenario, has_run, n_passes, n_missing, "
                          "missing_intersections, n_gaps FROM run_coverage WHERE "
                          "scenario = 5 ORDER BY participant_id").fetchall()
    assert rows == [("P1", 5, True, 1, 2, "2,3", 1), ("P2", 5, True, 2, 1, "3", 0),
                    ("P3", 5, True, 3, 0, None, 0)]
    # every participant with logs is expected in all nine scenarios: 3 x 9 runs
    n, missing_runs = faulty.execute("SELECT count(*), count(*) FILTER (WHERE NOT has_run) "
                                     "FROM run_coverage").fetchall()[0]
    assert (n, missing_runs) == (27, 24)


def test_summary_counts_missing_passes_as_incomplete(faulty):
    summary = {r["item"]: r["value"] for r in study.summary_rows(faulty)}
    # 27 expected runs x 3 intersections; passes present: 1 + 2 + 3 = 6
    assert summary["expected_passes"] == 81 and summary["passes"] == 6
    assert summary["missing_passes"] == 75
    assert summary["incomplete_passes"] == summary["partial_passes"] + 75
    assert summary["logging_gaps"] == 1 and summary["runs_with_gaps"] == 1


def test_paired_comparison_matches_intersections():
    # A has intersections 1-3 in both scenarios; B lacks intersection 3 in scenario 5.
    # Intersection 3 is far higher in both: an unmatched mean would give B a spurious
    # difference of (10 + 10 + 40) / 3 - (10 + 10) / 2 = 10
    rows = []
    for pid in ("A", "B", "C"):
        for scen in (1, 5):
            for i, value in ((1, 10.0), (2, 10.0), (3, 40.0)):
                if (pid, scen, i) == ("B", 5, 3):
                    continue
                rows.append({"participant_id": pid, "scenario": scen, "intersection": i,
                             "role": "none" if scen == 1 else "voice", "pair_index": 0,
                             "metric": value + (1.0 if scen == 5 else 0.0)
                             + (0.5 if pid == "C" else 0.0)})
    data = pd.DataFrame(rows)
    both, present, n_cells = study.matched_means(data, ["participant_id", "pair_index"],
                                                 ["intersection"], "role", "metric",
                                                 ("none", "voice"))
    assert present == 3 and n_cells == 8
    diff = (both["voice"] - both["none"]).to_numpy()
    np.testing.assert_allclose(diff, [1.0, 1.0, 1.0])


def test_max_dt_s_is_validated(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text("max_dt_s = 0\n")
    with pytest.raises(ConfigError, match="max_dt_s must be a positive number"):
        study.load_study_params(path)


def test_a_runs_last_sample_is_never_a_gap():
    # two runs sampled every 0.6 s with max_dt_s = 0.5: every inner interval is a gap, but
    # a run's last sample has no next one (its dt is the run's median step); it was flagged
    # and the pass integrals bridged it to a NaN next speed (NaN fuel in a complete pass)
    dt = np.array([0.6, 0.6, 0.6, 0.6, 0.6])
    weight, gap = sc.gap_weights_s(dt, np.array([0.6, 0.6]), np.array([0, 3]), 0.5)
    assert gap.tolist() == [True, True, False, True, False]
    assert weight.tolist() == [0.6] * 5


def test_box_rows_leave_out_values_a_pass_could_not_measure():
    # one NaN made every quartile NaN and the whiskers' min() fail on an empty array
    # ("zero-size array to reduction operation minimum"), stopping the study
    rows = study._box_rows({"figure": "f"}, np.array([1.0, np.nan, 2.0, 3.0]))
    assert rows == [{"figure": "f", "n": 3, "mean": 2.0, "q1": 1.5, "median": 2.0,
                     "q3": 2.5, "whisker_low": 1.0, "whisker_high": 3.0}]
    assert study._box_rows({"figure": "f"}, np.array([np.nan])) == []


def test_a_log_slower_than_max_dt_s_runs_and_its_report_lists_the_largest_runs(tmp_path):
    # the tiny study samples every 0.3-0.7 s (median about 0.5 s): with max_dt_s = 0.6
    # a quarter of the intervals are gaps. The job stopped on a NaN pass fuel ('zero-size
    # array') at 0.5; the report listed every run with a gap, which at a thousand
    # participants is thousands of lines
    from pipeline.report import study as rep
    from tests.test_study_pipeline import write_tiny_study
    raw = tmp_path / "raw"
    write_tiny_study(raw)
    cfg = tmp_path / "c.toml"
    # below the log's own step every interval would be a gap: one line naming the run
    cfg.write_text("max_dt_s = 0.4\n")
    with pytest.raises(ingest.InputError, match=r"^simulator/P01_S1\.csv: line 2: "
                       r"participant 'P01' scenario 1 is logged every 0\.\d+ s \(median "
                       r"step\), slower than max_dt_s = 0\.4 s.* \(and 53 more runs\)$"):
        study.run_study(raw, tmp_path / "wh.duckdb", tmp_path / "rep", cfg)
    cfg.write_text("max_dt_s = 0.6\n")
    study.run_study(raw, tmp_path / "wh.duckdb", tmp_path / "rep", cfg)
    text = (tmp_path / "rep" / "study.md").read_text()
    con = duckdb.connect(str(tmp_path / "wh.duckdb"), read_only=True)
    n_runs = con.execute("SELECT count(*) FROM run_coverage WHERE n_gaps > 0").fetchall()[0][0]
    nan_fuel = con.execute("SELECT count(*) FROM pass_energy WHERE complete AND "
                           "isnan(fuel_ml)").fetchall()[0][0]
    con.close()
    assert n_runs > rep.COVERAGE_ROWS and nan_fuel == 0
    assert (f"The {rep.COVERAGE_ROWS} largest of {n_runs} runs are shown; `run_coverage` "
            "lists every run.") in text
