"""The general integrator: conservation laws, rigid-body friction results, history, gradients."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.errors import InputError
from diffdem.integrate import (
    Model,
    Params,
    initial_state,
    kinetic_energy,
    make_layout,
    particle_mass,
    rollout,
    step,
)
from diffdem.scales import check_time_step, rayleigh_time
from diffdem.walls import Plane

# materials: 0 ceramic, 1 steel (docs/model.md)
E, NU, RHO = jnp.array([77e9, 210e9]), jnp.array([0.19, 0.30]), jnp.array([2656.0, 7610.0])


def params(radius, e=0.68, mu=0.28, gravity=(0.0, 0.0, 0.0), walls=()):
    m = len(E)
    return Params(jnp.asarray(radius, dtype=float), E, NU, RHO, jnp.full((m, m), e),
                  jnp.full((m, m), mu), jnp.asarray(gravity, dtype=float), tuple(walls))


def floor():
    return Plane.make((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def sphere_on_floor(x, v, w=(0.0, 0.0, 0.0), **kw):
    p = params([3e-3], walls=(floor(),), **kw)
    layout = make_layout([0], wall_material=[1])
    s = initial_state([x], [v], [w], n_pairs=0, n_walls=1)
    return s, p, layout


def run(s, p, layout, model, n_steps, every=100):
    return jax.jit(rollout, static_argnums=(3, 4, 5))(s, p, layout, model, n_steps // every, every)


def test_pair_collision_conserves_linear_and_angular_momentum():
    p = params([3e-3, 2e-3], e=0.5, mu=0.4)
    layout = make_layout([0, 1])
    x = [[0.0, 0.0, 0.0], [4.6e-3, 1.5e-3, 0.5e-3]]
    v = [[0.3, 0.1, 0.0], [-0.5, 0.0, 0.2]]
    w = [[0.0, 50.0, 10.0], [-30.0, 0.0, 80.0]]
    s = initial_state(x, v, w, n_pairs=1)
    m = particle_mass(p, layout)
    inertia = 0.4 * m * p.radius**2

    def momenta(st):
        lin = jnp.sum(m[:, None] * st.velocity, 0)
        ang = jnp.sum(jnp.cross(st.position, m[:, None] * st.velocity)
                      + inertia[:, None] * st.spin, 0)
        return lin, ang

    final, snaps = run(s, p, layout, Model(dt=2e-8), 4000)
    assert float(jnp.max(jnp.abs(final.velocity - s.velocity))) > 0.1  # they did collide
    for a, b in zip(momenta(s), momenta(final), strict=True):
        # exact in exact arithmetic (forces equal and opposite at one point); rounding only
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0,
                                   atol=1e-10 * float(jnp.max(jnp.abs(a))))


@pytest.mark.parametrize("tension", ["allow", "clamp"])
def test_oblique_impact_in_gross_sliding_matches_rigid_body_result(tension):
    """dv_t = mu (1 + e) v_n, spin 5 dv_t / (2 r). With tension allowed the tensile end of the
    contact carries no friction (the cap is mu max(F_n, 0)), so the tangential impulse exceeds
    mu times the net normal impulse by the tensile impulse: ~1.2 % at e = 0.68."""
    vn, vt, mu, e, r = 0.5, 2.0, 0.28, 0.68, 3e-3
    s, p, layout = sphere_on_floor([0.0, 0.0, r + 1e-6], [vt, 0.0, -vn], mu=mu, e=e)
    final, _ = run(s, p, layout, Model(dt=5e-9, tension=tension), 10000)
    assert float(final.velocity[0, 2]) == pytest.approx(e * vn, rel=2e-3)
    dvt = vt - float(final.velocity[0, 0])
    rigid = mu * (1 + e) * vn
    if tension == "clamp":
        assert dvt == pytest.approx(rigid, rel=2e-3)
    else:
        assert 0.005 < dvt / rigid - 1 < 0.02
    assert float(final.spin[0, 1]) == pytest.approx(5 * dvt / (2 * r), rel=2e-3)


@pytest.mark.parametrize("tan_theta, rolls", [(0.5, True), (1.4, False)])
def test_sphere_on_incline_sticks_and_rolls_or_slides(tan_theta, rolls):
    """Tangential history: below tan(theta) = 3.5 mu the contact point sticks (pure rolling,
    a = 5/7 g sin); above it the sphere slides (a = g (sin - mu cos))."""
    mu, r, g = 0.34, 3e-3, 9.81
    th = np.arctan(tan_theta)
    gvec = (g * np.sin(th), 0.0, -g * np.cos(th))
    s, p, layout = sphere_on_floor([0.0, 0.0, r], [0.0, 0.0, 0.0], mu=mu, gravity=gvec)
    # start at the static overlap so the normal direction is nearly at rest
    from diffdem.contact import hertz_stiffness
    from diffdem.materials import effective_modulus
    kn = hertz_stiffness(effective_modulus(E[0], NU[0], E[1], NU[1]), r)
    m = float(particle_mass(p, layout)[0])
    delta = (m * g * np.cos(th) / float(kn)) ** (2 / 3)
    s = initial_state([[0.0, 0.0, r - delta]], [[0.0, 0.0, 0.0]], n_walls=1)
    final, snaps = run(s, p, layout, Model(dt=1e-7), 20000, every=1000)
    t = np.asarray(snaps.time)
    vx = np.asarray(snaps.velocity[:, 0, 0])
    a = np.polyfit(t[5:], vx[5:], 1)[0]
    slip = vx - r * np.asarray(snaps.spin[:, 0, 1])
    if rolls:
        assert a == pytest.approx(5 / 7 * g * np.sin(th), rel=1e-2)
        assert np.max(np.abs(slip[5:])) < 1e-3 * np.max(np.abs(vx))
    else:
        assert a == pytest.approx(g * (np.sin(th) - mu * np.cos(th)), rel=1e-2)
        assert slip[-1] > 0.2 * vx[-1]


def test_energy_is_conserved_over_many_bounces_when_elastic_and_frictionless():
    s, p, layout = sphere_on_floor([0.0, 0.0, 3e-3 + 2e-4], [0.0, 0.0, 0.0], e=1.0, mu=0.0,
                                   gravity=(0.0, 0.0, -9.81))
    m = particle_mass(p, layout)

    def energy(st):
        return kinetic_energy(st, p, layout) + m[0] * 9.81 * st.position[0, 2]

    final, snaps = run(s, p, layout, Model(dt=1e-7), 400000, every=4000)
    bounces = np.sum(np.diff(np.sign(np.asarray(snaps.velocity[:, 0, 2]))) > 0)
    assert bounces >= 3
    e0 = float(energy(s))
    assert abs(float(energy(final)) / e0 - 1) < 1e-4


@pytest.mark.parametrize("tension", ["clamp", "allow"])
def test_rollout_gradients_match_finite_differences_and_checkpointing(tension):
    """d/d(e, E, r) of the rebound height 60 us after an oblique impact (it depends on the
    restitution and the contact duration), through a scanned, checkpointed rollout.
    Tolerance 2e-4 relative with an FD step of 1e-5 of the value: the time-stepped result is
    only piecewise smooth (switches between stick and slip, clamp on/off fall between steps)."""
    layout = make_layout([0], wall_material=[1])
    model = Model(dt=1e-8, tension=tension)

    def height(e, young, radius, checkpoint=True):
        p = Params(jnp.array([radius]), jnp.array([young, 210e9]), NU, RHO,
                   jnp.full((2, 2), e), jnp.full((2, 2), 0.3), jnp.zeros(3), (floor(),))
        s = initial_state([[0.0, 0.0, radius]], [[0.1, 0.0, -0.4]], n_walls=1)
        final, _ = rollout(s, p, layout, model, 60, 100, checkpoint)
        return (final.position[0, 2] - radius) / 6e-5  # mean rebound speed, m/s

    x0 = (0.68, 77e9, 3e-3)
    grads = jax.jit(jax.grad(height, argnums=(0, 1, 2)))(*x0)
    grads_nockpt = jax.jit(jax.grad(lambda *a: height(*a, checkpoint=False),
                                    argnums=(0, 1, 2)))(*x0)
    f = jax.jit(height)
    for k in range(3):
        h = 1e-5 * x0[k]
        up = list(x0)
        dn = list(x0)
        up[k] += h
        dn[k] -= h
        fd = (f(*up) - f(*dn)) / (2 * h)
        assert np.isfinite(grads[k])
        assert float(grads[k]) == pytest.approx(float(fd), rel=2e-4)
        assert float(grads_nockpt[k]) == pytest.approx(float(grads[k]), rel=1e-10)


def test_gradient_is_finite_when_starting_exactly_at_contact_onset():
    layout = make_layout([0, 0], wall_material=[1])

    def loss(v):
        p = params([3e-3, 3e-3], walls=(floor(),))
        s = initial_state([[0.0, 0.0, 3e-3], [6e-3, 0.0, 3e-3]],
                          [[v, 0.0, 0.0], [0.0, 0.0, 0.0]], n_pairs=1, n_walls=1)
        final, _ = rollout(s, p, layout, Model(dt=1e-8), 10, 10)
        return jnp.sum(final.velocity**2) + jnp.sum(final.spin**2)

    g = jax.jit(jax.grad(loss))(0.0)
    assert np.isfinite(g)


def test_step_changes_no_shape_and_traced_params_do_not_recompile():
    s, p, layout = sphere_on_floor([0.0, 0.0, 3e-3 - 1e-6], [0.0, 0.0, 0.0])
    traces = []

    @jax.jit
    def one(p):
        traces.append(1)
        return step(s, p, layout, Model(dt=1e-8))[0]

    a = one(p)
    b = one(params([2.5e-3], e=0.3, mu=0.1, walls=(floor(),)))
    assert a.position.shape == s.position.shape and len(traces) == 1
    assert not np.allclose(np.asarray(a.velocity), np.asarray(b.velocity))


def test_time_step_helper_refuses_and_warns():
    t_r = float(rayleigh_time(3e-3, 2656.0, 77e9 / 2.38, 0.19))
    assert 1e-6 < t_r < 1e-5  # ~3 us for a 3 mm ceramic ball
    with pytest.raises(InputError, match="steps"):
        check_time_step(5e-6, 2.16e-5)
    with pytest.warns(UserWarning, match="steps per contact"):
        check_time_step(1e-6, 2.16e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_time_step(1e-7, 2.16e-5) == pytest.approx(216)


def test_restitution_converges_faster_than_first_order_with_full_step_damping():
    """Chung & Ooi test 3 (alumina on a rigid plane at 3.9 m/s) at 50/100/200/400 steps per
    contact. With the dashpots at the half-step velocity the error halves per doubling (first
    order: measured 8.5x from 50 to 400 steps); at v + a dt/2 it falls faster (measured 26x,
    order ~1.6; what is left is the t^(1/4) cusp of the Tsuji force at onset) and is 4x or
    more smaller from 100 steps on."""
    from diffdem.verification import literature as lit
    from diffdem.verification.impacts import Case, plan_steps, run_impacts

    es = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
    cases = [Case(lit.AL_OXIDE, lit.RIGID, (0.0025,), ((0, 0, -3.9),), ((0, 0, 0),), float(e),
                  0.0) for e in es]

    def worst(spc, how):
        dt, n = plan_steps(cases, "wall", spc, margin=2.5)
        res = run_impacts(cases, "wall", dt=dt, n_steps=n, tension="clamp", damping_velocity=how)
        return float(np.max(np.abs(res.velocity[:, 0, 2] / 3.9 - es)))

    full = {spc: worst(spc, "full-step") for spc in (50, 100, 200, 400)}
    half = {spc: worst(spc, "half-step") for spc in (100, 400)}
    assert full[50] / full[400] > 15  # first order would give 8
    assert all(full[a] > full[b] for a, b in ((50, 100), (100, 200), (200, 400)))
    assert full[100] * 4 < half[100] and full[400] * 4 < half[400]
    assert full[400] < 1e-4


def test_params_from_named_materials_match_the_arrays_and_refuse_bad_tables():
    from diffdem.materials import CERAMIC, STEEL, Material

    p = Params.of([1e-3, 2e-3], (CERAMIC, STEEL), [[0.86, 0.68], [0.68, 0.68]],
                  [[0.34, 0.28], [0.28, 0.28]])
    q = Params(jnp.array([1e-3, 2e-3]), jnp.array([77e9, 210e9]), jnp.array([0.19, 0.30]),
               jnp.array([2656.0, 7610.0]), jnp.array([[0.86, 0.68], [0.68, 0.68]]),
               jnp.array([[0.34, 0.28], [0.28, 0.28]]), jnp.array([0.0, 0.0, -9.81]))
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(InputError, match=r"restitution must be symmetric: entry \(0, 1\) is "
                       r"0.68 but \(1, 0\) is 0.7"):
        Params.of([1e-3], (CERAMIC, STEEL), [[0.86, 0.68], [0.7, 0.68]], [[0.3] * 2] * 2)
    with pytest.raises(InputError, match="friction must be a 2 x 2 table"):
        Params.of([1e-3], (CERAMIC, STEEL), [[0.86, 0.68], [0.68, 0.68]], [0.3, 0.3])
    with pytest.raises(InputError, match="material 'bad': poisson_ratio"):
        Params.of([1e-3], (Material(1e9, 0.6, 1.0, name="bad"),), [[0.5]], [[0.3]])
