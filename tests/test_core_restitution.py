"""alpha(e): exact when tension is allowed; docs/model.md's table and inverse map if clamped."""

import jax
import numpy as np
import pytest

from diffdem.restitution import (
    alpha_clamped,
    alpha_tsuji,
    damping_alpha,
    restitution_clamped,
    restitution_of_alpha,
    scaled_collision,
)


@pytest.mark.parametrize("e", [0.1, 0.3, 0.5, 0.68, 0.86, 0.99])
def test_tsuji_alpha_is_exact_when_tension_allowed(e):
    rebound, _ = scaled_collision(float(alpha_tsuji(e)), clamp=False, rtol=1e-10)
    assert rebound == pytest.approx(e, rel=1e-7)


@pytest.mark.parametrize("nominal, clamped", [(0.30, 0.397), (0.50, 0.550), (0.68, 0.701),
                                              (0.86, 0.864), (0.90, 0.902)])
def test_clamped_variant_reproduces_physics_table(nominal, clamped):
    e = float(restitution_clamped(alpha_tsuji(nominal)))
    assert e == pytest.approx(clamped, abs=6e-4)
    # and the table agrees with a fresh solve (not only with itself)
    assert scaled_collision(float(alpha_tsuji(nominal)), clamp=True, rtol=1e-10)[0] == (
        pytest.approx(e, abs=2e-6))


def test_clamped_inverse_map_error_is_below_2e_minus_6():
    rng = np.random.default_rng(0)
    for e in np.concatenate([rng.uniform(0.01, 0.999, 12), [0.0123, 0.5, 0.995]]):
        alpha = float(alpha_clamped(e))
        assert scaled_collision(alpha, clamp=True, rtol=1e-11)[0] == pytest.approx(e, abs=2e-6)


def test_inverse_maps_roundtrip_and_are_differentiable():
    for tension in ("allow", "clamp"):
        for e in (0.2, 0.68, 0.97):
            a = damping_alpha(e, tension)
            assert float(restitution_of_alpha(a, tension)) == pytest.approx(e, abs=2e-6)
            g = jax.grad(lambda x, t=tension: damping_alpha(x, t))(e)
            assert np.isfinite(g) and g < 0  # more restitution, less damping
