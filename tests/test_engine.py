"""Chunked rollouts: chunking and restarts do not change results; gradients vs finite
differences through a multi-particle collision with list rebuilds; the pure rollout under a
fixed spec differentiated and vmapped, with the overflow of one batch member caught."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import engine, integrate
from diffdem import neighbors as nb
from diffdem.errors import SimulationError
from diffdem.integrate import Model, Params
from diffdem.materials import Material
from diffdem.walls import Cylinder, Moving, Plane, SolidCylinder, Translation

R = 3e-3
#: the paper's ceramic and steel softened x0.01 (a larger time step)
SOFT = (Material(7.7e8, 0.19, 2656.0, name="ceramic"), Material(2.1e9, 0.3, 7610.0, name="steel"))


def _scene(n=10, seed=0, walls=None, gap=8e-6, speed=0.3):
    """n spheres in a loose cluster, each aimed at the cluster centre, just above a floor."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.998, 1.002, n) * R
    g = np.stack(np.meshgrid(np.arange(3), np.arange(2), np.arange(2), indexing="ij"),
                 -1).reshape(-1, 3)
    g = g[rng.permutation(len(g))[:n]]
    x = (g - [1, 0.5, 0]) * (2 * r.max() + gap) + [0, 0, r.max() + 2e-5]
    x = x + rng.uniform(-3e-6, 3e-6, x.shape)
    v = -speed * (x - x.mean(0)) / np.linalg.norm(x - x.mean(0), axis=1, keepdims=True)
    walls = (Plane.make(), Cylinder.make(0.02, inside=True)) if walls is None else walls
    params = Params.of(r, SOFT, [[0.86, 0.68], [0.68, 0.68]], [[0.34, 0.28], [0.28, 0.28]],
                       walls=walls)
    return x, v, params


@pytest.mark.slow  # ~15 s; chunking invariance is also covered by the fast overflow test
def test_chunking_and_restart_do_not_change_the_result():
    sim, params = _chunk_scene()
    end1, r1 = engine.simulate(sim, params, 12, 50, chunk_records=12)
    s1, n1 = end1.state, end1.nbrs
    saved = {}

    def save(run, rec):
        if len(saved) == 0:
            saved["run"] = run

    end2, r2 = engine.simulate(sim, params, 12, 50, chunk_records=4, on_chunk=save)
    s2, n2 = end2.state, end2.nbrs
    assert int(n1.builds) > 3
    np.testing.assert_array_equal(np.asarray(s2.position), np.asarray(s1.position))
    # (a chunk that overflowed may have been regrown to another capacity: compare by pair)
    def springs(s, n):
        i, j = np.asarray(n.pair_i), np.asarray(n.pair_j)
        return {(a, b): tuple(np.asarray(s.pair_spring)[k]) for k, (a, b) in
                enumerate(zip(i.tolist(), j.tolist(), strict=True)) if a != b}

    assert springs(s2, n2) == springs(s1, n1)
    np.testing.assert_array_equal(r2.wall_force_mean, r1.wall_force_mean)
    # restart from the state saved after the first chunk (4 records)
    end3, r3 = engine.simulate(saved["run"], params, 8, 50, chunk_records=4)
    np.testing.assert_array_equal(np.asarray(end3.state.position), np.asarray(s1.position))
    np.testing.assert_array_equal(r3.wall_torque, r1.wall_torque[4:])


def _chunk_scene():
    # the scene and chunk shape of the chunking test (shares its compiled chunk)
    x, v, params = _scene(12, seed=1)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], Model(dt=2e-6), velocity=v,
                       skin=2e-5)
    return sim, params


def test_changing_traced_parameters_does_not_recompile():
    sim, params = _chunk_scene()
    engine.simulate(sim, params, 4, 50, chunk_records=4)
    before = engine._rollout._cache_size()
    p2 = replace(params, youngs_modulus=params.youngs_modulus * 1.1,
                 friction=params.friction * 0.9, restitution=params.restitution * 0.95)
    engine.simulate(sim, p2, 4, 50, chunk_records=4)
    assert engine._rollout._cache_size() == before


def test_gradients_through_a_ten_sphere_collision_match_finite_differences():
    """240 steps of 10 colliding spheres with list rebuilds inside the differentiated run;
    d/d(e_cc, mu_cc, E_ceramic, x_0) of a smooth summary vs central differences."""
    x, v, params = _scene(10, seed=3)
    model = Model(dt=2e-6)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], model, velocity=v, skin=2e-5,
                       capacity_factor=3.0)
    weights = jnp.asarray(np.random.default_rng(4).normal(size=(10, 3)))

    def loss(e_cc, mu_cc, young, x0):
        p = replace(params, restitution=params.restitution.at[0, 0].set(e_cc),
                    friction=params.friction.at[0, 0].set(mu_cc),
                    youngs_modulus=params.youngs_modulus.at[0].set(young))
        s0 = replace(sim.state, position=sim.state.position.at[0, 0].add(x0))
        end, rec = engine.rollout(replace(sim, state=s0), p, 12, 20)
        s, nbrs = end.state, end.nbrs
        summary = jnp.sum(weights * s.velocity) + 1e-3 * jnp.sum(rec.wall_force_mean[:, 0, 2])
        return summary, (nbrs.builds, nbrs.overflow, s.pair_spring)

    args = (0.86, 0.34, 7.7e8, 0.0)
    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))
    (val, (builds, overflow, springs)), grads = vg(*args)
    assert not bool(overflow) and int(builds) >= 2

    def f(*a):  # the same compiled function gives the values (one compile, not two)
        return vg(*a)[0][0]

    # the summary is piecewise smooth (contacts start and end): each step stays inside one
    # piece. For e_cc a kink lies within 1e-4 of 0.86: central differences at h = 1e-4, 1e-5,
    # 1e-6, 1e-7 differ from the gradient by -117 %, -2.8 %, -2.8e-4, -2.2e-6, so h = 1e-7.
    steps = (1e-7, 1e-6, 7.7e8 * 1e-6, 1e-9)
    for k, h in enumerate(steps):
        up, dn = list(args), list(args)
        up[k] += h
        dn[k] -= h
        fd = (f(*up) - f(*dn)) / (2 * h)
        assert np.isfinite(float(grads[k]))
        assert float(grads[k]) == pytest.approx(float(fd), rel=2e-4, abs=1e-9 * abs(float(fd))
                                                + 1e-12), k
        assert abs(float(grads[k])) > 0, k


def test_overflowing_start_lists_are_rebuilt_not_trusted():
    sim, params = _chunk_scene()
    ref, _ = engine.simulate(sim, params, 4, 50, chunk_records=4)
    tight = replace(sim.spec.lists, pair_capacity=1)
    nbrs = nb._jit_build(tight, sim.state.position, params.radius, params.walls, 0.0)
    assert nb.did_overflow(nbrs) and int(nbrs.max_pairs) > 1
    start = nb.empty_history(tight, sim.state)
    grown, _ = engine.simulate(replace(sim, spec=replace(sim.spec, lists=tight), nbrs=nbrs,
                                       state=start), params, 4, 50, chunk_records=4)
    s, n2 = grown.state, grown.nbrs
    assert not nb.did_overflow(n2) and grown.spec.lists.pair_capacity >= int(nbrs.max_pairs)
    np.testing.assert_allclose(np.asarray(s.position), np.asarray(ref.state.position), rtol=0,
                               atol=1e-15)


def test_refit_cuts_padded_lists_without_changing_the_run():
    """Lists sized 3x the pairs (as a settling phase leaves them) refit mid-run to 1.15x:
    smaller capacities that still hold every pair and wall contact, and the same trajectory
    (the cut drops padding only: no rebuild, the same list entries in the same order)."""
    x, v, params = _scene(12, seed=1)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], Model(dt=2e-6), velocity=v,
                       skin=2e-5, capacity_factor=3.0)
    ref, _ = engine.simulate(sim, params, 4, 50, chunk_records=2)
    cut, _ = engine.simulate(sim, params, 4, 50, chunk_records=2, refit_at=2)
    before, after = sim.spec.lists, cut.spec.lists
    assert after.pair_capacity < before.pair_capacity
    assert all(a <= b for a, b in zip(after.facet_capacity, before.facet_capacity, strict=True))
    assert int(cut.nbrs.max_pairs) <= after.pair_capacity and not engine.overflowed(cut)
    assert int(cut.nbrs.builds) == int(ref.nbrs.builds)  # nothing rebuilt out of turn
    np.testing.assert_allclose(np.asarray(cut.state.position), np.asarray(ref.state.position),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(cut.state.velocity), np.asarray(ref.state.velocity),
                               rtol=1e-9, atol=1e-12)
    # a refit never grows: lists already tight stay as they are (the touching pairs, counted
    # now, may get fewer slots, never more)
    again = engine.refit(cut, params, 50.0)
    assert replace(again.spec.lists, contact_capacity=0) == replace(after, contact_capacity=0)
    assert nb.contact_slots(again.spec.lists) <= nb.contact_slots(after)
    # a cut that would drop an entry is refused
    with pytest.raises(ValueError, match="drop listed pairs"):
        nb.cut(replace(after, pair_capacity=int(cut.nbrs.max_pairs) - 1), cut.nbrs, cut.state)


def test_census_counts_what_a_fresh_build_counts():
    """The host census (what a refit sizes the lists by) against the counters of a build at
    the same positions, for one run and for a batch of two."""
    x, v, params = _scene(12, seed=1)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], Model(dt=2e-6), velocity=v,
                       skin=2e-5, capacity_factor=3.0)
    seen = set()
    for records in (2, 4):  # spheres in contact; later, spheres near the floor
        end, _ = engine.simulate(sim, params, records, 50, chunk_records=records)
        built = nb._jit_build(end.spec.lists, end.state.position, params.radius, params.walls,
                              end.state.time)
        counted = nb.census(end.spec.lists, built, end.state.position, params.radius)
        for name in ("max_occupancy", "max_pairs", "max_contacts"):
            assert int(getattr(counted, name)) == int(getattr(built, name)), name
        assert [int(a) for a in counted.max_facets] == [int(a) for a in built.max_facets]
        seen.update(name for name in ("max_contacts", "max_pairs") if getattr(built, name))
        seen.update("wall" for a in built.max_facets if int(a))
    assert seen == {"max_contacts", "max_pairs", "wall"}
    pair = engine.stack([built, built])
    both = nb.census(end.spec.lists, pair, np.stack([end.state.position] * 2), params.radius)
    assert np.asarray(both.max_pairs).tolist() == [int(built.max_pairs)] * 2


def test_a_shorter_last_chunk_runs_the_chunks_program():
    """10 records in chunks of 4 (4 + 4 + 2): one compiled program for all three chunks, and
    the same records and end state as one chunk of 10."""
    sim, params = _chunk_scene()
    whole, rw = engine.simulate(sim, params, 10, 20, chunk_records=10)
    before = engine._rollout._cache_size()
    parts, rp = engine.simulate(sim, params, 10, 20, chunk_records=4)
    assert engine._rollout._cache_size() == before + 1
    assert rp.time.shape == rw.time.shape == (10,)
    np.testing.assert_array_equal(rp.wall_force_mean, rw.wall_force_mean)
    np.testing.assert_array_equal(np.asarray(parts.state.position),
                                  np.asarray(whole.state.position))


def test_contact_law_on_the_touching_pairs_only_is_the_law_on_every_listed_pair():
    """The gathered contact law (NeighborSpec.contact_capacity) against the law on every
    listed pair, on a cluster that collides: too few slots for the touching pairs is an
    overflow that advance redoes with room, after which the trajectory is the same (the
    pairs that do not touch add exact zeros), and so is a gradient through it."""
    x, v, params = _scene(12, seed=1)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1], Model(dt=2e-6), velocity=v,
                       skin=2e-5)
    every = replace(sim.spec.lists, contact_capacity=0)
    assert sim.spec.lists.contact_capacity == 0  # chosen for 12 spheres: not worth it
    ref, _, _ = engine.advance(replace(sim, spec=replace(sim.spec, lists=every)), params, 4, 50)
    touching = int(ref.nbrs.max_contacts)  # the most over the chunk
    assert 4 < touching < every.pair_capacity
    tight = replace(sim, spec=replace(sim.spec, lists=replace(every, contact_capacity=4)))
    end, _, redone = engine.advance(tight, params, 4, 50)
    assert redone == 1 and not engine.overflowed(end)
    assert nb.contact_slots(end.spec.lists) > 4  # grown (for 12 spheres: to every pair)
    np.testing.assert_array_equal(np.asarray(end.state.position), np.asarray(ref.state.position))
    np.testing.assert_array_equal(np.asarray(end.state.spin), np.asarray(ref.state.spin))

    # the derivatives of one step's forces too, on a lattice of touching spheres whose lists
    # (skin R / 2) also hold the diagonal pairs, which do not touch
    g = (np.stack(np.meshgrid(np.arange(3), np.arange(2), np.arange(2), indexing="ij"), -1)
         .reshape(-1, 3) * 2 * R * 0.996 + [0, 0, R * 1.002])
    lat = engine.setup(g, replace(params, radius=jnp.full(12, R)), np.zeros(12, int), [1, 1],
                       Model(dt=2e-6), velocity=v, skin=0.5 * R)
    lists = lat.spec.lists
    n_touch = int(lat.nbrs.max_contacts)
    assert 0 < n_touch + 2 < lists.pair_capacity

    def forces(pos, e, contact_capacity):
        lay = nb.layout_with(lat.layout, lat.nbrs,
                             replace(lists, contact_capacity=contact_capacity))
        p = replace(params, radius=jnp.full(12, R), restitution=params.restitution.at[0, 0].set(e))
        f = integrate.compute_forces(replace(lat.state, position=pos), p, lay, Model(dt=2e-6))
        return f.force, f.pair_normal

    x0 = jnp.asarray(g)
    for cap in (0, n_touch + 2):
        got = jax.jit(jax.jacfwd(forces, argnums=(0, 1)), static_argnums=2)(x0, 0.86, cap)
        if cap == 0:
            want = got
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        assert np.any(np.asarray(b) != 0)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-9)


def test_listed_analytic_walls_give_the_forces_of_walls_that_see_every_sphere():
    """The engine lists the spheres within the skin of each analytic wall (a moving rod too,
    whose list goes stale in its own frame): the same trajectory and wall forces as evaluating
    every wall against every sphere, with rebuilds and a rod pushed into the cluster."""
    rod = Moving(SolidCylinder.make(0.003, 0.0, 0.02, center=(0.0121, 0.0, 0.0)),
                 Translation.make((-2.0, 0.0, 0.0)))
    x, v, params = _scene(10, seed=2, walls=(Plane.make(), Cylinder.make(0.02, inside=True),
                                             rod))
    runs = []
    for listed in (False, True):
        sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1, 1], Model(dt=2e-6),
                           velocity=v, skin=2e-5, list_walls=listed)
        assert (sim.spec.lists.facet_capacity == (0, 0, 0)) != listed
        end, rec = engine.simulate(sim, params, 8, 50, chunk_records=8)
        runs.append((end.state, end.nbrs, rec))
    (s0, n0, r0), (s1, n1, r1) = runs
    assert int(n1.builds) > 5 and np.abs(r1.wall_force_mean[:, 2]).max() > 1e-3  # rod hit
    assert all(w is not None for w in n1.wall_pairs) and not nb.did_overflow(n1)
    np.testing.assert_allclose(np.asarray(s1.position), np.asarray(s0.position), rtol=0,
                               atol=1e-14)
    np.testing.assert_allclose(r1.wall_force_mean, r0.wall_force_mean, rtol=1e-9,
                               atol=1e-9 * np.abs(r0.wall_force_mean).max())


def test_listed_walls_appended_to_the_pair_law_or_run_apart_give_the_same_forces(monkeypatch):
    """Where the pairs' law runs on more than forces.MERGE_MAX_SLOTS slots the listed analytic
    walls run their own law: the same forces, torques, springs and wall forces as appended."""
    from diffdem import forces, integrate

    rod = Moving(SolidCylinder.make(0.003, 0.0, 0.02, center=(0.0121, 0.0, 0.0)),
                 Translation.make((-2.0, 0.0, 0.0)))
    x, v, params = _scene(10, seed=2, walls=(Plane.make(), Cylinder.make(0.02, inside=True),
                                             rod))
    model = Model(dt=2e-6)
    sim = engine.setup(x, params, np.zeros(len(x), int), [1, 1, 1], model, velocity=v,
                       skin=2e-5, list_walls=True)
    end, _ = engine.simulate(sim, params, 4, 50, chunk_records=4)
    layout = nb.layout_with(end.layout, end.nbrs)
    assert forces.law_slots(layout.pair_i.shape[0], 0) <= forces.MERGE_MAX_SLOTS

    def evaluate():  # a new jitted function each time: its trace reads the bound afresh
        return jax.jit(lambda s: integrate.compute_forces(s, params, layout, model))(end.state)

    appended = evaluate()
    monkeypatch.setattr(forces, "MERGE_MAX_SLOTS", 0)
    apart = evaluate()
    assert np.abs(np.asarray(appended.wall_force)).max() > 0
    assert any(np.abs(np.asarray(s)).max() > 0 for s in appended.listed_spring)
    for a, b in zip(jax.tree_util.tree_leaves(appended), jax.tree_util.tree_leaves(apart),
                    strict=True):
        scale = max(np.abs(np.asarray(b)).max(), 1e-300)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale)


def _bounce(e_cs=0.68):
    """Sphere A (index 0) falls onto the floor at 0.3 m/s (no gravity); B and C rest above it,
    apart, just out of list range of A and of each other. The higher A rebounds (the larger
    e_cs), the sooner both pairs (A, B) and (A, C) enter the lists."""
    s, dz = 3.6e-3, 6.235e-3
    x = np.array([[0.0, 0.0, R + 5e-6], [-s, 0.0, R + 5e-6 + dz], [s, 0.0, R + 5e-6 + dz]])
    v = np.array([[0.0, 0.0, -0.3], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    params = Params.of(np.full(3, R), SOFT, [[0.86, e_cs], [e_cs, 0.68]],
                       [[0.34, 0.28], [0.28, 0.28]], gravity=(0.0, 0.0, 0.0),
                       walls=(Plane.make(),))
    # the floor against every sphere (list_walls=False): a smaller program, compiled faster
    run = engine.setup(x, params, np.zeros(3, int), [1], Model(dt=4e-6), velocity=v,
                       list_walls=False)
    return run, params


def _with_e_cs(params, e):
    return replace(params, restitution=params.restitution.at[0, 1].set(e).at[1, 0].set(e))


def test_pure_rollout_under_a_fixed_spec_is_differentiable():
    """d(final kinetic energy)/d(e_cs) through a bounce on the floor, the lists rebuilt inside
    the differentiated rollout, vs central finite differences and the rebound's e v0."""
    run, params = _bounce()

    def energy(e):
        end, rec = engine.rollout(run, _with_e_cs(params, e), 11, 50)
        ke = integrate.kinetic_energy(end.state, params, end.layout)
        return ke, (end.nbrs.overflow, end.nbrs.builds, rec.wall_force_mean)

    vg = jax.jit(jax.value_and_grad(energy, has_aux=True))
    (ke, (overflow, builds, wall)), g = vg(0.8)
    assert not bool(overflow) and int(builds) >= 2 and float(jnp.min(wall[:, 0, 2])) < 0
    m = float(integrate.particle_mass(params, run.layout)[0])
    assert float(ke) == pytest.approx(0.5 * m * (0.8 * 0.3) ** 2, rel=0.02)  # e v0 rebound
    h = 1e-6
    fd = (vg(0.8 + h)[0][0] - vg(0.8 - h)[0][0]) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)
    assert float(g) == pytest.approx(m * 0.8 * 0.3**2, rel=0.03)  # d(m (e v0)^2 / 2)/de


def test_vmapped_rollout_catches_the_overflow_of_one_member():
    """Three restitutions in one vmapped rollout whose pair list holds one pair: only the member
    that rebounds fastest brings two pairs into range. The pure rollout flags that member;
    advance redoes the whole batch with room, and every member then equals its own run."""
    run, params = _bounce()
    tight = replace(run.spec.lists, pair_capacity=1)
    small = engine._rebuilt(run, params, tight, False)
    es = (0.4, 0.6, 0.9)
    batch = engine.stack([_with_e_cs(params, e) for e in es])
    start = engine.broadcast(small, len(es))
    # engine._rollout_batched is jit(vmap(rollout)), the function advance runs (one compile)
    out, _ = engine._rollout_batched(start, batch, 11, 50, False, True)
    assert np.asarray(out.nbrs.overflow).tolist() == [False, False, True]
    assert engine.overflowed(out)  # any member
    with pytest.raises(SimulationError, match="overflow"):
        engine.advance(start, batch, 11, 50, batched=True, max_redo=0)
    end, rec, redone = engine.advance(start, batch, 11, 50, batched=True)
    assert redone == 1 and not engine.overflowed(end) and end.spec.lists.pair_capacity >= 2
    assert rec.wall_force_mean.shape == (3, 11, 1, 3)
    for k, e in enumerate(es):
        ref, ref_rec = engine.simulate(run, _with_e_cs(params, e), 11, 50)
        np.testing.assert_allclose(np.asarray(end.state.position[k]),
                                   np.asarray(ref.state.position), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(rec.wall_force_mean[k]), ref_rec.wall_force_mean,
                                   rtol=1e-12, atol=1e-12)


def test_vmapped_rollout_rebuilds_as_one_branch():
    """Under vmap a per-member rebuild decision turns the list update's ``cond`` into a select
    that builds the lists at every step (measured: 16x slower on a 300-sphere bowl). The
    batched rollout decides for the whole batch (a psum over its named axis): its program
    keeps a ``cond``, and the batch's build counts are one count for all."""
    run, params = _bounce()
    batch = engine.stack([_with_e_cs(params, e) for e in (0.4, 0.9)])
    start = engine.broadcast(run, 2)
    jaxpr = jax.make_jaxpr(lambda r, p: engine._rollout_batch(r, p, 11, 50, False, False)
                           )(start, batch)
    assert "cond[" in str(jaxpr)
    end, _rec, _ = engine.advance(start, batch, 11, 50, batched=True)
    builds = np.asarray(end.nbrs.builds)
    alone = [int(engine.advance(run, _with_e_cs(params, e), 11, 50)[0].nbrs.builds)
             for e in (0.4, 0.9)]
    assert builds[0] == builds[1] >= max(alone) >= 2


def _resting_layer(n_side=3):
    """A square layer of equal spheres, side by side in contact, resting on a floor."""
    g = np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij"),
                 -1).reshape(-1, 2)
    x = np.column_stack([g * 2 * R, np.full(len(g), R)])
    params = Params.of(np.full(len(x), R), SOFT, [[0.86, 0.68], [0.68, 0.68]],
                       [[0.34, 0.28], [0.28, 0.28]], walls=(Plane.make(),))
    return x, params


def test_automatic_refit_cuts_a_still_bed_only_where_it_pays(monkeypatch):
    """``simulate``'s default refit: lists with 3x room around a layer at rest are cut after
    the second chunk (the first with a chunk before it to compare) when the steps left make
    it pay (the bound lowered so that this small run
    qualifies), giving the trajectory of the uncut run; at the shipped bound, and on a bed
    whose contacts are still forming, they are not cut."""
    x, params = _resting_layer()
    sim = engine.setup(x, params, np.zeros(len(x), int), [1], Model(dt=2e-6), skin=2e-5,
                       capacity_factor=3.0)
    never, rec_never = engine.simulate(sim, params, 6, 50, chunk_records=2, refit_at=None)
    shipped, _ = engine.simulate(sim, params, 6, 50, chunk_records=2)
    assert shipped.spec.lists == sim.spec.lists  # 2700 particle-steps never pay a compilation
    monkeypatch.setattr(engine, "AUTO_REFIT_WORTH", 1.0)
    cut, rec_cut = engine.simulate(sim, params, 6, 50, chunk_records=2)
    assert cut.spec.lists.pair_capacity < sim.spec.lists.pair_capacity
    assert not engine.overflowed(cut)
    np.testing.assert_array_equal(np.asarray(cut.state.position),
                                  np.asarray(never.state.position))
    np.testing.assert_array_equal(rec_cut.wall_force_mean, rec_never.wall_force_mean)
    # the same spheres thrown together: the touching pairs grow over the first chunk
    v = -0.3 * (x - x.mean(0)) * [1, 1, 0] / R
    moving = engine.setup(x * [1.05, 1.05, 1], params, np.zeros(len(x), int), [1],
                          Model(dt=2e-6), velocity=v, skin=2e-5, capacity_factor=3.0)
    held = nb.census(moving.spec.lists, moving.nbrs, moving.state.position, params.radius)
    first, _, _ = engine.advance(moving, params, 2, 250)
    assert int(first.nbrs.max_contacts) > int(held.max_contacts)  # contacts formed
    assert not engine._auto_refit_due(first, held, 1.15, 10**12)
    assert engine._auto_refit_due(first, first.nbrs, 1.15, 10**12)  # had they held still
    with pytest.raises(ValueError, match="refit_at"):
        engine.simulate(sim, params, 2, 50, refit_at="sometimes")
