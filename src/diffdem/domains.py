"""One run's particles partitioned by space over devices: slabs, halos, one exchange per step.

The spheres are sorted along one axis and cut into as many slabs of equal count as there are
devices. Each device holds its slab's spheres (its own rows) and copies of its neighbours'
spheres nearest to it (halo rows): its local rows are ``[left halo | own | right halo]``, the
halos ``H`` rows each, so that every device has the same shapes. It runs the engine's own step
(:func:`diffdem.engine.step`: its lists rebuilt inside the scan when its rows have moved, the
contact law, the walls, the integration) on its local rows, then (:func:`_exchange`) receives
its halos' new positions, velocities, spins and accelerations from their owners (two
``ppermute``), resets its padding rows, and sums the walls' forces and torques over the
devices (one ``psum``; a halo row's wall contacts count on its owner only,
``Layout.wall_weight``). A pair across a cut is computed by both devices, each keeping its own
end's force; its tangential spring is kept on both and updated from the same numbers, so the
two copies stay equal. Memory per device is O(N/d + halo), and nothing is gathered per step.

Ownership is fixed within a chunk; :func:`simulate` re-cuts the slabs on the host after every
chunk (the springs carried over by the spheres' global ids). Each step checks, from every
device's extent along the axis (one ``all_gather`` of four numbers), that no sphere outside a
device's rows can touch one of its own: a chunk in which one could is redone with a wider halo
(and a chunk whose lists overflowed with larger lists), so a contact is never missed silently.
The trajectory is one device's to rounding: the forces are summed in another order.

On a CPU the devices are host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
before JAX starts). Scope: one run (not a vmapped batch). :func:`rollout` of a cut run is
pure and differentiates in forward and reverse mode (tests/test_domains.py compares both
with one device's).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from diffdem import compilation, engine
from diffdem import neighbors as nb
from diffdem.errors import InputError, SimulationError
from diffdem.integrate import Params, State

#: the shard_map axis of the slabs
AXIS = "space"
#: the halo's reach beyond the contact reach, in largest radii, before a redo widens it
MARGIN = 2.0
#: a halo or list too small for a new cut is enlarged by this factor (fewer recompilations)
GROW = 1.25
#: a first cut's lists hold this many times the entries of its slabs (see engine.refit)
REFIT = 1.15


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Tables:
    """One device's bookkeeping of its rows (traced; stacked over devices)."""

    send_left: jnp.ndarray  # (H,) own rows that are the left neighbour's right halo, in order
    send_right: jnp.ndarray  # (H,) own rows that are the right neighbour's left halo
    live: jnp.ndarray  # (L,) bool: the row holds a sphere (own or halo), not padding
    own: jnp.ndarray  # (L,) bool: an own sphere
    sent_left: jnp.ndarray  # (L,) bool: an own sphere in send_left
    sent_right: jnp.ndarray  # (L,) bool
    parked: jnp.ndarray  # (L, 15) what a padding row is reset to after every step


class Whole(NamedTuple):
    """A run's state gathered on the host (NumPy), rows in the particles' own order: what a
    cut is made from and what :func:`simulate` returns. Springs are keyed by the spheres'
    ids: pair (a, b), a < b, its spring the force on a; a listed wall's (sphere, triangle)."""

    time: float
    step: int
    rows: np.ndarray  # (N, 15) position, velocity, spin, acceleration, angular acceleration
    pairs: tuple  # (a (K,), b (K,), spring (K, 3))
    wall_spring: tuple  # per wall: None or (N, 3)
    listed: tuple  # per wall: None or (sphere (F,), triangle (F,), spring (F, 3))

    @property
    def position(self):
        return self.rows[:, :3]

    @property
    def velocity(self):
        return self.rows[:, 3:6]

    @property
    def spin(self):
        return self.rows[:, 6:9]


@dataclass
class Domains:
    """A run cut into slabs (host): the stacked local Runs and Params on the devices, their
    tables, the global id of every local row (-1: padding) and how the cut was made."""

    run: engine.Run
    params: Params
    tables: Tables
    gid: np.ndarray  # (D, L)
    devices: tuple
    axis: int
    margin: float  # the halo's reach beyond the contact reach, m
    halo: int  # H


def _rows_of(state: State):
    return jnp.concatenate([state.position, state.velocity, state.spin, state.acceleration,
                            state.angular_acceleration], -1)


def whole_of(run: engine.Run) -> Whole:
    """The host record of a one-device Run (from :func:`diffdem.engine.setup`)."""
    s, n = run.state, run.nbrs
    rows = np.asarray(_rows_of(s), dtype=float)
    i, j = np.asarray(n.pair_i), np.asarray(n.pair_j)
    ok = i != j
    pairs = _canonical(i[ok], j[ok], np.asarray(s.pair_spring)[ok])
    listed = []
    for w, hist in zip(n.wall_pairs, s.listed_spring or (None,) * len(n.wall_pairs),
                       strict=True):
        if w is None:
            listed.append(None)
            continue
        p, tri, hist = np.asarray(w[0]), np.asarray(w[1]), np.asarray(hist)
        keep = (tri >= 0) & np.any(hist != 0.0, axis=-1)  # the entries holding a spring
        listed.append((p[keep], tri[keep], hist[keep]))
    walls = tuple(None if w is None else np.asarray(w) for w in
                  (s.wall_spring or (None,) * len(n.wall_pairs)))
    return Whole(float(s.time), int(s.step), rows, pairs, walls, tuple(listed))


def _key(a, b):
    """One int64 per (sphere, sphere) or (sphere, triangle) pair, ordered as the pairs are."""
    return np.asarray(a).astype(np.int64) * (1 << 32) + b


def _canonical(a, b, spring):
    """Pairs keyed (lo, hi) with the spring on lo, duplicates dropped, zero springs dropped."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    sp = np.where((a <= b)[:, None], spring, -spring)
    keep = np.any(sp != 0.0, axis=1)
    lo, hi, sp = lo[keep], hi[keep], sp[keep]
    key = _key(lo, hi)
    _, first = np.unique(key, return_index=True)
    return lo[first], hi[first], sp[first]


def _lookup(keys, values, want):
    """``values`` at ``want`` of sorted unique ``keys`` (zero where absent)."""
    out = np.zeros((len(want),) + values.shape[1:], values.dtype)
    if len(keys) == 0 or len(want) == 0:
        return out
    k = np.clip(np.searchsorted(keys, want), 0, len(keys) - 1)
    hit = keys[k] == want
    out[hit] = values[k[hit]]
    return out


def _cut(whole: Whole, axis: int, d: int, reach: float, halo: int):
    """Slabs of equal count along ``axis``: per device its own spheres (global ids, sorted),
    and the halo size that holds every sphere within ``reach`` of a neighbour's slab (at least
    ``halo``, grown by GROW when it must grow)."""
    x = whole.position[:, axis]
    order = np.argsort(x, kind="stable")
    n = len(order)
    m = -(-n // d)
    blocks = [order[k * m:(k + 1) * m] for k in range(d)]
    if any(len(b) == 0 for b in blocks):
        raise InputError(f"{n} particles cannot be cut into {d} slabs of {m}: use fewer devices")
    need = 0
    for k in range(d - 1):
        left, right = x[blocks[k]], x[blocks[k + 1]]
        tail = int(np.sum(left > right.min() - reach))
        head = int(np.sum(right < left.max() + reach))
        if tail >= len(left) or head >= len(right):
            raise InputError(f"slab {k} or {k + 1} of {d} along axis {axis} is thinner than the "
                             f"contact reach ({reach:g} m): use fewer devices")
        need = max(need, tail, head)
    if need > halo:
        halo = int(math.ceil(need * GROW))
    return blocks, m, halo


def _local(whole: Whole, blocks, m: int, h: int, radius, material):
    """Per device: the global id of each local row, its tables, its rows' start values."""
    d = len(blocks)
    size = m + 2 * h
    gid = np.full((d, size), -1, np.int64)
    send_left = np.full((d, h), h, np.int32)
    send_right = np.full((d, h), h, np.int32)
    own = np.zeros((d, size), bool)
    sent_left, sent_right = np.zeros((d, size), bool), np.zeros((d, size), bool)
    for k, b in enumerate(blocks):
        gid[k, h:h + len(b)] = b
        own[k, h:h + len(b)] = True
        if k > 0:  # the left neighbour's last h spheres, in order, ending at row h
            tail = blocks[k - 1][-h:]
            gid[k, h - len(tail):h] = tail
        if k < d - 1:
            head = blocks[k + 1][:h]
            gid[k, h + m:h + m + len(head)] = head
        t = min(h, len(b))
        if k < d - 1:  # my last t rows go to the right neighbour's rows h - t .. h
            send_right[k, h - t:] = np.arange(h + len(b) - t, h + len(b))
            sent_right[k, h + len(b) - t:h + len(b)] = True
        if k > 0:
            send_left[k, :t] = np.arange(h, h + t)
            sent_left[k, h:h + t] = True
    live = gid >= 0
    first = np.array([b[0] for b in blocks])
    src = np.where(live, gid, first[:, None])
    rows = whole.rows[src]
    parked = np.zeros_like(rows)
    parked[..., :3] = whole.position[first][:, None, :]
    rows = np.where(live[..., None], rows, parked)
    tables = Tables(jnp.asarray(send_left), jnp.asarray(send_right), jnp.asarray(live),
                    jnp.asarray(own), jnp.asarray(sent_left), jnp.asarray(sent_right),
                    jnp.asarray(parked))
    return gid, src, rows, tables, np.asarray(radius)[src], np.asarray(material)[src]


def _build_members(lists, devices, x, radius, live, walls, t):
    """Each device's lists, built on it (a shard_map, one slab per device). As one vmapped
    program on the default device the slabs' builds ran one after the other; on this 2-core
    machine two slabs' builds here, or left to XLA's partitioner, took 1.7x one alone."""
    spec = PartitionSpec(AXIS)

    def one(x, r, ok, walls, t):
        built = nb.build(lists, x[0], r[0], walls, t, ok[0])
        return jax.tree_util.tree_map(lambda v: v[None], built)

    return jax.shard_map(one, mesh=Mesh(np.array(devices), (AXIS,)),
                         in_specs=(spec, spec, spec, PartitionSpec(), PartitionSpec()),
                         out_specs=spec)(x, radius, live, walls, t)


_build_jit = compilation.jit(_build_members, static_argnums=(0, 1))


def _scaled(lists: nb.NeighborSpec, fraction: float) -> nb.NeighborSpec:
    """A one-device run's capacities scaled to a slab's share of its spheres."""

    def part(c):
        return 0 if c == 0 else max(16, int(math.ceil(c * fraction)))

    return nb._worth(replace(lists, pair_capacity=part(lists.pair_capacity),
                             facet_capacity=tuple(part(c) for c in lists.facet_capacity),
                             contact_capacity=part(lists.contact_capacity)))


def split(whole: Whole, base: engine.Run, params: Params, devices, axis: int | None = None,
          margin: float | None = None, halo: int = 0, lists: nb.NeighborSpec | None = None
          ) -> Domains:
    """``whole`` cut into ``len(devices)`` slabs along ``axis`` (None: the packing's longest
    extent), each with halos reaching ``margin`` (m; None: MARGIN largest radii) beyond the
    contact reach (two largest radii and the skin), at least ``halo`` rows; the lists sized
    ``lists`` (None: ``base``'s scaled to a slab) and grown until they hold the new cut.
    ``base``: the one-device Run the run was set up as (its spec, model and materials)."""
    devices = tuple(devices)
    d = len(devices)
    if d < 2:
        raise InputError("a run partitioned by space needs two or more devices")
    x = whole.position
    if axis is None:
        axis = int(np.argmax(np.ptp(x, axis=0)))
    radius = np.asarray(params.radius)
    rmax = float(radius.max())
    margin = MARGIN * rmax if margin is None else float(margin)
    if not margin >= 0.0:
        raise InputError(f"the halo margin must be a length of at least 0 m, got {margin:g}")
    base_lists = base.spec.lists
    reach = 2 * rmax + base_lists.skin + margin
    blocks, m, h = _cut(whole, axis, d, reach, halo)
    gid, src, rows, tables, r_local, mat_local = _local(
        whole, blocks, m, h, radius, np.asarray(base.layout.particle_material))
    size = m + 2 * h
    first = lists is None
    if first:
        lists = _scaled(base_lists, min(1.0, 1.3 * size / len(x)))
    live = np.asarray(tables.live)
    walls = tuple(params.walls)
    where = NamedSharding(Mesh(np.array(devices), (AXIS,)), PartitionSpec(AXIS))
    # each device builds its slab's lists (no communication)
    built = [jax.device_put(a, where) for a in (rows[..., :3], r_local, live)]
    while True:
        nbrs = _build_jit(lists, devices, *built, walls, jnp.asarray(whole.time))
        if not nb.did_overflow(nbrs):
            break
        lists = nb.grow(lists, nb.worst(nbrs), GROW)
    state = _local_state(whole, gid, src, rows, nbrs, lists, d)
    if first:  # a first cut's lists sized to what its slabs hold (padding slots cost steps)
        lists = nb.shrink(lists, nb.worst(nbrs), REFIT)
        nbrs, state = nb.cut(lists, nbrs, state)
    layout = engine.broadcast(base.layout, d)
    layout = replace(layout, particle_material=jnp.asarray(mat_local, jnp.int32),
                     live=jnp.asarray(live), wall_weight=jnp.asarray(tables.own, float))
    run = engine.Run(state, replace(nbrs, builds=jnp.zeros(d, jnp.int32)), layout,
                     replace(base.spec, lists=lists))
    local_params = replace(engine.broadcast(params, d), radius=jnp.asarray(r_local))
    run, local_params, tables = jax.tree_util.tree_map(
        lambda a: jax.device_put(a, where), (run, local_params, tables))
    return Domains(run, local_params, tables, gid, devices, axis, margin, h)


def _local_state(whole: Whole, gid, src, rows, nbrs, lists, d) -> State:
    """The devices' stacked states: rows, and every spring looked up by the spheres' ids."""
    pi, pj = np.asarray(nbrs.pair_i), np.asarray(nbrs.pair_j)
    a, b, sp = whole.pairs
    keys = _key(a, b)
    pair_spring = np.zeros(pi.shape + (3,))
    for k in range(d):
        gi, gj = src[k][pi[k]], src[k][pj[k]]
        lo, hi = np.minimum(gi, gj), np.maximum(gi, gj)
        got = _lookup(keys, sp, _key(lo, hi))
        got = np.where((gi <= gj)[:, None], got, -got)
        pair_spring[k] = np.where((pi[k] != pj[k])[:, None], got, 0.0)
    wall_spring, listed = [], []
    for w, cap in enumerate(lists.facet_capacity):
        if cap == 0:
            full = whole.wall_spring[w]
            wall_spring.append(jnp.asarray(np.where((gid >= 0)[..., None], full[src], 0.0)))
            listed.append(None)
            continue
        wall_spring.append(None)
        p, tri = np.asarray(nbrs.wall_pairs[w][0]), np.asarray(nbrs.wall_pairs[w][1])
        hist = np.zeros(p.shape + (3,))
        if whole.listed[w] is not None:
            gp, gt, gs = whole.listed[w]
            keys_w = _key(gp, gt)
            order = np.argsort(keys_w)
            keys_w = keys_w[order]
            for k in range(d):
                want = _key(src[k][p[k]], np.maximum(tri[k], 0))
                got = _lookup(keys_w, gs[order], want)
                hist[k] = np.where(((tri[k] >= 0) & (gid[k][p[k]] >= 0))[:, None], got, 0.0)
        listed.append(jnp.asarray(hist))
    return State(time=jnp.full(d, whole.time), position=jnp.asarray(rows[..., 0:3]),
                 velocity=jnp.asarray(rows[..., 3:6]), spin=jnp.asarray(rows[..., 6:9]),
                 pair_spring=jnp.asarray(pair_spring), wall_spring=tuple(wall_spring),
                 step=jnp.full(d, whole.step, dtype=int), listed_spring=tuple(listed),
                 acceleration=jnp.asarray(rows[..., 9:12]),
                 angular_acceleration=jnp.asarray(rows[..., 12:15]))


def gather(dom: Domains) -> Whole:
    """The host record of the run the devices hold (own rows; springs by the spheres' ids)."""
    run = jax.tree_util.tree_map(np.asarray, dom.run)
    s, n, gid = run.state, run.nbrs, dom.gid
    own = np.asarray(dom.tables.own)
    count = int(own.sum())
    rows = np.zeros((count, 15))
    allrows = np.asarray(_rows_of(s))
    rows[gid[own]] = allrows[own]
    a, b, sp = [], [], []
    for k in range(len(dom.devices)):
        i, j = n.pair_i[k], n.pair_j[k]
        ok = (i != j) & (own[k][i] | own[k][j])
        a.append(gid[k][i[ok]])
        b.append(gid[k][j[ok]])
        sp.append(s.pair_spring[k][ok])
    pairs = _canonical(np.concatenate(a), np.concatenate(b), np.concatenate(sp))
    walls, listed = [], []
    for w, hist in enumerate(s.wall_spring):
        if hist is None:
            walls.append(None)
            p, tri = n.wall_pairs[w]
            gp, gt, gs = [], [], []
            for k in range(len(dom.devices)):
                ok = (tri[k] >= 0) & own[k][p[k]] & np.any(s.listed_spring[w][k] != 0, -1)
                gp.append(gid[k][p[k][ok]])
                gt.append(tri[k][ok])
                gs.append(s.listed_spring[w][k][ok])
            listed.append((np.concatenate(gp), np.concatenate(gt), np.concatenate(gs)))
        else:
            full = np.zeros((count, 3))
            full[gid[own]] = hist[own]
            walls.append(full)
            listed.append(None)
    return Whole(float(s.time[0]), int(s.step[0]), rows, pairs, tuple(walls), tuple(listed))


def _exchange(d: int, axis: int, t: Tables, rmax, run: engine.Run, f):
    """After a device's step: its halo rows from their owners, its padding rows reset, the
    check that no sphere beyond its rows can reach its own (else the sticky overflow flag),
    the walls' forces summed over the devices. Only the rows that can change are written (the
    left halo; the own block's last ``d - 1`` rows, where a short slab's padding is, and the
    right halo), in place: a whole-array pass per field cost a 1e5-sphere column's step more
    than its contacts."""
    s = run.state
    h, size = t.send_left.shape[0], s.position.shape[0]
    tail = size - h - (d - 1)  # from here on a row may be padding or a halo
    fields = (s.position, s.velocity, s.spin, s.acceleration, s.angular_acceleration)

    def rows(index):
        return jnp.concatenate([a[index] for a in fields], 1)

    from_left = jax.lax.ppermute(rows(t.send_right), AXIS, [(k, k + 1) for k in range(d - 1)])
    from_right = jax.lax.ppermute(rows(t.send_left), AXIS, [(k + 1, k) for k in range(d - 1)])
    head = jnp.where(t.live[:h, None], from_left, t.parked[:h])
    back = jnp.concatenate([jnp.concatenate([a[tail:size - h] for a in fields], 1), from_right])
    back = jnp.where(t.live[tail:, None], back, t.parked[tail:])
    new = [a.at[:h].set(head[:, 3 * k:3 * k + 3]).at[tail:].set(back[:, 3 * k:3 * k + 3])
           for k, a in enumerate(fields)]

    def unpark(w):  # padding rows hold no wall spring
        return w.at[:h].set(jnp.where(t.live[:h, None], w[:h], 0.0)).at[tail:].set(
            jnp.where(t.live[tail:, None], w[tail:], 0.0))

    state = replace(s, position=new[0], velocity=new[1], spin=new[2], acceleration=new[3],
                    angular_acceleration=new[4],
                    wall_spring=tuple(None if w is None else unpark(w) for w in s.wall_spring))
    # every device's extent along the axis: its own spheres, and those it does not send
    x = jax.lax.stop_gradient(new[0][h:size - h, axis])
    own, sl, sr = (m[h:size - h] for m in (t.own, t.sent_left, t.sent_right))
    inf = jnp.asarray(jnp.inf, x.dtype)
    ext = jnp.stack([jnp.min(jnp.where(own, x, inf)), jnp.max(jnp.where(own, x, -inf)),
                     jnp.min(jnp.where(own & ~sl, x, inf)),
                     jnp.max(jnp.where(own & ~sr, x, -inf))])
    lo, hi, inner_lo, inner_hi = jax.lax.all_gather(ext, AXIS).T  # (d,) each
    # beyond device k on the right: the right neighbour's unsent spheres, and every slab after
    after = jnp.concatenate([jax.lax.cummin(lo[::-1])[::-1][2:], jnp.full(2, inf)])
    right = jnp.minimum(jnp.concatenate([inner_lo[1:], inf[None]]), after)
    before = jnp.concatenate([jnp.full(2, -inf), jax.lax.cummax(hi)[:-2]])
    left = jnp.maximum(jnp.concatenate([-inf[None], inner_hi[:-1]]), before)
    reach = 2.0 * rmax
    short = jnp.any(hi + reach >= right) | jnp.any(lo - reach <= left)
    nbrs = replace(run.nbrs, overflow=run.nbrs.overflow | short)
    # summed, then marked as varying again: the records stay per device, like the rows
    f = f._replace(**{k: jax.lax.pcast(jax.lax.psum(getattr(f, k), AXIS), AXIS, to="varying")
                      for k in ("wall_force", "wall_torque")})
    return replace(run, state=state, nbrs=nbrs), f


def rollout(run: engine.Run, params: Params, tables: Tables, active, n_records: int,
            record_every: int, particles: bool, devices: tuple, axis: int,
            checkpoint: bool = False):
    """:func:`diffdem.engine.rollout` of every slab at once (pure; jit with the last six
    static): a ``shard_map`` over ``devices``, the stacked Run, Params and Tables split along
    their leading axis, the halo exchange after every step. Records: per device, its local
    rows and the walls' whole forces. Differentiable in ``params`` (stacked: one copy per
    device, whose derivatives add up), forward and reverse mode (``checkpoint``: as in the
    engine's rollout); ``active`` must be on every device (:func:`on_every`)."""
    mesh = Mesh(np.array(devices), (AXIS,))
    spec = PartitionSpec(AXIS)

    def one(r, p, t, a):
        r, p, t = jax.tree_util.tree_map(lambda v: v[0], (r, p, t))
        rmax = jnp.max(jnp.where(t.live, p.radius, 0.0))
        ex = functools.partial(_exchange, len(devices), axis, t, rmax)
        out, rec = engine.rollout(r, p, n_records, record_every, checkpoint, particles, None,
                                  a, exchange=ex)
        return jax.tree_util.tree_map(lambda v: v[None], (out, rec))

    return jax.shard_map(one, mesh=mesh, in_specs=(spec, spec, spec, PartitionSpec()),
                         out_specs=(spec, spec))(run, params, tables, active)


_rollout_jit = compilation.jit(rollout, static_argnames=("n_records", "record_every",
                                                         "particles", "devices", "axis",
                                                         "checkpoint"))


def on_every(value, devices):
    """``value`` with a copy on each of ``devices`` (what :func:`rollout` takes as ``active``)."""
    return jax.device_put(value, NamedSharding(Mesh(np.array(devices), (AXIS,)),
                                               PartitionSpec()))


def _lists_short(lists: nb.NeighborSpec, seen: nb.Neighbors) -> bool:
    """Whether a list (not the halo) outgrew its capacity."""
    w = nb.worst(seen)
    caps = lists.facet_capacity or (0,) * len(w.max_facets)
    return bool(int(w.max_occupancy) > lists.cell_capacity
                or int(w.max_pairs) > lists.pair_capacity
                or any(c and int(f) > c for f, c in zip(w.max_facets, caps, strict=True))
                or (0 < lists.contact_capacity < lists.pair_capacity
                    and int(w.max_contacts) > lists.contact_capacity))


def advance(dom: Domains, whole: Whole, base: engine.Run, params: Params, n_records: int,
            record_every: int = 1, *, length: int | None = None, particles: bool = True,
            max_redo: int = 8) -> tuple[Domains, engine.Recorded, int]:
    """``n_records * record_every`` steps of the cut run ``dom`` (made from ``whole`` by
    :func:`split`; ``base`` and ``params`` as there), trusted: a chunk whose lists overflowed
    is redone from ``whole`` with larger lists, one in which a sphere could have reached a
    device's own from beyond its halo with a halo twice as wide (at most ``max_redo`` redos,
    then SimulationError). ``length``: the records of the compiled program, of which the first
    ``n_records`` run (chunks of different lengths share one program). Returns the Domains
    after the steps (the slabs as they were cut: :func:`gather` them), the records on the host
    in the spheres' own order (a record's positions are every sphere's) and the redos."""
    length = n_records if length is None else max(length, n_records)
    devices, n = dom.devices, whole.rows.shape[0]
    active = on_every(jnp.int32(n_records), devices)
    for tries in range(max_redo + 1):
        end, rec = _rollout_jit(dom.run, dom.params, dom.tables, active, n_records=length,
                                record_every=record_every, particles=particles,
                                devices=devices, axis=dom.axis)
        if not engine.overflowed(end):
            return replace(dom, run=end), _records(dom, rec, n_records, n, particles), tries
        if tries == max_redo:
            break
        lists = dom.run.spec.lists
        if _lists_short(lists, end.nbrs):
            lists = nb.grow(lists, nb.worst(end.nbrs), GROW)
            dom = split(whole, base, params, devices, dom.axis, dom.margin, dom.halo, lists)
            continue
        # the halo was too thin for the chunk
        wider = max(2.0 * dom.margin, MARGIN * float(np.max(np.asarray(params.radius))))
        try:
            dom = split(whole, base, params, devices, dom.axis, wider, dom.halo, lists)
        except InputError as e:
            raise SimulationError(f"a sphere outran its slab's halo within a chunk, and a "
                                  f"wider halo does not fit the slabs ({e}): use shorter "
                                  "chunks or fewer devices") from None
    raise SimulationError(f"a chunk still overflowed after {max_redo} redos")


def simulate(run: engine.Run, params: Params, n_records: int, record_every: int = 1,
             chunk_records: int | None = None, devices=None, axis: int | None = None,
             margin: float | None = None, particles: bool = True, max_redo: int = 8,
             progress=None, on_chunk=None, start: Whole | None = None
             ) -> tuple[Whole, engine.Recorded, int]:
    """:func:`diffdem.engine.simulate` of one run with its spheres partitioned by space over
    ``devices`` (default: every device JAX sees): ``run`` as :func:`diffdem.engine.setup`
    gives it (``start``: the state to go on from instead, a :class:`Whole` a chunk ended
    with). Chunks of ``chunk_records`` records, each an :func:`advance` (redone where its
    lists overflowed or a sphere outran a halo), run by the engine's one chunk loop
    (:func:`diffdem.engine.chunked`); after every chunk the slabs are cut afresh
    (:func:`gather`, :func:`split`). ``progress(engine.Progress)`` and ``on_chunk(whole,
    records)`` after each chunk. Returns the state at the end (host, :class:`Whole`), the
    records in the spheres' own order (NumPy) and the number of redos."""
    devices = tuple(jax.devices() if devices is None else devices)
    chunk_records = n_records if chunk_records is None else max(1, min(chunk_records, n_records))
    whole = whole_of(run) if start is None else start
    dom = split(whole, run, params, devices, axis, margin)
    tries = {"redone": 0}

    def chunk(carry, done, m):
        dom, whole = carry
        dom, rec, r = advance(dom, whole, run, params, m, record_every, length=chunk_records,
                              particles=particles, max_redo=max_redo)
        tries["redone"] += r
        whole = gather(dom)
        if done + m < n_records:
            dom = split(whole, run, params, devices, dom.axis, dom.margin, dom.halo,
                        dom.run.spec.lists)
        return (dom, whole), rec, r, (whole.time, int(np.max(np.asarray(dom.run.nbrs.builds))))

    def seen(carry, rec):  # the caller sees the Whole; the slabs go on unchanged
        on_chunk(carry[1], rec)

    (dom, whole), recs = engine.chunked(
        (dom, whole), n_records, record_every, chunk_records, chunk, progress=progress,
        on_chunk=None if on_chunk is None else seen)
    return whole, recs, tries["redone"]


def _records(dom: Domains, rec: engine.Recorded, m: int, n: int, particles: bool):
    """A chunk's records on the host: its first ``m``, the spheres in their own order, the
    walls' forces as one device's (every device holds their sum)."""
    rec = jax.tree_util.tree_map(lambda a: np.asarray(a)[:, :m], rec)
    own = np.asarray(dom.tables.own)

    def spheres(a):  # (D, R, L, 3) -> (R, N, 3)
        if not particles:
            return a[0]
        full = np.zeros((a.shape[1], n, 3))
        full[:, dom.gid[own]] = np.transpose(a, (1, 0, 2, 3))[:, own]
        return full

    return engine.Recorded(rec.time[0], spheres(rec.position), spheres(rec.velocity),
                           spheres(rec.spin), rec.wall_force[0], rec.wall_force_mean[0],
                           rec.wall_torque[0], rec.wall_torque_mean[0],
                           np.sum(rec.rebuilds, axis=0))
