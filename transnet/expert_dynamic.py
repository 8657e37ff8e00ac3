"""The V2 expert: QMDP on the dynamic maze's ground-truth POMDP over (cell, gate state) (SPEC §2 "Dynamic mazes").

State (s, g), g = 0 (gate A open) or 1 (gate B open), linear index ``g * H*W + s``:

* T((s, g), a, (s', g')) = T_g(s, a, s') * (stay if g' == g else 1 - stay), stay = 0.875 (the evaluation swap
  rate 0.125 per step). T_g is the slip model on the map with gate g open. As in SPEC, the model ignores the
  "no swap while the agent stands on the open gate" rule: mass that lands on a gate cell that has just closed
  is an obstacle state, whose likelihood is zero and whose value is 0.
* R(s, g, a) = R_g(s, a): the LCI reward of ``transnet.expert`` on the map of gate state g.
* Observation: the 4 noisy bits plus an exact gate bit, Z = Z_exp,g(bits | s) * 1[bit == g]. The gate bit is
  the simulator's ``gate_open`` after the step (the state valid with o_t); networks never see it.
* b0: the episode's b0 over cells, all of it on g = A.
* Value iteration: V = 0, then (d + 1) max(H, W) = 36 in-place sweeps (d = 3 state dimensions) over every
  interior (cell, g) in row-major (r, c, g) order, V <- max(0, max_a [R + gamma sum T V]), then
  Q = R + sum T V (no gamma), exactly as the 2-D expert. Row-major order over (r, c, g) is reproduced by the
  groups (anti-diagonal r + c = k, g = 0), (k, g = 1) for increasing k: a state reads new values from its
  north and west neighbours (diagonal k - 1) and, for g = 1, from its own cell's g = 0 state, old ones from
  the rest. Unlike LCI's loop, the gate dimension is swept too, so V is not stuck at 0 (SPEC §2).
* It plans once per goal (``reset``) and does not replan at swaps: swaps are part of its model.

Acting: argmax_a sum_{s,g} b(s, g) Q(s, g, a), lowest index on ties.

The model is a ``transnet.expert.SuccessorModel`` with K = 10 outcomes (executed direction d x gate kept /
toggled), so value iteration, the QMDP action and the Bayes step are the 2-D expert's own functions.
Option ``exact_expert`` (not in SPEC; offered for symmetry with the 2-D expert): the same (cell, gate) model with
QN's rewards, an absorbing goal (in VI and in the belief), converged VI with gamma and Q = sum T (R + gamma V)
(float32, as QN), exact likelihood.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transnet.domains.pomdp import STAY, neighbour_bits, obs_likelihood, predict
from transnet.errors import TransnetError
from transnet.expert import (
    GAMMA,
    SuccessorModel,
    antidiagonal_groups,
    bayes_update,
    converged_vi,
    gauss_seidel_vi,
    lci_reward,
    q_values,
    qmdp_action,
    qn_reward,
    slip_matrices,
    step_targets,
)

STATE_DIMS = 3  # (r, c, g): (d + 1) max(H, W) sweeps


@dataclass(frozen=True)
class DynamicExpertConfig:
    gate_stay: float = 0.875  # P(g' = g) per step in the model: 1 - the evaluation swap probability
    sweeps: int | None = None  # None: (d + 1) max(H, W) with d = 3 (36 on 9x9)
    gamma: float = GAMMA  # inside value iteration only (LCI expert)
    value_floor: bool = True  # LCI's max(0, .)
    exact_z: bool = False  # exact bit likelihood instead of the LCI binomial factor
    exact_expert: bool = False  # QN-style rewards / absorbing goal / converged VI on the same (cell, gate) model
    tol: float = 1e-9  # exact_expert: convergence threshold of max |dV| (as transnet.expert)
    max_iter: int = 10_000

    def num_sweeps(self, H: int, W: int) -> int:
        return self.sweeps if self.sweeps is not None else (STATE_DIMS + 1) * max(H, W)

    @property
    def binomial_z(self) -> bool:
        return not (self.exact_expert or self.exact_z)


def dynamic_model(grids: np.ndarray, goals: np.ndarray, p_move, cfg: DynamicExpertConfig) -> SuccessorModel:
    """(cell, gate) MDP of N episodes: grids (N, 2, H, W) ground truth per gate state, goals (N,) linear,
    p_move (N,) -> SuccessorModel with S = 2 H W states (index g H W + s) and K = 10 outcomes
    (k = 2 d + 0: direction d, gate kept; 2 d + 1: direction d, gate toggled)."""
    grids = np.asarray(grids)
    goals = np.asarray(goals, dtype=np.int64)
    N, _, H, W = grids.shape
    S = H * W
    succ2, blocked2 = step_targets(grids.reshape(N * 2, H, W))  # (2N, S, 5)
    succ2, blocked2 = succ2.reshape(N, 2, S, 5), blocked2.reshape(N, 2, S, 5)
    layer = np.arange(2)[None, :, None, None]
    succ = np.stack([layer * S + succ2, (1 - layer) * S + succ2], axis=-1).reshape(N, 2 * S, 10)
    slip = slip_matrices(np.broadcast_to(np.asarray(p_move, dtype=np.float64), (N,)))  # (N, A, 5)
    stay = cfg.gate_stay
    prob = np.stack([slip * stay, slip * (1.0 - stay)], axis=-1).reshape(N, slip.shape[1], 10)
    free = grids.reshape(N, 2, S) == 0
    goals2 = np.repeat(goals, 2)
    if cfg.exact_expert:
        r = qn_reward(succ2.reshape(2 * N, S, 5), blocked2.reshape(2 * N, S, 5), goals2, np.repeat(slip, 2, axis=0))
        reward = np.where(free[..., None], r.reshape(N, 2, S, -1), 0.0)
        reward[np.arange(N), :, goals] = 0.0
        valid = free.copy()
        valid[np.arange(N), :, goals] = False  # absorbing goal in both gate states
    else:
        r = lci_reward(grids.reshape(2 * N, H, W), goals2, blocked2.reshape(2 * N, S, 5))
        reward = r.reshape(N, 2, S, -1)
        valid = free
    return SuccessorModel(succ=succ, prob=prob, reward=reward.reshape(N, 2 * S, -1), valid=valid.reshape(N, 2 * S))


def sweep_groups(H: int, W: int, valid: np.ndarray | None = None) -> list[np.ndarray]:
    """Update order of (cell, g) states: (anti-diagonal k, g = 0), (k, g = 1) for increasing k (see module doc).

    ``valid`` (2 H W,) bool filters states (e.g. the union over episodes of the free ones).
    """
    S = H * W
    keep = np.ones(2 * S, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
    groups = []
    for diag in antidiagonal_groups(H, W):
        for g in (0, 1):
            states = g * S + diag
            states = states[keep[states]]
            if len(states):
                groups.append(states)
    return groups


def plan(grids: np.ndarray, goals: np.ndarray, p_move, cfg: DynamicExpertConfig = DynamicExpertConfig()) -> np.ndarray:
    """Q (N, A, 2 H W) of the V2 expert for grids (N, 2, H, W) per gate state and linear goals (N,)."""
    grids = np.asarray(grids)
    N, _, H, W = grids.shape
    model = dynamic_model(grids, goals, p_move, cfg)
    if cfg.exact_expert:
        V = converged_vi(model, cfg.gamma, cfg.tol, cfg.max_iter)
        # float32 Q as QN stores it (and as transnet.expert does): near-ties become exact ties
        return q_values(model, V, cfg.gamma).astype(np.float32).astype(np.float64)
    groups = sweep_groups(H, W, model.valid.any(axis=0))
    V = gauss_seidel_vi(model, groups, cfg.num_sweeps(H, W), cfg.gamma, cfg.value_floor)
    return q_values(model, V, 1.0)


class DynamicExpert:
    """The V2 expert behind the Agent protocol (``transnet.domains.sim``); needs a BatchSim with ``gates``.

    State kept per episode: belief (N, 2, H*W) over (g, cell), Q (N, A, 2 H W).
    """

    def __init__(self, config: DynamicExpertConfig = DynamicExpertConfig()):
        self.cfg = config
        self.sim = None

    def reset(self, sim) -> None:
        if sim.gates is None:
            raise TransnetError("the V2 expert needs a simulation with gates (a dynamic-maze scenario set)")
        self.sim = sim
        self.goals = np.asarray(sim.goals, dtype=np.int64)
        grids = np.asarray(sim.gates.grids, dtype=np.uint8)  # (N, 2, H, W)
        N, _, H, W = grids.shape
        self.shape = (H, W)
        self.p_obs = np.asarray(sim.p_obs, dtype=np.float64)
        self.slip = slip_matrices(np.asarray(sim.p_move, dtype=np.float64)) if N else np.zeros((0, 5, 5))
        self.blocked = np.stack([step_targets(grids[:, g])[1].reshape(N, H, W, 5) for g in (0, 1)], axis=1)
        self.true_bits = neighbour_bits(grids)  # (N, 2, H, W, 4)
        self.free = grids == 0
        self.q = plan(grids, sim.goals, sim.p_move, self.cfg) if N else np.zeros((0, 5, 2 * H * W))
        self.belief = np.zeros((N, 2, H, W))
        self.belief[:, 0] = np.asarray(sim.b0, dtype=np.float64).reshape(N, H, W)

    def update_belief(self, rows: np.ndarray, action: np.ndarray, obs: np.ndarray, gate: np.ndarray) -> np.ndarray:
        """Bayes step for episodes ``rows``: action (n,), obs bits (n, 4), gate bit (n,) -> belief (n, 2, H, W)."""
        n = len(rows)
        b = self.belief[rows] * self.free[rows]
        dir_probs = self.slip[rows, action]  # (n, 5)
        if self.cfg.exact_expert:  # QN's absorbing goal: its mass does not move (the gate still may toggle)
            flat = b.reshape(n, 2, -1)
            at_goal = flat[np.arange(n), :, self.goals[rows]].copy()  # (n, 2)
            flat[np.arange(n), :, self.goals[rows]] = 0.0
        moved = np.stack([predict(b[:, g], self.blocked[rows, g], dir_probs) for g in (0, 1)], axis=1)
        if self.cfg.exact_expert:
            moved.reshape(n, 2, -1)[np.arange(n), :, self.goals[rows]] += at_goal
        stay = self.cfg.gate_stay
        pred = stay * moved + (1.0 - stay) * moved[:, ::-1]  # (n, g', H, W)
        lik = np.stack([obs_likelihood(self.true_bits[rows, g], obs, self.p_obs[rows], binomial=self.cfg.binomial_z)
                        for g in (0, 1)], axis=1)
        lik = lik * self.free[rows] * (np.arange(2)[None, :] == gate[:, None])[:, :, None, None]
        return bayes_update(pred.reshape(n, -1), lik.reshape(n, -1)).reshape(pred.shape)

    def act(self, prev_action: np.ndarray, prev_obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        rows = np.flatnonzero(active)
        actions = np.full(len(active), STAY, dtype=np.int64)
        if not len(rows):
            return actions
        gate = np.asarray(self.sim.gate_open, dtype=np.int64)[rows]
        b = self.update_belief(rows, np.asarray(prev_action, dtype=np.int64)[rows],
                               np.asarray(prev_obs, dtype=np.uint8)[rows], gate)
        self.belief[rows] = b
        actions[rows] = qmdp_action(b.reshape(len(rows), -1), self.q[rows])
        return actions

    def images_changed(self, sim, changed: np.ndarray) -> None:
        """Nothing to replan: swaps are in the model, and the gate bit reaches the belief in ``act``."""
