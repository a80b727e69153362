"""The cleaning kernel (pipeline/clean.py) against brute-force definitions, and the
fleet-scale store against the exact fit on the same rows."""

from __future__ import annotations

import shutil

import duckdb
import numpy as np
import pandas as pd
import pytest

from pipeline import clean, fit_pass
from pipeline import fuel_model as fm
from pipeline.calibration import register_macros, run_calibrate
from pipeline.fuel_model import grouped_moment_arrays
from tests.conftest import VEHICLE_HEADER, vehicle_row, write_vtcpfm_logs

RNG = np.random.default_rng(11)


def _segments(n_rows: int, n_segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cuts = np.sort(RNG.choice(np.arange(1, n_rows), n_segments - 1, replace=False))
    start = np.zeros(n_rows, dtype=bool)
    start[0] = True
    start[cuts] = True
    first, last = clean.run_bounds(start)
    return start, first, last


def test_run_bounds_and_segmented_cumsum():
    start = np.array([True, False, False, True, True, False])
    first, last = clean.run_bounds(start)
    assert first.tolist() == [0, 0, 0, 3, 4, 4]
    assert last.tolist() == [2, 2, 2, 3, 5, 5]
    out = clean.segmented_cumsum(np.array([1.0, 2, 3, 4, 5, 6]), start)
    assert out.tolist() == [1, 3, 6, 4, 5, 11]


@pytest.mark.parametrize(("n", "w", "n_nan", "n_runs"), [(400, 3, 40, 7), (3000, 5, 12, 4)])
def test_running_median_matches_brute_force(n, w, n_nan, n_runs):
    # definition: median of the finite values of rows i-w..i+w inside the run (DuckDB's
    # median = quantile_cont(0.5): the mean of the two middle values for an even count)
    x = RNG.normal(600, 5, n)
    x[RNG.choice(n, n_nan, replace=False)] = np.nan
    _, first, last = _segments(n, n_runs)
    got = clean.running_median(x, first, last, w)
    for i in range(n):
        window = x[max(first[i], i - w):min(last[i], i + w) + 1]
        window = window[~np.isnan(window)]
        expect = np.median(window) if len(window) else np.nan
        np.testing.assert_equal(got[i], expect)


def test_windowed_slope_matches_least_squares_per_window():
    # definition: OLS slope of y on x over rows j of the segment with |x_j - x_i| <= h
    n, h = 300, 25.0
    step = RNG.uniform(0, 8, n)
    step[RNG.choice(n, 30, replace=False)] = 0.0  # stops: repeated x (ties)
    start, first, last = _segments(n, 4)
    x = clean.segmented_cumsum(step, start)
    y = 600 + 0.03 * x + RNG.normal(0, 0.2, n)
    y[RNG.choice(n, 20, replace=False)] = np.nan
    slope, span = clean.windowed_slope(x, y, first, last, h)
    for i in range(n):
        seg = np.arange(first[i], last[i] + 1)
        win = seg[np.abs(x[seg] - x[i]) <= h]
        assert span[i] == pytest.approx(x[win].max() - x[win].min(), abs=1e-12)
        ok = win[~np.isnan(y[win])]
        if len(ok) < 2 or np.ptp(x[ok]) == 0:
            assert np.isnan(slope[i])
            continue
        expect = np.polyfit(x[ok], y[ok], 1)[0]
        assert slope[i] == pytest.approx(expect, rel=1e-9, abs=1e-12)


def test_fill_within_runs_carries_forward_then_backward_then_default():
    start = np.array([True, False, False, True, False, True])
    first, last = clean.run_bounds(start)
    v = np.array([np.nan, 1.0, np.nan, np.nan, np.nan, np.nan])
    assert clean.fill_within_runs(v, first, last, 0.0).tolist() == [1, 1, 1, 0, 0, 0]


def test_lead_values_needs_same_segment_and_exact_spacing():
    t = np.array([0.0, 1, 2, 4, 5, 6])
    last = np.array([2, 2, 2, 5, 5, 5])
    f = np.array([10.0, 11, 12, 14, 15, 16])
    got = clean.lead_values(f, t, last, 1)
    np.testing.assert_equal(got, [11, 12, np.nan, 15, 16, np.nan])
    got = clean.lead_values(f, t, last, np.array([2, 2, 2, 0, 0, 0]))
    np.testing.assert_equal(got, [12, np.nan, np.nan, 14, 15, 16])


def test_lag_scan_moments_pair_each_row_with_the_sample_lag_seconds_later():
    # definition: for each lag L, the moments of (P+, fuel) over pairs (i, j) with j the
    # row lead_values finds (same segment, t_j - t_i == L exactly), per trip; centred
    # co-moments computed directly from the pairs (two-pass, by hand)
    n = 500
    trip = np.repeat([0, 1, 2], [240, 250, 10])
    t = np.cumsum(RNG.choice([1.0, 1.0, 1.0, 2.0, 7.0], n))
    start = np.append(True, (trip[1:] != trip[:-1]) | (np.diff(t) > 5))
    _, last = clean.run_bounds(start)
    power = np.maximum(RNG.normal(30, 40, n), 0.0)
    fuel = RNG.normal(0.004, 0.001, n)
    got = clean.lag_scan_moments(trip, power, fuel, t, last, 12)
    assert sorted(got) == [0, 1, 2]
    assert {v.shape for v in got.values()} == {(13, len(clean.LAG_MOMENT_FIELDS))}
    for code in range(3):
        rows = np.flatnonzero(trip == code)
        for lag in range(13):
            pairs = [(i, j) for i in rows for j in rows
                     if j - i == lag and j <= last[i] and t[j] - t[i] == lag]
            n_pairs, mean_p, mean_f, c_pp, c_pf, c_ff = got[code][lag]
            if not pairs:
                assert np.isnan(got[code][lag]).all()
                continue
            i, j = np.array(pairs).T
            assert n_pairs == len(pairs)
            data = np.vstack([power[i], fuel[j]])
            mean = data.mean(axis=1)
            centred = data - mean[:, None]
            np.testing.assert_allclose([mean_p, mean_f], mean, rtol=1e-14)  # summation order
            np.testing.assert_allclose([[c_pp, c_pf], [c_pf, c_ff]], centred @ centred.T,
                                       rtol=1e-13)


def test_consecutive_haversine_is_the_pairwise_formula_bit_for_bit():
    lat = RNG.uniform(-80, 80, 300)
    lon = RNG.uniform(-180, 180, 300)
    lat[7] = np.nan
    expect = clean.haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:])
    np.testing.assert_array_equal(clean.consecutive_haversine_m(lat, lon), expect)


def test_opmode_codes_match_the_sql_macro():
    # one bin table (fuel_model.OPMODE_SPEED_BANDS), two renderings: NumPy and SQL
    v = np.repeat(np.array([0.5, 5, 30, 39.9, 45, 70, 79, 81, 100]), 12)
    stp = np.tile(np.array([-5, 0, 1, 3, 5, 6, 8, 9, 11, 12, 20, 31.0]), 9)
    a = np.where(np.arange(len(v)) % 7 == 0, -1.0, 0.2)
    con = duckdb.connect()
    register_macros(con)
    frame = pd.DataFrame({"v": v, "a": a, "stp": stp})
    con.register("f", frame)
    sql = con.execute("SELECT moves_opmode(v, a, stp) FROM f").fetchnumpy()
    np.testing.assert_array_equal(fm.opmode_codes(v, a, stp), list(sql.values())[0])


def test_grouped_moments_match_direct_computation():
    g = RNG.integers(0, 5, 1000)
    cols = [RNG.normal(2, 1, 1000), RNG.normal(-1, 3, 1000)]
    keys, counts, means, comoments = grouped_moment_arrays(g, cols)
    assert keys.tolist() == [0, 1, 2, 3, 4]
    for key, n, mean, comoment in zip(keys, counts, means, comoments, strict=True):
        data = np.vstack([c[g == key] for c in cols])
        assert n == data.shape[1]
        np.testing.assert_allclose(mean, data.mean(axis=1), rtol=1e-14)
        centred = data - data.mean(axis=1, keepdims=True)
        np.testing.assert_allclose(comoment, centred @ centred.T, rtol=1e-12)


def _query(db, sql):
    con = duckdb.connect(str(db), read_only=True)
    try:
        return con.execute(sql).df()
    finally:
        con.close()


def test_trip_error_sums_match_per_row_definitions():
    # Brute force: per trip and model, the sums over rows with aligned fuel of y, yhat,
    # y^2, yhat^2, y yhat, (y - yhat)^2 and |y - yhat|, with yhat from equation (8)
    # (fuel_model.vt_cpfm_fuel_rate_lps) or the operating-mode table, row by row.
    n_rows = 3000
    bus = np.repeat([0, 1, 0, 2], [700, 800, 600, 900])  # runs of one bus, as stored
    trip = np.cumsum(np.append(True, np.diff(bus) != 0) | (RNG.random(n_rows) < 0.01)) - 1
    bus_ids = ["B1", "B2", "B3"]
    trip_keys = [(bus_ids[bus[np.flatnonzero(trip == k)[0]]], f"T{k}")
                 for k in range(trip.max() + 1)]
    trip_split = (np.arange(len(trip_keys)) % 2).astype(np.int8)
    aligned = RNG.normal(0.004, 0.002, n_rows)
    aligned[RNG.random(n_rows) < 0.05] = np.nan
    power = RNG.normal(40, 60, n_rows)
    opmode = RNG.choice([0, 1, 11, 21, 35], n_rows)
    batch = fit_pass.Batch(bus=bus, bus_ids=bus_ids, trip=trip, trip_keys=trip_keys,
                           component=np.zeros(n_rows, dtype=np.int64), component_keys=["c"],
                           t_s=np.arange(n_rows, dtype=float), fuel_lps=aligned,
                           aligned_lps=aligned, power_kw=power, opmode=opmode,
                           source_line=None, split_code=trip_split[trip],
                           trip_split=trip_split)
    type_of_bus = ["diesel", "hybrid", "diesel"]
    predictors = []
    for scope, owners in (("bus", bus_ids), ("vehicle_type", ["diesel", "hybrid"])):
        for i, owner in enumerate(owners):
            coef = (1e-3 * (i + 1), 8e-5 / (i + 1), 1e-8 * (-1) ** i)
            for model in ("convex", "unconstrained", "linear"):
                predictors.append(fit_pass.Predictor(scope, owner, model, coef, None))
            predictors.append(fit_pass.Predictor(scope, owner, "opmode", None,
                                                 {-1: 0.002, 1: 0.001 * (i + 1), 35: 0.01}))
    by_scope = {}
    for p in predictors:
        by_scope.setdefault((p.scope, p.scope_id), []).append(p)
    ok = ~np.isnan(aligned)
    sums = fit_pass.trip_power_sums(batch, ok)
    got = pd.DataFrame(fit_pass.trip_error_sums(batch, ok, by_scope, type_of_bus, sums))
    assert len(got) == 2 * 4 * len(trip_keys)
    # the per-trip sums of powers of P+ behind them (calibration_trip_moments), row by row
    records = fit_pass.trip_moment_records(batch, sums)
    assert len(records) == len(trip_keys)
    for r in records:
        k = trip_keys.index((r["bus_id"], r["trip_id"]))
        sel = ok & (trip == k)
        pp, y = np.maximum(power[sel], 0.0), aligned[sel]
        assert r["split"] == fit_pass.SPLITS[trip_split[k]] and r["n"] == sel.sum()
        for name, value in {"sum_p": pp.sum(), "sum_p2": (pp ** 2).sum(),
                            "sum_p3": (pp ** 3).sum(), "sum_p4": (pp ** 4).sum(),
                            "sum_y": y.sum(), "sum_yp": (y * pp).sum(),
                            "sum_yp2": (y * pp * pp).sum(), "sum_yy": (y * y).sum()}.items():
            assert r[name] == pytest.approx(value, rel=1e-12), (r, name)
    for row in got.itertuples():
        k = trip_keys.index((row.bus_id, row.trip_id))
        sel = ok & (trip == k)
        pred = next(p for p in by_scope[(row.scope, row.scope_id)] if p.model == row.model)
        y = aligned[sel]
        if pred.coefficients is None:
            h = np.array([pred.opmode_means.get(int(m), pred.opmode_means[-1])
                          for m in opmode[sel]])
        else:
            h = fm.vt_cpfm_fuel_rate_lps(power[sel], *pred.coefficients)
        assert row.split == fit_pass.SPLITS[trip_split[k]]
        assert row.n == len(y)
        expected = {"sy": y.sum(), "sh": h.sum(), "syy": (y * y).sum(), "shh": (h * h).sum(),
                    "syh": (y * h).sum(), "sse": ((y - h) ** 2).sum(),
                    "sae": np.abs(y - h).sum()}
        for name, value in expected.items():
            assert getattr(row, name) == pytest.approx(value, rel=1e-12), (row, name)


def test_fits_equal_the_exact_fit_on_the_same_rows(tmp_path):
    # Known answer: numpy least squares (lstsq, QR-based) on exactly the rows the view
    # bus_log_clean exposes; the pipeline's fits come from per-group moments pooled over
    # components. Equal to 1e-9 relative (the accuracy requirement).
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=6, n_per_trip=900)
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rows = _query(db, "SELECT power_kw, fuel_rate_aligned_lps AS y FROM bus_log_clean "
                      "WHERE split = 'calibration' AND fuel_rate_aligned_lps IS NOT NULL")
    p = np.maximum(rows.power_kw.to_numpy(), 0.0)
    y = rows.y.to_numpy()
    design = np.column_stack([np.ones_like(p), p, p * p])
    exact = np.linalg.lstsq(design, y, rcond=None)[0]
    models = _query(db, "SELECT model, a0, a1, a2 FROM fuel_model WHERE scope = 'bus'")
    got = models.set_index("model").loc["unconstrained", ["a0", "a1", "a2"]].to_numpy(float)
    np.testing.assert_allclose(got, exact, rtol=1e-9)
    # convex: a2 fixed by the sweep, (a0, a1) the least squares of y - a2 P^2 on (1, P)
    a2 = float(models.set_index("model").loc["convex", "a2"])
    exact_convex = np.linalg.lstsq(design[:, :2], y - a2 * p * p, rcond=None)[0]
    got = models.set_index("model").loc["convex", ["a0", "a1"]].to_numpy(float)
    np.testing.assert_allclose(got, exact_convex, rtol=1e-9)
    # the metrics' n and SSE are those of the same rows
    metrics = _query(db, "SELECT n, rmse_mls FROM fuel_model_metrics WHERE scope = 'bus' AND "
                         "model = 'unconstrained' AND split = 'calibration'")
    assert int(metrics.n.iloc[0]) == len(y)
    rmse = np.sqrt(np.mean((y - design @ exact) ** 2)) * 1000
    assert float(metrics.rmse_mls.iloc[0]) == pytest.approx(rmse, rel=1e-9)


def _variant(tmp_path, name: str, base, files: dict[str, list[str]]):
    """A raw tree ``name`` with ``base``'s catalog and the given bus files (lines)."""
    raw = tmp_path / name
    (raw / "bus").mkdir(parents=True)
    shutil.copy(base / "vehicles.csv", raw / "vehicles.csv")
    for file, lines in files.items():
        (raw / "bus" / file).write_text("\n".join(lines) + "\n")
    return raw


def _calibrated(tmp_path, raws: dict) -> dict:
    """Calibrate each raw tree into its own warehouse; name -> warehouse path."""
    dbs = {}
    for name, raw in raws.items():
        dbs[name] = tmp_path / f"{name}.duckdb"
        run_calibrate(raw, dbs[name], tmp_path / f"rep-{name}")
    return dbs


def test_trip_spanning_two_files_is_cleaned_as_one(tmp_path):
    # one trip split over two files, the second repeating the first's last 3 samples: the
    # two files form one component, the repeats are duplicates of the first file's rows,
    # and the result equals that of the single file
    whole = tmp_path / "whole"
    path = write_vtcpfm_logs(whole, n_trips=1, n_per_trip=600)
    lines = path.read_text().splitlines()
    split = _variant(tmp_path, "split", whole, {"a.csv": lines[:301],
                                                "b.csv": [lines[0]] + lines[298:]})
    dbs = _calibrated(tmp_path, {"whole": whole, "split": split})
    cols = "epoch(ts) AS t, segment, accel_mps2, grade, distance_m, power_kw, fuel_rate_aligned_lps"
    a = _query(dbs["whole"], f"SELECT {cols} FROM bus_log_clean ORDER BY t")
    b = _query(dbs["split"], f"SELECT {cols} FROM bus_log_clean ORDER BY t")
    pd.testing.assert_frame_equal(a, b)
    rejects = _query(dbs["split"], "SELECT source_file, source_line, reason FROM bus_log_rejects")
    assert list(rejects.source_file) == ["bus/b.csv"] * 3
    assert set(rejects.reason) == {"duplicate timestamp"}
    comps = _query(dbs["split"], "SELECT n_files FROM calibration_component")
    assert comps.n_files.tolist() == [2]


def test_fast_and_line_by_line_reads_agree(tmp_path):
    # the same rows through the typed fast path and through the line-by-line path (a
    # blank line sends a file there): identical clean rows, lineage shifted by the blank;
    # a CR-only copy gives the fast path's rows and lines exactly
    fast = tmp_path / "fast"
    path = write_vtcpfm_logs(fast, n_trips=2, n_per_trip=300)
    lines = path.read_text().splitlines()
    slow = _variant(tmp_path, "slow", fast, {"B1.csv": lines[:11] + [""] + lines[11:]})
    # classic Mac line endings (CR alone): the hash pass counts no data line, so the file
    # takes the line-by-line read, which DuckDB splits on CR
    cr_only = _variant(tmp_path, "cr", fast, {})
    (cr_only / "bus" / "B1.csv").write_bytes(("\r".join(lines) + "\r").encode())
    out = {}
    for name, db in _calibrated(tmp_path, {"fast": fast, "slow": slow, "cr": cr_only}).items():
        out[name] = _query(db, "SELECT * EXCLUDE (source_line), source_line FROM bus_log_clean "
                               "ORDER BY ts")
    lines_cr = out.pop("cr")
    lines_fast = out["fast"].pop("source_line").to_numpy()
    pd.testing.assert_frame_equal(lines_cr, out["fast"].assign(source_line=lines_fast))
    lines_slow = out["slow"].pop("source_line").to_numpy()
    pd.testing.assert_frame_equal(out["fast"], out["slow"])
    np.testing.assert_array_equal(lines_slow, np.where(lines_fast >= 12, lines_fast + 1,
                                                       lines_fast))


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_multi_file_scan_keeps_each_rows_file_and_line(tmp_path, fmt):
    # One typed scan reads the files of a batch together; each row's file comes from the
    # reader's file_index. Known answer: every row of bus Bk is in file Bk, with the line
    # (CSV: header = 1; Parquet: row number + 1) of its raw row. A bad line in the middle
    # file sends that file alone line by line; the files after it keep their lineage.
    raw = tmp_path / "raw"
    catalog = VEHICLE_HEADER
    for k, bus in enumerate(["B1", "B2", "B3"]):
        path = write_vtcpfm_logs(tmp_path / f"src{k}", n_trips=2, n_per_trip=150,
                                 bus_id=bus, seed=k)
        (raw / "bus").mkdir(parents=True, exist_ok=True)
        lines = path.read_text().splitlines()
        if bus == "B2" and fmt == "csv":
            lines[40] = "B2,T0,not-a-time,1,2,3,4"
        if fmt == "csv":
            (raw / "bus" / f"{bus}.csv").write_text("\n".join(lines) + "\n")
        else:
            frame = pd.read_csv(path)
            frame.to_parquet(raw / "bus" / f"{bus}.parquet", index=False)
        catalog += vehicle_row(bus)
    (raw / "vehicles.csv").write_text(catalog)
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rows = _query(db, "SELECT bus_id, source_file, source_line, ts FROM bus_log_clean")
    for bus, part in rows.groupby("bus_id"):
        assert set(part.source_file) == {f"bus/{bus}.{fmt}"}
        expect = np.arange(2, 2 + 300) if fmt == "csv" else np.arange(1, 1 + 300)
        if bus == "B2" and fmt == "csv":
            expect = expect[expect != 41]
        np.testing.assert_array_equal(np.sort(part.source_line.to_numpy()), expect)
    rejects = _query(db, "SELECT source_file, source_line FROM bus_log_rejects")
    assert rejects.values.tolist() == ([["bus/B2.csv", 41]] if fmt == "csv" else [])


def test_a_file_shorter_than_the_median_window_and_one_wholly_rejected_are_cleaned(tmp_path):
    # Regressions: a component with fewer rows than the altitude median window (2 * 5 + 1)
    # crashed the running median; one whose every row is quarantined crashed the kernel.
    raw = tmp_path / "raw"
    path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    lines = path.read_text().splitlines()
    # (a day later: a bus drives one trip at a time, overlapping trips stop the run)
    short = [",".join(ln.split(",")[:1] + ["SHORT", str(int(ln.split(",")[2]) + 86_400)]
                      + ln.split(",")[3:]) for ln in lines[1:4]]
    (raw / "bus" / "SHORT.csv").write_text("\n".join([lines[0], *short]) + "\n")
    negative = [",".join(ln.split(",")[:3] + ["-5"] + ln.split(",")[4:]) for ln in lines[1:50]]
    (raw / "bus" / "BAD.csv").write_text("\n".join([lines[0], *negative]) + "\n")
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    counts = _query(db, "SELECT source_file, raw_rows, clean_rows, rejected_rows "
                        "FROM calibration_file_counts ORDER BY 1").values.tolist()
    assert counts == [["bus/B1.csv", 400, 400, 0], ["bus/BAD.csv", 49, 0, 49],
                      ["bus/SHORT.csv", 3, 3, 0]]
    short_rows = _query(db, "SELECT count(*) AS n FROM bus_log_clean WHERE trip_id = 'SHORT'")
    assert int(short_rows.n.iloc[0]) == 3
    reasons = _query(db, "SELECT DISTINCT reason FROM bus_log_rejects "
                         "WHERE source_file = 'bus/BAD.csv'").reason.tolist()
    assert reasons == ["negative speed"]


@pytest.mark.parametrize("name", ["B*.csv", "B?.csv", "B{1}.csv", "B[1].csv"])
@pytest.mark.parametrize("bad_line", [False, True])
def test_file_names_that_look_like_glob_patterns_are_read_as_themselves(tmp_path, name,
                                                                        bad_line):
    # Regression: DuckDB's readers expand * ? [ in a listed path as a pattern (B*.csv,
    # B?.csv and B[1].csv all match B1.csv), which shifted or crashed the lineage. Paths
    # are escaped, so each file is read once, as itself, on the typed path and (a bad line
    # sends the file there) line by line; the raw directory's own name holds brackets too.
    raw = tmp_path / "raw[2026]"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=150, bus_id="B1")
    other = write_vtcpfm_logs(tmp_path / "other", n_trips=2, n_per_trip=100, bus_id="B2",
                              seed=3)
    lines = other.read_text().splitlines()
    if bad_line:
        lines[10] = "B2,T0,garbage"
    (raw / "bus" / name).write_text("\n".join(lines) + "\n")
    (raw / "vehicles.csv").write_text(VEHICLE_HEADER + vehicle_row("B1") + vehicle_row("B2"))
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    got = _query(db, "SELECT bus_id, source_file, count(*) AS n FROM bus_log_clean "
                     "GROUP BY ALL ORDER BY ALL").values.tolist()
    assert got == [["B1", "bus/B1.csv", 300], ["B2", f"bus/{name}", 199 if bad_line else 200]]
    rejects = _query(db, "SELECT source_file, source_line FROM bus_log_rejects")
    assert rejects.values.tolist() == ([[f"bus/{name}", 11]] if bad_line else [])


def test_catalog_change_recleans_only_that_bus(tmp_path):
    import json

    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200, bus_id="B1")
    write_vtcpfm_logs(tmp_path / "o", n_trips=2, n_per_trip=200, bus_id="B2", seed=3)
    shutil.copy(tmp_path / "o" / "bus" / "B2.csv", raw / "bus" / "B2.csv")
    (raw / "vehicles.csv").write_text(VEHICLE_HEADER + vehicle_row("B1") + vehicle_row("B2"))
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    text = (raw / "vehicles.csv").read_text().splitlines()
    text[2] = text[2].replace("12840.0", "13500.0")  # B2 heavier
    (raw / "vehicles.csv").write_text("\n".join(text) + "\n")
    run_calibrate(raw, db, tmp_path / "rep")
    t = json.loads((tmp_path / "calibrate_timings.json").read_text())
    assert (t["files_parsed"], t["files_from_cache"]) == (1, 1)


def test_worker_memory_share_divides_the_limit():
    # each of n workers gets 1/n of duckdb.memory_limit (in MiB, at least 64 MiB):
    # 3 GB = 3e9 B = 2861.02 MiB; 4 GiB = 4096 MiB (was read as 4000 MB); forms only
    # DuckDB reads ('3G', '80%') are read as DuckDB reads them (each worker used to get
    # the whole limit)
    from pipeline.calibration import _share_of
    from pipeline.config import memory_limit_mib

    assert _share_of("3GB", 2) == "1430MiB"
    assert _share_of("512MB", 4) == "122MiB"
    assert _share_of("100MB", 4) == "64MiB"
    assert _share_of("4 GiB", 1) == "4096MiB"
    assert _share_of("3G", 2) == f"{int(memory_limit_mib('3G') / 2)}MiB"
    assert 2700 < memory_limit_mib("3G") < 2900


def test_name_codes_are_dense_sorted_and_skip_unused_dictionary_entries():
    import pyarrow as pa

    from pipeline.clean_store import name_codes

    col = pa.chunked_array([
        pa.DictionaryArray.from_arrays(pa.array([1, 1], pa.int32()), pa.array(["z", "b", "u"])),
        pa.DictionaryArray.from_arrays(pa.array([0], pa.int32()), pa.array(["a", "b"]))])
    codes, names = name_codes(col)
    assert names == ["a", "b"]
    assert codes.tolist() == [1, 1, 0]
    codes, names = name_codes(pa.chunked_array([pa.array(["q", "p", "q"])]))
    assert (codes.tolist(), names) == ([1, 0, 1], ["p", "q"])


def test_trip_operations_of_a_stored_batch_by_hand(tmp_path):
    # hand-computed, through read_batch on a stored batch file: trip T1 in two segments,
    # t = 0, 1, 2 | 10, 11 s, then trip T2 at t = 0, 1 s; each sample counts the time to
    # the next sample of its segment (1, 1, 0 | 1, 0 | 1, 0 s: never across a segment or
    # a trip), distance is each segment's last distance_m, idle = opmode 1
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "batch.parquet"
    pq.write_table(pa.table({
        "component": ["c"] * 7, "bus_id": ["B1"] * 7,
        "trip_id": ["T1"] * 5 + ["T2"] * 2, "segment": [0, 0, 0, 1, 1, 0, 0],
        "t_s": [0.0, 1, 2, 10, 11, 0, 1],
        "fuel_rate_lps": [1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3, 7e-3],
        "power_kw": [0.0] * 7, "opmode": [21, 21, 1, 1, 21, 1, 21],
        "distance_m": [0.0, 10.0, 15.0, 0.0, 20.0, 0.0, 8.0]}), path)
    ctx = fit_pass.FleetContext(lag_s={"B1": 0},
                                split={("B1", "T1"): "calibration", ("B1", "T2"): "validation"},
                                vehicle_type={"B1": "diesel"})
    batch = fit_pass.read_batch(path, frozenset({"c"}), ctx, with_distance=True)
    np.testing.assert_array_equal(batch.dt_s, [1, 1, 0, 1, 0, 1, 0])
    t1, t2 = fit_pass.trip_operation_records(batch)
    assert (t1["trip_id"], t1["split"], t1["n"], t2["trip_id"], t2["split"], t2["n"]) == (
        "T1", "calibration", 5, "T2", "validation", 2)
    keys = ("time_s", "distance_km", "fuel_l", "idle_s", "idle_fuel_l")
    assert [t1[k] for k in keys] == pytest.approx(
        [3.0, (15 + 20) / 1000, 1e-3 + 2e-3 + 4e-3, 1.0, 4e-3], rel=1e-15)
    assert [t2[k] for k in keys] == pytest.approx([1.0, 8 / 1000, 6e-3, 1.0, 6e-3], rel=1e-15)
    # stops: T1 enters idle at t = 2 (from mode 21); its second segment starts idle (no
    # stop: the bus was already at rest, or the log resumed there); T2 starts idle
    assert (t1["stops"], t2["stops"]) == (1, 0)
    plain = fit_pass.read_batch(path, frozenset({"c"}), ctx)
    with pytest.raises(ValueError, match="with_distance"):
        fit_pass.trip_operation_records(plain)
