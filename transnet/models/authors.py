"""Load the QMDP-Net authors' released weights (``grid10_det_weights.npz``, TF variable names) onto our QMDP-Net.

The npz holds QN's 16 trainable TF1 variables as float32 (8,183 numbers); conventions from
``qmdpnet_reference/README.md``:

* conv kernels are [kh, kw, in, out] (TF NHWC, cross-correlation, 'SAME' zero padding) -> our
  [out, in, kh, kw]; FC weights are [in, out] (y = x W + b) -> our [out, in];
* ``w_T_conv`` [9, A] are the logits of the 3x3 kernels, tap n = (n // 3, n % 3): exactly our layout.

Usage: ``net = load_authors_npz("../shared/qmdpnet_reference/grid10_det_weights.npz")``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from transnet.errors import TransnetError
from transnet.io import load_npz
from transnet.models.config import ModelConfig
from transnet.models.network import PlannerFilterNet, build_model

# TF name -> (our parameter, TF shape, layout conversion)
_CONV = "conv"  # [kh, kw, in, out] -> [out, in, kh, kw]
_FC = "fc"  # [in, out] -> [out, in]
_SAME = "same"
AUTHORS_VARIABLES: dict[str, tuple[str, tuple[int, ...], str]] = {
    "planner/w_R_conv_0": ("f_r.conv0.weight", (3, 3, 2, 150), _CONV),
    "planner/b_R_conv_0": ("f_r.conv0.bias", (150,), _SAME),
    "planner/w_R_conv_1": ("f_r.conv1.weight", (1, 1, 150, 5), _CONV),
    "planner/b_R_conv_1": ("f_r.conv1.bias", (5,), _SAME),
    "planner/w_T_conv": ("transition.planner_logits", (9, 5), _SAME),
    "planner/w_pi_fc_0": ("f_pi.weight", (5, 5), _FC),
    "planner/b_pi_fc_0": ("f_pi.bias", (5,), _SAME),
    "filter/w_T_conv": ("transition.filter_logits", (9, 5), _SAME),
    "filter/w_Z_conv_0": ("f_z.conv0.weight", (3, 3, 1, 150), _CONV),
    "filter/b_Z_conv_0": ("f_z.conv0.bias", (150,), _SAME),
    "filter/w_Z_conv_1": ("f_z.conv1.weight", (1, 1, 150, 17), _CONV),
    "filter/b_Z_conv_1": ("f_z.conv1.bias", (17,), _SAME),
    "filter/w_O_fc_0": ("f_o.fc0.weight", (4, 17), _FC),
    "filter/b_O_fc_0": ("f_o.fc0.bias", (17,), _SAME),
    "filter/w_O_fc_1": ("f_o.fc1.weight", (17, 17), _FC),
    "filter/b_O_fc_1": ("f_o.fc1.bias", (17,), _SAME),
}

# the only architecture the released weights fit
AUTHORS_CONFIG = ModelConfig(kind="qmdpnet", num_actions=5, num_obs_channels=17, hidden=150)


def authors_state_dict(arrays: dict[str, np.ndarray], source: str = "<authors npz>") -> dict[str, torch.Tensor]:
    """TF variables (name -> array) -> our state_dict (float32 tensors). One-line error on any mismatch."""
    missing = [name for name in AUTHORS_VARIABLES if name not in arrays]
    if missing:
        raise TransnetError(f"{source}: missing QMDP-Net variables {missing}")
    state = {}
    for name, (ours, shape, layout) in AUTHORS_VARIABLES.items():
        value = np.asarray(arrays[name])
        if value.shape != shape or not np.issubdtype(value.dtype, np.floating):
            raise TransnetError(f"{source}: variable {name!r} has shape {value.shape} dtype {value.dtype}; "
                                f"expected float {shape}")
        t = torch.from_numpy(np.array(value, dtype=np.float32))
        if layout == _CONV:
            t = t.permute(3, 2, 0, 1)
        elif layout == _FC:
            t = t.t()
        state[ours] = t.contiguous()
    return state


def load_authors_npz(path: str | Path) -> PlannerFilterNet:
    """The authors' grid10 QMDP-Net (K defaults to 3*max(H, W), i.e. 30 on 10x10), on the CPU, float32."""
    arrays = load_npz(path, required=list(AUTHORS_VARIABLES))
    net = build_model(AUTHORS_CONFIG, seed=0)
    net.load_state_dict(authors_state_dict(arrays, str(path)))
    return net
