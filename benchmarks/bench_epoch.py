"""Seconds per training epoch, the working tree against a baseline revision, in the same run.

    python benchmarks/bench_epoch.py [--baseline e8f0d79] [--domains grid10_d grid10_s]
                                     [--models qmdpnet transnet] [--rounds 2] [--epochs 2] [--threads 1]
                                     [--interleave epoch|process] [--data-dir /tmp/bench_epoch_data]
                                     [--no-kernels]

Real epochs through the training CLI (``python -m transnet train``): for each domain the training set
of ``generate --split train --envs 2000 --per-env 5 --seed 0`` (made once with the working tree and kept
in ``--data-dir``), both networks, ``--threads`` torch threads. The baseline revision is checked out
into a temporary ``git worktree`` (removed at the end).

``--interleave epoch`` (the default) takes turns epoch by epoch. For each domain one ``train`` process per
(network, tree) runs its first epoch (which also compiles or loads the numba kernels, not counted) and
then waits; the processes then run one epoch each in turn, in one order in even rounds and the reverse in
odd ones, ``--rounds`` x ``--epochs`` rounds. A process waits inside ``Trainer._write_log`` (after the
epoch's clock has stopped, before the next one starts; both trees have it), so the four epochs of a round
are a few seconds apart and meet the same phase of a shared machine, where runs minutes apart met phases
up to 1.5x apart. ``--interleave process`` is the earlier scheme: a fresh process of 1 + ``--epochs``
epochs per (network, tree) and round, the trees alternating (baseline first in even rounds), the networks
too (reversed in odd rounds).

The figures are the medians of the counted epochs (``seconds`` of ``log.csv``, which times training +
validation of an epoch and nothing else), and, because the epochs of a round are neighbours in time, the
medians of the per-round ratios (baseline / new of one network, TransNet / QMDP-Net of one tree): a drift
of the machine's speed that moves both epochs of a pair cancels in their ratio.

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
    """The CPU's model name, with its family/model numbers and widest SIMD: a VM may name only "AMD EPYC", which
    covers cores from Zen 1 (AVX2 at half width) to Zen 4 (AVX-512), several times apart in these kernels."""
    try:
        info = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
        flags = info.get("flags", "").split()
        simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "no AVX")
        return f"{info['model name']} (family {info.get('cpu family', '?')} model {info.get('model', '?')}, {simd})"
    except (OSError, KeyError):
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
                          cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        raise SystemExit(f"bench_epoch: the kernel probe in {tree} failed ({sys.executable}): {tail}")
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


def tree_env(tree: Path) -> dict:
    """The environment of a process that runs ``tree``'s package with its default kernel choice."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("TRANSNET_KERNELS", None)
    return env


def train_args(data: Path, model: str, run_dir: Path, epochs: int, threads: int) -> list[str]:
    """``transnet train``'s arguments for a fresh run of 1 + ``epochs`` epochs (seed 0, no snapshots, CPU)."""
    return ["train", "--data", str(data), "--model", model, "--out-dir", str(run_dir), "--seed", "0",
            "--threads", str(threads), "--max-epochs", str(epochs + 1), "--snapshot-every", "100000",
            "--no-progress", "--device", "cpu"]


def train_epochs(tree: Path, data: Path, model: str, epochs: int, threads: int, scratch: Path) -> list[float]:
    """Seconds of each epoch of a fresh ``train`` run of 1 + ``epochs`` epochs, the first dropped."""
    out = Path(tempfile.mkdtemp(dir=scratch))
    subprocess.run([sys.executable, "-m", "transnet", *train_args(data, model, out / "run", epochs, threads)],
                   cwd=tree, env=tree_env(tree), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    with open(out / "run" / "log.csv", newline="") as f:
        cumulative = [float(row["seconds"]) for row in csv.DictReader(f)]
    per_epoch = [b - a for a, b in zip([0.0] + cumulative[:-1], cumulative)]
    return per_epoch[1:]


# --- epoch by epoch: train processes that wait between epochs ---------------------------------------------------


def gate_main(report_fd: int, train_args: list[str]) -> None:
    """``transnet train`` of the tree on sys.path, which after each epoch's log row reports the row's cumulative
    ``seconds`` on ``report_fd`` and waits for a line on stdin before going on to the next epoch. The wait is in
    ``Trainer._write_log``, after the epoch's clock has stopped and before the next epoch's starts."""
    from transnet.cli import main as cli_main
    from transnet.training import trainer

    report = os.fdopen(report_fd, "w")
    write_log = trainer.Trainer._write_log

    def gated(self, rows):
        write_log(self, rows)
        report.write(f"{rows[-1]['seconds']!r}\n")
        report.flush()
        if not sys.stdin.readline():  # the benchmark went away
            raise SystemExit(1)

    trainer.Trainer._write_log = gated
    raise SystemExit(cli_main(train_args))


class GatedRun:
    """A fresh ``train`` run of 1 + ``epochs`` epochs in ``tree`` that runs its first epoch at once and each
    further one when ``next_epoch`` is called, which returns that epoch's seconds."""

    def __init__(self, tree: Path, data: Path, model: str, epochs: int, threads: int, scratch: Path):
        out = Path(tempfile.mkdtemp(dir=scratch))
        self.label = f"{model} in {tree}"
        self.err_path = out / "stderr.txt"
        r, w = os.pipe()
        with open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--gate", str(w),
                 *train_args(data, model, out / "run", epochs, threads)],
                cwd=tree, env=tree_env(tree), stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err,
                pass_fds=(w,), text=True)
        os.close(w)
        self.reports = os.fdopen(r)
        self.seconds = 0.0

    def wait_epoch(self) -> float:
        line = self.reports.readline()
        if not line:
            raise self._failed(self.proc.wait())
        cumulative = float(line)
        seconds, self.seconds = cumulative - self.seconds, cumulative
        return seconds

    def next_epoch(self) -> float:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        return self.wait_epoch()

    def finish(self) -> None:
        """Let the run end after its last epoch (untimed) and check that it ended well."""
        self.proc.stdin.write("go\n")
        self.proc.stdin.close()
        if self.proc.wait() != 0:
            raise self._failed(self.proc.returncode)
        self.reports.close()

    def _failed(self, rc: int) -> RuntimeError:
        tail = self.err_path.read_text().strip().splitlines()[-5:]
        return RuntimeError(f"bench_epoch: train ({self.label}) exited with {rc}: " + " | ".join(tail))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.reports.close()


def turn_order(jobs: list, rounds: int) -> list[list]:
    """The jobs' order in each round: as given in even rounds, reversed in odd ones (so that a steady drift of
    the machine's speed favours no job)."""
    return [list(jobs) if r % 2 == 0 else list(jobs)[::-1] for r in range(rounds)]


def interleaved_epochs(jobs: dict, rounds: int, threads: int, scratch: Path) -> dict:
    """{key: (tree, data, model)} -> {key: seconds of ``rounds`` counted epochs, in round order}, one process per
    key taking turns epoch by epoch (``turn_order``). The first epochs (not counted) run one process at a time."""
    runs, times = {}, {key: [] for key in jobs}
    try:
        for key, (tree, data, model) in jobs.items():
            runs[key] = GatedRun(tree, data, model, rounds, threads, scratch)
            runs[key].wait_epoch()  # the warm-up epoch: kernels compiled or loaded
        for order in turn_order(list(jobs), rounds):
            for key in order:
                times[key].append(runs[key].next_epoch())
        for run in runs.values():
            run.finish()
    finally:
        for run in runs.values():
            run.kill()
    return times


def paired_ratio(num: list[float], den: list[float]) -> float:
    """The median of the per-round ratios num[i] / den[i] (epochs of one round are neighbours in time)."""
    return statistics.median(a / b for a, b in zip(num, den))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="e8f0d79", help="git revision to compare against (default e8f0d79)")
    ap.add_argument("--domains", nargs="+", default=["grid10_d", "grid10_s"])
    ap.add_argument("--models", nargs="+", default=["qmdpnet", "transnet"], choices=["qmdpnet", "transnet"])
    ap.add_argument("--rounds", type=int, default=2,
                    help="rounds per domain (with --interleave process: fresh runs per (network, tree))")
    ap.add_argument("--epochs", type=int, default=2,
                    help="counted epochs per round and (network, tree) (after one warm-up epoch per process)")
    ap.add_argument("--interleave", choices=["epoch", "process"], default="epoch",
                    help="take turns epoch by epoch in long-lived processes (default), or run by run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--envs", type=int, default=2000)
    ap.add_argument("--per-env", type=int, default=5)
    ap.add_argument("--data-dir", type=Path, default=Path(tempfile.gettempdir()) / "bench_epoch_data")
    ap.add_argument("--baseline-dir", type=Path,
                    help="keep the baseline worktree here and reuse it (with its compiled kernels) in later runs; "
                         "default: a temporary one, removed at the end")
    ap.add_argument("--no-kernels", action="store_true", help="skip the GEMM and kernel probes")
    ap.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)  # internal: run the probes here
    if len(sys.argv) > 2 and sys.argv[1] == "--gate":  # internal: a train process taking turns
        gate_main(int(sys.argv[2]), sys.argv[3:])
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
          f"{args.epochs} counted epochs per tree (after 1 warm-up epoch each), turns by {args.interleave}", flush=True)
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
            if args.interleave == "epoch":
                jobs = {(model, name): (tree, datasets[domain], model) for model in args.models
                        for name, tree in trees.items()}
                times = interleaved_epochs(jobs, args.rounds * args.epochs, args.threads, scratch)
                for (model, name), secs in times.items():
                    results[(domain, model)][name] = secs
            else:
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
    print(f"seconds per epoch (median of {args.rounds * args.epochs}; min-max in brackets), threads {args.threads}, "
          f"turns by {args.interleave}; speed-up as the ratio of the medians and as the median of the per-round "
          f"ratios (paired)")
    print(f"{'domain':9s} {'network':9s} {'baseline':>22s} {'new':>22s} {'speed-up':>9s} {'paired':>7s}")
    ok = {"medians": True, "paired": True}
    for (domain, model), times in results.items():
        b, n = statistics.median(times["baseline"]), statistics.median(times["new"])
        paired = paired_ratio(times["baseline"], times["new"])
        ok["medians"] &= b / n >= 2
        ok["paired"] &= paired >= 2
        print(f"{domain:9s} {model:9s} {b:8.3f} [{min(times['baseline']):.2f}-{max(times['baseline']):.2f}]   "
              f"{n:8.3f} [{min(times['new']):.2f}-{max(times['new']):.2f}]   {b / n:8.2f}x {paired:6.2f}x")
    print("TransNet / QMDP-Net per epoch (ratio of the medians; paired):")
    ratio_ok = {"medians": True, "paired": True}
    for domain in args.domains:
        if (domain, "qmdpnet") in results and (domain, "transnet") in results:
            line = []
            for name in trees:
                t, q = results[(domain, "transnet")][name], results[(domain, "qmdpnet")][name]
                r, rp = statistics.median(t) / statistics.median(q), paired_ratio(t, q)
                line.append(f"{name} {r:.2f}; {rp:.2f}")
                if name == "new":
                    ratio_ok["medians"] &= r <= 1.2
                    ratio_ok["paired"] &= rp <= 1.2
            print(f"  {domain:9s} " + ", ".join(line))
    for how in ("medians", "paired"):
        print(f"goals ({how}): >= 2x faster than the baseline everywhere: {'met' if ok[how] else 'NOT met'}; "
              f"TransNet / QMDP-Net <= 1.2: {'met' if ratio_ok[how] else 'NOT met'}")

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
