"""Benchmark (not a test): Eco-CACC approaches optimised per second, single process.

Usage::

    .venv/bin/python bench/bench_eco_cacc.py [--approaches 2000] [--seed 0]

Draws approaches uniformly over the evaluation ranges (arrival 20-65 km/h, time to green
0-45 s, d_up 150-300 m), with the study's diesel bus and its published convex model, and times
one call of :func:`pipeline.eco_cacc.optimise_approaches` on all of them with the default
(a, f_p) grid. The reference Euler orbits are built once per process and memoised; the cold
figure includes building them, the warm one (a second, identical call) does not.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.eco_cacc import DEFAULT_GRID, optimise_approaches  # noqa: E402
from pipeline.fuel_model import PUBLISHED_COEFFICIENTS, QuadraticFuelModel  # noqa: E402
from pipeline.physics import Vehicle  # noqa: E402

BUS = Vehicle(mass_kg=12840.0, drag_coefficient=0.78, frontal_area_m2=7.4, cr0=1.25, cr1=0.0328,
              cr2=4.575, driveline_efficiency=0.94, max_power_kw=205.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--approaches", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.approaches < 1:
        parser.error("--approaches must be >= 1")
    rng = np.random.default_rng(args.seed)
    n = args.approaches
    speed = rng.uniform(20.0, 65.0, n)
    t_r = rng.uniform(0.0, 45.0, n)
    d_up = rng.uniform(150.0, 300.0, n)
    model = QuadraticFuelModel(*PUBLISHED_COEFFICIENTS["diesel"])

    start = time.perf_counter()
    frame = optimise_approaches(BUS, model, speed, t_r, d_up)
    cold = time.perf_counter() - start
    start = time.perf_counter()
    optimise_approaches(BUS, model, speed, t_r, d_up)
    warm = time.perf_counter() - start

    cases = frame["case"].value_counts().sort_index().to_dict()
    print(f"approaches: {n} (cases {cases}), grid {len(DEFAULT_GRID.decel_mps2)} a x "
          f"{len(DEFAULT_GRID.throttle)} f_p + boundary + 2 x 8 refinements")
    print(f"cold run (builds the reference orbits): {cold:.3f} s -> {n / cold:,.0f} approaches/s")
    print(f"warm run: {warm:.3f} s -> {n / warm:,.0f} approaches/s")
    case2 = int((frame["case"] == "2").sum())
    if case2:
        print(f"case-2 approaches (grid searched) per second, warm: {case2 / warm:,.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
