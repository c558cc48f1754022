"""model/train/sampler.py: each data set gets its weight's share of every epoch."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d.model.train.sampler import MixedSampler, source_counts


def test_counts_follow_the_weights_and_sum_exactly():
    assert source_counts(105, [0.5, 0.5]).tolist() == [53, 52]
    assert source_counts(10, [3, 1]).tolist() == [8, 2]  # 7.5 / 2.5: the earlier source on a tie
    assert source_counts(7, [0, 1, 0]).tolist() == [0, 7, 0]
    for bad in ([], [0, 0], [1, -1], [1, float("nan")]):
        with pytest.raises(ValueError, match="mix weights"):
            source_counts(10, bad)


def test_a_small_source_gets_its_share_and_each_of_its_frames_alike():
    """100 synthetic frames beside 5 real ones at 0.5 / 0.5: half of every epoch is real, and
    each real frame is drawn 10 or 11 times, not some of them 20."""
    sampler = MixedSampler([100, 5], [0.5, 0.5], seed=3)
    assert len(sampler) == 105
    for epoch in range(3):
        sampler.set_epoch(epoch)
        drawn = np.array(list(sampler))
        assert len(drawn) == 105 and drawn.min() >= 0 and drawn.max() < 105
        real = drawn[drawn >= 100]
        assert len(real) == 52
        assert set(np.bincount(real - 100, minlength=5).tolist()) <= {10, 11}
        synthetic = np.bincount(drawn[drawn < 100], minlength=100)
        assert synthetic.max() == 1 and synthetic.sum() == 53  # 53 of 100: each at most once


def test_epochs_and_seeds_differ_and_repeat():
    a = MixedSampler([20, 4], [1, 1], seed=0)
    first = list(a)
    assert list(a) == first  # the same epoch again: the same draws
    a.set_epoch(1)
    assert list(a) != first
    assert list(MixedSampler([20, 4], [1, 1], seed=1)) != first


def test_ranks_split_an_epoch_between_them():
    sizes, weights = [30, 7], [2, 1]
    whole = MixedSampler(sizes, weights, seed=5).epoch_indices()
    ranks = [list(MixedSampler(sizes, weights, seed=5, rank=r, world=3)) for r in range(3)]
    assert {len(r) for r in ranks} == {13}  # 37 draws padded to 39, so ranks step together
    together = [i for step in zip(*ranks) for i in step]
    assert together[:37] == whole.tolist() and together[37:] == whole[:2].tolist()


def test_mistakes_are_clear():
    with pytest.raises(ValueError, match="2 mix weights for 3 data sets"):
        MixedSampler([5, 5, 5], [1, 1], seed=0)
    with pytest.raises(ValueError, match=r"data set\(s\) \[1\] have a weight but no training"):
        MixedSampler([5, 0], [1, 1], seed=0)
    assert list(MixedSampler([5, 0], [1, 0], seed=0))  # an empty source with no weight is fine
