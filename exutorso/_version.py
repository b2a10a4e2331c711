"""The version of exutorso (one place: the package, the results and the build read it)."""

__version__ = "0.1.0"
