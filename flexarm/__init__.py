"""flexarm: flexible robot manipulators by the structural flexibility matrix method.

The public API: :func:`load_model` builds a :class:`Model` from a TOML description; the
model's equations of motion come from CasADi automatic differentiation of its energies.
"""

from .errors import FlexarmError, ModelFileError, OverrideError, StateError
from .model import Model, load_model

__version__ = "0.1.0"

__all__ = [
    "FlexarmError",
    "Model",
    "ModelFileError",
    "OverrideError",
    "StateError",
    "__version__",
    "load_model",
]
