"""Learning curves: training/validation loss and the learning-rate schedule of training runs, overlaid.

Input: training run directories as written by ``python -m transnet train`` (docs/ARCHITECTURE.md):
``DIR/log.csv`` with one row per completed epoch (the first is 1) and columns ``epoch, seconds, train_loss,
valid_loss, lr, decays, best_epoch`` (``lr``/``decays``: the values the epoch ran with; extra columns are
ignored); ``DIR/snapshots/epoch_NNNN.pt`` for the snapshots. One figure per domain overlays the runs
(QMDP-Net and TransNet): top panel losses (validation solid, training dashed; snapshots as dots on the
validation curve, the best epoch as a star), bottom panel the learning rate (log scale) with a dotted
vertical line at every decay.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.ticker import MaxNLocator

from transnet.errors import TransnetError
from transnet.figures.style import colour_of, name_of, new_figure, save_figure

LOG_COLUMNS = ("epoch", "seconds", "train_loss", "valid_loss", "lr", "decays", "best_epoch")
_SNAPSHOT = re.compile(r"epoch_(\d+)\.pt$")


@dataclass
class RunLog:
    """One training run's log; every array is (E,) over the logged epochs, in file order."""

    label: str  # "qmdpnet" | "transnet" | any legend text
    epoch: np.ndarray
    seconds: np.ndarray
    train_loss: np.ndarray
    valid_loss: np.ndarray
    lr: np.ndarray
    decays: np.ndarray
    best_epoch: int  # the last row's best_epoch: the epoch of the converged (restored) weights
    snapshots: np.ndarray  # epochs that have a snapshot file

    @property
    def decay_epochs(self) -> np.ndarray:
        """Epochs after which the learning rate was decayed (the decay counter went up)."""
        up = np.flatnonzero(np.diff(self.decays) > 0) + 1
        return self.epoch[up]


def run_label(run_dir: Path) -> str:
    """The network kind from ``run_dir/config.json`` (written by the trainer), else the directory name."""
    try:
        return str(json.loads((run_dir / "config.json").read_text())["model_config"]["kind"])
    except (OSError, ValueError, KeyError, TypeError):
        return run_dir.name


def read_log(run_dir: str | Path, label: str | None = None) -> RunLog:
    """Read ``run_dir/log.csv`` (and list ``run_dir/snapshots``); one-line error on a malformed log.

    ``label`` (legend and colour) defaults to the run's network kind.
    """
    run_dir = Path(run_dir)
    label = label or run_label(run_dir)
    path = run_dir / "log.csv"
    if not path.is_file():
        raise TransnetError(f"{path}: training log not found")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in LOG_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise TransnetError(f"{path}: missing columns {missing}; expected {list(LOG_COLUMNS)}")
        rows = list(reader)
    if not rows:
        raise TransnetError(f"{path}: no epochs logged")
    cols = {}
    for c in LOG_COLUMNS:
        try:
            cols[c] = np.array([float(r[c]) if r[c] not in ("", None) else math.nan for r in rows])
        except ValueError:
            raise TransnetError(f"{path}: column {c!r} is not numeric") from None
    snaps = sorted(int(m.group(1)) for p in (run_dir / "snapshots").glob("epoch_*.pt")
                   if (m := _SNAPSHOT.search(p.name)))
    return RunLog(
        label=label,
        epoch=cols["epoch"].astype(np.int64),
        seconds=cols["seconds"],
        train_loss=cols["train_loss"],
        valid_loss=cols["valid_loss"],
        lr=cols["lr"],
        decays=np.nan_to_num(cols["decays"]).astype(np.int64),
        best_epoch=int(cols["best_epoch"][-1]),
        snapshots=np.array(snaps, dtype=np.int64),
    )


def plot_curves(runs: list[RunLog], out: str | Path, title: str = "", x: str = "epoch",
                pdf: bool = False, log_loss: bool = True) -> list[Path]:
    """Draw ``runs`` overlaid; ``x`` is "epoch" or "seconds" (cumulative training wall-clock)."""
    if not runs:
        raise TransnetError("curves: no training runs given")
    if x not in ("epoch", "seconds"):
        raise TransnetError(f"curves: x must be 'epoch' or 'seconds', got {x!r}")
    fig = new_figure(7.0, 5.0)
    ax_loss, ax_lr = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1.0))
    for i, run in enumerate(runs):
        colour, name = colour_of(run.label, i), name_of(run.label)
        xs = run.epoch if x == "epoch" else run.seconds
        at = {e: j for j, e in enumerate(run.epoch)}  # epoch -> row, to place markers on the curve
        ax_loss.plot(xs, run.valid_loss, color=colour, lw=1.4, label=f"{name} validation")
        ax_loss.plot(xs, run.train_loss, color=colour, lw=1.0, ls="--", alpha=0.8, label=f"{name} training")
        snap_rows = [at[e] for e in run.snapshots if e in at]
        if snap_rows:
            ax_loss.plot(xs[snap_rows], run.valid_loss[snap_rows], ls="none", marker="o", ms=3.5,
                         color=colour, label=f"{name} snapshots")
        if run.best_epoch in at:
            j = at[run.best_epoch]
            ax_loss.plot([xs[j]], [run.valid_loss[j]], ls="none", marker="*", ms=11, mec="black", mew=0.6,
                         color=colour, label=f"{name} best (epoch {run.best_epoch})")
        ax_lr.step(xs, run.lr, where="post", color=colour, lw=1.2, label=name)
        for e in run.decay_epochs:
            ax_lr.axvline(xs[at[e]], color=colour, lw=0.6, ls=":", alpha=0.8)
    if log_loss and all(np.nanmin(np.r_[r.train_loss, r.valid_loss]) > 0 for r in runs):
        ax_loss.set_yscale("log")
    ax_loss.set_ylabel("cross-entropy loss")
    ax_loss.legend(fontsize=6.5, ncol=2, loc="upper right")
    ax_loss.grid(alpha=0.3)
    if title:
        ax_loss.set_title(title, fontsize=10)
    if all(np.nanmin(r.lr) > 0 for r in runs):
        ax_lr.set_yscale("log")
    ax_lr.set_ylabel("learning rate")
    ax_lr.set_xlabel("epoch" if x == "epoch" else "training time (s)")
    if x == "epoch":
        ax_lr.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_lr.grid(alpha=0.3)
    ax_lr.legend(fontsize=6.5, loc="lower left")
    return save_figure(fig, out, pdf=pdf)
