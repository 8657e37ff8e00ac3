"""Lockstep simulation of many episodes, and the closed-loop driver shared by data generation and evaluation.

Every episode owns its random numbers: ``uniforms[n, t]`` (one draw for the slip, four for the observation
bits) is drawn up front from the episode's own seed. An episode therefore unfolds identically whether it is
simulated alone or in a batch of thousands, on any device, in any order (SPEC §6: every agent sees the same
scenarios and noise).

Episode protocol (SPEC §1.1, QN framework): at t = 0 the dummy Stay is executed for everybody (it can slip).
For t >= 1 an episode standing on its goal ends in success, an episode at t == limit ends in failure, the
others act with (a_{t-1}, o_{t-1}). The number of executed actions (the dummy included) is the episode's length.

Dynamic mazes: an episode may carry two map variants (gate A open / gate B open). A swap attempt scheduled at
step t toggles the open gate after the motion of a_t and before o_t is sampled, unless the agent stands on the
open gate (SPEC §1.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from transnet.domains.pomdp import MOVES, STAY, bits_to_code, blocked_moves, neighbour_bits


def draw_uniforms(seeds: np.ndarray, limit: int) -> np.ndarray:
    """(N, limit + 1, 5) float64 uniforms, row n from ``default_rng(seeds[n])``: [slip, obs E, S, W, N]."""
    return np.stack([np.random.default_rng(int(s)).random((limit + 1, 5)) for s in seeds]) if len(seeds) else (
        np.zeros((0, limit + 1, 5))
    )


@dataclass
class Gates:
    """Two map variants per episode: index 0 = gate A open, 1 = gate B open."""

    cells: np.ndarray  # (N, 2) int64 linear cells of gate A and gate B
    grids: np.ndarray  # (N, 2, H, W) uint8 ground-truth occupancy in each gate state
    images: np.ndarray  # (N, 2, H, W) uint8 network image in each gate state
    attempts: np.ndarray  # (N, limit + 1) bool: swap attempted at step t (pre-sampled schedule)


@dataclass
class BatchSim:
    """N episodes in lockstep. Arrays are numpy, batch first; cells are linear indices r * W + c."""

    grids: np.ndarray  # (N, H, W) uint8 ground truth (non-zero = obstacle)
    images: np.ndarray  # (N, H, W) uint8 what the network sees
    starts: np.ndarray  # (N,) int64
    goals: np.ndarray  # (N,) int64
    b0: np.ndarray  # (N, H, W) float
    p_move: np.ndarray  # (N,) float
    p_obs: np.ndarray  # (N,) float
    limit: int
    uniforms: np.ndarray  # (N, limit + 1, 5)
    gates: Gates | None = None
    # dynamic state
    state: np.ndarray = field(init=False)
    t: int = field(init=False, default=0)
    gate_open: np.ndarray = field(init=False)  # (N,) int64 0 = A open, 1 = B open

    @classmethod
    def create(cls, grids, starts, goals, b0, p_move, p_obs, limit, seeds, images=None, gates=None) -> "BatchSim":
        n = len(starts)
        grids = np.asarray(grids, dtype=np.uint8)
        return cls(
            grids=grids.copy(),
            images=(grids if images is None else np.asarray(images, dtype=np.uint8)).copy(),
            starts=np.asarray(starts, dtype=np.int64),
            goals=np.asarray(goals, dtype=np.int64),
            b0=np.asarray(b0, dtype=np.float64),
            p_move=np.broadcast_to(np.asarray(p_move, dtype=np.float64), (n,)).copy(),
            p_obs=np.broadcast_to(np.asarray(p_obs, dtype=np.float64), (n,)).copy(),
            limit=int(limit),
            uniforms=draw_uniforms(np.asarray(seeds), int(limit)),
            gates=gates,
        )

    def __post_init__(self):
        self.state = self.starts.copy()
        self.gate_open = np.zeros(len(self.starts), dtype=np.int64)
        if self.gates is not None:
            idx = np.arange(len(self.starts))
            self.grids = self.gates.grids[idx, 0].copy()
            self.images = self.gates.images[idx, 0].copy()
        self._refresh_geometry()

    @property
    def num(self) -> int:
        return len(self.starts)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grids.shape[-2:]

    def _refresh_geometry(self, rows: np.ndarray | None = None) -> None:
        if rows is None:
            self._blocked = blocked_moves(self.grids).reshape(self.num, -1, 5)
            self._bits = neighbour_bits(self.grids).reshape(self.num, -1, 4)
        elif len(rows):
            self._blocked[rows] = blocked_moves(self.grids[rows]).reshape(len(rows), -1, 5)
            self._bits[rows] = neighbour_bits(self.grids[rows]).reshape(len(rows), -1, 4)

    def executed_direction(self, actions: np.ndarray) -> np.ndarray:
        """Sample the executed direction of ``actions`` at the current step from the pre-drawn uniforms."""
        u = self.uniforms[:, self.t, 0]
        p = self.p_move
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.floor((u - p) / ((1.0 - p) / 4.0))
        k = np.clip(np.nan_to_num(k, nan=0.0, posinf=3.0, neginf=0.0), 0, 3).astype(np.int64)
        other = k + (k >= actions)  # the k-th direction other than the intended one
        return np.where(u < p, actions, other)

    def step(self, actions: np.ndarray, active: np.ndarray):
        """Execute ``actions`` (N,) for the ``active`` (N,) episodes.

        Returns (obs_bits (N, 4) uint8, collided (N,) bool, changed (N,) bool = the image changed by a swap).
        Inactive episodes do not move, collide or swap; their observation is meaningless.
        """
        n = np.arange(self.num)
        actions = np.asarray(actions, dtype=np.int64)
        d = self.executed_direction(actions)
        blocked = self._blocked[n, self.state, d]
        hit = blocked & active
        W = self.shape[1]
        target = self.state + MOVES[d, 0] * W + MOVES[d, 1]
        self.state = np.where(active & ~blocked, target, self.state)
        changed = np.zeros(self.num, dtype=bool)
        if self.gates is not None:
            open_cell = self.gates.cells[n, self.gate_open]
            changed = self.gates.attempts[:, self.t] & active & (self.state != open_cell)
            rows = np.flatnonzero(changed)
            if len(rows):
                self.gate_open[rows] ^= 1
                self.grids[rows] = self.gates.grids[rows, self.gate_open[rows]]
                self.images[rows] = self.gates.images[rows, self.gate_open[rows]]
                self._refresh_geometry(rows)
        true_bits = self._bits[n, self.state]
        flip = self.uniforms[:, self.t, 1:5] >= self.p_obs[:, None]
        obs = (true_bits ^ flip).astype(np.uint8)
        self.t += 1
        return obs, hit, changed


class Agent(Protocol):
    def reset(self, sim: BatchSim) -> None: ...

    def act(self, prev_action: np.ndarray, prev_obs: np.ndarray, active: np.ndarray) -> np.ndarray: ...

    def images_changed(self, sim: BatchSim, changed: np.ndarray) -> None: ...


@dataclass
class Rollout:
    """Outcome of ``rollout``; per-step arrays are (N, limit + 1), valid for t < steps[n]."""

    success: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,) int64 executed actions, the dummy Stay included
    collisions: np.ndarray  # (N,) int64
    states: np.ndarray | None = None  # state in which a_t was taken
    actions: np.ndarray | None = None  # a_t
    obs: np.ndarray | None = None  # observation code of o_t
    gate_open: np.ndarray | None = None  # gate state valid with o_t (dynamic mazes)


def rollout(agent: Agent, sim: BatchSim, record: bool = False, progress=None) -> Rollout:
    """Run every episode of ``sim`` to success or the step limit with ``agent`` in the loop."""
    N, L = sim.num, sim.limit
    success = np.zeros(N, dtype=bool)
    steps = np.full(N, L, dtype=np.int64)
    collisions = np.zeros(N, dtype=np.int64)
    rec = None
    if record:
        rec = dict(
            states=np.zeros((N, L + 1), np.int32),
            actions=np.full((N, L + 1), STAY, np.int8),
            obs=np.zeros((N, L + 1), np.uint8),
            gate_open=np.zeros((N, L + 1), np.uint8),
        )
    agent.reset(sim)
    active = np.ones(N, dtype=bool)
    action = np.full(N, STAY, dtype=np.int64)
    for t in range(L + 1):
        if t > 0:
            reached = active & (sim.state == sim.goals)
            success |= reached
            steps[reached] = t
            active &= ~reached
            if t == L or not active.any():
                break
            action = np.asarray(agent.act(action, obs, active), dtype=np.int64)
        if rec is not None:
            rec["states"][:, t] = sim.state
            rec["actions"][:, t] = action
        obs, hit, changed = sim.step(action, active)
        collisions += hit
        if rec is not None:
            rec["obs"][:, t] = bits_to_code(obs)
            rec["gate_open"][:, t] = sim.gate_open
        if changed.any():
            agent.images_changed(sim, changed)
        if progress is not None:
            progress(t)
    return Rollout(success, steps, collisions, **(rec or {}))
