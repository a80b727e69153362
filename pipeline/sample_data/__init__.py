"""Deterministic synthetic sample data (clearly marked ``"synthetic": true``).

:mod:`pipeline.sample_data.bus` makes 1 Hz bus logs (speed, fuel rate, GPS, altitude) for
the fuel-model calibration; see ``write_bus_sample`` and ``simulate_trip`` there. The names
below are re-exported lazily so that ``python -m pipeline.sample_data.bus`` runs cleanly.
"""

from __future__ import annotations

import fcntl
import importlib
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.config import SAMPLE_MARKER, SIMULATOR_MARKER

__all__ = ["BUSES", "TRUE_ENGINE", "BusSpec", "ensure_bundled_sample", "ensure_sample",
           "sample_lock", "simulate_trip", "write_all_samples", "write_bus_sample"]
SAMPLE_LOCK_NAME = ".sample.lock"
# kind of sample: (its marker file, written last; its module; its writer; what it is called)
BUNDLED_SAMPLES = {
    "bus": (SAMPLE_MARKER, "pipeline.sample_data.bus", "write_bus_sample", "sample"),
    "simulator": (SIMULATOR_MARKER, "pipeline.sample_data.simulator",
                  "write_simulator_sample", "simulator sample"),
}
_BUS_NAMES = ("BUSES", "TRUE_ENGINE", "BusSpec", "simulate_trip", "write_bus_sample")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write a sample file to; moved onto ``path`` in
    one step (``os.replace``) when the block ends without an error, removed otherwise.
    A reader of ``path`` meanwhile sees the old file or the new one, never part of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def sample_lock(out_dir: Path) -> Iterator[Path]:
    """Hold ``out_dir/.sample.lock`` exclusively (the directory is created if missing):
    whoever writes a sample into ``out_dir`` holds it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / SAMPLE_LOCK_NAME, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield out_dir
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def write_all_samples(out_dir: Path, seed: int | None = None) -> dict:
    """Write every synthetic sample into ``out_dir``; return their summaries by name.

    The bus logs (``bus/``, ``vehicles.csv``, ``SAMPLE_DATA.json``) and, when its module is
    present, the driving-simulator sample (``pipeline.sample_data.simulator``). They are
    rewritten under :func:`sample_lock` with their markers removed first, so a job
    starting meanwhile waits for the whole sample, and a rewrite killed half-way leaves no
    marker: the next job writes the sample again. A job already reading the sample when
    the rewrite starts is not held back, but each file is replaced whole
    (:func:`atomic_path`), so it reads the old file or the new one, never part of one.
    """
    with sample_lock(out_dir) as out_dir:
        for marker in (SAMPLE_MARKER, SIMULATOR_MARKER):
            (out_dir / marker).unlink(missing_ok=True)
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


def ensure_sample(out_dir: Path, marker: str, write: Callable[[Path], object]) -> bool:
    """Write a sample into ``out_dir`` with ``write(out_dir)`` unless its ``marker`` file
    is there already; return whether it was written.

    A sample whose marker is there is taken as it is, without the lock (so a read-only
    copy works). Otherwise the check is made again and the sample written under
    :func:`sample_lock`, so that two jobs started at once on a fresh clone (``make -j2
    all``, a parallel test run) write it once, and neither reads files the other is still
    writing: the writers put their marker down last, and the second job finds it once the
    lock is free. A run killed half-way leaves no marker, so the next one writes the
    sample again.

    Parameters
    ----------
    out_dir : Path
        The sample directory (created if missing).
    marker : str
        The file name, inside ``out_dir``, that ``write`` writes last.
    write : callable
        Writes the sample into the directory it is given.
    """
    out_dir = Path(out_dir)
    if (out_dir / marker).exists():
        return False
    with sample_lock(out_dir):
        if (out_dir / marker).exists():
            return False
        write(out_dir)
        return True


def ensure_bundled_sample(out_dir: Path, kind: str) -> bool:
    """Write the bundled synthetic ``kind`` sample (``"bus"`` or ``"simulator"``) into
    ``out_dir`` unless it is there (:func:`ensure_sample`), saying so on stderr; return
    whether it was written. Jobs call this when ``data_raw/<kind>/`` holds no logs."""
    marker, module, writer, label = BUNDLED_SAMPLES[kind]

    def write(target: Path) -> None:
        print(f"data_raw/{kind}/ is empty: generating the synthetic {label} in "
              f"{target.name}/", file=sys.stderr)
        getattr(importlib.import_module(module), writer)(target)

    return ensure_sample(out_dir, marker, write)


def __getattr__(name: str):
    if name in _BUS_NAMES:
        return getattr(importlib.import_module("pipeline.sample_data.bus"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
