"""Raw contract: units, lineage, quarantine, bad input and reproducibility."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pytest

from pipeline import ingest
from pipeline.calibration import run_calibrate
from tests.conftest import (
    VEHICLE_HEADER,
    assert_one_line_error,
    record_store_lock,
    run_cli,
    store_lock_held,
    vehicle_row,
    write_vtcpfm_logs,
)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _query(db: Path, sql: str) -> pd.DataFrame:
    con = duckdb.connect(str(db), read_only=True)
    try:
        return con.execute(sql).df()
    finally:
        con.close()


# ------------------------------------------------------------------------ units --

def _unit_variants(raw: Path) -> None:
    """The same 1 Hz trip logged by six buses in six unit/timestamp conventions."""
    (raw / "bus").mkdir(parents=True)
    n = 400
    t = np.arange(n)
    kmh = 30 + 20 * np.sin(t / 30.0)
    lps = 0.002 + 0.00004 * kmh
    alt_m = 600 + 0.01 * np.cumsum(kmh / 3.6)
    epoch = 1_772_456_400 + t  # 2026-03-02T13:00:00Z
    iso_offset = pd.to_datetime(epoch, unit="s", utc=True).tz_convert("-05:00")
    variants = {
        "KMH": ("speed_kmh", kmh, "fuel_rate_lph", lps * 3600, "altitude_m", alt_m,
                [str(e) for e in epoch]),
        "MPH": ("speed_mph", kmh / 1.609344, "fuel_rate_gph", lps * 3600 / 3.785411784,
                "altitude_ft", alt_m / 0.3048, [ts.isoformat() for ts in iso_offset]),
        "MPS": ("speed_mps", kmh / 3.6, "fuel_rate_mls", lps * 1000, "altitude_m", alt_m,
                [pd.Timestamp(e, unit="s").strftime("%Y-%m-%d %H:%M:%S") for e in epoch]),
        "LPS": ("speed_kmh", kmh, "fuel_rate_lps", lps, "altitude_m", alt_m,
                [pd.Timestamp(e, unit="s").strftime("%Y-%m-%dT%H:%M:%SZ") for e in epoch]),
        "GPS": ("speed_kmh", kmh, "fuel_rate_gps", lps * 0.84 * 1000, "altitude_m", alt_m,
                [str(e) for e in epoch]),
    }
    catalog = VEHICLE_HEADER
    for bus, (sc, sv, fc, fv, ac, av, ts) in variants.items():
        frame = pd.DataFrame({"Bus_ID": bus, "TIMESTAMP": ts, sc.upper(): sv, fc: fv, ac: av})
        frame.to_csv(raw / "bus" / f"{bus}.csv", index=False, float_format="%.12g")
        catalog += vehicle_row(bus)
    pq = pd.DataFrame({"bus_id": "PQ", "trip_id": "t1", "timestamp": epoch.astype(float),
                       "speed_kmh": kmh, "fuel_rate_lps": lps, "altitude_m": alt_m})
    pq.to_parquet(raw / "bus" / "PQ.parquet", index=False)
    catalog += vehicle_row("PQ")
    (raw / "vehicles.csv").write_text(catalog)


def test_units_and_timestamps_normalise_identically(tmp_path):
    # Conversions: 1 mph = 1.609344 km/h, 1 m/s = 3.6 km/h, 1 US gal = 3.785411784 L,
    # 1 ft = 0.3048 m, g/s -> L/s through the catalog density (default 0.84 kg/L).
    raw = tmp_path / "raw"
    _unit_variants(raw)
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    clean = _query(db, "SELECT bus_id, epoch(ts) AS t, speed_kmh, fuel_rate_lps, grade, "
                       "distance_m FROM bus_log_clean ORDER BY bus_id, ts")
    ref = clean[clean.bus_id == "KMH"].reset_index(drop=True)
    assert len(ref) == 400 and ref.t.iloc[0] == 1_772_456_400
    for bus in ("MPH", "MPS", "LPS", "GPS", "PQ"):
        other = clean[clean.bus_id == bus].reset_index(drop=True)
        assert len(other) == 400, bus
        np.testing.assert_allclose(other.t, ref.t, rtol=0, atol=1e-6, err_msg=bus)
        for col in ("speed_kmh", "fuel_rate_lps", "distance_m"):
            np.testing.assert_allclose(other[col], ref[col], rtol=1e-9, atol=1e-12,
                                       err_msg=f"{bus} {col}")
        # grade is a slope of altitude differences: the 12 digits the CSV keeps of the
        # altitude in feet leave ~1e-8 relative differences after the regression
        np.testing.assert_allclose(other.grade, ref.grade, rtol=1e-6, atol=1e-12, err_msg=bus)
    # trip_id defaults to the file stem when the column is absent
    trips = _query(db, "SELECT DISTINCT bus_id, trip_id FROM bus_log_clean ORDER BY 1")
    assert dict(zip(trips.bus_id, trips.trip_id, strict=True))["MPH"] == "MPH"
    assert dict(zip(trips.bus_id, trips.trip_id, strict=True))["PQ"] == "t1"


# ------------------------------------------------------------------- quarantine --

def _garbage_raw(raw: Path) -> Path:
    path = write_vtcpfm_logs(raw, n_trips=3, n_per_trip=300)
    lines = path.read_text().splitlines()
    # line numbers are 1-based with the header as line 1
    lines[10] = "B1,T0,1772000009"                                   # line 11: too few fields
    lines[20] = lines[20].replace(lines[20].split(",")[3], "ERR", 1)  # line 21: text speed
    fields = lines[30].split(",")
    fields[4] = "-0.5"
    lines[30] = ",".join(fields)                                     # line 31: negative fuel
    fields = lines[40].split(",")
    fields[3] = "250"
    lines[40] = ",".join(fields)                                     # line 41: 250 km/h
    lines.insert(51, lines[50])                                      # line 52: duplicate
    path.write_text("\n".join(lines) + "\n")
    return path


def test_garbage_rows_are_quarantined_with_reasons(tmp_path):
    raw = tmp_path / "raw"
    _garbage_raw(raw)
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rejects = _query(db, "SELECT source_line, reason FROM bus_log_rejects ORDER BY 1")
    got = dict(zip(rejects.source_line, rejects.reason, strict=True))
    assert got[11].startswith("malformed line: expected 7 fields, found 3")
    assert got[21] == "unparseable speed"
    assert got[31] == "negative fuel rate"
    assert got[41].startswith("impossible speed")
    assert got[52] == "duplicate timestamp"
    assert len(got) == 5
    counts = _query(db, "SELECT * FROM calibration_file_counts")
    assert int(counts.raw_rows.iloc[0]) == 3 * 300 + 1
    assert int(counts.raw_rows.iloc[0]) == int(counts.clean_rows.iloc[0] + counts.rejected_rows.iloc[0])
    # lineage: line 100 holds the sample logged at t0 + 97 s (line 2 is t0; one line
    # was inserted at 52)
    row = _query(db, "SELECT source_line, epoch(ts) AS t FROM bus_log_clean "
                     "WHERE source_line = 100")
    assert row.t.iloc[0] == 1_772_000_000 + 97


def test_wild_values_in_optional_columns_and_impossible_times_are_quarantined(tmp_path):
    # one logged acceleration of 1e6 m/s^2 would make power 1e8 kW and wreck the fit and
    # the lag scan; inf or 1e300 crashed the kernel; epoch milliseconds read as seconds
    # land in the year 58000; an altitude glitch of 99999 m over more rows than the median
    # window sent the grade to its clip (fields: bus, trip, t, speed, fuel, grade, accel)
    raw = tmp_path / "raw"
    path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=300)
    lines = path.read_text().splitlines()

    def put(line: int, column: int, value: str) -> None:
        fields = lines[line - 1].split(",")
        fields[column] = value
        lines[line - 1] = ",".join(fields)

    put(20, 6, "1e6")
    put(30, 6, "inf")
    put(40, 6, "-1e300")
    put(50, 5, "nan")
    put(60, 2, "1772000058000")     # milliseconds
    put(70, 2, "253402300799")      # 9999-12-31
    put(80, 6, "9.5")               # hard braking-scale values are kept
    path.write_text("\n".join(lines) + "\n")
    (raw / "vehicles.csv").write_text(VEHICLE_HEADER + vehicle_row("B1") + vehicle_row("A1"))
    n = 120
    alt = np.full(n, 600.0)
    alt[40:52] = 99999.0
    pd.DataFrame({"bus_id": "A1", "timestamp": 1_772_100_000 + np.arange(n),
                  "speed_kmh": 30.0, "fuel_rate_lps": 0.002, "altitude_m": alt}
                 ).to_csv(raw / "bus" / "a.csv", index=False)
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rejects = _query(db, "SELECT source_file, source_line, reason FROM bus_log_rejects "
                         "ORDER BY 1, 2")
    got = {(f, int(n)): r for f, n, r in zip(rejects.source_file, rejects.source_line,
                                              rejects.reason, strict=True)}
    b1 = {n: r for (f, n), r in got.items() if f == "bus/B1.csv"}
    assert b1[20] == b1[40] == "impossible acceleration (|a| > 10.0 m/s^2)"
    assert b1[30] == "non-finite acceleration"
    assert b1[50] == "non-finite road grade"
    assert b1[60] == b1[70] == "timestamp out of range (1990-2099)"
    assert set(b1) == {20, 30, 40, 50, 60, 70}
    a1 = {n: r for (f, n), r in got.items() if f == "bus/a.csv"}
    assert set(a1) == set(range(42, 54))  # rows 40..51 are file lines 42..53
    assert set(a1.values()) == {"impossible altitude (outside -500..9000 m)"}
    power = _query(db, "SELECT max(abs(power_kw)) AS p, max(abs(grade)) AS g FROM bus_log_clean")
    # (the kept 9.5 m/s^2 sample is about 2 MW: plausible-range values are kept)
    assert power.p.iloc[0] < 3000 and power.g.iloc[0] < 0.05
    counts = _query(db, "SELECT sum(raw_rows) AS r, sum(clean_rows + rejected_rows) AS c "
                        "FROM calibration_file_counts")
    assert int(counts.r.iloc[0]) == int(counts.c.iloc[0]) == 2 * 300 + n


def test_gps_spike_is_quarantined(tmp_path):
    raw = tmp_path / "raw"
    (raw / "bus").mkdir(parents=True)
    (raw / "vehicles.csv").write_text(VEHICLE_HEADER + vehicle_row("G1"))
    n = 200
    speed = 10.0 + 3.0 * np.sin(np.arange(n) / 20.0)    # m/s, northwards
    lat = 37.23 + np.cumsum(speed) / 111_195.0
    lat[100] += 0.005                                    # a 556 m spike
    frame = pd.DataFrame({"bus_id": "G1", "timestamp": 1_772_000_000 + np.arange(n),
                          "speed_mps": speed, "fuel_rate_lps": 0.002 + 0.0001 * speed,
                          "latitude": lat,
                          "longitude": -80.42, "altitude_m": 600.0})
    frame.to_csv(raw / "bus" / "g.csv", index=False, float_format="%.9f")
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rejects = _query(db, "SELECT source_line, reason FROM bus_log_rejects")
    assert list(rejects.source_line) == [102]
    assert rejects.reason.iloc[0].startswith("GPS jump")


# -------------------------------------------------------------------- bad input --

def _good_then(tmp_path) -> tuple[Path, Path, Path, str]:
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=200)
    db = tmp_path / "wh.duckdb"
    rep = tmp_path / "rep"
    run_calibrate(raw, db, rep)
    return raw, db, rep, _sha(db)


@pytest.mark.parametrize("case", ["missing_column", "no_unit", "unknown_bus", "empty_file",
                                  "unreadable_parquet", "header_only", "late_non_utf8",
                                  "copied_file", "catalog_nan", "catalog_column_twice",
                                  "catalog_short_row", "mixed_line_endings",
                                  "bare_cr_in_crlf",
                                  "catalog_some_trailing_commas"])
def test_bad_input_fails_cleanly_and_keeps_previous_warehouse(tmp_path, case):
    raw, db, rep, before = _good_then(tmp_path)
    bus = raw / "bus"
    if case == "missing_column":
        (bus / "x.csv").write_text("bus_id,speed_kmh,fuel_rate_lps,altitude_m\nB1,1,0.1,600\n")
        expect = ("bus/x.csv", "missing required column 'timestamp'")
    elif case == "no_unit":
        (bus / "x.csv").write_text("bus_id,timestamp,speed,fuel_rate_lps,altitude_m\n"
                                   "B1,1,1,0.1,600\n")
        expect = ("bus/x.csv", "no speed column")
    elif case == "unknown_bus":
        (bus / "x.csv").write_text("bus_id,timestamp,speed_kmh,fuel_rate_lps,altitude_m\n"
                                   "ZZ9,1772000000,1,0.001,600\n")
        expect = ("bus/x.csv", "bus_id 'ZZ9'", "not in vehicles.csv")
    elif case == "empty_file":
        (bus / "x.csv").write_text("")
        expect = ("bus/x.csv", "empty file")
    elif case == "header_only":
        (bus / "x.csv").write_text("bus_id,timestamp,speed_kmh,fuel_rate_lps,altitude_m\n")
        expect = ("bus/x.csv", "no data rows")
    elif case == "late_non_utf8":
        # past the part the header check decodes: DuckDB's reader finds it (was exit 3)
        lines = (bus / "B1.csv").read_bytes().split(b"\n")
        lines[450] = lines[450].replace(b",", b"\xe9,", 1)
        (bus / "B1.csv").write_bytes(b"\n".join(lines))
        expect = ("bus/B1.csv", "line 451", "not a UTF-8 text CSV file")
    elif case == "copied_file":
        # a log without trip ids (trip = file name) copied under a second name: its rows
        # would count twice, on both sides of the split (was exit 0). (With trip ids the
        # copies share their trips and the repeats are quarantined as duplicates.)
        text = "bus_id,timestamp,speed_kmh,fuel_rate_lps,road_grade\n" + "".join(
            f"B1,{1_773_000_000 + i},{20 + i % 7},0.002,0.0\n" for i in range(50))
        (bus / "day.csv").write_text(text)
        (bus / "day-copy.csv").write_text(text)
        expect = ("bus B1", "'day' (bus/day.csv)", "'day-copy' (bus/day-copy.csv)",
                  "overlap in time")
    elif case == "catalog_nan":
        # NaN compares above every number, so 'mass_kg > 0' let it through (was exit 2 with
        # 'non-finite power_kw (internal error)' after warnings)
        text = (raw / "vehicles.csv").read_text().replace("12840.0", "nan")
        (raw / "vehicles.csv").write_text(text)
        expect = ("vehicles.csv", "bus B1", "mass_kg 'nan' is not a finite number")
    elif case == "catalog_column_twice":
        lines = (raw / "vehicles.csv").read_text().splitlines()
        (raw / "vehicles.csv").write_text(f"{lines[0]},Mass_kg\n{lines[1]},1\n")
        expect = ("vehicles.csv", "column 'Mass_kg' appears twice")
    elif case == "catalog_some_trailing_commas":
        # trailing commas on some rows only: DuckDB's sniffer fails on the whole file, so
        # the first such row is named (every row with them is accepted, see above)
        lines = (raw / "vehicles.csv").read_text().splitlines()
        second = lines[1].replace("B1,", "B2,", 1)
        (raw / "vehicles.csv").write_text(f"{lines[0]}\n{lines[1]}\n{second},\n")
        n = len(lines[0].split(","))
        expect = ("vehicles.csv", f"line 3: expected {n} fields, found {n + 1}")
    elif case == "mixed_line_endings":
        # DuckDB's line reader took the first ending for the whole file: each CRLF line after
        # LF ones came back as two (about 590 phantom blank rejects in the review's file)
        lines = (bus / "B1.csv").read_bytes().split(b"\n")
        (bus / "B1.csv").write_bytes(b"\n".join(lines[:10]) + b"\n"
                                     + b"\r\n".join(lines[10:]))
        expect = ("bus/B1.csv", "mixed line endings")
    elif case == "bare_cr_in_crlf":
        # one line of a CRLF file ending in CR alone: DuckDB's line reader ended the line
        # there and dropped the next line's first byte (a timestamp lost its first digit,
        # kept as clean, no reject: review)
        lines = (bus / "B1.csv").read_bytes().split(b"\n")
        (bus / "B1.csv").write_bytes(b"\r\n".join(lines[:10]) + b"\r"
                                     + b"\r\n".join(lines[10:]))
        expect = ("bus/B1.csv", "mixed line endings", "CR alone")
    elif case == "catalog_short_row":
        # was DuckDB's dialect-detection message for the whole file, without a line number
        lines = (raw / "vehicles.csv").read_text().splitlines()
        short = ",".join(lines[1].split(",")[:5])
        (raw / "vehicles.csv").write_text(f"{lines[0]}\n{lines[1]}\n{short}\n")
        n = len(lines[0].split(","))
        expect = ("vehicles.csv", f"line 3: expected {n} fields, found 5")
    else:
        (bus / "x.parquet").write_bytes(b"PAR1 this is not parquet")
        expect = ("bus/x.parquet", "unreadable Parquet file")
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(db), "--reports-dir",
                   str(rep))
    assert_one_line_error(proc, *expect)
    assert _sha(db) == before


def test_a_byte_order_mark_changes_nothing(tmp_path):
    # UTF-8 files written by Excel start with a BOM (was 'missing required column bus_id')
    results = []
    for name, bom in (("plain", b""), ("bom", b"\xef\xbb\xbf")):
        raw = tmp_path / name / "raw"
        path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
        for p in (path, raw / "vehicles.csv"):
            p.write_bytes(bom + p.read_bytes())
        db = tmp_path / name / "wh.duckdb"
        run_calibrate(raw, db, tmp_path / name / "rep")
        results.append((_query(db, "SELECT * FROM fuel_model ORDER BY ALL"),
                        _query(db, "SELECT * FROM calibration_file_counts")))
    for plain, bom in zip(*results, strict=True):
        pd.testing.assert_frame_equal(plain, bom)


def _quoted_raw(raw: Path, blank_line: bool) -> None:
    """Logs with RFC 4180 quoting: a trip id and a note holding commas, an escaped quote."""
    path = write_vtcpfm_logs(raw, n_trips=3, n_per_trip=200)
    lines = path.read_text().splitlines()
    out = [lines[0] + ",note"]
    for i, line in enumerate(lines[1:]):
        fields = line.split(",")
        if fields[1] == "T0":
            fields[1] = '"T0, morning"'
        note = {5: '"stopped, doors open"', 6: '"said ""hold on"""', 7: ' "a, b" ',
                8: 'said "hold" now', 9: '5" gap'}.get(i, "")
        out.append(",".join(fields) + "," + note)
    path.write_text("\n".join(out) + ("\n\n" if blank_line else "\n"))


def test_quoted_commas_read_the_same_on_the_fast_and_line_by_line_paths(tmp_path):
    # RFC 4180 section 2: a field in double quotes may hold commas, "" is one quote. The
    # typed multi-file read and the line-by-line read (taken by a file with a blank line)
    # must agree; the line-by-line read used to split inside the quotes and quarantine
    # those rows as malformed.
    got = {}
    for blank in (False, True):
        raw = tmp_path / f"blank{blank}" / "raw"
        _quoted_raw(raw, blank)
        db = tmp_path / f"blank{blank}" / "wh.duckdb"
        run_calibrate(raw, db, tmp_path / f"blank{blank}" / "rep")
        got[blank] = (_query(db, "SELECT trip_id, source_line, epoch(ts) AS t, speed_kmh, "
                                 "fuel_rate_lps FROM bus_log_clean ORDER BY source_line"),
                      _query(db, "SELECT source_line, reason FROM bus_log_rejects ORDER BY 1"))
    fast, slow = got[False], got[True]
    # the file without a blank line is read by the typed multi-file scan
    path = tmp_path / "blankFalse" / "raw" / "bus" / "B1.csv"
    con = duckdb.connect()
    bf = ingest.map_bus_file(con, path, "bus/B1.csv")
    table, fallback = ingest.fast_group(con, [(bf, "k")], ingest.fast_plan(bf, con),
                                        {str(path): ingest.digest_and_lines(path)[1]}, {"k": 0})
    assert not fallback and table.num_rows == 600
    assert len(fast[0]) == 600 and fast[1].empty
    assert sorted(fast[0].trip_id.unique()) == ["T0, morning", "T1", "T2"]
    pd.testing.assert_frame_equal(fast[0], slow[0])
    # the blank line, quarantined as such (as in the study), its raw text empty; it used
    # to be "missing bus_id; missing timestamp; ..." shown as "trip_id=<file name>"
    blank = _query(tmp_path / "blankTrue" / "wh.duckdb",
                   "SELECT source_line, reason, raw_values FROM bus_log_rejects")
    assert blank.values.tolist() == [[602, "blank line", ""]]


@pytest.mark.parametrize("line, fields", [
    ("a,,b", ["a", "", "b"]),
    (",a", ["", "a"]),
    ("a,b,", ["a", "b", ""]),
    (" a , b ", ["a", "b"]),
    ('"19,01", 12.5 ,"x""y",', ["19,01", "12.5", 'x"y', ""]),   # RFC 4180 2.6, 2.7
    ('"a,""b,c""",d', ['a,"b,c"', "d"]),
    (' " 1901 " ,2', ["1901", "2"]),
    ('"",""', ["", ""]),
    ('"unterminated,b', []),                                     # malformed: no fields
    ('"b"x,c', []),
    ('12",3', ['12"', "3"]),                                    # a quote inside plain text
    ('said "hold" now,x', ['said "hold" now', "x"]),
    ('x,  "ab"', ["x", '"ab"']),                                # two spaces: plain text
])
def test_csv_fields_splits_as_rfc_4180(tmp_path, line, fields):
    # the split of the line-by-line reads; DuckDB's typed reader (quote = escape = '"',
    # the calibration's fast path) gives the same values for every well-formed line here
    from pipeline.calibration import register_macros

    con = duckdb.connect()
    register_macros(con)
    assert con.execute("SELECT csv_fields(?)", [line]).fetchone()[0] == fields
    if fields:
        path = tmp_path / "one.csv"
        path.write_text(line + "\n")
        cols = "{" + ", ".join(f"'c{i}': 'VARCHAR'" for i in range(len(fields))) + "}"
        row = con.execute(
            f"SELECT * FROM read_csv(?, columns = {cols}, header = false, quote = '\"', "
            "escape = '\"', delim = ',', auto_detect = false)", [str(path)]).fetchone()
        assert [(v or "").strip() for v in row] == fields


def test_csv_fields_agrees_with_duckdbs_typed_reader_on_random_lines(tmp_path):
    # 600 random lines of a, 1, space, comma and quote: wherever DuckDB's reader (the
    # calibration's fast path) takes the line, the line-by-line split gives the same
    # values; the only exception is text after a closing quote ('"a" "b"'), which DuckDB
    # reads in its own way and the line-by-line read quarantines
    import random
    import re

    from pipeline.calibration import register_macros

    con = duckdb.connect()
    register_macros(con)
    rng = random.Random(7)
    lines = sorted({"".join(rng.choice(["a", "1", " ", ",", '"']) for _ in range(
        rng.randint(1, 10))) for _ in range(700)} - {""})[:600]
    agreed = 0
    for i, line in enumerate(lines):
        mine = con.execute("SELECT csv_fields(?)", [line]).fetchone()[0]
        n = len(mine) if mine else line.count(",") + 1
        path = tmp_path / f"{i}.csv"
        path.write_text(line + "\n")
        cols = "{" + ", ".join(f"'c{k}': 'VARCHAR'" for k in range(n)) + "}"
        con.execute("DROP TABLE IF EXISTS reject_errors")
        try:
            rows = con.execute(
                f"SELECT * FROM read_csv(?, columns = {cols}, header = false, quote = '\"', "
                "escape = '\"', delim = ',', auto_detect = false, store_rejects = true)",
                [str(path)]).fetchall()
        except duckdb.Error:
            continue
        if len(rows) != 1 or con.execute("SELECT count(*) FROM reject_errors").fetchone()[0]:
            continue
        fast = [(v or "").strip(" ") for v in rows[0]]
        if mine != fast:
            assert re.search(r'" +"', line), (line, mine, fast)
        else:
            agreed += 1
    assert agreed > 350


def test_quoted_commas_in_headers_and_trailing_commas_are_read_as_csv(tmp_path):
    # a header column "notes, misc" was split in two (catalog: 'expected 11 fields, found
    # 10'; bus log: an internal error); a trailing comma on a row is an empty extra field,
    # which DuckDB's typed reader ignores, so the line-by-line read must too
    raw = tmp_path / "raw"
    path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    cat = (raw / "vehicles.csv").read_text().splitlines()
    (raw / "vehicles.csv").write_text(f'{cat[0]},"notes, misc"\n{cat[1]},"new, 2019",\n')
    lines = path.read_text().splitlines()
    body = [f"{ln},x" + (",," if i % 7 == 0 else "," if i % 5 == 0 else "")
            for i, ln in enumerate(lines[1:])]
    path.write_text("\n".join([lines[0] + ',"comment, free text"', *body]) + "\n")
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    fast = _query(db, "SELECT * EXCLUDE (source_file) FROM bus_log_clean ORDER BY ALL")
    assert len(fast) == 400 and _query(db, "SELECT * FROM bus_log_rejects").empty
    path.write_text(path.read_text() + "\n")                   # line by line now
    run_calibrate(raw, db, tmp_path / "rep")
    slow = _query(db, "SELECT * EXCLUDE (source_file) FROM bus_log_clean ORDER BY ALL")
    pd.testing.assert_frame_equal(fast, slow)
    assert _query(db, "SELECT source_line FROM bus_log_rejects").source_line.tolist() == [402]


def test_an_unpaired_quote_quarantines_its_line(tmp_path):
    raw = tmp_path / "raw"
    path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    lines = path.read_text().splitlines()
    lines[9] = lines[9].replace("T0,", '"T0,', 1)                   # line 10
    path.write_text("\n".join(lines) + "\n")
    db = tmp_path / "wh.duckdb"
    run_calibrate(raw, db, tmp_path / "rep")
    rejects = _query(db, "SELECT source_line, reason FROM bus_log_rejects ORDER BY 1")
    assert rejects.values.tolist() == [
        [10, "malformed line: a quoted field does not close or has text after its closing quote"]]


def test_unnamed_empty_catalog_columns_are_accepted(tmp_path):
    # spreadsheets save trailing empty columns (',,'): unnamed, they are not duplicates
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=100)
    lines = (raw / "vehicles.csv").read_text().splitlines()
    (raw / "vehicles.csv").write_text("".join(f"{ln},,\n" for ln in lines))
    run_calibrate(raw, tmp_path / "wh.duckdb", tmp_path / "rep")
    assert _query(tmp_path / "wh.duckdb", "SELECT count(*) AS n FROM vehicle").n.iloc[0] == 1


def test_user_raw_dir_with_empty_bus_folder(tmp_path):
    raw = tmp_path / "raw"
    (raw / "bus").mkdir(parents=True)
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(tmp_path / "w.duckdb"),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, "bus", "no bus log files")
    assert not (tmp_path / "w.duckdb").exists()


@pytest.mark.parametrize("entry", ["broken_link", "directory"])
def test_an_unreadable_entry_named_like_a_log_is_bad_input(tmp_path, entry):
    # was passed over without a word: nothing may be dropped silently
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=100)
    odd = raw / "bus" / "B2.csv"
    if entry == "broken_link":
        odd.symlink_to(tmp_path / "moved_away.csv")
    else:
        odd.mkdir()
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(tmp_path / "w.duckdb"),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, "bus/B2.csv: ", "broken symbolic link"
                          if entry == "broken_link" else "a directory")
    assert str(tmp_path) not in proc.stderr          # named as every other input error
    assert not (tmp_path / "w.duckdb").exists()


def test_entries_that_are_not_logs_are_named_in_a_warning(tmp_path, capsys):
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=100)
    (raw / "bus" / "B2.csv.gz").write_bytes(b"")
    (raw / "bus" / "2026-12").mkdir()
    (raw / "bus" / ".gitkeep").write_text("")
    run_calibrate(raw, tmp_path / "w.duckdb", tmp_path / "rep")
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "not read" in ln]
    assert len(warnings) == 1
    assert warnings[0].startswith("calibrate: warning: ")
    assert warnings[0].endswith("2 entries not read (only *.csv or *.parquet files directly "
                                "in it are): 2026-12, B2.csv.gz")


def test_bad_catalog_value_names_the_catalog(tmp_path):
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=100)
    text = (raw / "vehicles.csv").read_text().replace("12840.0", "heavy")
    (raw / "vehicles.csv").write_text(text)
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(tmp_path / "w.duckdb"),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, "vehicles.csv")


# --------------------------------------------------------------- reproducibility --

def test_rerun_is_byte_identical_and_unchanged_rerun_does_nothing(tmp_path):
    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=300)
    db = tmp_path / "wh.duckdb"
    rep = tmp_path / "rep"

    def snapshot():
        files = {p.relative_to(rep): _sha(p) for p in sorted(rep.rglob("*")) if p.is_file()}
        con = duckdb.connect(str(db), read_only=True)
        tables = {}
        for (t,) in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = "
                                "'main' UNION ALL SELECT view_name FROM duckdb_views() WHERE "
                                "schema_name = 'main' AND NOT internal ORDER BY 1").fetchall():
            csv = con.execute(f"SELECT * FROM {t} ORDER BY ALL").df().to_csv(index=False)
            tables[t] = hashlib.sha256(csv.encode()).hexdigest()
        con.close()
        store = db.parent / "calibration_cache"
        parquet = {p.name: _sha(p) for p in sorted(store.glob("*.parquet"))}
        parquet["bus_log_rejects.parquet"] = _sha(db.parent / "bus_log_rejects.parquet")
        return files, tables, parquet

    run_calibrate(raw, db, rep)
    first = snapshot()
    assert "bus_log_clean" in first[1]
    # rebuilt from nothing but the raw files: the same bytes
    shutil.rmtree(rep)
    shutil.rmtree(db.parent / "calibration_cache")
    run_calibrate(raw, db, rep, force=True)
    second = snapshot()
    assert first == second
    mtime = db.stat().st_mtime_ns
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(db), "--reports-dir", str(rep))
    assert proc.returncode == 0 and "up to date" in proc.stderr
    assert db.stat().st_mtime_ns == mtime


# ------------------------------------------------------------- incremental ingest --

def _add_bus(source: Path, raw: Path, bus_id: str) -> None:
    """Add the bus ``bus_id`` of the raw tree ``source`` (its log and catalog row) to
    ``raw``: a new day of logs from another bus."""
    shutil.copy(source / "bus" / f"{bus_id}.csv", raw / "bus" / f"{bus_id}.csv")
    (raw / "vehicles.csv").write_text((raw / "vehicles.csv").read_text()
                                      + (source / "vehicles.csv").read_text().splitlines()[1]
                                      + "\n")


def test_only_new_or_changed_files_are_parsed(tmp_path):
    import json

    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=200, bus_id="B1")
    write_vtcpfm_logs(tmp_path / "other", n_trips=2, n_per_trip=200, bus_id="B2", seed=9)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    timings = tmp_path / "calibrate_timings.json"
    run_calibrate(raw, db, rep)
    t = json.loads(timings.read_text())
    assert t["files_parsed"] == 1
    # where the batches' time went, summed over them (as the study job records it)
    steps = {k: v for k, v in t.items() if k.startswith("batches_")}
    assert set(steps) == {f"batches_{s}_s" for s in ("read", "stage", "clean", "write")}
    assert all(v > 0 for v in steps.values()) and sum(steps.values()) <= t["ingest_clean"]
    # a new day of logs: only the new file is parsed
    _add_bus(tmp_path / "other", raw, "B2")
    run_calibrate(raw, db, rep)
    t = json.loads(timings.read_text())
    assert (t["files_parsed"], t["files_from_cache"]) == (1, 1)
    # changing one file re-parses that file alone, and the result follows the change
    lines = (raw / "bus" / "B1.csv").read_text().splitlines()
    (raw / "bus" / "B1.csv").write_text("\n".join(lines[:-50]) + "\n")
    run_calibrate(raw, db, rep)
    t = json.loads(timings.read_text())
    assert (t["files_parsed"], t["files_from_cache"]) == (1, 1)
    counts = _query(db, "SELECT source_file, raw_rows FROM calibration_file_counts ORDER BY 1")
    assert list(counts.raw_rows) == [3 * 200 - 50, 2 * 200]
    # the store holds the components in use, and the previous build's batch files (a
    # reader may still be on it) with their entries until the next build
    store = tmp_path / "calibration_cache"

    def entries() -> list:
        return [p for p in store.glob("*.json") if not p.name.startswith("build-")]

    assert len(entries()) == 3
    assert len(list(store.glob("clean-*.parquet"))) == 3
    run_calibrate(raw, db, rep, force=True)
    assert len(list(store.glob("clean-*.parquet"))) == 2  # the first B1 batch is gone
    assert len(list(store.glob("rejects-*.parquet"))) == 2
    assert len(entries()) == 2


def test_fit_moments_are_reused_only_while_their_batch_lags_and_splits_hold(tmp_path):
    # definition (fit_pass.fit_moment_groups): a batch file's fit moments are kept in the
    # store under a key of the batch, its live components, their buses' lags and their
    # trips' splits; a run reuses them under the same key only, so its models are a fresh
    # build's bit for bit; another split, or a damaged file, reads the batch again
    import json

    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=200, bus_id="B1")
    write_vtcpfm_logs(tmp_path / "other", n_trips=3, n_per_trip=200, bus_id="B2", seed=9)
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    store = tmp_path / "calibration_cache"
    models = "SELECT * FROM fuel_model ORDER BY ALL"

    def fit_counts() -> tuple[int, int]:
        t = json.loads((tmp_path / "calibrate_timings.json").read_text())
        return t["fit_batches_read"], t["fit_batches_cached"]

    run_calibrate(raw, db, rep)
    assert fit_counts() == (1, 0)
    # a new bus's day of logs: B1's batch keeps its lag and splits, only B2's is read
    _add_bus(tmp_path / "other", raw, "B2")
    run_calibrate(raw, db, rep)
    assert fit_counts() == (1, 1)
    stepwise = _query(db, models)
    run_calibrate(raw, db, rep, force=True)
    assert fit_counts() == (0, 2)
    pd.testing.assert_frame_equal(_query(db, models), stepwise)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    run_calibrate(raw, fresh / "wh.duckdb", fresh / "rep")
    pd.testing.assert_frame_equal(_query(fresh / "wh.duckdb", models), stepwise)
    # another split salt moves trips between the splits: the batch (here: the bus) whose
    # trips moved is read again, the other's moments reused; the other key's files are gone
    splits = "SELECT bus_id, trip_id, split FROM trip_split ORDER BY ALL"
    before = _query(db, splits)
    config = tmp_path / "salt.toml"
    config.write_text('split_salt = "another"\n')
    run_calibrate(raw, db, rep, config_path=config)
    after = _query(db, splits)
    moved = set(before.bus_id[before.split != after.split])
    assert moved  # the salt moves some bus's trips (else this checks nothing)
    assert fit_counts() == (len(moved), 2 - len(moved))
    assert len(list(store.glob("fitmoments-*.npz"))) == 2
    salted = _query(db, models)
    run_calibrate(raw, fresh / "wh.duckdb", fresh / "rep", config_path=config, force=True)
    pd.testing.assert_frame_equal(_query(fresh / "wh.duckdb", models), salted)
    # a damaged file is read again, not trusted
    damaged = sorted(store.glob("fitmoments-*.npz"))[0]
    damaged.write_bytes(damaged.read_bytes()[:100])
    run_calibrate(raw, db, rep, config_path=config, force=True)
    assert fit_counts() == (1, 1)
    pd.testing.assert_frame_equal(_query(db, models), salted)


def test_a_changed_file_rereads_the_batch_it_left(tmp_path):
    # Review: a batch whose live components change was untested (each batch held one
    # file). Two files cleaned in one batch, then one of them changes: the old batch now
    # serves the other file alone, so its key (its live components and their trips'
    # lags and splits) changes and it is read again (under a key of the batch name alone
    # the changed file's old rows would enter the fit: checked by mutation); the models
    # equal a fresh build's
    import json

    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=3, n_per_trip=200, bus_id="B1")
    write_vtcpfm_logs(tmp_path / "other", n_trips=3, n_per_trip=200, bus_id="B2", seed=9)
    _add_bus(tmp_path / "other", raw, "B2")
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    timings = tmp_path / "calibrate_timings.json"
    run_calibrate(raw, db, rep)
    t = json.loads(timings.read_text())
    assert (t["fit_batches_read"], t["fit_batches_cached"]) == (1, 0)  # one batch, two files
    lines = (raw / "bus" / "B1.csv").read_text().splitlines()
    (raw / "bus" / "B1.csv").write_text("\n".join(lines[:-50]) + "\n")
    run_calibrate(raw, db, rep)
    t = json.loads(timings.read_text())
    assert (t["fit_batches_read"], t["fit_batches_cached"]) == (2, 0)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    run_calibrate(raw, fresh / "wh.duckdb", fresh / "rep")
    models = "SELECT * FROM fuel_model ORDER BY ALL"
    pd.testing.assert_frame_equal(_query(db, models), _query(fresh / "wh.duckdb", models))


def test_the_fit_moment_key_follows_everything_the_batch_moments_read():
    # definition (fit_pass.fit_cache_key): the key changes with the batch, its live
    # components, a bus's lag, a trip's split, the power scale and the code, and with
    # nothing else (the vehicle types and engine powers are not read by the fit pass);
    # FIT_CODE lists every pipeline module fit_pass imports
    import ast
    from dataclasses import replace

    from pipeline import clean_store, fit_pass
    from pipeline.config import PROJECT_ROOT

    def entry(key, trips):
        return clean_store.ComponentEntry(key=key, files=(), clean_batch="clean-x.parquet",
                                          rejects_batch="", trips=trips, lag_moments={},
                                          catalog={})

    entries = [entry("a", (("B1", "T1", 5, 0.0, 4.0),)), entry("b", (("B2", "T2", 5, 0.0, 4.0),))]
    ctx = fit_pass.FleetContext(lag_s={"B1": 2, "B2": 3},
                                split={("B1", "T1"): "calibration", ("B2", "T2"): "validation"},
                                vehicle_type={"B1": "diesel", "B2": "hybrid"})
    base = fit_pass.fit_cache_key("clean-x.parquet", entries, ctx, 100.0, "code")
    assert fit_pass.fit_cache_key("clean-x.parquet", entries[::-1], ctx, 100.0, "code") == base
    same = replace(ctx, vehicle_type={"B1": "hybrid", "B2": "hybrid"}, max_power_kw={"B1": 1.0})
    assert fit_pass.fit_cache_key("clean-x.parquet", entries, same, 100.0, "code") == base
    changed = [
        fit_pass.fit_cache_key("clean-y.parquet", entries, ctx, 100.0, "code"),
        fit_pass.fit_cache_key("clean-x.parquet", entries[:1], ctx, 100.0, "code"),
        fit_pass.fit_cache_key("clean-x.parquet", entries, replace(ctx, lag_s={"B1": 2, "B2": 4}),
                               100.0, "code"),
        fit_pass.fit_cache_key("clean-x.parquet", entries, replace(
            ctx, split={("B1", "T1"): "validation", ("B2", "T2"): "validation"}), 100.0, "code"),
        fit_pass.fit_cache_key("clean-x.parquet", entries, ctx, 100.0 + 1e-12, "code"),
        fit_pass.fit_cache_key("clean-x.parquet", entries, ctx, 100.0, "other code")]
    assert len({base, *changed}) == 1 + len(changed)
    tree = ast.parse((PROJECT_ROOT / "pipeline" / "fit_pass.py").read_text())
    imported = {f"pipeline/{alias.name}.py" for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom) and node.module == "pipeline"
                for alias in node.names} - {"pipeline/provenance.py"}
    assert imported and imported <= set(fit_pass.FIT_CODE)


def test_two_warehouses_in_one_directory_keep_each_others_batches(tmp_path):
    # Regression: warehouses side by side share the store; one's build used to prune the
    # batch files the other's view bus_log_clean reads.
    import json

    raw_a, raw_b = tmp_path / "raw_a", tmp_path / "raw_b"
    write_vtcpfm_logs(raw_a, n_trips=2, n_per_trip=200, bus_id="A1")
    write_vtcpfm_logs(raw_b, n_trips=2, n_per_trip=200, bus_id="B1", seed=9)
    db_a, db_b = tmp_path / "a.duckdb", tmp_path / "b.duckdb"
    run_calibrate(raw_a, db_a, tmp_path / "rep_a")
    n_a = int(_query(db_a, "SELECT count(*) AS n FROM bus_log_clean").n.iloc[0])
    for _ in range(2):  # two builds of b: a's batches outlive b's "previous build" too
        run_calibrate(raw_b, db_b, tmp_path / "rep_b", force=True)
    assert int(_query(db_a, "SELECT count(*) AS n FROM bus_log_clean").n.iloc[0]) == n_a
    # a is still up to date, and a forced rebuild of a cleans nothing again
    proc = run_cli("calibrate", "--raw-dir", str(raw_a), "--db", str(db_a), "--reports-dir",
                   str(tmp_path / "rep_a"))
    assert proc.returncode == 0 and "up to date" in proc.stderr
    run_calibrate(raw_a, db_a, tmp_path / "rep_a", force=True)
    timings = json.loads((tmp_path / "calibrate_timings.json").read_text())
    assert timings["files_parsed"] == 0
    # once a warehouse is deleted, the next build prunes what only it read
    store = tmp_path / "calibration_cache"
    before = {p.name for p in store.glob("clean-*.parquet")}
    db_a.unlink()
    run_calibrate(raw_b, db_b, tmp_path / "rep_b", force=True)
    after = {p.name for p in store.glob("clean-*.parquet")}
    assert after < before and len(after) == 1


def test_a_build_holds_the_store_lock_while_it_writes_and_prunes_batches(tmp_path, monkeypatch):
    # Regression: builds of two warehouses in one folder running at once could prune each
    # other's batches not yet recorded; a build now holds clean_store.store_lock from its
    # first batch to its prune (reference: store_lock's contract)
    from pipeline import clean_store, ingest_clean

    raw = tmp_path / "raw"
    write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    store = tmp_path / "calibration_cache"
    seen = record_store_lock(monkeypatch, store, {
        "ingest": (ingest_clean, "ingest_and_clean"), "prune": (clean_store, "prune")})
    run_calibrate(raw, tmp_path / "wh.duckdb", tmp_path / "rep")
    assert seen == [("ingest", True), ("prune", True)]
    assert not store_lock_held(store)  # released when the job ends


def _stored_entry(store: Path, key: str, batch: str, lag_moments: dict | None = None):
    """A component entry with its batch files (empty) in ``store``."""
    from pipeline import clean_store

    for prefix in ("clean", "rejects"):
        (store / f"{prefix}-{batch}.parquet").touch()
    entry = clean_store.ComponentEntry(
        key=key, files=({"key": f"f-{key}", "source_file": f"bus/{key}.csv", "raw_rows": 3,
                         "clean_rows": 3, "rejected_rows": 0, "trip_keys": [["B1", "T1"]]},),
        clean_batch=f"clean-{batch}.parquet", rejects_batch=f"rejects-{batch}.parquet",
        trips=(("B1", "T1", 3, 0.0, 2.0),), lag_moments=lag_moments or {}, catalog={"B1": "d"})
    clean_store.write_entry(store, entry)
    return entry


def test_a_stored_entry_reads_back_with_its_lag_moments_bit_for_bit(tmp_path):
    # definition: the entry JSON holds each trip's lag moments as base64 of float64, so
    # they read back exactly (NaN rows, signed zero, subnormals, thirds); a damaged table
    # makes the entry unreadable (its files are cleaned again), never wrong numbers
    import json

    from pipeline import clean_store

    table = np.array([[3, 1 / 3, 0.1, 2.5e-320, -0.0, 7e300], [np.nan] * 6])
    entry = _stored_entry(tmp_path, "k1", "b1", {"B1": {"T1": table}})
    back = clean_store.read_entry(tmp_path / "k1.json")
    assert back is not None and back.files == entry.files and back.trips == entry.trips
    assert back.lag_moments["B1"]["T1"].tobytes() == table.tobytes()
    assert clean_store.load_entries(tmp_path)["k1"].lag_moments["B1"]["T1"].shape == (2, 6)
    assert clean_store.read_entry(tmp_path / "k1.json", lag_rows=2) is not None
    assert clean_store.read_entry(tmp_path / "k1.json", lag_rows=3) is None  # another max lag
    good = json.loads((tmp_path / "k1.json").read_text())
    one_row = clean_store.encode_moments(table[:1])
    for name, damaged in [
            ("truncated", {"B1": {"T1": good["lag_moments"]["B1"]["T1"][:-4]}}),
            ("not base64", {"B1": {"T1": "not base64!"}}),
            ("empty table", {"B1": {"T1": ""}}),
            ("a row short of another trip's", {"B1": {"T1": good["lag_moments"]["B1"]["T1"],
                                                      "T2": one_row}}),
            ("the old format", {"B1": {"T1": [[3, 0.1, 0.2, 1.0, 0.5, 1.0], None]}})]:
        (tmp_path / "k1.json").write_text(json.dumps({**good, "lag_moments": damaged}))
        assert clean_store.read_entry(tmp_path / "k1.json") is None, name
        assert clean_store.load_entries(tmp_path) == {}, name
    # an entry under another component's file name is not that component's
    (tmp_path / "k1.json").write_text(json.dumps(good))
    (tmp_path / "k1.json").rename(tmp_path / "k2.json")
    assert clean_store.read_entry(tmp_path / "k2.json") is None


def test_prune_keeps_the_builds_entries_and_whatever_shares_their_batches(tmp_path):
    # definition (clean_store.prune): batch files neither the build's entries nor
    # keep_batches use go, with the entries on them; an entry on a kept batch stays; an
    # unreadable entry goes; the build's own entries are not read again
    from pipeline import clean_store

    kept = _stored_entry(tmp_path, "a", "x")
    _stored_entry(tmp_path, "c", "x")  # another component in the build's batch
    _stored_entry(tmp_path, "b", "y")  # a changed file's old component
    _stored_entry(tmp_path, "p", "z")  # the previous build's (a reader may be on it)
    lost = _stored_entry(tmp_path, "l", "w")  # the build's, its JSON lost meanwhile
    (tmp_path / "l.json").unlink()
    (tmp_path / "d.json").write_text("{not json")
    (tmp_path / "clean-orphan.parquet").touch()
    (tmp_path / "build-0123.json").write_text("{}")
    removed = clean_store.prune(tmp_path, [kept, lost], {"clean-z.parquet", "rejects-z.parquet"})
    assert removed == 3  # clean-y, rejects-y, clean-orphan
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "a.json", "build-0123.json", "c.json", "clean-w.parquet", "clean-x.parquet",
        "clean-z.parquet", "p.json", "rejects-w.parquet", "rejects-x.parquet",
        "rejects-z.parquet"]


def test_the_store_lock_outlives_a_deleted_store(tmp_path):
    # Review: the lock file lay inside the store, so deleting the store during a run gave
    # the next job a fresh, unheld lock; it lies beside the store now
    from pipeline import clean_store

    store = tmp_path / "calibration_cache"
    store.mkdir()
    with clean_store.store_lock(store):
        shutil.rmtree(store)
        assert store_lock_held(store)
    assert not store_lock_held(store)


def test_warehouses_with_other_catalogs_never_share_a_batch(tmp_path):
    # Regression (review): a file's store key leaves the catalog out (checked per entry), so
    # the same bus file cleaned for a second warehouse with another mass overwrote the
    # first warehouse's batch file of the same name: its bus_log_clean showed the other's
    # power, and a rerun said "up to date".
    raw_a, raw_b = tmp_path / "raw_a", tmp_path / "raw_b"
    write_vtcpfm_logs(raw_a, n_trips=2, n_per_trip=200)
    write_vtcpfm_logs(raw_b, n_trips=2, n_per_trip=200)
    catalog = (raw_b / "vehicles.csv").read_text().splitlines()
    header, row = catalog[0].split(","), catalog[1].split(",")
    row[header.index("mass_kg")] = "20000"
    (raw_b / "vehicles.csv").write_text("\n".join([catalog[0], ",".join(row)]) + "\n")
    db_a, db_b = tmp_path / "a.duckdb", tmp_path / "b.duckdb"
    power = "SELECT sum(power_kw) AS p FROM bus_log_clean"
    run_calibrate(raw_a, db_a, tmp_path / "rep_a")
    before = float(_query(db_a, power).p.iloc[0])
    run_calibrate(raw_b, db_b, tmp_path / "rep_b")
    assert float(_query(db_b, power).p.iloc[0]) != pytest.approx(before)
    assert float(_query(db_a, power).p.iloc[0]) == before


def test_a_run_failing_after_the_swap_leaves_no_up_to_date_stamp(tmp_path, monkeypatch):
    # Regression (review): the stamp of the previous inputs survived a run that swapped in a
    # new warehouse and then failed (here: in the report), so going back to those inputs
    # printed "up to date" over the other inputs' warehouse.
    import pipeline.report.calibration as report

    raw = tmp_path / "raw"
    path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=200)
    original = path.read_text()
    db, rep = tmp_path / "wh.duckdb", tmp_path / "rep"
    rows = "SELECT count(*) AS n FROM bus_log_clean"
    run_calibrate(raw, db, rep)
    path.write_text("\n".join(original.splitlines()[:-100]) + "\n")

    def failing_report(*args, **kwargs):
        raise RuntimeError("report failed")

    monkeypatch.setattr(report, "write_calibration_report", failing_report)
    with pytest.raises(RuntimeError):
        run_calibrate(raw, db, rep)
    monkeypatch.undo()
    assert int(_query(db, rows).n.iloc[0]) == 300  # the new warehouse is in place
    path.write_text(original)
    run_calibrate(raw, db, rep)  # not "up to date": rebuilt from the original inputs
    assert int(_query(db, rows).n.iloc[0]) == 400


@pytest.mark.parametrize("chunk", [1, 2, 3, 5, 1 << 23])
def test_digest_and_lines_match_their_definition_across_chunk_edges(tmp_path, chunk):
    # definition: sha256 of the bytes; data lines = newlines + (last line without one)
    # - header; blank = the bytes contain "\n\n" or "\n\r\n" (a chunk edge anywhere);
    # mixed = some newlines follow a CR and some do not (a last "\n" that only adds an
    # empty line after CRLF lines not counted). With no LF but a CR the lines end in CR
    # alone (classic Mac; DuckDB's readers take it so): counted by CR, blank = "\r\r"
    # (CR-only files had 0 lines, and the study refused them)
    from pipeline.ingest import digest_and_lines

    rng = np.random.default_rng(chunk)
    cases = [b"", b"h\n", b"h\na", b"h\n\n", b"h\r\n\r\n", b"h\na\r\n\r\nb", b"h\n\r",
             b"h\r\na\nb\r\n", b"\nh\r\n", b"h\r\na\r\n\n", b"a,b\r1,2\r3,4\r",
             b"a,b\r1,2\r3,4", b"a,b\r1,2\r\r3,4\r", b"a,b\r", b"a,b"]
    for _ in range(40):
        cases.append(bytes(rng.choice(list(b"ab,\n\r"), size=int(rng.integers(1, 40)))))
    for _ in range(20):
        cases.append(bytes(rng.choice(list(b"ab,\r"), size=int(rng.integers(1, 40)))))
    for k, data in enumerate(cases):
        path = tmp_path / f"f{k}.csv"
        path.write_bytes(data)
        digest, stats = digest_and_lines(path, chunk_bytes=chunk)
        cr_only = b"\r" in data and b"\n" not in data
        end = b"\r" if cr_only else b"\n"
        lines = data.count(end) + (1 if data and not data.endswith(end) else 0)
        assert digest == hashlib.sha256(data).hexdigest()
        assert stats.data_lines == max(lines - 1, 0), data
        assert stats.cr_only == cr_only, data
        assert stats.has_blank_line == (b"\r\r" in data if cr_only else
                                        b"\n\n" in data or b"\n\r\n" in data), data
        crlf = data.count(b"\r\n")
        bare = data.count(b"\n") - crlf - (1 if data.endswith(b"\n\n") else 0)
        bare_cr = data.count(b"\r") - crlf  # a CR no LF follows ends a line for DuckDB too
        assert stats.mixed_line_endings == ((crlf > 0 and bare > 0)
                                            or (bare_cr > 0 and b"\n" in data)), data


def test_file_facts_are_cached_under_each_file_s_real_path(tmp_path):
    # the cache key is (Path.resolve(), size, mtime): through a symlinked folder and a
    # symlinked file alike (folders are resolved once, a symlinked file on its own);
    # a second call reads nothing (every file from the cache), a rewritten target is
    # read again, and a link moved to another target gets that target's facts
    from pipeline import ingest

    real = tmp_path / "real"
    real.mkdir()
    (real / "a.csv").write_bytes(b"h\n1\n")
    (real / "b.csv").write_bytes(b"h\n1\n2\n")
    (tmp_path / "via").symlink_to(real)
    (real / "link.csv").symlink_to(real / "b.csv")
    paths = [tmp_path / "via" / "a.csv", real / "link.csv", real / "a.csv"]
    cache = tmp_path / "cache.json"
    hashes, stats = ingest.cached_file_facts(paths, cache)
    keys = set(json.loads(cache.read_text()))
    assert {k.split("|")[0] for k in keys} == {str((real / "a.csv").resolve()),
                                              str((real / "b.csv").resolve())}
    assert [stats[str(p)].data_lines for p in paths] == [1, 2, 1]
    assert hashes[str(paths[1])] == hashlib.sha256(b"h\n1\n2\n").hexdigest()

    def no_read(path):
        raise AssertionError(f"{path} read again")

    assert ingest.cached_file_facts(paths, cache, lambda fn, todo: map(no_read, todo))[1] \
        == stats
    (real / "b.csv").write_bytes(b"h\n1\n2\n3\n")
    assert ingest.cached_file_facts(paths, cache)[1][str(paths[1])].data_lines == 3
    (real / "link.csv").unlink()
    (real / "link.csv").symlink_to(real / "a.csv")
    assert ingest.cached_file_facts(paths, cache)[1][str(paths[1])].data_lines == 1


def test_csv_head_is_the_three_reads_it_replaces(tmp_path):
    # reference: the header, "has a data row" and first-line reads csv_head folds into one
    # open (session 17): strict UTF-8 for the header (the decoder's first chunk), errors
    # replaced when looking for a non-blank line; CR-only, BOM, quoted comma, blank and
    # whitespace-only lines, and bytes that are not UTF-8 before and after 8 KiB
    import csv

    def old(path):
        try:
            with open(path, encoding="utf-8", newline="") as fh:
                first = fh.readline()
        except UnicodeDecodeError:
            return "not utf-8"
        first = first.removeprefix("\ufeff")
        if not first.strip():
            return "blank header"
        names = tuple(c.strip() for c in next(csv.reader([first.rstrip("\r\n")],
                                                         skipinitialspace=True), []))
        with open(path, encoding="utf-8", errors="replace", newline="") as fh:
            fh.readline()
            data = any(line.strip() for line in fh)
        with open(path, encoding="utf-8", errors="replace", newline="") as fh:
            line = fh.readline().rstrip("\r\n").removeprefix("\ufeff")
        return names, line, data

    def new(path):
        try:
            return ingest.csv_head(path, path.name)
        except ingest.InputError as exc:
            if "not a UTF-8" in str(exc):
                return "not utf-8"
            if "no header line" in str(exc):
                return "blank header"
            raise  # (any other error: not one the old reads could give here)

    blank_kib = b"\n" * 9000
    cases = [b"a,b\n1,2\n", b"\xef\xbb\xbfa, b \r\n1,2\r\n", b'"x,y",z\n1,2\n',
             b"a,b\n\n\n", b"a,b\n \t \n" + "\u3000".encode() + b"\n",
             b"a,b\r1,2\r", b"a,b\n" + blank_kib, b"a,b", b"\n\na,b\n1\n",
             b"a,b\n\xff\n", b"a,b\n" + blank_kib + b"\xff\n", b"a,b\n" + blank_kib + b"1\n"]
    for k, data in enumerate(cases):
        path = tmp_path / f"c{k}.csv"
        path.write_bytes(data)
        assert new(path) == old(path), data[:40]


def test_out_of_disk_space_is_exit_3_not_bad_input(monkeypatch, capsys):
    # DuckDB's "No space left on device" (its spill files filled the disk) is the
    # machine's problem, not the input's: exit 3 with one line, in the job's process or
    # coming back from a worker process
    from pipeline import cli, warehouse

    full = duckdb.IOException('IO Error: Could not write file "x.tmp": No space left on device')
    assert warehouse.out_of_resources(full)
    assert not warehouse.out_of_resources(duckdb.IOException("IO Error: No files found"))
    assert warehouse.out_of_resources(duckdb.OutOfMemoryException("Out of Memory Error"))
    import errno
    assert warehouse.out_of_resources(OSError(errno.ENOSPC, "No space left on device"))
    assert not warehouse.out_of_resources(OSError(errno.ENOENT, "No such file"))
    for exc in (full, warehouse.ResourceError("sql/marts/x.sql: " + str(full))):
        def boom(args, exc=exc):
            raise exc
        monkeypatch.setattr(cli, "_dispatch", boom)
        assert cli.main(["calibrate"]) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: out of resources:")


def test_an_input_that_cannot_be_opened_is_bad_input_naming_it(tmp_path):
    # every input is hashed first; an unreadable one (no permission, here a directory)
    # used to surface later as an internal error (exit 3)
    from pipeline import ingest

    path = tmp_path / "x.csv"
    path.mkdir()
    with pytest.raises(ingest.InputError, match=r"x\.csv: cannot read file \(Is a directory\)"):
        ingest.digest_and_lines(path)


def test_one_column_naming_rule_for_every_input(tmp_path):
    # bus logs, the catalog and the study's files share ingest.named_columns: names match
    # case-insensitively, a repeat is named, unnamed columns (a spreadsheet's trailing
    # commas) are passed over unless the file's columns are all answers to keep
    assert ingest.named_columns(("bus_id", "", "Speed_kmh", ""), "x.csv") == {
        "bus_id": 1, "speed_kmh": 3}
    with pytest.raises(ingest.InputError, match=r"^bus/x\.csv: column 'BUS_ID' appears twice"):
        ingest.named_columns(("bus_id", "BUS_ID"), "bus/x.csv")
    with pytest.raises(ingest.InputError, match=r"^s\.csv: column 2 has no name$"):
        ingest.named_columns(("a", " "), "s.csv", key=str.strip, unnamed_ok=False)
    # a bus log with two unnamed trailing columns reads (it was "duplicate column ''")
    path = tmp_path / "B1.csv"
    path.write_text("bus_id,timestamp,speed_kmh,fuel_rate_lph,altitude_m,,\n"
                    "B1,0,10,5,600,,\n")
    bf = ingest.map_bus_file(duckdb.connect(), path, "bus/B1.csv")
    assert set(bf.mapping) == {"bus_id", "timestamp", "speed_value", "fuel_value",
                               "altitude_value"}
    path.write_text("bus_id,timestamp,Bus_ID,speed_kmh,fuel_rate_lph,altitude_m\n"
                    "B1,0,B1,10,5,600\n")
    with pytest.raises(ingest.InputError, match="column 'Bus_ID' appears twice"):
        ingest.map_bus_file(duckdb.connect(), path, "bus/B1.csv")


def test_control_bytes_in_a_line_read_the_same_on_both_paths(tmp_path):
    # the line-by-line read splits on ingest.LINE_DELIMITER; it used to be the one byte
    # \x01, so a stray \x01 cut the line there: "...,0.0012\x01" lost the byte and came
    # out clean line by line while the typed read quarantined it as unparseable
    got = {}
    for blank in (False, True):                       # a blank line takes the line path
        raw = tmp_path / f"b{blank}" / "raw"
        path = write_vtcpfm_logs(raw, n_trips=2, n_per_trip=300)
        lines = path.read_text().splitlines()
        lines[5] += "\x01"
        path.write_text("\n".join(lines) + ("\n\n" if blank else "\n"))
        db = tmp_path / f"b{blank}" / "w.duckdb"
        run_calibrate(raw, db, tmp_path / f"b{blank}" / "rep")
        got[blank] = _query(db, "SELECT source_line, reason FROM bus_log_rejects ORDER BY 1")
    assert got[False].values.tolist() == [[6, "unparseable acceleration"]]
    assert got[True].values.tolist() == [[6, "unparseable acceleration"], [602, "blank line"]]
    # the delimiter itself is a one-line error naming the line, never a cut line
    lines[7] += ingest.LINE_DELIMITER.decode()
    path.write_text("\n".join(lines) + "\n\n")
    proc = run_cli("calibrate", "--raw-dir", str(raw), "--db", str(tmp_path / "x.duckdb"),
                   "--reports-dir", str(tmp_path / "rep"))
    assert_one_line_error(proc, "bus/B1.csv line 8: holds the bytes 01 02 03 04")


def test_a_file_facts_cache_from_before_cr_counting_is_refreshed(tmp_path):
    # an entry written before CR-only lines were counted holds 0 lines and no "cr_only":
    # it is recomputed, not trusted
    import json

    path = tmp_path / "x.csv"
    path.write_bytes(b"a,b\r1,2\r3,4\r")
    cache = tmp_path / "facts.json"
    st = path.stat()
    key = f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"
    cache.write_text(json.dumps({key: {"sha256": "0" * 64, "data_lines": 0, "blank": False,
                                       "mixed": False}}))
    hashes, stats = ingest.cached_file_facts([path], cache)
    assert stats[str(path)].data_lines == 2 and stats[str(path)].cr_only
    assert hashes[str(path)] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert json.loads(cache.read_text())[key]["cr_only"] is True


@pytest.mark.parametrize("ending", [b"\n", b"\r\n", b"\r"])
def test_the_reserved_bytes_are_named_with_their_line_whatever_the_line_ending(tmp_path,
                                                                               ending):
    # CR-only files (read by the calibration) had their lines counted by LF: "line 1"
    path = tmp_path / "x.csv"
    path.write_bytes(ending.join([b"a,b", b"1,2", b"3,4" + ingest.LINE_DELIMITER, b""]))
    with pytest.raises(ingest.InputError, match=r"^bus/x\.csv line 3: holds the bytes"):
        ingest.lines_scan([(path, "bus/x.csv")])
