"""Chunked rollouts: chunking and restarts do not change results; gradients vs finite
differences through a multi-particle collision with list rebuilds."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import engine
from diffdem import neighbors as nb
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
    s1, n1, r1, _ = engine.simulate(sim, params, 12, 50, chunk_records=12)
    saved = {}

    def save(state, nbrs, s):
        if len(saved) == 0:
            saved["state"], saved["nbrs"], saved["sim"] = state, nbrs, s

    s2, n2, r2, _ = engine.simulate(sim, params, 12, 50, chunk_records=4, on_chunk=save)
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
    s3, _, r3, _ = engine.simulate(saved["sim"], params, 8, 50, chunk_records=4,
                                   state=saved["state"], nbrs=saved["nbrs"])
    np.testing.assert_array_equal(np.asarray(s3.position), np.asarray(s1.position))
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
    before = engine._chunk._cache_size()
    p2 = replace(params, youngs_modulus=params.youngs_modulus * 1.1,
                 friction=params.friction * 0.9, restitution=params.restitution * 0.95)
    engine.simulate(sim, p2, 4, 50, chunk_records=4)
    assert engine._chunk._cache_size() == before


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
        s, nbrs, rec = engine.rollout(s0, sim.nbrs, p, sim.layout, model, sim.spec, 12, 20)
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
    ref, _, _, _ = engine.simulate(sim, params, 4, 50, chunk_records=4)
    tight = replace(sim.spec, pair_capacity=1)
    nbrs = nb._jit_build(tight, sim.state.position, params.radius, params.walls, 0.0)
    assert nb.did_overflow(nbrs) and int(nbrs.max_pairs) > 1
    start = nb.empty_history(tight, sim.state)
    s, n2, _, grown = engine.simulate(replace(sim, spec=tight, nbrs=nbrs, state=start), params,
                                      4, 50, chunk_records=4)
    assert not nb.did_overflow(n2) and grown.spec.pair_capacity >= int(nbrs.max_pairs)
    np.testing.assert_allclose(np.asarray(s.position), np.asarray(ref.position), rtol=0, atol=1e-15)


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
        assert (sim.spec.facet_capacity == (0, 0, 0)) != listed
        runs.append(engine.simulate(sim, params, 8, 50, chunk_records=8))
    (s0, n0, r0, _), (s1, n1, r1, _) = runs
    assert int(n1.builds) > 5 and np.abs(r1.wall_force_mean[:, 2]).max() > 1e-3  # rod hit
    assert all(w is not None for w in n1.wall_pairs) and not nb.did_overflow(n1)
    np.testing.assert_allclose(np.asarray(s1.position), np.asarray(s0.position), rtol=0,
                               atol=1e-14)
    np.testing.assert_allclose(r1.wall_force_mean, r0.wall_force_mean, rtol=1e-9,
                               atol=1e-9 * np.abs(r0.wall_force_mean).max())
