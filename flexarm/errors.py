"""Errors that flexarm raises for bad input.

Every error is a :class:`ValueError` subclass whose message is one plain sentence naming
the problem, so the CLI can print it as is.
"""


class FlexarmError(ValueError):
    """Base class of flexarm's input errors."""


class ModelFileError(FlexarmError):
    """A model file (TOML) has an unknown, missing or ill-typed key, or a bad value."""


class OverrideError(FlexarmError):
    """An override names an unknown key or gives a value of the wrong shape."""


class StateError(FlexarmError):
    """A state is not physical: outside the stroke, non-finite, or the wrong size."""
