"""flexarm: flexible robot manipulators by the structural flexibility matrix method."""

from .errors import FlexarmError, ModelFileError, OverrideError, StateError

__version__ = "0.1.0"

__all__ = ["FlexarmError", "ModelFileError", "OverrideError", "StateError", "__version__"]
