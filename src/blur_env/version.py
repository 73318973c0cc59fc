"""The package version, in one place (the package, its files' manifests and the CLI read it)."""

__version__ = "0.1.0"
