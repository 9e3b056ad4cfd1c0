"""Reference data: CSV files with a '#' provenance header, then one header line (cases/data)."""

from __future__ import annotations

import csv
import pathlib

import numpy as np

DATA_DIR = pathlib.Path(__file__).resolve().parent.parent / "cases" / "data"


def read_csv(path, required=()):
    """Read a provenance-headed CSV into ``{column: array}`` (numbers as float, else str).

    Raises ValueError naming the file and the missing columns if `required` are absent.
    """
    path = pathlib.Path(path)
    if not path.is_absolute() and not path.exists():
        path = DATA_DIR / path
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(line for line in fh if not line.lstrip().startswith("#"))
                if r]
    if not rows:
        raise ValueError(f"{path}: no header line after the '#' comments")
    header, body = [h.strip() for h in rows[0]], rows[1:]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; found {header}")
    out = {}
    for k, name in enumerate(header):
        col = [r[k].strip() for r in body]
        try:
            out[name] = np.array([float(v) for v in col])
        except ValueError:
            out[name] = np.array(col)
    return out

