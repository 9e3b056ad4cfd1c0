"""jisph: incompressible SPH (ISPH) in JAX for flood waves over uneven beds.

Implements Farmani et al., Scientia Iranica A (2019): a projection ISPH (Shao & Lo 2003) with a
cubic-spline kernel, a density-based free-surface rule (11), wall + dummy particle boundaries,
and a matrix-free CG pressure projection; jit-compiled, scanned over time, differentiable.

float64 is enabled at import so that float64 scenes are possible; every array jisph creates
carries the dtype of its scene (`SceneConfig.dtype`), so float32 scenes stay float32.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._calibrate import (CalibrationResult, Objective, calibrate,  # noqa: E402
                         case_data_points, holdout_mask, misfit_summary)
from ._rollout import Rollout, RolloutError  # noqa: E402
from ._cases import Case, CaseError, available_cases, load_case  # noqa: E402
from ._ensemble import EnsembleResult, params_grid, simulate_batch, stack_params  # noqa: E402
from ._layout import SceneBatch, stack_scenes  # noqa: E402
from ._geometry import Geometry  # noqa: E402
from ._neighbors import NeighborSpec  # noqa: E402
from ._pressure import PPESystem, SolveInfo, dense_solve, make_cg_solve  # noqa: E402
from ._run import Result, load_result, simulate  # noqa: E402
from ._validate import compare  # noqa: E402
from ._results import Code, SimulationError, describe  # noqa: E402
from ._scenes import Scene, column_collapse, still_tank  # noqa: E402
from ._simulate import CapacityWarning, ConvergenceWarning, LostWarning, Simulation  # noqa: E402,E501
from ._state import Kind, Params, ParticleState  # noqa: E402
from ._schemes import SCHEMES, Scheme, get_scheme  # noqa: E402
from ._step import SceneConfig, StepInfo, initial_state, make_step, scene_config  # noqa: E402

from ._version import __version__  # noqa: E402,F401

__all__ = [
    "CalibrationResult", "Case", "CaseError", "EnsembleResult", "Objective", "Result",
    "Rollout", "RolloutError", "case_data_points", "holdout_mask", "misfit_summary",
    "SceneBatch", "available_cases", "calibrate", "compare", "load_case", "load_result",
    "params_grid", "simulate", "simulate_batch", "stack_params", "stack_scenes",
    "CapacityWarning", "Code", "ConvergenceWarning", "LostWarning", "Geometry", "Kind",
    "NeighborSpec",
    "PPESystem", "Params", "ParticleState", "Scene", "SceneConfig", "Simulation",
    "SimulationError", "SolveInfo", "StepInfo", "column_collapse", "dense_solve", "describe",
    "initial_state", "make_cg_solve", "make_step", "still_tank",
    "SCHEMES", "Scheme", "get_scheme", "scene_config",
]
