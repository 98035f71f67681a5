"""The bowl's mean force on the rod as a calibration experiment.

A bowl run's mean F_n is an average over a chaotic flow: its derivative along one trajectory
grows without bound with the window (benchmarks/results/gradient_horizon_cpu.md), and a
truncated-window derivative misses the bed's slow response for some parameters
(calibration/bowl_sensitivity/). What the mean does depend on is measured here from
independent runs: a line F_n(theta) = a + b (theta - theta_0) is fitted by weighted least
squares to runs at several values of one parameter theta (each run with its block-averaged
standard error), with theta_0 the scene's configured value. :func:`bowl_experiment` then
compares it with a measured mean:

    residuals = [(F_measured - a - b (theta - theta_0)) / sigma_measured,
                 L^-1 ((a, b) - (a_hat, b_hat))]

with a and b nuisances whose prior is the line's fit (covariance L L^T), so the fitted theta's
error bar carries the runs' statistical error as well as the measurement's. One mean fixes one
parameter; :func:`checks` says when it does not (a slope not resolved from zero, runs not on a
line, a value extrapolated beyond them), which a fit reports instead of a value.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from scipy import stats

from diffdem.calibrate.experiment import Experiment
from diffdem.calibrate.least_squares import Interval, Scaled, Shifted
from diffdem.errors import InputError, plain

#: a fitted value this far (in units of the runs' span) outside the runs is an extrapolation
EXTRAPOLATION = 0.25
#: the slope is resolved when it is this many standard errors from zero
RESOLVED_SIGMAS = 2.0
#: runs whose scatter about the line has a chi^2 p-value below this are not on a line
LINEARITY_P = 0.01


class Run(NamedTuple):
    value: float  # the parameter's value in this run
    F_n: float  # mean F_n over the window (N)
    sem: float  # its standard error (N)
    source: str  # where it came from (a file)


class Response(NamedTuple):
    """The line through the runs: F_n = coef[0] + coef[1] (value - centre)."""

    parameter: str
    centre: float
    coef: np.ndarray  # (2,) a [N], b [N per unit of the parameter]
    cov: np.ndarray  # (2, 2)
    chi2: float  # the runs' scatter about the line (dof = len(runs) - 2)
    dof: int
    lo: float  # the range of the runs' values
    hi: float
    runs: tuple

    @property
    def slope_std(self) -> float:
        return math.sqrt(self.cov[1, 1])

    @property
    def linearity_p(self) -> float | None:
        return None if self.dof < 1 else float(stats.chi2.sf(self.chi2, self.dof))

    def predict(self, value: float) -> tuple[float, float]:
        """F_n and its standard error on the line at ``value``."""
        g = np.array([1.0, value - self.centre])
        return float(g @ self.coef), float(math.sqrt(g @ self.cov @ g))


def response(parameter: str, centre: float, runs) -> Response:
    """Weighted least-squares line through ``runs`` (at least two distinct values)."""
    runs = tuple(runs)
    values = np.array([r.value for r in runs], float)
    if len(set(values.tolist())) < 2:
        got = ", ".join(plain(v) for v in values) or "none"
        raise InputError(f"the bowl response in {parameter} needs runs at two or more "
                         f"distinct values (bowl.values and bowl.extra_runs), got {got}")
    for r in runs:
        if not (r.sem > 0 and math.isfinite(r.F_n)):
            raise InputError(f"{r.source}: its mean F_n ({plain(r.F_n)} N) or standard error "
                             f"({plain(r.sem)} N) cannot be used")
    w = np.array([1.0 / r.sem for r in runs])
    a = np.column_stack([np.ones_like(values), values - centre]) * w[:, None]
    y = np.array([r.F_n for r in runs]) * w
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    cov = np.linalg.inv(a.T @ a)
    chi2 = float(np.sum((y - a @ coef) ** 2))
    return Response(parameter, float(centre), coef, cov, chi2, len(runs) - 2,
                    float(values.min()), float(values.max()), runs)


def bound(key, centre: float, span: float):
    """The map keeping a bowl parameter inside its TOML bounds (``key``: its schema Key)."""
    if key.lo is not None and key.hi is not None:
        return Interval(key.lo, key.hi)
    if key.lo == 0.0:
        return Scaled(centre if centre > 0 else span, 1.0)
    return Shifted(centre, span)


def bowl_experiment(name: str, resp: Response, measured: float, sigma: float,
                    parameter_bound) -> Experiment:
    """The measured mean F_n against the response line (its a and b nuisances)."""
    chol = np.linalg.cholesky(resp.cov)
    a_hat, b_hat = (float(c) for c in resp.coef)
    p = resp.parameter

    def residuals(th):
        data = (measured - th["F_n_at_centre_N"] - th["slope"] * (th[p] - resp.centre)) / sigma
        prior = jsl.solve_triangular(jnp.asarray(chol), jnp.stack(
            [th["F_n_at_centre_N"] - a_hat, th["slope"] - b_hat]), lower=True)
        return jnp.concatenate([jnp.atleast_1d(data), prior])

    bounds = {p: parameter_bound,
              "F_n_at_centre_N": Shifted(a_hat, math.sqrt(resp.cov[0, 0])),
              "slope": Shifted(b_hat, math.sqrt(resp.cov[1, 1]))}
    start = {p: resp.centre, "F_n_at_centre_N": a_hat, "slope": b_hat}
    return Experiment(name, bounds, start, residuals, frozenset({p}))


def levelled_off(resp: Response, measured: float) -> tuple | None:
    """``measured`` lies beyond every run's mean F_n, and the run nearest it differs from each
    of its neighbours (in the parameter) by no more than RESOLVED_SIGMAS combined standard
    errors: the force has levelled off where it comes closest, so no value of the parameter
    near the runs reaches the measurement. The nearest run and its neighbours' values, or
    None."""
    runs = sorted(resp.runs, key=lambda r: r.value)
    forces = [r.F_n for r in runs]
    if min(forces) <= measured <= max(forces):
        return None
    k = min(range(len(runs)), key=lambda i: abs(runs[i].F_n - measured))
    near = [runs[j] for j in (k - 1, k + 1) if 0 <= j < len(runs)]
    if all(abs(r.F_n - runs[k].F_n) <= RESOLVED_SIGMAS * math.hypot(r.sem, runs[k].sem)
           for r in near):
        return runs[k], [r.value for r in near]
    return None


def checks(resp: Response, value: float, measured: float | None = None,
           sigma: float | None = None) -> dict[str, bool]:
    """Why a fitted ``value`` of the response's parameter is no result: reason -> applies
    (``measured``, ``sigma``: the measured mean F_n and its uncertainty, for the check that it
    lies beyond a levelled-off force)."""
    b, sb = float(resp.coef[1]), resp.slope_std
    span = resp.hi - resp.lo
    p_lin = resp.linearity_p
    flat = None if measured is None else levelled_off(resp, measured)
    flat_text = ""
    if flat is not None:
        gap = abs(measured - flat[0].F_n)
        d = None if sigma is None else gap / math.hypot(sigma, flat[0].sem)
        flat_text = (
            f"the measured mean ({measured:g} N) lies beyond every bowl run, and the run nearest "
            f"it ({resp.parameter} = {flat[0].value:g}, {flat[0].F_n:.3g} N) does not differ "
            f"from its neighbours ({', '.join(f'{v:g}' for v in flat[1])}) by more than "
            f"{RESOLVED_SIGMAS:g} combined standard errors: the force has levelled off there, "
            f"and no value of {resp.parameter} near the runs moves it towards the measurement, "
            "so more runs will not fix it"
            + ("" if d is None else
               f" (the measurement is {d:.2g} combined sigma beyond that run: "
               + ("within its error of the levelled-off force: it does not fix the parameter, "
                  "at most bounds it from one side)" if d < 1 else
                  "a gap in what the runs hold fixed, or in the measurement)")))
    return {
        (f"the bowl runs do not resolve dF_n/d{resp.parameter} from zero ({b:.3g} +/- "
         f"{sb:.2g} N per unit): the mean force does not fix {resp.parameter}; run longer "
         "(run.revolutions) or at values further apart"): abs(b) < RESOLVED_SIGMAS * sb,
        (f"the bowl runs are not on a line in {resp.parameter} (chi^2 p = "
         f"{p_lin if p_lin is None else f'{p_lin:.2g}'}): use values closer together"):
            p_lin is not None and p_lin < LINEARITY_P,
        (f"{resp.parameter} = {value:.4g} lies outside the bowl runs ({resp.lo:g} to "
         f"{resp.hi:g}): the line is extrapolated; add a run near it"):
            not (resp.lo - EXTRAPOLATION * span <= value <= resp.hi + EXTRAPOLATION * span),
        flat_text: flat is not None,
    }
