"""Statistics of simulated time series: the error of a mean of correlated samples, and what a
band-limited sensor would read.

A DEM force signal is strongly correlated in time (a force chain lives for many records), so
the standard error of its mean is not std / sqrt(n). :func:`block_sem` uses block averaging
(Flyvbjerg & Petersen, J. Chem. Phys. 91, 1989): the series is cut into equal blocks whose
means are nearly independent once a block is longer than the correlation time; the estimate of
the standard error grows with the block length and levels off. The blocks are chosen by
doubling their length from one sample while at least ``min_blocks`` remain, and the largest
estimate is reported (conservative: it is the plateau, or above it while the estimate still
grows, which the result says).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class BlockSEM(NamedTuple):
    sem: float  # standard error of the mean
    block_length: int  # samples per block where the largest estimate was found
    blocks: int  # how many blocks that was
    converged: bool  # the estimate levelled off before the largest blocks


def block_sem(x, min_blocks: int = 8) -> BlockSEM:
    """Standard error of the mean of a correlated series by block averaging."""
    x = np.asarray(x, dtype=float)
    if x.size < 2 * min_blocks:
        raise ValueError(f"block_sem needs at least {2 * min_blocks} samples, got {x.size}")
    estimates = []
    length = 1
    while x.size // length >= min_blocks:
        n = x.size // length
        means = x[: n * length].reshape(n, length).mean(axis=1)
        estimates.append((float(np.std(means, ddof=1) / np.sqrt(n)), length, n))
        length *= 2
    best = max(range(len(estimates)), key=lambda k: estimates[k][0])
    sem, length, n = estimates[best]
    # levelled off: the estimate stopped growing before the largest blocks (past the plateau
    # the estimates only scatter, by ~1/sqrt(2 (blocks - 1)))
    converged = best < len(estimates) - 2
    return BlockSEM(sem, length, n, converged)


def lowpass(x, sample_rate: float, cutoff: float, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth low-pass (what a sensor of bandwidth ``cutoff`` Hz would read)."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(order, cutoff, fs=sample_rate, output="sos")
    return sosfiltfilt(sos, np.asarray(x, dtype=float))
