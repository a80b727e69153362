"""Shared fixtures: tiny raw datasets written by hand-checkable rules."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.physics import Vehicle, vehicle_power_kw

ROOT = Path(__file__).resolve().parent.parent

TEST_VEHICLE = Vehicle(mass_kg=12840.0, drag_coefficient=0.78, frontal_area_m2=7.4, cr0=1.25,
                       cr1=0.0328, cr2=4.575, driveline_efficiency=0.94)
VEHICLE_HEADER = ("bus_id,vehicle_type,mass_kg,drag_coefficient,frontal_area_m2,cr0,cr1,cr2,"
                  "driveline_efficiency\n")


def vehicle_row(bus_id: str, vehicle_type: str = "diesel", v: Vehicle = TEST_VEHICLE) -> str:
    return (f"{bus_id},{vehicle_type},{v.mass_kg},{v.drag_coefficient},{v.frontal_area_m2},"
            f"{v.cr0},{v.cr1},{v.cr2},{v.driveline_efficiency}\n")


def speed_profile_kmh(n: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth stop-and-go speed trace (km/h), 1 Hz."""
    t = np.arange(n)
    base = 35 + 25 * np.sin(2 * np.pi * t / 240.0) + 10 * np.sin(2 * np.pi * t / 67.0 + 1.0)
    return np.clip(base + rng.normal(0, 0.0, n), 0, None)


def write_vtcpfm_logs(raw_dir: Path, coefficients=(1.66e-3, 8.68e-5, 1.0e-8), n_trips: int = 6,
                      n_per_trip: int = 1200, noise_lps: float = 2e-4, seed: int = 7,
                      bus_id: str = "B1") -> Path:
    """Logs whose fuel rate IS the VT-CPFM model of physics power plus white noise.

    Acceleration and grade are supplied, so the pipeline's power equals the generator's.
    """
    rng = np.random.default_rng(seed)
    (raw_dir / "bus").mkdir(parents=True, exist_ok=True)
    (raw_dir / "vehicles.csv").write_text(VEHICLE_HEADER + vehicle_row(bus_id))
    a0, a1, a2 = coefficients
    lines = ["bus_id,trip_id,timestamp,speed_kmh,fuel_rate_lps,road_grade,acceleration_mps2"]
    for trip in range(n_trips):
        v = speed_profile_kmh(n_per_trip, rng) * (0.8 + 0.05 * trip)
        accel = np.gradient(v) / 3.6
        grade = 0.02 * np.sin(np.arange(n_per_trip) / 150.0 + trip)
        grade = np.round(grade, 6)
        p = vehicle_power_kw(TEST_VEHICLE, v, accel, grade)
        pp = np.maximum(p, 0)
        fuel = a0 + a1 * pp + a2 * pp ** 2 + rng.normal(0, noise_lps, n_per_trip)
        fuel = np.maximum(fuel, 0)
        t0 = 1_772_000_000 + trip * 10_000
        for i in range(n_per_trip):
            lines.append(f"{bus_id},T{trip},{t0 + i},{v[i]:.6f},{fuel[i]:.9f},{grade[i]:.6f},"
                         f"{accel[i]:.9f}")
    path = raw_dir / "bus" / f"{bus_id}.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_cli(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """Run ``python -m pipeline`` as a user would."""
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def assert_one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    """A bad-input failure as the contract wants it: exit 2, one line naming the problem,
    no traceback."""
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def lock_held(path: Path) -> bool:
    """Whether someone holds an flock on the file ``path`` (a non-blocking try on a new
    open file: flock locks belong to open files, so this works in-process)."""
    import fcntl

    with open(path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False


def store_lock_held(store_dir: Path) -> bool:
    """Whether someone holds ``clean_store.store_lock`` on ``store_dir``."""
    from pipeline.clean_store import store_lock_path

    return lock_held(store_lock_path(store_dir))


def record_store_lock(monkeypatch, store_dir: Path, calls: dict[str, tuple]) -> list:
    """Patch each ``label: (module, name)`` of ``calls`` so that every call first records
    (label, whether the store lock on ``store_dir`` is held); returns the record."""
    seen: list[tuple[str, bool]] = []
    for label, (module, name) in calls.items():
        original = getattr(module, name)

        def recorded(*args, _label=label, _original=original, **kwargs):
            seen.append((_label, store_lock_held(store_dir)))
            return _original(*args, **kwargs)

        monkeypatch.setattr(module, name, recorded)
    return seen
