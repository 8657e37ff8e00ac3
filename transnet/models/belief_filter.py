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

from transnet.models.backend import CPU, cpu_kernels, cpu_permute, use_fused
from transnet.models.transition import neighbour_index, predict


def _cell_major_inputs(table, classes, b0, actions, height, width, dtype, keep):
    """What both fused filters hand the kernels, from numpy arrays table (C, A, 9), classes (B, P) int64, b0 (B, P),
    actions (B, T) int64: (flat (9, C*A) table, A, classes (P+1, B) with a zero row P for out-of-grid taps,
    nb (9, P), actions (T, B), beliefs (T+1, P+1, B) with b_0 in row 0 (the rest zero), pred (T, P, B), sums (T, B),
    wts: the weights the forward keeps for the backward, (T, P, 9, B) with several classes when ``keep``, else
    empty)."""
    batch, cells = classes.shape
    steps = actions.shape[1]
    nb = neighbour_index(height, width, CPU).numpy()
    num_classes, num_actions, _ = table.shape
    flat = np.ascontiguousarray(table.transpose(2, 0, 1).reshape(9, num_classes * num_actions))
    classes_cm = np.zeros((cells + 1, batch), np.int64)
    classes_cm[:cells] = classes.T
    beliefs = np.zeros((steps + 1, cells + 1, batch), dtype)
    beliefs[0, :cells] = b0.T
    actions_cm = np.ascontiguousarray(actions.T)
    pred = np.empty((steps, cells, batch), dtype)
    sums = np.empty((steps, batch), dtype)
    kept = keep and num_classes > 1
    wts = np.empty((steps, cells, 9, batch) if kept else (0, 0, 9, 0), flat.dtype)
    return flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums, wts


def _filter_forward(kernels, flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, wts):
    """``kernels.filter_forward``, or ``cpu_permute``'s where it runs: several classes with the weights kept for a
    backward, on an AVX-512 CPU (the same bits, ~2x faster at B = 100, 10x10, T = 4)."""
    perm = cpu_permute() if wts.shape[0] > 0 and z_obs.dtype == flat.dtype else None
    if perm is not None and perm.filter_usable(flat.shape[1], z_obs.shape[2], flat.dtype):
        perm.filter_forward_perm(perm.filter_columns(flat), num_actions, classes_cm, nb, actions_cm, z_obs, beliefs,
                                 exact, pred, sums, wts)
    else:
        kernels.filter_forward(flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, wts)


class _FusedFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_obs, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_obs (B, T, P) -> (B, T, P)
        cells = classes.shape[1]
        z_cm = z_obs.detach().permute(1, 2, 0).contiguous().numpy()  # (T, P, B)
        keep = any(ctx.needs_input_grad)
        flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums, wts = _cell_major_inputs(
            table.detach().numpy(), classes.numpy(), b0.detach().numpy(), actions.numpy(), height, width, z_cm.dtype,
            keep)
        _filter_forward(cpu_kernels(), flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred,
                        sums, wts)
        if keep:
            ctx.state = (flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums, wts)
        return torch.from_numpy(beliefs[1:, :cells]).permute(2, 0, 1).contiguous()

    @staticmethod
    def backward(ctx, grad_beliefs):
        flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums, wts = ctx.state
        steps, cells, batch = pred.shape
        grad_flat = torch.zeros(flat.shape, dtype=grad_beliefs.dtype)
        grad_z = torch.empty(steps, cells, batch, dtype=grad_beliefs.dtype)
        grad_b0 = torch.empty(cells + 1, batch, dtype=grad_beliefs.dtype)
        cpu_kernels().filter_backward(grad_beliefs.permute(1, 2, 0).contiguous().numpy(), flat, num_actions,
                                      classes_cm, nb, actions_cm, z_cm, beliefs, exact, pred, sums, wts,
                                      grad_flat.numpy(), grad_z.numpy(), grad_b0.numpy())
        # contiguous: a strided gradient sends the bmm backward that receives it down a slow per-batch path
        grad_table = grad_flat.view(9, -1, num_actions).permute(1, 2, 0)  # (C, A, 9)
        return (grad_table, None, grad_b0[:cells].t().contiguous(), None,
                grad_z.permute(2, 0, 1).contiguous(), None, None, None)


def filter_policy_forward(table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm, height, width,
                          exact, keep=True):
    """A training block's observation weighting, filter and policy contraction with ``cpu_kernels`` on numpy arrays
    (``_FusedFilterPolicy`` and ``direct_step``): table (C, A, 9); classes (B, P) int64; b0 (B, P); actions (B, T)
    int64; z_rows (O, U) f_Z on the block's distinct patches and inverse (B, P) int64 the patch of each cell;
    w_kinds (K, O) f_O of the block's distinct observations and obs_index (B, T) int64 the observation of each step;
    q_cm (A, P, B) Q_K, all C-contiguous -> (policy (T, A, B) = sum_s Q_K(s, .) b_t(s), b_T (B, P), what
    ``filter_policy_backward`` needs; ``keep=False`` when no backward follows, which then keeps less).

    Z_t(s) = sum_o f_O(o_t)_o f_Z(s)_o depends on the lane and step only through o_t (K <= 16 distinct 4-bit
    observations in a block) and on the cell only through its patch, so it is the (K, U) product w_kinds @ z_rows
    (one small GEMM) read at (o_t, patch(s)): a gather instead of O = 17 multiply-adds per (step, cell, lane), and
    the backward's sums over the lanes and cells become one scatter onto that (K, U) table and two GEMMs."""
    kernels = cpu_kernels()
    batch, cells = classes.shape
    steps = actions.shape[1]
    dtype = z_rows.dtype
    flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums, wts = _cell_major_inputs(
        table, classes, b0, actions, height, width, dtype, keep)
    kinds_t, rows_t = torch.from_numpy(w_kinds), torch.from_numpy(z_rows)
    obs_table = torch.mm(kinds_t, rows_t).numpy()  # (K, U)
    inverse_cm = np.ascontiguousarray(inverse.T)  # (P, B)
    obs_cm = np.ascontiguousarray(obs_index.T)  # (T, B)
    z_obs = np.empty((steps, cells, batch), dtype)
    kernels.gather_observations(obs_table, obs_cm, inverse_cm, z_obs)
    _filter_forward(kernels, flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, wts)
    policy = np.empty((steps, q_cm.shape[0], batch), dtype)
    kernels.policy_forward(q_cm, beliefs, policy)
    last = np.ascontiguousarray(beliefs[steps, :cells].T)
    state = (flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, wts, kinds_t, rows_t,
             obs_cm, inverse_cm, q_cm)
    return policy, last, state


def filter_policy_backward(state, grad_policy):
    """The backward of ``filter_policy_forward``: grad_policy (T, A, B) C-contiguous -> (grad_flat (9, C*A) of the
    table in the kernels' layout, column c*A + a; grad_b0 (P+1, B), row P scratch; grad_z (O, U) of z_rows; grad_w
    (K, O) of w_kinds; grad_q (A, P, B)), numpy."""
    (flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, wts, kinds_t, rows_t, obs_cm,
     inverse_cm, q_np) = state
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
                            pred, sums, wts, grad_flat, grad_zobs, grad_b0)
    grad_table = torch.empty(kinds_t.shape[0], rows_t.shape[1], dtype=rows_t.dtype)  # (K, U)
    kernels.scatter_observations(grad_zobs, obs_cm, inverse_cm, grad_table.numpy())
    grad_w = torch.mm(grad_table, rows_t.t()).numpy()  # (K, O)
    grad_z = torch.mm(kinds_t.t(), grad_table).numpy()  # (O, U)
    return grad_flat, grad_b0, grad_z, grad_w, grad_q


class _FusedFilterPolicy(torch.autograd.Function):
    """The filter of a BPTT block with the observation weighting before it and the policy's Q-belief contraction
    after it, all cell-major in one Function (``network.forward`` on CPU): the batched matmuls and the layout copies
    around them (~10 tensor ops and their autograd nodes) become a gather from the (observation, patch) table, the
    filter and the policy's lane-vectorised passes (``filter_policy_forward``/``filter_policy_backward``)."""

    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_rows (O, U) f_Z per patch;
        # inverse (B, P) long; w_kinds (K, O) f_O per distinct observation; obs_index (B, T) long; q_cm (A, P, B)
        # Q_K -> (policy (B, T, A) = sum_s Q_K(s, .) b_t(s), b_T (B, P) not differentiable)
        keep = any(ctx.needs_input_grad)
        policy, last, state = filter_policy_forward(
            table.detach().numpy(), classes.numpy(), b0.detach().numpy(), actions.numpy(), z_rows.detach().numpy(),
            inverse.numpy(), w_kinds.detach().numpy(), obs_index.numpy(), q_cm.detach().numpy(), height, width,
            exact, keep)
        last = torch.from_numpy(last)
        ctx.mark_non_differentiable(last)
        if keep:
            ctx.state = state
        return torch.from_numpy(policy).permute(2, 0, 1), last

    @staticmethod
    def backward(ctx, grad_policy, _grad_last):
        grad_flat, grad_b0, grad_z, grad_w, grad_q = filter_policy_backward(
            ctx.state, grad_policy.permute(1, 2, 0).contiguous().numpy())
        num_actions, cells = ctx.state[1], grad_q.shape[1]
        grad_table = torch.from_numpy(grad_flat).view(9, -1, num_actions).permute(1, 2, 0)  # (C, A, 9)
        return (grad_table, None, torch.from_numpy(grad_b0[:cells].T), None, torch.from_numpy(grad_z), None,
                torch.from_numpy(grad_w), None, torch.from_numpy(grad_q), None, None, None)


def filter_and_act(table: torch.Tensor, classes: torch.Tensor, b0: torch.Tensor, actions: torch.Tensor,
                   z_rows: torch.Tensor, inverse: torch.Tensor, w_kinds: torch.Tensor, obs_index: torch.Tensor,
                   q_cm: torch.Tensor, exact: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """A training block's filter and policy contraction on CPU (fused kernels only; ``network.forward``):

        Z_t(s) = sum_o w_kinds[obs_index[:, t], o] z_rows[o, inverse[:, s]];
        b_1..b_T = filter_beliefs(table, classes, b0, actions, Z);  q_t(a) = sum_s Q_K(s, a) b_t(s)

    table (C, A, 9); classes (B, H, W) long; b0 (B, H, W); actions (B, T) long; z_rows (O, U) f_Z on the distinct
    patches and inverse (B, H*W) long the patch of each cell (``patches.distinct_patches``); w_kinds (K, O) f_O on
    the distinct observations and obs_index (B, T) long the observation of each step (``patches.distinct_rows``);
    q_cm (A, H*W, B) -> (q (B, T, A), b_T (B, H, W) detached). Differentiable in table, b0, z_rows, w_kinds, q_cm."""
    batch, height, width = b0.shape
    out, last = _FusedFilterPolicy.apply(table.contiguous(), classes.reshape(batch, -1).long().contiguous(),
                                         b0.reshape(batch, -1).contiguous(), actions.long().contiguous(),
                                         z_rows.contiguous(), inverse.reshape(batch, -1).long().contiguous(),
                                         w_kinds.contiguous(), obs_index.long().contiguous(), q_cm.contiguous(),
                                         height, width, bool(exact))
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
