"""Embedding image files with a model, here or on an executor, one function for every command that embeds.
Imported lazily (torch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cluster.executor import SERIAL, Executor, runs_here
from ..learn import EMBED_BATCH
from ..learn.data import embed_images, pick_device
from .shards import embed_on


def embed(model, paths: list[Path], view: str, executor: Executor = SERIAL, batch_size: int = EMBED_BATCH,
          device: str | None = None, precision: str = "auto", checkpoint: Path | None = None, work: Path | None = None,
          progress=None) -> np.ndarray:
    """L2-normalised float32 embeddings (len(paths), D) of image files; the same bytes on every executor.

    Args:
        model: the Encoder (ModelSource.resolve gives it).
        paths: the images, in order.
        view: "drone" or "satellite".
        executor: SERIAL embeds in this process; another Executor (--dask) embeds in shards (encode/shards.py).
        batch_size: images per batch.
        device: the torch device (default: cuda where there is one).
        precision: autocast of the backbone.
        checkpoint: the checkpoint the model came from, which an executor's workers load (else one is written).
        work: the shards' folder, needed with an executor other than SERIAL (the caller removes it once used).
        progress: called with the number of images done.
    """
    if runs_here(executor, "embed"):
        dev = pick_device(device)
        model.to(dev)
        return embed_images(model, paths, view, batch_size, dev, progress, precision).astype(np.float32, copy=False)
    if work is None:
        raise ValueError("embedding on an executor needs a work folder for its shards")
    return embed_on(executor, model, checkpoint, paths, view, batch_size, device, precision, work, progress)
