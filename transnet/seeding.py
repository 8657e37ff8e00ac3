"""Deterministic random streams.

Every random draw in the project comes from a generator built here from a base seed and a tuple
of integer keys (e.g. ``(stage, env, attempt)``), so results do not depend on batching, on the
number of worker processes or on the order in which environments are processed.
"""

from __future__ import annotations

import numpy as np


def generator(base_seed: int, *keys: int) -> np.random.Generator:
    """A PCG64 generator determined by ``base_seed`` and the integer ``keys``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(base_seed), *map(int, keys)])))


def derive_seed(base_seed: int, *keys: int) -> int:
    """A 63-bit integer seed determined by ``base_seed`` and ``keys`` (for storing in files)."""
    ss = np.random.SeedSequence([int(base_seed), *map(int, keys)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
