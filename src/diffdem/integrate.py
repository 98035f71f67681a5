"""State, a pure time step, and rollouts by ``jax.lax.scan``.

Three pytrees and one static record keep apart what changes, what is differentiated and what
is fixed:

* :class:`State` — time, positions, velocities, spins, the accelerations of the last step and
  the contact history (tangential springs of every candidate pair and of every sphere-wall
  contact);
* :class:`Params` — traced, differentiable: radii, material moduli/densities, per-material-pair
  restitution and friction, gravity, wall geometry. Changing them never recompiles;
* :class:`Layout` — integer bookkeeping (material index of each body, candidate pairs): traced
  (no recompile) but not differentiable;
* :class:`Model` — static, hashable options: time step, tension variant, shear rule.

The scheme is symplectic Euler (kick then drift, i.e. leapfrog with velocities at half steps, as
in Yade): bounded energy error for conservative contacts. The dashpots, though, need the velocity
at the instant of the positions, half a step after the stored one: seen at the half step, Tsuji
damping makes restitution first order in dt (-2.5 % at 100 steps per contact, e = 0.1). So the
state keeps the last step's accelerations and the dashpots see v + a dt/2 (``Model.damping_velocity
= "full-step"``, the default): the O(dt) term is gone, and what is left converges at ~dt^1.5,
limited by the t^(1/4) cusp of the Tsuji force at contact onset (measured in
tests/test_core_integrate.py). The tangential spring, a displacement history, still moves with
the half-step velocity that moved the positions. Candidate pairs here are all pairs
(``all_pairs``): enough for small systems; the cell/Verlet lists of the many-particle engine
replace ``Layout.pair_i/pair_j`` without changing the step. The forces of a step are assembled
by :func:`compute_forces` from the pair and wall parts of :mod:`diffdem.forces`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.errors import InputError, plain
from diffdem.forces import Bodies, Tables, pair_forces, wall_forces
from diffdem.materials import effective_modulus, sphere_mass, tangential_modulus
from diffdem.restitution import check_tension, damping_alpha


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Params:
    """Differentiable parameters (SI). M materials, W walls, N particles."""

    radius: jnp.ndarray  # (N,)
    youngs_modulus: jnp.ndarray  # (M,), inf = rigid
    poisson_ratio: jnp.ndarray  # (M,)
    density: jnp.ndarray  # (M,)
    restitution: jnp.ndarray  # (M, M), symmetric
    friction: jnp.ndarray  # (M, M), symmetric
    gravity: jnp.ndarray  # (3,)
    walls: tuple = ()  # wall pytrees (diffdem.walls)

    @staticmethod
    def of(radius, materials, restitution, friction, gravity=(0.0, 0.0, -9.81),
           walls=()) -> Params:
        """Params from named materials: ``materials`` a sequence of
        :class:`diffdem.materials.Material` (index = material id), ``restitution`` and
        ``friction`` symmetric (M, M) tables of the pairs (nested sequences). Checks the
        materials and the tables (InputError naming the material or the entry)."""
        mats = [m.checked() for m in materials]
        m = len(mats)
        tables = {}
        for name, table in (("restitution", restitution), ("friction", friction)):
            t = np.asarray(table, dtype=float)
            if t.shape != (m, m):
                raise InputError(f"{name} must be a {m} x {m} table (one row and column per "
                                 f"material), got shape {t.shape}")
            if not np.all(np.isfinite(t)):
                a, b = np.argwhere(~np.isfinite(t))[0]
                raise InputError(f"{name} entry ({a}, {b}) must be finite, got {plain(t[a, b])}")
            bad = np.argwhere(t != t.T)
            if len(bad):
                a, b = bad[0]
                raise InputError(f"{name} must be symmetric: entry ({a}, {b}) is "
                                 f"{plain(t[a, b])} but ({b}, {a}) is {plain(t[b, a])}")
            tables[name] = jnp.asarray(t)
        return Params(jnp.asarray(radius, dtype=float),
                      jnp.asarray([mt.youngs_modulus for mt in mats], dtype=float),
                      jnp.asarray([mt.poisson_ratio for mt in mats], dtype=float),
                      jnp.asarray([mt.density for mt in mats], dtype=float),
                      tables["restitution"], tables["friction"],
                      jnp.asarray(gravity, dtype=float), tuple(walls))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Layout:
    particle_material: jnp.ndarray  # (N,) int
    wall_material: jnp.ndarray  # (W,) int
    pair_i: jnp.ndarray  # (P,) int, candidate pairs i < j
    pair_j: jnp.ndarray  # (P,) int; padding entries have pair_i == pair_j (ignored)
    # per wall: None (analytic: every particle) or its contact list (particle (F,), triangle
    # (F,)): a mesh's sphere-triangle pairs, an analytic wall's nearby spheres (triangle 0);
    # padding entries have triangle < 0
    wall_pairs: tuple = ()
    #: static: evaluate the contact law on at most this many touching pairs (0: on every
    #: listed pair); see diffdem.forces
    contact_capacity: int = field(default=0, metadata=dict(static=True))
    #: static, per wall: a mesh wall's rules and contact law run on at most this many entries
    #: of its list (0 or absent: on every entry); see diffdem.forces.wall_forces
    wall_contact_capacity: tuple = field(default=(), metadata=dict(static=True))
    #: static: the name of a ``shard_map`` axis over whose devices the pair list is split
    #: (None: one device evaluates every pair); see :func:`compute_forces`
    pair_axis: str | None = field(default=None, metadata=dict(static=True))
    #: static: the pair law's geometry and result computed by compilation.computed_apart (see
    #: diffdem.forces.pair_forces; the engine turns it off in a vmapped batch)
    fusion_barriers: bool = field(default=True, metadata=dict(static=True))
    #: (N,) bool or None: the rows the lists may hold and the step moves (None: all); a
    #: domain's padding rows are False (diffdem.domains), as are spheres that left a scene
    #: (diffdem.engine.parked)
    live: jnp.ndarray | None = None
    #: (N,) or None: each row's share in the walls' force and torque (None: 1); a domain's
    #: halo and padding rows are 0, as their owners count them (diffdem.domains)
    wall_weight: jnp.ndarray | None = None


DAMPING_VELOCITIES = ("full-step", "half-step")


@dataclass(frozen=True)
class Model:
    dt: float
    tension: str = "allow"
    shear_rule: str = "mean"
    #: the velocity the dashpots see: "full-step" (v + a dt/2: restitution error ~dt^1.5) or
    #: "half-step" (the leapfrog velocity as stored, first order; what Yade-like codes do)
    damping_velocity: str = "full-step"

    def __post_init__(self):
        check_tension(self.tension)
        if self.damping_velocity not in DAMPING_VELOCITIES:
            raise ValueError(f"damping_velocity must be one of {DAMPING_VELOCITIES}, got "
                             f"{self.damping_velocity!r}")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class State:
    time: jnp.ndarray
    position: jnp.ndarray  # (N, 3)
    velocity: jnp.ndarray  # (N, 3)
    spin: jnp.ndarray  # (N, 3) angular velocity
    pair_spring: jnp.ndarray  # (P, 3) tangential spring of each candidate pair, force on i
    #: per wall: (N, 3) spring of every sphere with a wall that sees every sphere, None for a
    #: listed wall (its springs are in listed_spring)
    wall_spring: tuple = ()
    #: time and step are strongly typed (a weak type would not survive a resume file, and
    #: the resumed run would compile again)
    step: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0, dtype=int))
    #: per wall: None, or (F, 3) spring of each entry of its contact list (Layout.wall_pairs)
    listed_spring: tuple = ()
    acceleration: jnp.ndarray | None = None  # (N, 3) of the last step (gravity included)
    angular_acceleration: jnp.ndarray | None = None  # (N, 3) of the last step


class Forces(NamedTuple):
    force: jnp.ndarray  # (N, 3) contact forces on particles
    torque: jnp.ndarray  # (N, 3)
    pair_spring: jnp.ndarray
    wall_spring: tuple  # as State.wall_spring
    wall_force: jnp.ndarray  # (W, 3) force exerted by the particles on each wall
    pair_normal: jnp.ndarray  # (P,) normal force of each pair (compression > 0)
    wall_torque: jnp.ndarray | None = None  # (W, 3) torque on each wall about the lab origin
    listed_spring: tuple = ()  # as State.listed_spring
    touching: jnp.ndarray | None = None  # () int: pairs in contact at this step
    #: per wall, its contacts' rows and detail (diffdem.forces.WallForces)
    walls: tuple = ()


class Snapshot(NamedTuple):
    time: jnp.ndarray
    position: jnp.ndarray
    velocity: jnp.ndarray
    spin: jnp.ndarray
    wall_force: jnp.ndarray  # (W, 3) at the recorded step
    wall_force_mean: jnp.ndarray  # (W, 3) mean over the steps since the previous record


def all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.int32), j.astype(np.int32)


def make_layout(particle_material, wall_material=(), pairs=None, wall_pairs=()) -> Layout:
    pm = np.asarray(particle_material, dtype=np.int32)
    pi, pj = all_pairs(len(pm)) if pairs is None else pairs
    return Layout(jnp.asarray(pm), jnp.asarray(np.asarray(wall_material, dtype=np.int32)),
                  jnp.asarray(pi), jnp.asarray(pj), tuple(wall_pairs))


def initial_state(position, velocity=None, spin=None, n_pairs=0, n_walls=0) -> State:
    x = jnp.asarray(position, dtype=float)
    n = x.shape[0]
    zeros = jnp.zeros_like(x)
    return State(
        time=jnp.asarray(0.0, dtype=x.dtype),
        position=x,
        velocity=zeros if velocity is None else jnp.asarray(velocity, dtype=float),
        spin=zeros if spin is None else jnp.asarray(spin, dtype=float),
        pair_spring=jnp.zeros((n_pairs, 3)),
        wall_spring=tuple(jnp.zeros((n, 3)) for _ in range(n_walls)),
        acceleration=jnp.zeros_like(x),
        angular_acceleration=jnp.zeros_like(x),
    )


def particle_mass(params: Params, layout: Layout):
    return sphere_mass(params.radius, params.density[layout.particle_material])


def material_tables(params: Params, model: Model) -> Tables:
    """(M, M) tables of E_eq, the tangential modulus, alpha and friction."""
    E, nu = params.youngs_modulus, params.poisson_ratio
    e_eq = effective_modulus(E[:, None], nu[:, None], E[None, :], nu[None, :])
    kt_mod = tangential_modulus(E[:, None], nu[:, None], E[None, :], nu[None, :], model.shear_rule)
    alpha = damping_alpha(params.restitution, model.tension)
    return Tables(e_eq, kt_mod, alpha, params.friction)


def _damping_velocity(state: State, model: Model):
    """Velocities and spins at the instant of the positions, v + a dt/2 with the last step's
    accelerations (O(dt^2)), or the stored half-step ones (``damping_velocity="half-step"``, or
    a state built without accelerations)."""
    if model.damping_velocity == "half-step" or state.acceleration is None:
        return state.velocity, state.spin
    half = 0.5 * model.dt
    return (state.velocity + half * state.acceleration,
            state.spin + half * state.angular_acceleration)


def bodies_of(state: State, params: Params, layout: Layout, model: Model) -> Bodies:
    """The particles as the contact laws see them at ``state``."""
    vd, wd = _damping_velocity(state, model)
    return Bodies(state.position, state.velocity, state.spin, vd, wd, params.radius,
                  particle_mass(params, layout), layout.particle_material, layout.wall_weight)


def compute_forces(state: State, params: Params, layout: Layout, model: Model) -> Forces:
    """The contact forces and torques on every particle, and on every wall, at ``state``: the
    pairs of ``layout`` and each wall (its contact list where ``layout.wall_pairs`` has one,
    else every sphere; :mod:`diffdem.forces`), their rows added up here. An analytic wall's
    listed contacts go through the pairs' contact law, in the same arrays, where that law
    runs on at most ``forces.MERGE_MAX_SLOTS`` slots.
    With ``layout.pair_axis`` (inside a split rollout) the pairs are this device's share and
    the pair springs and normal forces returned are the share's (:func:`_split_pair_forces`)."""
    x = state.position
    bodies = bodies_of(state, params, layout, model)
    tables = material_tables(params, model)
    force, torque = jnp.zeros_like(x), jnp.zeros_like(x)
    n_walls = len(params.walls)
    wall_pairs = layout.wall_pairs or (None,) * n_walls
    unlisted = state.wall_spring or (None,) * n_walls
    listed = state.listed_spring or (None,) * n_walls
    capacity = layout.wall_contact_capacity or (0,) * n_walls
    # the analytic walls' listed contacts go to the pairs' contact law, which runs them in its
    # arrays where it runs on few slots (forces.MERGE_MAX_SLOTS); not where the pairs are split
    # over devices: every device runs every wall
    merged = [k for k, w in enumerate(params.walls) if layout.pair_axis is None
              and wall_pairs[k] is not None and w.mesh is None]
    if layout.pair_axis is None:
        pairs = pair_forces(bodies, tables, layout.pair_i, layout.pair_j, state.pair_spring,
                            model, layout.contact_capacity, layout.fusion_barriers,
                            tuple((params.walls[k], layout.wall_material[k], wall_pairs[k],
                                   listed[k], state.time) for k in merged))
        # (particle, (F, 6) force and torque rows) of every listed contact, added by one scatter
        rows = list(pairs.rows)
    else:
        pairs, both = _split_pair_forces(bodies, tables, layout, state.pair_spring, model)
        force, torque, rows = both[:, :3], both[:, 3:], []
    on_wall, on_wall_torque, wall_spring, listed_spring, each = [], [], [], [], []
    for k, wall in enumerate(params.walls):
        is_listed = wall_pairs[k] is not None
        if k in merged:
            wf = pairs.walls[merged.index(k)]
        else:
            wf = wall_forces(bodies, tables, wall, layout.wall_material[k], wall_pairs[k],
                             listed[k] if is_listed else unlisted[k], state.time, model,
                             capacity[k])
        if is_listed:
            rows.append((wf.particle, jnp.concatenate([wf.force, wf.torque], 1)))
        else:
            force, torque = force + wf.force, torque + wf.torque
        wall_spring.append(unlisted[k] if is_listed else wf.spring)
        listed_spring.append(wf.spring if is_listed else listed[k])
        on_wall.append(wf.on_wall)
        on_wall_torque.append(wf.on_wall_torque)
        each.append(wf)
    if rows:
        both = _rows_added(rows, jnp.zeros((x.shape[0], 6), x.dtype))
        force, torque = force + both[:, :3], torque + both[:, 3:]
    wall_force = jnp.stack(on_wall) if n_walls else jnp.zeros((0, 3))
    wall_torque = jnp.stack(on_wall_torque) if n_walls else jnp.zeros((0, 3))
    has_list = any(s is not None for s in listed_spring)
    return Forces(force, torque, pairs.spring, tuple(wall_spring) if n_walls else
                  state.wall_spring, wall_force, pairs.normal, wall_torque,
                  tuple(listed_spring) if has_list else state.listed_spring, pairs.touching,
                  tuple(each))


def _rows_added(rows, base):
    """``base`` ((R, 6) force and torque rows) with every contact's rows of ``rows`` (a list of
    (particle (F,), (F, 6))) added in one scatter (see diffdem.forces: faster than one per
    array and end)."""
    if not rows:
        return base
    return base.at[jnp.concatenate([k for k, _ in rows])].add(
        jnp.concatenate([v for _, v in rows]))


def _split_pair_forces(bodies: Bodies, tables: Tables, layout: Layout, spring, model: Model):
    """The pair forces with the list split over the devices of ``layout.pair_axis``, inside a
    ``shard_map`` in which every device holds the whole state but only its share of the pair
    springs (``spring``: the share, a contiguous 1/d of the list's slots; see
    :func:`diffdem.engine.rollout_split`). Each device runs the contact law on its share's pairs (on
    at most 1/d of the touching-pair slots) and adds their rows into an (N, 6) force and
    torque array; one ``psum`` gives every device the whole sum. The springs and normal forces
    returned are the share's. The touching count is d times the largest share's, so that
    ``contact_capacity`` (the whole list's) overflows when one share's slots did and the lists
    grow to fit the largest. Returns (PairForces of the share, (N, 6) summed rows)."""
    axis = layout.pair_axis
    d, k = jax.lax.axis_size(axis), jax.lax.axis_index(axis)
    share, n = spring.shape[0], bodies.position.shape[0]
    i, j = (jax.lax.dynamic_slice_in_dim(a, k * share, share)
            for a in (layout.pair_i, layout.pair_j))
    mine = pair_forces(bodies, tables, i, j, spring, model, -(-layout.contact_capacity // d),
                       layout.fusion_barriers)
    # one collective per step, not a psum and a pmax: every share's touching count rides in
    # rows of their own after the particles', at the share's place
    extra = -(-d // 6)
    count = jnp.zeros((6 * extra,), bodies.position.dtype).at[k].set(mine.touching)
    rows = _rows_added(mine.rows, jnp.concatenate(
        [jnp.zeros((n, 6), bodies.position.dtype), count.reshape(extra, 6)]))
    rows = jax.lax.psum(rows, axis)
    touching = d * jnp.max(rows[n:]).astype(mine.touching.dtype)
    return mine._replace(rows=[], touching=touching), rows[:n]


def step(state: State, params: Params, layout: Layout, model: Model) -> tuple[State, Forces]:
    """One symplectic-Euler step; returns the new state and the forces used."""
    f = compute_forces(state, params, layout, model)
    mass = particle_mass(params, layout)
    inertia = 0.4 * mass * params.radius**2
    dt = model.dt
    acc = f.force / mass[:, None] + params.gravity
    ang = f.torque / inertia[:, None]
    if layout.live is not None:  # rows taken out of the run (padding, spheres that left it)
        acc = jnp.where(layout.live[:, None], acc, 0.0)
        ang = jnp.where(layout.live[:, None], ang, 0.0)
    v = state.velocity + acc * dt
    w = state.spin + ang * dt
    new = State(state.time + dt, state.position + v * dt, v, w, f.pair_spring, f.wall_spring,
                state.step + 1, f.listed_spring, acc, ang)
    return new, f


def rollout(state: State, params: Params, layout: Layout, model: Model, n_records: int,
            record_every: int = 1, checkpoint: bool = True) -> tuple[State, Snapshot]:
    """Advance ``n_records * record_every`` steps, recording a Snapshot every ``record_every``.

    With ``checkpoint=True`` each segment of ``record_every`` steps is wrapped in
    ``jax.checkpoint``, and each step within it: reverse mode then stores one state per record,
    recomputes the states inside a segment and each step's intermediates from its state, so
    memory grows with ``n_records + record_every`` states, not with their product (choose both
    ~ sqrt(total steps) for long differentiable runs).
    """

    def segment(s, _):
        def body(c, _):
            c2, f = step(c, params, layout, model)
            return c2, f.wall_force

        s, wf = jax.lax.scan(jax.checkpoint(body) if checkpoint else body, s, None,
                             length=record_every)
        snap = Snapshot(s.time, s.position, s.velocity, s.spin, wf[-1], jnp.mean(wf, axis=0))
        return s, snap

    seg = jax.checkpoint(segment) if checkpoint else segment
    return jax.lax.scan(seg, state, None, length=n_records)


def kinetic_energy(state: State, params: Params, layout: Layout):
    """Translational plus rotational kinetic energy (J)."""
    m = particle_mass(params, layout)
    inertia = 0.4 * m * params.radius**2
    return 0.5 * jnp.sum(m * jnp.sum(state.velocity**2, -1)) + 0.5 * jnp.sum(
        inertia * jnp.sum(state.spin**2, -1))
