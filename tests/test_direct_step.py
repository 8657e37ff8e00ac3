"""The trainer's CPU step without autograd (``direct_step.loss_and_grad``): the same loss, carried belief and gradients,
bit for bit, as ``forward_loss`` + ``backward()``, and the same training runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from transnet.models import ModelConfig, build_model, direct_step
from transnet.training import trainer as trainer_mod
from transnet.training.optim import TF1RMSProp

from test_training import RT, assert_same_weights, make_dataset, read_log, small_cfg


def _batch(batch=7, height=6, width=7, steps=4, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    maps = (torch.rand(batch, height, width, generator=g) < 0.25).to(dtype)
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    goal = torch.zeros(batch, height * width, dtype=dtype)
    goal[torch.arange(batch), torch.randint(0, height * width, (batch,), generator=g)] = 1
    b0 = torch.rand(batch, height, width, generator=g, dtype=dtype) * (1 - maps)
    b0 = b0 / b0.sum((1, 2), keepdim=True)
    actions = torch.randint(0, 5, (batch, steps), generator=g)
    obs = torch.randint(0, 2, (batch, steps, 4), generator=g).to(dtype)
    belief = torch.rand(batch, height, width, generator=g, dtype=dtype)
    isstart = (torch.rand(batch, generator=g) < 0.5).to(dtype)
    labels = torch.randint(0, 5, (batch, steps), generator=g)
    weights = (torch.rand(batch, steps, generator=g) < 0.8).to(dtype)
    return (maps, goal.view(batch, height, width), b0, isstart, actions, obs, belief), labels, weights


CONFIGS = [dict(kind="qmdpnet"), dict(kind="transnet"), dict(kind="transnet", exact_belief=True),
           dict(kind="qmdpnet", image_encoding="onehot", max_feature=2)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: "-".join(f"{v}" for v in c.values()))
def test_loss_belief_and_every_gradient_are_the_autograd_bits(cfg, dtype):
    inputs, labels, weights = _batch(dtype=dtype)
    if cfg.get("image_encoding") == "onehot":
        inputs[0][:, 2, 3] = 2  # a third image value
    ref, net = (build_model(ModelConfig(**cfg), seed=1).to(dtype) for _ in range(2))
    total, last_ref = ref.forward_loss(*inputs, labels, weights)
    loss_ref = total / 28
    loss_ref.backward()
    assert direct_step.supported(net, *inputs)
    loss, last = direct_step.loss_and_grad(net, *inputs, labels, weights, 28)
    assert torch.equal(loss, loss_ref.detach()) and not loss.requires_grad
    assert torch.equal(last, last_ref) and last.dtype == dtype
    for (name, p), q in zip(ref.named_parameters(), net.parameters()):
        assert q.grad is not None and q.grad.shape == p.shape and torch.equal(q.grad, p.grad), name
    # the validation pass's forward without gradients: forward_loss's bits
    with torch.no_grad():
        total_ref, _ = ref.forward_loss(*inputs, labels, weights)
    total, last = direct_step.block_loss(net, *inputs, labels, weights)
    assert torch.equal(total, total_ref) and torch.equal(last, last_ref)
    # a second call replaces the gradients (no zero_grad needed), with the same bits for the same inputs
    before = [q.grad.clone() for q in net.parameters()]
    direct_step.loss_and_grad(net, *inputs, labels, weights, 28)
    assert all(torch.equal(a, q.grad) for a, q in zip(before, net.parameters()))


def test_optimiser_takes_the_flat_gradient_buffer_with_the_same_bits():
    inputs, labels, weights = _batch(seed=3)
    nets = [build_model(ModelConfig(kind="transnet"), seed=2) for _ in range(2)]
    opts = [TF1RMSProp(n.parameters(), lr=1e-2) for n in nets]
    for _ in range(3):
        direct_step.loss_and_grad(nets[0], *inputs, labels, weights, 28)
        flat = nets[0].f_pi.weight.grad._base
        opts[0].clipped_step(0.5)
        nets[1].zero_grad(set_to_none=True)
        (nets[1].forward_loss(*inputs, labels, weights)[0] / 28).backward()
        assert nets[1].f_pi.weight.grad._base is None  # separate tensors: concatenated
        opts[1].clipped_step(0.5)
        assert nets[0].f_pi.weight.grad._base is flat  # the buffer is not scaled by the clipping
    assert_same_weights(nets[0].state_dict(), nets[1].state_dict())


def test_supported_only_where_the_fused_kernels_run(monkeypatch):
    inputs, _, _ = _batch()
    assert not direct_step.supported(build_model(ModelConfig(kind="transnet_learned"), seed=0), *inputs)
    net = build_model(ModelConfig(kind="qmdpnet"), seed=0)
    assert direct_step.supported(net, *inputs)
    assert not direct_step.supported(net, inputs[0].double())  # dtypes differ
    monkeypatch.setenv("TRANSNET_KERNELS", "tensor")
    assert not direct_step.supported(net, *inputs)


@pytest.mark.parametrize("model", ["qmdpnet", "transnet"])
def test_training_runs_are_the_same_with_and_without_autograd(tmp_path, monkeypatch, model):
    data = make_dataset(tmp_path / "train.npz", domain="grid10_s" if model == "transnet" else "grid10_d")
    cfg = small_cfg(data, model=model, max_epochs=4)
    trainer_mod.train(cfg, tmp_path / "direct", RT)
    calls = []
    real = direct_step.supported
    monkeypatch.setattr(direct_step, "supported", lambda *a: calls.append(real(*a)) or False)
    trainer_mod.train(cfg, tmp_path / "autograd", RT)
    assert calls and all(calls)  # the direct step would have run
    assert read_log(tmp_path / "direct") == read_log(tmp_path / "autograd")
    for name in ("best.pt", "resume/state.pt"):
        a, b = (torch.load(tmp_path / d / name, weights_only=False) for d in ("direct", "autograd"))
        key = "model" if "model" in a else "state_dict"
        assert_same_weights(a[key], b[key])
    assert np.isfinite([float(r["train_loss"]) for r in read_log(tmp_path / "direct")]).all()
