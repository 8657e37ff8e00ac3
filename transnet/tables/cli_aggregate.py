"""``python -m transnet aggregate``: evaluation summaries -> one tidy CSV of every reproduced number.

Each ``--entry`` names the cell group one summary feeds (see ``transnet.tables.aggregate``)::

    python -m transnet aggregate --out results/paper/tables/results.csv \\
        --entry table=table1,domain=grid10_d,agent=expert,group=converged,seed=0,summary=EXPERT.csv \\
        --entry table=table1,domain=grid10_d,agent=qmdpnet,group=converged,seed=0,summary=BEST.csv,log=LOG.csv
"""

from __future__ import annotations

import argparse

from transnet.tables.aggregate import EPOCHS_MODES, aggregate, parse_entry, write_tidy


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--entry", action="append", required=True, metavar="KEY=VALUE,...",
                        help="table=,domain=,agent=,group=converged|snapshot,seed=,summary=PATH[,log=PATH]; repeat")
    parser.add_argument("--out", required=True, metavar="CSV", help="tidy CSV to write (atomically)")
    parser.add_argument("--epochs", choices=EPOCHS_MODES, default="total",
                        help="Table 1 'Epochs' of a converged policy: epochs run (default, SPEC Q6) or the best epoch")
    parser.add_argument("--allow-pending", action="store_true",
                        help="an entry whose files do not exist yet makes its cells 'pending' instead of an error")


def run(args: argparse.Namespace) -> int:
    tidy = aggregate([parse_entry(e) for e in args.entry], epochs=args.epochs, allow_pending=args.allow_pending)
    write_tidy(tidy, args.out)
    n_pending = int((tidy["status"] == "pending").sum())
    print(f"aggregate: {len(tidy)} cells from {len(args.entry)} summaries -> {args.out}"
          + (f" ({n_pending} pending)" if args.allow_pending else ""))
    return 0
