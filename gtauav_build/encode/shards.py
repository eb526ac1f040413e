"""Embedding on an executor (--dask): images cut into shards on batch boundaries, one task each.

Each shard is a whole number of the batches the single process would embed,
so every batch, and with it every float, is the one a single process computes
(measured: torch's CPU kernels give the same bytes at 1 and 2 threads and at
batch 16 and 32). A worker loads the model once from a checkpoint file (the
coordinator writes one for a model it holds only in memory), writes its
shard's .npy through a temporary name, and the coordinator concatenates the
shards in order. A shard's name carries a digest of the model's weights, the
images, the batch size, the precision and the device, so a rerun skips the
shards already written, and never takes a shard of another model.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cluster.cache import shared
from ..tables.atomic import atomic_path

SHARD_BATCHES = 8  # batches per shard: a few seconds of a CPU worker, a fraction of a second of a GPU
WORK_DIR = ".embedding"  # in the output folder; removed once the embeddings are merged


@dataclass(frozen=True)
class ModelSpec:
    """A checkpoint file a worker loads the model from, once per process (its size and mtime tell a rewrite)."""

    path: str
    stamp: tuple

    @classmethod
    def of(cls, path: Path) -> "ModelSpec":
        """The spec of a checkpoint file (an absolute path: a worker's working directory may differ)."""
        st = Path(path).stat()
        return cls(str(Path(path).resolve()), (st.st_size, st.st_mtime_ns))

    def load(self):
        """The model, in eval mode."""
        from ..learn.model import load_checkpoint

        return shared(("model", self), lambda: load_checkpoint(Path(self.path))[0].eval())


@dataclass(frozen=True)
class EmbedShard:
    """Images [start, start + len(paths)) of one view, embedded into ``out``."""

    model: ModelSpec
    view: str
    paths: tuple[str, ...]
    start: int
    batch_size: int
    device: str | None
    precision: str
    out: str

    def label(self) -> str:
        """How an error names it."""
        return f"embedding {self.view} images {self.start}-{self.start + len(self.paths) - 1}"


def embed_shard(task: EmbedShard) -> int:
    """Embed one shard on a worker and write its .npy (renamed into place); returns its image count.

    Args:
        task: the EmbedShard.

    Returns:
        How many images it embedded.
    """
    from ..learn.data import embed_images, pick_device

    dev = pick_device(task.device)
    model = task.model.load().to(dev)
    emb = embed_images(model, [Path(p) for p in task.paths], task.view, task.batch_size, dev, precision=task.precision)
    with atomic_path(Path(task.out)) as tmp, open(tmp, "wb") as fh:
        np.save(fh, emb.astype(np.float32))
    return len(task.paths)


def state_digest(model) -> str:
    """SHA-256 of every tensor of the model's state dict, with its name."""
    h = hashlib.sha256()
    for key, value in model.state_dict().items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def embed_on(executor, model, checkpoint: Path | None, paths: list[Path], view: str, batch_size: int,
             device: str | None, precision: str, work: Path, progress=None) -> np.ndarray:
    """Embed ``paths`` in shards on ``executor``; the same float32 array as learn/data.py's embed_images.

    Args:
        executor: a cluster/executor.py Executor.
        model: the Encoder (for its weights' digest; written to ``work`` when there is no ``checkpoint``).
        checkpoint: the checkpoint workers load, or None.
        paths: the images, in order.
        view: "drone" or "satellite".
        batch_size: images per batch.
        device: the workers' torch device (default: cuda where they have it).
        precision: autocast of the backbone.
        work: the folder of shards (kept for a rerun until the caller removes it).
        progress: called with the number of images done.

    Returns:
        float32 (len(paths), D).
    """
    work.mkdir(parents=True, exist_ok=True)
    digest = state_digest(model)
    if checkpoint is None:  # a model only in memory: workers load it from a file of its weights
        checkpoint = work / f"model-{digest[:16]}.pt"
        if not checkpoint.exists():
            from ..learn.model import save_checkpoint

            save_checkpoint(checkpoint, model, {})
    spec = ModelSpec.of(checkpoint)
    step = SHARD_BATCHES * batch_size
    shards = []
    for start in range(0, len(paths), step):
        part = tuple(str(p) for p in paths[start:start + step])
        key = hashlib.blake2b(json.dumps([digest, view, batch_size, precision, device, part]).encode(),
                              digest_size=8).hexdigest()
        shards.append(EmbedShard(spec, view, part, start, batch_size, device, precision,
                                 str(work / f"{view}-{start:09d}-{key}.npy")))
    todo = [s for s in shards if not Path(s.out).exists()]
    if progress is not None:
        progress(sum(len(s.paths) for s in shards) - sum(len(s.paths) for s in todo))
    for _, n in executor.imap(embed_shard, todo, label=EmbedShard.label):
        if progress is not None:
            progress(n)
    if not shards:
        return np.zeros((0, model.config.get("embedding_dim", 1)), np.float32)
    return np.concatenate([np.load(s.out, allow_pickle=False) for s in shards])


def remove_work(work: Path) -> None:
    """Delete the shards once the embeddings they made are used."""
    shutil.rmtree(work, ignore_errors=True)
