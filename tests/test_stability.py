"""Where methods fail, and that each failure is reported, not silent (diffdem.health)."""

import numpy as np
import pytest

from diffdem import engine, health
from diffdem.errors import SimulationError
from diffdem.integrate import Model, Params
from diffdem.materials import CERAMIC, STEEL, Material
from diffdem.walls import Plane

R = 3e-3


def _drop(dt, speed=1.0, materials=(CERAMIC, STEEL), steps=400, start=False):
    """One sphere 0.2 mm above a plane, moving down at ``speed``; ``steps`` steps of ``dt``."""
    params = Params.of([R], materials, [[0.68, 0.68], [0.68, 0.68]], [[0.3, 0.3], [0.3, 0.3]],
                       walls=(Plane.make(),))
    run = engine.setup(np.array([[0.0, 0.0, R + 2e-4]]), params, [0], [1], Model(dt=dt),
                       velocity=np.array([[0.0, 0.0, -speed]]))
    end, _ = engine.simulate(run, params, steps, 1, chunk_records=steps)
    return (end, params, health.health(run, params)) if start else (end, params)


def _contact_time(speed=1.0):
    from diffdem.contact import hertz_stiffness
    from diffdem.materials import effective_modulus, sphere_mass
    from diffdem.scales import hertz_impact

    m = sphere_mass(R, CERAMIC.density)
    kn = hertz_stiffness(effective_modulus(CERAMIC.youngs_modulus, CERAMIC.poisson_ratio,
                                           STEEL.youngs_modulus, STEEL.poisson_ratio), R)
    return float(hertz_impact(m, kn, speed).duration)


def test_a_resolved_contact_passes_the_check():
    tc = _contact_time()
    end, params = _drop(tc / 50, steps=int(3e-4 / (tc / 50)))  # through the whole contact
    h = health.check(end, params)
    assert h.finite and h.max_overlap < 0.01


@pytest.mark.parametrize("steps_per_contact", [1.0, 0.33, 0.1])
def test_a_time_step_above_the_critical_one_is_reported(steps_per_contact):
    """dt >= t_c: the contact is taken in a step or two and throws the sphere off faster than
    it came (9 m/s from 1 m/s at dt = t_c): the energy check sees it."""
    tc = _contact_time()
    end, params, start = _drop(tc / steps_per_contact, steps=200, start=True)
    with pytest.raises(SimulationError, match="above the critical time step"):
        health.check(end, params, reference=start)


def test_a_resolved_bounce_passes_the_energy_check():
    tc = _contact_time()
    end, params, start = _drop(tc / 50, steps=int(3e-4 / (tc / 50)), start=True)
    h = health.check(end, params, reference=start)
    assert h.mechanical_energy < start.mechanical_energy  # damping took some


def test_contacts_too_soft_for_the_speed_are_reported():
    soft = (Material(2e4, 0.3, CERAMIC.density, name="jelly"), STEEL)
    end, params = _drop(2e-6, speed=1.0, materials=soft, steps=1500)
    h = health.health(end, params)
    assert h.finite and h.max_overlap > 0.05
    with pytest.raises(SimulationError, match="too soft"):
        health.check(end, params)


def test_a_non_finite_state_is_reported_as_an_unstable_time_step():
    from dataclasses import replace

    tc = _contact_time()
    end, params = _drop(tc / 50, steps=10)
    bad = replace(end, state=replace(end.state, velocity=end.state.velocity * np.nan))
    with pytest.raises(SimulationError, match="non-finite .* above the critical"):
        health.check(bad, params)


def test_float32_overlap_resolution_is_measured():
    """A sphere resting 1 um deep in the floor at x = 0.05 m: in float64 its overlap spans
    ~1e11 float steps, in float32 about 1e-6 / 3.7e-9 ~ 270 (the force ~ delta^1.5 then
    resolved to ~0.6 %); at 0.2 um, ~54: below health.MIN_OVERLAP_ULPS."""
    from dataclasses import replace

    params = Params.of([R], (CERAMIC, STEEL), [[0.68, 0.68], [0.68, 0.68]],
                       [[0.3, 0.3], [0.3, 0.3]], walls=(Plane.make(),))
    for depth, lo, hi in ((1e-6, 200, 300), (2e-7, 40, 70)):
        x = np.array([[0.05, 0.0, R - depth]])
        run = engine.setup(x, params, [0], [1], Model(dt=1e-8))
        assert health.health(run, params).overlap_ulps > 1e9  # float64
        single = replace(run, state=replace(run.state, position=x.astype(np.float32)))
        h = health.health(single, params)
        assert lo < h.overlap_ulps < hi
    assert h.overlap_ulps < health.MIN_OVERLAP_ULPS


@pytest.mark.parametrize("steps_per_contact", [5.0, 3.0])
def test_a_contact_taken_in_a_few_steps_is_reported(steps_per_contact):
    """Below the critical time step but with only a few steps per contact, the run is stable
    and its energy plausible, yet the restitution is off by ~10-20 %: refused by its name."""
    tc = _contact_time()
    end, params, start = _drop(tc / steps_per_contact, steps=60, start=True)
    assert health.contact_steps(end, params, 1.0) == pytest.approx(steps_per_contact)
    with pytest.raises(SimulationError, match="resolves the shortest contact"):
        health.check(end, params, reference=start)
    health.check(end, params, reference=start, min_contact_steps=steps_per_contact / 2)


def test_contact_steps_counts_sphere_pairs_head_on():
    """Two spheres closing at twice the top speed: R_eq = r/2, m_eq = m/2 give a contact
    (m_eq^2 / (k^2 v))^(1/5) ~ (2^-2 / (2^-1 * 2))^(1/5) = 2^-0.4 of the sphere on the wall's."""
    from diffdem.integrate import Model, Params
    from diffdem.walls import Plane

    params = Params.of([R, R], (CERAMIC, CERAMIC), [[0.68, 0.68], [0.68, 0.68]],
                       [[0.3, 0.3], [0.3, 0.3]], walls=(Plane.make(),))
    x = np.array([[0.0, 0.0, 2 * R], [0.0, 0.0, 5 * R]])
    one_params = Params.of([R], (CERAMIC, CERAMIC), [[0.68, 0.68], [0.68, 0.68]],
                           [[0.3, 0.3], [0.3, 0.3]], walls=(Plane.make(),))
    pair = engine.setup(x, params, [0, 0], [1], Model(dt=1e-7))
    one = engine.setup(x[:1], one_params, [0], [1], Model(dt=1e-7))
    ratio = (health.contact_steps(pair, params, 1.0)
             / health.contact_steps(one, one_params, 1.0))
    assert ratio == pytest.approx(2 ** -0.4, rel=1e-9)


def test_the_check_runs_beside_facet_walls_and_still_sees_the_analytic_ones():
    """A scene with triangle-mesh walls (bare and moved, as the facet bowl's rod is) is
    checked: the meshes are skipped (their contacts live in the lists), the analytic floor's
    overlap is still found. (The facet bowl's first check once raised on its rod.)"""
    from diffdem.mesh import Mesh
    from diffdem.walls import Moving, Translation

    square = Mesh.from_triangles([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]],
                                 [[0, 1, 2], [0, 2, 3]])
    lid = Mesh.from_triangles([[-1, -1, 0.05], [1, -1, 0.05], [1, 1, 0.05], [-1, 1, 0.05]],
                              [[0, 2, 1], [0, 3, 2]])
    walls = (Plane.make(), Moving(square, Translation.make((0.0, 0.0, 0.0),
                                                           offset=(0.0, 0.0, 0.04))), lid)
    params = Params.of([R], (CERAMIC, STEEL), [[0.68, 0.68], [0.68, 0.68]],
                       [[0.3, 0.3], [0.3, 0.3]], walls=walls)
    run = engine.setup(np.array([[0.0, 0.0, R - 2e-5]]), params, [0], [1, 1, 1], Model(dt=1e-7),
                       domain=((-0.02, -0.02, -0.01), (0.02, 0.02, 0.06)))
    h = health.health(run, params)
    assert h.finite and h.where == "wall 0, sphere 0"
    np.testing.assert_allclose(h.max_overlap, 2e-5 / R, rtol=1e-9)
