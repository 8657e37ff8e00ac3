"""BPTT streams [QN datafeed.py DynamicTrajBatch, TrajDataFeed], as precomputed index arrays.

B streams each hold one trajectory at a time and advance by one T-step block per batch. A stream
whose trajectory has no block left takes the next trajectory from a shared queue (streams in index
order), starting at the next block with isstart = 1; the unused tail of a trajectory's last block
is padding with weight 0. The training queue is an endless sequence of passes over the training
trajectories, each pass a fresh seeded permutation, so streams run on across epoch boundaries.

Only the stream *assignment* is stepped batch by batch (a few vectorised numpy operations over
the B streams per batch); the per-step arrays of a whole epoch are then gathered at once
(``gather_blocks``). Everything is a deterministic function of (seed, stage, state).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transnet.seeding import generator
from transnet.training.data import TrajectoryData, obs_code_to_bits

_SHUFFLE_KEY = 7001  # seeding key of the per-pass trajectory permutations


def effective_lengths(data: TrajectoryData, traj: np.ndarray, lim_traj_len: int) -> np.ndarray:
    """Training pairs per trajectory: ``min(L - 1, lim_traj_len)`` (pairs t = 0..L-2)."""
    return np.minimum(data.traj_len[traj] - 1, lim_traj_len)


def block_counts(eff_len: np.ndarray, steps: int) -> np.ndarray:
    return -(-eff_len // steps)  # ceil


@dataclass
class BlockPlan:
    """Which trajectory block every stream processes in each of n batches (B streams)."""

    traj: np.ndarray  # (n,B) int64 dataset trajectory index (any valid index where idle)
    block: np.ndarray  # (n,B) int64 block number within that trajectory
    active: np.ndarray  # (n,B) bool, False for an idle stream (validation tail only)

    @property
    def isstart(self) -> np.ndarray:
        return (self.block == 0) | ~self.active


class TrainStreams:
    """The endless training feed: ``take(n)`` plans the next n batches and advances the state.

    ``trajs`` are the dataset indices of the training trajectories (those with >= 1 block);
    ``n_blocks`` their block counts. State: the current trajectory position and next block of
    every stream, and the queue cursor (pass number, position in that pass's permutation).
    """

    def __init__(self, trajs: np.ndarray, n_blocks: np.ndarray, batch_size: int, seed: int, stage: int = 0):
        assert trajs.shape == n_blocks.shape and (n_blocks >= 1).all()
        self.trajs = trajs.astype(np.int64)
        self.n_blocks = n_blocks.astype(np.int64)
        self.batch_size = batch_size
        self.seed, self.stage = int(seed), int(stage)
        self.cur = np.full(batch_size, -1, dtype=np.int64)  # position in self.trajs, -1 = none yet
        self.next_block = np.zeros(batch_size, dtype=np.int64)
        self.pass_index, self.pos = 0, 0
        self._perm_cache: tuple[int, np.ndarray] | None = None

    @property
    def batches_per_epoch(self) -> int:
        """QN: floor(sum of blocks / B)."""
        return int(self.n_blocks.sum()) // self.batch_size

    def _perm(self, pass_index: int) -> np.ndarray:
        if self._perm_cache is None or self._perm_cache[0] != pass_index:
            rng = generator(self.seed, _SHUFFLE_KEY, self.stage, pass_index)
            self._perm_cache = (pass_index, rng.permutation(len(self.trajs)))
        return self._perm_cache[1]

    def _pop(self, k: int) -> np.ndarray:
        """The next k queue entries (positions in self.trajs), crossing pass boundaries."""
        out = []
        while k > 0:
            perm = self._perm(self.pass_index)
            got = perm[self.pos:self.pos + k]
            out.append(got)
            k -= len(got)
            self.pos += len(got)
            if self.pos == len(perm):
                self.pass_index, self.pos = self.pass_index + 1, 0
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def take(self, n: int) -> BlockPlan:
        cur = np.empty((n, self.batch_size), dtype=np.int64)
        block = np.empty((n, self.batch_size), dtype=np.int64)
        for i in range(n):
            done = (self.cur < 0) | (self.next_block >= self.n_blocks[np.maximum(self.cur, 0)])
            free = np.flatnonzero(done)
            if len(free):
                self.cur[free] = self._pop(len(free))
                self.next_block[free] = 0
            cur[i], block[i] = self.cur, self.next_block
            self.next_block += 1
        return BlockPlan(traj=self.trajs[cur], block=block, active=np.ones_like(block, dtype=bool))

    def state_dict(self) -> dict:
        return {"cur": self.cur.tolist(), "next_block": self.next_block.tolist(),
                "pass_index": self.pass_index, "pos": self.pos, "stage": self.stage}

    def load_state_dict(self, state: dict) -> None:
        if len(state["cur"]) != self.batch_size or int(state["stage"]) != self.stage:
            raise ValueError("stream state does not match this feed (batch size or stage)")
        self.cur = np.asarray(state["cur"], dtype=np.int64)
        self.next_block = np.asarray(state["next_block"], dtype=np.int64)
        self.pass_index, self.pos = int(state["pass_index"]), int(state["pos"])


def validation_plan(trajs: np.ndarray, n_blocks: np.ndarray, batch_size: int) -> BlockPlan:
    """One pass over ``trajs`` in file order with fresh streams; ends when every stream is done.

    Streams left without a trajectory near the end are idle (``active`` False, weight 0).
    """
    n_total = len(trajs)
    cur = np.full(batch_size, -1, dtype=np.int64)
    next_block = np.zeros(batch_size, dtype=np.int64)
    nxt = 0
    rows_cur, rows_block = [], []
    while True:
        done = (cur < 0) | (next_block >= n_blocks[np.maximum(cur, 0)])
        free = np.flatnonzero(done)
        k = min(len(free), n_total - nxt)
        cur[free[:k]] = np.arange(nxt, nxt + k)
        next_block[free[:k]] = 0
        cur[free[k:]] = -1
        nxt += k
        if (cur < 0).all():
            break
        rows_cur.append(cur.copy())
        rows_block.append(next_block.copy())
        next_block += 1
    cur_a, block_a = np.stack(rows_cur), np.stack(rows_block)
    active = cur_a >= 0
    traj = np.where(active, trajs[np.maximum(cur_a, 0)], trajs[0])
    return BlockPlan(traj=traj, block=np.where(active, block_a, 0), active=active)


@dataclass
class BlockBatches:
    """The network inputs of n batches (numpy; the trainer moves them to the device)."""

    traj: np.ndarray  # (n,B) int64, indexes traj_goal / traj_b0
    image: np.ndarray  # (n,B) int64, index into images: step_image of the block's first step
    isstart: np.ndarray  # (n,B) float32
    actions: np.ndarray  # (n,B,T) int64, a_t (0 where padded)
    obs: np.ndarray  # (n,B,T,4) float32, bits(o_t)
    labels: np.ndarray  # (n,B,T) int64, a_{t+1}
    weights: np.ndarray  # (n,B,T) float32, 1 for a real pair, 0 for padding

    def __len__(self) -> int:
        return self.traj.shape[0]


def gather_blocks(data: TrajectoryData, plan: BlockPlan, steps: int, lim_traj_len: int) -> BlockBatches:
    """All step arrays of ``plan`` at once: rows ``offset + steps*block + t`` for t < steps."""
    eff = effective_lengths(data, plan.traj, lim_traj_len)  # (n,B)
    pair = plan.block[..., None] * steps + np.arange(steps)  # (n,B,T) pair index t in the trajectory
    valid = (pair < eff[..., None]) & plan.active[..., None]
    rows = np.where(valid, data.traj_offset[plan.traj][..., None] + pair, 0)
    first_row = data.traj_offset[plan.traj] + np.minimum(plan.block * steps, np.maximum(eff - 1, 0))
    return BlockBatches(
        traj=plan.traj,
        image=data.step_image[first_row],
        isstart=plan.isstart.astype(np.float32),
        actions=np.where(valid, data.step_action[rows], 0),
        obs=obs_code_to_bits(np.where(valid, data.step_obs[rows], 0)),
        labels=np.where(valid, data.step_action[np.where(valid, rows + 1, 0)], 0),
        weights=valid.astype(np.float32),
    )
