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

Beyond the paper: ``LearnedTransitionModel`` (``transnet_learned``) replaces the hand-coded c(s) by a
small CNN, the paper's own proposal (§3.1). Each cell gets p(c|s) over |C| learned classes and uses the
mixed kernel sum_c p(c|s) K[a, c]. The mixing is done once per distinct classifier input patch of the
batch, so it hands value iteration and the filter a (U, A, 9) table and a (B, H, W) index into it: the
same "table + per-cell class" interface as TransNet (U ~ 300 distinct 3x3 patches on 10x10 grids, where
TransNet has |C| = 16), and planner and filter run unchanged. Every module has ``kernels(image)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from transnet.errors import TransnetError
from transnet.models.backend import cpu_kernels, use_fused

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
    if image.numel() and use_fused(image):  # one pass instead of ~12 tensor ops (same integers)
        ok, classes = cpu_kernels().class_map(image.detach().contiguous().numpy(), int(max_feature))
        if ok:
            return torch.from_numpy(classes)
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

    def kernels(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What planner and filter read: (classes (B, H, W) long, planner table (C, A, 9), filter table (C, A, 9));
        the kernel of cell s for action a is table[classes[s], a]."""
        return self.classes(image), self.planner_table(), self.filter_table()


class _StraightThrough(torch.autograd.Function):
    """Forward: the hard one-hot (exactly, so a hard assignment reproduces a per-class kernel bit for bit);
    backward: the gradient goes to the soft probabilities as if they had been used."""

    @staticmethod
    def forward(ctx, soft, hard):
        return hard

    @staticmethod
    def backward(ctx, grad):
        return grad, None


class _AuxiliaryLoss(torch.autograd.Function):
    """Identity on ``x`` whose backward also sends gradient 1 into the scalar ``aux``: ``aux`` is added to whatever
    loss ``x`` feeds, without the trainer knowing (the logged training loss is the imitation loss alone)."""

    @staticmethod
    def forward(ctx, x, aux):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return grad, torch.ones((), dtype=grad.dtype, device=grad.device)


def _entropy(p: torch.Tensor) -> torch.Tensor:
    return -(p * torch.log(p.clamp_min(1e-12))).sum(-1)


class LearnedTransitionModel(nn.Module):
    """TransNet with a learned state classifier (``transnet_learned``; the paper's §3.1 proposal, beyond it).

    Classifier: a k_c x k_c convolution of the map image (h_c units, ReLU) and a per-cell (1x1) layer to |C|
    logits, softmax -> p(c|s). Out-of-grid cells read 1 (an obstacle), as in ``class_map``, so a 3x3
    classifier sees exactly what c(s) is computed from (and more: the diagonal neighbours and the cell).
    Kernels: ``planner_logits`` / ``filter_logits`` (9, A*|C|) as in ``TransitionModel``; a cell's kernel is
    sum_c w(c|s) K[a, c] with w = p (``class_assignment`` "soft"), the one-hot of argmax p with the softmax's
    gradient ("straight_through"), or straight-through Gumbel-softmax samples while training and the argmax
    in eval ("gumbel"; one draw per distinct patch and step, from torch's global generator).

    Collapse and the information-maximisation term. Trained on imitation alone, every assignment collapses to one
    class everywhere (measured on Grid 10x10 S: all cells in one class by epoch 50, i.e. QMDP-Net with extra
    weights): the class kernels start nearly equal, whichever fits the average cell best attracts every cell and
    then alone gets trained. While training, ``infomax_weight`` * (mean_s H(p(.|s)) - H(mean_s p(.|s))) over the
    batch's cells is added to the loss (regularised information maximisation, Krause et al. 2010): confident
    per-cell assignments that use the classes evenly, i.e. maximal mutual information between cell and class. It
    reaches the classifier only (through ``_AuxiliaryLoss`` on the planner table; ``last_infomax`` holds its value).

    Parameters: k_c^2 h_c + h_c (conv) + h_c |C| + |C| (per-cell layer) + 2 * 9 A |C| (planner and filter
    kernels). Names: ``transition.planner_logits``, ``transition.filter_logits``,
    ``transition.classifier.conv0/conv1`` (PyTorch conv layouts).
    """

    def __init__(self, num_actions: int, num_classes: int, max_feature: int, kernel: int = 3, hidden: int = 32,
                 assignment: str = "soft", infomax_weight: float = 0.0):
        super().__init__()
        if kernel < 1 or kernel % 2 == 0:
            raise TransnetError(f"learned classifier: kernel must be odd and >= 1, got {kernel}")
        self.num_actions = num_actions
        self.num_classes = num_classes
        self.max_feature = max_feature
        self.kernel_size = kernel
        self.assignment = assignment
        self.infomax_weight = float(infomax_weight)
        self.last_infomax: torch.Tensor | None = None
        self.planner_logits = nn.Parameter(torch.empty(9, num_actions * num_classes))
        self.filter_logits = nn.Parameter(torch.empty(9, num_actions * num_classes))
        self.classifier = nn.Module()
        self.classifier.conv0 = nn.Conv2d(1, hidden, kernel)
        self.classifier.conv1 = nn.Conv2d(hidden, num_classes, 1)
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        # kernels as TransNet's (SPEC §4.3); classifier layers as every other layer (truncated normal with std
        # 1/sqrt(fan_in), zero biases)
        for p in (self.planner_logits, self.filter_logits):
            nn.init.trunc_normal_(p, mean=1 / 9, std=1 / 90, a=1 / 9 - 2 / 90, b=1 / 9 + 2 / 90, generator=generator)
        for layer in (self.classifier.conv0, self.classifier.conv1):
            std = 1 / math.sqrt(layer.weight[0].numel())
            nn.init.trunc_normal_(layer.weight, mean=0.0, std=std, a=-2 * std, b=2 * std, generator=generator)
            nn.init.zeros_(layer.bias)

    # -- the classifier ------------------------------------------------------------------------------

    def patches(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image (B, H, W) -> (distinct k_c x k_c patches (U, k_c^2), row-major taps, padded with 1; inverse
        (B, H, W) long, the row of each cell's patch). U = B*H*W when the image is not made of integers 0..M."""
        if image.dim() != 3:
            raise TransnetError(f"learned classes: expected an image batch (B, H, W), got shape {tuple(image.shape)}")
        batch, height, width = image.shape
        k, r = self.kernel_size, self.kernel_size // 2
        m1 = self.max_feature + 1
        if k == 3 and image.numel() and bool(torch.all((image >= 0) & (image <= self.max_feature)
                                                       & (image == image.round()))):
            # the 3x3 distinct-patch search of f_R / f_Z (a hash table on CPU), which pads with 0: search the image
            # with its values shifted so that 1 becomes 0, v -> (v - 1) mod (M+1), and shift the patches back
            from transnet.models.patches import distinct_patches

            shifted, inverse = distinct_patches(torch.remainder(image - 1, m1).unsqueeze(1))
            return torch.remainder(shifted + 1, m1), inverse.view(batch, height, width)
        padded = nn.functional.pad(image.unsqueeze(1), (r, r, r, r), value=1.0)
        cols = nn.functional.unfold(padded, k).transpose(1, 2).reshape(batch * height * width, k * k)
        base = m1
        if cols.numel() == 0 or k * k * math.log2(base) >= 62 or not bool(
                torch.all((cols >= 0) & (cols <= self.max_feature) & (cols == cols.round()))):
            return cols, torch.arange(cols.shape[0], device=image.device).view(batch, height, width)
        weights = base ** torch.arange(k * k, device=image.device)
        keys = (cols.round().long() * weights).sum(1)  # exact: integer digits
        _, inverse = torch.unique(keys, return_inverse=True)
        first = torch.empty(int(inverse.max()) + 1, dtype=torch.long, device=image.device)
        first.scatter_(0, inverse, torch.arange(keys.numel(), device=image.device))  # any cell with the patch
        return cols.index_select(0, first), inverse.view(batch, height, width)

    def patch_logits(self, cols: torch.Tensor) -> torch.Tensor:
        """(U, k_c^2) patches -> (U, |C|) class logits: the conv as a GEMM on each patch, ReLU, the 1x1 layer."""
        c0, c1 = self.classifier.conv0, self.classifier.conv1
        hidden = torch.addmm(c0.bias, cols, c0.weight.view(c0.out_channels, -1).t()).relu()
        return torch.addmm(c1.bias, hidden, c1.weight.view(c1.out_channels, -1).t())

    def patch_probabilities(self, cols: torch.Tensor) -> torch.Tensor:
        """(U, k_c^2) -> (U, |C|) p(c|s), summing to 1 over c."""
        return torch.softmax(self.patch_logits(cols), dim=1)

    def infomax(self, probs: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
        """mean_s H(p(.|s)) - H(mean_s p(.|s)) over the cells (nats): probs (U, |C|) per distinct patch, inverse
        (B, H, W) the patch of each cell. Minimal (-log |C|) for confident assignments using every class equally."""
        counts = torch.bincount(inverse.reshape(-1), minlength=probs.shape[0]).to(probs.dtype)
        share = counts / counts.sum()
        return share @ _entropy(probs) - _entropy(share @ probs)

    def assignment_weights(self, cols: torch.Tensor) -> torch.Tensor:
        """(U, k_c^2) -> (U, |C|): the weights that mix the kernels (see the class docstring)."""
        return self._assign(self.patch_probabilities(cols), cols)

    def _assign(self, soft: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        if self.assignment == "soft":
            return soft
        if self.assignment == "gumbel" and self.training:
            logits = self.patch_logits(cols)
            gumbel = -torch.empty_like(logits).exponential_().log()
            soft = torch.softmax(logits + gumbel, dim=1)
        hard = nn.functional.one_hot(soft.argmax(1), self.num_classes).to(soft.dtype)
        return _StraightThrough.apply(soft, hard)

    def class_probabilities(self, image: torch.Tensor) -> torch.Tensor:
        """image (B, H, W) -> p(c|s) (B, |C|, H, W)."""
        cols, inverse = self.patches(image.to(self.planner_logits.dtype))
        probs = self.patch_probabilities(cols)  # (U, C)
        return probs[inverse].permute(0, 3, 1, 2)

    def classes(self, image: torch.Tensor) -> torch.Tensor:
        """(B, H, W) image -> (B, H, W) long: the most probable learned class of every cell (figures, tables)."""
        cols, inverse = self.patches(image.to(self.planner_logits.dtype))
        return self.patch_probabilities(cols).argmax(1)[inverse]

    # -- kernels ------------------------------------------------------------------------------------

    def _table(self, logits: torch.Tensor) -> torch.Tensor:
        probs = torch.softmax(logits, dim=0)
        return probs.view(9, self.num_actions, self.num_classes).permute(2, 1, 0)

    def planner_table(self) -> torch.Tensor:
        """(|C|, A, 9) the planner kernels K[a, c] of the learned classes."""
        return self._table(self.planner_logits)

    def filter_table(self) -> torch.Tensor:
        """(|C|, A, 9) the filter kernels K^F[a, c] of the learned classes."""
        return self._table(self.filter_logits)

    def mix(self, weights: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """weights (U, |C|), table (|C|, A, 9) -> (U, A, 9) = sum_c weights[u, c] table[c]."""
        return (weights @ table.reshape(self.num_classes, -1)).view(-1, self.num_actions, 9)

    def kernels(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(index (B, H, W) long into the tables, planner (U, A, 9), filter (U, A, 9)): the mixed kernels of the
        batch's U distinct classifier patches, in ``TransitionModel.kernels``'s interface."""
        cols, inverse = self.patches(image.to(self.planner_logits.dtype))
        probs = self.patch_probabilities(cols)
        weights = self._assign(probs, cols)
        planner = self.mix(weights, self.planner_table())
        self.last_infomax = None
        if self.training and self.infomax_weight > 0 and torch.is_grad_enabled():
            self.last_infomax = self.infomax(probs, inverse)
            planner = _AuxiliaryLoss.apply(planner, self.infomax_weight * self.last_infomax)
        return inverse, planner, self.mix(weights, self.filter_table())


def build_transition(cfg) -> nn.Module:
    """The transition module of a ``ModelConfig``."""
    if cfg.kind == "transnet_learned":
        return LearnedTransitionModel(cfg.num_actions, cfg.num_classes, cfg.max_feature, cfg.classifier_kernel,
                                      cfg.classifier_hidden, cfg.class_assignment, cfg.infomax_weight)
    return TransitionModel(cfg.num_actions, cfg.num_classes, cfg.max_feature)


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
