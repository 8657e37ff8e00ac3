"""One CPU training step of QMDP-Net or TransNet with no autograd graph: the loss of a BPTT block and the gradient
of every parameter by direct calls of the fused pieces' forward and backward (``loss_and_grad``).

``PlannerFilterNet.forward_loss`` then ``backward()`` runs the same pieces as autograd Functions, each a thin wrapper
around a pair of functions on numpy arrays: ``network.patch_models_forward/backward`` (f_R, f_Z and their gathers),
``value_iteration.fused_forward/backward``, ``belief_filter.filter_policy_forward/backward`` (observation
weighting, filter, the policy's contraction) and ``network.policy_loss_forward/backward`` (f_pi and the loss), plus
the transition tables' softmax and f_O as tensor ops. Here the same functions are called in turn and the arrays are
handed from one to the next in numpy, in the layout the next wants. What goes away is what autograd and tensor glue
cost at these sizes (session 12, docs/models.md): building and walking the graph, ~500 small tensor calls per step
(a ``view`` or ``t()`` takes ~4 µs on this project's VM, its numpy equivalent ~0.5 µs; a small transposing copy 34
against 9 µs), ``zero_grad``, and concatenating 16 gradients for the optimiser (``_FlatGrads``).

Same function, same order of operations, so the same bits as ``forward_loss`` + ``backward()``: the GEMMs, the
softmaxes, ``tanh``, the sigmoid and the sums that torch computes stay torch calls on the same operands, the layout
changes are copies (``tests/test_direct_step.py`` checks the loss, the carried belief and every gradient with
``torch.equal``, and whole epochs of the trainer both ways). Used by the trainer on CPU when ``supported(net)`` (not
``transnet_learned``, whose classifier is a longer graph that stays with autograd)."""

from __future__ import annotations

import weakref

import numpy as np
import torch

from transnet.models.backend import use_fused
from transnet.models.belief_filter import filter_policy_backward, filter_policy_forward
from transnet.models.network import (PlannerFilterNet, patch_models_backward, patch_models_forward,
                                     policy_loss_backward, policy_loss_forward)
from transnet.models.patches import distinct_patches, distinct_rows
from transnet.models.transition import TransitionModel
from transnet.models.value_iteration import fused_backward, fused_forward


def supported(net: torch.nn.Module, *tensors: torch.Tensor) -> bool:
    """True when ``loss_and_grad`` and ``block_loss`` can run on this network: a ``PlannerFilterNet`` with per-class
    kernels (QMDP-Net or TransNet), and the fused CPU kernels taking its parameters and ``tensors``."""
    return (isinstance(net, PlannerFilterNet) and type(net.transition) is TransitionModel
            and use_fused(net.f_pi.weight, *(t for t in tensors if t.is_floating_point())))


class _FlatGrads:
    """One flat buffer for the gradients of all parameters, in ``net.parameters()`` order, and a view of it per
    parameter (what ``.grad`` is set to): ``TF1RMSProp.clipped_step`` then takes the buffer as it is instead of
    concatenating 16 tensors. Made once per network (``for_net``; walking the modules for their parameters and
    slicing the views costs ~0.5 ms) and reused by every step, which overwrites every entry. Kept per network object
    and rebuilt when the dtype changes; it relies on the parameters being updated in place (the optimiser,
    ``load_state_dict`` and ``Module.to`` do), never replaced by new ``Parameter`` objects."""

    _cache: "weakref.WeakKeyDictionary[torch.nn.Module, _FlatGrads]" = weakref.WeakKeyDictionary()

    def __init__(self, net: torch.nn.Module, dtype: torch.dtype):
        self.params = list(net.parameters())
        self.flat = torch.empty(sum(p.numel() for p in self.params), dtype=dtype)
        self.views = dict(zip(self.params, (v.view(p.shape) for v, p in
                                            zip(self.flat.split([p.numel() for p in self.params]), self.params))))
        self.arrays = {p: v.numpy() for p, v in self.views.items()}  # the same memory, for numpy writes

    @classmethod
    def for_net(cls, net: torch.nn.Module, dtype: torch.dtype) -> "_FlatGrads":
        grads = cls._cache.get(net)
        if grads is None or grads.flat.dtype != dtype:
            grads = cls._cache[net] = cls(net, dtype)
        return grads

    def publish(self) -> None:
        for p, view in self.views.items():
            p.grad = view


def _obs_weights(f_o: torch.nn.Module, bits: torch.Tensor):
    """f_O forward as ``ObservationWeights.forward`` computes it (``nn.Linear`` on 2-D input is this ``addmm``):
    bits (K, 4) the block's distinct observations -> (w (K, O), h (K, O) the tanh layer)."""
    h = torch.tanh(torch.addmm(f_o.fc0.bias, bits, f_o.fc0.weight.t()))
    return torch.softmax(torch.addmm(f_o.fc1.bias, h, f_o.fc1.weight.t()), dim=-1), h


def _obs_weights_backward(f_o: torch.nn.Module, bits, h, w, grad_w, grads: _FlatGrads) -> None:
    """f_O's backward with the ops autograd runs for it (softmax, ``AddmmBackward0`` for a row-major input and a
    transposed weight, ``tanh_backward``), so the same bits. Each result is computed into a fresh tensor and then
    copied into the flat buffer: MKL's float64 GEMM gave other last bits when it wrote into an unaligned ``out=``."""
    views = grads.views
    g1 = torch._softmax_backward_data(grad_w, w, -1, w.dtype)
    views[f_o.fc1.weight].copy_(g1.t().mm(h))
    views[f_o.fc1.bias].copy_(g1.sum(0))
    g0 = torch.ops.aten.tanh_backward(g1.mm(f_o.fc1.weight), h)
    views[f_o.fc0.weight].copy_(g0.t().mm(bits))
    views[f_o.fc0.bias].copy_(g0.sum(0))


def _table_backward(probs: torch.Tensor, grad: np.ndarray, out: torch.Tensor) -> None:
    # TransitionModel._table: table (C, A, 9) = softmax(logits, 0).view(9, A, C).permute(2, 1, 0); ``grad`` is the
    # table's gradient already permuted back to (9, A*C), as autograd's permute and view backwards hand it on
    out.copy_(torch._softmax_backward_data(torch.from_numpy(grad), probs, 0, probs.dtype))


def _numpy(t: torch.Tensor, dtype: torch.dtype | None = None) -> np.ndarray:
    """A C-contiguous numpy view (or copy) of ``t``, in ``dtype`` if given."""
    t = t.detach() if dtype is None else t.detach().to(dtype)
    return np.ascontiguousarray(t.numpy())


_PATCH_PARAMS: "weakref.WeakKeyDictionary[torch.nn.Module, tuple]" = weakref.WeakKeyDictionary()


def _patch_params(net: PlannerFilterNet) -> tuple[torch.nn.Parameter, ...]:
    """f_R's and f_Z's eight parameters, cached per network: eight attribute walks through ``nn.Module.__getattr__``
    cost ~80 µs on this project's VM, twice a step. Like ``_FlatGrads``, relies on the parameters being updated in
    place, never replaced by new ``Parameter`` objects."""
    params = _PATCH_PARAMS.get(net)
    if params is None:
        f_r, f_z = net.f_r, net.f_z
        params = _PATCH_PARAMS[net] = (f_r.conv0.weight, f_r.conv0.bias, f_r.conv1.weight, f_r.conv1.bias,
                                       f_z.conv0.weight, f_z.conv0.bias, f_z.conv1.weight, f_z.conv1.bias)
    return params


def _forward(net: PlannerFilterNet, image, goal, b0, isstart, actions, obs, belief, labels, weights, k, keep):
    """``PlannerFilterNet._block`` / ``_plan`` with ``z_cell_major`` and then ``forward_loss``'s head, on numpy arrays
    -> (the block's summed loss (float), b_T (B, P), what ``loss_and_grad``'s backward needs: a dict)."""
    cfg = net.cfg
    batch, steps = actions.shape
    height, width = image.shape[-2:]
    cells = height * width
    dtype = net.f_pi.weight.dtype
    transition, f_pi = net.transition, net.f_pi
    num_actions, num_classes = transition.num_actions, transition.num_classes
    start = _numpy(isstart).reshape(batch, 1) != 0
    b = np.where(start, _numpy(b0, dtype).reshape(batch, cells), _numpy(belief, dtype).reshape(batch, cells))
    kinds, obs_index = distinct_rows(obs.reshape(batch * steps, -1).to(dtype))  # (K, 4), (B*T,)
    w_obs, h_obs = _obs_weights(net.f_o, kinds)  # (K, O)
    image, goal = image.to(dtype), goal.to(dtype)
    k = cfg.k_for(height, width) if k is None else int(k)
    x = torch.cat([net._image_channels(image), goal.unsqueeze(1)], dim=1)  # (B, ch+1, H, W)
    patches, inverse = distinct_patches(x)
    inverse_np = inverse.numpy()  # (B, P)
    reward, z_rows, patch_state = patch_models_forward(
        patches, np.ascontiguousarray(inverse_np.T).reshape(-1), cells, *_patch_params(net))  # (A, P, B), (O, U)
    classes = transition.classes(image).numpy().reshape(batch, cells)  # (B, P) int64
    planner_probs = torch.softmax(transition.planner_logits, dim=0)  # (9, A*C)
    filter_probs = torch.softmax(transition.filter_logits, dim=0)
    planner_table = np.ascontiguousarray(planner_probs.numpy().reshape(9, num_actions, num_classes).T)  # (C, A, 9)
    filter_table = np.ascontiguousarray(filter_probs.numpy().reshape(9, num_actions, num_classes).T)
    q_cm, vi_state = fused_forward(reward, planner_table, np.ascontiguousarray(classes.T), height, width, k,
                                   keep)  # (A, P, B)
    policy, last, filter_state = filter_policy_forward(
        filter_table, classes, b, _numpy(actions, torch.long), z_rows, inverse_np, w_obs.numpy(),
        obs_index.numpy().reshape(batch, steps), q_cm, height, width, bool(cfg.exact_belief), keep)  # (T, A, B), (B, P)
    total, loss_state = policy_loss_forward(
        np.ascontiguousarray(policy.transpose(2, 0, 1)).reshape(-1, num_actions), _numpy(f_pi.weight),
        _numpy(f_pi.bias), _numpy(labels, torch.long).reshape(-1), _numpy(weights, dtype).reshape(-1))
    saved = dict(kinds=kinds, w_obs=w_obs, h_obs=h_obs, patch_state=patch_state, planner_probs=planner_probs,
                 filter_probs=filter_probs, vi_state=vi_state, filter_state=filter_state, loss_state=loss_state)
    return total, last, saved


def block_loss(net: PlannerFilterNet, image: torch.Tensor, goal: torch.Tensor, b0: torch.Tensor,
               isstart: torch.Tensor, actions: torch.Tensor, obs: torch.Tensor, belief: torch.Tensor,
               labels: torch.Tensor, weights: torch.Tensor, k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``net.forward_loss(...)`` without gradients (the trainer's validation pass): the same bits, nothing kept for a
    backward. -> (the block's summed loss (), b_T (B, H, W))."""
    batch, height, width = b0.shape
    with torch.no_grad():
        total, last, _ = _forward(net, image, goal, b0, isstart, actions, obs, belief, labels, weights, k, False)
    return torch.tensor(total, dtype=net.f_pi.weight.dtype), torch.from_numpy(last).view(batch, height, width)


def loss_and_grad(net: PlannerFilterNet, image: torch.Tensor, goal: torch.Tensor, b0: torch.Tensor,
                  isstart: torch.Tensor, actions: torch.Tensor, obs: torch.Tensor, belief: torch.Tensor,
                  labels: torch.Tensor, weights: torch.Tensor, divisor: float,
                  k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``loss = net.forward_loss(...)[0] / divisor`` and ``loss.backward()``, without autograd (module docstring).

    The arguments are ``forward_loss``'s; ``divisor`` is what the trainer divides the block's summed loss by (B*T).
    Sets every parameter's ``.grad`` to its gradient (replacing what was there: no ``zero_grad`` is needed), as
    views of one flat buffer per network (``_FlatGrads``) that the next call overwrites.
    -> (loss (), belief after the block's last step (B, H, W)), both detached."""
    batch, steps = actions.shape
    height, width = image.shape[-2:]
    dtype = net.f_pi.weight.dtype
    transition, f_pi = net.transition, net.f_pi
    num_actions, num_classes = transition.num_actions, transition.num_classes
    grads = _FlatGrads.for_net(net, dtype)
    with torch.no_grad():
        total, last, saved = _forward(net, image, goal, b0, isstart, actions, obs, belief, labels, weights, k, True)
        loss = torch.tensor(total, dtype=dtype) / divisor
        grad_total = torch.ones((), dtype=dtype) / divisor  # what the division's backward hands on
        grad_rows, grads.arrays[f_pi.weight][...], grads.arrays[f_pi.bias][...] = policy_loss_backward(
            saved["loss_state"], float(grad_total))
        grad_policy = np.ascontiguousarray(grad_rows.reshape(batch, steps, num_actions).transpose(1, 2, 0))
        grad_flat, _, grad_z, grad_w, grad_q = filter_policy_backward(saved["filter_state"], grad_policy)
        # grad_flat (9, C*A), column c*A + a -> the logits' layout (9, A*C), column a*C + c
        _table_backward(saved["filter_probs"], np.ascontiguousarray(grad_flat.reshape(9, num_classes, num_actions)
                                                                    .transpose(0, 2, 1)).reshape(9, -1),
                        grads.views[transition.filter_logits])
        grad_reward, grad_planner_table = fused_backward(saved["vi_state"], grad_q)  # (A, P, B), (C, A, 9)
        _table_backward(saved["planner_probs"], np.ascontiguousarray(grad_planner_table.T).reshape(9, -1),
                        grads.views[transition.planner_logits])
        for param, grad in zip(_patch_params(net), patch_models_backward(saved["patch_state"], grad_reward, grad_z)):
            grads.views[param].copy_(grad)
        _obs_weights_backward(net.f_o, saved["kinds"], saved["h_obs"], saved["w_obs"], torch.from_numpy(grad_w), grads)
    grads.publish()
    return loss, torch.from_numpy(last).view(batch, height, width)
