"""Preview PNG of an ingested grid, for a human to check it against the source.

Two panels at ``scale`` px per cell: the source's crop box (box-filtered to the grid's size) and the grid.
The panels sit side by side, or one above the other when the map is wide. Grid colours:

* white: free, in the largest 4-connected free component (where starts and goals will mostly be);
* orange: free, in a smaller component (a pocket the agent cannot leave);
* black: obstacle with occupied evidence; slate blue: obstacle because never observed (unknown);
* dark grey: obstacle set by the spec (border, fixes) without evidence of its own.

Thin light-blue lines every 10 cells on free cells help to read (row, col) coordinates for ``fixes``.
"""

from __future__ import annotations

import io

import numpy as np
from scipy import ndimage

from transnet.maps.ingest import IngestResult

MAIN, POCKET = (255, 255, 255), (255, 150, 0)
OCCUPIED, UNKNOWN, SET = (20, 20, 20), (110, 120, 160), (70, 70, 70)
TICK = (200, 215, 255)
GAP = 6  # px between the panels


def grid_rgb(result: IngestResult) -> np.ndarray:
    """(H, W, 3) uint8 colour coding of ``result.grid`` (one pixel per cell)."""
    grid = result.grid
    labels, n = ndimage.label(grid == 0)
    rgb = np.empty(grid.shape + (3,), dtype=np.uint8)
    rgb[...] = SET
    rgb[result.unknown_cells & (grid == 1)] = UNKNOWN
    rgb[result.occupied_cells & (grid == 1)] = OCCUPIED
    if n:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        rgb[grid == 0] = POCKET
        rgb[labels == sizes.argmax()] = MAIN
    return rgb


def render_preview(result: IngestResult, scale: int = 5) -> bytes:
    """PNG bytes of the two-panel preview."""
    from PIL import Image

    H, W = result.grid.shape
    cells = np.repeat(np.repeat(grid_rgb(result), scale, axis=0), scale, axis=1)
    free = np.repeat(np.repeat(result.grid == 0, scale, axis=0), scale, axis=1)
    ticks = np.zeros_like(free)
    ticks[::10 * scale, :] = True
    ticks[:, ::10 * scale] = True
    cells[ticks & free] = TICK
    source = np.asarray(Image.fromarray(result.crop_rgb).resize((W * scale, H * scale), Image.BOX))

    wide = W > 1.5 * H
    if wide:
        canvas = np.full((2 * H * scale + GAP, W * scale, 3), 255, dtype=np.uint8)
        canvas[: H * scale], canvas[H * scale + GAP:] = source, cells
    else:
        canvas = np.full((H * scale, 2 * W * scale + GAP, 3), 255, dtype=np.uint8)
        canvas[:, : W * scale], canvas[:, W * scale + GAP:] = source, cells
    buf = io.BytesIO()
    Image.fromarray(canvas).save(buf, format="PNG")
    return buf.getvalue()
