"""Declarative cases: a TOML file per scene in `cases/`, read over `cases/defaults.toml`.

    case = load_case("ozmen_cagatay_2014", dr=0.025, t_end=2.0, **{"physics.beta": 0.92})
    scene = case.build()

Files are parsed as data only (`tomllib`: no code, no tags). Every key must exist in the defaults
file with the same type; an unknown or mistyped key is an error naming the key, the value, what
is allowed and the file. Overrides use the same names: a bare key that is unique across the
sections (``dr``, ``t_end``, ``beta``) or ``section.key``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pathlib
import tomllib

from ._data import CASES_DIR, DATA_DIR, read_csv
from ._results import CaseError  # noqa: F401  (raised here; public as jisph.CaseError)
from ._schemes import DEFAULT_SCHEME, SCHEMES, get_scheme, stage_names
from ._scenes import channel_scene

DEFAULTS = CASES_DIR / "defaults.toml"

# keys allowed inside the array-of-table entries, with their types
_BED_KEYS = {
    "triangle": {"shape": str, "toe": float, "base": float, "height": float},
    "rectangle": {"shape": str, "x0": float, "x1": float, "height": float},
    "polyline": {"shape": str, "points": list},
}
_FLUID_KEYS = {"x0": float, "x1": float, "level": float}
_GATE_KEYS = {"x": float, "height": float, "speed": float, "lift": float}
_DATA_KEYS = {"file": str, "kind": str, "t_max": float, "a": float, "x_max": float,
              "still_level": float, "probe": int, "H": float, "p_min": float}
DATA_KINDS = ("level", "depth", "front", "profiles", "pressure")
P_MIN = 0.2  # default p_min of a "pressure" data set (P = p / (rho0 g H))


DATA_COLUMNS = {"level": ("t_s", "x_m", "h_m"), "depth": ("t_s", "x_m", "h_m"), "front": ("T", "Z"),
                "profiles": ("t_s", "x_cm", "y_cm"), "pressure": ("T", "P")}


def _check_cases_dir() -> None:
    if not DEFAULTS.is_file():
        raise CaseError(f"jisph's case files are missing: no {DEFAULTS.name} in {CASES_DIR} (the "
                        "package data jisph.cases); reinstall jisph")


def available_cases() -> dict:
    """``{name: description}`` of the case files in `cases/`."""
    _check_cases_dir()
    out = {}
    for path in sorted(CASES_DIR.glob("*.toml")):
        if path.name == DEFAULTS.name:
            continue
        case = _read(path).get("case", {})
        out[path.stem] = case.get("description", "") if isinstance(case, dict) else ""
    return out


def _read(path: pathlib.Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"{path}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise CaseError(f"{path}: not valid TOML: not UTF-8 text (byte {e.start}: "
                        f"{e.object[e.start:e.start + 1]!r})") from None
    except OSError as e:
        raise CaseError(f"{path}: cannot be read: {e.strerror or e}") from None


def _type_name(t) -> str:
    return {float: "a number", int: "an integer", bool: "true/false", str: "a string",
            list: "a list", dict: "a table"}[t]


def _coerce(value, default, where: str):
    """`value` converted to the type of `default`, or a CaseError."""
    t = type(default)
    if t is bool:
        if not isinstance(value, bool):
            raise CaseError(f"{where} = {value!r}: expected {_type_name(bool)}")
        return value
    if t in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CaseError(f"{where} = {value!r}: expected {_type_name(t)}")
        if t is int and not float(value).is_integer():
            raise CaseError(f"{where} = {value!r}: expected {_type_name(int)}")
        if not math.isfinite(float(value)):
            raise CaseError(f"{where} = {value!r}: expected a finite number")
        return t(value)
    if not isinstance(value, t):
        raise CaseError(f"{where} = {value!r}: expected {_type_name(t)}")
    return value


def _check_table(entry, keys: dict, where: str, required=None):
    if not isinstance(entry, dict):
        raise CaseError(f"{where} = {entry!r}: expected a table")
    for k, v in entry.items():
        if k not in keys:
            raise CaseError(f"{where}: unknown key {k!r}; allowed: {', '.join(keys)}")
        t = keys[k]
        if t is float and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise CaseError(f"{where}.{k} = {v!r}: expected a number")
        if t is int and isinstance(v, bool):
            raise CaseError(f"{where}.{k} = {v!r}: expected an integer")
        if t is not float and not isinstance(v, t):
            raise CaseError(f"{where}.{k} = {v!r}: expected {_type_name(t)}")
    missing = [k for k in (required or keys) if k not in entry]
    if missing:
        raise CaseError(f"{where}: missing key(s) {', '.join(missing)}")
    return {k: float(v) if keys[k] is float else v for k, v in entry.items()}


def _check_data_file(entry: dict, where: str) -> None:
    """The data file exists (in cases/data or as a path) and has its kind's columns: found at
    load time, before a run, not after it."""
    f = pathlib.Path(entry["file"])
    p = f if f.is_absolute() or f.exists() else DATA_DIR / f
    if not p.is_file():
        raise CaseError(f"{where}.file = {entry['file']!r}: no such file (looked in {DATA_DIR})")
    try:
        read_csv(p, required=DATA_COLUMNS[entry["kind"]])
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise CaseError(f"{where}.file = {entry['file']!r} (kind {entry['kind']!r}, needs "
                        f"columns {', '.join(DATA_COLUMNS[entry['kind']])}): {e}") from None
    if entry["kind"] == "front" and "a" not in entry:
        raise CaseError(f"{where}: kind 'front' needs a (the column width that scales T and Z)")
    if "still_level" in entry:
        if entry["kind"] != "profiles":
            raise CaseError(f"{where}: still_level = {entry['still_level']!r} applies to kind "
                            f"'profiles' only, not {entry['kind']!r}")
        if not entry["still_level"] > 0:
            raise CaseError(f"{where}: still_level = {entry['still_level']!r} must be > 0 (m)")


def _scheme_key_default(key):
    """The value a ``[scheme]`` key is typed by (the default scheme's), or None if unknown:
    the section holds `name` and any stage of `Scheme` (decisions.md D1)."""
    if key == "name":
        return DEFAULT_SCHEME
    if key in stage_names():
        return getattr(SCHEMES[DEFAULT_SCHEME], key)
    return None


def _coerce_stage(value, default, where: str):
    """A ``[scheme]`` value: typed as the default scheme's, except that a stage typed by a
    switch or a name takes either (``clamp_negative_pressure`` is false, true or
    "surface_band"); `Scheme` then checks it and names what is allowed."""
    if isinstance(default, (bool, str)) and isinstance(value, (bool, str)):
        return value
    return _coerce(value, default, where)


def _merge(defaults: dict, case: dict, path) -> dict:
    out = copy.deepcopy(defaults)
    for section, table in case.items():
        if section not in defaults:
            raise CaseError(f"{path}: unknown section [{section}]; allowed: "
                            f"{', '.join(defaults)}")
        if not isinstance(table, dict):
            raise CaseError(f"{path}: {section} = {table!r} must be a table [{section}]")
        for key, value in table.items():
            if section == "scheme":
                default = _scheme_key_default(key)
                if default is None:
                    raise CaseError(f"{path}: unknown key scheme.{key}; allowed in [scheme]: "
                                    f"name, {', '.join(stage_names())}")
                out[section][key] = _coerce_stage(value, default, f"{path}: scheme.{key}")
                continue
            if key not in defaults[section]:
                raise CaseError(f"{path}: unknown key {section}.{key}; allowed in [{section}]: "
                                f"{', '.join(defaults[section])}")
            out[section][key] = _coerce(value, defaults[section][key],
                                        f"{path}: {section}.{key}")
    return out


def _override(settings: dict, key: str, value, path) -> None:
    if "." in key:
        section, name = key.split(".", 1)
        if section == "scheme":
            if _scheme_key_default(name) is None:
                raise CaseError(f"override {key!r}: no such key (case {path}); allowed in "
                                f"[scheme]: name, {', '.join(stage_names())}")
            settings[section][name] = _coerce_stage(value, _scheme_key_default(name),
                                                    f"override {key}")
            return
        if section not in settings or name not in settings[section]:
            raise CaseError(f"override {key!r}: no such key (case {path})")
    else:
        hits = [s for s, table in settings.items() if key in table]
        if not hits:
            raise CaseError(f"override {key!r}: no such key (case {path}); allowed: "
                            + ", ".join(f"{s}.{k}" for s, t in settings.items() for k in t))
        if len(hits) > 1:
            raise CaseError(f"override {key!r} is ambiguous: use one of "
                            + ", ".join(f"{s}.{key}" for s in hits))
        section, name = hits[0], key
    settings[section][name] = _coerce(value, settings[section][name], f"override {key}")


def _validate(s: dict, path) -> None:
    def bad(key, value, allowed):
        raise CaseError(f"{path}: {key} = {value!r}; allowed: {allowed}")

    stages = dict(s["scheme"])
    try:
        get_scheme(stages.pop("name"), **stages)
    except ValueError as e:
        raise CaseError(f"{path}: [scheme]: {e}") from None

    if not s["resolution"]["dr"] > 0:
        bad("resolution.dr", s["resolution"]["dr"], "a spacing > 0 (m)")
    if not s["run"]["t_end"] > 0:
        bad("run.t_end", s["run"]["t_end"], "an end time > 0 (s)")
    if not s["run"]["sample_interval"] > 0:
        bad("run.sample_interval", s["run"]["sample_interval"], "> 0 (s)")
    if not s["run"]["frame_interval"] >= 0:
        bad("run.frame_interval", s["run"]["frame_interval"], ">= 0 (s; 0: frames only at the "
            "start and the end)")
    if s["run"]["chunk_steps"] < 1:
        bad("run.chunk_steps", s["run"]["chunk_steps"], "an integer >= 1")
    cf = s["physics"].get("friction_coefficient", 0.0)
    if isinstance(cf, (int, float)) and not isinstance(cf, bool) and cf > 0:
        # a coefficient is only worth giving with its stage (D11); set here, so that the
        # settings a run writes (run.json, case.json) say what the scene traces. It stays on
        # through a later `Case.replace` to C_f = 0 (the stage then adds nothing, and C_f
        # stays calibratable)
        s["solver"]["wall_friction"] = True
    g = s["geometry"]
    if not g["x_end"] > g["x_start"]:
        bad("geometry.x_end", g["x_end"], f"> geometry.x_start = {g['x_start']}")
    if not g["wall_height"] > 0:
        bad("geometry.wall_height", g["wall_height"], "> 0 (m)")
    if g["walls"] not in ("fitted", "lattice"):
        bad("geometry.walls", g["walls"], "'fitted' or 'lattice'")
    if g["walls"] == "lattice" and g["pack"]:
        raise CaseError(f"{path}: geometry.pack = true needs geometry.walls = 'fitted' (a "
                        "lattice wall leaves no gaps to pack)")
    beds = []
    for k, entry in enumerate(g["bed"]):
        where = f"{path}: geometry.bed[{k}]"
        shape = entry.get("shape") if isinstance(entry, dict) else None
        if shape not in _BED_KEYS:
            raise CaseError(f"{where}.shape = {shape!r}; allowed: {', '.join(_BED_KEYS)}")
        beds.append(_check_table(entry, _BED_KEYS[shape], where))
    g["bed"] = beds
    g["fluid"] = [_check_table(e, _FLUID_KEYS, f"{path}: geometry.fluid[{k}]")
                  for k, e in enumerate(g["fluid"])]
    if not g["fluid"]:
        raise CaseError(f"{path}: geometry.fluid is empty: a case needs water")
    for k, f in enumerate(g["fluid"]):
        if not (g["x_start"] <= f["x0"] < f["x1"] <= g["x_end"]):
            raise CaseError(f"{path}: geometry.fluid[{k}] spans x = [{f['x0']}, {f['x1']}]: "
                            f"it must lie inside the channel [{g['x_start']}, {g['x_end']}] "
                            "with x0 < x1")
        if not 0 < f["level"] < g["wall_height"]:
            raise CaseError(f"{path}: geometry.fluid[{k}].level = {f['level']}: allowed 0 < "
                            f"level < geometry.wall_height = {g['wall_height']}")
    if g["gate"]:
        gate = _check_table(g["gate"], _GATE_KEYS, f"{path}: geometry.gate")
        if not g["x_start"] < gate["x"] < g["x_end"]:
            bad("geometry.gate.x", gate["x"], f"inside the channel ({g['x_start']}, "
                f"{g['x_end']}) (m)")
        for name in ("speed", "lift"):
            if not gate[name] > 0:
                bad(f"geometry.gate.{name}", gate[name], "> 0 (" + ("m/s)" if name == "speed"
                                                                   else "m)"))
        top = max(f["level"] for f in g["fluid"])
        if not top < gate["height"] <= g["wall_height"]:
            bad("geometry.gate.height", gate["height"], f"above the highest water level {top} "
                f"and at most geometry.wall_height = {g['wall_height']} (m)")
        g["gate"] = gate
    o = s["outputs"]
    for name in ("length_scale", "time_scale"):
        if not o[name] > 0:
            bad(f"outputs.{name}", o[name], "> 0")
    for name in ("gauges", "profile_times"):
        for v in o[name]:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                bad(f"outputs.{name}", o[name], "a list of numbers")
    for k, pr in enumerate(o["probes"]):
        if not (isinstance(pr, list) and len(pr) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in pr)):
            bad(f"outputs.probes[{k}]", pr, "a point [x, y] (m)")
        if not (g["x_start"] <= pr[0] <= g["x_end"] and 0.0 <= pr[1] <= g["wall_height"]):
            bad(f"outputs.probes[{k}]", pr, f"a point with x in [{g['x_start']}, {g['x_end']}] "
                f"and y in [0, geometry.wall_height = {g['wall_height']}] (m)")
    o["probes"] = [[float(v) for v in pr] for pr in o["probes"]]
    data = []
    for k, entry in enumerate(o["data"]):
        d = _check_table(entry, _DATA_KEYS, f"{path}: outputs.data[{k}]",
                         required=("file", "kind"))
        if d["kind"] not in DATA_KINDS:
            raise CaseError(f"{path}: outputs.data[{k}].kind = {d['kind']!r}; allowed: "
                            f"{', '.join(DATA_KINDS)}")
        _check_data_file(d, f"{path}: outputs.data[{k}]")
        for key in ("probe", "H", "p_min"):
            if key in d and d["kind"] != "pressure":
                bad(f"outputs.data[{k}].{key}", d[key], f"only with kind 'pressure', not "
                    f"{d['kind']!r}")
        if d["kind"] == "pressure":
            for key in ("probe", "H"):
                if key not in d:
                    raise CaseError(f"{path}: outputs.data[{k}]: kind 'pressure' needs {key} ("
                                    + ("the index of its probe in outputs.probes)" if key ==
                                       "probe" else "the length that scales T and P, m)"))
            if not 0 <= d["probe"] < len(o["probes"]):
                bad(f"outputs.data[{k}].probe", d["probe"], f"an index into outputs.probes "
                    f"(0 to {len(o['probes']) - 1})" if o["probes"] else "an index into "
                    "outputs.probes, which is empty")
            if not d["H"] > 0:
                bad(f"outputs.data[{k}].H", d["H"], "> 0 (m)")
            d.setdefault("p_min", P_MIN)
            if not d["p_min"] > 0:
                bad(f"outputs.data[{k}].p_min", d["p_min"], "> 0 (eq. 22 divides by P)")
        data.append(d)
    o["data"] = data


@dataclasses.dataclass(frozen=True)
class Case:
    """A validated case: its name, file and merged settings (sections of dicts)."""

    name: str
    path: pathlib.Path
    settings: dict

    def __getitem__(self, section):
        return self.settings[section]

    @property
    def dr(self) -> float:
        return self.settings["resolution"]["dr"]

    @property
    def t_end(self) -> float:
        return self.settings["run"]["t_end"]

    def build(self):
        """The `Scene` (geometry, config, params, initial state) of this case."""

        return channel_scene(self)

    def replace(self, **overrides) -> "Case":
        s = copy.deepcopy(self.settings)
        for k, v in overrides.items():
            _override(s, k, v, self.path)
        _validate(s, self.path)
        return Case(self.name, self.path, s)


def load_case(name_or_path, **overrides) -> Case:
    """Read a case by name (a file in `cases/`) or path, apply `overrides`, validate.

    Raises `CaseError` naming the problem (unknown case, key, type or value, and the file).
    """
    _check_cases_dir()
    p = pathlib.Path(str(name_or_path))
    if p.suffix != ".toml":
        p = CASES_DIR / f"{name_or_path}.toml"
    if not p.is_file() or p.resolve() == DEFAULTS.resolve():
        raise CaseError(f"unknown case {str(name_or_path)!r}; available: "
                        f"{', '.join(available_cases())} (or a path to a .toml file)")
    settings = _merge(_read(DEFAULTS), _read(p), p)
    for k, v in overrides.items():
        if v is not None:
            _override(settings, k, v, p)
    _validate(settings, p)
    return Case(p.stem, p, settings)


def case_from_settings(name: str, path, settings: dict) -> Case:
    """A `Case` from complete settings (as saved in a run directory), validated again."""
    path = pathlib.Path(path)
    settings = copy.deepcopy(settings)
    _validate(settings, path)
    return Case(str(name), path, settings)
