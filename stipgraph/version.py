"""The package version: one string, importable by every layer without pulling anything in."""

__version__ = "0.1.0"
