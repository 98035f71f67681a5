"""Synthetic drop-test records from an independent model: scipy ``solve_ivp``, not diffdem.

The fit must be shown to recover e on data that diffdem's own integrator did not make, or a bug
shared by simulator and fit would cancel. This module therefore shares no code with
``diffdem.scenes.drop``, ``diffdem.contact`` or ``diffdem.restitution``: the pair properties,
the Hertz-Tsuji force and the damping coefficient are written out again below from docs/model.md
(eqs. 1-4, 8-10), each contact is integrated by DOP853 with event detection of the separation
(rtol 1e-12), and free flight is the exact parabola. For the clamped variant the damping
coefficient that gives the requested e is found by root-finding on solve_ivp collisions.

A record mimics a sensor: samples at a fixed rate with a random phase, starting some time before
the release (``pre_release``), plus a constant offset and white Gaussian noise.

Real set-ups differ from that ideal in three ways, each off by default (the defaults reproduce
the ideal records bit for bit, random draws included):

- ``plate_mass > 0``: the ball hits a plate of that mass sitting on the sensor, a spring-dashpot
  of natural frequency ``sensor_frequency`` and damping ratio ``sensor_damping_ratio``. The
  record is the force the sensor transmits, which rings on after the ball has left, and the
  ball rebounds a little slower than the material's e because the plate keeps some energy.
  The contact is integrated with the plate (four states, DOP853, rtol 1e-11); the plate's free
  ringing between contacts and the ball's flight are in closed form, and the next contact
  starts where the parabola meets the ringing plate (``_next_onset``).
- ``drift``, ``hum_amplitude`` / ``hum_harmonics``: a sensor zero that drifts linearly and
  carries mains hum, so a fit cannot assume a flat baseline.
- ``restitution_slope``: e grows (or falls) linearly with the impact speed (the ball's relative
  to the plate), as measured for many materials, so the impacts of one record do not share
  one e.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq


@dataclass(frozen=True)
class SyntheticDrop:
    """What to simulate and how to sample it. SI units; the sensor and baseline fields are
    checked on construction."""

    restitution: float = 0.68
    radius: float = 3.0e-3
    density: float = 2656.0
    youngs_modulus: float = 77e9
    poisson_ratio: float = 0.19
    plate_youngs_modulus: float = 210e9
    plate_poisson_ratio: float = 0.30
    drop_height: float = 0.010
    gravity: float = 9.81
    tension: str = "allow"
    impacts: int = 4  # contacts simulated; the record ends a little after the last one
    sample_rate: float = 1e6
    noise: float = 0.1  # N, standard deviation of the white sensor noise
    offset: float = 0.0  # N, sensor zero
    pre_release: float = 5e-3  # s recorded before the release
    post: float = 2e-3  # s recorded after the last contact ends
    restitution_slope: float = 0.0  # s/m: e = restitution + slope * the impact's approach speed
    plate_mass: float = 0.0  # kg on the sensor spring; 0 = ideal rigid sensor
    sensor_frequency: float = 40e3  # Hz, undamped natural frequency of the plate on the sensor
    sensor_damping_ratio: float = 0.03  # of the plate on the sensor, in [0, 1)
    drift: float = 0.0  # N/s, linear drift of the sensor zero (zero at mid-record)
    hum_amplitude: float = 0.0  # N, mains hum at hum_frequency
    hum_frequency: float = 50.0  # Hz
    hum_harmonics: tuple[float, ...] = ()  # N, amplitudes of the 2nd, 3rd, ... harmonics of the hum

    def __post_init__(self):
        object.__setattr__(self, "hum_harmonics", tuple(float(a) for a in self.hum_harmonics))
        _check_fields(self)


def _check_fields(s: SyntheticDrop):
    """Refuse, by name, a set-up the model below cannot represent (NaN fails every test)."""
    rules = [
        ("plate_mass", s.plate_mass >= 0 and math.isfinite(s.plate_mass), "finite and >= 0"),
        ("sensor_frequency", 0 < s.sensor_frequency < math.inf, "finite and > 0"),
        ("sensor_damping_ratio", 0 <= s.sensor_damping_ratio < 1,
         "in [0, 1): the plate's ringing between contacts is written for an underdamped sensor"),
        ("hum_frequency", 0 < s.hum_frequency < math.inf, "finite and > 0"),
        ("restitution_slope", math.isfinite(s.restitution_slope), "finite"),
        ("drift", math.isfinite(s.drift), "finite"),
        ("hum_amplitude", math.isfinite(s.hum_amplitude), "finite"),
        ("hum_harmonics", all(math.isfinite(a) for a in s.hum_harmonics), "finite amplitudes"),
    ]
    for name, ok, need in rules:
        if not ok:
            raise ValueError(f"SyntheticDrop.{name} must be {need}, got {getattr(s, name)!r}")


def _alpha_tsuji(e: float) -> float:
    ln_e = math.log(e)
    return -math.sqrt(5.0) * ln_e / math.sqrt(ln_e**2 + math.pi**2)


def _scaled_restitution(alpha: float, clamp: bool) -> float:
    """Restitution of u'' = -(u^1.5 + alpha u^0.25 u'), u(0)=0, u'(0)=1 (optionally clamped)."""

    def rhs(_t, y):
        u, up = y
        if u <= 0:
            return [up, 0.0]
        f = u**1.5 + alpha * u**0.25 * up
        return [up, -(max(f, 0.0) if clamp else f)]

    def leave(_t, y):
        return y[0]

    leave.terminal, leave.direction = True, -1
    sol = solve_ivp(rhs, (0, 1e3), [1e-13, 1.0], method="DOP853", events=leave, rtol=1e-11,
                    atol=1e-14)
    return float(-sol.y_events[0][0][1])


def damping_alpha(e: float, tension: str) -> float:
    if tension == "allow":
        return _alpha_tsuji(e)
    return brentq(lambda a: _scaled_restitution(a, True) - e, 0.0, 40.0, xtol=1e-13)


_alpha = lru_cache(maxsize=None)(damping_alpha)  # the clamped inverse is a root-finding


def _force_law(kn, c0, clamp):
    """Hertz-Tsuji normal force F_n(d, d') of an overlap array: zero out of contact."""

    def force(d, dd):
        dpos = np.maximum(d, 0.0)
        f = kn * dpos**1.5 + c0 * dpos**0.25 * dd
        if clamp:
            f = np.maximum(f, 0.0)
        return np.where(d > 0, f, 0.0)

    return force


def _contact(d_v0, m, kn, alpha, g, clamp):
    """One contact from onset (overlap 0, speed v0 > 0 into the plate): dense solution."""
    c0 = alpha * math.sqrt(m * kn)
    force = _force_law(kn, c0, clamp)

    def rhs(_t, y):
        d, dd = y
        if d <= 0:
            return [dd, g]
        f = kn * d**1.5 + c0 * d**0.25 * dd
        return [dd, g - (max(f, 0.0) if clamp else f) / m]

    def leave(_t, y):
        return y[0]

    leave.terminal, leave.direction = True, -1
    v0 = d_v0
    d_star = (m * v0**2 / kn) ** 0.4
    t_scale = d_star / v0
    sol = solve_ivp(rhs, (0.0, 1e3 * t_scale), [0.0, v0], method="DOP853", events=leave,
                    dense_output=True, rtol=1e-12, atol=[1e-12 * d_star, 1e-12 * v0],
                    first_step=1e-4 * t_scale, max_step=0.01 * t_scale)
    # the event at t = 0 (d = 0 going up from zero) is not a crossing downwards; take the last
    t_off = float(sol.t_events[0][-1])
    v_out = float(-sol.y_events[0][-1][1])
    return sol.sol, force, t_off, v_out


class Plate(NamedTuple):
    """The sensor's top plate on its spring-dashpot (k_s = m_p w^2, c_s = 2 zeta sqrt(k_s m_p))."""

    mass: float
    stiffness: float
    damping: float
    omega: float  # rad/s, undamped
    zeta: float


def sensor_plate(s: SyntheticDrop) -> Plate:
    """The plate and sensor constants of a set-up: f = sqrt(k_s/m_p)/2pi and zeta as given."""
    omega = 2.0 * math.pi * s.sensor_frequency
    stiffness = s.plate_mass * omega**2
    damping = 2.0 * s.sensor_damping_ratio * math.sqrt(stiffness * s.plate_mass)
    return Plate(s.plate_mass, stiffness, damping, omega, s.sensor_damping_ratio)


def _plate_contact(state0, m, kn, alpha, g, clamp, plate: Plate):
    """One contact with the sprung plate, from onset (overlap 0) to separation: dense solution.

    State (d, d', y_p, y_p'), downwards positive, y_p = 0 the plate's rest under its own weight
    (that weight is a constant preload of the sensor, not part of the record). The overlap
    d = y_b - y_p is integrated instead of the ball's y_b so that the force law reads it without
    the cancellation of two nearly equal positions; y_b'' = g - F_n/m and
    m_p y_p'' = F_n - k_s y_p - c_s y_p'. The contact law is the rigid case's: its damping
    coefficient c0 = alpha sqrt(m kn) takes the ball's mass, because the material's parameters
    do not know what the plate is mounted on.
    """
    c0 = alpha * math.sqrt(m * kn)
    mp, ks, cs = plate.mass, plate.stiffness, plate.damping

    def rhs(_t, y):
        d, dd, yp, vp = y
        f = 0.0
        if d > 0:
            f = kn * d**1.5 + c0 * d**0.25 * dd
            f = max(f, 0.0) if clamp else f
        ap = (f - ks * yp - cs * vp) / mp
        return [dd, g - f / m - ap, vp, ap]

    def leave(_t, y):
        return y[0]

    leave.terminal, leave.direction = True, -1
    v0 = state0[1]  # approach speed relative to the plate
    d_star = (m * v0**2 / kn) ** 0.4
    t_scale = d_star / v0
    y_scale = min(d_star, kn * d_star**1.5 / ks)  # plate travel: at most the ball's, or F*/k_s
    v_scale = y_scale * max(1.0 / t_scale, plate.omega)
    atol = [1e-12 * d_star, 1e-12 * v0, 1e-12 * y_scale, 1e-12 * v_scale]
    sol = solve_ivp(rhs, (0.0, 1e3 * t_scale), list(state0), method="DOP853", events=leave,
                    dense_output=True, rtol=1e-11, atol=atol, first_step=1e-4 * t_scale,
                    max_step=0.01 * t_scale)
    if not sol.t_events[0].size:
        raise RuntimeError(f"the ball did not leave the plate within {1e3 * t_scale:.3g} s")
    state = tuple(float(x) for x in sol.y_events[0][-1])
    return sol.sol, _force_law(kn, c0, clamp), float(sol.t_events[0][-1]), state


def _ring(y0, v0, plate: Plate):
    """The plate's free damped oscillation from (y0, y0'): tau -> (y, y'), and a bound on |y|.

    y = exp(-zeta w tau) (a cos w_d tau + b sin w_d tau), w_d = w sqrt(1 - zeta^2), so
    |y| <= sqrt(a^2 + b^2) for all tau >= 0 (used to bound where the ball can meet the plate).
    """
    sigma = plate.zeta * plate.omega
    wd = plate.omega * math.sqrt(1.0 - plate.zeta**2)
    a, b = y0, (v0 + sigma * y0) / wd

    def state(tau):
        tau = np.asarray(tau, dtype=float)
        decay, c, s = np.exp(-sigma * tau), np.cos(wd * tau), np.sin(wd * tau)
        y = decay * (a * c + b * s)
        return y, decay * ((b * wd - sigma * a) * c - (a * wd + sigma * b) * s)

    return state, math.hypot(a, b)


def _first_rise(gap, taus):
    """The first upward zero of gap between the grid points taus (after a negative value)."""
    g = gap(taus)
    rise = np.flatnonzero((g[:-1] < 0) & (g[1:] >= 0))
    if not rise.size:
        return None
    lo, hi = taus[rise[0]], taus[rise[0] + 1]
    return brentq(gap, lo, hi, xtol=1e-12 * (hi - lo), rtol=4 * np.finfo(float).eps)


def _next_onset(yb0, vb0, g, ring, bound, plate: Plate):
    """Time after separation at which the ball meets the ringing plate again.

    The onset is the first time d(tau) = y_b(tau) - y_p(tau) crosses 0 upwards, y_b the exact
    parabola from the separation (yb0, vb0) and y_p the closed-form ringing. Since
    |y_p| <= bound, a contact can only start while the ball is below -bound: just after the
    separation (a chatter of the rebounding plate) or when the ball comes back, and it must
    have started when the ball reaches +bound. d is scanned on a grid of 1/32 of a ringing
    period in those windows (geometrically finer towards the separation, where d starts at 0),
    and the first sign change is refined by brentq; a re-contact shorter than a grid step
    would be missed.
    """

    def gap(tau):
        return yb0 + vb0 * tau + 0.5 * g * tau**2 - ring(tau)[0]

    def reach(level):  # times at which the ball is at y = level, (earlier, later)
        disc = vb0**2 - 2.0 * g * (yb0 - level)
        root = math.sqrt(disc) if disc > 0 else 0.0
        return (-vb0 - root) / g, (-vb0 + root) / g, disc > 0

    bound += abs(float(gap(0.0)))  # the separation event's residual overlap: yb0 is within reach
    step = 2.0 * math.pi / (plate.omega * math.sqrt(1.0 - plate.zeta**2)) / 32.0
    t1, t2, leaves = reach(-bound)
    t3 = reach(bound)[1]
    # a ball still descending at separation (the plate dropped away faster) has t1 <= t2 <= 0
    windows = [(0.0, t1), (t2, t3)] if leaves else [(0.0, t3)]
    for lo, hi in ((max(lo, 0.0), hi) for lo, hi in windows if hi > 0):
        fine = lo + step * 2.0 ** -np.arange(40.0, 0.0, -1.0) if lo == 0.0 else []
        taus = np.unique(np.concatenate([[lo], fine, np.arange(lo, hi, step), [hi]]))
        tau = _first_rise(gap, taus[taus <= hi])
        if tau is not None:
            return tau
    raise RuntimeError("no onset found before the ball passed the plate's reach")


class Impact(NamedTuple):
    """One contact: times since release, ball speeds, and what the sensor reads."""

    onset: float
    duration: float
    v_in: float  # ball's speed at onset (downwards)
    v_out: float  # ball's speed at separation (upwards; < 0 if the plate dropped away faster)
    sol: object  # dense solution from onset: (d, d') rigid, (d, d', y_p, y_p') with a plate
    force: object  # contact law F_n(d, d')
    restitution: float  # the material e this contact's damping was set from
    sensor: object  # tau since onset -> sensor force during the contact
    ring: object  # tau since separation -> sensor force until the next onset (None: rigid)
    plate_in: tuple  # plate (y_p, y_p') at onset
    plate_out: tuple  # plate (y_p, y_p') at separation
    approach_speed: float  # ball's speed relative to the plate at onset (v_in when rigid)


def _impact_restitution(s: SyntheticDrop, approach: float, k: int) -> float:
    """The material e of impact k: a function of the speed the contact law sees, the ball's
    relative to the plate (the ball's own v_in unless the plate still moves at onset)."""
    e = s.restitution + s.restitution_slope * approach
    if not 0 < e < 1:
        raise ValueError(f"restitution + restitution_slope * approach speed = {s.restitution} + "
                         f"{s.restitution_slope} * {approach:.6g} = {e:.6g} at impact {k} is "
                         "outside (0, 1)")
    return e


def _rigid_impacts(s: SyntheticDrop, m, kn):
    """Impacts on an ideal sensor: the record is the contact force itself."""
    t = math.sqrt(2 * s.drop_height / s.gravity)
    v = math.sqrt(2 * s.drop_height * s.gravity)
    out = []
    for k in range(s.impacts):
        e = _impact_restitution(s, v, k)
        alpha = _alpha(e, s.tension)
        sol, force, dur, v_out = _contact(v, m, kn, alpha, s.gravity, s.tension == "clamp")

        def sensor(tau, sol=sol, force=force):
            d, dd = sol(tau)
            return force(d, dd)

        out.append(Impact(t, dur, v, v_out, sol, force, e, sensor, None, (0.0, 0.0), (0.0, 0.0),
                          v))
        t += dur + 2 * v_out / s.gravity
        v = v_out
    return out


def _plate_impacts(s: SyntheticDrop, m, kn):
    """Impacts on the sprung plate: each contact starts from the ringing the last one left."""
    plate = sensor_plate(s)
    t = math.sqrt(2 * s.drop_height / s.gravity)
    vb = math.sqrt(2 * s.drop_height * s.gravity)
    yp, vp = 0.0, 0.0
    out = []
    for k in range(s.impacts):
        e = _impact_restitution(s, vb - vp, k)
        alpha = _alpha(e, s.tension)
        sol, force, dur, (d, dd, yp_off, vp_off) = _plate_contact(
            (0.0, vb - vp, yp, vp), m, kn, alpha, s.gravity, s.tension == "clamp", plate)
        vb_off = dd + vp_off
        ring, bound = _ring(yp_off, vp_off, plate)

        def sensor(tau, sol=sol):
            y = sol(tau)
            return plate.stiffness * y[2] + plate.damping * y[3]

        def ringing(tau, ring=ring):
            y, v = ring(tau)
            return plate.stiffness * y + plate.damping * v

        out.append(Impact(t, dur, vb, -vb_off, sol, force, e, sensor, ringing, (yp, vp),
                          (yp_off, vp_off), vb - vp))
        if k + 1 < s.impacts:
            tau = _next_onset(yp_off + d, vb_off, s.gravity, ring, bound, plate)
            t += dur + tau
            yp, vp = (float(x) for x in ring(tau))
            vb = vb_off + s.gravity * tau
    return out


def _ball_and_pair(s: SyntheticDrop):
    """Ball mass and the pair's Hertz stiffness k_n (eqs. 2-3; flat plate: R_eq = r)."""
    m = s.density * 4.0 / 3.0 * math.pi * s.radius**3
    inv_e = (1 - s.poisson_ratio**2) / s.youngs_modulus
    inv_e += (1 - s.plate_poisson_ratio**2) / s.plate_youngs_modulus
    kn = 4.0 / 3.0 / inv_e * math.sqrt(s.radius)
    return m, kn


def simulate_contacts(s: SyntheticDrop) -> list[Impact]:
    """The impacts in order, times since release (see ``Impact``)."""
    m, kn = _ball_and_pair(s)
    return (_plate_impacts if s.plate_mass > 0 else _rigid_impacts)(s, m, kn)


def _sample(time, release, contacts, contact_only=False):
    """Noise-free sensor force at the sample times (the contact force when contact_only)."""
    force = np.zeros_like(time)
    for k, c in enumerate(contacts):
        on = release + c.onset
        lo, hi = np.searchsorted(time, [on, on + c.duration])
        tau = time[lo:hi] - release - c.onset
        if tau.size:
            force[lo:hi] = c.force(*c.sol(tau)[:2]) if contact_only else c.sensor(tau)
        if c.ring is not None and not contact_only:
            end = release + contacts[k + 1].onset if k + 1 < len(contacts) else math.inf
            top = np.searchsorted(time, end)
            force[hi:top] = c.ring(time[hi:top] - release - c.onset - c.duration)
    return force


def _baseline(s: SyntheticDrop, time, seed):
    """Sensor zero: offset + drift (t - t_mid) + sum_k a_k sin(2 pi k f t + phi_k), and its truth.

    The drift is counted from mid-record so that ``offset`` stays the record's mean zero. The hum
    phases come from their own generator (a child of ``seed``), so that they neither shift the
    noise draws of the ideal records nor depend on the record's length.
    """
    amps = (s.hum_amplitude, *s.hum_harmonics)
    child = np.random.SeedSequence(seed).spawn(1)[0]
    phases = np.random.default_rng(child).uniform(0.0, 2.0 * math.pi, size=len(amps))
    t_mid = 0.5 * (time[0] + time[-1])
    base = s.offset + s.drift * (time - t_mid)
    for k, (a, phi) in enumerate(zip(amps, phases, strict=True), start=1):
        if a != 0:
            base = base + a * np.sin(2.0 * math.pi * k * s.hum_frequency * time + phi)
    truth = {"baseline": base, "offset": s.offset, "drift": s.drift,
             "drift_reference_time": float(t_mid), "hum_frequency": s.hum_frequency,
             "hum_amplitudes": list(amps), "hum_phases": [float(p) for p in phases]}
    return base, truth


def make_record(s: SyntheticDrop, seed: int = 0):
    """(time, force, truth): a sampled record and the exact contact data behind it.

    force = clean_force + baseline + white noise; ``clean_force`` (= ``sensor_force_clean``) is
    what the sensor transmits, ``contact_force_clean`` the ball-plate force (the same for the
    ideal sensor). Per impact: ``v_in``/``v_out`` (ball speeds), ``restitution_ball`` (their
    ratio: ``restitution_material`` less gravity's impulse during the contact, about 1e-4 here,
    and the energy a plate keeps), ``approach_speed`` (relative to the plate) and the plate's
    (y_p, y_p') at onset and separation; the baseline's terms and hum phases.
    """
    rng = np.random.default_rng(seed)
    contacts = simulate_contacts(s)
    t_last, dur_last = contacts[-1].onset, contacts[-1].duration
    dt = 1.0 / s.sample_rate
    phase = rng.uniform(0.0, dt)
    release = s.pre_release + phase  # record clock: the first sample is at 0
    time = np.arange(0.0, release + t_last + dur_last + s.post, dt)
    clean = _sample(time, release, contacts)
    baseline, baseline_truth = _baseline(s, time, seed)
    force = clean + baseline + rng.normal(0.0, s.noise, size=time.shape)
    truth = {
        "release_time": release,
        "impact_time": [release + c.onset for c in contacts],
        "contact_duration": [c.duration for c in contacts],
        "v_in": [c.v_in for c in contacts],
        "v_out": [c.v_out for c in contacts],
        "restitution_ball": [c.v_out / c.v_in for c in contacts],
        "restitution_material": [c.restitution for c in contacts],
        "approach_speed": [c.approach_speed for c in contacts],
        "plate_state_in": [tuple(map(float, c.plate_in)) for c in contacts],
        "plate_state_out": [tuple(map(float, c.plate_out)) for c in contacts],
        "clean_force": clean,
        "sensor_force_clean": clean.copy(),
        "contact_force_clean": (clean.copy() if s.plate_mass == 0
                                else _sample(time, release, contacts, contact_only=True)),
        **baseline_truth,
    }
    return time, force, truth


def write_csv(path, time, force, digits: int = 6):
    """Write a record as CSV (``.csv.gz`` compresses); time to 1 ns, force to ``digits``."""
    from diffdem.io.records import write_record  # I/O only: nothing of the integrator

    write_record(path, time, force, time_format=".9f", force_digits=digits)
