"""The eco-cacc job: reads the calibrated models, writes documented tables and a report."""

from __future__ import annotations

import duckdb
import pytest

from pipeline.calibration import run_calibrate
from pipeline.eco_cacc_job import run_eco_cacc
from tests.conftest import write_vtcpfm_logs

SMALL_GRID = """
speeds_kmh = [30.0, 50.0]
times_to_green_s = [0.0, 10.0, 25.0]
d_up_m = [250.0]
profile_times_to_green_s = [0.0, 25.0]
"""


def _calibrated(tmp_path, n_trips: int = 3):
    """Logs of ``n_trips`` trips calibrated into a fresh warehouse, and the small grid's
    config: (raw dir, warehouse, reports dir, config)."""
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=n_trips, n_per_trip=300)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    run_calibrate(raw, db, rep)
    cfg = tmp_path / "eco.toml"
    cfg.write_text(SMALL_GRID)
    return raw, db, rep, cfg


def test_eco_cacc_job_writes_tables_and_report(tmp_path):
    _, db, rep, cfg = _calibrated(tmp_path)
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
    _, db, rep, _ = _calibrated(tmp_path)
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
    assert "(d_down: 500 m, the `d_down_m` parameter)" in text
    assert "(d_down: the distance to reach the limit from rest at throttle 0.3)" not in text
    # too steep for the default d_down: every row infeasible with the reason, and the
    # report says there is nothing to draw (the job crashed on the empty profiles)
    (tmp_path / "steep.toml").write_text(SMALL_GRID + "grade = 0.08\n")
    run_eco_cacc(db, rep, tmp_path / "steep.toml")
    text = (rep / "eco_cacc.md").read_text()
    assert "No speed profiles: no approach they draw is feasible" in text
    assert "give d_down_m" in text
    # nothing is feasible, so nothing stops: the report does not say case 2 does
    assert "case 2 stops" not in text


def test_the_deceleration_bound_holds_every_strategy_of_the_job(tmp_path):
    # a comfort bound of 2 m/s^2: no plan brakes harder, the slow approach that needs a
    # hard stop becomes infeasible with the bound in its reason, and the report says it
    _, db, rep, _ = _calibrated(tmp_path)
    grid = ("speeds_kmh = [30.0, 60.0]\ntimes_to_green_s = [10.0, 25.0]\n"
            "d_up_m = [60.0, 250.0]\nprofile_times_to_green_s = [25.0]\n")
    (tmp_path / "soft.toml").write_text(grid + "max_decel_mps2 = 2.0\n")
    (tmp_path / "study.toml").write_text(grid)
    found = {}
    for name in ("study", "soft"):
        run_eco_cacc(db, rep, tmp_path / f"{name}.toml")
        con = duckdb.connect(str(db), read_only=True)
        found[name] = con.execute("""SELECT max(decel_mps2) FILTER (WHERE feasible),
                count(*) FILTER (WHERE NOT feasible),
                string_agg(DISTINCT reason, ' | ') FILTER (WHERE NOT feasible)
            FROM eco_cacc_eval""").fetchone()
        stored = con.execute("SELECT max(decel_mps2) FROM eco_cacc_eval_idle").fetchone()[0]
        con.close()
        assert stored <= (2.0 if name == "soft" else 5.9) + 1e-12  # re-optimised: bound too
    # 60 km/h, 60 m from the line: stopping takes (60/3.6)^2 / 120 = 2.31 m/s^2
    assert found["study"][0] > 2.0 and found["study"][1] == 0
    assert found["soft"][0] <= 2.0 + 1e-12 and found["soft"][1] > 0
    assert "(needs 2.31 m/s^2 > 2)" in found["soft"][2]  # base cannot stop in 60 m
    assert "(a ≤ 2 m/s², the `max_decel_mps2` parameter" in (rep / "eco_cacc.md").read_text()


@pytest.mark.parametrize(("line", "message"), [
    ("max_decel_mps2 = 1.0", "comfort_decel_mps2 must be in"),
    ("max_decel_mps2 = 6.5", r"max_decel_mps2 must be in \(0, 5.9\]"),
    ("max_decel_mps2 = -1.0", "max_decel_mps2 must be a number > 0"),
    ("speeds_kmh = [20.0, 30.0, 20.0]", "speeds_kmh lists 20 more than once"),
    ("d_up_m = [150.0, 150.0]", "d_up_m lists 150 more than once"),
    ("[grade_sweep]\ngrades = [0.03, 0.0, 0.03]", r"\[grade_sweep\]: grades lists 0.03 more"),
    ("[grade_sweep]\ngrades = [-0.2]", r"\[grade_sweep\]: grades must be a number within \+/- 0.15"),
    ("[grade_sweep]\nspeed_limit_kmh = 0.0", "speed_limit_kmh must be a number > 0"),
])
def test_bad_eco_cacc_parameters_are_config_errors(tmp_path, line, message):
    from pipeline.config import ConfigError, load_params
    from pipeline.eco_cacc_job import EcoCaccParams

    cfg = tmp_path / "bad.toml"
    cfg.write_text(line + "\n" + ("heatmap_d_up_m = 150.0\n" if "d_up_m" in line else ""))
    with pytest.raises(ConfigError, match=message):
        load_params(EcoCaccParams, cfg)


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
    raw, db, rep, cfg = _calibrated(tmp_path)
    run_eco_cacc(db, rep, cfg)
    db.unlink()
    run_calibrate(raw, db, rep)  # a new warehouse file: no eco_cacc tables
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    tables = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables()").fetchall()}
    con.close()
    assert {"eco_cacc_eval", "eco_cacc_saving", "eco_cacc_summary", "eco_cacc_profile"} <= tables


def _held_plan_fuel_ml(vehicle, decided_under, model, speeds, t_r, d_up, strategy):
    """Fuel (mL) of the plans decided under ``decided_under``, rerun under ``model``
    through the optimiser's own plan runner (reference for the fuel basis)."""
    import numpy as np

    from pipeline import eco_cacc as ec

    ctx = ec._context(vehicle, decided_under, 0.0, ec.DEFAULT_SETTINGS)
    rows = ec._prepare_rows(ctx, speeds, t_r, d_up, None, None, None, 65.0)
    dec = ec._evaluate(ctx, rows, strategy, ec.DEFAULT_GRID)
    sel = np.flatnonzero(dec["feasible"])
    run = ec._run_plans(ec._context(vehicle, model, 0.0, ec.DEFAULT_SETTINGS), rows, dec, sel)
    return 1000.0 * run[0].fuel


def test_the_saving_interval_equals_the_plans_rerun_under_each_resampled_model():
    # reference: every resampled model's fuel of the held plans, by rerunning them (not
    # through the fuel basis), summed per case, saving and percentiles by hand
    import numpy as np

    from pipeline import eco_cacc as ec
    from pipeline.eco_cacc_job import HELD_PLANS_NOTE, saving_uncertainty
    from pipeline.fuel_model import PUBLISHED_COEFFICIENTS, QuadraticFuelModel
    from tests.test_eco_cacc import BUS

    point = QuadraticFuelModel(*PUBLISHED_COEFFICIENTS["diesel"])
    rng = np.random.default_rng(5)
    draws = np.array([point.a0, point.a1, point.a2]) * rng.normal(1.0, 0.05, (12, 3))
    axes = ([30.0, 55.0], [0.0, 10.0, 30.0], [150.0, 250.0])
    speeds, t_r, d_up = (m.ravel() for m in np.meshgrid(*axes, indexing="ij"))
    grid = ec.evaluation_grid(BUS, point, *axes, fuel_basis=True).assign(vehicle_type="diesel")
    table = saving_uncertainty(grid, {"diesel": draws})
    eco = grid[grid.strategy == "eco_cacc"].reset_index(drop=True)
    for versus in ("base", "glosa"):
        held = {s: np.array([_held_plan_fuel_ml(BUS, point, QuadraticFuelModel(*d), speeds,
                                                t_r, d_up, s) for d in draws])
                for s in ("eco_cacc", versus)}
        for case in ["all", *sorted(eco.case.unique())]:
            mask = np.ones(len(eco), bool) if case == "all" else (eco.case == case).to_numpy()
            saving = 100 * (held[versus][:, mask].sum(1) - held["eco_cacc"][:, mask].sum(1)) \
                / held[versus][:, mask].sum(1)
            row = table[(table.versus == versus) & (table.case == case)].iloc[0]
            assert row.approaches == mask.sum() and row.n_resamples == 12
            np.testing.assert_allclose([row.boot_mean, row.boot_se, row.ci_low, row.ci_high],
                                       [saving.mean(), saving.std(ddof=1),
                                        *np.quantile(saving, [0.025, 0.975])], rtol=1e-9)
            assert row.note == HELD_PLANS_NOTE
    # the resamples' spread is the interval's: none when every resample is the point model
    # the idle-rate pricing at a0 itself changes nothing
    from pipeline.eco_cacc_job import idle_sensitivity

    at_a0 = idle_sensitivity(grid, {"diesel": (BUS, point)}, {"diesel": point.a0})
    np.testing.assert_allclose(at_a0.saving_pct_idle, at_a0.saving_pct, rtol=1e-12)
    assert list(at_a0.case[:1]) == ["all"] and set(at_a0.versus) == {"base", "glosa"}
    same = saving_uncertainty(grid, {"diesel": np.tile([point.a0, point.a1, point.a2], (5, 1))})
    assert (same.ci_high - same.ci_low).abs().max() < 1e-9
    one = saving_uncertainty(grid, {"diesel": draws[:1]})
    assert one.ci_low.isna().all() and one.note.str.contains("fewer than 2").all()
    assert saving_uncertainty(grid, {}).empty


def test_idle_pricing_moves_both_strategies_rest_by_hand():
    # two approaches, both strategies resting: by hand, a0 = 2 mL/s, idle 0.5 mL/s, so each
    # second at rest costs 1.5 mL less
    import pandas as pd

    from pipeline.eco_cacc_job import idle_sensitivity
    from pipeline.fuel_model import QuadraticFuelModel

    rows = [("eco_cacc", 50.0, 100.0, 4.0, "2"), ("eco_cacc", 30.0, 60.0, 0.0, "1"),
            ("base", 50.0, 110.0, 20.0, "2"), ("base", 30.0, 70.0, 10.0, "2")]
    frame = pd.DataFrame([{"vehicle_type": "diesel", "initial_speed_kmh": v,
                           "time_to_green_s": 10.0, "d_up_m": 200.0, "strategy": st,
                           "case": case, "fuel_ml": fuel, "rest_s": rest, "feasible": True}
                          for st, v, fuel, rest, case in rows])
    out = idle_sensitivity(frame, {"diesel": (None, QuadraticFuelModel(2e-3, 0.0, 0.0))},
                           {"diesel": 0.5e-3})
    every = out[(out.versus == "base") & (out.case == "all")].iloc[0]
    eco, other = 160.0 - 1.5 * 4.0, 180.0 - 1.5 * 30.0
    assert every.saving_pct == pytest.approx(100 * 20 / 180, rel=1e-10)  # stored: 12 digits
    assert every.saving_pct_idle == pytest.approx(100 * (other - eco) / other, rel=1e-10)
    assert (every.rest_s_eco, every.rest_s_other, every.approaches) == (4.0, 30.0, 2)
    case2 = out[(out.versus == "base") & (out.case == "2")].iloc[0]
    assert case2.saving_pct_idle == pytest.approx(100 * ((110 - 30) - (100 - 6)) / (110 - 30))
    assert out[out.versus == "glosa"].empty


def test_reoptimised_idle_plans_are_summed_over_the_summarys_approaches_by_hand():
    # the hand-made plans above, and Eco-CACC re-optimised for the idle rate: the 50 km/h
    # approach changes its deceleration (stops, rests 8 s, 90 mL), the 30 km/h one keeps
    # its plan (60 mL); the groups are the held plans' cases, as in eco_cacc_summary
    import math

    import pandas as pd

    from pipeline.eco_cacc_job import idle_sensitivity
    from pipeline.fuel_model import QuadraticFuelModel

    keys = {"vehicle_type": "diesel", "time_to_green_s": 10.0, "d_up_m": 200.0}
    held = [("eco_cacc", 50.0, 100.0, 4.0, "2", 1.2, 0.4, 30.0),
            ("eco_cacc", 30.0, 60.0, 0.0, "1", math.nan, 0.6, 40.0),
            ("base", 50.0, 110.0, 20.0, "2", 1.5, 0.5, 33.0),
            ("base", 30.0, 70.0, 10.0, "2", 1.5, 0.5, 41.0)]
    frame = pd.DataFrame([{**keys, "initial_speed_kmh": v, "strategy": st, "case": case,
                           "fuel_ml": fuel, "rest_s": rest, "feasible": True,
                           "decel_mps2": a, "throttle": f, "travel_time_s": tt}
                          for st, v, fuel, rest, case, a, f, tt in held])
    again = pd.DataFrame([{**keys, "initial_speed_kmh": v, "strategy": "eco_cacc",
                           "fuel_ml": fuel, "rest_s": rest, "stops": stops, "feasible": True,
                           "decel_mps2": a, "throttle": f, "travel_time_s": tt}
                          for v, fuel, rest, stops, a, f, tt in (
                              (50.0, 90.0, 8.0, 1, 0.6, 0.4, 34.0),
                              (30.0, 60.0, 0.0, 0, math.nan, 0.6, 40.0))])
    models = {"diesel": (None, QuadraticFuelModel(2e-3, 0.0, 0.0))}
    out = idle_sensitivity(frame, models, {"diesel": 0.5e-3}, again)
    every = out[(out.versus == "base") & (out.case == "all")].iloc[0]
    other = 180.0 - 1.5 * 30.0  # each second at rest 1.5 mL cheaper, as above
    assert (every.fuel_ml_eco_idle, every.fuel_ml_other_idle) == (160.0 - 1.5 * 4.0, other)
    assert (every.fuel_ml_eco_reoptimised, every.plans_changed, every.rest_s_eco_reoptimised,
            every.stopping_eco_reoptimised) == (150.0, 1, 8.0, 1)
    assert every.saving_pct_idle_reoptimised == pytest.approx(100 * (other - 150) / other,
                                                              rel=1e-10)
    assert every.mean_time_cost_s_reoptimised == pytest.approx(((34 - 33) + (40 - 41)) / 2)
    case2 = out[(out.versus == "base") & (out.case == "2")].iloc[0]
    assert case2.fuel_ml_eco_reoptimised == 90.0 and case2.plans_changed == 1
    assert case2.mean_time_cost_s_reoptimised == pytest.approx(1.0)
    assert case2.saving_pct_idle_reoptimised == pytest.approx(100 * (80 - 90) / 80)
    case1 = out[(out.versus == "base") & (out.case == "1")].iloc[0]
    assert case1.plans_changed == 0  # NaN deceleration equals NaN: the same plan
    # a re-optimised plan missing (or infeasible) for an approach summed: no sum, no saving
    gap = idle_sensitivity(frame, models, {"diesel": 0.5e-3}, again.iloc[:1])
    row = gap[(gap.versus == "base") & (gap.case == "all")].iloc[0]
    assert pd.isna(row.fuel_ml_eco_reoptimised) and pd.isna(row.saving_pct_idle_reoptimised)
    assert gap[gap.case == "2"].iloc[0].fuel_ml_eco_reoptimised == 90.0
    # without re-optimised plans the columns are NULL and the priced ones unchanged
    plain = idle_sensitivity(frame, models, {"diesel": 0.5e-3})
    assert plain.saving_pct_idle_reoptimised.isna().all()
    pd.testing.assert_series_equal(plain.saving_pct_idle, out.saving_pct_idle)
    with pytest.raises(ValueError, match="more than once"):
        idle_sensitivity(frame, models, {"diesel": 0.5e-3}, pd.concat([again, again]))


def test_the_report_states_the_saving_interval_and_the_job_follows_the_resamples(tmp_path,
                                                                               capsys):
    import numpy as np

    raw, db, rep, cfg = _calibrated(tmp_path, n_trips=6)
    con = duckdb.connect(str(db))
    # the stored resamples are the bootstrap's: their spread is fuel_model_convex_bootstrap's
    draws = con.execute("SELECT a0, a1 FROM fuel_model_convex_resamples WHERE source <> "
                        "'not_fitted' ORDER BY replicate").fetchnumpy()
    boot = dict(con.execute("SELECT coefficient, [boot_mean, boot_se, ci_low, ci_high] FROM "
                            "fuel_model_convex_bootstrap WHERE coefficient <> 'a2'").fetchall())
    for name in ("a0", "a1"):
        x = draws[name]
        np.testing.assert_allclose(boot[name], [x.mean(), x.std(ddof=1),
                                                *np.quantile(x, [0.025, 0.975])], rtol=1e-9)
    # an unfitted resample (NULL coefficients) is left out, not propagated as NaN
    con.execute("UPDATE fuel_model_convex_resamples SET source = 'not_fitted', a0 = NULL, "
                "a1 = NULL, a2 = NULL WHERE replicate = 2")
    n_fitted = con.execute("SELECT count(*) FROM fuel_model_convex_resamples WHERE source "
                           "<> 'not_fitted'").fetchone()[0]
    con.close()
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("""
        SELECT u.approaches, s.approaches, u.boot_mean, s.saving_pct, u.boot_se, u.ci_low,
               u.ci_high, u.n_resamples, u.vehicle_type, u.versus, u."case"
        FROM eco_cacc_summary AS s
        LEFT JOIN eco_cacc_saving_uncertainty AS u USING (vehicle_type, versus, "case")
        ORDER BY s.vehicle_type, s.versus, s."case" = 'all' DESC, s."case"
        """).fetchall()
    con.close()
    # one row per summary row, over the same approaches, near the summary's saving
    for n_u, n_s, mean, point, se, low, high, n, *_ in rows:
        assert n_u == n_s and n == n_fitted > 100 and low < high
        assert abs(mean - point) < 3 * se
    text = (rep / "eco_cacc.md").read_text()
    main = text.split("## Eco-CACC on the simulator study's roads")[0]  # not the grade sweep
    lines = [line for line in main.splitlines() if line.startswith("| diesel |")]
    assert len(lines) == len(rows) >= 4  # the small grid: 2 comparisons x (all, cases)
    for line, (*_, low, high, _, vt, versus, case) in zip(lines, rows, strict=True):
        assert line.startswith(f"| {vt} | {versus} | {case} |")
        assert f"| [{low:.2f}, {high:.2f}] |" in line
    assert "95 % interval (fuel model)" in text
    assert f"over the calibration's {n_fitted} resampled convex models" in text
    # the idle-at-rest saving, recomputed from the plans' fuel and time at rest
    con = duckdb.connect(str(db), read_only=True)
    idle = con.execute("""
        WITH rates AS (
            SELECT o.scope_id AS vehicle_type, o.fuel_rate_lps AS idle, m.a0
            FROM fuel_model_opmode AS o JOIN fuel_model AS m USING (scope, scope_id)
            WHERE o.scope = 'vehicle_type' AND o.opmode = 1 AND m.model = 'convex'),
        priced AS (
            SELECT e.*, e.fuel_ml - 1000 * (r.a0 - r.idle) * e.rest_s AS fuel_idle
            FROM eco_cacc_eval AS e JOIN rates AS r USING (vehicle_type) WHERE e.feasible),
        pairs AS (
            SELECT x.vehicle_type, y.strategy AS versus, x.fuel_idle AS eco, y.fuel_idle AS other
            FROM priced AS x JOIN priced AS y
              USING (vehicle_type, initial_speed_kmh, time_to_green_s, d_up_m)
            WHERE x.strategy = 'eco_cacc' AND y.strategy <> 'eco_cacc')
        SELECT p.vehicle_type, p.versus, 100 * (sum(other) - sum(eco)) / sum(other),
               any_value(i.saving_pct_idle), any_value(i.saving_pct), any_value(s.saving_pct),
               sum(i.rest_s_other) > 0
        FROM pairs AS p JOIN eco_cacc_idle_sensitivity AS i
          ON i.vehicle_type = p.vehicle_type AND i.versus = p.versus AND i."case" = 'all'
        JOIN eco_cacc_summary AS s
          ON s.vehicle_type = p.vehicle_type AND s.versus = p.versus AND s."case" = 'all'
        GROUP BY ALL ORDER BY ALL""").fetchall()
    con.close()
    assert len(idle) == 2  # base and GLOSA, one vehicle type
    for _, _, want, got, point, summary, _ in idle:
        assert got == pytest.approx(want, rel=1e-9) and point == pytest.approx(summary, rel=1e-9)
    assert idle[0][1] == "base" and idle[0][6]  # base waits at red in this grid
    assert "saving % (idle at rest)" in text and "All approaches: against base, diesel" in text
    assert "saving % (idle at rest, re-optimised)" in text
    # another idle rate (the calibration rerun on other data) is another input: a rebuild
    con = duckdb.connect(str(db))
    con.execute("UPDATE fuel_model_opmode SET fuel_rate_lps = fuel_rate_lps * 0.9 "
                "WHERE scope = 'vehicle_type' AND opmode = 1")
    con.close()
    capsys.readouterr()
    run_eco_cacc(db, rep, cfg)
    assert "up to date" not in capsys.readouterr().err
    run_eco_cacc(db, rep, cfg)
    assert "up to date" in capsys.readouterr().err
    # other resamples (the calibration rerun elsewhere) are other inputs: a rebuild
    con = duckdb.connect(str(db))
    con.execute("UPDATE fuel_model_convex_resamples SET a0 = a0 * 1.01 WHERE replicate = 1")
    con.close()
    capsys.readouterr()
    run_eco_cacc(db, rep, cfg)
    assert "up to date" not in capsys.readouterr().err
    # a calibration without resamples: the table is empty and the report has no interval
    (tmp_path / "cal.toml").write_text("a2_bootstrap_replicates = 0\n")
    run_calibrate(raw, db, rep, tmp_path / "cal.toml")
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    assert con.execute("SELECT count(*) FROM eco_cacc_saving_uncertainty").fetchone()[0] == 0
    con.close()
    assert "interval (fuel model)" not in (rep / "eco_cacc.md").read_text()
    # long reds on short zones, where waiting at the line pays, and an idle rate of half
    # a0: Eco-CACC re-optimised for it changes plans; its stored plans price to their fuel,
    # cost no more than the held plans priced the same way, and sum to the sensitivity's
    resting = tmp_path / "resting.toml"
    resting.write_text("speeds_kmh = [45.0, 55.0, 65.0]\ntimes_to_green_s = [35.0, 45.0]\n"
                       "d_up_m = [150.0, 200.0]\nheatmap_d_up_m = 150.0\n"
                       "profile_d_up_m = 150.0\nprofile_times_to_green_s = [35.0]\n")
    con = duckdb.connect(str(db))
    con.execute("""UPDATE fuel_model_opmode AS o SET fuel_rate_lps = 0.5 * m.a0
        FROM fuel_model AS m WHERE o.scope = 'vehicle_type' AND o.opmode = 1
        AND m.scope = o.scope AND m.scope_id = o.scope_id AND m.model = 'convex'""")
    con.close()
    run_eco_cacc(db, rep, resting)
    con = duckdb.connect(str(db), read_only=True)
    check = con.execute("""
        WITH m AS (SELECT scope_id AS vehicle_type, a0, a1, a2 FROM fuel_model
                   WHERE scope = 'vehicle_type' AND model = 'convex'),
        j AS (SELECT i.*, e.fuel_ml AS fuel_held, e.rest_s AS rest_held, m.a0, m.a1, m.a2
              FROM eco_cacc_eval_idle AS i
              JOIN eco_cacc_eval AS e USING (vehicle_type, initial_speed_kmh, time_to_green_s,
                                             d_up_m, strategy)
              JOIN m USING (vehicle_type) WHERE i.feasible)
        SELECT count(*), max(abs(fuel_ml - (a0 * fuel_ml_per_a0 + a1 * fuel_ml_per_a1
                                            + a2 * fuel_ml_per_a2
                                            - 1000 * (a0 - idle_lps) * rest_s)) / fuel_ml),
               max(fuel_ml - (fuel_held - 1000 * (a0 - idle_lps) * rest_held)),
               sum(fuel_ml), any_value(idle_lps), any_value(a0)
        FROM j""").fetchone()
    sens = con.execute("""SELECT fuel_ml_eco_reoptimised, idle_lps, approaches, plans_changed,
               rest_s_eco_reoptimised, rest_s_eco, stopping_eco_reoptimised,
               saving_pct_idle_reoptimised, saving_pct_idle
        FROM eco_cacc_idle_sensitivity WHERE versus = 'base' AND "case" = 'all'""").fetchone()
    n_eco = con.execute("SELECT count(*) FROM eco_cacc_eval WHERE strategy = 'eco_cacc'"
                        ).fetchone()[0]
    con.close()
    assert check[0] == sens[2] == n_eco == 12  # every approach feasible in this grid
    assert check[1] < 1e-9 and check[2] < 0.05  # the basis; the grid refinement's precision
    assert sens[0] == pytest.approx(check[3], rel=1e-11) and sens[1] == check[4]
    assert check[4] == pytest.approx(0.5 * check[5], rel=1e-11)
    # cheaper waits: some plans change, rest longer and stop, and the saving grows
    assert sens[3] >= 1 and sens[4] > sens[5] and sens[6] >= 1 and sens[7] > sens[8]


def test_the_grade_sweep_on_the_jobs_own_road_reproduces_its_tables(tmp_path):
    # a sweep of the job's grid at the job's level road: the same plans (the sweep's zone
    # rule is the job's on a level road: throttle 0.5 needs less room than 0.3) and the
    # same summary, through the one summary SQL
    _, db, rep, _ = _calibrated(tmp_path)
    cfg = tmp_path / "same.toml"
    cfg.write_text(SMALL_GRID + "\n[grade_sweep]\ngrades = [0.0]\nspeed_limit_kmh = 65.0\n"
                   "speeds_kmh = [30.0, 50.0]\nd_up_m = [250.0]\n")
    run_eco_cacc(db, rep, cfg)
    con = duckdb.connect(str(db), read_only=True)
    try:
        plans = con.execute("SELECT * EXCLUDE (reason) FROM eco_cacc_eval ORDER BY ALL").fetchall()
        swept = con.execute("SELECT * EXCLUDE (reason) FROM eco_cacc_eval_grade "
                            "ORDER BY ALL").fetchall()
        summary = con.execute('SELECT * FROM eco_cacc_summary ORDER BY ALL').fetchall()
        by_grade = con.execute('SELECT * EXCLUDE (grade) FROM eco_cacc_grade_summary '
                               'ORDER BY ALL').fetchall()
        grades = con.execute("SELECT DISTINCT grade FROM eco_cacc_grade_summary").fetchall()
    finally:
        con.close()
    assert len(plans) == 18 and swept == plans
    assert len(summary) >= 4 and by_grade == summary and grades == [(0.0,)]
    text = (rep / "eco_cacc.md").read_text()
    assert "## Eco-CACC on the simulator study's roads (grade sweep)" in text
    assert "| 0 | base | 6 of 6 |" in text


def test_the_sweeps_zone_lets_the_base_driver_regain_the_limit_on_the_steepest_climb():
    # hand check of the zone rule with the test bus: the exit is the distance from rest to
    # the limit at throttle 0.5 on each grade where it reaches it (when longer than the
    # level rule at 0.3), so the base driver stopped at the line on red just makes it; a metre less and
    # it cannot. One exit serves every vehicle: the longest.
    import dataclasses

    from pipeline import eco_cacc as ec
    from pipeline.eco_cacc_job import GradeSweepParams, sweep_d_down_m
    from tests.test_eco_cacc import BUS, DIESEL

    settings = ec.DEFAULT_SETTINGS
    limit = 30 * 1.609344
    level = ec.default_d_down_m(BUS, limit, 0.3, 0.0)
    climb = ec.default_d_down_m(BUS, limit, 0.5, 0.03)
    assert climb > level  # on this bus the climb sets the zone
    sweep = GradeSweepParams(grades=(-0.03, 0.0, 0.03))
    assert sweep_d_down_m([BUS], sweep, settings) == climb
    assert sweep_d_down_m([BUS], GradeSweepParams(grades=(-0.03, 0.0)), settings) == level
    assert sweep_d_down_m([BUS], GradeSweepParams(d_down_m=333.0), settings) == 333.0
    heavy = dataclasses.replace(BUS, mass_kg=1.3 * BUS.mass_kg)
    heavy_climb = ec.default_d_down_m(heavy, limit, 0.5, 0.03)
    assert heavy_climb > climb and sweep_d_down_m([BUS, heavy], sweep, settings) == heavy_climb

    def base_stopped_at_the_line(d_down_m):  # 200 m at 30 km/h takes 24 s: waits for green
        return ec.evaluate_approach(BUS, DIESEL, ec.Approach(30.0, 45.0, 200.0, d_down_m=d_down_m,
                                                             speed_limit_kmh=limit, grade=0.03),
                                    "base")
    made_it = base_stopped_at_the_line(climb)
    assert made_it.feasible and made_it.stops == 1
    short = base_stopped_at_the_line(climb - 1.0)
    assert not short.feasible and "does not reach the speed limit" in short.reason
    # 65 km/h: throttle 0.5 cannot hold it up a 3 % climb (F <= R), so the climb sets no
    # zone (its base and GLOSA plans are infeasible, with the reason)
    high = GradeSweepParams(grades=(0.0, 0.03), speed_limit_kmh=65.0)
    with pytest.raises(ValueError, match="cannot reach"):
        ec.default_d_down_m(BUS, 65.0, 0.5, 0.03)
    assert sweep_d_down_m([BUS], high, settings) == ec.default_d_down_m(BUS, 65.0, 0.3, 0.0)
    # no exit at all: None, and every row of the sweep infeasible naming its parameter
    from pipeline.eco_cacc_job import NO_SWEEP_EXIT, EcoCaccParams, grade_sweep_evaluation
    unreachable = GradeSweepParams(grades=(0.0,), speed_limit_kmh=400.0, speeds_kmh=(30.0,))
    assert sweep_d_down_m([BUS], unreachable, settings) is None
    rows = grade_sweep_evaluation({"diesel": (BUS, DIESEL)},
                                  EcoCaccParams(times_to_green_s=(10.0,), grade_sweep=unreachable))
    assert len(rows) == 3 and not rows.feasible.any() and rows.d_down_m.isna().all()
    assert set(rows.reason) == {NO_SWEEP_EXIT} and "give grade_sweep.d_down_m" in NO_SWEEP_EXIT


def _sweep_rows(db):
    con = duckdb.connect(str(db), read_only=True)
    try:
        plans = con.execute("SELECT * FROM eco_cacc_eval_grade").df()
        summary = con.execute("""SELECT grade, versus, approaches, fuel_ml_eco, fuel_ml_other,
                saving_pct FROM eco_cacc_grade_summary WHERE "case" = 'all'""").fetchall()
    finally:
        con.close()
    return plans, summary


def test_the_grade_sweep_table_spans_its_grades_and_an_empty_sweep_writes_none(tmp_path):
    from pipeline.eco_cacc import DEFAULT_SETTINGS
    from pipeline.eco_cacc_job import (
        PAIR_KEYS,
        EcoCaccParams,
        _vehicles_and_models,
        sweep_d_down_m,
    )
    from pipeline.report.eco_cacc import _grade_label

    _, db, rep, cfg = _calibrated(tmp_path)
    run_eco_cacc(db, rep, cfg)  # the default sweep: the study's -3 %, level, +3 % at 30 mph
    plans, summary = _sweep_rows(db)
    (vehicle, _), = _vehicles_and_models(db, EcoCaccParams().duckdb).values()
    # 7 speeds x 3 times to green x 1 d_up (the sweep's 200 m) x 3 strategies per grade,
    # one zone for every grade: the rule's, at the sweep's limit
    assert plans.groupby("grade").size().to_dict() == {-0.03: 63, 0.0: 63, 0.03: 63}
    assert set(plans.d_up_m) == {200.0} and plans.feasible.all()
    exit_m = sweep_d_down_m([vehicle], EcoCaccParams().grade_sweep, DEFAULT_SETTINGS)
    assert plans.d_down_m.nunique() == 1 and plans.d_down_m.iloc[0] == pytest.approx(exit_m,
                                                                                    rel=1e-11)
    # the summary pairs plans within a grade: its sums, by hand from the plans
    keys = [*PAIR_KEYS, "grade"]
    eco = plans[plans.strategy == "eco_cacc"]
    text = (rep / "eco_cacc.md").read_text()
    assert len(summary) == 6
    for grade, versus, n, fuel_eco, fuel_other, saving in summary:
        both = eco.merge(plans[plans.strategy == versus], on=keys, suffixes=("_e", "_o"))
        both = both[both.grade == grade]
        assert n == len(both) == 21
        assert fuel_eco == pytest.approx(both.fuel_ml_e.sum(), rel=1e-11)
        assert fuel_other == pytest.approx(both.fuel_ml_o.sum(), rel=1e-11)
        row = next(line for line in text.splitlines()
                   if line.startswith(f"| diesel | {_grade_label(grade)} | {versus} | 21 of 21 | "))
        assert f"| {saving:.2f} |" in row
    # at 65 km/h throttle 0.5 cannot regain the limit up 3 %: those base and GLOSA plans
    # are infeasible, the report shows the grade with no approach and says why
    cfg.write_text(SMALL_GRID + "\n[grade_sweep]\ngrades = [0.0, 0.03]\n"
                   "speed_limit_kmh = 65.0\nspeeds_kmh = [30.0, 50.0]\n")
    run_eco_cacc(db, rep, cfg)
    plans, summary = _sweep_rows(db)
    up = plans[plans.grade == 0.03]
    assert up[up.strategy == "eco_cacc"].feasible.all() and not up[up.strategy != "eco_cacc"
                                                                   ].feasible.any()
    assert {g for g, *_ in summary} == {0.0}
    text = (rep / "eco_cacc.md").read_text()
    assert "| diesel | +0.03 | base | 0 of 6 | — |" in text
    assert "| diesel | +0.03 | glosa | does not reach the speed limit (65 km/h)" in text
    cfg.write_text(SMALL_GRID + "\n[grade_sweep]\ngrades = []\n")
    run_eco_cacc(db, rep, cfg)
    plans, summary = _sweep_rows(db)
    assert plans.empty and summary == []
    assert "grade sweep" not in (rep / "eco_cacc.md").read_text()
