"""Embeddings of an evaluation set from a checkpoint or an in-memory model (eval, localize, training's
per-epoch scores). Imported lazily by evaluate/run.py: scoring precomputed embeddings needs no torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..dataset import Dataset
from ..learn.data import embed_images
from ..learn.model import load_checkpoint
from ..log import progress_enabled


def pick_device(device: str | None) -> torch.device:
    """The torch device: the one asked for, else CUDA when available, else the CPU."""
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def embed_dataset(checkpoint: Path, es, batch_size: int = 64, device: str | None = None, model=None,
                  precision: str = "auto"):
    """Embeddings of an evaluation set's queries and gallery tiles, and what produced them.

    Args:
        checkpoint: a `gtauav train` checkpoint, or None with ``model``.
        es: the EvalSet.
        batch_size: images per batch.
        device: the torch device (default: cuda when available).
        model: an Encoder in memory, instead of a checkpoint.
        precision: autocast of the backbone.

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
    model.to(dev)
    ds = Dataset(es.dataset)
    drone = [ds.image(n) for n in es.query_images]
    tiles = [ds.tile_image(p) for p in es.tile_paths]
    with tqdm(total=len(drone) + len(tiles), desc="embedding", unit="img", disable=not progress_enabled(), leave=False) as bar:
        qe = embed_images(model, drone, "drone", batch_size, dev, bar.update, precision)
        ge = embed_images(model, tiles, "satellite", batch_size, dev, bar.update, precision)
    return qe.astype(np.float32), ge.astype(np.float32), info
