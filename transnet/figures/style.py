"""What every figure shares: the Agg backend, fixed sizes, deterministic atomic saving, grid drawing.

Figures are saved at a fixed ``DPI`` without ``bbox_inches="tight"``, so a figure of ``figsize`` (w, h) inches
is always a PNG of exactly (w * DPI, h * DPI) pixels: the Snakemake report and the tests can rely on it.
PDF output (for LaTeX) drops the creation date so the same data gives the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display on CI or cluster nodes

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from transnet.errors import TransnetError  # noqa: E402
from transnet.io import atomic_path  # noqa: E402

DPI = 150
FORMATS = ("png", "pdf")

# One colour per network, used by every figure so that QMDP-Net and TransNet read the same everywhere.
MODEL_COLOURS = {"qmdpnet": "#1f77b4", "transnet": "#d62728", "expert": "#2ca02c"}
MODEL_NAMES = {"qmdpnet": "QMDP-Net", "transnet": "TransNet", "expert": "Expert"}
FALLBACK_COLOURS = ("#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")

# Grid cells: 0 free, 1 obstacle, 2 open gate, 3 closed gate (figure-only code; the data uses 0/1/2).
GRID_CMAP = ListedColormap(["#ffffff", "#303030", "#7fd17f", "#e07070"])


def colour_of(label: str, index: int = 0) -> str:
    return MODEL_COLOURS.get(label, FALLBACK_COLOURS[index % len(FALLBACK_COLOURS)])


def name_of(label: str) -> str:
    return MODEL_NAMES.get(label, label)


def new_figure(width: float, height: float, **kwargs):
    """A figure of exactly ``width`` x ``height`` inches (constrained layout keeps labels inside)."""
    return plt.figure(figsize=(width, height), dpi=DPI, layout="constrained", **kwargs)


def output_paths(out: str | Path, pdf: bool) -> list[Path]:
    """``out`` must end in .png or .pdf; with ``pdf`` a .png also gets a sibling .pdf (and vice versa)."""
    out = Path(out)
    ext = out.suffix.lower().lstrip(".")
    if ext not in FORMATS:
        raise TransnetError(f"{out}: figure output must end in .png or .pdf")
    paths = [out]
    if pdf:
        other = out.with_suffix(".pdf" if ext == "png" else ".png")
        paths.append(other)
    return paths


def save_figure(fig, out: str | Path, pdf: bool = False) -> list[Path]:
    """Save ``fig`` to ``out`` (and its PDF/PNG sibling with ``pdf``), atomically; close it; return the paths."""
    paths = output_paths(out, pdf)
    try:
        for path in paths:
            fmt = path.suffix.lower().lstrip(".")
            # Fixed metadata: no timestamps, so reruns on the same data give the same bytes.
            metadata = {"CreationDate": None, "Producer": None} if fmt == "pdf" else {"Software": None}
            with atomic_path(path, suffix="." + fmt) as tmp:
                fig.savefig(tmp, format=fmt, dpi=DPI, metadata=metadata)
    finally:
        plt.close(fig)
    return paths


def grid_codes(grid: np.ndarray, open_gate: int | None = None, closed_gate: int | None = None) -> np.ndarray:
    """(H, W) figure codes for ``GRID_CMAP`` from a 0/1 occupancy grid and optional linear gate cells."""
    codes = (np.asarray(grid) != 0).astype(np.int64)
    flat = codes.reshape(-1)
    if open_gate is not None:
        flat[open_gate] = 2
    if closed_gate is not None:
        flat[closed_gate] = 3
    return codes


def draw_grid(ax, codes: np.ndarray, cell_lines: bool = True) -> None:
    """Draw figure codes (H, W) with cell (r, c) centred on x = c, y = r (row r grows down, as in SPEC §1)."""
    H, W = codes.shape
    ax.imshow(codes, cmap=GRID_CMAP, vmin=-0.5, vmax=3.5, interpolation="nearest", origin="upper")
    if cell_lines:
        ax.set_xticks(np.arange(-0.5, W, 1), minor=True)
        ax.set_yticks(np.arange(-0.5, H, 1), minor=True)
        ax.grid(which="minor", color="#c8c8c8", linewidth=0.4)
        ax.tick_params(which="minor", length=0)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)


def cell_rc(cells: np.ndarray, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear cells -> (rows, cols)."""
    cells = np.asarray(cells, dtype=np.int64)
    return cells // W, cells % W


def draw_start_goal(ax, start: int, goal: int, W: int, colour: str = "#1f3fbf", size: float = 80.0,
                    label: bool = True) -> None:
    rows, cols = cell_rc(np.array([start, goal]), W)
    ax.scatter([cols[0]], [rows[0]], s=size, marker="o", facecolor=colour, edgecolor="white",
               linewidth=0.8, zorder=5, label="start" if label else None)
    ax.scatter([cols[1]], [rows[1]], s=size * 1.8, marker="*", facecolor="#ffb000", edgecolor="black",
               linewidth=0.6, zorder=5, label="goal" if label else None)
