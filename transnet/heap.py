"""Keep glibc's heap between training steps, so that a step's large arrays are not faulted in afresh each time.

A CPU training step allocates and frees a few MB of large arrays: TransNet's per-lane value-iteration kernels
(1.8 MB at batch 100, 10x10), value iteration's kept values (1.3 MB), the filter's kept weights (1.4 MB), and
the tensors around them. With glibc's defaults, chunks above the (dynamic) mmap threshold are mapped and
unmapped per allocation, and the top of the heap is given back to the kernel whenever more than the trim
threshold is free there; either way the next step touches fresh pages, one minor fault per 4 KiB page, each
costly in a VM. Measured (3 epochs of Grid 10x10 D, 2,000 x 5 trajectories, one thread, AMD EPYC Zen 1):
TransNet took 608,552 minor faults and 2.66 s of system time, against 84,492 faults and 0.68 s with the heap
kept, and a Grid D epoch 3.68 s instead of 4.71 s (medians of 12, alternating); QMDP-Net, without per-lane
kernels, ~83,500 faults either way (``docs/models.md``, "Session 15").

``keep_heap`` raises both thresholds (``mallopt``) for the current process: arrays up to 32 MiB (glibc's
largest mmap threshold on 64-bit) come from the heap, and the heap is trimmed only when 1 GiB is free at its
top. Memory then stays at the step's peak instead of following it, which a training or evaluation process
reaches every step anyway. It changes no result: only where the arrays live. A no-op on other C libraries
and where the user set ``MALLOC_TRIM_THRESHOLD_`` or ``MALLOC_MMAP_THRESHOLD_`` (glibc's own switches).
"""

from __future__ import annotations

import ctypes
import os
import platform

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc <malloc.h>
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc refuses more on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)
TRIM_THRESHOLD = 1024 * 1024 * 1024
_DONE: bool | None = None


def keep_heap() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); True where they are now raised."""
    global _DONE
    if _DONE is None:
        _DONE = False
        user_set = "MALLOC_TRIM_THRESHOLD_" in os.environ or "MALLOC_MMAP_THRESHOLD_" in os.environ
        if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc" and not user_set:
            try:
                libc = ctypes.CDLL("libc.so.6")
                _DONE = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
                    libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
            except (OSError, AttributeError):  # no libc.so.6 or no mallopt: the defaults stay (_DONE is False)
                pass
    return _DONE
