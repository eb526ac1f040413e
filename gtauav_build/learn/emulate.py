"""bf16 and fp16 training on a CPU that has neither: the reduced precision's values, fp32's kernels.

On a CPU without native bf16 or fp16 arithmetic (no AVX-512 BF16, AMX or
AVX-512 FP16) torch convolves reduced-precision tensors with its reference
kernel, channel by channel: a training step of the quick demo's recipe runs
about 10x slower than in fp32 (docs/training.md, "Precision"), and a study of
bf16's accuracy over five paired seeds would take hours per precision.

``reduced_precision_kernels()`` is a torch dispatch mode under which a
convolution or matrix product whose tensors are bf16 (or fp16) is computed by
fp32's kernels on those same values, and its results rounded back to bf16
(fp16): what a GPU's tensor cores and oneDNN's bf16 kernels compute (reduced-
precision operands, fp32 accumulation, one rounding of the result), forward and
backward. Every other operation runs in the reduced precision as autocast left
it. Such kernels differ among themselves only by the order of their fp32 sums
(tests/test_emulate.py: float64 on the same operands, rounded once, gives the
same numbers for 99% of the elements). torch's reference CPU kernel is not one
of them: its convolution backward rounds along the way. It is a tool for
measuring precision (benchmarks/bench_precision.py --emulate); a real bf16
speed-up needs hardware that has it.
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves, tree_map

REDUCED = (torch.bfloat16, torch.float16)
_aten = torch.ops.aten
KERNELS = frozenset({_aten.convolution.default, _aten.convolution_backward.default, _aten.mm.default,
                     _aten.addmm.default, _aten.bmm.default, _aten.baddbmm.default})


class reduced_precision_kernels(TorchDispatchMode):  # noqa: N801 (used as a context manager, like torch's own)
    """Within it, bf16 / fp16 convolutions and matrix products run fp32's kernels on their reduced-precision values
    (inputs widened exactly, outputs rounded back); see the module's docstring."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func not in KERNELS:
            return func(*args, **kwargs)
        low = {t.dtype for t in tree_leaves(args) if isinstance(t, torch.Tensor) and t.dtype in REDUCED}
        if len(low) != 1:
            return func(*args, **kwargs)
        dtype = low.pop()
        wide = tree_map(lambda t: t.float() if isinstance(t, torch.Tensor) and t.dtype == dtype else t, args)
        out = func(*wide, **kwargs)
        return tree_map(lambda t: t.to(dtype) if isinstance(t, torch.Tensor) and t.dtype == torch.float32 else t, out)

