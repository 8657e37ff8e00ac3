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

Random streams (``transnet.seeding``) are keyed by split, environment slot, map version, trajectory slot and
attempt, never by the image variant: V1 and V2 scenario sets built with the same seed share mazes, starts,
goals, b0, noise and swap schedules; a training set and a scenario set with the same seed share nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from transnet.data.format import ScenarioSet, TrajectoryDataset
from transnet.domains.sim import Gates
from transnet.errors import TransnetError
from transnet.seeding import derive_seed, generator

IMAGE_VARIANTS = ("v1", "v2")
V2_MARKINGS = ("open", "closed")
GATE_MARK = 2  # image value of the marked gate in V2

# Random streams: generator(seed, KEY, split, env slot, map version[, trajectory slot, attempt]); the split key
# keeps a training set and an evaluation set drawn with the same seed apart (as in transnet.data.build).
_KEY_ENV, _KEY_SIDE, _KEY_TRAJ, _KEY_EPISODE, _KEY_SWAPS = 7100, 7101, 7102, 7103, 7104
SPLITS = {"train": 0, "eval": 1}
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


def make_env(seed: int, split: str, e: int, version: int, H: int, W: int) -> tuple[DynMaze, int]:
    """Environment slot ``e`` (map version ``version``) and the partition of its first trajectory's start."""
    env = make_dynmaze(generator(seed, _KEY_ENV, SPLITS[split], e, version), H, W)
    return env, int(generator(seed, _KEY_SIDE, SPLITS[split], e, version).integers(2))


def make_envs(seed: int, envs: int, H: int, W: int, split: str = "eval") -> list[DynMaze]:
    """The environments of a scenario set (``split="eval"``) drawn with ``seed``."""
    return [make_env(seed, split, e, 0, H, W)[0] for e in range(envs)]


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


def sample_task(env: DynMaze, side: int, rng: np.random.Generator):
    """Start (a lattice cell of partition ``side``), goal (one of the other partition), b0 (H, W) float64.

    b0 follows SPEC §1.1 on the free cells of the initial map (gate A open).
    """
    from transnet.domains.sampling import sample_b0

    starts, goals = env.lattice_cells(side), env.lattice_cells(1 - side)
    start = int(starts[rng.integers(len(starts))])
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


def draw_episode(env: DynMaze, side: int, keys: tuple, seed: int, limit: int, swap_prob: float, every: int = 1):
    """Trajectory slot / attempt ``keys`` = (split, e, version, j, attempt) of ``env`` with its start in ``side``
    -> (start, goal, b0 (H, W), episode seed, swap attempts (limit + 1,))."""
    start, goal, b0 = sample_task(env, side, generator(seed, _KEY_TRAJ, *keys))
    swaps = swap_schedule(generator(seed, _KEY_SWAPS, *keys), limit, swap_prob, every)
    return start, goal, b0, derive_seed(seed, _KEY_EPISODE, *keys), swaps


# ------------------------------------------------------------------------------------------------- scenarios


def _marking(spec, v2_marking: str | None) -> str:
    marking = v2_marking if v2_marking is not None else getattr(spec, "v2_marking", "open")
    if marking not in V2_MARKINGS:
        raise TransnetError(f"dynamic maze: v2_marking {marking!r}; expected one of {V2_MARKINGS}")
    return marking


def build_scenarios(spec, envs: int, per_env: int, seed: int, *, map_grid=None,
                    v2_marking: str | None = None) -> ScenarioSet:
    """``envs`` x ``per_env`` evaluation scenarios with pre-sampled swap attempts (every t >= 1, spec.swap_prob).

    Scenario n = e * per_env + j. Returns a ScenarioSet with ``gates`` (E, 2) and ``scen_swaps`` (N, limit + 1).
    """
    if map_grid is not None:
        raise TransnetError(f"domain {spec.name}: dynamic mazes are generated, --map is not accepted")
    if envs < 1 or per_env < 1:
        raise TransnetError(f"--envs and --per-env must be >= 1, got {envs} and {per_env}")
    marking = _marking(spec, v2_marking)
    H, W = spec.H, spec.W
    limit = spec.resolved_limit(H, W)
    envs_list, rows = [], []
    for e in range(envs):
        env, first = make_env(seed, "eval", e, 0, H, W)
        envs_list.append(env)
        for j in range(per_env):
            keys = (SPLITS["eval"], e, 0, j, 0)
            rows.append((e, *draw_episode(env, (first + j) % 2, keys, seed, limit, spec.swap_prob)))
    e_, s_, g_, b_, seed_, sw_ = zip(*rows)
    meta = dict(
        domain=spec.name, generator="dynmaze", H=H, W=W, p_move=float(spec.p_move), p_obs=float(spec.p_obs),
        limit=int(limit), K=int(spec.k_iterations(H, W)), seed=int(seed), split="eval", envs=int(envs),
        per_env=int(per_env), swap_prob=float(spec.swap_prob), image_variant=spec.image_variant, v2_marking=marking,
    )
    return ScenarioSet(
        meta=meta,
        maps=np.stack([env.base for env in envs_list]).astype(np.uint8),
        scen_env=np.asarray(e_, dtype=np.int32),
        scen_start=np.asarray(s_, dtype=np.int32),
        scen_goal=np.asarray(g_, dtype=np.int32),
        scen_b0=np.asarray(b_, dtype=np.float32).reshape(-1, H, W),
        scen_seed=np.asarray(seed_, dtype=np.uint64),
        gates=np.stack([env.gates for env in envs_list]).astype(np.int32),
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
ROLLOUT_BATCH = 2048  # episodes simulated together (the (cell, gate) model takes tens of kB per episode)
FIRST_ATTEMPTS_ALL_FAIL = 11  # [LCI env_generator.py]: redraw the map if its first 11 attempts fail
MAX_SLOT_ATTEMPTS = 20  # per trajectory slot: a safety cap SPEC does not give; then the map is redrawn too
MAX_MAP_REDRAWS = 50


def build_dataset(
    spec, envs: int, per_env: int, seed: int, *, map_grid=None, workers: int = 1, exact_expert: bool = False,
    progress: bool = True, v2_marking: str | None = None,
) -> TrajectoryDataset:
    """Expert dataset of a dynamic-maze domain.

    V1 (SPEC §1.5, Q3 default): the static Maze 9x9 S dataset, i.e. ``transnet.data.build`` with the maze
    generator (same seed: the same arrays as ``maze9_s``; only meta differs).

    V2: ``envs`` environment slots x ``per_env`` trajectory slots, trajectory slot j starting in partition
    (first + j) mod 2. Every slot is attempted with the V2 expert until it succeeds (attempts batched across
    slots and environments); swaps only at t = 4, 8, ... with probability 4 x spec.swap_prob (0.5), so the
    image is constant in each 4-step block. As in ``transnet.data.build``, a map whose first 11 attempts (in
    (round, slot) order) all fail, or with a slot failing ``MAX_SLOT_ATTEMPTS`` times, is replaced by a fresh
    map (version v + 1). ``images`` (2E, H, W) hold both gate states of every environment (index 2e + g) and
    ``step_image`` the one valid with each o_t. Only successful trajectories are kept.
    """
    if map_grid is not None:
        raise TransnetError(f"domain {spec.name}: dynamic mazes are generated, --map is not accepted")
    if spec.image_variant == "v1":
        from transnet.data.build import build_dataset as build_static

        ds = build_static(replace(spec, generator="maze", image_variant="plain", swap_prob=0.0), envs, per_env, seed,
                          workers=workers, exact_expert=exact_expert, progress=progress)
        ds.meta = {**ds.meta, "training_data": "static maze (SPEC Q3)"}
        return ds
    if spec.image_variant != "v2":
        raise TransnetError(f"domain {spec.name}: image variant {spec.image_variant!r}; expected 'v1' or 'v2'")
    if envs < 1 or per_env < 1:
        raise TransnetError(f"--envs and --per-env must be >= 1, got {envs} and {per_env}")
    if workers < 1:
        raise TransnetError(f"--workers must be >= 1, got {workers}")
    marking = _marking(spec, v2_marking)
    from tqdm import tqdm

    bar = tqdm(total=envs * per_env, desc=f"generate {spec.name}", unit="traj", disable=not progress)
    try:
        if workers == 1:
            blocks = [_v2_chunk((spec, range(envs), per_env, seed, marking, exact_expert), bar.update)]
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            size = max(1, -(-envs // (4 * workers)))
            jobs = [(spec, range(lo, min(envs, lo + size)), per_env, seed, marking, exact_expert)
                    for lo in range(0, envs, size)]
            blocks = []
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                for block in pool.map(_v2_chunk, jobs):
                    blocks.append(block)
                    bar.update(len(block) * per_env)
    finally:
        bar.close()
    return _assemble(spec, [slot for block in blocks for slot in block], per_env, seed, marking, exact_expert)


@dataclass
class _EnvSlot:
    """Training-set environment slot ``e`` during generation."""

    e: int
    version: int
    env: DynMaze
    first: int  # start partition of trajectory slot 0
    grids: np.ndarray  # (2, H, W)
    images: np.ndarray  # (2, H, W)
    per_env: int
    redraws: int = 0
    attempts: np.ndarray = field(init=False)  # (per_env,) next attempt of each trajectory slot
    kept: dict = field(init=False, default_factory=dict)  # trajectory slot -> trajectory dict
    history: list = field(init=False, default_factory=list)  # outcomes in (round, slot) order (first-11 rule)
    reported: bool = field(init=False, default=False)

    def __post_init__(self):
        self.attempts = np.zeros(self.per_env, dtype=np.int64)

    @property
    def pending(self) -> list[int]:
        return [j for j in range(self.per_env) if j not in self.kept]

    def failing(self) -> bool:
        first = self.history[:FIRST_ATTEMPTS_ALL_FAIL]
        return (len(first) == FIRST_ATTEMPTS_ALL_FAIL and not any(first)) or bool(
            (self.attempts >= MAX_SLOT_ATTEMPTS).any())


def _new_slot(spec, seed: int, e: int, version: int, per_env: int, marking: str, redraws: int = 0) -> _EnvSlot:
    env, first = make_env(seed, "train", e, version, spec.H, spec.W)
    grids, images = gate_variants(env.base[None], env.gates[None], "v2", marking)
    return _EnvSlot(e, version, env, first, grids[0], images[0], per_env, redraws=redraws)


def _v2_chunk(job, report=None) -> list[_EnvSlot]:
    """Trajectories of the environment slots in ``job`` (deterministic per slot, whatever the chunking)."""
    from transnet.domains.sim import BatchSim, rollout
    from transnet.expert_dynamic import DynamicExpert, DynamicExpertConfig

    spec, slots, per_env, seed, marking, exact_expert = job
    limit = spec.resolved_limit(spec.H, spec.W)
    swap_prob = min(1.0, TRAIN_SWAP_EVERY * spec.swap_prob)
    cfg = DynamicExpertConfig(exact_expert=exact_expert)
    envs = [_new_slot(spec, seed, e, 0, per_env, marking) for e in slots]
    while True:
        jobs = [(env, j, int(env.attempts[j])) for env in envs for j in env.pending]  # one round
        if not jobs:
            break
        for b in range(0, len(jobs), ROLLOUT_BATCH):
            batch = jobs[b:b + ROLLOUT_BATCH]
            drawn = [draw_episode(env.env, (env.first + j) % 2, (SPLITS["train"], env.e, env.version, j, k), seed,
                                  limit, swap_prob, TRAIN_SWAP_EVERY) for env, j, k in batch]
            gates = Gates(cells=np.stack([env.env.gates for env, _, _ in batch]),
                          grids=np.stack([env.grids for env, _, _ in batch]),
                          images=np.stack([env.images for env, _, _ in batch]),
                          attempts=np.stack([d[4] for d in drawn]))
            sim = BatchSim.create(
                grids=gates.grids[:, 0], starts=[d[0] for d in drawn], goals=[d[1] for d in drawn],
                b0=np.stack([d[2] for d in drawn]), p_move=spec.p_move, p_obs=spec.p_obs, limit=limit,
                seeds=np.array([d[3] for d in drawn], dtype=np.uint64), images=gates.images[:, 0], gates=gates,
            )
            out = rollout(DynamicExpert(cfg), sim, record=True)
            for n, ((env, j, _), d) in enumerate(zip(batch, drawn)):
                env.attempts[j] += 1
                env.history.append(bool(out.success[n]))
                if out.success[n]:
                    L = int(out.steps[n])
                    env.kept[j] = dict(
                        start=d[0], goal=d[1], b0=d[2], collisions=int(out.collisions[n]),
                        state=out.states[n, :L].copy(), action=out.actions[n, :L].copy(), obs=out.obs[n, :L].copy(),
                        gate=out.gate_open[n, :L].astype(np.int64),
                    )
        for i, env in enumerate(envs):
            if env.failing():
                if env.redraws + 1 > MAX_MAP_REDRAWS:
                    raise TransnetError(f"domain {spec.name!r}: the expert fails on every map drawn for environment "
                                        f"{env.e}")
                envs[i] = _new_slot(spec, seed, env.e, env.version + 1, per_env, marking, env.redraws + 1)
            elif not env.pending and not env.reported:
                env.reported = True
                if report is not None:
                    report(per_env)
    return envs


def _assemble(spec, slots: list[_EnvSlot], per_env: int, seed: int, marking: str, exact_expert: bool):
    H, W = spec.H, spec.W
    traj = [(i, slot.kept[j]) for i, slot in enumerate(slots) for j in range(per_env)]
    meta = dict(
        domain=spec.name, generator="dynmaze", H=H, W=W, p_move=float(spec.p_move), p_obs=float(spec.p_obs),
        limit=int(spec.resolved_limit(H, W)), seed=int(seed), split="train", envs=len(slots), per_env=int(per_env),
        expert="dynamic_qn_exact" if exact_expert else "dynamic_lci",
        map_redraws=int(sum(slot.redraws for slot in slots)), image_variant="v2", v2_marking=marking,
        swap_every=TRAIN_SWAP_EVERY, swap_prob=min(1.0, TRAIN_SWAP_EVERY * spec.swap_prob),
        image_index="2 * env + gate state (0 = A open, 1 = B open)",
    )
    renamed = [(i, {**t, "states": t["state"], "actions": t["action"]}) for i, t in traj]
    return TrajectoryDataset.from_trajectories(
        meta,
        maps=np.stack([slot.env.base for slot in slots]),
        images=np.concatenate([slot.images for slot in slots]),
        trajs=renamed,
        step_images=[2 * i + t["gate"] for i, t in traj],
    )
