"""Pair properties (eqs. 3, 4, 6) including rigid/infinite bodies, and input validation."""

import math

import jax
import numpy as np
import pytest

from diffdem.errors import InputError
from diffdem.materials import (
    CERAMIC,
    STEEL,
    Material,
    effective_modulus,
    harmonic,
    tangential_modulus,
)


def test_paper_pair_values():
    e_eq = effective_modulus(77e9, 0.19, 210e9, 0.30)
    assert float(e_eq) == pytest.approx(59.3e9, rel=2e-3)  # docs/model.md: E* = 59.3 GPa
    assert float(harmonic(3e-3, 3e-3)) == pytest.approx(1.5e-3)


def test_rigid_and_infinite_bodies_give_limits_and_finite_gradients():
    assert float(effective_modulus(77e9, 0.19, math.inf, 0.3)) == pytest.approx(77e9 / (1 - .19**2))
    assert float(harmonic(3e-3, math.inf)) == 3e-3
    g = jax.grad(lambda r: harmonic(r, math.inf))(3e-3)
    assert float(g) == pytest.approx(1.0, rel=1e-12)
    g = jax.grad(lambda e: effective_modulus(e, 0.19, math.inf, 0.3))(77e9)
    assert np.isfinite(g)
    # Mindlin series rule is finite against a rigid wall and equals the mean rule for twins
    assert np.isfinite(tangential_modulus(77e9, 0.19, math.inf, 0.3, "series"))
    assert float(tangential_modulus(77e9, 0.19, 77e9, 0.19, "series")) == pytest.approx(
        float(tangential_modulus(77e9, 0.19, 77e9, 0.19, "mean")))
    with pytest.raises(InputError, match="rule"):
        tangential_modulus(1.0, 0.2, 1.0, 0.2, "median")


@pytest.mark.parametrize("kw, needle", [
    (dict(youngs_modulus=-1.0), "youngs_modulus"),
    (dict(youngs_modulus=0.0), "youngs_modulus"),
    (dict(poisson_ratio=0.5), "poisson_ratio"),
    (dict(poisson_ratio=-1.0), "poisson_ratio"),
    (dict(density=float("nan")), "density"),
    (dict(youngs_modulus="stiff"), "youngs_modulus"),
])
def test_material_validation_names_the_field(kw, needle):
    base = dict(youngs_modulus=77e9, poisson_ratio=0.19, density=2656.0, name="media")
    with pytest.raises(InputError, match=needle) as exc:
        Material(**{**base, **kw}).checked()
    assert "media" in str(exc.value)


def test_builtin_materials_are_valid():
    assert CERAMIC.checked() is CERAMIC and STEEL.checked() is STEEL
    assert Material(math.inf, 0.3).checked().density == math.inf  # a rigid prescribed body
