"""``python -m transnet train``: imitation training with QN's schedule, resumable (docs/training.md).

Rerunning the same command on the same ``--out-dir`` continues after the last completed epoch;
``--config DIR/config.json`` reruns a finished run's exact configuration into a new directory.
``--deadline`` / ``--stop-after-epochs`` stop it cleanly between epochs (exit status 75; rerun to continue).
"""

from __future__ import annotations

import argparse
import sys

from transnet import deadline as dl
from transnet.errors import TransnetError
from transnet.training.config import RuntimeConfig, TrainConfig, read_run_record

# flag -> TrainConfig field (every flag defaults to None: "not given", so --config values survive)
_FIELDS = {
    "data": "data", "model": "model", "seed": "seed", "max_epochs": "max_epochs",
    "snapshot_every": "snapshot_every", "exact_belief": "exact_belief", "hidden": "hidden",
    "k": "k_iterations", "max_feature": "max_feature", "image_encoding": "image_encoding",
    "batch_size": "batch_size", "bptt_steps": "bptt_steps", "curriculum": "curriculum",
    "train_fraction": "train_fraction",
    "lr": "lr", "patience_first": "patience_first", "patience_rest": "patience_rest",
    "max_decays": "max_decays", "learned_classes": "learned_classes", "classifier_kernel": "classifier_kernel",
    "classifier_hidden": "classifier_hidden", "class_assignment": "class_assignment",
    "infomax_weight": "infomax_weight",
}


def _curriculum(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one trajectory-length limit")
    return values


def register(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("run")
    g.add_argument("--data", help="training dataset .npz (python -m transnet generate --split train)")
    g.add_argument("--model", choices=["qmdpnet", "transnet", "transnet_learned"])
    g.add_argument("--out-dir", required=True, help="run directory (created; rerun to resume)")
    g.add_argument("--seed", type=int)
    g.add_argument("--config", metavar="CONFIG_JSON",
                   help="take every training setting from a run's config.json (flags given override it)")
    g.add_argument("--max-epochs", type=int, help="epoch cap (default 2000)")
    g.add_argument("--snapshot-every", type=int, help="save current weights every N epochs (default 50)")
    m = parser.add_argument_group("network")
    m.add_argument("--exact-belief", action=argparse.BooleanOptionalAction, default=None,
                   help="TransNet belief prediction with the class at the source cell (SPEC Q1)")
    m.add_argument("--hidden", type=int, help="f_R / f_Z width (default 150)")
    m.add_argument("--k", type=int, help="value-iteration steps (default 3*max(H,W))")
    m.add_argument("--max-feature", type=int, choices=[1, 2],
                   help="TransNet class features M (default: 2 for images with value 2, else 1)")
    m.add_argument("--image-encoding", choices=["raw", "onehot"],
                   help="image input of f_R / f_Z: one raw channel (default) or one-hot channels (SPEC Q13)")
    lc = parser.add_argument_group("learned state classifier (--model transnet_learned; docs/models.md)")
    lc.add_argument("--learned-classes", type=int, help="number of learned classes |C| (default 16)")
    lc.add_argument("--classifier-kernel", type=int, help="k_c, the classifier convolution's width (default 3)")
    lc.add_argument("--classifier-hidden", type=int, help="h_c, its hidden units (default 32)")
    lc.add_argument("--class-assignment", choices=["soft", "straight_through", "gumbel"],
                    help="how p(c|s) mixes the class kernels (default soft)")
    lc.add_argument("--infomax-weight", type=float,
                    help="weight of the information-maximisation term against class collapse (default 0.01; 0: off)")
    t = parser.add_argument_group("schedule (defaults: QMDP-Net's)")
    t.add_argument("--batch-size", type=int, help="BPTT streams (default 100)")
    t.add_argument("--bptt-steps", type=int, help="steps per block (default 4)")
    t.add_argument("--curriculum", type=_curriculum, metavar="L1,L2",
                   help="trajectory-length limit per stage (default 100; QN README: 4,100)")
    t.add_argument("--train-fraction", type=float, help="first fraction of environments that train (default 0.9)")
    t.add_argument("--lr", type=float, help="initial learning rate (default 1e-3)")
    t.add_argument("--patience-first", type=int, help="default 30")
    t.add_argument("--patience-rest", type=int, help="default 5")
    t.add_argument("--max-decays", type=int, help="stop after this many decays (default 15)")
    r = parser.add_argument_group("runtime (does not change the result on a given machine)")
    r.add_argument("--threads", type=int, help="torch.set_num_threads")
    r.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    c = parser.add_argument_group("chunks (stop between epochs, exit status 75, rerun to continue)")
    c.add_argument("--deadline", metavar="WHEN",
                   help=f"Unix time or duration from now (90m, 5h): no epoch ends after it (default ${dl.DEADLINE_ENV})")
    c.add_argument("--stop-after-epochs", type=int, metavar="N",
                   help=f"stop after N epochs of this call (default ${dl.STOP_AFTER_ENV})")


def resolve_config(args: argparse.Namespace) -> tuple[TrainConfig, dict | None]:
    """Flags over ``--config`` over defaults. Returns the config and the record it came from."""
    record = read_run_record(args.config) if args.config else None
    values = dict(record["train"]) if record else {}
    for flag, name in _FIELDS.items():
        value = getattr(args, flag, None)
        if value is not None:
            values[name] = value
    missing = [f"--{k.replace('_', '-')}" for k in ("data", "model", "seed") if k not in values]
    if missing:
        raise TransnetError(f"train: {', '.join(missing)} required (or --config CONFIG_JSON)")
    return TrainConfig.from_dict(values, source=args.config or "train"), record


def run(args: argparse.Namespace) -> int:
    from transnet.training.trainer import Trainer  # torch is imported only when training

    cfg, record = resolve_config(args)
    runtime = RuntimeConfig(threads=args.threads, device=args.device, progress=not args.no_progress)
    trainer = Trainer(cfg, args.out_dir, runtime)
    if record is not None and args.data is None and trainer.data_sha256 != record.get("data_sha256"):
        raise TransnetError(f"{cfg.data}: differs from the dataset recorded in {args.config} (sha256)")
    deadline = dl.parse_deadline(args.deadline, what="--deadline") if args.deadline else dl.env_deadline()
    stop_after = args.stop_after_epochs if args.stop_after_epochs is not None else dl.env_stop_after_epochs()
    if stop_after is not None and stop_after < 1:
        raise TransnetError(f"--stop-after-epochs must be >= 1, got {stop_after}")
    from transnet.training.trainer import TrainingPaused

    try:
        trainer.run(deadline=deadline, stop_after_epochs=stop_after)
    except TrainingPaused as exc:
        print(f"paused: {exc}", file=sys.stderr)
        return dl.PAUSED
    return 0
