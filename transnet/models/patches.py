"""3x3 input patches for f_R and f_Z, each distinct patch computed once.

f_R and f_Z are per-cell functions of the zero-padded 3x3 patch of their input ([image, goal] and
image): convolutions followed by 1x1 layers. On our maps the patches repeat a lot (a batch of 100
random 10x10 grids with one goal each has ~1,100 distinct [image, goal] patches among its 10,000
cells), so the networks are run on the distinct patches only and the result is gathered back to
every cell. This is exact: identical inputs give identical outputs, and autograd sums the gradients
of the cells that share a patch.

Patches are told apart by an integer key (the patch's digits in base max+1), which needs small
non-negative integer inputs (map values 0..M, one-hot goals); anything else, or a key beyond int64,
falls back to one row per cell.
"""

from __future__ import annotations

import torch

from transnet.models.backend import cpu_kernels, use_fused
from transnet.models.transition import neighbourhoods


def patch_columns(x: torch.Tensor) -> torch.Tensor:
    """im2col: x (B, C, H, W) -> (B*H*W, C*9), row b*H*W + p, column channel*9 + tap (tap n = (n//3, n%3))."""
    batch, channels, height, width = x.shape
    return neighbourhoods(x).permute(0, 3, 1, 2).reshape(batch * height * width, channels * 9)


def distinct_patches(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x (B, C, H, W) -> (patches (U, C*9) laid out as ``patch_columns`` rows, inverse (B, H*W) long) with
    patch_columns(x) == patches[inverse.view(-1)]. U is the number of distinct patches, or B*H*W when the
    input is not made of small non-negative integers."""
    batch, channels, height, width = x.shape
    columns = channels * 9
    if x.numel() and use_fused(x):  # the same search as below, as one pass of a hash table (``cpu_kernels``)
        ok, patches, inverse = cpu_kernels().distinct_patch_rows(x.detach().contiguous().numpy())
        if ok:
            return torch.from_numpy(patches), torch.from_numpy(inverse)
    elif x.numel():
        lo, hi = float(x.min()), float(x.max())
        base = int(hi) + 1
        if lo >= 0 and base ** columns < 2 ** 62 and bool(torch.all(x == x.round())):
            # key = sum_j column_j * base^j (integers: exact), summed over the 9 shifted copies of each channel
            padded = torch.nn.functional.pad(x, (1, 1, 1, 1)).long()  # zero padding, as the convolutions
            key = torch.zeros(batch, height, width, dtype=torch.long, device=x.device)
            for c in range(channels):
                for n in range(9):
                    u, v = divmod(n, 3)
                    key += padded[:, c, u:u + height, v:v + width] * base ** (c * 9 + n)
            uniq, inverse = torch.unique(key.view(batch, -1), return_inverse=True)
            digits = torch.div(uniq.view(-1, 1), base ** torch.arange(columns, device=x.device), rounding_mode="floor")
            return (digits % base).to(x.dtype), inverse
    cols = patch_columns(x)
    return cols, torch.arange(cols.shape[0], device=x.device).view(batch, height * width)


def distinct_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x (N, F) -> (rows (K, F), inverse (N,) long) with rows[inverse] == x, the K distinct rows of x.

    For the observations of a training block (N = B*T rows of F = 4 bits: at most 16 distinct), so that f_O runs
    once per distinct observation. On CPU, rows of 0/1 values (F <= 16) take one pass of
    ``cpu_kernels.distinct_bit_rows`` (~10x faster than ``torch.unique`` at N = 400) and come in ascending order of
    their bits read as an integer (column f = bit f); anything else goes through ``torch.unique(dim=0)`` (its
    order)."""
    num, feats = x.shape
    if num and feats <= 16 and use_fused(x):
        ok, rows, inverse = cpu_kernels().distinct_bit_rows(x.detach().contiguous().numpy())
        if ok:
            return torch.from_numpy(rows), torch.from_numpy(inverse)
    return torch.unique(x, dim=0, return_inverse=True)


class _GatherColumns(torch.autograd.Function):
    """``src.index_select(1, index)`` and its backward (an index_add over columns) as fused CPU loops: the same
    values and, summing in the same order, the same bits. At training size (R = 5 or 17 rows, U ~ 1,000 patches,
    X = 10,000 cells) about half the time of ``index_select`` and its autograd backward on a strided input."""

    @staticmethod
    def forward(ctx, src, index):
        # src (R, U) any strides, index (X,) long -> (R, X)
        src_c = src.detach().contiguous()
        out = src_c.new_empty(src_c.shape[0], index.shape[0])
        cpu_kernels().gather_columns(src_c.numpy(), index.numpy(), out.numpy())
        ctx.save_for_backward(index)
        ctx.columns = src.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad):
        index, = ctx.saved_tensors
        grad_src = grad.new_zeros(grad.shape[0], ctx.columns)
        cpu_kernels().scatter_add_columns(grad.contiguous().numpy(), index.numpy(), grad_src.numpy())
        return grad_src, None


def gather_columns(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """src (R, U), index (X,) long -> src[:, index] (R, X), differentiable in ``src``. Fused on CPU (``backend``);
    ``index_select`` elsewhere."""
    index = index.reshape(-1)
    if use_fused(src):
        return _GatherColumns.apply(src, index.contiguous())
    return src.index_select(1, index)
