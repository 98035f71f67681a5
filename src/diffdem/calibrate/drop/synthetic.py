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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq


@dataclass(frozen=True)
class SyntheticDrop:
    """What to simulate and how to sample it. SI units."""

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


def _contact(d_v0, m, kn, alpha, g, clamp):
    """One contact from onset (overlap 0, speed v0 > 0 into the plate): dense solution."""
    c0 = alpha * math.sqrt(m * kn)

    def force(d, dd):
        dpos = np.maximum(d, 0.0)
        f = kn * dpos**1.5 + c0 * dpos**0.25 * dd
        if clamp:
            f = np.maximum(f, 0.0)
        return np.where(d > 0, f, 0.0)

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


def simulate_contacts(s: SyntheticDrop):
    """Impacts as (onset time since release, duration, v_in, v_out, dense solution, force fn)."""
    m = s.density * 4.0 / 3.0 * math.pi * s.radius**3
    inv_e = (1 - s.poisson_ratio**2) / s.youngs_modulus
    inv_e += (1 - s.plate_poisson_ratio**2) / s.plate_youngs_modulus
    kn = 4.0 / 3.0 / inv_e * math.sqrt(s.radius)
    alpha = damping_alpha(s.restitution, s.tension)
    t = math.sqrt(2 * s.drop_height / s.gravity)
    v = math.sqrt(2 * s.drop_height * s.gravity)
    out = []
    for _ in range(s.impacts):
        sol, force, dur, v_out = _contact(v, m, kn, alpha, s.gravity, s.tension == "clamp")
        out.append((t, dur, v, v_out, sol, force))
        t += dur + 2 * v_out / s.gravity
        v = v_out
    return out


def make_record(s: SyntheticDrop, seed: int = 0):
    """(time, force, truth): a sampled record and the exact contact data behind it."""
    rng = np.random.default_rng(seed)
    contacts = simulate_contacts(s)
    t_last, dur_last = contacts[-1][0], contacts[-1][1]
    dt = 1.0 / s.sample_rate
    phase = rng.uniform(0.0, dt)
    release = s.pre_release + phase  # record clock: the first sample is at 0
    time = np.arange(0.0, release + t_last + dur_last + s.post, dt)
    force = np.zeros_like(time)
    for t_on, dur, _v, _vo, sol, fn in contacts:
        lo, hi = np.searchsorted(time, [release + t_on, release + t_on + dur])
        tau = time[lo:hi] - release - t_on
        if tau.size:
            d, dd = sol(tau)
            force[lo:hi] = fn(d, dd)
    clean = force.copy()
    force = force + s.offset + rng.normal(0.0, s.noise, size=time.shape)
    truth = {
        "release_time": release,
        "impact_time": [release + c[0] for c in contacts],
        "contact_duration": [c[1] for c in contacts],
        "v_in": [c[2] for c in contacts],
        "v_out": [c[3] for c in contacts],
        "clean_force": clean,
    }
    return time, force, truth


def write_csv(path, time, force, digits: int = 6):
    """Write a record as CSV (``.csv.gz`` compresses); time to 1 ns, force to ``digits``."""
    from diffdem.records import write_record  # I/O only: nothing of the integrator

    write_record(path, time, force, time_format=".9f", force_digits=digits)
