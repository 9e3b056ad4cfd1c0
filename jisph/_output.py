"""File output of a run directory: atomic writes, CSV tables, ParaView frames, state files.

Host code only (numpy); JAX arrays are accepted and converted with ``np.asarray``.

Every file is written atomically: to a temporary file in the same directory (named
``.<final name>.<random>.tmp``), flushed and fsync'ed, then renamed over the final name. A crash
therefore leaves either the old file, the new file, or a stray ``*.tmp`` file, never a
half-written file under the final name.

Layout of a run directory (see `RunDirectory`)::

    OUTDIR/
      run.pvd                  ParaView time series of the frames
      frames/frame_00012.vtu   one VTU per saved frame
      state/state_00012.npz    one state file per saved frame (restart)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import warnings
import xml.etree.ElementTree as ET
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import meshio
import numpy as np
from ._state import ParticleState

__all__ = [
    "STATE_FIELDS",
    "CompleteFrame",
    "RunDirectory",
    "StateFileError",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "frame_fields",
    "latest_complete_frame",
    "load_state",
    "read_table",
    "save_state",
    "state_arrays",
    "state_from_arrays",
    "write_csv",
    "write_pvd",
    "write_vtu",
]

STATE_FIELDS = (
    "position", "velocity", "pressure", "density", "rho_ref", "kind", "active", "mirror",
    "normal", "time", "dt", "step",
)
"""Arrays of a `jisph.ParticleState`, in field order: the keys a state file must hold."""

_FORMAT = "jisph-state/1"
_RESERVED = ("_format", "_meta", "_sha256")
_KEY_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")
_STATE_RE = re.compile(r"state_(\d+)\.npz\Z")
_TEMP_RE = re.compile(r"\..+\.tmp\Z")


# --------------------------------------------------------------------------- atomic writes


def _fsync_dir(directory: Path) -> None:
    """Make a rename in `directory` durable (best effort; not possible on every platform)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _create_temp(path: Path) -> Path:
    """Create an empty ``.<name>.<random>.tmp`` next to `path` (mode 0o666 minus umask)."""
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        except FileExistsError:
            continue
        return tmp


@contextlib.contextmanager
def _atomic_path(path):
    """Yield a fresh temporary path next to `path`; on success fsync it and rename it to `path`.

    The temporary file is removed if the body raises.
    """
    path = Path(path)
    tmp = _create_temp(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


@contextlib.contextmanager
def _atomic_open(path):
    """Yield a binary file handle whose contents replace `path` atomically on success."""
    with _atomic_path(path) as tmp, open(tmp, "wb") as f:
        yield f
        f.flush()


def atomic_write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically (temporary file, fsync, rename)."""
    with _atomic_open(path) as f:
        f.write(data)


def atomic_write_text(path, text: str) -> None:
    """Write `text` (UTF-8, ``\\n`` line ends) to `path` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


# --------------------------------------------------------------------------- CSV


def _check_no_newline(what: str, s: str) -> None:
    if "\n" in s or "\r" in s:
        raise ValueError(f"{what} must be a single line, got {s!r}")


def _format_column(name: str, values) -> list[str]:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"CSV column {name!r} must be one-dimensional, got shape {a.shape}")
    if a.dtype == bool:
        return [str(int(v)) for v in a.tolist()]
    if np.issubdtype(a.dtype, np.integer):
        return [str(v) for v in a.tolist()]
    if a.dtype == np.float64:
        return [repr(v) for v in a.tolist()]  # shortest text that reads back exactly
    if np.issubdtype(a.dtype, np.floating):
        return [f"{v:.9g}" for v in a.astype(np.float64).tolist()]  # exact for float32
    raise TypeError(f"CSV column {name!r} must be numeric or bool, got dtype {a.dtype}")


def write_csv(path, columns: dict, header_lines: Iterable[str] = (),
              units: dict | None = None) -> None:
    """Write a CSV table atomically.

    Layout: one ``# `` comment line per entry of `header_lines` (provenance), then
    ``# units: name=unit, ...`` when `units` is given, then the header row of column names
    (as given, e.g. ``x_m``), then one row per sample. float64 values are written in their
    shortest exact form, so `read_table` gives them back bit for bit.
    """
    names = list(columns)
    if not names:
        raise ValueError("write_csv needs at least one column")
    for name in names:
        if not isinstance(name, str) or not name or any(c in name for c in ',"\n\r#'):
            raise ValueError(f"CSV column name {name!r} must be a non-empty string "
                             "without commas, quotes, '#' or newlines")
    cells = [_format_column(name, columns[name]) for name in names]
    lengths = {name: len(c) for name, c in zip(names, cells)}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"CSV columns must have equal lengths, got {lengths}")
    lines = []
    for h in header_lines:
        _check_no_newline("CSV header line", h)
        if h.startswith("units:"):
            raise ValueError("CSV header lines may not start with 'units:' (pass units=)")
        lines.append(f"# {h}".rstrip())
    if units:
        unknown = sorted(set(units) - set(names))
        if unknown:
            raise ValueError(f"units given for unknown CSV columns {unknown}; columns: {names}")
        for k, u in units.items():
            if not isinstance(u, str) or any(c in u for c in ",=\n\r"):
                raise ValueError(f"unit of column {k!r} must be a string without ',', '=' "
                                 f"or newlines, got {u!r}")
        lines.append("# units: " + ", ".join(f"{k}={units[k]}" for k in names if k in units))
    lines.append(",".join(names))
    lines.extend(",".join(row) for row in zip(*cells))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_table(path, required: Iterable[str] = ()):
    """Read a table written by `write_csv` (or any CSV with ``#`` comments and a header row).

    Returns ``(columns, header_lines, units)``: a dict of float64 arrays in file order, the
    comment lines without their ``# `` prefix (the units line excluded), and the units dict.
    Raises ValueError naming the file when a `required` column is missing.
    """
    path = Path(path)
    header_lines, units, names, rows = [], {}, None, []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith("#"):
            text = line[2:] if line.startswith("# ") else line[1:]
            if text.startswith("units:"):
                for item in text[len("units:"):].split(","):
                    if item.strip():
                        k, _, u = item.partition("=")
                        units[k.strip()] = u.strip()
            else:
                header_lines.append(text)
        elif not line.strip():
            continue
        elif names is None:
            names = [n.strip() for n in line.split(",")]
        else:
            values = line.split(",")
            if len(values) != len(names):
                raise ValueError(f"{path}: line {lineno} has {len(values)} values, "
                                 f"expected {len(names)} ({', '.join(names)})")
            try:
                rows.append([float(v) for v in values])
            except ValueError:
                raise ValueError(f"{path}: line {lineno} is not numeric: {line!r}") from None
    if names is None:
        raise ValueError(f"{path}: no header row")
    missing = [r for r in required if r not in names]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; found {names}")
    data = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names))
    return {n: data[:, j].copy() for j, n in enumerate(names)}, header_lines, units


# --------------------------------------------------------------------------- ParaView


def _point_data(name: str, values, n: int) -> np.ndarray:
    a = np.asarray(values)
    if a.shape[:1] != (n,) or a.ndim > 2 or (a.ndim == 2 and a.shape[1] not in (2, 3)):
        raise ValueError(f"VTU field {name!r} must have shape [{n}], [{n}, 2] or [{n}, 3], "
                         f"got {a.shape}")
    if a.dtype == bool:
        a = a.astype(np.uint8)  # VTK has no boolean arrays
    if a.ndim == 2 and a.shape[1] == 2:
        a = np.column_stack([a, np.zeros(n, a.dtype)])  # ParaView vectors are 3D
    return np.ascontiguousarray(a)


def write_vtu(path, position, fields: dict, active=None) -> int:
    """Write one frame as a ``.vtu`` of vertex cells with point data, atomically.

    `position` is ``[N, 2]`` (written as 3D points with z = 0); each entry of `fields` is
    ``[N]`` (scalar; bool becomes uint8 0/1) or ``[N, 2]`` / ``[N, 3]`` (vector; 2D vectors get
    z = 0). When `active` (``[N]`` bool) is given only the active particles are written, so
    the point count and order are those of ``position[active]``. (A frame with no points is
    valid VTK and opens in ParaView, but meshio 5.3 cannot read it back.)

    Returns the number of points written.
    """

    pos = np.asarray(position)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"position must have shape [N, 2], got {pos.shape}")
    n = pos.shape[0]
    data = {name: _point_data(name, v, n) for name, v in fields.items()}
    if active is not None:
        keep = np.asarray(active)
        if keep.shape != (n,) or keep.dtype != bool:
            raise ValueError(f"active must be a bool array of shape [{n}], "
                             f"got {keep.dtype} {keep.shape}")
        pos = pos[keep]
        data = {name: v[keep] for name, v in data.items()}
    m = pos.shape[0]
    points = np.zeros((m, 3), dtype=pos.dtype if np.issubdtype(pos.dtype, np.floating)
                      else np.float64)
    points[:, : pos.shape[1]] = pos
    cells = [meshio.CellBlock("vertex", np.arange(m, dtype=np.int64).reshape(m, 1))]
    mesh = meshio.Mesh(points, cells, point_data=data)
    with _atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")
    return m


def write_pvd(path, entries: Iterable[tuple[float, str]]) -> None:
    """Write the ParaView collection (``.pvd``) listing ``(time, vtu_file)`` entries, atomically.

    File names must be relative (to the ``.pvd``'s directory) so a run directory can be moved.
    """
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for time, name in entries:
        name = str(name).replace(os.sep, "/")
        if Path(name).is_absolute() or name.startswith("/"):
            raise ValueError(f"PVD entries must be relative file names, got {name!r}")
        ET.SubElement(coll, "DataSet", timestep=repr(float(time)), group="", part="0",
                      file=name)
    ET.indent(root)
    text = ET.tostring(root, encoding="unicode", xml_declaration=False)
    atomic_write_text(path, '<?xml version="1.0"?>\n' + text + "\n")


def frame_fields(state, free_surface=None) -> dict:
    """The standard point data of a frame from a `ParticleState`.

    pressure, velocity, density, kind, and the free-surface flag when given (``[N]`` bool).
    Pass ``active=state.active`` to `write_vtu` to leave out fluid that has left the domain.
    """
    fields = {
        "pressure": np.asarray(state.pressure),
        "velocity": np.asarray(state.velocity),
        "density": np.asarray(state.density),
        "kind": np.asarray(state.kind),
    }
    if free_surface is not None:
        fields["free_surface"] = np.asarray(free_surface, dtype=bool)
    return fields


# --------------------------------------------------------------------------- state files


class StateFileError(ValueError):
    """A state file that cannot be used: truncated, corrupted, not a state file, keys missing."""


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"metadata value {obj!r} of type {type(obj).__name__} is not JSON data")


def _checksum(arrays: dict, meta_json: str) -> str:
    """SHA-256 over the metadata and every array's name, dtype, shape and bytes (sorted)."""
    h = hashlib.sha256()
    h.update(meta_json.encode("utf-8"))
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"\0{key}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_state(path, state_dict: dict, meta: dict | None = None) -> None:
    """Save arrays and JSON metadata to an ``.npz`` atomically, with a SHA-256 checksum.

    Keys must be identifiers not starting with ``_`` (reserved); object arrays are refused,
    so the file always loads with ``allow_pickle=False``.
    """
    arrays = {}
    for key, value in state_dict.items():
        if not isinstance(key, str) or not _KEY_RE.match(key):
            raise ValueError(f"state key {key!r} must be an identifier not starting with '_'")
        a = np.asarray(value)
        if a.dtype.hasobject:
            raise TypeError(f"state array {key!r} has dtype object, which needs pickle")
        arrays[key] = a
    try:
        meta_json = json.dumps({} if meta is None else meta, sort_keys=True,
                               default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"state metadata is not JSON data: {e}") from None
    extra = {
        "_format": np.array(_FORMAT),
        "_meta": np.array(meta_json),
        "_sha256": np.array(_checksum(arrays, meta_json)),
    }
    with _atomic_open(path) as f:
        np.savez(f, **arrays, **extra)


def _read_npz(path: Path) -> dict:
    try:
        with open(path, "rb") as f:  # our handle, closed even when np.load fails
            z = np.load(f, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise StateFileError(f"{path}: not a state file (a bare .npy array, not .npz)")
            with z:
                return {k: z[k] for k in z.files}
    except StateFileError:
        raise
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, KeyError, ValueError, OSError) as e:
        raise StateFileError(f"{path}: unreadable, truncated or corrupted state file "
                             f"({type(e).__name__}: {e})") from None


def load_state(path, required: Iterable[str] | None = STATE_FIELDS):
    """Load and verify a state file written by `save_state`.

    Returns ``(arrays, meta)``. Raises `StateFileError` naming the file for anything that is
    not a complete, intact state file: truncated or corrupted bytes, a checksum mismatch, a
    non-npz file, a missing `required` key (default: the `ParticleState` fields; None checks
    none). A missing file raises FileNotFoundError.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"state file {path} does not exist")
    raw = _read_npz(path)
    absent = [k for k in _RESERVED if k not in raw]
    if absent:
        raise StateFileError(f"{path}: not a jisph state file (no {', '.join(absent)})")
    fmt = str(raw.pop("_format"))
    if fmt != _FORMAT:
        raise StateFileError(f"{path}: unknown state file format {fmt!r}, expected {_FORMAT!r}")
    meta_json = str(raw.pop("_meta"))
    stored = str(raw.pop("_sha256"))
    if _checksum(raw, meta_json) != stored:
        raise StateFileError(f"{path}: checksum mismatch, the file is corrupted")
    try:
        meta = json.loads(meta_json)
    except ValueError as e:
        raise StateFileError(f"{path}: metadata is not valid JSON ({e})") from None
    missing = [k for k in (required or ()) if k not in raw]
    if missing:
        raise StateFileError(f"{path}: missing key(s) {missing}; found {sorted(raw)}")
    return raw, meta


def state_arrays(state) -> dict:
    """The arrays of a `ParticleState` as a dict of numpy arrays (keys `STATE_FIELDS`)."""
    return {name: np.asarray(getattr(state, name)) for name in STATE_FIELDS}


_FLOAT_FIELDS = ("position", "velocity", "pressure", "density", "rho_ref", "normal", "time", "dt")
_INT_FIELDS = {"kind": np.int32, "mirror": np.int32, "step": np.int32, "active": np.bool_}


def state_from_arrays(arrays: dict, dtype=None):
    """Build a `ParticleState` from `state_arrays` output (or a loaded state file).

    Float fields are cast to `dtype` (default: the dtype of ``arrays["position"]``, which makes
    the round trip bit-exact); kind, mirror and step become int32, active bool.
    """

    missing = [k for k in STATE_FIELDS if k not in arrays]
    if missing:
        raise ValueError(f"state arrays lack {missing}")
    fdtype = np.dtype(arrays["position"].dtype if dtype is None else dtype)
    if not np.issubdtype(fdtype, np.floating):
        raise ValueError(f"dtype must be a floating type, got {fdtype}")
    n = np.shape(arrays["position"])[0] if np.ndim(arrays["position"]) == 2 else -1
    shapes = {"position": (n, 2), "velocity": (n, 2), "normal": (n, 2), "time": (), "dt": (),
              "step": ()}
    values = {}
    for name in STATE_FIELDS:
        a = np.asarray(arrays[name])
        want = shapes.get(name, (n,))
        if a.shape != want:
            raise ValueError(f"state array {name!r} has shape {a.shape}, expected {want}")
        t = fdtype if name in _FLOAT_FIELDS else _INT_FIELDS[name]
        values[name] = jnp.asarray(a.astype(t, copy=False))
    return ParticleState(**values)


# --------------------------------------------------------------------------- restart


class CompleteFrame(NamedTuple):
    """The newest intact state file of a directory, already loaded and verified."""

    index: int
    path: Path
    arrays: dict
    meta: dict


def latest_complete_frame(directory, required: Iterable[str] | None = STATE_FIELDS):
    """The highest-index ``state_XXXXX.npz`` in `directory` that loads and verifies.

    Newer files that fail (`StateFileError`) and leftover temporary files of interrupted writes
    are skipped with a warning naming them. Returns a `CompleteFrame`, or None when there is
    none (also when `directory` does not exist).
    """
    directory = Path(directory)
    if not directory.is_dir():
        return None
    candidates = []
    for entry in directory.iterdir():
        m = _STATE_RE.match(entry.name)
        if m and entry.is_file():
            candidates.append((int(m.group(1)), entry))
        elif _TEMP_RE.match(entry.name):
            warnings.warn(f"ignoring {entry}: temporary file of an interrupted write",
                          stacklevel=2)
    for index, path in sorted(candidates, reverse=True):
        try:
            arrays, meta = load_state(path, required)
        except (StateFileError, FileNotFoundError) as e:
            warnings.warn(f"skipping {e}", stacklevel=2)
            continue
        return CompleteFrame(index, path, arrays, meta)
    return None


# --------------------------------------------------------------------------- run directory


def check_output_dir(path, force: bool = False) -> None:
    """Raise FileExistsError if `path` may not be used as a new output directory.

    Allowed: a missing path, an empty directory, or (with `force`) a non-empty directory.
    Writes nothing, so a caller can check before doing any work.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"output path {path} exists and is not a directory")
    if not force and path.is_dir() and any(path.iterdir()):
        raise FileExistsError(f"output directory {path} exists and is not empty; "
                              "use --force to overwrite it or --resume to continue it")


class RunDirectory:
    """An output directory: ``run.pvd``, ``frames/frame_XXXXX.vtu``, ``state/state_XXXXX.npz``.

    ``RunDirectory(path)`` creates it for a new run and refuses (FileExistsError, nothing
    written) an existing non-empty directory unless `force`. With `force`, earlier frames,
    state files, their temporaries and ``run.pvd`` are deleted (so a resume can never pick up a
    stale frame of the earlier run); other files are kept and overwritten when rewritten.
    ``RunDirectory.open(path)`` opens an existing one (resume) without touching it.
    """

    FRAMES = "frames"
    STATE = "state"
    PVD = "run.pvd"

    def __init__(self, path, force: bool = False, *, _create: bool = True):
        self.path = Path(path)
        if not _create:
            if not self.path.is_dir():
                raise FileNotFoundError(f"run directory {self.path} does not exist")
            return
        check_output_dir(self.path, force)
        if force:
            self._remove_old_outputs()
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.state_dir.mkdir(parents=True, exist_ok=True)

    @classmethod
    def open(cls, path) -> RunDirectory:
        """An existing run directory, as it is (for resume)."""
        return cls(path, _create=False)

    @property
    def frames_dir(self) -> Path:
        return self.path / self.FRAMES

    @property
    def state_dir(self) -> Path:
        return self.path / self.STATE

    @property
    def pvd_path(self) -> Path:
        return self.path / self.PVD

    def frame_path(self, i: int) -> Path:
        """``frames/frame_{i:05d}.vtu``."""
        return self.frames_dir / f"frame_{_index(i):05d}.vtu"

    def frame_name(self, i: int) -> str:
        """`frame_path` relative to the run directory, as `write_pvd` wants it."""
        return f"{self.FRAMES}/frame_{_index(i):05d}.vtu"

    def state_path(self, i: int) -> Path:
        """``state/state_{i:05d}.npz``."""
        return self.state_dir / f"state_{_index(i):05d}.npz"

    def latest_state(self, required: Iterable[str] | None = STATE_FIELDS):
        """`latest_complete_frame` of the state directory."""
        return latest_complete_frame(self.state_dir, required)

    def _remove_old_outputs(self) -> None:
        patterns = {self.frames_dir: re.compile(r"frame_\d+\.vtu\Z"), self.state_dir: _STATE_RE}
        for directory, pattern in patterns.items():
            if directory.is_dir():
                for entry in directory.iterdir():
                    if entry.is_file() and (pattern.match(entry.name)
                                            or _TEMP_RE.match(entry.name)):
                        entry.unlink()
        if self.pvd_path.is_file():
            self.pvd_path.unlink()

    def __repr__(self) -> str:
        return f"RunDirectory({str(self.path)!r})"


def _index(i) -> int:
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0:
        raise ValueError(f"frame index must be a non-negative integer, got {i!r}")
    return int(i)
