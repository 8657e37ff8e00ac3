"""Evaluation: metrics and intervals, the batched closed loop, the evaluate CLI, conformance with QMDP-Net's authors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from transnet import cli
from transnet.data.format import ScenarioSet, read_scenarios, write_scenarios
from transnet.domains.pomdp import STAY
from transnet.errors import TransnetError
from transnet.evaluation import metrics
from transnet.evaluation.evaluate import build_sim, episode_seeds, evaluate, k_iterations

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QN_REF = SHARED / "qmdpnet_reference"


# ---------------------------------------------------------------- helpers


def corridor(w=7):
    """3 x w: one free row (row 1, columns 1..w-2) between walls."""
    g = np.ones((3, w), np.uint8)
    g[1, 1:-1] = 0
    return g


def scenario_set(maps, env, starts, goals, limit, p_move=1.0, p_obs=1.0, seeds=None, domain="grid10_d", b0=None):
    n = len(starts)
    H, W = maps.shape[1:]
    if b0 is None:
        b0 = np.zeros((n, H, W), np.float32)
        b0.reshape(n, -1)[np.arange(n), starts] = 1.0
    return ScenarioSet(
        meta={"domain": domain, "H": H, "W": W, "p_move": p_move, "p_obs": p_obs, "limit": limit},
        maps=np.asarray(maps, np.uint8), scen_env=np.asarray(env, np.int32), scen_start=np.asarray(starts, np.int32),
        scen_goal=np.asarray(goals, np.int32), scen_b0=b0.astype(np.float32),
        scen_seed=np.asarray(np.arange(n) + 100 if seeds is None else seeds, np.uint64),
    )


class Scripted:
    """Plays ``plan[t - 1]`` at step t (then the last entry for ever), the same for every episode."""

    def __init__(self, plan):
        self.plan = list(plan)

    def reset(self, sim):
        self.t = 0

    def act(self, prev_action, prev_obs, active):
        self.t += 1
        return np.full(len(prev_action), self.plan[min(self.t, len(self.plan)) - 1])

    def images_changed(self, sim, changed):
        pass


# ---------------------------------------------------------------- metrics


def test_wilson_known_values_and_edges():
    lo, hi = metrics.wilson(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-5) and hi == pytest.approx(0.76341, abs=1e-5)
    lo, hi = metrics.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = metrics.wilson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.27753, abs=1e-5)
    # the 500-episode granularity of the paper: 497/500 = 99.4 %
    lo, hi = metrics.wilson(497, 500)
    assert lo < 0.994 < hi and hi < 1.0


def test_mean_ci_t_and_bootstrap():
    x = np.array([1.0, 2, 3, 4, 5])
    t = metrics.mean_ci(x, "t")
    assert t.value == 3.0 and t.low == pytest.approx(1.03676, abs=1e-4) and t.high == pytest.approx(4.96324, abs=1e-4)
    rng = np.random.default_rng(1)
    y = rng.exponential(size=400)
    b1, b2 = metrics.mean_ci(y, "bootstrap", seed=3), metrics.mean_ci(y, "bootstrap", seed=3)
    assert b1 == b2  # seeded
    assert metrics.mean_ci(y, "bootstrap", seed=4) != b1
    assert b1.low < y.mean() < b1.high
    # the bootstrap interval of a mean is close to the t interval for a large sample
    ty = metrics.mean_ci(y, "t")
    assert abs((b1.high - b1.low) - (ty.high - ty.low)) < 0.2 * (ty.high - ty.low)
    const = metrics.mean_ci(np.zeros(50), "bootstrap")
    assert (const.value, const.low, const.high) == (0.0, 0.0, 0.0)
    assert np.isnan(metrics.mean_ci(np.zeros(0)).value)
    one = metrics.mean_ci(np.array([7.0]))
    assert one.value == 7.0 and np.isnan(one.low)
    with pytest.raises(TransnetError, match="CI method"):
        metrics.mean_ci(x, "jackknife")


def test_summarise_definitions():
    success = np.array([True, True, False, True])
    steps = np.array([5, 3, 10, 4])
    collisions = np.array([0, 1, 8, 0])
    s = metrics.summarise(success, steps, collisions)
    assert s.n == 4 and s.n_success == 3
    assert s.sr.value == 75.0
    assert s.tl.value == pytest.approx(4.0)  # successful episodes only
    # CR: mean over ALL episodes of collisions / steps, in %
    assert s.cr.value == pytest.approx(100 * (0 + 1 / 3 + 0.8 + 0) / 4)
    none = metrics.summarise(np.zeros(3, bool), np.full(3, 80), np.zeros(3, int))
    assert none.sr.value == 0.0 and np.isnan(none.tl.value) and none.cr.value == 0.0
    with pytest.raises(TransnetError, match="steps >= 1"):
        metrics.summarise(success, np.array([5, 0, 10, 4]), collisions)
    with pytest.raises(TransnetError, match="no episodes"):
        metrics.summarise(np.zeros(0, bool), np.zeros(0, int), np.zeros(0, int))


# ---------------------------------------------------------------- closed loop


def test_corridor_gives_exact_metrics():
    """Always East in a corridor: known lengths, one failure that bumps the east wall until the limit."""
    W = 7
    starts = [1 * W + 1, 1 * W + 3, 1 * W + 4]
    goals = [1 * W + 5, 1 * W + 5, 1 * W + 2]
    sc = scenario_set(corridor(W)[None], [0, 0, 0], starts, goals, limit=10)
    res = evaluate(Scripted([0]), sc)
    assert list(res.success) == [True, True, False]
    assert list(res.steps) == [5, 3, 10]  # dummy Stay + 4 / + 2 moves; the failure runs to the limit
    assert list(res.collisions) == [0, 0, 8]  # t = 1 reaches the east end, t = 2..9 hit the wall
    s = metrics.summarise(res.success, res.steps, res.collisions)
    assert s.sr.value == pytest.approx(200 / 3)
    assert s.tl.value == 4.0
    assert s.cr.value == pytest.approx(100 * 0.8 / 3)
    # a detour west first: one collision in 6 steps
    res = evaluate(Scripted([2, 2, 0]), scenario_set(corridor(W)[None], [0], starts[:1], goals[:1], limit=20))
    assert (res.success[0], res.steps[0], res.collisions[0]) == (True, 7, 2)


def test_repeats_and_seeds():
    seeds = np.array([5, 6], np.uint64)
    ep = episode_seeds(seeds, 3)
    assert ep.shape == (6,) and ep[0] == 5 and ep[3] == 6  # repeat 0 keeps the stored seed
    assert len(set(ep.tolist())) == 6
    assert np.array_equal(ep, episode_seeds(seeds, 3))
    g = corridor()
    sc = scenario_set(g[None], [0, 0], [8, 9], [12, 12], limit=30, p_move=0.8, p_obs=0.9, seeds=seeds)
    sim, skel = build_sim(sc, repeats=3)
    assert sim.num == 6 and list(skel.scenario) == [0, 0, 0, 1, 1, 1] and list(skel.repeat) == [0, 1, 2] * 2
    res = evaluate(Scripted([0]), sc, repeats=3)
    assert len(res) == 6
    with pytest.raises(TransnetError, match="repeats"):
        episode_seeds(seeds, 0)


def test_k_iterations_rule():
    sc = scenario_set(corridor()[None], [0], [8], [12], limit=10)
    assert k_iterations(sc) == 3 * 7
    sc.meta["K"] = 11
    assert k_iterations(sc) == 11 and k_iterations(sc, 4) == 4
    with pytest.raises(TransnetError, match="--k"):
        k_iterations(sc, 0)


def test_batch_size_does_not_change_results():
    rng = np.random.default_rng(0)
    g = np.ones((8, 8), np.uint8)
    g[1:-1, 1:-1] = 0
    free = np.flatnonzero(g.reshape(-1) == 0)
    n = 9
    sc = scenario_set(g[None], np.zeros(n), rng.choice(free, n), rng.choice(free, n), limit=30, p_move=0.8,
                      p_obs=0.9, domain="grid10_s")
    a = evaluate(Scripted([1, 0, 0, 1]), sc, repeats=2)
    b = evaluate(Scripted([1, 0, 0, 1]), sc, repeats=2, batch_size=4)
    for f in ("scenario", "repeat", "seed", "success", "steps", "collisions"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


# ---------------------------------------------------------------- CLI


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


class NoisyPolicy:
    """A deterministic function of the observations (so the CSVs depend on the simulator's noise)."""

    def reset(self, sim):
        pass

    def act(self, prev_action, prev_obs, active):
        code = prev_obs.astype(np.int64) @ np.array([8, 4, 2, 1])
        return (code + prev_action) % 5

    def images_changed(self, sim, changed):
        pass


@pytest.fixture
def stochastic_set(tmp_path):
    rng = np.random.default_rng(7)
    g = np.ones((8, 9), np.uint8)
    g[1:-1, 1:-1] = rng.random((6, 7)) < 0.2
    free = np.flatnonzero(g.reshape(-1) == 0)
    n = 20
    sc = scenario_set(g[None], np.zeros(n), rng.choice(free, n), rng.choice(free, n), limit=40, p_move=0.8,
                      p_obs=0.9, seeds=rng.integers(0, 2**40, n), domain="grid10_s")
    write_scenarios(tmp_path / "scen.npz", sc)
    return tmp_path / "scen.npz"


def run_cli(args):
    return cli.main(["evaluate", "--no-progress", *map(str, args)])


def test_cli_writes_documented_columns_and_is_deterministic(tmp_path, stochastic_set, monkeypatch):
    from transnet.evaluation import cli as eval_cli

    monkeypatch.setattr(eval_cli, "_make_agent", lambda args, sc: (NoisyPolicy(), None))
    outs = []
    for i in range(2):
        ep, su = tmp_path / f"ep{i}.csv", tmp_path / f"su{i}.csv"
        assert run_cli(["--scenarios", stochastic_set, "--agent", "expert", "--out-episodes", ep,
                        "--out-summary", su, "--repeats", 2, "--label", "x"]) == 0
        outs.append((ep.read_bytes(), su.read_bytes()))
    assert outs[0] == outs[1]  # same seeds -> identical files
    rows = read_csv(tmp_path / "ep0.csv")
    assert list(rows[0]) == list(eval_cli.EPISODE_COLUMNS)
    assert len(rows) == 40 and [r["repeat"] for r in rows[:4]] == ["0", "1", "0", "1"]
    summary = read_csv(tmp_path / "su0.csv")
    assert list(summary[0]) == list(eval_cli.SUMMARY_COLUMNS) and len(summary) == 1
    s = summary[0]
    assert s["label"] == "x" and s["domain"] == "grid10_s" and s["n"] == "40" and s["epoch"] == ""
    # the summary is the metrics of the episode file
    succ = np.array([r["success"] == "1" for r in rows])
    steps = np.array([int(r["steps"]) for r in rows])
    coll = np.array([int(r["collisions"]) for r in rows])
    ref = metrics.summarise(succ, steps, coll)
    assert float(s["sr"]) == pytest.approx(ref.sr.value) and float(s["cr"]) == pytest.approx(ref.cr.value)
    assert float(s["sr_ci_low"]) <= float(s["sr"]) <= float(s["sr_ci_high"])
    assert 0 < succ.sum() < 40 and coll.sum() > 0  # the set is not trivial


def test_cli_errors_leave_no_output(tmp_path, stochastic_set, capsys):
    ep, su = tmp_path / "ep.csv", tmp_path / "su.csv"
    base = ["--out-episodes", ep, "--out-summary", su]
    assert run_cli(["--scenarios", tmp_path / "missing.npz", "--agent", "expert", *base]) == 2
    assert "missing.npz" in capsys.readouterr().err
    assert run_cli(["--scenarios", stochastic_set, "--agent", "network", *base]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert run_cli(["--scenarios", stochastic_set, "--agent", "network", "--checkpoint", tmp_path / "no.pt",
                    *base]) == 2
    assert "no.pt" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert run_cli(["--scenarios", stochastic_set, "--agent", "network", "--checkpoint", tmp_path / "junk.pt",
                    "--device", "cpu", *base]) == 2
    assert "junk.pt" in capsys.readouterr().err
    assert run_cli(["--scenarios", stochastic_set, "--agent", "expert", "--repeats", 0, *base]) == 2
    assert run_cli(["--scenarios", stochastic_set, "--agent", "network", "--exact-expert", *base]) == 2
    assert not ep.exists() and not su.exists()


# ---------------------------------------------------------------- dynamic mazes


class SwapRecorder(Scripted):
    """Scripted, and records which episodes were told that their image changed (and the image they saw)."""

    def reset(self, sim):
        super().reset(sim)
        self.changes = np.zeros(sim.num, dtype=np.int64)
        self.images = [sim.images.copy()]

    def images_changed(self, sim, changed):
        self.changes += changed
        self.images.append(sim.images.copy())


def test_dynamic_maze_sets_swap_gates_for_the_agent():
    from transnet.domains.dynmaze import build_scenarios
    from transnet.domains.registry import get_domain

    sc = build_scenarios(get_domain("dynmaze_v2", p_move=1.0, p_obs=1.0), envs=3, per_env=2, seed=5)
    agent = SwapRecorder([4])  # stays on its lattice cell, never on a gate: every attempt swaps
    sim, skel = build_sim(sc, repeats=2)
    assert sim.gates is not None and sim.gates.attempts.shape == (12, sc.meta["limit"] + 1)
    assert np.array_equal(sim.gates.attempts[0], sim.gates.attempts[1])  # repeats share the schedule
    res = evaluate(agent, sc, repeats=2)
    assert not res.success.any()
    expected = sc.scen_swaps[np.repeat(np.arange(6), 2), 1:sc.meta["limit"]].sum(axis=1)
    assert np.array_equal(agent.changes, expected)
    # V2 image: the open gate carries the marking 2, and it moves with the swaps
    first = agent.images[0]
    gate_a = sc.gates[sc.scen_env[0], 0]
    assert first[0].reshape(-1)[gate_a] == 2
    assert any(not np.array_equal(first, later) for later in agent.images[1:])


def test_cli_expert_row_on_a_corridor(tmp_path):
    """The expert end to end: in a deterministic corridor it walks straight to the goal."""
    W = 9
    sc = scenario_set(corridor(W)[None], [0, 0], [1 * W + 1, 1 * W + 7], [1 * W + 6, 1 * W + 2], limit=20)
    write_scenarios(tmp_path / "c.npz", sc)
    for exact in (False, True):
        ep, su = tmp_path / f"ep{exact}.csv", tmp_path / f"su{exact}.csv"
        args = ["--scenarios", tmp_path / "c.npz", "--agent", "expert", "--out-episodes", ep, "--out-summary", su]
        assert run_cli(args + (["--exact-expert"] if exact else [])) == 0
        rows = read_csv(ep)
        assert [(r["success"], r["steps"], r["collisions"]) for r in rows] == [("1", "6", "0"), ("1", "6", "0")]
        s = read_csv(su)[0]
        assert (s["agent"], s["sr"], s["tl"], s["cr"], s["checkpoint"]) == ("expert", "100", "6", "0", "")


# ---------------------------------------------------------------- networks in the loop


def random_grid_set(n, H=10, W=10, limit=40, seed=0, p_move=0.8, p_obs=0.9):
    rng = np.random.default_rng(seed)
    maps = (rng.random((n, H, W)) < 0.2).astype(np.uint8)
    maps[:, [0, -1]] = 1
    maps[:, :, [0, -1]] = 1
    starts, goals, b0 = [], [], np.zeros((n, H * W), np.float32)
    for i in range(n):
        free = np.flatnonzero(maps[i].reshape(-1) == 0)
        s, g = rng.choice(free, 2, replace=False)
        cells = np.union1d(rng.choice(free, rng.integers(1, len(free) // 2), replace=False), [s])
        b0[i, cells] = 1.0 / len(cells)
        starts.append(s)
        goals.append(g)
    return scenario_set(maps, np.arange(n), starts, goals, limit, p_move, p_obs, b0=b0.reshape(n, H, W),
                        seeds=rng.integers(0, 2**40, n), domain="grid10_s")


# planner taps of the 3x3 kernels that read V at the target of each move [E, S, W, N, Stay] (tap n = (n//3, n%3))
PLANNER_TAP = [5, 7, 3, 1, 4]


def navigator(cfg, seed):
    """A real network whose planner is set by hand to head for the goal (R: +10 goal, -20 obstacle, -1 step;
    near-deterministic move kernels; f_pi = identity); the belief filter keeps its random initialisation.
    A random-init network plays one constant action, which would not exercise much of the loop."""
    import torch

    from transnet.models import build_model

    net = build_model(cfg, seed=seed)
    with torch.no_grad():
        r0, r1 = net.f_r.conv0, net.f_r.conv1
        r0.weight.zero_()
        r0.bias.zero_()
        r0.weight[0, 1, 1, 1] = 1.0  # hidden 0 = goal
        r0.weight[1, 0, 1, 1] = 1.0  # hidden 1 = obstacle
        r1.weight.zero_()
        r1.weight[:, 0] = 10.0
        r1.weight[:, 1] = -20.0
        r1.bias.fill_(-1.0)
        net.f_pi.weight.copy_(torch.eye(5))
        net.f_pi.bias.zero_()
        logits = net.transition.planner_logits.view(9, 5, cfg.num_classes)
        logits.zero_()
        for a, tap in enumerate(PLANNER_TAP):
            logits[tap, a] = 8.0
    return net


def subset(sc, rows):
    return ScenarioSet(meta=sc.meta, maps=sc.maps, scen_env=sc.scen_env[rows], scen_start=sc.scen_start[rows],
                       scen_goal=sc.scen_goal[rows], scen_b0=sc.scen_b0[rows], scen_seed=sc.scen_seed[rows],
                       gates=sc.gates, scen_swaps=None if sc.scen_swaps is None else sc.scen_swaps[rows])


def recorded(agent, sc):
    from transnet.domains.sim import rollout

    sim, _ = build_sim(sc)
    return rollout(agent, sim, record=True)


def assert_same_episodes(full, one, i):
    L = full.steps[i]
    assert (one.success[0], one.steps[0], one.collisions[0]) == (full.success[i], L, full.collisions[i])
    assert np.array_equal(one.actions[0, :L], full.actions[i, :L]), f"episode {i}: actions differ"


@pytest.mark.parametrize("kind", ["qmdpnet", "transnet"])
def test_network_batched_equals_one_at_a_time(kind):
    import torch

    from transnet.evaluation.agents import NetworkAgent
    from transnet.models import ModelConfig

    torch.set_num_threads(1)
    sc = random_grid_set(24, seed=3)
    agent = NetworkAgent(navigator(ModelConfig(kind=kind), seed=1), k=30)
    full = recorded(agent, sc)
    assert 0 < full.success.sum() < 24 and len(set(full.steps.tolist())) > 4  # compaction is exercised
    assert len(np.unique(full.actions[:, 1:])) == 5  # every action is played
    for i in range(sc.num_scenarios):
        assert_same_episodes(full, recorded(agent, subset(sc, [i])), i)


def test_network_replans_only_changed_episodes_on_swaps():
    import torch

    from transnet.domains.dynmaze import build_scenarios
    from transnet.domains.registry import get_domain
    from transnet.evaluation.agents import NetworkAgent
    from transnet.models import ModelConfig

    torch.set_num_threads(1)
    sc = build_scenarios(get_domain("dynmaze_v2"), envs=4, per_env=2, seed=2)
    net = navigator(ModelConfig(kind="transnet", max_feature=2), seed=4)
    agent = NetworkAgent(net, k=27)
    full = recorded(agent, sc)
    assert full.success.any() and (full.gate_open != 0).any()
    for i in range(sc.num_scenarios):
        assert_same_episodes(full, recorded(agent, subset(sc, [i])), i)
    # replanning happened and used the new image: a context recomputed from scratch matches the updated one
    sim, _ = build_sim(sc)
    agent.reset(sim)
    changed = np.zeros(sim.num, bool)
    changed[[1, 4]] = True
    sim.gate_open[changed] ^= 1
    sim.images[changed] = sim.gates.images[changed, 1]
    before = agent.ctx.q.clone()
    agent.images_changed(sim, changed)
    fresh = NetworkAgent(net, k=27)
    fresh.reset(sim)
    assert torch.equal(agent.ctx.q[~torch.from_numpy(changed)], before[~torch.from_numpy(changed)])
    assert not torch.equal(agent.ctx.q[1], before[1])
    torch.testing.assert_close(agent.ctx.q, fresh.ctx.q, rtol=0, atol=1e-5)
    assert torch.equal(agent.ctx.classes, fresh.ctx.classes)


def test_network_agent_drops_finished_episodes_without_changing_the_others():
    """Compaction (finished episodes leave the device tensors) must not change the live episodes' actions."""
    import torch

    from transnet.evaluation.agents import NetworkAgent
    from transnet.models import ModelConfig

    torch.set_num_threads(1)
    sc = random_grid_set(10, seed=5)
    net = navigator(ModelConfig(kind="transnet"), seed=2)
    sim, _ = build_sim(sc)
    a, b = NetworkAgent(net, k=30), NetworkAgent(net, k=30)
    a.reset(sim)
    b.reset(sim)
    rng = np.random.default_rng(0)
    active = np.ones(10, bool)
    action = np.full(10, STAY)
    for t in range(12):
        obs = rng.integers(0, 2, (10, 4)).astype(np.uint8)
        if t in (3, 6, 9):
            active[rng.choice(np.flatnonzero(active), 2, replace=False)] = False
        got = a.act(action, obs, active)
        ref = b.act(action, obs, np.ones(10, bool))  # never compacts
        assert np.array_equal(got[active], ref[active]), t
        action = ref
    assert len(a.rows) == active.sum() < 10 and len(b.rows) == 10
    # a changed image after compaction: one live and one finished episode get a new wall
    live, gone = np.flatnonzero(active)[0], np.flatnonzero(~active)[0]
    changed = np.zeros(10, bool)
    changed[[live, gone]] = True
    sim.images[changed, 4, 2:8] = 1
    a.images_changed(sim, changed)
    b.images_changed(sim, changed)
    obs = rng.integers(0, 2, (10, 4)).astype(np.uint8)
    assert np.array_equal(a.act(action, obs, active)[active], b.act(action, obs, np.ones(10, bool))[active])
    assert torch.equal(a.ctx.q, b.ctx.q[torch.from_numpy(a.rows)])


# ---------------------------------------------------------------- conformance with the QMDP-Net authors


def qn_test_scenarios() -> ScenarioSet:
    """Their 500-trajectory grid10 test set as scenarios (the HDF5 reader implements their protocol: recorded
    start state, their b0, file order); limit 80 and K 30 from their params."""
    if not (QN_REF / "grid10_det_test.hdf5").is_file():
        pytest.skip(f"QMDP-Net reference data not found at {QN_REF} (needs ../shared)")
    pytest.importorskip("h5py")
    from transnet.data.qmdpnet_hdf5 import read_qmdpnet_scenarios

    sc = read_qmdpnet_scenarios(QN_REF / "grid10_det_test.hdf5", QN_REF / "params.json")
    assert (sc.num_scenarios, sc.meta["limit"], k_iterations(sc), sc.meta["p_move"]) == (500, 80, 30, 1.0)
    return sc


@pytest.mark.shared
def test_authors_weights_reproduce_their_results(tmp_path):
    """Their released weights on their test set, their protocol (README of qmdpnet_reference), through the CLI:
    SR 99.4 / TL 7.3 / CR 0 on all 500; 0.990 / 7.1 on the first 100."""
    sc = qn_test_scenarios()
    write_scenarios(tmp_path / "qn.npz", sc)
    ep, su = tmp_path / "ep.csv", tmp_path / "su.csv"
    assert run_cli(["--scenarios", tmp_path / "qn.npz", "--agent", "authors", "--checkpoint",
                    QN_REF / "grid10_det_weights.npz", "--device", "cpu", "--threads", 1,
                    "--out-episodes", ep, "--out-summary", su]) == 0
    s = read_csv(su)[0]
    assert s["n"] == "500" and s["agent"] == "authors" and s["domain"] == "grid10_d"
    assert round(float(s["sr"]), 1) == 99.4 and round(float(s["tl"]), 1) == 7.3 and float(s["cr"]) == 0.0
    rows = read_csv(ep)
    success = np.array([r["success"] == "1" for r in rows])
    steps = np.array([int(r["steps"]) for r in rows])
    assert success.sum() == 497 and success[:100].mean() == 0.99 and round(steps[:100][success[:100]].mean(), 1) == 7.1
    assert steps.min() >= 2  # the recorded first Stay is executed and the goal is never the start


def test_cli_network_checkpoint_matches_the_python_api(tmp_path, stochastic_set):
    import torch

    from transnet.evaluation.agents import NetworkAgent
    from transnet.models import ModelConfig

    cfg = ModelConfig(kind="transnet")
    net = navigator(cfg, seed=3)
    ckpt = {"model_config": cfg.to_dict(), "state_dict": net.state_dict(), "epoch": 50, "train_seconds": 12.5,
            "kind": "snapshot"}
    torch.save(ckpt, tmp_path / "n.pt")
    ep, su = tmp_path / "ep.csv", tmp_path / "su.csv"
    assert run_cli(["--scenarios", stochastic_set, "--agent", "network", "--checkpoint", tmp_path / "n.pt",
                    "--device", "cpu", "--threads", 1, "--k", 12, "--out-episodes", ep, "--out-summary", su]) == 0
    s = read_csv(su)[0]
    assert (s["epoch"], s["train_seconds"], s["checkpoint"]) == ("50", "12.5", str(tmp_path / "n.pt"))
    ref = evaluate(NetworkAgent(net, k=12), read_scenarios(stochastic_set))
    rows = read_csv(ep)
    assert [int(r["steps"]) for r in rows] == ref.steps.tolist()
    assert [int(r["collisions"]) for r in rows] == ref.collisions.tolist()
    # weights that do not fit the config: one line naming the file
    ckpt["model_config"] = ModelConfig(kind="qmdpnet").to_dict()
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(TransnetError, match="bad.pt"):
        from transnet.evaluation.agents import load_checkpoint

        load_checkpoint(tmp_path / "bad.pt")


def test_malformed_scenario_sets_fail_with_one_line():
    sc = scenario_set(corridor()[None], [0, 0], [8, 9], [12, 12], limit=10)
    sc.scen_goal = np.array([12, 99], np.int32)
    with pytest.raises(TransnetError, match="scen_goal"):
        build_sim(sc)
    sc = scenario_set(corridor()[None], [0, 1], [8, 9], [12, 12], limit=10)
    with pytest.raises(TransnetError, match="scen_env"):
        build_sim(sc)
