"""Seeded train/val/test splits stratified by class presence.

Each image falls in one stratum by which classes it contains: (rice only), (weed only),
(rice and weed), (neither). Within a stratum of n images, split k gets ``floor(f_k * n)`` images and
the remaining ``n - sum floor`` go to the splits with the largest fractional remainders
(largest-remainder / Hamilton apportionment, ties to the earlier split), so every stratum - and so
the weed:rice image mix - is divided in the requested proportions up to one image per stratum.
"""

from __future__ import annotations

import math

import numpy as np

from .sample import DatasetError, DetectionDataset


def stratum(sample) -> tuple[bool, bool]:
    return (sample.has_rice, sample.has_weed)


def _apportion(n: int, fractions: np.ndarray) -> list[int]:
    quotas = fractions * n
    counts = [math.floor(q + 1e-9) for q in quotas]
    rest = n - sum(counts)
    order = sorted(range(len(fractions)), key=lambda k: (-(quotas[k] - counts[k]), k))
    for k in order[:rest]:
        counts[k] += 1
    return counts


def split_indices(dataset: DetectionDataset, fractions=(0.8, 0.1, 0.1), seed: int = 0) -> list[list[int]]:
    """Index lists, one per fraction (see module docstring)."""
    f = np.asarray(fractions, dtype=np.float64)
    if f.ndim != 1 or len(f) < 1 or np.any(f < 0) or abs(f.sum() - 1.0) > 1e-6:
        raise DatasetError(dataset.name, f"split fractions must be >= 0 and sum to 1, got {tuple(fractions)}")
    rng = np.random.default_rng(seed)
    groups: dict[tuple[bool, bool], list[int]] = {}
    for i, s in enumerate(dataset.samples):
        groups.setdefault(stratum(s), []).append(i)
    out: list[list[int]] = [[] for _ in f]
    for key in sorted(groups):
        idx = np.asarray(groups[key])
        idx = idx[rng.permutation(len(idx))]
        start = 0
        for k, c in enumerate(_apportion(len(idx), f)):
            out[k].extend(int(v) for v in idx[start:start + c])
            start += c
    return [sorted(o) for o in out]


def split_dataset(dataset: DetectionDataset, fractions=(0.8, 0.1, 0.1), seed: int = 0,
                  names=("train", "val", "test")) -> tuple[DetectionDataset, ...]:
    """Seeded stratified split -> one :class:`DetectionDataset` per fraction (default train/val/test)."""
    parts = split_indices(dataset, fractions, seed)
    labels = list(names) + [f"part{k}" for k in range(len(names), len(parts))]
    return tuple(dataset.subset(p, name=f"{dataset.name}:{labels[k]}") for k, p in enumerate(parts))
