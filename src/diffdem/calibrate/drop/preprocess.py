"""From a raw sensor record to what the fit needs (host side, numpy).

* baseline and noise: the median and MAD of the whole record (contacts are a tiny fraction of
  it), then refined as the mean and standard deviation of the quiet samples outside the impact
  windows. The noise level sigma is what the uncertainty of e is scaled by.
* impact detection: the baseline-corrected force is smoothed by a boxcar about half a contact
  long (so that under-sampled and weak rebounds still stand out), and runs above 6 sigma of the
  smoothed signal are impacts; runs closer than a few contact times are merged.
* windows: a fixed half-width around each impact peak, wide enough for the slowest contact,
  with the record's own samples in them (the fit compares simulated and measured force at those
  time stamps, so an under-sampled peak is compared with the simulation sampled the same way).
* sanity: the first peak is compared with what this ball can produce from this height; a
  record far below or above that is reported as a probable unit or column error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diffdem.errors import InputError
from diffdem.records import Record

#: detection threshold in units of the smoothed signal's noise
DETECT_SIGMA = 6.0


@dataclass(frozen=True)
class Impact:
    peak_time: float  # s, record clock: time of the largest sample
    peak_force: float  # N, largest baseline-corrected sample
    start: float  # s, first/last sample of the run above the threshold (smoothed signal)
    end: float


@dataclass(frozen=True)
class Prepared:
    """A record ready to fit: windows padded to a common length, features, noise."""

    source: str
    sample_interval: float  # s (median)
    baseline: float  # N
    sigma: float  # N, noise standard deviation estimated from the quiet samples
    n_quiet: int
    impacts: tuple[Impact, ...]
    t_ref: float  # s, record time of the first impact peak; windows are stored relative to it
    times: np.ndarray  # (K, L) s relative to t_ref
    values: np.ndarray  # (K, L) N, raw force (offset included)
    mask: np.ndarray  # (K, L) 1.0 for real samples, 0.0 for padding
    centroid: np.ndarray  # (K,) s relative to t_ref, force centroid of each pulse
    centroid_sigma: np.ndarray  # (K,) s
    impulse: np.ndarray  # (K,) N s
    impulse_sigma: np.ndarray  # (K,) N s
    half_width: np.ndarray  # (K,) s, window half-widths
    found: int  # impacts detected in the whole record (>= K)


def robust_level(force: np.ndarray) -> tuple[float, float]:
    """(median, 1.4826 MAD): baseline and noise of a record dominated by quiet samples."""
    med = float(np.median(force))
    mad = float(np.median(np.abs(force - med)))
    return med, 1.4826 * mad


def _runs(above: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [i, j] (inclusive) of consecutive True values."""
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def detect_impacts(time, signal, sigma, contact_time) -> list[Impact]:
    """Impacts in a baseline-corrected record (see module docstring)."""
    dt = float(np.median(np.diff(time)))
    width = max(1, int(round(0.5 * contact_time / dt)))
    smooth = np.convolve(signal, np.ones(width) / width, mode="same") if width > 1 else signal
    threshold = DETECT_SIGMA * sigma / math.sqrt(width)
    runs = _runs(smooth > threshold)
    merge_gap = 5.0 * contact_time + 2 * width * dt
    merged: list[list[int]] = []
    for i, j in runs:
        if merged and time[i] - time[merged[-1][1]] < merge_gap:
            merged[-1][1] = j
        else:
            merged.append([i, j])
    impacts = []
    for i, j in merged:
        lo, hi = max(0, i - width), min(len(signal), j + width + 1)
        k = lo + int(np.argmax(signal[lo:hi]))
        impacts.append(Impact(float(time[k]), float(signal[k]), float(time[i]), float(time[j])))
    return impacts


def prepare(record: Record, impacts: int, contact_time: float, peak_range: tuple[float, float],
            ) -> Prepared:
    """Detect ``impacts`` impacts and cut windows; InputError if the record cannot be fitted.

    ``contact_time`` (s) is the expected first-contact duration and ``peak_range`` (N) the
    first-impact peak force this ball can produce from its height (lowest, highest) under the
    allowed restitutions and height tolerance; both come from the config.
    """
    time, force = record.time, record.force
    dt = record.sample_interval
    base0, sig0 = robust_level(force)
    if not sig0 > 0:  # noise-free (synthetic) or quantised record: a tiny positive floor
        sig0 = max(1e-9, 1e-9 * float(np.max(np.abs(force - base0))))
    found = detect_impacts(time, force - base0, sig0, contact_time)
    lo_peak, hi_peak = peak_range
    if not found:
        raise InputError(f"{record.source}: no impact found: the force never rises "
                         f"{DETECT_SIGMA:g} sigma ({DETECT_SIGMA * sig0:.3g} N) above its "
                         "baseline, "
                         f"but this ball should peak at {lo_peak:.3g}-{hi_peak:.3g} N (wrong unit "
                         "or column?)")
    first = found[0].peak_force
    # an under-sampled peak reads low (two samples per contact can miss ~30 %): keep it generous
    if first < 0.25 * lo_peak:
        raise InputError(f"{record.source}: the first impact peaks at {first:.4g} N above "
                         f"baseline, far below the {lo_peak:.3g}-{hi_peak:.3g} N this ball can "
                         "produce from this height: wrong force unit (kN?) or wrong column?")
    if first > 3.0 * hi_peak:
        raise InputError(f"{record.source}: the first impact peaks at {first:.4g} N above "
                         f"baseline, far above the {lo_peak:.3g}-{hi_peak:.3g} N this ball can "
                         "produce from this height: wrong force unit (mN?) or wrong config?")
    if len(found) < impacts:
        raise InputError(f"{record.source}: found {len(found)} impact(s), {impacts} requested "
                         "(test.impacts): the record is too short, or later rebounds are lost in "
                         f"the noise (sigma = {sig0:.3g} N)")
    use = found[:impacts]
    # contact time grows as F^{-1/6} for slower impacts; 3x covers damping's lengthening
    half = np.array([3.0 * contact_time * max(1.0, first / max(imp.peak_force, 1e-300))
                     ** (1 / 6) + 3 * dt for imp in use])
    windows = [(np.searchsorted(time, imp.peak_time - w), np.searchsorted(time, imp.peak_time + w))
               for imp, w in zip(use, half, strict=True)]
    for k in range(impacts - 1):
        if windows[k][1] > windows[k + 1][0]:
            raise InputError(f"{record.source}: impacts {k + 1} and {k + 2} are too close "
                             "together to be separate rebounds of one drop")
    quiet = np.ones(time.shape, bool)
    for a, b in windows:
        quiet[a:b] = False
    # a ball resting or rolling at the end, or the release mechanism, would bias a plain mean:
    # only samples within 5 sigma of the robust level count as quiet
    quiet &= np.abs(force - base0) < 5 * sig0
    n_q = int(quiet.sum())
    baseline = float(np.mean(force[quiet])) if n_q > 10 else base0
    sigma = float(np.std(force[quiet])) if n_q > 10 else sig0
    sigma = max(sigma, 1e-9)
    t_ref = use[0].peak_time
    length = max(b - a for a, b in windows)
    K = impacts
    times, values, mask = np.zeros((K, length)), np.zeros((K, length)), np.zeros((K, length))
    cen, cen_s, imp, imp_s = (np.zeros(K) for _ in range(4))
    for k, ((a, b), ev) in enumerate(zip(windows, use, strict=True)):
        n = b - a
        t = time[a:b] - t_ref
        times[k, :n], values[k, :n], mask[k, :n] = t, force[a:b], 1.0
        times[k, n:] = t[-1]  # padding: repeated time, zero weight
        # features over the detected run widened by half a contact: noise outside would only
        # add scatter to the centroid of weak rebounds
        pad = 0.5 * contact_time + dt
        sel = (time[a:b] >= ev.start - pad) & (time[a:b] <= ev.end + pad)
        ts, fs = t[sel], force[a:b][sel] - baseline
        w = np.gradient(ts) if ts.size > 1 else np.array([dt])
        j = float(np.sum(fs * w))
        imp[k] = j
        c = float(np.sum(ts * fs * w) / j) if j > 0 else float(ev.peak_time - t_ref)
        cen[k] = c
        cen_s[k] = sigma * math.sqrt(float(np.sum(((ts - c) * w) ** 2))) / max(j, 1e-300) + dt / 4
        imp_s[k] = sigma * math.sqrt(float(np.sum(w**2))) + 0.05 * abs(j)
    return Prepared(record.source, dt, baseline, sigma, n_q, tuple(use), t_ref, times, values,
                    mask, cen, cen_s, imp, imp_s, half, len(found))


def pad_to(prep: Prepared, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window arrays padded to ``length`` samples (for batching records of different rates)."""
    K, L = prep.times.shape
    if length < L:
        raise ValueError("cannot pad to a shorter length")
    extra = length - L
    times = np.concatenate([prep.times, np.repeat(prep.times[:, -1:], extra, axis=1)], axis=1)
    values = np.concatenate([prep.values, np.zeros((K, extra))], axis=1)
    mask = np.concatenate([prep.mask, np.zeros((K, extra))], axis=1)
    return times, values, mask
