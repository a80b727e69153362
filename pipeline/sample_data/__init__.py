"""Deterministic synthetic sample data (clearly marked ``"synthetic": true``).

:mod:`pipeline.sample_data.bus` makes 1 Hz bus logs (speed, fuel rate, GPS, altitude) for
the fuel-model calibration; see ``write_bus_sample`` and ``simulate_trip`` there. The names
below are re-exported lazily so that ``python -m pipeline.sample_data.bus`` runs cleanly.
"""

from __future__ import annotations

import importlib
from pathlib import Path

__all__ = ["BUSES", "TRUE_ENGINE", "BusSpec", "simulate_trip", "write_all_samples",
           "write_bus_sample"]
_BUS_NAMES = ("BUSES", "TRUE_ENGINE", "BusSpec", "simulate_trip", "write_bus_sample")


def write_all_samples(out_dir: Path, seed: int | None = None) -> dict:
    """Write every synthetic sample into ``out_dir``; return their summaries by name.

    The bus logs (``bus/``, ``vehicles.csv``, ``SAMPLE_DATA.json``) and, when its module is
    present, the driving-simulator sample (``pipeline.sample_data.simulator``).
    """
    out_dir = Path(out_dir)
    bus = importlib.import_module("pipeline.sample_data.bus")
    summaries = {"bus": bus.write_bus_sample(out_dir, bus.DEFAULT_SEED if seed is None
                                             else seed)}
    try:
        simulator = importlib.import_module("pipeline.sample_data.simulator")
    except ModuleNotFoundError as exc:
        if exc.name != "pipeline.sample_data.simulator":
            raise
    else:
        kwargs = {} if seed is None else {"seed": seed}
        summaries["simulator"] = simulator.write_simulator_sample(out_dir, **kwargs)
    return summaries


def __getattr__(name: str):
    if name in _BUS_NAMES:
        return getattr(importlib.import_module("pipeline.sample_data.bus"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
