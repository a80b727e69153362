"""Tests of the synthetic bus-log generator (pipeline.sample_data.bus)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline import physics
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS
from pipeline.sample_data import bus as sample
from tests.conftest import lock_held

SEED = sample.DEFAULT_SEED
EXPECTED_COLUMNS = {
    "1901.csv": ["bus_id", "trip_id", "timestamp", "speed_mph", "fuel_rate_gph", "latitude",
                 "longitude", "altitude_ft", "road_grade"],
    "1902": ["Bus_ID", "Timestamp", "Speed_MPH", "Fuel_Rate_GPH", "Latitude", "Longitude",
             "Altitude_M"],
    "6011.csv": ["trip_id", "bus_id", "timestamp", "speed_kmh", "fuel_rate_lph", "latitude",
                 "longitude", "altitude_m"],
    "6012.parquet": ["bus_id", "trip_id", "timestamp", "speed_mps", "fuel_rate_mls",
                     "latitude", "longitude", "altitude_ft"],
}
VEHICLE_COLUMNS = ["bus_id", "vehicle_type", "mass_kg", "drag_coefficient", "frontal_area_m2",
                   "cr0", "cr1", "cr2", "driveline_efficiency", "altitude_factor",
                   "rotational_mass_factor", "max_power_kw", "tractive_axle_mass_kg",
                   "road_adhesion", "fuel_density_kg_per_l", "description"]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The sample written twice: by the API and by the command-line entry point."""
    a = tmp_path_factory.mktemp("sample_a")
    b = tmp_path_factory.mktemp("sample_b")
    summary = sample.write_bus_sample(a, SEED)
    assert sample.main([str(b), "--seed", str(SEED)]) == 0
    return a, b, summary


@pytest.fixture(scope="module")
def truth():
    """All simulated trips (truth and measured columns), by vehicle type."""
    frames = {"diesel": [], "hybrid": []}
    for i, bus in enumerate(sample.BUSES):
        frames[bus.vehicle_type].extend(sample.simulate_bus(i, SEED))
    return {k: pd.concat(v, ignore_index=True) for k, v in frames.items()}


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


def test_deterministic_byte_identical(written):
    a, b, _ = written
    fa, fb = _files(a), _files(b)
    assert [p.relative_to(a) for p in fa] == [p.relative_to(b) for p in fb]
    assert len(fa) == 11  # 9 bus files + vehicles.csv + SAMPLE_DATA.json
    for pa_, pb_ in zip(fa, fb, strict=True):
        assert pa_.read_bytes() == pb_.read_bytes(), pa_.name


def test_other_seed_differs(tmp_path):
    bus = sample.BUSES[0]
    t1 = sample.simulate_trip(bus, 0, sample.trip_rng(SEED, 0, 0))
    t2 = sample.simulate_trip(bus, 0, sample.trip_rng(SEED + 1, 0, 0))
    assert len(t1) != len(t2) or not np.allclose(t1.speed_kmh, t2.speed_kmh)


def test_summary_json(written):
    root, _, summary = written
    data = json.loads((root / "SAMPLE_DATA.json").read_text())
    assert data == json.loads(json.dumps(summary))
    assert data["synthetic"] is True
    assert data["generator"] == "pipeline.sample_data.bus"
    assert data["seed"] == SEED
    assert data["true_lag_s"] == {"1901": 2, "1902": 2, "6011": 1, "6012": 1}
    assert [b["bus_id"] for b in data["buses"]] == ["1901", "1902", "6011", "6012"]
    assert 40_000 <= data["rows"] <= 80_000
    assert data["rows"] == sum(f["rows"] for f in data["files"].values())
    for b in data["buses"]:
        assert len(b["trips"]) == 6
        for t in b["trips"]:
            assert 25 * 60 <= t["seconds"] <= 40 * 60


def test_vehicles_csv(written):
    root, _, _ = written
    v = pd.read_csv(root / "vehicles.csv", dtype={"bus_id": str})
    assert list(v.columns) == VEHICLE_COLUMNS
    assert list(v.bus_id) == ["1901", "1902", "6011", "6012"]
    assert list(v.vehicle_type) == ["diesel", "diesel", "hybrid", "hybrid"]
    d, h = v.iloc[0], v.iloc[2]
    assert d.mass_kg == 12_840 and d.frontal_area_m2 == 7.4
    assert h.mass_kg == 14_125 and h.frontal_area_m2 == 7.0
    assert (v.drag_coefficient == 0.78).all() and (v.cr0 == 1.25).all()
    assert (v.cr1 == 0.0328).all() and (v.cr2 == 4.575).all()
    assert (v.driveline_efficiency == 0.94).all() and (v.fuel_density_kg_per_l == 0.84).all()
    assert v.max_power_kw.between(205, 250).all()


def test_files_and_columns(written):
    root, _, summary = written
    bus_dir = root / "bus"
    names = sorted(p.name for p in bus_dir.iterdir())
    assert "1901.csv" in names and "6011.csv" in names and "6012.parquet" in names
    per_trip = [n for n in names if n.startswith("1902")]
    assert len(per_trip) == 6
    with open(bus_dir / "1901.csv") as fh:
        assert fh.readline().strip().split(",") == EXPECTED_COLUMNS["1901.csv"]
        first = fh.readline().strip().split(",")
    assert re.fullmatch(r"2026-03-0\dT\d\d:\d\d:\d\d-05:00", first[2])
    for n in per_trip:
        text = (bus_dir / n).read_text().splitlines()
        assert text[0].split(",") == EXPECTED_COLUMNS["1902"]  # mixed case, no trip_id
        assert re.fullmatch(r"2026-03-0\dT\d\d:\d\d:\d\d-05:00", text[1].split(",")[1])
        assert summary["files"][f"bus/{n}"]["trip_id"] == "file stem"
    with open(bus_dir / "6011.csv") as fh:
        assert fh.readline().strip().split(",") == EXPECTED_COLUMNS["6011.csv"]
        assert re.fullmatch(r"17\d{8}", fh.readline().split(",")[2])
    table = pq.read_table(bus_dir / "6012.parquet")
    assert table.column_names == EXPECTED_COLUMNS["6012.parquet"]
    assert re.fullmatch(r"2026-03-0\dT\d\d:\d\d:\d\d", table.column("timestamp")[0].as_py())
    for rel, meta in summary["files"].items():
        assert (root / rel).exists()
        assert meta["columns"] == (EXPECTED_COLUMNS["1902"] if "/1902" in rel
                                   else EXPECTED_COLUMNS[Path(rel).name])


# --- reading the files back (independently of the pipeline's ingest) ------------------
_SPEED_TO_KMH = {"speed_mph": sample.KMH_PER_MPH, "speed_kmh": 1.0, "speed_mps": 3.6}


def _read_file(path: Path) -> tuple[pd.DataFrame, int]:
    """Good rows with lower-case columns plus ``trip``, ``t`` (epoch s), ``speed_kmh``;
    and the number of garbled lines."""
    if path.suffix == ".parquet":
        df = pq.read_table(path).to_pandas()
        garbled = 0
    else:
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        good, garbled = [], 0
        text_cols = {"bus_id", "trip_id", "timestamp"}
        for line in lines[1:]:
            fields = line.split(",")
            if len(fields) != len(header):
                garbled += 1
                continue
            try:
                for h, f in zip(header, fields, strict=True):
                    if h.lower() not in text_cols:
                        float(f)
            except ValueError:
                garbled += 1
                continue
            good.append(fields)
        df = pd.DataFrame(good, columns=header)
    df.columns = [c.lower() for c in df.columns]
    for c in df.columns:
        if c not in ("bus_id", "trip_id", "timestamp"):
            df[c] = df[c].astype(float)
    ts = df["timestamp"].astype(str)
    if ts.str.fullmatch(r"\d+").all():
        df["t"] = ts.astype("int64")
    else:
        stamp = pd.to_datetime(ts.str.slice(0, 19))  # local wall clock
        df["t"] = (stamp - pd.Timestamp("1970-01-01")) // pd.Timedelta(seconds=1) + 5 * 3600
    df["trip"] = df["trip_id"] if "trip_id" in df.columns else path.stem
    speed_col = next(c for c in df.columns if c.startswith("speed_"))
    df["speed_kmh"] = df[speed_col] * _SPEED_TO_KMH[speed_col]
    df["fuel"] = df[next(c for c in df.columns if c.startswith("fuel_rate_"))]
    return df, garbled


def _count_faults(root: Path) -> dict:
    counts = dict.fromkeys(("dropouts", "duplicate_rows", "gps_spikes", "garbled_lines",
                            "absurd_speed", "negative_fuel"), 0)
    for path in sorted((root / "bus").iterdir()):
        df, garbled = _read_file(path)
        counts["garbled_lines"] += garbled
        counts["absurd_speed"] += int((df.speed_kmh > 200).sum())
        counts["negative_fuel"] += int((df.fuel < 0).sum())
        for _, trip in df.groupby("trip", sort=False):
            dt = np.diff(trip.t.to_numpy())
            assert (dt >= 0).all()
            counts["duplicate_rows"] += int((dt == 0).sum())
            counts["dropouts"] += int(((dt >= 6) & (dt <= 30)).sum())
            assert not (dt > 30).any()
            trip = trip[np.concatenate([[True], dt > 0])]  # drop duplicates
            lat = np.radians(trip.latitude.to_numpy())
            lon = np.radians(trip.longitude.to_numpy())

            def dist(i, j, lat=lat, lon=lon):
                x = (lon[j] - lon[i]) * math.cos(float(lat[0]))
                return 6_371_000.0 * np.hypot(x, lat[j] - lat[i])

            mid = np.arange(1, len(lat) - 1)
            spike = (dist(mid - 1, mid) > 150) & (dist(mid, mid + 1) > 150) \
                & (dist(mid - 1, mid + 1) < 100)
            counts["gps_spikes"] += int(spike.sum())
    return counts


def test_fault_counts_match_files(written):
    root, _, summary = written
    faults = summary["faults"]
    found = _count_faults(root)
    for key, value in found.items():
        assert faults[key] == value, key
    assert faults["dropouts"] >= 4 and faults["duplicate_rows"] >= 4
    assert faults["gps_spikes"] >= 4 and faults["garbled_lines"] == 2
    assert faults["absurd_speed"] == 4 and faults["negative_fuel"] == 4
    affected = faults["dropout_rows_removed"] + sum(
        faults[k] for k in ("duplicate_rows", "gps_spikes", "garbled_lines", "absurd_speed",
                            "negative_fuel"))
    assert 0.001 <= affected / summary["rows"] <= 0.005
    assert len(summary["fault_log"]) == sum(
        faults[k] for k in ("dropouts", "duplicate_rows", "gps_spikes", "garbled_lines",
                            "absurd_speed", "negative_fuel"))


def test_road_grade_column_has_spikes(written):
    root, _, summary = written
    df, _ = _read_file(root / "bus" / "1901.csv")
    g = df.road_grade.to_numpy()
    assert np.abs(g).max() == pytest.approx(2.7)
    assert 0.0 < np.mean(np.abs(g) > 0.15) < 0.1
    assert summary["road_grade"]["bus/1901.csv"]["saturated_at_2_7"] >= 1


def test_measured_values_plausible(written):
    root, _, _ = written
    df, _ = _read_file(root / "bus" / "6011.csv")
    ok = df.speed_kmh < 200
    assert df.speed_kmh[ok].max() < 115
    assert df.latitude.between(37.19, 37.26).all()
    assert df.longitude.between(-80.45, -80.40).all()
    assert df.altitude_m.between(585, 665).all()
    lph = df.fuel[df.fuel >= 0].to_numpy()
    assert np.allclose(np.round(lph / 0.05) * 0.05, lph, atol=0.006)


def test_truth_physics_and_kinematics(truth):
    for vt, df in truth.items():
        bus = next(b for b in sample.BUSES if b.vehicle_type == vt)
        p = physics.vehicle_power_kw(bus.vehicle, df.true_speed_kmh.to_numpy(),
                                     df.true_accel_mps2.to_numpy(), df.true_grade.to_numpy())
        assert np.allclose(p, df.true_power_kw)
        assert df.true_power_kw.max() <= bus.vehicle.max_power_kw
        a = df.true_accel_mps2
        assert a.max() < 1.6
        assert -2.2 < np.percentile(a, 1) < -1.0
        assert a.min() > -4.0
        assert df.true_grade.abs().max() <= 0.0601
        assert df.true_elevation_m.between(595, 655).all()
        assert df.true_speed_kmh.max() < 110


def test_hybrid_fuel_zero_only_at_standstill(truth):
    h = truth["hybrid"]
    zero = h.true_fuel_rate_lps == 0
    standing = h.true_speed_kmh == 0
    assert zero.any()
    assert not (zero & ~standing).any()  # never zero while moving
    assert (h.true_fuel_rate_lps[~standing] > 0).all()
    d = truth["diesel"]
    idle_lph = d.true_fuel_rate_lps[d.true_speed_kmh == 0] * 3600
    assert idle_lph.between(5.0, 6.5).all()


@pytest.mark.parametrize("vehicle_type", ["diesel", "hybrid"])
def test_direct_quadratic_fit_near_published(truth, vehicle_type):
    """numpy least squares of the lag-free true fuel rate on equation (9) power, P >= 0.

    With seed 20261213: diesel a0 1.66e-3, a1 8.41e-5, a2 1.3e-8;
    hybrid a0 1.04e-3, a1 5.33e-5, a2 4.3e-8 (published: 1.66e-3, 8.68e-5; 1.00e-3, 5.18e-5).
    """
    df = truth[vehicle_type]
    p = df.true_power_kw.to_numpy()
    fc = df.true_fuel_rate_lps.to_numpy()
    keep = p >= 0
    design = np.column_stack([np.ones(keep.sum()), p[keep], p[keep] ** 2])
    (a0, a1, a2), *_ = np.linalg.lstsq(design, fc[keep], rcond=None)
    pub0, pub1, _ = PUBLISHED_COEFFICIENTS[vehicle_type]
    assert a0 == pytest.approx(pub0, rel=0.25)
    assert a1 == pytest.approx(pub1, rel=0.25)
    assert abs(a2) < 2e-7


def test_a_missing_sample_is_written_once_under_its_lock(tmp_path):
    from pipeline.sample_data import SAMPLE_LOCK_NAME, ensure_sample

    out = tmp_path / "sample"
    calls = []

    def write(target: Path) -> None:
        calls.append(lock_held(target / SAMPLE_LOCK_NAME))
        (target / "MARKER.json").write_text("{}\n")

    assert ensure_sample(out, "MARKER.json", write) is True
    assert ensure_sample(out, "MARKER.json", write) is False
    assert calls == [True]  # written once, and while the lock was held
    (out / "MARKER.json").unlink()  # a run killed before its marker: written again
    assert ensure_sample(out, "MARKER.json", write) is True
    assert calls == [True, True]
    assert not lock_held(out / SAMPLE_LOCK_NAME)


def test_a_job_waits_for_a_sample_another_is_writing(tmp_path):
    """Two jobs on a fresh clone: the second waits on the lock and then finds the marker
    the first put down, instead of rewriting files the first may be reading."""
    import fcntl
    import threading

    from pipeline.sample_data import SAMPLE_LOCK_NAME, ensure_sample

    out = tmp_path / "sample"
    out.mkdir()
    calls, result = [], []
    with open(out / SAMPLE_LOCK_NAME, "a") as first:
        fcntl.flock(first, fcntl.LOCK_EX)  # the first job, writing
        second = threading.Thread(target=lambda: result.append(
            ensure_sample(out, "MARKER.json", lambda target: calls.append(target))))
        second.start()
        second.join(timeout=0.5)
        assert second.is_alive() and calls == []  # waiting, not writing
        (out / "MARKER.json").write_text("{}\n")  # the first job's last file
        fcntl.flock(first, fcntl.LOCK_UN)
    second.join(timeout=60)
    assert result == [False] and calls == []


def test_a_sample_with_its_marker_is_taken_without_the_lock(tmp_path):
    # (a read-only copy of a sample works: nothing is written, not even the lock file)
    from pipeline.sample_data import SAMPLE_LOCK_NAME, ensure_sample

    (tmp_path / "MARKER.json").write_text("{}\n")
    assert ensure_sample(tmp_path, "MARKER.json", lambda target: pytest.fail("rewritten")) is False
    assert not (tmp_path / SAMPLE_LOCK_NAME).exists()


def test_make_sample_data_rewrites_under_the_lock_markers_first(tmp_path, monkeypatch):
    # a job starting during `make sample-data` must wait, and one finding a rewrite killed
    # half-way must write the sample again: the rewrite holds the lock and drops the markers
    import pipeline.sample_data as samples
    from pipeline.config import SAMPLE_MARKER, SIMULATOR_MARKER
    from pipeline.sample_data import simulator

    for marker in (SAMPLE_MARKER, SIMULATOR_MARKER):
        (tmp_path / marker).write_text("{}\n")
    seen = []

    def writer(name, marker):
        def write(out_dir, *args, **kwargs):
            seen.append((name, lock_held(out_dir / samples.SAMPLE_LOCK_NAME),
                         (out_dir / SAMPLE_MARKER).exists(),
                         (out_dir / SIMULATOR_MARKER).exists()))
            (out_dir / marker).write_text("{}\n")
            return {}
        return write

    monkeypatch.setattr(sample, "write_bus_sample", writer("bus", SAMPLE_MARKER))
    monkeypatch.setattr(simulator, "write_simulator_sample",
                        writer("simulator", SIMULATOR_MARKER))
    samples.write_all_samples(tmp_path)
    assert seen == [("bus", True, False, False), ("simulator", True, True, False)]
    assert not lock_held(tmp_path / samples.SAMPLE_LOCK_NAME)


def test_a_sample_file_is_replaced_whole_or_not_at_all(tmp_path):
    # readers of a sample being rewritten see the old file or the new one
    from pipeline.sample_data import atomic_path

    target = tmp_path / "1901.csv"
    target.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        assert target.read_text() == "old\n"
        raise RuntimeError("killed")
    assert target.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "1901.csv"]
    with atomic_path(target) as tmp:
        tmp.write_text("new\n")
        assert target.read_text() == "old\n"
    assert target.read_text() == "new\n" and len(list(tmp_path.iterdir())) == 1
