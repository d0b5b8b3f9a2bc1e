"""Paired differences with a bootstrap interval that respects how the data were drawn.

The views of one test instance share its person, pose and object, and the runs of one training seed share
its model: neither are independent draws. :func:`cluster_bootstrap` therefore resamples whole clusters
(every view of an instance together) and, when there are several, whole seeds, and the interval covers
both sources of spread. :func:`verdict` turns the interval into a finding's status.

The statistic is the mean over every (seed, view) difference of the resample, so the point estimate is the
plain mean of all paired differences; a cluster drawn twice counts twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["Interval", "Status", "cluster_bootstrap", "verdict"]

Status = Literal["holds", "not established", "reversed"]

_CHUNK = 2048  # resamples drawn at once


@dataclass(frozen=True)
class Interval:
    """A mean difference (ours − baseline) and its percentile bootstrap interval."""

    mean: float
    low: float
    high: float
    n_values: int  # (seed, view) differences
    n_clusters: int  # distinct clusters (instances)
    n_seeds: int

    @property
    def ci95(self) -> list[float]:
        return [self.low, self.high]


def cluster_bootstrap(
    values: Sequence[float],
    clusters: Sequence[str],
    seeds: Sequence[int] | None = None,
    *,
    samples: int = 10_000,
    level: float = 0.95,
    rng_seed: int = 0,
) -> Interval:
    """The mean of ``values`` and its ``level`` interval, resampling clusters and seeds with replacement.

    ``values[n]`` is one paired difference, of cluster ``clusters[n]`` (a test instance) under training seed
    ``seeds[n]`` (all one seed when None). Each resample draws as many seeds as there are, with replacement,
    and as many clusters, with replacement (the same clusters for every drawn seed: a test instance is one
    draw of the world whichever model meets it), and takes the mean over the (seed, cluster) cells' values.
    Non-finite values are dropped first. Raises ValueError without any value.
    """
    v = np.asarray(values, dtype=np.float64)
    c = np.asarray(clusters, dtype=object)
    s = np.zeros(len(v), dtype=np.int64) if seeds is None else np.asarray(seeds, dtype=np.int64)
    if not (len(v) == len(c) == len(s)):
        raise ValueError(f"values, clusters and seeds differ in length ({len(v)}, {len(c)}, {len(s)})")
    keep = np.isfinite(v)
    v, c, s = v[keep], c[keep], s[keep]
    if len(v) == 0:
        raise ValueError("no finite value to bootstrap")
    cluster_ids, ci = np.unique(c.astype(str), return_inverse=True)
    seed_ids, si = np.unique(s, return_inverse=True)
    n_c, n_s = len(cluster_ids), len(seed_ids)
    # per (seed, cluster) cell: sum and count of its values
    sums = np.zeros((n_s, n_c))
    counts = np.zeros((n_s, n_c))
    np.add.at(sums, (si, ci), v)
    np.add.at(counts, (si, ci), 1.0)
    rng = np.random.default_rng(rng_seed)
    stats = []
    for start in range(0, samples, _CHUNK):  # (chunk, seeds, clusters) cells at a time
        b = min(_CHUNK, samples - start)
        ds = rng.integers(0, n_s, (b, n_s))[:, :, None]
        dc = rng.integers(0, n_c, (b, n_c))[:, None, :]
        total = counts[ds, dc].sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            stats.append(sums[ds, dc].sum(axis=(1, 2)) / total)
    stats = np.concatenate(stats)
    stats = stats[np.isfinite(stats)]
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return Interval(float(v.mean()), float(low), float(high), len(v), int(n_c), int(n_s))


def verdict(interval: Interval) -> Status:
    """``holds`` when the whole interval lies below 0 (ours lower), ``reversed`` when it lies above, else
    ``not established``."""
    if interval.high < 0.0:
        return "holds"
    if interval.low > 0.0:
        return "reversed"
    return "not established"
