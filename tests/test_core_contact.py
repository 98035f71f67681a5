"""The contact law alone: gradient safety at onset, Coulomb cap, stiffness closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.contact import (
    PairProps,
    contact_force,
    normal_force,
    positive_pow,
    rotate_history,
    safe_norm,
    tangential_force,
)

PROPS = PairProps(e_eq=jnp.asarray(59.3e9), r_eq=jnp.asarray(3e-3), m_eq=jnp.asarray(3e-4),
                  kt_modulus=jnp.asarray(5e10), alpha=jnp.asarray(0.27), mu=jnp.asarray(0.3))


@pytest.mark.parametrize("delta", [-1e-6, 0.0, 1e-300, 1e-9])
def test_reverse_mode_is_finite_at_contact_onset_and_separation(delta):
    def total(d, vx):
        n = jnp.array([0.0, 0.0, 1.0])
        v_rel = jnp.array([vx, 0.0, -0.4])
        res = contact_force(d, n, v_rel, jnp.asarray(0.0), jnp.zeros(3), PROPS, 1e-7)
        return jnp.sum(res.force**2) + jnp.sum(res.spring)

    g = jax.grad(total, argnums=(0, 1))(jnp.asarray(delta), jnp.asarray(0.1))
    assert all(np.isfinite(float(x)) for x in g)
    assert np.isfinite(float(jax.grad(lambda x: positive_pow(x, 0.25))(0.0)))
    assert jax.grad(lambda v: safe_norm(v))(jnp.zeros(3)).tolist() == [0.0, 0.0, 0.0]


def test_normal_force_variants():
    kn, m = 1e9, 1e-3
    # separating fast at small overlap: the damped force is tensile unless clamped
    f_allow, _ = normal_force(1e-9, -1.0, kn, m, 0.5, "allow")
    f_clamp, _ = normal_force(1e-9, -1.0, kn, m, 0.5, "clamp")
    assert float(f_allow) < 0 and float(f_clamp) == 0
    assert float(normal_force(-1e-9, 1.0, kn, m, 0.5, "allow")[0]) == 0
    assert float(normal_force(1e-6, 0.0, kn, m, 0.5)[0]) == pytest.approx(kn * 1e-9)


def test_coulomb_cap_binds_the_total_and_history_keeps_the_cap():
    n = jnp.array([0.0, 0.0, 1.0])
    v_t = jnp.array([1.0, 0.0, 0.0])

    def tf(kt, ct):
        return tangential_force(jnp.zeros(3), n, v_t, jnp.asarray(0.0), jnp.asarray(kt),
                                jnp.asarray(ct), jnp.asarray(2.0), 0.3, 1e-3)

    res = tf(1e6, 10.0)  # spring alone beyond the cap
    assert bool(res.sliding)
    np.testing.assert_allclose(np.asarray(res.force), [-0.6, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.spring), [-0.6, 0.0, 0.0], rtol=1e-12)
    res = tf(100.0, 10.0)  # spring below, spring + damping beyond: total capped, spring kept
    assert bool(res.sliding)
    np.testing.assert_allclose(np.asarray(res.force), [-0.6, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.spring), [-0.1, 0.0, 0.0], rtol=1e-12)
    res = tf(100.0, 0.1)  # sticking: spring grows by k_t v_t dt, damping added, not stored
    assert not bool(res.sliding)
    np.testing.assert_allclose(np.asarray(res.spring), [-0.1, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.force), [-0.2, 0.0, 0.0], rtol=1e-12)


def test_history_is_rotated_into_the_new_tangent_plane_keeping_its_magnitude():
    ft = jnp.array([1.0, 0.0, 0.0])
    tilt = 0.01
    n = jnp.array([np.sin(tilt), 0.0, np.cos(tilt)])
    out = rotate_history(ft, n, jnp.asarray(0.0), 1e-3)
    assert float(jnp.dot(out, n)) == pytest.approx(0.0, abs=1e-15)
    assert float(jnp.linalg.norm(out)) == pytest.approx(1.0, rel=1e-12)
    # a twist about the normal turns it within the plane by omega dt
    out = rotate_history(ft, jnp.array([0.0, 0.0, 1.0]), jnp.asarray(2.0), 1e-3)
    np.testing.assert_allclose(np.asarray(out), [1.0, 2e-3, 0.0], rtol=1e-12)


def _contacts(rng, p=300):
    """A batch of contacts: some apart, some sliding, some without a spring yet."""
    n = rng.normal(size=(p, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ft = rng.normal(size=(p, 3)) * rng.choice([0.0, 1e-3, 5.0], size=(p, 1))
    props = PairProps(*(jnp.asarray(rng.uniform(0.5, 2.0, p) * v) for v in PROPS))
    return (jnp.asarray(rng.uniform(-1e-6, 4e-6, p)), jnp.asarray(n),
            jnp.asarray(rng.normal(size=(p, 3)) * 0.2), jnp.asarray(rng.normal(size=p)),
            jnp.asarray(ft), props, jnp.asarray(rng.normal(size=(p, 3)) * 0.2))


@pytest.mark.parametrize("tension", ["allow", "clamp"])
def test_tangent_barrier_changes_no_value_and_no_derivative(tension):
    """contact_force's tangent barriers (compilation.tangent_barrier) only change how XLA
    computes the derivatives: forward and reverse mode agree with the law without them."""
    from diffdem import compilation

    rng = np.random.default_rng(3)
    delta, n, v, tw, ft, props, vd = _contacts(rng)

    def law(delta, n, v, tw, ft, props, vd):
        return contact_force(delta, n, v, tw, ft, props, 1e-6, tension, vd)

    args = (delta, n, v, tw, ft, props, vd)
    tans = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape)) * (jnp.abs(x) + 1e-7),
                        args)
    runs = {}
    for on in (True, False):
        def fwd(*a, on=on):
            with compilation.tangent_barriers(on):
                return jax.jvp(law, a, tans)

        def rev(*a, on=on):
            with compilation.tangent_barriers(on):
                out, pull = jax.vjp(law, *a)
                return pull(jax.tree.map(lambda o: 0.5 * o, out))

        runs[on] = (jax.jit(fwd)(*args), jax.jit(rev)(*args))
        if on and jax.default_backend() == "cpu":  # the barrier is there: a cond per call
            assert "cond" in str(jax.make_jaxpr(fwd)(*args))
    for a, b in zip(jax.tree.leaves(runs[True]), jax.tree.leaves(runs[False]), strict=True):
        scale = float(jnp.max(jnp.abs(b))) or 1.0
        assert float(jnp.max(jnp.abs(a - b))) <= 1e-13 * scale
    assert "cond" not in str(jax.make_jaxpr(law)(*args))  # the primal has none
