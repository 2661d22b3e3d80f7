"""Exceptions raised at guardrl's public boundaries.

Each one names what was expected and what came, so a user can fix the input without
reading the source.
"""


class GuardrlError(Exception):
    """Base class of every error guardrl raises on purpose."""


class InvalidInputError(GuardrlError, ValueError):
    """An array had the wrong shape or dtype, or held NaN/inf."""


class UnknownTaskError(GuardrlError, KeyError):
    """A task name that no adapter is registered under."""

    def __str__(self) -> str:  # KeyError quotes its message; we want it plain
        return str(self.args[0]) if self.args else ""


class ConfigError(GuardrlError, ValueError):
    """A configuration value outside its allowed range or of the wrong kind."""


class ArtifactError(GuardrlError, FileNotFoundError):
    """A dataset, checkpoint or run folder that is missing, truncated or foreign."""
