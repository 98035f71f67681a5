"""Cell list / Verlet lists against brute force, history across rebuilds, overflow flags."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import engine
from diffdem import neighbors as nb
from diffdem.errors import InputError
from diffdem.integrate import Model, Params, initial_state, make_layout, rollout
from diffdem.walls import Cylinder, Plane


def _packing(n, seed, box=0.03, rmin=0.8e-3, rmax=2.4e-3):
    """Random polydisperse spheres (overlaps allowed: only the geometry is tested)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0, box, (n, 3)), rng.uniform(rmin, rmax, n)


@pytest.mark.parametrize("seed,skin", [(0, 2e-4), (2, 3e-3)])
def test_pair_list_equals_brute_force(seed, skin):
    x, r = _packing(500, seed)
    spec, nbrs = nb.allocate(x, r, skin=skin)
    assert not nb.did_overflow(nbrs)
    assert nb.pair_set(nbrs) == nb.brute_force_pairs(x, r, skin)


def test_allocated_lists_are_those_a_build_with_their_capacities_gives():
    """allocate cuts the lists of its sizing build to the capacities it fixes (no second
    build): the same arrays, padding included, as building with those capacities."""
    x, r = _packing(300, 6)
    walls = (Plane.make(), Cylinder.make(0.02, center=(0.015, 0.015, 0.0), inside=True))
    for factor in (1.0, 4.0):  # capacities below and above the sizing build's
        spec, nbrs = nb.allocate(x, r, walls, skin=3e-4, capacity_factor=factor)
        fresh = nb._jit_build(spec, jnp.asarray(x), jnp.asarray(r), walls)
        for a, b in zip(jax.tree.leaves(nbrs), jax.tree.leaves(fresh), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_pair_list_at_domain_edges_and_outside():
    # particles on and beyond the grid boundary (clamped into border cells) and in its corners
    x, r = _packing(400, 3)
    corners = np.array([[0, 0, 0], [0.03, 0.03, 0.03], [0.03, 0, 0.03], [0.0301, 0, 0]])
    x = np.concatenate([x, corners, corners + 1e-3])
    r = np.concatenate([r, np.full(8, 2e-3)])
    domain = ((0.004, 0.004, 0.004), (0.026, 0.026, 0.026))  # smaller than the packing
    spec, nbrs = nb.allocate(x, r, skin=5e-4, domain=domain)
    hi = np.asarray(spec.grid.lo) + spec.grid.cell * np.asarray(spec.grid.shape)
    assert (x < np.asarray(spec.grid.lo)).any() and (x > hi).any()  # some lie outside
    assert not nb.did_overflow(nbrs)
    assert nb.pair_set(nbrs) == nb.brute_force_pairs(x, r, 5e-4)
    # exactly on cell faces
    g = spec.grid
    xf = np.asarray(g.lo) + g.cell * np.array([[1, 1, 1], [1, 1, 2], [2, 2, 2]], float)
    xf = np.concatenate([xf, xf + [[0, 0, 2 * 2e-3 + 4e-4]]])
    spec2, n2 = nb.allocate(xf, np.full(len(xf), 2e-3), skin=5e-4)
    assert nb.pair_set(n2) == nb.brute_force_pairs(xf, np.full(len(xf), 2e-3), 5e-4)


def test_update_rebuilds_only_past_half_skin_and_stays_exact():
    x, r = _packing(300, 4)
    skin = 1e-3
    spec, nbrs = nb.allocate(x, r, skin=skin, capacity_factor=3.0)
    params = Params(jnp.asarray(r), jnp.ones(1), jnp.zeros(1), jnp.ones(1), jnp.ones((1, 1)),
                    jnp.ones((1, 1)), jnp.zeros(3))
    state = nb.empty_history(spec, initial_state(x))
    upd = jax.jit(nb.update, static_argnums=0)
    rng = np.random.default_rng(5)
    direction = rng.normal(size=x.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    n1, _ = upd(spec, nbrs, replace(state, position=jnp.asarray(x + 0.49 * skin * direction)),
                params)
    assert int(n1.builds) == 1  # nobody moved more than skin / 2
    # the old list still contains every pair now within r_i + r_j (Verlet guarantee)
    assert nb.brute_force_pairs(x + 0.49 * skin * direction, r, 0.0) <= nb.pair_set(n1)
    x2 = x + 0.6 * skin * direction
    n2, _ = upd(spec, nbrs, replace(state, position=jnp.asarray(x2)), params)
    assert int(n2.builds) == 2
    assert nb.pair_set(n2) == nb.brute_force_pairs(x2, r, skin)


def test_remap_history_follows_pairs_not_slots():
    rng = np.random.default_rng(0)
    n = 50
    pairs = sorted({tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(120)})
    old = np.array(pairs, dtype=np.int32)
    vals = rng.normal(size=(len(old), 3))
    keep = rng.random(len(old)) < 0.7
    fresh = np.array([(a, b) for a in range(n) for b in range(a + 1, n)
                      if (a, b) not in set(pairs)][:30], dtype=np.int32)
    new = np.concatenate([old[keep], fresh])
    perm = rng.permutation(len(new))
    new = new[perm]
    pad_old, pad_new = 10, 7
    oa = np.concatenate([old[:, 0], np.zeros(pad_old, np.int32)])
    ob = np.concatenate([old[:, 1], np.zeros(pad_old, np.int32)])
    na = np.concatenate([new[:, 0], np.zeros(pad_new, np.int32)])
    nb_ = np.concatenate([new[:, 1], np.zeros(pad_new, np.int32)])
    v = np.concatenate([vals, np.full((pad_old, 3), 9.0)])
    out = np.asarray(nb.remap_history(jnp.asarray(oa), jnp.asarray(ob), jnp.asarray(oa != ob),
                                      jnp.asarray(v), jnp.asarray(na), jnp.asarray(nb_),
                                      jnp.asarray(na != nb_)))
    lookup = {p: vals[k] for k, p in enumerate(pairs)}
    for k, (a, b) in enumerate(new):
        key = (int(a), int(b))
        np.testing.assert_array_equal(out[k], lookup[key] if key in lookup else 0.0)
    np.testing.assert_array_equal(out[len(new):], 0.0)  # padding carries nothing
    # differentiable in the values
    g = jax.grad(lambda vv: jnp.sum(nb.remap_history(
        jnp.asarray(oa), jnp.asarray(ob), jnp.asarray(oa != ob), vv, jnp.asarray(na),
        jnp.asarray(nb_), jnp.asarray(na != nb_))))(jnp.asarray(v))
    assert float(jnp.sum(g)) == 3 * int(keep.sum())


def _cup(n_side=3, layers=5, seed=0, gravity=(0.0, 0.0, -9.81)):
    """Spheres stacked almost touching in a cylindrical cup (floor plane + inner cylinder)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side), np.arange(layers),
                             indexing="ij"), -1).reshape(-1, 3)
    r = rng.uniform(2.8e-3, 3.0e-3, len(g))
    x = (g - [(n_side - 1) / 2, (n_side - 1) / 2, 0]) * 6.1e-3 + [0, 0, 3.02e-3]
    x = x + rng.uniform(-5e-5, 5e-5, x.shape)
    walls = (Plane.make(), Cylinder.make(0.0125, inside=True))
    params = Params(jnp.asarray(r), jnp.array([7.7e8, 2.1e9]), jnp.array([0.19, 0.3]),
                    jnp.array([2656.0, 7610.0]), jnp.array([[0.86, 0.68], [0.68, 0.68]]),
                    jnp.array([[0.34, 0.28], [0.28, 0.28]]), jnp.asarray(gravity), walls)
    return x, params


def test_history_through_rebuilds_equals_all_pairs_reference():
    """A settling cup with a tiny skin rebuilds the lists at almost every step; positions and
    every pair spring stay equal to the all-pairs integrator (no lists, fixed slots)."""
    x, params = _cup(gravity=(2.0, 0.0, -9.81))
    n = len(x)
    model = Model(dt=4e-6)
    run = engine.setup(x, params, np.zeros(n, int), [1, 1], model, skin=1e-9)
    run, rec = engine.simulate(run, params, 15, 200, chunk_records=5)
    s_nl, n_nl = run.state, run.nbrs
    assert int(n_nl.builds) > 2000  # rebuilt at most steps
    layout = make_layout(np.zeros(n, int), [1, 1])
    s0 = initial_state(x, n_pairs=len(layout.pair_i), n_walls=2)
    s_ref, _ = jax.jit(rollout, static_argnums=(3, 4, 5))(s0, params, layout, model, 15, 200)
    np.testing.assert_allclose(np.asarray(s_nl.position), np.asarray(s_ref.position), rtol=0,
                               atol=1e-12)
    ref = {(int(a), int(b)): np.asarray(s_ref.pair_spring[k])
           for k, (a, b) in enumerate(zip(layout.pair_i, layout.pair_j, strict=True))}
    loaded = 0
    for k, (a, b) in enumerate(zip(np.asarray(n_nl.pair_i), np.asarray(n_nl.pair_j),
                                   strict=True)):
        if a == b:
            continue
        np.testing.assert_allclose(np.asarray(s_nl.pair_spring[k]),
                                   np.asarray(ref[(int(a), int(b))]), atol=1e-12)
        loaded += bool(np.linalg.norm(ref[(int(a), int(b))]) > 1e-4)
    assert loaded >= 2  # tangentially loaded contacts were carried


def test_overflow_detected_and_recovered_equal_to_ample_capacity():
    """Lists exactly full at the start overflow as the bed settles; the engine redoes the chunk
    with more room. The result (two chunks, redone) equals one chunk with ample capacity."""
    x, params = _cup(seed=1)
    n = len(x)
    model = Model(dt=4e-6)
    ample = engine.setup(x, params, np.zeros(n, int), [1, 1], model, skin=3e-4,
                         capacity_factor=4.0)
    end_a, rec_a = engine.simulate(ample, params, 8, 250, chunk_records=8)  # one chunk
    s_a = end_a.state
    small = engine.setup(x, params, np.zeros(n, int), [1, 1], model, skin=3e-4,
                         capacity_factor=1.0)
    # lists exactly full at the start: the settling bed needs more room during the run
    spec = replace(small.spec.lists, pair_capacity=int(small.nbrs.max_pairs),
                   cell_capacity=int(small.nbrs.max_occupancy))
    nbrs = nb._jit_build(spec, small.state.position, params.radius, params.walls, 0.0)
    assert not nb.did_overflow(nbrs)
    small = replace(small, spec=replace(small.spec, lists=spec), nbrs=nbrs,
                    state=nb.empty_history(spec, small.state))
    seen = []
    grown, rec_s = engine.simulate(small, params, 8, 250, chunk_records=4, progress=seen.append)
    s_s, n_s = grown.state, grown.nbrs
    assert seen[-1].redone >= 1 and not nb.did_overflow(n_s)  # detected and redone
    assert grown.spec.lists.pair_capacity > 4
    np.testing.assert_allclose(np.asarray(s_s.position), np.asarray(s_a.position), rtol=0,
                               atol=1e-13)
    np.testing.assert_allclose(rec_s.wall_force, rec_a.wall_force, rtol=1e-11, atol=1e-12)


def test_capacity_limit_that_cannot_be_met_is_an_input_error():
    x, params = _cup(seed=2)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], Model(dt=4e-6), skin=3e-4)
    lists = replace(sim.spec.lists, pair_capacity=3)
    sim = replace(sim, spec=replace(sim.spec, lists=lists))
    sim = replace(sim, state=nb.empty_history(lists, sim.state),
                  nbrs=replace(sim.nbrs, pair_i=sim.nbrs.pair_i[:3],
                               pair_j=sim.nbrs.pair_j[:3], overflow=jnp.asarray(True)))
    with pytest.raises(InputError, match="max_pair_capacity"):
        engine.simulate(sim, params, 1, 10, max_pair_capacity=10)


def test_bad_inputs_raise_one_clear_input_error():
    x, params = _cup(seed=3)
    n = len(x)
    model = Model(dt=4e-6)
    bad = x.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InputError, match="particle 4 has a non-finite position"):
        engine.setup(bad, params, np.zeros(n, int), [1, 1], model)
    close = x.copy()
    close[1] = close[0] + [0, 0, 0.9 * (params.radius[0] + params.radius[1])]
    with pytest.raises(InputError, match="particles 0 and 1 overlap"):
        engine.setup(close, params, np.zeros(n, int), [1, 1], model)
    low = x.copy()
    low[5, 2] = 0.5 * float(params.radius[5])  # a bottom-layer sphere
    with pytest.raises(InputError, match="particle 5 overlaps wall 0"):
        engine.setup(low, params, np.zeros(n, int), [1, 1], model)
    with pytest.raises(InputError, match="skin"):
        nb.allocate(x, params.radius, skin=-1.0)
    with pytest.raises(InputError, match="cells"):
        nb.allocate(x, params.radius, domain=((-1e3, -1e3, -1e3), (1e3, 1e3, 1e3)))


def _hex_layer(lo, hi, spacing, z):
    """Sphere centres of a close-packed layer at height ``z`` covering the square [lo, hi]^2."""
    rows = []
    for k, y in enumerate(np.arange(lo, hi, spacing * np.sqrt(3) / 2)):
        xs = np.arange(lo + (spacing / 2 if k % 2 else 0.0), hi, spacing)
        rows.append(np.stack([xs, np.full_like(xs, y), np.full_like(xs, z)], axis=1))
    return np.concatenate(rows)


def test_monolayer_bounds_a_close_packed_layer_on_a_wall_and_matches_its_area():
    """The room allocate gives an analytic wall: a close-packed layer over the surface the
    centres lie on. A real hexagonal layer resting on a plane, and one lifted by the skin, fit
    in it; the bound is the closed form for a plane and for the inside of a cylinder."""
    r, skin = 1e-3, 3e-4
    grid = nb.Grid((0.0, 0.0, -0.004), 2 * r + skin, (13, 13, 8))  # a 0.0299 m square floor
    side = 13 * (2 * r + skin)
    per_sphere = np.sqrt(3) / 2 * (4 * r**2 - skin**2)
    bound = nb.monolayer(Plane.make(), grid, r, skin)
    assert bound == pytest.approx(side**2 / per_sphere, rel=0.02)
    for spacing in (2 * r, np.sqrt(4 * r**2 - skin**2)):  # touching; as close as the skin allows
        layer = _hex_layer(r, side - r, spacing, r + 0.5 * skin)  # spheres within the square
        assert len(layer) <= bound
    # the inside of a bowl wall: centres on a cylinder of radius R - r - skin/2 (its outer
    # face is the other side, where a sphere has left the scene; over the rim, strays)
    R = 0.012
    wall = Cylinder.make(R, center=(side / 2, side / 2, 0.0), lower=-0.004, upper=0.0104,
                         inside=True)
    expected = 2 * np.pi * (R - r - skin / 2) * 0.0144 / per_sphere
    assert nb.monolayer(wall, grid, r, skin) == pytest.approx(expected, rel=0.05)
    # a skin of a diameter or more lets spheres stack within it: no layer bounds the list
    assert nb.monolayer(Plane.make(), grid, r, 2 * r) > 10**9


def test_a_layer_landing_on_a_floor_fits_the_list_allocated_before_it_landed():
    """A close-packed layer held above a floor, out of the skin: allocated for settling, the
    floor's list gets room for a layer over all of it (capped at the sphere count), not 1.5 x
    the spheres within the skin now (none), so the same layer at rest on the floor fits it."""
    r, skin = 1e-3, 3e-4
    layer = _hex_layer(0.0, 0.02, 2 * r, r + 3 * skin)
    radius = np.full(len(layer), r)
    walls = (Plane.make(),)
    plain, _ = nb.allocate(layer, radius, walls, skin=skin)
    assert plain.facet_capacity == (8,)  # 1.5 x none + 8: what a run that does not settle gets
    spec, nbrs = nb.allocate(layer, radius, walls, skin=skin, settling=True)
    assert int(nbrs.max_facets[0]) == 0
    bound = nb.monolayer(walls[0], spec.grid, r, skin)
    assert spec.facet_capacity[0] == min(len(layer), bound + 8)
    landed = layer - [0.0, 0.0, 3 * skin]
    out = nb._jit_build(spec, jnp.asarray(landed), jnp.asarray(radius), walls)
    assert int(out.max_facets[0]) == len(layer) and not nb.did_overflow(out)


@pytest.mark.parametrize("cells", [1, 15])
def test_a_layer_landing_on_a_mesh_floor_fits_the_list_allocated_before_it_landed(cells):
    """The same for a mesh floor, whose list holds (sphere, triangle) entries: allocated for
    settling it gets room for a layer over the mesh times the triangles each sphere of it
    lists (mesh_monolayer), so the layer at rest fits; the finer the cut, the more entries
    each sphere lists and the larger the estimate; only the mesh inside the packing's box
    counts."""
    from diffdem.mesh import rectangle

    r, skin = 1e-3, 3e-4
    layer = _hex_layer(0.0, 0.02, 2 * r, r + 3 * skin)
    radius = np.full(len(layer), r)
    floor = rectangle((-0.002, -0.002), (0.022, 0.022), cells, cells)
    spec, nbrs = nb.allocate(layer, radius, (floor,), skin=skin, settling=True)
    assert int(nbrs.max_facets[0]) == 0
    landed = layer - [0.0, 0.0, 3 * skin]
    out = nb._jit_build(spec, jnp.asarray(landed), jnp.asarray(radius), (floor,))
    assert not nb.did_overflow(out)
    needed = int(out.max_facets[0])
    assert needed >= len(layer)  # every sphere lists at least the triangle under it
    assert spec.facet_capacity[0] <= 2 * needed + 8  # room, not every sphere times every cell
    grid = spec.mesh_grids[0]
    whole = nb.mesh_monolayer(floor, grid, r, skin)
    half = nb.mesh_monolayer(floor, grid, r, skin, ((-1.0, -1.0, -1.0), (0.01, 1.0, 1.0)))
    assert half == pytest.approx(whole * 12 / 24, rel=0.1)
    coarse = rectangle((-0.002, -0.002), (0.022, 0.022), 1, 1)
    spec_c, _ = nb.allocate(layer, radius, (coarse,), skin=skin, settling=True)
    if cells > 1:
        assert whole > 1.5 * nb.mesh_monolayer(coarse, spec_c.mesh_grids[0], r, skin)


def test_a_compacting_bed_whose_pair_list_grows_gets_the_most_touching_slots_that_pay():
    """While a packing settles (compacting), an enlarged pair list gets touching-pair slots
    just under CONTACT_WORTH of its pairs (room for the bed at rest) rather than slots grown
    by their own count, or none (the law on every listed pair) where the touching pairs need
    more; otherwise, and when only the slots overflow, they grow by the factor."""
    spec = nb.NeighborSpec(1e-4, nb.Grid((0.0, 0.0, 0.0), 1.0, (1, 1, 1)), 4, 1000, (None,),
                           (50,), 300)
    seen = nb.Neighbors(None, None, (None,), None, (None,), True, 1, 3, 1200, (40,), 350)
    grown = nb.grow(spec, seen, 1.5, compacting=True)
    assert grown.pair_capacity == 1816  # 1.5 x 1200 + 16
    assert grown.contact_capacity == 1089 == nb.settling_slots(1816)  # ceil(0.6 x 1816) - 1
    assert nb._worth(grown).contact_capacity == 1089  # kept: under CONTACT_WORTH
    crowded = replace(seen, max_contacts=800)  # 1.5 x 800 + 16 = 1216 slots: no longer pays
    assert nb.grow(spec, crowded, 1.5, compacting=True).contact_capacity == 0
    assert nb.grow(spec, seen, 1.5).contact_capacity == 541  # 1.5 x 350 + 16
    slots_only = replace(seen, max_pairs=600)
    assert nb.grow(spec, slots_only, 1.5, compacting=True).contact_capacity == 541
