"""K-step value iteration with per-cell kernels, and its hand-written backward (exact, just cheaper).

    V_0 = 0;  Q_k(s, a) = R(s, a) + sum_n K_{a, c(s)}[n] * V_{k-1}(s + offset_n);  V_k = max_a Q_k;  return Q_K

(SPEC §4.1 VI, with TransNet's per-class kernels of §4.2; |C| = 1 is QMDP-Net). No discount, zero
padding. The kernel a cell needs is gathered from the (|C|, A, 9) table by its class, so one
iteration costs 9*A multiply-adds per cell whatever |C| is (QMDP-Net: one small GEMM).

Why a custom autograd Function: PyTorch's autograd would record ~8 nodes per iteration and push a
dense (A, cells) gradient through every max. But V_k = max_a Q_k routes the gradient to one action
per cell, so for k < K only that action's kernel carries it back: dV_{k-1} = fold(K_{row_k} * dV_k).
The gradients of R and of the kernel table are sums over k of terms filed under the action (table
column) in use at (k, s); since a cell's maximal action rarely changes from one iteration to the
next (~1.5 % of (cell, k) pairs with trained weights), they are computed by summation by parts from
running suffix sums plus a correction at each change. This is the gradient autograd would give
(at ties, like ``torch.max(dim)``, the first maximal action gets it); tests compare the two.

Internal layout is cell-major, (..., H*W, B): the value image plus one appended zero row lets the
3x3 neighbourhood gather be a single ``index_select`` whose out-of-grid taps read that zero, and
``amax(out=...)`` writes each V_k straight into that buffer. Kept for the backward: the values V_k and the
first maximal action of every cell per iteration, (2K - 1) * H*W*B floats (~2.4 MB at B = 100, 10x10,
K = 30), plus TransNet's per-cell kernels (9*A floats per cell).

Two implementations of the same forward and backward (``backend.use_fused``): tensor ops (``_iterate`` and
the tensor half of ``_ValueIteration.backward``; any device) and, on CPU, the fused loops of
``cpu_kernels.vi_forward/vi_backward`` (~4x faster at B = 100, 10x10, K = 30; they keep the same values and
first maximal actions, as int8, for the backward).

Determinism: exact same bits on CPU for the same inputs on a given machine (the fused forward's FMAs, where the
CPU has them, are part of its code, not of the run). On CUDA the gradient sums use
``index_add_`` / ``scatter_add_`` (atomic adds), so the last bits of gradients may vary between runs.
"""

from __future__ import annotations

import numpy as np
import torch

from transnet.models.backend import CPU, cpu_kernels, cpu_permute, use_fused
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


def _iterate(reward, flat, kernels, cells, batch, neigh_idx, k, keep):
    """Run the K iterations. reward (A, X). Returns Q_K (A, X) and, if ``keep``, what the backward needs: the
    values V_0..V_{K-1} (K, P+1, B) (row P: zeros for out-of-grid taps) and, for k = 1..K-1, the first maximal
    action of every cell as A - max_a([Q_k(a) == V_k] * (A - a)) (K-1, X) (exact small integers)."""
    num_actions, x = reward.shape
    values = reward.new_zeros(k if keep else 2, cells + 1, batch)
    first = reward.new_empty(k - 1, x) if keep else None
    q_out = reward.new_empty(num_actions, x)
    q_work = reward.new_empty(num_actions, x)  # Q_k for k < K: one buffer that stays in cache
    descending = torch.arange(num_actions, 0, -1, dtype=reward.dtype, device=reward.device).view(-1, 1)
    # views made once: the loop below is a handful of tensor ops per iteration and Python overhead matters
    value_rows = values.unbind(0)
    value_cells = [v[:cells] for v in value_rows]
    first_rows = first.unbind(0) if keep else None
    if kernels is None:
        # one kernel per action (QMDP-Net): Q = [K | I] @ [N; R], one GEMM whose operand holds R below the
        # 9 neighbourhood rows, so R is added without a copy per iteration
        operand = reward.new_empty(9 + num_actions, x)
        operand[9:] = reward
        lhs = torch.cat([flat.t(), torch.eye(num_actions, dtype=reward.dtype, device=reward.device)], dim=1)
        neigh = operand[:9]
    else:
        neigh = reward.new_empty(9, x)
        kern_taps, neigh_taps = kernels.unbind(0), neigh.unbind(0)
    neigh_rows = neigh.view(9 * cells, batch)
    for it in range(1, k + 1):
        out = q_out if it == k else q_work
        if it == 1:  # V_0 = 0, so Q_1 = R
            out.copy_(reward)
        else:
            torch.index_select(value_rows[(it - 1) if keep else (it - 1) % 2], 0, neigh_idx, out=neigh_rows)
            if kernels is None:
                torch.mm(lhs, operand, out=out)
            else:  # per-cell kernels (9, A, X): 9 fused multiply-adds over (A, X)
                torch.addcmul(reward, kern_taps[0], neigh_taps[0], out=out)
                for n in range(1, 9):
                    out.addcmul_(kern_taps[n], neigh_taps[n])
        if it < k:
            v = value_cells[it if keep else it % 2]
            torch.amax(out.view(num_actions, cells, batch), dim=0, out=v)
            if keep:  # first maximal action, while Q_k is in cache (Q_k itself is not kept)
                torch.ge(out, v.view(1, x), out=out).mul_(descending)
                torch.amax(out, dim=0, out=first_rows[it - 1])
    return q_out, values, first


LANE_BLOCK = 8  # float32 lanes of one AVX2 vector; also the literal 8 of cpu_kernels' lane-blocked per-lane kernels


def _pad_lanes(x: np.ndarray, lanes: int) -> np.ndarray:
    """x (..., B) -> (..., lanes) C-contiguous, the extra lanes zero (x itself when B == lanes)."""
    if x.shape[-1] == lanes:
        return np.ascontiguousarray(x)
    out = np.zeros(x.shape[:-1] + (lanes,), x.dtype)
    out[..., :x.shape[-1]] = x
    return out


def fused_forward(reward: np.ndarray, table: np.ndarray, classes: np.ndarray, height: int, width: int, k: int,
                  keep: bool):
    """Value iteration with ``cpu_kernels`` on numpy arrays (``_ValueIteration`` on CPU, and
    ``direct_step``): reward (A, P, B), table (C, A, 9) C-contiguous, classes (P, B) int64 -> (Q_K (A, P, B), what
    ``fused_backward`` needs, or None unless ``keep``).

    The lane (batch) dimension is padded to a multiple of ``LANE_BLOCK`` with zero rewards (class 0): every lane
    loop then runs whole vectors, with no scalar remainder (B = 100 -> 104: ~20 % faster). The padded lanes are
    independent of the real ones and get zero gradients, so the results are the same bits."""
    kernels = cpu_kernels()
    num_actions, cells, batch = reward.shape
    lanes = -(-batch // LANE_BLOCK) * LANE_BLOCK
    classes_np = _pad_lanes(classes, lanes)
    permute = cpu_permute()
    perm = None  # (table columns, classes as int32) where cpu_permute looks the per-lane kernels up
    if table.shape[0] == 1:  # QMDP-Net: one kernel per action everywhere
        kern = table[0].reshape(1, num_actions, 9, 1)
    elif bool((classes == classes[:, :1]).all()):  # one map for the whole batch (e.g. a realistic map's scenarios)
        kern = kernels.cell_kernels(table, np.ascontiguousarray(classes_np[:, :1]))  # (P, A, 9, 1)
    elif (k >= 2 and reward.dtype == table.dtype and permute is not None
          and permute.usable(table.shape[0], num_actions, lanes, table.dtype)):
        perm = (permute.table_columns(table), classes_np.astype(np.int32))
        kern = np.zeros((1, 1, num_actions * 9, LANE_BLOCK), table.dtype)  # a per-lane placeholder (vi_backward)
    else:
        kern = kernels.cell_kernels_blocked(table, classes_np)  # (P, lanes/8, A*9, 8)
    values = np.empty((k if keep else 2, cells + 1, lanes), table.dtype)
    values[:, cells] = 0  # the out-of-grid row every tap outside the map reads
    values[0] = 0  # V_0 (never read: Q_1 = R)
    best = np.empty((k - 1 if keep else 1, cells, lanes), np.int8)  # one scratch row when not kept
    q_out = np.empty((num_actions, cells, lanes), table.dtype)
    nb = _neighbours(height, width, False)
    if perm is not None:
        permute.vi_forward_perm(_pad_lanes(reward, lanes), perm[0], perm[1], nb, k, values, best, q_out)
    else:
        kernels.vi_forward(_pad_lanes(reward, lanes), kern, nb, k, values, best, q_out)
    state = (table, kern, classes_np, values, best, height, width, perm) if keep else None
    return (q_out if lanes == batch else np.ascontiguousarray(q_out[..., :batch])), state


def fused_backward(state, grad_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The backward of ``fused_forward`` (``state``: what it returned): grad_q (A, P, B) -> (grad_reward (A, P, B),
    grad_table (C, A, 9)). The padded lanes get a zero incoming gradient."""
    table, kern, classes_np, values, best, height, width, perm = state
    cells, batch, lanes = values.shape[1] - 1, grad_q.shape[-1], values.shape[-1]
    grad_np = _pad_lanes(grad_q, lanes)
    grad_reward = np.empty_like(grad_np)
    grad_table = np.zeros(table.shape, grad_q.dtype)
    if perm is not None:  # step K's taps from the table columns (vi_backward has only a placeholder kern)
        step_taps = np.zeros((cells + 1) * (lanes // LANE_BLOCK) * 9 * LANE_BLOCK, grad_q.dtype)
        cpu_permute().step_taps_perm(grad_np, perm[0], perm[1], step_taps)
    else:
        step_taps = np.zeros(0, grad_q.dtype)
    cpu_kernels().vi_backward(grad_np, table, kern, classes_np, _neighbours(height, width, False),
                              _neighbours(height, width, True), values, best, grad_reward, grad_table, step_taps)
    return (grad_reward if lanes == batch else np.ascontiguousarray(grad_reward[..., :batch])), grad_table


def _neighbours(height: int, width: int, mirrored: bool) -> np.ndarray:
    return neighbour_index(height, width, CPU, mirrored=mirrored).numpy()


def _fused_forward(ctx, reward, table, classes, height, width, k, keep):
    """``_ValueIteration.forward`` with ``cpu_kernels`` (``fused_forward``)."""
    q, state = fused_forward(reward.detach().numpy(), table.detach().numpy(), classes.numpy(), height, width, k, keep)
    ctx.fused_state = state
    return torch.from_numpy(q)


def _fused_backward(ctx, grad_q):
    """``_ValueIteration.backward`` with ``cpu_kernels`` (``fused_backward``): (grad_reward, grad_table)."""
    grad_reward, grad_table = fused_backward(ctx.fused_state, grad_q.detach().numpy())
    return torch.from_numpy(grad_reward), torch.from_numpy(grad_table)


class _ValueIteration(torch.autograd.Function):
    @staticmethod
    def forward(ctx, reward, table, classes, height, width, k, fused):
        # reward (A, P, B), table (C, A, 9), classes (P, B) long -> Q_K (A, P, B)
        keep = any(ctx.needs_input_grad[:2])
        ctx.fused = fused
        if fused:
            return _fused_forward(ctx, reward, table, classes, height, width, k, keep)
        num_actions, cells, batch = reward.shape
        num_classes = table.shape[0]
        x = cells * batch
        reward = reward.reshape(num_actions, x)
        flat = table.permute(2, 0, 1).reshape(9, num_classes * num_actions)  # (9, C*A), column c*A + a
        kernels = None if num_classes == 1 else _cell_kernels(flat, classes.reshape(-1), num_actions)
        neigh_idx = neighbour_index(height, width, reward.device).view(-1)
        q_out, values, first = _iterate(reward, flat, kernels, cells, batch, neigh_idx, k, keep)
        if keep:
            ctx.save_for_backward(classes)  # an input; the intermediates below are ours to keep (read-only)
            ctx.flat, ctx.values, ctx.first, ctx.kernels = flat, values, first, kernels
            ctx.dims = (num_actions, num_classes, cells, batch, height, width, k)
        return q_out.view(num_actions, cells, batch)

    @staticmethod
    def backward(ctx, grad_q):
        if ctx.fused:
            return _fused_backward(ctx, grad_q) + (None,) * 5
        classes, = ctx.saved_tensors
        flat, values, first, kernels = ctx.flat, ctx.values, ctx.first, ctx.kernels
        num_actions, num_classes, cells, batch, height, width, k = ctx.dims
        x = cells * batch
        device = grad_q.device
        classes = classes.reshape(-1)
        grad_q = grad_q.reshape(num_actions, x)
        grad_reward = grad_q.clone()
        grad_flat = torch.zeros_like(flat)  # (9, C*A) gradient of the table, column c*A + a
        if k == 1:  # Q_1 = R: no kernel involved
            return grad_reward.view(num_actions, cells, batch), grad_flat.new_zeros(num_classes, num_actions, 9), \
                None, None, None, None, None
        neigh_idx = neighbour_index(height, width, device).view(-1)
        fold_idx = _fold_index(height, width, device)
        taps = grad_q.new_zeros(9 * cells + 1, batch)  # dL/d(neighbourhood taps); the last row stays 0
        tap_view = taps[:9 * cells].view(9, x)

        neigh_buf = grad_q.new_empty(9 * cells, batch)
        neigh_view = neigh_buf.view(9, x)
        value_rows = values.unbind(0)

        def neighbourhood(it):
            torch.index_select(value_rows[it], 0, neigh_idx, out=neigh_buf)
            return neigh_view

        # The maximal action of every cell at iterations 1..K-1 (first index on ties, like torch.max(dim));
        # clamped because a NaN value has no maximal action.
        best_f = torch.sub(num_actions, first).clamp_(0, num_actions - 1)  # (K-1, X), float: cheap arithmetic
        best = best_f.long()
        offset = classes * num_actions if num_classes > 1 else None  # column c*A + a of the flat table

        # Events: cells whose maximal action differs from the iteration below (rare once the values settle),
        # as (it, cell) sorted by descending it (the loop's order), cells ascending within an iteration.
        changed = (best_f[1:] - best_f[:-1]).nonzero()  # (E, 2): (it - 2, cell) for it = 2..K-1
        order = torch.argsort(-changed[:, 0], stable=True)
        at, cell = changed[order, 0] + 2, changed[order, 1]
        counts = [0, 0] + (torch.bincount(changed[:, 0], minlength=k - 2).tolist() if k > 2 else [])
        sizes = [counts[it] for it in range(k - 1, 1, -1)]  # events per iteration, in the loop's order
        per_it = dict(zip(range(k - 1, 1, -1), cell.split(sizes)))
        new_best, old_best = best[at - 1, cell], best[at - 2, cell]  # action at iteration it and at it - 1
        cell_offset = None if offset is None else offset.index_select(0, cell)
        new_col = new_best if offset is None else cell_offset + new_best
        old_col = old_best if offset is None else cell_offset + old_best
        next_cols = dict(zip(range(k - 1, 1, -1), old_col.split(sizes)))  # the columns they switch to below

        fold_buf = grad_q.new_empty(9 * cells, batch)
        fold_view = fold_buf.view(9, cells, batch)

        def fold():  # transpose of the neighbourhood gather: each cell collects its 9 taps -> (X,)
            torch.index_select(taps, 0, fold_idx, out=fold_buf)
            return fold_view.sum(0).view(x)

        # step K: the incoming gradient is dense over the actions
        neigh = neighbourhood(k - 1)
        if num_classes == 1:
            grad_flat.addmm_(neigh, grad_q.t())
            torch.mm(flat, grad_q, out=tap_view)
        else:  # per-cell kernels: the table gradient sums the cells of each class (a GEMM with the class one-hot)
            per_cell = (neigh.unsqueeze(1) * grad_q.unsqueeze(0)).view(9 * num_actions, x)  # (9*A, X)
            onehot = torch.nn.functional.one_hot(classes, num_classes).to(per_cell.dtype)  # (X, C)
            grad_flat += (per_cell @ onehot).view(9, num_actions, num_classes).transpose(1, 2).reshape(9, -1)
            per_action, grads = kernels.unbind(1), grad_q.unbind(0)
            torch.mul(per_action[0], grads[0], out=tap_view)
            for a in range(1, num_actions):
                tap_view.addcmul_(per_action[a], grads[a])
        grad_v = fold()  # dL/dV_{K-1}

        # Steps K-1 .. 1: dQ_k = onehot(best_k) * dV_k, so dV_{k-1} = fold(K_{col_k} * dV_k). R gets dV_k in
        # action best_k, the table gets W_k = N_{k-1} * dV_k in column col_k. By summation by parts,
        # sum_k e(col_k) W_k = e(col_lowest) S_lowest + sum over events (e(col_k) - e(col_{k-1})) S_k, with
        # suffix sums S_k = sum_{j >= k} W_j: one running sum, plus a snapshot of the event cells.
        run_r = grad_q.new_empty(k - 1, x)  # run_r[it - 1] = sum_{j >= it} dV_j
        run_rows = run_r.unbind(0)
        run_t = grad_q.new_zeros(9, x)  # S_it
        snap_t = []  # S_it at the event cells of iteration it >= 3, in the loop's order
        kern = None  # (9, X): kernel of each cell's maximal action at the current iteration
        for it in range(k - 1, 0, -1):
            if it == k - 1:
                run_rows[it - 1].copy_(grad_v)
            else:
                torch.add(run_rows[it], grad_v, out=run_rows[it - 1])
            if it == 1:  # V_0 = 0: no kernel gradient and nothing further back
                break
            if kern is None:
                col = best[it - 1] if offset is None else offset + best[it - 1]
                kern = flat.index_select(1, col)
            elif counts[it + 1]:
                kern.index_copy_(1, per_it[it + 1], flat.index_select(1, next_cols[it + 1]))
            run_t.addcmul_(neighbourhood(it - 1), grad_v)
            if it >= 3 and counts[it]:
                snap_t.append(run_t.index_select(1, per_it[it]))
            torch.mul(kern, grad_v, out=tap_view)
            grad_v = fold()

        flat_reward = grad_reward.view(-1)  # index a * X + cell
        flat_reward.index_add_(0, best[0] * x + torch.arange(x, device=device), run_rows[0])
        if len(at):
            val = run_r[at - 1, cell]
            flat_reward.index_add_(0, torch.cat([new_best * x + cell, old_best * x + cell]), torch.cat([val, -val]))
        if k > 2:
            grad_flat.index_add_(1, best[1] if offset is None else offset + best[1], run_t)
        if snap_t:
            late = at >= 3
            val = torch.cat(snap_t, dim=1)
            grad_flat.index_add_(1, torch.cat([new_col[late], old_col[late]]), torch.cat([val, -val], dim=1))

        grad_table = grad_flat.view(9, num_classes, num_actions).permute(1, 2, 0)
        return grad_reward.view(num_actions, cells, batch), grad_table, None, None, None, None, None


def value_iteration(reward: torch.Tensor, table: torch.Tensor, classes: torch.Tensor, k: int,
                    backend: str | None = None) -> torch.Tensor:
    """Q_K of K-step value iteration.

    reward (B, A, H, W); table (C, A, 9) softmax kernels; classes (B, H, W) long in [0, C) -> Q_K (B, A, H, W).
    Differentiable in ``reward`` and ``table`` (custom backward, see module docstring). ``backend``: "auto"
    (default), "fused" (numba CPU kernels) or "tensor" (tensor ops; any device), see ``backend.use_fused``.
    """
    batch, num_actions, height, width = reward.shape
    r_cm = reward.reshape(batch, num_actions, height * width).permute(1, 2, 0).contiguous()  # (A, P, B)
    c_cm = classes.reshape(batch, height * width).t().contiguous()  # (P, B)
    q_cm = value_iteration_cell_major(r_cm, table, c_cm, height, width, k, backend)
    return q_cm.permute(2, 0, 1).reshape(batch, num_actions, height, width)


def value_iteration_cell_major(reward: torch.Tensor, table: torch.Tensor, classes: torch.Tensor, height: int,
                               width: int, k: int, backend: str | None = None) -> torch.Tensor:
    """``value_iteration`` in the internal layout: reward (A, H*W, B), classes (H*W, B) -> Q_K (A, H*W, B)."""
    if k < 1:
        raise ValueError(f"value iteration needs k >= 1, got {k}")
    fused = use_fused(reward, table, choice=backend)
    return _ValueIteration.apply(reward.contiguous(), table.contiguous(), classes.long().contiguous(), height, width,
                                 int(k), fused)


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
