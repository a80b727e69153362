"""Reader for NIST StRD linear-regression files (certified values + data)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).parent / "reference"


def read_regression_dataset(name: str) -> dict:
    """Certified parameters (B0..) and their standard deviations (SD_B0..), residual SD,
    R^2 and the data of a NIST file (``x`` the first predictor, ``X`` all of them)."""
    lines = (REFERENCE / f"{name}.dat").read_text().splitlines()
    data_start = next(i for i, line in enumerate(lines) if line.strip().startswith("Data:")
                      and i > 40)
    certified = {}
    for line in lines[:data_start]:
        m = re.match(r"\s*(B\d)\s+(\S+)\s+(\S+)", line)
        if m:
            certified[m.group(1)] = float(m.group(2))
            certified[f"SD_{m.group(1)}"] = float(m.group(3))
        m = re.match(r"\s*Standard Deviation\s+([-+0-9.E]+)\s*$", line)
        if m:
            certified["residual_sd"] = float(m.group(1))
        m = re.match(r"\s*R-Squared\s+(\S+)", line)
        if m:
            certified["r2"] = float(m.group(1))
    values = np.array([[float(v) for v in line.split()] for line in lines[data_start + 1:]
                       if line.strip()])
    return {"certified": certified, "y": values[:, 0], "x": values[:, 1],
            "X": values[:, 1:]}
