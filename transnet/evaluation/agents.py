"""Agents for closed-loop evaluation: a trained network (ours or the QMDP-Net authors') behind the Agent protocol.

``NetworkAgent`` drives a ``PlannerFilterNet`` over a whole ``BatchSim`` at once (SPEC §6):

* ``reset``: one ``plan`` (K steps of value iteration) for every episode of the batch, belief <- b0.
* ``act``: one ``belief_step`` with (a_{t-1}, bits(o_{t-1})) and one ``policy`` for the live episodes, then the
  argmax of the logits, first index on ties (numpy's argmax guarantees it).
* ``images_changed``: replan only the changed episodes (``PlanContext.index`` / ``update``) and keep their beliefs.

Tensors stay on the device; only actions (N,) and observation bits (N, 4) cross per step. Finished episodes are
dropped from the device tensors once they are at least half of them, so the cost of a step follows the number of
episodes still running (long tails are common: a few episodes run to the limit). Every row is computed
independently of the others, so batching does not change any episode (tested).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from transnet.domains.pomdp import STAY
from transnet.errors import TransnetError


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` without a GPU is a user error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise TransnetError(f"--device {name}: CUDA is not available on this machine")
    if name != "cpu" and not name.startswith("cuda"):
        raise TransnetError(f"--device {name!r}: expected auto, cpu or cuda")
    return torch.device(name)


def goal_images(goals: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """One-hot goal images (N, H, W) float32 from linear goal cells (N,)."""
    H, W = shape
    out = np.zeros((len(goals), H * W), dtype=np.float32)
    out[np.arange(len(goals)), np.asarray(goals, dtype=np.int64)] = 1.0
    return out.reshape(-1, H, W)


class NetworkAgent:
    """A ``PlannerFilterNet`` in the loop; see the module docstring.

    net: the network (moved to ``device``, put in eval mode); k: value-iteration steps (None: the network's
    default, 3 max(H, W)); dtype: computation dtype (default: the network's own).
    """

    def __init__(self, net, k: int | None = None, device: str | torch.device = "cpu", dtype: torch.dtype | None = None):
        self.device = torch.device(device)
        self.net = net.to(self.device)
        if dtype is not None:
            self.net = self.net.to(dtype)
        self.net.eval()
        self.dtype = next(self.net.parameters()).dtype
        self.k = k
        self.ctx = None
        self.belief = None  # (live, H, W) on the device
        self.rows = np.zeros(0, np.int64)  # original episode index of each live row
        self.pos = np.zeros(0, np.int64)  # live row of each original episode, -1 once dropped

    def _tensor(self, x: np.ndarray, dtype=None) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype or self.dtype, device=self.device)

    def _plan(self, sim, episodes: np.ndarray):
        image = self._tensor(sim.images[episodes])
        goal = self._tensor(goal_images(sim.goals[episodes], sim.shape))
        return self.net.plan(image, goal, k=self.k)

    @torch.inference_mode()
    def reset(self, sim) -> None:
        n = sim.num
        self.rows = np.arange(n)
        self.pos = np.arange(n)
        self.ctx = self._plan(sim, self.rows)
        self.belief = self._tensor(sim.b0)

    def _compact(self, active: np.ndarray) -> None:
        keep_episodes = self.rows[active[self.rows]]
        keep = torch.as_tensor(self.pos[keep_episodes], device=self.device)
        self.ctx = self.ctx.index(keep)
        self.belief = self.belief[keep]
        self.pos[:] = -1
        self.pos[keep_episodes] = np.arange(len(keep_episodes))
        self.rows = keep_episodes

    @torch.inference_mode()
    def act(self, prev_action: np.ndarray, prev_obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        live = int(active[self.rows].sum())
        if live * 2 <= len(self.rows):
            self._compact(active)
        a = self._tensor(np.asarray(prev_action, dtype=np.int64)[self.rows], torch.long)
        o = self._tensor(np.asarray(prev_obs)[self.rows])
        self.belief = self.net.belief_step(self.ctx, self.belief, a, o)
        logits = self.net.policy(self.ctx, self.belief)
        actions = np.full(len(prev_action), STAY, dtype=np.int64)
        actions[self.rows] = np.argmax(logits.double().cpu().numpy(), axis=1)  # exact upcast; first index on ties
        return actions

    @torch.inference_mode()
    def images_changed(self, sim, changed: np.ndarray) -> None:
        episodes = np.flatnonzero(np.asarray(changed) & (self.pos >= 0))
        if len(episodes):
            sub = self._plan(sim, episodes)
            self.ctx.update(torch.as_tensor(self.pos[episodes], device=self.device), sub)


@dataclass(frozen=True)
class CheckpointInfo:
    path: str
    epoch: int | None
    train_seconds: float | None
    kind: str | None
    model_config: dict


def load_checkpoint(path: str | Path):
    """A training checkpoint (docs/ARCHITECTURE.md) -> (PlannerFilterNet on the CPU, CheckpointInfo)."""
    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors, zip errors, unsupported globals ...
        raise TransnetError(f"{path}: not a loadable torch checkpoint ({type(exc).__name__}: {exc})") from None
    missing = [k for k in ("model_config", "state_dict") if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise TransnetError(f"{path}: checkpoint lacks {missing}; expected keys model_config, state_dict, epoch, "
                            f"train_seconds, kind")
    from transnet.models import build_model
    from transnet.models.config import ModelConfig

    cfg = ModelConfig.from_dict(dict(ckpt["model_config"]), source=str(path))
    try:
        net = build_model(cfg)
        net.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TransnetError(f"{path}: weights do not fit model_config ({first})") from None
    epoch, secs = ckpt.get("epoch"), ckpt.get("train_seconds")
    info = CheckpointInfo(str(path), None if epoch is None else int(epoch), None if secs is None else float(secs),
                          ckpt.get("kind"), dict(ckpt["model_config"]))
    return net, info


def load_authors(path: str | Path):
    """The QMDP-Net authors' released weights (npz of TF variables) -> (PlannerFilterNet, CheckpointInfo)."""
    from transnet.models.authors import load_authors_npz

    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: authors' weights not found")
    net = load_authors_npz(path)
    return net, CheckpointInfo(str(path), None, None, "authors", {"kind": "qmdpnet"})


def make_expert(sc, exact_expert: bool = False):
    """The expert row's agent for scenario set ``sc`` (both experts implement the Agent protocol themselves).

    Dynamic maze V2: the expert over (cell, gate state) of ``transnet.expert_dynamic`` (it does not replan at
    swaps). Every other domain, V1 included (it replans at swaps): the 2-D QMDP expert of ``transnet.expert``.
    """
    from transnet.domains.registry import get_domain

    variant = sc.meta.get("image_variant") or get_domain(str(sc.meta["domain"])).image_variant
    if variant == "v2":
        if exact_expert:
            raise TransnetError("--exact-expert: the exact (QN) expert is 2-D only; the V2 expert has no such variant")
        from transnet.expert_dynamic import DynamicExpert

        return DynamicExpert()
    from transnet.expert import ExpertConfig, QMDPExpert

    return QMDPExpert(ExpertConfig(exact_expert=exact_expert))
