"""The many-particle engine: a host sizing pass, a pure rollout under a fixed spec, a host driver.

* :func:`setup` (host, once) measures the packing and fixes every capacity (the cell grid and
  its particles per cell, the pair list, each wall's contact list) in a static, hashable
  :class:`Spec`, builds the start state and lists and checks them (InputError on bad input).
  It returns a :class:`Run`: the spec, the layout, and the state and lists a rollout carries.
  They travel together because the lists' shapes are the spec's capacities.
* :func:`rollout` (pure) runs ``n_records * record_every`` steps of a Run under its fixed spec,
  rebuilding the lists inside the scan whenever a particle has moved half the skin, and returns
  the Run after them and what it recorded (:class:`Recorded`). It can be jitted (compile it
  with :func:`diffdem.compilation.jit`, as the engine does), differentiated (with
  ``checkpoint=True`` each record segment is rematerialised in reverse mode), and vmapped over
  a batch of parameters or start states (:func:`stack`, :func:`broadcast`); the batch axis can
  be sharded over devices like any leading axis (and one Run's pair list split over several
  devices: :func:`rollout_split`; its spheres partitioned by space: :mod:`diffdem.domains`).
  Nothing raises inside jit: a list that did not
  fit sets a sticky flag in the Run, which :func:`overflowed` reads on the host for one run or
  for any member of a batch. A Run that overflowed must not be trusted.
* :func:`advance` (host) is the rollout jitted (vmapped with ``batched=True``), redone from its
  start with larger capacities while any member overflowed: a contact is never missed
  silently. :func:`simulate` runs :func:`advance` chunk after chunk, with progress reports, an
  on-chunk hook (to save: the Run it is given resumes the run) and the records as NumPy arrays.

Chunking does not change the result: the carried state (particles, springs, lists and their
reference positions) is the same whether the steps run in one scan or many.

Typical use (a bowl scene assembled from these pieces)::

    rod = SolidCylinder.make(0.005, 0.015, 0.115, center=(0.025, 0.0, 0.0))
    walls = (Plane.make(),                                        # floor, z = 0
             Cylinder.make(0.05, lower=0.0, upper=0.1, inside=True),  # bowl wall
             Moving(rod, Rotation.make(omega=20.0, start_time=0.25)))  # rod about the z axis
    # (or facets: Moving(load_stl("rod.stl", scale=1e-3), Rotation.make(...)))
    params = Params.of(radius, (CERAMIC, STEEL), e_table, mu_table, walls=walls)
    run = setup(position, params, particle_material, wall_material=[1, 1, 1],
                model=Model(dt), domain=((-0.06, -0.06, -0.01), (0.06, 0.06, 0.12)))
    run, rec = simulate(run, params, n_records=1000, record_every=100, chunk_records=50,
                        progress=print)
    rec.wall_force_mean[:, 2]  # (records, 3) force of the media on the rod
    rec.wall_torque_mean[:, 2]  # (records, 3) its torque about the lab origin

    # differentiable: d(final kinetic energy)/d(restitution table) under run's fixed spec
    def energy(e):
        end, _ = rollout(run, replace(params, restitution=e), n_records=10, record_every=20)
        return kinetic_energy(end.state, params, end.layout), end.nbrs.overflow
    g, overflow = jax.grad(energy, has_aux=True)(params.restitution)  # trust g if not overflow

    # a batch: three restitution tables in one vmapped run, overflow of any member redone
    batch = stack([replace(params, restitution=e) for e in tables])
    runs, recs, redone = advance(broadcast(run, 3), batch, 10, 20, batched=True)
"""

from __future__ import annotations

import functools
import time as _time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from diffdem import compilation, integrate
from diffdem import neighbors as nb
from diffdem.errors import InputError, SimulationError
from diffdem.integrate import Forces, Layout, Model, Params, State, initial_state, make_layout

#: default largest initial overlap accepted, as a fraction of the smaller radius
OVERLAP_TOLERANCE = 0.01
#: lists that overflowed are redone with this many times the largest counts seen
GROW_FACTOR = 1.5


class Recorded(NamedTuple):
    """What a rollout records every ``record_every`` steps: one row per record (a leading batch
    axis before it for a vmapped run)."""

    time: jnp.ndarray
    position: jnp.ndarray  # (N, 3); (0, 3) with particles=False
    velocity: jnp.ndarray
    spin: jnp.ndarray
    wall_force: jnp.ndarray  # (W, 3) force of the particles on each wall at the record step
    wall_force_mean: jnp.ndarray  # (W, 3) mean over the steps since the previous record
    wall_torque: jnp.ndarray  # (W, 3) about the lab origin
    wall_torque_mean: jnp.ndarray
    rebuilds: jnp.ndarray  # number of list builds so far
    #: what ``rollout(observe=fn)`` evaluated at each record step: ``fn(state, params)``, a
    #: pytree (None without one)
    observed: object = None


def concatenated(parts, axis: int = 0) -> Recorded:
    """Chunks' records joined along the record axis (``axis``: 1 behind a batch axis), as
    NumPy arrays."""
    return jax.tree_util.tree_map(lambda *a: np.concatenate([np.asarray(b) for b in a], axis),
                                  *parts)


@dataclass(frozen=True)
class Spec:
    """Everything static about a run (hashable): a rollout compiles once per Spec."""

    model: Model
    lists: nb.NeighborSpec  # the grid and every list capacity
    #: what every step adds to ``Run.tally`` (None: nothing): an object with ``update(tally,
    #: state, forces, params, layout, model) -> tally``, hashable (diffdem.surface.Patches)
    tally: object = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Run:
    """A run at one instant: the carried state and lists and the integer layout (traced) under
    a static spec. What :func:`setup` returns and :func:`rollout`, :func:`advance` and
    :func:`simulate` take and give back; saved (as host arrays) it resumes a run."""

    state: State
    nbrs: nb.Neighbors
    layout: Layout  # material of every body; its pairs are replaced by the lists at each step
    spec: Spec = field(metadata=dict(static=True))
    #: what ``spec.tally`` has accumulated over the steps (a pytree; None without one)
    tally: object = None


def step(run: Run, params: Params, axis_name=None, pair_axis=None) -> tuple[Run, Forces]:
    """Update the lists if needed, then one integrate.step on them (``axis_name``: see
    :func:`diffdem.neighbors.update`; ``pair_axis``: the pairs split over that shard_map axis,
    see :func:`diffdem.integrate.compute_forces`)."""
    lists = run.spec.lists
    nbrs, state = nb.update(lists, run.nbrs, run.state, params, axis_name, pair_axis,
                            run.layout.live)
    # vmapped as a batch (an axis name), the mesh walls run every entry (there lax.cond
    # would run both of its branches) and the pair law is not computed apart (selects there)
    layout = nb.layout_with(run.layout, nbrs, lists, mesh_contacts=axis_name is None,
                            barriers=axis_name is None)
    if pair_axis is not None:
        layout = replace(layout, pair_axis=pair_axis)
    new, f = integrate.step(state, params, layout, run.spec.model)
    tally = run.tally
    if run.spec.tally is not None:  # the forces of the step, at the state they were taken at
        tally = run.spec.tally.update(tally, state, f, params, layout, run.spec.model)
    return replace(run, state=new, nbrs=nb.saw_contacts(lists, nbrs, f.touching),
                   tally=tally), f


def rollout(run: Run, params: Params, n_records: int, record_every: int = 1,
            checkpoint: bool = True, particles: bool = True, axis_name=None, active=None,
            pair_axis=None, exchange=None, observe=None) -> tuple[Run, Recorded]:
    """``n_records * record_every`` steps in one scan under ``run.spec`` (pure; jit with
    ``n_records``, ``record_every``, ``checkpoint`` and ``particles`` static). Check
    :func:`overflowed` on the result before trusting it. With ``checkpoint`` each record
    segment is rematerialised in reverse mode, and within it each step (the backward pass of a
    segment keeps one state per step and recomputes each step's intermediates next to their
    use: a settling column's gradient over 32 x 32 steps ran in 0.87x the time with 0.29x the
    temporary memory of reading them back from a stacked store). With ``particles=False`` the
    records keep the walls' forces only (positions, velocities and spins are (0, 3) per
    record): a long run then stores kilobytes, not gigabytes. Vmapped, give the vmap an
    ``axis_name`` and pass it here: the batch then rebuilds its lists together, as one branch
    (see :func:`diffdem.neighbors.update`; without it every step rebuilds every member's
    lists). ``active`` (traced, optional): only the first ``active`` records are run, the
    state stays as it is through the rest and their records are zeros; one compiled program
    then serves a shorter chunk too (the bowl's last chunk compiled its own, ~15 s).
    ``pair_axis``: called inside a ``shard_map`` of that axis name (every device holding the
    whole Run but its share of the pair springs), the pair list is split over the axis's
    devices (:func:`rollout_split`). ``exchange`` (static, optional): ``(run, forces) -> (run,
    forces)`` after every step, inside the step's checkpoint (a domain's halo exchange,
    :mod:`diffdem.domains`). ``observe`` (static, optional): ``fn(state, params) -> pytree``
    evaluated at every record step and recorded as ``Recorded.observed`` (a scene's
    observables: the slope of a free surface, a mean speed), as diffrax's ``SaveAt(fn=...)``:
    a long run then keeps what it measures, not every sphere."""

    def segment(carry, _):
        def body(c, _):
            r, f = step(replace(run, state=c[0], nbrs=c[1], tally=c[2]), params, axis_name,
                        pair_axis)
            if exchange is not None:
                r, f = exchange(r, f)
            return (r.state, r.nbrs, r.tally), (f.wall_force, f.wall_torque)

        step_fn = jax.checkpoint(body) if checkpoint else body
        (s, n, t), (wf, wt) = jax.lax.scan(step_fn, carry, None, length=record_every)
        x, v, w = ((s.position, s.velocity, s.spin) if particles  # (empty: varying as s does)
                   else (jnp.zeros((0, 3), s.position.dtype) + 0.0 * s.time,) * 3)
        rec = Recorded(s.time, x, v, w, wf[-1], jnp.mean(wf, 0), wt[-1], jnp.mean(wt, 0),
                       n.builds, None if observe is None else observe(s, params))
        return (s, n, t), rec

    seg = jax.checkpoint(segment) if checkpoint else segment
    carry, xs = (run.state, run.nbrs, run.tally), None
    if active is not None:
        shapes = jax.eval_shape(seg, carry, None)[1]
        run_seg, xs = seg, jnp.arange(n_records)

        def idle(c):  # zero records that vary as the carry does (inside a shard_map too)
            z = 0.0 * c[0].time
            return c, jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype)
                                             + z.astype(a.dtype), shapes)

        def seg(c, k):  # noqa: F811  (the segment, or nothing past ``active``)
            return jax.lax.cond(k < active, lambda c: run_seg(c, None), idle, c)

    (state, nbrs, tally), recs = jax.lax.scan(seg, carry, xs, length=n_records)
    return replace(run, state=state, nbrs=nbrs, tally=tally), recs


def _rollout_batch(run: Run, params: Params, n_records: int, record_every: int,
                   checkpoint: bool, particles: bool, active=None, observe=None):
    """:func:`rollout` vmapped over the leading axis of ``run`` and ``params`` (``active`` is
    the batch's, not a member's: the gate stays a branch)."""
    return jax.vmap(lambda r, p: rollout(r, p, n_records, record_every, checkpoint, particles,
                                         BATCH_AXIS, active, observe=observe),
                    axis_name=BATCH_AXIS)(run, params)


#: the vmap axis of a batched rollout (the batch rebuilds its lists together)
BATCH_AXIS = "batch"
#: the shard_map axis over whose devices a split rollout divides the pair list
PAIR_AXIS = "pairs"


def rollout_split(run: Run, params: Params, n_records: int, record_every: int,
                   checkpoint: bool, particles: bool, active=None, devices: tuple = ()):
    """:func:`rollout` of one Run with its pair list split over ``devices`` (static, two or
    more; pure, differentiable: jit with ``devices`` static too). A ``shard_map`` in which every
    device holds the whole Run but only a contiguous share of the pair springs, runs every
    step's list check, walls and integration itself and the contact law on its share of the
    listed pairs (:func:`diffdem.integrate.compute_forces`); one sum over the devices per step
    gives each the forces. The trajectory is one device's to rounding (the forces are summed
    in another order). The pair capacity must divide by the number of devices
    (:func:`advance` pads it; by hand: :func:`split_ready`), and the Run's arrays must be on
    the devices (:func:`replicated`). On a CPU, devices are host devices
    (``XLA_FLAGS=--xla_force_host_platform_device_count=N`` before JAX starts), whose shares
    run on its cores at once (benchmarks/split_pairs.py times it). The particles are not
    divided: every device holds and moves all of them (memory per device O(N), not O(N/d)),
    and the rest of a step (walls, integration, the list check) is every device's whole."""
    if not hasattr(jax, "shard_map") or not hasattr(jax.lax, "axis_size"):
        raise RuntimeError(f"splitting one run over devices needs a JAX with jax.shard_map and "
                           f"jax.lax.axis_size; this is JAX {jax.__version__}: upgrade it")
    mesh = Mesh(np.array(devices), (PAIR_AXIS,))
    whole = jax.tree_util.tree_map(lambda _: PartitionSpec(), run)
    specs = replace(whole, state=replace(whole.state, pair_spring=PartitionSpec(PAIR_AXIS)))

    def one(r, p, a):
        return rollout(r, p, n_records, record_every, checkpoint, particles, None, a, PAIR_AXIS)

    return jax.shard_map(one, mesh=mesh, in_specs=(specs, PartitionSpec(), PartitionSpec()),
                         out_specs=(specs, PartitionSpec()))(run, params, active)


def replicated(tree, devices):
    """``tree`` with a copy of every array on each of ``devices`` (what a split rollout takes)."""
    where = NamedSharding(Mesh(np.array(devices), (PAIR_AXIS,)), PartitionSpec())
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, where), tree)


_STATIC = ("n_records", "record_every", "checkpoint", "particles")
_rollout = compilation.jit(rollout, static_argnames=_STATIC + ("observe",))
_rollout_batched = compilation.jit(_rollout_batch, static_argnames=_STATIC + ("observe",))
_rollout_split_jit = compilation.jit(rollout_split, static_argnames=_STATIC + ("devices",))


def split_ready(run: Run, shares: int) -> Run:
    """``run`` with a pair capacity that divides into ``shares`` equal shares (padding added)."""
    lists = run.spec.lists
    capacity = -(-lists.pair_capacity // shares) * shares
    if capacity == lists.pair_capacity:
        return run
    return _resized(run, run.nbrs, replace(lists, pair_capacity=capacity), False)


def overflowed(run: Run) -> bool:
    """Host check: True if a list of the run (of any member of a batch) did not fit since its
    lists were sized: its results are not to be trusted."""
    return nb.did_overflow(run.nbrs)


def stack(trees):
    """One pytree with a leading batch axis from a sequence of pytrees of one structure (Params
    of different restitutions, Runs from different start states)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def broadcast(tree, size: int):
    """``tree`` repeated ``size`` times along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (size,) + jnp.shape(a)), tree)


def tallying(run: Run, tally, window) -> Run:
    """``run`` with ``tally`` (e.g. :class:`diffdem.surface.Patches`) added to every step from
    an empty start over the averaging ``window`` (lo, hi) s (one Run, before a batch is made
    of it)."""
    return replace(run, spec=replace(run.spec, tally=tally),
                   tally=tally.init(run.state.position.shape[0], window,
                                    run.state.position.dtype))


def with_dt(run: Run, dt: float) -> Run:
    """``run`` continued at time step ``dt`` (s): its Spec's model at ``dt``, and the stored
    (half-step) velocities and spins moved to what the new step needs: the velocity at the
    positions' instant is v + a dt_old / 2 (the last step's accelerations), and the next
    symplectic-Euler step of ``dt`` starts from that minus a dt / 2, so the restart is second
    order as the scheme is. The springs and the lists are unchanged. A state without stored
    accelerations keeps its velocities. Works on a vmapped batch alike."""
    s = run.state
    old = run.spec.model.dt
    if s.acceleration is not None:
        shift = 0.5 * (old - dt)
        s = replace(s, velocity=s.velocity + shift * s.acceleration,
                    spin=s.spin + shift * s.angular_acceleration)
    return replace(run, state=s, spec=replace(run.spec, model=replace(run.spec.model, dt=dt)))


def parked(run: Run, params: Params, gone, batched: bool = False) -> Run:
    """``run`` with the spheres ``gone`` ((N,) bool, (B, N) for a batch) taken out of it
    where they are: out of every list (the layout's ``live``, and the lists rebuilt at once),
    at rest and no longer moved (:func:`diffdem.integrate.step` holds rows that are not live).
    What the driver does with spheres a scene says have left it (thrown out of the bowl)."""
    gone = jnp.asarray(gone, bool)
    live = ~gone if run.layout.live is None else run.layout.live & ~gone
    s = run.state
    still = live[..., None]
    s = replace(s, velocity=jnp.where(still, s.velocity, 0.0),
                spin=jnp.where(still, s.spin, 0.0),
                acceleration=(None if s.acceleration is None
                              else jnp.where(still, s.acceleration, 0.0)),
                angular_acceleration=(None if s.angular_acceleration is None
                                      else jnp.where(still, s.angular_acceleration, 0.0)))
    run = replace(run, state=s, layout=replace(run.layout, live=live))
    return _rebuilt(run, params, run.spec.lists, batched)


def _map(fun, batched: bool):
    return jax.vmap(fun) if batched else fun


def _resized(run: Run, seen: nb.Neighbors, lists: nb.NeighborSpec, batched: bool) -> Run:
    """``run``'s lists and springs re-padded to the larger ``lists``, keeping the counters the
    overflowed attempt ``seen`` (so a further growth starts from them)."""

    def one(state, nbrs, seen):
        nbrs = replace(nbrs, max_occupancy=seen.max_occupancy, max_pairs=seen.max_pairs,
                       max_facets=seen.max_facets, max_contacts=seen.max_contacts)
        nbrs, state = nb.resize(lists, nbrs, state)
        return state, nbrs

    state, nbrs = _map(one, batched)(run.state, run.nbrs, seen)
    return replace(run, state=state, nbrs=nbrs, spec=replace(run.spec, lists=lists))


def _rebuild_states(state, nbrs, params, live, lists: nb.NeighborSpec, batched: bool):
    def one(state, nbrs, p, ok):
        nbrs, state = nb.rebuild_into(lists, nbrs, state, p, ok)
        return state, nbrs

    if live is None:
        return _map(lambda s, n, p: one(s, n, p, None), batched)(state, nbrs, params)
    return _map(one, batched)(state, nbrs, params, live)


#: one compiled program (op by op, carrying the springs over took a bowl 25 s)
_rebuild_jit = compilation.jit(_rebuild_states, static_argnames=("lists", "batched"))


def _rebuilt(run: Run, params: Params, lists: nb.NeighborSpec, batched: bool) -> Run:
    """Fresh lists sized ``lists`` at ``run``'s positions, springs carried over."""
    state, nbrs = _rebuild_jit(run.state, run.nbrs, params, run.layout.live, lists=lists,
                               batched=batched)
    return replace(run, state=state, nbrs=nbrs, spec=replace(run.spec, lists=lists))


def refit(run: Run, params: Params, factor: float = 1.15, batched: bool = False) -> Run:
    """``run`` with its lists cut to ``factor`` times the largest counts they held since their
    counters were last set (:func:`simulate` sets them to what the lists hold after every
    chunk, so: the counts of the last chunk), where that is smaller (never larger). Every
    padding slot of a list costs a step as much as a pair does (the force law runs on all of
    them), and lists grown while a bed settled keep the room of :func:`advance`'s
    ``grow_factor``: on the dragged bowl, pair capacity 1.5x the pairs held ran 1.37x slower
    than 1.05x. The cut drops padding only (host side, nothing compiled): every listed pair,
    wall entry and spring stays, and the trajectory with it."""
    lists = nb.shrink(run.spec.lists, nb.worst(run.nbrs), factor)
    nbrs, state = nb.cut(lists, run.nbrs, run.state)
    nbrs = nb.census(lists, nbrs, state.position, params.radius)  # counted afresh from here
    return replace(run, state=state, nbrs=nbrs, spec=replace(run.spec, lists=lists))


#: ``simulate(refit_at="auto")`` cuts the lists (:func:`refit`) after a chunk only where the
#: work the cut saves over the steps still to run (its share of a step's slots,
#: :func:`step_slots`, times the particle-steps left) comes to at least this many
#: particle-steps: two compilations of the step, which a cut costs once (~9 s on a CPU core
#: for the paper's bowl, whose step ran 3.6e6 particle-steps/s there)
AUTO_REFIT_WORTH = 6e7
#: ... where the most the lists held over that chunk (listed and touching pairs) exceeds the
#: most they held over the chunk before by less than this share: a bed still compacting
#: would outgrow lists cut to its present counts, each overflow a redone chunk and a
#: compilation. (Two maxima over a chunk each: the most over a chunk of counts that come and
#: go, as a stirred bed's do, lies above the count at any one moment.)
AUTO_REFIT_STILL = 0.02
#: ... and where the cut drops at least this share of the step's slots
AUTO_REFIT_GAIN = 0.1


def step_slots(lists: nb.NeighborSpec, n: int) -> int:
    """What a step's work grows with, counted in slots: one per sphere, per listed pair (its
    distance), per slot of the contact law, per wall entry (an unlisted wall: every
    sphere). The measure :data:`AUTO_REFIT_GAIN` and :data:`AUTO_REFIT_WORTH` weigh a cut by,
    each slot counted alike (on the resting stack of benchmarks/results/auto_refit_cpu.md, a
    cut of a fifth of these slots ran the steps 1.22x faster)."""
    walls = sum(c if c else n for c in lists.facet_capacity)
    return n + lists.pair_capacity + nb.contact_slots(lists) + walls


def _auto_refit_due(run: Run, before: nb.Neighbors, factor: float, steps_left: int) -> bool:
    """Whether :func:`simulate`'s automatic refit cuts ``run``'s lists now, after a chunk
    whose counters hold the most the lists held over it: ``before`` holds the most over the
    chunk before, ``steps_left`` the particle-steps still to run (every member of a batch)."""
    counts = nb.worst(run.nbrs)
    start = nb.worst(before)
    growth = max(int(counts.max_pairs) / max(int(start.max_pairs), 1),
                 int(counts.max_contacts) / max(int(start.max_contacts), 1)) - 1.0
    n = run.state.position.shape[-2]
    now = step_slots(run.spec.lists, n)
    gain = 1.0 - step_slots(nb.shrink(run.spec.lists, counts, factor), n) / now
    return (growth < AUTO_REFIT_STILL and gain >= AUTO_REFIT_GAIN
            and gain * steps_left >= AUTO_REFIT_WORTH)


def advance(run: Run, params: Params, n_records: int, record_every: int = 1, *,
            batched: bool = False, particles: bool = True, grow_factor: float = GROW_FACTOR,
            max_redo: int = 8, max_pair_capacity: int | None = None,
            compacting: bool = False, length: int | None = None, devices=None,
            observe=None) -> tuple[Run, Recorded, int]:
    """The rollout on the host, trusted: jitted (with ``batched``, vmapped over the leading axis
    of ``run`` and ``params``), and while the lists of any member overflowed, redone from
    ``run`` with capacities grown to ``grow_factor`` times the largest counts any member saw (at
    most ``max_redo`` times, then SimulationError; more than ``max_pair_capacity`` pairs:
    InputError). Start lists that themselves overflowed are rebuilt first. ``compacting``: see
    :func:`diffdem.neighbors.grow`. ``length``: the records of the compiled program, of which
    the first ``n_records`` are run (:func:`rollout`'s ``active``; by default ``n_records``):
    chunks of different lengths then share one program. ``devices`` (two or more, one Run):
    the pair list split over them (:func:`rollout_split`); the Run comes back with a copy on
    each. ``observe``: see :func:`rollout` (not with ``devices``). Returns the Run after the
    steps (its
    spec grown if needed), the records (device arrays) and the number of redos."""
    length = n_records if length is None else max(length, n_records)
    redone = 0
    if overflowed(run):  # the start lists are themselves incomplete: rebuild them
        lists = nb.grow(run.spec.lists, nb.worst(run.nbrs), grow_factor, max_pair_capacity)
        run = _rebuilt(run, params, lists, batched)
        redone += 1
    rollout_jit = _rollout_batched if batched else _rollout
    active = jnp.int32(n_records)
    devices = None if devices is None or len(devices) < 2 else tuple(devices)
    if devices is not None:
        if batched:
            raise ValueError("a batch runs on one device per member (diffdem.sweep), not split")
        if observe is not None:
            raise ValueError("observables are recorded on one device (not with devices=)")
        rollout_jit = functools.partial(_rollout_split_jit, devices=devices)
        params, active = replicated((params, active), devices)
    axis = 1 if batched else 0

    def go(run):
        if devices is not None:
            run = replicated(split_ready(run, len(devices)), devices)
        extra = {} if observe is None else {"observe": observe}
        out, rec = rollout_jit(run, params, length, record_every, False, particles,
                               active=active, **extra)
        if length > n_records:
            rec = jax.tree_util.tree_map(
                lambda a: jax.lax.slice_in_dim(a, 0, n_records, axis=axis), rec)
        return out, rec

    out, rec = go(run)
    enlarged = 0
    while overflowed(out):
        if enlarged == max_redo:
            raise SimulationError(f"neighbour lists still overflow after {max_redo} "
                                  "enlargements")
        lists = nb.grow(run.spec.lists, nb.worst(out.nbrs), grow_factor, max_pair_capacity,
                        compacting)
        run = _resized(run, out.nbrs, lists, batched)
        redone += 1
        enlarged += 1
        out, rec = go(run)
    return out, rec, redone


@jax.jit
def _wall_depths(walls, wall_pairs, position, radius, t):
    """Per wall, the overlap / radius of each sphere it sees (its listed entries, padding -1),
    in one compiled program (evaluated op by op, the walls' geometry took seconds to set up)."""
    out = []
    for wall, pairs in zip(walls, wall_pairs, strict=True):
        if pairs is None:
            out.append(wall.contact(position, radius, t).delta / radius)
        else:
            p, tri = pairs
            delta = wall.contact_listed(position[p], radius[p], tri, t).delta
            out.append(jnp.where(tri >= 0, delta, -1.0) / radius[p])
    return out


def check_initial(run: Run, params: Params, tolerance: float = OVERLAP_TOLERANCE):
    """Raise InputError (one line) for non-finite positions/velocities or initial overlaps
    (sphere-sphere or sphere-wall) deeper than ``tolerance`` times the smaller radius."""
    state, nbrs = run.state, run.nbrs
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
    depths = _wall_depths(tuple(params.walls), tuple(nbrs.wall_pairs), state.position,
                          params.radius, state.time)
    for w, wall in enumerate(params.walls):
        depth = np.asarray(depths[w])
        who = np.arange(len(r)) if nbrs.wall_pairs[w] is None else np.asarray(nbrs.wall_pairs[w][0])
        if depth.size and np.max(depth) > tolerance:
            k = int(np.argmax(depth))
            raise InputError(f"particle {who[k]} overlaps wall {w} ({type(wall).__name__}) by "
                             f"{depth[k]:.3g} of its radius at the start (tolerance "
                             f"{tolerance:g})")


def setup(position, params: Params, particle_material, wall_material, model: Model,
          velocity=None, spin=None, skin: float | None = None, capacity_factor: float = 1.5,
          domain=None, overlap_tolerance: float = OVERLAP_TOLERANCE,
          list_walls: bool = True, time: float = 0.0, settling: bool = False) -> Run:
    """The host sizing pass: allocate the lists (every capacity fixed in the Run's spec), build
    the initial state and check it (InputError on bad input). ``list_walls``, ``settling``:
    see :func:`diffdem.neighbors.allocate`; ``time``: the time of the start state (moving walls
    stand where they are then)."""
    x = np.asarray(position, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"positions must be an (N, 3) array, got shape {x.shape}")
    if len(params.walls) != len(np.atleast_1d(wall_material)) and len(params.walls):
        raise InputError(f"{len(params.walls)} walls but {len(wall_material)} wall materials")
    lists, nbrs = nb.allocate(x, params.radius, params.walls, time, skin, capacity_factor,
                              domain, list_walls, settling)
    state = initial_state(x, velocity, spin, n_pairs=lists.pair_capacity,
                          n_walls=len(params.walls))
    state = replace(state, time=jnp.asarray(float(time), dtype=state.time.dtype))
    state = nb.empty_history(lists, state)
    layout = make_layout(particle_material, wall_material, pairs=(np.zeros(0, np.int32),) * 2)
    run = Run(state, nbrs, layout, Spec(model, lists))
    check_initial(run, params, overlap_tolerance)
    return run


class Progress(NamedTuple):
    """What :func:`simulate` reports after each chunk."""

    chunk: int
    steps_done: int
    steps_total: int
    sim_time: float
    wall_seconds: float
    redone: int
    rebuilds: int


def simulate(run: Run, params: Params, n_records: int, record_every: int = 1,
             chunk_records: int | None = None, progress=None, on_chunk=None,
             grow_factor: float = GROW_FACTOR, max_redo: int = 8,
             max_pair_capacity: int | None = None, particles: bool = True,
             batched: bool = False, refit_at="auto", refit_factor: float = 1.15,
             settling: int = 0, devices=None, observe=None) -> tuple[Run, Recorded]:
    """Run ``n_records * record_every`` steps in chunks of ``chunk_records`` records, each an
    :func:`advance` (overflow: grown and redone, see there).

    After each chunk ``progress(Progress)`` and ``on_chunk(run, records)`` (the Run after the
    chunk, e.g. to save: ``simulate`` on it continues the run; the chunk's records as NumPy)
    are called if given. Returns the Run at the end (its spec grown if a list outgrew it) and
    all records as NumPy arrays (with ``batched``, the batch axis first). ``refit_at``: a
    number of records, or several: after the first chunk that reaches each, the lists are
    :func:`refit` (e.g. at the end of a settling phase, whose growth left them padded, and once
    a stirred bed has fewer touching pairs than it had at rest), before ``on_chunk`` sees the
    run; from then on an overflow grows them by ``refit_factor``, not ``grow_factor`` (on the
    bowl, one overflow in the drag had put back the room of the settling). ``"auto"`` (the
    default): after any chunk but the first, the last and those of ``settling``, where the
    counts held still over the chunk and the cut saves more than it costs
    (:data:`AUTO_REFIT_WORTH`; a short run is never cut); the rule reads counts and
    capacities only, so a run cuts at the same chunks every time. ``None``: never. A cut
    drops padding only: the trajectory is the one the uncut lists give. ``settling``: the
    first this many records are a packing settling under gravity, whose lists are grown as
    ``compacting`` (:func:`diffdem.neighbors.grow`). After every chunk the lists' counters are
    set to what they hold (:func:`diffdem.neighbors.census`), so that they then count the
    most of the next chunk; every chunk, the last and shorter one too, runs one compiled
    program (:func:`advance`'s ``length``). ``devices``: one run with its pair list split
    over them (:func:`advance`). ``observe``: recorded at every record (:func:`rollout`).
    """
    chunk_records = n_records if chunk_records is None else max(1, min(chunk_records, n_records))
    auto = isinstance(refit_at, str)
    if auto and refit_at != "auto":
        raise ValueError(f"refit_at must be records, 'auto' or None, got {refit_at!r}")
    refits = () if refit_at is None or auto else tuple(np.atleast_1d(refit_at).tolist())
    members = int(np.prod(run.state.position.shape[:-1]))  # spheres, of every member
    # what the loop carries besides the Run: the factor an overflow grows the lists by, and
    # the lists' counters after the chunk before (the most they held over it)
    policy = {"grow": grow_factor, "before": None}

    def chunk(run, done, m):
        run, rec, r = advance(run, params, m, record_every, batched=batched,
                              particles=particles, grow_factor=policy["grow"],
                              max_redo=max_redo, max_pair_capacity=max_pair_capacity,
                              compacting=done < settling, length=chunk_records,
                              devices=devices, observe=observe)
        seen = run.nbrs
        left = n_records - done - m
        if any(done < at <= done + m for at in refits) or (
                auto and left > 0 and done + m > settling and policy["before"] is not None
                and _auto_refit_due(run, policy["before"], refit_factor,
                                    members * left * record_every)):
            run = refit(run, params, refit_factor, batched)
            policy["grow"] = refit_factor  # an overflow after it grows by as little
        else:  # the counters start afresh: a refit sizes the lists by the last chunk's counts
            run = replace(run, nbrs=nb.census(run.spec.lists, run.nbrs, run.state.position,
                                              params.radius))
        policy["before"] = seen
        return run, rec, r, (float(np.max(run.state.time)), int(np.max(run.nbrs.builds)))

    return chunked(run, n_records, record_every, chunk_records, chunk, progress=progress,
                   on_chunk=on_chunk, axis=1 if batched else 0)


def chunked(carry, n_records: int, record_every: int, chunk_records: int, chunk, *,
            progress=None, on_chunk=None, axis: int = 0):
    """The one chunk loop of every way a run is driven (:func:`simulate` on one device or a
    batch; :func:`diffdem.domains.simulate` over slabs): ``chunk(carry, done, m) -> (carry,
    records, redos, (simulated time, list builds))`` runs the ``m`` records after the
    ``done`` before; after each, ``progress(Progress)`` and ``on_chunk(carry, records)``
    (NumPy records), which may return the carry to go on from (None: unchanged). Returns the
    carry at the end and every record, joined along ``axis``."""
    out, done, t0, redone, k = [], 0, _time.perf_counter(), 0, 0
    while done < n_records:
        m = min(chunk_records, n_records - done)
        carry, rec, r, (sim_time, builds) = chunk(carry, done, m)
        rec = jax.tree_util.tree_map(np.asarray, rec)
        out.append(rec)
        redone += r
        done += m
        k += 1
        if progress is not None:
            progress(Progress(k, done * record_every, n_records * record_every, sim_time,
                              _time.perf_counter() - t0, redone, builds))
        if on_chunk is not None:  # it may hand back the carry changed (spheres taken out)
            changed = on_chunk(carry, rec)
            carry = carry if changed is None else changed
    return carry, concatenated(out, axis)
