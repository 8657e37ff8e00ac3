"""``python -m transnet render-tables``: tidy results -> the paper's three tables and the comparison.

Writes into ``--out-dir`` (each file atomically): ``table1_main.tex``, ``table2_set_size.tex``,
``table3_realistic.tex`` and ``comparison.csv``, ``comparison.md``, ``comparison.tex``. With ``--tables
extension`` (beyond the paper, no reference values): ``extension.tex`` only, no comparison.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from transnet.io import atomic_write_text
from transnet.tables.aggregate import read_tidy
from transnet.tables.compare import Tolerance, compare, summary_counts, to_markdown
from transnet.tables.reference import DEFAULT_REFERENCE_DIR, read_reference
from transnet.tables.layout import EXTRA_TABLES, TABLES
from transnet.tables.render import DEFAULT_TEMPLATES, TABLE_FILES, render_comparison_tex, render_table

COMPARISON_FILES = ("comparison.csv", "comparison.md", "comparison.tex")


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tidy", required=True, metavar="CSV", help="tidy results from `aggregate`")
    parser.add_argument("--out-dir", required=True, metavar="DIR")
    parser.add_argument("--reference-dir", default=str(DEFAULT_REFERENCE_DIR), metavar="DIR",
                        help="the paper's numbers (default: paper_tables/reference)")
    parser.add_argument("--templates", default=str(DEFAULT_TEMPLATES), metavar="DIR",
                        help="Jinja2 templates (default: workflow/templates)")
    parser.add_argument("--run", default="", help="config name printed in captions")
    parser.add_argument("--tables", choices=["paper", *EXTRA_TABLES], default="paper",
                        help="the paper's three tables and the comparison (default), or the extension's table")
    defaults = Tolerance()
    parser.add_argument("--tol-sr", type=float, default=defaults.sr, help="SR tolerance, percentage points")
    parser.add_argument("--tol-tl", type=float, default=defaults.tl_rel, help="TL tolerance, fraction of the paper's TL")
    parser.add_argument("--tol-cr", type=float, default=defaults.cr, help="CR tolerance, percentage points")


def run(args: argparse.Namespace) -> int:
    tidy = read_tidy(args.tidy)
    out = Path(args.out_dir)
    if args.tables != "paper":
        name = TABLE_FILES[args.tables]
        atomic_write_text(out / name, render_table(tidy, args.tables, args.templates, args.run))
        print(f"render-tables: {out / name}")
        return 0
    reference = read_reference(args.reference_dir)
    texts = {TABLE_FILES[t]: render_table(tidy, t, args.templates, args.run) for t in TABLES}
    cmp = compare(tidy, reference, Tolerance(sr=args.tol_sr, tl_rel=args.tol_tl, cr=args.tol_cr))
    texts["comparison.csv"] = cmp.to_csv(index=False, float_format="%.10g", lineterminator="\n")
    texts["comparison.md"] = to_markdown(cmp, f"Paper vs reproduction ({args.run})" if args.run else "Paper vs reproduction")
    texts["comparison.tex"] = render_comparison_tex(cmp, args.templates, args.run)
    for name, text in texts.items():  # everything rendered before anything is written
        atomic_write_text(out / name, text)
    ok, flagged = summary_counts(cmp)
    print(f"render-tables: {len(texts)} files in {out}; {ok} of {flagged} flagged cells within tolerance")
    return 0
