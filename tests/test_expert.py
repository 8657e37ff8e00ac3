"""QMDP expert (SPEC §2): value iteration, models, belief, the Agent, and the authors' test set."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from transnet.data.build import build_scenarios
from transnet.domains.grid import GridConfig, random_grid
from transnet.domains.maze import prim_maze
from transnet.domains.pomdp import STAY, blocked_moves, neighbour_bits
from transnet.domains.registry import get_domain
from transnet.domains.sim import BatchSim, rollout
from transnet.expert import (
    ExpertConfig,
    QMDPExpert,
    antidiagonal_groups,
    backup,
    bayes_update,
    converged_vi,
    gauss_seidel_vi,
    grid_belief_update,
    grid_model,
    plan,
    slip_matrices,
)
from transnet.seeding import generator

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QN_TEST = SHARED / "qmdpnet_reference" / "grid10_det_test.hdf5"


def some_maps(n=4, H=7, W=6, seed=0):
    grids = np.stack([random_grid(generator(seed, i), GridConfig(H, W)) for i in range(n)])
    goals = np.array([int(np.flatnonzero(g.reshape(-1) == 0)[-1]) for g in grids])
    return grids, goals


def reference_gauss_seidel(model, H, W, sweeps, gamma, floor):
    """Plain row-major in-place loop, one cell at a time, same arithmetic order as ``expert.backup``."""
    N, S, K = model.succ.shape
    V = np.zeros((N, S))
    for n in range(N):
        for _ in range(sweeps):
            for s in range(S):  # row-major
                if not model.valid[n, s]:
                    continue
                best = -np.inf
                ev = [V[n, model.succ[n, s, k]] for k in range(K)]
                for a in range(model.prob.shape[1]):
                    if model.slip_p is not None:  # slip structure: (p - q) ev_a + q sum_k ev_k
                        p = float(model.slip_p[n])
                        q = (1.0 - p) / 4.0
                        total = ev[0]
                        for k in range(1, K):
                            total = total + ev[k]
                        acc = ev[a] * (p - q) + q * total
                    else:
                        acc = model.prob[n, a, 0] * ev[0]
                        for k in range(1, K):
                            acc = acc + model.prob[n, a, k] * ev[k]
                    best = max(best, model.reward[n, s, a] + gamma * acc)
                V[n, s] = max(best, 0.0) if floor else best
    return V


@pytest.mark.parametrize("p_move", [1.0, 0.8])
@pytest.mark.parametrize("floor", [True, False])
@pytest.mark.parametrize("generic", [False, True])
def test_antidiagonal_gauss_seidel_equals_the_reference_loop(p_move, floor, generic):
    grids, goals = some_maps()
    model = grid_model(grids, goals, np.array([p_move, 0.7, p_move, 0.9]))
    if generic:  # the generic successor sum (as the V2 expert uses) instead of the slip shortcut
        model = replace(model, slip_p=None)
    H, W = grids.shape[1:]
    groups = antidiagonal_groups(H, W, model.valid.any(axis=0))
    ref = reference_gauss_seidel(model, H, W, sweeps=6, gamma=0.99, floor=floor)
    np.testing.assert_array_equal(gauss_seidel_vi(model, groups, sweeps=6, gamma=0.99, floor=floor), ref)
    # pipelined sweeps (several anti-diagonals of successive sweeps at once) give the same bits
    np.testing.assert_array_equal(gauss_seidel_vi(model, groups, sweeps=6, gamma=0.99, floor=floor, reach=1), ref)
    # and with a larger declared reach (a coarser but still valid schedule)
    np.testing.assert_array_equal(gauss_seidel_vi(model, groups, sweeps=6, gamma=0.99, floor=floor, reach=3), ref)
    # the order matters: row-by-row groups (not a valid schedule) or Jacobi give other values
    rows = [np.arange(r * W, (r + 1) * W) for r in range(H)]
    assert not np.array_equal(gauss_seidel_vi(model, rows, 6, 0.99, floor), ref)
    # a wrong reach (0: no dependency between neighbouring diagonals assumed) breaks it too
    assert not np.array_equal(gauss_seidel_vi(model, groups, 6, 0.99, floor, reach=0), ref)


def test_slip_shortcut_agrees_with_the_generic_sum():
    grids, goals = some_maps(seed=3)
    model = grid_model(grids, goals, np.array([0.8, 1.0, 0.5, 0.8]))
    V = np.random.default_rng(0).random((4, grids[0].size))
    np.testing.assert_allclose(backup(model, V, None, 0.99), backup(replace(model, slip_p=None), V, None, 0.99),
                               rtol=1e-13, atol=1e-13)


def test_pipelined_sweeps_on_a_long_thin_map_and_one_group():
    grid = np.ones((3, 40), dtype=np.uint8)
    grid[1, 1:39] = 0
    model = grid_model(grid[None], np.array([45]), np.array([0.8]))
    groups = antidiagonal_groups(3, 40, model.valid[0])
    for sweeps in (1, 2, 7, 60):
        np.testing.assert_array_equal(gauss_seidel_vi(model, groups, sweeps, reach=1),
                                      gauss_seidel_vi(model, groups, sweeps))
    one = [np.array([41])]
    np.testing.assert_array_equal(gauss_seidel_vi(model, one, 5, reach=1), gauss_seidel_vi(model, one, 5))


def test_antidiagonals_cover_every_cell_once_in_order():
    groups = antidiagonal_groups(4, 5)
    cells = np.concatenate(groups)
    assert sorted(cells.tolist()) == list(range(20))
    sums = [np.unique(g // 5 + g % 5) for g in groups]
    assert [int(s[0]) for s in sums] == list(range(8)) and all(len(s) == 1 for s in sums)


def test_lci_reward_model():
    grid = np.ones((4, 5), dtype=np.uint8)
    grid[1:3, 1:4] = 0
    goal = 1 * 5 + 3
    m = grid_model(grid[None], np.array([goal]), np.array([0.8]))
    R = m.reward[0]
    s = 1 * 5 + 1  # top-left free cell: North and West are walls
    assert R[s].tolist() == [-1.0, -1.0, -2.0, -2.0, -1.0]
    assert R[goal, STAY] == 1.0 and R[goal, 0] == -2.0
    assert np.all(R[grid.reshape(-1) == 1] == 0.0)
    assert m.valid[0, goal]  # not absorbing


def test_qn_reward_model_and_absorbing_goal():
    grid = np.ones((3, 5), dtype=np.uint8)
    grid[1, 1:4] = 0
    goal = 1 * 5 + 3
    m = grid_model(grid[None], np.array([goal]), np.array([1.0]), exact_expert=True)
    R = m.reward[0]
    s = 1 * 5 + 2
    assert R[s].tolist() == pytest.approx([20.0, -10.0, -0.1, -10.0, -0.1])
    assert not m.valid[0, goal] and np.all(R[goal] == 0.0)
    V = converged_vi(m)
    assert V[0, s] == pytest.approx(20.0)
    assert V[0, s - 1] == pytest.approx(-0.1 + 0.99 * 20.0)


def test_converged_vi_is_a_fixed_point_of_the_plain_bellman_operator():
    grids, goals = some_maps(n=3, H=8, W=8, seed=5)
    for p in (1.0, 0.8):
        m = grid_model(grids, goals, np.full(3, p), exact_expert=True)
        V = converged_vi(m)
        TV = np.where(m.valid, backup(m, V, None, 0.99).max(axis=-1), 0.0)
        assert np.abs(TV - V).max() < 1e-7
        # the same fixed point as plain Jacobi iterations from 0 (slow, so only check closeness)
        W = np.zeros_like(V)
        for _ in range(3000):
            W = np.where(m.valid, backup(m, W, None, 0.99).max(axis=-1), 0.0)
        assert np.abs(W - V).max() < 1e-6


def test_expert_sweeps_follow_d_plus_one_max_dims():
    grids, goals = some_maps(n=2, H=9, W=9)
    default = plan(grids, goals, np.full(2, 0.8))
    assert np.array_equal(default, plan(grids, goals, np.full(2, 0.8), ExpertConfig(sweeps=27)))
    assert not np.array_equal(default, plan(grids, goals, np.full(2, 0.8), ExpertConfig(sweeps=5)))


def test_bayes_update_normalises_and_falls_back_to_the_prediction():
    pred = np.array([[0.5, 0.5, 0.0], [0.2, 0.8, 0.0]])
    lik = np.array([[1.0, 3.0, 1.0], [0.0, 0.0, 1.0]])
    out = bayes_update(pred, lik)
    np.testing.assert_allclose(out[0], [0.25, 0.75, 0.0])
    np.testing.assert_array_equal(out[1], pred[1])


def test_belief_update_is_exact_in_the_deterministic_case():
    grid = np.ones((3, 6), dtype=np.uint8)
    grid[1, 1:5] = 0
    b = np.zeros((1, 3, 6))
    b[0, 1, 1:5] = 0.25
    args = dict(blocked=blocked_moves(grid)[None], true_bits=neighbour_bits(grid)[None],
                slip=slip_matrices(np.array([1.0])), p_obs=np.array([1.0]), free=(grid == 0)[None], binomial=False)
    # moving East from a uniform belief, then seeing "wall East, S, N" (code 8+4+1): only the east end fits
    out = grid_belief_update(b, np.array([0]), np.array([[1, 1, 0, 1]], dtype=np.uint8), **args)
    assert out[0, 1, 4] == pytest.approx(1.0)
    # an observation no cell explains keeps the prediction (East move piles mass at the end)
    out = grid_belief_update(b, np.array([0]), np.array([[0, 0, 0, 0]], dtype=np.uint8), **args)
    np.testing.assert_allclose(out[0, 1, 1:5], [0.0, 0.25, 0.25, 0.5])


def scenario_sim(sc, rows=None):
    rows = np.arange(sc.num_scenarios) if rows is None else np.asarray(rows)
    return BatchSim.create(sc.maps[sc.scen_env[rows]], sc.scen_start[rows], sc.scen_goal[rows], sc.scen_b0[rows],
                           sc.meta["p_move"], sc.meta["p_obs"], sc.meta["limit"], sc.scen_seed[rows])


@pytest.mark.parametrize("exact", [False, True])
def test_expert_episode_does_not_depend_on_its_batch(exact):
    sc = build_scenarios(get_domain("grid10_s"), 6, 3, seed=4)
    cfg = ExpertConfig(exact_expert=exact)
    full = rollout(QMDPExpert(cfg), scenario_sim(sc), record=True)
    for i in (0, 7, 17):
        one = rollout(QMDPExpert(cfg), scenario_sim(sc, [i]), record=True)
        assert one.steps[0] == full.steps[i] and one.success[0] == full.success[i]
        np.testing.assert_array_equal(one.actions[0], full.actions[i])


def test_images_changed_replans_on_the_new_map():
    grid = prim_maze(generator(1), 9, 9)
    sim = BatchSim.create(grid[None], [10], [70], np.eye(81)[10].reshape(1, 9, 9), 0.8, 0.9, 72, [0])
    ex = QMDPExpert()
    ex.reset(sim)
    q0 = ex.q.copy()
    b0 = ex.belief.copy()
    opened = grid.copy()
    opened[1:8, 1:8] = 0  # an open room: a very different plan
    sim.grids[0] = opened
    ex.images_changed(sim, np.array([True]))
    assert not np.array_equal(q0, ex.q)
    np.testing.assert_array_equal(ex.belief, b0)
    ex.images_changed(sim, np.array([False]))  # nothing to do


def test_default_expert_stays_when_its_belief_holds_the_goal():
    # SPEC §2: the LCI expert's typical failure. With the goal in its belief, Stay at the goal (+1) wins.
    grid = np.ones((3, 7), dtype=np.uint8)
    grid[1, 1:6] = 0
    goal, start = 1 * 7 + 1, 1 * 7 + 5
    b0 = np.zeros((1, 3, 7))
    b0[0, 1, [1, 5]] = 0.5
    sim = BatchSim.create(grid[None], [start], [goal], b0, 1.0, 1.0, 20, [0])
    ex = QMDPExpert()
    ex.reset(sim)
    q = (ex.belief.reshape(1, -1)[:, None, :] * ex.q).sum(-1)
    assert q.argmax() == STAY  # the goal's +1 and the floor at 0 make Stay best from this belief


@pytest.mark.shared
def test_exact_expert_on_the_authors_test_set():
    if not QN_TEST.is_file():
        pytest.skip(f"authors' test set not found at {QN_TEST} (../shared is absent)")
    from transnet.data.qmdpnet_hdf5 import read_qmdpnet_dataset, read_qmdpnet_scenarios

    sc = read_qmdpnet_scenarios(QN_TEST)
    r = rollout(QMDPExpert(ExpertConfig(exact_expert=True)), scenario_sim(sc), record=True)
    assert r.success.mean() >= 0.99  # their code: 99.6 %
    assert r.collisions.sum() == 0
    assert abs(r.steps[r.success].mean() - 7.4) < 0.1
    # stronger: the authors' recorded expert trajectories are reproduced action for action
    ds = read_qmdpnet_dataset(QN_TEST)
    same = sum(
        int(r.steps[i]) == int(ds.traj_len[i])
        and np.array_equal(r.actions[i, : r.steps[i]], ds.step_action[ds.traj_offset[i] : ds.traj_offset[i] + ds.traj_len[i]])
        for i in range(sc.num_scenarios)
    )
    assert same >= 495  # 500 / 500 at the time of writing
