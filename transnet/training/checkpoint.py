"""Checkpoints (docs/ARCHITECTURE.md) and the trainer's resume state, written atomically.

Policy checkpoint (``best.pt``, ``snapshots/epoch_NNNN.pt``), loadable with ``weights_only=True``:
    {"model_config": dict, "state_dict": {name: CPU tensor}, "epoch": int (epochs completed),
     "train_seconds": float, "kind": "best" | "snapshot"}

Resume state (``resume/state.pt``): plain containers of tensors, numbers and strings only (so it
also loads with ``weights_only=True``); the trainer defines its content.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from transnet.errors import TransnetError
from transnet.io import atomic_path

CHECKPOINT_KEYS = ("model_config", "state_dict", "epoch", "train_seconds", "kind")
KINDS = ("best", "snapshot")


def cpu_state_dict(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A detached CPU copy (so later training steps cannot change what was saved)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}


def save_torch(path: str | Path, obj) -> None:
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(obj, tmp)


def copy_file(src: str | Path, dst: str | Path) -> None:
    with atomic_path(dst, suffix=Path(dst).suffix) as tmp:
        shutil.copyfile(src, tmp)


def load_torch(path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors, truncated files, zip errors ...
        raise TransnetError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None


def save_checkpoint(path: str | Path, model_config: dict, state_dict: dict[str, torch.Tensor], epoch: int,
                    train_seconds: float, kind: str) -> None:
    assert kind in KINDS, kind
    save_torch(path, {"model_config": dict(model_config), "state_dict": state_dict, "epoch": int(epoch),
                      "train_seconds": float(train_seconds), "kind": kind})


def load_checkpoint(path: str | Path) -> dict:
    """Load and check a policy checkpoint; one-line TransnetError if it is not one."""
    ckpt = load_torch(path)
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CHECKPOINT_KEYS):
        raise TransnetError(f"{path}: not a policy checkpoint; expected keys {list(CHECKPOINT_KEYS)}")
    if ckpt["kind"] not in KINDS or not isinstance(ckpt["model_config"], dict):
        raise TransnetError(f"{path}: bad checkpoint kind {ckpt['kind']!r} or model_config")
    return ckpt


def snapshot_name(epoch: int) -> str:
    return f"epoch_{epoch:04d}.pt"


# --- RNG state as weights_only-safe values ------------------------------------------------------

def rng_state() -> dict:
    """numpy's legacy global generator and torch's generators (CPU, and CUDA when present)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
