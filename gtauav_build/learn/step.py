"""One optimisation step's forward and backward: plain, or with a gradient cache.

Precision: the backbones run under autocast (bf16 or fp16) when asked; the
embeddings are cast to fp32 before the loss, so the similarities, the softmax
and the loss are always computed in fp32. fp16 scales the loss (GradScaler)
against underflow; bf16 needs no scaling.

Gradient cache (Gao et al. 2021, "Scaling Deep Contrastive Learning Batch Size
under Memory Limited Setup"): the batch is embedded in chunks without a graph,
the loss and its gradient with respect to every embedding are computed on the
whole batch, then each chunk is embedded again with a graph and
back-propagated with its cached embedding gradient. Memory is that of one chunk;
the gradient is the whole batch's. Each chunk's random state is saved before its
first pass and restored before its second, so dropout and stochastic depth draw
the same masks in both passes. BatchNorm in train mode normalises a chunk with
the chunk's statistics, not the batch's (exact for LayerNorm models such as ViT
and ConvNeXt, and for frozen BatchNorm); its running statistics are updated
once per chunk, in the second pass only. Under DDP the second pass runs on the
wrapped module and the gradients are averaged over the processes once, in one
all-reduce, at the end (DDP's own reducer gave wrong gradients when its
forward ran once per chunk; tests/test_ddp.py checks the result).
"""

from __future__ import annotations

import contextlib

import torch

from . import distributed as D

PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def resolve_precision(precision: str, device: torch.device) -> str:
    """'auto' as bf16 on a GPU that has it (fp16 on an older one) and fp32 on the CPU; others as given.

    Why for every backbone, BatchNorm ones included (docs/training.md, "Precision"): over five paired seeds of
    the quick demo's EfficientNet-Lite0 (emulated: learn/emulate.py), training in bf16 held fp32's R@1 on
    892 held-out queries (+0.00 +- 0.72 points; fp16 -0.43 +- 0.42), and so did embedding in bf16 for
    retrieval (-0.40 +- 0.40; fp16 +0.11 +- 0.04).
    """
    if precision != "auto":
        return precision
    if device.type != "cuda":
        return "fp32"
    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def autocast(precision: str, device: torch.device):
    """The autocast context of a resolved precision (a no-op for fp32)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16 if precision == "bf16" else torch.float16)


def make_scaler(precision: str, device: torch.device):
    """A GradScaler for fp16 (None otherwise: bf16 and fp32 need no loss scaling)."""
    if precision != "fp16":
        return None
    return torch.amp.GradScaler(device.type)


def optimizer_step(model: torch.nn.Module, optim, scaler, clip: float) -> None:
    """Clip the (unscaled) gradients and step.

    Args:
        model: the module whose gradients are clipped.
        optim: the optimizer.
        scaler: fp16's GradScaler, or None; with it a step may be skipped.
        clip: the gradient norm limit (0: no clipping).
    """
    if scaler is not None:
        scaler.unscale_(optim)  # clip the true gradients
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    if scaler is not None:
        scaler.step(optim)
        scaler.update()
    else:
        optim.step()


def _average_gradients(model: torch.nn.Module, size: int) -> None:
    """Average every gradient over the processes in one collective, as DDP would (each process's gradient
    holds its own pairs' share of the global loss, counted once per process by the gather's backward)."""
    import torch.distributed as dist

    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= size
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def _bn_buffers(model: torch.nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(b, b.detach().clone()) for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
            for b in (m.running_mean, m.running_var, m.num_batches_tracked) if b is not None]


def _rng_state(device: torch.device):
    return torch.random.get_rng_state(), (torch.cuda.get_rng_state(device) if device.type == "cuda" else None)


def _set_rng_state(state, device: torch.device) -> None:
    torch.random.set_rng_state(state[0])
    if state[1] is not None:
        torch.cuda.set_rng_state(state[1], device)


def embed_pair(net, d, t, precision: str, device: torch.device):
    """Both views' embeddings, the backbones under autocast.

    Args:
        net: the model (or its DDP wrapper).
        d, t: drone and tile batches.
        precision: fp32, bf16 or fp16.
        device: the torch device.

    Returns:
        (drone embeddings, tile embeddings) in fp32 or wider.
    """
    with autocast(precision, device):
        qe, re = net(d, t)
    return _at_least_fp32(qe), _at_least_fp32(re)


def _at_least_fp32(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype == torch.float64 else x.float()


def loss_on_batch(qe, re, iou, loss_fn, scale, size: int):
    """The loss on the global batch.

    Args:
        qe, re: this process's drone and tile embeddings.
        iou: this process's pairs' IoU.
        loss_fn: the loss module.
        scale: the logit scale.
        size: processes; above 1, every process's embeddings are gathered (with gradient).

    Returns:
        The scalar loss.
    """
    qe, re = D.gather_with_grad(qe), D.gather_with_grad(re)
    iou = D.gather_with_grad(_at_least_fp32(iou)) if size > 1 else _at_least_fp32(iou)
    return loss_fn(qe, re, iou, scale), len(iou)


def plain_backward(net, model, d, t, iou, loss_fn, precision, device, size, scaler):
    """Forward the whole batch with a graph, backward the loss.

    Args:
        net: the model (or its DDP wrapper); model: the Encoder (its logit scale).
        d, t, iou: the batch.
        loss_fn: the loss module.
        precision: fp32, bf16 or fp16.
        device: the torch device.
        size: processes.
        scaler: fp16's GradScaler, or None.

    Returns:
        (loss, pairs in the global batch).
    """
    qe, re = embed_pair(net, d, t, precision, device)
    loss, n = loss_on_batch(qe, re, iou, loss_fn, model.scale(), size)
    (scaler.scale(loss) if scaler is not None else loss).backward()
    return loss.detach(), n


def cached_backward(net, model, d, t, iou, loss_fn, precision, device, size, scaler, chunk: int):
    """:func:`plain_backward`'s gradient, holding the graph of at most ``chunk`` pairs at a time.

    The embeddings are computed without a graph, the loss's gradient taken with
    respect to them, then each chunk is forwarded again (same RNG, BatchNorm
    buffers restored) and backwarded with its share.

    Args:
        net, model, d, t, iou, loss_fn, precision, device, size, scaler: as :func:`plain_backward`.
        chunk: pairs per chunk; chunks are as equal as can be (16 pairs in chunks of 5 are 4 x 4, so no chunk
            of one trips BatchNorm).

    Returns:
        (loss, pairs in the global batch).
    """
    count = -(-len(d) // chunk)
    edges = [round(i * len(d) / count) for i in range(count + 1)]
    pieces = list(zip(edges[:-1], edges[1:]))
    states, qs, rs = [], [], []
    saved = _bn_buffers(model)  # the first pass must not move BatchNorm's running statistics
    with torch.no_grad():
        for a, b in pieces:
            states.append(_rng_state(device))
            q, r = embed_pair(net, d[a:b], t[a:b], precision, device)
            qs.append(q)
            rs.append(r)
    for buf, before in saved:
        buf.copy_(before)
    qe, re = torch.cat(qs).requires_grad_(True), torch.cat(rs).requires_grad_(True)
    loss, n = loss_on_batch(qe, re, iou, loss_fn, model.scale(), size)
    (scaler.scale(loss) if scaler is not None else loss).backward()  # the embeddings' (and temperature's) gradients
    after = _rng_state(device)
    ddp = isinstance(net, torch.nn.parallel.DistributedDataParallel)
    inner = net.module if ddp else net  # the second pass bypasses DDP's reducer: gradients are averaged below
    for i, (a, b) in enumerate(pieces):
        _set_rng_state(states[i], device)
        q, r = embed_pair(inner, d[a:b], t[a:b], precision, device)
        ((q * qe.grad[a:b]).sum() + (r * re.grad[a:b]).sum()).backward()
    if ddp:
        _average_gradients(model, size)
    _set_rng_state(after, device)
    return loss.detach(), n
