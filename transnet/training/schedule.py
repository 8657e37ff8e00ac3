"""Patience-based learning-rate decay and stopping [QN train.py], as a small pure state machine.

After every epoch, ``update(valid_loss)``:
- the epoch *improves* if its validation loss is strictly below every earlier one (QN takes the
  argmin of all losses, so a tie is not an improvement); the first epoch always improves;
- otherwise the count of epochs without improvement grows; once it *exceeds* the patience,
  training stops if ``max_decays`` decays have already happened, else the caller restores the best
  weights (keeping the optimiser state), the learning rate becomes ``lr0 * decay**n_decays``,
  the patience becomes ``patience_rest`` and the count restarts at 0.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Decision:
    improved: bool  # save the best checkpoint now
    decay: bool  # restore the best weights and switch to ``lr``
    stop: bool  # training is over (restore the best weights)
    lr: float  # learning rate for the next epoch


@dataclass
class PlateauSchedule:
    lr0: float = 1e-3
    decay: float = 0.8
    patience_first: int = 30
    patience_rest: int = 5
    max_decays: int = 15
    # state
    epochs_seen: int = 0
    best_loss: float = math.inf
    best_epoch: int = -1  # 1-based number of the best epoch (-1: none yet)
    since_best: int = 0
    n_decays: int = 0
    patience: int = -1  # -1: not started (patience_first)
    stopped: bool = False

    def __post_init__(self) -> None:
        if self.patience < 0:
            self.patience = self.patience_first

    @property
    def lr(self) -> float:
        return self.lr0 * self.decay ** self.n_decays

    def update(self, valid_loss: float) -> Decision:
        if self.stopped:
            raise RuntimeError("schedule already stopped")
        self.epochs_seen += 1
        improved = self.epochs_seen == 1 or valid_loss < self.best_loss
        decay = stop = False
        if improved:
            self.best_loss, self.best_epoch, self.since_best = float(valid_loss), self.epochs_seen, 0
        else:
            self.since_best += 1
        if self.since_best > self.patience:
            if self.n_decays >= self.max_decays:
                stop = self.stopped = True
            else:
                decay = True
                self.n_decays += 1
                self.since_best = 0
                self.patience = self.patience_rest
        return Decision(improved=improved, decay=decay, stop=stop, lr=self.lr)

    def state_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_state_dict(cls, state: dict) -> "PlateauSchedule":
        return cls(**state)
