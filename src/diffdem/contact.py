"""The contact law of docs/model.md as small pure functions (one contact; vmap lifts them).

Sign conventions: ``n`` is the unit normal pointing from the other body to this sphere, the
overlap ``delta > 0`` in contact, ``v_rel`` is this sphere's contact-point velocity minus the
other body's. The returned force acts on this sphere; the other body gets its negative.

Gradient safety: delta^{1/4} and delta^{1/2} have infinite derivatives at delta = 0, and
``jnp.where`` alone still differentiates the unselected branch (0 * inf = NaN). Every fractional
power goes through :func:`positive_pow`, which feeds the power a harmless 1.0 outside contact
("double where").
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from diffdem.compilation import tangent_barrier


def positive_pow(x, p):
    """x**p for x > 0 and 0 otherwise, with a finite derivative everywhere."""
    pos = x > 0
    safe = jnp.where(pos, x, 1.0)
    return jnp.where(pos, _pow(safe, p), 0.0)


def _pow(x, p):
    """x**p for x > 0, by square roots for the exponents of the contact laws (exp/log otherwise).

    The Hertz-Tsuji force needs x^1.5 and x^0.25 at every contact of every step; two square roots
    and a product cost far less than pow's exp and log.
    """
    if isinstance(p, (int, float)):
        if p == 0.5:
            return jnp.sqrt(x)
        if p == 1.5:
            return x * jnp.sqrt(x)
        if p == 0.25:
            return jnp.sqrt(jnp.sqrt(x))
    return x**p


def safe_norm(v, axis=-1, keepdims=False):
    """|v| with derivative 0 (not NaN) at v = 0."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def hertz_stiffness(e_eq, r_eq):
    """k_n = 4/3 E_eq sqrt(R_eq) (eq. 2)."""
    return (4.0 / 3.0) * e_eq * jnp.sqrt(r_eq)


def normal_force(delta, delta_rate, kn, m_eq, alpha, tension: str = "allow"):
    """Hertz force plus Tsuji damping (eqs. 1, 8, 9): returns (F_n, c_n).

    ``delta_rate`` = d(delta)/dt (> 0 while approaching). ``tension="allow"`` lets the damped
    force turn slightly tensile before separation (then alpha(e) gives exactly e);
    ``tension="clamp"`` clamps the total at zero. Outside contact both are zero.
    """
    cn = alpha * jnp.sqrt(m_eq * kn) * positive_pow(delta, 0.25)
    fn = kn * positive_pow(delta, 1.5) + cn * delta_rate
    if tension == "clamp":
        fn = jnp.maximum(fn, 0.0)
    elif tension != "allow":
        raise ValueError(f"tension must be 'allow' or 'clamp', got {tension!r}")
    return jnp.where(delta > 0, fn, 0.0), cn


def tangential_stiffness(kt_modulus, r_eq, delta):
    """k_t = kt_modulus sqrt(R_eq delta) (Mindlin no-slip; see materials.tangential_modulus)."""
    return kt_modulus * positive_pow(r_eq * delta, 0.5)


def rotate_history(ft, n, twist_rate, dt):
    """Carry a stored tangential force into the current tangent plane.

    The component along the new normal is removed and the magnitude kept (the normal has turned
    with the bodies); the pair's mean spin about the normal (``twist_rate``, rad/s) turns it
    within the plane. Exact to first order in the rotation per step.
    """
    mag = safe_norm(ft)
    ft_plane = ft - jnp.sum(ft * n, axis=-1, keepdims=True) * n
    mag_plane = safe_norm(ft_plane)
    scale = jnp.where(mag_plane > 0, mag / jnp.where(mag_plane > 0, mag_plane, 1.0), 0.0)
    ft_plane = ft_plane * scale[..., None]
    return ft_plane + dt * twist_rate[..., None] * jnp.cross(n, ft_plane)


class TangentialResult(NamedTuple):
    force: jnp.ndarray  # (..., 3) total tangential force on this sphere (spring + damping)
    spring: jnp.ndarray  # (..., 3) the stored force for the next step
    sliding: jnp.ndarray  # (...,) bool, Coulomb cap active


def tangential_force(ft_old, n, v_t, twist_rate, kt, ct, fn, mu, dt, v_t_damp=None):
    """Incremental Mindlin force with Coulomb cap (eq. 7).

    spring <- R(spring) - k_t v_t dt; total = spring - c_t v_t. ``v_t`` is the velocity that
    moved the contact over the last step (the spring is a displacement history); ``v_t_damp``,
    if given, is the velocity at the force's own instant, which the viscous part sees (a
    leapfrog step has the two half a step apart). Coulomb bounds the *total*:
    when |total| > mu F_n the contact slides, the total is scaled back to mu F_n (same
    direction) and the stored spring is scaled back to the cap if it exceeds it. So a sliding
    contact transmits exactly mu F_n (the rigid-body result needs that), and the viscous part
    can never push the force past Coulomb at contact onset where c_t v_t dominates.
    """
    spring = rotate_history(ft_old, n, twist_rate, dt) - (kt * dt)[..., None] * v_t
    total = spring - ct[..., None] * (v_t if v_t_damp is None else v_t_damp)
    cap = mu * jnp.maximum(fn, 0.0)
    mag_total, mag_spring = safe_norm(total), safe_norm(spring)
    sliding = mag_total > cap

    def shrink(mag):
        over = mag > cap
        return jnp.where(over, cap / jnp.where(over, mag, 1.0), 1.0)[..., None]

    total = total * jnp.where(sliding[..., None], shrink(mag_total), 1.0)
    spring = spring * shrink(mag_spring)
    return TangentialResult(total, spring, sliding)


class PairProps(NamedTuple):
    """What one contact needs to know about the two bodies (all traced, SI)."""

    e_eq: jnp.ndarray  # effective Young's modulus
    r_eq: jnp.ndarray  # effective radius
    m_eq: jnp.ndarray  # effective mass
    kt_modulus: jnp.ndarray  # k_t / sqrt(R_eq delta)
    alpha: jnp.ndarray  # Tsuji damping coefficient for the requested restitution
    mu: jnp.ndarray  # Coulomb friction coefficient


class ContactResult(NamedTuple):
    force: jnp.ndarray  # (..., 3) force on this sphere
    normal: jnp.ndarray  # (...,) signed normal force magnitude (compression > 0)
    tangential: jnp.ndarray  # (..., 3) tangential part of force
    spring: jnp.ndarray  # (..., 3) history to store (zero when not in contact)


def contact_force(delta, n, v_rel, twist_rate, ft_old, props: PairProps, dt, tension="allow",
                  v_damp=None, barriers: bool = True):
    """Full contact force on the sphere for a batch of contacts (broadcasting over leading axes).

    ``v_rel`` moves the tangential spring; ``v_damp`` (default ``v_rel``) is the relative
    contact-point velocity at the instant of ``delta``, which the normal and tangential dashpots
    see. A leapfrog step passes its half-step velocity as ``v_rel`` and its estimate of the
    full-step velocity as ``v_damp``: the first-order error of restitution is then gone (what
    is left converges at ~dt^1.5, limited by the t^(1/4) onset cusp).

    The geometry's and the result's tangents go through :func:`compilation.tangent_barrier`
    (on CPU XLA otherwise recomputes them once per vector component that reads them);
    ``barriers=False`` leaves them out, for a caller that computes the law inside a cond of its
    own (the pair forces: :func:`diffdem.compilation.computed_apart`)."""
    v_damp = v_rel if v_damp is None else v_damp
    barrier = tangent_barrier if barriers else (lambda tree: tree)
    delta, n, v_rel, twist_rate, v_damp = barrier((delta, n, v_rel, twist_rate, v_damp))
    in_contact = delta > 0
    vn = jnp.sum(v_damp * n, axis=-1)
    v_t = v_rel - jnp.sum(v_rel * n, axis=-1)[..., None] * n
    v_t_damp = v_damp - vn[..., None] * n
    kn = hertz_stiffness(props.e_eq, props.r_eq)
    fn, cn = normal_force(delta, -vn, kn, props.m_eq, props.alpha, tension)
    kt = tangential_stiffness(props.kt_modulus, props.r_eq, delta)
    tan = tangential_force(ft_old, n, v_t, twist_rate, kt, cn, fn, props.mu, dt, v_t_damp)
    spring = jnp.where(in_contact[..., None], tan.spring, 0.0)
    ft = jnp.where(in_contact[..., None], tan.force, 0.0)
    return barrier(ContactResult(fn[..., None] * n + ft, fn, ft, spring))
