"""Running a case: `simulate(case) -> Result`, with the water level sampled along the channel.

The level is measured from the particles every `run.sample_interval` seconds (default 0.02 s)
on a grid every dr along the whole channel and at the case's gauge stations, and at the
profile times; `Result.level(x, t)` interpolates linearly between grid points and samples.

Level (`measure_level`): at a station x, the highest active fluid particle whose x lies within
dr of the station, plus dr/2 (its half cell); where none does, the bed there is dry and the
level is the bed elevation. Accuracy: ±dr/2 on a resolved surface (tested on a flat and a
sloped surface); on breaking fronts and splashes it reports the highest particle.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Callable, Optional

import numpy as np

from ._cases import Case, load_case
from ._results import SimulationError
from ._scenes import Scene, bed_elevation
from ._state import Kind


def measure_level(position, kind, active, x_stations, dr, bed=None):
    """Water-surface elevation above y = 0 at `x_stations` (host, numpy; see module doc)."""
    x = np.asarray(position)
    fl = (np.asarray(kind) == Kind.FLUID) & np.asarray(active)
    px, py = x[fl, 0], x[fl, 1]
    xs = np.asarray(x_stations, float)
    floor = np.zeros_like(xs) if bed is None else bed_elevation(bed, xs)
    out = floor.copy()
    if len(px) == 0:
        return out
    order = np.argsort(px)
    px, py = px[order], py[order]
    lo = np.searchsorted(px, xs - dr, side="right")
    hi = np.searchsorted(px, xs + dr, side="left")
    for k in np.nonzero(hi > lo)[0]:
        out[k] = max(floor[k], py[lo[k]:hi[k]].max() + 0.5 * dr)
    return out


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
      front: ``[T]`` x of the leading active fluid particle + dr/2 (m).
      outflow: ``[T]`` volume (m² per unit width) that left through the open end so far.
      lost: ``[T]`` fluid particles removed because they left the box (wall leaks) so far.
      snapshots: ``{t: dict(position, velocity, pressure, kind, active)}`` at the profile times.
      error: the `SimulationError` that stopped the run early, or None.
      wall_time: seconds of wall time of the run (compilation included).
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

    @property
    def state(self):
        return self.simulation.state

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


def simulate(case, t_end: Optional[float] = None, params=None, *, progress: bool = False,
             on_sample: Optional[Callable] = None, raise_on_stop: bool = True,
             **overrides) -> Result:
    """Run a case (a `Case`, a name or a path; `overrides` as in `load_case`).

    Args:
      t_end: simulated time (s); default the case's `run.t_end`.
      params: `Params` to use instead of the case's [physics] (no recompilation).
      progress: show a tqdm progress bar (simulated time, steps/s, CG iterations).
      on_sample: ``on_sample(result_so_far_t, simulation)`` after every sample (host).
      raise_on_stop: re-raise a `SimulationError`; False returns the partial `Result` with
        `error` set (everything up to the last good state is kept).
    """
    if not isinstance(case, Case):
        case = load_case(case, **overrides)
    elif overrides:
        case = case.replace(**overrides)
    t_end = case.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end = {t_end!r}; allowed: a finite time > 0 (s)")
    scene = case.build()
    sim = scene.simulation(chunk_steps=case["run"]["chunk_steps"])
    if params is not None:
        sim.params = params
    dr = case.dr
    g = case["geometry"]
    bed = scene.info["bed"]
    n_grid = int(round((g["x_end"] - g["x_start"]) / dr))
    x_grid = np.linspace(g["x_start"], g["x_end"], n_grid + 1)
    o = case["outputs"]
    stations = np.asarray(o["gauges"], float) * o["length_scale"]
    times = _sample_times(case, t_end)
    prof = set(np.round(np.asarray(o["profile_times"], float) * o["time_scale"], 12).tolist())
    n_fluid = scene.geometry.n_fluid
    levels, st_levels, front, outflow, lost, snaps, done = [], [], [], [], [], {}, []
    error = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=float(t_end), unit="s sim", mininterval=1.0, bar_format="{l_bar}{bar}| {n:.3f}/"
                   "{total:.3f} s [{elapsed}<{remaining}{postfix}]")
    t0 = _time.perf_counter()

    def sample(t):
        st = sim.state
        pos, kind, act = (np.asarray(a) for a in (st.position, st.kind, st.active))
        levels.append(measure_level(pos, kind, act, x_grid, dr, bed))
        st_levels.append(measure_level(pos, kind, act, stations, dr, bed))
        live = (kind == Kind.FLUID) & act
        front.append(float(pos[live, 0].max()) + 0.5 * dr if live.any() else math.nan)
        gone = n_fluid - int(np.sum(act[kind == Kind.FLUID]))
        lost.append(sim.lost)
        outflow.append((gone - sim.lost) * dr * dr)
        done.append(t)
        if round(t, 12) in prof:
            snaps[float(t)] = {k: np.asarray(getattr(st, k)) for k in
                               ("position", "velocity", "pressure", "kind", "active")}

    try:
        sample(0.0)
        for t in times[1:]:
            sim.advance(float(t))
            sample(float(t))
            if bar is not None:
                its = sim.history["cg_iterations"][-200:]
                bar.set_postfix_str(f"{sim.steps / max(1e-9, sim.wall_time):.0f} steps/s, "
                                    f"CG {np.mean(its):.0f} its", refresh=False)
                bar.update(float(t) - bar.n)
            if on_sample is not None:
                on_sample(float(t), sim)
    except SimulationError as e:
        error = e
        if raise_on_stop:
            raise
    finally:
        if bar is not None:
            bar.close()
    return Result(case=case, scene=scene, simulation=sim, t=np.asarray(done), x=x_grid,
                  levels=np.asarray(levels), stations=stations,
                  station_levels=np.asarray(st_levels).reshape(len(done), len(stations)),
                  front=np.asarray(front), outflow=np.asarray(outflow), lost=np.asarray(lost), snapshots=snaps,
                  error=error, wall_time=_time.perf_counter() - t0)
