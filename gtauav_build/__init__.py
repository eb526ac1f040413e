__version__ = "0.1.0"

from .evaluate.metrics import retrieval_metrics  # noqa: E402

__all__ = ["retrieval_metrics"]
