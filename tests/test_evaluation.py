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
