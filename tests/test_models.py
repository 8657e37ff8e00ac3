"""The networks (transnet.models): shapes, invariants, exactness of the fast paths, and parity with the
QMDP-Net authors' released weights (SPEC §4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from transnet.errors import TransnetError
from transnet.models import ModelConfig, PlanContext, build_model, count_parameters
from transnet.models.authors import AUTHORS_VARIABLES, authors_state_dict, load_authors_npz
from transnet.models.transition import class_map, predict
from transnet.models.value_iteration import value_iteration, value_iteration_reference

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REFERENCE = SHARED / "qmdpnet_reference"

torch.set_num_threads(1)


def random_maps(batch, height, width, seed, p=0.3):
    g = torch.Generator().manual_seed(seed)
    maps = (torch.rand(batch, height, width, generator=g) < p).double()
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    return maps


def random_inputs(batch, height, width, steps, seed):
    g = torch.Generator().manual_seed(seed)
    maps = random_maps(batch, height, width, seed)
    goal = torch.zeros(batch, height * width, dtype=torch.float64)
    goal[torch.arange(batch), torch.randint(0, height * width, (batch,), generator=g)] = 1
    b0 = torch.rand(batch, height, width, generator=g, dtype=torch.float64) * (1 - maps)
    b0 = b0 / b0.sum(dim=(1, 2), keepdim=True)
    actions = torch.randint(0, 5, (batch, steps), generator=g)
    obs = torch.randint(0, 2, (batch, steps, 4), generator=g).double()
    return maps, goal.view(batch, height, width), b0, actions, obs


def net64(kind="qmdpnet", seed=0, **kw):
    return build_model(ModelConfig(kind=kind, **kw), seed=seed).double()


# --- configuration, size, initialisation -----------------------------------------------------------------

def test_parameter_counts_match_spec():
    assert count_parameters(build_model(ModelConfig(kind="qmdpnet"))) == 8183
    assert count_parameters(build_model(ModelConfig(kind="transnet", max_feature=1))) == 9533
    assert count_parameters(build_model(ModelConfig(kind="transnet", max_feature=2))) == 15383


def test_config_validation_and_round_trip():
    cfg = ModelConfig(kind="transnet", exact_belief=True, k_iterations=7)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.num_classes == 16 and ModelConfig().num_classes == 1
    assert ModelConfig().k_for(9, 12) == 36 and cfg.k_for(9, 12) == 7
    with pytest.raises(TransnetError, match="kind"):
        ModelConfig(kind="vin")
    with pytest.raises(TransnetError, match="unknown model config keys"):
        ModelConfig.from_dict({"kind": "qmdpnet", "layers": 3})


def test_initialisation_follows_spec_and_is_seeded():
    net = build_model(ModelConfig(kind="transnet"), seed=3)
    for logits in (net.transition.planner_logits, net.transition.filter_logits):
        assert logits.min() >= 1 / 9 - 2 / 90 - 1e-7 and logits.max() <= 1 / 9 + 2 / 90 + 1e-7
        assert abs(float(logits.detach().mean()) - 1 / 9) < 2e-3
    w = net.f_r.conv0.weight  # fan_in = 2 * 3 * 3
    std = 1 / np.sqrt(18)
    assert float(w.detach().abs().max()) <= 2 * std + 1e-6 and abs(float(w.detach().std()) - 0.88 * std) < 0.1 * std
    assert float(net.f_r.conv0.bias.detach().abs().max()) == 0
    again = build_model(ModelConfig(kind="transnet"), seed=3)
    other = build_model(ModelConfig(kind="transnet"), seed=4)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), again.state_dict().values()))
    assert not torch.equal(net.f_pi.weight, other.f_pi.weight)


def test_every_kernel_sums_to_one_over_its_taps():
    for cfg in (ModelConfig(), ModelConfig(kind="transnet"), ModelConfig(kind="transnet", max_feature=2)):
        net = build_model(cfg, seed=1)
        with torch.no_grad():
            net.transition.planner_logits.normal_(0, 3)  # far from the near-uniform init
        for table in (net.transition.planner_table(), net.transition.filter_table()):
            assert table.shape == (cfg.num_classes, cfg.num_actions, 9)
            assert torch.allclose(table.sum(-1), torch.ones(()), atol=1e-6)
            assert float(table.detach().min()) > 0


# --- class map -------------------------------------------------------------------------------------------

def test_class_map_matches_the_papers_example():
    image = torch.zeros(1, 5, 5)
    image[0, 1, 2] = 1  # north of (2, 2)
    image[0, 2, 3] = 1  # east of (2, 2)
    c = class_map(image, max_feature=1)
    assert c[0, 2, 2] == 5  # "blocked by obstacles in only its north and east side: c(s) = 1 + 0 + 4 + 0 = 5"
    assert c[0, 0, 0] == 1 + 8  # out-of-grid north and west count as obstacles
    assert c[0, 3, 2] == 0 and c[0, 1, 3] == 2 * 1 + 8 * 1  # (1, 3): (2, 3) to the south, (1, 2) to the west
    three = torch.zeros(1, 3, 3)
    three[0, 0, 1], three[0, 1, 0] = 2, 1  # north value 2, west value 1 for the centre
    assert class_map(three, max_feature=2)[0, 1, 1] == 2 + 27 * 1


def test_class_map_rejects_values_beyond_max_feature():
    with pytest.raises(TransnetError, match="max_feature"):
        class_map(torch.full((1, 3, 3), 2.0), max_feature=1)
    net = build_model(ModelConfig(kind="transnet"))
    with pytest.raises(TransnetError):
        net.plan(torch.full((1, 4, 4), 2.0), torch.zeros(1, 4, 4))


# --- value iteration: the fast backward is the exact gradient --------------------------------------------

@pytest.mark.parametrize("backend", ["fused", "tensor"])
@pytest.mark.parametrize("num_classes", [1, 16])
@pytest.mark.parametrize("k", [1, 2, 7])
def test_value_iteration_matches_plain_autograd(num_classes, k, backend):
    g = torch.Generator().manual_seed(k + num_classes)
    batch, actions, height, width = 3, 5, 5, 6
    reward = torch.randn(batch, actions, height, width, generator=g, dtype=torch.float64, requires_grad=True)
    logits = torch.randn(9, actions * num_classes, generator=g, dtype=torch.float64)
    table = torch.softmax(logits, 0).view(9, actions, num_classes).permute(2, 1, 0).contiguous().requires_grad_()
    if num_classes == 1:
        classes = torch.zeros(batch, height, width, dtype=torch.long)
    else:
        classes = class_map(random_maps(batch, height, width, seed=k), 1)
    fast = value_iteration(reward, table, classes, k, backend)
    plain = value_iteration_reference(reward, table, classes, k)
    torch.testing.assert_close(fast, plain, rtol=1e-12, atol=1e-12)
    upstream = torch.randn(fast.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad(fast, (reward, table), upstream)
    want = torch.autograd.grad(plain, (reward, table), upstream)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("backend", ["fused", "tensor"])
@pytest.mark.parametrize("num_classes", [1, 16])
def test_value_iteration_ties_go_to_the_first_maximal_action(num_classes, backend):
    # actions 1 and 3 get the same reward and kernel: every cell has a tie; the gradient takes action 1
    g = torch.Generator().manual_seed(num_classes)
    reward = torch.randn(2, 5, 5, 5, generator=g, dtype=torch.float64)
    reward[:, 3] = reward[:, 1] + 1.0  # make the tied pair the maximum almost everywhere
    reward[:, 1] += 1.0
    reward.requires_grad_()
    table = torch.softmax(torch.randn(num_classes, 5, 9, generator=g, dtype=torch.float64), -1)
    table[:, 3] = table[:, 1]
    table.requires_grad_()
    classes = (class_map(random_maps(2, 5, 5, seed=1), 1) if num_classes > 1
               else torch.zeros(2, 5, 5, dtype=torch.long))
    fast = value_iteration(reward, table, classes, 6, backend)
    plain = value_iteration_reference(reward, table, classes, 6)
    upstream = torch.randn(fast.shape, generator=g, dtype=torch.float64)
    for a, b in zip(torch.autograd.grad(fast, (reward, table), upstream),
                    torch.autograd.grad(plain, (reward, table), upstream)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("backend", ["fused", "tensor"])
def test_value_iteration_gradcheck(backend):
    g = torch.Generator().manual_seed(0)
    reward = torch.randn(2, 5, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    table = torch.softmax(torch.randn(16, 5, 9, generator=g, dtype=torch.float64), -1).requires_grad_()
    classes = torch.randint(0, 16, (2, 4, 3), generator=g)
    assert torch.autograd.gradcheck(lambda r, t: value_iteration(r, t, classes, 4, backend), (reward, table))


@pytest.mark.parametrize("backend", ["fused", "tensor"])
def test_value_iteration_without_grad_equals_with_grad(backend):
    reward = torch.randn(4, 5, 6, 6)
    table = torch.softmax(torch.randn(16, 5, 9), -1)
    classes = class_map(random_maps(4, 6, 6, seed=1).float(), 1)
    with torch.inference_mode():
        a = value_iteration(reward, table, classes, 10, backend)
    b = value_iteration(reward.requires_grad_(), table, classes, 10, backend)
    assert torch.equal(a, b.detach())


# --- the network against a plain conv2d implementation of SPEC §4.1 ----------------------------------------

def conv_reference_plan(net, image, goal, k):
    """SPEC §4.1 with F.conv2d (f_Z as two convolutions) and the plain VI; float64."""
    x = torch.stack([image, goal], 1)
    r = F.conv2d(F.relu(F.conv2d(x, net.f_r.conv0.weight, net.f_r.conv0.bias, padding=1)),
                 net.f_r.conv1.weight, net.f_r.conv1.bias)
    z = torch.sigmoid(F.conv2d(F.conv2d(image.unsqueeze(1), net.f_z.conv0.weight, net.f_z.conv0.bias, padding=1),
                               net.f_z.conv1.weight, net.f_z.conv1.bias))
    z = z / (z.sum(1, keepdim=True) + 1e-8)
    q = value_iteration_reference(r, net.transition.planner_table(), net.transition.classes(image), k)
    return q, z


@pytest.mark.parametrize("kind", ["qmdpnet", "transnet"])
def test_plan_equals_conv_reference(kind):
    net = net64(kind, seed=2)
    maps, goal, *_ = random_inputs(3, 7, 8, 1, seed=5)
    ctx = net.plan(maps, goal, k=9)
    q, z = conv_reference_plan(net, maps, goal, 9)
    torch.testing.assert_close(ctx.q, q, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ctx.z, z, rtol=1e-10, atol=1e-10)
    assert ctx.q.shape == (3, 5, 7, 8) and ctx.z.shape == (3, 17, 7, 8) and ctx.classes.shape == (3, 7, 8)


def conv_reference_forward(net, image, goal, b0, actions, obs):
    """The whole network written plainly (conv2d, plain VI, conv-then-mask belief update; paper-literal)."""
    q, z = conv_reference_plan(net, image, goal, net.cfg.k_for(*image.shape[1:]))
    batch, height, width = image.shape
    A, C = net.cfg.num_actions, net.cfg.num_classes
    onehot = F.one_hot(net.transition.classes(image), C).permute(0, 3, 1, 2).to(image.dtype).unsqueeze(1)
    weight = net.transition.filter_table().permute(1, 0, 2).reshape(A * C, 1, 3, 3)  # channel a*C + c
    b, logits = b0, []
    for t in range(actions.shape[1]):
        allb = F.conv2d(b.unsqueeze(1), weight, padding=1).view(batch, A, C, height, width)
        pred = (allb * onehot).sum(2)[torch.arange(batch), actions[:, t]]
        b = pred * (z * net.f_o(obs[:, t]).view(batch, -1, 1, 1)).sum(1)
        b = b / (b.sum((1, 2), keepdim=True) + 1e-8)
        logits.append(net.f_pi((q * b.unsqueeze(1)).sum((2, 3))))
    return torch.stack(logits, 1)


@pytest.mark.parametrize("kind", ["qmdpnet", "transnet"])
def test_gradients_equal_those_of_a_plain_autograd_implementation(kind):
    net = net64(kind, seed=5)
    with torch.no_grad():  # nonzero biases: no structural ties in value iteration
        for name, p in net.named_parameters():
            if name.endswith("bias"):
                p.normal_(0, 0.1)
    maps, goal, b0, actions, obs = random_inputs(4, 7, 6, 3, seed=11)
    labels = torch.randint(0, 5, (4, 3), generator=torch.Generator().manual_seed(0))
    ours, _ = net(maps, goal, b0, torch.ones(4), actions, obs, b0)
    plain = conv_reference_forward(net, maps, goal, b0, actions, obs)
    torch.testing.assert_close(ours, plain, rtol=1e-10, atol=1e-10)
    params = list(net.parameters())
    got = torch.autograd.grad(F.cross_entropy(ours.reshape(-1, 5), labels.view(-1)), params)
    want = torch.autograd.grad(F.cross_entropy(plain.reshape(-1, 5), labels.view(-1)), params)
    for (name, _), a, b in zip(net.named_parameters(), got, want):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=lambda m: f"{name}: {m}")


def test_transnet_with_identical_classes_reproduces_qmdpnet():
    qn = net64("qmdpnet", seed=7)
    for exact in (False, True):
        tn = net64("transnet", seed=8, exact_belief=exact)
        state = qn.state_dict()
        for name in ("planner_logits", "filter_logits"):  # (9, A) -> (9, A*C), channel a*C + c
            state[f"transition.{name}"] = state[f"transition.{name}"].repeat_interleave(16, dim=1)
        tn.load_state_dict(state)
        maps, goal, b0, actions, obs = random_inputs(4, 8, 9, 5, seed=int(exact))
        isstart = torch.ones(4)
        want, wb = qn(maps, goal, b0, isstart, actions, obs, b0)
        got, gb = tn(maps, goal, b0, isstart, actions, obs, b0)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gb, wb, rtol=1e-12, atol=1e-12)


# --- belief prediction: paper-literal vs exact -------------------------------------------------------------

def loop_predict(table, classes, belief, action, exact):
    """b'(s') from explicit cell loops: literal reads the class at the destination, exact at the source."""
    height, width = belief.shape
    out = np.zeros((height, width))
    for r in range(height):
        for c in range(width):
            for n in range(9):
                rr, cc = r + n // 3 - 1, c + n % 3 - 1
                if not (0 <= rr < height and 0 <= cc < width):
                    continue
                cls = classes[rr, cc] if exact else classes[r, c]
                out[r, c] += table[cls, action, n] * belief[rr, cc]
    return out


def test_belief_prediction_matches_cell_loops():
    g = torch.Generator().manual_seed(0)
    table = torch.softmax(torch.randn(16, 5, 9, generator=g, dtype=torch.float64), -1)
    maps = random_maps(2, 5, 6, seed=3)
    classes = class_map(maps, 1)
    belief = torch.rand(2, 5, 6, generator=g, dtype=torch.float64)
    action = torch.tensor([1, 3])
    for exact in (False, True):
        got = predict(table, classes, belief, action, exact)
        for i in range(2):
            want = loop_predict(table.numpy(), classes[i].numpy(), belief[i].numpy(), int(action[i]), exact)
            np.testing.assert_allclose(got[i].numpy(), want, rtol=1e-12, atol=1e-14)


def test_exact_and_literal_belief_differ_only_where_classes_vary():
    g = torch.Generator().manual_seed(1)
    table = torch.softmax(torch.randn(16, 5, 9, generator=g, dtype=torch.float64) * 2, -1)
    belief = torch.rand(1, 6, 6, generator=g, dtype=torch.float64)
    action = torch.tensor([0])
    varied = class_map(random_maps(1, 6, 6, seed=2), 1)
    assert len(varied.unique()) > 3
    literal, exact = predict(table, varied, belief, action, False), predict(table, varied, belief, action, True)
    assert not torch.allclose(literal, exact)
    uniform = class_map(torch.ones(1, 6, 6, dtype=torch.float64), 1)  # every neighbour blocked: one class
    assert len(uniform.unique()) == 1
    torch.testing.assert_close(predict(table, uniform, belief, action, False),
                               predict(table, uniform, belief, action, True), rtol=1e-13, atol=1e-15)
    # the exact prediction moves mass without creating any: away from the border it sums to the prior
    inner = torch.zeros(1, 6, 6, dtype=torch.float64)
    inner[0, 2:4, 2:4] = torch.rand(2, 2, generator=g, dtype=torch.float64)
    assert abs(float(predict(table, varied, inner, action, True).sum() - inner.sum())) < 1e-12
    assert abs(float(predict(table, varied, inner, action, False).sum() - inner.sum())) > 1e-4


def test_network_belief_flag_changes_transnet_only():
    maps, goal, b0, actions, obs = random_inputs(3, 7, 7, 4, seed=9)
    isstart = torch.ones(3)
    for kind, should_differ in (("qmdpnet", False), ("transnet", True)):
        literal, exact = net64(kind, seed=4), net64(kind, seed=4, exact_belief=True)
        with torch.no_grad():  # make the classes' kernels really different
            for net in (literal, exact):
                torch.manual_seed(0)
                net.transition.filter_logits.normal_(0, 2)
        a, _ = literal(maps, goal, b0, isstart, actions, obs, b0)
        b, _ = exact(maps, goal, b0, isstart, actions, obs, b0)
        assert (not torch.allclose(a, b)) == should_differ


# --- training and evaluation API -------------------------------------------------------------------------

@pytest.mark.parametrize("cfg", [ModelConfig(), ModelConfig(kind="transnet"),
                                 ModelConfig(kind="transnet", exact_belief=True)])
def test_gradients_reach_every_parameter(cfg):
    net = build_model(cfg, seed=0)
    maps, goal, b0, actions, obs = (t.float() if t.is_floating_point() else t for t in random_inputs(6, 8, 8, 4, 1))
    logits, _ = net(maps, goal, b0, torch.ones(6), actions, obs, b0, k=6)
    loss = F.cross_entropy(logits.reshape(-1, 5), torch.randint(0, 5, (24,)))
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and float(p.grad.abs().max()) > 0, name
    assert logits.shape == (6, 4, 5)


@pytest.mark.parametrize("backend", ["fused", "tensor"])
@pytest.mark.parametrize("kind", ["qmdpnet", "transnet"])
def test_forward_loss_equals_forward_then_weighted_cross_entropy(monkeypatch, kind, backend):
    # the trainer's loss: on CPU the policy head and the weighted CE are one fused node (network._PolicyLoss)
    monkeypatch.setenv("TRANSNET_KERNELS", backend)
    net = net64(kind, seed=3)
    maps, goal, b0, actions, obs = random_inputs(5, 6, 7, 4, seed=8)
    g = torch.Generator().manual_seed(9)
    labels = torch.randint(0, 5, (5, 4), generator=g)
    weights = (torch.rand(5, 4, generator=g) < 0.7).double()
    loss, last = net.forward_loss(maps, goal, b0, torch.ones(5), actions, obs, b0, labels, weights)
    logits, last_ref = net(maps, goal, b0, torch.ones(5), actions, obs, b0)
    ref = (F.cross_entropy(logits.reshape(-1, 5), labels.view(-1), reduction="none") * weights.view(-1)).sum()
    assert loss.shape == () and loss.dtype == torch.float64
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=1e-12)
    assert torch.equal(last, last_ref) and not last.requires_grad
    params = list(net.parameters())
    for a, b, (name, _) in zip(torch.autograd.grad(3 * loss, params), torch.autograd.grad(3 * ref, params),
                               net.named_parameters()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=lambda m: f"{name}: {m}")
    with torch.no_grad():  # validation passes run it without a graph
        assert float(net.forward_loss(maps, goal, b0, torch.ones(5), actions, obs, b0, labels, weights)[0]) == \
            pytest.approx(float(ref), rel=1e-12)


def test_forward_carries_the_belief_across_blocks():
    net = net64("transnet", seed=1)
    maps, goal, b0, actions, obs = random_inputs(2, 6, 6, 8, seed=4)
    whole, end = net(maps, goal, b0, torch.ones(2), actions, obs, b0)
    first, mid = net(maps, goal, b0, torch.ones(2), actions[:, :4], obs[:, :4], b0)
    second, end2 = net(maps, goal, b0, torch.zeros(2), actions[:, 4:], obs[:, 4:], mid)
    torch.testing.assert_close(torch.cat([first, second], 1), whole)
    torch.testing.assert_close(end2, end)
    assert not end.requires_grad
    restarted, _ = net(maps, goal, b0, torch.tensor([1.0, 0.0]), actions[:, 4:], obs[:, 4:], mid)
    torch.testing.assert_close(restarted[1], second[1])
    assert not torch.allclose(restarted[0], second[0])


def test_stepwise_api_equals_forward():
    net = net64("transnet", seed=2, exact_belief=True)
    maps, goal, b0, actions, obs = random_inputs(3, 6, 7, 5, seed=6)
    logits, _ = net(maps, goal, b0, torch.ones(3), actions, obs, b0)
    ctx = net.plan(maps, goal)
    b = b0
    for t in range(5):
        b = net.belief_step(ctx, b, actions[:, t], obs[:, t])
        torch.testing.assert_close(net.policy(ctx, b), logits[:, t])
        torch.testing.assert_close(b.sum(dim=(1, 2)), torch.ones(3, dtype=torch.float64))


def test_plan_context_index_and_update():
    net = net64("transnet", seed=3)
    maps, goal, *_ = random_inputs(5, 6, 6, 1, seed=8)
    new_maps = random_maps(5, 6, 6, seed=99)
    ctx = net.plan(maps, goal)
    sub = ctx.index(torch.tensor([3, 1]))
    assert sub.batch_size == 2 and torch.equal(sub.q[0], ctx.q[3]) and torch.equal(sub.classes[1], ctx.classes[1])
    changed = torch.tensor([False, True, False, True, False])
    ctx.update(changed, net.plan(new_maps[changed], goal[changed]))
    mixed = torch.where(changed.view(-1, 1, 1), new_maps, maps)
    fresh = net.plan(mixed, goal)
    for name in ("q", "z", "classes"):
        torch.testing.assert_close(getattr(ctx, name), getattr(fresh, name), rtol=1e-12, atol=1e-12)
    ctx.update(torch.tensor([0]), fresh.index(torch.tensor([4])))  # long indices, as the evaluator does
    assert torch.equal(ctx.q[0], fresh.q[4])
    assert ctx.class_onehot().shape == (5, 16, 6, 6) and torch.all(ctx.class_onehot().sum(1) == 1)
    assert isinstance(ctx, PlanContext)


def test_k_is_overridable_per_call():
    net = net64("qmdpnet", seed=0)
    maps, goal, *_ = random_inputs(2, 5, 5, 1, seed=1)
    assert not torch.allclose(net.plan(maps, goal).q, net.plan(maps, goal, k=3).q)
    torch.testing.assert_close(net.plan(maps, goal).q, net.plan(maps, goal, k=15).q)  # default 3*max(H, W)


def test_onehot_image_encoding_for_v2_images():
    net = net64("transnet", seed=0, max_feature=2, image_encoding="onehot")
    assert net.f_r.conv0.in_channels == 4 and net.f_z.conv0.in_channels == 3
    maps, goal, b0, actions, obs = random_inputs(2, 6, 6, 2, seed=3)
    maps[0, 2, 2] = 2
    logits, _ = net(maps, goal, b0, torch.ones(2), actions, obs, b0)
    assert torch.isfinite(logits).all()


# --- the authors' weights ----------------------------------------------------------------------------------

def test_authors_loader_rejects_bad_files(tmp_path):
    bad = {name: np.zeros(shape, np.float32) for name, (_, shape, _) in AUTHORS_VARIABLES.items()}
    bad["planner/w_T_conv"] = np.zeros((9, 4), np.float32)
    with pytest.raises(TransnetError, match="w_T_conv"):
        authors_state_dict(bad, "x.npz")
    del bad["filter/w_O_fc_1"]
    np.savez(tmp_path / "w.npz", **{k.replace("/", "_"): v for k, v in bad.items()})
    with pytest.raises(TransnetError, match="missing keys"):
        load_authors_npz(tmp_path / "w.npz")
    with pytest.raises(TransnetError, match="not found"):
        load_authors_npz(tmp_path / "absent.npz")


def numpy_qmdpnet_logits(w, env, goal_state, b0, inputs, k=30):
    """A plain float64 numpy QMDP-Net forward (SPEC §4.1, TF NHWC conventions of the authors' README)."""
    height, width = env.shape

    def conv(x, kernel, bias):  # x (H, W, Cin), kernel (kh, kw, Cin, Cout): cross-correlation, zero 'SAME'
        kh = kernel.shape[0]
        pad = kh // 2
        xp = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
        out = np.zeros((height, width, kernel.shape[3])) + bias
        for u in range(kh):
            for v in range(kh):
                out += xp[u:u + height, v:v + width, :] @ kernel[u, v]
        return out

    def transition(x, logits):  # x (H, W) -> (H, W, A)
        e = np.exp(logits - logits.max(0))
        kern = (e / e.sum(0)).reshape(3, 3, 1, -1)
        return conv(x[:, :, None], kern, 0.0)

    def softmax(v):
        e = np.exp(v - v.max())
        return e / e.sum()

    goal = np.zeros(height * width)
    goal[goal_state] = 1
    theta = np.stack([env, goal.reshape(height, width)], axis=2)
    reward = conv(np.maximum(conv(theta, w["planner/w_R_conv_0"], w["planner/b_R_conv_0"]), 0),
                  w["planner/w_R_conv_1"], w["planner/b_R_conv_1"])
    value = np.zeros((height, width))
    for _ in range(k):
        q = transition(value, w["planner/w_T_conv"]) + reward
        value = q.max(axis=2)
    z = conv(conv(env[:, :, None], w["filter/w_Z_conv_0"], w["filter/b_Z_conv_0"]),
             w["filter/w_Z_conv_1"], w["filter/b_Z_conv_1"])
    z = 1 / (1 + np.exp(-z))
    z = z / (z.sum(axis=2, keepdims=True) + 1e-8)
    b = b0
    out = []
    for action, bits in inputs:
        predicted = transition(b, w["filter/w_T_conv"])[:, :, action]
        w_obs = softmax(np.tanh(bits @ w["filter/w_O_fc_0"] + w["filter/b_O_fc_0"]) @ w["filter/w_O_fc_1"]
                        + w["filter/b_O_fc_1"])
        b = predicted * (z @ w_obs)
        b = b / (b.sum() + 1e-8)
        out.append((q * b[:, :, None]).sum(axis=(0, 1)) @ w["planner/w_pi_fc_0"] + w["planner/b_pi_fc_0"])
    return np.array(out)


@pytest.mark.shared
def test_parity_with_the_authors_weights_on_their_test_trajectories():
    weights, data = REFERENCE / "grid10_det_weights.npz", REFERENCE / "grid10_det_test.hdf5"
    if not (weights.is_file() and data.is_file()):
        pytest.skip(f"QMDP-Net reference files not found under {REFERENCE}")
    h5py = pytest.importorskip("h5py")
    with h5py.File(data, "r") as f:
        envs, samples, steps, bs = f["envs"][:], f["samples"][:], f["steps"][:], f["bs"][:]
    w = {k: v.astype(np.float64) for k, v in np.load(weights).items()}
    n = 50
    env_id, goal_state, step_id, length = (samples[:n, i] for i in range(4))
    # teacher forcing: input (a_t, bits(o_t)) for t = 0..L-2, label a_{t+1}; o = 8E + 4S + 2W + 1N
    t_max = int(length.max()) - 1
    actions = np.zeros((n, t_max), np.int64)
    bits = np.zeros((n, t_max, 4))
    for i in range(n):
        rows = steps[step_id[i]:step_id[i] + length[i]]
        actions[i, :length[i] - 1] = rows[:-1, 1]
        o = rows[:-1, 2]
        bits[i, :length[i] - 1] = np.stack([(o >> 3) & 1, (o >> 2) & 1, (o >> 1) & 1, o & 1], axis=1)
    images = envs[env_id].astype(np.float64)
    goals = np.zeros((n, 100))
    goals[np.arange(n), goal_state] = 1

    for dtype, tol in ((torch.float64, 1e-5), (torch.float32, 1e-4)):
        net = load_authors_npz(weights).to(dtype)
        with torch.no_grad():
            logits, _ = net(torch.as_tensor(images), torch.as_tensor(goals.reshape(n, 10, 10)),
                            torch.as_tensor(bs[:n].reshape(n, 10, 10)), torch.ones(n), torch.as_tensor(actions),
                            torch.as_tensor(bits), torch.zeros(n, 10, 10))
        logits = logits.double().numpy()
        total = agree = 0
        for i in range(n):
            steps_i = int(length[i]) - 1
            inputs = [(int(actions[i, t]), bits[i, t]) for t in range(steps_i)]
            want = numpy_qmdpnet_logits(w, images[i], int(goal_state[i]), bs[i].reshape(10, 10), inputs)
            got = logits[i, :steps_i]
            np.testing.assert_allclose(got, want, rtol=tol, atol=tol, err_msg=f"trajectory {i}, {dtype}")
            assert np.array_equal(got.argmax(1), want.argmax(1)), f"trajectory {i}, {dtype}"
            labels = steps[step_id[i] + 1:step_id[i] + length[i], 1]
            agree += int((got.argmax(1) == labels).sum())
            total += steps_i
        # the authors' README: 336 steps, argmax = expert's next action at 99.1 % of them
        assert total == 336 and round(100 * agree / total, 1) == 99.1


def test_planning_under_inference_mode_first_does_not_break_training_later():
    net = build_model(ModelConfig(kind="transnet"), seed=0)
    maps, goal, b0, actions, obs = (t.float() if t.is_floating_point() else t for t in random_inputs(2, 11, 13, 2, 0))
    with torch.inference_mode():  # e.g. an evaluation before any training step, on a new grid size
        net.plan(maps, goal)
    logits, _ = net(maps, goal, b0, torch.ones(2), actions, obs, b0)
    logits.sum().backward()
    assert net.transition.planner_logits.grad is not None
