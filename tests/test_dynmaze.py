"""Dynamic maze V1/V2 (SPEC §1.5) and the V2 (cell, gate) expert (SPEC §2)."""

from __future__ import annotations

import numpy as np
import pytest

from transnet.data.format import read_dataset, read_scenarios, write_dataset, write_scenarios
from transnet.domains import dynmaze
from transnet.domains.pomdp import MOVES, STAY, neighbour_bits, slip_matrix
from transnet.domains.registry import get_domain
from transnet.domains.sampling import bfs_distance, components
from transnet.domains.sim import BatchSim, Gates, rollout
from transnet.errors import TransnetError
from transnet.expert_dynamic import DynamicExpert, DynamicExpertConfig, plan

V1, V2 = get_domain("dynmaze_v1"), get_domain("dynmaze_v2")


def sim_of(sc, rows=None, seeds=None):
    rows = np.arange(sc.num_scenarios) if rows is None else np.asarray(rows)
    gates = dynmaze.gates_for(sc, rows)
    env = sc.scen_env[rows]
    return BatchSim.create(
        grids=sc.maps[env], starts=sc.scen_start[rows], goals=sc.scen_goal[rows], b0=sc.scen_b0[rows],
        p_move=sc.meta["p_move"], p_obs=sc.meta["p_obs"], limit=sc.meta["limit"],
        seeds=sc.scen_seed[rows] if seeds is None else seeds, gates=gates,
    )


# ----------------------------------------------------------------------------------------------- construction


def test_gates_split_the_maze_tree_into_two_partitions():
    envs = dynmaze.make_envs(seed=3, envs=60, H=9, W=9)
    base = np.stack([e.base for e in envs])
    cells = np.stack([e.gates for e in envs])
    grids, _ = dynmaze.gate_variants(base, cells)
    for env, g2 in zip(envs, grids):
        a, b = env.gates
        assert a != b and env.base.flat[a] == 1 and env.base.flat[b] == 1  # maps hold both gates closed
        for g in (0, 1):
            free = g2[g].ravel() == 0
            assert free[env.gates[g]] and not free[env.gates[1 - g]]  # exactly one gate open
            assert free.sum() == 31 and components(g2[g])[1] == 1  # still a perfect maze: 16 + 15 cells
        labels, count = components(env.base)
        assert count == 2  # closing the open gate cuts the tree in two
        for side in (0, 1):
            lab = labels.ravel()[env.lattice_cells(side)]
            assert len(lab) >= 1 and len(set(lab)) == 1
        assert len(env.lattice_cells(0)) + len(env.lattice_cells(1)) == 16
        # each gate sits between a lattice cell of each partition
        for gate in env.gates:
            r, c = divmod(int(gate), 9)
            n1, n2 = ((r, c - 1), (r, c + 1)) if r % 2 == 1 else ((r - 1, c), (r + 1, c))
            assert {env.partition[n1], env.partition[n2]} == {0, 1}


def test_every_start_goal_path_passes_through_the_open_gate():
    sc = dynmaze.build_scenarios(V1, envs=20, per_env=5, seed=11)
    gates = dynmaze.gates_for(sc)
    for n in range(sc.num_scenarios):
        e, s, g = sc.scen_env[n], int(sc.scen_start[n]), int(sc.scen_goal[n])
        assert bfs_distance(sc.maps[e], s).ravel()[g] == -1  # open gate closed: no path
        for state in (0, 1):
            assert bfs_distance(gates.grids[n, state], s).ravel()[g] > 0
        assert sc.scen_b0[n].ravel()[s] > 0 and np.isclose(sc.scen_b0[n].sum(), 1.0)
        assert np.all(gates.grids[n, 0].ravel()[sc.scen_b0[n].ravel() > 0] == 0)  # b0 on free cells (A open)
    # the partition of the start alternates across the scenarios of one environment
    env = dynmaze.make_envs(11, 20, 9, 9)
    side = np.array([env[e].partition.flat[s] for e, s in zip(sc.scen_env, sc.scen_start)]).reshape(20, 5)
    assert np.all(side[:, 1:] != side[:, :-1]) and len(set(side[:, 0])) == 2


def test_images_per_variant_and_marking():
    sc = dynmaze.build_scenarios(V2, envs=4, per_env=2, seed=5)
    a, b = sc.gates[sc.scen_env].T
    rows = np.arange(sc.num_scenarios)
    v2 = dynmaze.gates_for(sc)
    for g, (opened, closed) in enumerate(((a, b), (b, a))):
        img = v2.images[:, g].reshape(len(rows), -1)
        assert np.all(img[rows, opened] == 2) and np.all(img[rows, closed] == 1)
        assert np.array_equal(np.where(img == 2, 0, img), v2.grids[:, g].reshape(len(rows), -1))
    lci = dynmaze.gates_for(type(sc)(**{**sc.__dict__, "meta": {**sc.meta, "v2_marking": "closed"}}))
    for g, (opened, closed) in enumerate(((a, b), (b, a))):
        img = lci.images[:, g].reshape(len(rows), -1)
        assert np.all(img[rows, closed] == 2) and np.all(img[rows, opened] == 0)
    v1 = dynmaze.build_scenarios(V1, envs=4, per_env=2, seed=5)
    g1 = dynmaze.gates_for(v1)
    assert np.array_equal(g1.images, g1.grids) and g1.images.max() == 1
    # same seed: V1 and V2 share mazes, tasks and swap schedules
    for key in ("maps", "gates", "scen_start", "scen_goal", "scen_b0", "scen_seed", "scen_swaps"):
        assert np.array_equal(getattr(v1, key), getattr(sc, key))
    with pytest.raises(TransnetError, match="v2_marking"):
        dynmaze.gate_variants(sc.maps, sc.gates, "v2", "sideways")


def test_scenarios_round_trip_and_swap_schedule(tmp_path):
    sc = dynmaze.build_scenarios(V2, envs=30, per_env=5, seed=2, v2_marking="closed")
    assert sc.scen_swaps.shape == (150, 73) and not sc.scen_swaps[:, 0].any()
    assert 0.10 < sc.scen_swaps[:, 1:].mean() < 0.15  # 0.125 per step, 10,800 draws
    assert sc.meta["image_variant"] == "v2" and sc.meta["v2_marking"] == "closed" and sc.meta["swap_prob"] == 0.125
    write_scenarios(tmp_path / "s.npz", sc)
    back = read_scenarios(tmp_path / "s.npz")
    assert np.array_equal(back.gates, sc.gates) and np.array_equal(back.scen_swaps, sc.scen_swaps)
    assert np.array_equal(dynmaze.gates_for(back).images, dynmaze.gates_for(sc).images)
    again = dynmaze.build_scenarios(V2, envs=30, per_env=5, seed=2, v2_marking="closed")
    write_scenarios(tmp_path / "t.npz", again)
    assert (tmp_path / "s.npz").read_bytes() == (tmp_path / "t.npz").read_bytes()
    with pytest.raises(TransnetError, match="--map"):
        dynmaze.build_scenarios(V2, 1, 1, 0, map_grid=np.zeros((9, 9)))


# ----------------------------------------------------------------------------------------------- simulation


class RandomWalk:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self, sim):
        pass

    def act(self, prev_action, prev_obs, active):
        return self.rng.integers(0, 5, size=len(active))

    def images_changed(self, sim, changed):
        pass


def test_one_gate_open_at_every_step_and_no_swap_on_the_open_gate():
    sc = dynmaze.build_scenarios(V2, envs=40, per_env=5, seed=8)
    sim = sim_of(sc)
    sim.starts[:] = sim.gates.cells[:, 0]  # start on gate A (open) so that skipped swaps really occur
    sim.state = sim.starts.copy()
    sim.gates.attempts[:, 1:] = True  # attempt a swap at every step
    agent, n = RandomWalk(0), np.arange(sim.num)
    active = np.ones(sim.num, dtype=bool)
    skipped = swapped = 0
    action = np.full(sim.num, STAY)
    for t in range(sim.limit):
        before = sim.gate_open.copy()
        open_cell = sim.gates.cells[n, before]
        obs, _, changed = sim.step(action, active)
        on_gate = sim.state == open_cell
        assert np.array_equal(changed, ~on_gate if t > 0 else np.zeros(sim.num, bool))
        assert np.array_equal(sim.gate_open, before ^ changed)
        skipped += int((on_gate & (t > 0)).sum())
        swapped += int(changed.sum())
        gate_cells_free = sim.grids.reshape(sim.num, -1)[n[:, None], sim.gates.cells] == 0
        assert np.all(gate_cells_free.sum(axis=1) == 1)
        assert np.array_equal(gate_cells_free[:, 1], sim.gate_open == 1)
        assert np.array_equal(sim.images, sim.gates.images[n, sim.gate_open])
        assert np.all(sim.grids.reshape(sim.num, -1)[n, sim.state] == 0)  # the agent never stands in a wall
        action = agent.act(action, obs, active)
    assert skipped > 50 and swapped > 1000


# --------------------------------------------------------------------------------------------------- datasets


def test_v2_dataset_images_change_only_at_block_boundaries(tmp_path):
    ds = dynmaze.build_dataset(V2, envs=6, per_env=5, seed=4, progress=False)
    assert ds.num_trajectories == 30 and ds.traj_success.all() and len(ds.images) == 2 * len(ds.maps)
    write_dataset(tmp_path / "d.npz", ds)
    ds = read_dataset(tmp_path / "d.npz")
    changes = 0
    for n in range(ds.num_trajectories):
        o, L = ds.traj_offset[n], ds.traj_len[n]
        img = ds.step_image[o:o + L]
        assert np.all(img // 2 == ds.traj_env[n]) and img[0] == 2 * ds.traj_env[n]  # starts with A open
        t = np.flatnonzero(np.diff(img)) + 1
        assert np.all(t % 4 == 0)
        changes += len(t)
        assert ds.step_state[o] == ds.traj_start[n] and ds.step_action[o] == STAY
        # the state in which a_t was taken is free in the map valid with o_{t-1}
        seen = np.concatenate([[img[0]], img[:-1]])
        assert np.all(ds.images[seen].reshape(L, -1)[np.arange(L), ds.step_state[o:o + L]] != 1)
    assert changes >= 10
    assert ds.meta["swap_prob"] == 0.5 and ds.meta["v2_marking"] == "open"
    # every image marks exactly its open gate with 2
    assert np.all((ds.images == 2).reshape(len(ds.images), -1).sum(axis=1) == 1)


def test_v2_dataset_alternates_partitions_and_differs_from_eval_sets():
    ds = dynmaze.build_dataset(V2, envs=4, per_env=4, seed=3, progress=False)
    for e in range(4):
        env, first = dynmaze.make_env(3, "train", e, 0, 9, 9)
        assert np.array_equal(ds.maps[e], env.base)
        sides = env.partition.ravel()[ds.traj_start[ds.traj_env == e]]
        goals = env.partition.ravel()[ds.traj_goal[ds.traj_env == e]]
        assert np.array_equal(sides, (first + np.arange(4)) % 2) and np.all(goals == 1 - sides)
    sc = dynmaze.build_scenarios(V2, envs=4, per_env=4, seed=3)
    assert not np.array_equal(sc.maps, ds.maps)  # the split is part of every random key


def test_v2_dataset_redraws_a_map_whose_first_attempts_all_fail(monkeypatch):
    import transnet.expert_dynamic as ed

    doomed = dynmaze.make_env(5, "train", 1, 0, 9, 9)[0].gates

    class Sabotaged(ed.DynamicExpert):
        """Stays forever in the episodes of environment slot 1, map version 0."""

        def act(self, prev_action, prev_obs, active):
            a = super().act(prev_action, prev_obs, active)
            return np.where((self.sim.gates.cells == doomed).all(axis=1), STAY, a)

    monkeypatch.setattr(ed, "DynamicExpert", Sabotaged)
    ds = dynmaze.build_dataset(V2, envs=3, per_env=3, seed=5, progress=False)
    assert ds.meta["map_redraws"] == 1 and ds.num_trajectories == 9
    assert np.array_equal(ds.maps[1], dynmaze.make_env(5, "train", 1, 1, 9, 9)[0].base)
    assert np.array_equal(ds.maps[0], dynmaze.make_env(5, "train", 0, 0, 9, 9)[0].base)


def test_v2_dataset_is_deterministic_across_workers(tmp_path):
    one = dynmaze.build_dataset(V2, envs=4, per_env=2, seed=9, progress=False)
    two = dynmaze.build_dataset(V2, envs=4, per_env=2, seed=9, progress=False, workers=2)
    write_dataset(tmp_path / "a.npz", one)
    write_dataset(tmp_path / "b.npz", two)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_v1_dataset_is_the_static_maze_dataset():
    build = pytest.importorskip("transnet.data.build")
    v1 = dynmaze.build_dataset(V1, envs=3, per_env=2, seed=6, progress=False)
    maze = build.build_dataset(get_domain("maze9_s"), 3, 2, 6, progress=False)
    assert v1.meta["domain"] == "dynmaze_v1"
    for key, value in maze.arrays().items():
        assert np.array_equal(getattr(v1, key), value), key


# ----------------------------------------------------------------------------------------------- the expert


def reference_q(grids, goal, p_move, cfg):
    """The literal SPEC §2 loop: row-major in-place VI over (r, c, g), one state at a time, then Q without gamma."""
    _, H, W = grids.shape
    P = slip_matrix(p_move)
    V = np.zeros((2, H * W))

    def target(g, s, d):
        r, c = divmod(s, W)
        r2, c2 = r + MOVES[d, 0], c + MOVES[d, 1]
        return s if grids[g, r2, c2] else r2 * W + c2

    def backup(g, s, a, gamma):
        reward = 1.0 if (s == goal and a == STAY) else -1.0 - (a != STAY and target(g, s, a) == s)
        return reward + gamma * sum(
            P[a, d] * (cfg.gate_stay * V[g, target(g, s, d)] + (1 - cfg.gate_stay) * V[1 - g, target(g, s, d)])
            for d in range(5)
        )

    for _ in range(cfg.num_sweeps(H, W)):
        for r in range(1, H - 1):
            for c in range(1, W - 1):
                for g in (0, 1):
                    if grids[g, r, c] == 0:
                        V[g, r * W + c] = max(0.0, max(backup(g, r * W + c, a, cfg.gamma) for a in range(5)))
    return np.array([[[backup(g, s, a, 1.0) if grids[g].flat[s] == 0 else 0.0 for g in (0, 1) for s in range(H * W)]]
                     for a in range(5)]).reshape(5, 2 * H * W)


def test_value_iteration_is_row_major_gauss_seidel_over_cell_and_gate():
    sc = dynmaze.build_scenarios(V2, envs=2, per_env=1, seed=1)
    gates = dynmaze.gates_for(sc)
    cfg = DynamicExpertConfig()
    q = plan(gates.grids, sc.scen_goal, np.full(2, 0.8), cfg)  # (N, A, 2 H W)
    for n in range(2):
        ref = reference_q(gates.grids[n], int(sc.scen_goal[n]), 0.8, cfg)
        np.testing.assert_allclose(q[n], ref, rtol=0, atol=1e-9)
        assert q[n, STAY, sc.scen_goal[n]] > 1.0  # the goal's value has propagated (not LCI's V = 0 loop)
    assert cfg.num_sweeps(9, 9) == 36


def corridor_case(near_open: bool):
    """Two rooms split by a wall column; the near gate (1, 4) is next to the agent and the goal, the far one
    (7, 4) is 14 steps round. ``near_open`` False: the near gate is gate B (closed at the start)."""
    grid = np.ones((9, 9), np.uint8)
    grid[1:8, 1:4] = 0
    grid[1:8, 5:8] = 0
    near, far = 1 * 9 + 4, 7 * 9 + 4
    cells = np.array([[near, far] if near_open else [far, near]])
    grids, images = dynmaze.gate_variants(grid[None], cells, "v2")
    start, goal = 1 * 9 + 3, 1 * 9 + 5
    b0 = np.zeros((1, 9, 9))
    b0.flat[start] = 1.0
    gates = Gates(cells=cells, grids=grids, images=images, attempts=np.zeros((1, 73), bool))
    return BatchSim.create(grids=grid[None], starts=[start], goals=[goal], b0=b0, p_move=0.8, p_obs=0.9, limit=72,
                           seeds=[0], gates=gates)


def first_action(sim) -> int:
    """The V2 expert's a_1 after the dummy Stay, fed the start's true bits (no noise)."""
    expert = DynamicExpert()
    expert.reset(sim)
    obs = neighbour_bits(sim.grids[0]).reshape(-1, 4)[sim.starts]
    return int(expert.act(np.array([STAY]), obs, np.array([True]))[0])


def test_v2_expert_waits_for_a_nearby_closed_gate():
    assert first_action(corridor_case(near_open=False)) == STAY  # wait for the swap (8 steps on average)
    assert first_action(corridor_case(near_open=True)) == 0  # the near gate open: go East through it


def test_v2_expert_belief_follows_the_gate_bit():
    sc = dynmaze.build_scenarios(V2, envs=10, per_env=2, seed=12)
    sim = sim_of(sc)
    sim.gates.attempts[:, 1:] = True
    seen = []

    class Spy(DynamicExpert):
        def act(self, prev_action, prev_obs, active):
            a = super().act(prev_action, prev_obs, active)
            b = self.belief[active]  # (n, 2, H, W)
            assert np.allclose(b.sum(axis=(1, 2, 3)), 1.0)
            on_open = b[np.arange(len(b)), self.sim.gate_open[active]].sum(axis=(1, 2))
            assert np.allclose(on_open, 1.0)  # the exact gate bit leaves no doubt about g
            assert np.all(b[~self.free[active]] == 0)  # no mass in walls, closed gates included
            seen.append(self.sim.gate_open[active].copy())
            return a

    rollout(Spy(), sim)
    assert 0.2 < np.concatenate(seen).mean() < 0.8  # both gate states were visited


def test_v2_expert_reaches_most_goals():
    sc = dynmaze.build_scenarios(V2, envs=20, per_env=2, seed=21)
    out = rollout(DynamicExpert(), sim_of(sc))
    assert out.success.mean() >= 0.75  # SPEC Q16 calibration: about 94 % on 500 scenarios


def test_v2_expert_needs_gates():
    sim = BatchSim.create(grids=np.zeros((1, 3, 3), np.uint8), starts=[4], goals=[4], b0=np.full((1, 3, 3), 1 / 9),
                          p_move=1.0, p_obs=1.0, limit=4, seeds=[0])
    with pytest.raises(TransnetError, match="gates"):
        DynamicExpert().reset(sim)


def test_exact_variant_of_the_v2_expert_builds_data():
    ds = dynmaze.build_dataset(V2, envs=2, per_env=2, seed=1, progress=False, exact_expert=True)
    assert ds.meta["expert"] == "dynamic_qn_exact" and ds.num_trajectories == 4
    sim = corridor_case(near_open=False)
    expert = DynamicExpert(DynamicExpertConfig(exact_expert=True))
    expert.reset(sim)
    assert np.all(np.isfinite(expert.q)) and expert.q.max() > 10  # converged values reach QN's +20 goal reward
