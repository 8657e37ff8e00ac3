"""Dynamic maze V1/V2 (SPEC §1.5): a Prim maze with two gates, exactly one of them open at any time.

Construction of one environment (``make_dynmaze``):

* the Prim maze of §1.4 (``transnet.domains.maze.prim_maze``);
* gate A = a uniformly random open passage (a free wall position). Closing it splits the maze tree into two
  partitions of lattice cells (index 0 = the side of A's north/west neighbour, 1 = the other side);
* gate B = a uniformly random wall cell, other than A, that separates a lattice cell of one partition from an
  adjacent lattice cell of the other. On a lattice with at least two rows and columns every cut of the grid
  graph has two edges or more, so B always exists there.

Start and goal are lattice cells of opposite partitions, so every start-goal path crosses the open gate; the
partition holding the start alternates across the trajectories (scenarios) of one environment, beginning
with a random one. Every episode starts with gate A open.

On disk, ``maps`` hold the maze with *both* gates closed and ``gates`` (E, 2) the linear cells [A, B]; the
two ground-truth variants (index 0 = A open, 1 = B open) and the network images are derived from them by
``gate_variants``:

* image variant ``v1``: the ground truth itself, 0 free (open gate included) / 1 obstacle;
* ``v2`` with marking ``open`` (default, the paper): the open gate has value 2, the closed gate is a wall;
* ``v2`` with marking ``closed`` (LCI's ``get_map_params``): the closed gate has value 2, the open one 0.

Random streams (``transnet.seeding``) are keyed by environment, trajectory slot and attempt only, never by
the image variant: V1 and V2 sets built with the same seed share mazes, starts, goals, b0 and swap schedules.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from transnet.data.format import ScenarioSet, TrajectoryDataset
from transnet.domains.sim import Gates
from transnet.errors import TransnetError
from transnet.seeding import derive_seed, generator

IMAGE_VARIANTS = ("v1", "v2")
V2_MARKINGS = ("open", "closed")
GATE_MARK = 2  # image value of the marked gate in V2

# first key of every random stream of this module (the rest: environment, slot, attempt)
_KEY_ENV, _KEY_SIDE, _KEY_TRAJ, _KEY_EPISODE, _KEY_SWAPS = 7100, 7101, 7102, 7103, 7104
MAX_ENV_DRAWS = 100  # maze redraws before giving up on a geometry that admits no gate B


@dataclass(frozen=True)
class DynMaze:
    """One dynamic-maze environment."""

    base: np.ndarray  # (H, W) uint8, both gates closed (1 = obstacle)
    gates: np.ndarray  # (2,) int64 linear cells [A, B]
    partition: np.ndarray  # (H, W) int8: 0 / 1 on the lattice cells of each partition, -1 elsewhere

    def lattice_cells(self, side: int) -> np.ndarray:
        """Linear lattice cells of partition ``side``, ascending."""
        return np.flatnonzero(self.partition.ravel() == side)


# ----------------------------------------------------------------------------------------------- construction


def _walls(H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every wall position between two lattice cells: (cell, lattice neighbour 1, lattice neighbour 2), linear.

    Lattice cells are (odd, odd) inside the border; neighbour 1 is the north / west one.
    """
    rows, cols = np.arange(1, H - 1, 2), np.arange(1, W - 1, 2)
    out = []
    for dr, dc in ((0, 1), (1, 0)):  # wall east of a lattice cell, wall south of it
        r, c = np.meshgrid(rows, cols, indexing="ij")
        keep = (r + 2 * dr <= H - 2) & (c + 2 * dc <= W - 2)
        r, c = r[keep], c[keep]
        out.append(((r + dr) * W + c + dc, r * W + c, (r + 2 * dr) * W + c + 2 * dc))
    cell, n1, n2 = (np.concatenate(x) for x in zip(*out))
    order = np.argsort(cell, kind="stable")  # row-major, so a uniform index draw is layout independent
    return cell[order], n1[order], n2[order]


def split_maze(maze: np.ndarray, rng: np.random.Generator) -> DynMaze | None:
    """Pick gates A and B on a Prim ``maze`` (H, W) uint8; None when the maze admits no gate B."""
    H, W = maze.shape
    cell, n1, n2 = _walls(H, W)
    flat = maze.ravel()
    passages = np.flatnonzero(flat[cell] == 0)
    if len(passages) == 0:
        return None
    i = passages[rng.integers(len(passages))]
    a = cell[i]
    closed = flat.copy()
    closed[a] = 1
    labels, count = ndimage.label(closed.reshape(H, W) == 0)  # 4-connected components of the free cells
    labels = labels.ravel()
    if count != 2:  # a Prim maze is a tree: cutting one passage leaves exactly two components
        raise TransnetError(f"dynamic maze: closing passage {a} left {count} components; expected 2 (not a tree?)")
    side_of = {labels[n1[i]]: 0, labels[n2[i]]: 1}
    lattice = np.zeros(H * W, dtype=bool)
    lattice[np.concatenate([n1, n2])] = True
    partition = np.full(H * W, -1, dtype=np.int8)
    for lab, side in side_of.items():
        partition[lattice & (labels == lab)] = side
    crossing = (flat[cell] != 0) & (partition[n1] >= 0) & (partition[n2] >= 0) & (partition[n1] != partition[n2])
    candidates = np.flatnonzero(crossing)
    if len(candidates) == 0:
        return None
    b = cell[candidates[rng.integers(len(candidates))]]
    closed[b] = 1
    return DynMaze(closed.reshape(H, W).astype(np.uint8), np.array([a, b], dtype=np.int64), partition.reshape(H, W))


def make_dynmaze(rng: np.random.Generator, H: int, W: int) -> DynMaze:
    """A Prim maze with gates A and B (see the module docstring); redraws the maze if it admits no gate B."""
    from transnet.domains.maze import prim_maze

    if H < 5 or W < 5:
        raise TransnetError(f"dynamic maze: H x W = {H} x {W}; expected at least 5 x 5 (a 2 x 2 lattice)")
    for _ in range(MAX_ENV_DRAWS):
        env = split_maze(np.asarray(prim_maze(rng, H, W), dtype=np.uint8), rng)
        if env is not None:
            return env
    raise TransnetError(f"dynamic maze: no gate B found in {MAX_ENV_DRAWS} mazes of {H} x {W}")


def make_envs(seed: int, envs: int, H: int, W: int) -> list[DynMaze]:
    return [make_dynmaze(generator(seed, _KEY_ENV, e), H, W) for e in range(envs)]


def gate_variants(base: np.ndarray, gates: np.ndarray, variant: str | dict = "v1", marking: str = "open"):
    """Ground truth and network image in both gate states.

    base (E, H, W) uint8 with both gates closed; gates (E, 2) linear cells [A, B]; variant "v1" | "v2", or a
    scenario-set meta dict (its ``image_variant`` and ``v2_marking`` are used)
    -> grids (E, 2, H, W) uint8 (index 0 = A open, 1 = B open), images (E, 2, H, W) uint8.
    """
    if isinstance(variant, dict):
        variant, marking = variant.get("image_variant", "v1"), variant.get("v2_marking", "open")
    if variant not in IMAGE_VARIANTS:
        raise TransnetError(f"dynamic maze: image variant {variant!r}; expected one of {IMAGE_VARIANTS}")
    if marking not in V2_MARKINGS:
        raise TransnetError(f"dynamic maze: v2_marking {marking!r}; expected one of {V2_MARKINGS}")
    base = np.asarray(base, dtype=np.uint8)
    gates = np.asarray(gates, dtype=np.int64)
    E, H, W = base.shape
    e = np.arange(E)
    grids = np.repeat(base.reshape(E, 1, H * W), 2, axis=1)
    grids[e, 0, gates[:, 0]] = 0  # state 0: A open, B closed
    grids[e, 1, gates[:, 1]] = 0  # state 1: B open, A closed
    images = grids.copy()
    if variant == "v2":
        for g in (0, 1):
            marked = gates[:, g] if marking == "open" else gates[:, 1 - g]
            images[e, g, marked] = GATE_MARK
    return grids.reshape(E, 2, H, W), images.reshape(E, 2, H, W)


def start_sides(seed: int, envs: int, per_env: int) -> np.ndarray:
    """(envs, per_env) int: partition of the start of each trajectory slot, alternating from a random first."""
    first = np.array([generator(seed, _KEY_SIDE, e).integers(2) for e in range(envs)], dtype=np.int64)
    return (first[:, None] + np.arange(per_env)[None, :]) % 2


def sample_task(env: DynMaze, side: int, rng: np.random.Generator):
    """Start (a lattice cell of partition ``side``), goal (one of the other partition), b0 (H, W) float64.

    b0 follows SPEC §1.1 on the free cells of the initial map (gate A open).
    """
    from transnet.domains.sampling import sample_b0

    start = int(env.lattice_cells(side)[rng.integers(len(env.lattice_cells(side)))])
    goals = env.lattice_cells(1 - side)
    goal = int(goals[rng.integers(len(goals))])
    grid_a = env.base.copy()
    grid_a.flat[env.gates[0]] = 0
    b0 = sample_b0(rng, grid_a, start)
    return start, goal, b0


def swap_schedule(rng: np.random.Generator, limit: int, prob: float, every: int = 1) -> np.ndarray:
    """(limit + 1,) bool swap attempts: at t = every, 2 every, ... (never t = 0) each with probability ``prob``."""
    u = rng.random(limit + 1)
    t = np.arange(limit + 1)
    return (t > 0) & (t % every == 0) & (u < prob)


# ------------------------------------------------------------------------------------------------- scenarios


def _marking(spec, v2_marking: str | None) -> str:
    marking = v2_marking if v2_marking is not None else getattr(spec, "v2_marking", "open")
    if marking not in V2_MARKINGS:
        raise TransnetError(f"dynamic maze: v2_marking {marking!r}; expected one of {V2_MARKINGS}")
    return marking


def build_scenarios(spec, envs: int, per_env: int, seed: int, *, map_grid=None, v2_marking: str | None = None,
                    progress: bool = False) -> ScenarioSet:
    """``envs`` x ``per_env`` evaluation scenarios with pre-sampled swap attempts (every t >= 1, spec.swap_prob).

    Scenario n = e * per_env + j. Returns a ScenarioSet with ``gates`` (E, 2) and ``scen_swaps`` (N, limit + 1).
    """
    if map_grid is not None:
        raise TransnetError(f"domain {spec.name}: dynamic mazes are generated, --map is not accepted")
    marking = _marking(spec, v2_marking)
    H, W = spec.H, spec.W
    limit = spec.resolved_limit(H, W)
    envs_list = make_envs(seed, envs, H, W)
    sides = start_sides(seed, envs, per_env)
    rows = []
    for e, env in enumerate(envs_list):
        for j in range(per_env):
            start, goal, b0 = sample_task(env, int(sides[e, j]), generator(seed, _KEY_TRAJ, e, j, 0))
            swaps = swap_schedule(generator(seed, _KEY_SWAPS, e, j, 0), limit, spec.swap_prob)
            rows.append((e, start, goal, b0, derive_seed(seed, _KEY_EPISODE, e, j, 0), swaps))
    e_, s_, g_, b_, seed_, sw_ = zip(*rows) if rows else ((),) * 6
    meta = dict(
        domain=spec.name, generator="dynmaze", H=H, W=W, p_move=spec.p_move, p_obs=spec.p_obs, limit=limit,
        K=spec.k_iterations(H, W), seed=int(seed), envs=envs, per_env=per_env, swap_prob=spec.swap_prob,
        image_variant=spec.image_variant, v2_marking=marking,
    )
    return ScenarioSet(
        meta=meta,
        maps=np.stack([env.base for env in envs_list]).astype(np.uint8) if envs else np.zeros((0, H, W), np.uint8),
        scen_env=np.asarray(e_, dtype=np.int32),
        scen_start=np.asarray(s_, dtype=np.int32),
        scen_goal=np.asarray(g_, dtype=np.int32),
        scen_b0=np.asarray(b_, dtype=np.float32).reshape(-1, H, W),
        scen_seed=np.asarray(seed_, dtype=np.uint64),
        gates=np.stack([env.gates for env in envs_list]).astype(np.int32) if envs else np.zeros((0, 2), np.int32),
        scen_swaps=np.asarray(sw_, dtype=bool).reshape(-1, limit + 1),
    )


def gates_for(scenarios: ScenarioSet, rows=None) -> Gates:
    """``sim.Gates`` for scenarios ``rows`` (default all) of a dynamic-maze ScenarioSet.

    The image variant and marking come from the set's meta. -> Gates with cells (N, 2), grids / images
    (N, 2, H, W), attempts (N, limit + 1).
    """
    if scenarios.gates is None or scenarios.scen_swaps is None:
        raise TransnetError(f"scenario set of domain {scenarios.meta.get('domain')!r} has no 'gates' / 'scen_swaps'")
    rows = np.arange(scenarios.num_scenarios)[slice(None) if rows is None else rows]
    env = scenarios.scen_env[rows].astype(np.int64)
    cells = scenarios.gates[env].astype(np.int64)
    grids, images = gate_variants(scenarios.maps[env], cells, scenarios.meta)
    return Gates(cells=cells, grids=grids, images=images, attempts=scenarios.scen_swaps[rows].astype(bool))


# --------------------------------------------------------------------------------------------------- datasets

TRAIN_SWAP_EVERY = 4  # the BPTT block: V2 training swaps only at t = 4, 8, ... (SPEC §1.5)
MAX_ATTEMPTS = 11  # per trajectory slot; an environment with a slot failing this often is dropped (SPEC §3)


def build_dataset(spec, envs: int, per_env: int, seed: int, *, map_grid=None, workers: int = 1,
                  exact_expert: bool = False, progress: bool = True, v2_marking: str | None = None) -> TrajectoryDataset:
    """Expert dataset of a dynamic-maze domain.

    V1 (SPEC §1.5, Q3 default): the static Maze 9x9 S dataset, i.e. ``transnet.data.build`` with the maze
    generator (same seed, same bytes as ``maze9_s`` apart from meta). V2: the V2 expert with swaps only at
    t = 4, 8, ... with probability 4 x spec.swap_prob (0.5), so the image is constant in each 4-step block;
    images (2E, H, W) hold both gate states of every kept environment (index 2e + g) and ``step_image`` the
    one valid with each o_t. Only successful trajectories are kept.
    """
    if map_grid is not None:
        raise TransnetError(f"domain {spec.name}: dynamic mazes are generated, --map is not accepted")
    if spec.image_variant == "v1":
        from transnet.data.build import build_dataset as build_static

        ds = build_static(replace(spec, generator="maze", image_variant="plain", swap_prob=0.0), envs, per_env, seed,
                          workers=workers, exact_expert=exact_expert, progress=progress)
        ds.meta = {**ds.meta, "domain": spec.name, "training_data": "static maze (SPEC Q3)"}
        return ds
    if spec.image_variant != "v2":
        raise TransnetError(f"domain {spec.name}: image variant {spec.image_variant!r}; expected 'v1' or 'v2'")
    if exact_expert:
        raise TransnetError(f"domain {spec.name}: --exact-expert is not defined for the V2 (cell, gate) expert")
    marking = _marking(spec, v2_marking)
    chunks = _env_chunks(envs, workers)
    jobs = [(spec, int(lo), int(hi), per_env, seed, marking) for lo, hi in chunks]
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as pool:
            parts = list(pool.map(_v2_chunk, jobs))
    else:
        parts = [_v2_chunk(job, progress=progress) for job in jobs]
    return _assemble(spec, parts, envs, per_env, seed, marking)


def _env_chunks(envs: int, workers: int) -> list[tuple[int, int]]:
    bounds = np.linspace(0, envs, max(1, min(workers, envs)) + 1).round().astype(int)
    return [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo] or [(0, 0)]


def _v2_chunk(job, progress: bool = False) -> dict:
    """Trajectories of environments lo..hi-1 (deterministic per environment, whatever the chunking)."""
    from tqdm import tqdm

    from transnet.domains.sim import BatchSim, rollout
    from transnet.expert_dynamic import DynamicExpert

    spec, lo, hi, per_env, seed, marking = job
    H, W = spec.H, spec.W
    limit = spec.resolved_limit(H, W)
    swap_prob = min(1.0, TRAIN_SWAP_EVERY * spec.swap_prob)
    env_ids = np.arange(lo, hi)
    envs = [make_dynmaze(generator(seed, _KEY_ENV, e), H, W) for e in env_ids]
    base = np.stack([env.base for env in envs]) if envs else np.zeros((0, H, W), np.uint8)
    cells = np.stack([env.gates for env in envs]) if envs else np.zeros((0, 2), np.int64)
    grids, images = gate_variants(base, cells, "v2", marking)
    first = np.array([generator(seed, _KEY_SIDE, e).integers(2) for e in env_ids], dtype=np.int64)
    kept: dict[tuple[int, int], dict] = {}
    pending = [(i, j) for i in range(len(envs)) for j in range(per_env)]
    bar = tqdm(total=len(pending), desc=f"dynmaze_v2 envs {lo}-{hi - 1}", unit="traj", disable=not progress)
    for k in range(MAX_ATTEMPTS):  # round k: attempt k of every slot still without a success
        if not pending:
            break
        tasks, seeds, swaps = [], [], []
        for i, j in pending:
            e = int(env_ids[i])
            tasks.append(sample_task(envs[i], int((first[i] + j) % 2), generator(seed, _KEY_TRAJ, e, j, k)))
            seeds.append(derive_seed(seed, _KEY_EPISODE, e, j, k))
            swaps.append(swap_schedule(generator(seed, _KEY_SWAPS, e, j, k), limit, swap_prob, TRAIN_SWAP_EVERY))
        idx = np.array([i for i, _ in pending])
        gates = Gates(cells=cells[idx], grids=grids[idx], images=images[idx], attempts=np.stack(swaps))
        sim = BatchSim.create(
            grids=grids[idx, 0], starts=[t[0] for t in tasks], goals=[t[1] for t in tasks],
            b0=np.stack([t[2] for t in tasks]), p_move=spec.p_move, p_obs=spec.p_obs, limit=limit, seeds=seeds,
            images=images[idx, 0], gates=gates,
        )
        out = rollout(DynamicExpert(), sim, record=True)
        failed = []
        for n, (i, j) in enumerate(pending):
            if not out.success[n]:
                failed.append((i, j))
                continue
            L = int(out.steps[n])
            kept[(i, j)] = dict(
                start=tasks[n][0], goal=tasks[n][1], b0=tasks[n][2], collisions=int(out.collisions[n]),
                state=out.states[n, :L].copy(), action=out.actions[n, :L].copy(), obs=out.obs[n, :L].copy(),
                gate=out.gate_open[n, :L].astype(np.int64),
            )
            bar.update(1)
        pending = failed
    bar.close()
    dropped = np.zeros(len(envs), dtype=bool)
    dropped[[i for i, _ in pending]] = True  # a slot failed MAX_ATTEMPTS times
    return dict(lo=lo, envs=envs, images=images, kept=kept, dropped=dropped, per_env=per_env)


def _assemble(spec, parts: list[dict], envs: int, per_env: int, seed: int, marking: str) -> TrajectoryDataset:
    H, W = spec.H, spec.W
    maps, images, traj, dropped_ids = [], [], [], []
    for part in parts:
        for i, env in enumerate(part["envs"]):
            if part["dropped"][i]:
                dropped_ids.append(part["lo"] + i)
                continue
            e_new = len(maps)
            maps.append(env.base)
            images.extend([part["images"][i, 0], part["images"][i, 1]])
            traj.extend((e_new, part["kept"][(i, j)]) for j in range(per_env))
    lens = np.array([len(t["action"]) for _, t in traj], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64) if len(lens) else np.zeros(0, np.int64)

    def cat(key, dtype):
        return np.concatenate([t[key] for _, t in traj]).astype(dtype) if traj else np.zeros(0, dtype)

    meta = dict(
        domain=spec.name, generator="dynmaze", H=H, W=W, p_move=spec.p_move, p_obs=spec.p_obs,
        limit=spec.resolved_limit(H, W), seed=int(seed), envs_requested=envs, envs=len(maps), per_env=per_env,
        envs_dropped=dropped_ids, image_variant="v2", v2_marking=marking, swap_every=TRAIN_SWAP_EVERY,
        swap_prob=min(1.0, TRAIN_SWAP_EVERY * spec.swap_prob), expert="dynamic (cell, gate) QMDP",
        max_attempts=MAX_ATTEMPTS, image_index="2 * env + gate state (0 = A open, 1 = B open)",
    )
    return TrajectoryDataset(
        meta=meta,
        maps=np.stack(maps).astype(np.uint8) if maps else np.zeros((0, H, W), np.uint8),
        images=np.stack(images).astype(np.uint8) if images else np.zeros((0, H, W), np.uint8),
        traj_env=np.array([e for e, _ in traj], dtype=np.int32),
        traj_start=np.array([t["start"] for _, t in traj], dtype=np.int32),
        traj_goal=np.array([t["goal"] for _, t in traj], dtype=np.int32),
        traj_b0=np.array([t["b0"] for _, t in traj], dtype=np.float32).reshape(-1, H, W),
        traj_offset=offsets,
        traj_len=lens.astype(np.int32),
        traj_success=np.ones(len(traj), dtype=bool),
        traj_collisions=np.array([t["collisions"] for _, t in traj], dtype=np.int32),
        step_state=cat("state", np.int32),
        step_action=cat("action", np.int8),
        step_obs=cat("obs", np.uint8),
        step_image=np.concatenate([2 * e + t["gate"] for e, t in traj]).astype(np.int32) if traj else np.zeros(0, np.int32),
    )
