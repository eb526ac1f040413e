"""learn/emulate.py: bf16 / fp16 convolutions and matrix products computed by fp32's kernels must give what a
reduced-precision kernel that accumulates in fp32 gives: the exact result of the reduced-precision operands,
rounded once. The reference is float64 on the same (rounded) operands."""

import pytest
import torch

from gtauav_build.learn.emulate import reduced_precision_kernels

DTYPES = [torch.bfloat16, torch.float16]


def _rounding_error(ref: torch.Tensor, dtype) -> float:
    """Relative L2 error of rounding ``ref`` once to ``dtype``: the least any kernel of that precision can have."""
    return ((ref.to(dtype).double() - ref).norm() / ref.norm()).item()


def _check(got: torch.Tensor, ref: torch.Tensor, dtype) -> None:
    assert got.dtype == dtype
    err = ((got.double() - ref).norm() / ref.norm()).item()
    assert err <= 1.05 * _rounding_error(ref, dtype)
    assert (got == ref.to(dtype)).float().mean() > 0.99  # the same numbers, but for a last-place tie or two


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("groups", [1, 16])
def test_convolution_forward_and_backward_are_one_rounding_of_the_exact_result(dtype, groups):
    g = torch.Generator().manual_seed(groups)
    x = torch.randn(4, 16, 10, 10, generator=g)
    w = torch.randn(32, 16 // groups, 3, 3, generator=g) / (9 * 16 / groups) ** 0.5
    up = torch.randn(4, 32, 10, 10, generator=g)
    xx, ww = x.clone().requires_grad_(), w.clone().requires_grad_()
    with torch.autocast("cpu", dtype=dtype), reduced_precision_kernels():  # as training runs it
        y = torch.nn.functional.conv2d(xx, ww, padding=1, groups=groups)
        y.backward(up.to(dtype))
    xr, wr = x.to(dtype).double().requires_grad_(), w.to(dtype).double().requires_grad_()
    yr = torch.nn.functional.conv2d(xr, wr, padding=1, groups=groups)
    yr.backward(up.to(dtype).double())
    _check(y, yr.detach(), dtype)
    # autocast's cast back to the fp32 leaves is exact: their gradients are the reduced-precision ones
    _check(xx.grad.to(dtype), xr.grad, dtype)
    _check(ww.grad.to(dtype), wr.grad, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_linear_and_batched_products_are_one_rounding_of_the_exact_result(dtype):
    g = torch.Generator().manual_seed(7)
    a, w, b = torch.randn(64, 96, generator=g), torch.randn(48, 96, generator=g) / 10, torch.randn(48, generator=g)
    p, q = torch.randn(3, 20, 30, generator=g), torch.randn(3, 30, 10, generator=g)
    with torch.autocast("cpu", dtype=dtype), reduced_precision_kernels():
        y, z = torch.nn.functional.linear(a, w, b), torch.bmm(p, q)
    low = [t.to(dtype).double() for t in (a, w, b, p, q)]
    _check(y, low[0] @ low[1].T + low[2], dtype)
    _check(z, low[3] @ low[4], dtype)


def test_other_operations_and_fp32_run_as_without_it():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 8, 6, 6, generator=g)
    w = torch.randn(8, 8, 3, 3, generator=g)
    with reduced_precision_kernels():
        conv32 = torch.nn.functional.conv2d(x, w)
        relu16 = torch.relu(x.to(torch.bfloat16))
        mixed = torch.nn.functional.conv2d(x.to(torch.bfloat16), w.to(torch.bfloat16)) + x[:, :, :4, :4]
    assert torch.equal(conv32, torch.nn.functional.conv2d(x, w))
    assert relu16.dtype == torch.bfloat16 and torch.equal(relu16, torch.relu(x.to(torch.bfloat16)))
    assert mixed.dtype == torch.float32  # type promotion is autocast's and torch's, untouched
