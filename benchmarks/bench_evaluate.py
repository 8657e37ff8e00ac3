"""Speed of batched closed-loop evaluation (prints figures; no assertions).

    python benchmarks/bench_evaluate.py [--threads 1] [--device cpu] [--n 500] [--hospital-n 25]
                                        [--map GRID.npz] [--one-at-a-time 20] [--skip-hospital]

Cases:
* the QMDP-Net authors' weights on their 500 test scenarios (when ../shared is there): trained, so episodes end
  after ~7 steps and the batch shrinks (finished episodes are dropped);
* 500 Grid 10x10 S scenarios (p_move 0.8, p_obs 0.9, limit 80, K 30) for QMDP-Net and TransNet, random-init
  networks. A random network rarely reaches the goal, so most episodes run all 80 steps: the slow case.
* the same networks one scenario at a time (the first ``--one-at-a-time`` scenarios), to show what batching buys.
* 25 Hospital-sized scenarios (104 x 193, limit 300, K = 579): the ingested grid with ``--map``, else a
  synthetic map of that size (the network's cost depends on H x W, not on the layout).

Reference: the QMDP-Net authors' TF code needs 0.06-0.18 s per 10x10 scenario, one at a time (goal: >= 50x faster).
Maps here are synthetic (border + i.i.d. obstacles, start/goal/b0 uniform over free cells): fine for timing only.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transnet.data.format import ScenarioSet  # noqa: E402
from transnet.evaluation.agents import NetworkAgent, resolve_device  # noqa: E402
from transnet.evaluation.evaluate import evaluate  # noqa: E402
from transnet.models import build_model  # noqa: E402
from transnet.models.config import ModelConfig  # noqa: E402

AUTHORS_S_PER_SCENARIO = (0.06, 0.18)


def synthetic_set(n: int, H: int, W: int, limit: int, K: int, seed: int, grid: np.ndarray | None = None,
                  p_obstacle: float = 0.25) -> ScenarioSet:
    rng = np.random.default_rng(seed)
    if grid is None:
        grids = (rng.random((n, H, W)) < p_obstacle).astype(np.uint8)
        grids[:, [0, -1], :] = 1
        grids[:, :, [0, -1]] = 1
    else:
        grids = np.repeat(np.asarray(grid, np.uint8)[None], n, axis=0)
    starts, goals = np.zeros(n, np.int32), np.zeros(n, np.int32)
    b0 = np.zeros((n, H * W), np.float32)
    for i in range(n):
        free = np.flatnonzero(grids[i].reshape(-1) == 0)
        starts[i], goals[i] = rng.choice(free, 2, replace=False)
        m = rng.integers(1, max(2, len(free) // 2))
        cells = np.union1d(rng.choice(free, m, replace=False), [starts[i]])
        b0[i, cells] = 1.0 / len(cells)
    return ScenarioSet(
        meta=dict(domain="grid10_s", H=H, W=W, p_move=0.8, p_obs=0.9, limit=limit, K=K),
        maps=grids, scen_env=np.arange(n, dtype=np.int32), scen_start=starts, scen_goal=goals,
        scen_b0=b0.reshape(n, H, W), scen_seed=rng.integers(0, 2**62, n).astype(np.uint64),
    )


def subset(sc: ScenarioSet, rows) -> ScenarioSet:
    return ScenarioSet(meta=sc.meta, maps=sc.maps, scen_env=sc.scen_env[rows], scen_start=sc.scen_start[rows],
                       scen_goal=sc.scen_goal[rows], scen_b0=sc.scen_b0[rows], scen_seed=sc.scen_seed[rows])


def timed(fn):
    """-> (result, wall seconds, CPU seconds of this process). With one thread on a shared machine the CPU
    time is the steadier figure: it does not count the time other processes hold the cores."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "qmdpnet_reference"


def net_for(kind: str, device) -> torch.nn.Module:
    if kind == "authors":
        from transnet.models.authors import load_authors_npz

        return load_authors_npz(SHARED / "grid10_det_weights.npz")
    return build_model(ModelConfig(kind=kind), seed=0)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


class TimedAgent(NetworkAgent):
    """Records the time of ``reset`` (= planning: K steps of value iteration for the whole batch)."""

    def reset(self, sim) -> None:
        t0 = time.perf_counter()
        super().reset(sim)
        sync(self.device)
        self.plan_seconds = time.perf_counter() - t0


def bench(kind: str, sc: ScenarioSet, device, label: str, one_at_a_time: int = 0, compare: bool = True) -> None:
    agent = TimedAgent(net_for(kind, device), k=int(sc.meta["K"]), device=device)
    evaluate(agent, subset(sc, slice(0, 2)))  # warm-up (allocator, kernels)
    sync(device)
    res, secs, cpu = timed(lambda: evaluate(agent, sc))
    sync(device)
    n = sc.num_scenarios
    per = secs / n
    steps = int(res.steps.max())
    lo, hi = AUTHORS_S_PER_SCENARIO
    versus = (f"  vs authors: wall {lo / per:.0f}x-{hi / per:.0f}x, CPU {lo * n / cpu:.0f}x-{hi * n / cpu:.0f}x faster"
              if compare else "")
    print(f"{label:<28s} {kind:<9s} batched     n={n:4d}  {secs:8.3f} s  {per * 1e3:9.3f} ms/scenario  "
          f"(plan {agent.plan_seconds:6.3f} s, {(secs - agent.plan_seconds) / steps * 1e3:7.2f} ms/step of the batch)"
          f"  CPU {cpu / n * 1e3:9.3f} ms/scenario  mean steps {res.steps.mean():5.1f}  "
          f"SR {100 * res.success.mean():5.1f} %{versus}")
    if one_at_a_time:
        m = min(one_at_a_time, n)
        _, secs1, cpu1 = timed(lambda: [evaluate(agent, subset(sc, slice(i, i + 1))) for i in range(m)])
        print(f"{label:<28s} {kind:<9s} one-by-one  n={m:4d}  {secs1:8.3f} s  {secs1 / m * 1e3:9.3f} ms/scenario  "
              f"CPU {cpu1 / m * 1e3:9.3f} ms/scenario  (batching: {cpu1 / m / (cpu / n):.0f}x in CPU time)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--n", type=int, default=500)
    p.add_argument("--hospital-n", type=int, default=25)
    p.add_argument("--map", help="ingested Hospital grid .npz (python -m transnet ingest-map); default: synthetic")
    p.add_argument("--one-at-a-time", type=int, default=20)
    p.add_argument("--skip-hospital", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    print(f"device {device}, torch threads {torch.get_num_threads()}, torch {torch.__version__}")
    if (SHARED / "grid10_det_test.hdf5").is_file():
        # the like-for-like case: their trained weights on their 500 test scenarios (episodes end early)
        from transnet.data.qmdpnet_hdf5 import read_qmdpnet_scenarios

        qn = read_qmdpnet_scenarios(SHARED / "grid10_det_test.hdf5", SHARED / "params.json")
        bench("authors", qn, device, "QN test set 10x10 D", args.one_at_a_time)
    else:
        print(f"(no {SHARED}: skipping the authors' weights on their test set)")
    grid10 = synthetic_set(args.n, 10, 10, limit=80, K=30, seed=0)
    for kind in ("qmdpnet", "transnet"):
        bench(kind, grid10, device, "Grid 10x10 S", args.one_at_a_time)
    if not args.skip_hospital:
        grid = None
        label = "Hospital 104x193 (synthetic)"
        if args.map:
            from transnet.domains.image import load_grid

            grid = load_grid(args.map)
            label = f"Hospital {grid.shape[0]}x{grid.shape[1]}"
        H, W = (104, 193) if grid is None else grid.shape
        hosp = synthetic_set(args.hospital_n, H, W, limit=300, K=3 * max(H, W), seed=1, grid=grid)
        for kind in ("qmdpnet", "transnet"):
            bench(kind, hosp, device, label, compare=False)


if __name__ == "__main__":
    main()
