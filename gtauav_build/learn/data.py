"""Pair images for training and image batches for embedding.

Images are decoded with OpenCV, resized to the model's square input and kept
in a bounded in-memory cache (uint8), so epochs after the first cost only the
augmentation. Augmentations keep a pair consistent and are seeded per
(seed, epoch, pair): the same run resumes with the same samples.
- both views flipped left-right together;
- the tile turned by a random multiple of 90 degrees (drone yaw is arbitrary);
- colour jitter (brightness, contrast) on the drone view.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..tables.images import read_image
from .step import autocast, resolve_precision

CACHE_BYTES = 1 << 30


class ImageCache:
    """Decoded images resized to the model's input, kept up to ``budget`` bytes."""
    def __init__(self, size: int, budget: int = CACHE_BYTES):
        self.size = size
        self.budget = budget
        self.store: dict[str, np.ndarray] = {}
        self.used = 0

    def get(self, path: Path) -> np.ndarray:
        """The image at ``path`` as RGB uint8 at the cache's size; an unreadable file is an InputError."""
        key = str(path)
        img = self.store.get(key)
        if img is None:
            raw = read_image(path, min_side=REDUCE_KEEP * self.size)  # sizes checked before decoding
            img = cv2.resize(raw, (self.size, self.size), interpolation=cv2.INTER_AREA)[..., ::-1].copy()
            if self.used + img.nbytes <= self.budget:
                self.store[key] = img
                self.used += img.nbytes
        return img


REDUCE_KEEP = 4  # a reduced JPEG decode keeps at least this many pixels per model pixel, as the area filter wants


def to_tensor(batch: list[np.ndarray], mean, std) -> torch.Tensor:
    """Images as one normalised float batch.

    Args:
        batch: uint8 RGB images (H, W, 3), all one size.
        mean, std: per-channel normalisation of the model (0-1 scale).

    Returns:
        float32 tensor (N, 3, H, W).
    """
    x = torch.from_numpy(np.stack(batch)).permute(0, 3, 1, 2).float().div_(255.0)
    m = torch.tensor(mean).view(1, 3, 1, 1)
    s = torch.tensor(std).view(1, 3, 1, 1)
    return (x - m) / s


class PairBatches:
    """Build (drone, tile, iou) tensors for a list of pair indices."""

    def __init__(self, drone_paths, tile_paths, iou, config: dict, augment: bool, seed: int):
        self.drone_paths = list(drone_paths)
        self.tile_paths = list(tile_paths)
        self.iou = np.asarray(iou, np.float32)
        self.cfg = config
        self.augment = augment
        self.seed = seed
        self.cache = ImageCache(config["img_size"])

    def __call__(self, idx: list[int], epoch: int):
        """(drone, tile, iou) tensors of the pairs ``idx``, augmented as epoch ``epoch`` draws them."""
        drones, tiles = [], []
        for i in idx:
            d = self.cache.get(self.drone_paths[i])
            t = self.cache.get(self.tile_paths[i])
            if self.augment:
                rng = np.random.default_rng([self.seed, epoch, i])
                if rng.random() < 0.5:
                    d, t = d[:, ::-1], t[:, ::-1]
                t = np.rot90(t, int(rng.integers(4)))
                d = np.clip(d.astype(np.float32) * rng.uniform(0.8, 1.2) + rng.uniform(-20, 20), 0, 255).astype(np.uint8)
            drones.append(np.ascontiguousarray(d))
            tiles.append(np.ascontiguousarray(t))
        mean, std = self.cfg["mean"], self.cfg["std"]
        return to_tensor(drones, mean, std), to_tensor(tiles, mean, std), torch.from_numpy(self.iou[idx])


class PairDataset(torch.utils.data.Dataset):
    """Training pairs for torch's DataLoader. A key is (epoch, pair index): the epoch rides with each
    index because persistent workers never see the main process's epoch, and the augmentation is
    seeded by it. ``__getitems__`` builds a whole batch at once (the DataLoader calls it with the
    batch sampler's list), so each worker keeps one :class:`PairBatches` and its image cache."""

    def __init__(self, batches: PairBatches):
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches.iou)

    def __getitems__(self, keys: list[tuple[int, int]]):
        return self.batches([i for _, i in keys], keys[0][0] if keys else 0)


class EpochBatches:
    """A batch sampler over ``batches_of(epoch)`` (the mutually exclusive sampler's batches, or random
    ones) that keys each index with its epoch and keeps this process's share of every batch
    (``local(batch)``: all of it in a single process, the rank's slice under DDP)."""

    def __init__(self, batches_of, local=None):
        self.batches_of = batches_of
        self.local = local or (lambda b: b)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose batches the next iteration yields."""
        self.epoch = epoch

    def __iter__(self):
        e = self.epoch
        for batch in self.batches_of(e):
            yield [(e, i) for i in self.local(batch)]

    def __len__(self) -> int:
        return len(self.batches_of(self.epoch))


def pair_loader(batches: PairBatches, sampler: EpochBatches, workers: int, pin: bool = False):
    """A DataLoader of (drone, tile, iou) batches in the sampler's order.

    Args:
        batches: what builds a batch from pair indices (PairBatches).
        sampler: the epoch's batches of pair indices (EpochBatches).
        workers: 0 builds batches in this process (one image cache for the run); more decode and augment in
            persistent worker processes, each with its own cache, while this one trains (they start once per
            run, a few seconds each).
        pin: pin host memory (for a GPU).

    Returns:
        The DataLoader.
    """
    return torch.utils.data.DataLoader(
        PairDataset(batches), batch_sampler=sampler, num_workers=workers, collate_fn=_as_built,
        persistent_workers=workers > 0, pin_memory=pin, worker_init_fn=_quiet_worker if workers else None,
        # spawned, not forked: a fork after OpenMP/OpenCV threads have started can hang the child
        multiprocessing_context="spawn" if workers else None,
        # its own generator: each epoch's iterator draws a base seed, which must not come from (and
        # shift) the global torch stream that dropout draws from
        generator=torch.Generator().manual_seed(0),
    )


def _as_built(batch):
    return batch  # __getitems__ already stacked the tensors


def _quiet_worker(_):
    # one thread per worker: the workers share the cores with the training process
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def pick_device(device: str | None) -> torch.device:
    """The torch device: the one asked for, else CUDA when available, else the CPU."""
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def embed_images(model, paths, view: str, batch_size: int, device, progress=None, precision: str = "auto") -> np.ndarray:
    """L2-normalised embeddings of image files, in batches.

    Args:
        model: the Encoder.
        paths: image files.
        view: "drone" or "satellite" (which branch embeds them).
        batch_size: images per batch.
        device: the torch device.
        progress: called with the number of images done per batch.
        precision: autocast of the backbone (auto: bf16 on GPUs that have it, fp32 on the CPU: learn/step.py
            resolve_precision); the normalisation runs in fp32.

    Returns:
        float32 (N, D).
    """
    precision = resolve_precision(precision, device)
    cache = ImageCache(model.config["img_size"], budget=0)
    out = []
    model.eval()
    with torch.no_grad():
        for s in range(0, len(paths), batch_size):
            imgs = [cache.get(p) for p in paths[s : s + batch_size]]
            x = to_tensor(imgs, model.config["mean"], model.config["std"]).to(device)
            with autocast(precision, device):
                out.append(model.encode(x, view).float().cpu().numpy())
            if progress is not None:
                progress(len(imgs))
    return np.concatenate(out) if out else np.zeros((0, model.config.get("embedding_dim", 1)), np.float32)
