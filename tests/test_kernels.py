"""The fused CPU kernels (transnet.models.cpu_kernels) against the tensor-op paths they replace, and the
backend choice (transnet.models.backend)."""

from __future__ import annotations

import pytest
import torch

from transnet.errors import TransnetError
from transnet.models import ModelConfig, build_model
from transnet.models import backend as kernel_backend
from transnet.models.belief_filter import filter_and_act, filter_beliefs
from transnet.models.patches import distinct_patches, distinct_rows, gather_columns, patch_columns
from transnet.models.transition import class_map
from transnet.models.value_iteration import value_iteration
from test_models import random_maps  # tests/ is on sys.path (pytest prepends a test file's directory)

torch.set_num_threads(1)


def vi_both_backends(reward, table, classes, k, upstream):
    """{backend: (Q_K, dL/dreward, dL/dtable)} for the fused kernels and the tensor ops."""
    out = {}
    for backend in ("fused", "tensor"):
        q = value_iteration(reward, table, classes, k, backend)
        out[backend] = (q, *torch.autograd.grad(q, (reward, table), upstream))
    return out


def filter_inputs(num_classes, seed, batch=3, height=5, width=6, steps=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    table = torch.softmax(torch.randn(num_classes, 5, 9, generator=g, dtype=dtype) * 2, -1)
    if num_classes == 1:
        classes = torch.zeros(batch, height, width, dtype=torch.long)
    else:
        classes = class_map(random_maps(batch, height, width, seed), 1)
    b0 = torch.rand(batch, height, width, generator=g, dtype=dtype)
    b0 = b0 / b0.sum((1, 2), keepdim=True)
    actions = torch.randint(0, 5, (batch, steps), generator=g)
    z_obs = torch.rand(batch, steps, height, width, generator=g, dtype=dtype)
    return table, classes, b0, actions, z_obs


# --- value iteration at training size, float32 --------------------------------------------------------------

@pytest.mark.parametrize("num_classes", [1, 16])
def test_fused_value_iteration_matches_tensor_ops_at_training_size(num_classes):
    g = torch.Generator().manual_seed(num_classes)
    reward = torch.randn(20, 5, 10, 10, generator=g).requires_grad_()
    table = torch.softmax(torch.randn(num_classes, 5, 9, generator=g), -1).requires_grad_()
    classes = (class_map(random_maps(20, 10, 10, seed=3).float(), 1) if num_classes > 1
               else torch.zeros(20, 10, 10, dtype=torch.long))
    out = vi_both_backends(reward, table, classes, 30, torch.randn(20, 5, 10, 10, generator=g))
    # float32 sums of ~10^5 terms in different orders (the table gradient): agree to ~1e-4 relative
    for fused, tensor in zip(out["fused"], out["tensor"]):
        torch.testing.assert_close(fused, tensor, rtol=3e-4, atol=1e-4)


def test_fused_value_iteration_on_one_map_for_the_whole_batch():
    # every lane has the same classes (a realistic map's scenarios): the kernels are kept per cell only
    g = torch.Generator().manual_seed(5)
    reward = torch.randn(4, 5, 6, 7, generator=g, dtype=torch.float64).requires_grad_()
    table = torch.softmax(torch.randn(16, 5, 9, generator=g, dtype=torch.float64), -1).requires_grad_()
    classes = class_map(random_maps(1, 6, 7, seed=4), 1).expand(4, 6, 7)
    out = vi_both_backends(reward, table, classes, 12, torch.randn(4, 5, 6, 7, generator=g, dtype=torch.float64))
    for fused, tensor in zip(out["fused"], out["tensor"]):
        torch.testing.assert_close(fused, tensor, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("num_actions", [3, 5])
@pytest.mark.parametrize("k", [1, 2, 9])
def test_fused_value_iteration_for_any_action_count(num_actions, k):
    # A = 5 (both networks) takes the one-pass-per-cell kernel, other A the per-action loop: both agree with the
    # tensor ops, for shared kernels, per-lane kernels and one map for the whole batch
    g = torch.Generator().manual_seed(num_actions + k)
    maps = random_maps(3, 5, 6, seed=k)
    for num_classes, classes in ((1, torch.zeros(3, 5, 6, dtype=torch.long)), (16, class_map(maps, 1)),
                                 (16, class_map(maps[:1], 1).expand(3, 5, 6))):
        reward = torch.randn(3, num_actions, 5, 6, generator=g, dtype=torch.float64).requires_grad_()
        table = torch.softmax(torch.randn(num_classes, num_actions, 9, generator=g, dtype=torch.float64), -1)
        table.requires_grad_()
        out = vi_both_backends(reward, table, classes, k, torch.randn(3, num_actions, 5, 6, generator=g,
                                                                        dtype=torch.float64))
        for fused, tensor in zip(out["fused"], out["tensor"]):
            torch.testing.assert_close(fused, tensor, rtol=1e-12, atol=1e-12)


def test_per_lane_kernels_are_lane_blocked():
    # value iteration's per-lane loop reads entry [p, j, a*9 + n, l] as lane 8j + l's kernel (action a, tap n)
    import numpy as np

    from transnet.models import cpu_kernels

    rng = np.random.default_rng(0)
    table = rng.random((16, 5, 9), dtype=np.float32)
    classes = rng.integers(0, 16, (7, 24))
    kern = cpu_kernels.cell_kernels_blocked(table, classes)
    assert kern.shape == (7, 3, 45, 8) and kern.dtype == np.float32
    want = table[classes].reshape(7, 3, 8, 45).transpose(0, 1, 3, 2)
    assert np.array_equal(kern, want)
    with pytest.raises(ValueError, match="multiple of 8"):  # value_iteration pads the lanes; nothing else may skip it
        cpu_kernels.cell_kernels_blocked(table, classes[:, :5])


def test_only_value_iteration_forward_contracts_multiply_adds():
    # FMA contraction is the one fast-math flag, and only on value iteration's A = 5 forward (docs/models.md)
    from numba.core.registry import CPUDispatcher

    from transnet.models import cpu_kernels

    contracted = {name for name, v in vars(cpu_kernels).items()
                  if isinstance(v, CPUDispatcher) and v.targetoptions.get("fastmath")}
    assert contracted == {"_vi5_lane_max", "_vi5_lane_q", "_vi5_shared_max", "_vi5_shared_q"}
    assert all(set(getattr(cpu_kernels, name).targetoptions["fastmath"]) == {"contract"} for name in contracted)


def test_fused_value_iteration_is_bitwise_repeatable():
    g = torch.Generator().manual_seed(0)
    reward = torch.randn(8, 5, 7, 7, generator=g).requires_grad_()
    table = torch.softmax(torch.randn(16, 5, 9, generator=g), -1).requires_grad_()
    classes = class_map(random_maps(8, 7, 7, seed=1).float(), 1)
    runs = []
    for _ in range(2):
        q = value_iteration(reward, table, classes, 21, "fused")
        runs.append((q, *torch.autograd.grad(q.square().sum(), (reward, table))))
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def test_fused_value_iteration_propagates_nan_like_amax():
    reward = torch.zeros(1, 5, 3, 3, dtype=torch.float64)
    reward[0, 2, 1, 1] = float("nan")
    table = torch.full((1, 5, 9), 1 / 9, dtype=torch.float64)
    classes = torch.zeros(1, 3, 3, dtype=torch.long)
    fused = value_iteration(reward, table, classes, 3, "fused")
    tensor = value_iteration(reward, table, classes, 3, "tensor")
    assert torch.equal(fused.isnan(), tensor.isnan()) and bool(fused.isnan().any())


# --- belief filter ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("num_classes", [1, 16])
def test_fused_filter_matches_tensor_ops(num_classes, exact):
    table, classes, b0, actions, z_obs = filter_inputs(num_classes, seed=num_classes + exact)
    leaves = [t.clone().requires_grad_() for t in (table, b0, z_obs)]
    g = torch.Generator().manual_seed(7)
    upstream = torch.randn(b0.shape[0], actions.shape[1], *b0.shape[1:], generator=g, dtype=torch.float64)
    out = {}
    for backend in ("fused", "tensor"):
        beliefs = filter_beliefs(leaves[0], classes, leaves[1], actions, leaves[2], exact=exact, backend=backend)
        out[backend] = (beliefs, *torch.autograd.grad(beliefs, leaves, upstream))
    for fused, tensor in zip(out["fused"], out["tensor"]):
        torch.testing.assert_close(fused, tensor, rtol=1e-10, atol=1e-12)
    sums = out["fused"][0].sum((2, 3))
    torch.testing.assert_close(sums, torch.ones_like(sums), rtol=1e-6, atol=1e-6)  # normalised (+1e-8)


@pytest.mark.parametrize("exact", [False, True])
def test_fused_filter_gradcheck(exact):
    table, classes, b0, actions, z_obs = filter_inputs(16, seed=3, batch=2, height=4, width=3, steps=3)
    assert torch.autograd.gradcheck(
        lambda t, b, z: filter_beliefs(t, classes, b, actions, z, exact=exact, backend="fused"),
        tuple(x.clone().requires_grad_() for x in (table, b0, z_obs)))


def filter_and_act_reference(table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm, exact):
    """``filter_and_act`` written with tensor ops: Z_t at every cell from f_Z per patch and f_O per observation,
    the tensor-op filter, then sum_s Q(s, a) b_t(s)."""
    batch, height, width = b0.shape
    z_cm = z_rows[:, inverse.t()]  # (O, P, B)
    w_obs = w_kinds[obs_index]  # (B, T, O)
    z_obs = torch.einsum("bto,opb->btp", w_obs, z_cm).reshape(batch, -1, height, width)
    beliefs = filter_beliefs(table, classes, b0, actions, z_obs, exact=exact, backend="tensor")
    return torch.einsum("btp,apb->bta", beliefs.reshape(batch, beliefs.shape[1], -1), q_cm), beliefs[:, -1]


def filter_and_act_inputs(num_classes, seed, **kw):
    """(table, classes, b0, actions, z_rows (17, U), inverse (B, P), w_kinds (K, 17), obs_index (B, T), q_cm): U
    patches and K observations, each cell and step reading one at random (some shared, some unused)."""
    table, classes, b0, actions, _ = filter_inputs(num_classes, seed, **kw)
    g = torch.Generator().manual_seed(seed + 100)
    batch, height, width = b0.shape
    steps = actions.shape[1]
    units, kinds = max(3, batch * height * width // 3), 5
    z_rows = torch.rand(17, units, generator=g, dtype=b0.dtype)
    inverse = torch.randint(0, units, (batch, height * width), generator=g)
    w_kinds = torch.softmax(torch.randn(kinds, 17, generator=g, dtype=b0.dtype), -1)
    obs_index = torch.randint(0, kinds, (batch, steps), generator=g)
    q_cm = torch.randn(5, height * width, batch, generator=g, dtype=b0.dtype)
    return table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("num_classes", [1, 16])
def test_fused_filter_and_act_matches_tensor_ops(num_classes, exact):
    # the training forward's fused filter + observation weighting + policy contraction, values and all gradients
    table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm = filter_and_act_inputs(
        num_classes, seed=5 + num_classes + exact)
    leaves = [t.clone().requires_grad_() for t in (table, b0, z_rows, w_kinds, q_cm)]
    args = lambda l: (l[0], classes, l[1], actions, l[2], inverse, l[3], obs_index, l[4])  # noqa: E731
    upstream = torch.randn(b0.shape[0], actions.shape[1], 5, generator=torch.Generator().manual_seed(1),
                           dtype=torch.float64)
    fused, last = filter_and_act(*args(leaves), exact=exact)
    ref, ref_last = filter_and_act_reference(*args(leaves), exact=exact)
    torch.testing.assert_close(fused, ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(last, ref_last.detach(), rtol=1e-10, atol=1e-12)
    assert not last.requires_grad
    for g_fused, g_ref in zip(torch.autograd.grad(fused, leaves, upstream), torch.autograd.grad(ref, leaves, upstream)):
        torch.testing.assert_close(g_fused, g_ref, rtol=1e-10, atol=1e-12)


def test_fused_filter_and_act_gradcheck():
    table, classes, b0, actions, z_rows, inverse, w_kinds, obs_index, q_cm = filter_and_act_inputs(
        16, seed=2, batch=2, height=3, width=4, steps=3)
    assert torch.autograd.gradcheck(
        lambda t, b, z, w, q: filter_and_act(t, classes, b, actions, z, inverse, w, obs_index, q)[0],
        tuple(x.clone().requires_grad_() for x in (table, b0, z_rows, w_kinds, q_cm)))


def test_fused_filter_and_act_is_bitwise_repeatable():
    inputs = filter_and_act_inputs(16, seed=4, dtype=torch.float32, batch=7, height=6, width=5)
    runs = []
    for _ in range(2):
        leaves = [t.clone().requires_grad_() if t.is_floating_point() else t for t in inputs]
        out, last = filter_and_act(*leaves)
        runs.append((out, last, *torch.autograd.grad(out.square().sum(), [t for t in leaves if t.requires_grad])))
    assert all(torch.equal(a, b) for a, b in zip(*runs))


def test_distinct_rows():
    g = torch.Generator().manual_seed(0)
    bits = torch.randint(0, 2, (400, 4), generator=g).double()
    rows, inverse = distinct_rows(bits)
    assert rows.shape[0] == len({tuple(r) for r in bits.tolist()}) <= 16
    assert torch.equal(rows[inverse], bits) and rows.dtype == bits.dtype
    noisy = bits * 0.5 + 0.25  # not bits: the generic path
    rows, inverse = distinct_rows(noisy)
    assert torch.equal(rows[inverse], noisy)


def test_network_gives_the_same_logits_and_gradients_with_either_backend(monkeypatch):
    g = torch.Generator().manual_seed(0)
    maps = random_maps(4, 6, 7, seed=2)
    goal = torch.zeros(4, 42, dtype=torch.float64)
    goal[torch.arange(4), torch.randint(0, 42, (4,), generator=g)] = 1
    goal = goal.view(4, 6, 7)
    b0 = (1 - maps) / (1 - maps).sum((1, 2), keepdim=True)
    actions = torch.randint(0, 5, (4, 3), generator=g)
    obs = torch.randint(0, 2, (4, 3, 4), generator=g).double()
    for kind in ("qmdpnet", "transnet"):
        net = build_model(ModelConfig(kind=kind), seed=1).double()
        results = []
        for choice in ("fused", "tensor"):
            monkeypatch.setenv("TRANSNET_KERNELS", choice)
            net.zero_grad()
            logits, belief = net(maps, goal, b0, torch.ones(4), actions, obs, b0)
            logits.square().sum().backward()
            results.append((logits.detach(), belief, *[p.grad.clone() for p in net.parameters()]))
        for fused, tensor in zip(*results):
            torch.testing.assert_close(fused, tensor, rtol=1e-9, atol=1e-11)


# --- TransNet's class map -----------------------------------------------------------------------------------

@pytest.mark.parametrize("max_feature", [1, 2])
def test_fused_class_map_equals_the_tensor_path(monkeypatch, max_feature):
    image = torch.randint(0, max_feature + 1, (6, 5, 7), generator=torch.Generator().manual_seed(max_feature)).float()
    fused = class_map(image, max_feature)
    monkeypatch.setenv("TRANSNET_KERNELS", "tensor")
    tensor = class_map(image, max_feature)
    assert fused.dtype == torch.long and torch.equal(fused, tensor)
    monkeypatch.setenv("TRANSNET_KERNELS", "fused")
    with pytest.raises(TransnetError, match=r"integers in \[0, 1\]"):  # the tensor path's message, from the fused one
        class_map(torch.full((1, 2, 2), 0.5), 1)


# --- distinct patches ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("max_value", [1, 2])
def test_fused_distinct_patches_equal_the_torch_unique_path(monkeypatch, max_value):
    g = torch.Generator().manual_seed(max_value)
    x = torch.randint(0, max_value + 1, (6, 2, 5, 7), generator=g).float()
    fused = distinct_patches(x)
    monkeypatch.setenv("TRANSNET_KERNELS", "tensor")
    tensor = distinct_patches(x)
    assert torch.equal(fused[0], tensor[0]) and torch.equal(fused[1], tensor[1])
    assert torch.equal(fused[0][fused[1].view(-1)], patch_columns(x))  # each cell's own patch


def test_fused_distinct_patches_fall_back_to_one_row_per_cell():
    x = torch.rand(2, 1, 3, 4)  # not integers: no keys
    patches, inverse = distinct_patches(x)
    assert torch.equal(patches, patch_columns(x)) and torch.equal(inverse.view(-1), torch.arange(24))
    x = torch.full((1, 8, 2, 2), 300.0)  # 300**72 does not fit in an int64 key
    patches, _ = distinct_patches(x)
    assert patches.shape[0] == 4


# --- the choice -----------------------------------------------------------------------------------------------

def test_fused_column_gather_equals_index_select_bitwise():
    # f_R / f_Z rows gathered back to the cells: same values and, summed in the same order, the same gradient bits
    g = torch.Generator().manual_seed(3)
    rows = torch.randn(1044, 17, generator=g, requires_grad=True)  # (U, O), gathered from its transpose (strided)
    index = torch.randint(0, 1044, (10000,), generator=g)
    upstream = torch.randn(17, 10000, generator=g)
    fused = gather_columns(rows.t(), index)
    (grad_fused,) = torch.autograd.grad(fused, rows, upstream)
    ref = rows.t().index_select(1, index)
    (grad_ref,) = torch.autograd.grad(ref, rows, upstream)
    assert fused.is_contiguous() and torch.equal(fused, ref)
    assert torch.equal(grad_fused, grad_ref)
    assert torch.autograd.gradcheck(lambda s: gather_columns(s, index[:50] % 7),
                                    (torch.randn(3, 7, dtype=torch.float64, requires_grad=True),))


def test_backend_choice_is_checked(monkeypatch):
    x = torch.zeros(2, 3)
    monkeypatch.setenv("TRANSNET_KERNELS", "gpu")
    with pytest.raises(ValueError, match="TRANSNET_KERNELS"):
        kernel_backend.use_fused(x)
    monkeypatch.setenv("TRANSNET_KERNELS", "tensor")
    assert not kernel_backend.use_fused(x)
    monkeypatch.delenv("TRANSNET_KERNELS")
    assert kernel_backend.use_fused(x)  # auto, on CPU
    assert not kernel_backend.use_fused(x.to(torch.float16))  # auto falls back to tensor ops
    with pytest.raises(ValueError, match="one dtype"):
        kernel_backend.use_fused(x, x.double(), choice="fused")


def test_without_numba_the_tensor_ops_run_with_one_warning(monkeypatch):
    import sys

    import transnet.models
    monkeypatch.setattr(kernel_backend, "_KERNELS", None)
    monkeypatch.setitem(sys.modules, "transnet.models.cpu_kernels", None)  # makes the import fail
    monkeypatch.delattr(transnet.models, "cpu_kernels", raising=False)
    x = torch.zeros(2, 3)
    with pytest.warns(UserWarning, match="numba is not available"):
        assert not kernel_backend.use_fused(x)
    assert not kernel_backend.use_fused(x)  # remembered: no second import attempt
    with pytest.raises(ValueError, match="needs numba"):
        kernel_backend.use_fused(x, choice="fused")
    table, classes, b0, actions, z_obs = filter_inputs(16, seed=1)
    assert filter_beliefs(table, classes, b0, actions, z_obs).shape == (3, 4, 5, 6)  # tensor ops


def test_every_kernel_is_compiled_with_noalias():
    """cpu_kernels.kernel sets numba's ``noalias`` flag (LLVM ``noalias`` on array data pointers): without it the
    lane loops pay runtime overlap tests per cell (~1.5x on TransNet's value iteration). A numba that drops the
    flag hook would leave the kernels correct but slow; this test says so."""
    import numpy as np
    from numba.core.registry import CPUDispatcher

    from transnet.models import cpu_kernels

    dispatchers = [v for v in vars(cpu_kernels).values() if isinstance(v, CPUDispatcher)]
    assert len(dispatchers) >= 20
    assert all(d._compiler._customize_flags is cpu_kernels._with_noalias for d in dispatchers)

    def double(a, out):
        for i in range(a.shape[0]):
            out[i] = 2 * a[i]

    fresh = cpu_kernels.kernel(double, cache=False)  # not cached: numba only shows the IR of what it compiled
    out = np.zeros(3)
    fresh(np.arange(3.0), out)
    assert out.tolist() == [0.0, 2.0, 4.0]
    header = next(line for line in fresh.inspect_llvm(fresh.signatures[0]).splitlines() if line.startswith("define"))
    data_args = [arg for arg in header.split(",") if "%arg.a.4" in arg or "%arg.out.4" in arg]  # the data pointers
    assert len(data_args) == 2 and all("noalias" in arg for arg in data_args), header


def test_slp_kernel_is_vectorised_with_the_same_bits():
    """``kernel(slp=True)`` turns on LLVM's SLP vectoriser for that kernel's compilation only: the step-K table
    gradient of TransNet's value iteration then adds a lane's nine taps with vector instructions (without it numba
    leaves them scalar), gives the same bits as without it, and numba's global setting is left as it was."""
    import numpy as np
    from numba.core import config as numba_config

    from transnet.models import cpu_kernels

    assert cpu_kernels._lane_table_gradient._compiler.compile.__name__ == "compile_slp"  # the hook is in place
    before = numba_config.SLP_VECTORIZE
    rng = np.random.default_rng(0)
    grad_q = rng.standard_normal((5, 12, 16)).astype(np.float32)
    last_v = rng.standard_normal((13, 16)).astype(np.float32)
    nbt = rng.integers(0, 13, (12, 9))
    classes = rng.integers(0, 16, (12, 16))
    func = cpu_kernels._lane_table_gradient.py_func
    outs, irs = {}, {}
    for slp in (False, True):
        fresh = cpu_kernels.kernel(func, cache=False, slp=slp)  # not cached: numba only shows the IR it compiled
        outs[slp] = np.zeros((16, 5, 9), np.float32)
        fresh(grad_q, last_v, nbt, classes, outs[slp])
        irs[slp] = fresh.inspect_llvm(fresh.signatures[0])
    assert numba_config.SLP_VECTORIZE == before
    assert np.array_equal(outs[True].view(np.uint32), outs[False].view(np.uint32))
    want = np.zeros((16, 5, 9), np.float64)
    for p in range(12):
        for b in range(16):
            want[classes[p, b]] += grad_q[:, p, b, None] * last_v[nbt[p], b][None, :]
    np.testing.assert_allclose(outs[True], want, rtol=1e-5, atol=1e-5)
    vector_adds = lambda ir: sum("fadd <" in line for line in ir.splitlines())  # noqa: E731
    assert vector_adds(irs[True]) > 0 and vector_adds(irs[False]) == 0


def _host_avx512() -> bool:
    try:
        from transnet.models import cpu_permute
    except ImportError:  # numba missing: nothing fused runs
        return False
    return cpu_permute.HOST_AVX512


avx512 = pytest.mark.skipif(not _host_avx512(), reason="cpu_permute needs AVX-512F; this CPU runs the portable "
                                                      "kernels only")


@avx512
@pytest.mark.parametrize("batch", [100, 24, 16])  # 100 -> 104 lanes and 24: the last 16-lane vector overlaps
def test_permute_value_iteration_gives_the_portable_kernels_bits(monkeypatch, batch):
    """TransNet's value iteration with the kernels looked up by vpermps (cpu_permute) against the materialised
    per-lane kernels (cell_kernels_blocked): Q_K, the kept values and argmaxes, and both gradients, bit for bit."""
    import numpy as np

    from transnet.models import cpu_permute, value_iteration as vi

    rng = np.random.default_rng(batch)
    height, width, k = 6, 7, 9
    reward = rng.standard_normal((5, height * width, batch)).astype(np.float32)
    table = rng.random((16, 5, 9)).astype(np.float32)
    classes = rng.integers(0, 16, (height * width, batch))
    grad_q = rng.standard_normal((5, height * width, batch)).astype(np.float32)
    out = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("TRANSNET_AVX512", flag)
        q, state = vi.fused_forward(reward, table, classes, height, width, k, True)
        assert (state[-1] is not None) == (flag == "1")  # the path taken
        q_alone, _ = vi.fused_forward(reward, table, classes, height, width, k, False)  # evaluation: rows ping-pong
        out[flag] = (q, q_alone, state[3], state[4], *vi.fused_backward(state, grad_q))
    for fast, portable in zip(out["1"], out["0"]):
        assert fast.dtype == portable.dtype and np.array_equal(fast.view(np.uint8), portable.view(np.uint8))
    assert not cpu_permute.usable(17, 5, 104) and not cpu_permute.usable(16, 4, 104)  # 17 classes, 4 actions
    assert not cpu_permute.usable(16, 5, 8)  # fewer lanes than one vector
    assert not cpu_permute.usable(16, 5, 104, np.float64)  # the vector bodies are float32


@avx512
@pytest.mark.parametrize("batch, exact", [(100, False), (100, True), (24, False), (16, True)])
def test_permute_filter_gives_the_portable_kernels_bits(monkeypatch, batch, exact):
    """The belief filter's several-class forward with its weights looked up by permutes (cpu_permute) against the
    portable kernel: beliefs and all gradients bit for bit (the backward reads the weights the forward kept)."""
    from transnet.models import cpu_permute

    calls, permuted = [], cpu_permute.filter_forward_perm
    monkeypatch.setattr(cpu_permute, "filter_forward_perm", lambda *args: (calls.append(1), permuted(*args)))
    out = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("TRANSNET_AVX512", flag)
        table, classes, b0, actions, z_obs = filter_inputs(16, batch, batch=batch, height=6, width=7,
                                                           dtype=torch.float32)
        inputs = [x.requires_grad_() for x in (table, b0, z_obs)]
        beliefs = filter_beliefs(table, classes, b0, actions, z_obs, exact=exact, backend="fused")
        grad = torch.randn(beliefs.shape, generator=torch.Generator().manual_seed(1))
        out[flag] = (beliefs, *torch.autograd.grad(beliefs, inputs, grad))
    assert calls == [1]  # the permute path ran with the flag set, and only then
    for fast, portable in zip(out["1"], out["0"]):
        assert torch.equal(fast.view(torch.int32), portable.view(torch.int32))
    assert not cpu_permute.filter_usable(81, 100) and not cpu_permute.filter_usable(80, 15)
    assert not cpu_permute.filter_usable(80, 100, "float64")
