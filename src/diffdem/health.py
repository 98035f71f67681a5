"""The health of a run: what tells a state a method has failed on from one to trust.

A DEM integrator fails in a few known ways, and none of them may pass silently:

* **time step above the critical one**: the explicit step blows up. A contact taken in one or
  two steps throws the sphere off with more energy than it came in with (at dt = t_c a 1 m/s
  impact leaves at 9 m/s); later the state turns non-finite;
* **a time step too long to resolve a contact** (but below the critical one): the run stays
  stable and every energy is plausible, yet each contact is taken in a few steps and the
  restitution is off by tens of per cent (benchmarks/results/stability_cpu.md: -20 % at 3
  steps per contact). :func:`contact_steps` gives the steps per Hertz contact of the stiffest,
  lightest pair at the run's own speeds; :func:`check` refuses fewer than
  :data:`MIN_CONTACT_STEPS` (the commands' input check refuses the same before a run);
* **contacts too soft for the speeds** (or a time step too long to see a contact begin):
  spheres overlap by a large fraction of their radius, and may pass through a wall
  ("tunnelling") or through each other;
* **a list too small**: caught by the engine itself (a sticky overflow flag, the chunk redone);
* **overlaps below the resolution of the positions**: stiff contacts overlap by ~1e-3 r, and
  float32 positions of a 0.05 m bowl are spaced 4e-9 m apart, so an overlap of a few hundred
  nm is a few dozen float32 steps and the Hertz force ~ delta^1.5 is resolved to a few per
  cent. ``Health.overlap_ulps`` gives the median overlap in those steps; a caller warns under
  :data:`MIN_OVERLAP_ULPS` (it is an accuracy cost, not a failure).

:func:`health` measures a Run on the host (finite state, the largest overlap as a fraction
of the smaller radius and where it is, the kinetic and the mechanical energy, the largest
speed); :func:`check` raises :class:`diffdem.errors.Unstable` (a SimulationError: exit 3
from the command line) naming what failed, the time, the likely cause and, where a smaller
time step is the cure, one that resolves the run's contacts (:func:`cure_dt`); the driver
redoes such a chunk at a smaller step (:func:`diffdem.driver.run`). Given the health of an
earlier state (``reference``), it also refuses energy the run cannot have: with only static
walls the mechanical energy (kinetic plus gravitational) cannot grow beyond the elastic energy
a start state can hold (ENERGY_SLACK of it); with moving walls, no sphere may move faster than
SPEED_FACTOR times the fastest of its start speed, the wall speed the caller states and the
free fall across the packing. Mesh walls are not measured (their contacts live in the lists;
the analytic walls and the sphere pairs are).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.errors import Unstable
from diffdem.walls import Moving

#: the default largest overlap accepted, as a fraction of the smaller radius: Hertz contacts of
#: stiff media overlap ~1e-3 r; at 5 % the contact law is far outside its range of validity
MAX_OVERLAP = 0.05


#: median overlap, in units of the positions' float spacing, under which the contact forces
#: are resolved to worse than ~1.5 % (1.5 / 100: F ~ delta^1.5)
MIN_OVERLAP_ULPS = 100.0

#: fewest steps per contact :func:`check` accepts (as ``scales.check_time_step`` at input)
MIN_CONTACT_STEPS = 10

#: energy growth accepted without moving walls (relative to the reference's mechanical energy)
ENERGY_SLACK = 0.05
#: speed accepted with moving walls, in units of the run's own speed scale
SPEED_FACTOR = 10.0


class Health(NamedTuple):
    time: float
    finite: bool
    max_overlap: float  # largest overlap / smaller radius (0: none)
    where: str  # "pair (i, j)" or "wall k, sphere i"
    kinetic_energy: float  # J, translational
    mechanical_energy: float  # J, kinetic plus gravitational (zero at the lab origin)
    max_speed: float  # m/s
    extent: float  # m, the largest extent of the packing
    #: median over the contacts of overlap / the spacing of the positions' floating-point
    #: numbers there (inf without a contact): under ~100 the overlaps, and the Hertz forces
    #: ~ delta^1.5, are resolved to worse than ~1.5 % (a float32 state of stiff contacts)
    overlap_ulps: float = float("inf")


@jax.jit
def _wall_overlaps(walls, position, radius, t):
    """Each analytic wall's overlap with every sphere (None for a mesh), as one compiled
    program: op by op, the walls' geometry cost seconds at a run's first check."""
    return [None if w.mesh is not None else w.contact(position, radius, t).delta
            for w in walls]


def health(run, params) -> Health:
    """Measure a Run (host side): the spheres still in it (rows the layout's ``live`` takes
    out, spheres that left the scene and are held where they went, are not measured)."""
    s = run.state
    x, v = np.asarray(s.position), np.asarray(s.velocity)
    r = np.asarray(params.radius, float) * np.ones(len(x))
    live = None if run.layout.live is None else np.asarray(run.layout.live, bool)
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v))
                  and np.all(np.isfinite(np.asarray(s.spin))))
    worst, where = 0.0, "none"
    ulp = np.spacing(np.max(np.abs(x), axis=1)) if len(x) else x  # in the state's own dtype
    resolved = []  # overlap / ulp of every contact
    if finite:
        i, j = np.asarray(run.nbrs.pair_i), np.asarray(run.nbrs.pair_j)
        real = i != j
        if real.any():
            i, j = i[real], j[real]
            gap = np.linalg.norm(x[i] - x[j], axis=1) - r[i] - r[j]
            frac = -gap / np.minimum(r[i], r[j])
            k = int(np.argmax(frac))
            if frac[k] > worst:
                worst, where = float(frac[k]), f"pair ({int(i[k])}, {int(j[k])})"
            touch = gap < 0
            resolved.append(-gap[touch] / np.maximum(ulp[i[touch]], ulp[j[touch]]))
        overlaps = _wall_overlaps(tuple(params.walls), s.position, jnp.asarray(r), s.time)
        for w, delta in enumerate(overlaps):
            if delta is None:
                continue
            delta = np.asarray(delta)
            if live is not None:
                delta = np.where(live, delta, -np.inf)
            resolved.append(delta[delta > 0] / ulp[delta > 0])
            frac = delta / r
            k = int(np.argmax(frac))
            if frac[k] > worst:
                worst, where = float(frac[k]), f"wall {w}, sphere {k}"
    if not finite:
        nan = float("nan")
        return Health(float(np.asarray(s.time)), False, worst, where, nan, nan, nan, nan)
    mass = np.asarray(params.density)[np.asarray(run.layout.particle_material)] * (
        4.0 / 3.0 * np.pi * r**3)
    if live is not None:  # what is left of the scene
        mass, x, v, r = mass[live], x[live], v[live], r[live]
    ke = float(0.5 * np.sum(mass * np.sum(v**2, axis=1)))
    pe = float(-np.sum(mass * (x @ np.asarray(params.gravity, float))))
    speed = float(np.max(np.linalg.norm(v, axis=1))) if len(v) else 0.0
    extent = float(np.max(np.ptp(x, axis=0)) + 2 * np.max(r)) if len(x) else 0.0
    ratios = np.concatenate(resolved) if resolved else np.zeros(0)
    ulps = float(np.median(ratios)) if ratios.size else float("inf")
    return Health(float(np.asarray(s.time)), True, worst, where, ke, ke + pe, speed, extent,
                  ulps)


def contact_steps(run, params, speed: float, wall_speed: float = 0.0) -> float:
    """Steps of ``run``'s dt per undamped Hertz contact of its stiffest, lightest pair when
    spheres move at up to ``speed`` and walls at up to ``wall_speed`` (m/s): the smallest sphere
    (with the lightest particle material) against each particle material in use at 2 ``speed``
    (head-on; R_eq = r/2, m_eq = m/2; with two spheres or more) and each wall material at
    ``speed + wall_speed`` (R_eq = r, m_eq = m). inf when nothing moves."""
    from diffdem.contact import hertz_stiffness
    from diffdem.materials import effective_modulus, sphere_mass
    from diffdem.scales import hertz_impact

    E, nu = np.asarray(params.youngs_modulus, float), np.asarray(params.poisson_ratio, float)
    mine = np.unique(np.asarray(run.layout.particle_material))
    walls = np.unique(np.asarray(run.layout.wall_material)) if len(params.walls) else []
    r = float(np.min(np.asarray(params.radius, float)))
    m = float(sphere_mass(r, float(np.min(np.asarray(params.density, float)[mine]))))
    shortest = float("inf")
    others = mine if len(np.asarray(run.state.position)) > 1 else []
    for a in mine:
        for b, r_eq, m_eq, v in ([(b, r / 2, m / 2, 2 * speed) for b in others]
                                 + [(b, r, m, speed + wall_speed) for b in walls]):
            e_eq = float(effective_modulus(E[a], nu[a], E[b], nu[b]))
            if v > 0 and np.isfinite(e_eq) and e_eq > 0:
                kn = float(hertz_stiffness(e_eq, r_eq))
                shortest = min(shortest, float(hertz_impact(m_eq, kn, v).duration))
    return shortest / float(run.spec.model.dt)


#: steps per contact a suggested cure resolves (at the run's speed scale): where the input checks
#: stop warning (``scales.check_time_step``)
CURE_STEPS = 40


def speed_scale(params, reference: Health | None, wall_speed: float = 0.0,
                h: Health | None = None) -> float:
    """The speed a run can make (m/s): the fastest of the reference state's spheres, the walls
    and the free fall across the packing (without a reference: ``h``'s top speed, if finite)."""
    g = float(np.linalg.norm(np.asarray(params.gravity, float)))
    if reference is not None and reference.finite:
        return max(reference.max_speed, wall_speed, np.sqrt(2 * g * reference.extent))
    own = h.max_speed if h is not None and h.finite else 0.0
    extent = h.extent if h is not None and h.finite else 0.0
    return max(own, wall_speed, np.sqrt(2 * g * extent))


def cure_dt(dt: float, steps: float) -> float | None:
    """A time step that resolves a contact that ``dt`` resolves with ``steps`` steps
    (:func:`contact_steps` at the run's speed scale) with :data:`CURE_STEPS`, and is at most
    half of ``dt`` (s); None when nothing moves (``steps`` infinite)."""
    if not np.isfinite(steps):
        return None
    return min(dt * steps / CURE_STEPS, dt / 2)


def check(run, params, max_overlap: float = MAX_OVERLAP, reference: Health | None = None,
          wall_speed: float = 0.0, min_contact_steps: float = MIN_CONTACT_STEPS) -> Health:
    """:func:`health`, raising :class:`diffdem.errors.Unstable` (a SimulationError) when the
    run cannot be trusted (``reference``: the health of an earlier state of the same run;
    ``wall_speed``: the fastest wall surface, m/s; ``min_contact_steps``: the fewest steps per
    contact accepted at the run's top speed, :func:`contact_steps`). The error names the check
    that failed (``cause``) and, where a smaller time step is the likely cure, a dt that
    resolves the contacts at the run's speed scale (``cure_dt``, :func:`cure_dt`)."""
    h = health(run, params)
    dt = run.spec.model.dt
    scale = speed_scale(params, reference, wall_speed, h)
    steps_at_scale = contact_steps(run, params, scale, wall_speed)
    cure = cure_dt(dt, steps_at_scale)
    advice = ("" if cure is None else
              f"; dt <= {cure:.3g} s resolves the contacts at this run's speeds (up to "
              f"{scale:.3g} m/s) with {CURE_STEPS} steps")
    if not h.finite:
        raise Unstable(f"the state became non-finite by t = {h.time:.6g} s: the time "
                       f"step dt = {dt:.4g} s is above the critical one (unstable){advice}",
                       "non-finite", cure)
    if h.max_overlap > max_overlap:
        resolved = steps_at_scale >= CURE_STEPS
        raise Unstable(f"an overlap of {100 * h.max_overlap:.3g} % of a radius "
                       f"({h.where}) at t = {h.time:.6g} s exceeds "
                       f"{100 * max_overlap:.3g} %: "
                       + ("the contacts are too soft for these speeds (dt = "
                          f"{dt:.4g} s already resolves them with {steps_at_scale:.0f} steps): "
                          "raise the stiffness" if resolved else
                          f"dt = {dt:.4g} s is too long to resolve the contacts{advice}")
                       + " (spheres may pass through walls or each other)",
                       "overlap", None if resolved else cure)
    if reference is not None and reference.finite:
        blow_up = (f"dt = {dt:.4g} s is above the critical time step (a contact taken in a "
                   f"step or two throws the spheres off){advice}")
        moving = any(isinstance(w, Moving) for w in params.walls)
        if not moving:
            allowed = reference.mechanical_energy + ENERGY_SLACK * max(
                abs(reference.mechanical_energy), reference.kinetic_energy, 1e-300)
            if h.mechanical_energy > allowed:
                raise Unstable(f"the energy grew from {reference.mechanical_energy:.4g} J "
                               f"to {h.mechanical_energy:.4g} J by t = {h.time:.6g} s with "
                               f"no moving wall to supply it: {blow_up}", "energy", cure)
        if scale > 0 and h.max_speed > SPEED_FACTOR * scale:
            raise Unstable(f"a sphere moves at {h.max_speed:.4g} m/s at t = {h.time:.6g} s, "
                           f"more than {SPEED_FACTOR:g} x the run's speed scale "
                           f"({scale:.3g} m/s): {blow_up}", "speed", cure)
    top = max(h.max_speed, reference.max_speed if reference is not None
              and reference.finite else 0.0)
    steps = contact_steps(run, params, top, wall_speed)
    if steps < min_contact_steps:
        fix = cure_dt(dt, steps)  # (below dt / 4 here: the cap does not bind)
        raise Unstable(f"dt = {dt:.4g} s resolves the shortest contact (spheres at up "
                       f"to {top:.3g} m/s, walls at {wall_speed:.3g} m/s) with "
                       f"{steps:.3g} steps, fewer than {min_contact_steps:g}: the "
                       "restitution and the peak forces are then off by per cents to "
                       f"tens of per cents; choose dt <= {fix:.3g} s", "contact steps", fix)
    return h
