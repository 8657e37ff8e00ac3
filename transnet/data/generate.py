"""``python -m transnet generate``: an expert training set (--split train) or an evaluation scenario set (--split eval).

Example::

    python -m transnet generate --domain grid10_s --split train --envs 2000 --per-env 5 --seed 1 --out data/grid10_s.npz
    python -m transnet generate --domain map_s --split eval --envs 1 --per-env 25 --seed 7 \\
        --map maps/intel.npz --out data/intel_s_eval.npz

Every argument is checked before any work starts; a bad one gives ``error: <one line>`` and no file.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from transnet.errors import TransnetError


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", required=True, help="domain name (transnet/domains/registry.py)")
    parser.add_argument("--split", required=True, choices=("train", "eval"))
    parser.add_argument("--envs", type=int, required=True, help="number of environments (maps)")
    parser.add_argument("--per-env", type=int, required=True, help="trajectories / scenarios per environment")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", required=True, help="output .npz")
    parser.add_argument("--map", default=None, help="map file (npz, key 'grid') for map_d / map_s")
    parser.add_argument("--workers", type=int, default=1, help="processes for --split train (same result for any N)")
    parser.add_argument("--exact-expert", action="store_true", help="QN's exact expert instead of LCI's (train)")
    parser.add_argument("--p-move", type=float, default=None, help="override the domain's p_move")
    parser.add_argument("--p-obs", type=float, default=None, help="override the domain's p_obs")
    parser.add_argument("--limit", type=int, default=None, help="override the step limit (default 4 (H + W))")
    parser.add_argument("--v2-marking", choices=("open", "closed"), default=None,
                        help="dynamic maze V2 image: open gate = 2 (paper, default) or closed gate = 2 (LCI)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _check_output(path: Path) -> None:
    """Fail early (before minutes of generation) if ``path`` cannot be written; creates its directory."""
    if path.suffix != ".npz":
        raise TransnetError(f"{path}: output must be a .npz file")
    if path.is_dir():
        raise TransnetError(f"{path}: is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise TransnetError(f"{path}: output directory is not writable ({exc.strerror or exc})") from None


def run(args: argparse.Namespace) -> int:
    from transnet.domains.registry import get_domain

    spec = get_domain(args.domain, p_move=args.p_move, p_obs=args.p_obs, limit=args.limit)
    if args.limit is not None and args.limit < 1:
        raise TransnetError(f"--limit must be >= 1, got {args.limit}")
    if args.envs < 1 or args.per_env < 1:
        raise TransnetError(f"--envs and --per-env must be >= 1, got {args.envs} and {args.per_env}")
    if args.workers < 1:
        raise TransnetError(f"--workers must be >= 1, got {args.workers}")
    if args.exact_expert and args.split == "eval":
        raise TransnetError("--exact-expert applies to --split train; evaluation picks its expert (evaluate --exact-expert)")
    if args.v2_marking is not None and spec.generator != "dynmaze":
        raise TransnetError(f"--v2-marking applies to dynamic mazes only, not to domain {spec.name!r}")
    map_grid = None
    if spec.generator != "map" and args.map is not None:
        raise TransnetError(f"domain {spec.name!r} draws its own maps; --map is only for map_d / map_s")
    if spec.generator == "map":
        if args.map is None:
            raise TransnetError(f"domain {spec.name!r} needs --map GRID.npz")
        from transnet.domains.image import load_grid

        map_grid = load_grid(args.map)
    out = Path(args.out)
    _check_output(out)

    from transnet.data import build, format

    if args.split == "train":
        ds = build.build_dataset(
            spec,
            args.envs,
            args.per_env,
            args.seed,
            map_grid=map_grid,
            workers=args.workers,
            exact_expert=args.exact_expert,
            progress=not args.no_progress,
            v2_marking=args.v2_marking,
        )
        format.write_dataset(out, ds)
        print(f"{out}: {ds.num_trajectories} trajectories on {ds.num_envs} environments")
    else:
        sc = build.build_scenarios(spec, args.envs, args.per_env, args.seed, map_grid=map_grid,
                                   v2_marking=args.v2_marking)
        format.write_scenarios(out, sc)
        print(f"{out}: {sc.num_scenarios} scenarios on {len(sc.maps)} environments")
    return 0
