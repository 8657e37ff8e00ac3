"""K-step value iteration with per-cell kernels, and its hand-written backward (exact, just cheaper).

    V_0 = 0;  Q_k(s, a) = R(s, a) + sum_n K_{a, c(s)}[n] * V_{k-1}(s + offset_n);  V_k = max_a Q_k;  return Q_K

(SPEC §4.1 VI, with TransNet's per-class kernels of §4.2; |C| = 1 is QMDP-Net). No discount, zero
padding. The kernel a cell needs is gathered from the (|C|, A, 9) table by its class, so one
iteration costs 9*A multiply-adds per cell whatever |C| is.

Why a custom autograd Function: PyTorch's autograd would record ~8 nodes per iteration and, in
backward, push a dense (A, cells) gradient through every max. But V_k = max_a Q_k routes the
gradient to one action per cell, so for k < K only that action's kernel carries it backwards:
dV_{k-1} = fold(K_{a*(s), c(s)} * dV_k). The backward below does exactly that; it is the gradient
of the same function autograd would differentiate (a subgradient at ties: like ``torch.max(dim)``,
the first maximal action gets it).

Internal layout is cell-major, (..., H*W, B): the value image plus one appended zero row lets the
3x3 neighbourhood gather be a single ``index_select`` whose out-of-grid taps read that zero, and
``amax(out=...)`` writes each V_k straight into that buffer.

Determinism: exact same bits on CPU for the same inputs. On CUDA the gradient sums use
``index_add_`` / ``scatter_add_`` (atomic adds), so the last bits of gradients may vary between runs.
"""

from __future__ import annotations

import torch

from transnet.models.transition import neighbour_index


def _fold_index(height: int, width: int, device: torch.device) -> torch.Tensor:
    """(9*P,) rows of a flattened (9*P + 1, B) tap buffer to sum into each cell: the transpose of the
    neighbourhood gather (cell p' collects tap n from p = p' - offset_n); row 9*P holds zeros."""
    cells = height * width
    mirrored = neighbour_index(height, width, device, mirrored=True)  # (9, P)
    taps = torch.arange(9, device=device).view(9, 1) * cells
    return torch.where(mirrored == cells, torch.full_like(mirrored, 9 * cells), mirrored + taps).view(-1)


def _cell_kernels(flat: torch.Tensor, classes: torch.Tensor, num_actions: int) -> torch.Tensor:
    """flat (9, C*A) kernel table (column c*A + a), classes (X,) -> (9, A, X) kernels of every cell."""
    rows = classes.view(1, -1) * num_actions + torch.arange(num_actions, device=classes.device).view(-1, 1)
    return flat.index_select(1, rows.view(-1)).view(9, num_actions, -1)


def _bellman(neigh: torch.Tensor, reward: torch.Tensor, flat: torch.Tensor, cell_kernels, out: torch.Tensor):
    """out (A, X) = reward + sum_n kernel[n, a] * neigh[n]; neigh (9, X)."""
    if cell_kernels is None:  # one kernel per action (QMDP-Net): a single GEMM
        return torch.addmm(reward, flat.t(), neigh, out=out)
    torch.addcmul(reward, cell_kernels[0], neigh[0], out=out)
    for n in range(1, 9):  # 9 fused multiply-adds over (A, X); the tap loop is what makes it memory-friendly
        out.addcmul_(cell_kernels[n], neigh[n])
    return out


class _ValueIteration(torch.autograd.Function):
    @staticmethod
    def forward(ctx, reward, table, classes, height, width, k):
        # reward (A, P, B), table (C, A, 9), classes (P, B) long -> Q_K (A, P, B)
        num_actions, cells, batch = reward.shape
        num_classes = table.shape[0]
        x = cells * batch
        reward = reward.reshape(num_actions, x)
        flat = table.permute(2, 0, 1).reshape(9, num_classes * num_actions)  # (9, C*A), column c*A + a
        kernels = None if num_classes == 1 else _cell_kernels(flat, classes.reshape(-1), num_actions)
        neigh_idx = neighbour_index(height, width, reward.device).view(-1)
        keep = any(ctx.needs_input_grad[:2])
        # values V_0..V_{K-1} (+ a zero row for out-of-grid taps); Q_1..Q_{K-1} only if backward needs them
        values = reward.new_zeros(k if keep else 2, cells + 1, batch)
        qs = reward.new_empty(max(k - 1, 0) if keep else 1, num_actions, x)
        q_out = reward.new_empty(num_actions, x)
        for it in range(1, k + 1):
            prev = values[it - 1 if keep else (it - 1) % 2]
            if it == 1:  # V_0 = 0, so Q_1 = R
                out = q_out if k == 1 else qs[0 if keep else 0]
                out.copy_(reward)
            else:
                neigh = prev.index_select(0, neigh_idx).view(9, x)
                out = q_out if it == k else qs[it - 1 if keep else 0]
                _bellman(neigh, reward, flat, kernels, out)
            if it < k:
                torch.amax(out.view(num_actions, cells, batch), dim=0, out=values[it if keep else it % 2, :cells])
        if keep:
            ctx.save_for_backward(flat, classes, values, qs, kernels if kernels is not None else flat.new_empty(0))
            ctx.dims = (num_actions, num_classes, cells, batch, height, width, k)
        return q_out.view(num_actions, cells, batch)

    @staticmethod
    def backward(ctx, grad_q):
        flat, classes, values, qs, kernels = ctx.saved_tensors
        num_actions, num_classes, cells, batch, height, width, k = ctx.dims
        x = cells * batch
        classes = classes.reshape(-1)
        grad_q = grad_q.reshape(num_actions, x)
        neigh_idx = neighbour_index(height, width, grad_q.device).view(-1)
        fold_idx = _fold_index(height, width, grad_q.device)

        grad_reward = grad_q.clone()
        grad_flat = torch.zeros_like(flat)  # (9, C*A)
        taps = grad_q.new_zeros(9 * cells + 1, batch)  # tap buffer for the fold; last row stays 0

        def fold():
            return taps.index_select(0, fold_idx).view(9, cells, batch).sum(0).view(x)

        if k == 1:  # Q_1 = R: no kernel involved
            return grad_reward.view(num_actions, cells, batch), grad_flat.new_zeros(num_classes, num_actions, 9), \
                None, None, None, None

        # step K: the incoming gradient is dense over actions
        neigh = values[k - 1].index_select(0, neigh_idx).view(9, x)
        if num_classes == 1:
            grad_flat += neigh @ grad_q.t()
            torch.mm(flat, grad_q, out=taps[:9 * cells].view(9, x))
        else:
            rows = classes.view(1, x) * num_actions + torch.arange(num_actions, device=classes.device).view(-1, 1)
            grad_flat.index_add_(1, rows.view(-1), (neigh.unsqueeze(1) * grad_q.unsqueeze(0)).view(9, -1))
            torch.sum(kernels * grad_q.unsqueeze(0), dim=1, out=taps[:9 * cells].view(9, x))
        grad_v = fold()  # dL/dV_{K-1}

        # steps K-1 .. 1: only the (first) maximal action of each cell passes the gradient on
        wts = torch.arange(num_actions, 0, -1, device=qs.device, dtype=torch.uint8).view(1, -1, 1)
        hit = qs == values[1:k, :cells].reshape(k - 1, 1, x)
        best = num_actions - (hit.to(torch.uint8) * wts).amax(1).long()  # (K-1, X) first argmax of Q_1..Q_{K-1}
        best_rows = classes.view(1, x) * num_actions + best  # column of the flat table for that action
        for it in range(k - 1, 0, -1):
            grad_reward.scatter_add_(0, best[it - 1].view(1, x), grad_v.view(1, x))
            if it == 1:  # V_0 = 0: no kernel gradient and nothing further back
                break
            rows = best_rows[it - 1]
            neigh = values[it - 1].index_select(0, neigh_idx).view(9, x)
            grad_flat.index_add_(1, rows, neigh * grad_v)
            torch.mul(flat.index_select(1, rows), grad_v, out=taps[:9 * cells].view(9, x))
            grad_v = fold()

        grad_table = grad_flat.view(9, num_classes, num_actions).permute(1, 2, 0)
        return grad_reward.view(num_actions, cells, batch), grad_table, None, None, None, None


def value_iteration(reward: torch.Tensor, table: torch.Tensor, classes: torch.Tensor, k: int) -> torch.Tensor:
    """Q_K of K-step value iteration.

    reward (B, A, H, W); table (C, A, 9) softmax kernels; classes (B, H, W) long in [0, C) -> Q_K (B, A, H, W).
    Differentiable in ``reward`` and ``table`` (custom backward, see module docstring).
    """
    batch, num_actions, height, width = reward.shape
    if k < 1:
        raise ValueError(f"value iteration needs k >= 1, got {k}")
    r_cm = reward.reshape(batch, num_actions, height * width).permute(1, 2, 0).contiguous()  # (A, P, B)
    c_cm = classes.reshape(batch, height * width).t().contiguous()  # (P, B)
    q_cm = _ValueIteration.apply(r_cm, table.contiguous(), c_cm, height, width, int(k))
    return q_cm.permute(2, 0, 1).reshape(batch, num_actions, height, width)


def value_iteration_reference(reward: torch.Tensor, table: torch.Tensor, classes: torch.Tensor, k: int) -> torch.Tensor:
    """The same function written plainly with autograd (slow; for tests). Same shapes as ``value_iteration``."""
    from transnet.models.transition import neighbourhoods

    batch, num_actions, height, width = reward.shape
    cells = height * width
    kern = table[classes.reshape(batch, cells)]  # (B, P, A, 9)
    r = reward.reshape(batch, num_actions, cells)
    v = reward.new_zeros(batch, height, width)
    q = r
    for _ in range(k):
        neigh = neighbourhoods(v)  # (B, 9, P)
        q = r + torch.einsum("bpan,bnp->bap", kern, neigh)
        v = q.max(dim=1).values.view(batch, height, width)
    return q.view(batch, num_actions, height, width)
