"""Randomised Prim mazes (SPEC §1.4) [LCI dynmaze_v1.py reset], [P §5.1].

Lattice cells sit at (odd, odd); every other position starts as a wall. Open a random lattice cell and list
its in-grid separating walls; then repeatedly pick a random listed wall: if exactly one of the two lattice
cells it separates is in the maze, open the wall and the other cell and list that cell's walls; drop the
picked wall. The result is a perfect maze (a spanning tree of the lattice): 31 free cells on 9x9.
"""

from __future__ import annotations

import numpy as np


def _walls_of(r: int, c: int, H: int, W: int) -> list[tuple[int, int]]:
    """Separating walls of lattice cell (r, c) that lie between two in-grid lattice cells."""
    out = []
    for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        r2, c2 = r + 2 * dr, c + 2 * dc
        if 1 <= r2 <= H - 2 and 1 <= c2 <= W - 2:
            out.append((r + dr, c + dc))
    return out


def prim_maze(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
    """A perfect maze: (H, W) uint8, 1 = wall. H and W should be odd (a 9x9 grid has a 4x4 lattice)."""
    if H < 3 or W < 3:
        raise ValueError(f"maze needs H, W >= 3, got {H}x{W}")
    grid = np.ones((H, W), dtype=np.uint8)
    rows, cols = np.arange(1, H - 1, 2), np.arange(1, W - 1, 2)
    r0, c0 = int(rows[rng.integers(len(rows))]), int(cols[rng.integers(len(cols))])
    grid[r0, c0] = 0
    walls = _walls_of(r0, c0, H, W)
    # The maze is tiny (16 lattice cells on 9x9); this loop runs once per wall, not per state of a hot path.
    while walls:
        wr, wc = walls.pop(int(rng.integers(len(walls))))
        # the two lattice cells the wall separates
        if wr % 2 == 1:  # wall between horizontal neighbours (odd row, even column)
            a, b = (wr, wc - 1), (wr, wc + 1)
        else:  # wall between vertical neighbours (even row, odd column)
            a, b = (wr - 1, wc), (wr + 1, wc)
        in_a, in_b = grid[a] == 0, grid[b] == 0
        if in_a != in_b:
            new = b if in_a else a
            grid[wr, wc] = 0
            grid[new] = 0
            walls.extend(_walls_of(*new, H, W))
    return grid
