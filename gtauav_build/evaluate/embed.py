"""Embeddings of an evaluation set from a checkpoint or an in-memory model (eval, localize, training's
per-epoch scores). Imported lazily by evaluate/run.py: scoring precomputed embeddings needs no torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..dataset import Dataset
from ..learn import EMBED_BATCH
from ..learn.data import embed_images, pick_device
from ..learn.model import load_checkpoint
from ..log import progress_enabled
from .shards import embed_on, remove_work


def embed_dataset(checkpoint: Path, es, batch_size: int = EMBED_BATCH, device: str | None = None, model=None,
                  precision: str = "auto", executor=None, work: Path | None = None):
    """Embeddings of an evaluation set's queries and gallery tiles, and what produced them.

    Args:
        checkpoint: a `gtauav train` checkpoint, or None with ``model``.
        es: the EvalSet.
        batch_size: images per batch.
        device: the torch device (default: cuda when available).
        model: an Encoder in memory, instead of a checkpoint.
        precision: autocast of the backbone.
        executor: embed in shards on this cluster/executor.py Executor (evaluate/shards.py), not here.
        work: the shards' folder with ``executor`` (removed once both views are merged).

    Returns:
        (query embeddings, gallery embeddings, the model's record for the report).
    """
    dev = pick_device(device)
    if model is None:
        model, ckpt = load_checkpoint(checkpoint)
        info = {"epoch": ckpt.get("epoch"), "step": ckpt.get("step")}
    else:
        info = {}
    info = {"backbone": model.config["backbone"], "img_size": model.config["img_size"],
            "init": model.config.get("init", {"kind": "unrecorded"}), **info}
    ds = Dataset(es.dataset)
    drone = [ds.image(n) for n in es.query_images]
    tiles = [ds.tile_image(p) for p in es.tile_paths]
    if executor is None:
        model.to(dev)

        def embed(paths, view, progress):
            return embed_images(model, paths, view, batch_size, dev, progress, precision)
    else:
        def embed(paths, view, progress):
            return embed_on(executor, model, checkpoint, paths, view, batch_size, device, precision, work, progress)
    with tqdm(total=len(drone) + len(tiles), desc="embedding", unit="img", disable=not progress_enabled(), leave=False) as bar:
        qe = embed(drone, "drone", bar.update)
        ge = embed(tiles, "satellite", bar.update)
    if executor is not None:
        remove_work(work)
    return qe.astype(np.float32), ge.astype(np.float32), info
