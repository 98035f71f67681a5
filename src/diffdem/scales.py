"""Closed forms of a Hertz impact and the time-step helper built on them.

For a sphere of (effective) mass m hitting at speed v with stiffness k_n = 4/3 E_eq sqrt(R_eq)
and no damping: delta_max = (5 m v^2 / (4 k_n))^{2/5}, F_max = k_n delta_max^{3/2},
t_c = 3.2181 (m^2 / (k_n^2 v))^{1/5} (= 2.943 delta_max / v).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import jax.numpy as jnp

from diffdem.errors import InputError, plain

#: scaled duration of an undamped Hertz impact, u'' = -u^{3/2}, u(0) = 0, u'(0) = 1
HERTZ_SCALED_DURATION = 3.2180654597


class HertzImpact(NamedTuple):
    delta_max: float
    force_max: float
    duration: float


def hertz_impact(m_eq, kn, v) -> HertzImpact:
    """Undamped Hertz impact at normal speed v (closed form)."""
    delta_max = (1.25 * m_eq * v**2 / kn) ** 0.4
    scale = (m_eq * v**2 / kn) ** 0.4 / v
    return HertzImpact(delta_max, kn * delta_max**1.5, HERTZ_SCALED_DURATION * scale)


def rayleigh_time(radius, density, shear_modulus, poisson_ratio):
    """T_R = pi r sqrt(rho / G) / (0.1631 nu + 0.8766)."""
    return math.pi * radius * jnp.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def check_time_step(dt: float, contact_time: float, *, refuse_below: int = 10,
                    warn_below: int = 40, what: str = "dt") -> float:
    """Refuse a dt that resolves a contact with fewer than ``refuse_below`` steps; warn below
    ``warn_below`` steps. ``contact_time`` is the shortest expected contact (use the Hertz
    duration at the largest expected impact speed). Returns the steps per contact."""
    dt, contact_time = float(dt), float(contact_time)
    if not (dt > 0 and math.isfinite(dt)):
        raise InputError(f"{what} must be finite and > 0, got {plain(dt)}")
    steps = contact_time / dt
    if steps < refuse_below:
        raise InputError(
            f"{what} = {dt:.3g} s resolves a {contact_time:.3g} s contact with only {steps:.1f} "
            f"steps (< {refuse_below}): choose dt <= {contact_time / warn_below:.3g} s")
    if steps < warn_below:
        warnings.warn(
            f"{what} = {dt:.3g} s gives {steps:.1f} steps per contact (< {warn_below}); "
            "peak forces and restitution will carry time-step error", stacklevel=2)
    return steps


def suggest_time_step(contact_time: float, rayleigh: float | None = None,
                      steps_per_contact: int = 50, rayleigh_fraction: float = 0.2) -> float:
    """The smaller of contact_time / steps_per_contact and rayleigh_fraction * T_R."""
    dt = contact_time / steps_per_contact
    if rayleigh is not None:
        dt = min(dt, rayleigh_fraction * float(rayleigh))
    return dt
