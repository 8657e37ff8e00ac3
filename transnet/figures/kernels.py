"""Learned transition kernels as heat maps (the paper's Supplementary 1).

A network's transition module holds one 3x3 kernel per (action a, class c) for the planner and another for
the belief filter, softmax-normalised over the 9 taps (SPEC §4.1/§4.2; QMDP-Net has a single class).
``load_kernels`` returns them as probabilities (A, C, 3, 3) in *display orientation*: entry [i, j] is the
probability of ending at the relative cell (i - 1, j - 1) (row offset grows south, column offset east), so
the centre is "stay" and [2, 1] is "one cell south":

* planner: Q(s, a) = sum_taps W[a, c(s)][i, j] V(s + (i - 1, j - 1)), i.e. the tap already weights the
  destination, so the kernel is shown as stored;
* filter: b'(s) = sum_taps W[a, c][i, j] b(s + (i - 1, j - 1)) moves mass *from* offset (i - 1, j - 1) *to*
  s, a displacement of (1 - i, 1 - j); the kernel is rotated by 180 degrees so that it reads like the planner's.

Classes (binary images, M = 1): c = f_N + 2 f_S + 4 f_E + 8 f_W, f = 1 where that neighbour is an obstacle;
in general c = f_N + (M+1) f_S + (M+1)^2 f_E + (M+1)^3 f_W (V2 images: M = 2, value 2 = open gate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np

from transnet.errors import TransnetError
from transnet.figures.style import name_of, new_figure, save_figure

ACTION_NAMES = ("East", "South", "West", "North", "Stay")
ACTION_SHORT = ("E", "S", "W", "N", "Stay")
FEATURE_DIRECTIONS = ("N", "S", "E", "W")  # digit order of the class index (SPEC §4.2)
# Direction of each move action among FEATURE_DIRECTIONS (East is digit 2, South 1, West 3, North 0).
_ACTION_DIGIT = {0: 2, 1: 1, 2: 3, 3: 0}
_FEATURE_SYMBOL = {0: ".", 1: "#", 2: "g"}  # free, obstacle, open gate
CMAP = "coolwarm"  # blue = low, red = high probability, as in the paper's captions


@dataclass
class Kernels:
    """Transition kernels of one checkpoint in display orientation (module docstring)."""

    probs: np.ndarray  # (A, C, 3, 3) float64, each 3x3 sums to 1
    which: str  # "planner" | "filter"
    model: str  # "qmdpnet" | "transnet"
    max_feature: int  # M: C = (M + 1) ** 4 for TransNet, C = 1 for QMDP-Net
    epoch: int | None
    source: str  # checkpoint path

    @property
    def num_classes(self) -> int:
        return self.probs.shape[1]


def class_features(c: int, max_feature: int) -> tuple[int, ...]:
    """Class index -> neighbour features (f_N, f_S, f_E, f_W)."""
    base = max_feature + 1
    return tuple((int(c) // base**i) % base for i in range(4))


def class_label(c: int, max_feature: int) -> str:
    """'c=2 .#..': the neighbours N, S, E, W as '.' free, '#' obstacle, 'g' open gate."""
    return f"c={c} " + "".join(_FEATURE_SYMBOL.get(f, str(f)) for f in class_features(c, max_feature))


def class_description(c: int, max_feature: int) -> str:
    """'c=2: obstacle S', 'c=0: open space', 'c=19: obstacles N, E; gate S' (for panel titles)."""
    f = class_features(c, max_feature)
    parts = []
    for value, word in ((1, "obstacle"), (2, "gate")):
        dirs = [d for d, v in zip(FEATURE_DIRECTIONS, f) if v == value]
        if dirs:
            parts.append(f"{word}{'s' if len(dirs) > 1 else ''} {', '.join(dirs)}")
    return f"c={c}: " + ("; ".join(parts) if parts else "open space")


def blocked_class(action: int, max_feature: int) -> int | None:
    """The class with an obstacle only in the direction of move ``action`` (None for Stay)."""
    if action not in _ACTION_DIGIT:
        return None
    return (max_feature + 1) ** _ACTION_DIGIT[action]


def orient(probs: np.ndarray, which: str) -> np.ndarray:
    """Stored tap layout (..., 3, 3) -> display orientation (see module docstring)."""
    if which == "planner":
        return probs
    if which == "filter":
        return probs[..., ::-1, ::-1]
    raise TransnetError(f"kernels: which must be 'planner' or 'filter', got {which!r}")


def network_kernels(net, which: str = "planner"):
    """(A, C, 3, 3) torch probabilities in the stored tap layout from a network's transition module.

    Uses ``net.kernels(which)`` when the network offers it, else the ``TransitionModel``'s (C, A, 9) table.
    """
    if which not in ("planner", "filter"):
        raise TransnetError(f"kernels: which must be 'planner' or 'filter', got {which!r}")
    if hasattr(net, "kernels"):
        return net.kernels(which)
    from transnet.models.transition import TransitionModel

    module = next((m for m in net.modules() if isinstance(m, TransitionModel)), None)
    if module is None:
        raise TransnetError(f"kernels: {type(net).__name__} has no transition module")
    table = module.planner_table() if which == "planner" else module.filter_table()  # (C, A, 9)
    C, A, _ = table.shape
    return table.permute(1, 0, 2).reshape(A, C, 3, 3)


def load_kernels(path: str | Path, which: str = "planner") -> Kernels:
    """The ``which`` kernels of a training checkpoint, as probabilities in display orientation."""
    import torch

    from transnet.evaluation.agents import load_checkpoint

    net, info = load_checkpoint(path)
    with torch.no_grad():
        probs = network_kernels(net, which).detach().double().cpu().numpy()  # (A, C, 3, 3) tap layout
    if probs.ndim != 4 or probs.shape[2:] != (3, 3):
        raise TransnetError(f"{path}: {which} kernels have shape {probs.shape}; expected (A, C, 3, 3)")
    cfg = info.model_config
    model = str(cfg.get("kind", "qmdpnet"))
    max_feature = int(cfg.get("max_feature") or 1)
    return Kernels(np.ascontiguousarray(orient(probs, which)), which, model, max_feature, info.epoch, str(path))


# --- drawing -------------------------------------------------------------------------------------

def _annotate(ax, k: np.ndarray, scale: tuple[float, float], x0: float = 0.0, y0: float = 0.0,
              fontsize: float = 9.0) -> None:
    lo, hi = scale
    for i in range(3):
        for j in range(3):
            p = float(k[i, j])
            # Text must stay readable on both ends of the diverging map.
            colour = "white" if abs((p - lo) / (hi - lo) - 0.5) > 0.32 else "black"
            ax.text(x0 + j, y0 + i, f"{p:.2f}", ha="center", va="center", fontsize=fontsize, color=colour)


def default_classes(action: int, max_feature: int) -> list[int]:
    """Open space (class 0) and, for a move, the class blocked in the move's direction (class 2 for South)."""
    blocked = blocked_class(action, max_feature)
    return [0] if blocked is None else [0, blocked]


def panels_for(kernels: Kernels, action: int = 1, classes: list[int] | None = None) -> list[tuple[str, np.ndarray]]:
    """(title, 3x3 display kernel) for each panel of ``kernels`` (one for QMDP-Net, one per class otherwise)."""
    A, C = kernels.probs.shape[:2]
    if not 0 <= action < A:
        raise TransnetError(f"kernels: action {action} out of range 0..{A - 1}")
    net = name_of(kernels.model) + ("" if kernels.epoch is None else f" (epoch {kernels.epoch})")
    what = f"'move {ACTION_NAMES[action].lower()}'" if action < 4 else f"'{ACTION_NAMES[action].lower()}'"
    if C == 1:
        return [(f"{net} {kernels.which}\n{what}, all states", kernels.probs[action, 0])]
    chosen = default_classes(action, kernels.max_feature) if classes is None else list(classes)
    bad = [c for c in chosen if not 0 <= c < C]
    if bad:
        raise TransnetError(f"kernels: classes {bad} out of range 0..{C - 1}")
    return [(f"{net} {kernels.which}\n{what}, {class_description(c, kernels.max_feature)}", kernels.probs[action, c])
            for c in chosen]


def colour_scale(arrays, vmax: float | None) -> tuple[float, float]:
    """(vmin, vmax): 0..vmax, or with ``vmax=None`` the data's own range (for nearly uniform kernels)."""
    if vmax is not None:
        return 0.0, float(vmax)
    lo = min(float(np.min(a)) for a in arrays)
    hi = max(float(np.max(a)) for a in arrays)
    return (lo, hi) if hi > lo else (0.0, max(hi, 1e-12))


def kernel_figure(panels: list[tuple[str, np.ndarray]], scale: tuple[float, float] = (0.0, 1.0)):
    """One heat map per panel with the probability written in each cell, one shared colour bar."""
    if not panels:
        raise TransnetError("kernels: nothing to draw")
    n = len(panels)
    fig = new_figure(2.5 * n + 0.7, 2.9)
    axes = fig.subplots(1, n, squeeze=False)[0]
    image = None
    for ax, (title, k) in zip(axes, panels):
        image = ax.imshow(k, cmap=CMAP, vmin=scale[0], vmax=scale[1], interpolation="nearest")
        _annotate(ax, k, scale)
        ax.set_title(title, fontsize=8)
        ax.set_xticks(range(3), ["W", "·", "E"])
        ax.set_yticks(range(3), ["N", "·", "S"])
        ax.tick_params(length=0, labelsize=7)
    fig.colorbar(image, ax=list(axes), shrink=0.85, label="probability")
    return fig


def sheet_layout(num_classes: int) -> tuple[int, int]:
    """(groups, rows per group): classes are listed down the sheet in side-by-side groups."""
    rows = num_classes if num_classes <= 4 else (8 if num_classes <= 16 else 27)
    return math.ceil(num_classes / rows), rows


GROUP_GAP = 5  # empty tile columns between class groups on the sheet (room for the class labels)


def sheet_mosaic(probs: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """All kernels (A, C, 3, 3) tiled into one image with NaN gaps; and the (a, c, row0, col0) of each tile."""
    A, C = probs.shape[:2]
    groups, rows = sheet_layout(C)
    group_w = A * 4 - 1
    mosaic = np.full((rows * 4 - 1, groups * (group_w + GROUP_GAP)), np.nan)
    tiles = []
    for c in range(C):
        g, r = divmod(c, rows)
        for a in range(A):
            r0, c0 = r * 4, GROUP_GAP + g * (group_w + GROUP_GAP) + a * 4
            mosaic[r0:r0 + 3, c0:c0 + 3] = probs[a, c]
            tiles.append((a, c, r0, c0))
    return mosaic, tiles


def sheet_figure(kernels: Kernels, scale: tuple[float, float] = (0.0, 1.0), annotate: bool | None = None):
    """Every class (rows, in groups) x every action (columns) of one checkpoint on one sheet."""
    A, C = kernels.probs.shape[:2]
    groups, rows = sheet_layout(C)
    mosaic, tiles = sheet_mosaic(kernels.probs)
    annotate = C <= 16 if annotate is None else annotate
    cell = 0.25 if annotate else 0.11
    width = mosaic.shape[1] * cell + 2.0
    height = mosaic.shape[0] * cell + 1.1
    fig = new_figure(width, height)
    ax = fig.add_subplot()
    cmap = matplotlib.colormaps[CMAP].with_extremes(bad="white")  # the gaps between tiles
    image = ax.imshow(np.ma.masked_invalid(mosaic), cmap=cmap, vmin=scale[0], vmax=scale[1],
                      interpolation="nearest")
    if annotate:
        for a, c, r0, c0 in tiles:
            _annotate(ax, kernels.probs[a, c], scale, x0=c0, y0=r0, fontsize=4.2)
    group_w = A * 4 - 1
    label = (lambda c: class_label(c, kernels.max_feature)) if C > 1 else (lambda c: "all states")
    for c in range(C):  # each label sits in the gap left of its group
        g, r = divmod(c, rows)
        ax.text(GROUP_GAP + g * (group_w + GROUP_GAP) - 1.0, r * 4 + 1, label(c), ha="right", va="center",
                fontsize=6, family="monospace")
    ax.set_yticks([])
    ax.set_xticks([GROUP_GAP + g * (group_w + GROUP_GAP) + a * 4 + 1 for g in range(groups) for a in range(A)],
                  [ACTION_SHORT[a] for g in range(groups) for a in range(A)], fontsize=7)
    ax.xaxis.tick_top()
    ax.tick_params(length=0)
    for side in ax.spines.values():
        side.set_visible(False)
    epoch = "" if kernels.epoch is None else f", epoch {kernels.epoch}"
    legend = ("class neighbours N S E W: '.' free, '#' obstacle, 'g' open gate; tile centre = stay" if C > 1
              else "one kernel per action for every state; tile centre = stay")
    size = f"{C} classes x {A} actions" if C > 1 else f"{A} actions"
    ax.set_title(f"{name_of(kernels.model)} {kernels.which} kernels, {size}{epoch}\n{legend}", fontsize=8)
    fig.colorbar(image, ax=ax, shrink=0.5, label="probability")
    return fig


def plot_kernels(checkpoints: list[str | Path], out: str | Path, which: str = "planner", action: int = 1,
                 classes: list[int] | None = None, vmax: float | None = 1.0, pdf: bool = False) -> list[Path]:
    """Side-by-side heat maps of ``action``'s kernels for each checkpoint (QMDP-Net first in the paper)."""
    panels = []
    for path in checkpoints:
        panels += panels_for(load_kernels(path, which), action, classes)
    return save_figure(kernel_figure(panels, colour_scale([k for _, k in panels], vmax)), out, pdf=pdf)


def save_sheet(kernels: Kernels, out: str | Path, vmax: float | None = 1.0, annotate: bool | None = None,
               pdf: bool = False) -> list[Path]:
    scale = colour_scale([kernels.probs], vmax)
    return save_figure(sheet_figure(kernels, scale, annotate=annotate), out, pdf=pdf)
