"""The transition model: the ONLY part in which QMDP-Net and TransNet differ (SPEC §4.1, §4.2).

Both networks learn 3x3 kernels, softmax-normalised over their 9 taps. QMDP-Net has one kernel per
action, used at every cell. TransNet has one per (action, state class), and a cell uses the kernel
of its class c(s), computed from the map image. QMDP-Net is simply the case |C| = 1 with every cell
in class 0, so planner and filter code never ask which network they are running.

Kernel tables. The logits are stored as the QMDP-Net authors stored theirs: a (9, A*|C|) matrix,
channel a*|C| + c, tap n <-> kernel position (n // 3, n % 3), i.e. row/column offset
(n // 3 - 1, n % 3 - 1). ``table()`` turns them into probabilities laid out (|C|, A, 9).

Speed. The paper convolves every cell with all A*|C| kernels and masks with the class one-hot. We
gather instead: the class map says which kernel each cell needs, so each cell is combined with its
own 9 taps only (``neighbourhoods`` + a per-cell kernel), |C| times less work than conv-then-mask.

Shapes (batch first at this boundary): image/belief (B, H, W); classes (B, H, W) long;
action (B,) long; tables (|C|, A, 9).
"""

from __future__ import annotations

import torch
from torch import nn

from transnet.errors import TransnetError

# tap n <-> (row offset, column offset); the order is the authors' reshape([3, 3, 1, A]) order
TAP_OFFSETS = tuple((n // 3 - 1, n % 3 - 1) for n in range(9))


def _neighbour_index_cpu(height: int, width: int, mirrored: bool) -> torch.Tensor:
    """(9, H*W) long: for tap n and cell p, the linear index of the cell p + offset_n (p - offset_n when
    ``mirrored``), or H*W when that cell is outside the grid (a zero row/column appended by the caller)."""
    r = torch.arange(height).view(1, height, 1)
    c = torch.arange(width).view(1, 1, width)
    dr = torch.tensor([o[0] for o in TAP_OFFSETS]).view(9, 1, 1)
    dc = torch.tensor([o[1] for o in TAP_OFFSETS]).view(9, 1, 1)
    if mirrored:
        dr, dc = -dr, -dc
    rr, cc = r + dr, c + dc
    inside = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
    idx = torch.where(inside, rr * width + cc, torch.full_like(rr * cc, height * width))
    return idx.reshape(9, height * width).contiguous()


_DEVICE_CACHE: dict[tuple, torch.Tensor] = {}


def neighbour_index(height: int, width: int, device: torch.device, mirrored: bool = False) -> torch.Tensor:
    """Cached ``_neighbour_index_cpu`` on ``device`` (see there)."""
    key = (height, width, str(device), mirrored)
    idx = _DEVICE_CACHE.get(key)
    if idx is None:
        # a normal tensor even when first asked for under inference_mode, so autograd may use it later
        with torch.inference_mode(False):
            idx = _neighbour_index_cpu(height, width, mirrored).to(device)
        if len(_DEVICE_CACHE) > 256:
            _DEVICE_CACHE.clear()
        _DEVICE_CACHE[key] = idx
    return idx


def neighbourhoods(x: torch.Tensor) -> torch.Tensor:
    """Zero-padded 3x3 neighbourhoods: x (B, ..., H, W) -> (B, ..., 9, H*W), out[..., n, p] = x at p + offset_n.

    This is the im2col of a cross-correlation with zero padding 1 (TF 'SAME'), done as one gather.
    """
    *lead, height, width = x.shape
    flat = x.reshape(*lead, height * width)
    flat = torch.cat([flat, flat.new_zeros(*lead, 1)], dim=-1)  # index H*W reads this zero
    idx = neighbour_index(height, width, x.device).view(-1)
    return flat.index_select(-1, idx).view(*lead, 9, height * width)


def class_map(image: torch.Tensor, max_feature: int) -> torch.Tensor:
    """TransNet's state classes [P §3.1]: image (B, H, W) with integer values 0..M -> (B, H, W) long.

    c(s) = f_N + (M+1) f_S + (M+1)^2 f_E + (M+1)^3 f_W, the f's being the image values of the north,
    south, east and west neighbours of s; out-of-grid neighbours count as 1 (an obstacle).
    """
    if image.dim() != 3:
        raise TransnetError(f"class map: expected an image batch (B, H, W), got shape {tuple(image.shape)}")
    if image.numel():
        lo, hi = float(image.min()), float(image.max())
        if lo < 0 or hi > max_feature or not bool(torch.all(image == image.round())):
            raise TransnetError(f"class map: image values must be integers in [0, {max_feature}] (max_feature), "
                                f"got values in [{lo:g}, {hi:g}]")
    height, width = image.shape[-2:]
    padded = nn.functional.pad(image.round().long(), (1, 1, 1, 1), value=1)
    north = padded[:, 0:height, 1:width + 1]
    south = padded[:, 2:height + 2, 1:width + 1]
    east = padded[:, 1:height + 1, 2:width + 2]
    west = padded[:, 1:height + 1, 0:width]
    m1 = max_feature + 1
    return north + m1 * south + m1 ** 2 * east + m1 ** 3 * west


class TransitionModel(nn.Module):
    """Planner and filter transition kernels, one per (action, class); |C| = 1 is QMDP-Net.

    Parameters (trainable): ``planner_logits`` and ``filter_logits``, each (9, A*|C|); the planner and the
    filter do not share kernels [QN]. ``classes(image)`` gives the class of every cell.
    """

    def __init__(self, num_actions: int, num_classes: int, max_feature: int):
        super().__init__()
        self.num_actions = num_actions
        self.num_classes = num_classes
        self.max_feature = max_feature
        self.planner_logits = nn.Parameter(torch.empty(9, num_actions * num_classes))
        self.filter_logits = nn.Parameter(torch.empty(9, num_actions * num_classes))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        # SPEC §4.3: truncated normal, mean 1/9, std 1/90, redrawn beyond 2 std
        for p in (self.planner_logits, self.filter_logits):
            nn.init.trunc_normal_(p, mean=1 / 9, std=1 / 90, a=1 / 9 - 2 / 90, b=1 / 9 + 2 / 90, generator=generator)

    def classes(self, image: torch.Tensor) -> torch.Tensor:
        """(B, H, W) image -> (B, H, W) long class index (all zeros when |C| = 1)."""
        if self.num_classes == 1:
            return torch.zeros(image.shape, dtype=torch.long, device=image.device)
        return class_map(image, self.max_feature)

    def _table(self, logits: torch.Tensor) -> torch.Tensor:
        probs = torch.softmax(logits, dim=0)  # over the 9 taps of each (a, c) channel
        return probs.view(9, self.num_actions, self.num_classes).permute(2, 1, 0)

    def planner_table(self) -> torch.Tensor:
        """(|C|, A, 9) planner kernels; Q(s, a) += sum_n table[c(s), a, n] * V(s + offset_n)."""
        return self._table(self.planner_logits)

    def filter_table(self) -> torch.Tensor:
        """(|C|, A, 9) filter kernels; see ``predict`` for how a tap is read."""
        return self._table(self.filter_logits)


def selected_kernels(table: torch.Tensor, classes: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The kernel of each cell for its episode's action: table (C, A, 9), classes (B, P), action (B,)
    -> (B, 9, P)."""
    num_classes, num_actions, _ = table.shape
    batch, cells = classes.shape
    if num_classes == 1:  # one kernel per episode: no per-cell gather needed
        return table[0].index_select(0, action).unsqueeze(-1).expand(batch, 9, cells)
    rows = classes * num_actions + action.view(-1, 1)  # (B, P) row of the flattened (C*A, 9) table
    flat = table.reshape(num_classes * num_actions, 9).t()  # (9, C*A)
    return flat.index_select(1, rows.reshape(-1)).view(9, batch, cells).transpose(0, 1)


def predict(table: torch.Tensor, classes: torch.Tensor, belief: torch.Tensor, action: torch.Tensor,
            exact: bool = False) -> torch.Tensor:
    """Belief prediction b' = f_T^F(b)[a] (SPEC §4.1/§4.2): belief (B, H, W) -> (B, H, W), unnormalised.

    Paper-literal (default): b'(s) = sum_n K_{a, c(s)}[n] * b(s + offset_n), the class read at the
    convolution's output (destination) cell. ``exact``: b'(s') = sum_n K_{a, c(s)}[n] * b(s) with
    s = s' + offset_n, the class read at the source cell, so each kernel is an outgoing distribution.
    Both equal QMDP-Net's f_T(b)[a] when every cell has the same class.
    """
    batch, height, width = belief.shape
    cells = height * width
    kern = selected_kernels(table, classes.reshape(batch, cells), action)  # (B, 9, P)
    if not exact:
        return (kern * neighbourhoods(belief)).sum(1).view(batch, height, width)
    # source-side weighting, then each tap n moves mass from s = s' + offset_n to s'
    moved = kern * belief.reshape(batch, 1, cells)  # (B, 9, P): mass leaving each source via tap n
    flat = torch.cat([moved.reshape(batch, 9 * cells), moved.new_zeros(batch, 1)], dim=1)
    idx = neighbour_index(height, width, belief.device)  # (9, P): source cell of destination p, tap n
    taps = torch.arange(9, device=belief.device).view(9, 1) * cells
    gather = torch.where(idx == cells, torch.full_like(idx, 9 * cells), idx + taps).view(-1)
    return flat.index_select(1, gather).view(batch, 9, cells).sum(1).view(batch, height, width)
