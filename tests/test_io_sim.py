"""The shared plumbing: deterministic atomic files, formats, the lockstep simulator and the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from transnet import cli
from transnet.data.format import ScenarioSet, read_scenarios, write_scenarios
from transnet.domains.pomdp import STAY, bits_to_code, code_to_bits, neighbour_bits
from transnet.domains.sim import BatchSim, Gates, rollout
from transnet.errors import TransnetError
from transnet.io import load_npz, save_npz


def open_room(h=6, w=7):
    g = np.ones((h, w), np.uint8)
    g[1:-1, 1:-1] = 0
    return g


class Scripted:
    """Always the same action; records what it was given."""

    def __init__(self, action):
        self.action = action
        self.seen = []

    def reset(self, sim):
        self.seen = []

    def act(self, prev_action, prev_obs, active):
        self.seen.append((prev_action.copy(), prev_obs.copy(), active.copy()))
        return np.full(len(prev_action), self.action)

    def images_changed(self, sim, changed):
        pass


def test_save_npz_is_deterministic_and_atomic(tmp_path):
    arrays = {"a": np.arange(5), "b": np.ones((2, 3), np.float32)}
    save_npz(tmp_path / "x.npz", arrays)
    first = (tmp_path / "x.npz").read_bytes()
    save_npz(tmp_path / "x.npz", arrays)
    assert (tmp_path / "x.npz").read_bytes() == first
    assert np.array_equal(load_npz(tmp_path / "x.npz")["a"], arrays["a"])
    with pytest.raises(TypeError):
        save_npz(tmp_path / "y.npz", {"bad": np.array([object()])})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]  # no temporary left behind


def test_load_npz_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(TransnetError, match="bad.npz"):
        load_npz(bad)
    with pytest.raises(TransnetError, match="missing keys"):
        save_npz(tmp_path / "ok.npz", {"a": np.zeros(1)})
        load_npz(tmp_path / "ok.npz", required=["a", "b"])


def test_observation_code_roundtrip_and_border_bits():
    codes = np.arange(16, dtype=np.uint8)
    assert np.array_equal(bits_to_code(code_to_bits(codes)), codes)
    bits = neighbour_bits(open_room())
    assert list(bits[1, 1]) == [0, 0, 1, 1]  # walls west and north of the top-left free cell
    assert bits_to_code(bits[1, 1]) == 2 + 1


def test_deterministic_wall_collision_and_step_count():
    g = open_room()
    sim = BatchSim.create(g[None], [1 * 7 + 1], [4 * 7 + 5], np.zeros((1, 6, 7)), 1.0, 1.0, 10, [0])
    out = rollout(Scripted(3), sim)  # walks north into the wall for ever
    assert not out.success[0] and out.steps[0] == 10 and out.collisions[0] == 9
    sim = BatchSim.create(g[None], [1 * 7 + 1], [1 * 7 + 5], np.zeros((1, 6, 7)), 1.0, 1.0, 10, [0])
    out = rollout(Scripted(0), sim, record=True)  # east along the top row: dummy + 4 moves
    assert out.success[0] and out.steps[0] == 5 and out.collisions[0] == 0
    assert list(out.actions[0, :5]) == [STAY, 0, 0, 0, 0]
    assert list(out.states[0, :5]) == [8, 8, 9, 10, 11]


def test_batched_equals_one_at_a_time():
    rng = np.random.default_rng(0)
    n = 12
    g = open_room(8, 8)
    starts = rng.choice([9, 10, 17, 18], n)
    goals = np.full(n, 6 * 8 + 6)
    seeds = rng.integers(0, 2**31, n)
    b0 = np.zeros((n, 8, 8))

    def run(idx):
        sim = BatchSim.create(np.stack([g] * len(idx)), starts[idx], goals[idx], b0[idx], 0.8, 0.9, 40, seeds[idx])
        return rollout(Scripted(1), sim, record=True)

    full = run(np.arange(n))
    for i in range(n):
        one = run(np.array([i]))
        assert one.steps[0] == full.steps[i] and one.collisions[0] == full.collisions[i]
        assert np.array_equal(one.obs[0, : one.steps[0]], full.obs[i, : one.steps[0]])


def test_slip_frequencies_match_p_move():
    n, p = 20000, 0.8
    g = open_room(9, 9)
    sim = BatchSim.create(np.stack([g] * n), np.full(n, 40), np.full(n, 10), np.zeros((n, 9, 9)), p, 1.0, 2,
                          np.arange(n))
    d = sim.executed_direction(np.zeros(n, dtype=np.int64))
    freq = np.bincount(d, minlength=5) / n
    assert abs(freq[0] - p) < 0.015
    assert np.all(np.abs(freq[1:] - (1 - p) / 4) < 0.01)


def test_gate_swap_skipped_on_open_gate():
    g = open_room(5, 5)
    ga, gb = 2 * 5 + 2, 1 * 5 + 3  # gate A is the centre cell; the agent starts on it
    grids = np.stack([g, g])
    grids[0, 1, 3] = 1  # A open -> B closed
    grids[1, 2, 2] = 1  # B open -> A closed
    gates = Gates(cells=np.array([[ga, gb]]), grids=grids[None], images=grids[None],
                  attempts=np.ones((1, 11), bool))
    sim = BatchSim.create(g[None], [ga], [3 * 5 + 3], np.zeros((1, 5, 5)), 1.0, 1.0, 10, [0], gates=gates)
    sim.step(np.array([STAY]), np.array([True]))
    assert sim.gate_open[0] == 0  # standing on the open gate: no swap
    sim.step(np.array([1]), np.array([True]))  # move south off the gate, then the swap happens
    assert sim.gate_open[0] == 1 and sim.grids[0, 2, 2] == 1 and sim.grids[0, 1, 3] == 0


def test_scenario_format_roundtrip_and_validation(tmp_path):
    sc = ScenarioSet(
        meta={"domain": "grid10_d", "H": 6, "W": 7, "p_move": 1.0, "p_obs": 1.0, "limit": 52},
        maps=open_room()[None], scen_env=np.zeros(2), scen_start=np.array([8, 9]), scen_goal=np.array([30, 31]),
        scen_b0=np.zeros((2, 6, 7)), scen_seed=np.array([1, 2]),
    )
    write_scenarios(tmp_path / "s.npz", sc)
    back = read_scenarios(tmp_path / "s.npz")
    assert back.scen_start.dtype == np.int32 and list(back.scen_goal) == [30, 31] and back.gates is None
    arrays = load_npz(tmp_path / "s.npz")
    arrays["scen_b0"] = arrays["scen_b0"].astype(np.float64)
    save_npz(tmp_path / "bad.npz", arrays)
    with pytest.raises(TransnetError, match="scen_b0"):
        read_scenarios(tmp_path / "bad.npz")


def test_cli_lists_commands_and_rejects_unknown(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])
