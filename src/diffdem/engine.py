"""The many-particle engine: neighbour lists inside the time step, and chunked rollouts.

A run is a sequence of jitted chunks, each a ``lax.scan`` over records of ``record_every``
steps. Between chunks the host checks the neighbour-list overflow flag (a chunk that overflowed
is redone from its start with larger capacities: never a silently missed contact), reports
progress and may save the state. The chunking does not change the result: the carried state
(particles, springs, lists and their reference positions) is the same whether the steps run in
one scan or many.

Typical use (a bowl scene assembled from these pieces)::

    rod = SolidCylinder.make(0.005, 0.015, 0.115, center=(0.025, 0.0, 0.0))
    walls = (Plane.make(),                                        # floor, z = 0
             Cylinder.make(0.05, lower=0.0, upper=0.1, inside=True),  # bowl wall
             Moving(rod, Rotation.make(omega=20.0, start_time=0.25)))  # rod about the z axis
    # (or facets: Moving(load_stl("rod.stl", scale=1e-3), Rotation.make(...)))
    params = Params.of(radius, (CERAMIC, STEEL), e_table, mu_table, walls=walls)
    sim = setup(position, params, particle_material, wall_material=[1, 1, 1],
                model=Model(dt), domain=((-0.06, -0.06, -0.01), (0.06, 0.06, 0.12)))
    state, nbrs, rec, sim = simulate(sim, params, n_records=1000, record_every=100,
                                     chunk_records=50, progress=print)
    rec.wall_force_mean[:, 2]  # (records, 3) force of the media on the rod
    rec.wall_torque_mean[:, 2]  # (records, 3) its torque about the lab origin
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem import compilation
from diffdem import neighbors as nb
from diffdem.errors import InputError, SimulationError
from diffdem.integrate import Layout, Model, Params, State, initial_state, make_layout, step

#: default largest initial overlap accepted, as a fraction of the smaller radius
OVERLAP_TOLERANCE = 0.01


class Record(NamedTuple):
    time: jnp.ndarray
    position: jnp.ndarray
    velocity: jnp.ndarray
    spin: jnp.ndarray
    wall_force: jnp.ndarray  # (W, 3) force of the particles on each wall at the record step
    wall_force_mean: jnp.ndarray  # (W, 3) mean over the steps since the previous record
    wall_torque: jnp.ndarray  # (W, 3) about the lab origin
    wall_torque_mean: jnp.ndarray
    rebuilds: jnp.ndarray  # number of list builds so far


@dataclass(frozen=True)
class Simulation:
    """Everything static or integer about a run: the model, the layout and the list spec."""

    model: Model
    layout: Layout
    spec: nb.NeighborSpec
    state: State
    nbrs: nb.Neighbors


def engine_step(state: State, nbrs: nb.Neighbors, params: Params, layout: Layout, model: Model,
                spec: nb.NeighborSpec):
    """Update the lists if needed, then one integrate.step on them: (state, nbrs, forces)."""
    nbrs, state = nb.update(spec, nbrs, state, params)
    state, f = step(state, params, nb.layout_with(layout, nbrs), model)
    return state, nbrs, f


def rollout(state: State, nbrs: nb.Neighbors, params: Params, layout: Layout, model: Model,
            spec: nb.NeighborSpec, n_records: int, record_every: int = 1,
            checkpoint: bool = True, particles: bool = True):
    """``n_records * record_every`` steps in one scan (differentiable; jit with static model,
    spec, n_records, record_every). Check ``did_overflow(nbrs)`` on the result before trusting
    it. With ``checkpoint`` each record segment is rematerialised in reverse mode. With
    ``particles=False`` the records keep the walls' forces only (positions, velocities and
    spins are (0, 3) per record): a long run then stores kilobytes, not gigabytes."""

    def segment(carry, _):
        def body(c, _):
            s, n = c
            s, n, f = engine_step(s, n, params, layout, model, spec)
            return (s, n), (f.wall_force, f.wall_torque)

        (s, n), (wf, wt) = jax.lax.scan(body, carry, None, length=record_every)
        x, v, w = ((s.position, s.velocity, s.spin) if particles
                   else (jnp.zeros((0, 3)),) * 3)
        rec = Record(s.time, x, v, w, wf[-1], jnp.mean(wf, 0), wt[-1], jnp.mean(wt, 0),
                     n.builds)
        return (s, n), rec

    seg = jax.checkpoint(segment) if checkpoint else segment
    (state, nbrs), recs = jax.lax.scan(seg, (state, nbrs), None, length=n_records)
    return state, nbrs, recs


_chunk = compilation.jit(rollout, static_argnames=("model", "spec", "n_records", "record_every",
                                                   "checkpoint", "particles"))


def check_initial(state: State, params: Params, nbrs: nb.Neighbors,
                  layout: Layout | None = None, tolerance: float = OVERLAP_TOLERANCE):
    """Raise InputError (one line) for non-finite positions/velocities or initial overlaps
    (sphere-sphere or sphere-wall) deeper than ``tolerance`` times the smaller radius."""
    x = np.asarray(state.position)
    for name, arr in (("position", x), ("velocity", np.asarray(state.velocity))):
        bad = ~np.all(np.isfinite(arr), axis=1)
        if bad.any():
            k = int(np.nonzero(bad)[0][0])
            raise InputError(f"particle {k} has a non-finite {name} {arr[k].tolist()}")
    r = np.asarray(params.radius)
    i, j = np.asarray(nbrs.pair_i), np.asarray(nbrs.pair_j)
    ok = i != j
    i, j = i[ok], j[ok]
    if len(i):
        depth = (r[i] + r[j] - np.linalg.norm(x[i] - x[j], axis=1)) / np.minimum(r[i], r[j])
        k = int(np.argmax(depth))
        if depth[k] > tolerance:
            raise InputError(f"particles {i[k]} and {j[k]} overlap by {depth[k]:.3g} of the "
                             f"smaller radius at the start (tolerance {tolerance:g})")
    for w, wall in enumerate(params.walls):
        if nbrs.wall_pairs[w] is not None:  # the geometry of the wall's listed entries
            p, tri = nbrs.wall_pairs[w]
            wc = wall.contact_listed(state.position[p], params.radius[p], tri, state.time)
            depth = np.where(np.asarray(tri) >= 0, np.asarray(wc.delta), -1.0) / r[np.asarray(p)]
            who = np.asarray(p)
        else:
            wc = wall.contact(state.position, params.radius, state.time)
            depth = np.asarray(wc.delta) / r
            who = np.arange(len(r))
        if depth.size and np.max(depth) > tolerance:
            k = int(np.argmax(depth))
            raise InputError(f"particle {who[k]} overlaps wall {w} ({type(wall).__name__}) by "
                             f"{depth[k]:.3g} of its radius at the start (tolerance "
                             f"{tolerance:g})")


def setup(position, params: Params, particle_material, wall_material, model: Model,
          velocity=None, spin=None, skin: float | None = None, capacity_factor: float = 1.5,
          domain=None, overlap_tolerance: float = OVERLAP_TOLERANCE,
          list_walls: bool = True, time: float = 0.0) -> Simulation:
    """Allocate lists (host), build the initial state and check it (InputError on bad input).
    ``list_walls``: see :func:`diffdem.neighbors.allocate`; ``time``: the time of the start
    state (moving walls stand where they are then)."""
    x = np.asarray(position, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"positions must be an (N, 3) array, got shape {x.shape}")
    if len(params.walls) != len(np.atleast_1d(wall_material)) and len(params.walls):
        raise InputError(f"{len(params.walls)} walls but {len(wall_material)} wall materials")
    spec, nbrs = nb.allocate(x, params.radius, params.walls, time, skin, capacity_factor, domain,
                             list_walls)
    state = initial_state(x, velocity, spin, n_pairs=spec.pair_capacity,
                          n_walls=len(params.walls))
    state = replace(state, time=jnp.asarray(float(time)))
    state = nb.empty_history(spec, state)
    layout = make_layout(particle_material, wall_material, pairs=(np.zeros(0, np.int32),) * 2)
    check_initial(state, params, nbrs, layout, overlap_tolerance)
    return Simulation(model, layout, spec, state, nbrs)


class Progress(NamedTuple):
    chunk: int
    steps_done: int
    steps_total: int
    sim_time: float
    wall_seconds: float
    redone: int
    rebuilds: int


def simulate(sim: Simulation, params: Params, n_records: int, record_every: int = 1,
             chunk_records: int | None = None, progress=None, on_chunk=None,
             grow_factor: float = 1.5, max_redo: int = 8, max_pair_capacity: int | None = None,
             state: State | None = None, nbrs: nb.Neighbors | None = None,
             particles: bool = True):
    """Run ``n_records * record_every`` steps in chunks of ``chunk_records`` records.

    After each chunk: overflow -> grow capacities and redo the chunk from its start (at most
    ``max_redo`` times, then SimulationError); ``progress(Progress)`` and
    ``on_chunk(state, nbrs, sim)`` (e.g. to save) are called if given. Returns
    (state, nbrs, records as numpy arrays, the possibly grown Simulation).
    """
    state = sim.state if state is None else state
    nbrs = sim.nbrs if nbrs is None else nbrs
    chunk_records = n_records if chunk_records is None else max(1, min(chunk_records, n_records))
    spec = sim.spec
    if nbrs.pair_i.shape[0] != spec.pair_capacity:
        raise ValueError(f"the lists ({nbrs.pair_i.shape[0]} pairs) do not belong to this "
                         f"Simulation's spec ({spec.pair_capacity}); pass the Simulation that "
                         "on_chunk received with them")
    out, done, t0, redone = [], 0, _time.perf_counter(), 0
    k = 0
    while done < n_records:
        m = min(chunk_records, n_records - done)
        if nb.did_overflow(nbrs):  # the start lists are themselves incomplete: rebuild them
            spec = nb.grow(spec, nbrs, grow_factor, max_pair_capacity)
            nbrs, state = nb.rebuild_into(spec, nbrs, state, params)
            redone += 1
        for attempt in range(max_redo + 1):
            s1, n1, rec = _chunk(state, nbrs, params, sim.layout, sim.model, spec, m,
                                 record_every, False, particles)
            if not nb.did_overflow(n1):
                break
            if attempt == max_redo:
                raise SimulationError(f"neighbour lists still overflow after {max_redo} "
                                      "enlargements")
            spec = nb.grow(spec, n1, grow_factor, max_pair_capacity)
            nbrs, state = nb.resize(spec, replace(nbrs, max_occupancy=n1.max_occupancy,
                                                  max_pairs=n1.max_pairs,
                                                  max_facets=n1.max_facets), state)
            redone += 1
        state, nbrs = s1, n1
        out.append(jax.tree_util.tree_map(np.asarray, rec))
        done += m
        k += 1
        sim = replace(sim, spec=spec)
        if progress is not None:
            progress(Progress(k, done * record_every, n_records * record_every,
                              float(state.time), _time.perf_counter() - t0, redone,
                              int(nbrs.builds)))
        if on_chunk is not None:
            on_chunk(state, nbrs, sim)
    recs = Record(*(np.concatenate([getattr(r, f) for r in out]) for f in Record._fields))
    return state, nbrs, recs, sim
