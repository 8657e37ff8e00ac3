"""Grids from a given occupancy array (realistic maps, SPEC §1.6) [LCI imagegrid.py].

The map-ingestion stage writes ``grid.npz`` (key ``grid``, uint8 (H, W), 1 = obstacle). Here it is validated
and turned into the ground-truth map; start and goal are uniform free cells at Manhattan distance >= 5 that
are BFS-reachable from each other (DECISION SPEC §1.6: LCI assumed every pair connected).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transnet.domains.sampling import Task, components, sample_map_task
from transnet.errors import TransnetError
from transnet.io import load_npz

MIN_MANHATTAN = 5


def as_grid(occupancy, name: str = "<array>", close_border: bool = True) -> np.ndarray:
    """Occupancy array (any numeric/bool, non-zero = obstacle) -> (H, W) uint8 0/1 map.

    ``close_border`` makes the outer ring an obstacle (SPEC conventions: maps always have an obstacle border).
    """
    a = np.asarray(occupancy)
    if a.ndim != 2 or min(a.shape) < 3:
        raise TransnetError(f"{name}: map must be a 2-D array of at least 3x3 cells, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TransnetError(f"{name}: map must be numeric, got dtype {a.dtype}")
    grid = (a != 0).astype(np.uint8)
    if close_border:
        grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 1
    if (grid == 0).sum() < 2:
        raise TransnetError(f"{name}: map has fewer than 2 free cells")
    return grid


def load_grid(path: str | Path) -> np.ndarray:
    """Read a map file written by the ingestion stage (npz, key ``grid``)."""
    arrays = load_npz(path, required=("grid",))
    return as_grid(arrays["grid"], name=f"{path}: key 'grid'")


class MapSampler:
    """Start/goal/b0 draws on one fixed map; the component labels are computed once."""

    def __init__(self, grid: np.ndarray, min_manhattan: int = MIN_MANHATTAN):
        self.grid = grid
        self.labels, _ = components(grid)
        self.min_manhattan = min_manhattan

    def __call__(self, rng: np.random.Generator) -> Task:
        return sample_map_task(rng, self.grid, self.labels, self.min_manhattan)
