"""Closed-loop evaluation of an agent on a scenario set: every episode of the set in one lockstep batch.

Episodes are (scenario, repeat) pairs, scenario-major: episode e = scenario * R + repeat. Repeat 0 uses the
scenario's stored seed ``scen_seed`` (so ``--repeats 1`` is exactly the stored set); repeat r > 0 uses
``derive_seed(scen_seed, r)``. A dynamic-maze scenario keeps its stored swap schedule in every repeat: the
schedule belongs to the scenario and every agent must see the same one (SPEC §6).

Dynamic-maze sets carry ``gates`` (E, 2) and ``scen_swaps`` (N, limit + 1); the two map variants of each
environment (gate A open / gate B open) and their network images come from ``transnet.domains.dynmaze.gates_for``
(image variant and V2 marking from the set's meta).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from transnet.data.format import ScenarioSet
from transnet.domains.registry import DomainSpec
from transnet.domains.sim import Agent, BatchSim, rollout
from transnet.errors import TransnetError
from transnet.seeding import derive_seed


@dataclass
class EpisodeResults:
    """Per-episode outcome of one evaluation, all (N * R,), scenario-major."""

    scenario: np.ndarray  # int64 scenario index in the set
    repeat: np.ndarray  # int64
    seed: np.ndarray  # uint64 seed of the episode's random numbers
    success: np.ndarray  # bool
    steps: np.ndarray  # int64 executed actions incl. the dummy Stay
    collisions: np.ndarray  # int64

    def __len__(self) -> int:
        return len(self.scenario)


def episode_seeds(scen_seed: np.ndarray, repeats: int) -> np.ndarray:
    """(N * R,) uint64: repeat 0 = the stored seed, repeat r = derive_seed(seed, r)."""
    if repeats < 1:
        raise TransnetError(f"--repeats must be >= 1, got {repeats}")
    out = np.empty((len(scen_seed), repeats), dtype=np.uint64)
    out[:, 0] = scen_seed
    for r in range(1, repeats):
        out[:, r] = [derive_seed(int(s), r) for s in scen_seed]
    return out.reshape(-1)


def k_iterations(sc: ScenarioSet, k: int | None = None) -> int:
    """Value-iteration steps: the override, else the set's meta ``K``, else 3 max(H, W)."""
    if k is not None:
        if k < 1:
            raise TransnetError(f"--k must be >= 1, got {k}")
        return int(k)
    if sc.meta.get("K") is not None:
        return int(sc.meta["K"])
    return DomainSpec.k_iterations(int(sc.meta["H"]), int(sc.meta["W"]))


def build_sim(sc: ScenarioSet, repeats: int = 1, select: np.ndarray | None = None) -> tuple[BatchSim, EpisodeResults]:
    """A ``BatchSim`` of every (scenario, repeat) episode (or the scenarios in ``select``), plus the results
    skeleton holding their indices and seeds."""
    n_scen = sc.num_scenarios
    scen = np.arange(n_scen) if select is None else np.asarray(select, dtype=np.int64)
    if len(scen) and (scen.min() < 0 or scen.max() >= n_scen):
        raise TransnetError(f"scenario index out of range 0..{n_scen - 1}")
    H, W = int(sc.meta["H"]), int(sc.meta["W"])
    if sc.maps.shape[1:] != (H, W) or sc.scen_b0.shape[1:] != (H, W):
        raise TransnetError(f"scenario set: maps {sc.maps.shape} / scen_b0 {sc.scen_b0.shape} do not match meta "
                            f"H, W = {H}, {W}")
    if len(sc.scen_env) and (sc.scen_env.min() < 0 or sc.scen_env.max() >= len(sc.maps)):
        raise TransnetError(f"scenario set: key 'scen_env' indexes beyond the {len(sc.maps)} maps")
    for key in ("scen_env", "scen_start", "scen_goal", "scen_b0", "scen_seed"):
        if len(getattr(sc, key)) != n_scen:
            raise TransnetError(f"scenario set: key {key!r} has {len(getattr(sc, key))} rows; expected {n_scen}")
    for key in ("scen_start", "scen_goal"):
        cells = getattr(sc, key)
        if len(cells) and (cells.min() < 0 or cells.max() >= H * W):
            raise TransnetError(f"scenario set: key {key!r} holds cells outside 0..{H * W - 1}")
    limit = int(sc.meta["limit"])
    ep_scen = np.repeat(scen, repeats)
    ep_rep = np.tile(np.arange(repeats), len(scen))
    seeds = episode_seeds(sc.scen_seed[scen], repeats)
    env = sc.scen_env[ep_scen].astype(np.int64)

    gates = None
    if sc.gates is not None:
        if sc.scen_swaps is None or sc.scen_swaps.shape != (n_scen, limit + 1):
            raise TransnetError(f"scenario set with gates needs key 'scen_swaps' of shape ({n_scen}, {limit + 1})")
        from transnet.domains.dynmaze import gates_for

        gates = gates_for(sc, ep_scen)
    sim = BatchSim.create(
        grids=sc.maps[env], starts=sc.scen_start[ep_scen], goals=sc.scen_goal[ep_scen], b0=sc.scen_b0[ep_scen],
        p_move=float(sc.meta["p_move"]), p_obs=float(sc.meta["p_obs"]), limit=limit, seeds=seeds, gates=gates,
    )
    empty = np.zeros(len(ep_scen))
    skeleton = EpisodeResults(ep_scen.astype(np.int64), ep_rep.astype(np.int64), seeds, empty.astype(bool),
                              empty.astype(np.int64), empty.astype(np.int64))
    return sim, skeleton


def run_episodes(agent: Agent, sim: BatchSim, skeleton: EpisodeResults, progress: bool = False,
                 desc: str = "evaluate") -> EpisodeResults:
    """Roll out ``agent`` on ``sim`` (one batch) and fill in the outcomes."""
    bar = tqdm(total=sim.limit, desc=desc, unit="step", disable=not progress, leave=False)
    try:
        out = rollout(agent, sim, progress=lambda t: bar.update(1))
    finally:
        bar.close()
    return EpisodeResults(skeleton.scenario, skeleton.repeat, skeleton.seed, out.success,
                          out.steps.astype(np.int64), out.collisions.astype(np.int64))


def evaluate(agent: Agent, sc: ScenarioSet, repeats: int = 1, batch_size: int | None = None,
             progress: bool = False) -> EpisodeResults:
    """Every (scenario, repeat) episode of ``sc`` with ``agent``; in one batch unless ``batch_size`` splits the
    scenarios (results do not depend on the split: each episode owns its random numbers)."""
    n = sc.num_scenarios
    if n == 0:
        raise TransnetError("scenario set holds no scenarios")
    size = n if not batch_size else int(batch_size)
    parts = []
    for first in range(0, n, size):
        sim, skel = build_sim(sc, repeats, np.arange(first, min(n, first + size)))
        desc = "evaluate" if size >= n else f"evaluate {first // size + 1}/{-(-n // size)}"
        parts.append(run_episodes(agent, sim, skel, progress, desc))
    if len(parts) == 1:
        return parts[0]
    return EpisodeResults(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                            ("scenario", "repeat", "seed", "success", "steps", "collisions")))
