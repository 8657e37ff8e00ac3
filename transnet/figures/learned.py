"""What TransNet's learned state classifier learned (``transnet_learned``, beyond the paper; docs/figures.md).

* ``class_maps``: on the maps of a scenario set, the learned class of every cell (argmax p(c|s)) and the
  paper's hand-coded class c(s) = f_N + 2 f_S + 4 f_E + 8 f_W.
* ``contingency``: counts of (hand-coded class, learned class) over the free cells of those maps (the cells an
  agent can be in), the mutual information between the two, and how many learned classes each hand-coded class
  splits into.
* ``plot_learned_classes``: a few maps, c(s) above the learned classes, and the contingency table as a heat map
  (learned classes ordered by the hand-coded class they hold most of, so agreement reads as a diagonal).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transnet.errors import TransnetError
from transnet.figures.style import new_figure, save_figure
from transnet.io import atomic_write_text

SPLIT_SHARE = 0.05  # a learned class counts towards a hand-coded class's split if it holds >= 5% of its cells


@dataclass
class ClassMaps:
    maps: np.ndarray  # (N, H, W) uint8 occupancy
    handcoded: np.ndarray  # (N, H, W) c(s) in [0, 16)
    learned: np.ndarray  # (N, H, W) argmax p(c|s) in [0, |C|)
    confidence: np.ndarray  # (N, H, W) max_c p(c|s)
    num_learned: int


def class_maps(checkpoint: str | Path, scenarios: str | Path) -> ClassMaps:
    import torch

    from transnet.data.format import read_scenarios
    from transnet.evaluation.agents import load_checkpoint
    from transnet.models.transition import class_map

    net, info = load_checkpoint(checkpoint)
    if net.cfg.kind != "transnet_learned":
        raise TransnetError(f"{checkpoint}: a {net.cfg.kind} checkpoint; learned classes need transnet_learned")
    maps = read_scenarios(scenarios).maps
    if net.cfg.max_feature != 1 or maps.max() > 1:
        raise TransnetError(f"{scenarios}: learned-classes figures compare with c(s) on binary maps only")
    image = torch.from_numpy(maps.astype(np.float32))
    net.eval()
    with torch.no_grad():
        probs = net.transition.class_probabilities(image.to(net.transition.planner_logits.dtype))
    best = probs.max(1)
    return ClassMaps(maps, class_map(image, 1).numpy(), best.indices.numpy(), best.values.numpy(), net.cfg.num_classes)


@dataclass
class Contingency:
    counts: np.ndarray  # (16, |C|) free cells by (hand-coded, learned) class
    mutual_information: float  # bits
    handcoded_entropy: float  # bits: H(c(s)), the most the mutual information can be
    learned_entropy: float  # bits
    splits: np.ndarray  # (16,) learned classes holding >= SPLIT_SHARE of each hand-coded class's cells
    mean_confidence: float  # mean max_c p(c|s) over the free cells (1 = hard assignment)


def _entropy(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def contingency(cm: ClassMaps) -> Contingency:
    free = cm.maps == 0
    counts = np.zeros((16, cm.num_learned), np.int64)
    np.add.at(counts, (cm.handcoded[free], cm.learned[free]), 1)
    joint = counts / max(counts.sum(), 1)
    ph, pl = joint.sum(1), joint.sum(0)
    h_h, h_l, h_joint = _entropy(ph), _entropy(pl), _entropy(joint.ravel())
    rows = counts.sum(1, keepdims=True)
    share = np.divide(counts, rows, out=np.zeros(counts.shape), where=rows > 0)
    splits = (share >= SPLIT_SHARE).sum(1)
    return Contingency(counts, h_h + h_l - h_joint, h_h, h_l, splits, float(cm.confidence[free].mean()))


def describe(c: int) -> str:
    """Hand-coded class -> the blocked neighbours, e.g. 5 -> 'N+E'; 0 -> 'none'."""
    names = [n for bit, n in enumerate("NSEW") if (c >> bit) & 1]
    return "+".join(names) if names else "none"


def contingency_csv(ct: Contingency) -> str:
    header = "handcoded,blocked," + ",".join(f"learned_{j}" for j in range(ct.counts.shape[1])) + ",cells,splits"
    lines = [header]
    for c in range(16):
        row = ",".join(str(int(v)) for v in ct.counts[c])
        lines.append(f"{c},{describe(c)},{row},{int(ct.counts[c].sum())},{int(ct.splits[c])}")
    return "\n".join(lines) + "\n"


def contingency_markdown(ct: Contingency, title: str = "") -> str:
    used = ct.counts.sum(0) > 0
    cols = np.flatnonzero(used)
    out = [f"## Learned class vs hand-coded c(s){': ' + title if title else ''}", "",
           f"Free cells of the evaluation maps: {int(ct.counts.sum()):,}. Mutual information "
           f"I(c(s); learned) = {ct.mutual_information:.3f} bits of H(c(s)) = {ct.handcoded_entropy:.3f} bits "
           f"(normalised {ct.mutual_information / ct.handcoded_entropy if ct.handcoded_entropy else 0:.3f}); "
           f"H(learned) = {ct.learned_entropy:.3f} bits; {int(used.sum())} of {ct.counts.shape[1]} learned classes "
           f"used (argmax); mean max p(c|s) {ct.mean_confidence:.3f}. Splits: learned classes holding >= "
           f"{SPLIT_SHARE:.0%} of a hand-coded class's cells.", "",
           "| c(s) | blocked | cells | splits | " + " | ".join(f"L{j}" for j in cols) + " |",
           "|---|---|---|---|" + "---|" * len(cols)]
    for c in range(16):
        n = int(ct.counts[c].sum())
        if n == 0:
            continue
        out.append(f"| {c} | {describe(c)} | {n:,} | {int(ct.splits[c])} | "
                   + " | ".join(str(int(ct.counts[c, j])) if ct.counts[c, j] else "" for j in cols) + " |")
    return "\n".join(out) + "\n"


def _order(counts: np.ndarray) -> np.ndarray:
    """Learned classes sorted by the hand-coded class they hold most of (then by size); unused ones last."""
    used = counts.sum(0)
    key = [(used[j] == 0, int(counts[:, j].argmax()), -int(used[j]), j) for j in range(counts.shape[1])]
    return np.array([k[-1] for k in sorted(key)])


def _draw_classes(ax, grid: np.ndarray, classes: np.ndarray, num: int, title: str) -> None:
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab20", 20)
    H, W = grid.shape
    rgb = cmap(classes % 20)[..., :3]
    rgb[grid != 0] = (0.19, 0.19, 0.19)
    ax.imshow(rgb, interpolation="nearest", origin="upper")
    for r in range(H):
        for c in range(W):
            if grid[r, c] == 0:
                ax.text(c, r, str(int(classes[r, c])), ha="center", va="center", fontsize=5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def plot_learned_classes(cm: ClassMaps, ct: Contingency, out: str | Path, maps: int = 4, title: str = "",
                         pdf: bool = False) -> list[Path]:
    n = min(maps, len(cm.maps))
    if n < 1:
        raise TransnetError("learned classes: the scenario set has no maps")
    order = _order(ct.counts)
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))  # learned class j is drawn as its rank in the heat map's order
    fig = new_figure(2.0 * n + 5.2, 4.8)
    left, right = fig.subfigures(1, 2, width_ratios=[2.0 * n, 5.2])
    axes = left.subplots(2, n, squeeze=False)
    for i in range(n):
        _draw_classes(axes[0, i], cm.maps[i], cm.handcoded[i], 16, f"map {i}: hand-coded c(s)")
        _draw_classes(axes[1, i], cm.maps[i], relabel[cm.learned[i]], cm.num_learned, f"map {i}: learned (argmax)")
    ax = right.subplots()
    used = ct.counts.sum(0) > 0
    cols = order[used[order]]
    share = ct.counts[:, cols] / np.maximum(ct.counts.sum(1, keepdims=True), 1)
    im = ax.imshow(share, cmap="viridis", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
    ax.set_yticks(range(16), [f"{c} {describe(c)}" for c in range(16)], fontsize=6)
    ax.set_xticks(range(len(cols)), [str(int(relabel[j])) for j in cols], fontsize=6)
    ax.set_xlabel("learned class (relabelled by dominant c(s))", fontsize=7)
    ax.set_ylabel("hand-coded c(s) (blocked neighbours)", fontsize=7)
    for r in range(16):
        for k, j in enumerate(cols):
            if ct.counts[r, j]:
                ax.text(k, r, str(int(ct.counts[r, j])), ha="center", va="center", fontsize=4,
                        color="white" if share[r, k] < 0.5 else "black")
    ax.set_title(f"free cells: share of each c(s) row\nI = {ct.mutual_information:.2f} of "
                 f"H(c(s)) = {ct.handcoded_entropy:.2f} bits; mean max p = {ct.mean_confidence:.2f}", fontsize=7)
    right.colorbar(im, ax=ax, shrink=0.6)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, out, pdf=pdf)


def run_learned_classes(checkpoint, scenarios, out, maps=4, title="", pdf=False, csv=None, md=None) -> list[Path]:
    cm = class_maps(checkpoint, scenarios)
    ct = contingency(cm)
    written = plot_learned_classes(cm, ct, out, maps=maps, title=title, pdf=pdf)
    if csv:
        atomic_write_text(csv, contingency_csv(ct))
        written.append(Path(csv))
    if md:
        atomic_write_text(md, contingency_markdown(ct, title))
        written.append(Path(md))
    return written
