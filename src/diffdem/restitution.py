"""The damping coefficient alpha of the Tsuji law and the restitution it produces.

For the Hertz-Tsuji normal force F = k d^{3/2} + alpha sqrt(m k) d^{1/4} d', scaling d by
d* = (m v^2 / k)^{2/5} and t by d*/v gives u'' = -u^{3/2} - alpha u^{1/4} u' with u(0) = 0,
u'(0) = 1: the restitution depends on alpha alone, never on the impact speed.

* ``tension="allow"`` (the paper's model: the damped force may turn slightly tensile near the end
  of a contact): alpha(e) = -sqrt(5) ln e / sqrt(ln^2 e + pi^2) (eq. 10) gives exactly e.
* ``tension="clamp"`` (the total normal force is clamped at zero, as in Yade): the same alpha gives
  a higher restitution. The exact map comes from solving the scaled collision with scipy (DOP853,
  rtol 1e-12) on 401 values of alpha in [0, 40]; the nodes ship in ``data/clamped_restitution.csv``
  (regenerate: ``python -m diffdem.restitution``) and are interpolated by monotone cubics (PCHIP).
  The interpolation error of the inverse map is below 2e-6 in e over [0.01, 1] (checked in
  tests/test_core_restitution.py against fresh solves at off-grid points).
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from diffdem.errors import InputError

TENSION_VARIANTS = ("allow", "clamp")
#: Largest alpha tabulated for the clamped variant; its restitution is ~7.7e-4.
ALPHA_MAX = 40.0
_N_NODES = 401


def check_tension(tension: str) -> str:
    if tension not in TENSION_VARIANTS:
        raise InputError(f"tension must be one of {TENSION_VARIANTS}, got {tension!r}")
    return tension


def alpha_tsuji(e):
    """alpha(e) of eq. (10): exact restitution e when tension is allowed. e in (0, 1]."""
    ln_e = jnp.log(e)
    return -jnp.sqrt(5.0) * ln_e / jnp.sqrt(ln_e**2 + jnp.pi**2)


def restitution_tension_allowed(alpha):
    """Inverse of eq. (10): e = exp(-pi alpha / sqrt(5 - alpha^2)), alpha in [0, sqrt 5)."""
    return jnp.exp(-jnp.pi * alpha / jnp.sqrt(5.0 - alpha**2))


def scaled_collision(alpha: float, clamp: bool, rtol: float = 1e-12) -> tuple[float, float]:
    """Solve the scaled collision; returns (restitution, scaled overlap duration)."""
    from scipy.integrate import solve_ivp

    def rhs(_t, y):
        u, up = y
        if u <= 0.0:
            return [up, 0.0]
        f = u**1.5 + alpha * u**0.25 * up
        if clamp:
            f = max(f, 0.0)
        return [up, -f]

    def separated(_t, y):
        return y[0]

    separated.terminal = True
    separated.direction = -1
    # start a hair inside the contact so the event at u = 0 is the separation, not the onset
    sol = solve_ivp(rhs, (0.0, 1e4), [1e-14, 1.0], method="DOP853", events=separated,
                    rtol=rtol, atol=1e-15)
    return float(-sol.y_events[0][0][1]), float(sol.t_events[0][0])


_TABLE = Path(__file__).parent / "data" / "clamped_restitution.csv"


def compute_clamped_nodes() -> tuple[np.ndarray, np.ndarray]:
    """(alpha, e) nodes of the clamped map, solved afresh (about 6 s)."""
    x = np.linspace(0.0, 1.0, _N_NODES)
    alpha = ALPHA_MAX * x**2.5  # dense near alpha = 0 where most users' e lie
    e = np.array([scaled_collision(a, clamp=True)[0] for a in alpha])
    e[0] = 1.0
    return alpha, e


def write_table(path: Path = _TABLE) -> None:
    alpha, e = compute_clamped_nodes()
    header = ("alpha,restitution_clamped\n# written by: python -m diffdem.restitution "
              "(scipy DOP853 rtol 1e-12 on u'' = -max(0, u^1.5 + alpha u^0.25 u'))")
    np.savetxt(path, np.column_stack([alpha, e]), delimiter=",", fmt="%.17g", header=header,
               comments="")


@functools.lru_cache(maxsize=1)
def _clamped_table() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple]:
    """Nodes (alpha, e) of the clamped map and PCHIP slopes in both directions."""
    from scipy.interpolate import PchipInterpolator

    data = np.loadtxt(_TABLE, delimiter=",", comments="#", skiprows=1)
    alpha, e = data[:, 0], data[:, 1]
    order = np.argsort(e)  # e decreases with alpha; the inverse map wants e ascending
    e_asc, a_asc = e[order], alpha[order]
    slope_a_of_e = PchipInterpolator(e_asc, a_asc).derivative()(e_asc)
    slope_e_of_a = PchipInterpolator(alpha, e).derivative()(alpha)
    return alpha, e, slope_e_of_a, e_asc, (a_asc, slope_a_of_e)


def _hermite(x, xk, yk, dk):
    """Cubic Hermite interpolation, differentiable in x (jnp). xk ascending."""
    xk, yk, dk = (jnp.asarray(a) for a in (xk, yk, dk))
    i = jnp.clip(jnp.searchsorted(xk, x, side="right") - 1, 0, xk.shape[0] - 2)
    h = xk[i + 1] - xk[i]
    s = (x - xk[i]) / h
    h00 = (1 + 2 * s) * (1 - s) ** 2
    h10 = s * (1 - s) ** 2
    h01 = s**2 * (3 - 2 * s)
    h11 = s**2 * (s - 1)
    return h00 * yk[i] + h10 * h * dk[i] + h01 * yk[i + 1] + h11 * h * dk[i + 1]


def restitution_clamped(alpha):
    """Restitution of the clamped (no-tension) variant for damping coefficient alpha."""
    a_nodes, e_nodes, de_da, _, _ = _clamped_table()
    return _hermite(alpha, a_nodes, e_nodes, de_da)


def alpha_clamped(e):
    """Exact inverse map for the clamped variant: the alpha that gives restitution e."""
    _, _, _, e_asc, (a_asc, da_de) = _clamped_table()
    return _hermite(e, e_asc, a_asc, da_de)


def min_restitution(tension: str) -> float:
    """Smallest restitution the variant can be asked for."""
    return 1e-6 if tension == "allow" else float(_clamped_table()[1][-1])


DAMPING_RULES = ("exact", "tsuji")


def damping_alpha(e, tension: str, rule: str = "exact"):
    """The alpha for restitution parameter e.

    ``rule="exact"``: the alpha that makes an isolated collision rebound with restitution e in
    this tension variant. ``rule="tsuji"``: eq. (10) whatever the variant, i.e. e is *nominal*
    and a clamped contact rebounds higher (what a code that clamps but uses eq. 10 does).
    """
    if rule not in DAMPING_RULES:
        raise InputError(f"damping rule must be one of {DAMPING_RULES}, got {rule!r}")
    if tension == "allow" or rule == "tsuji":
        return alpha_tsuji(e)
    if tension == "clamp":
        return alpha_clamped(e)
    raise InputError(f"tension must be one of {TENSION_VARIANTS}, got {tension!r}")


def restitution_of_alpha(alpha, tension: str):
    """The restitution a given alpha produces in this variant."""
    if tension == "allow":
        return restitution_tension_allowed(alpha)
    return restitution_clamped(alpha)


if __name__ == "__main__":
    write_table()
    print(f"wrote {_TABLE}")
