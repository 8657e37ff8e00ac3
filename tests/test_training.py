"""Training: TF1 RMSProp, BPTT streams, the patience schedule, resumable deterministic runs, CLI errors."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

from transnet.cli import main as cli_main
from transnet.data.format import TrajectoryDataset, write_dataset
from transnet.io import meta_array, save_npz
from transnet.models import ModelConfig, build_model
from transnet.training import trainer as trainer_mod
from transnet.training.checkpoint import load_checkpoint, load_torch
from transnet.training.config import RuntimeConfig, TrainConfig
from transnet.training.data import load_dataset, obs_code_to_bits, split_by_env
from transnet.training.optim import TF1RMSProp, clip_grad_global_norm_
from transnet.training.schedule import PlateauSchedule
from transnet.training.streams import TrainStreams, block_counts, gather_blocks, validation_plan

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _restore_process_state():
    """Trainer.run sets torch's thread count and seeds the global RNGs: undo it for the other test files."""
    threads, np_state, torch_state = torch.get_num_threads(), np.random.get_state(), torch.get_rng_state()
    yield
    torch.set_num_threads(threads)
    np.random.set_state(np_state)
    torch.set_rng_state(torch_state)


# --- fixtures -------------------------------------------------------------------------------------

def make_dataset(path: Path, n_envs: int = 10, per_env: int = 4, H: int = 6, W: int = 6, seed: int = 0,
                 domain: str = "grid10_d", v2: bool = False, max_len: int = 14, drop_meta: tuple = ()) -> Path:
    """Random but valid trajectories (layout of docs/ARCHITECTURE.md); physics is irrelevant here."""
    rng = np.random.default_rng(seed)
    maps = (rng.random((n_envs, H, W)) < 0.2).astype(np.uint8)
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    images = maps.copy()
    n = n_envs * per_env
    lens = rng.integers(2, max_len + 1, size=n)
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
    S = int(lens.sum())
    actions = rng.integers(0, 5, size=S)
    actions[offsets] = 4
    b0 = rng.random((n, H, W)).astype(np.float32) * (1 - maps.repeat(per_env, axis=0))
    b0 /= b0.sum(axis=(1, 2), keepdims=True)
    step_image = np.repeat(np.arange(n_envs), per_env).repeat(lens)
    if v2:  # two images per environment (gate A or B open = 2), switching at random steps
        images = np.concatenate([maps, maps])[np.arange(2 * n_envs).reshape(2, -1).T.reshape(-1)]
        images[0::2, 2, 2] = images[1::2, 3, 3] = 2
        step_image = 2 * step_image + rng.integers(0, 2, S)
    meta = {"domain": domain, "H": H, "W": W, "p_move": 1.0, "p_obs": 1.0, "limit": 40, "seed": seed}
    write_dataset(path, TrajectoryDataset(
        meta=meta, maps=maps, images=images,
        traj_env=np.repeat(np.arange(n_envs), per_env), traj_start=rng.integers(0, H * W, n),
        traj_goal=rng.integers(0, H * W, n), traj_b0=b0, traj_offset=offsets, traj_len=lens,
        traj_success=np.ones(n, bool), traj_collisions=np.zeros(n), step_state=rng.integers(0, H * W, S),
        step_action=actions, step_obs=rng.integers(0, 16, S), step_image=step_image,
    ))
    if drop_meta:
        arrays = dict(np.load(path))
        meta = json.loads(str(arrays["meta"]))
        for k in drop_meta:
            del meta[k]
        save_npz(path, {**arrays, "meta": meta_array(meta)})
    return path


@pytest.fixture
def dataset(tmp_path) -> Path:
    return make_dataset(tmp_path / "train.npz")


def small_cfg(data: Path, **kw) -> TrainConfig:
    base = dict(data=str(data), model="qmdpnet", seed=3, max_epochs=8, snapshot_every=3, hidden=8, k_iterations=3,
                batch_size=8, patience_first=1, patience_rest=1, max_decays=2)
    base.update(kw)
    return TrainConfig(**base)


RT = RuntimeConfig(threads=1, device="cpu", progress=False)


def read_log(run_dir: Path, drop_seconds: bool = True) -> list[dict]:
    with open(run_dir / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    if drop_seconds:
        for r in rows:
            r.pop("seconds")
    return rows


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# --- optimiser ------------------------------------------------------------------------------------

def test_rmsprop_matches_tf1_update_by_hand():
    p = nn.Parameter(torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64))
    opt = TF1RMSProp([p], lr=1e-3, decay=0.9, momentum=0.0, epsilon=1e-10)
    grads = [np.array([0.3, -2.0, 0.0]), np.array([-0.1, 1.5, 4.0])]
    w, ms = p.detach().numpy().copy(), np.ones(3)  # TF1: mean square starts at ONE
    for g in grads:
        p.grad = torch.tensor(g)
        opt.step()
        ms = 0.9 * ms + 0.1 * g * g
        w = w - 1e-3 * g / np.sqrt(ms + 1e-10)
        np.testing.assert_allclose(p.detach().numpy(), w, rtol=0, atol=1e-15)
    # first step of a fresh accumulator is ~lr*g/sqrt(0.9 + 0.1 g^2), not PyTorch's ~lr*sqrt(10)*sign(g)
    assert abs((0.5 - (0.5 - 1e-3 * 0.3 / math.sqrt(0.9 + 0.009))) - 1e-3 * 0.3 / math.sqrt(0.909)) < 1e-15


def test_rmsprop_momentum_and_state_roundtrip():
    p = nn.Parameter(torch.tensor([1.0], dtype=torch.float64))
    opt = TF1RMSProp([p], lr=0.1, decay=0.5, momentum=0.9)
    p.grad = torch.tensor([2.0], dtype=torch.float64)
    opt.step()
    ms, mom = 0.5 + 0.5 * 4.0, 0.1 * 2.0 / math.sqrt(0.5 + 0.5 * 4.0 + 1e-10)
    assert p.item() == pytest.approx(1.0 - mom, abs=1e-15)
    opt2 = TF1RMSProp([p], lr=0.1, decay=0.5, momentum=0.9)
    opt2.load_state_dict(opt.state_dict())
    p.grad = torch.tensor([1.0], dtype=torch.float64)
    opt2.step()
    ms = 0.5 * ms + 0.5
    mom = 0.9 * mom + 0.1 / math.sqrt(ms + 1e-10)
    assert p.item() == pytest.approx(1.0 - 0.1 * 2.0 / math.sqrt(2.5 + 1e-10) - mom, abs=1e-15)


def test_clip_global_norm_like_tf():
    a, b = nn.Parameter(torch.zeros(2)), nn.Parameter(torch.zeros(1))
    a.grad, b.grad = torch.tensor([3.0, 0.0]), torch.tensor([4.0])
    norm = clip_grad_global_norm_([a, b], 1.0)
    assert norm.item() == pytest.approx(5.0)
    assert torch.allclose(a.grad, torch.tensor([0.6, 0.0])) and torch.allclose(b.grad, torch.tensor([0.8]))
    a.grad, b.grad = torch.tensor([0.3, 0.0]), torch.tensor([0.4])
    clip_grad_global_norm_([a, b], 1.0)  # below the norm: untouched, exactly
    assert torch.equal(a.grad, torch.tensor([0.3, 0.0])) and torch.equal(b.grad, torch.tensor([0.4]))


def _lockstep(monkeypatch, kernels: str, scales, resume_at=None):
    """A reference network (clip_grad_global_norm_ + step) and one stepped by ``clipped_step`` with
    $TRANSNET_KERNELS = ``kernels``, on the same random gradients; yields (ref, fast, opts, norms) per step."""
    import copy

    from transnet.models import ModelConfig, build_model
    monkeypatch.setenv("TRANSNET_KERNELS", kernels)
    ref, fast = build_model(ModelConfig(), seed=0), build_model(ModelConfig(), seed=0)
    opt_ref = TF1RMSProp(ref.parameters(), lr=1e-3, decay=0.9, momentum=0.5)
    opt_fast = TF1RMSProp(fast.parameters(), lr=1e-3, decay=0.9, momentum=0.5)
    g = torch.Generator().manual_seed(0)
    for step, scale in enumerate(scales):
        for p, q in zip(ref.parameters(), fast.parameters()):
            p.grad = torch.randn(p.shape, generator=g) * scale
            q.grad = p.grad.clone()
        n_ref = clip_grad_global_norm_(ref.parameters(), 1.0)
        opt_ref.step()
        n_fast = opt_fast.clipped_step(1.0)
        yield ref, fast, opt_ref, opt_fast, n_ref, n_fast
        if step == resume_at:  # resume: a fresh optimiser from the saved state
            old, opt_fast = opt_fast, TF1RMSProp(fast.parameters(), lr=1e-3, decay=0.9, momentum=0.5)
            opt_fast.load_state_dict(copy.deepcopy(old.state_dict()))  # as from a file: no shared tensors


def test_clipped_step_tensor_path_equals_clip_then_step_bitwise_across_a_state_roundtrip(monkeypatch):
    # the flat-buffer tensor path (CUDA, or TRANSNET_KERNELS=tensor) against the two reference calls, on a real
    # network's 16 tensors, with clipping active and not, and after load_state_dict (which replaces the state)
    for ref, fast, opt_ref, opt_fast, n_ref, n_fast in _lockstep(monkeypatch, "tensor", [10.0, 0.01, 3.0, 0.1, 5.0],
                                                                 resume_at=2):
        assert torch.equal(n_ref, n_fast)
        for p, q in zip(ref.parameters(), fast.parameters()):
            assert torch.equal(p, q)
    for p, q in zip(ref.parameters(), fast.parameters()):
        assert torch.equal(opt_ref.state[p]["ms"], opt_fast.state[q]["ms"])
        assert torch.equal(opt_ref.state[p]["mom"], opt_fast.state[q]["mom"])


def test_clipped_step_kernel_agrees_to_rounding_and_resumes_bitwise(monkeypatch):
    # the CPU kernel (cpu_kernels.rmsprop_clipped) against the two reference calls: its norms are float64 sums
    # rounded once and its square roots correctly rounded (torch's float32 reductions and vectorised sqrt are
    # not), so the two agree to rounding, with clipping active and not; and a state round trip changes no bit
    scales = [10.0, 0.01, 3.0, 0.1, 5.0, 1e-3]
    runs = []
    for resume_at in (None, 2):
        for ref, fast, opt_ref, opt_fast, n_ref, n_fast in _lockstep(monkeypatch, "auto", scales, resume_at):
            assert n_fast.item() == pytest.approx(n_ref.item(), rel=1e-6)
            for p, q in zip(ref.parameters(), fast.parameters()):
                torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-8)
        for p, q in zip(ref.parameters(), fast.parameters()):
            torch.testing.assert_close(opt_fast.state[q]["ms"], opt_ref.state[p]["ms"], rtol=1e-5, atol=0)
        runs.append([q.detach().clone() for q in fast.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*runs))


# --- schedule -------------------------------------------------------------------------------------

def test_schedule_follows_scripted_losses():
    s = PlateauSchedule(lr0=1e-3, decay=0.8, patience_first=2, patience_rest=1, max_decays=2)
    losses = [5.0, 4.0, 4.0, 4.5, 4.1, 3.0, 3.5, 3.6, 3.4, 3.1]
    got = [s.update(v) for v in losses]
    improved = [d.improved for d in got]
    # a tie (epoch 3) is not an improvement (QN: argmin picks the first)
    assert improved == [True, True, False, False, False, True, False, False, False, False]
    # 3 epochs without improvement > patience 2 at epoch 5; then > 1 at epoch 8 and epoch 10
    assert [i + 1 for i, d in enumerate(got) if d.decay] == [5, 8]
    assert [i + 1 for i, d in enumerate(got) if d.stop] == [10]
    assert got[4].lr == pytest.approx(8e-4) and got[7].lr == pytest.approx(6.4e-4)
    assert s.best_epoch == 6 and s.best_loss == 3.0 and s.n_decays == 2
    with pytest.raises(RuntimeError):
        s.update(1.0)
    s2 = PlateauSchedule.from_state_dict(PlateauSchedule(patience_first=4).state_dict())
    assert s2.patience == 4 and s2.lr == 1e-3


# --- streams --------------------------------------------------------------------------------------

def test_streams_assign_in_stream_order_and_persist(dataset):
    n_blocks = np.array([1, 3, 2, 1, 2])
    trajs = np.arange(10, 15)
    one = TrainStreams(trajs, n_blocks, batch_size=2, seed=1)
    assert one.batches_per_epoch == 4
    plan = one.take(9)
    # every stream runs its trajectories' blocks 0..n-1 in a row; a new one starts with isstart
    for s in range(2):
        col_t, col_b = plan.traj[:, s], plan.block[:, s]
        for i in range(len(col_t)):
            if col_b[i] == 0:
                assert plan.isstart[i, s]
            else:
                assert col_t[i] == col_t[i - 1] and col_b[i] == col_b[i - 1] + 1
    # the first pass hands every trajectory out exactly once before the second pass starts
    starts = [(i, s, plan.traj[i, s]) for i in range(9) for s in range(2) if plan.block[i, s] == 0]
    first_five = [t for _, _, t in sorted(starts)[:5]]
    assert sorted(first_five) == list(trajs)
    again = TrainStreams(trajs, n_blocks, batch_size=2, seed=1)
    a, b = again.take(4), again.take(5)  # epoch boundaries do not reset streams
    assert np.array_equal(np.concatenate([a.traj, b.traj]), plan.traj)
    assert np.array_equal(np.concatenate([a.block, b.block]), plan.block)
    restored = TrainStreams(trajs, n_blocks, batch_size=2, seed=1)
    partial = TrainStreams(trajs, n_blocks, batch_size=2, seed=1)
    partial.take(4)
    restored.load_state_dict(json.loads(json.dumps(partial.state_dict())))
    assert np.array_equal(restored.take(5).traj, b.traj)
    assert not np.array_equal(TrainStreams(trajs, n_blocks, 2, seed=2).take(9).traj, plan.traj)


def test_gather_blocks_pairs_padding_and_images(tmp_path):
    data = load_dataset(make_dataset(tmp_path / "v2.npz", domain="dynmaze_v2", v2=True))
    assert len(data.images) == 20 and len(np.unique(data.step_image)) == 20
    t = 5
    L = int(data.traj_len[t])
    n_blocks = block_counts(np.array([L - 1]), 4)
    plan = TrainStreams(np.array([t]), n_blocks, batch_size=1, seed=0).take(int(n_blocks[0]))
    b = gather_blocks(data, plan, steps=4, lim_traj_len=100)
    off = int(data.traj_offset[t])
    w = b.weights.reshape(-1)
    assert w.sum() == L - 1 and (w[: L - 1] == 1).all()  # pairs t = 0..L-2, then padding
    np.testing.assert_array_equal(b.actions.reshape(-1)[: L - 1], data.step_action[off: off + L - 1])
    np.testing.assert_array_equal(b.labels.reshape(-1)[: L - 1], data.step_action[off + 1: off + L])
    np.testing.assert_array_equal(b.obs.reshape(-1, 4)[: L - 1], obs_code_to_bits(data.step_obs[off: off + L - 1]))
    assert (b.actions.reshape(-1)[L - 1:] == 0).all() and (b.labels.reshape(-1)[L - 1:] == 0).all()
    np.testing.assert_array_equal(b.image[:, 0], data.step_image[off + 4 * np.arange(len(b))])
    assert b.isstart[0, 0] == 1 and (b.isstart[1:, 0] == 0).all()
    short = gather_blocks(data, TrainStreams(np.array([t]), np.array([1]), 1, 0).take(1), steps=4, lim_traj_len=1)
    assert short.weights.sum() == 1  # lim_traj_len truncates
    np.testing.assert_array_equal(obs_code_to_bits(np.array([8, 1, 6])), [[1, 0, 0, 0], [0, 0, 0, 1], [0, 1, 1, 0]])


def test_validation_plan_covers_each_pair_once(dataset):
    data = load_dataset(dataset)
    _, valid = split_by_env(data, 0.9)
    assert set(data.traj_env[valid]) == {9}
    nb = block_counts(data.traj_len[valid] - 1, 4)
    plan = validation_plan(valid, nb, batch_size=3)
    b = gather_blocks(data, plan, 4, 100)
    assert b.weights.sum() == (data.traj_len[valid] - 1).sum()
    assert (plan.isstart[0] == 1).all() and not plan.active[-1].all() or len(valid) % 3 == 0
    for t, k in zip(valid, nb):
        assert ((plan.traj == t) & plan.active).sum() == k


# --- training runs --------------------------------------------------------------------------------

def run_dir_files(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def test_losses_average_over_entries_with_padding(dataset, tmp_path):
    def zero_policy(cfg, seed):  # f_pi = 0: uniform logits whatever the belief
        net = build_model(ModelConfig.from_dict(cfg), seed=seed)
        nn.init.zeros_(net.f_pi.weight)
        nn.init.zeros_(net.f_pi.bias)
        return net

    cfg = small_cfg(dataset, max_epochs=1, lr=1e-30)
    tr = trainer_mod.Trainer(cfg, tmp_path / "run", RT, model_factory=zero_policy)
    res = tr.run()
    v = tr.stages[0].valid
    active_blocks = (v.weights.sum(axis=2) > 0).sum()  # idle streams at the end of the pass do not count
    assert active_blocks < v.weights.shape[0] * v.weights.shape[1]
    expected = math.log(5) * v.weights.sum() / (4 * active_blocks)  # padding inside a block counts
    assert res.best_valid_loss == pytest.approx(expected, rel=1e-6)
    feed = tr.stages[0]
    streams = TrainStreams(feed.train_trajs, feed.train_blocks, cfg.batch_size, cfg.seed)
    w = gather_blocks(tr.data, streams.take(streams.batches_per_epoch), 4, 100).weights
    assert 0 < w.mean() < 1  # training: CE x weight averaged over all T x B entries of every batch
    train_loss = float(read_log(tmp_path / "run")[0]["train_loss"])
    assert train_loss == pytest.approx(math.log(5) * w.mean(), rel=1e-6)


def test_interrupt_and_resume_equals_uninterrupted(dataset, tmp_path, monkeypatch):
    cfg = small_cfg(dataset, max_epochs=12, snapshot_every=2, lr=0.1)
    full = trainer_mod.Trainer(cfg, tmp_path / "full", RT).run()
    assert full.reason == "schedule" and 2 <= full.epochs < 12  # decays and the stop are exercised
    log_full = read_log(tmp_path / "full")
    assert {r["decays"] for r in log_full} == {"0", "1", "2"}

    class Crash(Exception):
        pass

    real_save = trainer_mod.ckpt.save_torch
    calls = {"n": 0}

    def crash_after_state(path, obj):  # dies right after epoch 3's state is on disk
        real_save(path, obj)
        if Path(path).name == "state.pt" and obj["epoch"] == 3:
            raise Crash

    monkeypatch.setattr(trainer_mod.ckpt, "save_torch", crash_after_state)
    with pytest.raises(Crash):
        trainer_mod.Trainer(cfg, tmp_path / "resumed", RT).run()

    def crash_before_state(path, obj):  # epoch 5's outputs written, its state not
        if Path(path).name == "state.pt" and obj["epoch"] == 5:
            calls["n"] += 1
            raise Crash
        real_save(path, obj)

    monkeypatch.setattr(trainer_mod.ckpt, "save_torch", crash_before_state)
    with pytest.raises(Crash):
        trainer_mod.Trainer(cfg, tmp_path / "resumed", RT).run()
    assert calls["n"] == 1 and len(read_log(tmp_path / "resumed")) == 5
    # Snakemake deletes a failed job's outputs; the resume state rebuilds them
    for p in ["best.pt", "log.csv", "snapshots/epoch_0002.pt", "snapshots/epoch_0004.pt"]:
        (tmp_path / "resumed" / p).unlink()
    (tmp_path / "resumed" / "snapshots").rmdir()
    monkeypatch.setattr(trainer_mod.ckpt, "save_torch", real_save)
    res = trainer_mod.Trainer(cfg, tmp_path / "resumed", RT).run()
    assert res.resumed_from == 4 and res.epochs == full.epochs and res.best_epoch == full.best_epoch

    assert read_log(tmp_path / "resumed") == log_full
    assert run_dir_files(tmp_path / "resumed") == run_dir_files(tmp_path / "full")
    for name in ["best.pt"] + [f"snapshots/{p.name}" for p in (tmp_path / "full" / "snapshots").iterdir()]:
        a, b = load_checkpoint(tmp_path / "full" / name), load_checkpoint(tmp_path / "resumed" / name)
        assert_same_weights(a["state_dict"], b["state_dict"])
        assert a["epoch"] == b["epoch"] and a["kind"] == b["kind"]
    fa, fb = load_torch(tmp_path / "full/resume/state.pt"), load_torch(tmp_path / "resumed/resume/state.pt")
    assert_same_weights(fa["model"], fb["model"])
    assert fa["streams"] == fb["streams"] and fa["schedule"] == fb["schedule"]
    for k, v in fa["optimizer"]["state"].items():
        assert torch.equal(v["ms"], fb["optimizer"]["state"][k]["ms"])
    # rerunning a finished run changes nothing
    again = trainer_mod.Trainer(cfg, tmp_path / "resumed", RT).run()
    assert again.epochs == full.epochs and again.resumed_from == full.epochs


def test_best_snapshots_and_wall_clock(dataset, tmp_path):
    cfg = small_cfg(dataset, max_epochs=7, snapshot_every=2, patience_first=50)
    res = trainer_mod.Trainer(cfg, tmp_path / "run", RT).run()
    assert res.reason == "max_epochs" and res.epochs == 7
    rows = read_log(tmp_path / "run", drop_seconds=False)
    assert [int(r["epoch"]) for r in rows] == list(range(1, 8))
    seconds = [float(r["seconds"]) for r in rows]
    assert all(b > a for a, b in zip(seconds, seconds[1:]))
    snaps = sorted((tmp_path / "run" / "snapshots").iterdir())
    assert [p.name for p in snaps] == ["epoch_0002.pt", "epoch_0004.pt", "epoch_0006.pt"]
    times = []
    for p in snaps:
        c = torch.load(p, weights_only=True)
        assert c["kind"] == "snapshot" and c["model_config"]["hidden"] == 8
        assert c["train_seconds"] == pytest.approx(seconds[c["epoch"] - 1], abs=1e-3)
        times.append(c["train_seconds"])
    assert times == sorted(times)
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    valid = [float(r["valid_loss"]) for r in rows]
    assert best["kind"] == "best" and best["epoch"] == int(np.argmin(valid)) + 1 == int(rows[-1]["best_epoch"])
    assert set(best) == {"model_config", "state_dict", "epoch", "train_seconds", "kind"}
    state = load_torch(tmp_path / "run" / "resume" / "state.pt")
    assert_same_weights(best["state_dict"], state["model"])  # the converged policy is the best one
    cfg_json = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg_json["train"]["max_epochs"] == 7 and cfg_json["model_config"]["kind"] == "qmdpnet"


def test_validation_loss_scores_weights_like_the_log(dataset, tmp_path):
    """Trainer.validation_loss rescoring a run's checkpoints gives the log's valid_loss of their epochs
    (the recipe probe scores foreign weights this way), per curriculum stage, and writes nothing."""
    cfg = small_cfg(dataset, max_epochs=4, snapshot_every=2, patience_first=50, curriculum=(2, 100))
    trainer_mod.Trainer(cfg, tmp_path / "run", RT).run()
    rows = read_log(tmp_path / "run")
    probe = trainer_mod.Trainer(cfg, tmp_path / "probe", RT)
    for snap in ("epoch_0002.pt", "epoch_0004.pt"):
        c = torch.load(tmp_path / "run" / "snapshots" / snap, weights_only=True)
        model = build_model(ModelConfig(**c["model_config"]))
        model.load_state_dict(c["state_dict"])
        row = rows[c["epoch"] - 1]
        assert probe.validation_loss(model, int(row["stage"])) == pytest.approx(float(row["valid_loss"]), rel=1e-6)
    assert rows[1]["stage"] == "0" and probe.validation_loss(model, 0) != probe.validation_loss(model, 1)
    assert not (tmp_path / "probe").exists()


def test_snapshot_dir_exists_before_the_first_snapshot(dataset, tmp_path):
    trainer_mod.Trainer(small_cfg(dataset, max_epochs=1, snapshot_every=50), tmp_path / "run", RT).run()
    assert (tmp_path / "run" / "snapshots").is_dir() and not any((tmp_path / "run" / "snapshots").iterdir())


def test_curriculum_stages_count_epochs_cumulatively(dataset, tmp_path):
    cfg = small_cfg(dataset, max_epochs=30, curriculum=(2, 100), patience_first=0, patience_rest=0, max_decays=1,
                    lr=0.1)
    res = trainer_mod.Trainer(cfg, tmp_path / "run", RT).run()
    rows = read_log(tmp_path / "run")
    stages = [int(r["stage"]) for r in rows]
    assert stages == sorted(stages) and set(stages) == {0, 1} and res.reason == "schedule"
    first1 = stages.index(1)
    assert rows[first1]["decays"] == "0" and int(rows[first1]["best_epoch"]) == first1 + 1
    assert res.best_epoch > first1


def test_cli_run_reproducible_from_saved_config(dataset, tmp_path, capsys):
    args = ["train", "--data", str(dataset), "--model", "transnet", "--out-dir", str(tmp_path / "a"), "--seed", "5",
            "--max-epochs", "4", "--hidden", "8", "--k", "3", "--batch-size", "8", "--threads", "1",
            "--device", "cpu", "--no-progress"]
    assert cli_main(args) == 0
    rec = json.loads((tmp_path / "a" / "config.json").read_text())
    assert rec["train"]["seed"] == 5 and rec["model_config"]["max_feature"] == 1
    assert cli_main(["train", "--config", str(tmp_path / "a" / "config.json"), "--out-dir", str(tmp_path / "b"),
                     "--threads", "1", "--no-progress"]) == 0
    assert read_log(tmp_path / "a") == read_log(tmp_path / "b")
    assert_same_weights(load_checkpoint(tmp_path / "a" / "best.pt")["state_dict"],
                        load_checkpoint(tmp_path / "b" / "best.pt")["state_dict"])
    # a different setting on an existing run directory is refused, not mixed in
    capsys.readouterr()
    assert cli_main(args[:-5] + ["--seed", "6", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "different configuration" in err and "seed" in err


def test_directory_without_a_completed_epoch_takes_a_new_configuration(dataset, tmp_path, capsys):
    """A chunk's job started at its deadline leaves config.json and a 0-epoch sessions.csv row and nothing else;
    a later call with another configuration (e.g. a changed seed) starts the run there instead of refusing."""
    out = tmp_path / "run"
    args = ["train", "--data", str(dataset), "--model", "qmdpnet", "--out-dir", str(out), "--max-epochs", "2",
            "--hidden", "8", "--k", "3", "--batch-size", "8", "--threads", "1", "--device", "cpu", "--no-progress"]
    assert cli_main(args + ["--seed", "1"]) == 0
    for rel in ("best.pt", "log.csv", "resume", "snapshots"):  # what a stop before the first epoch leaves behind
        shutil.rmtree(out / rel) if (out / rel).is_dir() else (out / rel).unlink()
    assert cli_main(args + ["--seed", "2"]) == 0
    assert json.loads((out / "config.json").read_text())["train"]["seed"] == 2
    rows = list(csv.DictReader(open(out / "sessions.csv")))
    assert len(rows) == 1 and rows[0]["epoch_start"] == "0" and rows[0]["status"] == "finished"
    # once an epoch has completed, another configuration is refused again
    capsys.readouterr()
    assert cli_main(args + ["--seed", "3"]) == 2
    assert "different configuration" in capsys.readouterr().err


@pytest.mark.parametrize("case", ["missing", "not_npz", "no_key", "meta", "v2_on_binary", "v2_meta_binary",
                                  "neg_epochs", "few"])
def test_bad_input_one_line_error_and_no_output(case, tmp_path, capsys):
    data = tmp_path / "d.npz"
    extra = []
    if case == "not_npz":
        data.write_text("hello")
    elif case == "no_key":
        make_dataset(data)
        arrays = dict(np.load(data))
        del arrays["step_obs"]
        save_npz(data, arrays)
    elif case == "meta":
        make_dataset(data, drop_meta=("H",))
    elif case == "v2_on_binary":
        make_dataset(data)
        extra = ["--max-feature", "2"]
    elif case == "v2_meta_binary":
        make_dataset(data, domain="dynmaze_v2")
    elif case == "neg_epochs":
        make_dataset(data)
        extra = ["--max-epochs", "-3"]
    elif case == "few":
        make_dataset(data, n_envs=10, per_env=1, max_len=2)
        extra = ["--batch-size", "100"]
    out = tmp_path / "run"
    code = cli_main(["train", "--data", str(data), "--model", "transnet", "--out-dir", str(out), "--seed", "1",
                     "--no-progress", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and "\n" not in err
    assert not out.exists()
    expected = {"missing": "not found", "not_npz": "not a readable", "no_key": "step_obs", "meta": "'H'",
                "v2_on_binary": "81-class", "v2_meta_binary": "binary", "neg_epochs": "max_epochs",
                "few": "fewer than one batch"}[case]
    assert expected in err


def test_v2_images_select_81_classes(tmp_path):
    data = make_dataset(tmp_path / "v2.npz", domain="dynmaze_v2", v2=True)
    tr = trainer_mod.Trainer(small_cfg(data, model="transnet", max_epochs=2), tmp_path / "run", RT)
    assert tr.model_config["max_feature"] == 2
    tr.run()
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["model_config"]["max_feature"] == 2 and build_model(ModelConfig.from_dict(best["model_config"]))
    with pytest.raises(Exception, match="max_feature"):
        trainer_mod.Trainer(small_cfg(data, model="transnet", max_feature=1), tmp_path / "run", RT)


def test_kill_9_and_rerun_gives_the_same_run(dataset, tmp_path):
    args = ["--data", str(dataset), "--model", "transnet", "--seed", "2", "--max-epochs", "14",
            "--snapshot-every", "3", "--hidden", "8", "--k", "3", "--batch-size", "8", "--patience-first", "3",
            "--patience-rest", "1", "--max-decays", "2", "--threads", "1", "--device", "cpu", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def cmd(out: Path) -> list[str]:
        return [sys.executable, "-m", "transnet", "train", *args, "--out-dir", str(out)]

    assert cli_main(["train", *args, "--out-dir", str(tmp_path / "full")]) == 0  # reference, in-process
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        log = killed / "log.csv"
        if log.is_file() and len(log.read_text().splitlines()) >= 3:  # two epochs done: kill mid-run
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    subprocess.run(cmd(killed), check=True, env=env, capture_output=True)
    assert read_log(killed) == read_log(tmp_path / "full")
    assert run_dir_files(killed) == run_dir_files(tmp_path / "full")
    assert_same_weights(load_checkpoint(killed / "best.pt")["state_dict"],
                        load_checkpoint(tmp_path / "full" / "best.pt")["state_dict"])
