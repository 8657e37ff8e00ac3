"""The paper's metrics with 95 % confidence intervals (SPEC §6).

Inputs are per-episode arrays of one evaluation, all (N,):
``success`` bool, ``steps`` int = executed actions including the dummy Stay (>= 1), ``collisions`` int.

* SR: share of all episodes that reach the goal, in %. CI: Wilson score interval (good near 0 % and 100 %).
* TL: mean ``steps`` over the *successful* episodes, in steps. Undefined (NaN) when nothing succeeded.
* CR: mean over *all* episodes of ``collisions / steps``, in % (LCI's definition, SPEC §6).

TL and CR intervals: percentile bootstrap (seeded, vectorised) by default, or Student's t. The bootstrap is the
default because per-episode CR is bounded and heavily skewed (mostly 0): a t interval there dips below 0 %.
"""

from __future__ import annotations

from dataclasses import dataclass

from statistics import NormalDist

import numpy as np

from transnet.errors import TransnetError
from transnet.seeding import generator

CI_METHODS = ("bootstrap", "t")


@dataclass(frozen=True)
class Interval:
    value: float
    low: float
    high: float


@dataclass(frozen=True)
class Summary:
    n: int  # episodes
    n_success: int
    sr: Interval  # %
    tl: Interval  # steps, over successful episodes
    cr: Interval  # %


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n, as fractions in [0, 1]."""
    if n <= 0:
        return float("nan"), float("nan")
    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * np.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    # at k = 0 (k = n) the lower (upper) bound is exactly 0 (1); rounding would leave a hair off
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return float(low), float(high)


def mean_ci(x: np.ndarray, method: str = "bootstrap", level: float = 0.95, seed: int = 0,
            resamples: int = 2000) -> Interval:
    """Mean of ``x`` (n,) with a two-sided interval; NaN everywhere for an empty sample, NaN bounds for n = 1."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"))
    mean = float(x.mean())
    if n == 1:
        return Interval(mean, float("nan"), float("nan"))
    if method == "t":
        from scipy.special import stdtrit  # Student-t quantile; scipy.stats costs ~1 s to import

        half = stdtrit(n - 1, 0.5 + level / 2.0) * x.std(ddof=1) / np.sqrt(n)
        return Interval(mean, mean - float(half), mean + float(half))
    if method == "bootstrap":
        # all resamples at once: (resamples, n) indices; the stream depends only on (seed, n)
        idx = generator(seed, n).integers(0, n, size=(resamples, n))
        means = x[idx].mean(axis=1)
        alpha = (1.0 - level) / 2.0
        low, high = np.quantile(means, [alpha, 1.0 - alpha])
        return Interval(mean, float(low), float(high))
    raise TransnetError(f"unknown CI method {method!r}; expected one of {CI_METHODS}")


def collision_rate(collisions: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per-episode collisions / executed actions, in % (N,)."""
    return 100.0 * np.asarray(collisions, dtype=np.float64) / np.asarray(steps, dtype=np.float64)


def summarise(success: np.ndarray, steps: np.ndarray, collisions: np.ndarray, ci: str = "bootstrap",
              level: float = 0.95, seed: int = 0, resamples: int = 2000) -> Summary:
    """SR / TL / CR of one evaluation with intervals (see the module docstring)."""
    success = np.asarray(success, dtype=bool)
    steps = np.asarray(steps, dtype=np.int64)
    collisions = np.asarray(collisions, dtype=np.int64)
    n = len(success)
    if n == 0:
        raise TransnetError("no episodes to summarise")
    if steps.shape != (n,) or collisions.shape != (n,):
        raise TransnetError(f"metrics: success, steps, collisions must all be ({n},); got {steps.shape}, "
                            f"{collisions.shape}")
    if (steps < 1).any() or (collisions < 0).any() or (collisions > steps).any():
        raise TransnetError("metrics: every episode needs steps >= 1 and 0 <= collisions <= steps")
    if ci not in CI_METHODS:
        raise TransnetError(f"unknown CI method {ci!r}; expected one of {CI_METHODS}")
    k = int(success.sum())
    lo, hi = wilson(k, n, level)
    sr = Interval(100.0 * k / n, 100.0 * lo, 100.0 * hi)
    tl = mean_ci(steps[success], ci, level, seed, resamples)
    cr = mean_ci(collision_rate(collisions, steps), ci, level, seed, resamples)
    return Summary(n=n, n_success=k, sr=sr, tl=tl, cr=cr)
