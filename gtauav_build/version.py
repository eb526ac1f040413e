"""The installed distribution's version (pyproject.toml is its one source)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gtauav")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
