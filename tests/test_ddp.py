"""Two gloo processes contrast against the global batch: same loss and gradient as one process."""

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gtauav_build.learn.distributed import gather_with_grad, local_slice
from gtauav_build.learn.loss import WeightedInfoNCE


def make_model():
    torch.manual_seed(0)
    return torch.nn.Linear(12, 8).double()


def data():
    g = torch.Generator().manual_seed(1)
    return torch.randn(16, 12, generator=g, dtype=torch.float64), torch.randn(16, 12, generator=g, dtype=torch.float64), \
        torch.rand(16, generator=g, dtype=torch.float64)


def step(model, d, t, iou, gather):
    qe = torch.nn.functional.normalize(model(d), dim=1)
    re = torch.nn.functional.normalize(model(t), dim=1)
    if gather:
        qe, re, iou = gather_with_grad(qe), gather_with_grad(re), gather_with_grad(iou)
    return WeightedInfoNCE(5.0)(qe, re, iou, torch.tensor(4.0, dtype=torch.float64))


def worker(rank, size, port, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=size)
    model = torch.nn.parallel.DistributedDataParallel(make_model())
    d, t, iou = data()
    idx = local_slice(list(range(16)))
    loss = step(model, d[idx], t[idx], iou[idx], gather=True)
    loss.backward()
    if rank == 0:
        torch.save({"loss": loss.detach(), "grad": model.module.weight.grad.clone()}, out)
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_processes_match_one(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "rank0.pt"
    mp.spawn(worker, args=(2, port, str(out)), nprocs=2, join=True)
    got = torch.load(out)
    model = make_model()
    loss = step(model, *data(), gather=False)
    loss.backward()
    assert float(got["loss"]) == pytest.approx(float(loss.detach()), rel=1e-12)
    torch.testing.assert_close(got["grad"], model.weight.grad, rtol=1e-10, atol=1e-12)
