"""``python -m transnet evaluate``: one agent on one scenario set -> episode CSV + one-row summary CSV.

Columns (docs/ARCHITECTURE.md, CLI contract):
  episodes: scenario, repeat, agent, success, steps, collisions, seed
  summary:  label, agent, domain, checkpoint, epoch, train_seconds, n, sr, sr_ci_low, sr_ci_high,
            tl, tl_ci_low, tl_ci_high, cr, cr_ci_low, cr_ci_high
Undefined values (the expert's epoch, TL when nothing succeeded) are empty cells. Both files are written
atomically after the whole evaluation, so an interrupted run leaves neither.
"""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

from transnet.errors import TransnetError
from transnet.evaluation.metrics import CI_METHODS

AGENTS = ("expert", "network", "authors")
EPISODE_COLUMNS = ("scenario", "repeat", "agent", "success", "steps", "collisions", "seed")
SUMMARY_COLUMNS = ("label", "agent", "domain", "checkpoint", "epoch", "train_seconds", "n", "sr", "sr_ci_low",
                   "sr_ci_high", "tl", "tl_ci_low", "tl_ci_high", "cr", "cr_ci_low", "cr_ci_high")


def register(parser) -> None:
    parser.add_argument("--scenarios", required=True, help="scenario set .npz (python -m transnet generate --split eval)")
    parser.add_argument("--agent", required=True, choices=AGENTS,
                        help="expert: QMDP on the true model; network: a training checkpoint; "
                             "authors: the QMDP-Net authors' released weights (.npz)")
    parser.add_argument("--checkpoint", help="checkpoint .pt (network) or weights .npz (authors)")
    parser.add_argument("--out-episodes", required=True, help="per-episode CSV")
    parser.add_argument("--out-summary", required=True, help="one-row summary CSV")
    parser.add_argument("--label", help="label of the summary row (default: the agent name)")
    parser.add_argument("--k", type=int, help="value-iteration steps of the network (default: the set's K, "
                                              "else 3 max(H, W))")
    parser.add_argument("--repeats", type=int, default=1, help="rollouts per scenario (repeat 0 = stored seed)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (networks only)")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--exact-expert", action="store_true", help="QN's exact QMDP expert (SPEC §2)")
    parser.add_argument("--batch-size", type=int, default=0,
                        help="scenarios per lockstep batch (default 0: all at once; results do not depend on it)")
    parser.add_argument("--ci", choices=CI_METHODS, default="bootstrap", help="TL/CR interval method")
    parser.add_argument("--ci-seed", type=int, default=0, help="seed of the bootstrap resamples")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _fmt(x) -> str:
    """Deterministic CSV cell: '' for None/NaN, ints as ints, floats with 10 significant digits."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    if isinstance(x, bool):
        return str(int(x))
    if isinstance(x, float):
        return f"{x:.10g}"
    return str(x)


def _csv_text(columns, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows([[_fmt(v) for v in row] for row in rows])
    return buf.getvalue()


def episode_rows(res, agent: str):
    for i in range(len(res)):
        yield (int(res.scenario[i]), int(res.repeat[i]), agent, bool(res.success[i]), int(res.steps[i]),
               int(res.collisions[i]), int(res.seed[i]))


def summary_row(summary, label, agent, domain, checkpoint, epoch, train_seconds):
    s = summary
    return (label, agent, domain, checkpoint, epoch, train_seconds, s.n, s.sr.value, s.sr.low, s.sr.high,
            s.tl.value, s.tl.low, s.tl.high, s.cr.value, s.cr.low, s.cr.high)


def _make_agent(args, sc):
    """-> (agent, checkpoint info or None)."""
    if args.agent == "expert":
        if args.checkpoint or args.k is not None:
            raise TransnetError("--checkpoint and --k apply to --agent network|authors, not the expert")
        from transnet.evaluation.agents import make_expert

        return make_expert(sc, exact_expert=args.exact_expert), None
    if args.exact_expert:
        raise TransnetError("--exact-expert applies to --agent expert only")
    if not args.checkpoint:
        raise TransnetError(f"--agent {args.agent} needs --checkpoint")
    import torch

    from transnet.evaluation.agents import NetworkAgent, load_authors, load_checkpoint, resolve_device
    from transnet.evaluation.evaluate import k_iterations
    from transnet.heap import keep_heap

    if args.threads:
        torch.set_num_threads(args.threads)
    keep_heap()  # each batch's large arrays reuse the heap (transnet.heap)
    device = resolve_device(args.device)
    net, info = (load_checkpoint if args.agent == "network" else load_authors)(args.checkpoint)
    return NetworkAgent(net, k=k_iterations(sc, args.k), device=device), info


def run(args) -> int:
    from transnet.data.format import read_scenarios
    from transnet.evaluation.evaluate import evaluate
    from transnet.evaluation.metrics import summarise
    from transnet.io import atomic_path

    if args.repeats < 1:
        raise TransnetError(f"--repeats must be >= 1, got {args.repeats}")
    if args.batch_size < 0:
        raise TransnetError(f"--batch-size must be >= 0, got {args.batch_size}")
    if args.threads is not None and args.threads < 1:
        raise TransnetError(f"--threads must be >= 1, got {args.threads}")
    if Path(args.out_episodes).resolve() == Path(args.out_summary).resolve():
        raise TransnetError("--out-episodes and --out-summary must be different files")
    sc = read_scenarios(args.scenarios)
    agent, info = _make_agent(args, sc)
    t0 = time.perf_counter()
    res = evaluate(agent, sc, repeats=args.repeats, batch_size=args.batch_size or None,
                   progress=not args.no_progress)
    seconds = time.perf_counter() - t0
    summary = summarise(res.success, res.steps, res.collisions, ci=args.ci, seed=args.ci_seed)
    label = args.label or args.agent
    row = summary_row(summary, label, args.agent, sc.meta.get("domain"), args.checkpoint,
                      info.epoch if info else None, info.train_seconds if info else None)
    # both files or neither: the temporaries are moved into place only after both were written
    with atomic_path(args.out_episodes) as tmp_ep, atomic_path(args.out_summary) as tmp_sum:
        tmp_ep.write_text(_csv_text(EPISODE_COLUMNS, episode_rows(res, args.agent)))
        tmp_sum.write_text(_csv_text(SUMMARY_COLUMNS, [row]))
    if not args.no_progress:
        import sys

        tl = "-" if math.isnan(summary.tl.value) else f"{summary.tl.value:.1f}"
        print(f"{label}: n={summary.n} SR {summary.sr.value:.1f} % TL {tl} CR {summary.cr.value:.1f} % "
              f"({seconds:.1f} s)", file=sys.stderr)
    return 0
