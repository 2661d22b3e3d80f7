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


class BundleError(ArtifactError):
    """A guard bundle (:mod:`guardrl.runtime.bundle`) that is missing or cannot be used."""


class BundleTruncatedError(BundleError):
    """A guard bundle whose bytes end early or fail their checksum (an interrupted copy)."""


class NotABundleError(BundleError):
    """A file that is not a guard bundle at all (another format, or another zip archive)."""


class BundleVersionError(BundleError):
    """A guard bundle written in a format version this guardrl cannot read."""


class SpecMismatchError(GuardrlError, ValueError):
    """A guard whose feature spec or action box does not match the task or env it meets."""
