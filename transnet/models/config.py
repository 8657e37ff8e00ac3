"""``ModelConfig``: every fact that fixes the shape of a network (saved in each checkpoint).

The networks differ only in ``kind``: QMDP-Net has one transition kernel per action,
TransNet one per (action, state class), with |C| = (max_feature + 1)^4 classes (SPEC §4.2), and
``transnet_learned`` (beyond the paper, its §3.1 proposal) |C| = ``learned_classes`` kernels per action,
mixed per cell by a small CNN classifier on the map (``transition.LearnedTransitionModel``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from transnet.configs import dataclass_from_dict
from transnet.errors import TransnetError

KINDS = ("qmdpnet", "transnet", "transnet_learned")
IMAGE_ENCODINGS = ("raw", "onehot")
ASSIGNMENTS = ("soft", "straight_through", "gumbel")
# fields only a transnet_learned network has: left out of other kinds' ``to_dict`` so that their saved
# model_config (and with it the resume identity of existing runs) is what it was before this kind existed
LEARNED_FIELDS = ("learned_classes", "classifier_kernel", "classifier_hidden", "class_assignment", "infomax_weight")


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "qmdpnet"  # "qmdpnet" | "transnet" | "transnet_learned"
    num_actions: int = 5
    num_obs_channels: int = 17  # width of f_Z and f_O; hard-coded 17 in QN (SPEC Q14: 82 in LCI's V2 header)
    hidden: int = 150  # channels of the first f_R and f_Z layers
    max_feature: int = 1  # M, the largest image value: |C| = (M+1)^4 (1: binary maps, 2: V2 images)
    exact_belief: bool = False  # SPEC Q1: class read at the source cell instead of the destination
    k_iterations: int | None = None  # value-iteration steps; None: 3*max(H, W)
    image_encoding: str = "raw"  # SPEC Q13: image as one channel ("raw") or M+1 one-hot channels ("onehot")
    # transnet_learned only (see LEARNED_FIELDS): |C|, the classifier's k_c x k_c conv, its h_c hidden units, and
    # how p(c|s) mixes the kernels: "soft" (sum_c p(c|s) K[a, c]), "straight_through" (argmax one-hot forward,
    # softmax gradient) or "gumbel" (straight-through Gumbel-softmax while training, argmax in eval); and the weight
    # of the information-maximisation term that keeps the classes from collapsing into one (transition.py)
    learned_classes: int = 16
    classifier_kernel: int = 3
    classifier_hidden: int = 32
    class_assignment: str = "soft"
    infomax_weight: float = 0.01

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
            (self.learned_classes >= 1, f"learned_classes must be >= 1, got {self.learned_classes}"),
            (self.classifier_kernel >= 1 and self.classifier_kernel % 2 == 1,
             f"classifier_kernel must be an odd number >= 1, got {self.classifier_kernel}"),
            (self.classifier_hidden >= 1, f"classifier_hidden must be >= 1, got {self.classifier_hidden}"),
            (self.class_assignment in ASSIGNMENTS,
             f"class_assignment must be one of {list(ASSIGNMENTS)}, got {self.class_assignment!r}"),
            (self.infomax_weight >= 0, f"infomax_weight must be >= 0, got {self.infomax_weight}"),
        ]
        for ok, message in checks:
            if not ok:
                raise TransnetError(f"model config: {message}")

    @property
    def num_classes(self) -> int:
        """|C|: 1 for QMDP-Net (one kernel per action), (M+1)^4 for TransNet, ``learned_classes`` for
        transnet_learned."""
        if self.kind == "transnet_learned":
            return self.learned_classes
        return (self.max_feature + 1) ** 4 if self.kind == "transnet" else 1

    @property
    def image_channels(self) -> int:
        """Input channels the image contributes to f_R and f_Z."""
        return self.max_feature + 1 if self.image_encoding == "onehot" else 1

    def k_for(self, height: int, width: int) -> int:
        """Default number of value-iteration steps for an H x W grid."""
        return self.k_iterations if self.k_iterations is not None else 3 * max(height, width)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if self.kind != "transnet_learned":
            for name in LEARNED_FIELDS:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "<model_config>") -> "ModelConfig":
        return dataclass_from_dict(cls, d, source, "model config")
