__version__ = "0.1.0"

from .evaluate.metrics import retrieval_metrics  # noqa: E402

__all__ = ["retrieval_metrics"]


def __getattr__(name):
    # torch-backed parts load on first use, so `import gtauav_build` stays light
    if name == "WeightedInfoNCE":
        from .learn.loss import WeightedInfoNCE

        return WeightedInfoNCE
    if name == "MutuallyExclusiveBatchSampler":
        from .learn.sampler import MutuallyExclusiveBatchSampler

        return MutuallyExclusiveBatchSampler
    raise AttributeError(name)


__all__ += ["WeightedInfoNCE", "MutuallyExclusiveBatchSampler"]
