"""``python -m transnet figures <kind> ...``: kernels, curves, dynmaze, maps, learned-classes (docs/figures.md).

Every kind writes a PNG at a fixed size (``--out`` ending in .png or .pdf; ``--pdf`` adds the other format,
for LaTeX). Outputs are written atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from transnet.errors import TransnetError


def _label_path(text: str) -> tuple[str | None, str]:
    """'LABEL=PATH' -> (LABEL, PATH); a plain 'PATH' -> (None, PATH)."""
    label, sep, path = text.partition("=")
    if sep and label and "/" not in label:
        return label, path
    return None, text


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _vmax(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'auto', got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"--vmax must be > 0, got {text}")
    return v


def register(parser: argparse.ArgumentParser) -> None:
    kinds = parser.add_subparsers(dest="kind", metavar="<kind>", required=True)

    p = kinds.add_parser("kernels", help="heat maps of learned 3x3 transition kernels",
                         description="Heat maps of one action's learned kernels (probability in each cell): one "
                                     "panel per QMDP-Net checkpoint, one per chosen class per TransNet checkpoint; "
                                     "optionally a sheet of every class x action.")
    p.add_argument("--checkpoint", action="append", required=True, metavar="CKPT",
                   help="training checkpoint (.pt); repeat to put networks side by side (e.g. QMDP-Net, TransNet)")
    p.add_argument("--out", required=True, help="figure file (.png or .pdf)")
    p.add_argument("--sheet", help="also draw every class x action of the first TransNet checkpoint here")
    p.add_argument("--which", choices=("planner", "filter"), default="planner", help="kernel set (default planner)")
    p.add_argument("--action", type=int, default=1, help="action index 0 E, 1 S, 2 W, 3 N, 4 Stay (default 1)")
    p.add_argument("--classes", type=_int_list, default=None,
                   help="TransNet classes to show, e.g. 0,2 (default: 0 and the class blocked in the move's "
                        "direction: 0,2 for South)")
    p.add_argument("--vmax", type=_vmax, default=1.0, help="colour scale 0..VMAX, or 'auto' for the data's own min..max (default 1)")
    p.add_argument("--annotate", choices=("auto", "always", "never"), default="auto",
                   help="probabilities on the sheet (auto: when |C| <= 16)")
    p.add_argument("--pdf", action="store_true", help="also write the PDF (or PNG) sibling of --out")
    p.set_defaults(_kind_run=_run_kernels)

    p = kinds.add_parser("curves", help="loss and learning-rate curves of training runs",
                         description="Training/validation loss and learning-rate decays per epoch of training runs, "
                                     "overlaid (snapshot epochs and the best epoch marked).")
    p.add_argument("--run", action="append", required=True, metavar="[LABEL=]DIR",
                   help="training output directory (holds log.csv); LABEL defaults to the run's model kind")
    p.add_argument("--out", required=True, help="figure file (.png or .pdf)")
    p.add_argument("--title", default="", help="figure title, e.g. the domain")
    p.add_argument("--x", choices=("epoch", "seconds"), default="epoch", help="horizontal axis (default epoch)")
    p.add_argument("--linear", action="store_true", help="linear loss axis (default log)")
    p.add_argument("--pdf", action="store_true", help="also write the PDF (or PNG) sibling")
    p.set_defaults(_kind_run=_run_curves)

    p = kinds.add_parser("dynmaze", help="a dynamic maze in both gate states with the expert's path",
                         description="One dynamic-maze scenario drawn in both gate states: start, goal, open and "
                                     "closed gates and the expert's recorded path in each gate state.")
    p.add_argument("--scenarios", required=True, help="dynamic-maze scenario set (.npz from generate --split eval)")
    p.add_argument("--out", required=True, help="figure file (.png or .pdf)")
    p.add_argument("--scenario", type=int, default=None,
                   help="scenario index (default: the first whose expert episode succeeds after a swap)")
    p.add_argument("--exact-expert", action="store_true", help="use the exact (QN) expert instead of LCI's")
    p.add_argument("--pdf", action="store_true", help="also write the PDF (or PNG) sibling")
    p.set_defaults(_kind_run=_run_dynmaze)

    p = kinds.add_parser("maps", help="an ingested map with scenarios and each agent's trajectory",
                         description="A realistic map with the start and goal of a few scenarios and the recorded "
                                     "trajectory of each agent (networks from checkpoints, optionally the expert).")
    p.add_argument("--scenarios", help="scenario set on the map (.npz); without it only the map is drawn")
    p.add_argument("--grid", help="ingested grid (.npz with key 'grid'); must equal the set's map when both given")
    p.add_argument("--out", required=True, help="figure file (.png or .pdf)")
    p.add_argument("--agent", action="append", default=[], metavar="LABEL=CKPT",
                   help="network to roll out (repeatable); LABEL qmdpnet / transnet picks the house colour")
    p.add_argument("--expert", action="store_true", help="also roll out the expert")
    p.add_argument("--exact-expert", action="store_true", help="the exact (QN) expert (implies --expert)")
    p.add_argument("--scenario-index", type=_int_list, default=None, metavar="I,J,...",
                   help="scenarios to draw (default: the first --count)")
    p.add_argument("--count", type=int, default=3, help="number of scenarios (default 3)")
    p.add_argument("--k", type=int, default=None, help="value-iteration steps (default: the set's K)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda (default cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--title", default="", help="figure title, e.g. the map's name")
    p.add_argument("--pdf", action="store_true", help="also write the PDF (or PNG) sibling")
    p.set_defaults(_kind_run=_run_maps)

    p = kinds.add_parser("learned-classes", help="transnet_learned: learned class maps vs c(s), contingency table",
                         description="Beyond the paper: the classes a transnet_learned network assigns (argmax "
                                     "p(c|s)) on a few maps of a scenario set next to the hand-coded c(s), and the "
                                     "contingency table of the two over every free cell of the set's maps, with "
                                     "the mutual information.")
    p.add_argument("--checkpoint", required=True, help="transnet_learned training checkpoint (.pt)")
    p.add_argument("--scenarios", required=True, help="scenario set whose maps are classified (.npz)")
    p.add_argument("--out", required=True, help="figure file (.png or .pdf)")
    p.add_argument("--maps", type=int, default=4, help="maps drawn (default 4)")
    p.add_argument("--title", default="", help="figure title")
    p.add_argument("--contingency", metavar="CSV", help="write the contingency table here")
    p.add_argument("--contingency-md", metavar="MD", help="and as Markdown with the mutual information")
    p.add_argument("--pdf", nargs="?", const=True, default=False, metavar="PATH",
                   help="also write the PDF (or PNG) sibling of --out")
    p.set_defaults(_kind_run=_run_learned_classes)


def _run_kernels(args) -> None:
    from transnet.figures import kernels

    if not 0 <= args.action < 5:
        raise TransnetError(f"--action must be 0..4, got {args.action}")
    written = kernels.plot_kernels(args.checkpoint, args.out, which=args.which, action=args.action,
                                   classes=args.classes, vmax=args.vmax, pdf=args.pdf)
    if args.sheet:
        loaded = [kernels.load_kernels(c, args.which) for c in args.checkpoint]
        pick = next((k for k in loaded if k.num_classes > 1), loaded[0])
        annotate = {"auto": None, "always": True, "never": False}[args.annotate]
        written += kernels.save_sheet(pick, args.sheet, vmax=args.vmax, annotate=annotate)  # --pdf: --out only
    _report(written)


def _run_curves(args) -> None:
    from transnet.figures import curves

    runs = [curves.read_log(path, label) for label, path in map(_label_path, args.run)]
    _report(curves.plot_curves(runs, args.out, title=args.title, x=args.x, pdf=args.pdf, log_loss=not args.linear))


def _run_dynmaze(args) -> None:
    from transnet.figures import dynmaze

    _report(dynmaze.plot_dynmaze(args.scenarios, args.out, scenario=args.scenario, exact_expert=args.exact_expert,
                                 pdf=args.pdf))


def _run_maps(args) -> None:
    from transnet.figures import maps

    agents = []
    for text in args.agent:
        label, path = _label_path(text)
        if label is None:
            raise TransnetError(f"--agent {text!r}: expected LABEL=CHECKPOINT")
        agents.append((label, path))
    if args.count < 1:
        raise TransnetError(f"--count must be >= 1, got {args.count}")
    if args.threads is not None:
        if args.threads < 1:
            raise TransnetError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    _report(maps.plot_maps(
        out=args.out, scenarios=args.scenarios, grid=args.grid, agents=agents,
        expert=args.expert or args.exact_expert, exact_expert=args.exact_expert, indices=args.scenario_index,
        count=args.count, k=args.k, device=args.device, title=args.title, pdf=args.pdf,
    ))


def _run_learned_classes(args) -> None:
    from transnet.figures import learned

    if args.maps < 1:
        raise TransnetError(f"--maps must be >= 1, got {args.maps}")
    if isinstance(args.pdf, str) and Path(args.pdf) != Path(args.out).with_suffix(".pdf"):
        raise TransnetError(f"--pdf {args.pdf}: the sibling of --out is {Path(args.out).with_suffix('.pdf')}")
    _report(learned.run_learned_classes(args.checkpoint, args.scenarios, args.out, maps=args.maps, title=args.title,
                                        pdf=bool(args.pdf), csv=args.contingency, md=args.contingency_md))


def _report(paths: list[Path]) -> None:
    for path in paths:
        print(f"wrote {path}")


def run(args) -> int:
    args._kind_run(args)
    return 0
