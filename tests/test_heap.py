"""transnet.heap: with the heap kept, repeated large allocations stop faulting in fresh pages."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Ten touched 4 MiB arrays per round, all freed at the end of the round (a training step's pattern, larger):
# with glibc's defaults the freed top of the heap is trimmed, so every round faults its pages in again.
PROGRAM = """
import resource, sys
import numpy as np
from transnet.heap import keep_heap
kept = keep_heap() if sys.argv[1] == "keep" else None
def rounds(n):
    for _ in range(n):
        arrays = [np.ones(1 << 20, np.float32) for _ in range(10)]
        del arrays
rounds(1)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
rounds(5)
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""

glibc_only = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="transnet.heap tunes glibc's malloc only (a no-op elsewhere)")


def _faults(mode: str, **env: str) -> tuple[str, int]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", PROGRAM, mode], capture_output=True, text=True, check=True,
                         env=dict(clean, PYTHONPATH=str(REPO), **env)).stdout.split()
    return out[0], int(out[1])


@glibc_only
def test_keep_heap_stops_the_refaulting():
    kept, faults_kept = _faults("keep")
    _, faults_default = _faults("default")
    assert kept == "True"
    # 5 rounds x 40 MiB = 51,200 pages at most; ~25,000 measured by default (glibc's dynamic mmap threshold
    # keeps some), none with the heap kept
    assert faults_default > 10_000
    assert faults_kept < faults_default / 20


@glibc_only
def test_keep_heap_leaves_a_users_malloc_settings_alone():
    kept, _ = _faults("keep", MALLOC_TRIM_THRESHOLD_="131072")
    assert kept == "False"


def test_keep_heap_is_harmless_in_process():
    from transnet.heap import keep_heap

    assert keep_heap() == keep_heap()  # once per process; the second call only reports
