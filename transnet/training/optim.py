"""TF1's RMSProp and global-norm clipping, the optimiser QMDP-Net was trained with [QN qmdpnet.py].

``torch.optim.RMSprop`` differs in two ways that matter early in training: its mean-square
accumulator starts at 0 (TF1: ones, so the first steps are ~lr*g instead of ~lr*sqrt(10)),
and it adds epsilon outside the square root. The update here is TF1's ``ApplyRMSProp``:

    ms  <- rho * ms + (1 - rho) * g^2            (ms starts at 1)
    mom <- momentum * mom + lr * g / sqrt(ms + eps)
    p   <- p - mom
"""

from __future__ import annotations

import os
from typing import Iterable

import numpy as np
import torch

from transnet.models.backend import cpu_kernels, use_fused


class TF1RMSProp(torch.optim.Optimizer):
    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float = 1e-3, decay: float = 0.9,
                 momentum: float = 0.0, epsilon: float = 1e-10):
        if lr <= 0 or not 0 <= decay < 1 or momentum < 0 or epsilon <= 0:
            raise ValueError(f"bad RMSProp parameters lr={lr} decay={decay} momentum={momentum} eps={epsilon}")
        super().__init__(params, dict(lr=lr, decay=decay, momentum=momentum, epsilon=epsilon))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr, rho, mu, eps = group["lr"], group["decay"], group["momentum"], group["epsilon"]
            params, grads, ms, mom = [], [], [], []
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["ms"] = torch.ones_like(p, memory_format=torch.preserve_format)
                    state["mom"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                params.append(p)
                grads.append(p.grad)
                ms.append(state["ms"])
                mom.append(state["mom"])
            if not params:
                continue
            # the same element-wise arithmetic as one tensor at a time, in a few multi-tensor calls (our
            # networks have ~14 small parameter tensors, so per-tensor op overhead dominates the step)
            torch._foreach_mul_(ms, rho)
            torch._foreach_addcmul_(ms, grads, grads, value=1.0 - rho)
            denom = torch._foreach_add(ms, eps)
            torch._foreach_sqrt_(denom)
            torch._foreach_mul_(mom, mu)
            torch._foreach_addcdiv_(mom, grads, denom, value=lr)
            torch._foreach_sub_(params, mom)
        return loss

    @torch.no_grad()
    def clipped_step(self, clip_norm: float) -> torch.Tensor:
        """``clip_grad_global_norm_`` then ``step`` on this optimiser's parameters, with the same bits, in a
        handful of ops on flat buffers instead of ~10 per parameter tensor (our networks have 16 small ones,
        ~8,000 weights, and per-op overhead was ~0.6 ms of a ~10 ms training step). The gradients are copied
        into one flat buffer and clipped there: ``p.grad`` is left unscaled (when the gradients already are views of
        one flat buffer in parameter order, as ``direct_step.loss_and_grad`` sets them, that buffer is cloned instead
        of concatenating them). Returns the global norm before clipping. Falls back to the two calls when a parameter
        has no gradient or there are several groups."""
        params = [p for group in self.param_groups for p in group["params"]]
        if len(self.param_groups) != 1 or any(p.grad is None for p in params):
            norm = clip_grad_global_norm_(params, clip_norm)
            self.step()
            return norm
        group = self.param_groups[0]
        lr, rho, mu, eps = group["lr"], group["decay"], group["momentum"], group["epsilon"]
        ms, mom, views = self._flat_state(params)
        g = self._flat_grad(params)
        kernels = self._kernels(g, ms)
        if kernels is not None:  # CPU: norms, clipping and the update in one kernel (~30 tensor ops fewer)
            f32 = np.float32
            norm = kernels.rmsprop_clipped(g.numpy(), self._offsets, ms.numpy(), mom.numpy(), f32(lr), f32(rho),
                                           f32(mu), f32(eps), f32(clip_norm))
            for param, update in self._numpy_pairs(params, views):  # p -= mom, as ``_foreach_sub_`` (same bits)
                np.subtract(param, update, out=param)
            return torch.from_numpy(np.asarray(norm, dtype=np.float32))
        # per-tensor norms as clip_grad_global_norm_ computes them (same elements, same order), then the global one
        norm = global_norm(g.split(self._sizes))
        g.mul_(clip_norm / torch.clamp(norm, min=clip_norm))
        ms.mul_(rho).addcmul_(g, g, value=1.0 - rho)
        denom = torch.add(ms, eps).sqrt_()
        mom.mul_(mu).addcdiv_(g, denom, value=lr)
        torch._foreach_sub_(params, views)
        return norm

    def _flat_state(self, params):
        """(ms, mom) as flat buffers and the per-parameter views of mom; ``self.state`` holds views into them
        (so ``state_dict`` is unchanged). Rebuilt after ``load_state_dict``, which replaces the state tensors."""
        flat = getattr(self, "_flat", None)
        if flat is not None and flat[0] == [id(p) for p in params]:
            return flat[1], flat[2], flat[3]
        self._sizes = [p.numel() for p in params]
        self._offsets = np.cumsum([0] + self._sizes, dtype=np.int64)
        if all(self.state[p] for p in params):
            ms = torch.cat([self.state[p]["ms"].reshape(-1) for p in params])
            mom = torch.cat([self.state[p]["mom"].reshape(-1) for p in params])
        else:
            ms = torch.cat([torch.ones_like(p).reshape(-1) for p in params])  # TF1: the accumulator starts at 1
            mom = torch.cat([torch.zeros_like(p).reshape(-1) for p in params])
        mom_views = []
        for p, m_view, u_view in zip(params, ms.split(self._sizes), mom.split(self._sizes)):
            self.state[p]["ms"] = m_view.view_as(p)
            self.state[p]["mom"] = u_view.view_as(p)
            mom_views.append(self.state[p]["mom"])
        self._flat = ([id(p) for p in params], ms, mom, mom_views)
        return ms, mom, mom_views

    # Per-step checks that cost ~0.35 ms of a ~12 ms step on this project's VM when redone every step (each torch
    # call or attribute walk ~2-10 µs there): cached, and redone only when what they depend on changes.

    def _kernels(self, g: torch.Tensor, ms: torch.Tensor):
        """``cpu_kernels()`` when the fused update can run on these buffers (float32 on CPU), else None."""
        key = (g.dtype, g.device, ms.dtype, ms.device, os.environ.get("TRANSNET_KERNELS"))
        cached = getattr(self, "_kernels_for", None)
        if cached is None or cached[0] != key:
            kernels = cpu_kernels() if g.dtype == torch.float32 and use_fused(g, ms) else None
            self._kernels_for = cached = (key, kernels)
        return cached[1]

    def _flat_grad(self, params) -> torch.Tensor:
        """The gradients as one new flat tensor: a clone of the buffer they are views of when they are laid out in it
        at ``self._offsets`` (the parameters' bounds), else their concatenation; the same values either way. The
        layout test is skipped while the gradients are the same view objects as when it last passed
        (``direct_step`` reuses its views from step to step)."""
        grads = [p.grad for p in params]
        cached = getattr(self, "_grad_views", None)
        if not (cached is not None and len(cached) == len(grads) and all(a is b for a, b in zip(cached, grads))):
            self._grad_views = cached = grads if _is_flat_view(params, self._offsets) else None
        if cached is not None:
            return grads[0]._base.clone()
        return torch.cat([g.reshape(-1) for g in grads])

    def _numpy_pairs(self, params, views):
        """[(param, its momentum view)] as numpy arrays sharing their memory, rebuilt when a parameter's or the
        momentum's storage moved (``Module.to``, ``load_state_dict`` here)."""
        key = [p.data_ptr() for p in params] + [v.data_ptr() for v in views]
        cached = getattr(self, "_pairs", None)
        if cached is None or cached[0] != key:
            pairs = [(p.detach().numpy(), v.numpy()) for p, v in zip(params, views)]
            self._pairs = cached = (key, pairs)
        return cached[1]

    def load_state_dict(self, state_dict) -> None:
        super().load_state_dict(state_dict)
        self._flat = None  # the loaded state tensors are new: rebind the flat buffers on the next step

    def set_lr(self, lr: float) -> None:
        for group in self.param_groups:
            group["lr"] = lr


def _is_flat_view(params, offsets) -> bool:
    """True when the gradients of ``params`` are views of one flat contiguous buffer, laid out at ``offsets``."""
    base = params[0].grad._base
    return (base is not None and base.dim() == 1 and base.numel() == offsets[-1] and base.is_contiguous()
            and all(p.grad._base is base and p.grad.is_contiguous()
                    and p.grad.storage_offset() - base.storage_offset() == offsets[i] for i, p in enumerate(params)))



def global_norm(tensors) -> torch.Tensor:
    """TF's global norm: the norm of the per-tensor norms (this order of sums, which ``clipped_step`` relies on to
    give the same bits as ``clip_grad_global_norm_``)."""
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(t) for t in tensors]))


def clip_grad_global_norm_(params: Iterable[torch.nn.Parameter], clip_norm: float) -> torch.Tensor:
    """TF's ``clip_by_global_norm``: scale every gradient by ``clip / max(norm, clip)``.

    Returns the global norm before clipping. (PyTorch's ``clip_grad_norm_`` adds 1e-6 to the norm.)
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    norm = global_norm(grads)
    scale = clip_norm / torch.clamp(norm, min=clip_norm)
    torch._foreach_mul_(grads, scale)
    return norm
