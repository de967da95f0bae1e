"""Intervals for success rates over trials: Wilson per object, bootstrap over objects, and the
paired bootstrap of a difference between two methods tried on the same trials.

Values are per-trial numbers (a trial's first-grasp success as 0/1, or its share of
successful grasps); objects are kept apart (each object's trials are resampled within it)
and weigh equally in the mean, as a table with one column per object reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Z_95 = 1.96  # the normal quantile of a two-sided 95% interval
BOOTSTRAP_DRAWS = 2000


def wilson(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of k successes in n trials (0, 1 for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def bootstrap_mean(per_object: Sequence[np.ndarray], draws: int = BOOTSTRAP_DRAWS,
                   seed: int = 0) -> tuple[float, float]:  # fmt: skip
    """95% interval of the mean over objects of per-trial values, trials resampled within
    each object (percentile bootstrap)."""
    rng = np.random.default_rng(seed)
    means = np.zeros(draws)
    for d in range(draws):
        means[d] = np.mean([v[rng.integers(0, len(v), len(v))].mean() for v in per_object])
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_bootstrap(a: Sequence[np.ndarray], b: Sequence[np.ndarray],
                     draws: int = BOOTSTRAP_DRAWS,
                     seed: int = 0) -> tuple[float, float, float]:  # fmt: skip
    """(mean difference, 95% low, 95% high) of method a minus method b, the mean over
    objects of the per-trial differences; a[i] and b[i] hold the same trials of object i in
    the same order, and each draw resamples those trials once for both methods, so the
    trial-to-trial spread they share cancels."""
    if len(a) != len(b) or any(np.shape(x) != np.shape(y) for x, y in zip(a, b, strict=True)):
        raise ValueError("paired_bootstrap: a and b must hold the same trials per object")
    diffs = [np.asarray(x, float) - np.asarray(y, float) for x, y in zip(a, b, strict=True)]
    rng = np.random.default_rng(seed)
    means = np.zeros(draws)
    for d in range(draws):
        means[d] = np.mean([v[rng.integers(0, len(v), len(v))].mean() for v in diffs])
    mean = float(np.mean([v.mean() for v in diffs]))
    return mean, float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))
