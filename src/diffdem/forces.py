"""Contact forces of one step: sphere-sphere pairs and sphere-wall contacts.

:func:`pair_forces` evaluates the candidate pairs, :func:`wall_forces` one wall, through the
contact path its kind owns (``wall.contact`` against every sphere, or
:func:`diffdem.walls.listed_contacts` on its contact list). Both see the particles as a
:class:`Bodies` and the material pairs as :class:`Tables`, and neither adds anything up: each
returns per-contact force and torque rows, and the caller (``integrate.compute_forces``) adds
every listed row in one scatter, which was 1.4x faster than one scatter per array and end
(measured, 7930 pairs). :func:`pair_forces` can take walls' lists too (``walls``): their
geometry (:func:`wall_geometry`) is appended to the pairs' and one contact law runs on all.
On XLA:CPU every array operation of the law is a loop of its own, so a wall run apart repeats
the law's few hundred small loops over a few hundred entries; appended, the dragged bowl's
step ran 0.96x, its forward-mode derivative 0.91x and reverse mode 0.94-0.96x the time with
the three walls apart (2026-12-22, one core, alternating in one process). On long lists
the copies into the appended arrays cost more than that (:data:`MERGE_MAX_SLOTS`).

A Verlet list holds every pair within the skin, touching or not (on the dragged bowl 1261 of
4840 listed pairs touched). With a ``capacity`` :func:`pair_forces` first finds the touching
pairs by their distance alone and runs the contact law on those only, gathered into
``capacity`` slots; a pair that does not touch has no force and a zero spring, so the result is
the same. It reports how many pairs touched: more than ``capacity`` and the step is wrong (the
engine flags it as an overflow and redoes the chunk with more room, as for the lists).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffdem.compilation import computed_apart, first_true
from diffdem.contact import PairProps, contact_force, safe_norm
from diffdem.materials import harmonic
from diffdem.walls import listed_contacts


class Bodies(NamedTuple):
    """The particles as the contact laws see them at one step, (N, ...) each."""

    position: jnp.ndarray
    velocity: jnp.ndarray  # the half-step velocity that moves the springs
    spin: jnp.ndarray
    damp_velocity: jnp.ndarray  # the velocity the dashpots see (integrate.Model)
    damp_spin: jnp.ndarray
    radius: jnp.ndarray
    mass: jnp.ndarray
    material: jnp.ndarray  # int material index
    #: (N,) what each sphere's wall contacts count in the walls' force and torque (None: 1;
    #: a domain's halo and padding rows count 0, see diffdem.domains)
    weight: jnp.ndarray | None = None

    def take(self, index) -> Bodies:
        """The rows ``index`` (a contact list's particles)."""
        return Bodies(*(None if a is None else a[index] for a in self))


class Tables(NamedTuple):
    """(M, M) per material pair: E_eq, the tangential modulus, the damping alpha, friction."""

    modulus: jnp.ndarray
    tangential: jnp.ndarray
    alpha: jnp.ndarray
    friction: jnp.ndarray


class PairForces(NamedTuple):
    rows: list  # (particle (C,), (C, 6) force and torque) on i, then on j
    spring: jnp.ndarray  # (P, 3) the pairs' new tangential springs
    normal: jnp.ndarray  # (P,) normal force of each pair (compression > 0)
    touching: jnp.ndarray | None = None  # number of pairs in contact (with a capacity)
    walls: tuple = ()  # WallForces of the walls whose contacts ran with the pairs' law


class ContactDetail(NamedTuple):
    """Per contact of one wall, what the law saw and gave (F,) each: what a tally of the
    wall's surface reads (:mod:`diffdem.surface`); a step that does not read it computes
    none of it (the compiled program drops unused results)."""

    delta: jnp.ndarray  # (F,) overlap, > 0 in contact
    normal: jnp.ndarray  # (F, 3) unit normal, wall -> sphere
    point: jnp.ndarray  # (F, 3) the contact point (middle of the overlap), lab frame
    velocity: jnp.ndarray  # (F, 3) sphere's contact point minus the wall's, at the step's instant
    normal_force: jnp.ndarray  # (F,) compression > 0
    tangential_force: jnp.ndarray  # (F, 3) on the sphere


class WallForces(NamedTuple):
    particle: jnp.ndarray | None  # (F,) the spheres of the rows, None: every sphere in order
    force: jnp.ndarray  # (F, 3) on the spheres
    torque: jnp.ndarray  # (F, 3) on the spheres, about their centres
    spring: jnp.ndarray  # (F, 3) the contacts' new tangential springs
    on_wall: jnp.ndarray  # (3,) force of the spheres on the wall
    on_wall_torque: jnp.ndarray  # (3,) its torque about the lab origin
    detail: ContactDetail | None = None


def overlap(b: Bodies, pair_i, pair_j):
    """(separation vector x_i - x_j, its length, overlap r_i + r_j - length; padding (i == j)
    -1) of the candidate pairs."""
    i, j = pair_i, pair_j
    d = b.position[i] - b.position[j]
    dist = safe_norm(d)
    return d, dist, jnp.where(i != j, b.radius[i] + b.radius[j] - dist, -1.0)


#: the analytic walls' listed contacts go through the pairs' law (:func:`pair_forces`
#: ``walls``) only where that law runs on at most this many slots (:func:`law_slots`).
#: Appending them saves the small loops of a law run apart per wall, a cost per step that
#: does not grow with the lists, but copies every per-contact array of the law into the
#: appended ones and the results out again, a cost per slot: on the dragged bowl (1674
#: touching-pair slots, ~600 wall entries) appended was faster (0.96x the step, one core); on
#: settling columns of 10 000 and 100 000 spheres (21 180 and 217 683 slots, the law on every
#: listed pair, five walls) slower, 1.14x and 1.18x the step on one core and 2.2x at 100 000
#: with XLA's threads on two cores (alternating processes, 2026-12-22). Between the two the
#: crossing was not measured; this bound sits between them.
MERGE_MAX_SLOTS = 8192


def law_slots(n_pairs: int, capacity: int) -> int:
    """The slots the pairs' law runs on: the touching-pair slots where there are fewer of
    them than listed pairs (``capacity``), else every listed pair."""
    return capacity if 0 < capacity < n_pairs else n_pairs


def pair_forces(b: Bodies, tab: Tables, pair_i, pair_j, spring, model,
                capacity: int = 0, barriers: bool = True, walls: tuple = ()) -> PairForces:
    """Sphere-sphere contacts of the candidate pairs (i < j; padding entries have i == j).
    ``capacity`` > 0 (static): the contact law runs on the touching pairs only, at most
    ``capacity`` of them (``touching`` says how many there were). ``barriers`` (static): the
    law's geometry and result computed apart (:func:`_listed_forces`; False in a vmapped
    batch, where a cond is a select: the earlier barrier, an identity cond, ran 5-9 % slower
    there on four dragged bowls). ``walls``: (wall, material, list, springs, t) of listed
    walls whose contacts run through the same law, where it runs on at most
    :data:`MERGE_MAX_SLOTS` slots, else each through its own (their :class:`WallForces` in
    ``walls`` of the result, as :func:`wall_forces` gives them)."""
    i, j = pair_i, pair_j
    if walls and (i.shape[0] == 0 or law_slots(i.shape[0], capacity) > MERGE_MAX_SLOTS):
        # no law to append them to, or one on so many slots that the copies cost more
        res = pair_forces(b, tab, i, j, spring, model, capacity, barriers)
        return res._replace(walls=tuple(_all_wall_forces(b, tab, *w, model) for w in walls))
    if i.shape[0] == 0:
        return PairForces([], spring, jnp.zeros(i.shape), jnp.zeros((), jnp.int32))
    if 0 < capacity < i.shape[0]:
        return _touching_forces(b, tab, i, j, spring, model, capacity, barriers, walls)
    return _listed_forces(b, tab, i, j, spring, model, barriers, walls)


def _touching_forces(b: Bodies, tab: Tables, i, j, spring, model, capacity: int,
                     barriers: bool = True, walls: tuple = ()) -> PairForces:
    """:func:`pair_forces` of the touching pairs, gathered into ``capacity`` slots and their
    springs and normal forces put back into the list's slots (zero for every other pair)."""
    p = i.shape[0]
    touch = jax.lax.stop_gradient(overlap(b, i, j)[2]) > 0
    count = jnp.sum(touch, dtype=jnp.int32)
    slot = first_true(touch, capacity)
    used = slot < p
    src = jnp.minimum(slot, p - 1)
    ci, cj = jnp.where(used, i[src], 0), jnp.where(used, j[src], 0)  # unused: padding i == j
    res = _listed_forces(b, tab, ci, cj, jnp.where(used[:, None], spring[src], 0.0), model,
                         barriers, walls)
    back = jnp.zeros((p, 4), spring.dtype).at[slot].set(
        jnp.concatenate([res.spring, res.normal[:, None]], 1), mode="drop")
    return PairForces(res.rows, back[:, :3], back[:, 3], count, res.walls)


def _pair_geometry(b: Bodies, tab: Tables, i, j):
    """What the contact law needs of the listed pairs: overlap, normal, the levers, the
    contact-point velocities (the spring's and the dashpots'), the twist rate, the props."""
    v, w, vd, wd, r = b.velocity, b.spin, b.damp_velocity, b.damp_spin, b.radius
    d, dist, delta = overlap(b, i, j)
    n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
    li = (r[i] - 0.5 * delta)[:, None]
    lj = (r[j] - 0.5 * delta)[:, None]
    # contact-point velocities v_i + w_i x (-l_i n) - v_j - w_j x (l_j n), one cross each
    v_rel = (v[i] - v[j]) + jnp.cross(n, li * w[i] + lj * w[j])
    v_damp = (vd[i] - vd[j]) + jnp.cross(n, li * wd[i] + lj * wd[j])
    twist = 0.5 * jnp.sum((w[i] + w[j]) * n, axis=-1)
    a, c = b.material[i], b.material[j]
    props = PairProps(tab.modulus[a, c], harmonic(r[i], r[j]), harmonic(b.mass[i], b.mass[j]),
                      tab.tangential[a, c], tab.alpha[a, c], tab.friction[a, c])
    return delta, n, li, lj, v_rel, v_damp, twist, props


def _law_inputs(b: Bodies, tab: Tables, i, j, spring, walls):
    """The pairs' geometry and springs with those of the ``walls`` (each (wall, material,
    list, springs, t)) after them, one array per quantity, and what the rows need apart."""
    delta, n, li, lj, v_rel, v_damp, twist, props = _pair_geometry(b, tab, i, j)
    if not walls:
        return (delta, n, v_rel, v_damp, twist, props, spring), (li, lj), ()
    wg = tuple(wall_geometry(b, tab, *w) for w in walls)

    def cat(first, field):
        return jnp.concatenate([first] + [getattr(g, field) for g in wg])

    merged = (cat(delta, "delta"), cat(n, "normal"), cat(v_rel, "v_rel"),
              cat(v_damp, "v_damp"), cat(twist, "twist"),
              PairProps(*(jnp.concatenate([a] + [g.props[k] for g in wg])
                          for k, a in enumerate(props))), cat(spring, "spring"))
    # the fields the law takes are left out of the rest (results of the cond, computed apart)
    return merged, (li, lj), tuple(g._replace(delta=None, v_rel=None, v_damp=None, twist=None,
                                              props=None, spring=None) for g in wg)


def _listed_forces(b: Bodies, tab: Tables, i, j, spring, model, barriers: bool = True,
                   walls: tuple = ()) -> PairForces:
    """The contact law on every listed pair. With ``barriers`` the geometry and the law's
    result are each computed inside a ``lax.cond`` (:func:`diffdem.compilation.computed_apart`):
    fused, each chain was recomputed by every consumer that reads it (a cross product reads
    each component twice), and the cond's results are its outputs, not copies of values
    computed before it. Their tangents and cotangents pass through the same conds, so the law
    then needs no tangent barriers of its own. The ``walls``' contacts run in the same law,
    after the pairs in its arrays (:func:`_law_inputs`)."""

    def law(merged):
        delta, n, v_rel, v_damp, twist, props, spring = merged
        return contact_force(delta, n, v_rel, twist, spring, props, model.dt, model.tension,
                             v_damp, barriers=not barriers)

    if barriers:
        merged, (li, lj), wg = computed_apart(_law_inputs, (b, tab, i, j, spring, walls), i[0])
        res_all = computed_apart(law, (merged,), i[0])
    else:
        merged, (li, lj), wg = _law_inputs(b, tab, i, j, spring, walls)
        res_all = law(merged)
    p = i.shape[0]
    res = type(res_all)(*(a[:p] for a in res_all))
    delta, n = merged[0][:p], merged[1][:p]
    arm = jnp.cross(res.tangential, n)  # torques (-l_i n) x F_t on i, (l_j n) x (-F_t) on j
    rows = [(i, jnp.concatenate([res.force, li * arm], 1)),
            (j, jnp.concatenate([-res.force, lj * arm], 1))]
    out, start = [], p
    for g in wg:
        f = g.normal.shape[0]
        out.append(wall_result(g, type(res_all)(*(a[start:start + f] for a in res_all)),
                               merged[0][start:start + f], merged[3][start:start + f]))
        start += f
    return PairForces(rows, res.spring, res.normal, jnp.sum(delta > 0, dtype=jnp.int32),
                      tuple(out))


def wall_forces(b: Bodies, tab: Tables, wall, material, pairs, spring, t, model,
                capacity: int = 0) -> WallForces:
    """One wall's contacts: with ``pairs`` None every sphere against ``wall.contact`` (springs
    (N, 3)), else the wall's list ``pairs = (particle (F,), triangle (F,))`` through the path
    its kind owns (springs (F, 3)). ``material`` is the wall's material index. ``capacity`` > 0
    (static, mesh walls): the mesh's contact rules and the contact law run on at most that many
    entries, those near their triangle (see :func:`_near_wall_forces`)."""
    if pairs is not None and 0 < capacity < pairs[0].shape[0] and wall.mesh is not None:
        return _near_wall_forces(b, tab, wall, material, pairs, spring, t, model, capacity)
    return _all_wall_forces(b, tab, wall, material, pairs, spring, t, model)


def _near_wall_forces(b: Bodies, tab: Tables, wall, material, pairs, spring, t, model,
                      capacity: int) -> WallForces:
    """:func:`wall_forces` of a mesh wall's list on the entries whose sphere is within its
    radius of the triangle's plane and of a ball around it (``Mesh.near_listed``) or carries a
    spring from the last step, gathered into
    ``capacity`` slots, the results put back into the list's slots (zero for every other
    entry: it neither touches nor held a spring, so its force and new spring are zero, and the
    mesh's rules per sphere, the merge of similar contacts and the hand-over of springs, see
    the same contacts). A step with more such entries than slots runs every entry (lax.cond;
    vmapped, both would run: a batched engine step gives no capacity). On the dragged bowl 22
    of the bowl wall's 1163 entries were near."""
    particle, triangle = pairs
    f = particle.shape[0]
    near = jax.lax.stop_gradient(wall.mesh.near_listed(
        wall.to_body(b.position[particle], t), b.radius[particle], triangle))
    near = near | jnp.any(spring != 0.0, axis=-1)

    def compact(_):
        slot = first_true(near, capacity)
        used = slot < f
        src = jnp.minimum(slot, f - 1)
        res = _all_wall_forces(b, tab, wall, material,
                               (particle[src], jnp.where(used, triangle[src], -1)),
                               jnp.where(used[:, None], spring[src], 0.0), t, model)

        def back(a, fill=0.0):
            return jnp.full((f,) + a.shape[1:], fill, a.dtype).at[slot].set(a, mode="drop")

        # the entries not run have no contact: their detail is an overlap of -1 and zeros
        detail = res.detail._replace(delta=back(res.detail.delta, -1.0))
        return WallForces(particle, back(res.force), back(res.torque), back(res.spring),
                          res.on_wall, res.on_wall_torque,
                          ContactDetail(*(back(a) if k else a for k, a in enumerate(detail))))

    def every(_):
        return _all_wall_forces(b, tab, wall, material, pairs, spring, t, model)

    return jax.lax.cond(jnp.sum(near) <= capacity, compact, every, None)


def _all_wall_forces(b: Bodies, tab: Tables, wall, material, pairs, spring, t, model
                     ) -> WallForces:
    """:func:`wall_forces` on every listed entry (or every sphere)."""
    g = wall_geometry(b, tab, wall, material, pairs, spring, t)
    res = contact_force(g.delta, g.normal, g.v_rel, g.twist, g.spring, g.props, model.dt,
                        model.tension, g.v_damp)
    return wall_result(g, res)


class WallGeometry(NamedTuple):
    """What the contact law needs of one wall's contacts, and what their rows need."""

    particle: jnp.ndarray | None  # (F,) the spheres, None: every sphere in order
    delta: jnp.ndarray
    normal: jnp.ndarray
    lever: jnp.ndarray  # (F, 1) sphere centre to contact point, along -normal
    v_rel: jnp.ndarray
    v_damp: jnp.ndarray
    twist: jnp.ndarray
    props: PairProps
    spring: jnp.ndarray  # (F, 3) the springs the contacts start from
    position: jnp.ndarray  # (F, 3) the spheres' centres
    weight: jnp.ndarray | None = None  # (F,) their share in the wall's force (None: 1)


def wall_geometry(b: Bodies, tab: Tables, wall, material, pairs, spring, t) -> WallGeometry:
    """One wall's contact geometry (see :func:`wall_forces` for the arguments)."""
    if pairs is None:
        particle, s = None, b
        wc = wall.contact(b.position, b.radius, t)
    else:
        particle, triangle = pairs
        wc, spring = listed_contacts(wall, b.position, b.radius, particle, triangle, t, spring)
        s = b.take(particle)
    n = wc.normal
    lever = (s.radius - 0.5 * wc.delta)[:, None]
    v_rel = s.velocity + jnp.cross(s.spin, -lever * n) - wc.point_velocity
    v_damp = s.damp_velocity + jnp.cross(s.damp_spin, -lever * n) - wc.point_velocity
    twist = 0.5 * jnp.sum(s.spin * n, axis=-1)
    mt = s.material
    props = PairProps(tab.modulus[mt, material], harmonic(s.radius, wc.wall_radius), s.mass,
                      tab.tangential[mt, material], tab.alpha[mt, material],
                      tab.friction[mt, material])
    return WallGeometry(particle, wc.delta, n, lever, v_rel, v_damp, twist, props, spring,
                        s.position, s.weight)


def wall_result(g: WallGeometry, res, delta=None, v_damp=None) -> WallForces:
    """The rows and the wall's force and torque from the law's result on ``g`` (``delta``
    and ``v_damp``: the law's, where ``g`` no longer holds them), and the contacts' detail."""
    torque = jnp.cross(-g.lever * g.normal, res.tangential)
    contact_point = g.position - g.lever * g.normal
    counted = res.force if g.weight is None else res.force * g.weight[:, None]
    detail = ContactDetail(g.delta if delta is None else delta, g.normal, contact_point,
                           g.v_damp if v_damp is None else v_damp, res.normal, res.tangential)
    return WallForces(g.particle, res.force, torque, res.spring, -jnp.sum(counted, axis=0),
                      -jnp.sum(jnp.cross(contact_point, counted), axis=0), detail)
