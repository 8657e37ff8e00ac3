"""Map ingestion (transnet.maps): synthetic LIDAR images with known walls, checksum/corrupt-file refusal,
download from a local HTTP server, spec validation, map agreement (IoU after the best shift), and the real
maps (needs ../shared): our ingestions and the authors' cell maps."""

from __future__ import annotations

import functools
import hashlib
import http.server
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from transnet.cli import main
from transnet.errors import TransnetError
from transnet.io import load_npz, meta_of
from transnet.maps.agreement import agreement, load_grid, shifted
from transnet.maps.ingest import block_counts, cell_edges, grid_sha256, grid_stats, ingest_array
from transnet.maps.spec import load_spec, spec_from_dict

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
RADISH = SHARED / "radish"

FREE, UNKNOWN_RGB, WALL = (255, 255, 255), (190, 190, 210), (60, 60, 60)
S = 5  # px per cell of the synthetic images

# truth: 1 = wall, 2 = never observed; the outer ring is wall so the border closure changes nothing
TRUTH = np.array([
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1, 0, 0, 0, 0, 2, 2, 1],
    [1, 0, 0, 0, 1, 0, 0, 0, 0, 2, 2, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1, 1, 1, 1, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 1],
    [1, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
])
SPECKLE_CELLS = [(2, 2), (5, 5), (3, 9)]  # free cells with one stray laser hit in the middle
GAP_CELLS = [(1, 6), (6, 9)]  # free cells with one never-observed pixel


def lidar_image(truth: np.ndarray = TRUTH) -> np.ndarray:
    """RGB (H*S, W*S, 3): walls are 2-px dark strokes inside their cells, unknown cells are solid bluish grey,
    plus stray single-pixel hits and gaps in free cells (what a real rendering looks like)."""
    H, W = truth.shape
    img = np.empty((H * S, W * S, 3), np.uint8)
    img[...] = FREE
    for r, c in zip(*np.nonzero(truth == 2)):
        img[r * S:(r + 1) * S, c * S:(c + 1) * S] = UNKNOWN_RGB
    for r, c in zip(*np.nonzero(truth == 1)):
        img[r * S + 2:r * S + 4, c * S + 1:c * S + 4] = WALL  # does not touch the neighbouring cells
    for r, c in SPECKLE_CELLS:
        img[r * S + 2, c * S + 2] = (150, 150, 150)
    for r, c in GAP_CELLS:
        img[r * S + 2, c * S + 2] = UNKNOWN_RGB
    return img


def spec_dict(name="synthetic", file="map.png", sha=None, url=None, H=8, W=12, crop=None, **sections):
    d = {"name": name, "source": {"file": file, "sha256": sha, "url": url}, "grid": {"height": H, "width": W},
         "crop": crop,
         "pixels": {"channel": "luma", "free_min": 206, "unknown_colours": [list(UNKNOWN_RGB)], "unknown_tolerance": 9},
         "cleanup": {"min_occupied_blob_px": 3, "min_unknown_blob_px": 3}}
    d.update(sections)
    return d


def rgba(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)


def sha_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_case(tmp_path: Path, rgb: np.ndarray, **spec_kw) -> tuple[Path, Path]:
    """Write map.png into tmp/src and a spec pinning its sha256 into tmp; -> (spec path, source dir)."""
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    Image.fromarray(rgb).save(src / "map.png")
    spec_kw.setdefault("sha", sha_file(src / "map.png"))
    spec = tmp_path / "map.json"
    spec.write_text(json.dumps(spec_dict(**spec_kw)))
    return spec, src


def cli(spec: Path, src: Path, out: Path, preview: Path | None = None, *extra: str) -> int:
    argv = ["ingest-map", "--spec", str(spec), "--radish-dir", str(src), "--out", str(out)]
    if preview is not None:
        argv += ["--preview", str(preview)]
    return main(argv + list(extra))


# --- the algorithm -----------------------------------------------------------------------------------

def test_synthetic_lidar_image_gives_the_known_grid():
    result = ingest_array(rgba(lidar_image()), spec_from_dict(spec_dict()))
    np.testing.assert_array_equal(result.grid, (TRUTH != 0).astype(np.uint8))
    assert result.grid.dtype == np.uint8 and result.grid.shape == (8, 12)
    # the never-observed cells are obstacles because of unknown evidence, the walls because of occupied evidence
    assert result.unknown_cells[TRUTH == 2].all() and not result.unknown_cells[TRUTH == 1].any()
    assert result.occupied_cells[TRUTH == 1].all()


def test_without_cleanup_any_occupied_or_unknown_pixel_makes_an_obstacle():
    spec = spec_from_dict(spec_dict(cleanup={"min_occupied_blob_px": 0, "min_unknown_blob_px": 0}))
    grid = ingest_array(rgba(lidar_image()), spec).grid
    expected = (TRUTH != 0).astype(np.uint8)
    for r, c in SPECKLE_CELLS + GAP_CELLS:
        expected[r, c] = 1
    np.testing.assert_array_equal(grid, expected)


def test_grey_image_unknown_value_and_threshold():
    # an 8-bit grey rendering (like fr079.png): 255 free, 191 unknown, darker = occupied, 230 weak evidence
    truth = TRUTH.copy()
    grey = np.full(truth.shape, 255, np.uint8)
    grey[truth == 1], grey[truth == 2] = 60, 191
    grey[3, 5] = 230  # weak evidence: free when free_min <= 230, obstacle when free_min = 250
    img = np.repeat(np.repeat(grey, S, 0), S, 1)
    base = spec_dict(pixels={"channel": "luma", "free_min": 206, "unknown_colours": [191]})
    grid = ingest_array(rgba(np.repeat(img[..., None], 3, -1)), spec_from_dict(base)).grid
    assert grid[3, 5] == 0 and grid.sum() == (truth != 0).sum()
    strict = spec_from_dict({**base, "pixels": {**base["pixels"], "free_min": 250}})
    assert ingest_array(rgba(np.repeat(img[..., None], 3, -1)), strict).grid[3, 5] == 1


def test_cell_is_pixel_at_one_pixel_per_cell():
    # Hospital convention: cell (r, c) = pixel (x = c, y = r); obstacle iff red < 127
    img = np.full((5, 7, 3), 255, np.uint8)
    img[1, 3] = (0, 255, 255)  # red 0 -> obstacle although the luma is high
    img[2, 5] = (200, 0, 0)  # red 200 -> free
    spec = spec_from_dict(spec_dict(H=5, W=7, close_border=False, cleanup={},
                                    pixels={"channel": "red", "free_min": 127}))
    grid = ingest_array(rgba(img), spec).grid
    assert grid.sum() == 1 and grid[1, 3] == 1


def test_fractional_cells_partition_the_box_and_outside_is_unknown():
    ey, ex = cell_edges(-3.5, 40.25, 7), cell_edges(2.0, 31.0, 5)
    assert np.all(np.diff(ey) >= 6) and np.all(np.diff(ey) <= 7) and np.all(np.diff(ex) >= 5)
    mask = np.ones((40, 30), bool)
    counts = block_counts(mask, ey, ex, outside=False)
    # every image pixel inside the box is counted exactly once
    assert counts.sum() == (min(ey[-1], 40) - max(ey[0], 0)) * (min(ex[-1], 30) - max(ex[0], 0))
    # a box reaching past the image: the part outside is unknown, so those cells are obstacles
    img = np.full((30, 30, 3), 255, np.uint8)
    spec = spec_from_dict(spec_dict(H=5, W=5, crop=[0, 0, 40, 40], close_border=False))
    grid = ingest_array(rgba(img), spec).grid
    assert grid[:3, :3].sum() == 0 and grid[4, :].all() and grid[:, 4].all()


def test_fixes_and_border_closure():
    img = np.full((40, 60, 3), 255, np.uint8)
    spec = spec_from_dict(spec_dict(fixes=[{"rows": [3, 5], "cols": [2, 4], "value": 1, "why": "test"}]))
    grid = ingest_array(rgba(img), spec).grid
    assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
    assert grid[3:5, 2:4].all() and grid[1:-1, 1:-1].sum() == 4
    assert grid_stats(grid) == {"free_cells": 6 * 10 - 4, "components": 1, "largest_component": 56,
                                "component_sizes": [56]}


def test_check_mismatch_is_an_error():
    spec = spec_from_dict(spec_dict(check={"free_cells": 1}))
    with pytest.raises(TransnetError, match="free cells"):
        ingest_array(rgba(lidar_image()), spec)


# --- the command: own map, refusals, download ---------------------------------------------------------

def test_cli_own_map_end_to_end(tmp_path, capsys):
    spec, src = write_case(tmp_path, lidar_image())
    out, preview = tmp_path / "out" / "grid.npz", tmp_path / "out" / "preview.png"
    assert cli(spec, src, out, preview, "--preview-scale", "4") == 0
    arrays = load_npz(out, required=["grid", "meta"])
    np.testing.assert_array_equal(arrays["grid"], (TRUTH != 0).astype(np.uint8))
    meta = meta_of(arrays)
    assert meta["name"] == "synthetic" and meta["source"]["sha256"] == sha_file(src / "map.png")
    assert meta["free_cells"] == int((TRUTH == 0).sum()) and meta["grid_sha256"] == grid_sha256(arrays["grid"])
    assert spec_from_dict(meta["spec"]) == load_spec(spec)  # the stored spec is the whole spec
    with Image.open(preview) as im:
        assert im.size == (2 * 12 * 4 + 6, 8 * 4)  # two panels side by side
    first = out.read_bytes()
    assert cli(spec, src, out) == 0 and out.read_bytes() == first  # deterministic bytes
    assert "free cells" in capsys.readouterr().out


def test_checksum_mismatch_refused_without_output(tmp_path, capsys):
    spec, src = write_case(tmp_path, lidar_image(), sha="0" * 64)
    out, preview = tmp_path / "grid.npz", tmp_path / "preview.png"
    assert cli(spec, src, out, preview) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "sha256" in err and "\n" not in err
    assert not out.exists() and not preview.exists()
    assert (src / "map.png").exists()  # a user's file is never deleted


def test_corrupt_png_refused_without_output(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    good = tmp_path / "good.png"
    Image.fromarray(lidar_image()).save(good)
    (src / "map.png").write_bytes(good.read_bytes()[:120])  # valid signature, truncated data
    spec = tmp_path / "map.json"
    spec.write_text(json.dumps(spec_dict(sha=sha_file(src / "map.png"))))
    out = tmp_path / "grid.npz"
    assert cli(spec, src, out, tmp_path / "p.png") == 2
    err = capsys.readouterr().err
    assert "not a readable image" in err and err.count("\n") == 1
    assert not out.exists() and not (tmp_path / "p.png").exists()
    assert list(tmp_path.glob(".*tmp")) == []


@pytest.fixture
def http_root(tmp_path):
    """A local HTTP server on 127.0.0.1 serving tmp/www; yields (folder, base URL)."""
    root = tmp_path / "www"
    root.mkdir()

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(root)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def test_download_verifies_and_caches(http_root, tmp_path):
    root, base = http_root
    Image.fromarray(lidar_image()).save(root / "fixture.png")
    cache = tmp_path / "cache"  # does not exist yet
    spec = tmp_path / "map.json"
    spec.write_text(json.dumps(spec_dict(file="map.png", sha=sha_file(root / "fixture.png"), url=f"{base}/fixture.png")))
    out = tmp_path / "grid.npz"
    assert cli(spec, cache, out) == 0
    assert sha_file(cache / "map.png") == sha_file(root / "fixture.png")
    np.testing.assert_array_equal(load_npz(out)["grid"], (TRUTH != 0).astype(np.uint8))
    (root / "fixture.png").unlink()  # second run uses the cache, no request needed
    out.unlink()
    assert cli(spec, cache, out, None, "--no-download") == 0 and out.exists()


def test_download_with_wrong_checksum_keeps_nothing(http_root, tmp_path, capsys):
    root, base = http_root
    Image.fromarray(lidar_image()).save(root / "fixture.png")
    cache, out = tmp_path / "cache", tmp_path / "grid.npz"
    spec = tmp_path / "map.json"
    spec.write_text(json.dumps(spec_dict(sha="ab" * 32, url=f"{base}/fixture.png")))
    assert cli(spec, cache, out) == 2
    assert "sha256" in capsys.readouterr().err
    assert not out.exists() and list(cache.iterdir()) == []
    spec.write_text(json.dumps(spec_dict(sha="ab" * 32, url=f"{base}/missing.png")))
    assert cli(spec, cache, out) == 2
    assert "HTTP 404" in capsys.readouterr().err and list(cache.iterdir()) == []


def test_missing_source_without_url(tmp_path, capsys):
    spec = tmp_path / "map.json"
    spec.write_text(json.dumps(spec_dict()))
    assert cli(spec, tmp_path / "empty", tmp_path / "g.npz") == 2
    assert "not found" in capsys.readouterr().err and not (tmp_path / "g.npz").exists()


# --- spec validation ------------------------------------------------------------------------------------

@pytest.mark.parametrize("change, message", [
    ({"colour": 1}, "unknown key"),
    ({"grid": {"height": 8}}, "grid.width': missing"),
    ({"grid": {"height": 8, "width": True}}, "grid.width': expected int"),
    ({"crop": [0, 0, 5, 5]}, "smaller than the grid"),
    ({"pixels": {"channel": "alpha"}}, "pixels.channel"),
    ({"pixels": {"unknown_colours": [[1, 2]]}}, "unknown_colours"),
    ({"source": {"file": "a.png", "url": "https://example.org/a.png"}}, "needs a pinned sha256"),
    ({"source": {"file": "../a.png"}}, "plain file name"),
    ({"fixes": [{"rows": [3, 2], "cols": [0, 1], "value": 1}]}, "fixes\\[0\\].rows"),
    ({"fixes": [{"rows": [0, 99], "cols": [0, 1], "value": 1}]}, "exceeds"),
    ({"cells": {"max_unknown_fraction": 1.5}}, "max_unknown_fraction"),
])
def test_spec_errors_name_the_key(tmp_path, change, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**spec_dict(), **change}))
    with pytest.raises(TransnetError, match=message) as info:
        load_spec(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_spec_not_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"name": ')
    with pytest.raises(TransnetError, match="not valid JSON"):
        load_spec(path)


# --- map agreement ----------------------------------------------------------------------------------------

def random_grid(shape=(30, 40), seed=0) -> np.ndarray:
    g = (np.random.default_rng(seed).random(shape) < 0.35).astype(np.uint8)
    g[[0, -1], :] = 1
    g[:, [0, -1]] = 1
    return g


def test_agreement_finds_a_known_shift():
    a = random_grid()
    b = np.ones_like(a)
    b[3:-1, 1:-2] = a[1:-3, 2:-1]  # a moved 2 down and 1 left (a's inner cells only, so nothing is lost)
    a2 = a.copy()
    a2[-3:, :] = 1  # the rows that fall off b's frame
    a2[:, :2] = 1
    ag = agreement(a2, b, max_shift=3)
    assert ag.iou == 1.0 and ag.shift == (-2, 1) and ag.free_a == ag.free_b == int((a2 == 0).sum())
    assert ag.iou_zero_shift < 0.6 and ag.a_in_b == ag.b_in_a == 1.0
    assert agreement(a2, b, max_shift=1).iou < 1.0  # the shift is out of reach
    assert agreement(b, a2, max_shift=3).shift == (2, -1)  # the other way round


def test_agreement_figures_on_a_small_case():
    a = np.ones((5, 6), np.uint8)
    a[1:4, 1:5] = 0  # 12 free
    b = np.ones((5, 6), np.uint8)
    b[1:4, 1:3] = 0  # 6 free, all inside a's
    ag = agreement(a, b, max_shift=0)
    assert (ag.free_a, ag.free_b, ag.iou, ag.a_in_b, ag.b_in_a, ag.shift) == (12, 6, 0.5, 0.5, 1.0, (0, 0))
    assert agreement(a, a, 2).shift == (0, 0)  # ties go to the smallest shift
    # different sizes: compared in a common frame, the missing part is obstacle
    big = np.ones((7, 9), np.uint8)
    big[1:4, 1:5] = 0
    assert agreement(a, big, 0).iou == 1.0
    assert shifted(np.eye(3, dtype=bool), 1, 0)[0].sum() == 0
    with pytest.raises(TransnetError, match="max shift"):
        agreement(a, b, -1)


def test_map_agreement_cli(tmp_path, capsys):
    a = random_grid(seed=1)
    np.savez(tmp_path / "a.npz", grid=a)
    rgb = np.where((a == 0)[..., None], 255, 0).astype(np.uint8).repeat(3, axis=-1)
    Image.fromarray(rgb).save(tmp_path / "a.png")  # the authors' format: one pixel per cell, black = obstacle
    assert np.array_equal(load_grid(tmp_path / "a.png"), a)
    assert main(["map-agreement", str(tmp_path / "a.npz"), str(tmp_path / "a.png"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iou"] == 1.0 and out["shift"] == [0, 0] and out["free_a"] == int((a == 0).sum())
    assert main(["map-agreement", str(tmp_path / "a.npz"), str(tmp_path / "a.png"), "--max-shift", "1"]) == 0
    assert "free-cell IoU 1.000 at shift (dy, dx) = (+0, +0)" in capsys.readouterr().out
    assert main(["map-agreement", str(tmp_path / "a.npz"), str(tmp_path / "missing.npz")]) == 2
    assert "missing.npz: file not found" in capsys.readouterr().err


# --- the real maps --------------------------------------------------------------------------------------

# (spec, shape, free cells: for our ingestions a regression value, for the authors' maps (*_authors, the
# Hospital) the counts of SPEC 1.6 / Appendix C; see docs/maps.md)
REAL = [("intel_lab", (99, 101), 4953), ("fr079", (57, 145), 4020), ("hospital", (104, 193), 5164),
        ("intel_lab_coarse", (99, 101), 3831), ("intel_lab_authors", (99, 101), 3870),
        ("fr079_authors", (57, 145), 3932)]


@pytest.mark.shared
@pytest.mark.parametrize("name, shape, free", REAL)
def test_real_maps(tmp_path, name, shape, free):
    if not RADISH.is_dir():
        pytest.skip(f"{RADISH} absent: the Radish map images are third-party data kept outside the repo")
    out = tmp_path / f"{name}.npz"
    assert cli(REPO / "maps" / "radish" / f"{name}.json", RADISH, out, tmp_path / f"{name}.png",
               "--no-download") == 0
    arrays = load_npz(out, required=["grid", "meta"])
    grid, meta = arrays["grid"], meta_of(arrays)
    assert grid.dtype == np.uint8 and grid.shape == shape and set(np.unique(grid)) == {0, 1}
    assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
    assert meta["free_cells"] == int((grid == 0).sum()) == free
    if name == "hospital":  # SPEC Appendix C
        assert grid_sha256(grid) == "153876a02bf2a9d043b1b5f5957bfe526aae6cb2c288e59723019dfaffbc6a21"
    if name.endswith("_authors") or name == "hospital":  # the authors' cell maps, one pixel per cell, as is
        image = load_grid(RADISH / meta["source"]["file"])
        assert image.shape == shape and np.array_equal(grid, image)
    if name == "intel_lab_authors":  # SPEC 1.6: 13 components, the largest 3854
        assert (meta["components"], meta["largest_component"]) == (13, 3854)


# Agreement of our ingestions with the authors' maps (docs/maps.md): regression values of the figures there
AGREEMENT = [("intel_lab", "intel_lab_authors", 0.479, (1, -2)), ("intel_lab_coarse", "intel_lab_authors", 0.527, (0, 1)),
             ("fr079", "fr079_authors", 0.546, (2, 2))]


@pytest.mark.shared
@pytest.mark.parametrize("ours, authors, iou, shift", AGREEMENT)
def test_agreement_with_the_authors_maps(tmp_path, ours, authors, iou, shift):
    if not RADISH.is_dir():
        pytest.skip(f"{RADISH} absent: the Radish map images are third-party data kept outside the repo")
    grids = {}
    for name in (ours, authors):
        assert cli(REPO / "maps" / "radish" / f"{name}.json", RADISH, tmp_path / f"{name}.npz", None, "--no-download") == 0
        grids[name] = load_grid(tmp_path / f"{name}.npz")
    ag = agreement(grids[ours], grids[authors], max_shift=3)
    assert round(ag.iou, 3) == iou and ag.shift == shift
