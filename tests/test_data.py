"""Expert datasets, scenario sets, the generate CLI and the authors' HDF5 reader (SPEC §3)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from transnet.cli import main
from transnet.data.build import build_dataset, build_scenarios
from transnet.data.format import read_dataset, read_scenarios
from transnet.domains.pomdp import MOVES, STAY
from transnet.domains.registry import get_domain
from transnet.domains.sampling import is_connected, lattice_cells, reachable_from
from transnet.io import save_npz

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QN_TEST = SHARED / "qmdpnet_reference" / "grid10_det_test.hdf5"


def generate(tmp_path, name, *extra):
    out = tmp_path / name
    status = main(["generate", *extra, "--out", str(out), "--no-progress"])
    return status, out


def test_same_seed_same_bytes_and_workers_do_not_matter(tmp_path):
    args = ["--domain", "grid10_s", "--split", "train", "--envs", "16", "--per-env", "3", "--seed", "5"]
    s1, a = generate(tmp_path, "a.npz", *args)
    s2, b = generate(tmp_path, "b.npz", *args)
    s3, c = generate(tmp_path, "c.npz", *args, "--workers", "2")
    assert s1 == s2 == s3 == 0
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()
    s4, d = generate(tmp_path, "d.npz", *args[:-1], "6")
    assert d.read_bytes() != a.read_bytes()


def test_scenario_sets_are_deterministic(tmp_path):
    args = ["--domain", "maze9_s", "--split", "eval", "--envs", "10", "--per-env", "5", "--seed", "3"]
    _, a = generate(tmp_path, "a.npz", *args)
    _, b = generate(tmp_path, "b.npz", *args)
    assert a.read_bytes() == b.read_bytes()
    sc = read_scenarios(a)
    assert sc.num_scenarios == 50 and sc.maps.shape == (10, 9, 9)
    assert sc.meta["K"] == 27 and sc.meta["limit"] == 72 and sc.meta["split"] == "eval"
    cells = set(lattice_cells(9, 9).tolist())
    assert set(sc.scen_start.tolist()) <= cells and set(sc.scen_goal.tolist()) <= cells
    np.testing.assert_allclose(sc.scen_b0.sum(axis=(1, 2)), 1.0, rtol=1e-6)
    assert len(np.unique(sc.scen_seed)) == 50


def check_dataset(ds, deterministic: bool):
    H, W = ds.maps.shape[1:]
    assert ds.traj_success.all()
    np.testing.assert_array_equal(ds.traj_offset[1:], np.cumsum(ds.traj_len)[:-1])
    assert ds.traj_offset[0] == 0 and ds.traj_len.sum() == len(ds.step_action)
    np.testing.assert_array_equal(ds.images, ds.maps)
    for i in range(ds.num_trajectories):
        o, L = ds.traj_offset[i], ds.traj_len[i]
        states, actions = ds.step_state[o : o + L], ds.step_action[o : o + L]
        grid = ds.maps[ds.traj_env[i]]
        assert states[0] == ds.traj_start[i] and actions[0] == STAY
        assert ds.traj_b0[i].reshape(-1)[ds.traj_start[i]] > 0
        assert reachable_from(grid, int(ds.traj_start[i])).reshape(-1)[ds.traj_goal[i]]
        assert np.all(ds.step_image[o : o + L] == ds.traj_env[i])
        nxt = np.append(states[1:], ds.traj_goal[i])  # the goal is reached after the last action
        step = np.abs(nxt // W - states // W) + np.abs(nxt % W - states % W)
        assert np.all(step <= 1)
        if deterministic:  # replay: every executed action is the intended one
            target = states + MOVES[actions, 0] * W + MOVES[actions, 1]
            moved = np.where(grid.reshape(-1)[target] == 0, target, states)
            np.testing.assert_array_equal(moved, nxt)


@pytest.mark.parametrize("name", ["grid10_d", "grid10_s", "maze9_s"])
def test_dataset_contents(name, tmp_path):
    spec = get_domain(name)
    ds = build_dataset(spec, 12, 4, seed=2, progress=False)
    assert ds.num_envs == 12 and ds.num_trajectories == 48
    assert np.all(np.bincount(ds.traj_env) == 4)
    assert all(is_connected(g) for g in ds.maps)
    check_dataset(ds, deterministic=spec.p_move == 1.0)
    assert ds.meta["domain"] == name and ds.meta["limit"] == 4 * (ds.meta["H"] + ds.meta["W"])
    if spec.p_move < 1:
        assert ds.traj_collisions.sum() > 0


def test_failed_attempts_are_resampled_and_hopeless_maps_redrawn():
    # with a step limit of 4 only goals within 3 moves can succeed: many attempts fail, some maps give up
    spec = replace(get_domain("grid10_d"), limit=4)
    ds = build_dataset(spec, 30, 5, seed=1, progress=False)
    assert ds.num_trajectories == 150 and np.all(ds.traj_len <= 4)
    assert ds.meta["map_redraws"] > 0
    check_dataset(ds, deterministic=True)
    # redraws and resampling are keyed per slot: a different batching gives the same result
    ds2 = build_dataset(spec, 30, 5, seed=1, progress=False, workers=2)
    for k, v in ds.arrays().items():
        np.testing.assert_array_equal(v, getattr(ds2, k), err_msg=k)


def test_map_domain_from_a_map_file(tmp_path):
    grid = np.ones((12, 16), dtype=np.uint8)
    grid[1:11, 1:15] = 0
    grid[5, 2:14] = 1
    save_npz(tmp_path / "map.npz", {"grid": grid})
    status, out = generate(tmp_path, "s.npz", "--domain", "map_s", "--split", "eval", "--envs", "1",
                           "--per-env", "25", "--seed", "0", "--map", str(tmp_path / "map.npz"))
    assert status == 0
    sc = read_scenarios(out)
    assert sc.meta["limit"] == 300 and sc.meta["K"] == 48 and sc.maps.shape == (1, 12, 16)
    d = np.abs(sc.scen_start // 16 - sc.scen_goal // 16) + np.abs(sc.scen_start % 16 - sc.scen_goal % 16)
    assert d.min() >= 5
    status, out = generate(tmp_path, "t.npz", "--domain", "map_d", "--split", "train", "--envs", "2",
                           "--per-env", "2", "--seed", "0", "--map", str(tmp_path / "map.npz"))
    assert status == 0 and read_dataset(out).num_trajectories == 4


BAD = [
    (["--domain", "nope"], "unknown domain"),
    (["--domain", "grid10_s", "--p-move", "1.5"], "probability"),
    (["--domain", "grid10_s", "--p-obs", "-0.1"], "probability"),
    (["--domain", "grid10_s", "--envs", "0"], ">= 1"),
    (["--domain", "grid10_s", "--limit", "0"], "--limit"),
    (["--domain", "map_s"], "needs --map"),
    (["--domain", "map_s", "--map", "/nonexistent/map.npz"], "not found"),
    (["--domain", "grid10_s", "--map", "SMALL"], "only for map_d"),
    (["--domain", "map_s", "--map", "SMALL"], "at least 3x3"),
    (["--domain", "grid10_s", "--out", "/proc/nope/x.npz"], "not writable"),
    (["--domain", "grid10_s", "--out", "OUT.txt"], ".npz"),
    (["--domain", "grid10_s", "--v2-marking", "closed"], "dynamic mazes only"),
    (["--domain", "grid10_s", "--split", "eval", "--exact-expert"], "--split train"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_arguments_give_one_line_and_no_file(extra, message, tmp_path, capsys):
    small = tmp_path / "small.npz"
    save_npz(small, {"grid": np.zeros((2, 5), dtype=np.uint8)})
    base = {"--split": "train", "--envs": "2", "--per-env": "1", "--seed": "0", "--out": str(tmp_path / "x.npz")}
    extra = [str(small) if e == "SMALL" else str(tmp_path / "x.txt") if e == "OUT.txt" else e for e in extra]
    for k in list(base):
        if k in extra:
            base.pop(k)
    argv = ["generate", *extra] + [x for kv in base.items() for x in kv] + ["--no-progress"]
    before = set(os.listdir(tmp_path))
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and message in err
    assert set(os.listdir(tmp_path)) == before


@pytest.mark.shared
def test_authors_hdf5_reader():
    if not QN_TEST.is_file():
        pytest.skip(f"authors' test set not found at {QN_TEST} (../shared is absent)")
    from transnet.data.qmdpnet_hdf5 import read_qmdpnet_dataset, read_qmdpnet_scenarios

    ds = read_qmdpnet_dataset(QN_TEST, SHARED / "qmdpnet_reference" / "params.json")
    assert ds.num_trajectories == 500 and len(ds.step_action) == 3824 and ds.traj_success.sum() == 498
    assert ds.meta["p_move"] == 1.0 and ds.meta["limit"] == 80
    W = ds.meta["W"]
    for i in np.flatnonzero(ds.traj_success):  # successful trajectories replay to the goal (deterministic)
        o, L = ds.traj_offset[i], ds.traj_len[i]
        states, actions = ds.step_state[o : o + L], ds.step_action[o : o + L]
        assert states[0] == ds.traj_start[i] and actions[0] == STAY
        target = states + MOVES[actions, 0] * W + MOVES[actions, 1]
        moved = np.where(ds.maps[ds.traj_env[i]].reshape(-1)[target] == 0, target, states)
        np.testing.assert_array_equal(moved, np.append(states[1:], ds.traj_goal[i]))
    sc = read_qmdpnet_scenarios(QN_TEST)
    np.testing.assert_array_equal(sc.scen_start, ds.traj_start)
    np.testing.assert_allclose(sc.scen_b0.sum(axis=(1, 2)), 1.0, rtol=1e-6)
    assert sc.meta["K"] == 30 and sc.meta["domain"] == "grid10_d"


def test_train_and_eval_draws_are_independent_streams():
    spec = get_domain("grid10_d")
    sc = build_scenarios(spec, 5, 2, seed=9)
    ds = build_dataset(spec, 5, 2, seed=9, progress=False)
    assert not any(np.array_equal(a, b) for a in sc.maps for b in ds.maps)
    again = build_scenarios(spec, 5, 2, seed=9)
    for k, v in sc.arrays().items():
        np.testing.assert_array_equal(v, getattr(again, k), err_msg=k)
    # a scenario set's first environments do not depend on how many are drawn
    more = build_scenarios(spec, 8, 2, seed=9)
    np.testing.assert_array_equal(more.maps[:5], sc.maps)
    np.testing.assert_array_equal(more.scen_seed[:10], sc.scen_seed)


@pytest.mark.shared
def test_authors_hdf5_converter(tmp_path):
    if not QN_TEST.is_file():
        pytest.skip(f"authors' test set not found at {QN_TEST} (../shared is absent)")
    from transnet.data.qmdpnet_hdf5 import main as convert

    assert convert(["scenarios", str(QN_TEST), str(tmp_path / "s.npz")]) == 0
    assert convert(["dataset", str(QN_TEST), str(tmp_path / "d.npz")]) == 0
    assert read_scenarios(tmp_path / "s.npz").num_scenarios == 500
    assert read_dataset(tmp_path / "d.npz").num_trajectories == 500
    assert convert(["dataset", str(tmp_path / "missing.hdf5"), str(tmp_path / "e.npz")]) == 2
    assert not (tmp_path / "e.npz").exists()
