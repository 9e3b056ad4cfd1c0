"""Result codes: a bit mask carried through the time loop and turned into readable messages.

Every step ORs its findings into ``error``; the host reads the mask between scan chunks and
either recovers (neighbour capacities: grow and rerun the chunk from its start state) or stops
with a `SimulationError` that names the step, the time and the cause, keeping the last good state.
"""

from __future__ import annotations

import enum


class Code(enum.IntFlag):
    OK = 0
    NEIGHBOR_OVERFLOW = 1 << 0  # jax-md neighbour list ran out of slots (recoverable)
    CELL_OVERFLOW = 1 << 1  # jax-md cell list ran out of slots (recoverable)
    PAIR_OVERFLOW = 1 << 2  # the pruned 2h pair table ran out of slots (recoverable)
    NONFINITE = 1 << 3  # NaN or Inf in positions, velocities or pressure (fatal)
    CG_NOT_CONVERGED = 1 << 4  # the pressure solve's true residual is above cg_rtol (reported)
    STEP_TOO_LARGE = 1 << 5  # a particle moved further in one step than the list allows (fatal)
    LEFT_DOMAIN = 1 << 6  # a fluid particle left the neighbour-search box (fatal)
    LOST_PARTICLES = 1 << 7  # fluid left the box and was removed and counted (reported)
    BLOW_UP = 1 << 8  # a fluid particle moves faster than blow_up_speed (fatal)


RECOVERABLE = Code.NEIGHBOR_OVERFLOW | Code.CELL_OVERFLOW | Code.PAIR_OVERFLOW
FATAL = Code.NONFINITE | Code.STEP_TOO_LARGE | Code.LEFT_DOMAIN | Code.BLOW_UP

MESSAGES = {
    Code.NEIGHBOR_OVERFLOW: "the neighbour list overflowed its capacity; it is grown and the "
    "chunk rerun (raise `capacity_multiplier` to avoid the rerun)",
    Code.CELL_OVERFLOW: "a cell of the jax-md cell list overflowed; the cell capacity is grown "
    "and the chunk rerun (raise `cell_capacity_factor` to avoid the rerun)",
    Code.PAIR_OVERFLOW: "a particle had more neighbours inside 2h than the pair table holds; "
    "it is grown and the chunk rerun (raise `pair_capacity_factor` to avoid the rerun)",
    Code.NONFINITE: "a position, velocity or pressure became NaN or Inf: the run is unstable; "
    "lower `cfl`, check the PPE options (source, clamp_negative_pressure) or refine dr",
    Code.CG_NOT_CONVERGED: "the pressure solve ended (at `cg_maxiter`, or at the rounding floor "
    "of the dtype) with a true residual above `cg_rtol`; raise `cg_maxiter` or loosen `cg_rtol`",
    Code.STEP_TOO_LARGE: "a particle moved more than `max_step_displacement` in one step, so the "
    "neighbour list may miss pairs; lower `cfl`",
    Code.LEFT_DOMAIN: "a fluid particle left the domain box (through a wall, or above the "
    "box's headroom) and the scene stops on that (`lost_particles='stop'`); a leak through a "
    "wall calls for a lower `cfl` or a finer dr",
    Code.BLOW_UP: "a fluid particle moves faster than `blow_up_speed` × u_ref: the run is "
    "unstable (the time step would collapse); lower `cfl`, refine dr or change the PPE options",
    Code.LOST_PARTICLES: "fluid particles left the domain box (through a wall or over its top) "
    "and were removed from the active set; they are counted in `lost` and their mass in "
    "the mass balance (set `lost_particles='stop'` to stop instead)",
}


def describe(code: int) -> str:
    """One line per set bit, e.g. 'NONFINITE: a position, velocity ...'."""
    code = Code(int(code))
    if code == Code.OK:
        return "OK"
    return "; ".join(f"{c.name}: {MESSAGES[c]}" for c in Code if c and c in code)


class SimulationError(RuntimeError):
    """A run stopped on a fatal code. `last_good` holds the state at the start of the chunk."""

    def __init__(self, code: int, step: int, time: float, last_good=None, detail: str = ""):
        self.code = Code(int(code))
        self.step = step
        self.time = time
        self.last_good = last_good
        msg = f"simulation stopped at step {step}, t = {time:.6g} s: {describe(code)}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class CaseError(ValueError):
    """A case file or override is invalid; the message names the key, value and file."""
