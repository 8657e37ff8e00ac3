"""``python -m transnet map-agreement A.npz B.npz``: how closely two grids of one building agree.

The figure is the **free-cell IoU after the best shift**: ``|F_A ∩ F_B'| / |F_A ∪ F_B'|`` where ``F`` is the
set of free cells (grid == 0) and ``B'`` is B moved by the integer shift ``(dy, dx)``, ``|dy|, |dx| <=
max_shift``, that maximises it (cells moved in from outside are obstacles). Two grids of the same size
cut from the same building by different crops differ by a small offset; the shift search takes that
out, so the IoU measures what is free, not where the crop box started. Grids of different sizes are
compared in a common frame (both padded with obstacles at the bottom and right).

Reported with it (``Agreement``): the free-cell counts, the IoU at zero shift, and at the best shift
the fraction of A's free cells that are free in B (``a_in_b``) and the other way round (``b_in_a``):
a grid with extra free space (e.g. doorways the other closes, rooms the other never observed) has a
low ``b_in_a`` / ``a_in_b`` on that side.

Inputs: grid files of ``ingest-map`` (``.npz`` with ``grid``), or a cell-map image (one pixel per cell,
red < 127 = obstacle, as the authors' maps). ``--json`` prints the figures as one JSON object.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from transnet.errors import TransnetError

DEFAULT_MAX_SHIFT = 3


@dataclass(frozen=True)
class Agreement:
    shape_a: tuple[int, int]
    shape_b: tuple[int, int]
    free_a: int
    free_b: int
    iou_zero_shift: float
    iou: float  # at the best shift
    shift: tuple[int, int]  # (dy, dx) applied to B: B'[r, c] = B[r - dy, c - dx]
    a_in_b: float  # |F_A ∩ F_B'| / |F_A|
    b_in_a: float  # |F_A ∩ F_B'| / |F_B|
    max_shift: int


def shifted(free: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``free`` moved by (dy, dx): out[r, c] = free[r - dy, c - dx], False where that is outside."""
    h, w = free.shape
    out = np.zeros_like(free)
    if abs(dy) >= h or abs(dx) >= w:
        return out
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
        free[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
    return out


def _iou(fa: np.ndarray, fb: np.ndarray) -> tuple[float, int]:
    inter = int(np.count_nonzero(fa & fb))
    union = int(np.count_nonzero(fa | fb))
    return (inter / union if union else 1.0), inter


def agreement(a: np.ndarray, b: np.ndarray, max_shift: int = DEFAULT_MAX_SHIFT) -> Agreement:
    """Free-cell agreement of two grids (uint8, 1 = obstacle). Ties between shifts go to the smallest
    |dy| + |dx|, then the smaller (dy, dx), so the result does not depend on the search order."""
    if a.ndim != 2 or b.ndim != 2:
        raise TransnetError(f"map-agreement: expected two 2-D grids, got shapes {a.shape} and {b.shape}")
    if max_shift < 0:
        raise TransnetError(f"map-agreement: max shift must be >= 0, got {max_shift}")
    H, W = max(a.shape[0], b.shape[0]), max(a.shape[1], b.shape[1])
    fa = np.zeros((H, W), bool)
    fb = np.zeros((H, W), bool)
    fa[: a.shape[0], : a.shape[1]] = a == 0
    fb[: b.shape[0], : b.shape[1]] = b == 0
    iou0, _ = _iou(fa, fb)
    best = None
    shifts = sorted(((dy, dx) for dy in range(-max_shift, max_shift + 1) for dx in range(-max_shift, max_shift + 1)),
                    key=lambda s: (abs(s[0]) + abs(s[1]), s))
    for dy, dx in shifts:
        iou, inter = _iou(fa, shifted(fb, dy, dx))
        if best is None or iou > best[0] + 1e-12:
            best = (iou, inter, (dy, dx))
    iou, inter, shift = best
    na, nb = int(fa.sum()), int(fb.sum())
    return Agreement(shape_a=tuple(a.shape), shape_b=tuple(b.shape), free_a=na, free_b=nb, iou_zero_shift=iou0,
                     iou=iou, shift=shift, a_in_b=inter / na if na else 1.0, b_in_a=inter / nb if nb else 1.0,
                     max_shift=max_shift)


def load_grid(path: str | Path) -> np.ndarray:
    """A grid file of ``ingest-map`` (.npz) or a one-pixel-per-cell image (red < 127 = obstacle)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        from transnet.io import load_npz

        grid = load_npz(path, required=["grid"])["grid"]
        if grid.ndim != 2:
            raise TransnetError(f"{path}: 'grid' has shape {grid.shape}; expected (H, W)")
        return (np.asarray(grid) != 0).astype(np.uint8)
    from transnet.maps.ingest import load_image

    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    return (load_image(path)[..., 0] < 127).astype(np.uint8)


def format_agreement(name_a: str, name_b: str, ag: Agreement) -> str:
    dy, dx = ag.shift
    return (f"{name_a} vs {name_b}: free-cell IoU {ag.iou:.3f} at shift (dy, dx) = ({dy:+d}, {dx:+d}) "
            f"[{ag.iou_zero_shift:.3f} unshifted; |shift| <= {ag.max_shift}]; free cells {ag.free_a} / {ag.free_b}; "
            f"{100 * ag.a_in_b:.1f} % of A's free cells free in B, {100 * ag.b_in_a:.1f} % of B's in A")


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="A", help="grid .npz (ingest-map) or one-pixel-per-cell image")
    parser.add_argument("b", metavar="B", help="the grid to compare with, e.g. the authors' map")
    parser.add_argument("--max-shift", type=int, default=DEFAULT_MAX_SHIFT,
                        help=f"largest |dy|, |dx| in cells tried for B (default {DEFAULT_MAX_SHIFT})")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def run(args: argparse.Namespace) -> int:
    ag = agreement(load_grid(args.a), load_grid(args.b), args.max_shift)
    if args.json:
        print(json.dumps({"a": str(args.a), "b": str(args.b), **asdict(ag)}, sort_keys=True))
    else:
        print(format_agreement(str(args.a), str(args.b), ag))
    return 0
