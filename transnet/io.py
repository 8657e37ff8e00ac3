"""File I/O with two guarantees the pipeline relies on.

* Deterministic bytes: ``save_npz`` writes a plain (uncompressed) ``.npz`` whose zip entries carry a
  fixed timestamp, so the same arrays always give the same file (numpy's own ``savez`` stamps the
  current time).
* No partial output: everything is written to a temporary file in the target directory and moved
  into place with ``os.replace`` (atomic on POSIX). A failure leaves no file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from transnet.errors import TransnetError

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it onto ``path``, else delete it."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix + ".tmp", dir=path.parent)
    except OSError as exc:
        raise TransnetError(f"{path}: cannot write here ({exc.strerror or exc})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates 0600; give the result the permissions a plain open() would have
        umask = os.umask(0)
        os.umask(umask)
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` as an uncompressed ``.npz`` with deterministic bytes, atomically."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key in sorted(arrays):
                arr = np.asarray(arrays[key])
                if arr.dtype == object:
                    raise TypeError(f"save_npz: array {key!r} has dtype object")
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_DATE)
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, arr, allow_pickle=False)


def load_npz(path: str | os.PathLike, required: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` into memory; one-line error if missing, unreadable or incomplete."""
    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError ...
        raise TransnetError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise TransnetError(f"{path}: missing keys {missing}; expected {sorted(required)}")
    return arrays


def meta_of(arrays: Mapping[str, np.ndarray], path: str | os.PathLike = "<arrays>") -> dict:
    """Decode the JSON ``meta`` entry that every dataset/scenario file carries."""
    try:
        return json.loads(str(np.asarray(arrays["meta"]).reshape(-1)[0]))
    except (KeyError, json.JSONDecodeError) as exc:
        raise TransnetError(f"{path}: key 'meta' missing or not JSON ({exc})") from None


def meta_array(meta: dict) -> np.ndarray:
    return np.array(json.dumps(meta, sort_keys=True))
