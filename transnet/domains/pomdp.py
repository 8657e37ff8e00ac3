"""The grid-navigation POMDP shared by every domain (SPEC §1.1).

All functions are vectorised over a leading batch of maps: ``grid`` is ``(..., H, W)`` uint8 with
1 = obstacle (any non-zero value counts as an obstacle for the dynamics; 2 is only an image marking).
Cells outside the grid count as obstacles.

The ground-truth transition model is never stored as an |S|x|A|x|S| tensor: under the slip model a
state only reaches itself and its four neighbours, so ``T`` is applied as five shifted copies of the
belief (``predict``). This keeps the 104x193 hospital map (20,072 cells) as cheap as a 10x10 grid.
"""

from __future__ import annotations

import numpy as np

# action index -> (d_row, d_col): East, South, West, North, Stay  [QN grid.py, LCI grid2d.py]
MOVES = np.array([[0, 1], [1, 0], [0, -1], [-1, 0], [0, 0]], dtype=np.int64)
NUM_ACTIONS = 5
STAY = 4
ACTION_NAMES = ("east", "south", "west", "north", "stay")
# observation bit order [E, S, W, N] = the first four moves
NUM_OBS_BITS = 4
_CODE_WEIGHTS = np.array([8, 4, 2, 1], dtype=np.uint8)  # o = 8E + 4S + 2W + 1N (QN)


def slip_matrix(p_move: float) -> np.ndarray:
    """``P[a, d]``: probability that intended action ``a`` executes direction ``d`` (5x5).

    The intended direction with ``p_move``; otherwise one of the other four (Stay included) uniformly.
    """
    if not 0.0 <= p_move <= 1.0:
        raise ValueError(f"p_move must be in [0, 1], got {p_move}")
    p = np.full((NUM_ACTIONS, NUM_ACTIONS), (1.0 - p_move) / 4.0)
    np.fill_diagonal(p, p_move)
    return p


def _padded(grid: np.ndarray) -> np.ndarray:
    pad = [(0, 0)] * (grid.ndim - 2) + [(1, 1), (1, 1)]
    return np.pad(grid != 0, pad, constant_values=True)


def neighbour_bits(grid: np.ndarray) -> np.ndarray:
    """True observation bits: ``(..., H, W, 4)`` uint8, bit d = 1 if the neighbour in direction d is an obstacle."""
    H, W = grid.shape[-2:]
    p = _padded(grid)
    bits = [p[..., 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in MOVES[:4]]
    return np.stack(bits, axis=-1).astype(np.uint8)


def blocked_moves(grid: np.ndarray) -> np.ndarray:
    """``(..., H, W, 5)`` bool: executing direction d from the cell hits an obstacle (Stay never does)."""
    nb = neighbour_bits(grid).astype(bool)
    return np.concatenate([nb, np.zeros(nb.shape[:-1] + (1,), dtype=bool)], axis=-1)


def bits_to_code(bits: np.ndarray) -> np.ndarray:
    """Observation bits ``(..., 4)`` -> code ``8E + 4S + 2W + N`` (uint8)."""
    return (np.asarray(bits, dtype=np.uint8) * _CODE_WEIGHTS).sum(axis=-1).astype(np.uint8)


def code_to_bits(code: np.ndarray) -> np.ndarray:
    """Observation code -> bits ``(..., 4)`` uint8 in order [E, S, W, N]."""
    code = np.asarray(code, dtype=np.uint8)
    return ((code[..., None] & _CODE_WEIGHTS) > 0).astype(np.uint8)


def shift(x: np.ndarray, d: int) -> np.ndarray:
    """Move every cell's content one step in direction ``d`` (mass leaving the grid is dropped)."""
    dr, dc = MOVES[d]
    out = np.zeros_like(x)
    H, W = x.shape[-2:]
    src_r = slice(max(0, -dr), H - max(0, dr))
    dst_r = slice(max(0, dr), H - max(0, -dr))
    src_c = slice(max(0, -dc), W - max(0, dc))
    dst_c = slice(max(0, dc), W - max(0, -dc))
    out[..., dst_r, dst_c] = x[..., src_r, src_c]
    return out


def predict(belief: np.ndarray, blocked: np.ndarray, dir_probs: np.ndarray) -> np.ndarray:
    """Motion update ``b'(s') = sum_s T(s, a, s') b(s)`` under the slip model.

    belief (N, H, W); blocked (N, H, W, 5) from ``blocked_moves``; dir_probs (N, 5) = probability of each
    executed direction (``slip_matrix(p)[a]``). Returns (N, H, W). Obstacle cells hold no mass.
    """
    out = belief * dir_probs[:, STAY, None, None]
    for d in range(4):
        mass = belief * dir_probs[:, d, None, None]
        hit = blocked[..., d]
        out += np.where(hit, mass, 0.0) + shift(np.where(hit, 0.0, mass), d)
    return out


def obs_likelihood(true_bits: np.ndarray, obs_bits: np.ndarray, p_obs, binomial: bool = False) -> np.ndarray:
    """``Z(o | s)`` for every cell: true_bits (N, H, W, 4), obs_bits (N, 4), p_obs scalar or (N,).

    Each bit is correct independently with probability p_obs. ``binomial=True`` multiplies by C(4, k) with
    k the number of matching bits: the LCI expert's quirk (SPEC §2), never used for sampling.
    """
    p = np.asarray(p_obs, dtype=np.float64).reshape(-1, 1, 1)
    k = (true_bits == obs_bits[:, None, None, :]).sum(axis=-1)
    z = p**k * (1.0 - p) ** (NUM_OBS_BITS - k)
    if binomial:
        z = z * np.array([1.0, 4.0, 6.0, 4.0, 1.0])[k]
    return z
