"""From a raw sensor record to what the fit needs (host side, numpy).

* baseline and noise: the median and MAD of the whole record (contacts are a tiny fraction of
  it), then refined as the mean and standard deviation of the quiet samples outside the impact
  windows. The noise level sigma is what the uncertainty of e is scaled by. A baseline that is
  not flat is modelled (:func:`fit_baseline`): a linear drift and mains hum (50 or 60 Hz, the
  frequency refined, with its 2nd and 3rd harmonics) are fitted by linear least squares to the
  quiet samples, kept where they are significant, and removed from the record before anything
  else sees it; the constant offset stays a nuisance parameter of the fit.
* sensor ringing: after the first impact's pulse, a damped sinusoid is fitted to the record
  (:func:`detect_ringing`); a significant one is the plate ringing on its sensor, whose
  frequency and decay start the mass-spring sensor model, and each window then runs on until
  the ringing has decayed into the noise.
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
from diffdem.io.records import Record

#: detection threshold in units of the smoothed signal's noise
DETECT_SIGMA = 6.0


@dataclass(frozen=True)
class Impact:
    peak_time: float  # s, record clock: time of the largest sample
    peak_force: float  # N, largest baseline-corrected sample
    start: float  # s, first/last sample of the run above the threshold (smoothed signal)
    end: float


@dataclass(frozen=True)
class Baseline:
    """The baseline removed from a record besides its constant offset (zeros: none found)."""

    t_mid: float  # s, record clock: the drift is d (t - t_mid)
    drift: float  # N/s
    drift_std: float
    hum_frequency: float  # Hz, 0.0 if no hum was found
    hum_amplitudes: tuple[float, ...]  # N, fundamental and harmonics
    delta_chi2: dict  # significance of each term kept or rejected (chi^2 units)
    hum_coefficients: tuple[float, ...] = ()  # N: cos, sin of each harmonic

    def value(self, time: np.ndarray) -> np.ndarray:
        """Drift plus hum (N) at record times ``time`` (the constant offset is not in it)."""
        hum = _hum_columns(time, self.hum_frequency, len(self.hum_amplitudes))
        return self.drift * (time - self.t_mid) + hum @ np.asarray(self.hum_coefficients)


@dataclass(frozen=True)
class Ringing:
    """A damped oscillation after the first pulse: f_d (Hz), decay rate (1/s), amplitude (N)."""

    found: bool
    frequency: float
    decay: float
    amplitude: float
    delta_chi2: float  # how much the oscillation lowers chi^2 of the post-pulse samples

    @property
    def damping_ratio(self) -> float:
        wd, lam = 2 * math.pi * self.frequency, self.decay
        return lam / math.hypot(wd, lam)

    @property
    def natural_frequency(self) -> float:
        return math.hypot(2 * math.pi * self.frequency, self.decay) / (2 * math.pi)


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
    baseline_model: Baseline | None = None
    ringing: Ringing | None = None
    tail: np.ndarray | None = None  # (K,) s the windows run on after peak + half_width
    next_peak_time: float | None = None  # s, record clock: the (K+1)-th impact, if found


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


#: mains frequencies looked for, and how far from nominal (Hz) the hum's frequency is searched
MAINS = (50.0, 60.0)
MAINS_SEARCH = 1.0
HUM_HARMONICS = 3
SEARCH_RATE = 5e3  # Hz, sampling of the hum's frequency search
FREQUENCY_STEP = 0.05  # Hz, its grid
#: a baseline term (or the ringing) is kept when it lowers chi^2 by more than this
SIGNIFICANT = 50.0


def _hum_columns(time, f, harmonics):
    cols = []
    for k in range(1, harmonics + 1):
        w = 2 * math.pi * k * f * time
        cols += [np.cos(w), np.sin(w)]
    return np.stack(cols, axis=1) if cols else np.zeros((time.size, 0))


def _rss(x, y):
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    r = y - x @ coef
    return float(r @ r), coef


def fit_baseline(time: np.ndarray, force: np.ndarray, quiet: np.ndarray, sigma: float,
                 ) -> Baseline:
    """Drift and mains hum of the quiet samples (see the module docstring); offset left out."""
    t, y = time[quiet], force[quiet]
    t_mid = float(0.5 * (time[0] + time[-1]))
    one = np.ones((t.size, 1))
    ramp = (t - t_mid)[:, None]
    rss0, _ = _rss(one, y)
    rss_d, coef_d = _rss(np.hstack([one, ramp]), y)
    d_chi2 = {"drift": (rss0 - rss_d) / sigma**2}
    keep_drift = d_chi2["drift"] > SIGNIFICANT
    base = np.hstack([one, ramp]) if keep_drift else one
    rss_b = rss_d if keep_drift else rss0
    f_best = 0.0
    if t[-1] - t[0] > 2.0 / min(MAINS):  # at least two cycles to tell hum from drift
        # the frequency is searched on block means of the quiet samples (a few kHz is plenty
        # for mains harmonics, and averaging keeps their information), then refined on all of
        # them by a parabola through three neighbouring frequencies
        n = max(1, int(t.size / (SEARCH_RATE * (t[-1] - t[0]))))
        m = t.size // n
        ts, ys = (a[: m * n].reshape(m, n).mean(axis=1) for a in (t, y))
        bs = base[: m * n].reshape(m, n, -1).mean(axis=1)
        best = (math.inf, 0.0)
        for f0 in MAINS:
            for f in np.arange(f0 - MAINS_SEARCH, f0 + MAINS_SEARCH + 1e-9, FREQUENCY_STEP):
                rss, _ = _rss(np.hstack([bs, _hum_columns(ts, f, HUM_HARMONICS)]), ys)
                best = min(best, (rss, float(f)))
        f_best = best[1]

    def rss_at(f):
        return _rss(np.hstack([base, _hum_columns(t, f, HUM_HARMONICS)]), y)[0]

    rss_h = rss_b
    if f_best:
        r = [rss_at(f_best + k * FREQUENCY_STEP) for k in (-1, 0, 1)]
        curv = r[0] - 2 * r[1] + r[2]
        if curv > 0:
            f_best += FREQUENCY_STEP * float(np.clip(0.5 * (r[0] - r[2]) / curv, -1.0, 1.0))
        rss_h = rss_at(f_best)
    d_chi2["hum"] = (rss_b - rss_h) / sigma**2
    keep_hum = f_best > 0 and d_chi2["hum"] > SIGNIFICANT
    f_hum = f_best if keep_hum else 0.0
    x = np.hstack([base, _hum_columns(t, f_hum, HUM_HARMONICS if keep_hum else 0)])
    rss, coef = _rss(x, y)
    drift = float(coef[1]) if keep_drift else 0.0
    cov = np.linalg.inv(x.T @ x) * rss / max(t.size - x.shape[1], 1)
    drift_std = float(math.sqrt(cov[1, 1])) if keep_drift else 0.0
    hum = coef[base.shape[1]:]
    amps = tuple(float(math.hypot(hum[2 * k], hum[2 * k + 1])) for k in range(hum.size // 2))
    return Baseline(t_mid, drift, drift_std, f_hum, amps, d_chi2,
                    tuple(float(c) for c in hum))


def detect_ringing(time, signal, sigma, start: float, stop: float) -> Ringing:
    """A damped sinusoid A e^{-λτ} cos(2π f τ + φ) in ``signal`` over [start, stop) (s)."""
    from scipy.optimize import least_squares

    sel = (time >= start) & (time < stop)
    t, y = time[sel] - start, signal[sel]
    none = Ringing(False, 0.0, 0.0, 0.0, 0.0)
    if t.size < 16:
        return none
    dt = float(np.median(np.diff(t)))
    spec = np.abs(np.fft.rfft(y * np.hanning(y.size)))
    freqs = np.fft.rfftfreq(y.size, dt)
    k = 1 + int(np.argmax(spec[1:]))
    amp0 = float(np.max(np.abs(y[: max(8, y.size // 10)])))
    lam0 = 3.0 / max(t[-1], dt)

    def model(q):
        a, lam, f, ph = q
        return a * np.exp(-lam * t) * np.cos(2 * math.pi * f * t + ph)

    best = None
    for ph in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi):
        sol = least_squares(lambda q: (model(q) - y) / sigma, [amp0, lam0, freqs[k], ph],
                            bounds=([0.0, 0.0, 0.5 * freqs[k], -10.0],
                                    [np.inf, np.inf, 1.5 * freqs[k] + 1.0, 10.0]))
        if best is None or sol.cost < best.cost:
            best = sol
    d_chi2 = float((y @ y) / sigma**2 - 2.0 * best.cost)
    a, lam, f, _ = best.x
    found = d_chi2 > SIGNIFICANT and a > 5.0 * sigma and f > 2.0 / max(t[-1], dt)
    return Ringing(bool(found), float(f), float(lam), float(a), d_chi2)


def _robust_baseline(time, force, sig0) -> Baseline:
    """The baseline from all samples but the outliers (impacts), clipped twice at 5 sigma."""
    quiet = np.ones(time.shape, bool)
    level, sig = robust_level(force)
    model = None
    for _ in range(2):
        quiet = np.abs(force - level - (0 if model is None else model.value(time))) < 5 * sig
        model = fit_baseline(time, force, quiet, sig)
        resid = force - model.value(time)
        level, sig = robust_level(resid)
        sig = max(sig, sig0 * 1e-3, 1e-12)
    return model


def prepare(record: Record, impacts: int, contact_time: float, peak_range: tuple[float, float],
            ) -> Prepared:
    """Detect ``impacts`` impacts and cut windows; InputError if the record cannot be fitted.

    ``contact_time`` (s) is the expected first-contact duration and ``peak_range`` (N) the
    first-impact peak force this ball can produce from its height (lowest, highest) under the
    allowed restitutions and height tolerance; both come from the config.
    """
    time, raw = record.time, record.force
    dt = record.sample_interval
    base0, sig0 = robust_level(raw)
    if not sig0 > 0:  # noise-free (synthetic) or quantised record: a tiny positive floor
        sig0 = max(1e-9, 1e-9 * float(np.max(np.abs(raw - base0))))
    force = raw
    if sig0 > 1e-9:  # drift and hum (a noise-free record has neither)
        model0 = _robust_baseline(time, raw, sig0)
        force = raw - model0.value(time)
        base0, sig0 = robust_level(force)
        sig0 = max(sig0, 1e-9)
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
    # ringing after the first pulse (from a contact time after its peak to the next impact)
    ring_stop = (found[1].peak_time - half[0] if len(found) > 1
                 else found[0].peak_time + 5e-3)
    ringing = detect_ringing(time, force - base0, sig0, found[0].peak_time + contact_time,
                             min(ring_stop, found[0].peak_time + 5e-3))
    tail = np.zeros(impacts)
    if ringing.found:
        # each window runs on until the ringing has decayed to half the noise
        for k, imp in enumerate(use):
            amp = ringing.amplitude * imp.peak_force / max(first, 1e-300)
            tail[k] = math.log(max(amp / (0.5 * sig0), 1.0)) / max(ringing.decay, 1e-300)
            nxt = found[k + 1].peak_time - half[min(k + 1, impacts - 1)] if k + 1 < len(
                found) else time[-1]
            tail[k] = max(0.0, min(tail[k], nxt - imp.peak_time - half[k] - 2 * dt))
    windows = [(np.searchsorted(time, imp.peak_time - w),
                np.searchsorted(time, imp.peak_time + w + tk))
               for imp, w, tk in zip(use, half, tail, strict=True)]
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
    baseline_model = None
    if sig0 > 1e-9 and quiet.sum() > 100:  # drift and hum from the quiet samples of the raw record
        baseline_model = fit_baseline(time, raw, quiet, sig0)
        force = raw - baseline_model.value(time)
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
        # add scatter to the centroid of weak rebounds. With ringing, over the whole window: a
        # sensor keeps the impulse and the centroid of the contact force, but only over all of
        # its ringing (the fit then compares them with the contact force's)
        pad = 0.5 * contact_time + dt
        sel = (time[a:b] >= ev.start - pad) & (time[a:b] <= ev.end + pad)
        if ringing.found:
            sel = np.ones(b - a, bool)
        ts, fs = t[sel], force[a:b][sel] - baseline
        w = np.gradient(ts) if ts.size > 1 else np.array([dt])
        j = float(np.sum(fs * w))
        imp[k] = j
        c = float(np.sum(ts * fs * w) / j) if j > 0 else float(ev.peak_time - t_ref)
        cen[k] = c
        cen_s[k] = sigma * math.sqrt(float(np.sum(((ts - c) * w) ** 2))) / max(j, 1e-300) + dt / 4
        imp_s[k] = sigma * math.sqrt(float(np.sum(w**2))) + 0.05 * abs(j)
    nxt = found[impacts].peak_time - t_ref if len(found) > impacts else None
    return Prepared(record.source, dt, baseline, sigma, n_q, tuple(use), t_ref, times, values,
                    mask, cen, cen_s, imp, imp_s, half, len(found), baseline_model, ringing,
                    tail, nxt)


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
