"""Reference data: CSV files with a '#' provenance header, then one header line (cases/data),
and where the case files are (`CASES_DIR`, the package data `jisph.cases`)."""

from __future__ import annotations

import csv
import importlib.resources
import os
import pathlib

import numpy as np


def _cases_dir() -> pathlib.Path:
    """The folder of the case files: the package data `jisph.cases`, which pyproject.toml maps
    to the top-level `cases/` of the source tree (editable and non-editable installs alike).

    A source tree imported without an install (only `.` on sys.path) has no `jisph.cases`; its
    `cases/` is used then. Installed packages are folders (wheels unpack), so the resource root
    is a real path; a zipped install would fail here, by name."""
    try:
        root = importlib.resources.files("jisph.cases")
    except ModuleNotFoundError:
        return pathlib.Path(__file__).resolve().parent.parent / "cases"
    try:
        return pathlib.Path(os.fspath(root)).resolve()
    except TypeError:
        raise RuntimeError(f"the case files of jisph ({root}) are not on the file system (a "
                           "zipped install?); install jisph unpacked (pip install)") from None


CASES_DIR = _cases_dir()
DATA_DIR = CASES_DIR / "data"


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

