"""Single-contact impacts run through the general integrator (diffdem.integrate).

Two scenes cover the whole suite:

* ``wall``: one sphere above the rigid plane z = 0 (normal +z);
* ``pair``: sphere 0 below sphere 1 on the z axis (the normal points from 1 to 0 along -z).

Tangential motion is along +x and spins about y, so everything happens in the x-z plane.
A batch of cases (angles, velocities, materials) shares one compiled function: the cases are
stacked along a leading axis and the step is ``jax.vmap``-ed. What differs between the cases
(radii, moduli, restitution, friction, initial state) is traced; the time step, the step count
and the tension variant are static, so one family of cases compiles once.

Besides the final state the scan tracks, at the positions where each force is evaluated, the
peak overlap, the peak normal force and the onset/separation times of the overlap, interpolated
linearly between steps (the overlap is linear in time at both ends of a contact).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.contact import hertz_stiffness, safe_norm
from diffdem.errors import SimulationError
from diffdem.integrate import Model, Params, initial_state, make_layout, step
from diffdem.materials import Material, effective_modulus, harmonic, sphere_mass
from diffdem.scales import hertz_impact
from diffdem.walls import Plane


class Case(NamedTuple):
    """One impact. Velocities/spins are (3,) per sphere, SI. ``other`` is the plane's material
    (``wall``) or sphere 1's (``pair``)."""

    material: Material
    other: Material
    radius: tuple  # (r0,) or (r0, r1)
    velocity: tuple  # ((vx, vy, vz),) or two of them
    spin: tuple
    restitution: float
    friction: float


class ImpactResult(NamedTuple):
    """Outcome of a batch of B impacts (numpy)."""

    velocity: np.ndarray  # (B, N, 3) after separation
    spin: np.ndarray  # (B, N, 3)
    max_overlap: np.ndarray  # (B,) m
    max_force: np.ndarray  # (B,) N, normal force
    duration: np.ndarray  # (B,) s, overlap > 0
    steps_per_contact: np.ndarray  # (B,) duration / dt
    trace: np.ndarray | None  # (B, n_steps, 3): time, overlap, normal force per step


def hertz_reference(case: Case, kind: str):
    """Closed-form undamped Hertz impact of the case's normal approach (HertzImpact)."""
    m = case.material
    m0 = float(sphere_mass(case.radius[0], m.density))
    if kind == "wall":
        m_eq, r_eq = m0, case.radius[0]
        v_rel = -case.velocity[0][2]
    else:
        m1 = float(sphere_mass(case.radius[1], case.other.density))
        m_eq, r_eq = float(harmonic(m0, m1)), float(harmonic(case.radius[0], case.radius[1]))
        v_rel = case.velocity[0][2] - case.velocity[1][2]
    e_eq = float(effective_modulus(m.youngs_modulus, m.poisson_ratio,
                                   case.other.youngs_modulus, case.other.poisson_ratio))
    kn = float(hertz_stiffness(e_eq, r_eq))
    return hertz_impact(m_eq, kn, v_rel)


def normal_speed(case: Case, kind: str) -> float:
    if kind == "wall":
        return -case.velocity[0][2]
    return case.velocity[0][2] - case.velocity[1][2]


def _params_and_state(case: Case, kind: str, gap: float):
    mats = (case.material, case.other)
    E = jnp.array([float(m.youngs_modulus) for m in mats])
    nu = jnp.array([float(m.poisson_ratio) for m in mats])
    rho = jnp.array([float(m.density) for m in mats])
    e = jnp.full((2, 2), float(case.restitution))
    mu = jnp.full((2, 2), float(case.friction))
    r = [float(x) for x in case.radius]
    if kind == "wall":
        walls = (Plane.make((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),)
        pos = [[0.0, 0.0, r[0] + gap]]
    else:
        walls = ()
        pos = [[0.0, 0.0, -r[0] - 0.5 * gap], [0.0, 0.0, r[1] + 0.5 * gap]]
    params = Params(radius=jnp.array(r), youngs_modulus=E, poisson_ratio=nu, density=rho,
                    restitution=e, friction=mu, gravity=jnp.zeros(3), walls=walls)
    n_pairs = 1 if kind == "pair" else 0
    state = initial_state(pos, case.velocity, case.spin, n_pairs=n_pairs,
                          n_walls=len(walls))
    return params, state


def _layout(kind: str):
    if kind == "wall":
        return make_layout([0], wall_material=[1])
    return make_layout([0, 1])


def _overlap(state, params, kind):
    if kind == "wall":
        return params.walls[0].contact(state.position, params.radius, state.time).delta[0]
    d = state.position[0] - state.position[1]
    return params.radius[0] + params.radius[1] - safe_norm(d)


@functools.lru_cache(maxsize=32)
def _compiled(kind: str, model: Model, n_steps: int, record: bool):
    layout = _layout(kind)

    def one(params, state0):
        def body(carry, _):
            s, prev, t_on, t_off, dmax, fmax = carry
            delta = _overlap(s, params, kind)
            s2, f = step(s, params, layout, model)
            fn = -f.wall_force[0, 2] if kind == "wall" else f.pair_normal[0]
            t = s.time
            frac_on = -prev / jnp.where(delta != prev, delta - prev, 1.0)
            onset = (prev <= 0) & (delta > 0) & jnp.isnan(t_on)
            t_on = jnp.where(onset, t - model.dt + frac_on * model.dt, t_on)
            sep = (prev > 0) & (delta <= 0) & ~jnp.isnan(t_on)
            t_off = jnp.where(sep, t - model.dt + frac_on * model.dt, t_off)
            carry = (s2, delta, t_on, t_off, jnp.maximum(dmax, delta), jnp.maximum(fmax, fn))
            return carry, (jnp.stack([t, delta, fn]) if record else None)

        nan = jnp.asarray(jnp.nan)
        init = (state0, _overlap(state0, params, kind), nan, nan, jnp.asarray(0.0),
                jnp.asarray(0.0))
        (s, last, t_on, t_off, dmax, fmax), trace = jax.lax.scan(body, init, None,
                                                                 length=n_steps)
        return s.velocity, s.spin, dmax, fmax, t_off - t_on, last, trace

    return jax.jit(jax.vmap(one))


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def run_impacts(cases, kind: str, *, dt: float, n_steps: int, tension: str = "clamp",
                record: bool = False, damping_velocity: str = "full-step") -> ImpactResult:
    """Run a batch of impacts with one compiled function and check each one separated.

    ``dt`` and ``n_steps`` are shared (choose dt from the shortest contact and n_steps from the
    longest). Spheres start 2.5 steps of normal travel apart, so every contact begins within
    three steps and the onset falls at a different phase of the step for every case.
    """
    model = Model(dt=float(dt), tension=tension, shear_rule="series",
                  damping_velocity=damping_velocity)
    built = [_params_and_state(c, kind, 2.5 * normal_speed(c, kind) * dt) for c in cases]
    params = _stack([p for p, _ in built])
    states = _stack([s for _, s in built])
    v, w, dmax, fmax, dur, last, trace = _compiled(kind, model, int(n_steps), record)(params,
                                                                                     states)
    dur, last = np.asarray(dur), np.asarray(last)
    bad = np.flatnonzero(~np.isfinite(dur) | (last > 0))
    if bad.size:
        raise SimulationError(
            f"{len(bad)} of {len(cases)} {kind} impacts had not separated after {n_steps} "
            f"steps of {dt:.3g} s (first: case {bad[0]}); raise n_steps")
    return ImpactResult(np.asarray(v), np.asarray(w), np.asarray(dmax), np.asarray(fmax), dur,
                        dur / dt, None if trace is None else np.asarray(trace))


def plan_steps(cases, kind: str, steps_per_contact: int, margin: float = 1.6):
    """(dt, n_steps): dt resolves the shortest Hertz contact of the batch with
    ``steps_per_contact`` steps; n_steps covers the longest one ``margin`` times over."""
    tc = np.array([hertz_reference(c, kind).duration for c in cases])
    dt = float(tc.min()) / steps_per_contact
    return dt, int(np.ceil(margin * tc.max() / dt)) + 8
