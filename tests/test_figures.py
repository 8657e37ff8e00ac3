"""Figures: the kernel figure shows the checkpoint's softmax kernels, every figure is a valid image of the
expected size, and the recorded paths drawn are the simulated episodes."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from PIL import Image

from transnet import cli
from transnet.data.format import ScenarioSet, write_scenarios
from transnet.domains.pomdp import MOVES
from transnet.errors import TransnetError
from transnet.figures import curves, dynmaze, kernels, maps
from transnet.figures.style import DPI
from transnet.io import save_npz
from transnet.models import ModelConfig, build_model
from transnet.models.transition import predict

torch.set_num_threads(1)


def save_ckpt(path, kind, seed=0, max_feature=1, epoch=7):
    """A random-init network in the documented checkpoint format; logits spread so kernels are far from uniform."""
    cfg = ModelConfig(kind=kind, max_feature=max_feature, hidden=8)
    net = build_model(cfg, seed=seed)
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        for p in (net.transition.planner_logits, net.transition.filter_logits):
            p.copy_(2.0 * torch.randn(p.shape, generator=g))
    torch.save({"model_config": cfg.to_dict(), "state_dict": net.state_dict(), "epoch": epoch,
                "train_seconds": 1.5, "kind": "best"}, path)
    return net


def softmax_kernel(state_dict, key, a, c, num_classes):
    """Independent reading of SPEC §4.2: logits (9, A*|C|), channel a*|C| + c, tap n -> (n // 3, n % 3)."""
    logits = state_dict[key].double()
    return torch.softmax(logits[:, a * num_classes + c], dim=0).reshape(3, 3).numpy()


def image_size(path):
    with Image.open(path) as im:
        im.verify()  # a truncated or corrupt PNG fails here
    with Image.open(path) as im:
        return im.format, im.size


def expected_size(fig_inches):
    return tuple(int(round(x * DPI)) for x in fig_inches)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    out = {}
    for kind in ("qmdpnet", "transnet"):
        save_ckpt(d / f"{kind}.pt", kind, seed=1 if kind == "qmdpnet" else 2)
        out[kind] = d / f"{kind}.pt"
    save_ckpt(d / "v2.pt", "transnet", seed=3, max_feature=2)
    out["v2"] = d / "v2.pt"
    return out


# ------------------------------------------------------------------------------------------------ kernels


def test_kernels_equal_checkpoint_softmax(ckpts):
    sd = torch.load(ckpts["transnet"], weights_only=True)["state_dict"]
    k = kernels.load_kernels(ckpts["transnet"], "planner")
    assert k.probs.shape == (5, 16, 3, 3) and k.model == "transnet" and k.epoch == 7
    for a in range(5):
        for c in (0, 2, 5, 15):
            np.testing.assert_allclose(k.probs[a, c], softmax_kernel(sd, "transition.planner_logits", a, c, 16),
                                       rtol=1e-6)
    # filter kernels are shown rotated by 180 degrees (module docstring)
    f = kernels.load_kernels(ckpts["transnet"], "filter")
    np.testing.assert_allclose(f.probs[1, 2], softmax_kernel(sd, "transition.filter_logits", 1, 2, 16)[::-1, ::-1],
                               rtol=1e-6)


def test_kernel_figure_shows_move_south_of_class_0_and_2(ckpts):
    q = kernels.load_kernels(ckpts["qmdpnet"])
    t = kernels.load_kernels(ckpts["transnet"])
    panels = kernels.panels_for(q, action=1) + kernels.panels_for(t, action=1)
    assert len(panels) == 3 and "c=0" in panels[1][0] and "c=2: obstacle S" in panels[2][0]
    fig = kernels.kernel_figure(panels)
    shown = [ax.images[0].get_array() for ax in fig.axes if ax.images]
    sd_q = torch.load(ckpts["qmdpnet"], weights_only=True)["state_dict"]
    sd_t = torch.load(ckpts["transnet"], weights_only=True)["state_dict"]
    expected = [softmax_kernel(sd_q, "transition.planner_logits", 1, 0, 1),
                softmax_kernel(sd_t, "transition.planner_logits", 1, 0, 16),
                softmax_kernel(sd_t, "transition.planner_logits", 1, 2, 16)]
    assert len(shown) == 3
    for got, want in zip(shown, expected):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6)
    # the probability written in each cell is the plotted one
    texts = sorted((round(t.get_position()[1]), round(t.get_position()[0]), t.get_text()) for t in fig.axes[2].texts)
    assert [x[2] for x in texts] == [f"{p:.2f}" for p in expected[2].reshape(-1)]
    size = fig.get_size_inches()
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert expected_size(size) == expected_size((2.5 * 3 + 0.7, 2.9))


def test_v2_blocked_class_and_descriptions():
    assert kernels.blocked_class(1, 1) == 2 and kernels.blocked_class(1, 2) == 3
    assert kernels.blocked_class(0, 1) == 4 and kernels.blocked_class(2, 1) == 8 and kernels.blocked_class(3, 1) == 1
    assert kernels.blocked_class(4, 1) is None
    assert kernels.class_features(2 + 2 * 27, 2) == (2, 0, 0, 2) and kernels.class_features(9, 2) == (0, 0, 1, 0)
    assert kernels.class_label(2, 1) == "c=2 .#.." and kernels.class_label(2 * 27 + 1, 2) == "c=55 #..g"
    assert kernels.class_description(0, 1) == "c=0: open space"
    assert kernels.class_description(1 + 2 + 4, 1) == "c=7: obstacles N, S, E"


def test_colour_scale():
    assert kernels.colour_scale([np.array([0.1, 0.3])], 1.0) == (0.0, 1.0)
    assert kernels.colour_scale([np.array([0.1, 0.3]), np.array([0.2, 0.4])], None) == (0.1, 0.4)
    assert kernels.colour_scale([np.full(9, 1 / 9)], None) == (0.0, 1 / 9)  # flat kernels: no zero-width scale


def test_filter_orientation_matches_the_belief_prediction(ckpts):
    """Displayed filter kernel [i, j] = probability of moving by (i - 1, j - 1): check with the model's own
    prediction of a point belief."""
    net = build_model(ModelConfig(kind="qmdpnet", hidden=8), seed=0)
    with torch.no_grad():
        logits = torch.full((9, 5), -30.0)
        for a in range(5):
            logits[(a * 2) % 9, a] = 30.0  # action a puts (almost) all mass on one tap
        net.transition.filter_logits.copy_(logits)
    shown = kernels.orient(kernels.network_kernels(net, "filter").detach().double().numpy(), "filter")
    belief = torch.zeros(1, 5, 5, dtype=torch.float64)
    belief[0, 2, 2] = 1.0
    table = net.transition.filter_table().double()
    for a in range(5):
        i, j = np.unravel_index(np.argmax(shown[a, 0]), (3, 3))
        for exact in (False, True):
            moved = predict(table, torch.zeros(1, 5, 5, dtype=torch.long), belief, torch.tensor([a]), exact=exact)
            r, c = np.unravel_index(int(moved[0].argmax()), (5, 5))
            assert (r - 2, c - 2) == (i - 1, j - 1)


def test_kernels_cli_writes_png_pdf_and_sheets(ckpts, tmp_path):
    out, sheet = tmp_path / "k.png", tmp_path / "sheet.png"
    rc = cli.main(["figures", "kernels", "--checkpoint", str(ckpts["qmdpnet"]), "--checkpoint",
                   str(ckpts["transnet"]), "--out", str(out), "--pdf", "--sheet", str(sheet)])
    assert rc == 0
    assert image_size(out) == ("PNG", expected_size((2.5 * 3 + 0.7, 2.9)))
    assert (tmp_path / "k.pdf").read_bytes().startswith(b"%PDF")
    fmt, (w, h) = image_size(sheet)
    assert fmt == "PNG" and w > 1000 and h > 800
    # V2: 81 classes; the blocked-south class is 3; the sheet mosaic holds every kernel
    v2 = kernels.load_kernels(ckpts["v2"])
    assert v2.probs.shape == (5, 81, 3, 3) and v2.max_feature == 2
    assert "c=3: obstacle S" in kernels.panels_for(v2)[1][0]
    mosaic, tiles = kernels.sheet_mosaic(v2.probs)
    assert len(tiles) == 5 * 81
    for a, c, r0, c0 in tiles[::37]:
        np.testing.assert_array_equal(mosaic[r0:r0 + 3, c0:c0 + 3], v2.probs[a, c])
    assert np.isnan(mosaic).sum() == mosaic.size - 5 * 81 * 9
    kernels.save_sheet(v2, tmp_path / "v2.png")
    assert image_size(tmp_path / "v2.png")[0] == "PNG"


def test_kernels_bad_input_is_one_line_error(ckpts, tmp_path, capsys):
    assert cli.main(["figures", "kernels", "--checkpoint", str(ckpts["transnet"]), "--out", str(tmp_path / "k.jpg")]) == 2
    assert cli.main(["figures", "kernels", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "k.png")]) == 2
    assert cli.main(["figures", "kernels", "--checkpoint", str(ckpts["transnet"]), "--classes", "16",
                     "--out", str(tmp_path / "k.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert not list(tmp_path.iterdir())  # nothing partial left behind


# ------------------------------------------------------------------------------------------------- curves


def write_run(d, kind, epochs, decay_at, snapshot_every=5):
    d.mkdir(parents=True)
    (d / "snapshots").mkdir()
    rows, lr, decays, best, best_loss = [], 1e-3, 0, 1, np.inf
    for e in range(1, epochs + 1):
        if e in decay_at:
            decays += 1
            lr = 1e-3 * 0.8 ** decays
        valid = 1.0 / e + 0.05 * (e % 3)
        if valid < best_loss:
            best, best_loss = e, valid
        rows.append([e, 2.0 * e, 1.1 / e, valid, lr, decays, best, 0])
        if e % snapshot_every == 0:
            (d / "snapshots" / f"epoch_{e:04d}.pt").write_bytes(b"")
    with (d / "log.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["epoch", "seconds", "train_loss", "valid_loss", "lr", "decays", "best_epoch", "stage"])
        w.writerows(rows)
    (d / "config.json").write_text(json.dumps({"model_config": {"kind": kind}}))


def test_curves_read_and_plot(tmp_path):
    write_run(tmp_path / "q", "qmdpnet", 23, decay_at={12, 18})
    write_run(tmp_path / "t", "transnet", 17, decay_at={9})
    q = curves.read_log(tmp_path / "q")
    assert q.label == "qmdpnet" and len(q.epoch) == 23
    np.testing.assert_array_equal(q.decay_epochs, [12, 18])
    np.testing.assert_array_equal(q.snapshots, [5, 10, 15, 20])
    assert q.best_epoch == int(np.argmin(q.valid_loss)) + 1
    out = tmp_path / "c.png"
    assert cli.main(["figures", "curves", "--run", str(tmp_path / "q"), "--run", f"transnet={tmp_path / 't'}",
                     "--title", "Grid 10x10 S", "--out", str(out), "--pdf"]) == 0
    assert image_size(out) == ("PNG", expected_size((7.0, 5.0)))
    assert (tmp_path / "c.pdf").read_bytes().startswith(b"%PDF")
    assert cli.main(["figures", "curves", "--run", str(tmp_path / "q"), "--x", "seconds", "--linear",
                     "--out", str(tmp_path / "s.png")]) == 0


def test_curves_bad_log(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "log.csv").write_text("epoch,train_loss\n1,0.5\n")
    with pytest.raises(TransnetError, match="missing columns"):
        curves.read_log(tmp_path / "r")
    with pytest.raises(TransnetError, match="not found"):
        curves.read_log(tmp_path / "nowhere")


# ---------------------------------------------------------------------------------------- agents for paths


class Oracle:
    """Reads the true state and follows a shortest path on the current ground truth (numpy BFS)."""

    def reset(self, sim):
        self.sim = sim

    def images_changed(self, sim, changed):
        pass

    def act(self, prev_action, prev_obs, active):
        free = np.pad(self.sim.grids == 0, ((0, 0), (1, 1), (1, 1)))
        N, H, W = self.sim.grids.shape
        d = np.full(free.shape, np.inf)
        d[np.arange(N), self.sim.goals // W + 1, self.sim.goals % W + 1] = 0
        for _ in range(H * W):
            near = np.minimum.reduce([np.roll(d, s, ax) for s, ax in ((1, 1), (-1, 1), (1, 2), (-1, 2))]) + 1
            d = np.where(free, np.minimum(d, near), np.inf)
        r, c = self.sim.state // W + 1, self.sim.state % W + 1
        cost = np.stack([d[np.arange(N), r + MOVES[a, 0], c + MOVES[a, 1]] for a in range(4)], axis=1)
        return np.argmin(cost, axis=1)


def check_path(positions, W, start):
    steps = np.abs(np.diff(positions // W)) + np.abs(np.diff(positions % W))
    assert positions[0] == start and steps.max() <= 1


# ------------------------------------------------------------------------------------------------ dynmaze


@pytest.fixture(scope="module")
def v2_set(tmp_path_factory):
    from transnet.domains import dynmaze as dm
    from transnet.domains.registry import get_domain

    sc = dm.build_scenarios(get_domain("dynmaze_v2"), envs=2, per_env=2, seed=11)
    sc.scen_swaps[:] = False
    sc.scen_swaps[:, 3] = True  # a swap right after the first moves, in every scenario
    path = tmp_path_factory.mktemp("dyn") / "v2.npz"
    write_scenarios(path, sc)
    return path, sc


def test_dynmaze_episode_gate_states(v2_set):
    _, sc = v2_set
    ep = dynmaze.choose_episode(sc, agent=Oracle())
    assert ep.success and list(ep.swap_steps) == [3]
    assert ep.positions[-1] == ep.goal
    check_path(ep.positions, 9, ep.start)
    np.testing.assert_array_equal(ep.move_gate, (np.arange(ep.steps) > 3).astype(int))  # A until t = 3, then B
    assert set(ep.gates.tolist()) == set(sc.gates[sc.scen_env[ep.scenario]].tolist())


def test_dynmaze_figure_with_the_expert(v2_set, tmp_path):
    path, _ = v2_set
    out = tmp_path / "dyn.png"
    assert cli.main(["figures", "dynmaze", "--scenarios", str(path), "--scenario", "1", "--out", str(out), "--pdf"]) == 0
    assert image_size(out) == ("PNG", expected_size((8.2, 4.4)))
    assert (tmp_path / "dyn.pdf").read_bytes().startswith(b"%PDF")


def test_dynmaze_needs_gates(tmp_path):
    sc = small_map_set()
    write_scenarios(tmp_path / "s.npz", sc)
    assert cli.main(["figures", "dynmaze", "--scenarios", str(tmp_path / "s.npz"), "--out", str(tmp_path / "d.png")]) == 2
    assert not (tmp_path / "d.png").exists()


# --------------------------------------------------------------------------------------------------- maps


def small_map_set(n=2):
    grid = np.ones((12, 20), np.uint8)
    grid[1:-1, 1:-1] = 0
    grid[4:9, 6] = 1
    grid[2:6, 13] = 1
    H, W = grid.shape
    starts = np.array([1 * W + 1, 10 * W + 2, 5 * W + 3][:n], np.int32)
    goals = np.array([9 * W + 17, 2 * W + 18, 7 * W + 10][:n], np.int32)
    b0 = np.zeros((n, H, W), np.float32)
    b0.reshape(n, -1)[np.arange(n), starts] = 1.0
    return ScenarioSet(
        meta=dict(domain="map_d", H=H, W=W, p_move=1.0, p_obs=1.0, limit=40, K=6, seed=0),
        maps=grid[None], scen_env=np.zeros(n, np.int32), scen_start=starts, scen_goal=goals, scen_b0=b0,
        scen_seed=np.arange(1, n + 1, dtype=np.uint64),
    )


def test_map_trajectories_are_the_episodes(tmp_path):
    sc = small_map_set()
    paths = maps.record(Oracle(), sc, np.arange(2), "oracle")
    for traj, start, goal in zip(paths, sc.scen_start, sc.scen_goal):
        assert traj.success and traj.positions[-1] == goal and traj.steps == len(traj.positions) - 1
        check_path(traj.positions, 20, start)


def test_maps_cli_networks_and_expert(ckpts, tmp_path):
    sc = small_map_set()
    write_scenarios(tmp_path / "s.npz", sc)
    save_npz(tmp_path / "grid.npz", {"grid": sc.maps[0]})
    out = tmp_path / "m.png"
    assert cli.main(["figures", "maps", "--scenarios", str(tmp_path / "s.npz"), "--grid", str(tmp_path / "grid.npz"),
                     "--agent", f"qmdpnet={ckpts['qmdpnet']}", "--agent", f"transnet={ckpts['transnet']}",
                     "--expert", "--count", "2", "--threads", "1", "--out", str(out)]) == 0
    panel_h = maps.PANEL_WIDTH * 12 / 20 + 0.45
    assert image_size(out) == ("PNG", expected_size((maps.PANEL_WIDTH + 0.4, 2 * panel_h)))
    # the map alone
    assert cli.main(["figures", "maps", "--grid", str(tmp_path / "grid.npz"), "--out", str(tmp_path / "g.png")]) == 0
    assert image_size(tmp_path / "g.png")[0] == "PNG"
    # a grid that is not the set's map
    other = sc.maps[0].copy()
    other[5, 5] = 1
    save_npz(tmp_path / "other.npz", {"grid": other})
    assert cli.main(["figures", "maps", "--scenarios", str(tmp_path / "s.npz"), "--grid", str(tmp_path / "other.npz"),
                     "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
