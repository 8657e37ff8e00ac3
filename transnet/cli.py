"""Command line: ``python -m transnet <command> ...``.

Commands are dispatched lazily so that ``python -m transnet generate`` does not import torch.
Each command module exposes ``register(parser)`` (adds its arguments) and ``run(args)``
(does the work; returns an exit status or None).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

from transnet.deadline import DEADLINE_ENV, PAUSED, env_deadline
from transnet.errors import TransnetError

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("transnet.data.generate", "generate an expert dataset or a scenario set"),
    "train": ("transnet.training.cli", "train QMDP-Net or TransNet by imitation"),
    "evaluate": ("transnet.evaluation.cli", "evaluate a policy or the expert on a scenario set"),
    "ingest-map": ("transnet.maps.cli", "turn a LIDAR occupancy image into a grid"),
    "map-agreement": ("transnet.maps.agreement", "free-cell IoU (best small shift) of two grids of one building"),
    "aggregate": ("transnet.tables.cli_aggregate", "collect evaluation summaries into tidy CSVs"),
    "render-tables": ("transnet.tables.cli_render", "render the paper's tables and the comparison"),
    "figures": ("transnet.figures.cli", "draw kernels, learning curves, maze and map figures"),
    "store": ("transnet.store", "save or restore a run's committed state (chunked runs)"),
}
# Commands that run after a chunk's deadline; every other one refuses to start (transnet.deadline).
AFTER_DEADLINE = ("train", "store")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m transnet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:  # only import the module we are about to run
            module = importlib.import_module(module_name)
            module.register(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        deadline = env_deadline()
        if deadline is not None and args.command not in AFTER_DEADLINE and time.time() >= deadline:
            print(f"paused: the chunk's deadline ({DEADLINE_ENV}) has passed; {args.command} not started",
                  file=sys.stderr)
            return PAUSED
        status = args._run(args)
    except TransnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return int(status or 0)
