"""``ModelConfig``: every fact that fixes the shape of a network (saved in each checkpoint).

The two networks differ only in ``kind``: QMDP-Net has one transition kernel per action,
TransNet one per (action, state class), with |C| = (max_feature + 1)^4 classes (SPEC §4.2).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from transnet.configs import dataclass_from_dict
from transnet.errors import TransnetError

KINDS = ("qmdpnet", "transnet")
IMAGE_ENCODINGS = ("raw", "onehot")


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "qmdpnet"  # "qmdpnet" | "transnet"
    num_actions: int = 5
    num_obs_channels: int = 17  # width of f_Z and f_O; hard-coded 17 in QN (SPEC Q14: 82 in LCI's V2 header)
    hidden: int = 150  # channels of the first f_R and f_Z layers
    max_feature: int = 1  # M, the largest image value: |C| = (M+1)^4 (1: binary maps, 2: V2 images)
    exact_belief: bool = False  # SPEC Q1: class read at the source cell instead of the destination
    k_iterations: int | None = None  # value-iteration steps; None: 3*max(H, W)
    image_encoding: str = "raw"  # SPEC Q13: image as one channel ("raw") or M+1 one-hot channels ("onehot")

    def __post_init__(self) -> None:
        checks = [
            (self.kind in KINDS, f"kind must be one of {list(KINDS)}, got {self.kind!r}"),
            (self.num_actions >= 1, f"num_actions must be >= 1, got {self.num_actions}"),
            (self.num_obs_channels >= 1, f"num_obs_channels must be >= 1, got {self.num_obs_channels}"),
            (self.hidden >= 1, f"hidden must be >= 1, got {self.hidden}"),
            (self.max_feature >= 1, f"max_feature must be >= 1, got {self.max_feature}"),
            (self.k_iterations is None or self.k_iterations >= 1,
             f"k_iterations must be None or >= 1, got {self.k_iterations}"),
            (self.image_encoding in IMAGE_ENCODINGS,
             f"image_encoding must be one of {list(IMAGE_ENCODINGS)}, got {self.image_encoding!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise TransnetError(f"model config: {message}")

    @property
    def num_classes(self) -> int:
        """|C|: 1 for QMDP-Net (one kernel per action), (M+1)^4 for TransNet."""
        return (self.max_feature + 1) ** 4 if self.kind == "transnet" else 1

    @property
    def image_channels(self) -> int:
        """Input channels the image contributes to f_R and f_Z."""
        return self.max_feature + 1 if self.image_encoding == "onehot" else 1

    def k_for(self, height: int, width: int) -> int:
        """Default number of value-iteration steps for an H x W grid."""
        return self.k_iterations if self.k_iterations is not None else 3 * max(height, width)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<model_config>") -> "ModelConfig":
        return dataclass_from_dict(cls, d, source, "model config")
