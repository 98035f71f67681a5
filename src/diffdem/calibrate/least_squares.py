"""Weighted least squares for calibration, independent of any experiment.

What every fit here shares, written once: named parameters kept inside their bounds by smooth
maps from unconstrained variables (:class:`Interval`, :class:`Around`, :class:`Shifted`,
:class:`Log`, :class:`Scaled`), the Gauss-Newton matrix of the free parameters, the gain a
further Gauss-Newton step would still make (the convergence test), the covariance of the
named parameters, the Birge-scaled standard deviations, and the verdict. :func:`fit` puts
them together for any residual function of a dict of named parameters; the drop-test fit
(:mod:`diffdem.calibrate.drop`) uses the same pieces inside its multi-start stages.

Residuals are (data - model) / sigma, so 1/2 sum r^2 is the negative log-likelihood and
(J^T J)^-1 the covariance. A model that misfits (reduced chi^2 > 1) has its standard deviations
inflated by sqrt(chi^2_red) (the Birge ratio): the error bar then covers what the model cannot
describe, and above ``max_chi2_red`` the verdict is that no value is reported at all.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.calibrate import lm

#: converged when a Gauss-Newton step would still gain less than this (chi^2 / 2 units, scaled
#: by chi^2_red when above 1): the optimum then lies within ~0.3 sigma in every direction
DECREMENT_TOL = 0.05


# ---------------------------------------------------------------- bounded parameters
class Interval(NamedTuple):
    """lo < value < hi: value = lo + (hi - lo) sigmoid(z)."""

    lo: float
    hi: float = 1.0

    def value(self, z):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(z)

    def z(self, value):
        x = (value - self.lo) / (self.hi - self.lo)
        return jnp.log(x) - jnp.log1p(-x)

    def scale(self):  # value units per unit of z near the middle (for covariance scaling only)
        return 1.0


class Around(NamedTuple):
    """|value - centre| < half_width: value = centre + half_width tanh(z) (0: fixed)."""

    centre: float
    half_width: float

    def value(self, z):
        return self.centre + self.half_width * jnp.tanh(z)

    def z(self, value):
        t = (value - self.centre) / jnp.where(self.half_width > 0, self.half_width, 1.0)
        return jnp.where(self.half_width > 0, jnp.arctanh(t), 0.0)

    def scale(self):
        return jnp.maximum(self.half_width, 1e-9)


class Shifted(NamedTuple):
    """Unbounded: value = centre + unit z (``unit`` sets the variable's natural size)."""

    centre: float
    unit: float

    def value(self, z):
        return self.centre + self.unit * z

    def z(self, value):
        return (value - self.centre) / self.unit

    def scale(self):
        return self.unit


class Log(NamedTuple):
    """value > 0: value = exp(unit z) (a factor around 1)."""

    unit: float

    def value(self, z):
        return jnp.exp(self.unit * z)

    def z(self, value):
        return jnp.log(value) / self.unit

    def scale(self):
        return self.unit


class Scaled(NamedTuple):
    """value > 0 around a start: value = centre exp(unit z)."""

    centre: float
    unit: float

    def value(self, z):
        return self.centre * jnp.exp(self.unit * z)

    def z(self, value):
        return jnp.log(value / self.centre) / self.unit

    def scale(self):
        return self.centre * self.unit


Bounds = Mapping[str, NamedTuple]


def values_of(z: Mapping, bounds: Bounds) -> dict:
    """Named parameter values from their unconstrained variables."""
    return {k: bounds[k].value(z[k]) for k in bounds}


def z_of(values: Mapping, bounds: Bounds) -> dict:
    return {k: bounds[k].z(values[k]) for k in bounds}


# ---------------------------------------------------------------- curvature and convergence
def gauss_newton_matrix(jac, free):
    """J^T J restricted to the free parameters (identity on the fixed ones)."""
    h = jac.T @ jac
    h = h * free[:, None] * free[None, :] + jnp.diag(1.0 - free)
    # a hair of Levenberg damping keeps the Cholesky factor finite if a direction is flat
    return h + 1e-12 * jnp.trace(h) / h.shape[0] * jnp.eye(h.shape[0])


def newton_gain(residual_fn: Callable, z, free):
    """Loss (chi^2/2 units) a Gauss-Newton step from ``z`` would still gain, measured (>= 0).

    The Newton decrement g^T H^-1 g / 2 predicts it for a smooth loss; a loss built on
    interpolated grids is only piecewise smooth, so the gain is evaluated, not predicted. The
    gradient comes from the forward-mode Jacobian, without a reverse pass.
    """
    r, jac = lm.residual_and_jacobian(residual_fn, z)
    g = (jac.T @ r) * free
    h = gauss_newton_matrix(jac * free[None, :], free)
    loss = 0.5 * jnp.sum(r**2)
    step = jnp.linalg.solve(h, g) * free
    return jnp.maximum(loss - 0.5 * jnp.sum(residual_fn(z - step) ** 2), 0.0)


def covariance(jac, free, scale):
    """Covariance of the parameters ``scale * delta`` from the Jacobian in ``delta`` (noise
    only: Birge scaling is applied by :func:`standard_deviations`)."""
    h_inv = jnp.linalg.inv(gauss_newton_matrix(jac * free[None, :], free))
    h_inv = h_inv * free[:, None] * free[None, :]
    return h_inv * scale[:, None] * scale[None, :]


class Spread(NamedTuple):
    stat: np.ndarray  # noise, Birge-scaled
    numerical: np.ndarray  # discretisation estimate (0 where none)
    total: np.ndarray  # both in quadrature
    birge: float
    chi2_red: float


def standard_deviations(cov, chi2, dof, free, numerical=None) -> Spread:
    """1-sigma of each parameter (host side): noise inflated by max(1, sqrt(chi^2_red)), and a
    numerical error estimate added in quadrature."""
    chi2_red = float(chi2) / max(float(dof), 1.0)
    birge = max(1.0, math.sqrt(chi2_red))
    stat = np.sqrt(np.maximum(np.diag(np.asarray(cov)), 0.0)) * birge
    num = np.zeros_like(stat) if numerical is None else np.abs(np.asarray(numerical))
    total = np.sqrt(stat**2 + num**2)
    free = np.asarray(free) > 0
    return Spread(np.where(free, stat, 0.0), np.where(free, num, 0.0),
                  np.where(free, total, 0.0), birge, chi2_red)


def verdict_reasons(*, finite: bool, decrement: float, chi2_red: float, max_chi2_red: float,
                    extra: Mapping[str, bool] = (), limit_name: str = "max_chi2_red",
                    misfit_hint: str = "the model does not describe the data") -> list[str]:
    """Why a fit must not report a value (empty: it may). ``extra`` maps a reason to whether it
    applies (experiment-specific checks: a pulse not matched, a bound reached); ``limit_name``
    and ``misfit_hint`` let an experiment name its own setting and say what a misfit means."""
    why = []
    if not finite:
        why.append("a non-finite parameter or covariance")
    if chi2_red > max_chi2_red:
        why.append(f"reduced chi^2 = {chi2_red:.3g} > {limit_name} = {max_chi2_red:g}: "
                   f"{misfit_hint}")
    if decrement >= DECREMENT_TOL * max(1.0, chi2_red):
        why.append(f"the loss was still decreasing (Newton decrement {decrement:.3g})")
    why += [reason for reason, applies in dict(extra).items() if applies]
    return why


# ---------------------------------------------------------------- one generic fit
class Result(NamedTuple):
    """A fit of named parameters (host values)."""

    values: dict  # name -> value
    std: dict  # name -> 1 sigma (Birge-scaled; 0 for fixed parameters)
    covariance: np.ndarray  # over ``names``, noise only
    names: tuple
    chi2: float
    dof: float
    chi2_red: float
    decrement: float
    converged: bool
    reasons: list  # why not converged (empty if converged)
    losses: np.ndarray


def fit(residuals: Callable[[dict], jnp.ndarray], start: Mapping, bounds: Bounds, *,
        fixed: frozenset | set = frozenset(), iterations: int = 40,
        max_chi2_red: float = 4.0) -> Result:
    """Minimise 1/2 sum residuals(theta)^2 over the named parameters in ``bounds``.

    ``residuals`` maps a dict of parameter values to (data - model) / sigma; ``start`` gives
    each parameter's initial value; names in ``fixed`` stay at their start. Levenberg-Marquardt
    (:mod:`diffdem.calibrate.lm`) on the unconstrained variables, a fixed iteration count, then
    the Gauss-Newton covariance, Birge scaling and the verdict. Not jitted here: wrap the call
    (or ``residuals``) as the experiment needs.
    """
    names = tuple(bounds)
    free = jnp.asarray([0.0 if k in fixed else 1.0 for k in names])
    z0 = jnp.stack([jnp.asarray(bounds[k].z(start[k]), float) for k in names])

    def r_of(z):
        return residuals(values_of(dict(zip(names, z, strict=True)), bounds))

    z, losses = lm.minimize(r_of, z0, iterations, free)
    decrement = float(newton_gain(r_of, z, free))
    values = values_of(dict(zip(names, z, strict=True)), bounds)
    # covariance in the parameters themselves: Jacobian in theta = theta_opt + scale * delta
    scale = jnp.stack([jnp.asarray(bounds[k].scale(), float) for k in names])
    theta = jnp.stack([values[k] for k in names])

    def r_delta(delta):
        return residuals(dict(zip(names, theta + scale * delta, strict=True)))

    jac = jax.jacfwd(r_delta)(jnp.zeros(len(names)))
    cov = covariance(jac, free, scale)
    r = r_delta(jnp.zeros(len(names)))
    chi2 = float(jnp.sum(r**2))
    dof = float(r.shape[0] - jnp.sum(free))
    spread = standard_deviations(cov, chi2, dof, free)
    finite = bool(np.all(np.isfinite(np.asarray(theta))) and np.all(np.isfinite(np.asarray(cov))))
    reasons = verdict_reasons(finite=finite, decrement=decrement, chi2_red=spread.chi2_red,
                              max_chi2_red=max_chi2_red)
    return Result({k: float(values[k]) for k in names},
                  {k: float(s) for k, s in zip(names, spread.total, strict=True)},
                  np.asarray(cov), names, chi2, dof, spread.chi2_red, decrement, not reasons,
                  reasons, np.asarray(losses))
