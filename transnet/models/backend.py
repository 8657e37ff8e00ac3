"""Which implementation of the hot loops runs: fused CPU kernels (numba) or tensor ops.

Value iteration, the belief filter and the distinct-patch search each exist twice: as tensor ops
(any device; the reference the fused kernels are tested against) and as fused CPU loops in
``cpu_kernels`` (numba; value iteration is ~4x faster on CPU at our sizes, a training step ~2x). They compute the same function to
rounding, not bitwise. ``auto`` (the default) takes the fused kernels for CPU float32/float64 tensors
and the tensor ops otherwise (CUDA). ``$TRANSNET_KERNELS`` (auto | fused | tensor) overrides the
default, e.g. to time or cross-check the two.
"""

from __future__ import annotations

import os
import warnings

import torch

CHOICES = ("auto", "fused", "tensor")
CPU = torch.device("cpu")  # the fused kernels' device: their numpy inputs (e.g. neighbour indices) are made here
_KERNELS = None  # the imported ``cpu_kernels`` module, False once its import has failed
_PERMUTE = None  # the imported ``cpu_permute`` module, False once its import has failed


def cpu_kernels():
    """The numba module ``cpu_kernels``, or None (warning once) when numba cannot be imported."""
    global _KERNELS
    if _KERNELS is None:
        try:
            from transnet.models import cpu_kernels as module
        except ImportError as exc:  # numba is pinned in environment.txt; without it we are only slower
            warnings.warn(f"numba is not available ({exc}); using tensor ops on CPU (slower)")
            module = False
        _KERNELS = module
    return _KERNELS or None


def cpu_permute():
    """The module ``cpu_permute`` (TransNet's per-lane kernels by permute on AVX-512 CPUs; whether it can run is
    its ``usable``/``filter_usable``), or None where it cannot be imported: the portable kernels run instead."""
    global _PERMUTE
    if _PERMUTE is None:
        try:
            from transnet.models import cpu_permute as module
        except ImportError:  # no numba, or a numba/llvmlite without what it needs
            module = False
        _PERMUTE = module
    return _PERMUTE or None


def use_fused(*tensors: torch.Tensor, choice: str | None = None) -> bool:
    """True when the fused CPU kernels should run on ``tensors`` (floating ones must share one dtype).

    choice: "auto" | "fused" | "tensor", default ``$TRANSNET_KERNELS`` or "auto". "fused" raises when the
    kernels cannot take these tensors instead of silently falling back.
    """
    choice = choice or os.environ.get("TRANSNET_KERNELS", "auto")
    if choice not in CHOICES:
        raise ValueError(f"kernel choice must be one of {', '.join(CHOICES)} (argument or $TRANSNET_KERNELS), "
                         f"got {choice!r}")
    if choice == "tensor":
        return False
    dtypes = {t.dtype for t in tensors if t.is_floating_point()}
    ok = all(t.device.type == "cpu" for t in tensors) and len(dtypes) == 1 and dtypes <= {torch.float32,
                                                                                         torch.float64}
    if choice == "fused" and not (ok and cpu_kernels()):
        raise ValueError("kernel choice 'fused' needs numba and CPU float32/float64 tensors of one dtype")
    return ok and cpu_kernels() is not None
