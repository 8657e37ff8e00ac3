"""TF1's RMSProp and global-norm clipping, the optimiser QMDP-Net was trained with [QN qmdpnet.py].

``torch.optim.RMSprop`` differs in two ways that matter early in training: its mean-square
accumulator starts at 0 (TF1: ones, so the first steps are ~lr*g instead of ~lr*sqrt(10)),
and it adds epsilon outside the square root. The update here is TF1's ``ApplyRMSProp``:

    ms  <- rho * ms + (1 - rho) * g^2            (ms starts at 1)
    mom <- momentum * mom + lr * g / sqrt(ms + eps)
    p   <- p - mom
"""

from __future__ import annotations

from typing import Iterable

import torch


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

    def set_lr(self, lr: float) -> None:
        for group in self.param_groups:
            group["lr"] = lr


def clip_grad_global_norm_(params: Iterable[torch.nn.Parameter], clip_norm: float) -> torch.Tensor:
    """TF's ``clip_by_global_norm``: scale every gradient by ``clip / max(norm, clip)``.

    Returns the global norm before clipping. (PyTorch's ``clip_grad_norm_`` adds 1e-6 to the norm.)
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    scale = clip_norm / torch.clamp(norm, min=clip_norm)
    torch._foreach_mul_(grads, scale)
    return norm
