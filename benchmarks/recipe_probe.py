"""Is a training plateau the objective or the optimiser? Score weights on a run's validation split.

    python benchmarks/recipe_probe.py --data results/paper/data/grid10_d/train_n10000_s0.npz \
        [--authors ../shared/qmdpnet_reference/grid10_det_weights.npz] [--checkpoint RUN/best.pt ...] \
        [--finetune-epochs 8 --out-dir /tmp/probe]

Prints each model's validation cross-entropy exactly as the trainer logs it (`valid_loss`), at the full
trajectory length (lim 100) and on the curriculum's 4-step prefixes (lim 4). With `--finetune-epochs N` it
also trains the authors' QMDP-Net weights for N epochs on the data with the default recipe and prints the log,
which shows whether our trainer keeps a good solution where it is (docs/training.md, "Training recipe").
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transnet.models import ModelConfig, build_model  # noqa: E402
from transnet.models.authors import load_authors_npz  # noqa: E402
from transnet.training.config import RuntimeConfig, TrainConfig  # noqa: E402
from transnet.training.trainer import Trainer  # noqa: E402


def load(spec: str) -> torch.nn.Module:
    if spec.endswith(".npz"):
        return load_authors_npz(spec)
    ckpt = torch.load(spec, weights_only=True)
    model = build_model(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="training dataset .npz (its last 10%% of environments validate)")
    ap.add_argument("--authors", help="the QMDP-Net authors' weights .npz")
    ap.add_argument("--checkpoint", action="append", default=[], help="a training checkpoint .pt (repeatable)")
    ap.add_argument("--finetune-epochs", type=int, default=0, help="train the authors' weights this many epochs")
    ap.add_argument("--out-dir", default="/tmp/recipe_probe", help="run directory of the fine-tuning (replaced)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    probe = Trainer(TrainConfig(data=args.data, model="qmdpnet", seed=0, curriculum=(4, 100)), args.out_dir + "_unused")
    specs = ([args.authors] if args.authors else []) + args.checkpoint
    for spec in specs:
        model = load(spec)
        print(f"{spec}: valid CE lim 100 {probe.validation_loss(model, 1):.4f}, lim 4 {probe.validation_loss(model, 0):.4f}")
    if args.finetune_epochs:
        if not args.authors:
            raise SystemExit("error: --finetune-epochs needs --authors")
        shutil.rmtree(args.out_dir, ignore_errors=True)
        cfg = TrainConfig(data=args.data, model="qmdpnet", seed=0, max_epochs=args.finetune_epochs)
        Trainer(cfg, args.out_dir, RuntimeConfig(threads=1, progress=False),
                model_factory=lambda model_config, seed: load_authors_npz(args.authors)).run()
        print(Path(args.out_dir, "log.csv").read_text(), end="")


if __name__ == "__main__":
    main()
