"""Seconds per training epoch, the working tree against a baseline revision, in the same run.

    python benchmarks/bench_epoch.py [--baseline e8f0d79] [--domains grid10_d grid10_s]
                                     [--models qmdpnet transnet] [--rounds 2] [--epochs 2] [--threads 1]
                                     [--data-dir /tmp/bench_epoch_data] [--no-kernels]

Real epochs through the training CLI (``python -m transnet train``): for each domain the training set
of ``generate --split train --envs 2000 --per-env 5 --seed 0`` (made once with the working tree and kept
in ``--data-dir``), both networks, ``--threads`` torch threads. The baseline revision is checked out
into a temporary ``git worktree`` (removed at the end). Each (domain, network) runs ``--rounds`` times
per tree, the two trees alternating (baseline first in even rounds, the working tree first in odd
ones), so that both meet the same phases of a shared machine; within a round the networks take turns
too (in reverse order in odd rounds), so that the TransNet / QMDP-Net ratio compares runs as close in
time. A run trains 1 + ``--epochs`` epochs from scratch (seed 0); the first, which also compiles or
loads the numba kernels, is not counted. The figures are the medians of the counted epochs (``seconds``
of ``log.csv``, which times training + validation of an epoch and nothing else).

The machine's one-thread float32 GEMM rate is probed twice in the same run (a 512x512x512 ``torch.mm``,
best of several), and each hot kernel of both trees is timed at the training size (batch 100, 10x10,
K 30, BPTT 4) and reported in GFLOP/s against the probe, counting 2 flops per multiply-add of the
maths (nominal counts, the same for both trees: see ``KERNEL_FLOPS``), so that figures from
different machines can be read side by side.

Goals (issue 14): seconds per epoch at least 2x lower than the baseline for both networks on both
domains; TransNet / QMDP-Net at most 1.2 per epoch.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BATCH, SIZE, K, STEPS, A = 100, 10, 30, 4, 5
CELLS = SIZE * SIZE

# nominal flops of the maths (2 per multiply-add), the same whatever an implementation does
KERNEL_FLOPS = {
    # K-1 iterations of 9 taps x A actions per cell and lane (Q_1 = R is a copy)
    "vi_forward": 2 * 9 * A * CELLS * BATCH * (K - 1),
    # step K: dense over the actions (dV and the table gradient), steps K-1..2: one action (dV, table)
    "vi_backward": 2 * 9 * CELLS * BATCH * (2 * A + 2 * (K - 2)),
    # per step: 9 taps, the Z weighting and the sum
    "filter_forward": STEPS * CELLS * BATCH * (2 * 9 + 2),
    # per step: dV through the 9 taps, the table gradient, the normalisation
    "filter_backward": STEPS * CELLS * BATCH * (2 * 9 * 2 + 6),
}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# --- probes (run inside a tree, as a subprocess) ---------------------------------------------------------------


def gemm_probe(threads: int) -> float:
    """GFLOP/s of a one-thread (``threads``) float32 512^3 GEMM, best of 3 rounds of 10."""
    import torch

    torch.set_num_threads(threads)
    n = 512
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    for _ in range(3):
        torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(10):
            torch.mm(a, b, out=out)
        best = min(best, (time.perf_counter() - t0) / 10)
    return 2 * n ** 3 / best / 1e9


def kernel_probe(kind: str, threads: int, repeats: int = 20) -> dict[str, float]:
    """Median seconds of each hot kernel, through the public functions of the tree on sys.path."""
    import torch

    from transnet.models.belief_filter import filter_beliefs
    from transnet.models.transition import class_map
    from transnet.models.value_iteration import value_iteration_cell_major

    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    maps = (torch.rand(BATCH, SIZE, SIZE, generator=g) < 0.25).float()
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    num_classes = 16 if kind == "transnet" else 1
    classes = class_map(maps, 1) if num_classes > 1 else torch.zeros(BATCH, SIZE, SIZE, dtype=torch.long)
    table = torch.softmax(torch.randn(num_classes, A, 9, generator=g), -1).requires_grad_()
    reward = torch.randn(A, CELLS, BATCH, generator=g).requires_grad_()
    classes_cm = classes.reshape(BATCH, CELLS).t().contiguous()
    grad_q = torch.randn(A, CELLS, BATCH, generator=g)
    b0 = torch.rand(BATCH, SIZE, SIZE, generator=g)
    b0 = b0 / b0.sum((1, 2), keepdim=True)
    b0.requires_grad_()
    actions = torch.randint(0, A, (BATCH, STEPS), generator=g)
    z_obs = torch.rand(BATCH, STEPS, SIZE, SIZE, generator=g).requires_grad_()
    grad_b = torch.randn(BATCH, STEPS, SIZE, SIZE, generator=g)

    times: dict[str, list[float]] = {name: [] for name in KERNEL_FLOPS}
    for rep in range(repeats + 2):
        t0 = time.perf_counter()
        q = value_iteration_cell_major(reward, table, classes_cm, SIZE, SIZE, K)
        t1 = time.perf_counter()
        torch.autograd.grad(q, (reward, table), grad_q)
        t2 = time.perf_counter()
        beliefs = filter_beliefs(table, classes, b0, actions, z_obs)
        t3 = time.perf_counter()
        torch.autograd.grad(beliefs, (table, b0, z_obs), grad_b)
        t4 = time.perf_counter()
        if rep >= 2:  # the first calls compile or load the kernels
            for name, dt in zip(KERNEL_FLOPS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                times[name].append(dt)
    return {name: statistics.median(v) for name, v in times.items()}


def probe_main(args: argparse.Namespace) -> None:
    out = {"gemm_gflops": gemm_probe(args.threads)}
    for kind in ("qmdpnet", "transnet"):
        out[kind] = kernel_probe(kind, args.threads)
    print(json.dumps(out))


# --- the comparison ---------------------------------------------------------------------------------------------


def run_probe(tree: Path, threads: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--probe", "--threads", str(threads)],
                          cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def ensure_dataset(data_dir: Path, domain: str, envs: int, per_env: int) -> Path:
    path = data_dir / f"{domain}_train_{envs}x{per_env}_s0.npz"
    if not path.is_file():
        data_dir.mkdir(parents=True, exist_ok=True)
        tmp = data_dir / f"{domain}_train_{envs}x{per_env}_s0.partial.npz"
        print(f"generating {path} ...", flush=True)
        subprocess.run([sys.executable, "-m", "transnet", "generate", "--domain", domain, "--split", "train",
                        "--envs", str(envs), "--per-env", str(per_env), "--seed", "0", "--out", str(tmp),
                        "--workers", "1", "--no-progress"], cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                       check=True)
        tmp.replace(path)
    return path


def train_epochs(tree: Path, data: Path, model: str, epochs: int, threads: int, scratch: Path) -> list[float]:
    """Seconds of each epoch of a fresh ``train`` run of 1 + ``epochs`` epochs, the first dropped."""
    out = Path(tempfile.mkdtemp(dir=scratch))
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("TRANSNET_KERNELS", None)
    subprocess.run([sys.executable, "-m", "transnet", "train", "--data", str(data), "--model", model,
                    "--out-dir", str(out / "run"), "--seed", "0", "--threads", str(threads),
                    "--max-epochs", str(epochs + 1), "--snapshot-every", "100000", "--no-progress", "--device", "cpu"],
                   cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    with open(out / "run" / "log.csv", newline="") as f:
        cumulative = [float(row["seconds"]) for row in csv.DictReader(f)]
    per_epoch = [b - a for a, b in zip([0.0] + cumulative[:-1], cumulative)]
    return per_epoch[1:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="e8f0d79", help="git revision to compare against (default e8f0d79)")
    ap.add_argument("--domains", nargs="+", default=["grid10_d", "grid10_s"])
    ap.add_argument("--models", nargs="+", default=["qmdpnet", "transnet"], choices=["qmdpnet", "transnet"])
    ap.add_argument("--rounds", type=int, default=2, help="runs per (domain, network, tree), trees alternating")
    ap.add_argument("--epochs", type=int, default=2, help="counted epochs per run (after one warm-up epoch)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--envs", type=int, default=2000)
    ap.add_argument("--per-env", type=int, default=5)
    ap.add_argument("--data-dir", type=Path, default=Path(tempfile.gettempdir()) / "bench_epoch_data")
    ap.add_argument("--baseline-dir", type=Path,
                    help="keep the baseline worktree here and reuse it (with its compiled kernels) in later runs; "
                         "default: a temporary one, removed at the end")
    ap.add_argument("--no-kernels", action="store_true", help="skip the GEMM and kernel probes")
    ap.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)  # internal: run the probes here
    args = ap.parse_args()
    if args.probe:
        probe_main(args)
        return

    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.baseline], capture_output=True,
                         text=True, check=True).stdout.strip()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, check=True).stdout.strip()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"CPU: {cpu_model()} ({os.cpu_count()} CPUs), load average {load:.2f}; python {platform.python_version()}")
    print(f"working tree {REPO} (HEAD {head}{', modified' if dirty else ''}) vs baseline {args.baseline} ({rev}); "
          f"threads {args.threads}; {args.envs} envs x {args.per_env} trajectories; {args.rounds} rounds x "
          f"{args.epochs} counted epochs per tree (after 1 warm-up epoch each)", flush=True)
    datasets = {d: ensure_dataset(args.data_dir, d, args.envs, args.per_env) for d in args.domains}

    scratch = Path(tempfile.mkdtemp(prefix="bench_epoch_"))
    base_tree = args.baseline_dir.resolve() if args.baseline_dir else scratch / "baseline"
    reuse = args.baseline_dir is not None and (base_tree / ".git").exists()
    if reuse:
        here = subprocess.run(["git", "-C", str(base_tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        if here != rev:
            sys.exit(f"bench_epoch: {base_tree} holds {here}, not the baseline {rev}")
    else:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base_tree), rev], check=True,
                       capture_output=True)
    trees = {"baseline": base_tree, "new": REPO}
    try:
        probes = {}
        if not args.no_kernels:
            for name, tree in trees.items():  # also compiles the baseline's kernels (its numba cache is fresh)
                probes[name] = run_probe(tree, args.threads)
            gemm0 = probes["baseline"]["gemm_gflops"]
        results: dict[tuple[str, str], dict[str, list[float]]] = {}
        for domain in args.domains:
            # each round runs every (network, tree) pair of the domain once, so that the TransNet / QMDP-Net ratio
            # compares runs as close in time as the speed-ups do (a shared VM's speed drifts by 10-20 % over minutes)
            for model in args.models:
                results[(domain, model)] = {name: [] for name in trees}
            for r in range(args.rounds):
                order = ["baseline", "new"] if r % 2 == 0 else ["new", "baseline"]
                for model in (args.models if r % 2 == 0 else args.models[::-1]):
                    for name in order:
                        results[(domain, model)][name] += train_epochs(trees[name], datasets[domain], model,
                                                                       args.epochs, args.threads, scratch)
            for model in args.models:
                times = results[(domain, model)]
                b, n = statistics.median(times["baseline"]), statistics.median(times["new"])
                print(f"  {domain:9s} {model:9s} baseline {b:6.3f} s/epoch  new {n:6.3f} s/epoch  "
                      f"baseline/new {b / n:5.2f}", flush=True)
        if not args.no_kernels:
            gemm1 = gemm_probe(args.threads)
    finally:
        if args.baseline_dir is None:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base_tree)], check=False,
                           capture_output=True)
        subprocess.run(["rm", "-rf", str(scratch)], check=False)

    print()
    print(f"seconds per epoch (median of {args.rounds * args.epochs}; min-max in brackets), threads {args.threads}")
    print(f"{'domain':9s} {'network':9s} {'baseline':>22s} {'new':>22s} {'speed-up':>9s}")
    ok = True
    for (domain, model), times in results.items():
        b, n = statistics.median(times["baseline"]), statistics.median(times["new"])
        ok &= b / n >= 2
        print(f"{domain:9s} {model:9s} {b:8.3f} [{min(times['baseline']):.2f}-{max(times['baseline']):.2f}]   "
              f"{n:8.3f} [{min(times['new']):.2f}-{max(times['new']):.2f}]   {b / n:8.2f}x")
    print("TransNet / QMDP-Net per epoch:")
    ratio_ok = True
    for domain in args.domains:
        if (domain, "qmdpnet") in results and (domain, "transnet") in results:
            line = []
            for name in trees:
                r = statistics.median(results[(domain, "transnet")][name]) / statistics.median(
                    results[(domain, "qmdpnet")][name])
                line.append(f"{name} {r:.2f}")
                if name == "new":
                    ratio_ok &= r <= 1.2
            print(f"  {domain:9s} " + ", ".join(line))
    print(f"goals: >= 2x faster than the baseline everywhere: {'met' if ok else 'NOT met'}; "
          f"TransNet / QMDP-Net <= 1.2: {'met' if ratio_ok else 'NOT met'}")

    if probes:
        print()
        print(f"one-thread float32 GEMM (512^3): {gemm0:.1f} GFLOP/s at the start, {gemm1:.1f} at the end")
        peak = max(gemm0, gemm1)
        print(f"kernels at batch {BATCH}, {SIZE}x{SIZE}, K {K}, BPTT {STEPS} (median ms; nominal GFLOP/s; % of GEMM):")
        for kind in ("qmdpnet", "transnet"):
            for kernel, flops in KERNEL_FLOPS.items():
                cells = []
                for name in trees:
                    sec = probes[name][kind][kernel]
                    rate = flops / sec / 1e9
                    cells.append(f"{name} {sec * 1e3:6.2f} ms {rate:5.1f} GFLOP/s {100 * rate / peak:4.0f}%")
                print(f"  {kind:9s} {kernel:16s} " + "   ".join(cells))


if __name__ == "__main__":
    main()
