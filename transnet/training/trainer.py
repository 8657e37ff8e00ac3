"""Imitation training of QMDP-Net / TransNet with QN's schedule (SPEC §5), resumable bit for bit.

Output directory:
    config.json            resolved TrainConfig + ModelConfig + data sha256 (+ runtime, not compared)
    log.csv                epoch, seconds, train_loss, valid_loss, lr, decays, best_epoch, stage
    best.pt                best weights so far; at the end the converged policy
    snapshots/epoch_NNNN.pt current weights after every ``snapshot_every`` epochs
    resume/state.pt        everything needed to continue after the last completed epoch
    resume/snapshots/      the trainer's own copy of every snapshot (outputs are rebuilt from resume/)
    sessions.csv           one row per call that trained: commit, CPU, threads, epochs, wall seconds

Epochs are counted as *epochs completed* (the first epoch is 1) in the log and in checkpoints.
After every epoch the outputs are written first and ``resume/state.pt`` last, each atomically, so
a run killed at any moment restarts from the last completed epoch and redoes the same computation.
``run(deadline=..., stop_after_epochs=...)`` stops cleanly between epochs (``TrainingPaused``).
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from transnet.errors import TransnetError
from transnet.heap import keep_heap
from transnet.io import atomic_write_json, atomic_write_text
from transnet.seeding import derive_seed
from transnet.training import checkpoint as ckpt
from transnet.training.config import (RuntimeConfig, TrainConfig, file_sha256, first_difference, identity,
                                      read_run_record, run_record)
from transnet.training.data import TrajectoryData, load_dataset, split_by_env
from transnet.training.optim import TF1RMSProp
from transnet.training.schedule import PlateauSchedule
from transnet.training.sessions import SessionLog
from transnet.training.streams import (BlockBatches, TrainStreams, block_counts, effective_lengths,
                                       gather_blocks, validation_plan)

LOG_COLUMNS = ("epoch", "seconds", "train_loss", "valid_loss", "lr", "decays", "best_epoch", "stage")
STATE_FORMAT = 1
_INIT_KEY = 7002  # seeding key of the weight initialisation

ModelFactory = Callable[[dict, int], torch.nn.Module]  # (ModelConfig dict, init seed) -> network


def default_model_factory(model_config: dict, seed: int) -> torch.nn.Module:
    from transnet.models import build_model  # lazy: keeps `--help` light
    from transnet.models.config import ModelConfig

    return build_model(ModelConfig.from_dict(model_config), seed=seed)


def _image_variant(meta: dict) -> str | None:
    if meta.get("image_variant"):
        return str(meta["image_variant"])
    from transnet.domains.registry import DOMAINS

    spec = DOMAINS.get(str(meta.get("domain")))
    return spec.image_variant if spec else None


def resolve_model_config(cfg: TrainConfig, data: TrajectoryData) -> dict:
    """The ModelConfig for this dataset (as a dict); rejects model/dataset combinations that cannot work."""
    from transnet.models.config import ModelConfig

    vmax, domain, v2 = data.max_image_value, str(data.meta.get("domain")), _image_variant(data.meta) == "v2"
    if v2 and vmax < 2:
        raise TransnetError(f"{data.path}: domain {domain} has V2 images, but these are binary (no value 2)")
    max_feature = cfg.max_feature if cfg.max_feature is not None else (2 if v2 or vmax >= 2 else 1)
    if vmax > max_feature:
        raise TransnetError(f"{data.path}: images hold value {vmax} but the model was configured for max_feature "
                            f"{max_feature} (|C| = {(max_feature + 1) ** 4}); use max_feature {vmax}")
    if max_feature == 2 and vmax < 2 and (cfg.model == "transnet" or cfg.image_encoding == "onehot"):
        raise TransnetError(f"{data.path}: max_feature 2 (an 81-class TransNet / 3-channel images) needs V2 images "
                            f"with values 0/1/2, but this {domain} dataset has binary images")
    return ModelConfig(kind=cfg.model, hidden=cfg.hidden, max_feature=max_feature, exact_belief=cfg.exact_belief,
                       k_iterations=cfg.k_iterations, image_encoding=cfg.image_encoding,
                       **cfg.learned_options()).to_dict()


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TransnetError("--device cuda: no CUDA device is available")
    return torch.device(name)


@dataclass
class StageFeed:
    """What one curriculum stage trains on (training streams are created from these)."""

    lim_traj_len: int
    train_trajs: np.ndarray  # (Nt,) dataset indices with >= 1 training pair
    train_blocks: np.ndarray  # (Nt,)
    valid: BlockBatches  # the fixed validation pass
    valid_entries: int  # T x (stream-blocks holding a trajectory): the validation loss's denominator


class TrainingPaused(Exception):
    """``run`` stopped between epochs (deadline or epoch budget); ``resume/state.pt`` holds every completed epoch."""

    def __init__(self, out_dir: Path, epoch: int, max_epochs: int, why: str):
        super().__init__(f"{out_dir}: stopped after epoch {epoch} of at most {max_epochs} ({why}); "
                         "rerun the same command to continue")
        self.epoch = epoch


@dataclass
class TrainResult:
    out_dir: Path
    epochs: int  # total epochs run
    best_epoch: int
    best_valid_loss: float
    reason: str  # "schedule" (decays exhausted) | "max_epochs"
    resumed_from: int  # epochs already completed when this call started


class Trainer:
    """Validates everything at construction (nothing is written); ``run()`` trains or resumes."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, runtime: RuntimeConfig = RuntimeConfig(),
                 model_factory: ModelFactory | None = None):
        self.cfg, self.runtime, self.out = cfg, runtime, Path(out_dir)
        self.model_factory = model_factory or default_model_factory
        self.data = load_dataset(cfg.data)
        self.data_sha256 = file_sha256(cfg.data)
        self.model_config = resolve_model_config(cfg, self.data)
        self.device = resolve_device(runtime.device)
        train_idx, valid_idx = split_by_env(self.data, cfg.train_fraction)
        # QN trains on the expert's successful trajectories only (`valids`)
        train_idx = train_idx[self.data.traj_success[train_idx]]
        valid_idx = valid_idx[self.data.traj_success[valid_idx]]
        self.stages = [self._stage_feed(lim, train_idx, valid_idx) for lim in cfg.curriculum]
        self.record = run_record(cfg, self.model_config, self.data_sha256, runtime, str(self.device))
        # A directory whose calls all stopped before their first epoch (a chunk's job started at its deadline)
        # holds no run yet: its config.json and sessions.csv are replaced. One with a completed epoch is kept.
        self._untrained_other_config = False
        if (self.out / "config.json").is_file():
            old = read_run_record(self.out / "config.json")
            diff = first_difference(identity(old), identity(self.record))
            if diff and not self._untrained():
                raise TransnetError(f"{self.out}: holds a run with a different configuration ({diff}); "
                                    "use a fresh --out-dir")
            self._untrained_other_config = bool(diff)

    def _untrained(self) -> bool:
        """No epoch of the run in ``out`` has completed: no resume state and no published output."""
        return not any((self.out / rel).exists() for rel in ("resume/state.pt", "best.pt", "log.csv"))

    def _stage_feed(self, lim: int, train_idx: np.ndarray, valid_idx: np.ndarray) -> StageFeed:
        cfg, data = self.cfg, self.data
        feeds = []
        for name, idx in (("training", train_idx), ("validation", valid_idx)):
            eff = effective_lengths(data, idx, lim)
            keep = eff > 0
            if not keep.any():
                raise TransnetError(f"{data.path}: no successful {name} trajectory with a training pair")
            feeds.append((idx[keep], block_counts(eff[keep], cfg.bptt_steps)))
        (tt, tb), (vt, vb) = feeds
        if int(tb.sum()) < cfg.batch_size:
            raise TransnetError(f"{data.path}: the training split has {int(tb.sum())} blocks of {cfg.bptt_steps} "
                                f"steps, fewer than one batch of {cfg.batch_size} streams")
        plan = validation_plan(vt, vb, cfg.batch_size)
        valid = gather_blocks(data, plan, cfg.bptt_steps, lim)
        return StageFeed(lim_traj_len=lim, train_trajs=tt, train_blocks=tb, valid=valid,
                         valid_entries=int(plan.active.sum()) * cfg.bptt_steps)

    # --- tensors ----------------------------------------------------------------------------------

    def _to_device(self, b: BlockBatches) -> dict[str, torch.Tensor]:
        dev = self.device
        return {"traj": torch.from_numpy(b.traj).to(dev), "image": torch.from_numpy(b.image).to(dev),
                "isstart": torch.from_numpy(b.isstart).to(dev), "actions": torch.from_numpy(b.actions).to(dev),
                "obs": torch.from_numpy(b.obs).to(dev), "labels": torch.from_numpy(b.labels).to(dev),
                "weights": torch.from_numpy(b.weights).to(dev)}

    def _block_args(self, batches: dict, i: int, belief: torch.Tensor) -> tuple:
        """The network inputs of block i: (image, goal, b0, isstart, actions, obs, belief)."""
        traj = batches["traj"][i]
        B = traj.shape[0]
        H, W = self.data.shape
        image = self.images[batches["image"][i]]
        # the goal map: F.one_hot's value checks (a min/max and two host syncs) cost more than this scatter
        goal = image.new_zeros(B, H * W).scatter_(1, self.goals[traj].view(B, 1), 1.0).view(B, H, W)
        return image, goal, self.b0[traj], batches["isstart"][i], batches["actions"][i], batches["obs"][i], belief

    def _forward(self, model, batches: dict, i: int, belief: torch.Tensor, direct: bool = False):
        """One block of B streams: (summed weighted CE, new belief (B,H,W)). ``direct``: by ``direct_step.block_loss``
        (no gradients; the same bits as ``forward_loss``)."""
        args = self._block_args(batches, i, belief)
        if direct:
            from transnet.models import direct_step  # lazy, as build_model above

            return direct_step.block_loss(model, *args, batches["labels"][i], batches["weights"][i])
        if hasattr(model, "forward_loss"):  # PlannerFilterNet: the policy head and the loss fused on CPU
            return model.forward_loss(*args, batches["labels"][i], batches["weights"][i])
        from transnet.models.network import weighted_cross_entropy  # lazy, as build_model above

        logits, belief = model(*args)
        return weighted_cross_entropy(logits, batches["labels"][i], batches["weights"][i]), belief

    def _validate(self, model, feed: dict, n: int, entries: int) -> float:
        """Mean weighted CE over the validation pass. Like the training loss, padding inside a
        trajectory's last block counts in the denominator; idle streams at the end of the pass
        (no trajectory left) do not, so the two losses are on the same scale."""
        from transnet.models import direct_step  # lazy, as build_model above

        model.eval()
        B = feed["actions"].shape[1]
        belief = torch.zeros(B, *self.data.shape, device=self.device)  # its own buffer, fresh each time
        total = torch.zeros((), dtype=torch.float64, device=self.device)
        direct = direct_step.supported(model, self.images)
        with torch.no_grad():
            for i in range(n):
                s, belief = self._forward(model, feed, i, belief, direct)
                total += s
        return float(total) / entries

    # --- files ------------------------------------------------------------------------------------

    def _write_log(self, rows: list[dict]) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(LOG_COLUMNS)
        for r in rows:
            w.writerow([r["epoch"], f"{r['seconds']:.3f}", repr(r["train_loss"]), repr(r["valid_loss"]),
                        repr(r["lr"]), r["decays"], r["best_epoch"], r["stage"]])
        atomic_write_text(self.out / "log.csv", buf.getvalue())

    def _republish(self, state: dict) -> None:
        """Rewrite the published outputs from the resume state, in case something deleted them.

        (Snakemake deletes a failed job's declared outputs: ``best.pt``, ``log.csv``, ``snapshots/``;
        ``resume/`` keeps its own copy of every snapshot.) The files come out identical to before.
        """
        self._write_log(state["rows"])
        ckpt.save_checkpoint(self.out / "best.pt", self.model_config, state["best_state"], state["best_epoch"],
                             state["best_seconds"], "best")
        for kept in sorted((self.out / "resume" / "snapshots").glob("epoch_*.pt")):
            if int(kept.stem.split("_")[1]) <= state["epoch"] and not (self.out / "snapshots" / kept.name).is_file():
                ckpt.copy_file(kept, self.out / "snapshots" / kept.name)

    def _remove_stale_temporaries(self) -> None:
        """A kill -9 inside ``atomic_path`` leaves its hidden ``.NAME.*.tmp``; nothing else is partial."""
        for d in (self.out, self.out / "snapshots", self.out / "resume", self.out / "resume" / "snapshots"):
            if d.is_dir():
                for p in d.glob(".*.tmp"):
                    p.unlink(missing_ok=True)

    # --- the run ----------------------------------------------------------------------------------

    def run(self, deadline: float | None = None, stop_after_epochs: int | None = None) -> TrainResult:
        """Train (or resume) to the end. With ``deadline`` (Unix time) the run stops before an epoch that
        would end after it (estimated from the last epoch); with ``stop_after_epochs`` after that many epochs
        of this call. A stop raises ``TrainingPaused`` once everything is saved; a finished run always
        returns."""
        wall0 = time.time()
        cfg = self.cfg
        if self.runtime.threads:
            torch.set_num_threads(self.runtime.threads)
        keep_heap()  # each step's large arrays reuse the heap instead of faulting in fresh pages (transnet.heap)
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = False
            torch.backends.cudnn.deterministic = True
        state_path = self.out / "resume" / "state.pt"
        state = ckpt.load_torch(state_path) if state_path.is_file() else None
        if state is not None and (state.get("format") != STATE_FORMAT
                                  or state.get("identity") != identity(self.record)):
            raise TransnetError(f"{state_path}: resume state of a different run or format; use a fresh --out-dir")
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise TransnetError(f"{self.out}: cannot create the run directory ({exc.strerror or exc})") from None
        self._remove_stale_temporaries()
        (self.out / "snapshots").mkdir(exist_ok=True)  # exists even before the first snapshot (Snakemake output)
        if state is None:
            if self._untrained_other_config:  # its 0-epoch calls were of another configuration
                (self.out / "sessions.csv").unlink(missing_ok=True)
            atomic_write_json(self.out / "config.json", self.record)
        else:
            self._republish(state)
        if state is not None and state["finished"]:
            s = state["result"]
            _say(f"{self.out}: training already complete ({s['epochs']} epochs, best epoch {s['best_epoch']})")
            return TrainResult(self.out, s["epochs"], s["best_epoch"], s["best_valid_loss"], s["reason"], s["epochs"])

        self._load_tensors()

        init_seed = derive_seed(cfg.seed, _INIT_KEY)
        torch.manual_seed(init_seed)  # also seeds any draw a model makes from the global generators
        np.random.seed(init_seed % 2**32)
        model = self.model_factory(dict(self.model_config), init_seed).to(self.device)
        if state is None:
            stage, epoch, seconds, rows = 0, 0, 0.0, []
            best_state, best_seconds = ckpt.cpu_state_dict(model), 0.0
        else:
            stage, epoch, seconds, rows = state["stage"], state["epoch"], state["seconds"], list(state["rows"])
            best_state, best_seconds = state["best_state"], state["best_seconds"]
            model.load_state_dict(state["model"])
            _say(f"{self.out}: resuming after epoch {epoch}")
        resumed_from = epoch
        sessions = SessionLog(self.out / "sessions.csv", torch.get_num_threads(), str(self.device),
                              torch.__version__, epoch)
        epoch_wall = seconds / epoch if epoch else 0.0  # estimated wall time of the next epoch
        opt, schedule, streams, belief = self._stage_objects(model, stage)
        if state is not None:
            opt.load_state_dict(state["optimizer"])
            schedule = PlateauSchedule.from_state_dict(state["schedule"])
            streams.load_state_dict(state["streams"])
            belief = state["belief"].to(self.device)
            ckpt.set_rng_state(state["rng"])
        feed = self.stages[stage]
        valid = self._to_device(feed.valid)
        n_valid = len(feed.valid)

        bar = tqdm(total=cfg.max_epochs, initial=epoch, desc=f"train {cfg.model}", unit="epoch", file=sys.stderr,
                   disable=not self.runtime.progress, dynamic_ncols=True)
        reason, result = "max_epochs", None
        B, T = cfg.batch_size, cfg.bptt_steps
        try:
            while epoch < cfg.max_epochs:
                why = None
                if stop_after_epochs is not None and epoch - resumed_from >= stop_after_epochs:
                    why = f"--stop-after-epochs {stop_after_epochs}"
                elif deadline is not None and time.time() + epoch_wall > deadline:
                    why = "deadline " + time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(deadline))
                if why:
                    sessions.update(epoch, time.time() - wall0, "paused")
                    raise TrainingPaused(self.out, epoch, cfg.max_epochs, why)
                w0 = time.time()
                t0 = time.perf_counter()
                n = streams.batches_per_epoch
                batches = self._to_device(gather_blocks(self.data, streams.take(n), cfg.bptt_steps, feed.lim_traj_len))
                lr_used, decays_used = schedule.lr, schedule.n_decays
                model.train()
                total = torch.zeros((), dtype=torch.float64, device=self.device)
                # CPU: the loss and the gradients by direct calls, no autograd graph (direct_step; the same bits)
                from transnet.models import direct_step  # lazy, as build_model above

                direct = direct_step.supported(model, self.images)
                for i in range(n):
                    if direct:
                        loss, belief = direct_step.loss_and_grad(model, *self._block_args(batches, i, belief),
                                                                 batches["labels"][i], batches["weights"][i], B * T)
                    else:
                        s, belief = self._forward(model, batches, i, belief)
                        loss = s / (B * T)  # padded entries count in the denominator [QN]
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                    opt.clipped_step(cfg.clip_norm)  # clip_grad_global_norm_ + step, same bits, fewer ops
                    belief = belief.detach()  # carried across blocks without gradient
                    total += loss.detach()
                train_loss = float(total) / n
                valid_loss = self._validate(model, valid, n_valid, feed.valid_entries)
                if not math.isfinite(train_loss) or not math.isfinite(valid_loss):
                    raise TransnetError(f"epoch {epoch + 1}: loss is not finite (train {train_loss}, "
                                        f"valid {valid_loss}); training diverged")
                seconds += time.perf_counter() - t0
                epoch += 1

                patience = schedule.patience
                decision = schedule.update(valid_loss)
                best_epoch = epoch - schedule.epochs_seen + schedule.best_epoch  # schedule counts within the stage
                if decision.improved:
                    best_state, best_seconds = ckpt.cpu_state_dict(model), seconds
                    ckpt.save_checkpoint(self.out / "best.pt", self.model_config, best_state, epoch, seconds, "best")
                if epoch % cfg.snapshot_every == 0:
                    kept = self.out / "resume" / "snapshots" / ckpt.snapshot_name(epoch)
                    ckpt.save_checkpoint(kept, self.model_config, ckpt.cpu_state_dict(model), epoch, seconds,
                                         "snapshot")
                    ckpt.copy_file(kept, self.out / "snapshots" / kept.name)
                rows.append({"epoch": epoch, "seconds": seconds, "train_loss": train_loss, "valid_loss": valid_loss,
                             "lr": lr_used, "decays": decays_used, "best_epoch": best_epoch,
                             "stage": stage})
                self._write_log(rows)
                bar.update(1)
                bar.set_postfix(train=f"{train_loss:.4f}", valid=f"{valid_loss:.4f}", lr=f"{lr_used:.2e}",
                                best=best_epoch, refresh=False)

                if decision.decay:
                    model.load_state_dict(best_state)  # restore best, keep the optimiser state [QN]
                    opt.set_lr(decision.lr)
                    _say(f"epoch {epoch}: no improvement for more than {patience} epochs; restored epoch "
                         f"{rows[-1]['best_epoch']}, decay {schedule.n_decays}: lr {decision.lr:.3e}", bar)
                finished = False
                if decision.stop:
                    model.load_state_dict(best_state)
                    if stage + 1 < len(self.stages):
                        _say(f"epoch {epoch}: stage {stage} (lim_traj_len {feed.lim_traj_len}) done; next stage "
                             f"starts from epoch {best_epoch}'s weights", bar)
                        stage += 1
                        opt, schedule, streams, belief = self._stage_objects(model, stage)
                        feed = self.stages[stage]
                        valid, n_valid = self._to_device(feed.valid), len(feed.valid)
                    else:
                        reason, finished = "schedule", True
                if epoch >= cfg.max_epochs:
                    model.load_state_dict(best_state)
                    finished = True
                if finished:
                    ckpt.save_checkpoint(self.out / "best.pt", self.model_config, best_state, best_epoch,
                                         best_seconds, "best")
                    result = {"epochs": epoch, "best_epoch": best_epoch, "reason": reason,
                              "best_valid_loss": rows[best_epoch - 1]["valid_loss"]}
                ckpt.save_torch(state_path, {
                    "format": STATE_FORMAT, "identity": identity(self.record), "finished": finished,
                    "result": result, "stage": stage, "epoch": epoch, "seconds": seconds, "rows": rows,
                    "model": ckpt.cpu_state_dict(model), "best_state": best_state, "best_seconds": best_seconds,
                    "best_epoch": best_epoch,
                    "optimizer": _cpu(opt.state_dict()), "schedule": schedule.state_dict(),
                    "streams": streams.state_dict(), "belief": belief.detach().cpu(), "rng": ckpt.rng_state(),
                })
                epoch_wall = time.time() - w0
                sessions.update(epoch, time.time() - wall0, "finished" if finished else "running")
                if finished:
                    break
        finally:
            bar.close()
        if result is None:  # cannot happen: the last epoch always finishes the run
            raise RuntimeError(f"{state_path}: run ended without a result")
        _say(f"{self.out}: {epoch} epochs ({reason}); best epoch {result['best_epoch']}, "
             f"valid loss {result['best_valid_loss']:.5f}; {seconds:.1f} s")
        return TrainResult(self.out, epoch, result["best_epoch"], result["best_valid_loss"], reason, resumed_from)

    def _load_tensors(self) -> None:
        self.images = torch.from_numpy(self.data.images.astype(np.float32)).to(self.device)
        self.goals = torch.from_numpy(self.data.traj_goal).to(self.device)
        self.b0 = torch.from_numpy(self.data.traj_b0).to(self.device)

    def validation_loss(self, model: torch.nn.Module, stage: int = -1) -> float:
        """The validation loss of ``model`` exactly as the log's ``valid_loss`` of that curriculum stage
        (default: the last), without training or writing anything. Used to score other weights on this
        run's validation split, e.g. the QMDP-Net authors' (benchmarks/recipe_probe.py)."""
        if not hasattr(self, "images"):
            self._load_tensors()
        feed = self.stages[stage]
        return self._validate(model.to(self.device), self._to_device(feed.valid), len(feed.valid), feed.valid_entries)

    def _stage_objects(self, model, stage: int):
        cfg = self.cfg
        opt = TF1RMSProp(model.parameters(), lr=cfg.lr, decay=cfg.rms_decay, momentum=cfg.rms_momentum,
                         epsilon=cfg.rms_epsilon)
        schedule = PlateauSchedule(lr0=cfg.lr, decay=cfg.lr_decay, patience_first=cfg.patience_first,
                                   patience_rest=cfg.patience_rest, max_decays=cfg.max_decays)
        feed = self.stages[stage]
        streams = TrainStreams(feed.train_trajs, feed.train_blocks, cfg.batch_size, cfg.seed, stage)
        belief = torch.zeros(cfg.batch_size, *self.data.shape, device=self.device)
        return opt, schedule, streams, belief


def _cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_cpu(v) for v in obj]
    return obj


def _say(msg: str, bar: tqdm | None = None) -> None:
    (bar.write if bar is not None else tqdm.write)(msg, file=sys.stderr)


def train(cfg: TrainConfig, out_dir: str | Path, runtime: RuntimeConfig = RuntimeConfig(),
          model_factory: ModelFactory | None = None) -> TrainResult:
    return Trainer(cfg, out_dir, runtime, model_factory).run()
