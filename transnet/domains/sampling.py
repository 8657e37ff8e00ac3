"""Reachability, initial beliefs and start/goal draws shared by every map generator (SPEC §1.1, §1.2, §1.6).

Maps are ``(H, W)`` uint8 with 0 = free, anything else = obstacle; cells are linear indices ``r * W + c``.
All randomness comes from the ``np.random.Generator`` passed in, so a draw is fixed by the caller's seed keys.

A *task* is ``(start, goal, b0)``: linear start and goal cells and the initial belief ``b0`` (float64, (H, W)).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from transnet.errors import TransnetError

_FOUR_CONNECTED = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


class Task(NamedTuple):
    start: int
    goal: int
    b0: np.ndarray  # (H, W) float64, sums to 1


def free_mask(grid: np.ndarray) -> np.ndarray:
    return np.asarray(grid) == 0


def components(grid: np.ndarray) -> tuple[np.ndarray, int]:
    """4-connected free components: labels (H, W) int32 (0 = obstacle, 1.. in row-major discovery order), count."""
    labels, n = ndimage.label(free_mask(grid), structure=_FOUR_CONNECTED)
    return labels.astype(np.int32), int(n)


def is_connected(grid: np.ndarray) -> bool:
    """True when all free cells are mutually reachable (and there is at least one)."""
    return components(grid)[1] == 1


def reachable_from(grid: np.ndarray, cell: int) -> np.ndarray:
    """(H, W) bool: free cells reachable from linear ``cell`` (False everywhere if ``cell`` is an obstacle)."""
    labels, _ = components(grid)
    lab = labels.reshape(-1)[cell]
    return (labels == lab) & (lab > 0)


def bfs_distance(grid: np.ndarray, cell: int) -> np.ndarray:
    """(H, W) int32 shortest 4-connected path length from ``cell`` over free cells; -1 where unreachable.

    Frontier expansion on the whole array per BFS layer (no per-cell Python loop).
    """
    free = free_mask(grid)
    H, W = free.shape
    dist = np.full((H, W), -1, dtype=np.int32)
    r, c = divmod(int(cell), W)
    if not free[r, c]:
        return dist
    frontier = np.zeros((H, W), dtype=bool)
    frontier[r, c] = True
    d = 0
    while frontier.any():
        dist[frontier] = d
        grown = frontier.copy()
        grown[1:, :] |= frontier[:-1, :]
        grown[:-1, :] |= frontier[1:, :]
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        frontier = grown & free & (dist < 0)
        d += 1
    return dist


def b0_sizes(num_other_free: int) -> np.ndarray:
    """Candidate sizes ``floor(n / 2^k)`` for k = 0, 1, ... while >= 1 (SPEC §1.1)."""
    sizes = []
    m = int(num_other_free)
    while m >= 1:
        sizes.append(m)
        m //= 2  # floor(n / 2^(k+1)) == floor(floor(n / 2^k) / 2)
    return np.array(sizes, dtype=np.int64)


def sample_b0(rng: np.random.Generator, grid: np.ndarray, start: int) -> np.ndarray:
    """Initial belief [LCI get_random_b0]: uniform over the start and m other free cells.

    m is drawn uniformly from ``b0_sizes(|F|)`` with F = free cells other than the start; the m cells are
    distinct and drawn uniformly from F. A map whose only free cell is the start gives a point mass.
    """
    free = free_mask(grid).reshape(-1)
    H, W = np.shape(grid)
    others = np.flatnonzero(free)
    others = others[others != start]
    b0 = np.zeros(H * W, dtype=np.float64)
    sizes = b0_sizes(len(others))
    m = int(sizes[rng.integers(len(sizes))]) if len(sizes) else 0
    chosen = rng.choice(others, size=m, replace=False) if m else np.zeros(0, dtype=np.int64)
    b0[chosen] = 1.0 / (m + 1)
    b0[start] = 1.0 / (m + 1)
    return b0.reshape(H, W)


def sample_pair(
    rng: np.random.Generator,
    grid: np.ndarray,
    min_manhattan: int = 1,
    labels: np.ndarray | None = None,
    max_tries: int = 100_000,
) -> tuple[int, int]:
    """Start and goal uniform over ordered pairs of free cells that are connected and ``min_manhattan`` apart.

    Rejection sampling of independent uniform free cells [LCI grid2d.py, imagegrid.py], with the
    reachability check of SPEC §1.6 (connected-component labels, computed once if not given).
    """
    free = np.flatnonzero(free_mask(grid).reshape(-1))
    W = np.shape(grid)[1]
    if len(free) < 2:
        raise TransnetError(f"map has {len(free)} free cell(s); need at least 2 for a start and a goal")
    if labels is None:
        labels, _ = components(grid)
    lab = labels.reshape(-1)
    for _ in range(max_tries):
        s, g = (int(x) for x in free[rng.integers(len(free), size=2)])
        if lab[s] != lab[g]:
            continue
        if abs(s // W - g // W) + abs(s % W - g % W) >= max(1, min_manhattan):
            return s, g
    raise TransnetError(f"no reachable start/goal pair at Manhattan distance >= {min_manhattan} found in this map")


def lattice_cells(H: int, W: int) -> np.ndarray:
    """Linear indices of the maze lattice cells (odd row, odd column, inside the border), row-major."""
    rr, cc = np.meshgrid(np.arange(1, H - 1, 2), np.arange(1, W - 1, 2), indexing="ij")
    return (rr * W + cc).reshape(-1)


def sample_grid_task(rng: np.random.Generator, grid: np.ndarray, labels: np.ndarray | None = None) -> Task:
    """Random grids (SPEC §1.2): uniform free start and goal, reachable, start != goal; b0 by §1.1."""
    s, g = sample_pair(rng, grid, 1, labels)
    return Task(s, g, sample_b0(rng, grid, s))


def sample_maze_task(rng: np.random.Generator, grid: np.ndarray) -> Task:
    """Prim mazes (SPEC §1.2 DECISION): two distinct lattice-cell centres, uniformly; b0 by §1.1."""
    cells = lattice_cells(*np.shape(grid))
    s, g = (int(x) for x in rng.choice(cells, size=2, replace=False))
    return Task(s, g, sample_b0(rng, grid, s))


def sample_map_task(
    rng: np.random.Generator, grid: np.ndarray, labels: np.ndarray | None = None, min_manhattan: int = 5
) -> Task:
    """Realistic maps (SPEC §1.6): uniform free cells, Manhattan >= 5, BFS-reachable; b0 by §1.1."""
    s, g = sample_pair(rng, grid, min_manhattan, labels)
    return Task(s, g, sample_b0(rng, grid, s))
