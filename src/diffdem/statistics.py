"""Statistics of simulated time series: the error of a mean of correlated samples, what a
band-limited sensor would read, the mean of independent runs (:func:`pool`) and whether two
means agree within a tolerance (:func:`compare_means`).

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


def block_sems(x, min_blocks: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`block_sem` of many series at once, along the first axis of ``x`` (T, ...):
    (standard errors, block lengths, levelled off), each of shape ``x.shape[1:]``."""
    x = np.asarray(x, dtype=float)
    t = x.shape[0]
    if t < 2 * min_blocks:
        raise ValueError(f"block_sem needs at least {2 * min_blocks} samples, got {t}")
    estimates, lengths = [], []
    length = 1
    while t // length >= min_blocks:
        n = t // length
        means = x[: n * length].reshape((n, length) + x.shape[1:]).mean(axis=1)
        estimates.append(np.std(means, axis=0, ddof=1) / np.sqrt(n))
        lengths.append(length)
        length *= 2
    estimates = np.stack(estimates)
    best = np.argmax(estimates, axis=0)
    # levelled off: the estimate stopped growing before the largest blocks (past the plateau
    # the estimates only scatter, by ~1/sqrt(2 (blocks - 1)))
    return (np.take_along_axis(estimates, best[None], 0)[0], np.asarray(lengths)[best],
            best < len(lengths) - 2)


def block_sem(x, min_blocks: int = 8) -> BlockSEM:
    """Standard error of the mean of a correlated series by block averaging."""
    x = np.asarray(x, dtype=float).reshape(-1)
    sem, length, converged = block_sems(x, min_blocks)
    return BlockSEM(float(sem), int(length), x.size // int(length), bool(converged))


def lowpass(x, sample_rate: float, cutoff: float, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth low-pass (what a sensor of bandwidth ``cutoff`` Hz would read)."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(order, cutoff, fs=sample_rate, output="sos")
    return sosfiltfilt(sos, np.asarray(x, dtype=float))


class Pooled(NamedTuple):
    mean: float  # the weighted mean of the runs' means
    sem: float  # the larger of sem_block and sem_scatter (both are estimates; trust neither alone)
    sem_block: float  # from the runs' own standard errors
    sem_scatter: float  # from the scatter of their means (nan for one run)
    chi2_p: float  # P(a scatter at least this large | the runs' errors are right); nan for one


def pool(means, sems, weights=None) -> Pooled:
    """The mean of independent runs of one scene (replicas) and its standard error.

    ``weights`` (default equal) are the runs' averaging windows: the pooled mean is what one
    run over all the windows end to end would average, sum(w m) / sum(w). Its error is taken
    two ways, from the runs' own (block) errors, sqrt(sum(w^2 SE^2)) / sum(w), and from the
    scatter of their means, sqrt(sum(w (m - mean)^2) / ((R - 1) sum(w))) (for equal windows
    std / sqrt(R)); ``sem`` is the larger. ``chi2_p`` tests the runs against their own errors:
    a small value says the block errors understate the scatter (correlated replicas, or runs
    too short against the force's correlation time)."""
    from scipy.stats import chi2

    m = np.asarray(means, dtype=float)
    se = np.asarray(sems, dtype=float)
    w = np.ones_like(m) if weights is None else np.asarray(weights, dtype=float)
    if m.ndim != 1 or m.shape != se.shape or m.shape != w.shape or m.size == 0:
        raise ValueError("pool needs equally long, non-empty 1-d means, sems and weights")
    if np.any(w <= 0) or np.any(se < 0):
        raise ValueError("pool needs positive weights and non-negative standard errors")
    total = w.sum()
    mean = float(np.sum(w * m) / total)
    block = float(np.sqrt(np.sum((w * se) ** 2)) / total)
    if m.size == 1:
        return Pooled(mean, block, block, float("nan"), float("nan"))
    scatter = float(np.sqrt(np.sum(w * (m - mean) ** 2) / ((m.size - 1) * total)))
    stat = float(np.sum((m - mean) ** 2 / np.maximum(se, 1e-300) ** 2))
    return Pooled(mean, max(block, scatter), block, scatter, float(chi2.sf(stat, m.size - 1)))


def compare_means(value: float, sem: float, reference: float, sem_reference: float,
                  tolerance: float) -> dict:
    """Whether a mean lies within ``tolerance`` (relative) of a reference, with both errors.

    The relative difference d = value / reference - 1 has the standard error s (both errors
    combined). ``verdict``: "within" (resolved) needs |d| + 2 s < tolerance, "differs"
    |d| - 2 s > tolerance; anything else is "not resolved", with ``window_factor`` the
    factor on both averaging windows that would resolve it were d to stay as it is (errors
    falling as 1/sqrt(window)). ``verdict_text`` words the verdict for a report."""
    d = value / reference - 1.0
    s = abs(value / reference) * float(np.hypot(sem / value, sem_reference / reference))
    verdict = ("within" if abs(d) + 2 * s < tolerance else
               "differs" if abs(d) - 2 * s > tolerance else "not resolved")
    pct = f"{100 * tolerance:g} %"
    text = {"within": f"within {pct}, resolved", "differs": f"differs by more than {pct}",
            "not resolved": "not resolved"}[verdict]
    out = {"relative_difference": float(d), "relative_se": s, "verdict": verdict,
           "verdict_text": text}
    if verdict == "not resolved" and abs(d) < tolerance:
        out["window_factor"] = float((2 * s / (tolerance - abs(d))) ** 2)
    return out
