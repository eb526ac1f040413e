"""Two gloo processes contrast against the global batch: same loss and gradient as one process."""

import os
import socket
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gtauav_build.learn.distributed import gather_with_grad, local_slice
from gtauav_build.learn.loss import WeightedInfoNCE


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    _exit_without_teardown()


def _exit_without_teardown():
    """End a spawned rank once its work is done, as `gtauav` ends its process (os._exit): in the interpreter's
    teardown a gloo thread still joinable aborted a rank now and then ("terminate called without an active
    exception", SIGABRT: 1 suite run in several), failing a test whose results were already written."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


@pytest.mark.slow
def test_two_gloo_processes_match_one(tmp_path):
    port = free_port()
    out = tmp_path / "rank0.pt"
    mp.spawn(worker, args=(2, port, str(out)), nprocs=2, join=True)
    got = torch.load(out)
    model = make_model()
    loss = step(model, *data(), gather=False)
    loss.backward()
    assert float(got["loss"]) == pytest.approx(float(loss.detach()), rel=1e-12)
    torch.testing.assert_close(got["grad"], model.weight.grad, rtol=1e-10, atol=1e-12)


class PairNet(torch.nn.Module):
    """A two-view encoder (one shared Linear) with a logit scale, as learn/step.py drives an Encoder."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.lin = torch.nn.Linear(12, 8).double()
        self.logit_scale = torch.nn.Parameter(torch.tensor(1.5, dtype=torch.float64))

    def scale(self):
        return self.logit_scale.exp()

    def forward(self, d, t):
        return torch.nn.functional.normalize(self.lin(d), dim=1), torch.nn.functional.normalize(self.lin(t), dim=1)


def cache_worker(rank, size, port, out):
    from gtauav_build.learn.step import cached_backward

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=size)
    model = PairNet()
    net = torch.nn.parallel.DistributedDataParallel(model)
    d, t, iou = data()
    idx = local_slice(list(range(16)))
    loss, n = cached_backward(net, model, d[idx], t[idx], iou[idx], WeightedInfoNCE(5.0), "fp32",
                              torch.device("cpu"), size, None, chunk=3)
    if rank == 0:
        torch.save({"loss": loss, "n": n, "grad": model.lin.weight.grad.clone()}, out)
    del net  # its reducer holds the group: destroyed after the group, gloo's threads aborted the process (SIGABRT)
    dist.barrier()
    dist.destroy_process_group()
    _exit_without_teardown()


@pytest.mark.slow
def test_two_gloo_processes_with_a_gradient_cache_match_one_full_batch(tmp_path):
    """#25 item 6: DDP and the gradient cache together give the one-process, whole-batch loss and gradient.
    (DDP averages gradients over ranks; each rank's loss is the global loss, so the average is that gradient.)"""
    port = free_port()
    out = tmp_path / "rank0.pt"
    mp.spawn(cache_worker, args=(2, port, str(out)), nprocs=2, join=True)
    got = torch.load(out)
    model = PairNet()
    d, t, iou = data()
    qe, re = model(d, t)
    loss = WeightedInfoNCE(5.0)(qe, re, iou, model.scale())
    loss.backward()
    assert got["n"] == 16 and float(got["loss"]) == pytest.approx(float(loss.detach()), rel=1e-12)
    torch.testing.assert_close(got["grad"], model.lin.weight.grad, rtol=1e-6, atol=1e-12)
