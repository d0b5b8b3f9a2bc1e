"""The findings' bootstrap (train.eval.intervals) against hand-enumerated resamples, and its coverage on
clustered data against a view-level bootstrap that ignores the clusters."""

from __future__ import annotations

import numpy as np
import pytest

from train.eval.intervals import Interval, cluster_bootstrap, verdict


def test_two_clusters_by_hand():
    """Cluster a: three views of 0; cluster b: one view of 4. The four equally likely resamples of two
    clusters give means 0 (aa), 1 (ab, ba: (0+0+0+4)/4) and 4 (bb), each of the ends with probability 1/4, so
    the 2.5 % and 97.5 % quantiles are exactly 0 and 4; the point estimate is the mean over views, 1."""
    iv = cluster_bootstrap([0.0, 0.0, 0.0, 4.0], ["a", "a", "a", "b"], samples=4000)
    assert iv.mean == pytest.approx(1.0)
    assert (iv.low, iv.high) == (0.0, 4.0)
    assert (iv.n_values, iv.n_clusters, iv.n_seeds) == (4, 2, 1)


def test_seeds_are_resampled_by_hand():
    """One instance under two training seeds, 0 and 2: resampling the seeds gives 0, 1 or 2 (the ends with
    probability 1/4), so the interval is [0, 2]; with the seeds pooled as one, every resample is the same
    instance and the interval collapses to the mean."""
    iv = cluster_bootstrap([0.0, 2.0], ["i", "i"], [0, 1], samples=4000)
    assert (iv.mean, iv.low, iv.high, iv.n_seeds) == (1.0, 0.0, 2.0, 2)
    pooled = cluster_bootstrap([0.0, 2.0], ["i", "i"], samples=500)
    assert pooled.low == pooled.high == pytest.approx(1.0)


def _clustered(rng, n_instances=12, views=4, effect=1.0, noise=0.1):
    """Per view: an instance effect shared by its views plus small noise, around a true mean of 0."""
    per_instance = rng.normal(0.0, effect, n_instances)
    values = np.repeat(per_instance, views) + rng.normal(0.0, noise, n_instances * views)
    instances = np.repeat([f"i{k}" for k in range(n_instances)], views)
    return values, instances


def test_instance_resampling_is_wider_than_view_resampling_on_clustered_data():
    rng = np.random.default_rng(3)
    values, instances = _clustered(rng, n_instances=24)
    by_instance = cluster_bootstrap(values, instances, samples=4000)
    by_view = cluster_bootstrap(values, [str(i) for i in range(len(values))], samples=4000)
    assert by_instance.mean == pytest.approx(by_view.mean) == pytest.approx(values.mean())
    width = lambda iv: iv.high - iv.low  # noqa: E731
    # Four near-copies per instance: the view-level interval is about half as wide (1/√4).
    assert width(by_instance) > 1.6 * width(by_view)


def test_coverage_of_the_true_mean():
    """Over repeated draws of clustered data with true mean 0, the instance-level 95 % interval covers 0
    about 95 % of the time; the view-level one, treating 48 views of 12 instances as independent, far less."""
    rng = np.random.default_rng(11)
    covered_instance = covered_view = 0
    reps = 200
    for r in range(reps):
        values, instances = _clustered(rng)
        iv = cluster_bootstrap(values, instances, samples=600, rng_seed=r)
        naive = cluster_bootstrap(values, np.arange(len(values)).astype(str), samples=600, rng_seed=r)
        covered_instance += iv.low <= 0.0 <= iv.high
        covered_view += naive.low <= 0.0 <= naive.high
    # 12 clusters: the percentile bootstrap runs a little narrow, hence the lower bound of 0.85
    assert 0.85 <= covered_instance / reps <= 0.99
    assert covered_view / reps < 0.75


def test_non_finite_values_are_dropped_and_bad_input_is_refused():
    iv = cluster_bootstrap([1.0, np.nan, 3.0], ["a", "b", "c"], samples=100)
    assert iv.n_values == 2 and iv.mean == 2.0 and iv.n_clusters == 2
    with pytest.raises(ValueError, match="no finite value"):
        cluster_bootstrap([np.nan], ["a"])
    with pytest.raises(ValueError, match="differ in length"):
        cluster_bootstrap([1.0, 2.0], ["a"])


def test_the_same_seed_gives_the_same_interval():
    values, instances = _clustered(np.random.default_rng(0))
    a = cluster_bootstrap(values, instances, samples=500, rng_seed=5)
    b = cluster_bootstrap(values, instances, samples=500, rng_seed=5)
    c = cluster_bootstrap(values, instances, samples=500, rng_seed=6)
    assert a == b and a != c


@pytest.mark.parametrize(
    ("low", "high", "status"),
    [
        (-2.0, -0.1, "holds"),
        (-1.0, 1.0, "not established"),
        (0.0, 1.0, "not established"),
        (0.2, 3.0, "reversed"),
    ],
)
def test_verdict(low, high, status):
    assert (
        verdict(Interval(mean=(low + high) / 2, low=low, high=high, n_values=4, n_clusters=2, n_seeds=1))
        == status
    )
