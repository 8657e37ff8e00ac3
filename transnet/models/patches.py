"""3x3 input patches for f_R and f_Z, computed once per distinct patch.

f_R and f_Z are per-cell functions of the zero-padded 3x3 patch of their input ([image, goal] and
image): convolutions followed by 1x1 layers. On our maps the patches repeat a lot (a batch of 100
random 10x10 grids with one goal each has ~1,100 distinct [image, goal] patches among its 10,000
cells), so the networks are run on the distinct patches only and the result is gathered back to
every cell. This is exact: identical inputs give identical outputs, and autograd sums the gradients
of the cells that share a patch.

Patches are told apart by an integer key, which needs small non-negative integer inputs (map values
0..M, one-hot goals); anything else (or too many columns to key exactly) falls back to all cells.
"""

from __future__ import annotations

import torch

from transnet.models.transition import neighbourhoods


def patch_columns(x: torch.Tensor) -> torch.Tensor:
    """im2col: x (B, C, H, W) -> (B*H*W, C*9), row b*H*W + p, column channel*9 + tap (tap n = (n//3, n%3))."""
    batch, channels, height, width = x.shape
    return neighbourhoods(x).permute(0, 3, 1, 2).reshape(batch * height * width, channels * 9)


def distinct_rows(x: torch.Tensor, cols: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(distinct rows of ``cols`` (U, D), inverse (N,) with cols == rows[inverse]), or (cols, None) when the
    input ``x`` whose patches ``cols`` holds is not made of small non-negative integers."""
    if x.numel() == 0:
        return cols, None
    lo, hi = float(x.min()), float(x.max())
    base = int(hi) + 1
    columns = cols.shape[1]
    exact_in = torch.float32 if base ** columns <= 2 ** 24 else torch.float64
    if lo < 0 or base ** columns > 2 ** 53 or not bool(torch.all(x == x.round())):
        return cols, None
    if exact_in == torch.float64 or cols.dtype == torch.float64:
        exact_in = torch.float64
    powers = base ** torch.arange(columns, device=cols.device, dtype=torch.float64)
    key = (cols.to(exact_in) @ powers.to(exact_in)).long()  # every partial sum is an exact integer
    uniq, inverse = torch.unique(key, return_inverse=True)
    # first row of each distinct key (any row would do: they are identical; amin keeps it deterministic)
    first = torch.full((len(uniq),), len(key), dtype=torch.long, device=key.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(key), device=key.device), reduce="amin")
    return cols.index_select(0, first), inverse
