"""Find a map's source image in the source folder, or download it from the spec's pinned URL; verify sha256.

The source folder is a value (``--radish-dir``), by default the git-ignored ``maps/radish/cache/`` of the
checkout. A file that is already there is used as is (never overwritten), but only if its sha256 matches
the spec. A download goes to a temporary file in that folder and is moved into place only once its sha256
has been checked, so a failed or wrong download leaves nothing behind.
"""

from __future__ import annotations

import hashlib
import urllib.error
import urllib.request
from pathlib import Path

from transnet.errors import TransnetError
from transnet.io import atomic_path
from transnet.maps.spec import SourceSpec

DEFAULT_SOURCE_DIR = Path(__file__).resolve().parents[2] / "maps" / "radish" / "cache"
_CHUNK = 1 << 16


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def _download(url: str, dest: Path, expected: str, timeout: float) -> None:
    from tqdm import tqdm

    with atomic_path(dest) as tmp:
        digest = hashlib.sha256()
        try:
            with urllib.request.urlopen(url, timeout=timeout) as resp, open(tmp, "wb") as out:
                total = resp.headers.get("Content-Length")
                with tqdm(total=int(total) if total and total.isdigit() else None, unit="B", unit_scale=True,
                          desc=f"download {dest.name}", leave=False, disable=None) as bar:
                    for block in iter(lambda: resp.read(_CHUNK), b""):
                        out.write(block)
                        digest.update(block)
                        bar.update(len(block))
        except urllib.error.HTTPError as exc:
            raise TransnetError(f"{url}: download failed (HTTP {exc.code} {exc.reason}); "
                                f"put {dest.name} into {dest.parent} by hand") from None
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", None) or exc
            raise TransnetError(f"{url}: download failed ({reason}); put {dest.name} into {dest.parent} by hand") from None
        got = digest.hexdigest()
        if got != expected:
            raise TransnetError(f"{url}: downloaded file has sha256 {got}, the spec pins {expected}; not kept")


def locate_source(source: SourceSpec, source_dir: str | Path | None = None, *, download: bool = True,
                  timeout: float = 60.0) -> tuple[Path, str]:
    """Return (path of the verified source file, its sha256). Downloads it first if missing and allowed."""
    folder = Path(source_dir) if source_dir is not None else DEFAULT_SOURCE_DIR
    path = folder / source.file
    if not path.is_file():
        if source.url is None:
            raise TransnetError(f"{path}: map source not found, and the spec gives no download URL")
        if not download:
            raise TransnetError(f"{path}: map source not found (downloads disabled; it is at {source.url})")
        _download(source.url, path, source.sha256, timeout)
    try:
        got = sha256_of(path)
    except OSError as exc:
        raise TransnetError(f"{path}: cannot read map source ({exc.strerror or exc})") from None
    if source.sha256 is not None and got != source.sha256:
        raise TransnetError(f"{path}: sha256 is {got}, the spec pins {source.sha256} (wrong or changed file)")
    return path, got
