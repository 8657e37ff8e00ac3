"""The training run's configuration (SPEC §5), as one dataclass saved next to every result.

``TrainConfig`` holds every fact that changes the trained weights. Runtime choices that should
not (threads, device, progress bar) live in ``RuntimeConfig`` and are recorded but not compared
when a run is resumed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from transnet.configs import dataclass_from_dict
from transnet.errors import TransnetError

MODEL_KINDS = ("qmdpnet", "transnet", "transnet_learned")
# transnet_learned's classifier settings (None: ModelConfig's default). Left out of ``to_dict`` while None, so the
# saved config.json of every other run (and its resume identity) is what it was before they existed.
LEARNED_FIELDS = ("learned_classes", "classifier_kernel", "classifier_hidden", "class_assignment", "infomax_weight")


@dataclass(frozen=True)
class TrainConfig:
    data: str  # dataset .npz (path as given; its sha256 identifies it)
    model: str  # "qmdpnet" | "transnet" | "transnet_learned"
    seed: int
    max_epochs: int = 2000  # SPEC Q5 (QN's default is 1000)
    snapshot_every: int = 50  # current weights after every N completed epochs (SPEC Q12)
    # network (forwarded to transnet.models.ModelConfig)
    exact_belief: bool = False  # SPEC Q1
    hidden: int = 150
    k_iterations: int | None = None  # None: 3*max(H, W), decided by the model
    max_feature: int | None = None  # None: 2 for V2 images (value 2 = open gate), else 1
    image_encoding: str = "raw"  # SPEC Q13: "raw" (one channel, LCI) | "onehot"
    learned_classes: int | None = None  # transnet_learned: |C| (default 16)
    classifier_kernel: int | None = None  # transnet_learned: k_c (default 3)
    classifier_hidden: int | None = None  # transnet_learned: h_c (default 32)
    class_assignment: str | None = None  # transnet_learned: soft (default) | straight_through | gumbel
    infomax_weight: float | None = None  # transnet_learned: weight of the anti-collapse term (default 0.01)
    # BPTT feed [QN datafeed.py]
    batch_size: int = 100  # number of streams
    bptt_steps: int = 4
    curriculum: tuple[int, ...] = (100,)  # lim_traj_len per stage; (4, 100) is QN README's recipe (SPEC Q4)
    train_fraction: float = 0.9  # first 90% of environments train, the rest validate
    # optimiser and schedule [QN train.py]
    lr: float = 1e-3
    rms_decay: float = 0.9
    rms_momentum: float = 0.0
    rms_epsilon: float = 1e-10
    clip_norm: float = 1.0
    lr_decay: float = 0.8
    patience_first: int = 30
    patience_rest: int = 5
    max_decays: int = 15

    def __post_init__(self) -> None:
        object.__setattr__(self, "curriculum", tuple(int(x) for x in self.curriculum))
        checks = [
            (self.model in MODEL_KINDS, f"model must be one of {list(MODEL_KINDS)}, got {self.model!r}"),
            (self.max_epochs >= 1, f"max_epochs must be >= 1, got {self.max_epochs}"),
            (self.snapshot_every >= 1, f"snapshot_every must be >= 1, got {self.snapshot_every}"),
            (self.hidden >= 1, f"hidden must be >= 1, got {self.hidden}"),
            (self.k_iterations is None or self.k_iterations >= 1,
             f"k_iterations must be >= 1, got {self.k_iterations}"),
            (self.max_feature in (None, 1, 2), f"max_feature must be 1 or 2, got {self.max_feature}"),
            (self.image_encoding in ("raw", "onehot"),
             f"image_encoding must be raw or onehot, got {self.image_encoding!r}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.bptt_steps >= 1, f"bptt_steps must be >= 1, got {self.bptt_steps}"),
            (len(self.curriculum) >= 1 and min(self.curriculum) >= 1,
             f"curriculum must be a non-empty list of trajectory-length limits >= 1, got {list(self.curriculum)}"),
            (0.0 < self.train_fraction < 1.0, f"train_fraction must be in (0, 1), got {self.train_fraction}"),
            (self.lr > 0 and 0 < self.lr_decay <= 1, "lr must be > 0 and lr_decay in (0, 1]"),
            (0 <= self.rms_decay < 1 and self.rms_momentum >= 0 and self.rms_epsilon > 0, "bad RMSProp parameters"),
            (self.clip_norm > 0, f"clip_norm must be > 0, got {self.clip_norm}"),
            (min(self.patience_first, self.patience_rest, self.max_decays) >= 0,
             "patience_first, patience_rest and max_decays must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise TransnetError(f"training config: {message}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["curriculum"] = list(self.curriculum)
        for name in LEARNED_FIELDS:
            if d[name] is None:
                del d[name]
        return d

    def learned_options(self) -> dict:
        """The transnet_learned settings given (ModelConfig keyword arguments)."""
        if self.model != "transnet_learned":
            given = [name for name in LEARNED_FIELDS if getattr(self, name) is not None]
            if given:
                raise TransnetError(f"training config: {', '.join(given)} only apply to model transnet_learned")
            return {}
        return {name: getattr(self, name) for name in LEARNED_FIELDS if getattr(self, name) is not None}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<config>") -> "TrainConfig":
        return dataclass_from_dict(cls, d, source, "training config")


@dataclass(frozen=True)
class RuntimeConfig:
    """Choices that do not change the result on a given machine (recorded, never compared)."""

    threads: int | None = None
    device: str = "auto"  # auto | cpu | cuda
    progress: bool = True

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise TransnetError(f"--threads must be >= 1, got {self.threads}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise TransnetError(f"--device must be auto, cpu or cuda, got {self.device!r}")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def run_record(cfg: TrainConfig, model_config: dict, data_sha256: str, runtime: RuntimeConfig,
               device: str) -> dict:
    """The JSON written as ``config.json``: everything needed to rerun, plus what it ran on."""
    return {
        "train": cfg.to_dict(),
        "model_config": model_config,
        "data_sha256": data_sha256,
        "runtime": {**dataclasses.asdict(runtime), "resolved_device": device},
        "format": 1,
    }


def identity(record: dict) -> dict:
    """The part of a run record that must match for a resume (the data path may differ)."""
    train = {k: v for k, v in record["train"].items() if k != "data"}
    return {"train": train, "model_config": record["model_config"], "data_sha256": record["data_sha256"]}


def first_difference(a: dict, b: dict, prefix: str = "") -> str | None:
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, "<missing>"), b.get(key, "<missing>")
        if isinstance(va, dict) and isinstance(vb, dict):
            diff = first_difference(va, vb, f"{prefix}{key}.")
            if diff:
                return diff
        elif va != vb:
            return f"{prefix}{key}: {json.dumps(va)} vs {json.dumps(vb)}"
    return None


def read_run_record(path: str | Path) -> dict:
    path = Path(path)
    try:
        record = json.loads(path.read_text())
        record["train"]  # noqa: B018 - presence check
    except FileNotFoundError:
        raise TransnetError(f"{path}: file not found") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise TransnetError(f"{path}: not a training config.json ({exc!r})") from None
    return record
