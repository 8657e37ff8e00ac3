"""Speed of expert data generation, and the expert's SR / TL / CR (prints figures; no assertions).

    python benchmarks/bench_generate.py [--envs 2000] [--per-env 5] [--workers 1 2] [--domain grid10_s]
    python benchmarks/bench_generate.py --expert-figures [--episodes 500] [--seeds 11 12 13]

Timing: builds the Grid 10x10 S training set (2,000 environments x 5 successful trajectories, as in the paper)
in memory with each ``--workers`` value and prints the wall-clock. Goal: <= 20 s on one core; the authors'
generator needs 972 s. Run it with ``OMP_NUM_THREADS=1`` on an otherwise idle machine for stable figures.

``--expert-figures``: the expert (default LCI and ``--exact``) on fresh scenario sets (100 envs x 5 per seed)
for Grid 10x10 D, Grid 10x10 S and Maze 9x9 S, next to the paper's Expert row and SPEC Appendix A's range; and
on the QMDP-Net authors' 500 test scenarios when ``../shared`` is present.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transnet.data.build import build_dataset, build_scenarios  # noqa: E402
from transnet.domains.registry import get_domain  # noqa: E402
from transnet.domains.sim import BatchSim, rollout  # noqa: E402
from transnet.expert import ExpertConfig, QMDPExpert  # noqa: E402

AUTHORS_SECONDS = 972.0
PAPER = {"grid10_d": (95.0, 7.4, 0.0), "grid10_s": (98.0, 15.5, 6.8), "maze9_s": (88.4, 15.5, 10.5)}
CAL = {"grid10_d": "94.0-96.0 / 7.3-7.5 / 0.0", "grid10_s": "95.8-96.8 / 14.7-15.5 / 6.7-7.3",
       "maze9_s": "88.1-88.3 / 15.3-15.7 / 10.1-10.7"}
QN_TEST = Path(__file__).resolve().parents[1].parent / "shared" / "qmdpnet_reference" / "grid10_det_test.hdf5"


def figures(sc, exact: bool) -> tuple[float, float, float, float]:
    t = time.perf_counter()
    sim = BatchSim.create(sc.maps[sc.scen_env], sc.scen_start, sc.scen_goal, sc.scen_b0, sc.meta["p_move"],
                          sc.meta["p_obs"], sc.meta["limit"], sc.scen_seed)
    r = rollout(QMDPExpert(ExpertConfig(exact_expert=exact)), sim)
    sr = 100 * r.success.mean()
    tl = r.steps[r.success].mean() if r.success.any() else float("nan")
    cr = 100 * (r.collisions / r.steps).mean()
    return sr, tl, cr, time.perf_counter() - t


def expert_figures(args) -> None:
    print("domain     expert  seed  episodes   SR     TL     CR   (paper SR/TL/CR; SPEC App. A range)  seconds")
    for name in ("grid10_d", "grid10_s", "maze9_s"):
        spec = get_domain(name)
        for exact in (False, True):
            pooled = []
            for seed in args.seeds:
                sc = build_scenarios(spec, args.episodes // 5, 5, seed)
                sr, tl, cr, secs = figures(sc, exact)
                pooled.append((sr, tl, cr))
                print(f"{name:10s} {'exact' if exact else 'lci':6s} {seed:5d} {sc.num_scenarios:9d} {sr:6.1f} {tl:6.1f} "
                      f"{cr:6.1f}   ({'/'.join(map(str, PAPER[name]))}; {CAL[name]})  {secs:.2f}")
            m = np.mean(pooled, axis=0)
            print(f"{name:10s} {'exact' if exact else 'lci':6s}  mean of {len(pooled)} sets: "
                  f"SR {m[0]:.1f} TL {m[1]:.1f} CR {m[2]:.1f}")
    if QN_TEST.is_file():
        from transnet.data.qmdpnet_hdf5 import read_qmdpnet_scenarios

        sc = read_qmdpnet_scenarios(QN_TEST)
        for exact in (True, False):
            sr, tl, cr, secs = figures(sc, exact)
            print(f"authors' test set (500, deterministic), {'exact' if exact else 'lci'} expert: SR {sr:.1f} "
                  f"TL {tl:.2f} CR {cr:.1f}   (their code: 99.6 / 7.4 / 0)  {secs:.2f} s")
    else:
        print(f"authors' test set not found at {QN_TEST}: skipped")


def timing(args) -> None:
    spec = get_domain(args.domain)
    print(f"{args.domain}: {args.envs} environments x {args.per_env} successful trajectories")
    for workers in args.workers:
        t = time.perf_counter()
        ds = build_dataset(spec, args.envs, args.per_env, args.seed, workers=workers, progress=False,
                           exact_expert=args.exact)
        secs = time.perf_counter() - t
        print(f"  workers {workers}: {secs:6.1f} s  ({ds.num_trajectories} trajectories, {len(ds.step_action)} steps, "
              f"{ds.meta['map_redraws']} maps redrawn; authors: {AUTHORS_SECONDS:.0f} s, "
              f"x{AUTHORS_SECONDS / secs:.0f})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", default="grid10_s")
    p.add_argument("--envs", type=int, default=2000)
    p.add_argument("--per-env", type=int, default=5)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--exact", action="store_true", help="time the exact (QN) expert instead")
    p.add_argument("--expert-figures", action="store_true")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    args = p.parse_args()
    expert_figures(args) if args.expert_figures else timing(args)


if __name__ == "__main__":
    main()
