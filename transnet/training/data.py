"""The training view of a dataset file (layout: docs/ARCHITECTURE.md, "Dataset file").

``load_dataset`` reads the file with ``transnet.data.format.read_dataset`` (keys, dtypes, meta) and
then checks the cross-references the trainer indexes (offsets, image and environment indices,
value ranges), so that a malformed file fails here with one line instead of deep inside a batch.
``split_by_env`` is SPEC §3's split.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transnet.data.format import read_dataset
from transnet.domains.pomdp import code_to_bits
from transnet.errors import TransnetError

NUM_ACTIONS = 5
NUM_OBS_CODES = 16


@dataclass(frozen=True)
class TrajectoryData:
    """Arrays of one dataset (N trajectories, S steps, E environments, I images of H x W)."""

    path: str
    meta: dict
    num_envs: int  # E
    images: np.ndarray  # (I,H,W) uint8, values 0/1 (V2: 0/1/2)
    traj_env: np.ndarray  # (N,) int64
    traj_goal: np.ndarray  # (N,) int64 linear cell
    traj_b0: np.ndarray  # (N,H,W) float32
    traj_offset: np.ndarray  # (N,) int64 first row in step_*
    traj_len: np.ndarray  # (N,) int64, L (executed actions incl. the dummy Stay)
    traj_success: np.ndarray  # (N,) bool
    step_action: np.ndarray  # (S,) int64
    step_obs: np.ndarray  # (S,) int64 observation code
    step_image: np.ndarray  # (S,) int64 index into images

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])

    @property
    def max_image_value(self) -> int:
        return int(self.images.max()) if self.images.size else 0


def load_dataset(path: str | Path) -> TrajectoryData:
    """Read a dataset (``transnet.data.format.read_dataset``) and check the cross-references we index."""
    ds = read_dataset(path)
    meta = ds.meta

    def fail(key: str, expected: str) -> None:
        raise TransnetError(f"{path}: key '{key}' {expected}")

    try:
        H, W = int(meta["H"]), int(meta["W"])
    except (TypeError, ValueError):
        raise TransnetError(f"{path}: meta H and W must be integers, got {meta['H']!r}, {meta['W']!r}") from None
    maps, images = ds.maps, ds.images
    if maps.shape[1:] != (H, W):
        fail("maps", f"must have shape (E,{H},{W}) as meta says, got {maps.shape}")
    if images.shape[1:] != (H, W) or images.shape[0] == 0:
        fail("images", f"must have shape (I,{H},{W}) with I >= 1, got {images.shape}")
    if images.max() > 2:
        fail("images", "must hold values 0, 1 (or 2 for V2 images)")
    n = ds.traj_len.shape[0]
    if n == 0:
        fail("traj_len", "is empty: the dataset has no trajectories")
    for key in ("traj_env", "traj_goal", "traj_offset", "traj_success"):
        if getattr(ds, key).shape != (n,):
            fail(key, f"must have shape ({n},) like traj_len, got {getattr(ds, key).shape}")
    s = ds.step_action.shape[0]
    for key in ("step_obs", "step_image"):
        if getattr(ds, key).shape != (s,):
            fail(key, f"must have shape ({s},) like step_action, got {getattr(ds, key).shape}")

    as_int = {k: getattr(ds, k).astype(np.int64) for k in
              ("traj_env", "traj_goal", "traj_offset", "traj_len", "step_action", "step_obs", "step_image")}
    length, offset = as_int["traj_len"], as_int["traj_offset"]
    if length.min() < 1 or offset.min() < 0 or (offset + length).max() > s:
        fail("traj_offset", f"and traj_len must describe rows inside step_* (S = {s})")
    if as_int["traj_env"].min() < 0 or as_int["traj_env"].max() >= maps.shape[0]:
        fail("traj_env", f"must index maps (E = {maps.shape[0]})")
    if as_int["traj_goal"].min() < 0 or as_int["traj_goal"].max() >= H * W:
        fail("traj_goal", f"must be linear cells in [0, {H * W})")
    if s and (as_int["step_action"].min() < 0 or as_int["step_action"].max() >= NUM_ACTIONS):
        fail("step_action", f"must be actions in [0, {NUM_ACTIONS})")
    if s and as_int["step_obs"].max() >= NUM_OBS_CODES:
        fail("step_obs", f"must be observation codes in [0, {NUM_OBS_CODES})")
    if s and (as_int["step_image"].min() < 0 or as_int["step_image"].max() >= images.shape[0]):
        fail("step_image", f"must index images (I = {images.shape[0]})")
    if not np.isfinite(ds.traj_b0).all() or ds.traj_b0.min() < 0:
        fail("traj_b0", "must hold finite non-negative beliefs")

    return TrajectoryData(path=str(path), meta=meta, num_envs=int(maps.shape[0]), images=images,
                          traj_b0=ds.traj_b0, traj_success=ds.traj_success, **as_int)


def split_by_env(data: TrajectoryData, train_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory indices (ascending) of the training and validation environments.

    The first ``floor(E * train_fraction)`` environments train, the rest validate [QN datafeed.py].
    """
    n_train_envs = int(math.floor(data.num_envs * train_fraction + 1e-9))
    is_train = data.traj_env < n_train_envs
    train, valid = np.flatnonzero(is_train), np.flatnonzero(~is_train)
    if n_train_envs == 0 or n_train_envs == data.num_envs or len(train) == 0 or len(valid) == 0:
        raise TransnetError(
            f"{data.path}: {data.num_envs} environments cannot be split {train_fraction:g}/"
            f"{1 - train_fraction:g} into non-empty training and validation sets"
        )
    return train, valid


def obs_code_to_bits(codes: np.ndarray) -> np.ndarray:
    """Observation codes ``o = 8E + 4S + 2W + N`` -> float32 bits ``[E, S, W, N]`` (shape (..., 4))."""
    return code_to_bits(codes).astype(np.float32)
