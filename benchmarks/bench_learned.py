"""Training cost of TransNet with a learned state classifier (``transnet_learned``) against TransNet, same run.

    python benchmarks/bench_learned.py [--data results/extension/data/grid10_s/train_n1000_s0.npz]
                                       [--rounds 2] [--epochs 3] [--steps 40] [--threads 1]

Two measurements, the two networks taking turns so that both meet the same phases of a shared machine:

* a training step (bench_models.py's: batch 100, BPTT 4, K 30, 10x10; forward, loss, backward, clipping,
  TF1 RMSProp), ``--steps`` per network in chunks of 5;
* real epochs through the training CLI on ``--data`` (default: the extension's Grid 10x10 S 1,000-trajectory
  set), ``--rounds`` runs per network of 1 + ``--epochs`` epochs from scratch (seed 0), the order alternating
  per round; the first epoch (numba compilation or cache load) is not counted. Figures: medians of the epochs'
  differences of ``seconds`` in ``log.csv`` (cumulative training + validation time).

Also prints the CPU model (``lscpu``) and the parameter counts against the paper's formula (§3.1:
k_c^2 h_c + h_c |S| + k^2 |C| for a conv layer and a fully connected layer over all |S| states; ours has a
per-cell layer instead, so no |S| term). Goal (issue 15): transnet_learned <= 1.3x TransNet per epoch.
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_models import CHUNK, Timer, make_batch  # noqa: E402

from transnet.models import ModelConfig, build_model, count_parameters  # noqa: E402

MODELS = ("transnet", "transnet_learned")


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no lscpu)"
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    return f"{fields.get('Model name', '?').strip()} ({fields.get('CPU(s)', '?').strip()} CPUs)"


def parameter_report(height: int = 10, width: int = 10) -> None:
    cfg = ModelConfig(kind="transnet_learned")
    net, tn = build_model(cfg), build_model(ModelConfig(kind="transnet"))
    k_c, h_c, c, a = cfg.classifier_kernel, cfg.classifier_hidden, cfg.num_classes, cfg.num_actions
    classifier = count_parameters(net.transition.classifier)
    kernels = net.transition.planner_logits.numel() + net.transition.filter_logits.numel()
    paper = k_c ** 2 * h_c + h_c * height * width + 9 * c
    print(f"parameters: transnet_learned {count_parameters(net):,} = TransNet {count_parameters(tn):,} + classifier "
          f"{classifier:,} (k_c^2 h_c + h_c + h_c |C| + |C| = {k_c ** 2 * h_c} + {h_c} + {h_c * c} + {c}); transition "
          f"model {classifier + kernels:,} (classifier + 2 x 9 A |C| = {kernels:,} planner and filter kernels)")
    print(f"  the paper's formula k_c^2 h_c + h_c |S| + k^2 |C| at k_c {k_c}, h_c {h_c}, |S| {height * width}, "
          f"|C| {c}, k 3: {paper:,} (one kernel set, no |A|; with ours, 9 A |C| per set and a per-cell layer: "
          f"{k_c ** 2 * h_c + h_c * c + 9 * a * c:,} weights without biases for one set)")


def time_steps(steps: int, threads: int) -> dict[str, tuple[float, float]]:
    torch.set_num_threads(threads)
    device = torch.device("cpu")
    batch = make_batch(device)
    timers = {m: Timer(build_model(ModelConfig(kind=m), seed=0), batch, device) for m in MODELS}
    for turn in range(-1, -(-steps // CHUNK)):
        for timer in timers.values():
            for i in range(CHUNK + 1):
                timer.step(record=turn >= 0 and i > 0 and len(timer.times) < steps)
    return {m: (statistics.median(t.times), statistics.median(t.cpu)) for m, t in timers.items()}


def epoch_seconds(data: Path, model: str, out: Path, epochs: int, threads: int) -> tuple[list[float], float]:
    """Wall seconds of each counted epoch, and the process CPU seconds of the whole run."""
    cmd = [sys.executable, "-m", "transnet", "train", "--data", str(data), "--model", model, "--out-dir", str(out),
           "--seed", "0", "--threads", str(threads), "--max-epochs", str(1 + epochs), "--snapshot-every", "100000",
           "--no-progress", "--device", "cpu"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    with open(out / "log.csv") as fh:
        cumulative = [float(r["seconds"]) for r in csv.DictReader(fh)]  # seconds since the run started
    per_epoch = [b - a for a, b in zip([0.0] + cumulative[:-1], cumulative)]
    return per_epoch[1:], cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "results/extension/data/grid10_s/train_n1000_s0.npz")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=3, help="counted epochs per run (after one uncounted)")
    parser.add_argument("--steps", type=int, default=40, help="timed training steps per network (0: skip)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"CPU: {cpu_model()}; torch {torch.__version__}; {args.threads} thread(s); load average {load:.1f}")
    parameter_report()
    if args.steps:
        med = time_steps(args.steps, args.threads)
        (tw, tc), (lw, lc) = med["transnet"], med["transnet_learned"]
        print(f"training step (batch 100, BPTT 4, K 30, 10x10), median of {args.steps}: TransNet {tw:.2f} ms "
              f"(process CPU {tc:.2f}), transnet_learned {lw:.2f} ms (CPU {lc:.2f}); ratio {lw / tw:.2f} wall, "
              f"{lc / tc:.2f} CPU")
    if not args.data.is_file():
        print(f"{args.data}: not found; epochs not timed (make it with the extension config's generate_dataset)")
        return
    seconds = {m: [] for m in MODELS}
    cpu = {m: [] for m in MODELS}
    base = {}
    with tempfile.TemporaryDirectory(prefix="bench_learned_") as tmp:
        for m in MODELS:  # startup + the uncounted first epoch, to subtract from the runs' CPU time
            base[m] = epoch_seconds(args.data, m, Path(tmp) / f"{m}_base", 0, args.threads)[1]
        for r in range(args.rounds):
            for m in (MODELS if r % 2 == 0 else MODELS[::-1]):
                wall, run_cpu = epoch_seconds(args.data, m, Path(tmp) / f"{m}_{r}", args.epochs, args.threads)
                seconds[m] += wall
                cpu[m].append((run_cpu - base[m]) / args.epochs)
    med = {m: statistics.median(s) for m, s in seconds.items()}
    med_cpu = {m: statistics.median(c) for m, c in cpu.items()}
    per = ", ".join(f"{m} {med[m]:.2f} s [{min(seconds[m]):.2f}, {max(seconds[m]):.2f}]" for m in MODELS)
    print(f"seconds per epoch on {args.data.name} (median of {len(seconds['transnet'])} epochs): {per}; ratio "
          f"{med['transnet_learned'] / med['transnet']:.2f} (goal <= 1.3)")
    print(f"process CPU seconds per epoch (run CPU minus a one-epoch run's, / {args.epochs}; median of {args.rounds} "
          f"runs): transnet {med_cpu['transnet']:.2f}, transnet_learned {med_cpu['transnet_learned']:.2f}; ratio "
          f"{med_cpu['transnet_learned'] / med_cpu['transnet']:.2f}")


if __name__ == "__main__":
    main()
