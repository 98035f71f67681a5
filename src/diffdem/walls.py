"""Walls: rigid, prescribed bodies that spheres touch.

Every wall kind owns its contact path. The protocol (vectorised over the spheres or entries
given)::

    wall.contact(x, radius, t) -> WallContact            # analytic walls: spheres x (N, 3)
    wall.contact_listed(x, radius, triangle, t) -> WallContact   # listed entries (F, 3), (F,)
    wall.resolve_listed(wc, particle, triangle, n_particles, spring) -> (WallContact, spring)
    wall.mesh                                             # the Mesh to bin, None if analytic

``normal`` points from the wall to the sphere, ``point_velocity`` is the wall's surface
velocity at the contact point, and ``wall_radius`` its radius of curvature there (inf for a
plane) for R_eq. ``contact_listed`` is the geometry of the entries of a contact list (a sphere
and, for a mesh, a triangle; padding entries have triangle < 0), ``resolve_listed`` the kind's
bookkeeping on top: which entries count and which tangential spring each starts from (an
analytic wall drops the padding; a mesh also keeps one contact per smooth surface and hands a
spring over to the next facet, see :mod:`diffdem.mesh`). :func:`listed_contacts` is the two in
order. Walls are pytrees: their geometry is traced (differentiable), their kind is static.

Analytic walls (:class:`Plane`, :class:`Cylinder`, :class:`SolidCylinder`, :class:`Disc`,
sharing :class:`AnalyticWall`) can be evaluated against every particle (``contact``) or against
the spheres a neighbour list holds within the skin of the wall (``contact_listed``, what the
engine does). Triangle meshes (:class:`diffdem.mesh.Mesh`) are always listed, by
sphere-triangle pairs. :class:`Moving` wraps either kind with prescribed kinematics: its
geometry is the wrapped wall's in the body frame, its bookkeeping the wrapped wall's. The force
and torque each wall receives are assembled by :mod:`diffdem.forces` (``Forces.wall_force``,
``Forces.wall_torque`` of ``integrate.compute_forces``, torque about the lab origin).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffdem.contact import safe_norm
from diffdem.errors import InputError
from diffdem.materials import check_positive


class WallContact(NamedTuple):
    delta: jnp.ndarray  # (N,) overlap, > 0 in contact
    normal: jnp.ndarray  # (N, 3) unit normal, wall -> sphere
    point_velocity: jnp.ndarray  # (N, 3) wall surface velocity at the contact point
    wall_radius: jnp.ndarray  # (N,) radius of curvature of the wall (inf: flat)


def listed_contacts(wall, x, radius, particle, triangle, t, spring):
    """The contacts of a wall's list: entries (``particle`` (F,) into ``x`` (N, 3) and
    ``radius`` (N,), ``triangle`` (F,), padding triangle < 0) and the tangential springs
    (F, 3) they start from: ``(WallContact (F,), spring (F, 3))``; entries that do not count
    have delta = -1."""
    wc = wall.contact_listed(x[particle], radius[particle], triangle, t)
    return wall.resolve_listed(wc, particle, triangle, x.shape[0], spring)


class AnalyticWall:
    """What the analytic walls share: a listed entry is a sphere (its triangle is 0, padding
    -1), its geometry the wall's ``contact``, its spring the one the list carried."""

    #: no triangles to bin: the neighbour lists take the spheres within the skin of the wall
    mesh = None

    def contact_listed(self, x, radius, triangle, t) -> WallContact:
        return self.contact(x, radius, t)

    def resolve_listed(self, wc: WallContact, particle, triangle, n_particles: int, spring):
        return wc._replace(delta=jnp.where(triangle >= 0, wc.delta, -1.0)), spring


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Plane(AnalyticWall):
    """An infinite plane through ``point`` with unit ``normal`` (the side the spheres are on),
    translating at constant ``velocity`` (m/s; tangential components model a moving belt)."""

    point: jnp.ndarray
    normal: jnp.ndarray
    velocity: jnp.ndarray

    @staticmethod
    def make(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0)) -> Plane:
        nrm = jnp.asarray(normal, dtype=float)
        return Plane(jnp.asarray(point, dtype=float), nrm / jnp.linalg.norm(nrm),
                     jnp.asarray(velocity, dtype=float))

    def contact(self, x, radius, t) -> WallContact:
        p = self.point + self.velocity * t
        gap = (x - p) @ self.normal
        n = jnp.broadcast_to(self.normal, x.shape)
        vel = jnp.broadcast_to(self.velocity, x.shape)
        return WallContact(radius - gap, n, vel, jnp.full(gap.shape, jnp.inf))


# ---------------------------------------------------------------------------------------------
# helpers


def _unit(v):
    v = jnp.asarray(v, dtype=float)
    return v / jnp.linalg.norm(v)


def _safe_unit(v, fallback):
    """v / |v| row-wise with a finite derivative at v = 0 (then ``fallback``)."""
    nrm = safe_norm(v, keepdims=True)
    ok = nrm > 0
    return jnp.where(ok, v / jnp.where(ok, nrm, 1.0), fallback)


def _any_perpendicular(axis):
    trial = jnp.where(jnp.abs(axis[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]),
                      jnp.array([0.0, 1.0, 0.0]))
    return _unit(jnp.cross(axis, trial))


def _flat(shape):
    return jnp.full(shape, jnp.inf)


# ---------------------------------------------------------------------------------------------
# analytic walls


def _axial_frame(x, center, axis):
    """Axial coordinate h, distance rho from the axis and outward radial unit vector of x."""
    rel = x - center
    h = rel @ axis
    radial = rel - h[:, None] * axis
    return h, safe_norm(radial), _safe_unit(radial, _any_perpendicular(axis))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Cylinder(AnalyticWall):
    """The curved surface of a circular cylinder, axis through ``center`` along unit ``axis``,
    for axial coordinates (measured from ``center``) in [``lower``, ``upper``].

    The surface is a thin shell that ends where it ends, as a triangulated one does: a sphere
    touches the side its centre is on (inside: concave, normal towards the axis; outside:
    convex, normal away from it) and, beyond the axial range, the rim (the circle at ``lower``
    or ``upper``, a sharp edge). A sphere thrown over a bowl's rim that comes down outside it
    touches the wall's outer face when it grazes it and nothing when it is farther away; it is
    never taken as deep inside the wall. ``inside`` names the side the spheres start on (a bowl
    wall: True; a tube around which they flow: False); both sides are in contact the same way.
    Close an outer cylinder with :class:`SolidCylinder` when it is a solid rod.
    ``hertz_curvature`` (static): use the surface's radius of curvature (+R convex, -R concave)
    in R_eq; ``False`` treats it as locally flat (R_eq = r, what a facet model sees).
    """

    center: jnp.ndarray
    axis: jnp.ndarray
    radius: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    inside: bool = field(default=True, metadata=dict(static=True))
    hertz_curvature: bool = field(default=True, metadata=dict(static=True))

    @staticmethod
    def make(radius, center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), lower=-jnp.inf,
             upper=jnp.inf, inside=True, hertz_curvature=True) -> Cylinder:
        check_positive(float(radius), "cylinder radius")
        return Cylinder(jnp.asarray(center, dtype=float), _unit(axis),
                        jnp.asarray(radius, dtype=float), jnp.asarray(lower, dtype=float),
                        jnp.asarray(upper, dtype=float), inside, hertz_curvature)

    def contact(self, x, radius, t) -> WallContact:
        h, rho, e_r = _axial_frame(x, self.center, self.axis)
        within = rho <= self.radius  # the side of the shell the centre is on
        face_delta = jnp.where(within, radius - (self.radius - rho),
                               radius - (rho - self.radius))
        face_n = jnp.where(within[:, None], -e_r, e_r)
        # beyond the axial range: the nearest point of the rim circle
        hc = jnp.clip(h, self.lower, self.upper)
        gap_vec = x - (self.center + hc[:, None] * self.axis + self.radius * e_r)
        rim_n = _safe_unit(gap_vec, face_n)
        in_range = (h >= self.lower) & (h <= self.upper)
        delta = jnp.where(in_range, face_delta, radius - safe_norm(gap_vec))
        n = jnp.where(in_range[:, None], face_n, rim_n)
        if self.hertz_curvature:
            r_w = jnp.where(in_range, jnp.where(within, -self.radius, self.radius), jnp.inf)
        else:
            r_w = _flat(h.shape)
        return WallContact(delta, n, jnp.zeros_like(x), r_w)

    def sphere_side(self, x):
        """(N,) bool: ``x`` beside the face the spheres start on (``inside``), within the
        axial range; what a bound on how many spheres lie along the wall counts
        (diffdem.neighbors.monolayer: the face, as before the wall had a rim and an outer
        face, so lists start as large as they did): a sphere that gets to the other side has
        left the scene, and one over the rim is a stray the lists grow for."""
        h, rho, _ = _axial_frame(x, self.center, self.axis)
        side = rho <= self.radius if self.inside else rho >= self.radius
        return side & (h >= self.lower) & (h <= self.upper)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SolidCylinder(AnalyticWall):
    """A solid finite cylinder (a rod with flat ends): spheres outside it touch the curved side,
    an end face or the rim, whichever is nearest (one contact, no double counting).
    Axial range [``lower``, ``upper``] from ``center`` along ``axis``; the rim is sharp (R = inf
    there), the side has radius of curvature +R when ``hertz_curvature``."""

    center: jnp.ndarray
    axis: jnp.ndarray
    radius: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    hertz_curvature: bool = field(default=True, metadata=dict(static=True))

    @staticmethod
    def make(radius, lower, upper, center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0),
             hertz_curvature=True) -> SolidCylinder:
        check_positive(float(radius), "cylinder radius")
        if not float(upper) > float(lower):
            raise InputError(f"cylinder upper ({upper}) must exceed lower ({lower})")
        return SolidCylinder(jnp.asarray(center, dtype=float), _unit(axis),
                             jnp.asarray(radius, dtype=float), jnp.asarray(lower, dtype=float),
                             jnp.asarray(upper, dtype=float), hertz_curvature)

    def contact(self, x, radius, t) -> WallContact:
        h, rho, e_r = _axial_frame(x, self.center, self.axis)
        hc = jnp.clip(h, self.lower, self.upper)
        rc = jnp.minimum(rho, self.radius)
        outside_axial = (h < self.lower) | (h > self.upper)
        # centre inside the solid: push out through the nearest surface
        inside = (~outside_axial) & (rho < self.radius)
        d_side = self.radius - rho
        d_lo, d_hi = h - self.lower, self.upper - h
        q_out = self.center + hc[:, None] * self.axis + rc[:, None] * e_r
        gap_vec = x - q_out
        gap = safe_norm(gap_vec)
        n_out = _safe_unit(gap_vec, e_r)
        n_in = jnp.where((d_side <= jnp.minimum(d_lo, d_hi))[:, None], e_r,
                         jnp.where((d_lo < d_hi)[:, None], -self.axis, self.axis))
        depth = jnp.minimum(d_side, jnp.minimum(d_lo, d_hi))
        delta = jnp.where(inside, radius + depth, radius - gap)
        n = jnp.where(inside[:, None], n_in, n_out)
        on_side = (~outside_axial) & (rho >= self.radius)
        if self.hertz_curvature:
            r_w = jnp.where(on_side, self.radius, jnp.inf)
        else:
            r_w = _flat(h.shape)
        return WallContact(delta, n, jnp.zeros_like(x), r_w)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Disc(AnalyticWall):
    """A flat disc (an end cap, a floor) of ``radius`` centred at ``center`` with unit
    ``normal``. Two-sided: the contact is with the nearest point of the disc (face or rim)."""

    center: jnp.ndarray
    normal: jnp.ndarray
    radius: jnp.ndarray

    @staticmethod
    def make(radius, center=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0)) -> Disc:
        check_positive(float(radius), "disc radius")
        return Disc(jnp.asarray(center, dtype=float), _unit(normal),
                    jnp.asarray(radius, dtype=float))

    def contact(self, x, radius, t) -> WallContact:
        h, rho, e_r = _axial_frame(x, self.center, self.normal)
        q = self.center + jnp.minimum(rho, self.radius)[:, None] * e_r
        gap_vec = x - q
        side = jnp.where(h >= 0, 1.0, -1.0)[:, None] * self.normal
        n = _safe_unit(gap_vec, side)
        return WallContact(radius - safe_norm(gap_vec), n, jnp.zeros_like(x), _flat(h.shape))


# ---------------------------------------------------------------------------------------------
# prescribed motion


def rotation_matrix(axis, angle):
    """Rodrigues: rotation by ``angle`` (rad) about unit ``axis``."""
    k = axis
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * kx + (1.0 - jnp.cos(angle)) * (kx @ kx)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Rotation:
    """Rotation about the axis through ``center`` along unit ``axis`` at ``omega`` (rad/s,
    right-handed), starting at ``start_time`` (at rest before), from angle ``phase``."""

    center: jnp.ndarray
    axis: jnp.ndarray
    omega: jnp.ndarray
    start_time: jnp.ndarray
    phase: jnp.ndarray

    @staticmethod
    def make(omega, center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), start_time=0.0,
             phase=0.0) -> Rotation:
        return Rotation(jnp.asarray(center, dtype=float), _unit(axis),
                        jnp.asarray(omega, dtype=float), jnp.asarray(start_time, dtype=float),
                        jnp.asarray(phase, dtype=float))

    def pose(self, t):
        angle = self.phase + self.omega * jnp.maximum(t - self.start_time, 0.0)
        rot = rotation_matrix(self.axis, angle)
        return rot, self.center - rot @ self.center


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Translation:
    """Translation ``offset + velocity * max(t - start_time, 0)`` (m, m/s)."""

    velocity: jnp.ndarray
    start_time: jnp.ndarray
    offset: jnp.ndarray

    @staticmethod
    def make(velocity, start_time=0.0, offset=(0.0, 0.0, 0.0)) -> Translation:
        return Translation(jnp.asarray(velocity, dtype=float),
                           jnp.asarray(start_time, dtype=float), jnp.asarray(offset, dtype=float))

    def pose(self, t):
        return jnp.eye(3), self.offset + self.velocity * jnp.maximum(t - self.start_time, 0.0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Oscillation:
    """Harmonic translation ``amplitude * sin(2 pi frequency t + phase)``."""

    amplitude: jnp.ndarray
    frequency: jnp.ndarray
    phase: jnp.ndarray

    def pose(self, t):
        return jnp.eye(3), self.amplitude * jnp.sin(2 * jnp.pi * self.frequency * t + self.phase)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Moving:
    """A wall defined in its body frame, moved rigidly by ``motion``.

    ``motion.pose(t) -> (R, c)`` maps a body point b to the lab point R b + c; any pytree with
    that method works (its parameters are traced, so gradients reach the kinematics). The
    surface velocity at the contact point q is dc/dt + (dR/dt R^T)(q - c), with the time
    derivatives taken exactly by forward-mode differentiation of ``pose``. The contact point is
    the middle of the overlap, the point the spin lever arm refers to.
    """

    wall: object
    motion: object

    @property
    def mesh(self):
        """The wrapped wall's mesh (body frame), None for an analytic wall."""
        return self.wall.mesh

    def kinematics(self, t):
        t = jnp.asarray(t, dtype=float)
        (rot, c), (rot_dot, c_dot) = jax.jvp(self.motion.pose, (t,), (jnp.ones_like(t),))
        return rot, c, rot_dot @ rot.T, c_dot

    def to_body(self, x, t):
        rot, c, _, _ = self.kinematics(t)
        return (x - c) @ rot

    def _to_lab(self, wc, x, radius, t):
        rot, c, omega_hat, c_dot = self.kinematics(t)
        n = wc.normal @ rot.T
        q = x - (radius - 0.5 * wc.delta)[:, None] * n
        vel = c_dot + (q - c) @ omega_hat.T + wc.point_velocity @ rot.T
        return WallContact(wc.delta, n, vel, wc.wall_radius)

    def contact(self, x, radius, t) -> WallContact:
        rot, c, _, _ = self.kinematics(t)
        return self._to_lab(self.wall.contact((x - c) @ rot, radius, t), x, radius, t)

    def contact_listed(self, x, radius, triangle, t) -> WallContact:
        rot, c, _, _ = self.kinematics(t)
        wc = self.wall.contact_listed((x - c) @ rot, radius, triangle, t)
        return self._to_lab(wc, x, radius, t)

    def resolve_listed(self, wc: WallContact, particle, triangle, n_particles: int, spring):
        return self.wall.resolve_listed(wc, particle, triangle, n_particles, spring)
