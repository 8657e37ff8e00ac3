"""``PlannerFilterNet``: QMDP-Net's planner and belief filter (SPEC §4.1), shared by QMDP-Net and TransNet.

    plan:        R = f_R(map, goal); Q_K = K steps of value iteration with the planner kernels; Z = f_Z(map)
    belief_step: b' = f_T^F(b)[a];  b <- b' * sum_j Z_j f_O(o)_j, normalised (+1e-8)
    policy:      logits = f_pi(sum_s Q_K(s, .) b(s))

The transition kernels (and hence which network this is) live in ``transition.TransitionModel``;
nothing here depends on the number of classes.

Speed notes (exact in every case):
* f_R and f_Z run as one im2col gather + GEMMs rather than ``conv2d`` (PyTorch's CPU conv is slow at
  these sizes: a 2->150 3x3 conv on 100x10x10 costs ~14 ms forward+backward, the GEMM ~5 ms), and only
  on the distinct 3x3 input patches of the batch (``patches.distinct_rows``; ~10x fewer on 10x10 grids).
* f_Z's two convolutions have no nonlinearity between them, so they are applied as the single 3x3
  convolution W1 @ W0 (bias W1 @ b0 + b1): the same function of the same parameters, 9x17 instead of
  9x150 + 150x17 multiply-adds per cell.
* value iteration is ``value_iteration.value_iteration`` (gathered per-cell kernels, custom backward), the
  filter ``belief_filter.filter_beliefs``; on CPU both run as fused kernels (``cpu_kernels``).
* the training forward on CPU runs f_O once per distinct observation of the block (``patches.distinct_rows``; at
  most 16 of the 4 bits, against B*T = 400 steps) and never gathers f_Z to the cells: Z_t(s) = sum_o f_O(o_t)_o
  f_Z(s)_o is read from the (K, U) product of the K observations' weights and the U patches' f_Z
  (``belief_filter.filter_and_act``).

Shapes (batch first): image, goal, belief (B, H, W); action (B,) long; obs bits (B, 4) [E, S, W, N];
Q (B, A, H, W); Z (B, O, H, W), O = ``num_obs_channels``; logits (B, A).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import nn

from transnet.errors import TransnetError
from transnet.models.backend import cpu_kernels, use_fused
from transnet.models.belief_filter import filter_and_act, filter_beliefs
from transnet.models.config import ModelConfig
from transnet.models.patches import distinct_patches, distinct_rows, gather_columns
from transnet.models.transition import build_transition
from transnet.models.value_iteration import value_iteration_cell_major


@dataclass
class PlanContext:
    """What ``plan`` computes once per (image, goal) and the per-step calls reuse. Batch-first tensors,
    except ``filter_kernels`` (shared by the whole batch)."""

    q: torch.Tensor  # (B, A, H, W) Q_K of value iteration
    z: torch.Tensor  # (B, O, H, W) observation model f_Z, normalised over O (may be a strided view)
    classes: torch.Tensor  # (B, H, W) long state class of every cell (all 0 for QMDP-Net)
    filter_kernels: torch.Tensor  # (C, A, 9) belief-filter kernels (softmax over the 9 taps)
    # transnet_learned: ``classes`` index this context's own (U, A, 9) table of mixed kernels (one row per distinct
    # classifier patch of the batch), not a table shared by every plan; ``update`` then merges the tables
    kernels_per_patch: bool = False

    _BATCHED = ("q", "z", "classes")

    @property
    def batch_size(self) -> int:
        return self.q.shape[0]

    def class_onehot(self) -> torch.Tensor:
        """(B, C, H, W) one-hot of ``classes`` (the paper's 1_c(s))."""
        onehot = nn.functional.one_hot(self.classes, self.filter_kernels.shape[0])
        return onehot.permute(0, 3, 1, 2).to(self.q.dtype)

    def index(self, idx) -> "PlanContext":
        """The sub-batch ``idx`` (long indices or a (B,) bool mask) as a new context."""
        return PlanContext(*(getattr(self, f.name)[idx] if f.name in self._BATCHED else getattr(self, f.name)
                             for f in fields(self)))

    def update(self, where, other: "PlanContext") -> "PlanContext":
        """Replace rows ``where`` (long indices, or a (B,) bool mask) by the rows of ``other`` (one per
        selected row, in order). In place (the tensors are replaced, not written into); returns self."""
        if isinstance(where, torch.Tensor) and where.dtype == torch.bool:
            where = where.nonzero().view(-1)
        where = torch.as_tensor(where, dtype=torch.long, device=self.q.device).view(-1)
        if other.batch_size != where.numel():
            raise ValueError(f"PlanContext.update: {where.numel()} rows selected, other has {other.batch_size}")
        incoming = {name: getattr(other, name) for name in self._BATCHED}
        if self.kernels_per_patch:  # append other's table; its rows' classes move past ours
            incoming["classes"] = other.classes + self.filter_kernels.shape[0]
            self.filter_kernels = torch.cat([self.filter_kernels, other.filter_kernels])
        for name in self._BATCHED:
            setattr(self, name, getattr(self, name).index_copy(0, where, incoming[name]))
        if self.kernels_per_patch and self.filter_kernels.shape[0] > 4096:  # drop the rows no cell uses any more
            used, remap = torch.unique(self.classes, return_inverse=True)
            self.filter_kernels, self.classes = self.filter_kernels[used], remap.view_as(self.classes)
        return self


def _trunc_normal_(t: torch.Tensor, std: float, generator: torch.Generator | None) -> None:
    # SPEC §4.3: truncated normal, mean 0, redrawn beyond 2 std (same distribution as TF's truncated_normal)
    nn.init.trunc_normal_(t, mean=0.0, std=std, a=-2 * std, b=2 * std, generator=generator)


def _init_layer(layer: nn.Module, generator: torch.Generator | None) -> None:
    fan_in = layer.weight[0].numel()  # in_channels * k * k for a conv, in_features for a linear layer
    _trunc_normal_(layer.weight.data, 1 / math.sqrt(fan_in), generator)
    nn.init.zeros_(layer.bias)


class RewardModel(nn.Module):
    """f_R: 3x3 conv (in -> hidden) + ReLU, 1x1 conv (hidden -> A), one patch per row: cols (N, in*9) -> (N, A)."""

    def __init__(self, in_channels: int, hidden: int, num_actions: int):
        super().__init__()
        self.conv0 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv1 = nn.Conv2d(hidden, num_actions, 1)

    def forward(self, cols: torch.Tensor) -> torch.Tensor:
        hidden = torch.addmm(self.conv0.bias, cols, self.conv0.weight.view(self.conv0.out_channels, -1).t()).relu()
        return torch.addmm(self.conv1.bias, hidden, self.conv1.weight.view(self.conv1.out_channels, -1).t())


class ObservationModel(nn.Module):
    """f_Z: 3x3 conv (in -> hidden), linear; 1x1 conv (hidden -> O), sigmoid; normalised over O (+1e-8).
    One patch per row: cols (N, in*9) -> (N, O)."""

    def __init__(self, in_channels: int, hidden: int, num_obs: int):
        super().__init__()
        self.conv0 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv1 = nn.Conv2d(hidden, num_obs, 1)

    @staticmethod
    def compose(w0: torch.Tensor, b0: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor):
        """The two convolutions as one (see the module doc): conv weights and biases as the layers hold them ->
        (weight (O, in*9) = W1 W0, bias (O,) = W1 b0 + b1)."""
        w1 = w1.view(w1.shape[0], -1)  # (O, hidden)
        return w1 @ w0.view(w0.shape[0], -1), torch.addmv(b1, w1, b0)

    def forward(self, cols: torch.Tensor) -> torch.Tensor:
        weight, bias = self.compose(self.conv0.weight, self.conv0.bias, self.conv1.weight, self.conv1.bias)
        z = torch.sigmoid(torch.addmm(bias, cols, weight.t()))  # (N, O)
        return z / (z.sum(dim=1, keepdim=True) + 1e-8)


class ObservationWeights(nn.Module):
    """f_O: FC 4 -> O with tanh, FC O -> O with softmax. bits (B, 4) -> (B, O)."""

    def __init__(self, num_bits: int, num_obs: int):
        super().__init__()
        self.fc0 = nn.Linear(num_bits, num_obs)
        self.fc1 = nn.Linear(num_obs, num_obs)

    def forward(self, bits: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.fc1(torch.tanh(self.fc0(bits))), dim=-1)


def policy_loss_forward(q: np.ndarray, weight: np.ndarray, bias: np.ndarray, labels: np.ndarray,
                        weights: np.ndarray):
    """``_PolicyLoss``'s forward on numpy arrays (also ``direct_step``): q (N, A), weight (A, A), bias (A,), labels (N,)
    int64, weights (N,) in q's dtype, all C-contiguous -> (sum_i w_i CE(f_pi(q_i), label_i) as a float, what
    ``policy_loss_backward`` needs)."""
    probs = np.empty_like(q)
    total = cpu_kernels().policy_loss_forward(q, weight, bias, labels, weights, probs)
    return total, (q, weight, labels, weights, probs)


def policy_loss_backward(state, grad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The backward of ``policy_loss_forward`` for an incoming gradient ``grad`` -> (grad_q, grad_weight, grad_bias)."""
    q, weight, labels, weights, probs = state
    grad_q, grad_weight, grad_bias = np.empty_like(q), np.empty_like(weight), np.empty(weight.shape[0], q.dtype)
    cpu_kernels().policy_loss_backward(grad, q, weight, labels, weights, probs, grad_q, grad_weight, grad_bias)
    return grad_q, grad_weight, grad_bias


class _PolicyLoss(torch.autograd.Function):
    """A training block's policy head and loss, sum_i w_i CE(f_pi(q_i), label_i), as one autograd node with fused CPU
    loops (``cpu_kernels.policy_loss_*``): the same maths as ``f_pi`` + ``F.cross_entropy(reduction="none")`` times
    the weights and summed, to rounding (the sum in float64). As tensor ops that is six ops forward and as many
    autograd nodes back on (B*T, A) = (400, 5) tensors: ~0.7 ms per training step on this project's 2-core VM.
    q (N, A), labels (N,) long, weights (N,) -> () in q's dtype."""

    @staticmethod
    def forward(ctx, q, weight, bias, labels, weights):
        total, ctx.state = policy_loss_forward(q.detach().contiguous().numpy(), weight.detach().numpy(),
                                               bias.detach().numpy(), labels.contiguous().numpy(),
                                               weights.detach().to(q.dtype).contiguous().numpy())
        return torch.tensor(total, dtype=q.dtype)

    @staticmethod
    def backward(ctx, grad):
        grad_q, grad_weight, grad_bias = policy_loss_backward(ctx.state, float(grad))
        return torch.from_numpy(grad_q), torch.from_numpy(grad_weight), torch.from_numpy(grad_bias), None, None


def patch_models_forward(patches, inverse_cm, cells, r_w0, r_b0, r_w1, r_b1, z_w0, z_b0, z_w1, z_b1):
    """``_PatchModels``'s forward (also ``direct_step``), without autograd: patches (U, (ch+1)*9) tensor; inverse_cm
    (P*B,) int64 numpy, cell-major; the conv weights as the modules hold them (detached or under no_grad) ->
    (reward (A, P, B) gathered to the cells, z (O, U) f_Z on the distinct patches (the observation weighting reads
    it per patch, ``belief_filter.filter_policy_forward``), both numpy; what ``patch_models_backward`` needs)."""
    kernels = cpu_kernels()
    patches_t = patches.t().contiguous()  # ((ch+1)*9, U)
    z_cols_t = patches_t[:z_w0[0].numel()]  # f_Z sees the image channels only: (ch*9, U)
    w0, w1 = r_w0.view(r_w0.shape[0], -1), r_w1.view(r_w1.shape[0], -1)  # (hidden, (ch+1)*9), (A, hidden)
    hidden = torch.addmm(r_b0, patches, w0.t()).relu_()  # (U, hidden)
    r_t = torch.addmm(r_b1.unsqueeze(1), w1, hidden.t())  # (A, U)
    zw, zb = ObservationModel.compose(z_w0, z_b0, z_w1, z_b1)  # (O, ch*9), (O,)
    sig = torch.sigmoid(torch.addmm(zb.unsqueeze(1), zw, z_cols_t))  # (O, U)
    total = sig.sum(dim=0, keepdim=True) + 1e-8  # (1, U)
    z_t = sig / total
    r_np = r_t.numpy()
    reward = np.empty((r_np.shape[0], inverse_cm.shape[0]), r_np.dtype)
    kernels.gather_columns(r_np, inverse_cm, reward)
    batch = inverse_cm.shape[0] // cells
    state = (patches, patches_t, inverse_cm, hidden, sig, total, z_t, r_w0, r_w1, z_w0, z_b0, z_w1)
    return reward.reshape(-1, cells, batch), z_t.numpy(), state


def patch_models_backward(state, grad_reward: np.ndarray, grad_z: np.ndarray) -> tuple[torch.Tensor, ...]:
    """The backward of ``patch_models_forward``: grad_reward (A, P, B), grad_z (O, U) numpy -> the gradients of
    (r_w0, r_b0, r_w1, r_b1, z_w0, z_b0, z_w1, z_b1), tensors in the parameters' shapes."""
    patches, patches_t, inverse_cm, hidden, sig, total, z_t, r_w0, r_w1, z_w0, z_b0, z_w1 = state
    kernels = cpu_kernels()
    index = inverse_cm
    units = patches_t.shape[1]
    num_actions = grad_reward.shape[0]
    grad_reward = np.ascontiguousarray(grad_reward.reshape(num_actions, -1))
    # f_R: r = W1 relu(W0 x + b0) + b1
    w1 = r_w1.view(num_actions, -1)
    if num_actions == 5:  # both networks: one fused pass (cpu_kernels.reward_model_backward5)
        hid = w1.shape[1]
        grad_w0t = torch.empty(patches.shape[1], hid, dtype=hidden.dtype)
        grad_r_b0, grad_r_w1 = hidden.new_empty(hid), hidden.new_empty(num_actions, hid)
        grad_r_b1 = hidden.new_empty(num_actions)
        kernels.reward_model_backward5(grad_reward, index, patches.numpy(), w1.contiguous().numpy(), hidden.numpy(),
                                       grad_w0t.numpy(), grad_r_b0.numpy(), grad_r_w1.numpy(), grad_r_b1.numpy())
        grad_r_w0 = grad_w0t.t()  # (hidden, (ch+1)*9)
    else:
        g_r = hidden.new_zeros(num_actions, units)  # (A, U)
        kernels.scatter_add_columns(grad_reward, index, g_r.numpy())
        grad_r_b1 = g_r.sum(dim=1)
        grad_r_w1 = g_r @ hidden  # (A, hidden)
        g_h = torch.ops.aten.threshold_backward(g_r.t() @ w1, hidden, 0.0)  # (U, hidden): relu backward, one op
        grad_r_b0 = g_h.sum(dim=0)
        grad_r_w0 = (patches_t @ g_h).t()  # (hidden, (ch+1)*9)
    # f_Z: z = s / (sum_o s + 1e-8), s = sigmoid(Wz x + bz), Wz = W1 W0, bz = W1 b0 + b1
    num_obs = grad_z.shape[0]
    grad_wz = sig.new_empty(num_obs, z_w0[0].numel())  # (O, ch*9)
    grad_bz = sig.new_empty(num_obs)
    kernels.observation_model_backward(np.ascontiguousarray(grad_z.T), patches.numpy(), sig.numpy(), z_t.numpy(),
                                       total.numpy(), grad_wz.numpy(), grad_bz.numpy())
    zw0, zw1 = z_w0.view(z_w0.shape[0], -1), z_w1.view(z_w1.shape[0], -1)
    grad_z_w1 = torch.addr(grad_wz @ zw0.t(), grad_bz, z_b0)  # (O, hidden)
    grad_z_w0 = zw1.t() @ grad_wz  # (hidden, ch*9)
    grad_z_b0 = zw1.t() @ grad_bz
    return (grad_r_w0.reshape(r_w0.shape), grad_r_b0, grad_r_w1.view_as(r_w1), grad_r_b1, grad_z_w0.view_as(z_w0),
            grad_z_b0, grad_z_w1.view_as(z_w1), grad_bz)


class _PatchModels(torch.autograd.Function):
    """f_R and f_Z on the distinct patches, R gathered to every cell in value iteration's cell-major layout and Z
    left per patch (the observation weighting reads it per patch), with a hand-written backward (CPU,
    ``network.forward``). The same maths as ``RewardModel``/``ObservationModel`` + ``patches.gather_columns``, to
    rounding; one autograd node instead of ~15.

    The GEMMs are oriented for MKL, whose speed at these skinny shapes depends on the layout far more than on the
    flops (one thread, U = 1,016 patches, AMD EPYC Zen 2): f_R's output layer as (A, hidden) @ (hidden, U), 67 µs,
    where (U, hidden) @ (hidden, A) took 166-300 µs; f_Z and the weight gradients against the transposed patches
    (a contiguous (ch*9, U) copy) rather than a strided column slice of them (31 µs instead of 82 for f_Z's). The
    outputs come out channel-first, as the gather wants them, with no transposing copy.

    The backward is two fused passes over the patches (``cpu_kernels.reward_model_backward5`` for A = 5, which
    first sums the cells' gradients onto the patches, and ``observation_model_backward``): each files a patch's
    gradient into the weight gradients while it is in L1, with no (U, hidden) gradient array, instead of four GEMMs,
    the ReLU's backward and ~10 element-wise ops (session 11: the Function's forward + backward 4.5-4.6 -> 3.5-3.8 ms at
    batch 100, 10x10, U = 1,064, AMD EPYC Zen 1; docs/models.md). The forward stays GEMMs (a fused forward lost to
    MKL: its output layer is a reduction that numba does not vectorise)."""

    @staticmethod
    def forward(ctx, patches, inverse_cm, cells, r_w0, r_b0, r_w1, r_b1, z_w0, z_b0, z_w1, z_b1):
        # patches (U, (ch+1)*9); inverse_cm (P*B,) long, cell-major; conv weights as the modules hold them
        # -> reward (A, P, B), z (O, U)
        reward, z, ctx.state = patch_models_forward(patches, inverse_cm.numpy(), cells, r_w0, r_b0, r_w1, r_b1,
                                                    z_w0, z_b0, z_w1, z_b1)
        return torch.from_numpy(reward), torch.from_numpy(z)

    @staticmethod
    def backward(ctx, grad_reward, grad_z):
        return (None, None, None) + patch_models_backward(ctx.state, grad_reward.detach().numpy(),
                                                          grad_z.detach().numpy())


class PlannerFilterNet(nn.Module):
    """QMDP-Net (``cfg.kind == "qmdpnet"``), TransNet (``"transnet"``) or TransNet with a learned classifier
    (``"transnet_learned"``); see the module docstring."""

    def __init__(self, cfg: ModelConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.cfg = cfg
        channels = cfg.image_channels
        self.f_r = RewardModel(channels + 1, cfg.hidden, cfg.num_actions)  # input [image, goal]
        self.transition = build_transition(cfg)
        self.f_z = ObservationModel(channels, cfg.hidden, cfg.num_obs_channels)
        self.f_o = ObservationWeights(4, cfg.num_obs_channels)
        self.f_pi = nn.Linear(cfg.num_actions, cfg.num_actions)
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """SPEC §4.3 initialisation (deterministic given ``generator``)."""
        for layer in (self.f_r.conv0, self.f_r.conv1, self.f_z.conv0, self.f_z.conv1,
                      self.f_o.fc0, self.f_o.fc1, self.f_pi):
            _init_layer(layer, generator)
        self.transition.reset_parameters(generator)

    # -- planning --------------------------------------------------------------------------------

    def _image_channels(self, image: torch.Tensor) -> torch.Tensor:
        """(B, H, W) -> (B, channels, H, W) network input (SPEC Q13: raw value, or one-hot of 0..M)."""
        if self.cfg.image_encoding == "raw":
            return image.unsqueeze(1)
        m = self.cfg.max_feature
        values = image.round().long()
        if image.numel() and (int(values.min()) < 0 or int(values.max()) > m):
            raise TransnetError(f"image values must be integers in [0, {m}] for the one-hot image encoding")
        return nn.functional.one_hot(values, m + 1).permute(0, 3, 1, 2).to(image.dtype)

    def plan(self, image: torch.Tensor, goal: torch.Tensor, k: int | None = None) -> PlanContext:
        """image, goal (B, H, W) -> PlanContext. k: value-iteration steps (None: cfg, else 3*max(H, W))."""
        q, z, classes, filter_table = self._plan(image, goal, k, z_cell_major=False)
        batch, height, width = image.shape
        return PlanContext(q=q.permute(2, 0, 1).reshape(batch, -1, height, width).contiguous(), z=z, classes=classes,
                           filter_kernels=filter_table.contiguous(),
                           kernels_per_patch=self.cfg.kind == "transnet_learned")

    def _plan(self, image: torch.Tensor, goal: torch.Tensor, k: int | None, z_cell_major: bool):
        """``plan``'s work in value iteration's cell-major layout: (Q_K (A, P, B), Z, classes (B, H, W) long, filter
        table (C, A, 9)). Z is (f_Z on the distinct patches (O, U), the patch of each cell (B, P) long) if
        ``z_cell_major`` (``forward`` on CPU), else f_Z at every cell (B, O, H, W)."""
        if image.dim() != 3 or goal.shape != image.shape:
            raise TransnetError(f"plan: expected image and goal of the same shape (B, H, W), got "
                                f"{tuple(image.shape)} and {tuple(goal.shape)}")
        dtype = self.f_pi.weight.dtype
        image, goal = image.to(dtype), goal.to(dtype)
        batch, height, width = image.shape
        k = self.cfg.k_for(height, width) if k is None else int(k)
        x = torch.cat([self._image_channels(image), goal.unsqueeze(1)], dim=1)  # (B, ch+1, H, W)
        # f_R and f_Z are per-patch functions: run them once per distinct [image, goal] patch (exact)
        patches, inverse = distinct_patches(x)  # (U, (ch+1)*9), (B, P) row of each cell's patch
        cells = height * width
        # value iteration works cell-major (A, P, B); gather R straight into that layout
        inverse_cm = inverse.t().reshape(-1)
        if z_cell_major:  # ``forward`` on CPU, for ``filter_and_act``: f_R, its gather and f_Z in one Function
            f_r, f_z = self.f_r, self.f_z
            reward, z_rows = _PatchModels.apply(patches, inverse_cm.contiguous(), cells, f_r.conv0.weight,
                                                f_r.conv0.bias, f_r.conv1.weight, f_r.conv1.bias, f_z.conv0.weight,
                                                f_z.conv0.bias, f_z.conv1.weight, f_z.conv1.bias)
            z = (z_rows, inverse)
        else:
            r_rows = self.f_r(patches)  # (U, A)
            z_rows = self.f_z(patches[:, :9 * self.cfg.image_channels])  # (U, O)
            reward = gather_columns(r_rows.t(), inverse_cm).view(-1, cells, batch)
            # Z gathered channel-first, (O, B*P), and viewed as (B, O, H, W): the observation weighting is then the
            # fast bmm shape (1, O) @ (O, P) per episode ((P, O) @ (O, 1) is ~6x slower), with no transposing copy
            z = gather_columns(z_rows.t(), inverse.view(-1)).view(-1, batch, height, width).transpose(0, 1)
        classes, planner_table, filter_table = self.transition.kernels(image)  # (B, H, W), (C, A, 9), (C, A, 9)
        q = value_iteration_cell_major(reward, planner_table, classes.view(batch, cells).t(), height, width, k)
        return q, z, classes, filter_table

    # -- filtering and acting ---------------------------------------------------------------------

    def belief_step(self, ctx: PlanContext, belief: torch.Tensor, action: torch.Tensor,
                    obs_bits: torch.Tensor) -> torch.Tensor:
        """belief (B, H, W), action (B,) long, obs_bits (B, 4) -> updated belief (B, H, W)."""
        batch, height, width = belief.shape
        w_obs = self.f_o(obs_bits.to(belief.dtype))  # (B, O)
        z_obs = torch.bmm(w_obs.unsqueeze(1), ctx.z.view(batch, w_obs.shape[1], -1))  # (B, 1, P), as in ``forward``
        return filter_beliefs(ctx.filter_kernels, ctx.classes, belief, action.view(-1, 1),
                              z_obs.view(batch, 1, height, width), exact=self.cfg.exact_belief)[:, 0]

    def policy(self, ctx: PlanContext, belief: torch.Tensor) -> torch.Tensor:
        """belief (B, H, W) -> action logits (B, A) (no softmax)."""
        q = (ctx.q * belief.unsqueeze(1)).sum((2, 3))  # (B, A); mul + sum: bmm's backward at this shape is slow
        return self.f_pi(q)

    def forward(self, image: torch.Tensor, goal: torch.Tensor, b0: torch.Tensor, isstart: torch.Tensor,
                actions: torch.Tensor, obs: torch.Tensor, belief: torch.Tensor,
                k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One BPTT block of T steps.

        image, goal, b0, belief (B, H, W); isstart (B,) (1/True: start from b0, else from the carried
        ``belief``, detached); actions (B, T) long a_t; obs (B, T, 4) bits of o_t.
        -> logits (B, T, A) (step t predicts a_{t+1}), belief after the last step (B, H, W), detached.
        """
        q, last = self._block(image, goal, b0, isstart, actions, obs, belief, k)
        return self.f_pi(q), last

    def forward_loss(self, image: torch.Tensor, goal: torch.Tensor, b0: torch.Tensor, isstart: torch.Tensor,
                     actions: torch.Tensor, obs: torch.Tensor, belief: torch.Tensor, labels: torch.Tensor,
                     weights: torch.Tensor, k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The training loss of one BPTT block: ``forward`` then sum_{b,t} weights[b, t] * CE(logits[b, t],
        labels[b, t]) (labels (B, T) long a_{t+1}, weights (B, T): 0 for padding). -> (that sum (), belief after
        the last step (B, H, W), detached). On CPU the policy head and the loss are one fused node (``_PolicyLoss``).
        The trainer's CPU step computes this and its gradients without autograd (``direct_step``, the same bits)."""
        q, last = self._block(image, goal, b0, isstart, actions, obs, belief, k)
        num_actions = q.shape[-1]
        q_rows, labels, weights = q.reshape(-1, num_actions), labels.reshape(-1), weights.reshape(-1)
        if use_fused(q_rows, self.f_pi.weight):
            return _PolicyLoss.apply(q_rows, self.f_pi.weight, self.f_pi.bias, labels, weights), last
        return weighted_cross_entropy(self.f_pi(q_rows), labels, weights), last

    def _block(self, image, goal, b0, isstart, actions, obs, belief, k):
        """``forward`` before the policy head: (q (B, T, A) = sum_s Q_K(s, .) b_t(s), belief after the last step)."""
        batch, steps = actions.shape
        height, width = image.shape[-2:]
        dtype = self.f_pi.weight.dtype
        start = isstart.to(torch.bool).view(-1, 1, 1)
        b = torch.where(start, b0.to(dtype), belief.detach().to(dtype))
        # what does not depend on the belief is done for all T steps at once (fewer, larger ops; same values
        # as belief_step/policy step by step): the observation weights Z_o before the filter, the policy after it
        bits = obs.reshape(batch * steps, -1).to(dtype)
        if use_fused(self.f_pi.weight, b, bits):  # CPU: filter, Z_o and the policy's sum in one fused Function
            # f_O once per distinct observation (at most 16 of the 4 bits), f_Z once per distinct patch: Z_o is
            # read per lane and cell from their (K, U) product (``filter_and_act``)
            kinds, obs_index = distinct_rows(bits)  # (K, 4), (B*T,)
            q_cm, (z_rows, inverse), classes, filter_table = self._plan(image, goal, k, z_cell_major=True)
            return filter_and_act(filter_table, classes, b, actions, z_rows, inverse, self.f_o(kinds),
                                  obs_index.view(batch, steps), q_cm, exact=self.cfg.exact_belief)
        w_obs = self.f_o(bits).view(batch, steps, -1)  # (B, T, O)
        ctx = self.plan(image, goal, k)
        z_obs = torch.bmm(w_obs, ctx.z.view(batch, w_obs.shape[2], -1)).view(batch, steps, height, width)  # Z_o
        beliefs = filter_beliefs(ctx.filter_kernels, ctx.classes, b, actions, z_obs, exact=self.cfg.exact_belief)
        q_cells = ctx.q.reshape(batch, self.cfg.num_actions, -1).transpose(1, 2)  # (B, P, A)
        q = torch.bmm(beliefs.view(batch, steps, -1), q_cells)  # (B, T, A)
        return q, beliefs[:, -1].detach()


def weighted_cross_entropy(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The training loss of a block as tensor ops: sum_i weights[i] * CE(logits[i], labels[i]). logits (..., A), labels
    and weights (...) -> ()."""
    ce = nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), reduction="none")
    return (ce * weights.reshape(-1)).sum()


def build_model(cfg: ModelConfig, seed: int | None = None) -> PlannerFilterNet:
    """A freshly initialised network; ``seed`` makes the initial weights reproducible."""
    generator = None
    if seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    return PlannerFilterNet(cfg, generator)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
