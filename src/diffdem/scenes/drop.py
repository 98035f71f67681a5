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
import numpy as np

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
    # the sensor (used when DropSetup.sensor): the plate's mass on the sensor's spring-dashpot
    plate_mass: float = 0.02
    sensor_stiffness: float = 0.02 * (2.0 * 3.141592653589793 * 40e3) ** 2  # N/m (40 kHz)
    sensor_damping_ratio: float = 0.03
    # e(v_in) = restitution + restitution_slope * v_in (used when restitution_law = "linear")
    restitution_slope: float = 0.0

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
        check_positive(self.plate_mass, "sensor.plate_mass")
        check_positive(self.sensor_stiffness, "sensor.stiffness")
        check_range(self.sensor_damping_ratio, "sensor.damping_ratio", 0.0, 1.0,
                    closed=(True, False))
        check_range(self.restitution_slope, "contact.restitution_slope", -float("inf"),
                    float("inf"), closed=False)
        self._check_scales()
        return self

    def _check_scales(self):
        """Each value in range, the first impact they make must still be a number that
        arithmetic on it cannot overflow: a radius or a height with its unit wrong by
        powers of ten makes the mass, the speed or the Hertz peak absurd."""
        import math

        from diffdem.scales import hertz_impact

        with np.errstate(all="ignore"):
            try:
                m = float(sphere_mass(self.radius, self.density))
                v = math.sqrt(2.0 * self.gravity * self.drop_height)
                e_eq = float(effective_modulus(self.youngs_modulus, self.poisson_ratio,
                                               self.plate_youngs_modulus,
                                               self.plate_poisson_ratio))
                kn = float(hertz_stiffness(e_eq, self.radius))
                hit = hertz_impact(m, kn, v)
                scales = (m, v, float(hit.force_max), float(hit.duration))
                depth = float(hit.delta_max) / self.radius
            except (OverflowError, ZeroDivisionError, ValueError):
                scales, depth = (math.nan,), math.nan
        given = ", ".join(f"{k} = {plain(getattr(self, f))}" for k, f in (
            ("ball.radius", "radius"), ("ball.density", "density"),
            ("ball.youngs_modulus", "youngs_modulus"), ("test.drop_height", "drop_height"),
            ("test.gravity", "gravity")))
        if all(math.isfinite(x) and 1e-100 < x < 1e100 for x in scales) and not depth < 0.5:
            raise InputError(f"{given} give a first impact that overlaps by {depth:.3g} of the "
                             "ball's radius (Hertz contact holds for small overlaps): check "
                             "their units (m, kg/m³, Pa, m, m/s²)")
        flight = math.sqrt(2.0 * self.drop_height / self.gravity) if self.gravity > 0 else 0.0
        if (all(math.isfinite(x) and 1e-100 < x < 1e100 for x in scales)
                and not scales[3] < flight):
            raise InputError(f"{given} give a first contact of {scales[3]:.3g} s, longer than "
                             f"the {flight:.3g} s fall before it (an impact lasts microseconds "
                             "to milliseconds): check their units (m, kg/m³, Pa, m, m/s²)")
        if not all(math.isfinite(x) and 1e-100 < x < 1e100 for x in scales):
            raise InputError(f"{given} give a first impact whose mass, speed, peak force or "
                             "contact time is beyond 1e100 (or below 1e-100) in SI units: check "
                             "their units (m, kg/m³, Pa, m, m/s²)")

    def replace(self, **kw) -> DropParams:
        return DropParams(**{**self.__dict__, **kw})


@dataclass(frozen=True)
class DropSetup:
    """Static options: how many impacts, the tension variant and the contact resolution."""

    impacts: int = 3
    tension: str = "allow"
    steps_per_contact: int = 1000  # steps over the contact window of each impact
    damping: str = "exact"  # "exact": e is the rebound of this variant; "tsuji": eq. (10) as is
    sensor: bool = False  # False: a rigid-backed plate read directly; True: the plate on a sensor
    restitution_law: str = "constant"  # or "linear": e(v_in) = e_0 + e_1 v_in

    def __post_init__(self):
        if self.restitution_law not in RESTITUTION_LAWS:
            raise InputError(f"contact.restitution_law must be one of {RESTITUTION_LAWS}, got "
                             f"{self.restitution_law!r}")
        check_tension(self.tension)
        if self.damping not in DAMPING_RULES:
            raise InputError(f"damping must be one of {DAMPING_RULES}, got {self.damping!r}")
        if not (isinstance(self.steps_per_contact, int) and self.steps_per_contact >= 20):
            raise InputError(f"steps_per_contact must be an integer >= 20, got "
                             f"{plain(self.steps_per_contact)}")
        if not (isinstance(self.impacts, int) and self.impacts >= 1):
            raise InputError(f"test.impacts must be an integer >= 1, got {plain(self.impacts)}")


#: how e depends on the impact speed
RESTITUTION_LAWS = ("constant", "linear")
#: the sensor models ``[sensor] model`` accepts
SENSOR_MODELS = ("auto", "ideal", "mass-spring")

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
        "restitution_law": Key(STRING, _S.restitution_law, "–",
                               "how e depends on the impact speed v_in. `\"constant\"`: one e_n. "
                               "`\"linear\"`: e(v_in) = e_0 + e_1 v_in; `fit-restitution` "
                               "then fits both (e_0 is reported as `e_n`)",
                               choices=RESTITUTION_LAWS),
        "restitution_slope": Key(NUMBER, _D.restitution_slope, "s/m",
                                 "e_1 of the linear law (what `drop` simulates; the fit starts "
                                 "from 0)"),
    },
    "sensor": {
        "model": Key(STRING, "auto", "–",
                     "how the plate force reaches the record. `\"ideal\"`: the record is the "
                     "contact force. `\"mass-spring\"`: the plate (mass m_p) sits on the "
                     "sensor's spring k_s and dashpot (damping ratio ζ); the record is the "
                     "force on the sensor, which rings after each impact. `\"auto\"`: "
                     "`fit-restitution` looks for that ringing after the impacts and uses the "
                     "mass-spring model when it finds it; `drop` simulates the mass-spring "
                     "model only when all three values below are given",
                     choices=SENSOR_MODELS),
        "plate_mass": Key(NUMBER, None, "kg", "mass of the plate on the sensor (with the "
                          "sensor's own moving mass); omitted: fitted", **_POSITIVE),
        "stiffness": Key(NUMBER, None, "N/m", "stiffness of the sensor under the plate "
                         "(resonance f = √(k_s/m_p)/2π); omitted: fitted", **_POSITIVE),
        "damping_ratio": Key(NUMBER, None, "–", "damping ratio ζ of the plate on the sensor; "
                             "omitted: fitted", lo=0.0, hi=1.0, open=(False, True)),
    },
}
#: (table, key) -> the DropParams field it sets
DROP_FIELDS = {("ball", "radius"): "radius", ("ball", "density"): "density",
               ("ball", "youngs_modulus"): "youngs_modulus",
               ("ball", "poisson_ratio"): "poisson_ratio",
               ("plate", "youngs_modulus"): "plate_youngs_modulus",
               ("plate", "poisson_ratio"): "plate_poisson_ratio",
               ("contact", "restitution"): "restitution", ("contact", "friction"): "friction",
               ("test", "drop_height"): "drop_height", ("test", "gravity"): "gravity",
               ("contact", "restitution_slope"): "restitution_slope",
               ("sensor", "plate_mass"): "plate_mass",
               ("sensor", "stiffness"): "sensor_stiffness",
               ("sensor", "damping_ratio"): "sensor_damping_ratio"}



class DropResult(NamedTuple):
    impact_time: jnp.ndarray  # (K,) s, contact onset
    peak_force: jnp.ndarray  # (K,) N, of the recorded force (the sensor's, with a sensor)
    contact_duration: jnp.ndarray  # (K,) s, onset to the ball's return to the plate's rest level
    v_in: jnp.ndarray  # (K,) m/s
    v_out: jnp.ndarray  # (K,) m/s
    restitution: jnp.ndarray  # (K,) of the ball, v_out / v_in
    separated: jnp.ndarray  # (K,) bool: the ball left within the window (else not trustworthy)
    grid_time: jnp.ndarray  # (K, S+1) s since each onset: the contact grid
    force: jnp.ndarray  # (K, S+1) N, recorded force on each contact grid (onset at index 0)
    material_restitution: jnp.ndarray  # (K,) the e the contact law was given at each impact
    ring: jnp.ndarray  # (K, 2) plate displacement (m) and velocity (m/s) at the grid's end
    contact_force: jnp.ndarray  # (K, S+1) N, the contact force itself (= force without sensor)
    sensor: jnp.ndarray  # (3,) k_s (N/m), c_s (N s/m), m_p (kg); (0,) without a sensor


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


def _one_impact(p: DropParams, alpha, kn, mass, v_in, steps: int, tension: str,
                sensor: tuple | None):
    """One contact from onset, the plate at rest; with ``sensor`` = (k_s, c_s, m_p) the plate
    moves on the sensor and the recorded force is the sensor's, k_s y_p + c_s y_p'."""
    d_star = (mass * v_in**2 / kn) ** 0.4
    window = _contact_window_scaled(alpha) * d_star / v_in
    g = p.gravity
    zero = jnp.zeros_like(v_in)

    # state: ball position y (down, from the plate's rest surface) and speed; with a sensor
    # also the plate's displacement y_p and speed v_p (without one the plate stays at rest and
    # its two zeros are left out of the carry)
    def accel(y, v, yp, vp):
        if sensor is None:
            fn, _ = normal_force(y, v, kn, mass, alpha, tension)
            return g - fn / mass, None, fn
        ks, cs, mp = sensor
        fn, _ = normal_force(y - yp, v - vp, kn, mass, alpha, tension)
        f_sensor = ks * yp + cs * vp
        return g - fn / mass, (fn - f_sensor) / mp, jnp.stack([f_sensor, fn, y - yp])

    def body(carry, h):
        y, v, a, plate = carry
        y1 = y + v * h + 0.5 * a * h**2
        if sensor is None:
            a1, _, f1 = accel(y1, v + a * h, None, None)
            plate1 = plate
        else:
            yp, vp, ap = plate
            yp1 = yp + vp * h + 0.5 * ap * h**2
            # damping (and the sensor's dashpot) evaluated at the predicted velocities
            a1, ap1, f1 = accel(y1, v + a * h, yp1, vp + ap * h)
            plate1 = (yp1, vp + 0.5 * (ap + ap1) * h, ap1)
        v1 = v + 0.5 * (a + a1) * h
        return (y1, v1, a1, plate1), f1

    a0, ap0, f0 = accel(zero, v_in, zero, zero)
    plate0 = () if sensor is None else (zero, zero, ap0)

    def run(grid):
        (y_end, v_end, _, plate), forces = jax.lax.scan(body, (zero, v_in, a0, plate0),
                                                        jnp.diff(grid))
        yp_end, vp_end = (zero, zero) if sensor is None else plate[:2]
        # the ball's free flight since it left: back out its return to the plate's rest level
        # (the overlap's zero without a sensor) and its speed there exactly
        v_out = jnp.sqrt(jnp.maximum(v_end**2 - 2.0 * g * y_end, 0.0))
        t_back = 2.0 * y_end / (jnp.abs(v_end) + v_out)  # < 0: separated before the end
        separated = (y_end < 0) & (v_end < 0)
        if sensor is not None:
            separated &= (y_end - yp_end < 0) & (v_end - vp_end < 0)
        # (S+1,), or (S+1, 3) with a sensor: sensor force, contact force, overlap
        forces = jnp.concatenate([f0[None], forces])
        return window + t_back, v_out, separated, forces, jnp.stack([yp_end, vp_end])

    if tension == "allow":
        # locate the separation on a quarter of the steps, then grade the grid around it
        grid_a = window * jnp.asarray(contact_grid(max(steps // 4, 20)))
        dur_a, _, sep_a, out_a, _ = run(grid_a)
        if sensor is not None:
            # the overlap ends a little before the ball is back at the plate's rest level (the
            # plate is displaced): take its own zero crossing, interpolated between two steps
            d = out_a[:, 2]
            i = jnp.clip(jnp.argmax((d <= 0) & (jnp.arange(d.shape[0]) > 0)), 1, d.shape[0] - 1)
            frac = d[i - 1] / jnp.where(d[i - 1] - d[i] > 0, d[i - 1] - d[i], 1.0)
            dur_a = grid_a[i - 1] + jnp.clip(frac, 0.0, 1.0) * (grid_a[i] - grid_a[i - 1])
        r = jnp.where(sep_a, jnp.clip(dur_a / window, 0.05, 0.98), 0.98)
        grid = window * separation_grid(steps, r)
    else:
        # clamped: the force reaches zero with finite slope before the overlap does; the
        # separation itself is smooth and the onset grading alone gives second order
        grid = window * jnp.asarray(contact_grid(steps))
    duration, v_out, separated, forces, ring = run(grid)
    forces, contact = (forces, forces) if sensor is None else (forces[:, 0], forces[:, 1])
    k = jnp.clip(jnp.argmax(forces), 1, forces.shape[0] - 2)
    peak = _parabola_peak(grid, forces, k)
    return peak, duration, v_out, separated, grid, forces, ring, contact


def sensor_constants(p: DropParams):
    """(k_s, c_s, m_p) of the plate on its sensor: c_s = 2 ζ sqrt(k_s m_p)."""
    ks, mp = p.sensor_stiffness, p.plate_mass
    return ks, 2.0 * p.sensor_damping_ratio * jnp.sqrt(ks * mp), mp


def simulate_drop(p: DropParams, setup: DropSetup = DropSetup()) -> DropResult:
    """Simulate ``setup.impacts`` impacts of a ball dropped from rest. Pure and jittable.

    With ``setup.sensor`` the plate rests on the sensor's spring-dashpot (``plate_mass``,
    ``sensor_stiffness``, ``sensor_damping_ratio``); the contact law is the same (it sees the
    plate as a wall, its damping mass the ball's), the plate is taken at rest at each onset (its
    ringing has decayed over the flight; :func:`ring_remaining` says by how much) and the
    recorded force is the sensor's. Under ``restitution_law = "linear"`` impact k's contact law
    gets e = restitution + restitution_slope * v_in,k.
    """
    mass = sphere_mass(p.radius, p.density)
    e_eq = effective_modulus(p.youngs_modulus, p.poisson_ratio, p.plate_youngs_modulus,
                             p.plate_poisson_ratio)
    kn = hertz_stiffness(e_eq, p.radius)  # R_eq = r against a flat plate
    v0 = jnp.sqrt(2.0 * p.gravity * p.drop_height)
    t0 = jnp.sqrt(2.0 * p.drop_height / p.gravity)
    sensor = sensor_constants(p) if setup.sensor else None
    lo = min_restitution(setup.tension)
    constant = setup.restitution_law == "constant"
    alpha_c = damping_alpha(p.restitution, setup.tension, setup.damping) if constant else None

    def impact(carry, _):
        t_on, v_in = carry
        if constant:
            e, alpha = jnp.asarray(p.restitution, float), alpha_c
        else:
            e = jnp.clip(p.restitution + p.restitution_slope * v_in, lo * (1 + 1e-9),
                         1.0 - 1e-9)
            alpha = damping_alpha(e, setup.tension, setup.damping)
        peak, dur, v_out, sep, grid, forces, ring, contact = _one_impact(
            p, alpha, kn, mass, v_in, setup.steps_per_contact, setup.tension, sensor)
        t_next = t_on + dur + 2.0 * v_out / p.gravity
        out = (t_on, peak, dur, v_in, v_out, sep, grid, forces, e, ring)
        return (t_next, v_out), out + ((contact,) if setup.sensor else ())

    _, out = jax.lax.scan(impact, (t0, v0), None, length=setup.impacts)
    t_on, peak, dur, v_in, v_out, sep, grid, forces, e, ring = out[:10]
    contact = out[10] if setup.sensor else forces
    consts = jnp.stack(sensor) if setup.sensor else jnp.zeros(0)
    return DropResult(t_on, peak, dur, v_in, v_out, v_out / v_in, sep, grid, forces, e, ring,
                      contact, consts)


def _free_ring(tau, state, consts):
    """Sensor force of the freely ringing plate, ``tau`` s after ``state`` = (y_p, v_p)."""
    ks, cs, mp = consts[0], consts[1], consts[2]
    omega = jnp.sqrt(ks / mp)
    zeta = cs / (2.0 * jnp.sqrt(ks * mp))
    wd = omega * jnp.sqrt(1.0 - zeta**2)
    y0, v0 = state[0], state[1]
    decay = jnp.exp(-zeta * omega * tau)
    c, s = jnp.cos(wd * tau), jnp.sin(wd * tau)
    y = decay * (y0 * c + (v0 + zeta * omega * y0) / wd * s)
    v = decay * (v0 * c - (zeta * omega * v0 + omega**2 * y0) / wd * s)
    return ks * y + cs * v


def ring_remaining(result: DropResult):
    """(K-1,) fraction of each impact's ringing amplitude left at the next onset (0: none)."""
    gap = result.impact_time[1:] - result.impact_time[:-1] - result.grid_time[:-1, -1]
    if result.sensor.shape[0] == 0:
        return jnp.zeros_like(gap)
    rate = result.sensor[1] / (2.0 * result.sensor[2])  # zeta omega = c_s / (2 m_p)
    return jnp.exp(-rate * gap)


def sample_force(result: DropResult, times):
    """Recorded force (N) at arbitrary sample times, e.g. a sensor's own time stamps.

    Linear interpolation on each contact grid (~0.004 t_c spacing: relative error ~1e-5),
    zero in free flight; with a sensor, the plate's free ringing after each contact grid (in
    closed form, until the next onset). Differentiable in the parameters and the impact times.
    """
    times = jnp.asarray(times)
    with_sensor = result.sensor.shape[0] == 3  # static
    next_on = jnp.concatenate([result.impact_time[1:], jnp.full((1,), jnp.inf)])

    def one(t_on, grid, f, ring, t_next):
        inside = jnp.interp(times, t_on + grid, f, left=0.0, right=0.0)
        if not with_sensor:
            return inside
        tau = times - t_on - grid[-1]
        after = (tau > 0) & (times < t_next)
        rung = _free_ring(jnp.where(after, tau, 0.0), ring, result.sensor)
        return inside + jnp.where(after, rung, 0.0)

    return jnp.sum(jax.vmap(one)(result.impact_time, result.grid_time, result.force,
                                 result.ring, next_on), axis=0)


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
