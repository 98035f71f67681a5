"""Levenberg-Marquardt (diffdem.calibrate.lm): closed-form problems, masks, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from diffdem.calibrate.lm import levenberg_marquardt, minimize, residual_and_jacobian


def rosenbrock(x):
    return jnp.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_rosenbrock_from_the_classic_start():
    x, losses = minimize(rosenbrock, jnp.array([-1.2, 1.0]), 40)
    np.testing.assert_allclose(np.asarray(x), [1.0, 1.0], atol=1e-6)
    # the loss never goes up: rejected steps leave the parameters where they were
    assert np.all(np.diff(np.asarray(losses)) <= 1e-15)


def test_linear_least_squares_is_solved_in_one_step():
    a = jnp.array(np.random.default_rng(0).normal(size=(30, 4)))
    b = jnp.array(np.random.default_rng(1).normal(size=30))
    x, _ = minimize(lambda x: a @ x - b, jnp.zeros(4), 3, initial_damping=1e-12)
    exact = np.linalg.lstsq(np.asarray(a), np.asarray(b), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(x), np.asarray(exact), rtol=1e-8)


def test_fixed_parameters_do_not_move():
    t = jnp.linspace(0.0, 3.0, 50)
    y = 2.0 * jnp.exp(-1.3 * t) + 0.5
    x, _ = minimize(lambda x: x[0] * jnp.exp(-x[1] * t) + x[2] - y, jnp.array([1.0, 1.0, 0.5]),
                    40, free=jnp.array([1.0, 1.0, 0.0]))
    assert float(x[2]) == 0.5
    np.testing.assert_allclose(np.asarray(x[:2]), [2.0, 1.3], rtol=1e-8)


def test_vmap_over_starts_and_data_equals_one_by_one():
    t = jnp.linspace(0.0, 3.0, 50)

    def fit(x0, rate):
        y = 2.0 * jnp.exp(-rate * t) + 0.5
        return minimize(lambda x: x[0] * jnp.exp(-x[1] * t) + x[2] - y, x0, 30)[0]

    starts = jnp.array([[1.0, 1.0, 0.0], [5.0, 0.1, 1.0], [0.1, 3.0, -1.0]])
    rates = jnp.array([0.7, 1.3, 2.1])
    batched = jax.jit(jax.vmap(fit))(starts, rates)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(fit(starts[i], rates[i])),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(batched[i]), [2.0, float(rates[i]), 0.5], rtol=1e-7)


def test_an_uphill_step_is_rejected_and_damping_grows():
    # a residual whose Gauss-Newton model is wrong far out: the first trial overshoots
    opt = levenberg_marquardt(initial_damping=1e-12)

    def f(x):
        return jnp.array([jnp.arctan(x[0] - 3.0)])

    x = jnp.array([0.0])
    state = opt.init(x)
    updates, state = opt.update(None, state, x, residual_fn=f)
    assert not bool(state.accepted) and float(jnp.abs(updates[0])) == 0.0
    assert float(state.damping) > 1e-12
    x2, _ = minimize(f, x, 60)
    assert float(x2[0]) == pytest.approx(3.0, abs=1e-6)


def test_is_an_optax_transformation_and_jacobian_is_exact():
    opt = levenberg_marquardt()
    assert isinstance(opt, optax.GradientTransformationExtraArgs)
    r, jac = residual_and_jacobian(rosenbrock, jnp.array([0.5, 2.0]))
    np.testing.assert_allclose(np.asarray(r), [17.5, 0.5])
    np.testing.assert_allclose(np.asarray(jac), [[-10.0, 10.0], [-1.0, 0.0]])
