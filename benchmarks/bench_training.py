"""Speed of imitation training at the paper's scale (prints figures; no assertions).

    python benchmarks/bench_training.py [--model qmdpnet|transnet] [--threads 1] [--device cpu]
                                        [--envs 2000] [--per-env 5] [--mean-len 8] [--batches 20]

A synthetic 10x10 dataset (E environments x P trajectories, lengths 2 + Poisson(mean-len - 2), random
actions/observations: fine for timing only, the cost does not depend on the values) and the real network
(hidden 150, K 30). Figures:
* stream planning: the per-epoch index arrays (``TrainStreams.take`` + ``gather_blocks``) for one epoch;
* one training batch (100 streams x 4 steps: plan + filter + backward + clip + RMSProp), median of --batches;
* the validation pass over the 10% validation split;
* the resulting estimate of one epoch (batches_per_epoch x batch + validation + planning).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transnet.data.format import TrajectoryDataset, write_dataset  # noqa: E402
from transnet.training.config import RuntimeConfig, TrainConfig  # noqa: E402
from transnet.training.streams import gather_blocks  # noqa: E402
from transnet.training.trainer import Trainer  # noqa: E402


def synthetic_dataset(path: Path, envs: int, per_env: int, mean_len: float, H: int = 10, W: int = 10,
                      seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    maps = (rng.random((envs, H, W)) < 0.25).astype(np.uint8)
    maps[:, 0, :] = maps[:, -1, :] = maps[:, :, 0] = maps[:, :, -1] = 1
    n = envs * per_env
    lens = 2 + rng.poisson(max(mean_len - 2, 0), n)
    S = int(lens.sum())
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
    actions = rng.integers(0, 5, S)
    actions[offsets] = 4
    b0 = rng.random((n, H, W)).astype(np.float32)
    b0 /= b0.sum(axis=(1, 2), keepdims=True)
    write_dataset(path, TrajectoryDataset(
        meta={"domain": "grid10_d", "H": H, "W": W, "p_move": 1.0, "p_obs": 1.0, "limit": 80, "seed": seed},
        maps=maps, images=maps, traj_env=np.repeat(np.arange(envs), per_env), traj_start=rng.integers(0, H * W, n),
        traj_goal=rng.integers(0, H * W, n), traj_b0=b0, traj_offset=offsets, traj_len=lens,
        traj_success=np.ones(n, bool), traj_collisions=np.zeros(n), step_state=rng.integers(0, H * W, S),
        step_action=actions, step_obs=rng.integers(0, 16, S),
        step_image=np.repeat(np.arange(envs), per_env).repeat(lens),
    ))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="qmdpnet", choices=["qmdpnet", "transnet"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--envs", type=int, default=2000)
    ap.add_argument("--per-env", type=int, default=5)
    ap.add_argument("--mean-len", type=float, default=8.0, help="mean trajectory length L (Grid D ~7.7, S ~15)")
    ap.add_argument("--batches", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bench.npz"
        synthetic_dataset(data, args.envs, args.per_env, args.mean_len)
        cfg = TrainConfig(data=str(data), model=args.model, seed=0, max_epochs=1)
        tr = Trainer(cfg, Path(tmp) / "run", RuntimeConfig(threads=args.threads, device=args.device, progress=False))
        dev = tr.device
        tr.images = torch.from_numpy(tr.data.images.astype(np.float32)).to(dev)
        tr.goals = torch.from_numpy(tr.data.traj_goal).to(dev)
        tr.b0 = torch.from_numpy(tr.data.traj_b0).to(dev)
        model = tr.model_factory(dict(tr.model_config), 0).to(dev)
        opt, _, streams, belief = tr._stage_objects(model, 0)
        feed = tr.stages[0]
        nb = streams.batches_per_epoch

        t0 = time.perf_counter()
        batches = tr._to_device(gather_blocks(tr.data, streams.take(nb), cfg.bptt_steps, feed.lim_traj_len))
        t_plan = time.perf_counter() - t0

        times = []
        for i in range(min(args.batches, nb)):
            sync(dev)
            t0 = time.perf_counter()
            s, belief = tr._forward(model, batches, i, belief)
            loss = s / (cfg.batch_size * cfg.bptt_steps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.clipped_step(cfg.clip_norm)  # as the trainer
            belief = belief.detach()
            sync(dev)
            times.append(time.perf_counter() - t0)
        t_batch = statistics.median(times[1:] if len(times) > 1 else times)

        valid = tr._to_device(feed.valid)
        t0 = time.perf_counter()
        tr._validate(model, valid, len(feed.valid), feed.valid_entries)
        sync(dev)
        t_valid = time.perf_counter() - t0

    print(f"device {dev}, threads {args.threads}, model {args.model} (hidden 150, K 30), "
          f"{args.envs}x{args.per_env} trajectories, mean L {args.mean_len:g}")
    print(f"batches per epoch        {nb}")
    print(f"stream planning / epoch  {t_plan * 1e3:8.1f} ms")
    print(f"training batch (median)  {t_batch * 1e3:8.1f} ms")
    print(f"validation pass          {t_valid:8.2f} s   ({len(feed.valid)} batches)")
    print(f"estimated epoch          {nb * t_batch + t_valid + t_plan:8.2f} s")


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


if __name__ == "__main__":
    main()
