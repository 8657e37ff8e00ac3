"""Per-map ingestion spec: a small JSON file that says where a map image comes from and how to grid it.

The spec is data, not code, so a user's own map needs a new JSON file and nothing else (docs/maps.md).
Every key is validated here; a wrong or unknown key is a one-line ``TransnetError`` naming the spec
file and the key, before any image is read.

Layout (``maps/radish/*.json``; optional keys show their defaults)::

    {
      "name": "intel_lab",                       # identifier, [a-z0-9_-]+
      "title": "...",                            # optional, free text
      "source": {"file": "intel_lab.png",        # name inside --radish-dir
                 "sha256": "<64 hex>",           # required when "url" is given; null = not pinned
                 "url": "https://..."},          # optional pinned download address (http/https)
      "grid": {"height": 99, "width": 101},      # output H x W (cells)
      "crop": [x0, y0, x1, y1],                  # pixel box (floats ok, may exceed the image: outside
                                                 #   counts as unknown); null = the whole image
      "pixels": {"channel": "luma",              # luma | red | green | blue: the grey value of a pixel
                 "free_min": 206,                # grey >= free_min -> free, else occupied evidence
                 "unknown_colours": [[190,190,210]], # RGB triples or grey ints meaning "never observed"
                 "unknown_tolerance": 0},        # max |channel difference| to count as that colour
      "cleanup": {"min_occupied_blob_px": 0,     # occupied 8-connected blobs smaller than this -> free
                  "min_unknown_blob_px": 0,      # unknown blobs smaller than this -> free
                  "margin_px": 0},               # grow occupied/unknown evidence by this many px
      "cells": {"min_occupied_px": 1,            # a cell with >= this many occupied px is an obstacle
                "max_unknown_fraction": 0.0},    # ... or with more than this fraction unknown px
      "close_border": true,                      # border cells = 1
      "fixes": [{"rows": [r0, r1], "cols": [c0, c1], "value": 1, "why": "..."}],  # half-open boxes
      "check": {"free_cells": null, "grid_sha256": null},   # enforced: mismatch is an error
      "reference": {"free_cells": 3870, ...}                 # informative only (the authors' grid)
    }
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from transnet.errors import TransnetError

CHANNELS = ("luma", "red", "green", "blue")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[a-z0-9_-]+$")


@dataclass(frozen=True)
class SourceSpec:
    file: str
    sha256: str | None = None
    url: str | None = None


@dataclass(frozen=True)
class PixelSpec:
    channel: str = "luma"
    free_min: int = 206
    unknown_colours: tuple[tuple[int, int, int], ...] = ()
    unknown_tolerance: int = 0


@dataclass(frozen=True)
class CleanupSpec:
    min_occupied_blob_px: int = 0
    min_unknown_blob_px: int = 0
    margin_px: int = 0


@dataclass(frozen=True)
class CellSpec:
    min_occupied_px: int = 1
    max_unknown_fraction: float = 0.0


@dataclass(frozen=True)
class Fix:
    rows: tuple[int, int]
    cols: tuple[int, int]
    value: int
    why: str = ""


@dataclass(frozen=True)
class CheckSpec:
    free_cells: int | None = None
    grid_sha256: str | None = None


@dataclass(frozen=True)
class MapSpec:
    name: str
    source: SourceSpec
    height: int
    width: int
    title: str = ""
    crop: tuple[float, float, float, float] | None = None
    pixels: PixelSpec = field(default_factory=PixelSpec)
    cleanup: CleanupSpec = field(default_factory=CleanupSpec)
    cells: CellSpec = field(default_factory=CellSpec)
    close_border: bool = True
    fixes: tuple[Fix, ...] = ()
    check: CheckSpec = field(default_factory=CheckSpec)
    reference: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain-JSON form (what is stored in the grid file's meta); round-trips through ``spec_from_dict``."""
        d = asdict(self)
        d["grid"] = {"height": d.pop("height"), "width": d.pop("width")}
        d["crop"] = list(self.crop) if self.crop is not None else None
        d["pixels"]["unknown_colours"] = [list(c) for c in self.pixels.unknown_colours]
        d["fixes"] = [{**f, "rows": list(f["rows"]), "cols": list(f["cols"])} for f in d["fixes"]]
        return d


def _show(value: Any) -> str:
    return json.dumps(value, default=repr)


class _Reader:
    """Typed access to one JSON object; every error names the file and the dotted key."""

    def __init__(self, obj: Any, where: str, key: str):
        self.where, self.key = where, key
        if not isinstance(obj, dict):
            self.fail(f"expected an object, got {type(obj).__name__}")
        self.obj, self.used = obj, set()

    def fail(self, msg: str, key: str | None = None):
        name = f"{self.key}.{key}" if self.key and key else (key or self.key or "<top>")
        raise TransnetError(f"{self.where}: key '{name}': {msg}")

    def get(self, key: str, kinds: tuple, default: Any = ..., check=None):
        self.used.add(key)
        if key not in self.obj:
            if default is ...:
                self.fail("missing", key)
            return default
        value = self.obj[key]
        if value is None and None in kinds:
            return None
        # bool is an int in Python; never accept it where a number is meant
        if not isinstance(value, tuple(k for k in kinds if k is not None)) or (
            isinstance(value, bool) and bool not in kinds
        ):
            names = "/".join("null" if k is None else k.__name__ for k in kinds)
            self.fail(f"expected {names}, got {_show(value)}", key)
        if check is not None:
            problem = check(value)
            if problem:
                self.fail(f"{problem}, got {_show(value)}", key)
        return value

    def sub(self, key: str, required: bool = False) -> "_Reader":
        self.used.add(key)
        if key not in self.obj:
            if required:
                self.fail("missing", key)
            return _Reader({}, self.where, self._dotted(key))
        return _Reader(self.obj[key], self.where, self._dotted(key))

    def _dotted(self, key: str) -> str:
        return f"{self.key}.{key}" if self.key else key

    def done(self):
        extra = sorted(set(self.obj) - self.used)
        if extra:
            self.fail(f"unknown key(s) {extra}")


def _nonneg(v):
    return None if v >= 0 else "expected >= 0"


def _positive(v):
    return None if v >= 1 else "expected >= 1"


def _byte(v):
    return None if 0 <= v <= 255 else "expected 0..255"


def _sha(v):
    return None if _HEX64.match(v) else "expected 64 lower-case hex digits"


def _colour(v, r: _Reader, i: int) -> tuple[int, int, int]:
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255:
        return (v, v, v)
    if (isinstance(v, list) and len(v) == 3
            and all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 255 for x in v)):
        return tuple(v)
    r.fail(f"entry {i}: expected a grey 0..255 or [r, g, b], got {_show(v)}", "unknown_colours")


def _pair(v, r: _Reader, key: str) -> tuple[int, int]:
    if not (isinstance(v, list) and len(v) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) for x in v) and 0 <= v[0] < v[1]):
        r.fail(f"expected [start, stop) with 0 <= start < stop, got {_show(v)}", key)
    return tuple(v)


def spec_from_dict(obj: Any, where: str = "<spec>") -> MapSpec:
    top = _Reader(obj, where, "")
    name = top.get("name", (str,), check=lambda v: None if _NAME.match(v) else "expected [a-z0-9_-]+")
    title = top.get("title", (str,), "")

    src = top.sub("source", required=True)
    source = SourceSpec(
        file=src.get("file", (str,), check=lambda v: None if v and "/" not in v and "\\" not in v and v not in (".", "..")
                      else "expected a plain file name (no folders)"),
        sha256=src.get("sha256", (str, None), None, check=_sha),
        url=src.get("url", (str, None), None,
                    check=lambda v: None if v.startswith(("http://", "https://")) else "expected an http(s) URL"),
    )
    if source.url is not None and source.sha256 is None:
        src.fail("a download URL needs a pinned sha256", "sha256")
    src.done()

    grid = top.sub("grid", required=True)
    height = grid.get("height", (int,), check=_positive)
    width = grid.get("width", (int,), check=_positive)
    grid.done()
    if height < 3 or width < 3:
        grid.fail(f"expected at least 3 x 3 cells, got {height} x {width}")

    crop = top.get("crop", (list, None), None)
    if crop is not None:
        if not (len(crop) == 4 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in crop)):
            top.fail(f"expected [x0, y0, x1, y1] (numbers), got {_show(crop)}", "crop")
        x0, y0, x1, y1 = map(float, crop)
        if x1 - x0 < width or y1 - y0 < height:
            top.fail(f"box {x1 - x0:g} x {y1 - y0:g} px is smaller than the grid ({width} x {height} cells); "
                     "need at least one pixel per cell", "crop")
        crop = (x0, y0, x1, y1)

    px = top.sub("pixels")
    raw_colours = px.get("unknown_colours", (list,), [])
    pixels = PixelSpec(
        channel=px.get("channel", (str,), "luma", check=lambda v: None if v in CHANNELS else f"expected one of {CHANNELS}"),
        free_min=px.get("free_min", (int,), 206, check=_byte),
        unknown_colours=tuple(_colour(v, px, i) for i, v in enumerate(raw_colours)),
        unknown_tolerance=px.get("unknown_tolerance", (int,), 0, check=_byte),
    )
    px.done()

    cl = top.sub("cleanup")
    cleanup = CleanupSpec(
        min_occupied_blob_px=cl.get("min_occupied_blob_px", (int,), 0, check=_nonneg),
        min_unknown_blob_px=cl.get("min_unknown_blob_px", (int,), 0, check=_nonneg),
        margin_px=cl.get("margin_px", (int,), 0, check=_nonneg),
    )
    cl.done()

    ce = top.sub("cells")
    cells = CellSpec(
        min_occupied_px=ce.get("min_occupied_px", (int,), 1, check=_positive),
        max_unknown_fraction=float(ce.get("max_unknown_fraction", (int, float), 0.0,
                                          check=lambda v: None if 0 <= v < 1 else "expected 0 <= x < 1")),
    )
    ce.done()

    close_border = top.get("close_border", (bool,), True)

    fixes = []
    for i, f in enumerate(top.get("fixes", (list,), [])):
        fr = _Reader(f, where, f"fixes[{i}]")
        rows = _pair(fr.get("rows", (list,)), fr, "rows")
        cols = _pair(fr.get("cols", (list,)), fr, "cols")
        if rows[1] > height or cols[1] > width:
            fr.fail(f"box rows {list(rows)} cols {list(cols)} exceeds the {height} x {width} grid")
        fixes.append(Fix(rows, cols, fr.get("value", (int,), check=lambda v: None if v in (0, 1) else "expected 0 or 1"),
                         fr.get("why", (str,), "")))
        fr.done()

    ck = top.sub("check")
    check = CheckSpec(
        free_cells=ck.get("free_cells", (int, None), None, check=_nonneg),
        grid_sha256=ck.get("grid_sha256", (str, None), None, check=_sha),
    )
    ck.done()

    reference = top.get("reference", (dict,), {})
    top.done()
    return MapSpec(name=name, title=title, source=source, height=height, width=width, crop=crop, pixels=pixels,
                   cleanup=cleanup, cells=cells, close_border=close_border, fixes=tuple(fixes), check=check,
                   reference=reference)


def load_spec(path: str | Path) -> MapSpec:
    """Read and validate a spec JSON file; one-line ``TransnetError`` on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TransnetError(f"{path}: cannot read map spec ({exc.strerror or exc})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TransnetError(f"{path}: not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    return spec_from_dict(obj, str(path))
