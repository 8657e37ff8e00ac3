"""On-disk layouts of expert datasets and scenario sets (see docs/ARCHITECTURE.md for the tables).

Both are deterministic ``.npz`` files written with ``transnet.io.save_npz``. Reading validates keys, dtypes
and shapes so that a malformed file fails with one line naming the file and the key.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from transnet.errors import TransnetError
from transnet.io import load_npz, meta_array, meta_of, save_npz

FORMAT_VERSION = 1

# key -> (dtype, number of dimensions)
DATASET_KEYS = {
    "maps": (np.uint8, 3),
    "images": (np.uint8, 3),
    "traj_env": (np.int32, 1),
    "traj_start": (np.int32, 1),
    "traj_goal": (np.int32, 1),
    "traj_b0": (np.float32, 3),
    "traj_offset": (np.int64, 1),
    "traj_len": (np.int32, 1),
    "traj_success": (np.bool_, 1),
    "traj_collisions": (np.int32, 1),
    "step_state": (np.int32, 1),
    "step_action": (np.int8, 1),
    "step_obs": (np.uint8, 1),
    "step_image": (np.int32, 1),
}
SCENARIO_KEYS = {
    "maps": (np.uint8, 3),
    "scen_env": (np.int32, 1),
    "scen_start": (np.int32, 1),
    "scen_goal": (np.int32, 1),
    "scen_b0": (np.float32, 3),
    "scen_seed": (np.uint64, 1),
}
SCENARIO_OPTIONAL_KEYS = {"gates": (np.int32, 2), "scen_swaps": (np.bool_, 2)}
META_REQUIRED = ("domain", "H", "W", "p_move", "p_obs", "limit")


@dataclass
class TrajectoryDataset:
    """Expert trajectories, flat and ragged (QN style). Shapes as in DATASET_KEYS; ``meta`` is a dict."""

    meta: dict
    maps: np.ndarray
    images: np.ndarray
    traj_env: np.ndarray
    traj_start: np.ndarray
    traj_goal: np.ndarray
    traj_b0: np.ndarray
    traj_offset: np.ndarray
    traj_len: np.ndarray
    traj_success: np.ndarray
    traj_collisions: np.ndarray
    step_state: np.ndarray
    step_action: np.ndarray
    step_obs: np.ndarray
    step_image: np.ndarray

    @property
    def num_trajectories(self) -> int:
        return len(self.traj_len)

    @property
    def num_envs(self) -> int:
        return len(self.maps)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}

    @classmethod
    def from_trajectories(cls, meta: dict, maps: np.ndarray, images: np.ndarray, trajs: list[tuple[int, dict]],
                          step_images: list[np.ndarray] | None = None) -> "TrajectoryDataset":
        """Flatten successful expert trajectories into the ragged layout.

        trajs: (env index, trajectory) pairs; a trajectory is a dict with ``start``, ``goal``, ``b0`` (H, W),
        ``collisions`` and per-step arrays ``states``, ``actions``, ``obs`` (codes) of length L.
        step_images: per trajectory, the image index of each step (default: the environment's own image).
        """
        env_of = np.array([e for e, _ in trajs], dtype=np.int32)
        lens = np.array([len(t["actions"]) for _, t in trajs], dtype=np.int64)
        if step_images is None:
            step_image = np.repeat(env_of, lens)
        else:
            step_image = np.concatenate(step_images) if step_images else np.zeros(0, np.int32)
        cat = lambda key, dtype: np.concatenate([t[key] for _, t in trajs]).astype(dtype) if trajs else (
            np.zeros(0, dtype))
        return cls(
            meta=meta,
            maps=np.asarray(maps, dtype=np.uint8),
            images=np.asarray(images, dtype=np.uint8),
            traj_env=env_of,
            traj_start=np.array([t["start"] for _, t in trajs], dtype=np.int32),
            traj_goal=np.array([t["goal"] for _, t in trajs], dtype=np.int32),
            traj_b0=np.stack([t["b0"] for _, t in trajs]).astype(np.float32),
            traj_offset=np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64),
            traj_len=lens.astype(np.int32),
            traj_success=np.ones(len(trajs), dtype=bool),
            traj_collisions=np.array([t["collisions"] for _, t in trajs], dtype=np.int32),
            step_state=cat("states", np.int32),
            step_action=cat("actions", np.int8),
            step_obs=cat("obs", np.uint8),
            step_image=step_image.astype(np.int32),
        )


@dataclass
class ScenarioSet:
    """Evaluation scenarios shared by every agent. Shapes as in SCENARIO_KEYS (+ optional gate keys)."""

    meta: dict
    maps: np.ndarray
    scen_env: np.ndarray
    scen_start: np.ndarray
    scen_goal: np.ndarray
    scen_b0: np.ndarray
    scen_seed: np.ndarray
    gates: np.ndarray | None = None
    scen_swaps: np.ndarray | None = None

    @property
    def num_scenarios(self) -> int:
        return len(self.scen_start)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}
        return {k: v for k, v in out.items() if v is not None}


def _check(path, arrays: dict, spec: dict, optional: dict = {}) -> dict:
    for key, (dtype, ndim) in {**spec, **{k: v for k, v in optional.items() if k in arrays}}.items():
        if key not in arrays:
            raise TransnetError(f"{path}: missing key {key!r}")
        a = arrays[key]
        if a.dtype != dtype or a.ndim != ndim:
            raise TransnetError(
                f"{path}: key {key!r} has dtype {a.dtype} and {a.ndim} dims; expected {np.dtype(dtype)} with {ndim}"
            )
    meta = meta_of(arrays, path)
    missing = [k for k in META_REQUIRED if k not in meta]
    if missing:
        raise TransnetError(f"{path}: meta lacks {missing}")
    return meta


def _cast(arrays: dict, spec: dict) -> dict:
    return {k: np.asarray(arrays[k], dtype=spec[k][0]) for k in spec if arrays.get(k) is not None}


def write_dataset(path: str | Path, ds: TrajectoryDataset) -> None:
    arrays = _cast(ds.arrays(), DATASET_KEYS)
    meta = {**ds.meta, "format": "transnet-dataset", "format_version": FORMAT_VERSION}
    _check(path, {**arrays, "meta": meta_array(meta)}, DATASET_KEYS)
    save_npz(path, {**arrays, "meta": meta_array(meta)})


def read_dataset(path: str | Path) -> TrajectoryDataset:
    arrays = load_npz(path)
    meta = _check(path, arrays, DATASET_KEYS)
    if meta.get("format") != "transnet-dataset":
        raise TransnetError(f"{path}: not a transnet dataset (meta.format = {meta.get('format')!r})")
    n = len(arrays["traj_len"])
    if arrays["traj_b0"].shape[0] != n or arrays["traj_b0"].shape[1:] != (meta["H"], meta["W"]):
        raise TransnetError(f"{path}: key 'traj_b0' has shape {arrays['traj_b0'].shape}; expected ({n}, H, W)")
    return TrajectoryDataset(meta=meta, **{k: arrays[k] for k in DATASET_KEYS})


def write_scenarios(path: str | Path, sc: ScenarioSet) -> None:
    spec = {**SCENARIO_KEYS, **SCENARIO_OPTIONAL_KEYS}
    arrays = _cast(sc.arrays(), spec)
    meta = {**sc.meta, "format": "transnet-scenarios", "format_version": FORMAT_VERSION}
    _check(path, {**arrays, "meta": meta_array(meta)}, SCENARIO_KEYS, SCENARIO_OPTIONAL_KEYS)
    save_npz(path, {**arrays, "meta": meta_array(meta)})


def read_scenarios(path: str | Path) -> ScenarioSet:
    arrays = load_npz(path)
    meta = _check(path, arrays, SCENARIO_KEYS, SCENARIO_OPTIONAL_KEYS)
    if meta.get("format") != "transnet-scenarios":
        raise TransnetError(f"{path}: not a transnet scenario set (meta.format = {meta.get('format')!r})")
    keys = list(SCENARIO_KEYS) + [k for k in SCENARIO_OPTIONAL_KEYS if k in arrays]
    return ScenarioSet(meta=meta, **{k: arrays[k] for k in keys})
