"""Random grids for Grid 10x10 D/S (SPEC §1.3) [LCI grid2d.py reset].

1. Obstacle border, then every cell is an obstacle independently with ``p_obstacle``.
2. Connectivity repair: pop the first two components A, B of the list; a candidate wall is an obstacle cell
   midway between a cell of A and a cell of B two apart in a straight line. Free one uniformly and append the
   merged component; if there is none, put A and B back, shuffle and count a failure (stop after > 10).
3. DECISION (SPEC Q15, ``regenerate=True``): a map still disconnected after the repair is thrown away and
   drawn again from the same generator. ``regenerate=False`` keeps it (LCI).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transnet.domains.sampling import components

MAX_REPAIR_FAILURES = 10


@dataclass(frozen=True)
class GridConfig:
    H: int = 10
    W: int = 10
    p_obstacle: float = 0.25
    regenerate: bool = True  # SPEC Q15 DECISION: redraw maps the repair leaves disconnected
    max_redraws: int = 1000


def _shift(mask: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """``out[r, c] = mask[r - dr, c - dc]`` (False outside)."""
    H, W = mask.shape
    out = np.zeros_like(mask)
    out[max(0, dr) : H + min(0, dr), max(0, dc) : W + min(0, dc)] = mask[
        max(0, -dr) : H + min(0, -dr), max(0, -dc) : W + min(0, -dc)
    ]
    return out


def candidate_walls(a: np.ndarray, b: np.ndarray, obstacle: np.ndarray) -> np.ndarray:
    """(H, W) bool: obstacle cells m with a cell of ``a`` on one side and a cell of ``b`` on the opposite side."""
    out = np.zeros_like(a)
    for dr, dc in ((0, 1), (1, 0)):
        # m - d in a and m + d in b, or the reverse
        out |= _shift(a, dr, dc) & _shift(b, -dr, -dc)
        out |= _shift(b, dr, dc) & _shift(a, -dr, -dc)
    return out & obstacle


def repair_connectivity(rng: np.random.Generator, grid: np.ndarray) -> np.ndarray:
    """Join free components by freeing single walls, LCI style (in place on a copy; returns the new grid)."""
    grid = grid.copy()
    labels, n = components(grid)
    parts = [labels == k for k in range(1, n + 1)]  # row-major discovery order
    failures = 0
    while len(parts) > 1:
        a, b = parts.pop(0), parts.pop(0)
        cand = np.flatnonzero(candidate_walls(a, b, grid != 0))
        if len(cand):
            wall = int(cand[rng.integers(len(cand))])
            grid.reshape(-1)[wall] = 0
            merged = a | b
            merged.reshape(-1)[wall] = True
            # the freed wall may also touch a third component: absorb it so the list stays a partition
            touching = _shift(merged, 0, 1) | _shift(merged, 0, -1) | _shift(merged, 1, 0) | _shift(merged, -1, 0)
            keep = []
            for p in parts:
                if (p & touching).any():
                    merged |= p
                else:
                    keep.append(p)
            parts = keep + [merged]
        else:
            parts += [a, b]
            order = rng.permutation(len(parts))
            parts = [parts[i] for i in order]
            failures += 1
            if failures > MAX_REPAIR_FAILURES:
                break
    return grid


def raw_grid(rng: np.random.Generator, H: int, W: int, p_obstacle: float) -> np.ndarray:
    """Border + i.i.d. obstacles, before repair: (H, W) uint8."""
    grid = (rng.random((H, W)) < p_obstacle).astype(np.uint8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 1
    return grid


def random_grid(rng: np.random.Generator, cfg: GridConfig = GridConfig()) -> np.ndarray:
    """A repaired random grid (H, W) uint8; connected unless ``cfg.regenerate`` is False."""
    for _ in range(cfg.max_redraws):
        grid = repair_connectivity(rng, raw_grid(rng, cfg.H, cfg.W, cfg.p_obstacle))
        n = components(grid)[1]
        if n >= 1 and (n == 1 or not cfg.regenerate):
            # at least one free cell pair is needed downstream; maps with < 2 free cells are redrawn
            if (grid == 0).sum() >= 2:
                return grid
    raise RuntimeError(f"no connected {cfg.H}x{cfg.W} grid after {cfg.max_redraws} draws (p_obstacle {cfg.p_obstacle})")
