"""Occupancy image -> navigation grid (SPEC §1.6): classify pixels, clean, crop, block-reduce, decide, close.

Conventions: the image is (h, w) pixels, y down, x right; the grid is (H, W) cells, cell (r, c) covers the
pixels whose centres fall in ``[x0 + c*sx, x0 + (c+1)*sx) x [y0 + r*sy, y0 + (r+1)*sy)`` of the crop box
``(x0, y0, x1, y1)``, ``sx = (x1 - x0) / W``, ``sy = (y1 - y0) / H``. So cell (r, c) = pixel (x = c, y = r)
when the box is the whole image at one pixel per cell (the Hospital), and every pixel counts for exactly one
cell whatever the scale. Non-integer scales give cells of ``floor`` or ``ceil`` pixels a side.

Pixel classes (``PixelSpec``): *unknown* = the rendering's never-observed colour (or transparent),
*free* = grey >= ``free_min``, *occupied* = any other grey (the renderings draw occupancy darker the more
certain it is). A cell is an obstacle when it holds enough occupied evidence or any unknown evidence
(``CellSpec``), i.e. only well-observed free space stays free. Everything is whole-array numpy: the only
loops are over the few spec entries (colours, fixes).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from transnet.errors import TransnetError
from transnet.maps.spec import CellSpec, CleanupSpec, MapSpec, PixelSpec

_EIGHT = np.ones((3, 3), dtype=bool)  # blobs of evidence: diagonal pixels touch
# ITU-R 601 luma in integers, as Pillow's RGB -> L conversion
_LUMA = np.array([299, 587, 114], dtype=np.int32)


@dataclass
class IngestResult:
    grid: np.ndarray  # uint8 (H, W), 1 = obstacle
    occupied_cells: np.ndarray  # bool (H, W): cell had enough occupied evidence (before fixes/border)
    unknown_cells: np.ndarray  # bool (H, W): cell had too much unknown evidence
    crop_rgb: np.ndarray  # uint8 (h', w', 3): the crop box of the source (outside the image: grey)
    image_size: tuple[int, int]  # (width, height) of the source in pixels


def load_image(path: str | Path) -> np.ndarray:
    """Decode an image file into uint8 RGBA (h, w, 4); one-line ``TransnetError`` if it cannot be read."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()  # decode now: a truncated or corrupt file fails here, not later
            if im.mode not in ("1", "L", "LA", "P", "PA", "RGB", "RGBA"):
                raise TransnetError(f"{path}: image mode {im.mode} not supported; expected an 8-bit grey, "
                                    "palette or RGB(A) image")
            return np.asarray(im.convert("RGBA"), dtype=np.uint8).copy()
    except TransnetError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise TransnetError(f"{path}: not a readable image ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None


def classify(rgba: np.ndarray, pixels: PixelSpec) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 4) uint8 -> (occupied, unknown), two bool (h, w) masks; the rest is free."""
    rgb = rgba[..., :3].astype(np.int32)
    if pixels.channel == "luma":
        grey = (rgb @ _LUMA + 500) // 1000
    else:
        grey = rgb[..., ("red", "green", "blue").index(pixels.channel)]
    unknown = rgba[..., 3] < 128  # transparent = nothing known
    for colour in pixels.unknown_colours:
        unknown |= np.abs(rgb - np.asarray(colour, dtype=np.int32)).max(axis=-1) <= pixels.unknown_tolerance
    occupied = ~unknown & (grey < pixels.free_min)
    return occupied, unknown


def _small_blobs(mask: np.ndarray, min_px: int) -> np.ndarray:
    """Pixels of ``mask`` in 8-connected blobs of fewer than ``min_px`` pixels."""
    if min_px <= 1 or not mask.any():
        return np.zeros_like(mask)
    labels, _ = ndimage.label(mask, structure=_EIGHT)
    sizes = np.bincount(labels.ravel())
    sizes[0] = min_px  # background is never "small"
    return sizes[labels] < min_px


def clean(occupied: np.ndarray, unknown: np.ndarray, cleanup: CleanupSpec) -> tuple[np.ndarray, np.ndarray]:
    """Drop speckle (isolated laser hits, tiny never-observed gaps inside rooms), then add the safety margin."""
    occupied = occupied & ~_small_blobs(occupied, cleanup.min_occupied_blob_px)
    unknown = unknown & ~_small_blobs(unknown, cleanup.min_unknown_blob_px)
    if cleanup.margin_px:
        occupied = ndimage.binary_dilation(occupied, iterations=cleanup.margin_px)
        unknown = ndimage.binary_dilation(unknown, iterations=cleanup.margin_px)
    return occupied, unknown


def cell_edges(lo: float, hi: float, n: int) -> np.ndarray:
    """(n+1,) int: first pixel of each of ``n`` cells spanning ``[lo, hi)`` (a pixel goes where its centre is)."""
    bounds = lo + (hi - lo) * np.arange(n + 1) / n
    # round first so that a centre exactly on a boundary is decided the same way on every platform
    return np.ceil(np.round(bounds - 0.5, 9)).astype(np.int64)


def crop_box(spec: MapSpec, width: int, height: int) -> tuple[float, float, float, float]:
    if spec.crop is None:
        if width < spec.width or height < spec.height:
            raise TransnetError(f"map {spec.name}: image is {width} x {height} px, smaller than the "
                                f"{spec.width} x {spec.height} grid; need at least one pixel per cell")
        return (0.0, 0.0, float(width), float(height))
    return spec.crop


def block_counts(mask: np.ndarray, ey: np.ndarray, ex: np.ndarray, outside: bool) -> np.ndarray:
    """Count ``mask`` pixels per cell. mask (h, w) bool; ey (H+1,), ex (W+1,) from ``cell_edges``
    (may reach outside the image, where every pixel counts as ``outside``). -> int64 (H, W)."""
    h, w = mask.shape
    pad = ((max(0, -ey[0]), max(0, ey[-1] - h)), (max(0, -ex[0]), max(0, ex[-1] - w)))
    m = np.pad(mask, pad, constant_values=outside)
    oy, ox = ey - ey[0], ex - ex[0]
    m = m[ey[0] + pad[0][0]: ey[-1] + pad[0][0], ex[0] + pad[1][0]: ex[-1] + pad[1][0]].astype(np.int64)
    return np.add.reduceat(np.add.reduceat(m, oy[:-1], axis=0), ox[:-1], axis=1)


def decide(n_occupied: np.ndarray, n_unknown: np.ndarray, n_pixels: np.ndarray,
           cells: CellSpec) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell counts (H, W) -> (occupied_cells, unknown_cells) bool (H, W); obstacle = either."""
    occ = n_occupied >= cells.min_occupied_px
    unk = n_unknown > cells.max_unknown_fraction * n_pixels
    return occ, unk


def grid_sha256(grid: np.ndarray) -> str:
    """SHA-256 of the uint8 grid's C-order bytes (the check value of SPEC Appendix C)."""
    return hashlib.sha256(np.ascontiguousarray(grid, dtype=np.uint8).tobytes()).hexdigest()


def grid_stats(grid: np.ndarray) -> dict:
    """Free cells and 4-connected free components (the Agent moves E/S/W/N)."""
    labels, n = ndimage.label(grid == 0)
    sizes = np.bincount(labels.ravel())[1:]
    return {"free_cells": int((grid == 0).sum()), "components": int(n),
            "largest_component": int(sizes.max()) if n else 0,
            "component_sizes": sorted((int(s) for s in sizes), reverse=True)}


def ingest_array(rgba: np.ndarray, spec: MapSpec, where: str = "<image>") -> IngestResult:
    """RGBA uint8 (h, w, 4) -> grid per ``spec``; raises ``TransnetError`` if a ``check`` fails."""
    h, w = rgba.shape[:2]
    x0, y0, x1, y1 = crop_box(spec, w, h)
    ey, ex = cell_edges(y0, y1, spec.height), cell_edges(x0, x1, spec.width)

    occupied, unknown = clean(*classify(rgba, spec.pixels), spec.cleanup)
    n_pixels = np.outer(np.diff(ey), np.diff(ex))
    occ_cells, unk_cells = decide(block_counts(occupied, ey, ex, outside=False),
                                  block_counts(unknown, ey, ex, outside=True), n_pixels, spec.cells)
    grid = (occ_cells | unk_cells).astype(np.uint8)
    for fix in spec.fixes:
        grid[fix.rows[0]:fix.rows[1], fix.cols[0]:fix.cols[1]] = fix.value
    if spec.close_border:
        grid[[0, -1], :] = 1
        grid[:, [0, -1]] = 1

    if spec.check.free_cells is not None and int((grid == 0).sum()) != spec.check.free_cells:
        raise TransnetError(f"{where}: map {spec.name} has {int((grid == 0).sum())} free cells; "
                            f"the spec's check expects {spec.check.free_cells}")
    if spec.check.grid_sha256 is not None and grid_sha256(grid) != spec.check.grid_sha256:
        raise TransnetError(f"{where}: map {spec.name} grid sha256 is {grid_sha256(grid)}; "
                            f"the spec's check expects {spec.check.grid_sha256}")

    rgb_pad = ((max(0, -ey[0]), max(0, ey[-1] - h)), (max(0, -ex[0]), max(0, ex[-1] - w)), (0, 0))
    rgb = np.pad(rgba[..., :3], rgb_pad, constant_values=128)
    crop_rgb = rgb[ey[0] + rgb_pad[0][0]: ey[-1] + rgb_pad[0][0], ex[0] + rgb_pad[1][0]: ex[-1] + rgb_pad[1][0]]
    return IngestResult(grid=grid, occupied_cells=occ_cells, unknown_cells=unk_cells,
                        crop_rgb=np.ascontiguousarray(crop_rgb), image_size=(w, h))


def ingest_file(path: str | Path, spec: MapSpec) -> IngestResult:
    return ingest_array(load_image(path), spec, str(path))
