"""Where and how long a training run ran: ``DIR/sessions.csv``, one row per ``train`` call that trained.

A run may be trained in several sessions (a chunk stopped at its deadline, a kill, a fresh clone on
another machine). Each session appends one row and rewrites it after every epoch, so a killed session
keeps the epochs it completed. Columns (``SESSION_COLUMNS``):

``started`` (UTC, ISO 8601), ``commit`` (git HEAD of the package, ``+dirty`` when tracked files differ,
``unknown`` outside git), ``cpu`` (model name), ``threads`` (torch), ``device``, ``torch`` (version),
``epoch_start`` (epochs done before the session), ``epoch_end`` (epochs done after it), ``wall_seconds``
(the session's wall clock, checkpoint writing included), ``status`` (``running`` while it trains or if it
was killed, ``paused`` when stopped by a deadline or ``--stop-after-epochs``, ``finished``).

The file is a record. Besides ``train`` appending to it, only the workflow reads it back: the status of the last
row (``last_status``) tells rule ``ready_evaluations`` (workflow/rules/common.smk) which runs have finished.
"""

from __future__ import annotations

import csv
import io
import platform
import subprocess
from datetime import datetime, timezone
from pathlib import Path

from transnet.io import atomic_write_text

SESSION_COLUMNS = ("started", "commit", "cpu", "threads", "device", "torch", "epoch_start", "epoch_end",
                   "wall_seconds", "status")
REPO = Path(__file__).resolve().parents[2]


def git_commit(repo: Path = REPO) -> str:
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def read_sessions(path: str | Path) -> list[dict]:
    """The rows of a sessions.csv; [] when it is missing or damaged (a record only: never an error)."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        return [r for r in csv.DictReader(io.StringIO(path.read_text())) if set(r) == set(SESSION_COLUMNS)]
    except (OSError, csv.Error, UnicodeDecodeError):
        return []


def last_status(path: str | Path) -> str | None:
    """``status`` of the last session in a sessions.csv (running | paused | finished), None without one."""
    rows = read_sessions(path)
    return rows[-1]["status"] if rows else None


class SessionLog:
    """Appends this session's row to ``path`` and keeps it current."""

    def __init__(self, path: str | Path, threads: int, device: str, torch_version: str, epoch_start: int):
        self.path = Path(path)
        self.rows = read_sessions(self.path)  # a damaged record is replaced
        self.row = {"started": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "commit": git_commit(),
                    "cpu": cpu_model(), "threads": threads, "device": device, "torch": torch_version,
                    "epoch_start": epoch_start, "epoch_end": epoch_start, "wall_seconds": "0.0", "status": "running"}

    def update(self, epoch_end: int, wall_seconds: float, status: str = "running") -> None:
        self.row.update(epoch_end=epoch_end, wall_seconds=f"{wall_seconds:.1f}", status=status)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=SESSION_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows + [self.row])
        atomic_write_text(self.path, buf.getvalue())
