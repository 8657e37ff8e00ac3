"""Why our LIDAR ingestions and the authors' cell maps agree only to IoU ~0.5 (prints figures; no assertions).

    python benchmarks/map_registration.py [--radish-dir ../shared/radish]

For Intel Lab and Building 079 (docs/maps.md, "Agreement with the authors' maps"):

1. the free-cell IoU of our spec's grid with the authors' (best shift <= 3 cells, ``map-agreement``);
2. the same recipe (pixel classes, cleanup, cell rule of the spec) on the crop box registered to the authors'
   grid: scale and offset (square and non-square cells), no rotation;
3. the same with the rendering rotated by an angle before gridding: the authors' grids are rotated against
   these renderings, and the IoU peaks at the angle where they line up;
4. the dominant wall direction of the rendering and of the authors' grid (the rotation that makes their
   row/column projections sharpest): the renderings are axis-aligned, the authors' grids are not;
5. the IoU of the authors' grid with itself moved by one cell (what one cell of misregistration costs).

The registered boxes and angles below were found by a coarse-to-fine search over scale (5.0-7.4 px per cell),
sub-cell offset (1 px steps) and angle (1 degree, then 0.25 degree steps); this script re-evaluates them and
searches the sub-cell offset again at each angle.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transnet.maps.agreement import agreement, load_grid, shifted  # noqa: E402
from transnet.maps.ingest import block_counts, cell_edges, classify, clean, decide, load_image  # noqa: E402
from transnet.maps.spec import load_spec  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# spec, the authors' grid, registered box (no rotation), px per cell (x, y), angles to try (degrees, ccw)
CASES = [
    ("intel_lab", "intel_lab_authors_grid.png", (-24.8, -15.4, 605.44, 598.4), (6.24, 6.20), (0.0, 2.0, 3.25, 4.0)),
    ("fr079", "fr079_authors_grid.png", (19.6, 21.82, 862.05, 345.58), (5.81, 5.68), (0.0, -3.0, -4.5, -6.0)),
]


def grid_for(occ, unk, spec, box):
    x0, y0, x1, y1 = box
    ey, ex = cell_edges(y0, y1, spec.height), cell_edges(x0, x1, spec.width)
    n = np.outer(np.diff(ey), np.diff(ex))
    o, u = decide(block_counts(occ, ey, ex, False), block_counts(unk, ey, ex, True), n, spec.cells)
    g = (o | u).astype(np.uint8)
    g[[0, -1], :] = 1
    g[:, [0, -1]] = 1
    return g


def sharpness(mask: np.ndarray, angle: float) -> float:
    m = ndimage.rotate(mask.astype(np.float32), angle, order=1, reshape=True, cval=0)
    return float((m.sum(0) ** 2).sum() + (m.sum(1) ** 2).sum())


def dominant_angle(mask: np.ndarray) -> float:
    """Rotation (degrees) that makes the walls of ``mask`` axis-aligned (0 = already aligned)."""
    angles = np.arange(-10, 10.01, 0.25)
    return float(angles[int(np.argmax([sharpness(mask, a) for a in angles]))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radish-dir", default=str(REPO.parent / "shared" / "radish"))
    args = ap.parse_args()
    radish = Path(args.radish_dir)
    for name, ref_file, box, (sx, sy), angles in CASES:
        spec = load_spec(REPO / "maps" / "radish" / f"{name}.json")
        ref = load_grid(radish / ref_file)
        occ, unk = clean(*classify(load_image(radish / spec.source.file), spec.pixels), spec.cleanup)
        print(f"{name} vs {ref_file} (free cells {int((ref == 0).sum())})")
        ours = grid_for(occ, unk, spec, spec.crop)
        for fix in spec.fixes:  # the spec's own box only: its fixes are cells of that grid
            ours[fix.rows[0]:fix.rows[1], fix.cols[0]:fix.cols[1]] = fix.value
        ag = agreement(ours, ref, 3)
        print(f"  1. spec as is (box {list(spec.crop)}): IoU {ag.iou:.3f}, shift {ag.shift}, free {ag.free_a}")
        ag = agreement(grid_for(occ, unk, spec, box), ref, 3)
        print(f"  2. registered box {list(box)} ({sx:.2f} x {sy:.2f} px/cell), no rotation: IoU {ag.iou:.3f}, "
              f"shift {ag.shift}, free {ag.free_a}")
        for angle in angles:
            o = ndimage.rotate(occ, angle, order=0, reshape=True, cval=False)
            u = ndimage.rotate(unk, angle, order=0, reshape=True, cval=True)
            cy, cx = o.shape[0] / 2, o.shape[1] / 2
            best = None
            for px in np.arange(0, sx, 1.0):
                for py in np.arange(0, sy, 1.0):
                    x0, y0 = cx - spec.width * sx / 2 + px, cy - spec.height * sy / 2 + py
                    a = agreement(grid_for(o, u, spec, (x0, y0, x0 + spec.width * sx, y0 + spec.height * sy)), ref, 8)
                    if best is None or a.iou > best.iou:
                        best = a
            print(f"  3. rendering rotated {angle:+.2f} deg, registered: IoU {best.iou:.3f}, free {best.free_a}")
        free = ref == 0
        edge = np.repeat(np.repeat(free & ~ndimage.binary_erosion(free), 6, 0), 6, 1)
        print(f"  4. wall direction: rendering {dominant_angle(occ):+.2f} deg, authors' grid {dominant_angle(edge):+.2f} deg "
              "(rotation that aligns it with the axes)")
        ious = [(free & shifted(free, *d)).sum() / (free | shifted(free, *d)).sum() for d in ((0, 1), (1, 0), (1, 1))]
        print(f"  5. authors' grid vs itself moved (0,1) / (1,0) / (1,1) cells: IoU {ious[0]:.3f} / {ious[1]:.3f} / {ious[2]:.3f}")


if __name__ == "__main__":
    main()
