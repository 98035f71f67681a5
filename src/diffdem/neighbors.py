"""Contact detection for many particles: a cell list and Verlet pair lists built inside jit.

The contract follows jax-md's ``partition`` (allocate outside jit / update inside jit / check an
overflow flag on the host), with the bookkeeping DEM needs on top:

* :func:`allocate` (host, not jittable) measures the packing and fixes every capacity in a
  static, hashable :class:`NeighborSpec`: the grid, the particles per cell, the pair-list
  length, and for every wall the length of its contact list: the spheres within the skin of an
  analytic wall, the sphere-triangle pairs of a mesh (with its triangle bins).
* :func:`update` (inside jit) rebuilds all lists when any particle has moved more than half the
  skin since the last build (in the lab frame, and in the body frame of every listed moving
  wall, so a moving mesh or rod triggers rebuilds too). It remaps the tangential springs onto
  the new lists: a pair listed before and after keeps its spring whatever its new slot, a new
  pair starts at zero, and a pair that broke already had its spring zeroed by the contact law.
  Wall contacts are remapped the same way, by (sphere, triangle); an analytic wall's entries
  have triangle 0.
* The pair list holds every pair within the skin; the contact law runs on the pairs that touch
  (``NeighborSpec.contact_capacity`` slots, see :mod:`diffdem.forces`). Their number is
  counted at every step (:func:`saw_contacts`) and sized like a list: more touching pairs
  than slots is an overflow. A capacity of 0 runs the law on every listed pair (what
  :func:`allocate` chooses where the touching pairs are most of the list: gathering them
  would cost more than it saves).
* A list that does not fit sets ``Neighbors.overflow`` (sticky): the results of that chunk are
  wrong and the host must redo it with :func:`grow` and :func:`resize` (``diffdem.engine`` does
  this, for a vmapped batch too: :func:`worst` gives the largest counts of any member); nothing
  is ever dropped silently.

How the cell list is built (LIGGGHTS/LAMMPS bin particles into a linked list of bins; a linked
list is sequential, so here, as on GPUs): particles are sorted by cell id, each cell is a slice
[start, start + count) of the sorted order found by binary search, and each particle scans its
own cell (partners j > i) and the 13 cells after it in a fixed order, half of the 27 around it
(each pair of neighbouring cells is scanned from one side, as LAMMPS' half neighbour lists do),
K = ``cell_capacity`` slots each, one stencil offset at a time (the distances of one offset in
memory at once). The compacted pair list is ordered by the scanning particle, then by cell, so
consecutive pairs read nearby memory; each pair is stored as (i, j) with i < j. Cells are at
least 2 r_max + skin wide; particles outside the grid are clamped into its border cells, which
keeps the search exact (clamping never increases a distance) and only costs time.

Why analytic walls are listed too: evaluated against every sphere, the bowl's three walls
cost 3 x 1422 contact evaluations per step for a few hundred contacts; listed, they cost the
spheres within the skin (the variant "analytic walls against every sphere" of
benchmarks/results/bowl_speed_cpu.md measures the difference).

Integer indices never carry gradients: the lists are built from ``stop_gradient`` positions;
the forces computed on them are differentiable in positions and parameters.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from diffdem import compilation
from diffdem.errors import InputError, plain
from diffdem.frozen import Frozen

_OFFSETS = np.array([(dx, dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)],
                    dtype=np.int32)
#: the own cell's place in _OFFSETS: the 13 after it are half the stencil
_HOME = 13
#: refuse grids with more cells than this (give a tighter ``domain``)
MAX_CELLS = 50_000_000
_BIG = np.iinfo(np.int32).max
#: at allocation the touching pairs get at least this fraction of the listed pairs as room (a
#: loose packing gains contacts as it settles; each overflow redoes a chunk and compiles again)
CONTACT_ROOM = 0.5
#: a contact capacity of this fraction of the pair capacity or more is not used (0: the law on
#: every listed pair): on the dragged bowl (5582 slots) the gathered law took 0.64x the time of
#: the listed one at 1860 slots and 0.89x at 2791 (one core); on the settled bowl (5587 slots,
#: 2995 touching, compaction by diffdem.compilation.first_true) the whole step took 0.91x at
#: 3100 slots and 0.94x at 3350 (2026-12-21)
CONTACT_WORTH = 0.6
#: nor below this many pair slots (a small system's step is its overhead, not its pairs)
CONTACT_MIN_PAIRS = 256


@dataclass(frozen=True)
class Grid:
    lo: tuple  # (3,) lower corner, m
    cell: float  # cell edge, m
    shape: tuple  # (nx, ny, nz)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))


@dataclass(frozen=True)
class MeshGrid:
    """Triangle bins of one mesh wall, in the mesh's body frame (static)."""

    grid: Grid
    cell_triangles: Frozen  # (cells, K) triangle ids, -1 padded


@dataclass(frozen=True)
class NeighborSpec:
    """Static capacities and grids (hashable: a static argument of jitted functions)."""

    skin: float
    grid: Grid
    cell_capacity: int
    pair_capacity: int
    mesh_grids: tuple = ()  # per wall: None (analytic) or MeshGrid
    #: per wall: its contact-list length, 0 for an analytic wall that sees every sphere
    facet_capacity: tuple = ()
    #: slots for the touching pairs the contact law runs on (0: every listed pair)
    contact_capacity: int = 0


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Neighbors:
    """The lists and what is needed to decide when to rebuild them (traced, no gradients)."""

    pair_i: jnp.ndarray  # (P,) int32, i < j; padding i == j == 0
    pair_j: jnp.ndarray  # (P,)
    #: per wall: None (every sphere) or (particle (F,), triangle (F,)): padding triangle -1,
    #: triangle 0 for the listed spheres of an analytic wall
    wall_pairs: tuple
    reference: jnp.ndarray  # (N, 3) lab positions at the last build
    reference_body: tuple  # per wall: None or (N, 3) body-frame positions at the last build
    overflow: jnp.ndarray  # bool, sticky
    builds: jnp.ndarray  # int, number of builds
    # the counters: the largest seen since they were set (by a build, or by :func:`census`,
    # which diffdem.engine.simulate takes after every chunk)
    max_occupancy: jnp.ndarray  # int, largest cell occupancy seen
    max_pairs: jnp.ndarray  # int, largest pair count seen
    max_facets: tuple  # per wall: int, largest list length seen (0: not listed)
    max_contacts: jnp.ndarray  # int, largest number of touching pairs seen


# ---------------------------------------------------------------------------------------------
# building (inside jit)


def _cell_ijk(grid: Grid, x):
    lo = jnp.asarray(grid.lo)
    shape = jnp.asarray(grid.shape, dtype=jnp.int32)
    ijk = jnp.floor((x - lo) / grid.cell).astype(jnp.int32)
    return jnp.clip(ijk, 0, shape - 1)


def _flat_cell(grid: Grid, ijk):
    nx, ny, _ = grid.shape
    return ijk[..., 0] + nx * (ijk[..., 1] + ny * ijk[..., 2])


def _build_facets(mesh_grid: MeshGrid, capacity: int, skin: float, wall, x, radius, t,
                  live=None):
    mesh = wall.mesh
    xb = wall.to_body(x, t)
    cid = _flat_cell(mesh_grid.grid, _cell_ijk(mesh_grid.grid, xb))
    table = jnp.asarray(mesh_grid.cell_triangles.array)
    cand = table[cid]  # (N, Kt)
    kt = cand.shape[1]
    n = x.shape[0]
    xr = jnp.repeat(xb, kt, axis=0)
    dist = mesh.distance_listed(xr, cand.reshape(-1)).reshape(n, kt)
    ok = (cand >= 0) & (dist < (radius + skin)[:, None])
    if live is not None:
        ok = ok & live[:, None]
    ok = ok.reshape(-1)
    count = jnp.sum(ok, dtype=jnp.int32)
    flat = jnp.flatnonzero(ok, size=capacity, fill_value=-1)
    valid = flat >= 0
    f = jnp.maximum(flat, 0)
    particle = jnp.where(valid, f // kt, 0).astype(jnp.int32)
    triangle = jnp.where(valid, cand.reshape(-1)[f], -1).astype(jnp.int32)
    return (particle, triangle), xb, count, count > capacity


def _build_wall_list(capacity: int, skin: float, wall, x, radius, t, live=None):
    """The spheres within ``skin`` of an analytic wall (lab frame), and for a moving wall the
    body-frame positions that tell when the list is stale."""
    ok = wall.contact(x, radius, t).delta > -skin
    if live is not None:
        ok = ok & live
    count = jnp.sum(ok, dtype=jnp.int32)
    flat = jnp.flatnonzero(ok, size=capacity, fill_value=-1)
    valid = flat >= 0
    particle = jnp.where(valid, flat, 0).astype(jnp.int32)
    triangle = jnp.where(valid, 0, -1).astype(jnp.int32)
    xb = wall.to_body(x, t) if hasattr(wall, "to_body") else None
    return (particle, triangle), xb, count, count > capacity


def build(spec: NeighborSpec, position, radius, walls=(), t=0.0, live=None) -> Neighbors:
    """Fresh lists at ``position`` (jittable; ``spec`` static). ``live`` ((N,) bool or None):
    the rows the lists may hold (the others are in no cell, no pair and no wall's list)."""
    x = jax.lax.stop_gradient(position)
    radius = jax.lax.stop_gradient(radius)
    pair_i, pair_j, occ, n_pairs, overflow = _build_pairs(spec, x, radius, live)
    wall_pairs, ref_body, max_f = [], [], []
    grids = spec.mesh_grids or (None,) * len(walls)
    caps = spec.facet_capacity or (0,) * len(walls)
    for wall, mg, cap in zip(walls, grids, caps, strict=True):
        if cap == 0:
            wall_pairs.append(None)
            ref_body.append(None)
            max_f.append(jnp.asarray(0, jnp.int32))
            continue
        if mg is None:
            wp, xb, cnt, ovf = _build_wall_list(cap, spec.skin, wall, x, radius,
                                                jax.lax.stop_gradient(t), live)
        else:
            wp, xb, cnt, ovf = _build_facets(mg, cap, spec.skin, wall, x, radius,
                                             jax.lax.stop_gradient(t), live)
        wall_pairs.append(wp)
        ref_body.append(xb)
        max_f.append(cnt)
        overflow = overflow | ovf
    touching = _touching(x, radius, pair_i, pair_j)  # its overflow: saw_contacts, each step
    return Neighbors(pair_i, pair_j, tuple(wall_pairs), x, tuple(ref_body), overflow,
                     jnp.asarray(1, jnp.int32), occ, n_pairs, tuple(max_f), touching)


def _touching(x, radius, pair_i, pair_j):
    """How many listed pairs overlap at ``x``."""
    d = x[pair_i] - x[pair_j]
    reach = radius[pair_i] + radius[pair_j]
    return jnp.sum((pair_i != pair_j) & (jnp.sum(d * d, -1) < reach * reach), dtype=jnp.int32)


def _build_pairs(spec, x, radius, live=None):
    """Verlet pairs (i < j, |x_i - x_j| < r_i + r_j + skin) from the sorted cell list; rows
    not ``live`` sort after every cell (in none) and scan none."""
    grid, k_cap, p_cap = spec.grid, spec.cell_capacity, spec.pair_capacity
    n = x.shape[0]
    ijk = _cell_ijk(grid, x)
    cid = _flat_cell(grid, ijk)
    if live is not None:
        cid = jnp.where(live, cid, grid.n_cells)
    order = jnp.argsort(cid, stable=True).astype(jnp.int32)
    sorted_cid = cid[order]
    cells = jnp.arange(grid.n_cells, dtype=cid.dtype)
    start = jnp.searchsorted(sorted_cid, cells, side="left").astype(jnp.int32)
    count = (jnp.searchsorted(sorted_cid, cells, side="right") - start).astype(jnp.int32)
    occupancy = jnp.max(count)
    shape = jnp.asarray(grid.shape, dtype=jnp.int32)
    slots = jnp.arange(k_cap, dtype=jnp.int32)
    me = jnp.arange(n, dtype=jnp.int32)
    # half the stencil: the own cell (pairs j > i) and the 13 cells after it in the order of
    # _OFFSETS; a pair of different cells is found once, from the one before the other
    offsets = jnp.asarray(_OFFSETS[_HOME:])

    def stencil(cell_ijk, offset):
        nb = cell_ijk + offset
        inside = jnp.all((nb >= 0) & (nb < shape), axis=-1)
        nc = _flat_cell(grid, jnp.clip(nb, 0, shape - 1))
        return start[nc], jnp.where(inside, count[nc], 0)

    def candidates(offset):
        s, c = stencil(ijk, offset)
        j = order[jnp.clip(s[:, None] + slots, 0, n - 1)]
        ok = (slots < c[:, None]) & ((j > me[:, None]) | jnp.any(offset != 0))
        if live is not None:
            ok = ok & live[:, None]
        d = x[j] - x[:, None, :]
        cut = radius[:, None] + radius[j] + spec.skin
        return ok & (jnp.sum(d * d, -1) < cut * cut)

    n_off = offsets.shape[0]
    ok = jax.lax.map(candidates, offsets)  # (14, N, K)
    ok = jnp.transpose(ok, (1, 0, 2)).reshape(-1)  # by the scanning particle
    n_pairs = jnp.sum(ok, dtype=jnp.int32)
    flat = jnp.flatnonzero(ok, size=p_cap, fill_value=-1)
    valid = flat >= 0
    f = jnp.maximum(flat, 0)
    a = (f // (n_off * k_cap)).astype(jnp.int32)
    o = (f // k_cap) % n_off
    k = (f % k_cap).astype(jnp.int32)
    s, _ = stencil(ijk[a], offsets[o])
    b = order[jnp.clip(s + k, 0, n - 1)]
    i, j = jnp.minimum(a, b), jnp.maximum(a, b)
    overflow = (occupancy > k_cap) | (n_pairs > p_cap)
    return jnp.where(valid, i, 0), jnp.where(valid, j, 0), occupancy, n_pairs, overflow


# ---------------------------------------------------------------------------------------------
# history across rebuilds


def remap_history(old_a, old_b, old_valid, values, new_a, new_b, new_valid):
    """Carry per-pair values from an old list to a new one, matching pairs by (a, b).

    Both lists are merged in one sort on (a, b, list): an entry of the new list that directly
    follows the same pair from the old list takes its value; anything else gets zero. O(P log P),
    int32 keys (no a * N + b overflow); differentiable in ``values``.
    """
    po, pn = old_a.shape[0], new_a.shape[0]
    big = jnp.int32(_BIG)
    ka = jnp.concatenate([jnp.where(old_valid, old_a, big), jnp.where(new_valid, new_a, big)])
    kb = jnp.concatenate([jnp.where(old_valid, old_b, big), jnp.where(new_valid, new_b, big)])
    src = jnp.concatenate([jnp.zeros(po, jnp.int32), jnp.ones(pn, jnp.int32)])
    idx = jnp.concatenate([jnp.arange(po, dtype=jnp.int32), jnp.arange(pn, dtype=jnp.int32)])
    sa, sb, ss, si = jax.lax.sort((ka.astype(jnp.int32), kb.astype(jnp.int32), src, idx),
                                  num_keys=3)
    match = ((sa[1:] == sa[:-1]) & (sb[1:] == sb[:-1]) & (ss[:-1] == 0) & (ss[1:] == 1)
             & (sa[1:] != big))
    target = jnp.where(ss[1:] == 1, si[1:], pn)
    source = jnp.full(pn, -1, jnp.int32).at[target].set(jnp.where(match, si[:-1], -1),
                                                        mode="drop")
    taken = values[jnp.clip(source, 0, max(po - 1, 0))]
    keep = (source >= 0).reshape((-1,) + (1,) * (values.ndim - 1))
    return jnp.where(keep, taken, 0.0)


def _remap_state(old: Neighbors, new: Neighbors, pair_spring, listed_spring):
    ps = remap_history(old.pair_i, old.pair_j, old.pair_i != old.pair_j, pair_spring,
                       new.pair_i, new.pair_j, new.pair_i != new.pair_j)
    if not listed_spring and all(w is None for w in old.wall_pairs):
        return ps, tuple(listed_spring)
    ms = []
    for ow, nw, hist in zip(old.wall_pairs, new.wall_pairs, listed_spring or
                            (None,) * len(old.wall_pairs), strict=True):
        if ow is None:
            ms.append(hist)
            continue
        ms.append(remap_history(ow[0], ow[1], ow[1] >= 0, hist, nw[0], nw[1], nw[1] >= 0))
    return ps, tuple(ms)


# ---------------------------------------------------------------------------------------------
# update (inside jit)


def max_displacement(nbrs: Neighbors, position, walls=(), t=0.0):
    """Largest displacement since the last build, over the lab and every mesh's body frame."""
    x = jax.lax.stop_gradient(position)
    d = jnp.max(jnp.sum((x - nbrs.reference) ** 2, -1), initial=0.0)
    for wall, ref in zip(walls, nbrs.reference_body, strict=False):
        if ref is not None:
            xb = wall.to_body(x, jax.lax.stop_gradient(t))
            d = jnp.maximum(d, jnp.max(jnp.sum((xb - ref) ** 2, -1), initial=0.0))
    return jnp.sqrt(d)


def update(spec: NeighborSpec, nbrs: Neighbors, state, params, axis_name=None, pair_axis=None,
           live=None):
    """Rebuild the lists if needed and carry the springs over: returns (nbrs, state).
    ``live``: see :func:`build`.

    ``pair_axis``: the name of an enclosing ``shard_map`` axis whose devices each hold a
    contiguous share of the pair springs (``state.pair_spring``, 1/d of the list's slots) and
    the whole of everything else. A rebuild then gathers the springs of every share, carries
    them over as on one device and keeps its own share of the new list's.

    ``axis_name``: the name of an enclosing ``vmap`` axis (a batch of runs). The decision is
    then taken for the whole batch (every member rebuilds when any needs to), so it stays one
    predicate and the ``cond`` stays a branch: under ``vmap`` a batched predicate turns ``cond``
    into a select that builds the lists at every step (16x slower on a 300-sphere bowl, batch
    1). An early rebuild changes no contact: a list holds every pair within the skin."""
    walls = params.walls
    need = max_displacement(nbrs, state.position, walls, state.time) > 0.5 * spec.skin
    if axis_name is not None:
        need = jax.lax.psum(need.astype(jnp.int32), axis_name) > 0

    def rebuild(_):
        new = build(spec, state.position, params.radius, walls, state.time, live)
        springs = state.pair_spring
        if pair_axis is not None:
            springs = jax.lax.all_gather(springs, pair_axis, tiled=True)
        ps, ms = _remap_state(nbrs, new, springs, state.listed_spring)
        if pair_axis is not None:
            share = state.pair_spring.shape[0]
            ps = jax.lax.dynamic_slice_in_dim(ps, jax.lax.axis_index(pair_axis) * share, share)
        new = replace(new, overflow=new.overflow | nbrs.overflow, builds=nbrs.builds + 1,
                      max_occupancy=jnp.maximum(new.max_occupancy, nbrs.max_occupancy),
                      max_pairs=jnp.maximum(new.max_pairs, nbrs.max_pairs),
                      max_facets=tuple(jnp.maximum(a, b) for a, b in
                                       zip(new.max_facets, nbrs.max_facets, strict=True)),
                      max_contacts=jnp.maximum(new.max_contacts, nbrs.max_contacts))
        return new, ps, ms

    def keep(_):
        return nbrs, state.pair_spring, tuple(state.listed_spring)

    new, ps, ms = jax.lax.cond(need, rebuild, keep, None)
    return new, replace(state, pair_spring=ps, listed_spring=ms)


def saw_contacts(spec: NeighborSpec, nbrs: Neighbors, touching) -> Neighbors:
    """``nbrs`` after a step that found ``touching`` pairs in contact (jittable): the count
    kept, and an overflow if they were more than the law had slots for."""
    if touching is None:
        return nbrs
    over = nbrs.overflow
    if 0 < spec.contact_capacity < spec.pair_capacity:
        over = over | (touching > spec.contact_capacity)
    return replace(nbrs, overflow=over, max_contacts=jnp.maximum(nbrs.max_contacts, touching))


def did_overflow(nbrs: Neighbors) -> bool:
    """Host check: True if some list did not fit since allocation (results untrustworthy); for
    a batch of lists (any leading axes), if a list of any member did not."""
    return bool(np.any(np.asarray(nbrs.overflow)))


def worst(nbrs: Neighbors) -> Neighbors:
    """The counters of a batch of lists (any leading axes) reduced to the largest of any member:
    what :func:`grow` needs to size lists that fit them all (one member: the same values)."""

    def most(a):
        return np.max(np.asarray(a))

    return replace(nbrs, overflow=np.any(np.asarray(nbrs.overflow)),
                   max_occupancy=most(nbrs.max_occupancy), max_pairs=most(nbrs.max_pairs),
                   max_facets=tuple(most(m) for m in nbrs.max_facets),
                   max_contacts=most(nbrs.max_contacts))


def layout_with(layout, nbrs: Neighbors, spec: NeighborSpec | None = None,
                mesh_contacts: bool = True, barriers: bool = True):
    """The integrate.Layout whose candidate pairs are the current lists; with ``spec``, the
    contact law runs on its ``contact_capacity`` slots of touching pairs (a step then has to
    report them through :func:`saw_contacts`), and (``mesh_contacts``) a mesh wall's on
    :func:`mesh_contact_slots` of its entries; without, on every listed pair and entry.
    ``barriers``: see ``integrate.Layout.fusion_barriers``."""
    return replace(layout, pair_i=nbrs.pair_i, pair_j=nbrs.pair_j, wall_pairs=nbrs.wall_pairs,
                   fusion_barriers=barriers,
                   contact_capacity=0 if spec is None else spec.contact_capacity,
                   wall_contact_capacity=(mesh_contact_slots(spec)
                                          if spec is not None and mesh_contacts else ()))


#: a mesh wall's contact rules and law run on this share of its list's slots (at least
#: MESH_CONTACT_MIN): the entries near their triangle or holding a spring (a step with
#: more runs every entry, correct and slower). A sphere lists every triangle within its radius
#: plus the skin; on the dragged bowl 22 of the bowl wall's 1163 entries were near, and 118 of
#: the floor's 151 (two triangles under a resting bed: there it runs every entry)
MESH_CONTACT_SHARE = 0.25
MESH_CONTACT_MIN = 32


def mesh_contact_slots(spec: NeighborSpec) -> tuple:
    """Per wall, the slots its contact law runs on (0: every entry; analytic walls)."""
    grids = spec.mesh_grids or (None,) * len(spec.facet_capacity)
    return tuple(0 if g is None or cap == 0 else max(MESH_CONTACT_MIN,
                                                     math.ceil(MESH_CONTACT_SHARE * cap))
                 for g, cap in zip(grids, spec.facet_capacity, strict=True))


# ---------------------------------------------------------------------------------------------
# allocation and growth (host)


def _mesh_grid(wall, cell: float, margin: float) -> MeshGrid:
    corners = np.asarray(wall.mesh.triangle_corners)  # (T, 3, 3) body frame
    lo_t = corners.min(axis=1) - margin
    hi_t = corners.max(axis=1) + margin
    lo = lo_t.min(axis=0)
    hi = hi_t.max(axis=0)
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    while np.prod(shape) > 2_000_000:
        cell *= 1.5
        shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    grid = Grid(tuple(float(v) for v in lo), float(cell), tuple(int(s) for s in shape))
    a = np.clip(np.floor((lo_t - lo) / cell).astype(int), 0, shape - 1)
    b = np.clip(np.floor((hi_t - lo) / cell).astype(int), 0, shape - 1)
    cells, tris = [], []
    for t in range(len(corners)):
        ix, iy, iz = (np.arange(a[t, d], b[t, d] + 1) for d in range(3))
        gx, gy, gz = np.meshgrid(ix, iy, iz, indexing="ij")
        c = (gx + shape[0] * (gy + shape[1] * gz)).ravel()
        cells.append(c)
        tris.append(np.full(c.size, t))
    cells, tris = np.concatenate(cells), np.concatenate(tris)
    n_cells = int(np.prod(shape))
    per = np.bincount(cells, minlength=n_cells)
    k = max(int(per.max()), 1)
    table = -np.ones((n_cells, k), dtype=np.int32)
    o = np.argsort(cells, kind="stable")
    start = np.concatenate([[0], np.cumsum(per)[:-1]])
    rank = np.arange(len(cells)) - start[cells[o]]
    table[cells[o], rank] = tris[o]
    return MeshGrid(grid, Frozen(table))


def allocate(position, radius, walls=(), t: float = 0.0, skin: float | None = None,
             capacity_factor: float = 1.5, domain=None, list_walls: bool = True,
             settling: bool = False) -> tuple[NeighborSpec, Neighbors]:
    """Measure the packing and fix the capacities (host side; not jittable).

    ``skin`` (m) defaults to 0.3 r_max; ``domain`` = (lo, hi) corners of the cell grid, default
    the particles' bounding box grown by one cell (particles leaving it stay correct, slower).
    Capacities are ``capacity_factor`` times the counts measured now (plus a little slack).
    ``list_walls=False`` evaluates analytic walls against every sphere instead of listing the
    spheres within the skin (the same forces; meshes are always listed). ``settling``: the
    packing will settle onto the walls, so each wall's list gets room for a layer over all of
    it (an analytic wall: :func:`monolayer` spheres, at most every sphere; a mesh:
    :func:`mesh_monolayer` entries) rather than 1.5x what is within its skin now: a settling
    bed fills its wall lists in steps, and each overflow costs a redone chunk and a
    compilation (the paper's bowl: the analytic wall's list outgrew its room three times, the
    facet wall's, starting from 20 entries, every few milliseconds). Every slot costs a step
    work, so a settle is followed by a refit.
    """
    x = np.asarray(position, dtype=float)
    r = np.asarray(radius, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise InputError(f"positions must be an (N, 3) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.nonzero(~np.all(np.isfinite(x), axis=1))[0][0])
        raise InputError(f"particle {bad} has a non-finite position {x[bad].tolist()}")
    if r.shape != (len(x),) or not np.all(np.isfinite(r) & (r > 0)):
        raise InputError("radii must be finite and > 0, one per particle")
    if not capacity_factor >= 1.0:
        raise InputError(f"capacity_factor must be >= 1, got {capacity_factor}")
    r_max = float(r.max())
    skin = 0.3 * r_max if skin is None else float(skin)
    if not skin > 0:
        raise InputError(f"skin must be > 0, got {skin}")
    cell = 2.0 * r_max + skin
    if domain is None:
        lo, hi = x.min(axis=0) - cell, x.max(axis=0) + cell
    else:
        lo, hi = (np.asarray(d, dtype=float) for d in domain)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise InputError(f"domain must be two 3-vectors lo < hi, got {plain(domain)}")
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    if grid_cells(lo, hi, cell) > MAX_CELLS:
        raise InputError(f"the cell grid would need {int(grid_cells(lo, hi, cell))} cells "
                         f"(more than {MAX_CELLS}); give a tighter domain or a larger skin")
    grid = Grid(tuple(float(v) for v in lo), float(cell), tuple(int(s) for s in shape))
    ijk = np.clip(np.floor((x - lo) / cell).astype(int), 0, shape - 1)
    cid = ijk[:, 0] + shape[0] * (ijk[:, 1] + shape[1] * ijk[:, 2])
    occupancy = int(np.bincount(cid).max())
    mesh_grids = tuple(None if w.mesh is None else _mesh_grid(w, cell, r_max + skin)
                       for w in walls)
    # the pair count from a k-d tree; a first build with generous room measures the facet lists
    n_pairs = len(brute_force_pairs(x, r, skin, tree=True))
    listed = tuple(g is not None or list_walls for g in mesh_grids)
    if not any(listed):
        cap = NeighborSpec(skin, grid, occupancy, n_pairs, mesh_grids, (0,) * len(walls))
        probe = Neighbors(None, None, (), None, (), False, 1, occupancy, n_pairs,
                          (0,) * len(walls), len(brute_force_pairs(x, r, 0.0, tree=True)))
        spec = _with_room(_sized(cap, probe, capacity_factor), probe)
        return spec, _jit_build(spec, jnp.asarray(x), jnp.asarray(r), tuple(walls), t)
    # first capacities: every sphere for an analytic wall (it cannot need more), generous room
    # for a mesh (a sphere can touch several triangles)
    spec = NeighborSpec(skin, grid, occupancy, max(16, 2 * n_pairs), mesh_grids,
                        tuple(0 if not ls else len(x) if g is None else max(16, 4 * len(x))
                              for g, ls in zip(mesh_grids, listed, strict=True)))
    for _ in range(8):
        nbrs = _jit_build(spec, jnp.asarray(x), jnp.asarray(r), tuple(walls), t)
        if not did_overflow(nbrs):
            break
        spec = grow(spec, nbrs, 2.0)
    else:
        raise InputError("could not size the neighbour lists (overflow after 8 attempts)")
    spec = _with_room(_sized(spec, nbrs, capacity_factor), nbrs)
    if settling:
        r_min = float(r.min())

        def layer(w, g):  # the entries of a layer resting on the wall, at most every candidate
            if g is None:
                return min(len(x), monolayer(w, grid, r_min, skin, t) + 8)
            box = _body_box(w, x, r_max + skin, t)
            return min(len(x) * g.cell_triangles.array.shape[1],
                       mesh_monolayer(w, g, r_min, skin, box) + 8)

        spec = replace(spec, facet_capacity=tuple(
            cap if cap == 0 else max(cap, layer(w, g))
            for w, g, cap in zip(walls, mesh_grids, spec.facet_capacity, strict=True)))
    return spec, _cut_to(spec, nbrs)


#: at most this many points sample the cell grid's box for :func:`monolayer`
AREA_SAMPLES = 1_000_000


def grid_cells(lo, hi, cell: float) -> float:
    """How many cells of width ``cell`` the grid over the box (``lo``, ``hi``) holds (a float:
    an absurd box must not overflow an integer before it is refused); the cell of
    :func:`allocate` is 2 r_max + skin, 2.3 r_max at the default skin."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return float(np.prod(np.maximum(np.ceil((hi - lo) / cell), 1.0)))


def monolayer(wall, grid: Grid, radius: float, skin: float, t: float = 0.0) -> int:
    """At most how many spheres of ``radius`` (the smallest, for a mixture) lie within ``skin``
    of an analytic ``wall`` inside the box of ``grid`` (host side; for a moving wall at time
    ``t``): a close-packed layer over the surface their centres lie on. Two spheres whose gaps
    to the wall differ by less than the skin are at least sqrt(4 r^2 - skin^2) apart across it,
    so the layer holds at most its area / (sqrt(3)/2 (4 r^2 - skin^2)). The area is that of the
    surface at r + skin/2 from the wall, measured by counting sample points of the box within
    half a sample spacing of it. A skin of 2 r or more lets spheres stack within it: then there
    is no such bound and the answer is a number no list needs (2**31 - 1)."""
    if not skin < 2.0 * radius:
        return _BIG
    lo = np.asarray(grid.lo, dtype=float)
    size = np.asarray(grid.shape, dtype=float) * grid.cell
    h = max(grid.cell / 4.0, float(np.prod(size) / AREA_SAMPLES) ** (1.0 / 3.0))
    n = np.maximum(np.ceil(size / h).astype(int), 1)
    step = size / n
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * step[k] for k in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    width = float(np.cbrt(np.prod(step)))
    near = int(_near_surface(wall, jnp.asarray(points), radius + 0.5 * skin, 0.5 * width, t))
    area = near * float(np.prod(step)) / width
    return int(math.ceil(area / (0.5 * math.sqrt(3.0) * (4.0 * radius ** 2 - skin ** 2))))


#: sample points on a mesh for :func:`mesh_monolayer`
MESH_SAMPLES = 4096


def _body_box(wall, x, margin: float, t: float):
    """The box (lo, hi) of the positions ``x`` in ``wall``'s body frame at ``t``, grown by
    ``margin``."""
    xb = np.asarray(wall.to_body(jnp.asarray(x), t))
    return xb.min(axis=0) - margin, xb.max(axis=0) + margin


def mesh_monolayer(wall, mesh_grid: MeshGrid, radius: float, skin: float, box=None,
                   seed: int = 0) -> int:
    """About how many (sphere, triangle) entries a layer of spheres of ``radius`` resting on
    a mesh wall puts in its list (host side): as many spheres as a close-packed layer over the
    mesh's area holds (as :func:`monolayer`), times the mean number of triangles within
    ``radius + skin`` of a sphere touching the surface, counting only spheres whose centre
    lies in ``box`` (lo, hi corners in the body frame: the box a settling packing starts in;
    it falls and spreads, it does not climb, and a wall it must fall far to reach gets no room
    here). Sampled: sphere centres resting on random points of the surface (``radius`` off
    it, area-weighted, ``seed``) on each side, their triangles counted through the mesh's cell
    table. Of the sides with at least half the most centres in the box, the one with fewer
    triangles per sphere is taken (a sphere inside a thin rod would see all of it). An
    estimate, not a bound: a list that outgrows it grows as any list does."""
    if not skin < 2.0 * radius:
        return _BIG
    mesh = wall.mesh
    corners = np.asarray(mesh.triangle_corners, dtype=float)  # (T, 3, 3) body frame
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(corners), size=MESH_SAMPLES, p=area2 / area2.sum())
    u, v = rng.random(MESH_SAMPLES), rng.random(MESH_SAMPLES)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    c = corners[tri]
    point = c[:, 0] + u[:, None] * (c[:, 1] - c[:, 0]) + v[:, None] * (c[:, 2] - c[:, 0])
    normal = cross[tri] / area2[tri, None]
    off = radius  # resting: the most triangles within reach
    table = np.asarray(mesh_grid.cell_triangles.array)
    layer = 0.5 * float(area2.sum()) / (0.5 * math.sqrt(3.0) * (4.0 * radius ** 2 - skin ** 2))
    sides = []
    for side in (1.0, -1.0):
        centre = point + side * off * normal
        inside = (np.ones(len(centre), bool) if box is None
                  else np.all((centre >= box[0]) & (centre <= box[1]), axis=1))
        listed = np.asarray(_listed(mesh, mesh_grid.grid, jnp.asarray(table),
                                    jnp.asarray(centre), radius + skin))
        sides.append((float(np.mean(inside)), float(np.mean(listed)),
                      float(np.mean(listed * inside))))
    # the side the packing can be on (most of its centres in the box; a floor's underside
    # has none), and of two such the one with fewer triangles per sphere
    most = max(share for share, _, _ in sides)
    _, entries = min((per, entries) for share, per, entries in sides if share >= 0.5 * most)
    return int(math.ceil(layer * entries))


@functools.partial(compilation.jit, static_argnums=1)
def _listed(mesh, grid: Grid, table, centre, reach):
    """How many triangles of ``mesh`` lie within ``reach`` of each point ``centre``."""
    cand = table[_flat_cell(grid, _cell_ijk(grid, centre))]  # (M, K)
    k = cand.shape[1]
    dist = mesh.distance_listed(jnp.repeat(centre, k, axis=0), cand.reshape(-1))
    return jnp.sum((cand >= 0) & (dist.reshape(-1, k) < reach), axis=1)


def _count_near(wall, points, radius, half_width, t):
    """How many ``points`` lie within ``half_width`` of the surface where a sphere of
    ``radius`` centred there would just touch ``wall``."""
    delta = wall.contact(points, jnp.full(points.shape[0], radius), t).delta
    near = jnp.abs(delta) <= half_width
    if hasattr(wall, "sphere_side"):  # a shell touched from both sides: the spheres' side
        near = near & wall.sphere_side(points)
    return jnp.count_nonzero(near)


# one program per wall type and box (op by op, the rod's contact took 2.4 s to dispatch)
_near_surface = compilation.jit(_count_near)


def _with_room(spec: NeighborSpec, nbrs: Neighbors) -> NeighborSpec:
    """A first contact capacity of at least CONTACT_ROOM of the listed pairs."""
    room = int(math.ceil(CONTACT_ROOM * int(nbrs.max_pairs)))
    return _worth(replace(spec, contact_capacity=max(contact_slots(spec), room)))


def contact_slots(spec: NeighborSpec) -> int:
    """The pairs the contact law runs on (0 means every listed pair)."""
    return spec.contact_capacity or spec.pair_capacity


def settling_slots(pair_capacity: int) -> int:
    """The most touching-pair slots :func:`_worth` keeps for ``pair_capacity`` listed ones."""
    return math.ceil(CONTACT_WORTH * pair_capacity) - 1


def _worth(spec: NeighborSpec) -> NeighborSpec:
    """``spec`` with a contact capacity too close to the pair capacity to pay turned off."""
    if (spec.contact_capacity >= CONTACT_WORTH * spec.pair_capacity
            or spec.pair_capacity < CONTACT_MIN_PAIRS):
        return replace(spec, contact_capacity=0)
    return spec


_jit_build = compilation.jit(build, static_argnums=0)


def _cut_to(spec: NeighborSpec, nbrs: Neighbors) -> Neighbors:
    """The lists of a build that did not overflow, cut or padded (host side) to ``spec``'s
    capacities, which hold every entry: what a build with ``spec`` gives (a list keeps its
    entries in order and pads after them, and the cell capacity changes neither), without a
    second compilation of the build (half of a small run's set-up time)."""

    def fit(a, size, fill):
        a = np.asarray(a)[:size]
        return jnp.asarray(np.concatenate([a, np.full(size - a.shape[0], fill, a.dtype)]))

    wp = tuple(None if w is None else (fit(w[0], cap, 0), fit(w[1], cap, -1))
               for w, cap in zip(nbrs.wall_pairs, spec.facet_capacity, strict=True))
    return replace(nbrs, pair_i=fit(nbrs.pair_i, spec.pair_capacity, 0),
                   pair_j=fit(nbrs.pair_j, spec.pair_capacity, 0), wall_pairs=wp)


def _sized(spec: NeighborSpec, nbrs: Neighbors, factor: float) -> NeighborSpec:
    def cap(count, slack):
        return int(math.ceil(int(count) * factor)) + slack

    facets = tuple(0 if c == 0 else max(cap(m, 8), 8)
                   for c, m in zip(spec.facet_capacity, nbrs.max_facets, strict=True))
    return replace(spec, cell_capacity=max(cap(nbrs.max_occupancy, 1), 2),
                   pair_capacity=max(cap(nbrs.max_pairs, 16), 16), facet_capacity=facets,
                   contact_capacity=max(cap(nbrs.max_contacts, 16), 16))


#: a wall's list is cut (:func:`shrink`) to at least this many times its entries: the spheres
#: near a stirred bed's walls come and go more than its pairs (the bowl's side wall held 19 %
#: more 0.1 s after a cut to 1.15x: an overflow, a redone chunk and a compilation), and the
#: wall lists are short beside the pair list (the bowl's three: ~500 entries, 5600 pairs)
WALL_ROOM = 1.5


def shrink(spec: NeighborSpec, nbrs: Neighbors, factor: float) -> NeighborSpec:
    """Capacities ``factor`` times the counts of ``nbrs`` (a wall's list: at least
    :data:`WALL_ROOM` times) where that is below ``spec``'s (never larger)."""
    new = _sized(spec, nbrs, factor)
    walls = _sized(spec, nbrs, max(factor, WALL_ROOM))
    return _worth(replace(
        spec, cell_capacity=min(spec.cell_capacity, new.cell_capacity),
        pair_capacity=min(spec.pair_capacity, new.pair_capacity),
        facet_capacity=tuple(min(a, b) for a, b in zip(
            spec.facet_capacity, walls.facet_capacity, strict=True)),
        contact_capacity=min(contact_slots(spec), new.contact_capacity)))


def grow(spec: NeighborSpec, nbrs: Neighbors, factor: float = 1.5,
         max_pair_capacity: int | None = None, compacting: bool = False) -> NeighborSpec:
    """Capacities for a redo after an overflow: at least ``factor`` times the largest counts
    seen (and never smaller than now). Raises InputError if ``max_pair_capacity`` is exceeded.

    ``compacting``: the packing is still settling, so listed and touching pairs grow together;
    an enlarged pair list then gets as many touching-pair slots as still pay (just under
    CONTACT_WORTH of its pairs: :func:`settling_slots`), or none (the law on every listed
    pair) where the touching pairs already need more, instead of slots grown by their own
    count, which the settling bowl overflowed again a few chunks later (each time a redone
    chunk and a compilation). Its settled bed touched 0.54 of the enlarged list's slots;
    :func:`shrink` (a refit) cuts the slots to what a stirred bed needs."""
    grown = _sized(spec, nbrs, factor)
    new = replace(spec,
                  cell_capacity=max(spec.cell_capacity, grown.cell_capacity,
                                    spec.cell_capacity + 1 if int(nbrs.max_occupancy)
                                    > spec.cell_capacity else 0),
                  pair_capacity=max(spec.pair_capacity, grown.pair_capacity),
                  facet_capacity=tuple(max(a, b) for a, b in
                                       zip(spec.facet_capacity, grown.facet_capacity,
                                           strict=True)),
                  contact_capacity=max(contact_slots(spec), grown.contact_capacity))
    if int(nbrs.max_occupancy) > spec.cell_capacity:
        # the pair count was truncated by the cell overflow: do not trust it, leave room
        new = replace(new, pair_capacity=max(new.pair_capacity,
                                             int(spec.pair_capacity * factor)))
    if compacting and new.pair_capacity > spec.pair_capacity:
        new = replace(new, contact_capacity=max(new.contact_capacity,
                                                settling_slots(new.pair_capacity)))
    if max_pair_capacity is not None and new.pair_capacity > max_pair_capacity:
        raise InputError(f"the pair list needs {new.pair_capacity} entries, more than "
                         f"max_pair_capacity = {max_pair_capacity}")
    return _worth(new)


def _fit_lists(spec: NeighborSpec, nbrs: Neighbors, state, fit):
    """``nbrs`` and the springs of ``state`` with every list array (pairs, wall entries, their
    springs) passed through ``fit(array, capacity, fill)``, its capacity that of ``spec``."""
    p = spec.pair_capacity
    wp, ms = [], []
    hist = state.listed_spring or (None,) * len(nbrs.wall_pairs)
    for w, cap, h in zip(nbrs.wall_pairs, spec.facet_capacity or (0,) * len(nbrs.wall_pairs),
                         hist, strict=True):
        if w is None:
            wp.append(None)
            ms.append(h)
        else:
            wp.append((fit(w[0], cap, 0), fit(w[1], cap, -1)))
            ms.append(fit(h, cap, 0.0))
    nbrs = replace(nbrs, pair_i=fit(nbrs.pair_i, p, 0), pair_j=fit(nbrs.pair_j, p, 0),
                   wall_pairs=tuple(wp))
    return nbrs, replace(state, pair_spring=fit(state.pair_spring, p, 0.0),
                         listed_spring=tuple(ms))


def resize(spec: NeighborSpec, nbrs: Neighbors, state):
    """Re-pad lists and springs to ``spec``'s (larger) capacities, keeping every entry and the
    reference positions (so the next rebuild happens when it would have anyway)."""

    def pad(a, size, fill):
        extra = size - a.shape[0]
        if extra < 0:
            raise ValueError("resize only grows lists")
        return jnp.concatenate([a, jnp.full((extra,) + a.shape[1:], fill, a.dtype)])

    nbrs, state = _fit_lists(spec, nbrs, state, pad)
    return replace(nbrs, overflow=jnp.asarray(False)), state


def census(spec: NeighborSpec, nbrs: Neighbors, position, radius) -> Neighbors:
    """``nbrs`` with its counters set to what the lists hold now (host side, NumPy; any
    leading batch axes): the largest cell occupancy at ``position``, the listed pairs and wall
    entries, the listed pairs that touch. What :func:`shrink` needs to cut lists to their
    present size, without compiling a build (a bowl's refit compiled two programs, ~11 s on a
    CPU core)."""
    grid = spec.grid
    x = np.asarray(position, dtype=float)
    r = np.asarray(radius, dtype=float)
    i, j = np.asarray(nbrs.pair_i), np.asarray(nbrs.pair_j)
    lead = i.shape[:-1]
    xs = x.reshape((-1,) + x.shape[-2:])
    rs = np.broadcast_to(r, lead + r.shape[-1:]).reshape(-1, r.shape[-1])
    ii, jj = i.reshape(-1, i.shape[-1]), j.reshape(-1, j.shape[-1])
    shape = np.asarray(grid.shape)
    occupancy, touching = [], []
    for xm, rm, im, jm in zip(xs, rs, ii, jj, strict=True):
        ijk = np.clip(np.floor((xm - np.asarray(grid.lo)) / grid.cell).astype(np.int64), 0,
                      shape - 1)
        cid = ijk[:, 0] + shape[0] * (ijk[:, 1] + shape[1] * ijk[:, 2])
        occupancy.append(np.bincount(cid).max())
        d = xm[im] - xm[jm]
        reach = rm[im] + rm[jm]
        touching.append(np.sum((im != jm) & (np.sum(d * d, -1) < reach * reach)))

    def per_member(values):  # one count per member (a scalar: the same for all)
        a = np.asarray(values, np.int32)
        return jnp.asarray(a.reshape(lead) if a.size == math.prod(lead) else
                           np.broadcast_to(a, lead))

    facets = tuple(per_member(0 if w is None else np.sum(np.asarray(w[1]) >= 0, axis=-1))
                   for w in nbrs.wall_pairs)
    return replace(nbrs, max_occupancy=per_member(occupancy),
                   max_pairs=per_member(np.sum(i != j, axis=-1)), max_facets=facets,
                   max_contacts=per_member(touching))


def cut(spec: NeighborSpec, nbrs: Neighbors, state):
    """Lists and springs cut to ``spec``'s (smaller) capacities, host side (any leading batch
    axes): a list keeps its entries first and its padding after them, so cutting padding
    keeps every entry, its spring and the reference positions (the run goes on as if uncut).
    ValueError if an entry would be cut."""
    i, j = np.asarray(nbrs.pair_i), np.asarray(nbrs.pair_j)
    p = spec.pair_capacity
    if p > i.shape[-1] or np.any(i[..., p:] != j[..., p:]):
        raise ValueError("cut would drop listed pairs")
    for w, cap in zip(nbrs.wall_pairs, spec.facet_capacity or (0,) * len(nbrs.wall_pairs),
                      strict=True):
        tri = None if w is None else np.asarray(w[1])
        if tri is not None and (cap > tri.shape[-1] or np.any(tri[..., cap:] >= 0)):
            raise ValueError("cut would drop wall contacts")

    def take(a, size, _fill):  # the first ``size`` slots along the list axis
        return jnp.asarray(np.asarray(a)[(Ellipsis, slice(0, size)) + (slice(None),) *
                                         (np.ndim(a) - i.ndim)])

    return _fit_lists(spec, nbrs, state, take)


def rebuild_into(spec: NeighborSpec, nbrs: Neighbors, state, params, live=None):
    """Fresh lists with ``spec``'s capacities at the state's positions, springs carried over
    (for a start list that itself overflowed, so that re-padding it would not be enough;
    ``live``: see :func:`build`). Jittable (``spec`` static); jit it, as diffdem.engine does:
    op by op it is slow."""
    new = build(spec, state.position, params.radius, tuple(params.walls), state.time, live)
    ps, ms = _remap_state(nbrs, new, state.pair_spring, state.listed_spring)
    new = replace(new, builds=nbrs.builds + 1)
    return new, replace(state, pair_spring=ps, listed_spring=ms)


def empty_history(spec: NeighborSpec, state):
    """State with zero springs sized for ``spec``: pairs, and the contact list of each listed
    wall (whose per-sphere springs are then dropped: None)."""
    caps = spec.facet_capacity
    ms = tuple(None if c == 0 else jnp.zeros((c, 3)) for c in caps)
    ws = tuple(None if c else s for c, s in zip(caps, state.wall_spring or (None,) * len(caps),
                                                 strict=True))
    return replace(state, pair_spring=jnp.zeros((spec.pair_capacity, 3)), listed_spring=ms,
                   wall_spring=ws)


def brute_force_pairs(position, radius, skin: float, tree: bool = False) -> set:
    """All (i, j), i < j, with |x_i - x_j| < r_i + r_j + skin (numpy O(N^2), or a scipy k-d
    tree with ``tree=True``): the reference for tests and the pair count of :func:`allocate`."""
    x = np.asarray(position, dtype=float)
    r = np.asarray(radius, dtype=float)
    if tree:
        from scipy.spatial import cKDTree

        cand = cKDTree(x).query_pairs(2 * float(r.max()) + skin, output_type="ndarray")
        if len(cand) == 0:
            return set()
        i, j = cand[:, 0], cand[:, 1]
        keep = np.linalg.norm(x[i] - x[j], axis=1) < r[i] + r[j] + skin
        i, j = np.minimum(i, j)[keep], np.maximum(i, j)[keep]
        return set(zip(i.tolist(), j.tolist(), strict=True))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    i, j = np.nonzero(np.triu(d < r[:, None] + r[None] + skin, k=1))
    return set(zip(i.tolist(), j.tolist(), strict=True))


def pair_set(nbrs: Neighbors) -> set:
    i, j = np.asarray(nbrs.pair_i), np.asarray(nbrs.pair_j)
    ok = i != j
    return set(zip(i[ok].tolist(), j[ok].tolist(), strict=True))
