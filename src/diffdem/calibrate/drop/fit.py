"""Fitting e_n (and the nuisance parameters) to a prepared drop record, by gradients.

Two stages, both Levenberg-Marquardt (:mod:`diffdem.calibrate.lm`, an optax gradient
transformation with a fixed number of iterations and no data-dependent control flow), both
pure functions of array data so that one jitted function fits one record and its ``vmap`` fits
a batch at a fraction of the per-record cost:

1. *features*: the times between impact centroids and the impulses of the pulses, with e and
   the release height free (a soft prior keeps the height inside its tolerance). These are
   smooth and monotone in e over the whole range, so the fit gets into the right basin from any
   start in (0, 1), but they are biased by sampling and noise. It runs from the requested start
   and from the e of the first flight time (2 e v0 / g), and keeps the better.
2. *samples*: the measured force at the record's own time stamps in the windows around each
   impact against the simulated force at the same times (:func:`sample_force`), with nuisance
   parameters offset, time of the first impact, release height within its tolerance, and
   optionally a common factor on the elastic moduli (E_eq). Jacobians are forward mode (five
   tangents through the contact scan cost a few forwards; reverse mode through it costs ~70).
   This loss is not convex: each later pulse must overlap its measured one (a weak timing
   anchor, :func:`anchor_residuals`, pulls it back if not), the Tsuji force rises as t^{1/4}
   at onset so a sample crossed by a pulse edge adds a cusp, and with two impacts e and the
   height trade off along a long, narrow, curved valley. The stage therefore runs from five
   starts along that valley (:func:`_valley_starts`) and keeps the lowest loss.

Parametrisation: e = e_min + (1 - e_min) sigmoid(z_e) keeps e in (e_min, 1) (e_min of the
tension variant); h = h_0 + tol tanh(z_h) keeps the release height within its tolerance.

Uncertainty: residuals are scaled by the noise sigma estimated from the quiet samples, so the
Gauss-Newton matrix J^T J is the Fisher information and its inverse the covariance. If the fit
is worse than the noise (reduced chi^2 > 1: the model does not describe the data to the noise
level) the standard deviations are inflated by sqrt(chi^2_red) (Birge ratio). At high sampling
rates the statistical error can fall below the time-discretisation error of the simulated
contact; a few Levenberg-Marquardt steps with twice the contact resolution measure that error,
correct e by it, and add it to the reported standard deviation (``e_n_std_numerical``), at
least the change of the restitution each grid realises.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffdem import compilation
from diffdem.calibrate import lm
from diffdem.calibrate.drop.preprocess import Prepared, pad_to
from diffdem.calibrate.least_squares import (
    DECREMENT_TOL,
    Around,
    Interval,
    Log,
    Scaled,
    Shifted,
    covariance,
    newton_gain,
    standard_deviations,
)
from diffdem.restitution import min_restitution
from diffdem.scenes.drop import DropParams, DropSetup, sample_force, simulate_drop

#: names of the physical parameters theta, in order: those of every fit, then the slope of the
#: linear restitution law, then the sensor's (each group only where the options ask for it)
THETA = ("e_n", "drop_height", "first_impact_time", "offset", "modulus_factor")
SLOPE = ("restitution_slope",)
SENSOR = ("plate_mass", "sensor_stiffness", "sensor_damping_ratio")
SLOPE_UNIT = 0.1  # s/m, unit of the restitution-slope variable
SENSOR_UNIT = 0.5  # log-units of each sensor parameter per unit of its variable
#: a plate mass that neither the config nor the sensor's stiffness fixes gets a log-normal prior
#: of this factor (1 sigma) around its start: the record tells it only through the ball's
#: energy loss, and its uncertainty must reach e_n's error bar
MASS_PRIOR_FACTOR = 3.0
T_SCALE = 1e-6  # s, unit of the first-impact-time variable
E_SCALE = 0.1  # log-modulus per unit of its variable
#: release heights the sample stage starts from, in units of the height tolerance around the
#: feature optimum (see :func:`_valley_starts`)
START_HEIGHTS = (0.0, -0.5, 0.5, -0.9, 0.9)
__all__ = ["DECREMENT_TOL", "SENSOR", "SLOPE", "THETA", "FitData", "FitOptions", "FitOutput",
           "fit_data", "fit_many", "fit_one", "names", "options_for", "params_of_theta", "stack",
           "std_of", "unstack"]


@dataclass(frozen=True)
class FitOptions:
    """Static choices of a fit (hashable: they select a compiled function)."""

    impacts: int = 3
    tension: str = "allow"
    steps: int = 4000  # contact grid of the sample stage
    feature_steps: int = 1000  # contact grid of the feature stage (features are coarse anyway)
    feature_iterations: int = 30  # Levenberg-Marquardt iterations of the feature stage
    sample_iterations: int = 30  # ... and of the sample stage (per start)
    correction_iterations: int = 3  # ... on the grid twice as fine, from the optimum
    sensor: bool = False  # fit the mass-spring sensor model
    law: str = "constant"  # restitution law: "constant" or "linear"

    def setup(self, steps: int) -> DropSetup:
        return DropSetup(impacts=self.impacts, tension=self.tension, steps_per_contact=steps,
                         sensor=self.sensor, restitution_law=self.law)

    @property
    def iterations(self) -> int:
        return self.feature_iterations + self.sample_iterations


class FitData(NamedTuple):
    """Everything traced about one record (arrays; a leading axis batches records)."""

    params: DropParams  # the config's parameters (its restitution is not used)
    start: jnp.ndarray  # initial e
    height_tolerance: jnp.ndarray  # m
    fit_modulus: jnp.ndarray  # 1.0 to fit the modulus factor, 0.0 to keep it at 1
    times: jnp.ndarray  # (K, L) s relative to the first peak
    values: jnp.ndarray  # (K, L) N
    mask: jnp.ndarray  # (K, L)
    sigma: jnp.ndarray  # N
    baseline: jnp.ndarray  # N
    n_quiet: jnp.ndarray
    centroid: jnp.ndarray  # (K,)
    centroid_sigma: jnp.ndarray
    impulse: jnp.ndarray
    impulse_sigma: jnp.ndarray
    half_width: jnp.ndarray
    sensor_start: jnp.ndarray  # (3,) plate mass (kg), stiffness (N/m), damping ratio
    sensor_free: jnp.ndarray  # (3,) 1.0 where fitted
    mass_prior: jnp.ndarray  # 1.0: the plate mass has the log-normal prior MASS_PRIOR_FACTOR
    slope_start: jnp.ndarray  # s/m, the linear law's e_1 to start from (flight-time ratios)


def names(opts: FitOptions) -> tuple[str, ...]:
    """The named parameters theta of a fit with these options, in order."""
    return THETA + (SLOPE if opts.law == "linear" else ()) + (SENSOR if opts.sensor else ())


class FitOutput(NamedTuple):
    theta: jnp.ndarray  # (P,) after the fine-grid correction, P = len(names(opts))
    theta_coarse: jnp.ndarray  # (P,) optimum on the sample-stage grid
    cov: jnp.ndarray  # (P, P) covariance of theta (noise only, not Birge-scaled)
    free: jnp.ndarray  # (P,) which parameters were fitted
    chi2: jnp.ndarray
    dof: jnp.ndarray
    decrement: jnp.ndarray  # loss (chi^2/2 units) a Gauss-Newton step would still gain
    numerical_shift: jnp.ndarray  # (P,) numerical error estimate (fine-grid correction; for e
    # at least the change of the realised restitution between the grids)
    losses: jnp.ndarray  # (iterations,) loss per iteration: feature stage, then sample stage
    matched: jnp.ndarray  # (K,) simulated pulse lies within the measured window
    separated: jnp.ndarray  # (K,)
    sim_peak: jnp.ndarray  # (K,) N at the fitted parameters
    sim_impact_time: jnp.ndarray  # (K,) s relative to t_ref, contact onsets
    sim_centroid: jnp.ndarray  # (K,) s relative to t_ref
    sim_duration: jnp.ndarray  # (K,) s
    sim_samples: jnp.ndarray  # (K, L) N fitted force at the window times (offset included)
    converged: jnp.ndarray  # bool
    start_losses: jnp.ndarray  # (starts,) final sample-stage loss of each start (chi^2/2)
    sim_v_in: jnp.ndarray  # (K,) m/s, the ball's approach speeds at the fitted parameters
    sim_restitution: jnp.ndarray  # (K,) the ball's rebound ratios at the fitted parameters
    sim_material_restitution: jnp.ndarray  # (K,) the contact law's e at each impact
    sim_pulse_centroid: jnp.ndarray  # (K,) s, centroid of each contact force after its onset
    pulse_onset: jnp.ndarray  # (K,) s rel. t_ref: each measured pulse's onset (see fit_core)
    pulse_onset_sigma: jnp.ndarray  # (K,) s


def fit_data(prep: Prepared, params: DropParams, start: float, height_tolerance: float,
             fit_modulus: bool, length: int | None = None, sensor_start=(0.02, 1.26e9, 0.03),
             sensor_free=(0.0, 0.0, 0.0), mass_prior: bool = False,
             slope_start: float = 0.0) -> FitData:
    times, values, mask = pad_to(prep, length or prep.times.shape[1])
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return FitData(jax.tree_util.tree_map(f, params), f(start), f(height_tolerance),
                   f(1.0 if fit_modulus else 0.0), f(times), f(values), f(mask), f(prep.sigma),
                   f(prep.baseline), f(prep.n_quiet), f(prep.centroid), f(prep.centroid_sigma),
                   f(prep.impulse), f(prep.impulse_sigma), f(prep.half_width), f(sensor_start),
                   f(sensor_free), f(1.0 if mass_prior else 0.0), f(slope_start))


def _e_min(opts: FitOptions) -> float:
    return float(min_restitution(opts.tension))


def _sim_params(d: FitData, e, h, ef, extra: dict | None = None) -> DropParams:
    """DropParams at these values; ``extra`` holds the slope and sensor values being fitted
    (the sensor's start values where it has none)."""
    p = d.params
    extra = extra or {}
    m, k, z = (extra.get(n, d.sensor_start[i]) for i, n in enumerate(SENSOR))
    return p.replace(restitution=e, drop_height=h, youngs_modulus=p.youngs_modulus * ef,
                     plate_youngs_modulus=p.plate_youngs_modulus * ef,
                     restitution_slope=extra.get("restitution_slope", d.slope_start), plate_mass=m,
                     sensor_stiffness=k, sensor_damping_ratio=z)


def params_of_theta(theta, d: FitData, opts: FitOptions) -> DropParams:
    v = dict(zip(names(opts), theta, strict=True))
    return _sim_params(d, v["e_n"], v["drop_height"], v["modulus_factor"], v)


def _pulse_features(res):
    """Centroid offset from onset (s) and impulse (N s) of each simulated contact force (the
    sensor's force has both over all of its ringing: its transfer function is 1 + O(ω²))."""
    tau, f = res.grid_time, res.contact_force
    dtau = jnp.diff(tau, axis=1)
    impulse = jnp.sum(0.5 * (f[:, 1:] + f[:, :-1]) * dtau, axis=1)
    tf = tau * f
    cen = jnp.sum(0.5 * (tf[:, 1:] + tf[:, :-1]) * dtau, axis=1) / impulse
    return cen, impulse


def bounds(d: FitData, t1_0, lo, opts: FitOptions) -> dict:
    """The named parameters theta (in the order of :func:`names`) and the maps that bound them."""
    b = {"e_n": Interval(lo, 1.0),
         "drop_height": Around(d.params.drop_height, d.height_tolerance),
         "first_impact_time": Shifted(t1_0, T_SCALE),
         "offset": Shifted(d.baseline, d.sigma),
         "modulus_factor": Log(E_SCALE)}  # fixed at 1 (z = 0) unless d.fit_modulus
    if opts.law == "linear":
        b["restitution_slope"] = Shifted(d.slope_start, SLOPE_UNIT)
    if opts.sensor:
        for i, n in enumerate(SENSOR):
            b[n] = Scaled(d.sensor_start[i], SENSOR_UNIT)
    return b


# ---------------------------------------------------------------- stage 1: features
def _e_of(z, lo):
    return Interval(lo, 1.0).value(z)


def _z_of_e(e, lo):
    return Interval(lo, 1.0).z(e)


def feature_residuals(z, d: FitData, opts: FitOptions):
    """Residuals (in their sigmas) of the inter-impact times and impulses; z = (z_e, z_h)."""
    e = _e_of(z[0], _e_min(opts))
    h = Around(d.params.drop_height, d.height_tolerance).value(z[1])
    res = simulate_drop(_sim_params(d, e, h, 1.0), opts.setup(opts.feature_steps))
    # (the feature stage keeps the slope and the sensor at their starts)
    cen, impulse = _pulse_features(res)
    c = res.impact_time + cen
    rt = ((c[1:] - c[0]) - (d.centroid[1:] - d.centroid[0])) / jnp.sqrt(
        d.centroid_sigma[1:] ** 2 + d.centroid_sigma[0] ** 2)
    rj = (impulse - d.impulse) / d.impulse_sigma
    # a soft prior on the height variable as well (1 sigma at tanh(2) = 96 % of the tolerance):
    # where the features hardly tell height from e (two impacts), the bound alone lets one
    # Levenberg-Marquardt step throw the height into the flat, saturated edge of its tanh, from
    # where no later step (nor the sample stage) brings it back
    rh = 0.5 * z[1:2] * (d.height_tolerance > 0)
    return jnp.concatenate([rt, rj, rh]), (res, cen)


# ---------------------------------------------------------------- stage 2: samples
def sample_residuals(theta, d: FitData, opts: FitOptions, steps: int):
    """Scaled residuals of the windowed samples plus the offset prior from the quiet samples
    (and, with a sensor, the plate mass's prior where it has one)."""
    t1, off = theta[2], theta[3]
    res = simulate_drop(params_of_theta(theta, d, opts), opts.setup(steps))
    K, L = d.times.shape
    t_sim = d.times - t1 + res.impact_time[0]
    f = sample_force(res, t_sim.reshape(-1)).reshape(K, L)
    r = (d.values - off - f) / d.sigma * d.mask
    priors = [(off - d.baseline) / d.sigma * jnp.sqrt(d.n_quiet)]
    if opts.sensor:
        m = theta[names(opts).index("plate_mass")]
        priors.append(d.mass_prior * jnp.log(m / d.sensor_start[0]) / jnp.log(MASS_PRIOR_FACTOR))
    return jnp.concatenate([r.reshape(-1), jnp.stack(priors)]), (res, f + off)


#: width of the timing anchor in window half-widths (see :func:`anchor_residuals`)
ANCHOR_WIDTH = 0.125


def anchor_residuals(theta, res, d: FitData):
    """Soft anchor of each simulated pulse centroid to the measured one (record clock).

    The sample loss only sees a pulse while it overlaps its measured samples: a pulse pushed a
    contact duration away (e.g. a later rebound when e moves by 0.1 %) leaves a flat plateau and
    the fit a false minimum. The anchor (sigma = an eighth of the window half-width, about 0.4
    contact durations) pulls such a pulse back from anywhere; at the optimum, where the samples
    pin the timing to a small fraction of a sample interval, it weighs ~1e-4 of them: it steers
    the fit without biasing it. It is left out of chi^2 and of the covariance.
    """
    cen, _ = _pulse_features(res)
    sim = theta[2] + (res.impact_time - res.impact_time[0]) + cen
    return (sim - d.centroid) / (ANCHOR_WIDTH * d.half_width)


def _theta_of_z(z, d: FitData, t1_0, lo, opts: FitOptions):
    return jnp.stack([b.value(z[k]) for k, b in enumerate(bounds(d, t1_0, lo, opts).values())])


def _valley_starts(z1, d: FitData, lo, extra: int):
    """Sample-stage starts: heights across the tolerance, e keeping the first rebound speed.

    The time to the second impact fixes the first rebound speed v1 = e sqrt(2 g h) to ~1e-4,
    while e and h along it are told apart only by the pulse shapes: a long, narrow, curved
    valley (e = 0.3 at 250 kHz with two impacts: the loss changes by ~7 over 0.01 in e), along
    which a local method crawls. Starting on that curve at several heights puts one start near
    the optimum; every start keeps the pulses where the features put them.
    """
    tol = d.height_tolerance
    t0 = jnp.tanh(z1[1])
    h1 = d.params.drop_height + tol * t0
    e1 = _e_of(z1[0], lo)  # nominal: the realised restitution on the coarse feature grid differs
    # by ~1e-4, enough to move the second pulse by a third of its width
    rows = []
    for frac in START_HEIGHTS:
        t = jnp.clip(t0 + frac, -0.95, 0.95)
        h = d.params.drop_height + tol * t
        e = jnp.clip(e1 * jnp.sqrt(h1 / h), lo + 1e-4, 1.0 - 1e-4)
        z_h = jnp.where(tol > 0, jnp.arctanh(t), 0.0)
        rows.append(jnp.concatenate([jnp.stack([_z_of_e(e, lo), z_h, 0.0, 0.0, 0.0]),
                                     jnp.zeros(extra)]))
    rows[0] = jnp.concatenate([z1, jnp.zeros(3 + extra)])  # the feature optimum itself, exactly
    return jnp.stack(rows)


#: shifts tried by :func:`_best_shift`, over +- the first window's half-width
SHIFTS = 401


def _best_shift(res, t1_0, d: FitData):
    """The shift of the first simulated pulse that best matches the first measured window.

    With a sensor the measured centroid is taken over the whole ringing, where the noise of a
    long tail scatters it by microseconds: a start that far off the pulse costs the sample
    stage its basin. The simulated sensor force at the feature optimum, slid across the window,
    puts it back on the pulse.
    """
    shifts = jnp.linspace(-1.0, 1.0, SHIFTS) * d.half_width[0]
    meas = (d.values[0] - d.baseline) * d.mask[0]

    def misfit(sft):
        t_sim = d.times[0] - (t1_0 + sft) + res.impact_time[0]
        return jnp.sum((meas - sample_force(res, t_sim) * d.mask[0]) ** 2)

    return shifts[jnp.argmin(jax.vmap(misfit)(shifts))]


def _free(d: FitData, opts: FitOptions):
    base = jnp.stack([1.0, (d.height_tolerance > 0).astype(float), 1.0, 1.0, d.fit_modulus])
    parts = [base]
    if opts.law == "linear":
        parts.append(jnp.ones(1))
    if opts.sensor:
        parts.append(d.sensor_free)
    return jnp.concatenate(parts)


#: shifts of the matched filter per pass (a coarse pass over the window, a fine one around it)
MATCH_SHIFTS = 161


def _matched_centroids(d: FitData, opts: FitOptions, e0):
    """Pulse centroids (record clock) from onsets found by a matched filter, for sensor fits.

    Under a ringing sensor the measured centroid is taken over the whole ringing, where the
    noise of the long tail scatters it by microseconds; the flight times the feature stage reads
    from it are then off by enough to put a later simulated pulse a whole ringing period (25 µs
    at 40 kHz) from its measured one, a false minimum of the sample stage. Instead each window
    is matched against the simulated sensor pulse of its impact (at e0, the nominal height):
    the onset that maximises the normalised correlation, first over the window, then around
    the best coarse shift, locates each pulse to a small fraction of a sample; onset plus the
    simulated pulse's centroid replaces the measured centroid.
    """
    res = simulate_drop(_sim_params(d, e0, d.params.drop_height, 1.0),
                        opts.setup(opts.feature_steps))
    cen, _ = _pulse_features(res)
    K = d.times.shape[0]
    peaks = jnp.stack([d.times[k, jnp.argmax((d.values[k] - d.baseline) * d.mask[k]
                                              - 1e30 * (1.0 - d.mask[k]))] for k in range(K)])
    to_peak = jnp.take_along_axis(res.grid_time, jnp.argmax(res.force, axis=1)[:, None],
                                  axis=1)[:, 0]
    onsets, sigma = matched_onsets(res, d, d.baseline, peaks - to_peak, d.half_width)
    return onsets + cen, sigma


def matched_onsets(res, d: FitData, offset, centres, half):
    """Onset of each measured pulse (record clock) by a matched filter against the simulated
    pulse of its impact, searched over ``centres +- half`` then around the best shift; and its
    1-sigma from the noise (the Cramér-Rao bound of a known pulse's time shift,
    sigma / sqrt(sum f'(t_i)^2))."""

    def one(k):
        meas = (d.values[k] - offset) * d.mask[k]

        def pulse(s):
            return sample_force(res, d.times[k] - s + res.impact_time[k]) * d.mask[k]

        def score(s):  # positive correlation of the simulated pulse put at onset s, squared
            p = pulse(s)
            c = jnp.dot(meas, p)
            return c * jnp.abs(c) / jnp.maximum(jnp.dot(p, p), 1e-300)

        def best(centre, width):
            shifts = centre + jnp.linspace(-width, width, MATCH_SHIFTS)
            return shifts[jnp.argmax(jax.vmap(score)(shifts))]

        coarse = best(centres[k], half[k])
        s = best(coarse, 4.0 * half[k] / (MATCH_SHIFTS - 1))
        eps = 1e-3 * half[k] / MATCH_SHIFTS
        slope = (pulse(s + eps) - pulse(s - eps)) / (2.0 * eps)
        return s, d.sigma / jnp.sqrt(jnp.maximum(jnp.sum(slope**2), 1e-300))

    # one program for all impacts (vmapped over the impact index), not one copy per impact
    return jax.vmap(one)(jnp.arange(d.times.shape[0]))


def fit_core(d: FitData, opts: FitOptions) -> FitOutput:
    """Fit one record. Pure and jittable with ``opts`` static; vmap over ``d`` batches."""
    lo = _e_min(opts)
    setup = opts.setup(opts.steps)

    def e_flight(d):  # the e that the time to the second impact gives in free flight, 2 e v0/g
        v0 = jnp.sqrt(2.0 * d.params.gravity * d.params.drop_height)
        e = (d.params.gravity * (d.centroid[1] - d.centroid[0]) / (2.0 * v0)
             if d.centroid.shape[0] > 1 else d.start)
        return jnp.clip(e, lo + 1e-3, 1.0 - 1e-3)

    if opts.sensor:  # pulse timings from a matched filter (see _matched_centroids)
        cen, cen_s = _matched_centroids(d, opts, e_flight(d))
        d = d._replace(centroid=cen, centroid_sigma=cen_s)

    # stage 1: features, from the requested start and from the first flight's e (the better
    # of the two is kept: a far start costs iterations, not the answer)
    z_e0 = _z_of_e(jnp.clip(d.start, lo + 1e-6, 1.0 - 1e-6), lo)
    z_f = _z_of_e(e_flight(d), lo)
    free1 = jnp.stack([1.0, (d.height_tolerance > 0).astype(float)])
    z1s, loss1s = jax.vmap(lambda z: lm.minimize(lambda y: feature_residuals(y, d, opts)[0], z,
                                                 opts.feature_iterations, free1))(
        jnp.stack([jnp.stack([z_e0, 0.0]), jnp.stack([z_f, 0.0])]))
    pick = jnp.argmin(jnp.where(jnp.isfinite(loss1s[:, -1]), loss1s[:, -1], jnp.inf))
    z1, loss1 = z1s[pick], loss1s[pick]
    res1, cen1 = feature_residuals(z1, d, opts)[1]
    t1_0 = d.centroid[0] - cen1[0]  # onset of the first impact in the record clock
    if opts.sensor:
        t1_0 = t1_0 + _best_shift(res1, t1_0, d)
    free = _free(d, opts)
    n_par = free.shape[0]

    def r_of_z(z):
        theta = _theta_of_z(z, d, t1_0, lo, opts)
        r, (res, _) = sample_residuals(theta, d, opts, opts.steps)
        return jnp.concatenate([r, anchor_residuals(theta, res, d)])

    # stage 2: samples, from several starts along the valley of the feature optimum; the best
    z0 = _valley_starts(z1, d, lo, n_par - 5)
    zs, loss2s = jax.vmap(lambda z: lm.minimize(r_of_z, z, opts.sample_iterations, free))(z0)
    best = jnp.argmin(jnp.where(jnp.isfinite(loss2s[:, -1]), loss2s[:, -1], jnp.inf))
    z, loss2 = zs[best], loss2s[best]
    losses = [loss1, loss2]

    # convergence: the loss a Gauss-Newton step from the optimum would still gain (measured:
    # the interpolated contact grids make the loss piecewise smooth at the 1e-10 level)
    decrement = newton_gain(r_of_z, z, free)

    # uncertainty and the discretisation correction, on a grid twice as fine
    theta_c = _theta_of_z(z, d, t1_0, lo, opts)
    scale = jnp.stack([jnp.asarray(b.scale(), float)
                       for b in bounds(d, t1_0, lo, opts).values()])

    def r_fine(delta):
        return sample_residuals(theta_c + scale * delta, d, opts, 2 * opts.steps)[0]

    # a few Levenberg-Marquardt steps on the fine grid, from the coarse optimum: the shift is
    # the discretisation error the fit can see. (A plain Gauss-Newton step is not enough: a
    # sample a few ns from a pulse edge sits on the t^{1/4} cusp of the Tsuji force, and the
    # finer grid moves the edge by ns; the linearised step then jumps far along a flat valley.)
    h_lo = d.params.drop_height - d.height_tolerance
    h_hi = d.params.drop_height + d.height_tolerance
    delta, _ = lm.minimize(r_fine, jnp.zeros(n_par), opts.correction_iterations, free)
    theta = theta_c + scale * delta
    theta = theta.at[1].set(jnp.clip(theta[1], h_lo, h_hi))
    shift = theta - theta_c  # the correction applied; its size also serves as an error estimate
    cov = covariance(jax.jacfwd(r_fine)((theta - theta_c) / scale), free, scale)

    r_final, (res, fitted) = sample_residuals(theta, d, opts, 2 * opts.steps)
    # the shift above sees only what the fit can tell apart; the restitution each grid actually
    # realises per impact shows the integrator's error directly (it is not monotone in the
    # grid for the tension-allowed variant), so the larger of the two is kept
    res_c = simulate_drop(params_of_theta(theta, d, opts), setup)
    realised = jnp.max(jnp.abs(res_c.restitution - res.restitution))
    shift = shift.at[0].set(jnp.where(shift[0] < 0, -1.0, 1.0) * jnp.maximum(jnp.abs(shift[0]),
                                                                         realised))
    chi2 = jnp.sum(r_final**2)
    # the offset's prior counts as a datum, and so does the plate mass's where it has one
    n_prior = 1.0 + (d.mass_prior if opts.sensor else 0.0)
    dof = jnp.sum(d.mask) + n_prior - jnp.sum(free)
    cen, _ = _pulse_features(res)
    K = d.times.shape[0]
    onset = res.impact_time - res.impact_time[0] + theta[2]
    centroid = onset + cen
    # each measured pulse's own onset, for its own restitution (the flights around it): the
    # measured centroid less the fitted pulse's, or under a sensor (whose measured centroid
    # the ringing's noise scatters) a matched filter against the fitted sensor pulse
    if opts.sensor:
        pulse_onset, pulse_onset_sigma = matched_onsets(res, d, theta[3], onset,
                                                        0.1 * d.half_width)
    else:
        pulse_onset, pulse_onset_sigma = d.centroid - cen, d.centroid_sigma
    # the simulated peak must fall where the measured one is (a centroid would do too, but the
    # tensile lobe of strongly damped contacts makes it a poor marker)
    k_peak = jnp.argmax(res.force, axis=1)
    sim_peak_time = onset + jnp.take_along_axis(res.grid_time, k_peak[:, None], axis=1)[:, 0]
    meas_peak_time = d.times[jnp.arange(K), jnp.argmax(d.values * d.mask - 1e30 * (1 - d.mask),
                                                       axis=1)]
    matched = jnp.abs(sim_peak_time - meas_peak_time) < 0.5 * d.half_width
    e = theta[0]
    chi2_red = chi2 / dof
    converged = (jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(cov))
                 & (decrement < DECREMENT_TOL * jnp.maximum(1.0, chi2_red))
                 & jnp.all(matched) & jnp.all(res.separated)
                 & (e > lo + 1e-6) & (e < 1.0 - 1e-6))
    return FitOutput(theta, theta_c, cov, free, chi2, dof, decrement, shift,
                     jnp.concatenate(losses), matched, res.separated, res.peak_force, onset,
                     centroid, res.contact_duration, fitted * d.mask, converged,
                     loss2s[:, -1], res.v_in, res.restitution, res.material_restitution, cen,
                     pulse_onset, pulse_onset_sigma)


fit_one = compilation.jit(fit_core, compilation.FIT_OPTIONS, static_argnums=1)
fit_many = compilation.jit(jax.vmap(fit_core, in_axes=(0, None)), compilation.FIT_OPTIONS,
                           static_argnums=1)


def stack(datas: list[FitData]) -> FitData:
    """Stack records (same impacts, same window length) along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *datas)


def unstack(out, i: int):
    return jax.tree_util.tree_map(lambda x: x[i], out)


# ---------------------------------------------------------------- host-side summary
def std_of(out: FitOutput) -> dict[str, float]:
    """1-sigma of each fitted parameter: noise (Birge-scaled) and numerical parts combined."""
    return standard_deviations(out.cov, out.chi2, out.dof, out.free,
                               out.numerical_shift)._asdict()


def options_for(impacts: int, tension: str, max_iterations: int | None = None,
                steps: int | None = None) -> FitOptions:
    opts = FitOptions(impacts=impacts, tension=tension)
    if steps is not None:
        opts = replace(opts, steps=steps)
    if max_iterations is not None:
        # split the budget like the defaults: half for the (cheap) features, half for the samples
        feat = max(10, max_iterations // 2)
        opts = replace(opts, feature_iterations=feat,
                       sample_iterations=max(10, max_iterations - feat))
    return opts
