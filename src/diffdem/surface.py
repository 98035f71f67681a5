"""Contact intensities on a wall's surface, accumulated inside the scan: where, how often and
how hard the spheres hit a workpiece.

:class:`Patches` (static, hashable: it rides in the engine's ``Spec.tally``) cuts the surface
of a vertical rod, in the rod's own frame, into patches: bins of the angle around its axis,
measured from its direction of motion towards the outside (0 deg the front, 90 deg the side
facing away from the rotation axis, 180 deg the back), times bins of height; and its bottom
cap as rings of equal area times the same angle bins. A contact goes to the side or the cap
by its normal (the cap where the normal points more than 45 deg below the horizontal). Every
step, :meth:`Patches.update` adds each contact of the wall to its patch: to the one patch it
lies on (``smooth=False``), or shared between the four nearest patch centres with linear
weights (``smooth=True``, cloud-in-cell: a statistic is then a continuous, piecewise
differentiable function of the contacts' positions, so a gradient through the scan sees it
move; the totals are the same either way, each contact's weights add up to one).

Per patch, over the steps of an averaging window (a record is in it when its middle is, the
rule the force records' window follows), the :class:`Tally` holds sums (:data:`QUANTITIES`):
contact time, the time with at least one contact, the impulse of the spheres on the wall in
the wall's frame, the time integrals of the normal force and of the tangential force's size,
of the normal power (the normal force times the approach speed: positive while a contact
loads, its integral over whole contacts the energy the normal dashpot dissipated), of the
tangential dissipation (minus the tangential force times the slip velocity) and of the
Preston / Archard product F_n |v_t|; and at the first touch of every contact begun in the
window, its count, and for an **impact** (a first touch whose normal approach speed exceeds
``impact_speed``) its count, speed, kinetic energy of the normal approach (1/2 m v_n^2) and
histograms (:data:`HISTOGRAMS`) of its normal and tangential speed, its angle from the normal
and its energy; when an impact's contact ends, histograms of its peak normal force and its
duration (the time from the first step in contact to the first step out of it: unbiased to
the step). Each sphere's contact state (in contact, since when, its peak force, its impact
patches) rides in the tally too: at most one contact per sphere and wall is followed (a
convex rod gives one). What the steps after the window's end add is kept apart (a run ends
on a whole record, whose middle may lie past the end): a run resumed with a longer window
takes it in (:meth:`Patches.extended`), so that it tallies what the longer run tallies in one
go.

The host side (:mod:`diffdem.surface_maps`) turns the sums into rates and stresses per area
with block-averaged standard errors from the chunks' sums, and writes the maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

#: the sums of a patch, in this order (units of the sum over the window)
QUANTITIES = (
    ("contact_time", "s"),  # contacts x time
    ("occupied_time", "s"),  # time with at least one contact (weights summed, at most 1)
    ("impulse_along", "N s"),  # impulse of the spheres on the wall, the wall's frame ...
    ("impulse_radial", "N s"),  # ... along its motion, outward, up
    ("impulse_z", "N s"),
    ("normal_impulse", "N s"),  # integral of the normal force (compression > 0)
    ("tangential_impulse", "N s"),  # integral of |F_t|
    ("normal_work", "J"),  # integral of F_n times the approach speed
    ("normal_loading_work", "J"),  # the same while it is positive (contacts loading)
    ("tangential_dissipation", "J"),  # integral of -F_t . v_t
    ("preston", "N m"),  # integral of F_n |v_t|
    ("touches", "–"),  # contacts begun
    ("impacts", "–"),  # contacts begun faster than impact_speed
    ("impact_speed", "m/s"),  # summed normal approach speed of the impacts
    ("impact_energy", "J"),  # summed 1/2 m v_n^2 of the impacts
)
Q = {name: k for k, (name, _) in enumerate(QUANTITIES)}
#: the histograms of the impacts on each patch: the first four at the first touch, the last
#: two when the contact ends
HISTOGRAMS = ("normal_speed", "tangential_speed", "angle", "energy", "peak_force", "duration")
_FIRST_TOUCH, _AT_END = 4, 2


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Tally:
    """What :meth:`Patches.update` accumulates (P patches, H histograms of B bins, N spheres).
    ``window`` (2,) s is traced: a run asked to go on for longer moves it without a new
    program."""

    window: jnp.ndarray  # (2,) s: the averaging window (records whose middle lies in it)
    #: (2,) s: the window's time so far, and the time past its end ("late": what a run asked
    #: for a longer window adds to it, :meth:`Patches.extended`)
    time: jnp.ndarray
    sums: jnp.ndarray  # (2, P, len(QUANTITIES)): in the window, late
    hist: jnp.ndarray  # (2 P, H, B) impacts per bin: the window's patches, then the late ones
    touching: jnp.ndarray  # (N,) bool: in contact with the wall at the last step
    began: jnp.ndarray  # (N,) s: the first step of the present (or last) contact
    peak: jnp.ndarray  # (N,) N: its peak normal force so far
    lasted: jnp.ndarray  # (N,) s: the duration of the last contact that ended
    impact: jnp.ndarray  # (N,) bool: it is an impact begun in the window
    where: jnp.ndarray  # (N, C) int: its patches at the first touch (C: Patches.corners)
    weight: jnp.ndarray  # (N, C): their weights


class Bins(NamedTuple):
    """One histogram's bins: ``count`` between ``lo`` and ``hi``, equal in the logarithm
    when ``log``; values outside go to the first or last bin."""

    lo: float
    hi: float
    count: int
    log: bool = False

    def edges(self) -> np.ndarray:
        if self.log:
            return np.geomspace(self.lo, self.hi, self.count + 1)
        return np.linspace(self.lo, self.hi, self.count + 1)

    def index(self, value):
        v = jnp.maximum(value, self.lo) if self.log else value
        u = ((jnp.log(v) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
             if self.log else (v - self.lo) / (self.hi - self.lo))
        return jnp.clip(jnp.floor(u * self.count), 0, self.count - 1).astype(jnp.int32)


@dataclass(frozen=True)
class Patches:
    """The patches of a vertical rod (body frame: axis through ``center`` (x, y) m along z,
    moving along the unit ``forward`` (x, y) at angle 0, outward the direction 90 deg clockwise
    of it seen from above), side from ``bottom`` to ``top`` m, cap at ``bottom``, and the tally
    rules; see the module docstring. ``wall``: the wall's index in ``Params.walls``;
    ``record_dt``: s per force record (the window's rule); ``bins``: one :class:`Bins` per
    entry of :data:`HISTOGRAMS`."""

    wall: int
    center: tuple
    forward: tuple
    radius: float
    bottom: float
    top: float
    angles: int
    heights: int
    rings: int
    impact_speed: float
    record_dt: float
    bins: tuple
    smooth: bool = False
    #: a mesh workpiece mapped by its own triangles: their corners in the body frame, (T * 9)
    #: numbers (empty: the rod's angle x height patches); ``angles`` and ``heights`` then only
    #: bin the profiles
    facets: tuple = ()
    #: the virtual probe, (angle deg, height m, radius m); not part of what the scan compiles
    probe: tuple = field(default=(), compare=False)

    @property
    def side_count(self) -> int:
        return self.angles * self.heights

    @property
    def corners(self) -> int:
        """The patches a contact is shared between: the four nearest centres (smooth), or
        the one it lies on (nearest, facets)."""
        return 4 if self.smooth and not self.facets else 1

    def triangles(self) -> np.ndarray:
        """(T, 3, 3) m: a facet map's triangles in the body frame."""
        return np.asarray(self.facets, float).reshape(-1, 3, 3)

    def side_mask(self) -> np.ndarray:
        """(P,) bool: the patches of the side (the others: the cap; a facet map's triangles
        whose normal is more than 45 deg from the horizontal)."""
        if self.facets:
            t = self.triangles()
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            return np.abs(n[:, 2]) < math.sqrt(0.5) * np.linalg.norm(n, axis=1)
        return np.arange(self.count) < self.side_count

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(angle deg in [0, 360) from the front, height m) of each patch's centre (a facet's
        centroid)."""
        if self.facets:
            c = self.triangles().mean(axis=1)
            fwd, out = self._frame()
            d = c[:, :2] - np.asarray(self.center, float)
            return np.degrees(np.arctan2(d @ out, d @ fwd)) % 360.0, c[:, 2]
        a = np.repeat(self.angle_centres(), self.heights)
        h = np.tile(self.height_centres(), self.angles)
        return (np.concatenate([a, np.repeat(self.angle_centres(), self.rings)]),
                np.concatenate([h, np.full(self.angles * self.rings, self.bottom)]))

    @property
    def count(self) -> int:
        if self.facets:
            return len(self.facets) // 9
        return self.side_count + self.angles * self.rings

    # -- geometry (host) --------------------------------------------------------------------

    def areas(self) -> np.ndarray:
        """(P,) m^2 of each patch: side ``R dphi dh``, cap ring sectors ``pi R^2 / (angles
        rings)`` (equal area); a facet map's triangles' areas."""
        if self.facets:
            t = self.triangles()
            return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        side = self.radius * (2 * math.pi / self.angles) * (self.top - self.bottom) / self.heights
        cap = math.pi * self.radius**2 / (self.angles * self.rings)
        return np.concatenate([np.full(self.side_count, side), np.full(self.count
                                                                       - self.side_count, cap)])

    def angle_centres(self) -> np.ndarray:
        """(angles,) deg: the middle of each angle bin."""
        return (np.arange(self.angles) + 0.5) * 360.0 / self.angles

    def height_centres(self) -> np.ndarray:
        """(heights,) m: the middle of each height bin."""
        dh = (self.top - self.bottom) / self.heights
        return self.bottom + (np.arange(self.heights) + 0.5) * dh

    def ring_edges(self) -> np.ndarray:
        """(rings + 1,) m: the cap's ring radii (equal areas)."""
        return self.radius * np.sqrt(np.arange(self.rings + 1) / self.rings)

    def _frame(self):
        fx, fy = self.forward
        return np.array([fx, fy]), np.array([fy, -fx])  # forward, outward

    def polygons(self, segments: int = 4) -> list[np.ndarray]:
        """Each patch's outline in the body frame, (V, 3) m (``segments`` points per arc):
        what the VTK map is drawn with."""
        if self.facets:
            return list(self.triangles())
        fwd, out = self._frame()
        c = np.asarray(self.center, float)

        def at(phi, rho, z):
            xy = c + rho * (np.cos(phi) * fwd + np.sin(phi) * out)
            return np.array([xy[0], xy[1], z])

        da = 2 * math.pi / self.angles
        dh = (self.top - self.bottom) / self.heights
        polys = []
        for a in range(self.angles):
            phis = a * da + np.linspace(0.0, da, segments + 1)
            for h in range(self.heights):
                z0, z1 = self.bottom + h * dh, self.bottom + (h + 1) * dh
                polys.append(np.array([at(p, self.radius, z0) for p in phis]
                                      + [at(p, self.radius, z1) for p in phis[::-1]]))
        rings = self.ring_edges()
        for a in range(self.angles):
            phis = a * da + np.linspace(0.0, da, segments + 1)
            for k in range(self.rings):
                inner = [at(p, rings[k], self.bottom) for p in phis[::-1]] if k else [
                    at(0.0, 0.0, self.bottom)]
                polys.append(np.array([at(p, rings[k + 1], self.bottom) for p in phis]
                                      + inner))
        return polys

    # -- in the scan ------------------------------------------------------------------------

    def init(self, n: int, window, dtype=jnp.float64) -> Tally:
        """An empty tally for ``n`` spheres and the averaging ``window`` (lo, hi) s."""
        zeros = jnp.zeros(n, dtype)
        return Tally(jnp.asarray(window, dtype), jnp.zeros(2, dtype),
                     jnp.zeros((2, self.count, len(QUANTITIES)), dtype),
                     jnp.zeros((2 * self.count, len(HISTOGRAMS), self.bins[0].count), dtype),
                     jnp.zeros(n, bool), zeros, zeros, zeros, jnp.zeros(n, bool),
                     jnp.zeros((n, self.corners), jnp.int32),
                     jnp.zeros((n, self.corners), dtype))

    def extended(self, tally: Tally, window) -> Tally:
        """``tally`` (one run or a batch) over the longer ``window``, whose end lies past
        every step the run has made: what it tallied past its old window's end joins it."""
        sums, hist = tally.sums, tally.hist
        p = self.count
        return replace(tally, window=jnp.broadcast_to(jnp.asarray(window, tally.window.dtype),
                                                      tally.window.shape),
                       time=jnp.stack([tally.time[..., 0] + tally.time[..., 1],
                                       0.0 * tally.time[..., 1]], -1),
                       sums=jnp.stack([sums[..., 0, :, :] + sums[..., 1, :, :],
                                       0.0 * sums[..., 1, :, :]], -3),
                       hist=jnp.concatenate([hist[..., :p, :, :] + hist[..., p:, :, :],
                                             0.0 * hist[..., p:, :, :]], -3))

    def assign(self, point, normal):
        """(patches (F, C) int, weights (F, C)) of contacts at body-frame ``point`` (F, 3)
        with body-frame ``normal`` (F, 3, wall to sphere); C = :attr:`corners`."""
        fx, fy = self.forward
        dx, dy = point[:, 0] - self.center[0], point[:, 1] - self.center[1]
        along, out = dx * fx + dy * fy, dx * fy - dy * fx
        phi = jnp.mod(jnp.arctan2(out, along), 2 * math.pi)
        rho2 = dx * dx + dy * dy
        on_cap = normal[:, 2] < -math.sqrt(0.5)
        u = phi / (2 * math.pi) * self.angles  # angle bins
        h = (point[:, 2] - self.bottom) / (self.top - self.bottom) * self.heights
        s = rho2 / self.radius**2 * self.rings  # equal-area rings
        if self.smooth:
            a0 = jnp.floor(u - 0.5)
            fa = u - 0.5 - a0
            a = (a0.astype(jnp.int32)[:, None] + jnp.array([0, 1])) % self.angles
            wa = jnp.stack([1.0 - fa, fa], 1)

            def linear(v, n):
                v0 = jnp.floor(v - 0.5)
                f = v - 0.5 - v0
                k = jnp.clip(v0.astype(jnp.int32)[:, None] + jnp.array([0, 1]), 0, n - 1)
                return k, jnp.stack([1.0 - f, f], 1)
        else:  # the patch it lies on
            a = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, self.angles - 1)
            kh = jnp.clip(jnp.floor(h).astype(jnp.int32), 0, self.heights - 1)
            kr = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, self.rings - 1)
            where = jnp.where(on_cap, self.side_count + a * self.rings + kr,
                              a * self.heights + kh)
            return where[:, None].astype(jnp.int32), jnp.ones_like(u)[:, None]
        kh, wh = linear(h, self.heights)
        kr, wr = linear(s, self.rings)
        side = a[:, :, None] * self.heights + kh[:, None, :]
        cap = self.side_count + a[:, :, None] * self.rings + kr[:, None, :]
        where = jnp.where(on_cap[:, None, None], cap, side).reshape(-1, 4).astype(jnp.int32)
        weight = (wa[:, :, None] * jnp.where(on_cap[:, None], wr, wh)[:, None, :]).reshape(-1, 4)
        return where, weight

    def update(self, tally: Tally, state, forces, params, layout, model) -> Tally:
        """``tally`` with the step whose forces ``forces`` were taken at ``state`` added."""
        from diffdem.materials import sphere_mass

        wall = params.walls[self.wall]
        wf = forces.walls[self.wall]
        d = wf.detail
        t, dt = state.time, model.dt
        n_spheres = state.position.shape[0]
        p = jnp.arange(n_spheres) if wf.particle is None else wf.particle
        record = jnp.floor((t + 0.5 * dt) / self.record_dt)
        middle = (record + 0.5) * self.record_dt
        # the window's steps, and those past its end (a longer window may take them in)
        gate = middle >= tally.window[0]
        inside = gate & (middle <= tally.window[1])
        g = jnp.where(gate, dt, 0.0)
        late = jnp.where(inside, 0, self.count)  # the late patches' offset
        if hasattr(wall, "kinematics"):
            rot, c, _, _ = wall.kinematics(t)
            rot_mid = wall.kinematics(middle)[0]
        else:
            rot, c, rot_mid = jnp.eye(3), jnp.zeros(3), jnp.eye(3)
        pairs = layout.wall_pairs[self.wall] if layout.wall_pairs else None
        if self.facets:  # each listed contact on its triangle
            where = jnp.clip(pairs[1], 0, self.count - 1).astype(jnp.int32)[:, None]
            weight = jnp.ones(where.shape, state.position.dtype)
        else:
            where, weight = self.assign((d.point - c) @ rot, d.normal @ rot)
        touch = d.delta > 0
        fn = jnp.where(touch, d.normal_force, 0.0)
        ft = jnp.where(touch[:, None], d.tangential_force, 0.0)
        vn = jnp.sum(d.velocity * d.normal, -1)
        approach = -vn
        vt = d.velocity - vn[:, None] * d.normal
        vt_size = jnp.sqrt(jnp.sum(vt * vt, -1) + 1e-300)
        fx, fy = self.forward  # the force on the wall along its motion, outward and up
        frame = jnp.array([[fx, fy, 0.0], [fy, -fx, 0.0], [0.0, 0.0, 1.0]]).T
        on_wall = -(fn[:, None] * d.normal + ft) @ rot_mid @ frame
        # the contact state of each sphere: begun, ended (one contact per sphere followed)
        valid = jnp.ones_like(touch) if pairs is None else pairs[1] >= 0  # not padding
        if wall.mesh is None:
            first = speaks = valid  # an analytic wall's list holds a sphere once
        else:  # a mesh's: once per triangle near it; one entry speaks for the sphere: its
            # lowest touching entry for a contact begun, its lowest entry for one ended
            entry = jnp.arange(p.shape[0])

            def lowest(mask):
                low = jnp.full(n_spheres, p.shape[0]).at[jnp.where(mask, p, n_spheres)].min(
                    entry, mode="drop")
                return mask & (low[p] == entry)

            first, speaks = lowest(valid), lowest(valid & touch)
        was = tally.touching[p]
        new = touch & ~was & speaks
        touching = jnp.zeros(n_spheres, bool).at[p].max(touch)  # each sphere, this step
        ended = was & first & ~touching[p]
        m = sphere_mass(params.radius[p], params.density[layout.particle_material[p]])
        energy = 0.5 * m * approach**2
        hit = new & (approach > self.impact_speed) & gate
        ev = jnp.where(new & gate, 1.0, 0.0)
        hv = jnp.where(hit, 1.0, 0.0)
        tf = jnp.where(touch, 1.0, 0.0)
        power = fn * approach
        vals = jnp.stack([
            g * tf, jnp.zeros_like(g * tf), g * on_wall[:, 0], g * on_wall[:, 1],
            g * on_wall[:, 2], g * fn, g * jnp.sqrt(jnp.sum(ft * ft, -1) + 1e-300) * tf,
            g * power, g * jnp.maximum(power, 0.0), -g * jnp.sum(ft * vt, -1),
            g * jnp.maximum(fn, 0.0) * vt_size, ev, hv, hv * approach, hv * energy], 1)
        # every value is zero off contact (a list's padding too): one scatter adds them all
        step_sum = jnp.zeros((self.count, len(QUANTITIES)), vals.dtype).at[where].add(
            weight[:, :, None] * vals[:, None, :])
        occupied = jnp.zeros(self.count, vals.dtype).at[where].add(weight * tf[:, None])
        step_sum = step_sum.at[:, Q["occupied_time"]].set(g * jnp.minimum(occupied, 1.0))
        bins = self.bins
        angle = jnp.degrees(jnp.arctan2(vt_size, jnp.maximum(approach, 1e-300)))
        first_bins = jnp.stack([bins[0].index(approach), bins[1].index(vt_size),
                                bins[2].index(angle), bins[3].index(energy)], 1)  # (F, 4)
        n_bins, n_hist = bins[0].count, len(HISTOGRAMS)
        at_touch = (((where + late)[:, :, None] * n_hist + jnp.arange(_FIRST_TOUCH)) * n_bins
                    + first_bins[:, None, :])  # (F, C patches, 4 histograms)
        touch_w = jnp.broadcast_to((weight * hv[:, None])[:, :, None],
                                   at_touch.shape).reshape(-1)
        # the contacts that ended at this step: their peak force and duration, to the patches
        # of their first touch, when they were impacts begun in the window
        peak_now = jnp.zeros(n_spheres, fn.dtype).at[p].max(jnp.where(touch, fn, 0.0))
        done = ended & tally.impact[p]
        end_bins = jnp.stack([bins[4].index(tally.peak[p]), bins[5].index(t - tally.began[p])],
                             1)
        flat = (((tally.where[p] + late)[:, :, None] * n_hist + _FIRST_TOUCH
                 + jnp.arange(_AT_END))
                * n_bins + end_bins[:, None, :])
        end_w = jnp.broadcast_to((tally.weight[p] * done[:, None])[:, :, None],
                                 flat.shape).reshape(-1)
        index = jnp.concatenate([at_touch.reshape(-1), flat.reshape(-1)])

        def add(h):  # most steps begin and end no impact: they skip the scatter
            return h.reshape(-1).at[index].add(jnp.concatenate([touch_w, end_w])).reshape(
                h.shape)

        hist = jax.lax.cond(jnp.any(hit) | jnp.any(done), add, lambda h: h, tally.hist)
        # the spheres' state: a new contact starts its record; one going on keeps its peak
        target = jnp.where(new, p, n_spheres)  # others dropped
        started = jnp.zeros(n_spheres, bool).at[target].set(True, mode="drop")
        return Tally(
            tally.window, tally.time + jnp.stack([jnp.where(inside, g, 0.0),
                                                   jnp.where(inside, 0.0, g)]),
            tally.sums + jnp.stack([jnp.where(inside, step_sum, 0.0),
                                    jnp.where(inside, 0.0, step_sum)]),
            hist.reshape(tally.hist.shape),
            touching,
            jnp.where(started, t, tally.began),
            jnp.where(started, peak_now, jnp.where(touching, jnp.maximum(tally.peak, peak_now),
                                                   tally.peak)),
            tally.lasted.at[jnp.where(ended, p, n_spheres)].set(t - tally.began[p], mode="drop"),
            tally.impact.at[target].set(hit, mode="drop"),
            tally.where.at[target].set(where, mode="drop"),
            tally.weight.at[target].set(weight, mode="drop"))
