"""Running a case: `simulate(case) -> Result`, with the water level sampled along the channel.

The level is measured from the particles every `run.sample_interval` seconds (default 0.02 s)
on a grid every dr along the whole channel and at the case's gauge stations, and at the
profile times; `Result.level(x, t)` interpolates linearly between grid points and samples.

Level and front are read one way for every case (`_reading`, decisions.md D7): where the kernel
sum of the fluid reaches 0.5, which ignores lone droplets and spray.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time as _time
from typing import Callable, Optional

import numpy as np
from tqdm import tqdm

from ._cases import Case, case_from_settings, load_case
from ._results import SimulationError
from . import _reading
from ._scenes import Scene, bed_elevation
from ._state import Kind
from ._simulate import Simulation
from ._output import (RunDirectory, atomic_write_text, frame_fields, save_state, state_arrays,
                      state_from_arrays, write_pvd, write_vtu)
from ._kernels import lattice_density


def measure_level(position, kind, active, x_stations, dr, bed=None, h=None):
    """Water-surface elevation above y = 0 at `x_stations` (host; `_reading.level`): where the
    kernel sum of the active fluid reaches 0.5, or the bed where it does not (dry). `h`: the
    smoothing length (default 1.2 dr)."""
    x = np.asarray(position)
    fl = (np.asarray(kind) == Kind.FLUID) & np.asarray(active)
    xs = np.asarray(x_stations, float)
    floor = np.zeros_like(xs) if bed is None else bed_elevation(bed, xs)
    return _reading.level(x[fl], xs, dr, floor, 1.2 * dr if h is None else h)


@dataclasses.dataclass
class Result:
    """What a run produced (host arrays).

    Attributes:
      case: the `Case` that was run; scene: its `Scene`; simulation: the `Simulation` (final
        state, per-step history: dt, CG iterations and residuals, v_max, ...).
      t: ``[T]`` sample times (s), every `run.sample_interval` plus the profile times.
      x: ``[X]`` the level grid along the channel (every dr).
      levels: ``[T, X]`` level on the grid; stations: ``[S]`` gauge x (m);
        station_levels: ``[T, S]`` level at the stations.
      front: ``[T]`` the surge front (m), `_reading.front`.
      outflow: ``[T]`` volume (m² per unit width) that left through the open end so far.
      lost: ``[T]`` fluid particles removed because they left the box (wall leaks) so far.
      probe_pressures: ``[T, P]`` pressure (Pa) at the case's ``outputs.probes``
        (`_reading.probe_pressure`).
      snapshots: ``{t: dict(position, velocity, pressure, kind, active)}`` at the profile times.
      error: the `SimulationError` that stopped the run early, or None.
      wall_time: seconds of wall time of the run (compilation included).
      saved_state: the particle state of the newest complete frame, for a result read back
        with `load_result` (`simulation` is None then); `state` returns it.
    """

    case: Case
    scene: Scene
    simulation: object
    t: np.ndarray
    x: np.ndarray
    levels: np.ndarray
    stations: np.ndarray
    station_levels: np.ndarray
    front: np.ndarray
    outflow: np.ndarray
    lost: np.ndarray
    snapshots: dict
    error: Optional[SimulationError]
    wall_time: float
    probe_pressures: Optional[np.ndarray] = None
    saved_state: object = None

    @property
    def probes(self) -> np.ndarray:
        """``[P, 2]`` the probe points (m) of `probe_pressures`."""
        return np.asarray(self.case["outputs"]["probes"], float).reshape(-1, 2)

    @property
    def state(self):
        """The final `ParticleState` of the run (for a result read back with `load_result`: the
        state of the run directory's newest complete frame)."""
        if self.simulation is not None:
            return self.simulation.state
        if self.saved_state is not None:
            return self.saved_state
        raise ValueError("this Result holds no particle state: it has neither a simulation nor "
                         "a saved frame state")

    @property
    def gauges(self) -> dict:
        """``{x_station: level[T]}`` at the case's stations (x in m)."""
        return {float(xs): self.station_levels[:, k] for k, xs in enumerate(self.stations)}

    @property
    def profiles(self) -> dict:
        """``{t: level[X]}`` at the case's profile times that the run reached."""
        out = {}
        for t in self.profile_times:
            k = int(np.argmin(np.abs(self.t - t)))
            if abs(self.t[k] - t) < 1e-9:
                out[float(t)] = self.levels[k]
        return out

    @property
    def profile_times(self) -> np.ndarray:
        o = self.case["outputs"]
        return np.asarray(o["profile_times"], float) * o["time_scale"]

    def level(self, x, t):
        """Level (m above y = 0) at any x in the channel and t in the run, interpolated
        linearly between the grid (every dr) and the samples (every `sample_interval`).
        `x` and `t` broadcast against each other."""
        x, t = np.broadcast_arrays(np.asarray(x, float), np.asarray(t, float))
        if np.any(t < self.t[0] - 1e-12) or np.any(t > self.t[-1] + 1e-12):
            raise ValueError(f"t outside the run: allowed [{self.t[0]}, {self.t[-1]}] s")
        if np.any(x < self.x[0] - 1e-12) or np.any(x > self.x[-1] + 1e-12):
            raise ValueError(f"x outside the channel: allowed [{self.x[0]}, {self.x[-1]}] m")
        it = np.clip(np.searchsorted(self.t, t) - 1, 0, len(self.t) - 2)
        wt = np.clip((t - self.t[it]) / (self.t[it + 1] - self.t[it]), 0.0, 1.0)
        ix = np.clip(np.searchsorted(self.x, x) - 1, 0, len(self.x) - 2)
        wx = np.clip((x - self.x[ix]) / (self.x[ix + 1] - self.x[ix]), 0.0, 1.0)
        lv = self.levels
        a = lv[it, ix] * (1 - wx) + lv[it, ix + 1] * wx
        b = lv[it + 1, ix] * (1 - wx) + lv[it + 1, ix + 1] * wx
        return a * (1 - wt) + b * wt

    def depth(self, x, t):
        """Level minus the bed elevation."""
        return self.level(x, t) - bed_elevation(self.scene.info["bed"], np.asarray(x, float))


def _sample_times(case: Case, t_end: float) -> np.ndarray:
    dt = case["run"]["sample_interval"]
    o = case["outputs"]
    t = np.arange(1, int(math.floor(t_end / dt + 1e-9)) + 1) * dt
    prof = np.asarray(o["profile_times"], float) * o["time_scale"]
    t = np.concatenate([[0.0], t, prof[prof <= t_end + 1e-12], [t_end]])
    t = np.unique(np.round(t, 12))
    return t[t <= t_end + 1e-12]


def _frame_indices(times: np.ndarray, interval: float) -> set:
    """Indices of the sample times at which a frame is written: the first, the first sample
    at or after every multiple of `interval` (0: none), and the last."""
    marks = {0, len(times) - 1}
    if interval > 0:
        k = np.floor(times / interval + 1e-9)
        marks |= set((np.flatnonzero(np.diff(k) > 0) + 1).tolist())
    return marks


_SAMPLES = ("t", "levels", "station_levels", "front", "outflow", "lost", "probe_pressures")
_SNAP_FIELDS = ("position", "velocity", "pressure", "kind", "active")
CASE_FILE = "case.json"


def write_case_file(case: Case, run_dir) -> None:
    """The resolved settings of `case` as ``case.json`` in the run directory (read by resume)."""

    atomic_write_text(pathlib.Path(run_dir) / CASE_FILE, json.dumps(
        dict(name=case.name, path=str(case.path), settings=case.settings), indent=1))


def read_case_file(run_dir) -> Case:
    """The `Case` a run directory was started with (its ``case.json``), validated again."""

    path = pathlib.Path(run_dir) / CASE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a jisph run directory "
                                "written with frames (nothing to resume)")
    try:
        d = json.loads(path.read_text())
        return case_from_settings(d["name"], d["path"], d["settings"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a valid case file of a run ({e})") from None


class _Frames:
    """Frames of a run directory: a ``.vtu`` for ParaView, the ``run.pvd`` series, and a
    checksummed state file holding everything a resume needs (the particle state, the samples
    and snapshots so far, the step history and the table capacities). The state file is
    written last: it is what makes a frame complete."""

    def __init__(self, run_dir, case: Case, frames=()):
        self.dir = run_dir if isinstance(run_dir, RunDirectory) else RunDirectory.open(run_dir)
        self.case = case
        self.frames = [tuple(f) for f in frames]  # (t, vtu name)

    def write(self, sim, k_sample: int, samples: dict, snaps: dict, wall_time: float,
              stopped: Optional[str] = None):
        final = stopped is not None
        st = sim.state
        i = len(self.frames)
        p = sim.params
        surface = ((np.asarray(st.kind) == Kind.FLUID) & (np.asarray(st.density) < float(
            p.beta) * float(lattice_density(float(p.h_over_dr), float(p.rho0)))))
        write_vtu(self.dir.frame_path(i), st.position, frame_fields(st, surface), st.active)
        arrays = state_arrays(st)
        # the neighbour list as it is (no rebuild: a resume restores it, `restore_neighbors`)
        arrays["nbrs_idx"] = np.asarray(sim.nbrs.idx)
        arrays["nbrs_reference"] = np.asarray(sim.nbrs.reference_position)
        arrays.update({f"sample_{k}": np.asarray(v) for k, v in samples.items()})
        for j, (t, snap) in enumerate(sorted(snaps.items())):
            arrays.update({f"snap{j}_{k}": v for k, v in snap.items()})
        arrays.update({f"history_{k}": np.asarray(v) for k, v in sim.history.items()})
        frames = self.frames + [(float(st.time), self.dir.frame_name(i))]
        meta = dict(case=self.case.name, t=float(st.time), sample_index=int(k_sample),
                    capacities=list(sim.capacities), reallocations=sim.reallocations,
                    cg_failures=int(sim.cg_failures), wall_time=float(wall_time),
                    snapshot_times=sorted(float(t) for t in snaps), frames=frames,
                    final=final, stopped=stopped, sim_wall_time=float(sim.wall_time))
        save_state(self.dir.state_path(i), arrays, meta)
        self.frames = frames
        write_pvd(self.dir.pvd_path, self.frames)


def simulate(case, t_end: Optional[float] = None, params=None, *, progress: bool = False,
             on_sample: Optional[Callable] = None, raise_on_stop: bool = True,
             run_dir=None, resume: bool = False, **overrides) -> Result:
    """Run a case (a `Case`, a name or a path; `overrides` as in `load_case`).

    Args:
      t_end: simulated time (s); default the case's `run.t_end`.
      params: `Params` to use instead of the case's [physics] (no recompilation).
      progress: show a tqdm progress bar (simulated time, steps/s, CG iterations).
      on_sample: ``on_sample(result_so_far_t, simulation)`` after every sample (host).
      raise_on_stop: re-raise a `SimulationError`; False returns the partial `Result` with
        `error` set (everything up to the last good state is kept).
      run_dir: a `RunDirectory` (or the path of one) to write frames into: at t = 0, every
        `run.frame_interval` seconds of simulated time, at the end and where the run stops
        (see `_Frames`), plus ``case.json``.
      resume: continue the run of `run_dir` from its last complete frame (`case` is then the
        one of ``case.json`` unless given; `t_end` may extend the run). The continued run
        gives the same result as one that was never interrupted: the frame restores the
        state, the samples, the step history, the table capacities and the neighbour list.
    """
    frame0 = None
    if resume:
        if run_dir is None:
            raise ValueError("resume=True needs the run_dir to resume")

        run_dir = run_dir if isinstance(run_dir, RunDirectory) else RunDirectory.open(run_dir)
        if case is None:
            case = read_case_file(run_dir.path)
        frame0 = run_dir.latest_state(None)
        if frame0 is None:
            raise FileNotFoundError(f"no complete frame in {run_dir.state_dir} to resume from")
    if not isinstance(case, Case):
        case = load_case(case, **overrides)
    elif overrides:
        case = case.replace(**overrides)
    t_end = case.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end = {t_end!r}; allowed: a finite time > 0 (s)")
    if t_end != case.t_end:
        case = case.replace(**{"run.t_end": t_end})
    scene = case.build()
    sim = Simulation.from_scene(scene, chunk_steps=case["run"]["chunk_steps"])
    if params is not None:
        sim.params = params
    dr = case.dr
    g = case["geometry"]
    bed = scene.info["bed"]
    n_grid = int(round((g["x_end"] - g["x_start"]) / dr))
    x_grid = np.linspace(g["x_start"], g["x_end"], n_grid + 1)
    o = case["outputs"]
    stations = np.asarray(o["gauges"], float) * o["length_scale"]
    probes = np.asarray(o["probes"], float).reshape(-1, 2)
    times = _sample_times(case, t_end)
    prof = set(np.round(np.asarray(o["profile_times"], float) * o["time_scale"], 12).tolist())
    n_fluid = scene.geometry.n_fluid
    samples = {k: [] for k in _SAMPLES}
    snaps = {}
    error = None
    frames = None
    wall0 = 0.0
    k_start = 0
    if run_dir is not None:
        frames = _Frames(run_dir, case)
        write_case_file(case, frames.dir.path)  # on resume: the (possibly extended) t_end
    if frame0 is not None:
        k_start, wall0 = _restore(frame0, sim, samples, snaps, frames, times)
    frame_at = _frame_indices(times, case["run"]["frame_interval"])
    bar = None
    if progress:
        bar = tqdm(total=float(t_end), initial=float(times[k_start]), unit="s sim",
                   mininterval=1.0, bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s "
                   "[{elapsed}<{remaining}{postfix}]")
    t0 = _time.perf_counter() - wall0

    def sample(t):
        st = sim.state
        pos, kind, act = (np.asarray(a) for a in (st.position, st.kind, st.active))
        h = float(sim.params.h_over_dr) * dr
        samples["levels"].append(measure_level(pos, kind, act, x_grid, dr, bed, h))
        samples["station_levels"].append(measure_level(pos, kind, act, stations, dr, bed, h))
        live = (kind == Kind.FLUID) & act
        samples["front"].append(_reading.front(pos[live], dr, h))
        gone = n_fluid - int(np.sum(act[kind == Kind.FLUID]))
        samples["lost"].append(sim.lost)
        samples["outflow"].append((gone - sim.lost) * dr * dr)
        samples["probe_pressures"].append(_reading.probe_pressure(
            pos[live], np.asarray(st.pressure)[live], np.ones(int(live.sum())), probes, h))
        samples["t"].append(t)
        if round(t, 12) in prof:
            snaps[float(t)] = {k: np.asarray(getattr(st, k)) for k in _SNAP_FIELDS}

    def frame(k, stopped=None):
        if frames is not None:
            frames.write(sim, k, _stacked(samples, len(stations), len(probes)), snaps,
                         _time.perf_counter() - t0, stopped)

    try:
        if frame0 is None:
            sample(0.0)
            frame(0)
        for k in range(k_start + 1, len(times)):
            t = float(times[k])
            sim.advance(t)
            sample(t)
            if k in frame_at:
                frame(k)
            if bar is not None:
                its = sim.history["cg_iterations"][-200:]
                bar.set_postfix_str(f"{sim.steps / max(1e-9, sim.wall_time):.0f} steps/s, "
                                    f"CG {np.mean(its):.0f} its", refresh=False)
                bar.update(t - bar.n)
            if on_sample is not None:
                on_sample(t, sim)
    except SimulationError as e:
        error = e
        frame(len(samples["t"]) - 1, stopped=str(e))  # the last good state, for inspection
        if raise_on_stop:
            raise
    finally:
        if bar is not None:
            bar.close()
    arr = _stacked(samples, len(stations), len(probes))
    return Result(case=case, scene=scene, simulation=sim, t=arr["t"], x=x_grid,
                  levels=arr["levels"], stations=stations,
                  station_levels=arr["station_levels"], front=arr["front"],
                  outflow=arr["outflow"], lost=arr["lost"], snapshots=snaps, error=error,
                  wall_time=_time.perf_counter() - t0, probe_pressures=arr["probe_pressures"])


def _stacked(samples: dict, n_stations: int, n_probes: int) -> dict:
    out = {k: np.asarray(v) for k, v in samples.items()}
    out["station_levels"] = out["station_levels"].reshape(len(out["t"]), n_stations)
    out["probe_pressures"] = np.asarray(out["probe_pressures"], float).reshape(
        len(out["t"]), n_probes)
    return out


def _restore(frame, sim, samples, snaps, frames, times):
    """Load a complete frame into a fresh simulation; returns (sample index, wall time)."""

    a, meta = frame.arrays, frame.meta
    if meta.get("final"):
        raise ValueError(f"{frame.path}: the run stopped there ({meta.get('case')}, t = "
                         f"{meta['t']:.6g} s); a stopped run is not resumed - change the "
                         "case and start a new run")
    k = int(meta["sample_index"])
    if k >= len(times) or abs(float(times[k]) - meta["t"]) > 1e-9:
        raise ValueError(f"{frame.path}: frame time {meta['t']} s is not a sample time of this "
                         "case's schedule (was the case changed?)")
    state = state_from_arrays(a)
    if state.n != sim.state.n:
        raise ValueError(f"{frame.path}: {state.n} particles, the case builds {sim.state.n}")
    sim.state = state
    n_nb, n_cell, n_pair, *n_solid = meta["capacities"]  # older frames: three entries
    if "nbrs_idx" in a:  # the list the run held at the frame
        sim.restore_neighbors(a["nbrs_idx"], a["nbrs_reference"], n_cell)
    else:  # a frame of an older version, which rebuilt its list at every frame
        sim.rebuild_neighbors(n_nb, n_cell)
    sim.pair_capacity = int(n_pair)
    if sim.solids is not None and n_solid and n_solid[0] is not None:
        sim.solids = sim.solids.with_capacities(n_solid[0])
    sim.reallocations = list(meta["reallocations"])
    sim.cg_failures = int(meta["cg_failures"])
    sim.wall_time = float(meta["sim_wall_time"])
    for key in sim.history:
        if f"history_{key}" in a:
            sim.history[key] = a[f"history_{key}"].tolist()
        else:  # a frame from before this key existed ("rebuilt"): -1, unknown for its steps
            sim.history[key] = [-1] * len(a["history_time"])
    for key in _SAMPLES:
        if f"sample_{key}" not in a:  # a frame from before probes: none were sampled
            if key == "probe_pressures" and not frames.case["outputs"]["probes"]:
                samples[key] = [np.zeros(0)] * len(a["sample_t"])
                continue
            raise ValueError(f"{frame.path}: the frame has no samples {key!r}")
        samples[key] = list(a[f"sample_{key}"])
    for j, t in enumerate(meta["snapshot_times"]):
        snaps[float(t)] = {f: a[f"snap{j}_{f}"] for f in _SNAP_FIELDS}
    frames.frames = [tuple(f) for f in meta["frames"]]
    return k, float(meta["wall_time"])


def load_result(run_dir) -> Result:
    """The `Result` of a run directory, from its ``case.json`` and newest complete frame
    (samples, snapshots and the frame's particle state as `state`; `simulation` is None,
    `error` the stop message as a string when the run stopped). Used by ``jisph plot``."""

    rd = run_dir if isinstance(run_dir, RunDirectory) else RunDirectory.open(run_dir)
    case = read_case_file(rd.path)
    frame = rd.latest_state()
    if frame is None:
        raise FileNotFoundError(f"no complete frame in {rd.state_dir}")

    a, meta = frame.arrays, frame.meta
    scene = case.build()
    g = case["geometry"]
    n_grid = int(round((g["x_end"] - g["x_start"]) / case.dr))
    o = case["outputs"]
    stations = np.asarray(o["gauges"], float) * o["length_scale"]
    smp = {k: a[f"sample_{k}"] for k in _SAMPLES if f"sample_{k}" in a}
    probes = np.asarray(o["probes"], float).reshape(-1, 2)
    smp.setdefault("probe_pressures", np.zeros((len(smp["t"]), 0)))
    snaps = {float(t): {f: a[f"snap{j}_{f}"] for f in _SNAP_FIELDS}
             for j, t in enumerate(meta["snapshot_times"])}
    return Result(case=case, scene=scene, simulation=None, t=smp["t"],
                 x=np.linspace(g["x_start"], g["x_end"], n_grid + 1), levels=smp["levels"],
                 stations=stations,
                 station_levels=smp["station_levels"].reshape(len(smp["t"]), len(stations)),
                 front=smp["front"], outflow=smp["outflow"], lost=smp["lost"], snapshots=snaps,
                 error=meta.get("stopped"), wall_time=float(meta["wall_time"]),
                 probe_pressures=np.asarray(smp["probe_pressures"], float).reshape(
                     len(smp["t"]), len(probes)),
                 saved_state=state_from_arrays(a))
