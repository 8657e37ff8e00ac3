"""Reader for the QMDP-Net authors' HDF5 data (``data.hdf5`` written by [QN grid.py]; layout in
``../shared/qmdpnet_reference/README.md``).

* ``read_qmdpnet_dataset`` -> ``TrajectoryDataset`` (every trajectory, failed ones flagged by ``traj_success``).
* ``read_qmdpnet_scenarios`` -> ``ScenarioSet`` for the authors' evaluation protocol: one scenario per row of
  ``samples`` in file order, start = ``steps[step_id, 0]``, b0 = ``bs[i]``, their goal. Their test set is
  deterministic (p_move = p_obs = 1), so the noise seeds are irrelevant; they are still derived per row.

Domain parameters come from the authors' ``params.json`` when given, else the grid10 values
(10x10, Pmove_succ = Pobs_succ = 1, traj_limit = 4 (N + M), K = 3 N).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from transnet.data.format import ScenarioSet, TrajectoryDataset
from transnet.errors import TransnetError
from transnet.seeding import derive_seed

_NODES = {"envs": 3, "samples": 2, "steps": 2, "bs": 2}


def _load(path: str | Path) -> dict[str, np.ndarray]:
    import h5py

    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        with h5py.File(path, "r") as f:
            arrays = {}
            for key, ndim in _NODES.items():
                if key not in f:
                    raise TransnetError(f"{path}: missing node {key!r}; expected {sorted(_NODES)}")
                arrays[key] = np.asarray(f[key][:])
                if arrays[key].ndim != ndim:
                    raise TransnetError(f"{path}: node {key!r} has {arrays[key].ndim} dims; expected {ndim}")
    except OSError as exc:
        raise TransnetError(f"{path}: not a readable HDF5 file ({exc})") from None
    N, H, W = arrays["envs"].shape
    if arrays["samples"].shape[1] != 6 or arrays["steps"].shape[1] != 3:
        raise TransnetError(f"{path}: 'samples' must be (N, 6) and 'steps' (S, 3)")
    if arrays["bs"].shape != (len(arrays["samples"]), H * W):
        raise TransnetError(f"{path}: 'bs' has shape {arrays['bs'].shape}; expected ({len(arrays['samples'])}, {H * W})")
    return arrays


def _params(params_path: str | Path | None, H: int, W: int) -> dict:
    p = {"Pmove_succ": 1.0, "Pobs_succ": 1.0, "traj_limit": 4 * (H + W), "Pobst": 0.25}
    if params_path is not None:
        try:
            loaded = json.loads(Path(params_path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise TransnetError(f"{params_path}: not a readable JSON file ({exc})") from None
        if not isinstance(loaded, dict):
            raise TransnetError(f"{params_path}: expected a JSON object")
        # the shared copy nests the two (identical) pickles under "test" and "train"
        loaded = loaded.get("test", loaded.get("train", loaded))
        p.update({k: loaded[k] for k in p if k in loaded})
    return p


def _meta(path, p: dict, H: int, W: int, **extra) -> dict:
    deterministic = p["Pmove_succ"] == 1.0 and p["Pobs_succ"] == 1.0
    return dict(
        domain="grid10_d" if (deterministic and (H, W) == (10, 10)) else f"qmdpnet_grid{H}x{W}",
        generator="qmdpnet_hdf5",
        source=Path(path).name,
        H=int(H),
        W=int(W),
        p_move=float(p["Pmove_succ"]),
        p_obs=float(p["Pobs_succ"]),
        limit=int(p["traj_limit"]),
        p_obstacle=float(p["Pobst"]),
        **extra,
    )


def read_qmdpnet_dataset(path: str | Path, params_path: str | Path | None = None) -> TrajectoryDataset:
    """All trajectories of an authors' HDF5 file as a TrajectoryDataset (QN's stay-on-failure slip in S data)."""
    a = _load(path)
    envs, samples, steps, bs = a["envs"], a["samples"].astype(np.int64), a["steps"], a["bs"]
    E, H, W = envs.shape
    env_id, goal, step_id, length, collisions, failed = samples.T
    if env_id.min(initial=0) < 0 or env_id.max(initial=0) >= E or (step_id + length).max(initial=0) > len(steps):
        raise TransnetError(f"{path}: 'samples' indexes outside 'envs' or 'steps'")
    # the flat layout wants trajectories in order; QN writes them contiguously, but gather to be safe
    rows = np.concatenate([np.arange(s, s + n) for s, n in zip(step_id, length)]) if len(samples) else np.zeros(0, int)
    offsets = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    maps = envs.astype(np.uint8)
    p = _params(params_path, H, W)
    return TrajectoryDataset(
        meta=_meta(path, p, H, W, split="train", envs=int(E)),
        maps=maps,
        images=maps.copy(),
        traj_env=env_id.astype(np.int32),
        traj_start=steps[step_id, 0].astype(np.int32),
        traj_goal=goal.astype(np.int32),
        traj_b0=bs.reshape(-1, H, W).astype(np.float32),
        traj_offset=offsets,
        traj_len=length.astype(np.int32),
        traj_success=failed == 0,
        traj_collisions=collisions.astype(np.int32),
        step_state=steps[rows, 0].astype(np.int32),
        step_action=steps[rows, 1].astype(np.int8),
        step_obs=steps[rows, 2].astype(np.uint8),
        step_image=np.repeat(env_id, length).astype(np.int32),
    )


def read_qmdpnet_scenarios(
    path: str | Path, params_path: str | Path | None = None, seed: int = 0, count: int | None = None
) -> ScenarioSet:
    """The authors' evaluation protocol: the first ``count`` rows of ``samples`` (all by default), file order.

    ``scen_b0`` is float32 like every ScenarioSet; the authors' b0 are uniform over a subset, so the float32
    copy normalises to the same belief.
    """
    a = _load(path)
    envs, samples, steps, bs = a["envs"], a["samples"].astype(np.int64), a["steps"], a["bs"]
    E, H, W = envs.shape
    n = len(samples) if count is None else min(int(count), len(samples))
    env_id, goal, step_id = samples[:n, 0], samples[:n, 1], samples[:n, 2]
    p = _params(params_path, H, W)
    return ScenarioSet(
        meta=_meta(path, p, H, W, split="eval", K=3 * max(H, W), seed=int(seed), swap_prob=0.0, v2_marking=None),
        maps=envs.astype(np.uint8),
        scen_env=env_id.astype(np.int32),
        scen_start=steps[step_id, 0].astype(np.int32),
        scen_goal=goal.astype(np.int32),
        scen_b0=bs[:n].reshape(-1, H, W).astype(np.float32),
        scen_seed=np.array([derive_seed(seed, 4, i) for i in range(n)], dtype=np.uint64),
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m transnet.data.qmdpnet_hdf5 {dataset,scenarios} IN.hdf5 OUT.npz [--params params.json]``."""
    import argparse
    import sys

    from transnet.data.format import write_dataset, write_scenarios

    p = argparse.ArgumentParser(prog="python -m transnet.data.qmdpnet_hdf5", description=main.__doc__)
    p.add_argument("kind", choices=("dataset", "scenarios"))
    p.add_argument("hdf5")
    p.add_argument("out")
    p.add_argument("--params", default=None, help="the authors' params.json (default: grid10 values)")
    args = p.parse_args(argv)
    try:
        if args.kind == "dataset":
            write_dataset(args.out, read_qmdpnet_dataset(args.hdf5, args.params))
        else:
            write_scenarios(args.out, read_qmdpnet_scenarios(args.hdf5, args.params))
    except TransnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
