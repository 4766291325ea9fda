"""flexarm: flexible robot manipulators by the structural flexibility matrix method.

The public API: :func:`load_model` builds a :class:`Model` from a TOML description; the
model's equations of motion come from CasADi automatic differentiation of its energies.
"""

from .check import check
from .errors import FlexarmError, ModelFileError, OverrideError, StateError
from .linearize import linearize
from .lqi import LQIController, load_controller, lqi
from .model import Model, load_model
from .optimize import Limits, Objective, Trajectory, optimize_ptp
from .simulate import SimulationResult, simulate
from .sweep import cases_from_csv, grid_cases, sweep

__version__ = "0.1.0"

__all__ = [
    "FlexarmError",
    "LQIController",
    "Limits",
    "Objective",
    "Trajectory",
    "SimulationResult",
    "cases_from_csv",
    "check",
    "grid_cases",
    "linearize",
    "load_controller",
    "lqi",
    "optimize_ptp",

    "simulate",
    "sweep",
    "Model",
    "ModelFileError",
    "OverrideError",
    "StateError",
    "__version__",
    "load_model",
]
