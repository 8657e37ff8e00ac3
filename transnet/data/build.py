"""Expert training sets and evaluation scenario sets for the static domains (SPEC §3).

Every random draw is keyed by what it is for, never by batch position (``transnet.seeding``):

* map of environment slot j, redraw v: ``generator(seed, MAP, split, j, v)``
* start/goal/b0 of attempt a on that map: ``generator(seed, TASK, split, j, v, a)``
* the episode's slip/observation noise: ``derive_seed(seed, NOISE, split, j, v, a)``

so a dataset is the same whichever way environments are batched or split across worker processes.

Training sets [P §5.2, LCI env_generator.py]: for each environment, expert attempts 0, 1, 2, ... are rolled out
(batched across environments, record=True); the first ``per_env`` successful ones are kept. If the first 11
attempts on a map all fail, the map is dropped and its slot gets a freshly drawn map (v + 1); so does a map
that has not produced ``per_env`` successes after ``MAX_ATTEMPTS`` attempts (a safety cap SPEC does not give).

Dynamic mazes (``spec.generator == "dynmaze"``) are built by ``transnet.domains.dynmaze`` with the same
signatures.
"""

from __future__ import annotations

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from transnet.data.format import ScenarioSet, TrajectoryDataset
from transnet.domains.grid import GridConfig, random_grid
from transnet.domains.image import MapSampler, as_grid
from transnet.domains.maze import prim_maze
from transnet.domains.registry import DomainSpec
from transnet.domains.sampling import Task, components, sample_grid_task, sample_maze_task
from transnet.domains.sim import BatchSim, rollout
from transnet.errors import TransnetError
from transnet.expert import ExpertConfig, QMDPExpert
from transnet.seeding import derive_seed, generator

# seed keys
MAP, TASK, NOISE = 1, 2, 3
SPLITS = {"train": 0, "eval": 1}
FIRST_ATTEMPTS_ALL_FAIL = 11  # [LCI env_generator.py]: drop the map if its first 11 attempts fail
MAX_ATTEMPTS = 100  # per map: give up on a map that cannot give per_env successes
MAX_MAP_REDRAWS = 50  # per slot; only reachable with a fixed map (generator "map")
CHUNK_ENVS = 250  # environments per batch (speed only: results do not depend on it)


def _shape(spec: DomainSpec, map_grid: np.ndarray | None) -> tuple[int, int]:
    if spec.generator == "map":
        if map_grid is None:
            raise TransnetError(f"domain {spec.name!r} needs a map (--map GRID.npz)")
        return map_grid.shape
    if map_grid is not None:
        raise TransnetError(f"domain {spec.name!r} draws its own maps; --map is only for map_d / map_s")
    if spec.H is None or spec.W is None or min(spec.H, spec.W) < 3:
        raise TransnetError(f"domain {spec.name!r}: map size must be at least 3x3, got {spec.H}x{spec.W}")
    return spec.H, spec.W


class _World:
    """Map drawing and task sampling for one domain."""

    def __init__(self, spec: DomainSpec, seed: int, split: str, map_grid: np.ndarray | None):
        self.spec, self.seed, self.split = spec, int(seed), SPLITS[split]
        self.H, self.W = _shape(spec, map_grid)
        self.limit = spec.resolved_limit(self.H, self.W)
        if spec.generator == "map":
            self.fixed = as_grid(map_grid)
            self._map_sampler = MapSampler(self.fixed)
        elif spec.generator not in ("grid", "maze"):
            raise TransnetError(f"domain {spec.name!r}: unknown generator {spec.generator!r}")

    def draw_map(self, slot: int, version: int) -> np.ndarray:
        if self.spec.generator == "map":
            return self.fixed
        rng = generator(self.seed, MAP, self.split, slot, version)
        if self.spec.generator == "grid":
            return random_grid(rng, GridConfig(self.H, self.W, self.spec.p_obstacle))
        return prim_maze(rng, self.H, self.W)

    def sampler(self, grid: np.ndarray):
        if self.spec.generator == "map":
            return self._map_sampler
        if self.spec.generator == "grid":
            labels = components(grid)[0]
            return lambda rng: sample_grid_task(rng, grid, labels)
        return lambda rng: sample_maze_task(rng, grid)

    def task(self, sampler, slot: int, version: int, attempt: int) -> tuple[Task, int]:
        rng = generator(self.seed, TASK, self.split, slot, version, attempt)
        return sampler(rng), derive_seed(self.seed, NOISE, self.split, slot, version, attempt)


@dataclass
class _Env:
    slot: int
    version: int
    grid: np.ndarray
    sampler: object
    next_attempt: int = 0
    outcomes: dict = field(default_factory=dict)  # attempt -> trajectory dict or None (failure)
    done: bool = False
    redraws: int = 0

    def successes(self) -> list[int]:
        return [a for a in range(self.next_attempt) if self.outcomes[a] is not None]


def _run_attempts(world: _World, jobs: list[tuple[_Env, int]], cfg: ExpertConfig) -> list[dict | None]:
    """Roll out the expert on (env, attempt) jobs as one batch; returns a trajectory dict or None per job."""
    tasks = [world.task(env.sampler, env.slot, env.version, a) for env, a in jobs]
    sim = BatchSim.create(
        grids=np.stack([env.grid for env, _ in jobs]),
        starts=[t.start for t, _ in tasks],
        goals=[t.goal for t, _ in tasks],
        b0=np.stack([t.b0 for t, _ in tasks]),
        p_move=world.spec.p_move,
        p_obs=world.spec.p_obs,
        limit=world.limit,
        seeds=np.array([s for _, s in tasks], dtype=np.uint64),
    )
    r = rollout(QMDPExpert(cfg), sim, record=True)
    out = []
    for n, (task, _) in enumerate(tasks):
        if not r.success[n]:
            out.append(None)
            continue
        L = int(r.steps[n])
        out.append(
            dict(
                start=task.start,
                goal=task.goal,
                b0=task.b0,
                length=L,
                collisions=int(r.collisions[n]),
                states=r.states[n, :L].copy(),
                actions=r.actions[n, :L].copy(),
                obs=r.obs[n, :L].copy(),
            )
        )
    return out


def _build_chunk(args) -> list[dict]:
    """Training trajectories for a contiguous block of environment slots (run in a worker or in-process)."""
    spec, seed, map_grid, slots, per_env, exact_expert, report = args
    world = _World(spec, seed, "train", map_grid)
    cfg = ExpertConfig(exact_expert=exact_expert)
    envs = []
    for j in slots:
        grid = world.draw_map(j, 0)
        envs.append(_Env(j, 0, grid, world.sampler(grid)))
    first_round = True
    while True:
        pending = [e for e in envs if not e.done]
        if not pending:
            break
        jobs = []
        for e in pending:
            need = per_env - len(e.successes())
            # after the first round, over-schedule so that few rounds are needed; extra attempts are ignored
            # (the kept trajectories are the first per_env successes in attempt order either way)
            k = need if first_round else min(2 * need + 1, MAX_ATTEMPTS - e.next_attempt)
            jobs += [(e, a) for a in range(e.next_attempt, e.next_attempt + k)]
            e.next_attempt += k
        first_round = False
        for (e, a), res in zip(jobs, _run_attempts(world, jobs, cfg)):
            e.outcomes[a] = res
        for e in pending:
            wins = e.successes()
            first = [e.outcomes[a] for a in range(min(e.next_attempt, FIRST_ATTEMPTS_ALL_FAIL))]
            dropped = (len(first) == FIRST_ATTEMPTS_ALL_FAIL and all(o is None for o in first)) or (
                len(wins) < per_env and e.next_attempt >= MAX_ATTEMPTS
            )
            if dropped:
                if e.redraws + 1 > MAX_MAP_REDRAWS:
                    raise TransnetError(
                        f"domain {spec.name!r}: the expert fails on every map drawn for environment {e.slot}"
                    )
                e.version += 1
                e.redraws += 1
                e.grid = world.draw_map(e.slot, e.version)
                e.sampler = world.sampler(e.grid)
                e.next_attempt, e.outcomes = 0, {}
            elif len(wins) >= per_env:
                e.done = True
                if report is not None:
                    report(per_env)
    return [
        dict(grid=e.grid, redraws=e.redraws, trajs=[e.outcomes[a] for a in e.successes()[:per_env]]) for e in envs
    ]


def _chunks(n: int, size: int) -> list[range]:
    return [range(i, min(n, i + size)) for i in range(0, n, size)]


def _no_marking(spec: DomainSpec, v2_marking: str | None) -> None:
    if v2_marking is not None:
        raise TransnetError(f"--v2-marking applies to dynamic mazes only, not to domain {spec.name!r}")


def _check_counts(envs: int, per_env: int) -> None:
    if envs < 1 or per_env < 1:
        raise TransnetError(f"--envs and --per-env must be >= 1, got {envs} and {per_env}")


def build_dataset(
    spec: DomainSpec,
    envs: int,
    per_env: int,
    seed: int,
    *,
    map_grid: np.ndarray | None = None,
    workers: int = 1,
    exact_expert: bool = False,
    progress: bool = True,
    v2_marking: str | None = None,
) -> TrajectoryDataset:
    """``envs`` environments x ``per_env`` successful expert trajectories.

    ``v2_marking`` (dynamic mazes only, SPEC Q2): "open" (paper) or "closed" (LCI); None = the domain default.
    """
    if spec.generator == "dynmaze":
        from transnet.domains import dynmaze

        return dynmaze.build_dataset(
            spec, envs, per_env, seed, map_grid=map_grid, workers=workers, exact_expert=exact_expert, progress=progress,
            v2_marking=v2_marking,
        )
    _no_marking(spec, v2_marking)
    _check_counts(envs, per_env)
    if workers < 1:
        raise TransnetError(f"--workers must be >= 1, got {workers}")
    world = _World(spec, seed, "train", map_grid)  # validates the spec and the map
    from tqdm import tqdm

    bar = tqdm(total=envs * per_env, desc=f"generate {spec.name}", unit="traj", disable=not progress)
    try:
        # Blocks of a few hundred environments: big enough to amortise numpy's per-call overhead, small enough
        # for the working set to stay in cache (measured ~2x faster than one block of 2,000).
        size = max(1, min(CHUNK_ENVS, math.ceil(envs / workers)))
        if workers == 1:
            blocks = [_build_chunk((spec, seed, map_grid, r, per_env, exact_expert, bar.update))
                      for r in _chunks(envs, size)]
        else:
            jobs = [(spec, seed, map_grid, r, per_env, exact_expert, None) for r in _chunks(envs, size)]
            blocks = []
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                for block in pool.map(_build_chunk, jobs):
                    blocks.append(block)
                    bar.update(sum(len(e["trajs"]) for e in block))
    finally:
        bar.close()
    env_results = [e for block in blocks for e in block]
    return _assemble(world, env_results, seed, envs, per_env, exact_expert)


def _base_meta(world: _World, seed: int, split: str, envs: int, per_env: int) -> dict:
    """What every dataset and scenario set records about its domain and generation."""
    spec = world.spec
    meta = dict(domain=spec.name, generator=spec.generator, H=int(world.H), W=int(world.W),
                p_move=float(spec.p_move), p_obs=float(spec.p_obs), limit=int(world.limit), seed=int(seed),
                split=split, envs=int(envs), per_env=int(per_env))
    if spec.generator == "grid":
        meta["p_obstacle"] = float(spec.p_obstacle)
    return meta


def _assemble(world: _World, env_results: list[dict], seed, envs, per_env, exact_expert) -> TrajectoryDataset:
    trajs = [(j, t) for j, e in enumerate(env_results) for t in e["trajs"]]
    maps = np.stack([e["grid"] for e in env_results]).astype(np.uint8)
    meta = _base_meta(world, seed, "train", envs, per_env)
    meta.update(expert="qn_exact" if exact_expert else "lci",
                map_redraws=int(sum(e["redraws"] for e in env_results)))
    return TrajectoryDataset.from_trajectories(meta, maps, maps.copy(), trajs)


def build_scenarios(
    spec: DomainSpec,
    envs: int,
    per_env: int,
    seed: int,
    *,
    map_grid: np.ndarray | None = None,
    v2_marking: str | None = None,
) -> ScenarioSet:
    """``envs`` fresh environments x ``per_env`` scenarios (map, start, goal, b0, noise seed) for evaluation."""
    if spec.generator == "dynmaze":
        from transnet.domains import dynmaze

        return dynmaze.build_scenarios(spec, envs, per_env, seed, map_grid=map_grid, v2_marking=v2_marking)
    _no_marking(spec, v2_marking)
    _check_counts(envs, per_env)
    world = _World(spec, seed, "eval", map_grid)
    maps, env_of, starts, goals, b0s, seeds = [], [], [], [], [], []
    for j in range(envs):
        grid = world.draw_map(j, 0)
        sampler = world.sampler(grid)
        maps.append(grid)
        for i in range(per_env):
            task, noise = world.task(sampler, j, 0, i)
            env_of.append(j)
            starts.append(task.start)
            goals.append(task.goal)
            b0s.append(task.b0)
            seeds.append(noise)
    meta = _base_meta(world, seed, "eval", envs, per_env)
    meta.update(K=int(spec.k_iterations(world.H, world.W)), swap_prob=0.0, v2_marking=None)
    return ScenarioSet(
        meta=meta,
        maps=np.stack(maps).astype(np.uint8),
        scen_env=np.array(env_of, dtype=np.int32),
        scen_start=np.array(starts, dtype=np.int32),
        scen_goal=np.array(goals, dtype=np.int32),
        scen_b0=np.stack(b0s).astype(np.float32),
        scen_seed=np.array(seeds, dtype=np.uint64),
    )
