"""gtauav: build and score UAV visual geo-localization benchmarks (GTA-UAV / Game4Loc style).

The public Python API loads on first use, so ``import gtauav_build`` (and every
submodule import, which imports this package first) stays light.
"""

from .version import __version__

_API = {
    "retrieval_metrics": ("evaluate.metrics", "retrieval_metrics"),
    "WeightedInfoNCE": ("learn.loss", "WeightedInfoNCE"),
    "MutuallyExclusiveBatchSampler": ("learn.sampler", "MutuallyExclusiveBatchSampler"),
}
__all__ = ["__version__", *_API]


def __getattr__(name):
    if name in _API:
        import importlib

        module, attr = _API[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
