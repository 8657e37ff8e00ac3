"""``python -m transnet ingest-map``: spec + source image -> grid ``.npz`` (+ preview PNG).

Grid file (``transnet.io.save_npz``, deterministic bytes):
  ``grid``  uint8 (H, W), 1 = obstacle, border closed;
  ``meta``  0-d JSON: format, name, title, H, W, source {file, url, sha256}, spec (the whole validated
            spec), grid_sha256, free_cells, components, largest_component, component_sizes, reference.
No partial output: the grid and the preview are each written to a temporary file and moved into place
only after every check passed.
"""

from __future__ import annotations

import argparse
import contextlib

from transnet.io import atomic_path, meta_array, save_npz
from transnet.maps.fetch import DEFAULT_SOURCE_DIR, locate_source
from transnet.maps.ingest import grid_sha256, grid_stats, ingest_file
from transnet.maps.preview import render_preview
from transnet.maps.spec import load_spec

FORMAT = "transnet-map-grid/1"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--spec", required=True, help="map spec JSON (e.g. maps/radish/intel_lab.json)")
    parser.add_argument("--radish-dir", default=None,
                        help=f"folder holding the source image; missing files are downloaded here "
                             f"(default: {DEFAULT_SOURCE_DIR})")
    parser.add_argument("--out", required=True, help="output grid .npz")
    parser.add_argument("--preview", default=None, help="optional preview PNG (source crop and grid)")
    parser.add_argument("--preview-scale", type=int, default=5, help="preview pixels per cell (default 5)")
    parser.add_argument("--no-download", action="store_true", help="fail instead of downloading a missing source")
    parser.add_argument("--timeout", type=float, default=60.0, help="download timeout in seconds (default 60)")


def ingest_map(spec_path, source_dir=None, *, download: bool = True, timeout: float = 60.0):
    """-> (arrays for save_npz, IngestResult, meta dict). Raises ``TransnetError`` on bad input."""
    spec = load_spec(spec_path)
    path, sha = locate_source(spec.source, source_dir, download=download, timeout=timeout)
    result = ingest_file(path, spec)
    stats = grid_stats(result.grid)
    meta = {
        "format": FORMAT, "name": spec.name, "title": spec.title, "H": spec.height, "W": spec.width,
        "source": {"file": spec.source.file, "url": spec.source.url, "sha256": sha,
                   "image_size": list(result.image_size)},
        "spec": spec.to_dict(), "grid_sha256": grid_sha256(result.grid), **stats, "reference": spec.reference,
    }
    return {"grid": result.grid, "meta": meta_array(meta)}, result, meta


def run(args: argparse.Namespace) -> int:
    from transnet.errors import TransnetError

    if args.preview_scale < 1:
        raise TransnetError(f"--preview-scale must be >= 1, got {args.preview_scale}")
    arrays, result, meta = ingest_map(args.spec, args.radish_dir, download=not args.no_download, timeout=args.timeout)
    png = render_preview(result, args.preview_scale) if args.preview else None
    # both temporaries exist before either is moved into place: a failure leaves neither file
    with contextlib.ExitStack() as stack:
        grid_tmp = stack.enter_context(atomic_path(args.out))
        if png is not None:
            stack.enter_context(atomic_path(args.preview)).write_bytes(png)
        save_npz(grid_tmp, arrays)
    ref = meta["reference"].get("free_cells")
    print(f"{meta['name']}: {meta['H']}x{meta['W']} grid, {meta['free_cells']} free cells"
          + (f" (authors: {ref})" if ref is not None else "")
          + f", {meta['components']} free components (largest {meta['largest_component']}) -> {args.out}")
    return 0
