"""Training on several data sets at once: which frames an epoch draws from each.

A few real frames beside thousands of synthetic ones would be drowned if the sources were
simply concatenated; `MixedSampler` gives each source its share of every epoch instead.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch


def source_counts(total: int, weights: Sequence[float]) -> np.ndarray:
    """How many of `total` draws each source gets: (S,) int64 in proportion to weights (S,),
    summing to total exactly (largest remainders, ties to the earlier source)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or len(w) == 0 or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"mix weights must be finite, non-negative and not all zero, got "
                         f"{list(weights)}")
    exact = total * w / w.sum()
    counts = np.floor(exact).astype(np.int64)
    short = total - int(counts.sum())
    counts[np.argsort(-(exact - counts), kind="stable")[:short]] += 1
    return counts


class MixedSampler(torch.utils.data.Sampler):
    """Indices into the concatenation of sources of `sizes` frames: per epoch, `num_samples`
    draws (default: all frames of all sources), each source's share set by its weight.

    Within a source the draws walk through seeded permutations of its frames, so every frame of
    a source is drawn equally often (to within one) however small the source. The epoch's
    draws are shuffled together, then rank r of `world` takes every world-th one (padded by
    wrapping, as torch's DistributedSampler does, so ranks step together). The same (seed,
    epoch) gives the same epoch on any number of workers."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], seed: int,
                 num_samples: int | None = None, rank: int = 0, world: int = 1):
        if len(sizes) != len(weights):
            raise ValueError(f"{len(weights)} mix weights for {len(sizes)} data sets: give one "
                             "weight per data set")
        empty = [i for i, (n, w) in enumerate(zip(sizes, weights)) if n == 0 and w > 0]
        if empty:
            raise ValueError(f"data set(s) {empty} have a weight but no training frames")
        self.sizes = [int(n) for n in sizes]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)
        self.num_samples = int(sum(self.sizes) if num_samples is None else num_samples)
        self.counts = source_counts(self.num_samples, weights)
        self.seed, self.rank, self.world = seed, rank, world
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def epoch_indices(self) -> np.ndarray:
        """All ranks' draws of this epoch: (num_samples,) int64 indices into the concatenation."""
        rng = np.random.default_rng([self.seed, self.epoch])
        parts = []
        for size, count, offset in zip(self.sizes, self.counts, self.offsets):
            if count == 0:
                continue
            rounds = math.ceil(count / size)
            walk = np.concatenate([rng.permutation(size) for _ in range(rounds)])[:count]
            parts.append(walk + offset)
        return rng.permutation(np.concatenate(parts))

    def __iter__(self) -> Iterator[int]:
        indices = self.epoch_indices()
        padded = np.resize(indices, len(self) * self.world)  # wraps around to fill
        return iter(padded[self.rank::self.world].tolist())

    def __len__(self) -> int:
        return math.ceil(self.num_samples / self.world)
