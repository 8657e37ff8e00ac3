"""The belief filter over T steps, QMDP-Net's f_T^F then f_Z/f_O weighting (SPEC §4.1, §4.2):

    b_t = w_t / (sum_s w_t(s) + 1e-8),   w_t = f_T^F(b_{t-1})[a_t] * Z_t,   t = 1..T

where Z_t(s) = sum_j Z_j(s) f_O(o_t)_j is computed by the caller and f_T^F is ``transition.predict``
(paper-literal or ``exact``). Training runs it over a BPTT block, evaluation one step at a time (T = 1);
both go through ``filter_beliefs``.

Two implementations (``backend``): tensor ops, step by step with autograd (any device), and a fused
CPU kernel with a hand-written backward (``cpu_kernels.filter_forward/backward``), which replaces ~10
small ops per step and their autograd nodes by two passes over the cells.

Shapes (batch first): classes (B, H, W) long; belief b_0 (B, H, W); actions (B, T) long; z_obs (B, T, H, W);
table (C, A, 9) -> beliefs (B, T, H, W).
"""

from __future__ import annotations

import numpy as np
import torch

from transnet.models.backend import cpu_kernels, use_fused
from transnet.models.transition import neighbour_index, predict


def _cell_major_inputs(table, classes, b0, actions, height, width, dtype):
    """What both fused filters hand the kernels, from numpy arrays table (C, A, 9), classes (B, P) int64, b0 (B, P),
    actions (B, T) int64: (flat (9, C*A) table, A, classes (P+1, B) with a zero row P for out-of-grid taps,
    nb (9, P), actions (T, B), beliefs (T+1, P+1, B) with b_0 in row 0 (the rest zero), pred (T, P, B), sums (T, B))."""
    batch, cells = classes.shape
    steps = actions.shape[1]
    nb = neighbour_index(height, width, _CPU).numpy()
    num_classes, num_actions, _ = table.shape
    flat = np.ascontiguousarray(table.transpose(2, 0, 1).reshape(9, num_classes * num_actions))
    classes_cm = np.zeros((cells + 1, batch), np.int64)
    classes_cm[:cells] = classes.T
    beliefs = np.zeros((steps + 1, cells + 1, batch), dtype)
    beliefs[0, :cells] = b0.T
    actions_cm = np.ascontiguousarray(actions.T)
    pred = np.empty((steps, cells, batch), dtype)
    sums = np.empty((steps, batch), dtype)
    return flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums


_CPU = torch.device("cpu")


class _FusedFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_obs, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_obs (B, T, P) -> (B, T, P)
        cells = classes.shape[1]
        z_cm = z_obs.detach().permute(1, 2, 0).contiguous().numpy()  # (T, P, B)
        flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums = _cell_major_inputs(
            table.detach().numpy(), classes.numpy(), b0.detach().numpy(), actions.numpy(), height, width, z_cm.dtype)
        cpu_kernels().filter_forward(flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums)
        if any(ctx.needs_input_grad):
            ctx.state = (flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums)
        return torch.from_numpy(beliefs[1:, :cells]).permute(2, 0, 1).contiguous()

    @staticmethod
    def backward(ctx, grad_beliefs):
        flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums = ctx.state
        steps, cells, batch = pred.shape
        grad_flat = torch.zeros(flat.shape, dtype=grad_beliefs.dtype)
        grad_z = torch.empty(steps, cells, batch, dtype=grad_beliefs.dtype)
        grad_b0 = torch.empty(cells + 1, batch, dtype=grad_beliefs.dtype)
        cpu_kernels().filter_backward(grad_beliefs.permute(1, 2, 0).contiguous().numpy(), flat, num_actions,
                                      classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums, grad_flat.numpy(),
                                      grad_z.numpy(), grad_b0.numpy())
        # contiguous: a strided gradient sends the bmm backward that receives it down a slow per-batch path
        grad_table = grad_flat.view(9, -1, num_actions).permute(1, 2, 0)  # (C, A, 9)
        return (grad_table, None, grad_b0[:cells].t().contiguous(), None,
                grad_z.permute(2, 0, 1).contiguous(), None, None, None)


def filter_policy_forward(table, classes, b0, actions, z_cm, w_obs, q_cm, height, width, exact):
    """A training block's observation weighting, filter and policy contraction with ``cpu_kernels`` on numpy arrays
    (``_FusedFilterPolicy`` and ``direct_step``): table (C, A, 9); classes (B, P) int64; b0 (B, P); actions (B, T)
    int64; z_cm (O, P, B) f_Z; w_obs (B, T, O) f_O(o_t); q_cm (A, P, B) Q_K, all C-contiguous -> (policy (T, A, B)
    = sum_s Q_K(s, .) b_t(s), b_T (B, P), what ``filter_policy_backward`` needs)."""
    kernels = cpu_kernels()
    batch, cells = classes.shape
    steps = actions.shape[1]
    dtype = z_cm.dtype
    flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums = _cell_major_inputs(
        table, classes, b0, actions, height, width, dtype)
    w_cm = np.ascontiguousarray(w_obs.transpose(1, 2, 0))  # (T, O, B)
    z_obs = np.empty((steps, cells, batch), dtype)
    kernels.weigh_observations(w_cm, z_cm, z_obs)
    kernels.filter_forward(flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums)
    policy = np.empty((steps, q_cm.shape[0], batch), dtype)
    kernels.policy_forward(q_cm, beliefs, policy)
    last = np.ascontiguousarray(beliefs[steps, :cells].T)
    state = (flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, w_cm, z_cm, q_cm)
    return policy, last, state


def filter_policy_backward(state, grad_policy):
    """The backward of ``filter_policy_forward``: grad_policy (T, A, B) C-contiguous -> (grad_flat (9, C*A) of the
    table in the kernels' layout, column c*A + a; grad_b0 (P+1, B), row P scratch; grad_z (O, P, B); grad_w (T, O, B);
    grad_q (A, P, B)), numpy."""
    flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, w_cm, z_np, q_np = state
    kernels = cpu_kernels()
    steps, cells, batch = pred.shape
    dtype = grad_policy.dtype
    grad_beliefs = np.empty((steps, cells, batch), dtype)
    grad_q = np.empty(q_np.shape, dtype)
    kernels.policy_backward(grad_policy, q_np, beliefs, grad_beliefs, grad_q)
    grad_flat = np.zeros(flat.shape, dtype)
    grad_zobs = np.empty((steps, cells, batch), dtype)
    grad_b0 = np.empty((cells + 1, batch), dtype)
    kernels.filter_backward(grad_beliefs, flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact,
                            pred, sums, grad_flat, grad_zobs, grad_b0)
    grad_w = np.empty(w_cm.shape, dtype)
    grad_z = np.empty(z_np.shape, dtype)
    kernels.weigh_observations_backward(grad_zobs, w_cm, z_np, grad_w, grad_z)
    return grad_flat, grad_b0, grad_z, grad_w, grad_q


class _FusedFilterPolicy(torch.autograd.Function):
    """The filter of a BPTT block with the observation weighting before it and the policy's Q-belief contraction
    after it, all cell-major in one Function (``network.forward`` on CPU): the two batched matmuls and the layout
    copies around them (~10 tensor ops and their autograd nodes) become four lane-vectorised passes
    (``filter_policy_forward``/``filter_policy_backward``)."""

    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_cm, w_obs, q_cm, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_cm (O, P, B) f_Z; w_obs (B, T, O)
        # f_O(o_t); q_cm (A, P, B) Q_K -> (policy (B, T, A) = sum_s Q_K(s, .) b_t(s), b_T (B, P) not differentiable)
        policy, last, state = filter_policy_forward(
            table.detach().numpy(), classes.numpy(), b0.detach().numpy(), actions.numpy(), z_cm.detach().numpy(),
            w_obs.detach().numpy(), q_cm.detach().numpy(), height, width, exact)
        last = torch.from_numpy(last)
        ctx.mark_non_differentiable(last)
        if any(ctx.needs_input_grad):
            ctx.state = state
        return torch.from_numpy(policy).permute(2, 0, 1), last

    @staticmethod
    def backward(ctx, grad_policy, _grad_last):
        grad_flat, grad_b0, grad_z, grad_w, grad_q = filter_policy_backward(
            ctx.state, grad_policy.permute(1, 2, 0).contiguous().numpy())
        num_actions, cells = ctx.state[1], grad_z.shape[1]
        grad_table = torch.from_numpy(grad_flat).view(9, -1, num_actions).permute(1, 2, 0)  # (C, A, 9)
        return (grad_table, None, torch.from_numpy(grad_b0[:cells].T), None, torch.from_numpy(grad_z),
                torch.from_numpy(grad_w).permute(2, 0, 1), torch.from_numpy(grad_q), None, None, None)


def filter_and_act(table: torch.Tensor, classes: torch.Tensor, b0: torch.Tensor, actions: torch.Tensor,
                   z_cm: torch.Tensor, w_obs: torch.Tensor, q_cm: torch.Tensor,
                   exact: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """A training block's filter and policy contraction on CPU (fused kernels only; ``network.forward``):

        Z_t = sum_o w_obs[:, t, o] Z_o;  b_1..b_T = filter_beliefs(table, classes, b0, actions, Z);
        q_t(a) = sum_s Q_K(s, a) b_t(s)

    table (C, A, 9); classes (B, H, W) long; b0 (B, H, W); actions (B, T) long; z_cm (O, H*W, B); w_obs (B, T, O);
    q_cm (A, H*W, B) -> (q (B, T, A), b_T (B, H, W) detached). Differentiable in table, b0, z_cm, w_obs and q_cm."""
    batch, height, width = b0.shape
    out, last = _FusedFilterPolicy.apply(table.contiguous(), classes.reshape(batch, -1).long().contiguous(),
                                         b0.reshape(batch, -1).contiguous(), actions.long().contiguous(),
                                         z_cm.contiguous(), w_obs.contiguous(), q_cm.contiguous(), height, width,
                                         bool(exact))
    return out, last.view(batch, height, width)


def _tensor_ops(table, classes, b0, actions, z_obs, exact):
    """The same, step by step with tensor ops and autograd."""
    b, beliefs = b0, []
    for t in range(actions.shape[1]):
        u = predict(table, classes, b, actions[:, t], exact=exact) * z_obs[:, t]
        b = u / (u.sum(dim=(1, 2), keepdim=True) + 1e-8)
        beliefs.append(b)
    return torch.stack(beliefs, 1)


def filter_beliefs(table: torch.Tensor, classes: torch.Tensor, b0: torch.Tensor, actions: torch.Tensor,
                   z_obs: torch.Tensor, exact: bool = False, backend: str | None = None) -> torch.Tensor:
    """b_1..b_T (B, T, H, W) from b_0 (B, H, W); see the module docstring. Differentiable in ``table``, ``b0``
    and ``z_obs``. backend: "auto" | "fused" | "tensor" (``backend.use_fused``)."""
    batch, height, width = b0.shape
    steps = actions.shape[1]
    if z_obs.shape != (batch, steps, height, width) or classes.shape != b0.shape:
        raise ValueError(f"filter_beliefs: b0 {tuple(b0.shape)}, classes {tuple(classes.shape)}, actions "
                         f"{tuple(actions.shape)} and z_obs {tuple(z_obs.shape)} do not fit together")
    actions = actions.long()
    if not use_fused(table, b0, z_obs, choice=backend):
        return _tensor_ops(table, classes, b0, actions, z_obs, exact)
    out = _FusedFilter.apply(table.contiguous(), classes.reshape(batch, -1).long().contiguous(),
                             b0.reshape(batch, -1).contiguous(), actions.contiguous(),
                             z_obs.reshape(batch, steps, height * width), height, width, bool(exact))
    return out.reshape(batch, steps, height, width)
