"""QMDP expert on the ground-truth POMDP (SPEC §2), batched over N episodes.

Two experts behind one switch (SPEC Q9):

* default = the LCI expert, quirks included [LCI qmdp_expert.py]: reward -1 per action in a free cell, an
  extra -1 when the *intended* move hits an obstacle, R(goal, Stay) = +1, 0 in obstacles, goal not absorbing;
  in-place (Gauss-Seidel) value iteration from V = 0 with a floor at 0 for (d+1)·max(H, W) sweeps (γ = 0.99);
  Q(s, a) = R + Σ T V (no γ); the binomial observation likelihood C(4, k) p^k (1-p)^(4-k).
* ``exact_expert`` = QN's expert [QN grid.py, utils/qmdp.py]: -0.1 per step, -10 for a collision, +20 for the
  transition into the goal, the goal absorbing with reward 0 (in the belief filter too, as in QN's model),
  value iteration to convergence with γ = 0.99, Q = Σ T (R + γ V) rounded to float32 as QN stores it, the
  exact likelihood. On the authors' 500 test scenarios it reproduces their recorded expert actions exactly.

Both use the environment's slip model for T, exact Bayes belief updates (keeping the prediction when the
posterior vanishes) and argmax with ties to the lowest action index.

The model is a *successor structure*, reusable for other state spaces (the V2 expert's (cell, gate) states):
``succ`` (N, S, K) int64 = state reached by outcome k, ``prob`` (N, A, K) = probability of outcome k under
action a, ``reward`` (N, S, A), ``valid`` (N, S) = states whose value is updated (others keep V = 0). For the
2-D grid, K = 5 executed directions and S = H·W linear cells.

Speed: in-place row-major Gauss-Seidel over a 4-neighbour stencil equals updating the anti-diagonals
r + c = const in increasing order (a cell reads new values from N and W, old ones from S and E either way),
so each anti-diagonal is one vectorised update across all episodes; successive sweeps are pipelined (see
``gauss_seidel_vi``), bit-identical to the plain loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transnet.domains.pomdp import NUM_ACTIONS, STAY, blocked_moves, neighbour_bits, obs_likelihood, predict

GAMMA = 0.99
# QN's rewards [QN params]: per step, collision, transition into the goal
QN_R_STEP, QN_R_OBST, QN_R_GOAL = -0.1, -10.0, 20.0


@dataclass(frozen=True)
class ExpertConfig:
    exact_expert: bool = False  # QN's expert exactly (SPEC §2 option); the switches below apply to the LCI expert
    exact_z: bool = False  # LCI expert with the exact likelihood instead of the binomial quirk
    value_floor: bool = True  # LCI's max(0, .) in every backup
    sweeps: int | None = None  # None: (d + 1) · max(H, W) with d = 2 state dimensions
    gamma: float = GAMMA
    gamma_in_q: bool = False  # LCI omits γ in Q(s, a)
    tol: float = 1e-9  # exact expert: stop an episode's VI when max |ΔV| < tol
    max_iter: int = 10_000  # exact expert: iteration cap [QN utils/qmdp.py]

    @property
    def binomial_z(self) -> bool:
        return not (self.exact_expert or self.exact_z)


@dataclass
class SuccessorModel:
    """Tabular MDP of N episodes in successor form (shapes in the module docstring)."""

    succ: np.ndarray  # (N, S, K) int64
    prob: np.ndarray  # (N, A, K) float64
    reward: np.ndarray  # (N, S, A) float64
    valid: np.ndarray  # (N, S) bool
    # (N,) p_move when K = A and prob[a, k] = p if k == a else (1 - p) / 4 (the slip model): the backup then
    # uses sum_k prob[a, k] ev_k = (p - q) ev_a + q sum_k ev_k, a third of the work. None: generic sum.
    slip_p: np.ndarray | None = None

    def slip_coefficients(self) -> tuple[np.ndarray, np.ndarray] | None:
        """((N, 1) p - q, (N, 1) q) for the fast backup, or None."""
        if self.slip_p is None:
            return None
        p = np.asarray(self.slip_p, dtype=np.float64)
        q = (1.0 - p) / 4.0
        return (p - q)[:, None], q[:, None]


# ---------------------------------------------------------------- 2-D grid model


def step_targets(grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """grids (N, H, W) -> (succ (N, S, 5) int64 cell reached by executing direction d, blocked (N, S, 5) bool).

    A blocked move stays in place; Stay (d = 4) never is blocked.
    """
    N, H, W = grids.shape
    blocked = blocked_moves(grids).reshape(N, H * W, NUM_ACTIONS)
    cells = np.arange(H * W, dtype=np.int64)
    offsets = np.array([1, W, -1, -W, 0], dtype=np.int64)  # E, S, W, N, Stay in linear index
    succ = np.where(blocked, cells[None, :, None], cells[None, :, None] + offsets)
    return succ, blocked


def slip_matrices(p_move: np.ndarray) -> np.ndarray:
    """(N,) p_move -> (N, A, 5) probability of each executed direction (``slip_matrix`` per episode)."""
    p = np.atleast_1d(np.asarray(p_move, dtype=np.float64))
    if np.any((p < 0.0) | (p > 1.0)):
        raise ValueError(f"p_move must be in [0, 1], got {p[(p < 0.0) | (p > 1.0)][0]}")
    eye = np.eye(NUM_ACTIONS, dtype=bool)
    return np.where(eye, p[:, None, None], ((1.0 - p) / 4.0)[:, None, None])


def lci_reward(grids: np.ndarray, goals: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """LCI reward (N, S, A): -1 per action, -1 more if the intended move hits an obstacle, +1 for Stay at the goal."""
    N = len(grids)
    free = (grids.reshape(N, -1) == 0)
    r = -1.0 - blocked.astype(np.float64)  # blocked[..., 4] is False: Stay costs -1
    r[np.arange(N), goals, STAY] = 1.0
    return np.where(free[..., None], r, 0.0)


def qn_reward(succ: np.ndarray, blocked: np.ndarray, goals: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """QN expected reward (N, S, A) = Σ_d P[a, d] r(s, d): -10 if d collides, +20 into the goal, else -0.1."""
    r_d = np.where(blocked, QN_R_OBST, np.where(succ == goals[:, None, None], QN_R_GOAL, QN_R_STEP))
    out = prob[:, None, :, 0] * r_d[:, :, None, 0]
    for d in range(1, r_d.shape[-1]):
        out = out + prob[:, None, :, d] * r_d[:, :, None, d]
    return out


def grid_model(grids: np.ndarray, goals: np.ndarray, p_move: np.ndarray, exact_expert: bool = False) -> SuccessorModel:
    """The expert's MDP for N grids (N, H, W), goals (N,) linear, p_move (N,)."""
    grids = np.asarray(grids)
    goals = np.asarray(goals, dtype=np.int64)
    N = len(grids)
    succ, blocked = step_targets(grids)
    prob = slip_matrices(np.broadcast_to(p_move, (N,)))
    free = grids.reshape(N, -1) == 0
    if exact_expert:
        reward = np.where(free[..., None], qn_reward(succ, blocked, goals, prob), 0.0)
        valid = free.copy()
        valid[np.arange(N), goals] = False  # absorbing goal: V = 0, reward 0 afterwards
        reward[np.arange(N), goals] = 0.0
    else:
        reward = lci_reward(grids, goals, blocked)
        valid = free
    return SuccessorModel(succ=succ, prob=prob, reward=reward, valid=valid, slip_p=np.broadcast_to(p_move, (N,)).copy())


def antidiagonal_groups(H: int, W: int, mask: np.ndarray | None = None) -> list[np.ndarray]:
    """Linear cells grouped by r + c = k for k = 0 .. H + W - 2, each group row-major; ``mask`` (H·W,) filters.

    Updating the groups in this order is row-major Gauss-Seidel for any 4-neighbour stencil.
    """
    r, c = np.divmod(np.arange(H * W), W)
    keep = np.ones(H * W, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
    groups = [np.flatnonzero((r + c == k) & keep) for k in range(H + W - 1)]
    return [g for g in groups if len(g)]


# ---------------------------------------------------------------- value iteration (generic)


def backup(model: SuccessorModel, V: np.ndarray, idx: np.ndarray | None, gamma: float) -> np.ndarray:
    """Q (N, m, A) = reward[:, idx] + gamma · Σ_k prob[a, k] V(succ[:, idx, k]) for the states ``idx`` (None: all).

    Sums run over k in order with separate multiply and add (generic models), or as (p - q) ev_a + q Σ_k ev_k
    in order (slip models), so a scalar loop doing the same reproduces them bit for bit (see the tests).
    """
    return np.stack(_backup_actions(model, V, idx, gamma), axis=-1)


def _backup_actions(model: SuccessorModel, V: np.ndarray, idx, gamma: float) -> list[np.ndarray]:
    N, S, _ = model.succ.shape
    succ = model.succ if idx is None else model.succ[:, idx]
    reward = model.reward if idx is None else model.reward[:, idx]
    flat = (succ + (np.arange(N, dtype=np.int64) * S)[:, None, None]).transpose(2, 0, 1)
    return _action_values(V.reshape(-1)[flat], reward.transpose(2, 0, 1), model.prob, model.slip_coefficients(), gamma)


def _action_values(ev, reward, prob, slip, gamma) -> list[np.ndarray]:
    """[reward_a + gamma · Σ_k prob[a, k] ev_k for each a]: ev (K, N, m), reward (A, N, m) -> A arrays (N, m).

    Outcome-first / action-first layouts keep every operation on contiguous (N, m) blocks.
    """
    K, A = len(ev), len(reward)
    if slip is not None:
        pq, q = slip
        total = ev[0]
        for k in range(1, K):
            total = total + ev[k]
        qt = q * total
        return [reward[a] + gamma * (ev[a] * pq + qt) for a in range(A)]
    out = []
    for a in range(A):
        acc = prob[:, a, 0, None] * ev[0]
        for k in range(1, K):
            acc = acc + prob[:, a, k, None] * ev[k]
        out.append(reward[a] + gamma * acc)
    return out


def _max(values: list[np.ndarray]) -> np.ndarray:
    best = values[0].copy()
    for v in values[1:]:
        np.maximum(best, v, out=best)
    return best


def gauss_seidel_vi(
    model: SuccessorModel,
    groups: list[np.ndarray],
    sweeps: int,
    gamma: float = GAMMA,
    floor: bool = True,
    reach: int | None = None,
) -> np.ndarray:
    """In-place value iteration from V = 0: V (N, S) float64.

    ``groups`` lists states in update order; states inside one group must not read each other (anti-diagonals
    for the 2-D grid). Each update is V(s) <- max(0, max_a Q(s, a)) (without the 0 if ``floor`` is False);
    invalid states stay 0.

    ``reach``: if every state of group j reads only groups j - reach .. j + reach (1 for anti-diagonals), the
    sweeps are pipelined: group j of sweep t runs at step j + (reach + 1) t, together with the groups
    reach + 1, 2 (reach + 1), ... further on in earlier sweeps. Each state still reads exactly the values the
    plain sweep order gives it (its lower neighbours from this sweep, its upper ones from the previous), so
    the result is bit-identical, in (G - 1) + (reach + 1)(sweeps - 1) + 1 vectorised steps instead of
    G · sweeps. None: plain sweeps.
    """
    N, S, _ = model.succ.shape
    V = np.zeros((N, S), dtype=np.float64)
    flat_v = V.reshape(-1)
    G = len(groups)
    if not G or sweeps <= 0:
        return V
    row0 = (np.arange(N, dtype=np.int64) * S)[:, None]
    slip = model.slip_coefficients()
    succ_t = (model.succ + row0[..., None]).transpose(2, 0, 1)  # (K, N, S) flat indices into V
    reward_t = model.reward.transpose(2, 0, 1)  # (A, N, S)

    def prepare(cells):
        return cells[None, :] + row0, succ_t[:, :, cells], reward_t[:, :, cells], model.valid[:, cells]

    def update(cells, succ, reward, valid):
        v = _max(_action_values(flat_v[succ], reward, model.prob, slip, gamma))
        if floor:
            np.maximum(v, 0.0, out=v)
        flat_v[cells] = np.where(valid, v, 0.0)

    if reach is None:
        pre = [prepare(g) for g in groups]
        for _ in range(sweeps):
            for args in pre:
                update(*args)
        return V
    period = int(reach) + 1
    cache: dict[tuple[int, int], tuple] = {}  # the steady-state sets repeat every `period` steps
    for step in range((G - 1) + period * (sweeps - 1) + 1):
        lo = max(0, step - period * (sweeps - 1))
        first = lo + (step - lo) % period
        last = min(step, G - 1)
        if first > last:
            continue
        key = (first, last)
        if key not in cache:
            if len(cache) > 2 * period:  # ramp-up / ramp-down sets are used once: keep the cache small
                cache.clear()
            cache[key] = prepare(np.concatenate([groups[j] for j in range(first, last + 1, period)]))
        update(*cache[key])
    return V


def converged_vi(model: SuccessorModel, gamma: float = GAMMA, tol: float = 1e-9, max_iter: int = 10_000) -> np.ndarray:
    """Value iteration to convergence (γ < 1), per episode until max |ΔV| < tol: V (N, S).

    Synchronous (Jacobi) updates in which each action's self-loop is solved in closed form,
    V(s) <- max_a (R(s, a) + γ Σ_{s' != s} T V(s')) / (1 - γ T(s, a, s)). The optimal V is the unique fixed
    point of this operator too (it is a contraction with the same fixed point). Starting from the lower bound
    min R / (1 - γ) instead of 0 (QN), the iterates rise monotonically, and cells where staying put is best
    (pockets cut off from the goal, V = R / (1 - γ)) are exact after one update instead of converging at rate γ.
    An episode stops as soon as it has converged, so its result does not depend on the rest of the batch.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"converged value iteration needs 0 <= gamma < 1, got {gamma}")
    N, S, K = model.succ.shape
    A = model.prob.shape[1]
    lower = model.reward.reshape(N, -1).min(axis=-1, initial=0.0) / (1.0 - gamma)
    V = np.where(model.valid, lower[:, None], 0.0)
    is_self = (model.succ == np.arange(S)[None, :, None]).transpose(2, 0, 1)  # (K, N, S)
    # (A, N, S): 1 - gamma T(s, a, s)
    denom = np.stack([1.0 - gamma * sum(model.prob[:, a, k, None] * is_self[k] for k in range(K)) for a in range(A)])
    succ_t = (model.succ + (np.arange(N, dtype=np.int64) * S)[:, None, None]).transpose(2, 0, 1)
    reward_t = model.reward.transpose(2, 0, 1)
    rows = np.arange(N)
    for _ in range(max_iter):
        if not len(rows):
            break
        ev = np.where(is_self[:, rows], 0.0, V.reshape(-1)[succ_t[:, rows]])  # self-loops solved below
        vals = _action_values(ev, reward_t[:, rows], model.prob[rows], None, gamma)
        sub = _max([v / denom[a, rows] for a, v in enumerate(vals)])
        sub = np.where(model.valid[rows], sub, 0.0)
        delta = np.abs(sub - V[rows]).max(axis=-1)
        V[rows] = sub
        rows = rows[delta >= tol]
    return V


def q_values(model: SuccessorModel, V: np.ndarray, gamma: float) -> np.ndarray:
    """Action values laid out (N, A, S) (contiguous over states, for the belief-weighted sums); 0 on invalid states."""
    q = np.stack(_backup_actions(model, V, None, gamma), axis=1)  # (N, A, S)
    return np.where(model.valid[:, None, :], q, 0.0)


def plan(grids: np.ndarray, goals: np.ndarray, p_move, cfg: ExpertConfig = ExpertConfig()) -> np.ndarray:
    """Q (N, A, S) of the configured expert for grids (N, H, W) and linear goals (N,)."""
    grids = np.asarray(grids)
    N, H, W = grids.shape
    model = grid_model(grids, goals, p_move, exact_expert=cfg.exact_expert)
    if cfg.exact_expert:
        V = converged_vi(model, cfg.gamma, cfg.tol, cfg.max_iter)
        # QN stores Q in float32 [QN utils/qmdp.py compute_Q]; the rounding turns near-ties between equally
        # long paths into exact ties that go to the lowest action index, as in the authors' data
        return q_values(model, V, cfg.gamma).astype(np.float32).astype(np.float64)
    sweeps = cfg.sweeps if cfg.sweeps is not None else 3 * max(H, W)
    groups = antidiagonal_groups(H, W, model.valid.any(axis=0))
    V = gauss_seidel_vi(model, groups, sweeps, cfg.gamma, cfg.value_floor, reach=1)
    return q_values(model, V, cfg.gamma if cfg.gamma_in_q else 1.0)


# ---------------------------------------------------------------- belief


def bayes_update(pred: np.ndarray, lik: np.ndarray) -> np.ndarray:
    """b'(s) ∝ lik(s) · pred(s) over the flattened state axes; rows whose posterior sums to 0 keep ``pred``.

    pred, lik (n, ...) -> (n, ...). Sums run over the last (contiguous) axis so a row's result does not depend
    on the batch it is in.
    """
    n = len(pred)
    post = (pred * lik).reshape(n, -1)
    z = post.sum(axis=-1)
    ok = z > 0
    post[ok] /= z[ok, None]
    post[~ok] = pred.reshape(n, -1)[~ok]
    return post.reshape(pred.shape)


def grid_belief_update(
    belief: np.ndarray,
    action: np.ndarray,
    obs_bits: np.ndarray,
    blocked: np.ndarray,
    true_bits: np.ndarray,
    slip: np.ndarray,
    p_obs: np.ndarray,
    free: np.ndarray,
    binomial: bool,
    absorbing: np.ndarray | None = None,
) -> np.ndarray:
    """Exact Bayes filter step on n grids.

    belief (n, H, W); action (n,); obs_bits (n, 4); blocked (n, H, W, 5); true_bits (n, H, W, 4);
    slip (n, A, 5); p_obs (n,); free (n, H, W) bool; absorbing (n,) linear cells whose mass stays put (QN's
    goal) or None. Obstacle cells carry no mass and have zero likelihood.
    """
    n = len(belief)
    b = belief * free
    if absorbing is not None:
        flat = b.reshape(n, -1)
        kept = flat[np.arange(n), absorbing].copy()
        flat[np.arange(n), absorbing] = 0.0
    pred = predict(b, blocked, slip[np.arange(n), action])
    if absorbing is not None:
        pred.reshape(n, -1)[np.arange(n), absorbing] += kept
    lik = obs_likelihood(true_bits, obs_bits, p_obs, binomial=binomial) * free
    return bayes_update(pred, lik)


def qmdp_action(belief: np.ndarray, q: np.ndarray) -> np.ndarray:
    """argmax_a Σ_s b(s) Q(s, a), ties to the lowest index. belief (n, S), q (n, A, S) -> (n,) int64."""
    return (belief[:, None, :] * q).sum(axis=-1).argmax(axis=-1)


# ---------------------------------------------------------------- the Agent


class QMDPExpert:
    """Agent protocol (transnet.domains.sim): plans on ``sim.grids`` at reset and after gate swaps (V1)."""

    def __init__(self, config: ExpertConfig = ExpertConfig()):
        self.cfg = config

    def reset(self, sim) -> None:
        N = sim.num
        self.goals = np.asarray(sim.goals, dtype=np.int64)
        self.p_move = np.asarray(sim.p_move, dtype=np.float64)
        self.p_obs = np.asarray(sim.p_obs, dtype=np.float64)
        self.slip = slip_matrices(self.p_move) if N else np.zeros((0, NUM_ACTIONS, NUM_ACTIONS))
        H, W = sim.shape
        self.q = np.zeros((N, NUM_ACTIONS, H * W))
        self._geometry(np.asarray(sim.grids), np.arange(N), fresh=True)
        self.belief = np.array(sim.b0, dtype=np.float64).reshape(N, H, W)

    def _geometry(self, grids: np.ndarray, rows: np.ndarray, fresh: bool = False) -> None:
        g = grids[rows]
        if fresh:
            self.blocked = blocked_moves(g)
            self.true_bits = neighbour_bits(g)
            self.free = g == 0
        else:
            self.blocked[rows] = blocked_moves(g)
            self.true_bits[rows] = neighbour_bits(g)
            self.free[rows] = g == 0
        if len(rows):
            self.q[rows] = plan(g, self.goals[rows], self.p_move[rows], self.cfg)

    def act(self, prev_action: np.ndarray, prev_obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        rows = np.flatnonzero(active)
        actions = np.full(len(active), STAY, dtype=np.int64)
        if not len(rows):
            return actions
        b = grid_belief_update(
            self.belief[rows],
            np.asarray(prev_action, dtype=np.int64)[rows],
            np.asarray(prev_obs, dtype=np.uint8)[rows],
            self.blocked[rows],
            self.true_bits[rows],
            self.slip[rows],
            self.p_obs[rows],
            self.free[rows],
            self.cfg.binomial_z,
            # QN's model makes the goal absorbing, in the filter too [QN utils/qmdp.py set_terminals]
            self.goals[rows] if self.cfg.exact_expert else None,
        )
        self.belief[rows] = b
        actions[rows] = qmdp_action(b.reshape(len(rows), -1), self.q[rows])
        return actions

    def images_changed(self, sim, changed: np.ndarray) -> None:
        """V1 behaviour: rebuild T, R, Z and rerun VI on the current ground-truth map; keep the belief."""
        self._geometry(np.asarray(sim.grids), np.flatnonzero(changed))
