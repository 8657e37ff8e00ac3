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
