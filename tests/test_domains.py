"""Ground-truth POMDP, map generators and start/goal/b0 sampling (SPEC §1.1-§1.4, §1.6)."""

from __future__ import annotations

import numpy as np
import pytest

from transnet.domains.grid import GridConfig, candidate_walls, random_grid, raw_grid, repair_connectivity
from transnet.domains.image import MapSampler, as_grid
from transnet.domains.maze import prim_maze
from transnet.domains.pomdp import (
    MOVES,
    STAY,
    blocked_moves,
    neighbour_bits,
    obs_likelihood,
    predict,
    slip_matrix,
)
from transnet.domains.sampling import (
    b0_sizes,
    bfs_distance,
    components,
    is_connected,
    lattice_cells,
    reachable_from,
    sample_b0,
    sample_grid_task,
    sample_maze_task,
)
from transnet.domains.sim import BatchSim, rollout
from transnet.errors import TransnetError
from transnet.seeding import generator


def dense_T(grid: np.ndarray, p_move: float) -> np.ndarray:
    """T[s, a, s'] from ``predict`` applied to one-hot beliefs (free cells only)."""
    H, W = grid.shape
    S = H * W
    free = np.flatnonzero(grid.reshape(-1) == 0)
    onehots = np.zeros((len(free), H, W))
    onehots.reshape(len(free), S)[np.arange(len(free)), free] = 1.0
    blocked = np.broadcast_to(blocked_moves(grid), (len(free), H, W, 5))
    T = np.zeros((S, 5, S))
    for a in range(5):
        probs = np.broadcast_to(slip_matrix(p_move)[a], (len(free), 5))
        T[free, a] = predict(onehots, blocked, probs).reshape(len(free), S)
    return T


@pytest.mark.parametrize("p_move", [1.0, 0.8, 0.3])
def test_T_rows_sum_to_one_over_free_cells(p_move):
    for seed in range(3):
        grid = random_grid(generator(seed), GridConfig(6, 7))
        T = dense_T(grid, p_move)
        free = grid.reshape(-1) == 0
        rows = T[free]  # (F, 5, S)
        np.testing.assert_allclose(rows.sum(axis=-1), 1.0, atol=1e-12)
        assert np.all(rows[..., ~free] == 0.0), "mass must never enter an obstacle"
        assert rows.min() >= 0.0


def test_T_entries_follow_the_slip_model():
    grid = np.ones((5, 5), dtype=np.uint8)
    grid[1:4, 1:4] = 0
    grid[2, 3] = 1  # wall east of the centre
    T = dense_T(grid, 0.8)
    c = 2 * 5 + 2
    q = 0.2 / 4
    # East is blocked: the intended 0.8 stays in place, plus the Stay slip q
    assert T[c, 0, c] == pytest.approx(0.8 + q)
    assert T[c, 0, c + 5] == pytest.approx(q) and T[c, 0, c - 1] == pytest.approx(q)
    # South is free
    assert T[c, 1, c + 5] == pytest.approx(0.8)
    assert T[c, 1, c] == pytest.approx(q + q)  # Stay slip + blocked East slip
    assert T[c, STAY, c] == pytest.approx(0.8 + q)


def test_exact_Z_sums_to_one_over_the_16_observations_binomial_does_not():
    grid = random_grid(generator(4), GridConfig(7, 7))
    true_bits = neighbour_bits(grid)[None]  # (1, H, W, 4)
    all_obs = ((np.arange(16)[:, None] >> np.array([3, 2, 1, 0])) & 1).astype(np.uint8)
    for p in (1.0, 0.9, 0.6):
        z = np.stack([obs_likelihood(true_bits, o[None], p)[0] for o in all_obs])
        np.testing.assert_allclose(z.sum(axis=0), 1.0, atol=1e-12)
    zb = np.stack([obs_likelihood(true_bits, o[None], 0.9, binomial=True)[0] for o in all_obs])
    assert not np.allclose(zb.sum(axis=0), 1.0)  # the LCI quirk is not a distribution


def test_move_into_wall_stays_and_counts_a_collision():
    grid = np.ones((4, 5), dtype=np.uint8)
    grid[1:3, 1:4] = 0
    grid[1, 2] = 1  # wall east of (1, 1)
    start = 1 * 5 + 1
    sim = BatchSim.create(grid[None].repeat(3, 0), [start] * 3, [2 * 5 + 3] * 3, np.zeros((3, 4, 5)), 1.0, 1.0,
                          10, seeds=[0, 1, 2])
    obs, hit, _ = sim.step(np.array([0, 3, 1]), np.ones(3, bool))  # East (wall), North (border), South (free)
    assert sim.state.tolist() == [start, start, start + 5]
    assert hit.tolist() == [True, True, False]
    assert obs[0].tolist() == [1, 0, 1, 1] and obs[2].tolist() == [0, 1, 1, 0]
    # a slip from Stay into a wall is a collision too
    sim = BatchSim.create(grid[None].repeat(400, 0), [start] * 400, [start + 6] * 400, np.zeros((400, 4, 5)),
                          0.0, 1.0, 10, seeds=np.arange(400))
    _, hit, _ = sim.step(np.full(400, STAY), np.ones(400, bool))
    # from (1, 1) East, West and North are blocked: 3 of the 4 slip directions
    assert 0.65 < hit.mean() < 0.85


def test_batchsim_slip_distribution_matches_p_move():
    n, p = 20000, 0.8
    grid = np.ones((5, 5), dtype=np.uint8)
    grid[1:4, 1:4] = 0
    c = 2 * 5 + 2
    sim = BatchSim.create(grid[None].repeat(n, 0), [c] * n, [6] * n, np.zeros((n, 5, 5)), p, 1.0, 5,
                          seeds=np.arange(n))
    for action in (0, 1, STAY):
        d = sim.executed_direction(np.full(n, action))
        freq = np.bincount(d, minlength=5) / n
        expected = slip_matrix(p)[action]
        sigma = np.sqrt(expected * (1 - expected) / n)
        assert np.all(np.abs(freq - expected) < 5 * sigma + 1e-12), (action, freq)
    # and the states after one step agree with the directions
    d = sim.executed_direction(np.zeros(n, dtype=np.int64))
    sim.step(np.zeros(n, dtype=np.int64), np.ones(n, bool))
    np.testing.assert_array_equal(sim.state, c + MOVES[d, 0] * 5 + MOVES[d, 1])


def test_observation_noise_flips_bits_with_1_minus_p_obs():
    n = 20000
    grid = np.ones((3, 3), dtype=np.uint8)
    grid[1, 1] = 0
    sim = BatchSim.create(grid[None].repeat(n, 0), [4] * n, [4] * n, np.zeros((n, 3, 3)), 1.0, 0.9, 3,
                          seeds=np.arange(n))
    obs, _, _ = sim.step(np.full(n, STAY), np.ones(n, bool))
    flips = 1.0 - obs.mean(axis=0)
    assert np.all(np.abs(flips - 0.1) < 5 * np.sqrt(0.09 / n))


# ------------------------------------------------------------------------------------------------ generators


def maze_edges(grid: np.ndarray) -> int:
    free = grid == 0
    return int((free[:, 1:] & free[:, :-1]).sum() + (free[1:, :] & free[:-1, :]).sum())


@pytest.mark.parametrize("shape", [(9, 9), (7, 11), (13, 13)])
def test_prim_mazes_are_perfect(shape):
    H, W = shape
    lattice = ((H - 1) // 2) * ((W - 1) // 2)
    for seed in range(30):
        grid = prim_maze(generator(seed), H, W)
        free = int((grid == 0).sum())
        assert free == 2 * lattice - 1  # lattice cells + (lattice - 1) opened walls
        assert maze_edges(grid) == free - 1  # a tree: no cycles
        assert is_connected(grid)
        assert np.all(grid.reshape(-1)[lattice_cells(H, W)] == 0)
        assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
    assert (grid == 0).sum() == 2 * lattice - 1
    if shape == (9, 9):
        assert free == 31


def test_prim_mazes_depend_on_the_seed_only():
    a = prim_maze(generator(5), 9, 9)
    assert np.array_equal(a, prim_maze(generator(5), 9, 9))
    assert not all(np.array_equal(a, prim_maze(generator(s), 9, 9)) for s in range(6, 12))


def test_generated_grids_are_connected_with_a_border():
    cfg = GridConfig()
    for seed in range(200):
        grid = random_grid(generator(seed), cfg)
        assert grid.shape == (10, 10) and grid.dtype == np.uint8
        assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
        assert is_connected(grid)


def test_repair_joins_components_and_regenerate_decision_matters():
    raw_disconnected, repaired_left_disconnected = 0, 0
    for seed in range(300):
        rng = generator(seed)
        raw = raw_grid(rng, 10, 10, 0.25)
        fixed = repair_connectivity(rng, raw)
        assert np.all(fixed <= raw), "the repair only frees cells"
        assert components(fixed)[1] <= components(raw)[1]
        raw_disconnected += components(raw)[1] > 1
        repaired_left_disconnected += components(fixed)[1] > 1
    assert raw_disconnected > 100  # repairs actually happen
    assert 0 < repaired_left_disconnected < 30  # SPEC: about 2.7 % stay disconnected -> regenerate
    # keep=LCI mode can return a disconnected map
    kept = [random_grid(generator(s), GridConfig(regenerate=False)) for s in range(300)]
    assert any(components(g)[1] > 1 for g in kept)


def test_candidate_walls_are_single_walls_between_two_components():
    grid = np.array(
        [[1, 1, 1, 1, 1, 1],
         [1, 0, 1, 0, 1, 1],
         [1, 1, 1, 1, 1, 1],
         [1, 0, 1, 1, 1, 1],
         [1, 1, 1, 1, 1, 1]], dtype=np.uint8)
    labels, n = components(grid)
    assert n == 3
    a, b, c = (labels == k for k in (1, 2, 3))
    assert np.flatnonzero(candidate_walls(a, b, grid != 0)).tolist() == [1 * 6 + 2]
    assert np.flatnonzero(candidate_walls(a, c, grid != 0)).tolist() == [2 * 6 + 1]
    assert not candidate_walls(b, c, grid != 0).any()  # diagonal: no single wall between them
    fixed = repair_connectivity(generator(0), grid)
    assert is_connected(fixed) and (fixed == 0).sum() == 5


# ------------------------------------------------------------------------------------------------ sampling


def test_b0_rule():
    grid = random_grid(generator(1), GridConfig())
    free = np.flatnonzero(grid.reshape(-1) == 0)
    allowed = set(b0_sizes(len(free) - 1).tolist())
    assert b0_sizes(13).tolist() == [13, 6, 3, 1]
    sizes = set()
    for seed in range(300):
        start = int(free[seed % len(free)])
        b0 = sample_b0(generator(seed), grid, start)
        support = np.flatnonzero(b0.reshape(-1))
        m = len(support) - 1
        assert start in support and m in allowed
        np.testing.assert_allclose(b0.reshape(-1)[support], 1.0 / (m + 1))
        assert np.all(grid.reshape(-1)[support] == 0)
        assert b0.sum() == pytest.approx(1.0)
        sizes.add(m)
    assert sizes == allowed  # every size of the rule is drawn


def test_grid_tasks_are_reachable_and_distinct():
    grid = random_grid(generator(2), GridConfig())
    starts = set()
    for seed in range(200):
        t = sample_grid_task(generator(seed), grid)
        assert t.start != t.goal
        assert reachable_from(grid, t.start).reshape(-1)[t.goal]
        starts.add(t.start)
    assert len(starts) > 0.6 * (grid == 0).sum()


def test_maze_tasks_use_two_distinct_lattice_centres():
    grid = prim_maze(generator(3), 9, 9)
    cells = set(lattice_cells(9, 9).tolist())
    pairs = set()
    for seed in range(300):
        t = sample_maze_task(generator(seed), grid)
        assert t.start in cells and t.goal in cells and t.start != t.goal
        pairs.add((t.start, t.goal))
    assert len(pairs) > 150  # 16 * 15 = 240 ordered pairs


def test_map_tasks_keep_distance_and_reachability_on_maps_with_pockets():
    grid = np.ones((12, 20), dtype=np.uint8)
    grid[1:11, 1:15] = 0
    grid[1:11, 15] = 1  # a wall cuts off a pocket on the right
    grid[2:5, 16:19] = 0
    sampler = MapSampler(as_grid(grid))
    W = 20
    for seed in range(200):
        t = sampler(generator(seed))
        assert abs(t.start // W - t.goal // W) + abs(t.start % W - t.goal % W) >= 5
        assert reachable_from(grid, t.start).reshape(-1)[t.goal]
    tiny = np.ones((5, 5), dtype=np.uint8)
    tiny[1:4, 1:4] = 0
    with pytest.raises(TransnetError, match="Manhattan"):
        MapSampler(tiny)(generator(0))


def test_as_grid_validates_and_closes_the_border():
    g = as_grid(np.zeros((4, 6)))
    assert g.dtype == np.uint8 and g[0].all() and g[:, -1].all() and (g == 0).sum() == 8
    with pytest.raises(TransnetError, match="at least 3x3"):
        as_grid(np.zeros((2, 9)))
    with pytest.raises(TransnetError, match="2-D"):
        as_grid(np.zeros((3, 3, 3)))


def test_bfs_distance_matches_the_maze_tree():
    grid = prim_maze(generator(8), 9, 9)
    src = 10
    d = bfs_distance(grid, src)
    free = grid == 0
    assert np.all((d >= 0) == free) and d.reshape(-1)[src] == 0
    # every reached cell except the source has a neighbour one step closer
    H, W = grid.shape
    for s in np.flatnonzero(free.reshape(-1)):
        if s == src:
            continue
        r, c = divmod(s, W)
        nbr = [d[r + dr, c + dc] for dr, dc in MOVES[:4] if 0 <= r + dr < H and 0 <= c + dc < W]
        assert d[r, c] - 1 in nbr


def test_rollout_reaches_goal_with_a_scripted_agent():
    class East:
        def reset(self, sim):
            pass

        def act(self, a, o, active):
            return np.zeros(len(active), dtype=np.int64)

        def images_changed(self, sim, changed):
            pass

    grid = np.ones((3, 6), dtype=np.uint8)
    grid[1, 1:5] = 0
    sim = BatchSim.create(grid[None], [7], [10], np.zeros((1, 3, 6)), 1.0, 1.0, 20, seeds=[0])
    r = rollout(East(), sim)
    assert r.success[0] and r.steps[0] == 4 and r.collisions[0] == 0  # Stay + 3 moves
