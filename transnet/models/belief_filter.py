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

import torch

from transnet.models.backend import cpu_kernels, use_fused
from transnet.models.transition import neighbour_index, predict


def _cell_major_inputs(table, classes, b0, actions, height, width, dtype):
    """What both fused filters hand the kernels: (flat (9, C*A) table, A, classes (P+1, B) with a zero row P for
    out-of-grid taps, nb (9, P), actions (T, B), beliefs (T+1, P+1, B) tensor with b_0 in row 0, pred (T, P, B),
    sums (T, B)); numpy views except ``beliefs``."""
    batch, cells = classes.shape
    steps = actions.shape[1]
    nb = neighbour_index(height, width, torch.device("cpu")).numpy()
    num_classes, num_actions, _ = table.shape
    flat = table.detach().permute(2, 0, 1).reshape(9, num_classes * num_actions).contiguous().numpy()
    classes_cm = torch.cat([classes.t(), classes.new_zeros(1, batch)]).contiguous().numpy()
    beliefs = torch.zeros(steps + 1, cells + 1, batch, dtype=dtype)
    beliefs[0, :cells] = b0.t()
    actions_cm = actions.t().contiguous().numpy()
    pred = torch.empty(steps, cells, batch, dtype=dtype).numpy()
    sums = torch.empty(steps, batch, dtype=dtype).numpy()
    return flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums


class _FusedFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_obs, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_obs (B, T, P) -> (B, T, P)
        cells = classes.shape[1]
        flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums = _cell_major_inputs(
            table, classes, b0, actions, height, width, z_obs.dtype)
        z_cm = z_obs.detach().permute(1, 2, 0).contiguous().numpy()  # (T, P, B)
        cpu_kernels().filter_forward(flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs.numpy(), exact,
                                     pred, sums)
        if any(ctx.needs_input_grad):
            ctx.state = (flat, num_actions, classes_cm, nb, actions_cm, z_cm, beliefs.numpy(), exact, pred, sums)
        return beliefs[1:, :cells].permute(2, 0, 1).contiguous()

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


class _FusedFilterPolicy(torch.autograd.Function):
    """The filter of a BPTT block with the observation weighting before it and the policy's Q-belief contraction
    after it, all cell-major in one Function (``network.forward`` on CPU): the two batched matmuls and the layout
    copies around them (~10 tensor ops and their autograd nodes) become four lane-vectorised passes."""

    @staticmethod
    def forward(ctx, table, classes, b0, actions, z_cm, w_obs, q_cm, height, width, exact):
        # table (C, A, 9); classes (B, P) long; b0 (B, P); actions (B, T) long; z_cm (O, P, B) f_Z; w_obs (B, T, O)
        # f_O(o_t); q_cm (A, P, B) Q_K -> (policy (B, T, A) = sum_s Q_K(s, .) b_t(s), b_T (B, P) not differentiable)
        kernels = cpu_kernels()
        batch, cells = classes.shape
        steps = actions.shape[1]
        dtype = z_cm.dtype
        flat, num_actions, classes_cm, nb, actions_cm, beliefs, pred, sums = _cell_major_inputs(
            table, classes, b0, actions, height, width, dtype)
        w_cm = w_obs.detach().permute(1, 2, 0).contiguous().numpy()  # (T, O, B)
        z_np, q_np = z_cm.detach().numpy(), q_cm.detach().numpy()
        z_obs = torch.empty(steps, cells, batch, dtype=dtype).numpy()
        kernels.weigh_observations(w_cm, z_np, z_obs)
        beliefs_np = beliefs.numpy()
        kernels.filter_forward(flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs_np, exact, pred, sums)
        policy = torch.empty(steps, q_cm.shape[0], batch, dtype=dtype)
        kernels.policy_forward(q_np, beliefs_np, policy.numpy())
        last = beliefs[steps, :cells].t().contiguous()
        ctx.mark_non_differentiable(last)
        if any(ctx.needs_input_grad):
            ctx.state = (flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs_np, exact, pred, sums, w_cm,
                         z_np, q_np)
        return policy.permute(2, 0, 1), last

    @staticmethod
    def backward(ctx, grad_policy, _grad_last):
        flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact, pred, sums, w_cm, z_np, q_np = ctx.state
        kernels = cpu_kernels()
        steps, cells, batch = pred.shape
        dtype = grad_policy.dtype
        grad_beliefs = torch.empty(steps, cells, batch, dtype=dtype).numpy()
        grad_q = torch.empty(q_np.shape, dtype=dtype)
        kernels.policy_backward(grad_policy.permute(1, 2, 0).contiguous().numpy(), q_np, beliefs, grad_beliefs,
                                grad_q.numpy())
        grad_flat = torch.zeros(flat.shape, dtype=dtype)
        grad_zobs = torch.empty(steps, cells, batch, dtype=dtype).numpy()
        grad_b0 = torch.empty(cells + 1, batch, dtype=dtype)
        kernels.filter_backward(grad_beliefs, flat, num_actions, classes_cm, nb, actions_cm, z_obs, beliefs, exact,
                                pred, sums, grad_flat.numpy(), grad_zobs, grad_b0.numpy())
        grad_w = torch.empty(w_cm.shape, dtype=dtype)
        grad_z = torch.empty(z_np.shape, dtype=dtype)
        kernels.weigh_observations_backward(grad_zobs, w_cm, z_np, grad_w.numpy(), grad_z.numpy())
        grad_table = grad_flat.view(9, -1, num_actions).permute(1, 2, 0)  # (C, A, 9)
        return (grad_table, None, grad_b0[:cells].t(), None, grad_z, grad_w.permute(2, 0, 1), grad_q,
                None, None, None)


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
