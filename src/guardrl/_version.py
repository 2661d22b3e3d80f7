"""The package version (its own module so that every layer can stamp it)."""

__version__ = "0.1.0"
