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


def _iterate(reward, flat, kernels, cells, batch, neigh_idx, k, keep):
    """Run the K iterations. reward (A, X). Returns Q_K (A, X) and, if ``keep``, the values V_0..V_{K-1}
    (K, P+1, B) (row P: zeros for out-of-grid taps) and Q_1..Q_{K-1} (K-1, A, X) for the backward."""
    num_actions, x = reward.shape
    values = reward.new_zeros(k if keep else 2, cells + 1, batch)
    qs = reward.new_empty(k - 1 if keep else 1, num_actions, x)
    q_out = reward.new_empty(num_actions, x)
    for it in range(1, k + 1):
        out = q_out if it == k else qs[it - 1 if keep else 0]
        if it == 1:  # V_0 = 0, so Q_1 = R
            out.copy_(reward)
        else:
            neigh = values[it - 1 if keep else (it - 1) % 2].index_select(0, neigh_idx).view(9, x)
            _bellman(neigh, reward, flat, kernels, out)
        if it < k:
            torch.amax(out.view(num_actions, cells, batch), dim=0, out=values[it if keep else it % 2, :cells])
    return q_out, values, qs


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
        q_out, values, qs = _iterate(reward, flat, kernels, cells, batch, neigh_idx, k, keep)
        if keep:
            ctx.save_for_backward(reward, classes)  # inputs; the intermediates below are ours to keep
            ctx.flat, ctx.values, ctx.qs, ctx.kernels = flat, values, qs, kernels
            ctx.dims = (num_actions, num_classes, cells, batch, height, width, k)
            ctx.consumed = False  # the backward overwrites qs; a second backward recomputes them
        return q_out.view(num_actions, cells, batch)

    @staticmethod
    def backward(ctx, grad_q):
        reward, classes = ctx.saved_tensors
        flat, values, qs, kernels = ctx.flat, ctx.values, ctx.qs, ctx.kernels
        num_actions, num_classes, cells, batch, height, width, k = ctx.dims
        x = cells * batch
        device = grad_q.device
        classes = classes.reshape(-1)
        grad_q = grad_q.reshape(num_actions, x)
        grad_reward = grad_q.clone()
        grad_flat = torch.zeros_like(flat)  # (9, C*A) gradient of the table, column c*A + a
        if k == 1:  # Q_1 = R: no kernel involved
            return grad_reward.view(num_actions, cells, batch), grad_flat.new_zeros(num_classes, num_actions, 9), \
                None, None, None, None
        neigh_idx = neighbour_index(height, width, device).view(-1)
        fold_idx = _fold_index(height, width, device)
        taps = grad_q.new_zeros(9 * cells + 1, batch)  # dL/d(neighbourhood taps); the last row stays 0
        tap_view = taps[:9 * cells].view(9, x)

        def neighbourhood(it):
            return values[it].index_select(0, neigh_idx).view(9, x)

        # The maximal action of every cell at iterations 1..K-1 (first index on ties, like torch.max(dim)).
        # The saved Q_k are overwritten by the indicator [Q_k == V_k]; a second backward recomputes them.
        if ctx.consumed:
            qs = _iterate(reward.reshape(num_actions, x), flat, kernels, cells, batch, neigh_idx, k, True)[2]
        ctx.consumed = True
        hit = torch.ge(qs, values[1:k, :cells].reshape(k - 1, 1, x), out=qs)  # (K-1, A, X), 1.0 where maximal
        if bool((hit.view(k - 1, -1).sum(1) == x).all()):  # no ties: hit is one-hot (row sums exact below 2^24)
            weights = torch.arange(num_actions, device=device, dtype=hit.dtype).view(1, 1, -1)
            best = torch.matmul(weights, hit).view(k - 1, x).long()
        else:
            weights = torch.arange(num_actions, 0, -1, device=device, dtype=hit.dtype).view(1, -1, 1)
            best = num_actions - (hit * weights).amax(1).long()
        rows = classes.view(1, x) * num_actions + best  # (K-1, X): table column in use at (iteration, cell)
        # cells whose maximal action differs from the iteration below (rare once the values settle)
        changed = (best[1:] != best[:-1]).nonzero()  # (E, 2): (it - 2, cell) for it = 2..K-1, sorted by it
        counts = torch.bincount(changed[:, 0], minlength=k - 2).tolist() if k > 2 else []
        change_cells = dict(zip(range(2, k), changed[:, 1].split(counts)))

        grad_v = grad_q.new_empty(k - 1, x)  # dL/dV_1 .. dL/dV_{K-1}

        def fold(into):  # transpose of the neighbourhood gather: each cell collects its 9 taps
            torch.sum(taps.index_select(0, fold_idx).view(9, cells, batch), dim=0, out=into.view(cells, batch))

        # step K: the incoming gradient is dense over the actions
        neigh = neighbourhood(k - 1)
        if num_classes == 1:
            grad_flat.addmm_(neigh, grad_q.t())
            torch.mm(flat, grad_q, out=tap_view)
        else:
            all_rows = classes.view(1, x) * num_actions + torch.arange(num_actions, device=device).view(-1, 1)
            grad_flat.index_add_(1, all_rows.view(-1), (neigh.unsqueeze(1) * grad_q.unsqueeze(0)).view(9, -1))
            torch.sum(kernels * grad_q.unsqueeze(0), dim=1, out=tap_view)
        fold(grad_v[k - 2])

        # Steps K-1 .. 2: dQ_k = onehot(best_k) * dV_k, so dV_{k-1} = fold(K_{row_k} * dV_k), and the table gets
        # W_k = N_{k-1} * dV_k in column row_k. By summation by parts, sum_k e(row_k) W_k =
        # e(row_2) S_2 + sum over changes (e(row_k) - e(row_{k-1})) S_k, with suffix sums S_k = sum_{j >= k} W_j:
        # one running sum, plus a few columns where a cell's maximal action changes.
        run = grad_q.new_zeros(9, x)  # S_k
        snapshots = []  # S_k at the cells that change at k, for k = K-1 .. 3
        kern = None  # (9, X): kernel of each cell's maximal action at the current iteration
        for it in range(k - 1, 1, -1):
            if kern is None:
                kern = flat.index_select(1, rows[it - 1])
            elif change_cells[it + 1].numel():
                up = change_cells[it + 1]
                kern.index_copy_(1, up, flat.index_select(1, rows[it - 1].index_select(0, up)))
            run.addcmul_(neighbourhood(it - 1), grad_v[it - 1])
            if it >= 3 and change_cells[it].numel():
                snapshots.append(run.index_select(1, change_cells[it]))
            torch.mul(kern, grad_v[it - 1], out=tap_view)
            fold(grad_v[it - 2])

        grad_reward.scatter_add_(0, best, grad_v)  # dQ_k = onehot(best_k) * dV_k summed over k = 1..K-1
        if k > 2:
            grad_flat.index_add_(1, rows[1], run)
        if snapshots:  # changes at k = 3..K-1, in the loop's order (descending k)
            late = changed[:, 0] >= 1  # k >= 3
            order = torch.argsort(-changed[late, 0], stable=True)  # descending k, cells ascending within k
            at, cell = changed[late][order, 0] + 2, changed[late][order, 1]
            idx = torch.cat([rows[at - 1, cell], rows[at - 2, cell]])
            val = torch.cat(snapshots, dim=1)
            grad_flat.index_add_(1, idx, torch.cat([val, -val], dim=1))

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
