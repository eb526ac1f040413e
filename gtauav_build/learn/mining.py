"""Hard tiles for mined batches (`train --sampler mined`, Sample4Geo's similarity sampling).

At each epoch's start the model embeds every training drone image and tile (eval mode, no gradient, in the
run's precision); a drone image's hard tiles are the tiles nearest to it in that space that are not related
to it (no training pair, positive or semi-positive, joins them), nearest first. The sampler builds the
epoch's batches from them (learn/sampler.py).

RUN/mined.npz keeps the last table with the epoch it is for and the digest of the weights that mined it, so
a run resumed within that epoch draws the same batches without embedding again; a resume whose weights are
not those (last.pt replaced by another model) is refused rather than mined anew under the same run.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from ..errors import DatasetError
from ..tables.atomic import atomic_path
from ..tables.reports import LAST_PT, MINED
from .data import embed_images

HARD_TILES = 64  # hard tiles kept per drone image (a group takes the first that its batch can hold)
SIM_ROWS = 1024  # drone images whose similarities are sorted at once (memory: rows x tiles floats)


def model_digest(model: torch.nn.Module) -> str:
    """SHA-256 of the model's parameters and buffers (names, dtypes, shapes and bytes, in state-dict order)."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        flat = t.detach().cpu().contiguous().reshape(-1)
        h.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return h.hexdigest()


def hard_tiles(query_emb: np.ndarray, tile_emb: np.ndarray, related: list[list[int]], keep: int) -> np.ndarray:
    """Each drone image's nearest unrelated tiles.

    Args:
        query_emb: (queries, D) L2-normalised drone embeddings.
        tile_emb: (tiles, D) L2-normalised tile embeddings.
        related: per drone image, the tile codes related to it (left out).
        keep: hard tiles per drone image.

    Returns:
        int32 (queries, min(keep, tiles)) tile codes, most similar first (ties by code), -1 past the last
        unrelated tile.
    """
    keep = min(keep, len(tile_emb))
    out = np.full((len(query_emb), keep), -1, np.int32)
    for a in range(0, len(query_emb), SIM_ROWS):
        sim = query_emb[a : a + SIM_ROWS] @ tile_emb.T
        for i, rel in enumerate(related[a : a + SIM_ROWS]):
            sim[i, rel] = -np.inf
        order = np.argsort(-sim, axis=1, kind="stable")[:, :keep]
        good = np.isfinite(np.take_along_axis(sim, order, axis=1))
        out[a : a + SIM_ROWS] = np.where(good, order, -1)
    return out


def mine(model, sampler, drone_paths: list, tile_paths: list, device, precision: str, batch_size: int) -> np.ndarray:
    """The hard tiles of ``sampler``'s drone images under ``model`` (left in eval mode: the caller sets it back).

    Args:
        model: the Encoder.
        sampler: the MutuallyExclusiveBatchSampler (its query and tile codes, and what is related).
        drone_paths, tile_paths: per training pair, its drone image and tile files.
        device: the torch device.
        precision: the autocast precision of the embedding.
        batch_size: images embedded at once.

    Returns:
        int32 (queries, HARD_TILES) as :func:`hard_tiles`.
    """
    q_path = [None] * len(sampler.q_nbrs)
    t_path = [None] * len(sampler.t_nbrs)
    for i, (qc, tc) in enumerate(zip(sampler.q_codes, sampler.t_codes)):
        q_path[qc], t_path[tc] = drone_paths[i], tile_paths[i]
    qe = embed_images(model, q_path, "drone", batch_size, device, precision=precision)
    te = embed_images(model, t_path, "satellite", batch_size, device, precision=precision)
    return hard_tiles(qe, te, sampler.q_nbrs, HARD_TILES)


def saved_table(run: Path, epoch: int, digest: str) -> np.ndarray | None:
    """RUN/mined.npz's table when it is ``epoch``'s; None when there is none for that epoch.

    Args:
        run: the run folder.
        epoch: the epoch about to be trained.
        digest: :func:`model_digest` of the weights it starts from.

    Raises:
        DatasetError: the table is ``epoch``'s but was mined by other weights than ``digest``'s.
    """
    path = Path(run) / MINED
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as f:
        if int(f["epoch"]) != epoch:
            return None
        if str(f["digest"]) != digest:
            raise DatasetError(f"{path}: epoch {epoch + 1}'s batches were mined by other weights than the "
                               f"{LAST_PT} resumed now (was {LAST_PT} replaced?); resume with the run's own {LAST_PT}, "
                               "or start over with --overwrite")
        return np.array(f["hard"])


def save_table(run: Path, epoch: int, digest: str, hard: np.ndarray) -> None:
    """Write RUN/mined.npz atomically.

    Args:
        run: the run folder.
        epoch: the epoch the table is for.
        digest: :func:`model_digest` of the weights that mined it.
        hard: the table (:func:`hard_tiles`).
    """
    with atomic_path(Path(run) / MINED) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, epoch=np.int64(epoch), digest=np.str_(digest), hard=hard.astype(np.int32))
