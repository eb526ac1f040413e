"""torch.distributed helpers: set-up from torchrun's environment, and a gather that keeps gradients.

Every process contrasts against the global batch: embeddings are all-gathered
with torch.distributed.nn (its backward sums the gradients of every copy into
the owner's slice), every process computes the same global loss, and DDP's
gradient averaging then yields exactly the single-process gradient.
"""

from __future__ import annotations

import os

import numpy as np
import torch
import torch.distributed as dist


def world() -> tuple[int, int]:
    """(rank, world size) of this process; (0, 1) without torch.distributed."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_from_env() -> tuple[int, int, torch.device]:
    """Initialise when started by torchrun (WORLD_SIZE > 1): NCCL on GPUs, gloo on CPU."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return 0, 1, torch.device("cuda" if torch.cuda.is_available() else "cpu")
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    rank = dist.get_rank()
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", rank))
        torch.cuda.set_device(local)
        return rank, size, torch.device("cuda", local)
    return rank, size, torch.device("cpu")


def gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    """Concatenate ``x`` of every process in rank order, differentiably."""
    _, size = world()
    if size == 1:
        return x
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(x), dim=0)


def local_slice(batch: list[int]) -> list[int]:
    """This process's contiguous share of a global batch."""
    rank, size = world()
    per = len(batch) // size
    return batch[rank * per : (rank + 1) * per]


def broadcast_array(a, device: torch.device):
    """Rank 0's copy of the integer array ``a`` (every process holds one of the same shape) on every process."""
    t = torch.as_tensor(np.ascontiguousarray(a), dtype=torch.int64, device=device)
    dist.broadcast(t, src=0)
    return t.cpu().numpy().astype(a.dtype)
