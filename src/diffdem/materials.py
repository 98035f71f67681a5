"""Materials and the pair properties of a contact (docs/model.md; the paper's eqs. 3, 4, 6).

A rigid body (a wall, a prescribed body) has ``youngs_modulus = inf``; walls have infinite radius
and prescribed bodies infinite mass. All functions below are written so that an infinite input
gives the right limit *and* a finite (zero) derivative: they use sums of reciprocals, never
products over sums (``r1 r2 / (r1 + r2)`` would be ``inf / inf``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp

from diffdem.errors import InputError, plain


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Material:
    """An isotropic elastic material. SI units; ``youngs_modulus = inf`` means rigid."""

    youngs_modulus: float
    poisson_ratio: float
    density: float = math.inf
    name: str = field(default="", metadata=dict(static=True))

    def checked(self) -> Material:
        """Return self after validating concrete values; raises InputError naming the field."""
        label = f"material {self.name!r}: " if self.name else ""
        check_positive(self.youngs_modulus, label + "youngs_modulus", allow_inf=True)
        check_range(self.poisson_ratio, label + "poisson_ratio", -1.0, 0.5, closed=False)
        check_positive(self.density, label + "density", allow_inf=True)
        return self

    @property
    def shear_modulus(self):
        return shear_modulus(self.youngs_modulus, self.poisson_ratio)


CERAMIC = Material(77e9, 0.19, 2656.0, name="ceramic")
STEEL = Material(210e9, 0.30, 7610.0, name="steel")


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a number, got {plain(value)}") from None
    value = float(value)
    if math.isnan(value):
        raise InputError(f"{name} must be a number, got NaN")
    return value


def check_positive(value, name: str, allow_inf: bool = False) -> float:
    v = _number(value, name)
    if not v > 0 or (math.isinf(v) and not allow_inf):
        need = "> 0" if allow_inf else "finite and > 0"
        raise InputError(f"{name} must be {need}, got {plain(value)}")
    return v


def check_nonnegative(value, name: str) -> float:
    v = _number(value, name)
    if not (v >= 0 and math.isfinite(v)):
        raise InputError(f"{name} must be finite and >= 0, got {plain(value)}")
    return v


def check_range(value, name: str, lo: float, hi: float, closed: bool | tuple = True) -> float:
    """Check lo <= v <= hi; ``closed`` is a bool or a (lower_closed, upper_closed) pair."""
    v = _number(value, name)
    lc, hc = (closed, closed) if isinstance(closed, bool) else closed
    ok = (v >= lo if lc else v > lo) and (v <= hi if hc else v < hi)
    if not ok:
        interval = f"{'[' if lc else '('}{lo:g}, {hi:g}{']' if hc else ')'}"
        raise InputError(f"{name} must lie in {interval}, got {plain(value)}")
    return v


def check_restitution(value, name: str = "restitution") -> float:
    return check_range(value, name, 0.0, 1.0, closed=(False, True))


def shear_modulus(youngs_modulus, poisson_ratio):
    """G = E / (2 (1 + nu)) (eq. 6)."""
    return youngs_modulus / (2.0 * (1.0 + poisson_ratio))


def effective_modulus(e1, nu1, e2, nu2):
    """1/E_eq = (1 - nu1^2)/E1 + (1 - nu2^2)/E2 (eq. 3); a rigid body (E = inf) adds nothing."""
    return 1.0 / ((1.0 - nu1**2) / e1 + (1.0 - nu2**2) / e2)


def harmonic(a, b):
    """1/(1/a + 1/b): equivalent radius (eq. 4) or mass; inf stands for a wall/prescribed body."""
    return 1.0 / (1.0 / a + 1.0 / b)


def tangential_modulus(e1, nu1, e2, nu2, rule: str = "mean"):
    """The modulus factor of k_t = factor * sqrt(R_eq * delta).

    ``rule="mean"`` is the paper's (and Yade's) 4 G_m / (2 - nu_m) with G_m, nu_m the means of the
    two bodies; it is infinite against a rigid body. ``rule="series"`` is Mindlin's
    8 / ((2 - nu1)/G1 + (2 - nu2)/G2), the form of Chung & Ooi (2011), which stays finite against a
    rigid body and equals the mean rule for two identical materials.
    """
    g1, g2 = shear_modulus(e1, nu1), shear_modulus(e2, nu2)
    if rule == "mean":
        g_m = 0.5 * (g1 + g2)
        nu_m = 0.5 * (nu1 + nu2)
        return 4.0 * g_m / (2.0 - nu_m)
    if rule == "series":
        return 8.0 / ((2.0 - nu1) / g1 + (2.0 - nu2) / g2)
    raise InputError(f"tangential stiffness rule must be 'mean' or 'series', got {rule!r}")


def sphere_mass(radius, density):
    return density * (4.0 / 3.0) * jnp.pi * radius**3
