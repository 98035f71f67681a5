"""The sphere-drop test: one sphere, one rigid-backed plate, nothing more.

Free flight between impacts is exact (constant gravity); only contacts are time-stepped, each
on its own grid scaled by the Hertz time of that impact, so every impact gets the same number of
steps whatever its speed. Within a contact the 1-D equation for the overlap d,

    m d'' = m g - F_n(d, d'),

is integrated by velocity Verlet (damping evaluated at the predicted velocity) on a grid graded
near onset (see ``contact_grid``) and, with tension allowed, on both sides of the separation
found by a first pass on a quarter of the steps (``separation_grid``), for a window long enough
for the ball to leave. After
separation the state is in free flight, which Verlet integrates exactly, so the separation time
and rebound speed follow in closed form from the state at the end of the window: both are
smooth functions of the parameters (no step index enters), which keeps gradients of impact
times and restitution clean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffdem.contact import hertz_stiffness, normal_force
from diffdem.errors import InputError, SimulationError, plain
from diffdem.materials import (
    check_positive,
    check_range,
    check_restitution,
    effective_modulus,
    sphere_mass,
)
from diffdem.restitution import (
    DAMPING_RULES,
    TENSION_VARIANTS,
    check_tension,
    damping_alpha,
    min_restitution,
)
from diffdem.schema import INTEGER, NUMBER, STRING, Key


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class DropParams:
    """Traced (differentiable) parameters of a drop test. SI units."""

    radius: float = 3.0e-3
    density: float = 2656.0
    youngs_modulus: float = 77e9
    poisson_ratio: float = 0.19
    plate_youngs_modulus: float = 210e9
    plate_poisson_ratio: float = 0.30
    restitution: float = 0.68
    friction: float = 0.28  # not used by a vertical drop; kept so configs round-trip
    drop_height: float = 0.010
    gravity: float = 9.81

    def checked(self, tension: str = "allow") -> DropParams:
        check_positive(self.radius, "ball.radius")
        check_positive(self.density, "ball.density")
        check_positive(self.youngs_modulus, "ball.youngs_modulus")
        check_range(self.poisson_ratio, "ball.poisson_ratio", -1.0, 0.5, closed=False)
        check_positive(self.plate_youngs_modulus, "plate.youngs_modulus", allow_inf=True)
        check_range(self.plate_poisson_ratio, "plate.poisson_ratio", -1.0, 0.5, closed=False)
        e = check_restitution(self.restitution, "contact.restitution")
        if e < min_restitution(tension):
            raise InputError(f"contact.restitution = {e} is below the smallest the "
                             f"'{tension}' variant supports ({min_restitution(tension):.3g})")
        check_range(self.friction, "contact.friction", 0.0, float("inf"), closed=(True, False))
        check_positive(self.drop_height, "test.drop_height")
        check_positive(self.gravity, "test.gravity")
        return self

    def replace(self, **kw) -> DropParams:
        return DropParams(**{**self.__dict__, **kw})


@dataclass(frozen=True)
class DropSetup:
    """Static options: how many impacts, the tension variant and the contact resolution."""

    impacts: int = 3
    tension: str = "allow"
    steps_per_contact: int = 1000  # steps over the contact window of each impact
    damping: str = "exact"  # "exact": e is the rebound of this variant; "tsuji": eq. (10) as is

    def __post_init__(self):
        check_tension(self.tension)
        if self.damping not in DAMPING_RULES:
            raise InputError(f"damping must be one of {DAMPING_RULES}, got {self.damping!r}")
        if not (isinstance(self.steps_per_contact, int) and self.steps_per_contact >= 20):
            raise InputError(f"steps_per_contact must be an integer >= 20, got "
                             f"{plain(self.steps_per_contact)}")
        if not (isinstance(self.impacts, int) and self.impacts >= 1):
            raise InputError(f"test.impacts must be an integer >= 1, got {plain(self.impacts)}")


_D, _S = DropParams(), DropSetup()  # the defaults are the dataclasses', written once
#: the TOML tables of a drop test (keys, units, defaults, bounds: the same source as the docs)
_POSITIVE = dict(lo=0.0, open=(True, False))
_RATIO = dict(lo=-1.0, hi=0.5, open=(True, True))
DROP_TABLES = {
    "ball": {
        "radius": Key(NUMBER, _D.radius, "m", "ball radius", **_POSITIVE),
        "density": Key(NUMBER, _D.density, "kg/m³", "ball density (mass = ρ · 4/3 π r³)",
                       **_POSITIVE),
        "youngs_modulus": Key(NUMBER, _D.youngs_modulus, "Pa", "ball Young's modulus",
                              **_POSITIVE),
        "poisson_ratio": Key(NUMBER, _D.poisson_ratio, "–", "ball Poisson ratio", **_RATIO),
    },
    "plate": {
        "youngs_modulus": Key(NUMBER, _D.plate_youngs_modulus, "Pa",
                              "plate Young's modulus (finite in a TOML; `inf`, a rigid plate, "
                              "only from Python)", **_POSITIVE),
        "poisson_ratio": Key(NUMBER, _D.plate_poisson_ratio, "–", "plate Poisson ratio",
                             **_RATIO),
    },
    "test": {
        "drop_height": Key(NUMBER, _D.drop_height, "m",
                           "gap between ball and plate at release (ball at rest)", **_POSITIVE),
        "gravity": Key(NUMBER, _D.gravity, "m/s²", "gravitational acceleration", **_POSITIVE),
        "impacts": Key(INTEGER, _S.impacts, "–", "number of impacts simulated (`drop`) or fitted "
                       "(`fit-restitution`); the record must contain at least this many", lo=1),
    },
    "contact": {
        "restitution": Key(NUMBER, _D.restitution, "–",
                           "normal restitution e_n that `drop` simulates, at least the variant's "
                           "minimum (1e-6 for `\"allow\"`, about 7.7e-4 for `\"clamp\"`). "
                           "`fit-restitution` validates it but does not use it (it starts from "
                           "`fit.start`)", lo=0.0, hi=1.0, open=(True, False)),
        "friction": Key(NUMBER, _D.friction, "–", "Coulomb coefficient μ (a vertical drop does "
                        "not use it; kept so configs round-trip)", lo=0.0),
        "tension": Key(STRING, _S.tension, "–",
                       "normal-force variant. `\"allow\"`: the paper's law, slightly tensile at "
                       "the end of a contact. `\"clamp\"`: the total is clamped at zero. Both "
                       "give exactly e_n. `--no-tension` on the command line selects "
                       "`\"clamp\"`", choices=TENSION_VARIANTS),
    },
}
#: (table, key) -> the DropParams field it sets
DROP_FIELDS = {("ball", "radius"): "radius", ("ball", "density"): "density",
               ("ball", "youngs_modulus"): "youngs_modulus",
               ("ball", "poisson_ratio"): "poisson_ratio",
               ("plate", "youngs_modulus"): "plate_youngs_modulus",
               ("plate", "poisson_ratio"): "plate_poisson_ratio",
               ("contact", "restitution"): "restitution", ("contact", "friction"): "friction",
               ("test", "drop_height"): "drop_height", ("test", "gravity"): "gravity"}



class DropResult(NamedTuple):
    impact_time: jnp.ndarray  # (K,) s, contact onset
    peak_force: jnp.ndarray  # (K,) N
    contact_duration: jnp.ndarray  # (K,) s, overlap > 0
    v_in: jnp.ndarray  # (K,) m/s
    v_out: jnp.ndarray  # (K,) m/s
    restitution: jnp.ndarray  # (K,)
    separated: jnp.ndarray  # (K,) bool: the ball left within the window (else not trustworthy)
    grid_time: jnp.ndarray  # (K, S+1) s since each onset: the contact grid
    force: jnp.ndarray  # (K, S+1) N, plate force on each contact grid (onset at index 0)


def _contact_window_scaled(alpha):
    """Scaled window (units of delta*/v) that contains the whole overlap for this alpha.

    Scaled overlap durations (solved with scipy): 3.22 at alpha = 0, 3.37 at e = 0.68, 4.86 at
    e = 0.1 (tension allowed), 13.4 at alpha = 8 and 28.0 at alpha = 16 (clamped).
    """
    return 3.5 + 2.0 * alpha


#: the first GRADING fraction of each contact grid is graded (steps growing linearly from zero):
#: the Tsuji term makes the acceleration ~ t^{1/4} at onset, which costs a uniform grid its
#: second order (error ~ dt^{5/4}); a grid ~ s^2 near onset restores ~ dt^2.
GRADING = 0.05


def contact_grid(steps: int):
    """Normalised grid times psi(s_k) in [0, 1], s_k = k/steps, graded at 0 (numpy, static)."""
    import numpy as np

    s = np.linspace(0.0, 1.0, steps + 1)
    c = GRADING
    psi = s - c * (1.0 - np.exp(-s / c))
    return psi / psi[-1]


def _graded_both_ends(steps: int):
    """Normalised grid in [0, 1] whose spacing falls to zero at both ends (numpy, static)."""
    import numpy as np

    u = np.linspace(0.0, 1.0, steps + 1)
    c = GRADING
    # integral of (1 - exp(-u/c)) (1 - exp(-(1-u)/c)): spacing ~ distance to the nearer end
    g = (u * (1.0 + np.exp(-1.0 / c)) + c * np.exp(-u / c) - c * np.exp(-(1.0 - u) / c))
    return (g - g[0]) / (g[-1] - g[0])


#: share of the steps spent before the estimated separation (the rest covers the tail)
CONTACT_SHARE = 0.85


def separation_grid(steps: int, r):
    """Grid in [0, 1] graded at 0 and at both sides of ``r`` (traced), the estimated separation.

    The Tsuji term makes the force vary as (t_s - t)^{1/4} before a tensile separation as it
    does after onset; on a uniform grid that costs the restitution its second order (~dt^1.25,
    and not monotone). A first pass on a quarter of the steps locates t_s to ~1e-5 of the
    window; steps shrinking towards it from both sides restore the order.
    """
    n1 = int(round(CONTACT_SHARE * steps))
    a = jnp.asarray(_graded_both_ends(n1))
    b = jnp.asarray(contact_grid(steps - n1)[1:])
    return jnp.concatenate([r * a, r + (1.0 - r) * b])


def _parabola_peak(t, f, k):
    """Value at the vertex of the parabola through samples k-1, k, k+1 (non-uniform t)."""
    h1, h2 = t[k] - t[k - 1], t[k + 1] - t[k]
    a, b = (f[k] - f[k - 1]) / h1, (f[k + 1] - f[k]) / h2
    slope = (a * h2 + b * h1) / (h1 + h2)
    curv = 2.0 * (b - a) / (h1 + h2)
    safe = jnp.where(curv < 0, curv, -1.0)
    return f[k] - jnp.where(curv < 0, slope**2 / (2.0 * safe), 0.0)


def _one_impact(p: DropParams, alpha, kn, mass, v_in, steps: int, tension: str):
    d_star = (mass * v_in**2 / kn) ** 0.4
    window = _contact_window_scaled(alpha) * d_star / v_in
    g = p.gravity

    def accel(d, ddot):
        fn, _ = normal_force(d, ddot, kn, mass, alpha, tension)
        return g - fn / mass, fn

    def body(carry, h):
        d, ddot, acc = carry
        d1 = d + ddot * h + 0.5 * acc * h**2
        acc1, fn1 = accel(d1, ddot + acc * h)
        ddot1 = ddot + 0.5 * (acc + acc1) * h
        return (d1, ddot1, acc1), fn1

    d0, ddot0 = jnp.zeros_like(v_in), v_in
    acc0, fn0 = accel(d0, ddot0)

    def run(grid):
        (d_end, ddot_end, _), forces = jax.lax.scan(body, (d0, ddot0, acc0), jnp.diff(grid))
        # free flight since separation: back out separation speed and time exactly
        v_out = jnp.sqrt(jnp.maximum(ddot_end**2 - 2.0 * g * d_end, 0.0))
        t_back = 2.0 * d_end / (jnp.abs(ddot_end) + v_out)  # < 0: separated before the end
        separated = (d_end < 0) & (ddot_end < 0)
        return window + t_back, v_out, separated, jnp.concatenate([fn0[None], forces])

    if tension == "allow":
        # locate the separation on a quarter of the steps, then grade the grid around it
        dur_a, _, sep_a, _ = run(window * jnp.asarray(contact_grid(max(steps // 4, 20))))
        r = jnp.where(sep_a, jnp.clip(dur_a / window, 0.05, 0.98), 0.98)
        grid = window * separation_grid(steps, r)
    else:
        # clamped: the force reaches zero with finite slope before the overlap does; the
        # separation itself is smooth and the onset grading alone gives second order
        grid = window * jnp.asarray(contact_grid(steps))
    duration, v_out, separated, forces = run(grid)
    k = jnp.clip(jnp.argmax(forces), 1, forces.shape[0] - 2)
    peak = _parabola_peak(grid, forces, k)
    return peak, duration, v_out, separated, grid, forces


def simulate_drop(p: DropParams, setup: DropSetup = DropSetup()) -> DropResult:
    """Simulate ``setup.impacts`` impacts of a ball dropped from rest. Pure and jittable."""
    mass = sphere_mass(p.radius, p.density)
    e_eq = effective_modulus(p.youngs_modulus, p.poisson_ratio, p.plate_youngs_modulus,
                             p.plate_poisson_ratio)
    kn = hertz_stiffness(e_eq, p.radius)  # R_eq = r against a flat plate
    alpha = damping_alpha(p.restitution, setup.tension, setup.damping)
    v0 = jnp.sqrt(2.0 * p.gravity * p.drop_height)
    t0 = jnp.sqrt(2.0 * p.drop_height / p.gravity)

    def impact(carry, _):
        t_on, v_in = carry
        peak, dur, v_out, sep, grid, forces = _one_impact(p, alpha, kn, mass, v_in,
                                                        setup.steps_per_contact, setup.tension)
        t_next = t_on + dur + 2.0 * v_out / p.gravity
        return (t_next, v_out), (t_on, peak, dur, v_in, v_out, sep, grid, forces)

    _, out = jax.lax.scan(impact, (t0, v0), None, length=setup.impacts)
    t_on, peak, dur, v_in, v_out, sep, grid, forces = out
    return DropResult(t_on, peak, dur, v_in, v_out, v_out / v_in, sep, grid, forces)


def sample_force(result: DropResult, times):
    """Plate force (N) at arbitrary sample times, e.g. a sensor's own time stamps.

    Linear interpolation on each contact grid (~0.004 t_c spacing: relative error ~1e-5),
    zero in free flight. Differentiable in the parameters and in the impact times.
    """
    times = jnp.asarray(times)

    def one(t_on, grid, f):
        return jnp.interp(times, t_on + grid, f, left=0.0, right=0.0)

    return jnp.sum(jax.vmap(one)(result.impact_time, result.grid_time, result.force), axis=0)


def check_result(result: DropResult) -> DropResult:
    """Host-side check: raise if some contact window ended with the ball still in contact."""
    import numpy as np

    sep = np.asarray(result.separated)
    if not sep.all():
        bad = int(np.argmin(sep)) + 1
        raise SimulationError(f"impact {bad}: the ball had not left the plate at the end of the "
                              "contact window (restitution too low for this window)")
    return result


simulate_drop_jit = jax.jit(simulate_drop, static_argnums=1)
