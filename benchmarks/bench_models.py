"""Training-step speed of QMDP-Net, TransNet and a paper-literal conv-then-mask TransNet (reference).

    python benchmarks/bench_models.py [--threads 1 2] [--steps 30] [--device cpu]

One step = forward over a BPTT block + cross-entropy + backward + global-norm clipping + RMSProp step
(the trainer's ``TF1RMSProp``); for our networks on the fused CPU kernels the forward and backward are the trainer's
``direct_step.loss_and_grad`` (no autograd graph, the same bits), at batch 100, BPTT 4, K = 30 on 10x10 grids (SPEC §5). The reference is TransNet as the paper describes
its implementation [P §3.2]: every cell convolved with all A*|C| kernels (``conv2d``), then masked
with the class one-hot and summed, with PyTorch's autograd; f_R and f_Z as ``conv2d`` layers. It uses
our TransNet's weights, and the script checks that it computes the same logits.

Goals (issue "Networks"): QMDP-Net <= 12 ms/step on one thread; TransNet <= 1.3x QMDP-Net;
TransNet >= 5x faster than conv-then-mask. Figures depend on the machine and its load.

Our networks run their hot loops as fused CPU kernels (``transnet.models.cpu_kernels``); ``--kernels
tensor`` times the tensor-op path instead (what CUDA runs), ``--kernels both`` times both in one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from transnet.heap import keep_heap
from transnet.models import ModelConfig, build_model, direct_step
from transnet.models.transition import class_map
from transnet.training.optim import TF1RMSProp

BATCH, STEPS, K, SIZE = 100, 4, 30, 10
CHUNK = 5  # timed steps per model per turn


class ConvThenMaskTransNet(torch.nn.Module):
    """The paper's compromise [P §3.2], written plainly with conv2d and autograd (benchmark reference)."""

    def __init__(self, net):
        super().__init__()
        self.net = net  # parameters are shared with our TransNet

    def forward(self, image, goal, b0, isstart, actions, obs, belief):
        net = self.net
        cfg = net.cfg
        A, C = cfg.num_actions, cfg.num_classes
        batch, height, width = image.shape
        x = torch.stack([image, goal], 1)
        r = F.conv2d(F.relu(F.conv2d(x, net.f_r.conv0.weight, net.f_r.conv0.bias, padding=1)),
                     net.f_r.conv1.weight, net.f_r.conv1.bias)  # (B, A, H, W)
        onehot = F.one_hot(class_map(image, cfg.max_feature), C).permute(0, 3, 1, 2).to(image.dtype)  # (B,C,H,W)
        onehot = onehot.unsqueeze(1)  # (B, 1, C, H, W)

        def kernels(logits):  # (9, A*C) -> conv weight (A*C, 1, 3, 3), channel a*C + c
            return torch.softmax(logits, 0).t().reshape(A * C, 1, 3, 3)

        def conv_mask(v, weight):  # (B, H, W) -> (B, A, H, W): all A*C channels, then the class mask
            allq = F.conv2d(v.unsqueeze(1), weight, padding=1).view(batch, A, C, height, width)
            return (allq * onehot).sum(2)

        wp = kernels(net.transition.planner_logits)
        v = torch.zeros_like(image)
        for _ in range(K):
            q = conv_mask(v, wp) + r
            v = q.max(1).values
        z = torch.sigmoid(F.conv2d(F.conv2d(image.unsqueeze(1), net.f_z.conv0.weight, net.f_z.conv0.bias, padding=1),
                                   net.f_z.conv1.weight, net.f_z.conv1.bias))
        z = z / (z.sum(1, keepdim=True) + 1e-8)
        wf = kernels(net.transition.filter_logits)
        b = torch.where(isstart.bool().view(-1, 1, 1), b0, belief.detach())
        logits = []
        for t in range(actions.shape[1]):
            pred = (conv_mask(b, wf) * F.one_hot(actions[:, t], A).to(b.dtype).view(batch, A, 1, 1)).sum(1)
            z_o = (z * net.f_o(obs[:, t]).view(batch, -1, 1, 1)).sum(1)
            b = pred * z_o
            b = b / (b.sum((1, 2), keepdim=True) + 1e-8)
            logits.append(net.f_pi((q * b.unsqueeze(1)).sum((2, 3))))
        return torch.stack(logits, 1), b.detach()


def make_batch(device, seed=0):
    g = torch.Generator().manual_seed(seed)
    maps = (torch.rand(BATCH, SIZE, SIZE, generator=g) < 0.25).float()
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    goal = torch.zeros(BATCH, SIZE * SIZE)
    goal[torch.arange(BATCH), torch.randint(0, SIZE * SIZE, (BATCH,), generator=g)] = 1
    b0 = torch.rand(BATCH, SIZE, SIZE, generator=g) * (1 - maps)
    b0 = b0 / b0.sum((1, 2), keepdim=True)
    actions = torch.randint(0, 5, (BATCH, STEPS), generator=g)
    obs = torch.randint(0, 2, (BATCH, STEPS, 4), generator=g).float()
    labels = torch.randint(0, 5, (BATCH, STEPS), generator=g)
    isstart = (torch.rand(BATCH, generator=g) < 0.3).float()
    tensors = (maps, goal.view(BATCH, SIZE, SIZE), b0, isstart, actions, obs, b0.clone(), labels)
    return [t.to(device) for t in tensors]


class Timer:
    """One model's training loop, run in chunks so that several models can take turns (see ``main``)."""

    def __init__(self, model, batch, device):
        self.model, self.device = model, device
        *self.inputs, self.labels = batch
        self.inputs = list(self.inputs)
        self.weights = torch.ones(self.labels.shape, device=device)
        self.opt = TF1RMSProp(model.parameters(), lr=1e-3, decay=0.9, epsilon=1e-10)
        self.times, self.cpu = [], []

    def step(self, record: bool) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        if direct_step.supported(self.model, *self.inputs):  # what the trainer runs: mean CE, no autograd graph
            _, belief = direct_step.loss_and_grad(self.model, *self.inputs, self.labels, self.weights,
                                                  self.labels.numel())
        else:
            logits, belief = self.model(*self.inputs)
            loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), self.labels.reshape(-1))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
        self.opt.clipped_step(1.0)  # clip_grad_global_norm_ + step, as the trainer
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        if record:
            self.times.append((time.perf_counter() - t0) * 1e3)
            self.cpu.append((time.process_time() - c0) * 1e3)
        self.inputs[-1] = belief  # carry the belief, as training does


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=30, help="timed steps per model (after 3 warm-up steps)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--kernels", choices=["fused", "tensor", "both"], default="fused",
                        help="our networks' CPU kernels: fused (default, what training uses on CPU), tensor ops, or both")
    args = parser.parse_args()
    device = torch.device(args.device)
    batch = make_batch(device)

    # the reference computes the same function as our TransNet (checked once, in float64)
    tn64 = build_model(ModelConfig(kind="transnet"), seed=1).double().to(device)
    b64 = [t.double() if t.is_floating_point() else t for t in batch[:-1]]
    with torch.no_grad():
        ours, ref = tn64(*b64)[0], ConvThenMaskTransNet(tn64)(*b64)[0]
    print(f"conv-then-mask reference vs ours: max |logit difference| = {float((ours - ref).abs().max()):.2e} (float64)")

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, load average {load:.1f} (figures are noisy when the "
          f"machine is busy; more threads than free cores makes them much worse)")
    print(f"batch {BATCH}, BPTT {STEPS}, K {K}, grid {SIZE}x{SIZE}, device {device}; ms per training step: "
          f"wall median [min, max] over {args.steps} steps (models taking turns, {CHUNK} steps each), and median "
          f"process CPU ms")
    kernel_choices = ["fused", "tensor"] if args.kernels == "both" else [args.kernels]
    keep_heap()  # as the trainer does: each step's large arrays reuse the heap (transnet.heap)
    for threads in args.threads:
        torch.set_num_threads(threads)
        models = {}
        for choice in kernel_choices:
            suffix = "" if len(kernel_choices) == 1 else f" ({choice})"
            models["qmdpnet" + suffix] = (choice, build_model(ModelConfig(kind="qmdpnet"), seed=0).to(device))
            models["transnet" + suffix] = (choice, build_model(ModelConfig(kind="transnet"), seed=0).to(device))
        models["conv-then-mask"] = ("tensor", ConvThenMaskTransNet(build_model(ModelConfig(kind="transnet"), seed=0))
                                    .to(device))
        # The models take turns, CHUNK steps each (the first of a turn untimed, to warm the caches), so that
        # all of them meet the same slow and fast phases of a shared machine and their ratios are fair.
        timers = {name: Timer(model, batch, device) for name, (_, model) in models.items()}
        for turn in range(-1, -(-args.steps // CHUNK)):  # turn -1: warm-up
            for name, timer in timers.items():
                os.environ["TRANSNET_KERNELS"] = models[name][0]
                for i in range(CHUNK + 1):
                    timer.step(record=turn >= 0 and i > 0 and len(timer.times) < args.steps)
        medians = {}
        for name, timer in timers.items():
            medians[name] = statistics.median(timer.times)
            print(f"  threads {threads}  {name:20s} {medians[name]:7.2f}  [{min(timer.times):.2f}, "
                  f"{max(timer.times):.2f}]   cpu {statistics.median(timer.cpu):7.2f}")
        c = medians["conv-then-mask"]
        for choice in kernel_choices:
            suffix = "" if len(kernel_choices) == 1 else f" ({choice})"
            q, t = medians["qmdpnet" + suffix], medians["transnet" + suffix]
            print(f"  threads {threads}{suffix}  TransNet / QMDP-Net = {t / q:.2f} (goal <= 1.3); "
                  f"conv-then-mask / TransNet = {c / t:.1f} (goal >= 5)"
                  + (f"; QMDP-Net {q:.1f} ms (goal <= 12)" if threads == 1 else ""))


if __name__ == "__main__":
    main()
